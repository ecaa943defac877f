"""Simulate stage: the published closed-loop cases and the open-loop response.

Cases (paper section 4, model-notes.md), from x0 = (θ, ω, i) = (−0.1, 0, 0):

========  ==========================  ========================================
case      plant                       control
========  ==========================  ========================================
lm-lf     linear (A¹, B¹)             u = −K¹ x
nm-lf     nonlinear (friction, eq 14) u = −K¹ x
nm-tp     nonlinear                   u = −(Σ_r w_r(ω) K_r) x
open-loop nonlinear, from rest        u = offset + amplitude · sin(2π f t)
========  ==========================  ========================================

u is saturated at ±u_max (the PWM stage). The plant is stiff (poles near −2500 and a
friction slope of order 10⁴ s⁻¹ at zero velocity):

* continuous control is integrated with LSODA (rtol 1e-9);
* sampled control (zero-order hold, sample time Ts) integrates the plant between samples
  with classical RK4 in fixed substeps h ≤ 25 µs (h·|λ|max < 0.2, well inside RK4's
  stability region), so the step is reproducible sample for sample — the reference that
  generated C controllers are compared against.

A sampled run of the plants and controllers this module makes runs in C
(:func:`tpgen.control.sampled.run_loop`, about 40 ns per plant evaluation: 0.06 s for the
preset's 8 s case); the Python loops (``_regulation_loop``, ``_tracking_loop``) are its
reference, give the same doubles (``tests/test_sampled_kernel.py``) and run any other
plant or controller, or everything where no C compiler is found. :func:`sampled_runs`
runs each case once per design.
"""

from __future__ import annotations

import bisect
import itertools
import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
from numpy.typing import ArrayLike

from .design import Designed, TPController
from .sampled import GainTable, LoopPlant, SineInput, kernel_available, run_loop
from ..errors import InputError
from ..model.config import Config
from ..model.friction import scalar_friction
from ..model.servo import SCHED, STATE_NAMES, Servo
from ..tp.transform import TPModel

__all__ = ["CASES", "SimResult", "plant_function", "lf_controller",
           "tp_controller", "gain_table", "constant_gains", "blended_gains", "Reference",
           "simulate", "simulate_tracking", "run_case", "sampled_runs", "sampled_run", "REFERENCE_CASES", "case_reference", "rk4_substeps", "MAX_SUBSTEP",
           "MAX_RHS_EVALS"]

CASES = ("lm-lf", "nm-lf", "nm-tp", "open-loop", "step", "ramp")
REFERENCE_CASES = ("step", "ramp")     # from rest, tracking θ_ref(t)
MAX_SUBSTEP = 25e-6
# The continuous (LSODA) run's work budget: plant evaluations, ~5 us each (~50 s). The
# preset's 200 s nm-tp run takes 0.4 M; a stiff smooth sign (sign_gain 1e4) chatters at
# omega = 0 and takes ~0.7 M per simulated second: beyond the budget the run stops with
# an error instead of running for hours. A run whose pace (evaluations per simulated
# second so far) projects beyond the budget stops as soon as that is clear, after
# STALL_WARMUP evaluations (~1 s) instead of spending the whole budget first: the 24 V
# motor of examples/my_motor.toml chatters at 2.5 M evaluations per simulated second.
MAX_RHS_EVALS = 10_000_000
STALL_WARMUP = 200_000


class _Stalled(Exception):
    def __init__(self, t: float, evals: int, projected: float) -> None:
        super().__init__(t)
        self.t, self.evals, self.projected = t, evals, projected

# the plant on floats, f(x0, x1, x2, u) -> (dx0, dx1, dx2), and a state feedback on
# floats, u(x0, x1, x2) -> u
_Plant = Callable[[float, float, float, float], tuple[float, float, float]]
_Feedback = Callable[[float, float, float], float]


@dataclass
class SimResult:
    """A simulated run: time, state (M, 3) and input (M,)."""

    case: str
    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    sampled: bool
    sample_time: float | None = None
    info: dict = field(default_factory=dict)
    reference: np.ndarray | None = None    # θ_ref at each sample (tracking runs)
    integrator: np.ndarray | None = None   # z at each sample (integral action)

    def summary(self) -> dict:
        xf = self.x[-1]
        ref = 0.0 if self.reference is None else float(self.reference[-1])
        out = {"case": self.case, "t_end": float(self.t[-1]),
               "final_state": {n: float(v) for n, v in zip(STATE_NAMES, xf)},
               "abs_theta_error": float(abs(xf[0] - ref)),
               "max_abs_u": float(np.max(np.abs(self.u))),
               "sampled": self.sampled, "sample_time": self.sample_time,
               "samples": int(len(self.t)), **self.info}
        if self.reference is not None:
            out["reference"] = {"theta": ref}
        if self.integrator is not None:
            out["final_integrator"] = float(self.integrator[-1])
        return out


def plant_function(servo: Servo, linear_A: ArrayLike | None = None,
                   linear_B: ArrayLike | None = None) -> _Plant:
    """Plant right-hand side ``f(x0, x1, x2, u) -> (dx0, dx1, dx2)`` on floats.

    With ``linear_A``/``linear_B`` the linear plant ẋ = A x + B u, otherwise the nonlinear
    servo with friction. The function carries its
    :class:`~tpgen.control.sampled.LoopPlant` as ``.loop_plant`` (the compiled loop's
    plant).
    """
    if linear_A is not None:
        A = [[float(v) for v in row] for row in np.asarray(linear_A)]
        B = [float(v) for v in np.asarray(linear_B).ravel()]

        def f(a, b, c, u):
            return (A[0][0] * a + A[0][1] * b + A[0][2] * c + B[0] * u,
                    A[1][0] * a + A[1][1] * b + A[1][2] * c + B[1] * u,
                    A[2][0] * a + A[2][1] * b + A[2][2] * c + B[2] * u)
        f.loop_plant = LoopPlant(A=tuple(map(tuple, A)), B=tuple(B))
        return f
    m = servo.motor
    tau = scalar_friction(servo.friction)
    kj, ji = m.Kt / m.J, 1.0 / m.J
    kel, ral, il = m.Ke / m.La, m.Ra / m.La, 1.0 / m.La

    def f(theta, omega, current, u):
        return (omega, kj * current - ji * tau(omega), -kel * omega - ral * current + il * u)
    f.loop_plant = LoopPlant(servo=servo)
    return f


def lf_controller(K: ArrayLike, u_max: float) -> _Feedback:
    """Linear feedback u = sat(−K x) (its gains and bound as ``.loop``)."""
    k0, k1, k2 = (float(v) for v in np.asarray(K).ravel())

    def u(a, b, c):
        v = -(k0 * a + k1 * b + k2 * c)
        return u_max if v > u_max else (-u_max if v < -u_max else v)
    u.loop = (GainTable("constant", (k0, k1, k2), (k0, k1, k2)), u_max)
    return u


def gain_table(model: TPModel, ctrl: TPController) -> GainTable:
    """K(ω) of a single-input servo controller as a table: the gains blended at every
    grid point and, per grid cell, the left point's row p and the increment q − p.

    The weights are linear between grid points, so K(ω) = p + t (q − p) inside a cell
    (t its fraction) is exact; outside the domain the end rows. One column per
    controller state (k, or k + 1 with the integrator). :func:`blended_gains`
    evaluates it in Python, :func:`tpgen.control.sampled.run_loop` in C.
    """
    if model.n_params != len(SCHED):
        raise ValueError("the servo controller is scheduled by one parameter (ω)")
    g = model.grid[0]
    # the grid spacing as TPModel.weight computes it: g[1] - g[0] differs in the last
    # bits, which moves the position mid-grid by 2e-11 of a cell for the preset
    n = len(g)
    Kg = np.einsum("gi,imk->gmk", model.grid_weights[0], ctrl.gains)[:, 0, :]
    Kl = [tuple(float(v) for v in row) for row in Kg]
    # per cell (p, q − p): one multiply-add per gain (the form the reference rounds as)
    P = np.array(Kl[:-1]).reshape(-1, Kg.shape[1])
    D = np.array([tuple(y - x for x, y in zip(p, q)) for p, q in zip(Kl, Kl[1:])]
                 ).reshape(-1, Kg.shape[1])
    if not model.uniform[0]:
        gl = [float(v) for v in g]
        return GainTable("grid", Kl[0], Kl[-1], P, D, grid=np.array(gl),
                         dg=np.array([y - x for x, y in zip(gl, gl[1:])]))
    return GainTable("uniform", Kl[0], Kl[-1], P, D, a=float(g[0]),
                     h=float((g[-1] - g[0]) / (n - 1)))


def constant_gains(K: ArrayLike) -> Callable[[float], tuple[float, ...]]:
    """The linear controller's K(ω) ≡ K (the LF cases' K¹) as a closure, with its
    :class:`~tpgen.control.sampled.GainTable` as ``.table``."""
    k = tuple(float(v) for v in np.asarray(K).ravel())

    def K_of(om):
        return k
    K_of.table = GainTable("constant", k, k)
    return K_of


def blended_gains(model: TPModel, ctrl: TPController) -> Callable[[float], tuple[float, ...]]:
    """K(ω) of a single-input servo controller (:func:`gain_table`) as a closure on
    floats, linearly interpolated in the grid cell, clamped outside the domain. NaN ω
    gives the first row (the law then gives NaN through the state). The closure
    carries its table as ``.table`` (what the compiled loop evaluates)."""
    tab = gain_table(model, ctrl)
    cells = [(tuple(p), tuple(d)) for p, d in zip(tab.P.tolist(), tab.D.tolist())]
    first, last, top = tab.first, tab.last, len(cells)
    if tab.kind == "grid":                        # non-uniform grid: cell by bisection
        gl, dg = tab.grid.tolist(), tab.dg.tolist()
        lo, hi = gl[0], gl[-1]

        def K(om):
            if lo < om < hi:
                j = bisect.bisect_right(gl, om) - 1
                t = (om - gl[j]) / dg[j]
                p, d = cells[j]
                return tuple(x + t * dx for x, dx in zip(p, d))
            return last if om >= hi else first
    elif tab.ncol == 3:                           # unrolled: called every sample
        a, h = tab.a, tab.h

        def K(om):
            pos = (om - a) / h
            if 0.0 < pos < top:
                j = int(pos)
                t = pos - j
                (p0, p1, p2), (d0, d1, d2) = cells[j]
                return p0 + t * d0, p1 + t * d1, p2 + t * d2
            return last if pos >= top else first
    else:
        a, h = tab.a, tab.h

        def K(om):
            pos = (om - a) / h
            if 0.0 < pos < top:
                j = int(pos)
                t = pos - j
                p, d = cells[j]
                return tuple(x + t * dx for x, dx in zip(p, d))
            return last if pos >= top else first
    K.table = tab
    return K


def tp_controller(model: TPModel, ctrl: TPController) -> _Feedback:
    """The servo's TP control law as a closure on Python floats.

    The fast path of :func:`tpgen.control.design.control_law` (the reference) for the sampled
    loop, which calls it every sample: the servo's one parameter is ω (state 1,
    :data:`tpgen.model.servo.SCHED`).

    Parameters
    ----------
    model : TPModel
        One scheduling parameter (ω) on a uniform grid.
    ctrl : TPController
        Single-input gains.

    Returns
    -------
    u : callable
        ``u(theta, omega, current) -> float`` [V].

    Notes
    -----
    .. math:: u = \\operatorname{sat}_{\\pm u_{max}}\\Big(-\\sum_r w_r(\\omega) K_r\\, x\\Big)

    The weights are linear between grid points (clamped outside the domain), so K(ω) is
    too: the gains blended at every grid point are interpolated instead of the weights.
    ``tests/test_law.py`` compares it with the reference (inside and outside the domain
    and on the grid points). A NaN ω gives NaN, as the reference does. Its gain table
    and bound are ``.loop`` (the compiled loop's controller).
    """
    K = blended_gains(model, ctrl)
    u_max = ctrl.u_max

    def u(th, om, cu):
        K0, K1, K2 = K(om)
        v = -(K0 * th + K1 * om + K2 * cu)
        return u_max if v > u_max else (-u_max if v < -u_max else v)
    u.loop = (K.table, u_max)
    return u


@dataclass(frozen=True)
class Reference:
    """The position reference θ_ref(t) [rad]: zero, a step of ``size`` at t = 0, or a
    ramp of ``rate`` [rad/s] from 0."""

    kind: str = "zero"
    size: float = 0.0
    rate: float = 0.0

    def __call__(self, t: float) -> float:
        if self.kind == "step":
            return self.size
        if self.kind == "ramp":
            return self.rate * t
        return 0.0


def case_reference(cfg: Config, case: str) -> tuple[Reference, tuple[float, float, float]]:
    """The reference and initial state of a case: ``step`` and ``ramp`` start from rest
    (``simulation.step`` [rad], ``simulation.ramp`` [rad/s]); the published cases
    regulate to 0 from ``simulation.x0``."""
    sim = cfg.simulation
    if case == "step":
        return Reference("step", size=sim.step), (0.0, 0.0, 0.0)
    if case == "ramp":
        return Reference("ramp", rate=sim.ramp), (0.0, 0.0, 0.0)
    return Reference(), tuple(float(v) for v in sim.x0)


def simulate_tracking(f: _Plant, K: Callable[[float], Sequence[float]], u_max: float,
                      x0: Sequence[float], reference: Reference, duration: float, *,
                      integral: bool, sampled: bool = False, sample_time: float = 5e-5,
                      output_step: float = 1e-3, case: str = "custom",
                      anti_windup: bool = True) -> SimResult:
    """Integrate the plant under u = sat(−K(ω) (θ − θ_ref, ω, i[, z])).

    With ``integral`` the controller integrates the tracking error, ż = θ − θ_ref, and
    the integrator stops while u is saturated (conditional integration: no windup).
    Sampled: zero-order hold at ``sample_time``, z_{k+1} = z_k + Ts·e_k after a sample
    whose u was not saturated — what the generated C does; continuous: LSODA on
    (θ, ω, i, z).

    Parameters
    ----------
    f : callable
        Plant ``f(x0, x1, x2, u)``, see :func:`plant_function`.
    K : callable
        ``K(ω) -> gains`` (:func:`blended_gains`, or constant gains).
    reference : Reference
    anti_windup : bool
        False integrates through saturation too (the windup the generated C avoids;
        for comparison).
    """
    a0, b0, c0 = (float(v) for v in x0)
    if sampled:
        return _tracking_sampled(f, K, u_max, (a0, b0, c0), reference, duration,
                                 integral, sample_time, case, anti_windup)

    def law(t, y):
        e = y[0] - reference(t)
        g = K(y[1])
        v = -(g[0] * e + g[1] * y[1] + g[2] * y[2] + (g[3] * y[3] if integral else 0.0))
        return v, (u_max if v > u_max else (-u_max if v < -u_max else v)), e

    def rhs(t, y):
        v, u, e = law(t, y)
        return (*f(y[0], y[1], y[2], u),
                e if (integral and (u == v or not anti_windup)) else 0.0)

    sol = _lsoda(rhs, [a0, b0, c0, 0.0], duration, output_step)
    y = sol.y.T
    u = np.array([law(t, yy)[1] for t, yy in zip(sol.t, y)])
    return SimResult(case=case, t=sol.t, x=y[:, :3], u=u, sampled=False,
                     info={"integrator": "LSODA"},
                     reference=np.array([reference(t) for t in sol.t]),
                     integrator=y[:, 3] if integral else None)


def _tracking_sampled(f, K, u_max, x0, reference, duration, integral, Ts, case,
                      anti_windup=True):
    steps = int(round(duration / Ts))
    n_sub = rk4_substeps(Ts)
    run = None
    if isinstance(reference, Reference):
        kind = reference.kind if reference.kind in ("step", "ramp") else "zero"
        run = _compiled(f, getattr(K, "table", None), u_max, x0, Ts, steps, n_sub,
                        reference=(kind, float(reference.size), float(reference.rate)),
                        tracking=True, integral=integral, anti_windup=anti_windup)
    if run is None:
        run = _tracking_loop(f, K, u_max, x0, reference, Ts, steps, n_sub, integral,
                             anti_windup)
    X, U, R, Z = run
    return SimResult(case=case, t=np.arange(steps + 1) * Ts, x=X, u=U, sampled=True,
                     sample_time=Ts, info=_rk4_info(Ts, n_sub),
                     reference=R, integrator=Z if integral else None)


def _rk4_info(Ts: float, n_sub: int) -> dict:
    return {"integrator": f"RK4, {n_sub} substeps of {Ts / n_sub:.3g} s"}


def _compiled(f, gains, u_max, x0, Ts, steps, n_sub, **law):
    """The run in C (:func:`tpgen.control.sampled.run_loop`) when the plant, the
    controller (or input) and the kernel allow it, else None (the Python loop runs)."""
    plant = getattr(f, "loop_plant", None)
    if plant is None or gains is None or not kernel_available():
        return None
    if isinstance(gains, GainTable) and (gains.ncol not in (3, 4)
                                         or law.get("integral") and gains.ncol != 4):
        return None
    return run_loop(plant, gains, float(u_max), tuple(float(v) for v in x0), float(Ts),
                    steps, n_sub, **law)


def _tracking_loop(f, K, u_max, x0, reference, Ts, steps, n_sub, integral,
                   anti_windup=True):
    """The sampled tracking loop in Python: (X, U, R, Z) at every sample.

    The reference of the compiled loop (:func:`tpgen.control.sampled.run_loop`,
    which ``tests/test_sampled_kernel.py`` compares with it bit for bit); it also runs
    any plant or K(ω) that this module did not make.
    """
    h = Ts / n_sub
    X = np.empty((steps + 1, 3))
    U = np.empty(steps + 1)
    R = np.empty(steps + 1)
    Z = np.empty(steps + 1)
    a, b, c = x0
    z = 0.0
    for k in range(steps + 1):
        r = reference(k * Ts)
        e = a - r
        g = K(b)
        v = -(g[0] * e + g[1] * b + g[2] * c + (g[3] * z if integral else 0.0))
        u = u_max if v > u_max else (-u_max if v < -u_max else v)
        X[k], U[k], R[k], Z[k] = (a, b, c), u, r, z
        if k == steps:
            break
        if integral and (u == v or not anti_windup):   # no windup: frozen while saturated
            z += Ts * e
        a, b, c = rk4(f, a, b, c, u, h, n_sub)
    return X, U, R, Z


def rk4_substeps(Ts: float) -> int:
    """Number of RK4 substeps per sample: the smallest n with Ts/n ≤ 25 µs."""
    return max(1, math.ceil(Ts / MAX_SUBSTEP - 1e-9))


def simulate(f: _Plant, controller: _Feedback | None, x0: Sequence[float], duration: float,
             *, sampled: bool = False, sample_time: float = 5e-5,
             output_step: float = 1e-3, input_fn: Callable[[float], float] | None = None,
             case: str = "custom") -> SimResult:
    """Integrate the plant f under a state feedback (or an open-loop input).

    Parameters
    ----------
    f : callable
        Plant ``f(x0, x1, x2, u)``, see :func:`plant_function`.
    controller : callable or None
        ``u(x0, x1, x2)``; None with ``input_fn(t)`` for open loop.
    sampled : bool
        Zero-order-hold sampled control at ``sample_time`` (RK4 substeps) instead of
        continuous control (LSODA).
    output_step : float
        Spacing of the recorded samples of a continuous run [s]; a sampled run records
        every sample.
    """
    x0 = [float(v) for v in x0]
    if sampled:
        return _simulate_sampled(f, controller, input_fn, x0, duration, sample_time, case)

    def uof(t, y):
        return input_fn(t) if controller is None else controller(y[0], y[1], y[2])

    def rhs(t, y):
        return f(y[0], y[1], y[2], uof(t, y))

    sol = _lsoda(rhs, x0, duration, output_step)
    x = sol.y.T
    u = np.array([uof(t, y) for t, y in zip(sol.t, x)])
    return SimResult(case=case, t=sol.t, x=x, u=u, sampled=False,
                     info={"integrator": "LSODA"})


def _lsoda(rhs: Callable, y0: Sequence[float], duration: float, output_step: float):
    """LSODA (rtol 1e-9) from y0 over [0, duration], recorded every ``output_step``,
    with a budget of MAX_RHS_EVALS right-hand-side evaluations.

    Raises
    ------
    InputError
        The run stalled (the budget is spent: stiff friction chattering at zero
        velocity) or the solver failed; one line with the time reached.
    """
    from scipy.integrate import solve_ivp   # deferred: tests/test_structure.py DEFERRED

    evals = 0
    warmup = min(STALL_WARMUP, MAX_RHS_EVALS)

    def counted(t, y):
        nonlocal evals
        evals += 1
        if evals >= warmup and evals % 10_000 == 0 or evals > MAX_RHS_EVALS:
            projected = evals * duration / max(t, 1e-300)
            if projected > MAX_RHS_EVALS:
                raise _Stalled(t, evals, projected)
        return rhs(t, y)

    t_eval = np.linspace(0.0, duration, int(round(duration / output_step)) + 1)
    try:
        sol = solve_ivp(counted, (0.0, duration), list(y0), method="LSODA", t_eval=t_eval,
                        rtol=1e-9, atol=1e-12, max_step=max(duration / 200, 1e-4))
    except _Stalled as exc:
        raise InputError("simulation", f"the continuous run stalled at t = {exc.t:.4g} s "
                         f"of {duration:g} s ({exc.evals} plant evaluations so far, on "
                         f"course for {exc.projected:.2g} against a budget of "
                         f"{MAX_RHS_EVALS:.2g}: stiff friction at zero velocity); run it "
                         "sampled (--sampled) or shorter") from None
    if not sol.success:
        raise InputError("simulation", f"the continuous run failed at t = "
                         f"{float(sol.t[-1]) if sol.t.size else 0.0:.4g} s of {duration:g}"
                         f" s: {sol.message}")
    return sol


def _simulate_sampled(f, controller, input_fn, x0, duration, Ts, case):
    steps = int(round(duration / Ts))
    n_sub = rk4_substeps(Ts)
    spec = getattr(controller if controller is not None else input_fn, "loop", None)
    run = None if spec is None else _compiled(f, spec[0], spec[1], x0, Ts, steps, n_sub)
    if run is None:
        if controller is None:                        # open loop: the input held per sample
            samples = itertools.count()

            def controller(a, b, c):
                return input_fn(next(samples) * Ts)
        X, U = _regulation_loop(f, controller, x0, Ts, steps, n_sub)
    else:
        X, U = run[0], run[1]
    return SimResult(case=case, t=np.arange(steps + 1) * Ts, x=X, u=U, sampled=True,
                     sample_time=Ts, info=_rk4_info(Ts, n_sub))


def _regulation_loop(f, controller, x0, Ts, steps, n_sub):
    """The sampled loop under a state feedback in Python: (X, U) at every sample.

    The reference of the compiled loop (:func:`tpgen.control.sampled.run_loop`,
    which ``tests/test_sampled_kernel.py`` compares with it bit for bit); it also runs
    any plant or controller that this module did not make.
    """
    h = Ts / n_sub
    X = np.empty((steps + 1, 3))
    U = np.empty(steps + 1)
    a, b, c = x0
    for k in range(steps):
        u = controller(a, b, c)
        X[k] = (a, b, c)
        U[k] = u
        a, b, c = rk4(f, a, b, c, u, h, n_sub)
    X[steps] = (a, b, c)
    U[steps] = controller(a, b, c)
    return X, U


def rk4(f: _Plant, a: float, b: float, c: float, u: float, h: float,
        n: int) -> tuple[float, float, float]:
    """n classical RK4 steps of size h with the input held at u."""
    h2, h6 = 0.5 * h, h / 6.0
    for _ in range(n):
        k1 = f(a, b, c, u)
        k2 = f(a + h2 * k1[0], b + h2 * k1[1], c + h2 * k1[2], u)
        k3 = f(a + h2 * k2[0], b + h2 * k2[1], c + h2 * k2[2], u)
        k4 = f(a + h * k3[0], b + h * k3[1], c + h * k3[2], u)
        a += h6 * (k1[0] + 2.0 * (k2[0] + k3[0]) + k4[0])
        b += h6 * (k1[1] + 2.0 * (k2[1] + k3[1]) + k4[1])
        c += h6 * (k1[2] + 2.0 * (k2[2] + k3[2]) + k4[2])
    return a, b, c


def run_case(cfg: Config, model: TPModel, ctrl: TPController, case: str, *,
             duration: float | None = None, sampled: bool = False) -> SimResult:
    """Run one published case on a designed servo.

    The linear cases use vertex 1 (the first vertex, A¹: the high-speed, small-viscosity
    system) and its gain K¹.
    """
    if case not in CASES:
        raise ValueError(f"case: unknown case {case!r}; expected one of {', '.join(CASES)}")
    sim = cfg.simulation
    T = sim.duration if duration is None else duration
    Ts = cfg.control.sample_time
    V1 = model.vertices.reshape((-1,) + model.vertices.shape[-2:])[0]
    K1 = ctrl.gains.reshape((-1,) + ctrl.gains.shape[-2:])[0]
    if case == "open-loop":
        amp, off, fr = sim.amplitude, sim.offset, sim.frequency
        umax = cfg.control.u_max

        def input_fn(t):
            v = off + amp * math.sin(2.0 * math.pi * fr * t)
            return max(-umax, min(umax, v))
        input_fn.loop = (SineInput(float(off), float(amp), 2.0 * math.pi * fr), umax)
        return simulate(plant_function(cfg.servo), None, (0.0, 0.0, 0.0), T,
                        input_fn=input_fn, sampled=sampled, sample_time=Ts, case=case)
    if case == "lm-lf":
        f = plant_function(cfg.servo, V1[:, :3], V1[:, 3:])
    else:
        f = plant_function(cfg.servo)
    if ctrl.integral or case in REFERENCE_CASES:
        ref, x0 = case_reference(cfg, case)
        # the linear controller: constant
        K = constant_gains(K1) if case in ("lm-lf", "nm-lf") else blended_gains(model, ctrl)
        return simulate_tracking(f, K, ctrl.u_max, x0, ref, T, integral=ctrl.integral,
                                 sampled=sampled, sample_time=Ts, case=case)
    u = tp_controller(model, ctrl) if case == "nm-tp" else lf_controller(K1, ctrl.u_max)
    return simulate(f, u, sim.x0, T, sampled=sampled, sample_time=Ts, case=case)


def sampled_runs(d: Designed, cases: Sequence[str], *,
                 duration: float | None = None) -> list[SimResult]:
    """The sampled runs of published cases on a designed servo, each simulated once per
    design: :func:`run_case` (``sampled=True``) the first time, the same result after.

    The range derivation (:func:`tpgen.codegen.fixedpoint.plan_servo`) and the quality
    checks (:func:`tpgen.control.quality.check_nm_cases`) of one ``tpgen design`` or
    ``tpgen emit`` share these runs. They are kept on ``d`` for as long as its ``cfg``,
    ``model`` and ``ctrl`` are the same objects; their arrays are read-only. The runs
    not yet made are made at once, one thread each (the compiled loop releases the
    GIL), so the cases of one request cost the longest of them on enough cores.

    Parameters
    ----------
    d : Designed
    cases : sequence of str
        Each one of :data:`CASES`.
    duration : float, optional
        Seconds (default ``simulation.duration``).

    Returns
    -------
    list of SimResult
        In the order of ``cases``.
    """
    T = float(d.cfg.simulation.duration if duration is None else duration)
    memo = getattr(d, "_sampled_runs", None)
    if memo is None or memo[0] is not d.cfg or memo[1] is not d.model or memo[2] is not d.ctrl:
        memo = (d.cfg, d.model, d.ctrl, {})
        d._sampled_runs = memo
    runs = memo[3]
    todo = [c for c in dict.fromkeys(cases) if (c, T) not in runs]

    def work(case):
        return run_case(d.cfg, d.model, d.ctrl, case, duration=T, sampled=True)
    if len(todo) > 1 and kernel_available():
        with ThreadPoolExecutor(len(todo)) as pool:   # the first error raises, in order
            results = list(pool.map(work, todo))
    else:
        results = [work(c) for c in todo]
    for c, r in zip(todo, results):
        for a in (r.t, r.x, r.u, r.reference, r.integrator):
            if a is not None:
                a.flags.writeable = False
        runs[(c, T)] = r
    return [runs[(c, T)] for c in cases]


def sampled_run(d: Designed, case: str, *, duration: float | None = None) -> SimResult:
    """One run of :func:`sampled_runs`: the sampled ``case`` on ``d``, simulated once per
    design."""
    return sampled_runs(d, [case], duration=duration)[0]
