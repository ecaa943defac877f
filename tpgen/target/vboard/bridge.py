"""Virtual board: the power stage and the motor behind TIM1's outputs.

:class:`HBridge` takes the gate signals of each PWM period from
:meth:`tpgen.target.vboard.timers.AdvancedTimer.outputs` (bus signal ``"TIM1_PERIOD"``)
and gives the motor the period's average terminal voltage:

- ``"complementary"``: a full bridge, two legs (A = motor +, B = motor -), a high and a
  low gate each. A leg is at Vbus with its high gate on, at 0 with its low gate on; with
  both off (the dead time) the current runs through a freewheeling diode: out of the leg
  (i > 0 for leg A) through the low diode, -Vd, into it through the high diode, Vbus + Vd.
  With i = 0 and a leg floating no current flows: the terminal voltage is taken as the
  back-EMF Ke ω (no current starts).
- ``"sign-magnitude"``: a VNH/DRV8871-type driver: one PWM input and a direction pin (a
  GPIO); PWM high drives ±Vbus by the direction, PWM low brakes (both low sides on: 0 V).

A gate the timer does not drive (Table 94 "output disabled") is off: the gate driver's
input pull-down. **Shoot-through rule**: a real leg needs ``min_deadtime`` (the power
stage's switching delay, default 100 ns) between one switch turning off and the other
turning on; a gate turning on earlier than that after the other gate of its leg turned
off, or both gates on at once, is reported with ``bus.fault`` (the run stops).

The motor is stepped once per period with the average voltage held (:func:`c_plant_step`:
the project's C plant, ``templates/plant.c.j2``, whose step integrates one sample of
``Ts`` seconds with u held; ``Ts`` is set to the period). That is the state-space
average of the switched circuit: the RL part is linear in u, so the average voltage
gives the average current to first order in T / (La / Ra) (50 µs against 0.41 ms on the
preset). Between steps the state is extrapolated (:meth:`HBridge.state_at`: θ + ω Δt)
for the encoder and the ADC.

The average is not taken with the current's sign held over the period: the voltage of
a dead interval depends on the current's sign at that instant, and near i = 0 the
ripple crosses zero inside the period. With the motor's ``la`` given, the period's
mean voltage follows the current through its switching segments (:func:`_ripple`,
from the period's start, where the ADC samples): each dead interval's diode by the
instantaneous sign, and a current that reaches zero in a dead interval clamped there
until a gate drives the leg again. The dead time's error is then a ramp over
``|i| < 2 Vbus t_d / La`` (48 mA on the walk-through motor at 500 ns), and at i = 0 a
pulse shorter than the dead time drives no current, as on a real bridge; with the
sign held it was a relay at every |i| > 0.
"""

from __future__ import annotations

import math
from typing import Callable, Sequence

import numpy as np

from ...model.config import Config
from ...model.sensors import SensorsConfig
from ...verify.compiled import CompiledPlant, plant_module_dir
from .bus import Peripheral, VBoardError
from .timers import AdvancedTimer

__all__ = ["HBridge", "c_plant_step", "encoder_input", "BRIDGE_KINDS"]

BRIDGE_KINDS = ("complementary", "sign-magnitude")

Step = Callable[[Sequence[float], float, float], tuple[float, float, float]]


def c_plant_step(cfg: Config) -> Step:
    """``step(x, u, dt) -> x``: the compiled plant of ``cfg`` (cffi), one step of ``dt``
    seconds with u held, a stepper per distinct ``dt`` (the C step takes its sample time
    from its parameters; its RK4 substep count is the module's, fixed by the config's
    sample time: a shorter ``dt`` has shorter substeps)."""
    plant = CompiledPlant.load(plant_module_dir(cfg))
    steppers: dict[float, Callable] = {}

    def step(x, u, dt):
        s = steppers.get(dt)
        if s is None:
            if len(steppers) > 32:             # idle steps of varying length
                steppers.clear()
            plant.params = {**plant.params, "Ts": float(dt)}
            s = steppers[dt] = plant.stepper()
        return s(x, u)
    return step


def encoder_input(bridge: HBridge, sensors: SensorsConfig) -> Callable[[int], int]:
    """``index(cycle)``: the encoder's quadrature index at a core cycle, floor(θ / q_θ)
    (:func:`tpgen.model.sensors.encoder_count`, q_θ = 2π / (cpr · gear), the axis
    angle θ of the plant)."""
    q = sensors.theta_quantum
    return lambda t: math.floor(bridge.state_at(t)[0] / q)


class HBridge(Peripheral):
    """The H-bridge and the motor (see the module docstring).

    A block without registers (size 0): ``Bus.add`` attaches it, and it then listens
    to ``"TIM1_PERIOD"``.

    Parameters
    ----------
    timer : AdvancedTimer
        TIM1, whose outputs drive the gates.
    step : callable
        ``step(x, u, dt) -> x`` of the motor (:func:`c_plant_step`).
    kind : str
        ``"complementary"`` or ``"sign-magnitude"``.
    vbus : float
        Supply voltage [V].
    ke : float
        Back-EMF constant [V s/rad] (the floating leg at i = 0).
    min_deadtime : float
        The power stage's minimum dead time [s] (the shoot-through rule).
    diode_drop : float
        Forward drop of a freewheeling diode [V].
    legs : ((str, str), (str, str))
        The timer outputs on (high, low) of leg A and leg B.
    pwm, direction : str, callable
        Sign-magnitude: the PWM output and ``direction() -> 0/1`` (the DIR pin's level).
    forward : int
        The DIR level that drives +Vbus (the motor forward); the other drives -Vbus.
        0 by default: the drive HAL sets DIR for a negative command.
    x0 : sequence of 3 floats
        (θ, ω, i) at power-on.
    idle : float
        With no PWM period for this long [s] the motor is stepped anyway (PWM stopped).
    pins : dict or None
        Timer output -> (port, pin number, AF) of the gate's pin (``{"CH1": ("A", 8,
        1)}``, the board's [pins]); None: every output reaches its gate. With pins the
        GPIO decides (RM0090 8.3.2): the timer's output in that AF, the output data bit
        as a GPIO output, the pull or nothing as an input (an undriven gate is off),
        and a pin in another AF (driven by another peripheral) is a fault.
    la, ra : float
        The motor's inductance [H] and resistance [Ω]: with every gate off for a
        whole period the diodes' conduction ends when the current reaches 0 (0: not
        modelled, the period's diode voltage is held).
    trip_current : float or None
        The power stage's over-current comparator [A] on the BKIN pin: |i| above it
        drives BKIN to 0 (:meth:`AdvancedTimer.break_input`; the HAL sets BKP = 0).
    """

    name = "BRIDGE"
    base = 0
    size = 0

    def __init__(self, timer: AdvancedTimer, step: Step, *, kind: str = "complementary",
                 vbus: float = 24.0, ke: float = 0.0, min_deadtime: float = 100e-9,
                 diode_drop: float = 0.7, legs=(("CH1", "CH1N"), ("CH2", "CH2N")),
                 pwm: str = "CH1", direction: Callable[[], int] | None = None,
                 forward: int = 0,
                 x0: Sequence[float] = (0.0, 0.0, 0.0), idle: float = 1e-3,
                 pins: dict | None = None, trip_current: float | None = None,
                 la: float = 0.0, ra: float = 0.0) -> None:
        super().__init__()
        if kind not in BRIDGE_KINDS:
            raise VBoardError("bridge.kind", f"{kind!r}: expected one of "
                              f"{', '.join(BRIDGE_KINDS)}")
        if not vbus > 0 or min_deadtime < 0 or diode_drop < 0:
            raise VBoardError("bridge", "vbus must be > 0, min_deadtime and diode_drop >= 0")
        if kind == "sign-magnitude" and direction is None:
            raise VBoardError("bridge.direction", "a sign-magnitude driver needs the DIR "
                              "pin's level")
        self.timer, self.step, self.kind = timer, step, kind
        self.vbus, self.ke, self.vd = float(vbus), float(ke), float(diode_drop)
        self.min_deadtime, self.legs, self.pwm = min_deadtime, legs, pwm
        self.direction, self.forward = direction, forward
        self.idle = idle
        self.x = tuple(float(v) for v in x0)
        self.pins, self.trip_current = dict(pins or {}), trip_current
        self.la, self.ra = float(la), float(ra)
        self._off: dict[str, int] = {}      # gate -> cycle it last turned off
        self._on_end: dict[str, bool] = {}  # gate -> on at the end of the last step
        self.t_last = 0
        self.times: list[int] = []
        self.states: list[tuple[float, float, float]] = [self.x]
        self.volts: list[float] = []

    def attached(self) -> None:
        """The motor's time starts now; listen to the PWM."""
        self.t_last = self.bus.now
        self.times = [self.t_last]
        self.bus.connect("TIM1_PERIOD", self._period)

    def _hz(self) -> float:
        return self.bus.clock_hz("HCLK")

    def _seconds(self, t0: int, t1: int) -> float:
        """[t0, t1) in seconds at the current HCLK (a window across a clock switch, once
        at boot, is counted at the new clock): cycles / HCLK, the same float for every
        period of the same length (one C stepper per length, :func:`c_plant_step`)."""
        return (t1 - t0) / self._hz()

    # -- the motor's state between steps -------------------------------------------
    def state_at(self, t: int) -> tuple[float, float, float]:
        """(θ, ω, i) at cycle t >= the last step: θ extrapolated with ω."""
        th, w, i = self.x
        return th + w * (t - self.t_last) / self._hz(), w, i

    def set_state(self, x: Sequence[float]) -> None:
        """Set (θ, ω, i) now (a disturbance): the motor is first stepped to now, so the
        state holds from this cycle on."""
        now = self.bus.now
        if now > self.t_last:
            self._step_to(now)
        self.x = tuple(float(v) for v in x)
        self.states[-1] = self.x

    def trajectory(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(cycles (n+1,), states (n+1, 3), volts (n,)) of every step so far."""
        return (np.array(self.times), np.array(self.states), np.array(self.volts))

    # -- stepping ----------------------------------------------------------------
    def next_event(self) -> int | None:
        return self.t_last + max(1, int(self.idle * self._hz()))

    def advance(self, now: int) -> None:
        if now - self.t_last >= self.idle * self._hz():
            self._step_to(now)

    def _period(self, t0: int, t1: int) -> None:
        if t1 > self.t_last:
            self._step_to(t1)

    def _step_to(self, t1: int) -> None:
        t0 = self.t_last
        used = (*self.legs[0], *self.legs[1]) if self.kind == "complementary" else (self.pwm,)
        gates = self._gates(self.timer.outputs(t0, t1, used), t0, t1)
        dt = self._seconds(t0, t1)
        if self.kind == "complementary" and self._all_off(gates) and self.x[2] != 0.0 \
                and self.la > 0:
            u = self._freewheel(dt)
        else:
            u = (self._full_bridge(gates, t0, t1) if self.kind == "complementary" else
                 self._sign_magnitude(gates, t0, t1))
            self.x = tuple(float(v) for v in self.step(self.x, u, dt))
        if not all(np.isfinite(self.x)):
            self.bus.fault(f"motor: the plant's state is not finite ({self.x}) after "
                           f"u = {u:g} V")
        self.t_last = t1
        self.times.append(t1)
        self.states.append(self.x)
        self.volts.append(u)
        if self.trip_current is not None:
            self.timer.break_input(0 if abs(self.x[2]) > self.trip_current else 1, t1)

    def _gates(self, outs: dict, t0: int, t1: int) -> dict:
        """The gate levels through the GPIO (``pins``; RM0090 8.3.2, 8.4.9/8.4.10)."""
        for name, (port, n, af) in self.pins.items():
            if name not in outs:
                continue
            pin = self.bus.pin(port, n)
            if pin.mode == "af" and pin.af == af:
                continue
            if pin.mode == "af":
                self.bus.fault(f"gate {name} on P{port}{n} is in AF{pin.af}, not the "
                               f"timer's AF{af}: another peripheral drives the gate")
            outs[name] = [(t0, t1, pin.out if pin.mode == "output" else pin.level)]
        return outs

    def _check_leg(self, leg: str, names: tuple[str, str], segs: tuple, t1: int) -> None:
        """The shoot-through rule (module docstring) on one leg's two gates over a
        period, with the last turn-off of each gate from the periods before."""
        ons, offs = {}, {}
        for g, sg in zip(names, segs):
            was_on = self._on_end.get(g, False)
            ons[g] = [a for k, (a, b, lvl) in enumerate(sg) if lvl and
                      (k > 0 or not was_on)]
            offs[g] = [b for k, (a, b, lvl) in enumerate(sg) if lvl and k < len(sg) - 1]
        (ga, sa), (gb, sb) = zip(names, segs)
        for a, b, lvl in sa:
            for c, d, lv2 in sb:
                if lvl and lv2 and c < b and a < d:
                    self.bus.fault(f"shoot-through: leg {leg}'s {ga} and {gb} are on at "
                                   f"once from cycle {max(a, c)}")
                    return
        min_cyc = self.min_deadtime * self._hz()
        for g, other in ((ga, gb), (gb, ga)):
            for a in ons[g]:
                prior = [t for t in offs[other] if t <= a]
                off = prior[-1] if prior else self._off.get(other)
                if off is not None and a - off < min_cyc:
                    gap = (a - off) / self._hz() * 1e9
                    self.bus.fault(f"shoot-through: leg {leg}'s {g} turned on {gap:.0f} ns "
                                   f"after {other} turned off (the power stage needs "
                                   f"{self.min_deadtime * 1e9:.0f} ns)")
                    return
        for g, sg in zip(names, segs):
            if offs[g]:
                self._off[g] = offs[g][-1]
            self._on_end[g] = bool(sg[-1][2]) if sg else False

    def _full_bridge(self, gates: dict, t0: int, t1: int) -> float:
        """The period's mean of V_A - V_B (module docstring): with ``la`` > 0 the
        current is followed through the period's segments (:func:`_ripple`), without
        it each dead interval takes the sign of the current at the period's start."""
        legs = []
        for leg, (hn, ln) in zip("AB", self.legs):
            hs, ls = gates[hn], gates[ln]
            self._check_leg(leg, (hn, ln), (hs, ls), t1)
            legs.append(_leg_levels(hs, ls))
        cuts = sorted({t0} | {a for segs in legs for a, _, _ in segs})
        spans = [(cuts[k + 1] if k + 1 < len(cuts) else t1) - a for k, a in enumerate(cuts)]
        levels = [(_level_at(legs[0], a), _level_at(legs[1], a)) for a in cuts]
        if self.la > 0:
            return _ripple(self, levels, spans, self._hz()) / (t1 - t0)
        i = self.x[2]
        total = 0.0
        for (lv_a, lv_b), n in zip(levels, spans):
            v = _pair_volts(lv_a, lv_b, i, self.vbus, self.vd)
            total += n * (self._emf() if v is None else v)
        return total / (t1 - t0)

    def _emf(self) -> float:
        """The terminals of a motor without current: its back-EMF, within ±Vbus."""
        return max(-self.vbus, min(self.vbus, self.ke * self.x[1]))

    def _all_off(self, gates: dict) -> bool:
        return all(not lvl for leg in self.legs for g in leg for _, _, lvl in gates[g])

    def _freewheel(self, T: float) -> float:
        """Every gate off for the whole step (MOE = 0, PWM stopped): the current returns
        to the supply through both legs' diodes, V = -sign(i) (Vbus + 2 Vd), until it
        reaches 0, at t_c = La |i| / |V - Ke ω - Ra i| (the slope at the start); the
        diodes then block, i stays 0 and the terminals float at the back-EMF. The motor
        is stepped over [0, t_c) with V, then over the rest with u = Ke ω and i = 0:
        one averaged step would drive the current through zero, which a diode cannot.
        Returns the step's mean voltage."""
        th, w, i = self.x
        v = -(self.vbus + 2.0 * self.vd) if i > 0 else self.vbus + 2.0 * self.vd
        slope = (v - self.ke * w - self.ra * i) / self.la
        tc = -i / slope if slope * i < 0 else T
        if tc >= T:
            self.x = tuple(float(x) for x in self.step(self.x, v, T))
            return v
        x = self.step(self.x, v, tc)
        e = max(-self.vbus, min(self.vbus, self.ke * x[1]))
        x = self.step((x[0], x[1], 0.0), e, T - tc)
        self.x = (float(x[0]), float(x[1]), 0.0)
        return (tc * v + (T - tc) * e) / T

    def _sign_magnitude(self, gates: dict, t0: int, t1: int) -> float:
        """PWM high: +Vbus with DIR at ``forward``, -Vbus otherwise; low: brake, 0 V."""
        s = 1.0 if self.direction() == self.forward else -1.0
        on = sum(b - a for a, b, lvl in gates[self.pwm] if lvl)
        return s * self.vbus * on / (t1 - t0)


def _pair_volts(lv_a, lv_b, i: float, vbus: float, vd: float) -> float | None:
    """V_A - V_B of the legs' levels (1 high gate on, 0 low gate on, None both off:
    the diode the current ``i`` takes), None with a leg floating at i = 0."""
    out = []
    for lvl, leg in ((lv_a, "A"), (lv_b, "B")):
        if lvl is not None:
            out.append(vbus if lvl else 0.0)
        elif i == 0.0:
            return None
        elif (i > 0) == (leg == "A"):                # current out of the leg: low diode
            out.append(-vd)
        else:
            out.append(vbus + vd)
    return out[0] - out[1]


def _ripple(br: HBridge, levels: list, spans: list, hz: float) -> float:
    """The period's volt-cycles ∫ (V_A - V_B) dt of bridge ``br`` (its motor's state
    at the period's start, its La, Ra, Ke, Vbus, Vd) with the current followed
    through the period's segments, ``levels`` (leg A, leg B) held for ``spans``
    cycles of ``hz`` each.

    Notes
    -----
    In a segment the armature obeys L di/dt = V - E - R i (E = Ke ω, ω held over
    the period), i(t) = i_∞ + (i - i_∞) e^(-t/τ), i_∞ = (V - E)/R, τ = L/R. A
    floating leg's diode follows the sign of the current at each instant, and
    the voltage it applies drives the current towards zero: when the current
    reaches zero inside a dead interval the diode blocks, the current stays 0
    (the terminal floats at E) until a gate drives the leg again. This is the
    zero-current clamping of the dead time (J.-W. Choi, S.-K. Sul, "A new
    compensation strategy reducing voltage/current distortion in PWM VSI systems
    operating with low output voltages", IEEE Trans. Ind. Appl. 31(5), 1995). At
    c = 0 both legs float together, at -sign(i) (Vbus + 2 Vd): a current below
    (Vbus + 2 Vd) t_d / L reaches zero in the period's first dead interval and
    stays there, and the period loses L |i| / T of voltage (10 Ω · i on the
    walk-through motor) instead of the relay's 2 t_d (Vbus + 2 Vd) / T, which it
    reaches at about 2 Vbus t_d / L (48 mA at 500 ns): the dead time's error goes
    through zero current on a ramp. Held over the period, the current's sign at
    its start makes it a relay at every i != 0, which the motor does not have."""
    i, e = br.x[2], br.ke * br.x[1]
    la, ra = br.la, br.ra
    tau = la / ra if ra > 0 else math.inf
    total = 0.0
    for (lv_a, lv_b), n in zip(levels, spans):
        v = _pair_volts(lv_a, lv_b, i, br.vbus, br.vd)
        dt = n / hz
        if v is None:                        # at zero, a leg floating: stays 0
            total += n * br._emf()
            continue
        i1 = _rl(i, v - e, la, ra, tau, dt)
        if (lv_a is None or lv_b is None) and i1 * i < 0:  # a diode's current reaches 0
            tc = _zero_time(i, v - e, la, ra, tau)
            total += tc * hz * v + (n - tc * hz) * br._emf()
            i = 0.0
        else:
            total += n * v
            i = i1
    return total


def _leg_levels(hs, ls) -> list:
    """A leg's (start, end, level) segments: 1 with its high gate on, 0 with its low
    gate on, None with both off (the dead interval)."""
    out = []
    cuts = sorted({a for a, _, _ in hs} | {a for a, _, _ in ls})
    end = max(b for _, b, _ in hs)
    for k, a in enumerate(cuts):
        b = cuts[k + 1] if k + 1 < len(cuts) else end
        h, lo = bool(_level_at(hs, a)), bool(_level_at(ls, a))
        out.append((a, b, 1 if h else 0 if lo else None))
    return out


def _rl(i: float, v: float, la: float, ra: float, tau: float, t: float) -> float:
    """The armature current after t [s] under v = V - E: L di/dt = v - R i."""
    if ra <= 0:
        return i + v * t / la
    inf = v / ra
    return inf + (i - inf) * math.exp(-t / tau)


def _zero_time(i: float, v: float, la: float, ra: float, tau: float) -> float:
    """When the current of :func:`_rl` reaches 0 (it does: the caller saw its sign
    change)."""
    if ra <= 0:
        return -i * la / v
    inf = v / ra
    return tau * math.log((i - inf) / (0.0 - inf))


def _level_at(segs, t: int):
    for a, b, lvl in segs:
        if a <= t < b:
            return lvl
    return segs[-1][2] if segs else None
