"""Verify stage: the sampled closed loop of SIL, PIL and HIL — prepared once, judged once.

:func:`prepare_loop` turns an emitted module and a case into a :class:`ClosedLoop`:
the controller under test (the module, or its linear variant for ``nm-lf``/``lm-lf``),
the reference θ_ref(t) and its words, x0, the controller's input quantiser and the
plant. The three loops differ only in how one controller step runs:

* SIL (:func:`tpgen.verify.sil.run_sil`): the C module in this process, through cffi;
* PIL (:func:`tpgen.target.pil_loop.run_pil`): the firmware on the emulated target,
  over the PIL link;
* HIL (:func:`tpgen.target.pil_loop.run_hil`): a board running the firmware, over a
  serial port.

Each supplies ``controller(k, x_words, r_words) -> u_word`` to :meth:`ClosedLoop.run`,
which drives :func:`closed_loop`: each sample k records x_k, quantises it to the input
words (a regulation module tracking a reference gets x_0 = θ − θ_ref(k Ts)), asks the
controller for its output word and applies u = word · 2^−frac_bits to the plant for one
sample (``advance(x, u) -> x``). The run stops at the first non-finite state, as the
compiled C loop driver (``templates/sil_loop.c.j2``) does. :meth:`ClosedLoop.judge`
then checks the run: every output word against the bit-exact model (for integral
action the sequence model, its integrator carried from z = 0), u against the float law
at the loop's states, and the loop itself (:func:`tpgen.verify.verdict.judge`).
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import os
import time
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
from numpy.typing import ArrayLike

from ..codegen import bitexact
from ..codegen.emit import emit_servo
from ..codegen.fixedpoint import make_plan
from ..codegen.manifest import Module
from ..codegen.plan import FixedPointPlan
from ..control.design import Designed, TPController, control_law_batch, linear_variant
from ..control.simulate import (REFERENCE_CASES, Reference, case_reference, plant_function,
                                rk4, rk4_substeps)
from ..errors import BuildError
from ..model.config import Config, plant_config
from ..model.servo import SCHED
from ..tp.transform import TPModel
from ..cbuild import cache_dir
from .build import LoadedModule, cached_module, load_module
from .compiled import CompiledPlant, plant_module_dir
from .verdict import Verdict, judge_module_run

__all__ = ["LOOP_CASES", "LoopRun", "closed_loop", "ClosedLoop", "LoopCheck",
           "prepare_loop", "case_module", "float_control_batch", "verdict_lines"]

#: The cases a loop runs: the published regulation cases and the tracking references.
LOOP_CASES = ("nm-tp", "nm-lf", "lm-lf") + REFERENCE_CASES

#: ``controller(k, x_words, r_words) -> u_word``: one step of the controller under test
#: at sample k (``r_words``: the reference word of a module with integral action, else ()).
Controller = Callable[[int, Sequence[int], tuple], int]


@dataclass
class LoopRun:
    """A driven closed loop.

    Attributes
    ----------
    x : ndarray (steps + 1, nx)
        States at the samples (rows after a non-finite state are NaN).
    x_words : ndarray (samples, nx), int64
        The controller's input words.
    u_words : ndarray (samples,), int64
        Its output words.
    samples : int
        Samples run: ``steps``, or the index of the first non-finite state.
    wall_s : float
        Wall time of the loop [s].
    """

    x: np.ndarray
    x_words: np.ndarray
    u_words: np.ndarray
    samples: int
    wall_s: float = 0.0


def closed_loop(step: Callable[[Sequence[int]], int],
                advance: Callable[[tuple, float], tuple],
                quantize: Callable[[tuple], Sequence[int]], x0: Sequence[float],
                steps: int, u_scale: float, *,
                progress: Callable[[int, int], None] | None = None,
                progress_every: int = 2000) -> LoopRun:
    """Run ``steps`` samples of a sampled closed loop (see the module docstring).

    Parameters
    ----------
    step : callable
        ``step(words) -> u_word``: the controller under test.
    advance : callable
        ``advance(x, u) -> x``: the plant over one sample with u held.
    quantize : callable
        ``quantize(x) -> words``: the controller's input quantiser.
    x0 : sequence of float
    steps : int
    u_scale : float
        Volts per output word (2^−frac_bits of u).
    progress : callable, optional
        ``progress(done, total)``, every ``progress_every`` samples and at the end.
    """
    nx = len(x0)
    X = np.full((steps + 1, nx), np.nan)
    XW = np.empty((steps, nx), dtype=np.int64)
    UW = np.empty(steps, dtype=np.int64)
    x = tuple(float(v) for v in x0)
    isfinite = math.isfinite
    t0 = time.perf_counter()
    for k in range(steps):
        X[k] = x
        if not all(isfinite(v) for v in x):
            return LoopRun(x=X, x_words=XW[:k], u_words=UW[:k], samples=k,
                           wall_s=time.perf_counter() - t0)
        w = quantize(x)
        uq = step(w)
        XW[k] = w
        UW[k] = uq
        x = advance(x, uq * u_scale)
        if progress is not None and k % progress_every == 0:
            progress(k, steps)
    X[steps] = x
    wall = time.perf_counter() - t0
    if progress is not None:
        progress(steps, steps)
    return LoopRun(x=X, x_words=XW, u_words=UW, samples=steps, wall_s=wall)


def float_control_batch(model: TPModel, ctrl: TPController, X: ArrayLike) -> np.ndarray:
    """The servo's float TP controller at many states.

    Parameters
    ----------
    model : TPModel
        The servo's TP model (scheduled as :data:`tpgen.model.servo.SCHED`).
    ctrl : TPController
        Single-input gains.
    X : array_like, shape (M, 3)
        States (θ, ω, i).

    Returns
    -------
    u : ndarray, shape (M,)

    Notes
    -----
    .. math:: u = \\operatorname{sat}_{\\pm u_{max}}\\big(-K(p)\\, x\\big),
              \\quad p_n = x_{\\mathrm{SCHED}[n]}

    :func:`tpgen.control.design.control_law_batch` with the parameters taken from the states.
    """
    X = np.asarray(X, dtype=float)
    return control_law_batch(model, ctrl, X[:, list(SCHED)], X)[:, 0]


def case_module(module_dir: str | os.PathLike[str],
                case: str) -> tuple[LoadedModule, Designed]:
    """The loaded C module and the designed controller it implements for ``case``.

    The linear variant (nm-lf, lm-lf) is emitted into the build cache on first use and
    again when the cached copy is damaged (:func:`tpgen.verify.build.cached_module`)."""
    m = Module.from_dir(module_dir, target=("dsp", "host"))
    d = m.designed()
    if case in ("nm-tp",) + REFERENCE_CASES:
        return load_module(m), d
    lf = linear_variant(d)
    target = m.target or "dsp"
    # keyed by what the variant derives from (not the whole manifest, which
    # `tpgen firmware` annotates)
    key = hashlib.sha256(json.dumps([m.files, m.model_sha256, m.plan.to_dict()],
                                    sort_keys=True).encode()).hexdigest()[:16]
    out = cache_dir() / "variants" / f"{lf.cfg.name}-{key}"
    sha = lf.cfg.sha256()

    def emit(folder):                    # the formats of the module under test
        plan = make_plan(lf.cfg, lf.model, lf.ctrl, m.declared_ranges())
        emit_servo(lf, target, folder, force=True, plan=plan)
    variant = cached_module(out, target, emit,
                            accept=lambda v: v.model_sha256 == sha)
    return load_module(variant), lf


@dataclass
class LoopCheck:
    """A run judged (:meth:`ClosedLoop.judge`): what SIL, PIL and HIL report of it.

    Attributes
    ----------
    verdict : Verdict
        The loop's own verdict (:func:`tpgen.verify.verdict.judge_module_run`).
    theta_ref, error : ndarray (samples + 1,)
        θ_ref at the samples and e = θ − θ_ref.
    u_exact : ndarray (samples,), int64
        The bit-exact model's output words on the run's input words.
    u_float : ndarray (samples,)
        The float law at the run's states (and integrator) [V].
    u_mismatches, z_mismatches : int
        Output words, and integrator words (when the controller's were read), that
        differ from the bit-exact model.
    max_du_exact_lsb : int
        max |u_C − u_bit-exact| [LSB].
    max_du_float_v : float
        max |u_C − u_float| [V].
    info : dict
        A tracking case or a module with integral action: ``reference`` (the case),
        ``final_theta_ref``, ``final_abs_error`` and, with integral action,
        ``final_integrator`` [rad s]; else empty.
    xhat_mismatches : int
        A module with an observer (:mod:`tpgen.verify.observer_loop`): the x̂ words
        of ``<name>_observe`` that differ from its bit-exact model; else 0.
    """

    verdict: Verdict
    theta_ref: np.ndarray
    error: np.ndarray
    u_exact: np.ndarray
    u_float: np.ndarray
    u_mismatches: int
    z_mismatches: int
    max_du_exact_lsb: int
    max_du_float_v: float
    info: dict
    xhat_mismatches: int = 0

    @property
    def mismatches(self) -> int:
        """Output, integrator and estimate words that differ from the bit-exact model."""
        return self.u_mismatches + self.z_mismatches + self.xhat_mismatches


@dataclass(frozen=True)
class ClosedLoop:
    """One case's closed loop around an emitted module (:func:`prepare_loop`).

    Attributes
    ----------
    module : LoadedModule
        The controller under test, loaded (its linear variant for nm-lf and lm-lf).
    design : Designed
        The design it implements.
    case : str
        One of :data:`LOOP_CASES`.
    steps : int
        Samples to run.
    reference : Reference
        θ_ref(t) [rad] (zero in the regulation cases).
    x0 : tuple of float
        The initial state.
    r_words : ndarray (steps,), int64
        r_k = sat32(⌊θ_ref(k Ts) · 2^f_θ + ½⌋), in θ's format.
    plant_cfg : Config
        The plant's config (:func:`tpgen.model.config.plant_config`): the design's
        servo with the friction sign of ``simulation.plant_sign`` or ``--plant-sign``
        (default: the design's own).
    """

    module: LoadedModule
    design: Designed
    case: str
    steps: int
    reference: Reference
    x0: tuple
    r_words: np.ndarray
    plant_cfg: Config

    @property
    def plan(self) -> FixedPointPlan:
        return self.module.module.plan

    @property
    def cfg(self) -> Config:
        return self.design.cfg

    @property
    def sample_time(self) -> float:
        return self.cfg.control.sample_time

    @property
    def u_scale(self) -> float:
        """Volts per output word, 2^−frac_bits."""
        return 2.0 ** -self.plan.output.frac_bits

    @property
    def integral(self) -> bool:
        """The module integrates the tracking error: its step takes (x, r)."""
        return self.module.integral

    @property
    def tracking(self) -> bool:
        """The case follows a reference (``step``, ``ramp``)."""
        return self.case in REFERENCE_CASES

    @property
    def scale(self) -> float:
        """The run's size: max(|θ_ref(T)|, |θ_0|, 10⁻³) [rad]."""
        return max(abs(self.reference(self.steps * self.sample_time)), abs(self.x0[0]),
                   1e-3)

    def quantizer(self) -> Callable[[tuple], tuple]:
        """A fresh input quantiser for one run: the state words, x_0 = θ − θ_ref(k Ts)
        for a regulation module in a tracking case (its k-th call is sample k)."""
        q = bitexact.scalar_quantizer(self.plan)
        if self.integral or not self.tracking:
            return q
        ref, Ts = self.reference, self.sample_time
        count = itertools.count()

        def quantize(x):
            return q((x[0] - ref(next(count) * Ts), x[1], x[2]))
        return quantize

    def run(self, controller: Controller, advance: Callable[[tuple, float], tuple], *,
            progress: Callable[[int, int], None] | None = None,
            progress_every: int = 2000) -> LoopRun:
        """Drive the loop (:func:`closed_loop`) with ``controller(k, x_words, r_words)``
        stepping the controller under test (``r_words``: ``(r_k,)`` with integral
        action, else ``()``) and ``advance`` the plant (:meth:`plant_stepper`)."""
        RW, integral = self.r_words, self.integral
        sample = itertools.count()

        def step(w):
            k = next(sample)
            return controller(k, w, (int(RW[k]),) if integral else ())
        return closed_loop(step, advance, self.quantizer(), self.x0, self.steps,
                           self.u_scale, progress=progress, progress_every=progress_every)

    def plant_stepper(self, plant: str = "auto") -> tuple[Callable[[tuple, float], tuple],
                                                           str]:
        """``(advance(x, u) -> x, name)``: the plant over one sample with u held.

        ``plant``: ``"compiled"`` the compiled nonlinear plant
        (:class:`tpgen.verify.compiled.CompiledPlant`; BuildError without a C
        compiler), ``"python"`` RK4 in Python (the same integrator and substeps),
        ``"auto"`` the compiled plant when it builds, else Python. The name is
        ``"compiled"`` or ``"python-rk4"``. ``lm-lf`` always runs the linear plant of
        vertex 1 in Python; the nonlinear plant is :attr:`plant_cfg`'s servo."""
        cfg = self.plant_cfg
        if plant in ("auto", "compiled") and self.case != "lm-lf":
            try:
                return CompiledPlant.load(plant_module_dir(cfg)).stepper(), "compiled"
            except BuildError:                 # no C compiler: fall back unless forced
                if plant == "compiled":
                    raise
        if self.case == "lm-lf":
            V = self.design.model.vertices
            V1 = V.reshape((-1,) + V.shape[-2:])[0]
            f = plant_function(cfg.servo, V1[:, :3], V1[:, 3:])
        else:
            f = plant_function(cfg.servo)
        n = rk4_substeps(self.sample_time)
        h = self.sample_time / n

        def advance(x, u):
            return rk4(f, x[0], x[1], x[2], u, h, n)
        return advance, "python-rk4"

    def judge(self, run: LoopRun, z_words: Sequence[float] | None = None) -> LoopCheck:
        """Check a run (see :class:`LoopCheck`).

        Parameters
        ----------
        run : LoopRun
        z_words : sequence, optional
            Integral action: the controller's integrator words at samples 0 … n (read
            before each step; the last after the run, NaN when it stopped) when the
            controller can be read (SIL). They are then checked against the sequence
            model and feed the float law and the verdict. None (PIL, HIL): the
            sequence model's (the target's when no output word differs), the last
            unknown.
        """
        n, plan, fu = run.samples, self.plan, self.u_scale
        X, XW, UW = run.x, run.x_words, run.u_words
        R = np.array([self.reference(v) for v in np.arange(n + 1) * self.sample_time])
        e = X[:n + 1, 0] - R
        law_in = np.column_stack([e[:n], X[:n, 1:]])
        zq = 2.0 ** -plan.inputs[-1].frac_bits
        zv, z_mism, Z = None, 0, None
        if self.integral:
            u_exact, Z = bitexact.run(plan, XW, self.r_words[:n])
            if z_words is not None:
                zv = np.asarray(z_words, dtype=float) * zq
                observed = np.asarray(z_words[:n], dtype=np.int64)
                z_mism, Z = int(np.sum(Z != observed)), observed
            else:
                zv = np.append(Z * zq, np.nan)
            law_in = np.column_stack([law_in, Z * zq])
        else:
            u_exact = bitexact.step(plan, XW)
        du_exact = np.abs(u_exact - UW)
        u_float = float_control_batch(self.design.model, self.design.ctrl, law_in)
        verdict = judge_module_run(
            self.module.module, self.case, X[:n + 1], UW * fu, self.cfg.control.u_max,
            reference=R if self.tracking else None,
            scale=self.scale if self.tracking else None, z=zv,
            certified=self.plant_cfg is self.cfg)   # the certificate: the design's plant
        return LoopCheck(verdict=verdict, theta_ref=R, error=e, u_exact=u_exact,
                         u_float=u_float, u_mismatches=int(np.sum(du_exact != 0)),
                         z_mismatches=z_mism, max_du_exact_lsb=int(du_exact.max(initial=0)),
                         max_du_float_v=float(np.max(np.abs(UW * fu - u_float),
                                                     initial=0.0)),
                         info=self._reference_info(e, Z, n, zq))

    def _reference_info(self, e: np.ndarray, Z: np.ndarray | None, n: int,
                        zq: float) -> dict:
        """:attr:`LoopCheck.info`: the reference's figures (tracking or integral)."""
        if not (self.integral or self.tracking):
            return {}
        T = self.steps * self.sample_time
        info = {"reference": self.case, "final_theta_ref": float(self.reference(T)),
                "final_abs_error": float(abs(e[-1]))}
        if self.integral:
            info["final_integrator"] = float(Z[n - 1] * zq) if n else 0.0
        return info


def prepare_loop(module_dir: str | os.PathLike[str], case: str, duration: float,
                 plant_sign: str | float | None = None) -> ClosedLoop:
    """The closed loop of ``case`` around the emitted module in ``module_dir``.

    Parameters
    ----------
    module_dir : path
        An emitted dsp module (``nm-lf`` and ``lm-lf`` run its linear variant:
        :func:`case_module`).
    case : str
        One of :data:`LOOP_CASES`.
    duration : float
        Plant time [s]: round(duration / Ts) samples.
    plant_sign : {"design", "exact"} or float, optional
        The plant's friction sign (:func:`tpgen.model.config.plant_config`); default
        the module's ``simulation.plant_sign`` (the design's sign unless set).

    Returns
    -------
    ClosedLoop

    Notes
    -----
    The reference word of sample k, in the format of the measured state the
    integrator follows (θ):

    .. math:: r_k = \\operatorname{sat}_{32}\\big(\\lfloor \\theta_{ref}(k T_s)\\,
              2^{f_\\theta} + \\tfrac12 \\rfloor\\big)
    """
    if case not in LOOP_CASES:
        raise ValueError(f"case: unknown case {case!r}")
    module, d = case_module(module_dir, case)
    plan = module.module.plan
    Ts = d.cfg.control.sample_time
    steps = int(round(duration / Ts))
    ref, x0 = case_reference(d.cfg, case)
    theta = plan.inputs[plan.integral.error_of if plan.integral is not None else 0]
    RW = bitexact.to_words([ref(k * Ts) for k in range(steps)], theta.frac_bits)
    return ClosedLoop(module=module, design=d, case=case, steps=steps, reference=ref,
                      x0=tuple(x0), r_words=RW, plant_cfg=plant_config(d.cfg, plant_sign))


def verdict_lines(r: dict) -> list[str]:
    """The report lines of a run's verdict: the reference (tracking cases), the loop's
    verdict (:func:`tpgen.verify.verdict.judge`), its figures, the certificate's decay
    check and PASS/FAIL, from a SIL summary or a PIL or HIL report (``case``,
    ``loop``, ``pass``, ``final_theta_ref``, ``final_abs_error``)."""
    v = r["loop"]
    out = []
    if r["case"] in REFERENCE_CASES:
        out.append(f"  reference: theta_ref(T) {r['final_theta_ref']:.6g} rad, |error(T)| "
                   f"{r['final_abs_error']:.3g} rad")
        st = v["settling_time_s"]
        out.append("  settling time " + ("not within the run" if st is None else
                                         f"{st:.4g} s")
                   + f" (band +-{v['band_rad']:.3g} rad), overshoot "
                     f"{100 * v['overshoot']:.3g} %")
    out.append(f"  loop: {v['text']}")
    if v["verdict"] == "inconclusive":
        out.append(f"    {v['reason']}")
    dc = v.get("decay")
    if dc is not None and "skipped" in dc:
        out.append(f"  decay: not checked ({dc['skipped']})")
    elif dc is not None:
        a = dc["measured_rate"]
        rate = "no sample above the floor" if a is None else f"{a:.4g} 1/s"
        out.append(f"  decay: V on the plant {rate} {'>=' if dc['ok'] else '<'} 0.9 x "
                   f"certified {dc['certified_rate']:.4g} 1/s = {dc['required_rate']:.4g} "
                   f"1/s (above the floor V = {dc['floor']:.3g})")
    out.append("  PASS" if r["pass"] else "  FAIL")
    return out
