"""Fixed-point plan stage: every format, shift and constant of the generated controller.

This is the only place where fixed-point decisions are made. The templates
(:mod:`tpgen.codegen.emit`) and the bit-exact model (:mod:`tpgen.codegen.bitexact`) both read the
:class:`FixedPointPlan`, so they cannot drift apart.

Arithmetic (CMSIS-DSP / TI IQmath conventions: int32 storage, int64 accumulation, one
rounding shift, then saturation). With R vertices, gains K_r and weights w_r:

.. math::

    u = -\\sum_r w_r K_r x = \\sum_j \\Big(G_j + \\sum_{r<R} w_r E_{rj}\\Big) x_j,\\qquad
    G = -K_R,\\; E_r = -(K_r - K_R),\\; w_R = 1 - \\sum_{r<R} w_r

so the weights sum to one exactly (the last is ONE minus the others, implicitly), and
the gains are blended first: one product per vertex and state, then one per state.
With input j in Q(f_j) saturated to ±2^30 LSB (31-bit words), gains G_j in Q(F − f_j)
and E_rj in Q(F + 2 − f_j), weights in Q30 (ONE = 2^30):

1. ``K_j = G_j + Σ_r ((w_r · E_rj + RND32) >> 32)``       (SMMLAR; Q(F − f_j), int32)
2. ``acc = Σ_j K_j x_j``                                  (int64 acc, Q(F))
3. ``u = sat((acc + RND32) >> 32, ±U)``                   (Q(F − 32), U = u_max)

RND32 = 2^31 for ``rounding = "nearest"`` (round half up: the C code adds bit 31 of the
low word to the high word) and 0 for ``"floor"``. The interval proof (:func:`prove`)
bounds every partial sum of step 1 inside int32 and the accumulator inside int64 over
every input word, so no intermediate can overflow for *any* int32 input.

Integral action (:class:`tpgen.codegen.plan.IntegralFormat`): the law's inputs are
(e, ω, i, z) with e = sat31(θ) − sat31(θ_ref) in its own format — θ's fractional bits in
a full int32 word, ±(2^31 − 1) LSB, which holds the difference of every two θ words —
so e never clips, and the proof and ``du_bound`` run over e's word
(:attr:`tpgen.codegen.plan.FixedPointPlan.law_inputs`; x[] and r[] keep θ's format).
``<name>_bumpless`` solves acc0 + K_z z = u · 2^32 + (2^31 − RND32) for z, rounded:
the next step gives u exactly wherever that z is in z's range
(:func:`tpgen.codegen.bitexact.bumpless` has the interval argument).

The weight table (:mod:`tpgen.codegen.lut` chooses the layout against the budget
``weight_tol``; :class:`tpgen.codegen.plan.WeightTable` gives the lookup) is addressed
by a count of leading zeros: no segment choice, no search, one multiply for the
position. Its cells, the gains and the position constants share one constant block
(``<name>_k``), read through one base register.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable, Sequence

import numpy as np
from numpy.typing import ArrayLike

from ..errors import FixedPointError
from . import lut as layout_search
from ..model.servo import SCHED, STATE_NAMES, STATE_UNITS, current_bound
from ..control.design import Designed, TPController
from ..control.simulate import SimResult, sampled_runs
from ..model.config import Config
from ..tp.transform import TPModel
from .bitexact import table_weights
from .plan import (Bounds, FixedPointPlan, InputFormat, IntegralFormat, OutputFormat,
                   TableSide, WeightTable, canonical, round_up)

__all__ = ["FixedPointPlan", "make_plan", "default_ranges", "range_warnings",
           "integral_range", "prove", "weight_errors", "weight_error_profile",
           "INTEGRAL_NAME", "INTEGRAL_UNIT", "WEIGHT_FRAC", "INPUT_WORD_BITS",
           "LUT_MAX_BYTES", "WEIGHT_TOL", "MAX_WEIGHT_TOL"]

WEIGHT_FRAC = 30             # weights in Q30, ONE = 2^30
INPUT_WORD_BITS = 31         # inputs saturate to ±2^30 LSB: one guard bit
INTEGRAL_NAME = "integral"   # the integrator's signal (integral action)
INTEGRAL_UNIT = "rad s"
LUT_MAX_BYTES = 4096         # the rows of a model's weight tables (shared by its parameters)
WEIGHT_TOL = 1e-3            # default budget of max |w_table − w_TP| ([fixedpoint] weight_tol)
MAX_WEIGHT_TOL = 0.1         # the loosest budget accepted
PACKED_SLOPE_FRAC = 15       # packed16 rows: the slope D = β · 2^15 in the low 16 bits
MIN_GAIN_BITS = 16           # the gains of a state keep more than this many bits
I64_MAX = (1 << 63) - 1
I32_MAX = (1 << 31) - 1
I32_MIN = -(1 << 31)


def _frac_for(bound: float, key: str) -> int:
    """Largest f with bound · 2^f ≤ 2^30 (31-bit word, one guard bit)."""
    if not (bound > 0 and math.isfinite(bound)):
        raise FixedPointError(key, f"range bound {bound!r} must be finite and > 0")
    f = math.floor(30 - math.log2(bound))
    while bound * 2.0 ** f > 2 ** 30:
        f -= 1
    while bound * 2.0 ** (f + 1) <= 2 ** 30:
        f += 1
    if f < 0:
        raise FixedPointError(key, f"range ±{bound:g} needs more than 31 integer bits: "
                              "it would overflow an int32 word")
    if f > 60:
        raise FixedPointError(key, f"range ±{bound:g} is too small to scale into an int32 "
                              "word (more than 60 fractional bits)")
    return f


def default_ranges(cfg: Config, sims: Sequence[SimResult] | None = None) -> dict:
    """Default declared ranges derived from the model.

    ``sims`` are runs of the published closed-loop cases (:func:`tpgen.pipeline.plan_servo`
    passes the sampled loops, every sample recorded); without them the model-only bounds.

    * theta:   ±2 × the largest |θ| of the published closed-loop cases (≥ 2·|x0_θ|);
    * omega:   the TP velocity domain, widened to 2 × the largest simulated |ω|;
    * current: ±1.25 × max(stall current u_max/Ra, 2 × the largest simulated |i|)
      (:func:`tpgen.model.servo.current_bound`).
    """
    m = cfg.servo.motor
    th = 2.0 * abs(cfg.simulation.x0[0])
    om = max(abs(cfg.tp.domain[0]), abs(cfg.tp.domain[1]))
    cu = 0.0                                 # the largest simulated |i| x 2
    for s in sims or ():
        th = max(th, 2.0 * float(np.max(np.abs(s.x[:, 0]))))
        om = max(om, 2.0 * float(np.max(np.abs(s.x[:, 1]))))
        cu = max(cu, 2.0 * float(np.max(np.abs(s.x[:, 2]))))
    cu = current_bound(m, cfg.control.u_max, cu)
    return {"theta": [-th, th], "omega": [-om, om], "current": [-cu, cu]}


def range_warnings(cfg: Config, plan: FixedPointPlan) -> list[str]:
    """Warn that the θ range was derived, not declared (``tpgen emit``).

    Without ``[fixedpoint] theta`` the plan takes ±2 × the largest |θ| of the simulated
    cases (:func:`default_ranges`), which start at ``simulation.x0`` (−0.1 rad by
    default, so ±0.2 rad, held by a word of ±0.25 rad): the travel of the simulated
    cases, not of the axis. A position (or with integral action a position error)
    beyond the word's range saturates the controller's input: it acts as if the axis
    stood at the end of the range.

    Returns
    -------
    list of str
        One warning naming ``[fixedpoint] theta`` and where its range came from, or
        none when the config declares it.
    """
    if "theta" in cfg.fixedpoint.ranges:
        return []
    th = plan.inputs[0]
    cases = "nm-tp, nm-lf, lm-lf" + (", step and ramp" if plan.integral is not None else "")
    x0 = ", ".join(f"{v:g}" for v in cfg.simulation.x0)
    return [f"[fixedpoint] theta is not set: the controller reads theta within "
            f"[{th.min:.4g}, {th.max:.4g}] rad, a range derived from the simulated cases "
            f"({cases}, from simulation.x0 = [{x0}]): +-2 x their largest |theta| = "
            f"+-{th.declared_max:.4g} rad; beyond it the input saturates and the "
            f"controller acts as if the axis stood at the end of the range. Declare "
            f"[fixedpoint] theta = [min, max] covering the travel of your axis"]


def _q(v: float, f: int) -> int:
    return int(np.floor(v * 2.0 ** f + 0.5))


def plan_servo(d: Designed) -> FixedPointPlan:
    """The fixed-point plan of a designed servo (:class:`tpgen.control.design.Designed`), with
    default ranges from the published cases simulated.

    The ranges a config does not declare come from the three closed-loop cases (with
    integral action also the step and ramp cases, whose travel θ must cover) run as
    the sampled loop (zero-order hold at the controller's sample time, fixed-step RK4
    between samples, every sample recorded): the loop the C code runs. Its cost is fixed
    by the number of samples, whatever the friction: the continuous-control LSODA run
    chatters at ω = 0 with an exact sign and takes minutes. The runs come from
    :func:`tpgen.control.simulate.sampled_runs`: simulated once per design, shared with
    the quality checks.
    """
    sims = []
    cases = ("lm-lf", "nm-lf", "nm-tp") + (("step", "ramp") if d.ctrl.integral else ())
    if any(n not in d.cfg.fixedpoint.ranges for n in STATE_NAMES):
        sims = sampled_runs(d, cases)
    return make_plan(d.cfg, d.model, d.ctrl, default_ranges(d.cfg, sims))


def make_plan(cfg: Config, model: TPModel, ctrl: TPController,
              ranges: dict | None = None) -> FixedPointPlan:
    """Decide every format of the controller for a designed servo.

    Parameters
    ----------
    cfg : Config
    model : TPModel (scheduled as :data:`tpgen.model.servo.SCHED`: one parameter, ω = state 1)
    ctrl : TPController
    ranges : dict, optional
        state name → (min, max); missing states take :func:`default_ranges` (which the
        caller computes from simulations; without them the model-only defaults).

    Raises
    ------
    FixedPointError
        A range cannot be represented, or no accumulator format passes the proof.
    """
    if model.n_params != len(SCHED):
        raise FixedPointError("tp", "the servo is scheduled by one parameter (ω)")
    R = int(np.prod(model.vertices.shape[:-2]))
    K = ctrl.gains.reshape(R, -1, ctrl.gains.shape[-1])
    if K.shape[1] != 1:
        raise FixedPointError("control", "the DSP target supports a single input")
    rng = default_ranges(cfg)
    rng.update({k: list(v) for k, v in (ranges or {}).items()})
    rng.update({k: list(v) for k, v in cfg.fixedpoint.ranges.items()})
    names, units = list(STATE_NAMES), list(STATE_UNITS)
    if ctrl.integral:
        names.append(INTEGRAL_NAME)
        units.append(INTEGRAL_UNIT)
        if INTEGRAL_NAME not in rng:
            rng[INTEGRAL_NAME] = integral_range(K[:, 0, -1], cfg.control.u_max)
    signals = [{"name": n, "unit": u, "range": rng[n],
                "declared": n in cfg.fixedpoint.ranges}
               for n, u in zip(names, units)]
    return plan_controller(cfg.name, model, K[:, 0, :], sched=list(SCHED), signals=signals,
                           u_max=cfg.control.u_max, sample_time=cfg.control.sample_time,
                           rounding=cfg.fixedpoint.rounding, overflow=cfg.fixedpoint.overflow,
                           integral_of=0 if ctrl.integral else None,
                           weight_tol=cfg.fixedpoint.weight_tol)


def integral_range(kz: ArrayLike, u_max: float) -> list[float]:
    """The default range of the integrator z: ±1.5 u_max / min_r |K_r,z| — beyond it the
    integral term alone saturates u at every vertex, so a larger z is never needed."""
    kz = np.abs(np.asarray(kz, dtype=float))
    if not np.all(kz > 0):
        raise FixedPointError("control", "a vertex gain of the integrator is zero: the "
                              "integral action is not used there")
    z = 1.5 * u_max / float(np.min(kz))
    return [-z, z]


def _integral_law(inputs, integral_of, sched, sample_time, rnd32, key):
    """(the integrator's format or None, the law's input formats): with integral action
    the law sees the error e in its own format in place of the state it integrates."""
    if integral_of is None:
        return None, inputs
    if integral_of in sched:
        raise FixedPointError(f"{key}.{inputs[integral_of].name}", "the state whose "
                              "error is integrated cannot schedule the weights (the "
                              "law sees the error, not the state)")
    integral = _integral_format(inputs, integral_of, sample_time, rnd32, key)
    return integral, inputs[:integral_of] + (integral.error,) + inputs[integral_of + 1:]


def plan_controller(name: str, model: TPModel, K: ArrayLike, *, sched: Sequence[int],
                    signals: Sequence[dict], u_max: float, sample_time: float,
                    rounding: str = "nearest", overflow: str = "saturate",
                    key: str = "fixedpoint", integral_of: int | None = None,
                    weight_tol: float = WEIGHT_TOL) -> FixedPointPlan:
    """The fixed-point plan of any single-input TP state feedback.

    Parameters
    ----------
    name : str
        C prefix of the generated module.
    model : TPModel
        N scheduling parameters; vertex r (C order over the vertex grid) has gain K[r].
    K : array (R, nx)
        Vertex gains, u = −Σ_r w_r(p) K_r x.
    sched : list of int
        For each TP parameter, the index of the state that schedules it.
    signals : list of dict
        Per state ``{"name", "unit", "range": (min, max)}``; the range must contain 0.
        ``"declared": False`` marks a range derived rather than written (errors then
        say how to declare it).
    u_max : float
        Output saturation.
    key : str
        Prefix of the keys named in errors (``fixedpoint.<state>``).
    integral_of : int, optional
        Integral action: the last signal is the integrator z of the tracking error of
        measured state ``integral_of`` (:class:`tpgen.codegen.plan.IntegralFormat`).
    weight_tol : float
        The weight tables' error budget: the smallest table whose max weight error,
        measured bit-exactly, is at most this (in (0, 0.1]).

    Notes
    -----
    With N > 1 each parameter has its own table (the same mechanism, per dimension);
    the weight of vertex (i_1, …, i_N) is the product ∏_n w_{n,i_n}, formed in Q30 as
    ``(hi32r(w_a w_b)) << 2`` per factor, and the last vertex's weight is ONE minus the
    others, so the weights still sum to one exactly.
    """
    if model.hull == "orthonormal":
        raise FixedPointError("tp.hull", "the fixed-point controller needs convex weights "
                              "(snnn, cno, ino or rno), not the orthonormal HOSVD basis")
    K = np.asarray(K, dtype=float)
    R, nx = K.shape
    dims = tuple(int(n) for n in model.vertices.shape[:-2])
    if int(np.prod(dims)) != R or len(sched) != model.n_params or len(signals) != nx:
        raise ValueError("K, sched and signals do not match the TP model")
    if not (isinstance(weight_tol, (int, float)) and 0 < weight_tol <= MAX_WEIGHT_TOL):
        raise FixedPointError(f"{key}.weight_tol", f"must be a number in (0, "
                              f"{MAX_WEIGHT_TOL:g}], got {weight_tol!r}")
    inputs = _input_formats(signals, key)
    rnd32 = 1 << 31 if rounding == "nearest" else 0
    integral, law_in = _integral_law(inputs, integral_of, sched, sample_time, rnd32, key)
    fields = dict(name=name, nx=nx, n_vertices=R, sched=tuple(int(j) for j in sched),
                  dims=dims, rounding=rounding, overflow=overflow,
                  sample_time=float(sample_time), inputs=inputs, rnd32=rnd32,
                  u_max=float(u_max), weight_tol=float(weight_tol),
                  vertex_index=tuple(tuple(int(i) for i in ix) for ix in np.ndindex(*dims)),
                  float_gains=tuple(tuple(canonical(v) for v in row) for row in K),
                  integral=integral)
    # the formats first, with weights of at most ONE (what a range or a gain cannot
    # hold is the first thing to fix), then the tables and the formats they allow
    cand, _ = _accumulator_format(K, inputs, u_max, rnd32, key, dict(
        fields, luts=tuple(WeightTable(suffix="") for _ in sched)))
    _check_gain_bits(K, inputs, cand.acc_frac, key,
                     _binding(K, law_in, u_max, rnd32, cand.acc_frac + 1), signals)
    luts = _weight_tables(model, inputs, sched, dims, rnd32, float(weight_tol), key)
    cand, bounds = _accumulator_format(K, inputs, u_max, rnd32, key, dict(fields, luts=luts))
    _check_gain_bits(K, inputs, cand.acc_frac, key,
                     _binding(K, law_in, u_max, rnd32, cand.acc_frac + 1), signals)
    plan = _constant_block(dataclasses.replace(cand, bounds=bounds))
    # rounded up to 6 significant digits: still a bound, and the same on every BLAS
    # kernel (its last digits move by ~1e-11 relative with the design's)
    return dataclasses.replace(plan, du_bound=round_up(_du_bound(plan, K, model), 6))


def _input_formats(signals: Sequence[dict], key: str) -> tuple[InputFormat, ...]:
    """Per state, the Q format that holds its declared range in a 31-bit word."""
    inputs = []
    for sig in signals:
        lo, hi = sig["range"]
        k = f"{key}.{sig['name']}"
        if not lo <= 0.0 <= hi:
            raise FixedPointError(k, f"range [{lo}, {hi}] must contain 0")
        f = _frac_for(max(abs(lo), abs(hi)), k)
        lsb = 2.0 ** -f
        inputs.append(InputFormat(name=sig["name"], unit=sig["unit"], frac_bits=f,
                                  word_bits=INPUT_WORD_BITS, min=-(2 ** 30) * lsb,
                                  max=(2 ** 30 - 1) * lsb, declared_min=lo, declared_max=hi,
                                  sat_min=-(2 ** 30), sat_max=2 ** 30 - 1))
    return tuple(inputs)


def _integral_format(inputs: Sequence[InputFormat], error_of: int, sample_time: float,
                     rnd32: int, key: str) -> IntegralFormat:
    """The tracking error's format and the integrator's update.

    e = sat31(x) − sat31(r) keeps the state's fractional bits in a 32-bit word: both
    words lie in [−2^30, 2^30 − 1], so e in [−(2^31 − 1), 2^31 − 1] exactly (it never
    clips, whatever the words). z += Ts·e as one multiply and one rounding shift:
    dz_mul · 2^−s = Ts · 2^(f_z − f_e) with dz_mul in [2^30, 2^31). The bumpless
    transfer's constants: the accumulator target's offset 2^31 − RND32 and the limit
    2^30 on |u − hi(acc0)| (:class:`tpgen.codegen.plan.IntegralFormat`)."""
    x = inputs[error_of]
    lsb = 2.0 ** -x.frac_bits
    e_max = (x.sat_max - x.sat_min)                  # 2^31 − 1
    error = InputFormat(name=f"{x.name}_error", unit=x.unit, frac_bits=x.frac_bits,
                        word_bits=32, min=-e_max * lsb, max=e_max * lsb,
                        declared_min=x.declared_min - x.declared_max,
                        declared_max=x.declared_max - x.declared_min,
                        sat_min=-e_max, sat_max=e_max)
    scale = sample_time * 2.0 ** (inputs[-1].frac_bits - x.frac_bits)
    s = 30 - math.floor(math.log2(scale))
    while round(scale * 2.0 ** s) >= 2 ** 31:
        s -= 1
    while round(scale * 2.0 ** s) < 2 ** 30:
        s += 1
    if s > 62:
        raise FixedPointError(f"{key}.{inputs[-1].name}", f"range too wide: a sample of "
                              f"the largest {x.name} error moves the "
                              "integrator by less than one LSB")
    if s < 1:
        raise FixedPointError(f"{key}.{inputs[-1].name}", f"range too narrow: one LSB of "
                              f"the {x.name} error moves the integrator by "
                              "more than 2^30 LSB per sample")
    return IntegralFormat(error_of=error_of, dz_mul=int(round(scale * 2.0 ** s)), dz_shift=s,
                          dz_rnd=(1 << (s - 1)) if rnd32 else 0, error=error,
                          bump_center=(1 << 31) - rnd32, bump_limit=1 << 30)


def _weight_tables(model: TPModel, inputs: Sequence[InputFormat], sched: Sequence[int],
                   dims: Sequence[int], rnd32: int, weight_tol: float,
                   key: str) -> tuple[WeightTable, ...]:
    """One weight table per TP parameter (a constant one for a single weight)."""
    n_dims = model.n_params
    luts = []
    for n, j in enumerate(sched):
        suffix = "" if n_dims == 1 else f"_d{n}"
        if dims[n] > 1:
            luts.append(_plan_lut(model, inputs[j], dims[n], rnd32=rnd32, dim=n,
                                  max_bytes=LUT_MAX_BYTES // n_dims, weight_tol=weight_tol,
                                  key=key, suffix=suffix))
        else:
            luts.append(WeightTable(suffix=suffix))
    return tuple(luts)


def _accumulator_format(K: np.ndarray, inputs: Sequence[InputFormat], u_max: float,
                        rnd32: int, key: str, fields: dict) -> tuple[FixedPointPlan, Bounds]:
    """The finest accumulator format F whose gains fit int32 and whose every
    intermediate :func:`prove` keeps inside int32/int64: the plan (without bounds) and
    its bounds."""
    R, nx = K.shape
    fx = [i.frac_bits for i in inputs]
    KR = K[-1]
    Dr = K[:-1] - KR
    for F in range(100, -1, -1):
        fu = F - 32
        if fu < 0 or u_max * 2.0 ** fu > I32_MAX:
            continue
        G = tuple(_q(-KR[j], F - fx[j]) for j in range(nx))
        E = tuple(tuple(_q(-Dr[r, j], F + 2 - fx[j]) for j in range(nx))
                  for r in range(R - 1))
        if any(abs(v) > I32_MAX for v in G) or any(abs(v) > I32_MAX for row in E for v in row):
            continue
        blend = tuple(tuple(r for r in range(R - 1) if E[r][j]) for j in range(nx))
        Uq = int(math.floor(u_max * 2.0 ** fu))
        cand = FixedPointPlan(
            **fields, acc_frac=F, G=G, E=E,
            output=OutputFormat(name="u", unit="V", frac_bits=fu, word_bits=32,
                                min=-Uq * 2.0 ** -fu, max=Uq * 2.0 ** -fu, sat_q=Uq),
            law_terms=tuple(j for j in range(nx) if G[j] or blend[j]), blend=blend,
            gain_frac=tuple(F - f for f in fx), diff_frac=tuple(F + 2 - f for f in fx))
        try:
            return cand, prove(cand)
        except OverflowError:
            continue
    raise FixedPointError(key, "no accumulator format keeps every intermediate"
                          " inside int64 for the declared ranges")


def _binding(K: np.ndarray, inputs: Sequence[InputFormat], u_max: float, rnd32: int,
             F: int) -> tuple[int | None, str]:
    """What stops the accumulator format at Q(F) (one finer than the plan's): the state
    whose term overflows (its index, a description), or (None, the output's reason)."""
    fx = [i.frac_bits for i in inputs]
    X = [max(-i.sat_min, i.sat_max) for i in inputs]
    if u_max * 2.0 ** (F - 32) > I32_MAX:
        return None, f"the output u (±{u_max:g} V) filling its int32 word"
    KR, Dr = K[-1], K[:-1] - K[-1]
    lim = I64_MAX - rnd32 - (1 << 31)
    terms = []                               # (size relative to its limit, state)
    for j in range(len(inputs)):
        terms.append((abs(KR[j]) * 2.0 ** (F - fx[j]) / I32_MAX, j))
        if len(Dr):
            terms.append((float(np.max(np.abs(Dr[:, j]))) * 2.0 ** (F + 2 - fx[j]) / I32_MAX,
                          j))
        # the state's share of the u accumulator, whose sum must stay below int64
        terms.append((float(np.max(np.abs(K[:, j]))) * 2.0 ** (F - fx[j]) * X[j] / lim, j))
    _, j = max(terms)
    gain = float(np.max(np.abs(K[:, j])))
    rng = max(abs(inputs[j].declared_min), abs(inputs[j].declared_max))
    return j, (f"state {inputs[j].name} (|gain| up to {gain:.4g} V per {inputs[j].unit} "
               f"over ±{rng:.4g} {inputs[j].unit}: {gain * rng:.4g} V)")


def _check_gain_bits(K: np.ndarray, inputs: Sequence[InputFormat], acc_frac: int,
                     key: str, binding: tuple[int | None, str],
                     signals: Sequence[dict]) -> None:
    """Precision: the gains of every state keep MIN_GAIN_BITS significant bits in the
    gain format Q(F − f_j). The differences E_r are held 4× finer (Q(F + 2 − f_j)), so
    a small difference between vertices loses nothing the blended gain needs.

    A refusal names what sets F (``binding``, :func:`_binding`) — the state whose
    gain × range fills the accumulator, or the output — and the changes that fix it."""
    for j, inp in enumerate(inputs):
        top = int(np.max(np.abs(np.rint(K[:, j] * 2.0 ** (acc_frac - inp.frac_bits)))))
        if top == 0 or top >= 2 ** MIN_GAIN_BITS:
            continue
        b, why = binding
        head = (f"the gains of state {inp.name} keep only {top.bit_length()} bits "
                f"(< {MIN_GAIN_BITS + 1}): the accumulator format Q{acc_frac} is set by ")
        if b is None or b == j:
            raise FixedPointError(f"{key}.{inp.name}", head + why + "; use a wider range "
                                  f"of {inp.name} or lower gains (slower poles)")
        other = signals[b]["name"]
        derived = ("" if signals[b].get("declared", True) else
                   f" (the range ±{max(abs(v) for v in signals[b]['range']):.4g} was derived "
                   f"from the simulated cases: declare {key}.{other} = [min, max])")
        raise FixedPointError(f"{key}.{other}", head + why + f"; narrow {key}.{other}"
                              f"{derived}, lower the {other} gain (slower poles) or widen "
                              f"{key}.{inp.name}")


ROW_FORMATS = ("packed16", "wide32")      # tried in this order at equal bytes
ROW_WORDS = {"packed16": 1, "wide32": 2}  # words per weight and row


class _SteepCell(Exception):
    """A cell whose line's rise across it does not fit the row format's slope."""


def _plan_lut(model: TPModel, inp: InputFormat, R: int, *, rnd32: int, dim: int = 0,
              max_bytes: int = LUT_MAX_BYTES, weight_tol: float = WEIGHT_TOL,
              key: str = "fixedpoint", suffix: str = "") -> WeightTable:
    """The weight table of one scheduling state: the smallest (bytes, then error) of the
    layouts :func:`tpgen.codegen.lut.search` lists, in either row format, whose max
    weight error — quantised and measured bit-exactly against the TP model over the
    reachable words — is at most ``weight_tol``.

    Raises
    ------
    FixedPointError
        ``tp.points``: a weight rises by a whole ONE across one grid step (the grid is
        too coarse); ``<key>.weight_tol``: no table of at most ``max_bytes`` bytes
        reaches the budget.
    """
    cols = max(R - 1, 1)
    cands = []
    for L in layout_search.search(model.grid[dim], model.grid_weights[dim],
                                  (inp.min, inp.max), max_rows=max_bytes // (4 * cols)):
        for rank, fmt in enumerate(ROW_FORMATS):
            nbytes = 4 * ROW_WORDS[fmt] * cols * L.rows
            if nbytes <= max_bytes and L.error <= weight_tol:
                cands.append((nbytes, L.error, rank, L, fmt))
    cands.sort(key=lambda c: c[:3])
    best, steep = None, None
    for _, _, _, L, fmt in cands:
        try:
            lut = _quantised_table(model, inp, L, fmt, cols=cols, n_weights=R,
                                   rnd32=rnd32, dim=dim, weight_tol=weight_tol, suffix=suffix)
        except _SteepCell as exc:
            steep = steep or exc
            continue
        if lut.max_weight_error <= weight_tol:
            return lut
        if best is None or lut.max_weight_error < best.max_weight_error:
            best = lut
    if best is None and steep is not None:
        raise FixedPointError("tp.points", str(steep))
    got = "" if best is None else (f" (the closest: {best.max_weight_error:.3g} in "
                                   f"{best.bytes} bytes)")
    raise FixedPointError(f"{key}.weight_tol", f"no weight table of {inp.name} of at most "
                          f"{max_bytes} bytes keeps the max weight error within "
                          f"{weight_tol:g}{got}; raise {key}.weight_tol")


def _clz32(p: np.ndarray) -> np.ndarray:
    """Leading zeros of the 32-bit words p ≥ 1 (exact: p < 2^53)."""
    return 32 - np.frexp(np.asarray(p, dtype=np.float64))[1].astype(np.int64)


def _quantised_table(model: TPModel, inp: InputFormat, L: layout_search.LutLayout, fmt: str,
                     *, cols: int, n_weights: int, rnd32: int, dim: int, weight_tol: float,
                     suffix: str) -> WeightTable:
    """Layout L as words: the position constants (:func:`_position_format`), every
    side's cells with exact word ranges (:func:`_side_cells`), their lines refitted for
    the quantised slopes (:func:`_cell_lines`) as row words (:func:`_row_words`), then
    the bit-exact max error."""
    lsb = 2.0 ** -inp.frac_bits
    c_q = _q(L.anchor, inp.frac_bits)
    if L.folded:
        spans = [(1, max(inp.sat_max - c_q, c_q - inp.sat_min - 1))]
    else:
        spans = [(sg, am) for sg, am in ((1, inp.sat_max - c_q), (-1, c_q - inp.sat_min - 1))
                 if am >= 0]
    kp, M, C = _position_format(inp, L, spans)
    grid = np.asarray(model.grid[dim], dtype=float)
    sides, words, starts, ends, ftab, steps, knots_w = [], [], [], [], [], [], []
    for sign, a_max in spans:
        cells = _side_cells(a_max, M, C, kp, L.m)
        om_of, knots = _side_axis(sign, c_q * lsb, lsb, grid)

        def value(a, om_of=om_of):
            return _tp_weights(model, dim, cols, om_of(a))
        alpha, beta, qalpha, D, scale = _cell_lines(cells, lsb, knots, value, om_of, fmt,
                                                    inp)
        row = _row_words(cells, qalpha, D, scale, fmt, rnd32, cols, inp)
        # block order: idx ascending = from the far end (a_max) to a = 0
        sides.append(TableSide(sign=sign, a_max=int(a_max), idx_first=int(cells.idx[-1]),
                               idx_last=int(cells.idx[0]), first=len(words), offset=0))
        start_phys = (cells.P_l - C) * 2.0 ** 32 / M * lsb + (0.0 if sign > 0 else lsb)
        width_phys = cells.wp * 2.0 ** 32 / M * lsb
        for c in range(len(cells.P_l) - 1, -1, -1):
            words.append(tuple(int(v) for v in row[c]))
            starts.append(int(cells.a_lo[c]))
            ends.append(int(cells.a_hi[c]))
            # the host's lines canonical (BLAS-independent bytes); the start and the
            # width come from integer words and are exact
            ftab.append((float(start_phys[c]), float(1.0 / width_phys[c]))
                        + tuple(v for i in range(cols)
                                for v in (canonical(alpha[c, i]), canonical(beta[c, i]))))
        steps.append(float(np.max(np.abs(D))) / scale)
        knots_w.append(om_of(np.concatenate([cells.a_lo, cells.a_hi]) * lsb))
    rows = len(words)
    lut = WeightTable(
        suffix=suffix, entries=rows, bytes=4 * rows * len(words[0]), weight_tol=weight_tol,
        sides=tuple(sides), folded=bool(L.folded), center_q=c_q, center=float(L.anchor),
        m=L.m, t_shift=31 - L.m, pos_mul=M, pos_add=C, pos_frac=kp, unit=float(L.unit),
        origin=float(L.origin),
        row_format=fmt, row_words=ROW_WORDS[fmt] * cols, rows=rows, cols=cols,
        n_weights=n_weights, weight_frac=WEIGHT_FRAC, table=tuple(words),
        row_start=tuple(starts), row_end=tuple(ends), float_table=tuple(ftab),
        grid=(float(grid[0]), float(grid[-1]), int(len(grid))),
        rounding_slack=_rounding_slack(model, dim, lsb, max(steps), kp, fmt))
    knots = np.concatenate([grid, *knots_w, [c_q * lsb]])
    pts = _error_points(model.domain[dim], knots, inp)
    err = _table_error(model, lut, inp, rnd32, dim, pts)
    return dataclasses.replace(lut, max_weight_error=float(np.max(err)))


def _position_format(inp: InputFormat, L: layout_search.LutLayout,
                     spans: list[tuple[int, int]]) -> tuple[int, int, int]:
    """The finest position format: ``(kp, pos_mul, pos_add)`` with the position
    p = ((a · pos_mul) >> 32) + pos_add in Q(kp) cells, pos_mul < 2^31 and every
    position of the spans' word offsets a inside int32."""
    u_lsb = L.unit / 2.0 ** -inp.frac_bits
    kp = math.floor(math.log2(I32_MAX * u_lsb)) - 32
    while kp >= 0:
        M = int(round(2.0 ** (32 + kp) / u_lsb))
        C = int(round(L.origin * 2.0 ** kp))
        if M <= I32_MAX and all(((am * M) >> 32) + C <= I32_MAX for _, am in spans):
            return kp, M, C
        kp -= 1
    raise _SteepCell(f"the input resolution of {inp.name} is too coarse for the "
                     f"weighting-function table (a cell of {L.unit:g} {inp.unit} is "
                     "under 2 LSB); use fewer tp.points or a narrower range")


@dataclasses.dataclass(frozen=True)
class _Cells:
    """The cells of one side of a weight table, from the centre outwards (arrays of one
    entry per cell)."""

    a_lo: np.ndarray         # the first and last word offset a from the centre
    a_hi: np.ndarray
    P_l: np.ndarray          # the left edge and the width, in position words
    wp: np.ndarray
    idx: np.ndarray          # the cell index the C code computes (descending)
    odd: np.ndarray          # bool: an odd cell (its signed fraction s starts at −1)
    f_lo: np.ndarray         # the cell's fraction at its first and last word
    f_hi: np.ndarray


def _side_cells(a_max: int, M: int, C: int, kp: int, m: int) -> _Cells:
    """The octave cells of one side (:func:`tpgen.codegen.lut.octave_cells`) over the
    word offsets 0 … a_max: each cell's exact word range, its index as the C code's
    count of leading zeros gives it, and its fractions at both ends."""
    p_max = ((a_max * M) >> 32) + C
    left, width = layout_search.octave_cells(C / 2.0 ** kp, m, p_max / 2.0 ** kp)
    P_l = np.rint(left * 2.0 ** kp).astype(np.int64)
    wp = np.rint(width * 2.0 ** kp).astype(np.int64)
    a_lo = np.array([0 if P <= C else -((-(int(P) - C) << 32) // M) for P in P_l],
                    dtype=np.int64)
    a_hi = np.append(a_lo[1:] - 1, a_max)
    pos_lo = ((a_lo * M) >> 32) + C
    pos_hi = ((a_hi * M) >> 32) + C
    n = _clz32(np.maximum(P_l, C))
    t = ((np.maximum(P_l, C) << n) & 0xFFFFFFFF) >> (31 - m)
    idx = (n << m) - t
    if np.any(np.diff(idx) != -1):
        raise AssertionError("cell indices are not consecutive")      # pragma: no cover
    return _Cells(a_lo=a_lo, a_hi=a_hi, P_l=P_l, wp=wp, idx=idx,
                  odd=(t & 1).astype(bool), f_lo=(pos_lo - P_l) / wp,
                  f_hi=(pos_hi - P_l) / wp)


def _side_axis(sign: int, c_phys: float, lsb: float,
               grid: np.ndarray) -> tuple[Callable, np.ndarray]:
    """The parameter value of a side's word offset a (``om_of(a)``, a in units of the
    parameter) and the model's grid points as offsets along that side."""
    if sign > 0:
        def om_of(a, c=c_phys):
            return c + a
        return om_of, grid - c_phys

    def om_of(a, c=c_phys):
        return c - a - lsb
    return om_of, (c_phys - lsb - grid)[::-1]


def _tp_weights(model: TPModel, dim: int, cols: int, om: np.ndarray) -> np.ndarray:
    """The TP model's first ``cols`` weights of parameter ``dim`` at the values om."""
    P = np.zeros((len(om), model.n_params))
    P[:, dim] = om
    return model.weights_batch(P)[dim][:, :cols]


def _cell_lines(cells: _Cells, lsb: float, knots: np.ndarray, value: Callable,
                om_of: Callable, fmt: str,
                inp: InputFormat) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                           float]:
    """Each cell's line per weight (:func:`tpgen.codegen.lut.fit_lines`): the slope
    quantised to the row format, D = round(β · scale), then the intercepts refitted for
    it. Returns the float lines' (α, β) (the host's table), the refitted intercepts, D
    and scale. A slope beyond the format is a grid too coarse (:class:`_SteepCell`)."""
    lo, hi = cells.a_lo * lsb, cells.a_hi * lsb
    alpha, beta, _ = layout_search.fit_lines(lo, hi, cells.f_lo, cells.f_hi, knots, value)
    if fmt == "packed16":
        scale, top = 2.0 ** PACKED_SLOPE_FRAC, 32767
    else:
        scale, top = 2.0 ** 31, I32_MAX
    D = np.rint(beta * scale)
    if np.any(np.abs(D) > top):
        c = int(np.argmax(np.max(np.abs(D), axis=1)))
        w0, w1 = value(np.array([cells.a_lo[c] * lsb, cells.a_hi[c] * lsb]))[:, 0]
        o0, o1 = sorted(om_of(np.array([cells.a_lo[c], cells.a_hi[c]]) * lsb))
        raise _SteepCell(f"a weight steps from {round(w0, 6):g} to {round(w1, 6):g} "
                         f"between neighbouring table "
                         f"points ({inp.name} {o0:.4g} to {o1:.4g}): the grid is too "
                         "coarse for the weighting functions; use more tp.points")
    D = D.astype(np.int64)
    qalpha, _, _ = layout_search.fit_lines(lo, hi, cells.f_lo, cells.f_hi, knots, value,
                                           beta=D / scale)
    return alpha, beta, qalpha, D, scale


def _row_words(cells: _Cells, qalpha: np.ndarray, D: np.ndarray, scale: float, fmt: str,
               rnd32: int, cols: int, inp: InputFormat) -> np.ndarray:
    """The table's row words of one side's cells: ``packed16`` R = D_u + (base << 16)
    (the C adds (s · D) >> 16 to R), ``wide32`` the pairs (A, D); the base rounded so
    that every weight stays in [0, ONE] across its cell, by whole grains (convex
    weights at every word, as the C computes them)."""
    anchor = qalpha + cells.odd[:, None] * (D / scale)
    # the signed fractions at the cell's first and last word, as the C code forms them
    s_lo = np.rint((cells.f_lo - cells.odd) * 2.0 ** 31).astype(np.int64)[:, None]
    s_hi = np.rint((cells.f_hi - cells.odd) * 2.0 ** 31).astype(np.int64)[:, None]
    one = 1 << WEIGHT_FRAC
    if fmt == "packed16":
        Du = D & 0xFFFF
        base = np.rint((anchor * 2.0 ** 30 - Du) / 65536.0).astype(np.int64)
        rise = np.stack([(s_lo * D) >> 16, (s_hi * D) >> 16])
        grain = 65536
    else:
        base = np.rint(anchor * 2.0 ** 30).astype(np.int64)
        rise = np.stack([(s_lo * D + rnd32) >> 32, (s_hi * D + rnd32) >> 32])
        grain = 1
    lo_w = (Du if fmt == "packed16" else 0) + base * grain + rise.min(axis=0)
    hi_w = lo_w - rise.min(axis=0) + rise.max(axis=0)
    base = base + np.where(lo_w < 0, -(lo_w // grain), 0)
    hi_w = hi_w + np.where(lo_w < 0, -(lo_w // grain) * grain, 0)
    base = base - np.where(hi_w > one, -((one - hi_w) // grain), 0)
    if fmt == "packed16":
        row = Du + (base << 16)
    else:
        row = np.stack([base, D], axis=2).reshape(len(base), 2 * cols)
    if np.any(np.abs(row) > I32_MAX):
        raise _SteepCell(f"a weight of {inp.name} leaves the table's int32 words")
    return row


def _rounding_slack(model: TPModel, dim: int, lsb: float, step: float, kp: int,
                    fmt: str) -> float:
    """How far the table may leave the TP weights between knots, where both are linear
    in the parameter but for: the input rounding and the one's complement (the
    steepest weight slope × 2 LSB), the truncated position (the steepest rise ``step``
    × 2^-pos_frac) and the interpolation's rounding (2^-30, and 2^-31 for wide32)."""
    grid = np.asarray(model.grid[dim], dtype=float)
    W = np.asarray(model.grid_weights[dim], dtype=float)
    slope = float(np.max(np.abs(np.diff(W, axis=0)) / np.diff(grid)[:, None]))
    return (slope * 2.0 * lsb + step * 2.0 ** -kp + 2.0 ** -WEIGHT_FRAC
            + (2.0 ** -31 if fmt == "wide32" else 0.0))


def _error_points(domain: tuple[float, float], knots: np.ndarray,
                  inp: InputFormat) -> np.ndarray:
    """Where the weight error is measured: the reachable values only (the saturated
    input words' range), at every knot of the two piecewise-linear functions (the TP
    grid points, the table's cell ends) and the words ±3 LSB around it — the maximum
    of |table − TP| is at a knot up to the rounding — plus 100 001 uniform points."""
    lsb = 2.0 ** -inp.frac_bits
    rmin, rmax = inp.min, inp.max
    lo, hi = max(domain[0], rmin), min(domain[1], rmax)
    ends = [v for v in (rmin, rmax, domain[0], domain[1]) if rmin <= v <= rmax]
    near = (np.round(np.concatenate([knots, ends]) / lsb)[:, None]
            + np.arange(-3, 4)[None, :]).ravel() * lsb
    pts = np.concatenate([np.linspace(lo, hi, 100_001), near])
    return np.unique(pts[(pts >= rmin) & (pts <= rmax)])


def _row_odd(lut: WeightTable, side: TableSide, row: int) -> bool:
    """Whether a row's line is anchored at its cell's right end (s < 0 across it)."""
    return lut.m == 0 or bool((side.idx_first + row - side.first) & 1)


def _weight_range(lut: WeightTable, rnd32: int) -> tuple[list[int], list[int], int]:
    """Per weight column, the smallest and the largest weight word the rows give (at
    the ends of each row's fraction range) and the largest rise across a cell (Q30).
    Raises OverflowError when an intermediate leaves int32."""
    lo, hi = [I32_MAX] * lut.cols, [I32_MIN] * lut.cols
    rise = 0
    for side in lut.sides:
        for row in range(side.first, side.first + side.idx_last - side.idx_first + 1):
            svals = (-(1 << 31), -1) if _row_odd(lut, side, row) else (0, (1 << 31) - 1)
            words = lut.table[row]
            for i in range(lut.cols):
                if lut.row_format == "packed16":
                    R = words[i]
                    D = ((R & 0xFFFF) ^ 0x8000) - 0x8000
                    parts = [(s_ * D) >> 16 for s_ in svals]
                    ws = [R + v for v in parts]
                    rise = max(rise, abs(D) << 15)
                else:
                    A, D = words[2 * i], words[2 * i + 1]
                    parts = [(s_ * D + rnd32) >> 32 for s_ in svals]
                    ws = [A + v for v in parts]
                    rise = max(rise, (abs(D) + 1) >> 1)
                if any(not I32_MIN <= v <= I32_MAX for v in parts + ws):
                    raise OverflowError("interpolation")
                lo[i], hi[i] = min(lo[i], *ws), max(hi[i], *ws)
    return lo, hi, rise


def _cell_index(p: int, m: int) -> int:
    n = 32 - int(p).bit_length()
    return (n << m) - (((p << n) & 0xFFFFFFFF) >> (31 - m))


def prove(plan: FixedPointPlan) -> Bounds:
    """Interval bounds of every intermediate over all saturated words of the law's
    inputs (``plan.law_inputs``: with integral action the error's own 32-bit word).

    Checked: the table inputs d = x − center_q and positions p (1 ≤ p < 2^31, cells
    inside the table), the weights and the implicit last one (int32), the vertex
    weights' products, every partial sum of the blended gains K_j (int32), the u
    accumulator (int64, room for the rounding) and u before saturation (int32).
    Returns the bounds (absolute values, in LSB). Raises OverflowError when one
    would leave its container.
    """
    X = tuple(max(-i.sat_min, i.sat_max) for i in plan.law_inputs)
    one = 1 << WEIGHT_FRAC
    positions, wmax, steps, wbounds = [], [], [], []
    for n, (lut, j) in enumerate(zip(plan.luts, plan.sched)):
        if lut.is_constant:              # one weight, or a table not planned yet: ≤ ONE
            positions.append(0)
            wmax.append(one)
            steps.append(0)
            wbounds.append([one] * plan.dims[n])
            continue
        inp = plan.law_inputs[j]
        c = lut.center_q
        if not (I32_MIN <= inp.sat_min - c and inp.sat_max - c <= I32_MAX):
            raise OverflowError("table input")
        if lut.pos_mul < 0 or lut.pos_add < 1:
            raise OverflowError("table position")
        spans = ([(0, max(inp.sat_max - c, c - inp.sat_min - 1))] if len(lut.sides) == 1
                 else [(0, inp.sat_max - c), (1, c - inp.sat_min - 1)])
        pmax = 0
        for k, a_max in spans:
            if a_max < 0:
                continue
            side = lut.sides[k]
            p_hi = ((a_max * lut.pos_mul) >> 32) + lut.pos_add
            if p_hi > I32_MAX:
                raise OverflowError("table position")
            if not (side.idx_first <= _cell_index(p_hi, lut.m)
                    and _cell_index(lut.pos_add, lut.m) <= side.idx_last):
                raise OverflowError("table index")
            pmax = max(pmax, p_hi)
        lo, hi, rise = _weight_range(lut, plan.rnd32)
        # the implicit last weight ONE − w_1 − … − w_{I−1}, every partial difference
        last = max(max(abs(one - sum(hi[:k + 1])), abs(one - sum(lo[:k + 1])))
                   for k in range(lut.cols))
        if last > I32_MAX:
            raise OverflowError("last weight")
        col = [max(abs(a), abs(b)) for a, b in zip(lo, hi)]
        positions.append(pmax)
        wmax.append(max(col))
        steps.append(rise)
        wbounds.append(col + [max(abs(one - sum(hi)), abs(one - sum(lo)))])
    # vertex weights: the table's (1-D) or the products (N-D: hi32 rounded, times 4)
    R = plan.n_vertices
    Wb = []
    for r in range(R - 1):
        ix = plan.vertex_index[r] if plan.vertex_index else (r,)
        b = wbounds[0][ix[0]]
        for n in range(1, len(ix)):
            h = (b * wbounds[n][ix[n]] + (1 << 31)) >> 32
            if 4 * h > I32_MAX:
                raise OverflowError("vertex weight")
            b = 4 * h
        Wb.append(b)
    gains = []
    for j in range(plan.nx):
        k = abs(plan.G[j])
        for r in plan.blend[j]:
            k += (Wb[r] * abs(plan.E[r][j]) + (1 << 32) - 1) >> 32
        if k > I32_MAX:
            raise OverflowError("blended gain")
        gains.append(k if j in plan.law_terms else 0)
    lim = I64_MAX - plan.rnd32 - (1 << 31)
    acc = sum(gains[j] * X[j] for j in plan.law_terms)
    if acc > lim:
        raise OverflowError("u accumulator")
    umax = (acc + (1 << 31)) >> 32
    return Bounds(input_words=X, positions=tuple(positions), weights=tuple(wmax),
                  gains=tuple(gains), u_acc=acc, u_pre_sat=umax, int64_limit=lim,
                  table_step=tuple(steps))


def _constant_block(plan: FixedPointPlan) -> FixedPointPlan:
    """The one constant block of the step (``<name>_k``): the position constants, the
    gains — pairs (E_rj, G_j) next to each other, as the blend reads them — then every
    table's rows. Row indices fall as the parameter grows (idx = (n << m) − t), the
    first table's first row sits at word idx_first · row_words, and the constants fill
    the words below it (the rest stays zero), so the C index is ``offset + idx ·
    row_words`` with no addition for the first table."""
    consts: list[tuple[int, str]] = []
    mul_at, add_at = {}, {}
    for n, lut in enumerate(plan.luts):
        if lut.is_constant:
            continue
        inp = plan.inputs[plan.sched[n]]
        mul_at[n] = len(consts)
        consts.append((lut.pos_mul, f"pos_mul{lut.suffix}: {inp.name} word -> position, "
                                    f"Q{lut.pos_frac} units of {lut.unit:.6g} {inp.unit}"))
        add_at[n] = len(consts)
        consts.append((lut.pos_add, f"pos_add{lut.suffix}: the origin, {lut.origin:g} "
                                    f"units; {2 ** lut.m} cells per octave"))
    nx = plan.nx
    G_at = [-1] * nx
    E_at = [[-1] * nx for _ in range(plan.n_vertices - 1)]
    names = [i.name for i in plan.inputs]
    order = ([j for j in plan.law_terms if plan.blend[j]]
             + [j for j in plan.law_terms if not plan.blend[j]])
    for j in order:
        for r in plan.blend[j]:
            E_at[r][j] = len(consts)
            consts.append((plan.E[r][j], f"E[{r}][{names[j]}] = -(K_{r} - K_R), "
                                         f"Q{plan.diff_frac[j]}"))
        G_at[j] = len(consts)
        consts.append((plan.G[j], f"G[{names[j]}] = -K_R, Q{plan.gain_frac[j]}"))
    tables = [(n, lut) for n, lut in enumerate(plan.luts) if not lut.is_constant]
    cursor = len(consts)
    if tables:
        first = tables[0][1]
        cursor = max(cursor, first.sides[0].idx_first * first.row_words)
    words = [v for v, _ in consts] + [0] * (cursor - len(consts))
    notes = [t for _, t in consts] + ["unused: below the first table row"] * (cursor - len(consts))
    luts = list(plan.luts)
    for n, lut in tables:
        inp = plan.inputs[plan.sched[n]]
        block_at, sides = cursor, []
        for side in lut.sides:
            count = side.idx_last - side.idx_first + 1
            sides.append(dataclasses.replace(side, offset=cursor - side.idx_first * lut.row_words))
            for row in range(side.first, side.first + count):
                lsb = 2.0 ** -inp.frac_bits
                a0, a1 = lut.row_start[row] * lsb, (lut.row_end[row] + 1) * lsb
                if lut.folded:
                    where = f"|{inp.name}| in [{a0:.6g}, {a1:.6g})"
                elif side.sign > 0:
                    where = f"{inp.name} in [{lut.center + a0:.6g}, {lut.center + a1:.6g})"
                else:
                    where = f"{inp.name} in ({lut.center - a1:.6g}, {lut.center - a0:.6g}]"
                end = "right" if _row_odd(lut, side, row) else "left"
                head = (f"cell {side.idx_first + row - side.first}{lut.suffix}, {where} "
                        f"{inp.unit}: ")
                for i, v in enumerate(lut.table[row]):
                    if lut.row_format == "packed16":
                        D = ((v & 0xFFFF) ^ 0x8000) - 0x8000
                        note = (f"w{i + 1} = {v / 2 ** 30:.6f} at the {end} end, rise "
                                f"{D / 2 ** 15:+.6f}")
                    elif i % 2 == 0:
                        note = f"w{i // 2 + 1} = {v / 2 ** 30:.9f} at the {end} end"
                    else:
                        note = f"w{i // 2 + 1} rise {v / 2 ** 31:+.9f}"
                    notes.append((head if i == 0 else "") + note)
                    words.append(v)
                cursor += lut.row_words
        luts[n] = dataclasses.replace(lut, sides=tuple(sides), mul_at=mul_at[n],
                                      add_at=add_at[n], block_at=block_at)
    return dataclasses.replace(plan, luts=tuple(luts), block=tuple(words),
                               block_notes=tuple(notes), G_at=tuple(G_at),
                               E_at=tuple(tuple(r) for r in E_at))


def _du_bound(plan: FixedPointPlan, K: np.ndarray, model: TPModel) -> float:
    """Guaranteed |u_C − u_float| over the saturated input words [V].

    Sum of: input quantisation (½ LSB each, the caller rounds; twice for the tracking
    error of integral action, e = x − r of two rounded words), gain quantisation, the
    roundings of the blend (one per hi(w_r E_rj)) and of u, and the table's weight error
    times |E_r x|: with one parameter bounded between every two neighbouring knots
    (where both the table and the TP weights are linear up to ``rounding_slack``) by
    the larger error of the two ends times the larger |E_r x|.

    Over the law's inputs (:attr:`tpgen.codegen.plan.FixedPointPlan.law_inputs`): with
    integral action the error's own word, ±(2^31 − 1) LSB, which holds x − r for every
    pair of state and reference words, so e never clips and the bound holds for every
    (θ, θ_ref) pair in θ's word range.
    """
    law_in = plan.law_inputs
    X = [max(-i.min, i.max) for i in law_in]
    fx = [i.frac_bits for i in law_in]
    n_round = [2 if plan.integral is not None and j == plan.integral.error_of else 1
               for j in range(plan.nx)]
    R = plan.n_vertices
    KR = K[-1]
    Dr = K[:-1] - KR
    step = 1.0 if plan.rounding == "floor" else 0.5
    Kabs = np.max(np.abs(K), axis=0)
    wtop = max(plan.bounds.weights) / 2.0 ** WEIGHT_FRAC if plan.bounds else 1.0
    t_in = sum(Kabs[j] * n_round[j] * step * 2.0 ** -fx[j] for j in range(plan.nx))
    t_g = sum(abs(plan.G[j] * 2.0 ** -(plan.gain_frac[j]) + KR[j]) * X[j]
              for j in range(plan.nx))
    t_e = wtop * sum(abs(plan.E[r][j] * 2.0 ** -(plan.diff_frac[j]) + Dr[r, j]) * X[j]
                     for r in range(R - 1) for j in range(plan.nx))
    t_k = sum(len(plan.blend[j]) * step * 2.0 ** -plan.gain_frac[j] * X[j]
              for j in range(plan.nx))
    t_u = step * 2.0 ** -plan.output.frac_bits
    t_w = 0.0
    n_dims = len(plan.sched)
    if R > 1 and n_dims == 1:
        j = plan.sched[0]
        e2, om = weight_error_profile(plan, model, law_in[j], X[j])
        others = [sum(abs(Dr[r, i]) * X[i] for i in range(plan.nx) if i != j)
                  for r in range(R - 1)]
        for r in range(R - 1):
            t_w += float(np.max(e2[:, r] * (abs(Dr[r, j]) * om + others[r])))
    elif R > 1:
        # N parameters: a product weight's error is at most the sum of its factors'
        # errors plus the product roundings (2^-28 each)
        ew = sum(t.max_weight_error + t.rounding_slack for t in plan.luts
                 if not t.is_constant) + (n_dims - 1) * 2.0 ** -28
        for r in range(R - 1):
            t_w += ew * sum(abs(Dr[r, i]) * X[i] for i in range(plan.nx))
    return float(t_in + t_g + t_e + t_k + t_u + t_w)


def weight_error_profile(plan: FixedPointPlan, model: TPModel, inp: InputFormat,
                         bound: float) -> tuple[np.ndarray, np.ndarray]:
    """The weight table's error between neighbouring premise values, for the bounds
    of a one-parameter plan (``du_bound``, the observer's ``dx_bound``).

    On a fine grid of the premise p over [−bound, bound] ∩ the word's range, holding
    every knot of the TP weights and every cell end of the table ±1 LSB of ``inp``
    (between two such points both the table and the TP weights are linear up to
    ``rounding_slack``):

    Returns
    -------
    (e2, p) : ndarray (M − 1, R − 1), ndarray (M − 1,)
        Per interval, the larger weight error of its two ends plus ``rounding_slack``
        (the implicit w_R = 1 − Σ w_r carries no error of its own: D-form), and the
        larger |p| of its ends plus one LSB [the premise's unit].
    """
    lut = plan.luts[0]
    lsb = 2.0 ** -inp.frac_bits
    a = np.concatenate([lut.row_start, np.asarray(lut.row_end) + 1]) * lsb
    cell_ends = (np.concatenate([lut.center + a, lut.center - a]) if lut.folded else
                 np.concatenate([lut.center + a, lut.center - a - lsb]))
    knots = np.concatenate([model.grid[0], cell_ends, [lut.center]])
    knots = (np.round(knots / lsb)[:, None] + np.arange(-1, 2)[None, :]).ravel() * lsb
    pts = np.union1d(np.linspace(-bound, bound, 200_001), knots)
    pts = pts[(pts >= inp.min) & (pts <= inp.max)]
    err = weight_errors(plan, model, pts)[:, :plan.n_vertices - 1]       # (M, R − 1)
    e2 = np.maximum(err[:-1], err[1:]) + lut.rounding_slack
    return e2, np.maximum(np.abs(pts[:-1]), np.abs(pts[1:])) + lsb


def weight_errors(plan: FixedPointPlan, model: TPModel, w_pts: ArrayLike,
                  dim: int = 0) -> np.ndarray:
    """|w_table(p) − w_TP(p)| of parameter ``dim`` at the given values, per weight
    (M, I_dim); the table is evaluated bit-exactly at the rounded input word."""
    return _table_error(model, plan.luts[dim], plan.inputs[plan.sched[dim]], plan.rnd32,
                        dim, w_pts)


def _table_error(model: TPModel, lut: WeightTable, inp: InputFormat, rnd32: int, dim: int,
                 w_pts: ArrayLike) -> np.ndarray:
    q = np.clip(np.floor(np.asarray(w_pts) * 2.0 ** inp.frac_bits + 0.5), inp.sat_min,
                inp.sat_max).astype(np.int64)
    wq = table_weights(lut, q, rnd32) / float(1 << WEIGHT_FRAC)
    P = np.zeros((len(q), model.n_params))
    P[:, dim] = np.asarray(w_pts)
    wt = model.weights_batch(P)[dim]
    return np.abs(wq - wt)
