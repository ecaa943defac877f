"""Verify stage: the one verdict of a closed-loop run (SIL, the sweep's runs, PIL, HIL).

C that agrees with its float reference proves nothing about a loop that does not settle,
so every verification run is also judged on its own trajectory by :func:`judge`:

``converged`` / ``tracked`` (pass)
    The position error e = θ − θ_ref stays inside the band over the whole *tail window*,
    no state oscillates there, the command is not held at the actuator limit, and (a
    certified module) V decays at the certified rate.
``limit cycle`` (fail)
    A state oscillates in the tail window with an amplitude above its floor and does
    not decay between the two halves of the window; amplitude per state and period.
``inconclusive`` (fail)
    The run is too short to decide: the error is outside the band but still shrinking
    (or still moving), with no cycle; the duration that would decide, estimated from the
    decay over the tail.
``diverged`` (fail)
    A state is not finite, or the error in the tail is larger than the initial one,
    outside the band, and still growing (a frozen error is ``stuck``, one inside the
    band judged by the band).
``stuck`` / ``not tracked`` (fail)
    The error is outside the band and no longer changes (settled at an offset), or the
    command is held at the actuator limit over the whole tail and the error does not
    shrink (the loop cannot move).
``decay too slow`` (fail)
    A certified module whose V = xᵀPx on the plant decays slower than 0.9 × the
    certified rate (:func:`decay_check`).

Definitions (the constants below):

* tail window: the last :data:`TAIL_FRACTION` (20 %) of the samples, at least
  :data:`TAIL_MIN_SAMPLES`; its two halves are compared;
* band on e: ± max(:data:`BAND_REL` · scale, :data:`BAND_LSB` LSB of θ's input word),
  scale = |θ0| (regulation) or the reference's size (tracking: the step, or the ramp's
  travel), at least :data:`SCALE_MIN`;
* oscillation floor of state j: :data:`OSC_FLOOR_LSB` LSB of its input word (an
  observer module: at least its sensors' noise floor, ``judge(osc_floors=)``);
* with sensor noise, a limit cycle also repeats itself: the normalised
  autocorrelation of the state over its own period, less that over half of it
  (:func:`periodicity`), is at least :data:`PERIODIC_MIN`.
  Measured on the walk-through motor: the cycles of a bad observer and of a current
  offset give 0.78–0.99 (the noise on top or not), the motion the sensor noise drives
  in a loop that converges without it below 0.01, whatever its amplitude. (A noisy
  run can still hide a cycle of its loop: :func:`tpgen.verify.observer_loop.noise_free`
  runs the loop again without the noise.)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
from numpy.typing import ArrayLike

from ..codegen.manifest import Module
from ..codegen.plan import round_up
from ..model.config import MAX_SAMPLES
from ..model.servo import STATE_NAMES

__all__ = ["Verdict", "judge", "judge_module_run", "decay_check", "limit_cycle", "VERDICTS",
           "PASSING",
           "TAIL_FRACTION", "TAIL_MIN_SAMPLES", "BAND_REL", "BAND_LSB", "OSC_FLOOR_LSB",
           "MIN_TOGGLES", "U_FLOOR_LSB", "SUSTAIN_RATIO", "PERIODIC_MIN", "periodicity",
           "last_bit_dither",
           "DECAY_TOLERANCE", "SCALE_MIN",
           "RUN_DECAY_FACTOR", "CERTIFIED_CASES"]

TAIL_FRACTION = 0.2      # the tail window: the last 20 % of the run ...
TAIL_MIN_SAMPLES = 200   # ... and at least this many samples
BAND_REL = 0.01          # the band on e: 1 % of the scale ...
BAND_LSB = 4             # ... and at least 4 LSB of theta's input word
SCALE_MIN = 1e-3         # rad: the smallest scale (a run from theta0 = 0)
OSC_FLOOR_LSB = 4        # an oscillation counts above 4 LSB of its state's input word
MIN_TOGGLES = 3          # ... that crosses the middle of its range 3 times per half
U_FLOOR_LSB = 2          # ... while the command swings by more than 2 LSB of its word
SUSTAIN_RATIO = 0.9      # ... and keeps 90 % of its amplitude from half to half
PERIODIC_MIN = 0.5       # with sensor noise: ... and repeats itself (autocorrelation)
RUN_DECAY_FACTOR = 1.5   # inconclusive: the tail's decay unless 1.5 x slower than the run's
DECAY_TOLERANCE = 0.9    # the measured decay must reach 0.9 x the certified rate
#: every verdict, and the two that pass
VERDICTS = ("converged", "tracked", "limit cycle", "inconclusive", "diverged", "stuck",
            "not tracked", "decay too slow")
PASSING = ("converged", "tracked")
#: the cases a module's certificate speaks for: regulation to 0 and the step (the
#: equilibrium is the origin of (e, ω, i[, z])); not the ramp, not the linear variant
CERTIFIED_CASES = ("nm-tp", "step")
_LABEL = {"theta": "theta", "omega": "omega", "current": "i"}
_UNIT = {"theta": "rad", "omega": "rad/s", "current": "A"}


@dataclass(frozen=True)
class Verdict:
    """The verdict of one closed-loop run (:func:`judge`).

    Attributes
    ----------
    verdict : str
        One of :data:`VERDICTS`.
    reason : str or None
        Why it does not pass (None when it passes).
    band : float
        Half-width of the band on e [rad].
    tail_s, tail_samples : float, int
        The tail window.
    amplitude : dict or None
        Limit cycle: half the peak-to-peak of each state in the tail's second half
        (trend removed), by :data:`tpgen.model.servo.STATE_NAMES`.
    period : float or None
        Limit cycle: its period [s].
    settling_time : float or None
        The first time from which |e| stays inside the band [s] (None: never).
    overshoot : float or None
        The largest error on the far side of the target, as a fraction of the scale.
    needs_duration : float or None
        Inconclusive: the run length that would decide [s].
    decay : dict or None
        The certificate check (:func:`decay_check`), when it applied.
    dither : dict or None
        A pass whose tail moves while every sensor only toggles its last bit
        (:func:`last_bit_dither`): ``amplitude`` per state and ``period``, as a limit
        cycle's.
    noise_free : bool
        A limit cycle found in the same loop run without the sensor noise
        (:func:`tpgen.verify.observer_loop.noise_free`): ``amplitude`` and ``period``
        are that run's.
    """

    verdict: str
    reason: str | None
    tracking: bool
    band: float
    scale: float
    tail_s: float
    tail_samples: int
    final_error: float
    amplitude: dict | None = None
    period: float | None = None
    settling_time: float | None = None
    overshoot: float | None = None
    needs_duration: float | None = None
    decay: dict | None = field(default=None)
    dither: dict | None = None
    noise_free: bool = False

    @property
    def passed(self) -> bool:
        return self.verdict in PASSING

    def __str__(self) -> str:
        """``converged (band ±0.001 rad, tail 6 s)``, ``LIMIT CYCLE (theta ±…)``, …"""
        v = self.verdict
        if v in PASSING:
            d = "" if self.dither is None else (
                "; the sensors toggle their last bit: " + ", ".join(
                    f"{_LABEL[k]} +-{a:.3g} {_UNIT[k]}"
                    for k, a in self.dither["amplitude"].items()))
            return (f"{v} (band +-{self.band:.3g} rad, tail {self.tail_s:.3g} s = "
                    f"{self.tail_samples} samples{d})")
        if v == "limit cycle":
            amp = ", ".join(f"{_LABEL[k]} +-{a:.3g} {_UNIT[k]}"
                            for k, a in self.amplitude.items())
            quiet = " without the sensor noise" if self.noise_free else ""
            return f"LIMIT CYCLE{quiet} ({amp}, period {self.period:.3g} s)"
        if v == "inconclusive":
            d = round_up(self.needs_duration, 2)
            return f"INCONCLUSIVE (needs about {d:g} s; run with --duration {d:g})"
        return f"{v.upper()} ({self.reason})"

    @property
    def detail(self) -> str:
        """:meth:`__str__`, with the reason of an inconclusive run after a colon."""
        return f"{self}: {self.reason}" if self.verdict == "inconclusive" else str(self)

    def summary(self) -> dict:
        """The JSON fields of the verdict (the ``loop`` entry of a run's summary)."""
        return {"verdict": self.verdict, "pass": self.passed, "text": str(self),
                "reason": self.reason,
                "band_rad": self.band, "scale_rad": self.scale, "tail_s": self.tail_s,
                "tail_samples": self.tail_samples, "final_abs_error": self.final_error,
                "amplitude": self.amplitude, "period_s": self.period,
                "settling_time_s": self.settling_time, "overshoot": self.overshoot,
                "needs_duration_s": (None if self.needs_duration is None else
                                     round_up(self.needs_duration, 2)),
                "decay": self.decay, "dither": self.dither, "noise_free": self.noise_free}


def _tail_start(m: int) -> int:
    """Index of the first sample of the tail window of m samples."""
    n = max(math.ceil(TAIL_FRACTION * m), TAIL_MIN_SAMPLES)
    return max(0, m - n)


def _reversals(s: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """(indices, values) of the extrema where ``s`` reverses direction by more than
    ``h`` (a zigzag with hysteresis h): a monotone signal, however curved or stepped,
    has none."""
    d = np.diff(s)
    nz = np.flatnonzero(d)
    if nz.size < 2:
        return np.empty(0, dtype=int), np.empty(0)
    sg = np.sign(d[nz])
    turn = nz[1:][sg[1:] != sg[:-1]]            # local extrema (plateaus: their end)
    cand = np.concatenate([[0], turn, [s.size - 1]])
    v = s[cand]
    idx, val = [], []
    hi = lo = float(v[0])
    k_hi = k_lo = 0
    up = None                                   # the direction, once the swing exceeds h
    for k in range(1, v.size):
        x = float(v[k])
        if up is None:
            if x > hi:
                hi, k_hi = x, k
            if x < lo:
                lo, k_lo = x, k
            if hi - lo > h:
                up = k_hi > k_lo
                k_ext, v_ext = (k_hi, hi) if up else (k_lo, lo)
        elif (x > v_ext) if up else (x < v_ext):
            k_ext, v_ext = k, x
        elif abs(x - v_ext) > h:
            idx.append(cand[k_ext])
            val.append(v_ext)
            up, k_ext, v_ext = not up, k, x
    return np.asarray(idx, dtype=int), np.asarray(val)


def _half_oscillation(s: np.ndarray, t: np.ndarray, floor: float
                      ) -> tuple[float, np.ndarray]:
    """(amplitude, times of the reversals) of one half of a tail window: the
    reversals of direction by more than max(floor, a quarter of the peak-to-peak);
    amplitude = half the median swing between successive reversals (half the
    peak-to-peak when the state does not reverse)."""
    if s.size < 3:
        return 0.0, np.empty(0)
    ptp = float(s.max() - s.min())
    k, v = _reversals(s, max(floor, 0.25 * ptp))
    if k.size < 2:
        return 0.5 * ptp, t[k]
    return 0.5 * float(np.median(np.abs(np.diff(v)))), t[k]


def periodicity(s: ArrayLike, period: float) -> float:
    """How much ``s`` repeats itself with a period of ``period`` samples:
    r(P) − max(0, r(P/2)), with r(k) = Σ (s_i − s̄)(s_{i+k} − s̄) / Σ (s_i − s̄)² the
    normalised autocorrelation, r(P) its largest and r(P/2) its smallest value over the
    integer lags within ±10 % of P and of P/2 (a period measured from a few reversals
    is not exact).

    About 1 for a periodic signal of that period (correlated with itself one period
    on, anti-correlated half a period on: a sine, a square wave, a sawtooth or a pulse
    train); about 0 for noise that forgets itself within a period, and for a slow
    drift, which is correlated with itself at both lags; 0 for a constant or a lag
    beyond the window.

    >>> t = np.arange(2000)
    >>> round(periodicity(np.sin(2 * np.pi * t / 40), 41), 2)
    0.98
    >>> noise = np.random.default_rng(0).standard_normal(2000)
    >>> bool(abs(periodicity(noise, 40)) < 0.1), bool(periodicity(np.cumsum(noise), 40) < 0.2)
    (True, True)
    """
    s = np.asarray(s, dtype=float)
    s = s - s.mean()
    den = float(s @ s)

    def r(lo: float, hi: float, pick) -> float | None:
        ks = range(max(1, math.floor(lo)), min(s.size - 1, math.ceil(hi)) + 1)
        return pick(float(s[:-k] @ s[k:]) / den for k in ks) if ks else None

    if not den > 0:
        return 0.0
    full, half = r(0.9 * period, 1.1 * period, max), r(0.45 * period, 0.55 * period, min)
    return 0.0 if full is None or half is None else full - max(0.0, half)


def limit_cycle(x: ArrayLike, t: ArrayLike, floors: Sequence[float], *,
                noisy: bool = False) -> dict | None:
    """A sustained oscillation in a tail window, or None.

    Parameters
    ----------
    x : array_like, shape (M, S)
        The states over the tail window.
    t : array_like, shape (M,)
        Their times [s].
    floors : sequence of float
        Per state, the amplitude an oscillation must exceed.
    noisy : bool
        The run has sensor noise: an oscillation must also repeat itself.

    Returns
    -------
    dict or None
        ``{"amplitude": {state: a}, "period": T, "state": name}``: the amplitude of
        every state in the second half, the period of the state that cycles clearest
        (largest amplitude over its floor).

    Notes
    -----
    State j cycles when in each half of the window it reverses direction at least
    :data:`MIN_TOGGLES` times by more than max(floor, ¼ of its peak-to-peak there) (a
    zigzag: a monotone drift, a curve or a staircase of quantised steps never
    reverses), its amplitude a (half the median swing between reversals) in the second
    half exceeds its floor, and a₂ ≥ :data:`SUSTAIN_RATIO` · a₁ (it does not decay).
    The period is 2 (t_last − t_first)/(n − 1) over the n reversals of the second half.
    With ``noisy``, the state's :func:`periodicity` over the second half at that period
    must also be at least :data:`PERIODIC_MIN`: noise drives reversals and swings above
    any fixed floor now and then (the motion grows where friction lets go), but does
    not repeat itself; a limit cycle does, with noise on top or not.
    """
    x = np.asarray(x, dtype=float)
    t = np.asarray(t, dtype=float)
    h = x.shape[0] // 2
    amps, best = {}, None
    for j, name in enumerate(STATE_NAMES[:x.shape[1]]):
        a1, c1 = _half_oscillation(x[:h, j], t[:h], floors[j])
        a2, c2 = _half_oscillation(x[h:, j], t[h:], floors[j])
        amps[name] = a2
        if (len(c1) >= MIN_TOGGLES and len(c2) >= MIN_TOGGLES and a2 > floors[j]
                and a2 >= SUSTAIN_RATIO * a1):
            period = 2.0 * float(c2[-1] - c2[0]) / (len(c2) - 1)
            if noisy and periodicity(x[h:, j], period / float(t[1] - t[0])) < PERIODIC_MIN:
                continue
            score = a2 / max(floors[j], 1e-300)
            if best is None or score > best[0]:
                best = (score, period, name)
    if best is None:
        return None
    return {"amplitude": amps, "period": best[1], "state": best[2]}


def decay_check(x: ArrayLike, t: ArrayLike, certificate: dict | None,
                lsb: Sequence[float], z: ArrayLike | None = None) -> dict | None:
    """The measured decay of V = xᵀPx on a run against a module's certificate.

    Parameters
    ----------
    x : array_like, shape (M, 3)
        The run's states (e = θ − θ_ref, ω, i) at the samples.
    t : array_like, shape (M,)
        Their times [s], t[0] = 0.
    certificate : dict or None
        The manifest's ``certificate``: ``verdict``, ``decay_rate`` [1/s], ``P`` (on
        (θ, ω, i), or (e, ω, i, z) with integral action), ``floor`` (V level, may be
        None) and ``region`` (the V level below which no vertex gain saturates: the
        certificate is for the unsaturated loop; may be None).
    lsb : sequence of float
        The LSB of each state's input word (θ, ω, i[, z]).
    z : array_like, shape (M,), optional
        The integrator's value at the samples (a 4×4 P).

    Returns
    -------
    dict or None
        None when nothing is claimed (not certified, or no P); else
        ``certified_rate``, ``required_rate`` (0.9 ×), ``measured_rate`` (None when no
        sample is above the floor), ``at_s`` (where the minimum is), ``floor``,
        ``from_s`` (where the run enters the region: the measurement starts there),
        ``samples`` (above the floor), ``ok`` and, when the check could not run,
        ``skipped`` (why; ``ok`` is then True).

    Notes
    -----
    .. math:: \\alpha_{meas} = \\min_{k \\ge 1,\\ V_k > V_f}
              \\frac{-\\ln(V_k / V_0)}{2 t_k} \\ \\ge\\ 0.9\\,\\alpha

    V_f = max(floor, λ_max(P) Σ_j (4 LSB_j)²): below a few LSB of every input word the
    quantised loop cannot show a decay, whatever the certificate's own floor. A run that
    starts outside the certificate's ``region`` (where a gain saturates u) is measured
    from the first sample inside it (k = 0 and t = 0 there).
    """
    c = certificate if isinstance(certificate, dict) else {}
    rate, P = c.get("decay_rate"), c.get("P")
    if c.get("verdict") != "certified" or P is None or not rate:
        return None
    P = np.asarray(P, dtype=float)
    X = np.asarray(x, dtype=float)
    out = {"certified_rate": float(rate), "required_rate": DECAY_TOLERANCE * float(rate),
           "measured_rate": None, "at_s": None, "floor": None, "samples": 0, "ok": True}
    if P.shape[0] == X.shape[1] + 1 and z is not None:
        X = np.column_stack([X, np.asarray(z, dtype=float)])
    if P.shape != (X.shape[1], X.shape[1]) or len(lsb) < X.shape[1]:
        out["skipped"] = f"P is {P.shape[0]}x{P.shape[1]}, the run has {X.shape[1]} states"
        return out
    t = np.asarray(t, dtype=float)
    V = np.einsum("ki,ij,kj->k", X, P, X)
    q = OSC_FLOOR_LSB * np.asarray(lsb[:X.shape[1]], dtype=float)
    floor = max(float(c.get("floor") or 0.0),
                float(np.linalg.eigvalsh(0.5 * (P + P.T))[-1] * np.dot(q, q)))
    out["floor"] = floor
    k0 = _region_start(V, c.get("region"))
    if k0 is None:
        out["skipped"] = (f"V never enters the certified region V <= {c['region']:.3g} "
                          "(where u does not saturate)")
        return out
    out["from_s"] = float(t[k0])
    V, t = V[k0:], t[k0:] - t[k0]
    if not V[0] > floor:
        out["skipped"] = f"V(x0) = {V[0]:.3g} is not above the floor {floor:.3g}"
        return out
    k = np.flatnonzero((V > floor) & (t > 0))
    out["samples"] = int(k.size)
    if k.size:
        r = -np.log(V[k] / V[0]) / (2.0 * t[k])
        j = int(np.argmin(r))
        out.update(measured_rate=float(r[j]), at_s=float(t[k[j]]) + out["from_s"],
                   ok=bool(r[j] >= out["required_rate"]))
    return out


def _region_start(V: np.ndarray, region: float | None) -> int | None:
    """The first sample with V inside the certificate's region (0 without a region;
    None when the run never enters it)."""
    if region is None or V[0] <= region:
        return 0
    inside = np.flatnonzero(V <= region)
    return int(inside[0]) if inside.size else None


def judge(x: ArrayLike, u: ArrayLike, sample_time: float, *, u_max: float,
          lsb: Sequence[float], reference: ArrayLike | None = None,
          scale: float | None = None, u_lsb: float = 0.0, certificate: dict | None = None,
          z: ArrayLike | None = None, max_duration: float | None = None,
          osc_floors: Sequence[float] | None = None,
          sensor_words: ArrayLike | None = None) -> Verdict:
    """Judge a sampled closed-loop run of the servo (see the module docstring).

    Parameters
    ----------
    x : array_like, shape (M, 3)
        States (θ [rad], ω [rad/s], i [A]) at t_k = k·Ts, k = 0 … M − 1 (the run ends
        at the first non-finite state).
    u : array_like, shape (N,)
        The commands applied [V].
    sample_time : float
        Ts [s].
    u_max : float
        Actuator limit [V].
    lsb : sequence of float
        LSB of the input word of θ, ω, i (and z) [units of the state]: the floors.
    reference : array_like, shape (M,), optional
        θ_ref at the samples (a tracking run); None: regulation to θ = 0.
    scale : float, optional
        The size the band is relative to [rad]; default max(|e(0)|, |θ_ref(T)|,
        :data:`SCALE_MIN`).
    u_lsb : float
        LSB of the command [V]: |u| within 1 LSB of u_max is at the limit.
    certificate : dict, optional
        A module's certificate (:func:`decay_check`); None: no decay check.
    z : array_like, shape (M,), optional
        The integrator's values (integral action), for a 4×4 P.
    max_duration : float, optional
        The longest run there may be [s] (an inconclusive verdict says when it needs more).
    osc_floors : sequence of float, optional
        Per state, the limit cycle's floor from the sensors' noise (:func:`_osc_floors`);
        given, the run is noisy and a limit cycle must also repeat itself
        (:func:`limit_cycle`'s ``noisy``).
    sensor_words : array_like, shape (N, p), optional
        The sensors' words the loop read (an observer module): a cycle while every one
        of them only toggles its last bit is the sensors' resolution
        (:func:`last_bit_dither`).

    Returns
    -------
    Verdict
    """
    x, u = np.asarray(x, dtype=float).reshape(-1, 3), np.asarray(u, dtype=float).ravel()
    m = x.shape[0]
    if m == 0 or not sample_time > 0:
        raise ValueError("judge: an empty run")
    t, tracking = np.arange(m) * float(sample_time), reference is not None
    r = np.zeros(m) if reference is None else np.asarray(reference, dtype=float).ravel()[:m]
    e = x[:, 0] - r
    scale = max(abs(float(e[0])), abs(float(r[-1])), SCALE_MIN) if scale is None else scale
    band = max(BAND_REL * scale, BAND_LSB * float(lsb[0]))
    i0 = _tail_start(m)
    base = dict(tracking=tracking, band=band, scale=float(scale),
                tail_s=(m - i0) * float(sample_time), tail_samples=m - i0,
                final_error=float(abs(e[-1])) if np.isfinite(e[-1]) else float("nan"))
    if (why := _not_finite(x, u)) is not None:
        return Verdict("diverged", why, **base)
    base.update(settling_time=_settling(e, t, band), overshoot=_overshoot(e, band, scale))
    a1, a2 = _halves(np.abs(e[i0:]))
    still = BAND_LSB * float(lsb[0])     # a change of the error below this is none
    if a2 > max(scale, band) and a2 > a1 + still:   # beyond the start and the band, growing
        return Verdict("diverged", _diverged_reason(a2, scale, band, tracking), **base)
    xe = np.column_stack([e, x[:, 1:]])
    lc, base["dither"] = _tail_cycle(xe, u, t, i0, u_lsb, lsb, osc_floors, sensor_words)
    if lc is not None:
        a = lc["amplitude"]
        return Verdict("limit cycle", "a sustained oscillation in the tail: "
                       + ", ".join(f"{_LABEL[k]} +-{v:.3g} {_UNIT[k]}" for k, v in a.items())
                       + f", period {lc['period']:.3g} s", amplitude=a,
                       period=lc["period"], **base)
    base["decay"] = None if certificate is None else decay_check(xe, t, certificate, lsb, z)
    return _settled(e, u, t, i0, u_max, u_lsb, still, max_duration, base)


def _diverged_reason(a2: float, scale: float, band: float, tracking: bool) -> str:
    what = "|theta - theta_ref|" if tracking else "|theta|"
    limit = ("band" if band > scale else "reference's size" if tracking
             else "offset at the start")
    return f"{what} = {a2:.3g} rad in the tail, not below {max(scale, band):.3g} rad (the {limit})"


def _not_finite(x: np.ndarray, u: np.ndarray) -> str | None:
    """Why a run diverged (its first non-finite state or command), or None."""
    bad = ~np.all(np.isfinite(x), axis=1)
    if bad.any():
        return f"state not finite from sample {int(np.argmax(bad))} of {x.shape[0] - 1}"
    if not np.all(np.isfinite(u)):
        return f"u not finite from sample {int(np.argmax(~np.isfinite(u)))}"
    return None


def _tail_cycle(xe: np.ndarray, u: np.ndarray, t: np.ndarray, i0: int, u_lsb: float,
                lsb: Sequence[float], osc_floors: Sequence[float] | None,
                sensor_words: ArrayLike | None) -> tuple[dict | None, dict | None]:
    """(the tail's limit cycle or None, the last-bit dither or None): a cycle of
    :func:`limit_cycle` above the floors (:func:`_osc_floors`; noisy when the noise's
    floors are given) counts unless the command only dithers its last bits
    (:func:`_command_cycles`) or the sensors only toggle their last bit
    (:func:`last_bit_dither`: then it is returned as the dither, its amplitudes)."""
    lc = limit_cycle(xe[i0:], t[i0:], _osc_floors(lsb, osc_floors),
                     noisy=osc_floors is not None)
    if lc is not None and not _command_cycles(u, t, i0, u_lsb):
        return None, None                # the command's last bits dither: no cycle
    if lc is not None and sensor_words is not None and last_bit_dither(sensor_words, i0,
                                                                       xe.shape[0]):
        return None, {"amplitude": lc["amplitude"], "period": lc["period"]}
    return lc, None


def last_bit_dither(words: ArrayLike, i0: int, m: int) -> bool:
    """Whether every sensor word toggles at most its last bit over the second half of
    the tail window (samples i0 + (m − i0) // 2 … of a run of m states, i0 its first
    tail sample): max − min ≤ 1 in each column.

    Notes
    -----
    A quantised loop whose equilibrium lies on a code boundary of a sensor cannot
    stand still: the reading toggles between the two codes and the loop answers each
    toggle. That motion is the sensors' resolution, not a limit cycle of the loop: the
    drive cannot tell it from a standstill at the boundary, and it is the smallest
    motion a loop with that sensor can have. Measured on the preset (refined grid,
    placed observer): the ADC toggles 2048/2049, i ±1.7 mA (0.3 code), ω ±4.8·10⁻⁶
    rad/s. A real cycle swings the readings across more codes (a current offset's on
    the walk-through motor: ±5 codes; the preset's LMI observer's: 2025–2034 and beyond;
    the bad observer's: 2047–2049) and stays one.

    >>> last_bit_dither([[0, 2048], [0, 2049]] * 50, 0, 101)
    True
    >>> last_bit_dither([[0, 2047], [0, 2049]] * 50, 0, 101)
    False
    """
    w = np.asarray(words, dtype=np.int64)
    w = w.reshape(len(w), -1)[i0 + (m - i0) // 2:]
    return bool(w.size) and bool(np.all(w.max(axis=0) - w.min(axis=0) <= 1))


def _osc_floors(lsb: Sequence[float], noise: Sequence[float] | None) -> list[float]:
    """The limit-cycle detector's floor of θ, ω, i: :data:`OSC_FLOOR_LSB` LSB of each
    input word, raised to ``noise`` (an observer module's floors from its sensors'
    noise, :func:`tpgen.verify.observer_loop.noise_floors`) where that is larger."""
    floors = [OSC_FLOOR_LSB * float(v) for v in lsb[:3]]
    return floors if noise is None else [max(f, float(o)) for f, o in zip(floors, noise)]


def _settled(e: np.ndarray, u: np.ndarray, t: np.ndarray, i0: int, u_max: float,
             u_lsb: float, still: float, max_duration: float | None,
             base: dict) -> Verdict:
    """The verdict of a run without a limit cycle: in the band, or why not. ``still``:
    the change of the error's maximum between the tail's halves below which it is
    steady [rad]."""
    band, tracking = base["band"], base["tracking"]
    ae = np.abs(e)
    tail = ae[i0:]
    a1, a2 = _halves(tail)
    ut = u[min(i0, max(u.size - 1, 0)):]
    held = bool(ut.size) and bool(np.all(np.abs(ut) >= u_max - max(u_lsb * 1.01,
                                                                   1e-9 * u_max)))
    decay = base.get("decay")
    slow = decay is not None and not decay["ok"]
    what = "|theta - theta_ref|" if tracking else "|theta|"
    if slow:
        return Verdict("decay too slow", f"V decays at {decay['measured_rate']:.3g} 1/s "
                       f"(at t = {decay['at_s']:.3g} s), below 0.9 x the certified "
                       f"{decay['certified_rate']:.3g} 1/s = {decay['required_rate']:.3g} "
                       "1/s", **base)
    T = float(t[-1])
    h_s = _half_span(t, i0)
    crawl = (a2 - base["band"]) * h_s / (a1 - a2) if a1 > a2 else math.inf
    if held and crawl > (max_duration or 100.0 * T):
        return Verdict("stuck", f"u held at the limit (+-{u_max:g} V) over the tail and "
                       f"{what} = {a2:.3g} rad does not shrink (band +-{band:.3g} rad)",
                       **base)
    if float(tail.max()) <= band:
        return Verdict("tracked" if tracking else "converged", None, **base)
    if abs(a2 - a1) <= still:
        return Verdict("not tracked" if tracking else "stuck",
                       f"{what} = {a2:.3g} rad over the tail, steady outside the band "
                       f"+-{band:.3g} rad", **base)
    need, how = _needs(ae, t, i0, a1, a2, band)
    reason = f"{what} = {a2:.3g} rad outside the band +-{band:.3g} rad, {how}"
    if max_duration is not None and round_up(need, 2) > max_duration:
        reason += f"; longer than a run may be ({max_duration:g} s)"
    return Verdict("inconclusive", reason, needs_duration=need, **base)


def _command_cycles(u: np.ndarray, t: np.ndarray, i0: int, u_lsb: float) -> bool:
    """Whether the command cycles in the second half of the tail window: reverses
    :data:`MIN_TOGGLES` times by more than :data:`U_FLOOR_LSB` LSB of its word (a
    command toggling between adjacent words drives the states' small ripple of a
    quantised output, not a limit cycle of the loop). True when ``u_lsb`` is 0."""
    if u_lsb <= 0:
        return True
    j = i0 + (t.size - i0) // 2
    seg = u[j:]
    if seg.size < 3:
        return False
    amp, rev = _half_oscillation(seg, t[j:j + seg.size], U_FLOOR_LSB * u_lsb)
    return len(rev) >= MIN_TOGGLES and amp > U_FLOOR_LSB * u_lsb


def _halves(tail: np.ndarray) -> tuple[float, float]:
    """The maxima of |e| over the two halves of the tail window."""
    h = max(1, tail.size // 2)
    return float(tail[:h].max()), float(tail[h:].max() if tail.size > h else tail[-1])


def _half_span(t: np.ndarray, i0: int) -> float:
    """The time between the starts of the tail window's two halves [s]."""
    return float(t[i0 + max(1, (t.size - i0) // 2)] - t[i0]) if t.size - i0 > 1 else 0.0


def _needs(ae: np.ndarray, t: np.ndarray, i0: int, a1: float, a2: float,
           band: float) -> tuple[float, str]:
    """(duration that would decide [s], how the error moves) of an inconclusive run.

    Notes
    -----
    With the error shrinking from a₁ to a₂ (the maxima of |e| over the tail's halves,
    h apart) at λ = ln(a₁/a₂)/h, it enters the band at t_b = T + ln(a₂/band)/λ; the run
    that decides has its tail window inside the band: D = t_b / (1 − 0.2). An error
    still growing in the tail (a transient), or shrinking in it more than
    :data:`RUN_DECAY_FACTOR` times slower than since the peak of |e| over the run (the
    swing of an overshoot), is extrapolated from that peak instead; with no decay at
    all yet, D = 4 T.
    """
    T = float(t[-1])
    h = _half_span(t, i0)
    k = int(np.argmax(ae))
    peak = math.log(ae[k] / a2) / (T - float(t[k])) if ae[k] > a2 and t[k] < T else 0.0
    if a2 < a1 and h > 0 and math.log(a1 / a2) / h * RUN_DECAY_FACTOR >= peak:
        lam = math.log(a1 / a2) / h
        how = f"shrinking at {lam:.3g} 1/s"
    elif a2 < a1 and h > 0:      # an overshoot's swing in the tail: the decay since the peak
        lam = peak
        how = f"shrinking at {lam:.3g} 1/s since its peak"
    else:
        lam = peak
        how = "still moving" + (f" (down from its peak at {lam:.3g} 1/s)" if lam else "")
    t_band = T + math.log(a2 / band) / lam if lam > 0 else 3.2 * T
    return max(t_band / (1.0 - TAIL_FRACTION), 1.25 * T), how


def _settling(e: np.ndarray, t: np.ndarray, band: float) -> float | None:
    """The first time from which |e| stays inside the band (None: not by the end)."""
    out = np.flatnonzero(np.abs(e) > band)
    if out.size == 0:
        return 0.0
    k = int(out[-1]) + 1
    return float(t[k]) if k < t.size else None


def _overshoot(e: np.ndarray, band: float, scale: float) -> float:
    """The largest error beyond the target, on the other side of the first error
    outside the band, as a fraction of ``scale`` (0: none)."""
    out = np.flatnonzero(np.abs(e) > band)
    if out.size == 0:
        return 0.0
    d = math.copysign(1.0, float(e[out[0]]))
    return max(0.0, float(np.max(-d * e))) / scale


def judge_module_run(module: Module, case: str, x: ArrayLike, u: ArrayLike, u_max: float,
                     *, reference: ArrayLike | None = None, scale: float | None = None,
                     z: ArrayLike | None = None, certified: bool = True) -> Verdict:
    """:func:`judge` for a run of an emitted module (SIL, PIL, HIL): the floors from
    its input and output words, its sample time, and its certificate for the cases
    of :data:`CERTIFIED_CASES` (``certified`` false: the run's plant is not the one
    the certificate is about, a friction sign other than the design's).

    Parameters
    ----------
    module : Module
        The module that ran (the linear variant for nm-lf / lm-lf: no certificate).
    case : str
    x, u, reference, scale, z
        As :func:`judge`; ``z`` the integrator's value at each sample [rad s].
    u_max : float
        Actuator limit [V].
    """
    lsb = [2.0 ** -s.frac_bits for s in module.inputs]
    ts = module.sample_time_s
    cert = module.certificate if certified and case in CERTIFIED_CASES else None
    return judge(x, u, ts, u_max=u_max, lsb=lsb[:3] + lsb[-1:] if len(lsb) > 3 else lsb,
                 reference=reference, scale=scale, u_lsb=2.0 ** -module.output.frac_bits,
                 certificate=cert, z=z, max_duration=MAX_SAMPLES * ts)
