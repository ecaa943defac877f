"""Fixed-point plan stage: every format, shift and constant of the generated controller.

This is the only place where fixed-point decisions are made. The templates
(:mod:`tpgen.codegen.emit`) and the bit-exact model (:mod:`tpgen.codegen.bitexact`) both read the
:class:`FixedPointPlan`, so they cannot drift apart.

Arithmetic (CMSIS-DSP / TI IQmath conventions: int32 storage, int64 accumulation, one
rounding shift, then saturation). With R vertices, gains K_r and weights w_r:

.. math::

    u = -\\sum_r w_r K_r x = G x + \\sum_{r<R} w_r E_r x,\\qquad
    G = -K_R,\\; E_r = -(K_r - K_R),\\; w_R = 1 - \\sum_{r<R} w_r

so the stored weights sum to one exactly (the last is ONE minus the others, implicitly).
With input j in Q(f_j) saturated to ±2^30 LSB (31-bit words), gains G_j in Q(F − f_j)
and E_rj in Q(F + 2 − f_j), weights in Q30 (ONE = 2^30):

1. ``b_r = (Σ_j E_rj x_j + RND32) >> 32``                 (int64 acc, Q(F − 30))
2. ``acc = Σ_j G_j x_j + Σ_r w_r b_r``                    (int64 acc, Q(F))
3. ``u = sat((acc + RND32) >> 32, ±U)``                   (Q(F − 32), U = u_max)

RND32 = 2^31 for ``rounding = "nearest"`` (round half up) and 0 for ``"floor"``. The shift
by 32 of an accumulator bounded by 2^63 − 2^31 always fits int32: the interval proof
(:func:`prove`) establishes those bounds over every input word, so no intermediate can
overflow for *any* int32 input.

The weight table (:mod:`tpgen.codegen.lut`) is interpolated as ``w = t_i + ((t_{i+1} − t_i)·φ
+ RND31) >> 31`` with the fraction φ in Q31 and the position from a precomputed
reciprocal: ``pos = (d · M_s) >> 32`` in Q(k_s) index units, ``d = |ω| − start_s ≥ 0``.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import numpy as np
from numpy.typing import ArrayLike

from ..errors import FixedPointError
from .lut import plan_layout
from ..model.servo import SCHED, STATE_NAMES, STATE_UNITS
from ..control.design import Designed, TPController
from ..control.simulate import SimResult, run_case
from ..model.config import Config
from ..tp.transform import TPModel
from .bitexact import table_weights
from .plan import (Bounds, FixedPointPlan, InputFormat, IntegralFormat, OutputFormat, Segment,
                   WeightTable)

__all__ = ["FixedPointPlan", "make_plan", "default_ranges", "integral_range", "prove",
           "INTEGRAL_NAME", "INTEGRAL_UNIT", "WEIGHT_FRAC",
           "INPUT_WORD_BITS", "LUT_MAX_BYTES", "LUT_TARGET_ERROR"]

WEIGHT_FRAC = 30             # weights in Q30, ONE = 2^30
INPUT_WORD_BITS = 31         # inputs saturate to ±2^30 LSB: one guard bit
INTEGRAL_NAME = "integral"   # the integrator's signal (integral action)
INTEGRAL_UNIT = "rad s"
LUT_MAX_BYTES = 1024
LUT_TARGET_ERROR = 2.5e-4    # max |w_table − w_TP| the layout aims for (report ≤ 1e-3)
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
    * current: ±1.25 × max(stall current u_max/Ra, 2 × the largest simulated |i|).
    """
    m = cfg.servo.motor
    th = 2.0 * abs(cfg.simulation.x0[0])
    om = max(abs(cfg.tp.domain[0]), abs(cfg.tp.domain[1]))
    cu = cfg.control.u_max / m.Ra
    for s in sims or ():
        th = max(th, 2.0 * float(np.max(np.abs(s.x[:, 0]))))
        om = max(om, 2.0 * float(np.max(np.abs(s.x[:, 1]))))
        cu = max(cu, 2.0 * float(np.max(np.abs(s.x[:, 2]))))
    return {"theta": [-th, th], "omega": [-om, om], "current": [-1.25 * cu, 1.25 * cu]}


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
    chatters at ω = 0 with an exact sign and takes minutes.
    """
    sims = []
    cases = ("lm-lf", "nm-lf", "nm-tp") + (("step", "ramp") if d.ctrl.integral else ())
    if any(n not in d.cfg.fixedpoint.ranges for n in STATE_NAMES):
        sims = [run_case(d.cfg, d.model, d.ctrl, c, sampled=True) for c in cases]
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
                           integral_of=0 if ctrl.integral else None)


def integral_range(kz: ArrayLike, u_max: float) -> list[float]:
    """The default range of the integrator z: ±1.5 u_max / min_r |K_r,z| — beyond it the
    integral term alone saturates u at every vertex, so a larger z is never needed."""
    kz = np.abs(np.asarray(kz, dtype=float))
    if not np.all(kz > 0):
        raise FixedPointError("control", "a vertex gain of the integrator is zero: the "
                              "integral action is not used there")
    z = 1.5 * u_max / float(np.min(kz))
    return [-z, z]


def plan_controller(name: str, model: TPModel, K: ArrayLike, *, sched: Sequence[int],
                    signals: Sequence[dict], u_max: float, sample_time: float,
                    rounding: str = "nearest", overflow: str = "saturate",
                    key: str = "fixedpoint", integral_of: int | None = None) -> FixedPointPlan:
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
    inputs = _input_formats(signals, key)
    rnd32 = 1 << 31 if rounding == "nearest" else 0
    rnd31 = 1 << 30 if rounding == "nearest" else 0
    luts = _weight_tables(model, inputs, sched, dims, rnd31, key)
    integral = (None if integral_of is None else
                _integral_format(inputs, integral_of, sample_time, rounding, key))
    cand, bounds = _accumulator_format(
        K, inputs, u_max, rnd32, key,
        dict(name=name, nx=nx, n_vertices=R, sched=tuple(int(j) for j in sched), dims=dims,
             rounding=rounding, overflow=overflow, sample_time=float(sample_time),
             inputs=inputs, rnd32=rnd32, rnd31=rnd31, luts=luts, u_max=float(u_max),
             vertex_index=tuple(tuple(int(i) for i in ix) for ix in np.ndindex(*dims)),
             float_gains=tuple(tuple(float(v) for v in row) for row in K),
             integral=integral))
    _check_gain_bits(K, inputs, cand.acc_frac, key,
                     _binding(K, inputs, u_max, rnd32, cand.acc_frac + 1), signals)
    return dataclasses.replace(cand, bounds=bounds,
                               du_bound=_du_bound(cand, bounds, K, model))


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
                     rounding: str, key: str) -> IntegralFormat:
    """z += Ts·e as one multiply and one rounding shift: dz_mul · 2^−s = Ts · 2^(f_z − f_e)
    with dz_mul in [2^30, 2^31)."""
    scale = sample_time * 2.0 ** (inputs[-1].frac_bits - inputs[error_of].frac_bits)
    s = 30 - math.floor(math.log2(scale))
    while round(scale * 2.0 ** s) >= 2 ** 31:
        s -= 1
    while round(scale * 2.0 ** s) < 2 ** 30:
        s += 1
    if s > 62:
        raise FixedPointError(f"{key}.{inputs[-1].name}", f"range too wide: a sample of "
                              f"the largest {inputs[error_of].name} error moves the "
                              "integrator by less than one LSB")
    if s < 1:
        raise FixedPointError(f"{key}.{inputs[-1].name}", f"range too narrow: one LSB of "
                              f"the {inputs[error_of].name} error moves the integrator by "
                              "more than 2^30 LSB per sample")
    return IntegralFormat(error_of=error_of, dz_mul=int(round(scale * 2.0 ** s)), dz_shift=s,
                          dz_rnd=(1 << (s - 1)) if rounding == "nearest" else 0)


def _weight_tables(model: TPModel, inputs: Sequence[InputFormat], sched: Sequence[int],
                   dims: Sequence[int], rnd31: int, key: str) -> tuple[WeightTable, ...]:
    """One weight table per TP parameter (a constant one for a single weight)."""
    n_dims = model.n_params
    luts = []
    for n, j in enumerate(sched):
        suffix = "" if n_dims == 1 else f"_d{n}"
        if dims[n] > 1:
            luts.append(_plan_lut(model, inputs[j], dims[n], rnd31=rnd31, dim=n,
                                  max_bytes=LUT_MAX_BYTES // n_dims,
                                  key=f"{key}.{inputs[j].name}", suffix=suffix))
        else:
            luts.append(WeightTable(suffix=suffix))
    return tuple(luts)


def _accumulator_format(K: np.ndarray, inputs: Sequence[InputFormat], u_max: float,
                        rnd32: int, key: str, fields: dict) -> tuple[FixedPointPlan, Bounds]:
    """The finest accumulator format F whose gains fit int32 and whose every
    intermediate :func:`prove` keeps inside int64: the plan (without bounds) and its
    bounds."""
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
        Uq = int(math.floor(u_max * 2.0 ** fu))
        cand = FixedPointPlan(
            **fields, acc_frac=F, b_frac=F - 30, G=G, E=E,
            output=OutputFormat(name="u", unit="V", frac_bits=fu, word_bits=32,
                                min=-Uq * 2.0 ** -fu, max=Uq * 2.0 ** -fu, sat_q=Uq),
            G_terms=tuple(j for j in range(nx) if G[j]),
            E_terms=tuple(tuple(j for j in range(nx) if row[j]) for row in E),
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


def _plan_lut(model: TPModel, inp: InputFormat, R: int, *, rnd31: int, dim: int = 0,
              max_bytes: int = LUT_MAX_BYTES, key: str = "fixedpoint.omega",
              suffix: str = "") -> WeightTable:
    """Quantised table layout over one scheduling state (in Q(f_w)); R weights; with its
    max weight error against the TP model, measured bit-exactly at every grid point and
    100 001 points more."""
    f_w = inp.frac_bits
    grid = model.grid[dim]
    W = model.grid_weights[dim]
    bytes_per_row = 4 * max(R - 1, 1)
    max_entries = max_bytes // bytes_per_row - 1 - 4   # sentinel, segment table
    try:
        layout = plan_layout(grid, W, max_error=LUT_TARGET_ERROR, max_entries=max_entries)
    except ValueError as exc:
        raise FixedPointError("tp.points", f"weighting-function table: {exc}") from None
    bp = layout.breakpoint_indices
    table = [tuple(int(np.clip(_q(layout.values[i, r], WEIGHT_FRAC), 0, 1 << WEIGHT_FRAC))
                   for r in range(R - 1)) for i in bp]
    table.append(table[-1])                                        # sentinel row
    lsb = 2.0 ** -f_w
    rows = len(table)
    # one Q(k) position format for all segments: mul_s = 2^(32+k)/h_s < 2^31 and
    # rows·2^k < 2^31
    hs = [(layout.axis[s.m0 + s.step] - layout.axis[s.m0]) if s.count > 1 else 1.0
          for s in layout.segments]
    k = min(math.floor(math.log2(I32_MAX * h / lsb)) - 32 for h in hs)
    k = min(k, 30 - rows.bit_length())
    if k < 0:
        raise FixedPointError(key, "input resolution too coarse for the "
                              "weighting-function table spacing")
    segs = []
    for s, h in zip(layout.segments, hs):
        start = float(layout.axis[s.m0])
        start_q = _q(start + (0.0 if layout.folded else layout.center), f_w)
        mul = int(round(2.0 ** (32 + k) / (h / lsb)))
        first = int(np.searchsorted(bp, s.m0))
        base = (first << k) - ((start_q * mul) >> 32)
        segs.append(Segment(start_q=start_q, mul=mul, base=base, offset=first,
                            count=int(s.count), start=start, spacing=float(h),
                            inv_spacing=float(1.0 / h)))
    end_q = int(math.floor(layout.axis[-1] / lsb))
    center_q = _q(layout.center, f_w)
    a_max = inp.sat_max + (abs(center_q) if layout.folded else 0)
    cols = max(R - 1, 1)
    float_table = [tuple(float(layout.values[i, r]) for r in range(cols)) for i in bp]
    float_table.append(float_table[-1])
    steps = [max(abs(a - b) for a, b in zip(r0, r1)) for r0, r1 in zip(table, table[1:])]
    # Between the TP grid points (the breakpoints are among them) both the TP weights
    # and the table's interpolant are linear in ω; what is not is bounded by this slack:
    # the input rounding (slope × LSB), the truncated row position (row step × 2^-k)
    # and the interpolation rounding (2^-30).
    slope = float(np.max(np.abs(np.diff(W, axis=0)) / np.diff(grid)[:, None]))
    slack = slope * lsb + max(steps) / 2.0 ** WEIGHT_FRAC * 2.0 ** -k + 2.0 ** -WEIGHT_FRAC
    if 2 * max(steps) > I32_MAX:             # 2·(t1 − t0) is an int32 operand
        i = int(np.argmax(steps))
        raise FixedPointError("tp.points", f"a weight steps from {table[i][0] / 2 ** 30:g} "
                              f"to {table[i + 1][0] / 2 ** 30:g} between neighbouring table "
                              f"points (ω {layout.axis[bp[i]]:.4g} to "
                              f"{layout.axis[bp[min(i + 1, len(bp) - 1)]]:.4g}): the grid is "
                              "too coarse for the weighting functions; use more tp.points")
    lut = WeightTable(
        suffix=suffix, folded=bool(layout.folded), center_q=center_q, end_q=end_q, k=k,
        frac_shift=32 - k, center=float(layout.center), float_table=tuple(float_table),
        size=rows * cols, clamp_end=bool(a_max > end_q), segments=tuple(segs),
        table=tuple(table), rows=rows, cols=cols, entries=len(bp), n_weights=R,
        weight_frac=WEIGHT_FRAC, bytes=4 * rows * cols + 16 * len(segs),
        rounding_slack=slack,
        grid=(float(grid[0]), float(grid[-1]), int(len(grid))))
    knots = layout.axis[bp] + (0.0 if layout.folded else layout.center)
    if layout.folded:
        knots = np.concatenate([layout.center - knots, layout.center + knots])
    pts = _error_points(model.domain[dim], np.concatenate([grid, knots]), inp)
    err = _table_error(model, lut, inp, rnd31, dim, pts)
    return dataclasses.replace(lut, max_weight_error=float(np.max(err)))


def _error_points(domain: tuple[float, float], knots: np.ndarray,
                  inp: InputFormat) -> np.ndarray:
    """Where the weight error is measured: the reachable values only (the saturated
    input words' range), at every knot of the two piecewise-linear functions (the TP
    grid points, the table's breakpoints) and the words ±3 LSB around it — the maximum
    of |table − TP| is at a knot up to the rounding — plus 100 001 uniform points."""
    lsb = 2.0 ** -inp.frac_bits
    rmin, rmax = inp.min, inp.max
    lo, hi = max(domain[0], rmin), min(domain[1], rmax)
    ends = [v for v in (rmin, rmax, domain[0], domain[1]) if rmin <= v <= rmax]
    near = (np.round(np.concatenate([knots, ends]) / lsb)[:, None]
            + np.arange(-3, 4)[None, :]).ravel() * lsb
    pts = np.concatenate([np.linspace(lo, hi, 100_001), near])
    return np.unique(pts[(pts >= rmin) & (pts <= rmax)])


def prove(plan: FixedPointPlan) -> Bounds:
    """Interval bounds of every intermediate over all saturated input words.

    Returns the bounds (absolute values, in LSB). Raises OverflowError when one
    would leave its container.
    """
    X = tuple(max(-i.sat_min, i.sat_max) for i in plan.inputs)
    lim = I64_MAX - plan.rnd32 - (1 << 31)
    accb = tuple(sum(abs(e) * x for e, x in zip(row, X)) for row in plan.E)
    if any(a > lim for a in accb):
        raise OverflowError("b accumulator")
    bmax = tuple((a + (1 << 31)) >> 32 for a in accb)
    wmax = 1 << WEIGHT_FRAC
    acc_g = sum(abs(g) * x for g, x in zip(plan.G, X))
    acc = acc_g + sum(wmax * b for b in bmax)
    if acc > lim:
        raise OverflowError("u accumulator")
    umax = (acc + (1 << 31)) >> 32
    steps = []
    for lut, j in zip(plan.luts, plan.sched):
        if lut.is_constant:
            steps.append(0)
            continue
        a_max = plan.inputs[j].sat_max + (abs(lut.center_q) if lut.folded else 0)
        if lut.clamp_end:
            a_max = lut.end_q
        if a_max >= 1 << 31:
            raise OverflowError("table input")
        last = lut.segments[-1]
        pos = ((a_max * last.mul) >> 32) + last.base
        if pos >= 1 << 31 or (pos >> lut.k) > lut.rows - 2:
            raise OverflowError("table index")
        diff = max((abs(a - b) for r0, r1 in zip(lut.table, lut.table[1:])
                    for a, b in zip(r0, r1)), default=0)
        if 2 * diff > I32_MAX:                     # 2·(t1 − t0) is an int32 operand
            raise OverflowError("interpolation")
        steps.append(diff)
    return Bounds(input_words=X, b_acc=accb, b=bmax, u_acc=acc, u_pre_sat=umax,
                  int64_limit=lim, table_step=tuple(steps))


def _du_bound(plan: FixedPointPlan, bounds: Bounds, K: np.ndarray, model: TPModel) -> float:
    """Guaranteed |u_C − u_float| over the saturated input words [V].

    Sum of: input quantisation (½ LSB each, the caller rounds), gain quantisation, the
    rounding of b_r and of u, and the table's weight error times |E_r x| (bounded per
    table interval using the interval's largest |ω|).
    """
    X = [max(-i.min, i.max) for i in plan.inputs]
    fx = [i.frac_bits for i in plan.inputs]
    R = plan.n_vertices
    KR = K[-1]
    Dr = K[:-1] - KR
    step = 1.0 if plan.rounding == "floor" else 0.5
    Kabs = np.max(np.abs(K), axis=0)
    t_in = sum(Kabs[j] * step * 2.0 ** -fx[j] for j in range(plan.nx))
    t_g = sum(abs(plan.G[j] * 2.0 ** -(plan.gain_frac[j]) + KR[j]) * X[j]
              for j in range(plan.nx))
    t_e = sum(abs(plan.E[r][j] * 2.0 ** -(plan.diff_frac[j]) + Dr[r, j]) * X[j]
              for r in range(R - 1) for j in range(plan.nx))
    t_b = (R - 1) * step * 2.0 ** -plan.b_frac
    t_u = step * 2.0 ** -plan.output.frac_bits
    t_w = 0.0
    n_dims = len(plan.sched)
    slack, errmax = [], []
    for n, (lut, j) in enumerate(zip(plan.luts, plan.sched)):
        if lut.is_constant:
            slack.append(0.0)
            errmax.append(0.0)
            continue
        slack.append(lut.rounding_slack)
        errmax.append(lut.max_weight_error)
    if R > 1 and n_dims == 1:
        # one parameter: bound interval by interval, |E_r x| ≤ |E_r,ω| |ω| + Σ_{j≠ω} ...
        j = plan.sched[0]
        w_pts = np.union1d(np.linspace(-X[j], X[j], 200_001), model.grid[0])
        err = weight_errors(plan, model, w_pts)                 # (M, R)
        others = [sum(abs(Dr[r, i]) * X[i] for i in range(plan.nx) if i != j)
                  for r in range(R - 1)]
        # the implicit w_R = 1 − Σ w_r carries no separate error (D-form)
        for r in range(R - 1):
            bound = (err[:, r] + slack[0]) * (abs(Dr[r, j]) * (np.abs(w_pts) + 2.0 ** -fx[j])
                                              + others[r])
            t_w += float(np.max(bound))
    elif R > 1:
        # N parameters: a product weight's error is at most the sum of its factors'
        # errors plus the product roundings (2^-28 each)
        ew = sum(e + s_ for e, s_ in zip(errmax, slack)) + (n_dims - 1) * 2.0 ** -28
        for r in range(R - 1):
            t_w += ew * sum(abs(Dr[r, i]) * X[i] for i in range(plan.nx))
    return float(t_in + t_g + t_e + t_b + t_u + t_w)


def weight_errors(plan: FixedPointPlan, model: TPModel, w_pts: ArrayLike,
                  dim: int = 0) -> np.ndarray:
    """|w_table(p) − w_TP(p)| of parameter ``dim`` at the given values, per weight
    (M, I_dim); the table is evaluated bit-exactly at the rounded input word."""
    return _table_error(model, plan.luts[dim], plan.inputs[plan.sched[dim]], plan.rnd31,
                        dim, w_pts)


def _table_error(model: TPModel, lut: WeightTable, inp: InputFormat, rnd31: int, dim: int,
                 w_pts: ArrayLike) -> np.ndarray:
    q = np.clip(np.floor(np.asarray(w_pts) * 2.0 ** inp.frac_bits + 0.5), inp.sat_min,
                inp.sat_max).astype(np.int64)
    wq = table_weights(lut, rnd31, q) / float(1 << WEIGHT_FRAC)
    P = np.zeros((len(q), model.n_params))
    P[:, dim] = np.asarray(w_pts)
    wt = model.weights_batch(P)[dim]
    return np.abs(wq - wt)
