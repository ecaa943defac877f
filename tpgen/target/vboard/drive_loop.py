"""Virtual board: the drive image in closed loop with the motor, judged as SIL judges.

:func:`run_drive` builds the drive image of a module (``tpgen firmware --hal drive``: the
same ``.bin`` that ``tpgen flash`` writes), runs it on a :class:`~.board.VirtualBoard`
with TIM1, the encoder timer, ADC1 and the H-bridge in front of the module's friction
servo (the C plant, :mod:`.bridge`), and judges what happened:

* the run: no model fault (a shoot-through, a gate pin in the wrong mode), no reset
  (the watchdog), no EXIT or FAULT frame on the serial port (a trip, an overrun, a
  fault: the firmware stopped the drive), the current's zero calibrated to within
  :data:`ZERO_TOLERANCE_CODES` of the sensor's true zero;
* the loop: the speed disturbance ``kick`` (rad/s, given to the motor at ``kick_at``)
  is regulated away — the verdict of :func:`tpgen.verify.observer_loop.judge_observer_run`
  on the true state, sampled at each control tick, with the estimation error — and
  every u and x̂ word the firmware computed equals the bit-exact models' given the
  sensor words it read;
* the bench mode (``setpoints``, a drive planned with ``bench = true``): each set-point
  is sent as a ``PIL_T_SETPOINT`` frame over the USART at its time, the loop is judged
  as tracking the reference the firmware used at each tick (θ_ref = r q_θ; verdict
  ``tracked``), its estimation error that of θ − θ_ref,
  and every telemetry frame must carry the words of its tick and none may be dropped;
* the tick: the control tick's worst activation (PendSV) and the ADC interrupt's, in
  instructions over the whole run and, from power-on (the first tick, which primes the
  observer) to :data:`TRACE_S` after the disturbance, in worst-case cycles (:mod:`.tick_cycles`: the TRM's cycles, the board's flash wait
  states with the ART accelerator taken as off, the exception's entry and return). The
  worst tick's cycles with the ``decimation`` ADC interrupts of its period must fit the
  sample period at the board's clock: a tick that could outlast it would be an overrun
  on a part whose flash is as slow as it may be. Their share of the period is reported
  against the tick budget of the build's check (:data:`tpgen.target.firmware.TICK_BUDGET`,
  which bounds the step and the observer only and leaves the rest to the HAL and the
  interrupts); the instructions the virtual board counts must fit that budget.

The words are taken where the firmware hands them to its HAL: ``hal_read_sensors``
(the latched encoder count and ADC code), ``hal_write_estimate`` (x̂_k) and
``hal_write_command`` (u_k), through code hooks at those functions' entries; the true
state is the motor's at that instant (a few µs after the ADC sampled it).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ...model.config import Config
from ...model.sensors import SensorsConfig
from ...verify.loop import LoopRun, prepare_loop
from ...verify.observer_loop import ObserverRun, judge_observer_run, loop_sensors
from ...verify.verdict import PASSING
from ..bench import BenchScaling, Telemetry, decode_telemetry, encode_setpoint
from ..boards import Board, load_board
from ..codec import (EXIT_MEANING, FAULT_RECORD_FIELDS, PIL_S_EXIT, PIL_S_FAULT,
                     PIL_S_TELEMETRY, CorruptFrame, FrameDecoder, decode_exit_frame,
                     decode_fault_record)
from ..drive import DrivePlan, drive_plan, module_drive_config
from ..firmware import TICK_BUDGET, FirmwareImage, build_firmware, elf_symbols
from .adc import VREF
from .board import VirtualBoard
from .drive import DriveModels, drive_models
from .tick_cycles import HandlerCycles, TickTracer

__all__ = ["DriveRun", "run_drive", "drive_rig", "drive_board", "ZERO_TOLERANCE_CODES"]

#: The calibrated zero may differ from the sensor's by this many codes (noise, rounding).
ZERO_TOLERANCE_CODES = 2
_PENDSV, _ADC_EXC = 14, 16 + 18
#: The virtual time after the disturbance up to which the handlers' activations are
#: traced for their worst-case cycles, from power-on (every instruction is hooked then:
#: slow, so not the whole run).
TRACE_S = 0.05


@dataclass
class DriveRun:
    """One run of the drive image on the virtual board (see the module docstring).

    ``passed`` is True only when ``reasons`` is empty.
    """

    reasons: list[str]
    verdict: str | None
    check: Any
    info: dict
    ticks: int
    plant_seconds: float
    wall_s: float
    worst_tick_instructions: int
    worst_adc_instructions: int
    budget_cycles: float
    period_cycles: float
    zero_code: int
    true_zero_code: int
    frames: list[tuple[int, bytes]]
    log: list
    resets: list
    plan: DrivePlan
    image: Any
    extra: dict = field(default_factory=dict)
    tick_bound: HandlerCycles | None = None
    adc_bound: HandlerCycles | None = None

    @property
    def passed(self) -> bool:
        return not self.reasons

    @property
    def worst_tick_cycles(self) -> int | None:
        """The worst tick's cycles with the ADC interrupts of its period (worst case,
        :mod:`.tick_cycles`); None when no tick was traced."""
        return _tick_load(self.tick_bound, self.adc_bound, self.plan.decimation)

    @property
    def speed(self) -> float:
        """Plant seconds per wall-clock second."""
        return self.plant_seconds / self.wall_s if self.wall_s > 0 else float("inf")

    def to_dict(self) -> dict[str, Any]:
        """What ``tpgen vboard --json`` prints."""
        c = self.check
        return {"pass": self.passed, "reasons": list(self.reasons), "verdict": self.verdict,
                "verdict_reason": None if c is None else c.verdict.reason,
                "ticks": self.ticks, "plant_s": self.plant_seconds, "wall_s": self.wall_s,
                "speed": self.speed, "worst_tick_cycles": self.worst_tick_cycles,
                "worst_tick_instructions": self.worst_tick_instructions,
                "worst_adc_instructions": self.worst_adc_instructions,
                "tick_bound": None if self.tick_bound is None else self.tick_bound.to_dict(),
                "adc_bound": None if self.adc_bound is None else self.adc_bound.to_dict(),
                "budget_cycles": self.budget_cycles, "period_cycles": self.period_cycles,
                "zero_code": self.zero_code, "true_zero_code": self.true_zero_code,
                "u_mismatches": None if c is None else c.u_mismatches,
                "xhat_mismatches": None if c is None else c.xhat_mismatches,
                "estimation_error": self.info.get("sensors", {}).get("estimation_error"),
                "resets": list(self.resets),
                "image": {"bin": str(self.image.bin), "flash_bytes": self.image.flash_bytes,
                          "ram_bytes": self.image.ram_bytes},
                "plan": {"pwm_hz": self.plan.pwm_hz, "decimation": self.plan.decimation,
                         "bridge": self.plan.bridge, "deadtime_ns": self.plan.deadtime_ns}}

    def format(self) -> str:
        """The report ``tpgen vboard`` prints."""
        d = self.to_dict()
        lines = [f"drive image {Path(d['image']['bin']).name}: flash {d['image']['flash_bytes']} B, "
                 f"RAM {d['image']['ram_bytes']} B; {self.plan.bridge} bridge at "
                 f"{self.plan.pwm_hz:g} Hz, dead time {self.plan.deadtime_ns:g} ns",
                 f"plant {self.plant_seconds:.3g} s in {self.wall_s:.3g} s wall "
                 f"({self.speed:.3g} plant s per wall s), {self.ticks} control ticks"]
        if self.check is not None:
            lines.append(f"loop: {self.check.verdict.verdict}"
                         + (f" ({self.check.verdict.reason})" if self.check.verdict.reason
                            else ""))
            lines.append(f"words: {d['u_mismatches']} u and {d['xhat_mismatches']} x̂ differ "
                         f"from the bit-exact models")
            err = d["estimation_error"] or {}
            lines.append("estimation error (max): " + ", ".join(
                f"{k} {v['max']:.3g}" for k, v in err.items()))
        lines.append(_tick_line(self))
        lines.append(f"current zero: code {self.zero_code} (the sensor's {self.true_zero_code})")
        lines.append("PASS" if self.passed else "FAIL: " + "; ".join(self.reasons))
        return "\n".join(lines)


def _tick_load(tick: HandlerCycles | None, adc: HandlerCycles | None,
               decimation: int) -> int | None:
    if tick is None:
        return None
    return tick.cycles + decimation * (0 if adc is None else adc.cycles)


def _tick_line(r: DriveRun) -> str:
    """``tick: 5011 cycles worst case (PendSV 4611 + 1 x ADC 400, 5 wait states): 60 %
    of the 8400-cycle period (budget 4200); 402 and 35 instructions at most over the
    run``."""
    t, a = r.tick_bound, r.adc_bound
    head = "tick: not traced" if t is None else (
        f"tick: {r.worst_tick_cycles} cycles worst case (PendSV {t.cycles}"
        + ("" if a is None else f" + {r.plan.decimation} x ADC {a.cycles}")
        + f", {t.wait_states} wait states)")
    share = "" if t is None else f": {100 * r.worst_tick_cycles / r.period_cycles:.0f} % of"
    return (f"{head}{share} the {r.period_cycles:g}-cycle period (budget "
            f"{r.budget_cycles:g}); {r.worst_tick_instructions} and "
            f"{r.worst_adc_instructions} instructions at most over the run")


def _signed(w: int) -> int:
    return w - (1 << 32) if w & 0x80000000 else w


class _Recorder:
    """Code hooks at the HAL's entries: y_k, x̂_k, u_k and the true state per tick."""

    def __init__(self, vb: VirtualBoard, models: DriveModels, sym: dict[str, int], nx: int,
                 theta_quantum: float = 0.0):
        self.vb, self.bridge, self.tim1 = vb, models.bridge, models.tim1
        self.sym, self.nx, self.q = sym, nx, theta_quantum
        self.ref: list[int] = []
        self.y: list[list[int]] = []
        self.x: list[tuple] = []
        self.xhat: list[list[int]] = []
        self.u: list[int] = []
        self.t: list[int] = []
        import unicorn
        self.exits: list[tuple[float, int, int]] = []
        for name, fn in (("hal_read_sensors", self._sensors),
                         ("hal_write_estimate", self._estimate),
                         ("hal_write_command", self._command), ("fw_exit", self._exit)):
            a = sym[name] & ~1
            vb.uc.hook_add(unicorn.UC_HOOK_CODE, fn, begin=a, end=a)

    def _word(self, name: str) -> int:
        return _signed(self.vb.read_word(self.sym[name]))

    def _reg(self, uc, r: str) -> int:
        from unicorn import arm_const
        return uc.reg_read(getattr(arm_const, f"UC_ARM_REG_{r}"))

    def _sensors(self, uc, address, size, user):
        now = self.vb.bus.clock.cycles
        self.t.append(now)
        self.ref.append(self._word("bench_ref") if "bench_ref" in self.sym else 0)
        self.x.append(self.bridge.state_at(now))
        self.y.append([self._word("drv_count"), self._word("drv_code")])

    def _estimate(self, uc, address, size, user):
        p = self._reg(uc, "R0")
        self.xhat.append([_signed(self.vb.read_word(p + 4 * j)) for j in range(self.nx)])

    def _command(self, uc, address, size, user):
        self.u.append(_signed(self._reg(uc, "R0")))

    def _exit(self, uc, address, size, user):
        """fw_exit(status): its time, status, and TIM1's BDTR (MOE must be off by now
        on every path but the fallback's, which never set it)."""
        bdtr = self.tim1.read(0x44, 4)
        self.exits.append((self.vb.seconds(), _signed(self._reg(uc, "R0")), bdtr))


def drive_rig(image_bin: Path, board: Board, plan: DrivePlan, cfg: Config,
              sensors: SensorsConfig, *,
              afe_offset: float = 0.0, seed: int | None = 0, encoder_sign: int = 1,
              hse_hz: float | None = 8e6, min_deadtime: float = 100e-9,
              **vb_kw: Any) -> tuple[VirtualBoard, DriveModels]:
    """The virtual board with the drive's peripherals, wired by the board's pin table
    (:func:`.drive.drive_models`), and the motor behind them. ``encoder_sign`` -1: the
    encoder's A and B swapped (it counts the other way)."""
    models = drive_models(board, cfg, sensors, kind=plan.bridge, vbus=plan.supply_voltage,
                          min_deadtime=min_deadtime, afe_offset=afe_offset, seed=seed)
    if encoder_sign < 0:
        index = models.encoder.encoder
        models.encoder.encoder = lambda t: -index(t)
    vb = VirtualBoard(image_bin, board, hse_hz=hse_hz, peripherals=models.peripherals,
                      **vb_kw)
    return vb, models


def _frames(data: bytes) -> list[tuple[int, bytes]]:
    dec = FrameDecoder()
    dec.feed(data)
    out = []
    while True:
        try:
            f = dec.next_frame()
        except CorruptFrame:          # a telemetry frame cut short by a trip's EXIT
            continue
        if f is None:
            return out
        out.append((f[0], bytes(f[2])))


def _frame_reasons(frames: list[tuple[int, bytes]]) -> list[str]:
    out = []
    for kind, payload in frames:
        if kind == PIL_S_EXIT:
            status = decode_exit_frame(payload)["status"]
            out.append(f"the firmware stopped the drive: {EXIT_MEANING.get(status, status)} "
                       f"(EXIT status {status})")
        elif kind == PIL_S_FAULT:
            reason = decode_fault_record(payload)["reason"]
            out.append(f"a fault record at boot: {EXIT_MEANING.get(reason, reason)}")
    return out


def _observer_run(rec: _Recorder, first: int, seed: int) -> ObserverRun | None:
    """The ticks from ``first`` on as an :class:`ObserverRun` (x̂_0 … x̂_n, u_0 …
    u_{n-1}, y_0 … y_{n-1}, the true states at the n + 1 ticks), None if too few."""
    k = min(len(rec.y), len(rec.xhat), len(rec.u))
    n = k - first - 1
    if n < 2:
        return None
    xh = np.asarray(rec.xhat[first:first + n + 1], dtype=np.int64)
    uw = np.asarray(rec.u[first:first + n], dtype=np.int64)
    run = LoopRun(x=np.asarray(rec.x[first:first + n + 1], dtype=float), x_words=xh[:n],
                  u_words=uw, samples=n)
    ref = None
    if "bench_ref" in rec.sym:                 # the bench mode: θ relative to its reference
        ref = np.asarray(rec.ref[first:first + n + 1], dtype=float) * rec.q
    return ObserverRun(run=run, xhat_words=xh,
                       y_words=np.asarray(rec.y[first:first + n], dtype=np.int64), seed=seed,
                       reference=ref)


def _first_after(times: list[int], cycle: int) -> int:
    return next((k for k, t in enumerate(times) if t > cycle), len(times))


@dataclass
class DriveBoard:
    """A drive image on its virtual board, ready to run (:func:`drive_board`)."""

    vb: VirtualBoard
    models: DriveModels
    loop: Any
    plan: DrivePlan
    image: FirmwareImage
    board: Board


def drive_board(module_dir: str | os.PathLike, *, board: str | Board = "stm32f4",
                duration: float = 2.0, build_dir: str | os.PathLike | None = None,
                afe_offset: float = 0.02, seed: int = 0, encoder_sign: int = 1,
                hse_hz: float | None = 8e6, image: FirmwareImage | None = None,
                min_deadtime: float = 100e-9) -> DriveBoard:
    """The drive image of ``module_dir`` (built into ``build_dir`` unless ``image`` is
    given) on a :class:`VirtualBoard` wired to the module's motor (:func:`drive_rig`);
    the arguments are :func:`run_drive`'s."""
    b = load_board(board) if isinstance(board, str) else board
    loop = prepare_loop(module_dir, "nm-tp", duration)
    m = loop.module.module
    plan = drive_plan(m, b, module_drive_config(m))
    if image is None:
        bdir = Path(build_dir) if build_dir is not None else Path(module_dir).parent / \
            f"{m.name}_drive_{b.name}"
        image = build_firmware(module_dir, bdir, board=b, hal="drive")
    sensors = loop_sensors(loop)
    vb, models = drive_rig(image.bin, b, plan, loop.plant_cfg, sensors, afe_offset=afe_offset,
                           seed=seed if sensors.noisy else None, encoder_sign=encoder_sign,
                           hse_hz=hse_hz, min_deadtime=min_deadtime)
    return DriveBoard(vb=vb, models=models, loop=loop, plan=plan, image=image, board=b)


def run_drive(module_dir: str | os.PathLike, *, board: str | Board = "stm32f4",
              duration: float = 2.0, build_dir: str | os.PathLike | None = None,
              kick: float = 20.0, kick_at: float = 0.02, afe_offset: float = 0.02,
              seed: int = 0, encoder_sign: int = 1, hse_hz: float | None = 8e6,
              image: FirmwareImage | None = None, min_deadtime: float = 100e-9,
              setpoints: Sequence[tuple[float, float]] = ()) -> DriveRun:
    """Build (unless ``image`` is given) and run the drive image of ``module_dir`` on the
    virtual board for ``duration`` s of plant time after the disturbance (see the module
    docstring). ``kick``: the motor's speed is set to ``kick`` rad/s at ``kick_at`` s;
    ``afe_offset``: the current sensor's front-end offset [V] that the firmware must
    calibrate away; ``encoder_sign`` -1: the encoder wired the other way round;
    ``hse_hz`` None: no crystal (the drive must refuse the fallback clock);
    ``setpoints``: ``(seconds, rad)`` sent over the serial link at ``kick_at + seconds``
    (a bench image only: :mod:`tpgen.target.bench`)."""
    d = drive_board(module_dir, board=board, duration=duration, build_dir=build_dir,
                    afe_offset=afe_offset, seed=seed, encoder_sign=encoder_sign,
                    hse_hz=hse_hz, image=image, min_deadtime=min_deadtime)
    vb, models, plan, m = d.vb, d.models, d.plan, d.loop.module.module
    scaling = BenchScaling.of(m, plan) if setpoints else None
    br = models.bridge
    sym = elf_symbols(d.image.elf)
    rec = _Recorder(vb, models, sym, m.nx, m.observer.theta_quantum)

    def disturb():                 # the motor stepped to now first, then its speed set
        th, _, i = br.state_at(vb.bus.clock.cycles)
        br.set_state((th, float(kick), i))
    vb.at(kick_at, disturb, "kick")
    tracer = TickTracer(vb, d.image.elf, d.board, {"tick": _PENDSV, "adc": _ADC_EXC},
                        0.0, kick_at + min(duration, TRACE_S))
    for k, (t, rad) in enumerate(setpoints):
        frame = bytes(encode_setpoint(k, scaling.counts(rad)))
        vb.at(kick_at + t, lambda f=frame: vb.host_send(f, f"USART{plan.usart}"), "setpoint")
    r = vb.run(kick_at + duration)
    out = _judge(d.loop, plan, d.image, vb, rec, r, sym, kick_at, seed, afe_offset, tracer)
    out.extra.update(fault_record=_fault_record(vb, sym), exits=rec.exits,
                     tim1_bdtr=models.tim1.read(0x44, 4),
                     boot_fault=next((decode_fault_record(p)
                                      for k, p in out.frames if k == PIL_S_FAULT), None))
    if plan.bench:
        out.extra["telemetry"] = _telemetry(out, rec, plan)
    return out


def _telemetry(out: DriveRun, rec: _Recorder, plan: DrivePlan) -> list[Telemetry]:
    """The telemetry frames, each checked against the words of its tick (a reason each
    for a frame that differs, for dropped frames, for a tick that sent none)."""
    frames = [decode_telemetry(p) for k, p in out.frames if k == PIL_S_TELEMETRY]
    wrong = []
    for s in frames:
        k = s.tick - 1                           # the k-th tick's frame: tick = k + 1
        if not 0 <= k < min(len(rec.u), len(rec.xhat), len(rec.y)):
            wrong.append(s.tick)
            continue
        y = rec.y[k]
        if (s.u, list(s.xhat), s.count - s.reference, s.code + plan.adc_mid,
                s.reference) != (rec.u[k], rec.xhat[k], y[0], y[1], rec.ref[k]):
            wrong.append(s.tick)
    if wrong:
        out.reasons.append(f"{len(wrong)} telemetry frames differ from their tick's words "
                           f"(first at tick {wrong[0]})")
    if frames and frames[-1].dropped:
        out.reasons.append(f"{frames[-1].dropped} telemetry frames dropped")
    expect = len(rec.t) // plan.telemetry_every
    if len(frames) < expect - 2:
        out.reasons.append(f"{len(frames)} telemetry frames for {len(rec.t)} ticks "
                           f"(one every {plan.telemetry_every}: {expect})")
    return frames


def _fault_record(vb: VirtualBoard, sym: dict[str, int]) -> dict[str, int] | None:
    """The .noinit fault record (firmware/fault.h), None when it holds none."""
    a = sym.get("fault_noinit")
    if a is None:
        return None
    words = [vb.read_word(a + 4 * k) for k in range(len(FAULT_RECORD_FIELDS))]
    return dict(zip(FAULT_RECORD_FIELDS, words)) if words[0] == 0x46415554 else None


def _zero_codes(vb: VirtualBoard, sym: dict[str, int], afe_offset: float,
                bits: int) -> tuple[int, int]:
    """(the firmware's calibrated zero, the sensor's true zero code)."""
    true = round((0.5 + afe_offset / VREF) * (1 << bits))     # the ADC's rounding
    return _signed(vb.read_word(sym["drv_zero"])), true


def _judge(loop, plan, image, vb, rec, r, sym, kick_at, seed, afe_offset,
           tracer: TickTracer) -> DriveRun:
    reasons: list[str] = []
    if r.stop:
        reasons.append(f"the virtual board stopped: {r.stop}")
    if r.resets:
        reasons.append(f"the part was reset ({', '.join(r.resets)}): "
                       + ("the watchdog was not kicked" if "IWDGRST" in r.resets else
                          "a software reset"))
    frames = _frames(r.uart.get(f"USART{plan.usart}", b""))
    reasons += _frame_reasons(frames)
    zero, true_zero = _zero_codes(vb, sym, afe_offset, plan.adc_bits)
    if abs(zero - true_zero) > ZERO_TOLERANCE_CODES:
        reasons.append(f"ADC offset not calibrated: the firmware's zero is code {zero}, "
                       f"the sensor's {true_zero}")
    first = _first_after(rec.t, vb.bus.clock.cycle_at(kick_at))
    orun = _observer_run(rec, first, seed)
    check, info, verdict = None, {}, None
    if orun is None:
        reasons.append(f"the control tick ran {len(rec.t)} times: no loop to judge")
    else:
        check, info = judge_observer_run(loop, orun, certified=False)
        verdict = check.verdict.verdict
        if verdict not in PASSING:
            reasons.append(f"the loop did not converge: {verdict} "
                           f"({check.verdict.reason})")
        if check.u_mismatches or check.xhat_mismatches:
            reasons.append(f"{check.u_mismatches} u and {check.xhat_mismatches} x̂ words "
                           f"differ from the bit-exact models")
    budget = TICK_BUDGET * plan.timer_hz * loop.sample_time
    worst = r.handler_cycles.get(_PENDSV, 0)
    if worst > budget:
        reasons.append(f"the worst tick ran {worst} instructions, over the budget {budget:g} "
                       f"cycles")
    bounds = tracer.worst()
    load = _tick_load(bounds["tick"], bounds["adc"], plan.decimation)
    period = plan.timer_hz * loop.sample_time
    if load is not None and load > period:
        reasons.append(f"the worst tick takes up to {load} cycles with its ADC interrupts, "
                       f"more than the sample period's {period:g}")
    return DriveRun(reasons=reasons, verdict=verdict, check=check, info=info,
                    ticks=len(rec.t), plant_seconds=r.seconds, wall_s=r.wall_s,
                    worst_tick_instructions=worst,
                    worst_adc_instructions=r.handler_cycles.get(_ADC_EXC, 0),
                    tick_bound=bounds["tick"], adc_bound=bounds["adc"],
                    budget_cycles=budget, period_cycles=period, zero_code=zero,
                    true_zero_code=true_zero,
                    frames=frames, log=r.log, resets=r.resets, plan=plan, image=image,
                    extra={"faults": list(getattr(vb.bus, "faults", []))})
