"""Verify stage: software-in-the-loop — the generated C controller in closed loop.

The nonlinear plant is integrated between samples (RK4 substeps, as
:func:`tpgen.control.simulate.simulate` does for the sampled reference; or a compiled plant),
the compiled C controller steps at Ts on the quantised state, and beside it

* the float sampled controller runs its own closed loop from the same x0 (Δθ);
* the float controller is evaluated on the C loop's states (Δu, within ``du_bound``);
* the bit-exact Python model is evaluated on the same input words (must be identical);
* the C loop itself is judged by :func:`tpgen.verify.verdict.judge` (it must settle in
  its band with no limit cycle, and decay as a certified module's certificate says: C
  that reproduces its float reference exactly still fails on a loop that does not).

Cases: ``nm-tp`` runs the emitted TP module; ``nm-lf`` and ``lm-lf`` run its linear
variant (vertex 1, gain K¹; emitted from the same manifest into the build cache) on the
nonlinear and the linear plant.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from numpy.typing import ArrayLike

from ..codegen import bitexact
from .build import LoadedModule, cache_dir, cached_module, load_module
from ..control.design import Designed, TPController, control_law_batch, linear_variant
from ..codegen.emit import emit_servo
from ..codegen.fixedpoint import make_plan
from ..codegen.manifest import Module
from ..errors import InputError
from ..model.servo import SCHED
from ..control.simulate import (REFERENCE_CASES, case_reference, plant_function, rk4,
                                rk4_substeps, run_case)
from .compiled import CompiledLoop, CompiledPlant, plant_module_dir
from .loop import closed_loop
from .sweep import FRICTION_RANGE, INERTIA_RANGE, Execution, SweepSpec, execute, manifest_sha
from .verdict import Verdict, judge_module_run
from ..codegen.plant import plant_params
from ..tp.transform import TPModel

__all__ = ["SilResult", "SweepResult", "SIL_CASES", "run_sil", "run_sweep", "sweep_spec",
           "sil_module",
           "float_control_batch",
           "THETA_TOL_REL"]

THETA_TOL_REL = 1e-3   # default pass limit of |θ_C − θ_float|, relative to |θ0|
SIL_CASES = ("nm-tp", "nm-lf", "lm-lf") + REFERENCE_CASES


@dataclass
class SilResult:
    case: str
    steps: int
    t: np.ndarray
    x: np.ndarray            # C loop states (steps + 1, 3)
    u_words: np.ndarray      # C outputs (steps,)
    x_words: np.ndarray      # C inputs (steps, 3)
    x_float: np.ndarray      # float sampled loop states (steps + 1, 3)
    mismatches: int
    max_du_lsb: float
    max_du_v: float
    du_bound: float
    max_dtheta: float
    theta_tol: float
    wall_s: float
    plant: str
    module: str
    verdict: Verdict         # the C loop's own verdict (tpgen.verify.verdict.judge)
    info: dict = field(default_factory=dict)

    @property
    def converged(self) -> bool:
        """The loop's verdict passes (converged, tracked)."""
        return self.verdict.passed

    @property
    def convergence(self) -> str | None:
        """The verdict when it does not pass (``LIMIT CYCLE (…)``, …), else None."""
        return None if self.verdict.passed else self.verdict.detail

    @property
    def passed(self) -> bool:
        return (self.converged and self.mismatches == 0 and self.max_du_v <= self.du_bound
                and self.max_dtheta <= self.theta_tol)

    def summary(self) -> dict:
        return {"case": self.case, "module": self.module, "steps": self.steps,
                "t_end": float(self.t[-1]), "mismatches": self.mismatches,
                "max_abs_du_lsb": self.max_du_lsb, "max_abs_du_v": self.max_du_v,
                "du_bound": self.du_bound, "max_abs_dtheta": self.max_dtheta,
                "theta_tol": self.theta_tol,
                "final_theta_c": float(self.x[-1, 0]),
                "final_theta_float": float(self.x_float[-1, 0]),
                "loop_wall_s": self.wall_s, "plant": self.plant,
                "converged": self.converged, "convergence": self.convergence,
                "verdict": self.verdict.verdict, "loop": self.verdict.summary(),
                "pass": self.passed, **self.info}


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


def sil_module(module_dir: str | os.PathLike[str],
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
    key = hashlib.sha256(json.dumps([m.files, m.raw["model_sha256"], m.raw["plan"]],
                                    sort_keys=True).encode()).hexdigest()[:16]
    out = cache_dir() / "variants" / f"{lf.cfg.name}-{key}"
    sha = lf.cfg.sha256()

    def emit(folder):                    # the formats of the module under test
        plan = make_plan(lf.cfg, lf.model, lf.ctrl, m.declared_ranges())
        emit_servo(lf, target, folder, force=True, plan=plan)
    variant = cached_module(out, target, emit,
                            accept=lambda v: v.raw.get("model_sha256") == sha)
    return load_module(variant), lf


def run_sil(module_dir: str | os.PathLike[str], *, case: str = "nm-tp",
            duration: float = 1.0, theta_tol: float | None = None, plant: str = "auto",
            progress: Callable[[int, int], None] | None = None) -> SilResult:
    """Close the loop around an emitted dsp module.

    Parameters
    ----------
    module_dir : path
        Folder written by ``tpgen emit --target dsp``.
    case : {"nm-tp", "nm-lf", "lm-lf"}
    duration : float
        Plant time [s].
    theta_tol : float, optional
        Pass limit of max |θ_C − θ_float| [rad]; default 10⁻³ |θ0| (10⁻⁴ rad for the
        preset). The other pass conditions: no mismatch with the bit-exact model,
        |Δu| ≤ ``du_bound`` (both guaranteed properties of a correct module), and the
        C loop's verdict passes (:func:`tpgen.verify.verdict.judge`: settled in its band
        over the tail window, no limit cycle, and for a certified module V decaying at
        0.9 × the certified rate) — C agreeing with its float reference says nothing
        about a loop that does not settle.
    plant : {"auto", "compiled", "python"}
        The plant integrator: the compiled plant (:mod:`tpgen.verify.compiled`, the whole loop in
        C), or Python RK4 (same integrator, same results). ``auto``: compiled for the
        nonlinear cases, Python for the linear plant of lm-lf.
    progress : callable, optional
        ``progress(done, total)``.
    """
    if case not in SIL_CASES:
        raise ValueError(f"case: unknown SIL case {case!r}")
    if plant == "auto":
        plant = "python" if case == "lm-lf" else "compiled"
    if plant == "compiled" and case == "lm-lf":
        raise ValueError("plant: the compiled plant is the nonlinear servo; lm-lf needs "
                         "the Python (linear) plant")
    module, d = sil_module(module_dir, case)
    plan = module.module.plan
    cfg = d.cfg
    steps = int(round(duration / cfg.control.sample_time))
    if module.integral or case in REFERENCE_CASES:
        return _sil_tracking(module, d, case, plant, steps, theta_tol, progress)
    if theta_tol is None:
        theta_tol = THETA_TOL_REL * max(abs(cfg.simulation.x0[0]), 1e-3)
    run, wall = _run_c_loop(module, d, case, plant, steps, progress)
    X, XW, UW, n_run = run
    info = {}
    if n_run < steps:           # the state became non-finite at sample n_run: stopped
        X[n_run + 1:] = np.nan
        XW, UW = XW[:n_run], UW[:n_run]
        info["steps_run"] = n_run
    fu = 2.0 ** -plan.output.frac_bits
    verdict = judge_module_run(module.module, case, X[:n_run + 1], UW * fu,
                               cfg.control.u_max)
    n_ok = n_run + 1 if n_run == steps else n_run        # finite states
    ref = run_case(cfg, d.model, d.ctrl, case, duration=duration, sampled=True)
    du = np.abs(UW * fu - float_control_batch(d.model, d.ctrl, X[:n_run]))
    return SilResult(case=case, steps=steps,
                     t=np.arange(steps + 1) * cfg.control.sample_time, x=X, u_words=UW,
                     x_words=XW, x_float=ref.x,
                     mismatches=int(np.sum(bitexact.step(plan, XW) != UW)),
                     max_du_lsb=float(np.max(du, initial=0.0) / fu),
                     max_du_v=float(np.max(du, initial=0.0)), du_bound=plan.du_bound,
                     max_dtheta=float(np.max(np.abs(X[:n_ok, 0] - ref.x[:n_ok, 0]))),
                     theta_tol=theta_tol, wall_s=wall,
                     plant="compiled" if plant == "compiled" else "python-rk4",
                     module=plan.name, verdict=verdict, info=info)


def _sil_tracking(module: LoadedModule, d: Designed, case: str, plant: str, steps: int,
                  theta_tol: float | None,
                  progress: Callable[[int, int], None] | None) -> SilResult:
    """SIL of a tracking run (``step``, ``ramp``) or of a controller with integral
    action: the reference quantised per sample; an integral module gets (x, r) and its
    integrator is read before every step, a regulation module gets x[0] = θ − θ_ref.
    The C outputs (and integrator values) are checked against the bit-exact sequence
    model, u against the float law at the C loop's states (its own z, exactly)."""
    cfg, plan = d.cfg, module.module.plan
    Ts = cfg.control.sample_time
    ref, x0 = case_reference(cfg, case)
    th = plan.inputs[0]
    RW = bitexact.to_words([ref(k * Ts) for k in range(steps)], th.frac_bits)
    q = bitexact.scalar_quantizer(plan)
    zs: list = []
    if module.integral:
        tr = module.tracker()

        def step(w):
            k = len(zs)
            zs.append(tr.z())
            return tr.step(w, (int(RW[k]),))
        quantize = q
    else:
        fn = module.stepper()
        count = iter(range(steps))

        def quantize(x):                 # the regulation module tracks x[0] = θ − θ_ref
            return q((x[0] - ref(next(count) * Ts), x[1], x[2]))

        def step(w):
            return fn(w)
    if plant == "compiled":
        advance = CompiledPlant.load(plant_module_dir(cfg)).stepper()
    else:
        n_sub = rk4_substeps(Ts)
        V1 = d.model.vertices.reshape((-1,) + d.model.vertices.shape[-2:])[0]
        f = (plant_function(cfg.servo, V1[:, :3], V1[:, 3:]) if case == "lm-lf" else
             plant_function(cfg.servo))

        def advance(x, u):
            return rk4(f, *x, u, Ts / n_sub, n_sub)
    fu = 2.0 ** -plan.output.frac_bits
    t0 = time.perf_counter()
    run = closed_loop(step, advance, quantize, x0, steps, fu, progress=progress)
    wall = time.perf_counter() - t0
    n = run.samples
    X, XW, UW = run.x, run.x_words, run.u_words
    t = np.arange(steps + 1) * Ts
    R = np.array([ref(v) for v in t[:n + 1]])
    e = X[:n + 1, 0] - R
    law_in = np.column_stack([e[:n], X[:n, 1:]])
    if module.integral:
        Z = np.asarray(zs[:n], dtype=np.int64)
        Ub, Zb = bitexact.run(plan, XW, RW[:n])
        mism = int(np.sum(Ub != UW) + np.sum(Zb != Z))
        law_in = np.column_stack([law_in, Z * 2.0 ** -plan.inputs[-1].frac_bits])
    else:
        mism = int(np.sum(bitexact.step(plan, XW) != UW))
    du = np.abs(UW * fu - float_control_batch(d.model, d.ctrl, law_in))
    fl = run_case(cfg, d.model, d.ctrl, case, duration=steps * Ts, sampled=True)
    scale = max(abs(ref(steps * Ts)), abs(x0[0]), 1e-3)
    if module.integral:                  # z at every sample (read before each step)
        zs.append(tr.z() if n == steps else np.nan)
    verdict = _judge_tracking(module, case, X[:n + 1], UW * fu, cfg.control.u_max, R, scale,
                              zs[:n + 1] if module.integral else None)
    n_ok = n + 1 if n == steps else n
    info = {"steps_run": n} if n < steps else {}
    info.update({"reference": case, "final_theta_ref": float(ref(steps * Ts)),
                 "final_abs_error": float(abs(e[-1]))})
    if module.integral:
        info["final_integrator"] = (float(zs[n - 1] * 2.0 ** -plan.inputs[-1].frac_bits)
                                    if n else 0.0)
    return SilResult(case=case, steps=steps, t=t, x=X, u_words=UW, x_words=XW, x_float=fl.x,
                     mismatches=mism, max_du_lsb=float(np.max(du, initial=0.0) / fu),
                     max_du_v=float(np.max(du, initial=0.0)), du_bound=plan.du_bound,
                     max_dtheta=float(np.max(np.abs(X[:n_ok, 0] - fl.x[:n_ok, 0]))),
                     theta_tol=THETA_TOL_REL * scale if theta_tol is None else theta_tol,
                     wall_s=wall, plant="compiled" if plant == "compiled" else "python-rk4",
                     module=plan.name, verdict=verdict, info=info)


def _judge_tracking(module: LoadedModule, case: str, X: np.ndarray, U: np.ndarray,
                    u_max: float, R: np.ndarray, scale: float,
                    zs: list | None) -> Verdict:
    """The verdict of a tracking run (or of a module with integral action regulating):
    ``zs`` the integrator's words at the samples (integral action), else None."""
    plan = module.module.plan
    tracking = case in REFERENCE_CASES
    z = (None if zs is None else
         np.asarray(zs, dtype=float) * 2.0 ** -plan.inputs[-1].frac_bits)
    return judge_module_run(module.module, case, X, U, u_max,
                            reference=R if tracking else None,
                            scale=scale if tracking else None, z=z)


def _run_c_loop(module: LoadedModule, d: Designed, case: str, plant: str, steps: int,
                progress: Callable[[int, int], None] | None
                ) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray, int], float]:
    """``((X, XW, UW, samples run), loop wall time)`` of the C controller in closed loop:
    the whole loop compiled, or the Python RK4 plant (the linear plant for lm-lf)
    around the loaded module."""
    cfg = d.cfg
    if plant == "compiled":
        loop = CompiledLoop(module.manifest_dir, plant_module_dir(cfg))
        t0 = time.perf_counter()
        X, _, XW, UW, n_run = loop.run(steps, cfg.simulation.x0)
        return (X, XW.astype(np.int64), UW.astype(np.int64), n_run), time.perf_counter() - t0
    Ts = cfg.control.sample_time
    n_sub = rk4_substeps(Ts)
    h = Ts / n_sub
    if case == "lm-lf":
        V1 = d.model.vertices.reshape((-1,) + d.model.vertices.shape[-2:])[0]
        f = plant_function(cfg.servo, V1[:, :3], V1[:, 3:])
    else:
        f = plant_function(cfg.servo)
    plan = module.module.plan
    t0 = time.perf_counter()
    run = closed_loop(module.stepper(), lambda x, u: rk4(f, *x, u, h, n_sub),
                      bitexact.scalar_quantizer(plan), cfg.simulation.x0, steps,
                      2.0 ** -plan.output.frac_bits, progress=progress)
    return (run.x, run.x_words, run.u_words, run.samples), time.perf_counter() - t0


@dataclass
class SweepResult:
    """A sweep's report (:func:`run_sweep`): the same, field for field, whichever
    backend and however many workers ran it, except ``wall_s``, ``backend`` and
    ``workers``, which say how it ran.

    Attributes
    ----------
    runs : int
        Runs reported: all of them, or after an interrupt the runs 0 … runs − 1 that
        had finished (``requested`` were asked for, ``interrupted`` is true).
    worst_dtheta, worst_du_v : float
        Max over the runs whose two loops finished of max_t |θ_C − θ_host| and of
        max_t |u_C − u_host| (``run_dtheta``, ``run_du_v`` per run, NaN where a loop
        stopped at a non-finite state).
    mismatches : int
        C output words that differ from the bit-exact model, all runs
        (``run_mismatches`` per run).
    factors : ndarray (runs, 2)
        Friction and inertia factors (:func:`tpgen.verify.sweep.perturbation`).
    failures : list of (run, reason)
        The runs that did not converge (the reason: the run's verdict).
    verdicts : dict
        How many runs got each verdict (:data:`tpgen.verify.verdict.VERDICTS`).
    """

    runs: int
    duration: float
    seed: int
    worst_dtheta: float          # max over runs of max_t |θ_C − θ_host|
    worst_du_v: float            # max over runs of max_t |u_C − u_host|
    mismatches: int              # C vs bit-exact, all runs
    converged: int
    all_converged: bool
    wall_s: float
    factors: np.ndarray          # (runs, 2): friction and inertia factors
    final_theta: np.ndarray
    failures: list = field(default_factory=list)   # (run, reason) of the runs that did not
    run_dtheta: np.ndarray | None = None
    run_du_v: np.ndarray | None = None
    run_mismatches: np.ndarray | None = None
    requested: int | None = None
    interrupted: bool = False
    backend: str = "serial"
    workers: int = 1
    verdicts: dict = field(default_factory=dict)

    def summary(self) -> dict:
        return {"runs": self.runs, "duration": self.duration, "seed": self.seed,
                "worst_abs_dtheta": self.worst_dtheta, "worst_abs_du_v": self.worst_du_v,
                "mismatches": self.mismatches, "converged": self.converged,
                "all_converged": self.all_converged, "verdicts": dict(self.verdicts),
                "wall_s": self.wall_s,
                "worst_final_abs_theta": float(np.max(np.abs(self.final_theta),
                                                      initial=0.0)),
                "friction_factor_range": list(FRICTION_RANGE),
                "inertia_factor_range": list(INERTIA_RANGE),
                "first_failure": None if not self.failures else {
                    "run": self.failures[0][0],
                    "friction_factor": float(self.factors[self.failures[0][0], 0]),
                    "inertia_factor": float(self.factors[self.failures[0][0], 1]),
                    "reason": self.failures[0][1]},
                "requested_runs": self.runs if self.requested is None else self.requested,
                "interrupted": self.interrupted, "backend": self.backend,
                "workers": self.workers}


def run_sweep(module_dir: str | os.PathLike[str], runs: int, *, duration: float = 1.0,
              seed: int = 0, jobs: int | None = None, scheduler: str | None = None,
              progress: Callable[[int, int], None] | None = None) -> SweepResult:
    """N closed loops of the C controller on perturbed compiled plants.

    Run i draws a friction factor in [0.7, 1.3] (applied to Fc, Fs and Fv together, so
    Fs ≥ Fc holds) and an inertia factor in [0.8, 1.2] (applied to J) from a generator
    seeded by (seed, i) alone (:func:`tpgen.verify.sweep.perturbation`). Each run closes
    the loop twice on the same perturbed plant — the fixed-point C module and the
    double-precision host build of the same controller (``--target host``) — and checks
    the C outputs against the bit-exact model.

    A run *converged* by :func:`tpgen.verify.verdict.judge` on its C loop: θ inside its
    band over the tail window, no limit cycle, the command not held at the limit (the
    certificate is not checked: it is about the nominal plant, not the perturbed ones).

    Parameters
    ----------
    module_dir : path
        An emitted dsp module.
    runs : int
    duration : float
        Plant time of each run [s].
    seed : int
    jobs : int, optional
        Worker processes; default every core (a sweep of under 5·10⁶ loop samples in
        all runs in this process). 1 runs in this process.
    scheduler : str, optional
        A Dask scheduler's address: the runs go to its workers (``tpgen[dask]``).
    progress : callable, optional
        ``progress(runs done, runs)``.

    Returns
    -------
    SweepResult
        The same for any ``jobs`` and on a cluster (run i depends on (seed, i) only;
        the runs are reassembled in index order), but for ``wall_s``, ``backend`` and
        ``workers``.

    Raises
    ------
    KeyboardInterrupt
        Ctrl-C (or a subclass: the CLI's SIGTERM/SIGHUP), re-raised once the workers
        are stopped, with the report of the runs finished so far as its ``sweep``
        attribute (a SweepResult with ``interrupted`` true).
    InputError
        A bad module; ``--jobs`` below 1; ``--scheduler``: no dask.distributed, a
        scheduler that cannot be reached.
    """
    if jobs is not None and jobs < 1:
        raise InputError("--jobs", f"must be an integer >= 1, got {jobs!r}")
    spec, loops = _sweep_setup(module_dir, duration, seed)
    t0 = time.perf_counter()
    ex = execute(spec, runs, jobs=jobs, scheduler=scheduler, loops=loops,
                 progress=progress)
    wall = time.perf_counter() - t0
    res = _sweep_result(ex, runs, duration, seed, wall)
    if ex.interrupt is not None:
        ex.interrupt.sweep = res
        raise ex.interrupt
    return res


def sweep_spec(module_dir: str | os.PathLike[str], *, duration: float = 1.0,
               seed: int = 0) -> SweepSpec:
    """The :class:`~tpgen.verify.sweep.SweepSpec` of a sweep of an emitted dsp module:
    the module, its host (double) build and the plant (both emitted into the build
    cache when missing), with the extensions built."""
    return _sweep_setup(module_dir, duration, seed)[0]


def _sweep_setup(module_dir: str | os.PathLike[str], duration: float,
                 seed: int) -> tuple[SweepSpec, tuple]:
    m = Module.from_dir(module_dir, target="dsp")
    mdir = m.dir
    d = m.designed()
    cfg = d.cfg
    hdir = cache_dir() / "variants" / f"{cfg.name}-host-{m.files[m.c_file.name][:16]}"
    sha = cfg.sha256()
    hdir = cached_module(hdir, "host",                # the same plan, in double precision
                         lambda out: emit_servo(d, "host", out, force=True, plan=m.plan),
                         accept=lambda h: h.raw.get("model_sha256") == sha).dir
    pdir = plant_module_dir(cfg)
    dirs = (str(mdir), str(hdir), str(pdir))
    steps = int(round(duration / cfg.control.sample_time))
    spec = SweepSpec(dirs=dirs, manifests=tuple(manifest_sha(p) for p in dirs),
                     seed=seed, steps=steps, x0=tuple(float(v) for v in cfg.simulation.x0),
                     u_max=float(cfg.control.u_max),
                     t_end=steps * cfg.control.sample_time,
                     base=tuple((k, float(v)) for k, v in plant_params(cfg).items()))
    # built (or verified) here, once, before any worker loads them from the cache
    return spec, (CompiledLoop(mdir, pdir), CompiledLoop(hdir, pdir), m.plan)


def _sweep_result(ex: Execution, runs: int, duration: float, seed: int,
                  wall: float) -> SweepResult:
    """The report of the chunks (a prefix of the runs, in index order)."""
    ch = ex.chunks

    def cat(name, shape=(0,), dtype=float):
        parts = [getattr(c, name) for c in ch]
        return np.concatenate(parts) if parts else np.empty(shape, dtype=dtype)
    factors = cat("factors", (0, 2))
    dth, du = cat("dtheta"), cat("du_v")
    mism = cat("mismatches", dtype=np.int64)
    reasons = [r for c in ch for r in c.reasons]
    counts: dict = {}
    for v in (v for c in ch for v in c.verdicts):
        counts[v] = counts.get(v, 0) + 1
    ok = ~np.isnan(dth)
    failures = [(i, r) for i, r in enumerate(reasons) if r is not None]
    n = len(reasons)
    return SweepResult(runs=n, duration=duration, seed=seed,
                       worst_dtheta=float(np.max(dth[ok], initial=0.0)),
                       worst_du_v=float(np.max(du[ok], initial=0.0)),
                       mismatches=int(np.sum(mism)), converged=n - len(failures),
                       all_converged=not failures and n == runs, wall_s=wall,
                       factors=factors, final_theta=cat("final_theta"), failures=failures,
                       run_dtheta=dth, run_du_v=du, run_mismatches=mism, requested=runs,
                       interrupted=ex.interrupt is not None, backend=ex.backend,
                       workers=ex.workers, verdicts=dict(sorted(counts.items())))
