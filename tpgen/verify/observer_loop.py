"""Verify stage: the output-feedback loop of SIL around a module with a TP observer.

A module emitted from a config whose ``[sensors]`` estimates a state reads no state:
each sample the drive reads the plant through its sensors (the raw encoder count and
ADC code, :func:`tpgen.model.sensors.measure` then
:func:`tpgen.codegen.observer_bitexact.sensor_words`; the current's noise seeded), the
module's ``<name>_observe`` updates the estimate x̂ (the controller's own x[] words) and
``<name>_step`` runs on x̂. The order is :mod:`tpgen.control.output_feedback`'s, the
float reference of this loop. Per sample k, with y_k the words of the reading of the
plant's true x_k:

``delay = true`` (one computation delay)
    u_k = step(x̂_k) was computed at tick k − 1 and is applied now; then
    x̂_{k+1} = observe(x̂_k, u_k, y_k) and u_{k+1} = step(x̂_{k+1}).
``delay = false``
    u_k = step(x̃_k), x̃_k being x̂_k with its measured words replaced by the
    controller's words of the readings y_k; then x̂_{k+1} = observe(x̂_k, u_k, y_k).

The start: x̂_0 holds the controller's words of the readings y_0 in the measured
entries and 0 in the estimated ones.

:func:`judge_observer_run` checks the run: every output word u_k against
:func:`tpgen.codegen.bitexact.step` on the controller's input words, every x̂ word
against :func:`tpgen.codegen.observer_bitexact.observe` on the C's own x̂_k, u_k and
y_k, u against the float law at the controller's inputs, and the loop on the plant's
*true* state (:func:`tpgen.verify.verdict.judge`, its floors the sensors' resolution
for the measured states: the loop cannot hold θ finer than one encoder count; with
current noise, the limit cycle's floors raised to the noise's stationary response,
:func:`noise_floors`). It reports the estimation error x − x̂ (max and RMS per state).
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
import scipy.linalg

from ..codegen import bitexact
from ..codegen import observer_bitexact as OB
from ..codegen.observer_plan import ObserverPlan
from ..codegen.plant import plant_params
from ..control.design import Designed
from ..control.observer import flat_weights
from ..control.output_feedback import estimation_error, resolved_sensors, sensor_readout
from ..control.simulate import blended_gains
from ..model.sensors import SensorsConfig, measure
from ..model.servo import STATE_NAMES
from .compiled import CompiledObserverLoop, CompiledPlant, plant_module_dir
from .loop import ClosedLoop, LoopCheck, LoopRun, float_control_batch, prepare_loop
from .sweep import SweepChunk, perturbed_params
from .verdict import CERTIFIED_CASES, MAX_SAMPLES, Verdict, judge

__all__ = ["ObserverRun", "loop_sensors", "run_observer_loop", "compiled_observer_loop",
           "run_compiled_observer_loop", "judge_observer_run", "loop_verdict", "noise_free",
           "noise_sigma", "noise_floors", "NOISE_FLOOR_SIGMA",
           "sensor_errors", "observer_sweep_chunk", "SENSOR_OFFSET_RANGE",
           "SENSOR_GAIN_RANGE"]

NOISE_FLOOR_SIGMA = 4.0   # a limit cycle's floor: 4 σ of the noise's stationary response
SENSOR_OFFSET_RANGE = 0.0   # a sweep run's current offset [A] by default: calibrated at start
SENSOR_GAIN_RANGE = 0.02    # ... and its current gain error within ±2 %


@dataclass
class ObserverRun:
    """A driven output-feedback loop.

    Attributes
    ----------
    run : LoopRun
        ``x`` the plant's true state, ``x_words`` the controller's input words (x̂_k,
        or x̃_k without the delay), ``u_words`` its output words.
    xhat_words : ndarray (samples + 1, nx), int64
        The C observer's x̂_k, x̂_0 first.
    y_words : ndarray (samples, ny), int64
        The sensor words the observer read (encoder count, ADC code).
    seed : int
        The seed of the current sensor's noise.
    reference : ndarray (samples + 1,) or None
        θ_ref at the samples [rad] of a loop that regulates θ − θ_ref (the drive's bench
        mode: its encoder words and θ̂ are relative to it); None: regulation to θ = 0.
        The verdict is then a tracking one, and the estimation error that of θ − θ_ref.
    """

    run: LoopRun
    xhat_words: np.ndarray
    y_words: np.ndarray
    seed: int
    reference: np.ndarray | None = None


def loop_sensors(loop: ClosedLoop) -> SensorsConfig:
    """The resolved sensors of the module's recorded config
    (:func:`tpgen.control.output_feedback.resolved_sensors`: the ADC's full scale
    filled), as emit planned the observer with them (the manifest's ``sensors``)."""
    return resolved_sensors(loop.cfg)


def _reader(loop: ClosedLoop, op: ObserverPlan, s: SensorsConfig, seed: int):
    """``read(x) -> (y words, controller words of the readings)``: one reading of the
    true state x through the sensors (the noise drawn from one generator per run)."""
    rng = np.random.default_rng(seed)
    rows = [STATE_NAMES.index(n) for n in s.measured]
    frac = [loop.plan.inputs[j].frac_bits for j in rows]

    def read(x):
        y = measure(s, np.asarray(x, dtype=float), rng)
        return ([int(v) for v in OB.sensor_words(op, y)],
                [int(v) for v in bitexact.to_words(y, frac)])
    return read, rows


def run_observer_loop(loop: ClosedLoop, step: Callable[[Sequence[int]], int],
                      observe: Callable[[Sequence[int], int, Sequence[int]], tuple],
                      advance: Callable[[tuple, float], tuple], *, seed: int = 0,
                      progress: Callable[[int, int], None] | None = None,
                      sensors: SensorsConfig | None = None) -> ObserverRun:
    """Drive ``loop.steps`` samples of the output-feedback loop (module docstring):
    ``step(words) -> u_word`` the controller, ``observe(xhat, u, y) -> xhat⁺`` the
    observer, ``advance(x, u) -> x`` the plant; the run stops at the first non-finite
    state. ``sensors``: the sensors that read the plant (a sweep's, with their drawn
    errors); default :func:`loop_sensors`, the ones the observer was planned with."""
    op = loop.module.module.observer
    s = loop_sensors(loop) if sensors is None else sensors
    read, rows = _reader(loop, op, s, seed)
    n, nx = loop.steps, op.nx
    X = np.full((n + 1, nx), np.nan)
    XW = np.empty((n, nx), dtype=np.int64)
    UW = np.empty(n, dtype=np.int64)
    XH = np.empty((n + 1, nx), dtype=np.int64)
    YW = np.empty((n, len(rows)), dtype=np.int64)
    x = tuple(float(v) for v in loop.x0)
    yw, yq = read(x)
    xh = [0] * nx
    for j, r in enumerate(rows):
        xh[r] = yq[j]
    XH[0] = xh
    u_next = step(xh) if s.delay else None
    t0 = time.perf_counter()
    k = 0
    for k in range(n):
        X[k] = x
        if not all(math.isfinite(v) for v in x):
            break
        if k:
            yw, yq = read(x)
        law_in = list(xh)
        if not s.delay:
            for j, r in enumerate(rows):
                law_in[r] = yq[j]
        u = u_next if s.delay else step(law_in)
        XW[k], UW[k], YW[k] = law_in, u, yw
        xh = observe(xh, u, yw)
        XH[k + 1] = xh
        if s.delay and k + 1 < n:
            u_next = step(xh)
        x = advance(x, u * loop.u_scale)
        if progress is not None and k % 2000 == 0:
            progress(k, n)
    else:
        X[n] = x
        k = n
    if progress is not None:
        progress(n, n)
    run = LoopRun(x=X, x_words=XW[:k], u_words=UW[:k], samples=k,
                  wall_s=time.perf_counter() - t0)
    return ObserverRun(run=run, xhat_words=XH[:k + 1], y_words=YW[:k], seed=seed)


def compiled_observer_loop(loop: ClosedLoop) -> CompiledObserverLoop:
    """The loop's module, the compiled plant of its ``plant_cfg`` and the sensors in one
    compiled driver (:class:`tpgen.verify.compiled.CompiledObserverLoop`; BuildError
    without a C compiler)."""
    return CompiledObserverLoop(loop.module.manifest_dir, plant_module_dir(loop.plant_cfg))


def run_compiled_observer_loop(loop: ClosedLoop, c_loop: CompiledObserverLoop, *,
                               seed: int = 0, sensors: SensorsConfig | None = None,
                               params: dict | None = None,
                               progress: Callable[[int, int], None] | None = None
                               ) -> ObserverRun:
    """:func:`run_observer_loop` in C: the same loop and arrays (X, the words of x̂/x̃,
    u, x̂ and y, the stop at the first non-finite state), with the module's step and
    observe linked to the compiled plant and the measurement model
    (:func:`compiled_observer_loop`), about 1 µs per sample against 40 µs.

    Parameters
    ----------
    loop : ClosedLoop
    c_loop : CompiledObserverLoop
        Of ``loop``'s module (:func:`compiled_observer_loop`).
    seed : int
        The seed of the current sensor's noise.
    sensors : SensorsConfig, optional
        As for :func:`run_observer_loop`.
    params : dict, optional
        The plant's parameters (a sweep's perturbed plant); default those of the plant
        module of ``loop.plant_cfg``.
    progress : callable, optional
        ``progress(steps, steps)`` once the run is over.

    Notes
    -----
    The noise is drawn here beforehand from the generator the Python loop draws from
    per reading, ν_k = the k-th standard normal of ``default_rng(seed)``, one per
    reading (max(steps, 1) of them: the reading of x_0 is taken even with no step),
    when the current is measured with σ > 0; ``tests/test_observer_loop_kernel.py``
    compares the two array for array.
    """
    s = loop_sensors(loop) if sensors is None else sensors
    n = loop.steps
    nu = np.random.default_rng(seed).standard_normal(max(n, 1)) if s.noisy else None
    t0 = time.perf_counter()
    a = c_loop.run(n, loop.x0, sensor_readout(s), nu, params)
    wall = time.perf_counter() - t0
    if progress is not None:
        progress(n, n)
    run = LoopRun(x=a.x, x_words=a.x_words, u_words=a.u_words, samples=a.samples,
                  wall_s=wall)
    return ObserverRun(run=run, xhat_words=a.xhat_words, y_words=a.y_words, seed=seed)


def _floors(loop: ClosedLoop, s: SensorsConfig) -> list[float]:
    """The verdict's floors: per state its input word's LSB, for a measured state at
    least the sensor's quantum (θ: one count; i: one ADC code)."""
    lsb = [2.0 ** -i.frac_bits for i in loop.module.module.inputs]
    q = {"theta": s.theta_quantum, "current": s.current_quantum}
    for name in s.measured:
        j = STATE_NAMES.index(name)
        if q.get(name) is not None:
            lsb[j] = max(lsb[j], float(q[name]))
    return lsb


def _linear_loop(d: Designed, s: SensorsConfig) -> tuple[np.ndarray, np.ndarray]:
    """(A, b): the output-feedback loop linearised at rest, ξ_{k+1} = A ξ_k + b ν_k with
    ξ = (x, x̂) and ν the current reading's noise [A] (see :func:`noise_sigma`)."""
    obs = d.observer
    w = flat_weights(d.model, [0.0])
    Phi, G, L = (np.einsum("r,rij->ij", w, a) for a in (obs.Phi, obs.Gamma, obs.L))
    K = np.asarray(blended_gains(d.model, d.ctrl)(0.0), dtype=float).reshape(1, -1)
    C = np.asarray(obs.C, dtype=float)
    e = C[:, STATE_NAMES.index("current")].reshape(-1, 1)   # ν enters y on the i row
    S = np.zeros_like(Phi) if s.delay else C.T @ C         # what u reads of y, not x̂
    A = np.block([[Phi - G @ K @ S, -G @ K @ (np.eye(len(Phi)) - S)],
                  [L @ C - G @ K @ S, Phi - L @ C - G @ K @ (np.eye(len(Phi)) - S)]])
    b = np.vstack([-G @ K @ S @ C.T @ e, (L - G @ K @ S @ C.T) @ e])
    return A, b


def noise_sigma(d: Designed, s: SensorsConfig) -> np.ndarray | None:
    """The standard deviation of the true state (θ, ω, i) that the current sensor's
    noise keeps up at rest: the stationary response of the linearised loop, or None
    when there is no noise (or the current is not measured, or that loop is not
    stable).

    Parameters
    ----------
    d : Designed
        The design, with its observer (the gains the module's observer was emitted from).
    s : SensorsConfig
        The resolved sensors (``current_noise`` σ_ν [A]).

    Returns
    -------
    ndarray (3,) or None

    Notes
    -----
    Bounded analytically, not measured: at rest (ω = ω̂ = 0, the weights w(0)) the loop
    is linear, with Φ = Σ w_r Φ_r, Γ, L and K the blends at ω = 0. With the delay,
    u_k = −K x̂_k; without it, u_k = −K x̃_k (x̃ = x̂ with the measured rows read from
    y_k = C x_k + e_i ν_k). With ξ = (x, x̂), ξ_{k+1} = A ξ_k + b ν_k, and the
    stationary covariance solves the discrete Lyapunov equation

    .. math:: \\Sigma = A \\Sigma A^T + \\sigma_\\nu^2\\, b b^T, \\qquad
              \\sigma_j = \\sqrt{\\Sigma_{jj}},\\ j \\in \\{\\theta, \\omega, i\\}.

    A measured floor (a noise-only run of the float loop) would take in whatever the
    loop does, a real limit cycle too; the linear loop has no cycle, so its σ is the
    noise's share alone. On the walk-through motor (σ_ν = 0.05 A, 2000 counts,
    observer_decay_rate = 1000) it gives σ_ω = 1.72·10⁻³ rad/s against 1.40·10⁻³
    measured in SIL's tail: the friction holds the axis a little tighter than the
    linear loop.
    """
    if not s.noisy or d.observer is None:
        return None
    A, b = _linear_loop(d, s)
    if not np.max(np.abs(np.linalg.eigvals(A))) < 1.0:
        return None
    cov = scipy.linalg.solve_discrete_lyapunov(A, float(s.current_noise) ** 2 * (b @ b.T))
    return np.sqrt(np.clip(np.diag(cov)[:3], 0.0, None))


def noise_floors(d: Designed, s: SensorsConfig) -> list[float] | None:
    """The limit-cycle detector's floors of θ, ω, i from the sensors' noise:
    :data:`NOISE_FLOOR_SIGMA` σ_j of :func:`noise_sigma` (a Gaussian's peak over the
    tail's thousands of samples; a swing of 2 × 4 σ between reversals, which the
    detector would need to see, is rare), None without noise. The verdict takes the
    larger of these and its LSB floors (:func:`tpgen.verify.verdict.judge`)."""
    sig = noise_sigma(d, s)
    return None if sig is None else [NOISE_FLOOR_SIGMA * float(v) for v in sig]


def judge_observer_run(loop: ClosedLoop, orun: ObserverRun, *,
                       sensors: SensorsConfig | None = None, certified: bool = True,
                       twin: Callable[[SensorsConfig], ObserverRun] | None = None
                       ) -> tuple[LoopCheck, dict]:
    """Check an output-feedback run (module docstring): the :class:`LoopCheck` (its
    ``xhat_mismatches`` the x̂ words that differ from the bit-exact model) and the
    observer's figures, ``sensors``: the seed, what was measured, the delay and the
    ``estimation_error`` (:func:`estimation_error` over samples 0 … n). ``sensors``
    as for :func:`run_observer_loop`; ``certified=False`` skips the decay check (a
    sweep's perturbed plant). ``twin(quiet sensors) -> ObserverRun`` runs the same loop
    without the current's noise (:func:`noise_free`): given, and the run noisy, the
    verdict is the twin's limit cycle when the twin has one."""
    run, plan, op, fu = orun.run, loop.plan, loop.module.module.observer, loop.u_scale
    n, X, XW, UW = run.samples, run.x, run.x_words, run.u_words
    XH, s = orun.xhat_words, loop_sensors(loop) if sensors is None else sensors
    u_exact = bitexact.step(plan, XW)
    du = np.abs(u_exact - UW)
    xh_exact = OB.observe(op, plan, XH[:n], UW, orun.y_words) if n else XH[1:]
    xh_mism = int(np.sum(xh_exact != XH[1:n + 1]))
    lsb = np.array([2.0 ** -i.frac_bits for i in plan.inputs[:op.nx]])
    u_float = float_control_batch(loop.design.model, loop.design.ctrl, XW * lsb)
    m = loop.module.module
    verdict, quiet = noise_free(loop, orun, s, certified, twin)
    ref = np.zeros(n + 1) if orun.reference is None else orun.reference[:n + 1]
    X = np.column_stack([X[:n + 1, 0] - ref, X[:n + 1, 1:]])      # θ relative to θ_ref
    check = LoopCheck(verdict=verdict, theta_ref=ref, error=X[:, 0],
                      u_exact=u_exact, u_float=u_float, u_mismatches=int(np.sum(du != 0)),
                      z_mismatches=0, max_du_exact_lsb=int(du.max(initial=0)),
                      max_du_float_v=float(np.max(np.abs(UW * fu - u_float), initial=0.0)),
                      info={}, xhat_mismatches=xh_mism)
    ok = n + 1 if np.all(np.isfinite(X[:n + 1])) else n
    info = {"sensors": {"measured": list(s.measured), "delay": s.delay, "seed": orun.seed,
                        "current_noise": s.current_noise,
                        "estimation_error": estimation_error(X[:ok], XH[:ok] * lsb)}
            | ({} if quiet is None else {"noise_free_verdict": str(quiet)}),
            "dx_bound": None if m.dx_bound is None else list(m.dx_bound)}
    return check, info


def loop_verdict(loop: ClosedLoop, orun: ObserverRun, s: SensorsConfig,
                 certified: bool = True) -> Verdict:
    """The verdict of an output-feedback run on the plant's true state: SIL's floors
    raised to the sensors' resolution (:func:`_floors`) and, with noise, to the noise's
    (:func:`noise_floors`), the sensors' words for the last-bit dither, the
    certificate's decay check on the nominal plant of a certified case only."""
    run, m = orun.run, loop.module.module
    n = run.samples
    certified = certified and loop.plant_cfg is loop.cfg and loop.case in CERTIFIED_CASES
    return judge(run.x[:n + 1], run.u_words * loop.u_scale, m.sample_time_s,
                 u_max=loop.cfg.control.u_max, lsb=_floors(loop, s), u_lsb=loop.u_scale,
                 reference=None if orun.reference is None else orun.reference[:n + 1],
                 certificate=m.certificate if certified else None,
                 max_duration=MAX_SAMPLES * m.sample_time_s,
                 osc_floors=noise_floors(loop.design, s), sensor_words=orun.y_words)


def noise_free(loop: ClosedLoop, orun: ObserverRun, s: SensorsConfig, certified: bool,
               twin: Callable[[SensorsConfig], ObserverRun] | None
               ) -> tuple[Verdict, Verdict | None]:
    """(the run's verdict, its noise-free twin's or None).

    Notes
    -----
    A limit cycle is a property of the deterministic loop. Noise blurs it: the preset
    on a perturbed plant (sweep run 0 of seed 0, friction ×1.27, placed observer) cycles
    without noise (i ±2.5 A, period 2.3 ms, periodicity 0.99) and with 0.123 A of noise
    swings as far (i RMS 1.2 A, seven times the noise's linear share) but at random
    (periodicity 0.05), which the noise floors and the periodicity test take for noise.
    So a noisy run that would pass, whose loop, run again on the same plant and sensors
    without the noise (``twin``), has a limit cycle, is that limit cycle
    (``Verdict.noise_free``). A noisy run whose twin does not cycle, or that fails on its
    own (stuck, diverged, …), keeps its own verdict.
    """
    verdict = loop_verdict(loop, orun, s, certified)
    if twin is None or not s.noisy:
        return verdict, None
    q = dataclasses.replace(s, current_noise=0.0)
    quiet = loop_verdict(loop, twin(q), q, certified)
    if quiet.verdict == "limit cycle" and verdict.passed:
        verdict = dataclasses.replace(
            verdict, verdict="limit cycle", noise_free=True, amplitude=quiet.amplitude,
            period=quiet.period, dither=None, decay=None,
            reason="without the sensor noise the same loop cycles: " + quiet.reason)
    return verdict, quiet


def sensor_errors(s: SensorsConfig, seed: int, index: int, *,
                  offset_range: float = SENSOR_OFFSET_RANGE,
                  gain_range: float = SENSOR_GAIN_RANGE) -> tuple[SensorsConfig, int]:
    """Run ``index`` of an observer module's sweep seeded ``seed``: its sensors and the
    seed of its current noise.

    Parameters
    ----------
    s : SensorsConfig
        The module's resolved sensors.
    seed, index : int
    offset_range : float
        The current offset's range ±a [A] (default 0: the drive calibrates the offset
        at start with the PWM off, as the firmware of issue 24 does).
    gain_range : float
        The gain error's range ±g (relative).

    Notes
    -----
    Drawn from ``SeedSequence(seed, spawn_key=(index, 1))`` (independent of the plant's
    :func:`tpgen.verify.sweep.perturbation`, which draws from ``(index,)``): first the
    current offset δ ~ U[−1, 1) · a [A], then the gain error U[−1, 1) · g, both added
    to the config's, then the noise's seed (an integer below 2³²). The σ is the
    config's ``current_noise``. The draws are the same whatever the ranges (a run's
    noise seed does not depend on them). Without a current sensor the sensors are
    returned as they are.
    """
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(index, 1)))
    off = float(rng.uniform(-1.0, 1.0)) * float(offset_range)
    gain = float(rng.uniform(-1.0, 1.0)) * float(gain_range)
    noise_seed = int(rng.integers(0, 2 ** 32))
    if "current" not in s.measured:
        return s, noise_seed
    return dataclasses.replace(s, current_offset=s.current_offset + off,
                               current_gain_error=s.current_gain_error + gain), noise_seed


_SWEEP_LOOPS: dict = {}


def _sweep_loop(module_dir: str, duration: float, plant_sign: str | float | None,
                driver: str) -> tuple[ClosedLoop, CompiledObserverLoop | None]:
    """The nm-tp loop of the module and, for the compiled driver, its
    :func:`compiled_observer_loop`, loaded once per process (a worker's runs share
    them)."""
    key = (os.fspath(module_dir), float(duration), plant_sign, driver)
    if key not in _SWEEP_LOOPS:
        _SWEEP_LOOPS.clear()
        loop = prepare_loop(module_dir, "nm-tp", duration, plant_sign)
        _SWEEP_LOOPS[key] = loop, (compiled_observer_loop(loop) if driver == "compiled"
                                   else None)
    return _SWEEP_LOOPS[key]


def observer_sweep_chunk(module_dir: str, duration: float, seed: int,
                         plant_sign: str | float | None, ranges: tuple[float, float],
                         start: int, stop: int, *, driver: str = "compiled") -> SweepChunk:
    """Runs ``start <= i < stop`` of an observer module's sweep.

    Run i: the plant's friction and inertia of :func:`tpgen.verify.sweep.perturbed_params`
    (the full-state sweep's draws) on the compiled plant, the sensors and noise seed of
    :func:`sensor_errors` (``ranges`` = (offset_range [A], gain_range)), the module's
    ``<name>_step`` and ``<name>_observe`` in the output-feedback loop, checked and
    judged by :func:`judge_observer_run` without the certificate's decay check (it is
    about the nominal plant). ``mismatches`` counts the u and x̂ words; ``dtheta`` and
    ``du_v`` are NaN (no host double loop). Run i depends on (seed, i) alone.
    ``driver``: ``"compiled"`` the whole loop in C (:func:`run_compiled_observer_loop`),
    ``"python"`` its reference (:func:`run_observer_loop`), the same runs.
    """
    if driver not in ("compiled", "python"):
        raise ValueError(f"driver: {driver!r}, expected 'compiled' or 'python'")
    loop, c_loop = _sweep_loop(module_dir, duration, plant_sign, driver)
    base, nominal = plant_params(loop.plant_cfg), loop_sensors(loop)
    n = stop - start
    factors, finals = np.empty((n, 2)), np.empty(n)
    mism = np.zeros(n, dtype=np.int64)
    reasons: list = []
    verdicts: list = []
    for k in range(n):
        kf, kj, p = perturbed_params(base, seed, start + k)
        factors[k] = kf, kj
        s, noise_seed = sensor_errors(nominal, seed, start + k, offset_range=ranges[0],
                                      gain_range=ranges[1])
        if c_loop is not None:
            def again(q, p=p, seed=noise_seed):
                return run_compiled_observer_loop(loop, c_loop, seed=seed, sensors=q,
                                                  params=p)
        else:
            def again(q, p=p, seed=noise_seed):
                return _python_sweep_run(loop, p, seed, q)
        orun = again(s)
        check, _ = judge_observer_run(loop, orun, sensors=s, certified=False, twin=again)
        finals[k] = orun.run.x[orun.run.samples, 0]
        mism[k] = check.mismatches
        reasons.append(None if check.verdict.passed else check.verdict.detail)
        verdicts.append(check.verdict.verdict)
    return SweepChunk(start=start, factors=factors, final_theta=finals,
                      dtheta=np.full(n, np.nan), du_v=np.full(n, np.nan), mismatches=mism,
                      reasons=reasons, verdicts=verdicts)


def _python_sweep_run(loop: ClosedLoop, params: dict, seed: int,
                      s: SensorsConfig) -> ObserverRun:
    """One sweep run by the Python reference loop: the module's step and observe, the
    compiled plant with ``params``."""
    advance = CompiledPlant.load(plant_module_dir(loop.plant_cfg), params=params).stepper()
    return run_observer_loop(loop, loop.module.stepper(), loop.module.observer(), advance,
                             seed=seed, sensors=s)
