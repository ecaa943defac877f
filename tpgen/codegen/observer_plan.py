"""Fixed-point plan stage: the TP observer in fixed point — its plan, proof and error bound.

The observer of :mod:`tpgen.control.observer` (issue 23, item 3), planned with the
controller's discipline (:mod:`tpgen.codegen.fixedpoint`: int32 storage, int64
accumulation, one rounding shift, then saturation). With R vertices, per-vertex
matrices M_r = [F_r, Γ_r, L_r], F_r = Φ_r − L_r C, and the observer's inputs
v = (x̂, u, y) as words,

.. math::

    \\hat x^+_i = \\operatorname{sat}\\Big(\\Big(\\sum_k K_{ik} v_k + \\mathrm{rnd}_i\\Big)
    \\gg s_i\\Big),\\qquad
    K_{ik} = G_{ik} + \\sum_{r<R} \\operatorname{hi}(w_r E_{r,ik})

with G = c_R, E_r = c_r − c_R in word ratios c_{r,ik} = M_{r,ik} · lsb_k / lsb_i (the
output word per input word): G_ik in Q(s_i), E_r,ik in Q(s_i + 2), weights in Q30 and
hi(w E) = (w · E + RND32) >> 32 (SMMLAR), every partial sum of K_ik in int32, the
accumulator in int64, rnd_i = 2^(s_i − 1) for ``rounding = "nearest"`` (round half up)
and 0 for ``"floor"``. The weights are the controller's own: its table, its lookup
(:func:`tpgen.codegen.bitexact.vertex_weights`) at the premise ω̂ = x̂'s ω word.

The words (:class:`ObserverInput`):

* x̂_j: the controller's input words (``plan.inputs``; the controller reads x̂ as it
  is), saturated to ±2^30 LSB as the controller saturates them;
* u: the controller's u word (``plan.output``), saturated to ±U;
* the encoder count n (θ = n q_θ): saturated to the counts θ's word range holds;
* the ADC code c: clamped to [0, 2^b − 1], minus mid-scale 2^(b−1) (i = (c − 2^(b−1)) q_i);

each raw sensor word is then multiplied by 2^a (``pre_shift``, exact: the largest a
that keeps it inside ±2^30), so that every input word spans its range and q_θ, q_i
(not powers of two) go into the coefficients.

The rounding shift without a signed shift: t = acc + rnd_i + 2^62 lies in (0, 2^63)
(the proof bounds |acc| + rnd_i below 2^62), so (uint64)t >> s_i − 2^(62 − s_i) is
floor((acc + rnd_i) / 2^s_i) exactly; it is saturated to the state's word range in
int64, then stored.

:func:`prove_observer` bounds every partial sum of K_ik inside int32 and every
accumulator below 2^62 over every input word (any int32 the caller passes: the inputs
are saturated first), and :func:`plan_observer` picks per state the largest s_i that
passes. :func:`dx_bound` bounds |x̂_C − x̂_float| per state from the observer's
certificate.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import asdict, dataclass

import numpy as np

from ..control.observer import ObserverCertificate, ObserverGains
from ..errors import FixedPointError, FormatVersionError
from ..model.sensors import SensorsConfig
from ..tp.transform import TPModel
from .fixedpoint import weight_error_profile
from .plan import FixedPointPlan, PlanFormatError, round_up

__all__ = ["ObserverInput", "ObserverBounds", "ObserverPlan", "OBSERVER_PLAN_FORMAT",
           "plan_observer", "prove_observer", "dx_bound", "observer_inputs",
           "word_ratios", "step_error", "BIAS", "ACC_LIMIT"]

#: The serialised observer plan's format number: bump it when a field or its meaning
#: changes.
OBSERVER_PLAN_FORMAT = 1
BIAS = 1 << 62               # the offset that makes the rounding shift unsigned
ACC_LIMIT = (1 << 62) - 1    # |acc| + rnd must stay at or below this
I32_MAX = (1 << 31) - 1
WORD_MAX = 1 << 30           # the 31-bit words: one guard bit


@dataclass(frozen=True)
class ObserverInput:
    """One input word of the observer: ``kind`` "state", "u", "encoder" or "adc".

    The caller's word is clamped to [raw_min, raw_max], ``offset`` is subtracted and
    the result multiplied by 2^pre_shift: the word v in [word_min, word_max] the law
    multiplies, worth v · ``lsb`` · 2^−pre_shift [unit]."""

    name: str
    unit: str
    kind: str
    lsb: float
    raw_min: int
    raw_max: int
    offset: int
    pre_shift: int
    word_min: int
    word_max: int

    @property
    def bound(self) -> int:
        """max |v| over every word."""
        return max(-self.word_min, self.word_max)

    @property
    def word_lsb(self) -> float:
        """What one LSB of v is worth [unit]."""
        return self.lsb * 2.0 ** -self.pre_shift


@dataclass(frozen=True)
class ObserverBounds:
    """The interval proof's bounds (absolute values, LSB): the input words, the vertex
    weights (Q30), per state and input the blended coefficient (every partial sum),
    per state the accumulator, and the accumulator's limit 2^62 − 1 − rnd."""

    input_words: tuple[int, ...]
    weight: int
    coef: tuple[tuple[int, ...], ...]
    acc: tuple[int, ...]
    acc_limit: int


@dataclass(frozen=True)
class ObserverPlan:
    """Everything the observer's C and its bit-exact model read (module docstring).

    ``inputs``: x̂ (``nx`` words), u, then the sensor words in the order of
    ``measured``. Per state i (``states``: the controller's ``inputs``' names):
    ``shift`` s_i, ``rnd`` rnd_i, ``unbias`` 2^(62 − s_i), ``acc_frac`` the
    accumulator's Q format of the state [F_i = f_i + s_i], ``out_min``/``out_max`` the
    saturation; per state and input ``G`` (Q(s_i)), per vertex r < R ``E`` (Q(s_i +
    2)), ``terms`` (the inputs with a coefficient not identically 0) and ``blend``
    (the vertices with E ≠ 0). ``coef_frac``: per state and input the coefficient's Q
    format as a value [state unit per input unit]: G_ik · 2^−coef_frac = M_R,ik (for
    a sensor word, per q · 2^−pre_shift). ``dx_bound``: per state the bound of
    :func:`dx_bound` [unit], or None without a certificate.
    """

    name: str
    nx: int
    measured: tuple[str, ...]
    states: tuple[str, ...]
    inputs: tuple[ObserverInput, ...]
    rounding: str
    rnd32: int
    shift: tuple[int, ...]
    rnd: tuple[int, ...]
    unbias: tuple[int, ...]
    acc_frac: tuple[int, ...]
    out_min: tuple[int, ...]
    out_max: tuple[int, ...]
    G: tuple[tuple[int, ...], ...]
    E: tuple[tuple[tuple[int, ...], ...], ...]
    terms: tuple[tuple[int, ...], ...]
    blend: tuple[tuple[tuple[int, ...], ...], ...]
    coef_frac: tuple[tuple[float, ...], ...]
    theta_quantum: float
    current_quantum: float | None
    adc_bits: int
    bounds: ObserverBounds | None = None
    dx_bound: tuple[float, ...] | None = None
    rho: float | None = None

    @property
    def ny(self) -> int:
        return len(self.measured)

    def to_dict(self) -> dict:
        """The JSON form, with ``format``: :data:`OBSERVER_PLAN_FORMAT`."""
        d = {"format": OBSERVER_PLAN_FORMAT}
        d.update((f.name, getattr(self, f.name)) for f in dataclasses.fields(self))
        d["inputs"] = [asdict(i) for i in self.inputs]
        d["bounds"] = None if self.bounds is None else asdict(self.bounds)
        return _plain(d)

    @classmethod
    def from_dict(cls, d: dict, *, where: str = "observer") -> ObserverPlan:
        """The plan of :meth:`to_dict`. FormatVersionError for another format,
        PlanFormatError for a missing, unknown or malformed field."""
        if isinstance(d, dict) and d.get("format") != OBSERVER_PLAN_FORMAT:
            raise FormatVersionError(where, "observer plan", d.get("format"),
                                     OBSERVER_PLAN_FORMAT, "emit the module again")
        try:
            if not isinstance(d, dict):
                raise TypeError("the observer plan must be an object")
            kw = {k: _tuples(v) for k, v in d.items() if k != "format"}
            kw["inputs"] = tuple(ObserverInput(**i) for i in d["inputs"])
            kw["bounds"] = ObserverBounds(**_tuples(d["bounds"])) if d["bounds"] else None
            return cls(**kw)
        except (KeyError, TypeError, AttributeError) as exc:
            raise PlanFormatError(f"{type(exc).__name__}: {exc}") from None


def _tuples(v):
    if isinstance(v, list):
        return tuple(_tuples(x) for x in v)
    if isinstance(v, dict):
        return {k: _tuples(x) for k, x in v.items()}
    return v


def _plain(v):
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    return v


def _sensor_word(name: str, unit: str, kind: str, lsb: float, lo: int, hi: int,
                 offset: int) -> ObserverInput:
    """A sensor word clamped to [lo, hi] (inside int32), minus ``offset``, times the
    largest 2^a that keeps it inside ±2^30 (a = 0 for a wider range)."""
    lo, hi = max(lo, -(1 << 31)), min(hi, I32_MAX)
    span = max(offset - lo, hi - offset, 1)
    a = max(0, 30 - span.bit_length())
    while span << (a + 1) <= WORD_MAX:
        a += 1
    return ObserverInput(name=name, unit=unit, kind=kind, lsb=float(lsb), raw_min=lo,
                         raw_max=hi, offset=offset, pre_shift=a,
                         word_min=(lo - offset) << a, word_max=(hi - offset) << a)


def observer_inputs(plan: FixedPointPlan, sensors: SensorsConfig) -> tuple[ObserverInput, ...]:
    """The observer's input words: the controller's state words x̂, its u word, and
    the raw sensor words of ``sensors.measured`` (module docstring).

    Raises
    ------
    FixedPointError
        ω is measured (no raw sensor word: key ``sensors.measured``), or the ADC's
        full scale is not set (``sensors.current_full_scale``).
    """
    n = plan.n_measured
    out = []
    for i in plan.inputs[:n]:
        out.append(ObserverInput(name=i.name, unit=i.unit, kind="state",
                                 lsb=2.0 ** -i.frac_bits, raw_min=i.sat_min,
                                 raw_max=i.sat_max, offset=0, pre_shift=0,
                                 word_min=i.sat_min, word_max=i.sat_max))
    o = plan.output
    out.append(ObserverInput(name="u", unit=o.unit, kind="u", lsb=2.0 ** -o.frac_bits,
                             raw_min=-o.sat_q, raw_max=o.sat_q, offset=0, pre_shift=0,
                             word_min=-o.sat_q, word_max=o.sat_q))
    for name in sensors.measured:
        if name == "theta":
            th = plan.inputs[0]
            q, lsb = sensors.theta_quantum, 2.0 ** -th.frac_bits
            hi = math.floor(th.sat_max * lsb / q)
            lo = math.ceil(th.sat_min * lsb / q)
            out.append(_sensor_word("encoder", "count", "encoder", q, lo, hi, 0))
        elif name == "current":
            if sensors.current_quantum is None:
                raise FixedPointError("sensors.current_full_scale", "the ADC's full scale "
                                      "must be known to scale its code")
            b = sensors.adc_bits
            out.append(_sensor_word("adc", "code", "adc", sensors.current_quantum, 0,
                                    (1 << b) - 1, 1 << (b - 1)))
        else:
            raise FixedPointError("sensors.measured", f"the fixed-point observer reads "
                                  f"the encoder and the ADC; a measured {name} has no "
                                  "sensor word")
    return tuple(out)


def word_ratios(obs: ObserverGains, plan: FixedPointPlan,
                inputs: tuple[ObserverInput, ...]) -> np.ndarray:
    """c (R, nx, m): per vertex the observer's matrix [Φ_r − L_r C, Γ_r, L_r] in
    output words per input word, M_r,ik · lsb_k 2^−a_k / lsb_i."""
    Phi, Gam, L, C = (np.asarray(a, dtype=float) for a in (obs.Phi, obs.Gamma, obs.L, obs.C))
    M = np.concatenate([Phi - L @ C, Gam, L], axis=2)
    n = plan.n_measured
    out_lsb = np.array([2.0 ** -i.frac_bits for i in plan.inputs[:n]])
    in_lsb = np.array([i.word_lsb for i in inputs])
    return M * in_lsb[None, None, :] / out_lsb[None, :, None]


def _q(v: float, f: int) -> int:
    return int(np.floor(v * 2.0 ** f + 0.5))


def _weight_bound(plan: FixedPointPlan) -> int:
    """The largest |w_r| (Q30) of a vertex weight the blend reads (r < R): the
    controller's proved table bound."""
    if plan.bounds is None:
        raise FixedPointError("fixedpoint", "the controller's plan has no proof")
    return int(max(plan.bounds.weights))


def _row_bounds(G, E, blend, V, wb: int) -> tuple[list[int], int]:
    """Per input the bound of every partial sum of K_k = G_k + Σ_r hi(w_r E_rk), and
    the accumulator's bound Σ_k |K_k| V_k. OverflowError past int32."""
    kb = []
    for k in range(len(G)):
        b = abs(G[k])
        for r in blend[k]:
            b += (wb * abs(E[r][k]) + (1 << 32) - 1) >> 32
        if b > I32_MAX:
            raise OverflowError("blended coefficient")
        kb.append(b)
    return kb, sum(b * v for b, v in zip(kb, V))


def prove_observer(op: ObserverPlan, plan: FixedPointPlan) -> ObserverBounds:
    """Interval bounds of every intermediate over every input word.

    Checked: the coefficients G, E (int32), every partial sum of each blended K_ik
    (int32, with the controller's proved weight bound), and per state |acc| + rnd_i
    ≤ 2^62 − 1, so acc + rnd_i + 2^62 lies in (0, 2^63) (the unsigned rounding shift)
    and the sum of the products never leaves int64. Raises OverflowError naming what
    would overflow.
    """
    V = [i.bound for i in op.inputs]
    wb = _weight_bound(plan) if any(any(b) for b in op.blend) else 0
    coef, acc = [], []
    for i in range(op.nx):
        Ei = [[e[i][k] for k in range(len(V))] for e in op.E]
        if any(abs(v) > I32_MAX for v in op.G[i]) or any(abs(v) > I32_MAX
                                                          for row in Ei for v in row):
            raise OverflowError(f"coefficient of {op.states[i]}")
        kb, a = _row_bounds(op.G[i], Ei, op.blend[i], V, wb)
        if a + op.rnd[i] > ACC_LIMIT:
            raise OverflowError(f"accumulator of {op.states[i]}")
        coef.append(tuple(kb))
        acc.append(a)
    return ObserverBounds(input_words=tuple(V), weight=wb, coef=tuple(coef),
                          acc=tuple(acc), acc_limit=ACC_LIMIT - max(op.rnd))


def _state_row(c: np.ndarray, s: int) -> tuple:
    """G_i (Q(s)), E_r,i (Q(s + 2)), the inputs with a term and the blend of row i."""
    R, m = c.shape
    G = tuple(_q(c[-1, k], s) for k in range(m))
    E = tuple(tuple(_q(c[r, k] - c[-1, k], s + 2) for k in range(m)) for r in range(R - 1))
    blend = tuple(tuple(r for r in range(R - 1) if E[r][k]) for k in range(m))
    terms = tuple(k for k in range(m) if G[k] or blend[k])
    return G, E, blend, terms


def _choose_shift(c: np.ndarray, V: list[int], wb: int, rounding: str,
                  key: str) -> tuple[int, tuple]:
    """The largest shift s whose row passes the proof (finest coefficients)."""
    for s in range(62, -1, -1):
        G, E, blend, terms = _state_row(c, s)
        if any(abs(v) > I32_MAX for v in G) or any(abs(v) > I32_MAX for r in E for v in r):
            continue
        rnd = (1 << (s - 1)) if rounding == "nearest" and s > 0 else 0
        try:
            _, a = _row_bounds(G, E, blend, V, wb)
        except OverflowError:
            continue
        if a + rnd <= ACC_LIMIT:
            return s, (G, E, blend, terms, rnd)
    raise FixedPointError(key, "no accumulator format of the observer keeps every "
                          "intermediate inside int32/int64: a coefficient is too large "
                          "for this state's word (widen the state's range)")


def plan_observer(plan: FixedPointPlan, model: TPModel, obs: ObserverGains,
                  sensors: SensorsConfig,
                  cert: ObserverCertificate | None = None) -> ObserverPlan:
    """The fixed-point plan of the TP observer beside the controller's plan.

    Parameters
    ----------
    plan : FixedPointPlan
        The controller's plan: x̂'s formats (``plan.inputs``), u's, the weight table.
    model : TPModel
        The TP model of the design (its weights: the bound's table error).
    obs : ObserverGains
        The observer (Φ_r, Γ_r, L_r, C in flat vertex order, at the controller's T).
    sensors : SensorsConfig
        The encoder's q_θ, the ADC's bits and full scale (set: see
        :func:`tpgen.control.output_feedback.resolved_sensors`).
    cert : ObserverCertificate, optional
        The observer's certificate; with a common P, ``dx_bound`` is filled.

    Raises
    ------
    FixedPointError
        No shift passes the proof for a state (key ``fixedpoint.<state>``), a sensor
        has no word (``sensors.measured``, ``sensors.current_full_scale``), or the
        model is not one the controller's table serves (``tp``).
    """
    if len(plan.luts) != 1:
        raise FixedPointError("tp", "the fixed-point observer reads one weight table "
                              "(one scheduling parameter)")
    n = plan.n_measured
    R = plan.n_vertices
    if obs.L.shape[0] != R or obs.Phi.shape[1] != n:
        raise FixedPointError("sensors", "the observer and the controller's plan are of "
                              "different models")
    if not math.isclose(obs.sample_time, plan.sample_time, rel_tol=1e-12):
        raise FixedPointError("sensors", f"the observer is sampled at {obs.sample_time:g} "
                              f"s, the controller at {plan.sample_time:g} s")
    inputs = observer_inputs(plan, sensors)
    c = word_ratios(obs, plan, inputs)
    V = [i.bound for i in inputs]
    wb = _weight_bound(plan) if R > 1 else 0
    rows = [_choose_shift(c[:, i, :], V, wb, plan.rounding,
                          f"fixedpoint.{plan.inputs[i].name}") for i in range(n)]
    shift = tuple(s for s, _ in rows)
    M_lsb = [i.word_lsb for i in inputs]
    op = ObserverPlan(
        name=plan.name, nx=n, measured=tuple(sensors.measured),
        states=tuple(i.name for i in plan.inputs[:n]), inputs=inputs,
        rounding=plan.rounding, rnd32=plan.rnd32, shift=shift,
        rnd=tuple(r[4] for _, r in rows), unbias=tuple(1 << (62 - s) for s in shift),
        acc_frac=tuple(plan.inputs[i].frac_bits + shift[i] for i in range(n)),
        out_min=tuple(i.sat_min for i in plan.inputs[:n]),
        out_max=tuple(i.sat_max for i in plan.inputs[:n]),
        G=tuple(r[0] for _, r in rows),
        E=tuple(tuple(rows[i][1][1][r] for i in range(n)) for r in range(R - 1)),
        blend=tuple(r[2] for _, r in rows), terms=tuple(r[3] for _, r in rows),
        coef_frac=tuple(tuple(shift[i] + math.log2(M_lsb[k] / 2.0 ** -plan.inputs[i].frac_bits)
                              for k in range(len(inputs))) for i in range(n)),
        theta_quantum=float(sensors.theta_quantum),
        current_quantum=(None if sensors.current_quantum is None
                         else float(sensors.current_quantum)),
        adc_bits=int(sensors.adc_bits))
    op = dataclasses.replace(op, bounds=prove_observer(op, plan))
    if cert is None or not cert.certified:
        return op
    return dataclasses.replace(op, dx_bound=dx_bound(op, plan, model, obs, cert),
                               rho=float(cert.rho))


def _weight_error_profile(plan: FixedPointPlan, model: TPModel) -> tuple[np.ndarray, np.ndarray]:
    """:func:`tpgen.codegen.fixedpoint.weight_error_profile` on ω̂'s word, the larger
    |ω̂| of each interval in LSB of that word."""
    inp = plan.inputs[plan.sched[0]]
    e2, om = weight_error_profile(plan, model, inp, max(-inp.min, inp.max))
    return e2, om / 2.0 ** -inp.frac_bits


def step_error(op: ObserverPlan, plan: FixedPointPlan, model: TPModel,
               obs: ObserverGains) -> np.ndarray:
    """ε (nx,): the bound of one step's |x̂_C⁺ − x̂_float⁺| from the same x̂, u, y and
    premise word [state units].

    Per state i the sum, over the input words' ranges V_k, of: the coefficients'
    quantisation |G_ik 2^−s_i − c_R,ik| V_k + w_max |E_r,ik 2^−(s_i+2) − (c_r − c_R)_ik| V_k;
    the blend's roundings (one per hi(w_r E_r,ik): ½, with floor 1, LSB of K_ik, times
    V_k); the weight table's error times |Σ_k (c_r − c_R)_ik v_k|, bounded between
    neighbouring premise values by the larger table error of the two ends plus
    ``rounding_slack`` times (|c_r − c_R|_i,ω |ω̂| + the other inputs' V_k), as
    ``du_bound`` does; and the output's rounding (½ LSB, with floor 1), all times the
    state's LSB.
    """
    c = word_ratios(obs, plan, op.inputs)
    V = np.array([i.bound for i in op.inputs], dtype=float)
    R = c.shape[0]
    step = 0.5 if op.rounding == "nearest" else 1.0
    wtop = op.bounds.weight / 2.0 ** 30 if op.bounds is not None else 1.0
    j = plan.sched[0]
    e2, om = _weight_error_profile(plan, model) if R > 1 else (None, None)
    eps = []
    for i in range(op.nx):
        s = op.shift[i]
        G = np.array(op.G[i], dtype=float) * 2.0 ** -s
        t = float(np.abs(G - c[-1, i]) @ V)
        for r in range(R - 1):
            D = np.abs(c[r, i] - c[-1, i])
            E = np.array(op.E[r][i], dtype=float) * 2.0 ** -(s + 2)
            t += wtop * float(np.abs(E - c[r, i] + c[-1, i]) @ V)
            t += float(np.max(e2[:, r] * (D[j] * om + float(D @ V) - D[j] * V[j])))
        t += step * 2.0 ** -s * float(sum(len(op.blend[i][k]) * V[k] for k in range(len(V))))
        t += step
        eps.append(t * 2.0 ** -plan.inputs[i].frac_bits)
    return np.array(eps)


def dx_bound(op: ObserverPlan, plan: FixedPointPlan, model: TPModel, obs: ObserverGains,
             cert: ObserverCertificate | None) -> tuple[float, ...] | None:
    """Guaranteed |x̂_C − x̂_float| per state [state units], or None without a common P.

    x̂_float is the float observer scheduled on the C's own premise sequence (the
    weights w^TP(ω̂_C,k) at the value of the C's ω̂ word, the TP model's, not the
    table's) and fed the same u and y (the values of the words the C reads, after its
    clamps), from the same x̂_0. The difference then obeys a linear recursion,

    .. math::

        \\delta_{k+1} = \\sum_r w_r(\\hat\\omega_{C,k}) F_r \\delta_k + \\varepsilon_k,
        \\qquad |\\varepsilon_{k,i}| \\le \\bar\\varepsilon_i

    (:func:`step_error`), and the certificate's P and ρ (F_r = Φ_r − L_r C:
    ‖Σ_r w_r F_r δ‖_P ≤ ρ ‖δ‖_P for every convex blend) give, with δ_0 = 0,
    ‖δ_k‖_P ≤ max_{|ε_i| ≤ ε̄_i} ‖ε‖_P / (1 − ρ) for every k, and per state
    |δ_i| ≤ ‖δ‖_P · sqrt((P⁻¹)_ii).

    Assumptions: x̂_C⁺ never saturates (the estimate stays inside the words' range:
    the saturation is not modelled), and the inputs are the clamped words. Without a
    certificate (``cert`` None or of kind "none") there is no bound: None.
    """
    if cert is None or not cert.certified or op.bounds is None:
        return None
    P = np.asarray(cert.P, dtype=float)
    eps = step_error(op, plan, model, obs)
    corners = np.array(np.meshgrid(*[[-1.0, 1.0]] * op.nx)).reshape(op.nx, -1).T * eps
    e_p = float(np.sqrt(np.max(np.einsum("ki,ij,kj->k", corners, P, corners))))
    d_p = e_p / (1.0 - float(cert.rho))
    per = d_p * np.sqrt(np.diag(np.linalg.inv(P)))
    return tuple(round_up(float(v), 6) for v in per)
