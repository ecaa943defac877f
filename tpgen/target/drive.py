"""Target stage: the STM32F4 drive HAL's plan — every register value, computed in integers.

``tpgen firmware --hal drive`` builds ``firmware/hal_drive.c`` around a module with a TP
observer (it measures θ with the encoder and i with the ADC, and estimates ω) for a
board with a pin table (:mod:`tpgen.target.pins`). :func:`drive_plan` reads the module's
``drive`` table (the config's ``[drive]``, :mod:`tpgen.model.drive`), its sensors and its
output format, and the board's clock and pins, and decides every number the HAL writes;
:func:`render_drive_header` prints them as ``tpgen_drive.h`` (no arithmetic in the
template, none left to the C preprocessor).

The timing (RM0090 17.3: TIM1 on APB2, whose timers run at 2 × PCLK2 = SYSCLK when the
APB2 prescaler is 2, 6.2):

* PWM: centre-aligned mode 1, ``ARR = f_TIM / (2 pwm_hz)`` (even), so the period is
  ``2 ARR`` timer clocks; ``RCR = 1``: one update event per PWM period, at the counter's
  underflow (the repetition counter counts overflows and underflows, 17.3.3), which is
  TRGO (``MMS = 010``) and triggers ADC1's injected conversion (JEXTSEL = TIM1_TRGO): the
  current is sampled at the middle of the low-side on-time of leg A, the mid-point of
  the ripple.
* Control tick: every ``decimation`` = T_s · pwm_hz-th conversion (T_s must be a whole
  number of PWM periods); the ADC interrupt latches the code and the encoder count and
  pends PendSV, where the observer and the controller run.
* Command: complementary bridge, ``CCR1 = ARR/2 + c``, ``CCR2 = ARR - CCR1``, so the
  terminal voltage is ``(CCR1 - CCR2) / ARR · V_bus = 2c / ARR · V_bus`` and
  ``c = round(u · ARR / (2 V_bus))``, computed as ``(u_word · M + 2^(S-1)) >> S`` with
  ``S = u_frac + 16``, ``M = round(ARR 2^16 / (2 V_bus))``, saturated to ``±ARR/2``.
  Sign-magnitude: ``CCR1 = |u| · ARR / V_bus`` (M doubled) and the direction pin.
* Dead time: ``DTG`` of BDTR in the four ranges of RM0090 17.4.18 (t_DTS = 1/f_TIM,
  CKD = 0), rounded up, never less than asked. In each dead interval a leg follows its
  current through a diode: with i > 0 (out of leg A, into leg B) leg A sits at 0 and
  leg B at V_bus, so the terminal voltage loses ``t_d / ARR · V_bus``: ``c`` is short by
  ``t_d / 2`` ticks. With both legs near 50 % (u near 0) no other ripple hides it: a
  relay around i = 0 that acts like friction (without compensation the walk-through
  motor stops 6 encoder counts, 19 mrad, off on the virtual board). The compensation
  (``deadtime_compensation``, on by default) adds ``dir · deadtime_comp`` ticks,
  ``deadtime_comp = ⌈t_d / 2⌉``, in the direction ``dir`` of the current in the dead
  intervals:

  - beyond ``deadtime_band`` codes, ``|i_code| ≥ band``, the sign of the current code
    latched with the tick: the current keeps its sign through the period;
  - inside it the sign of the command ``c`` (none at c = 0). There the ripple the dead
    intervals themselves drive, ``V_bus t_d / L_a`` per interval, takes the current to
    zero inside the period, and the diodes clamp it there (the zero-current clamping
    of the virtual board's bridge, ``tpgen.target.vboard.bridge._ripple``): at i = 0 a pulse of
    ``2|c|`` ticks shorter than ``t_d`` drives no current at all, so the bridge is a
    dead zone ``V = sign(c) max(0, 2|c| - t_d) / ARR · V_bus``, whose inverse is
    ``c + sign(c) t_d / 2``: the command's sign, not the current's, which is 0.

  ``band = max(1, round(I_band / q_i))``, ``I_band = 2 V_bus t_d / L_a`` (the two dead
  intervals of a period; q_i the current code's LSB, L_a the module's ``motor.La``):
  48 mA, 5 codes, on the walk-through motor at 500 ns. By the current code's sign
  alone (the compensation before issue 24's fix) the code at 0 gets no correction and
  ±1 code the full one: on the virtual board the loop chattered (±3 codes at 4 kHz
  0.3 s after the kick) or stuck 1-2 counts off. With the band it converges at 500
  and 1000 ns of dead time (figures in docs/virtual_board_drive.md).
* Bench mode (``bench = true``, ``firmware/bench.h``): the loop regulates the encoder
  count minus a reference that moves towards the set-point received over the serial
  link by at most ``bench_slew_q16 / 2^16`` counts a tick, ``round(bench_slew · T_s /
  q_θ · 2^16)`` (q_θ the encoder's rad per count), rounded to whole counts;
  set-points beyond ``±bench_travel`` counts (``⌊bench_travel / q_θ⌋``) are refused. A
  telemetry frame of ``telemetry_bytes`` = 6 + 4 (9 + n_x) bytes goes out every
  ``telemetry_every`` = round(1 / (T_s · telemetry_hz)) ticks; at 10 bits a byte it
  must take at most half the link (``--baud``), the rest left to the set-points and
  to the jitter of the thread loop that sends it.
* Encoder index (``encoder_index = true``, a board with an ``encoder_index`` pin):
  channel 3 of the encoder's timer captures the count at the index's rising edge
  (RM0090 18.3.5 input capture, 18.4.7-18.4.9: ``CCMR2`` CC3S = 01, IC3 mapped on TI3,
  IC3F = 0011 the A and B inputs' filter of N = 8 samples at f_CK_INT, IC3PSC = 00 every
  edge; ``CCER`` CC3E with CC3P = CC3NP = 0, the rising edge), so CCR3 holds the count at
  the edge whatever the speed and the ISR's latency. The ADC interrupt reads CCR3 when
  CC3IF is set (the read clears it, 18.4.5) as it latches the count: a 16-bit timer's
  capture is extended like its count, the latched 32-bit count minus ``(CNT - CCR3)
  mod 2^16`` taken as a signed 16-bit difference.
* Watchdog: the IWDG on the LSI (17 … 47 kHz, 32 kHz nominal: DS8626 table "LSI
  oscillator characteristics"); the timeout at the fastest LSI must be at least two
  sample times (a healthy tick kicks it every sample).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Mapping

from ..codegen.manifest import Module, ModuleError
from ..codegen.render import jinja_env
from ..errors import ConfigError, InputError
from ..model.drive import ADC_SAMPLE_CYCLES, DriveConfig, parse_drive
from ..util import write_output
from .boards import Board
from .links import DEFAULT_BAUD
from .pins import Pin, adc_channel, encoder_timer, uart_number

__all__ = ["DrivePlan", "drive_plan", "render_drive_header", "dtg_for", "dtg_ticks",
           "DRIVE_HEADER", "LSI_HZ", "module_drive_config", "drive_options",
           "write_drive_header"]

DRIVE_HEADER = "tpgen_drive.h"
#: The LSI's minimum, typical and maximum frequency [Hz] (DS8626, LSI characteristics).
LSI_HZ = (17000, 32000, 47000)
DUTY_EXTRA_SHIFT = 16
ADCPRE_DIV = 4              # ADC_CCR ADCPRE = 01: PCLK2 / 4 (21 MHz at 84 MHz, <= 36)
_GPIO_BASE = 0x40020000
_ENCODER_TIMERS = {         # base, APB1ENR bit, 32-bit counter
    "TIM2": (0x40000000, 0, True), "TIM3": (0x40000400, 1, False),
    "TIM4": (0x40000800, 2, False)}
_ADC_RES = {12: 0, 10: 1, 8: 2, 6: 3}     # ADC_CR1 RES (RM0090 13.13.2)
_MODE_IN, _MODE_OUT, _MODE_AF, _MODE_ANALOG = 0, 1, 2, 3
#: The index's channel 3 (RM0090 18.4.7/18.4.9): CC3S = 01 (IC3 on TI3), IC3F = 0011,
#: IC3PSC = 00; CC3E, CC3P = CC3NP = 0 (the rising edge).
ENC_INDEX_CCMR2 = 0b01 | (0b0011 << 4)
ENC_INDEX_CCER = 1 << 8


def dtg_ticks(dtg: int) -> int:
    """The dead time of a BDTR.DTG value in t_DTS (RM0090 17.4.18)."""
    if dtg < 0x80:
        return dtg
    if dtg < 0xC0:
        return (64 + (dtg & 0x3F)) * 2
    if dtg < 0xE0:
        return (32 + (dtg & 0x1F)) * 8
    return (32 + (dtg & 0x1F)) * 16


def dtg_for(ticks: int) -> int:
    """The smallest DTG whose dead time is at least ``ticks`` t_DTS (ValueError beyond
    the largest, 1008)."""
    if ticks <= 127:
        return max(0, ticks)
    for base, step, lo, mask in ((0x80, 2, 64, 0x3F), (0xC0, 8, 32, 0x1F),
                                 (0xE0, 16, 32, 0x1F)):
        k = -(-ticks // step) - lo
        if k <= mask:
            return base | max(0, k)
    raise ValueError(f"{ticks} t_DTS is more than BDTR.DTG reaches (1008)")


@dataclass(frozen=True)
class DrivePlan:
    """Every number the drive HAL writes (see the module docstring).

    The ``pins`` rows are ``(gpio_index, pin, mode, af, pull)`` with gpio_index 0 for
    GPIOA, mode 0 input / 1 output / 2 AF / 3 analog and pull 0 none / 1 up / 2 down.
    """

    timer_hz: int
    arr: int
    pwm_hz: float
    decimation: int
    bridge: str
    deadtime_ticks: int
    dtg: int
    deadtime_ns: float
    deadtime_comp: int
    deadtime_band: int
    deadtime_band_a: float
    supply_voltage: float
    duty_m: int
    duty_shift: int
    duty_max: int
    cr2: int
    ccer: int
    bdtr: int
    encoder_timer: str
    encoder_base: int
    encoder_rcc_bit: int
    encoder_32bit: bool
    encoder_ccer: int
    adc_channel: int
    adc_smpr_reg: int
    adc_smpr: int
    adc_res: int
    adc_bits: int
    adc_mid: int
    trip_codes: int
    current_trip: float
    calibration_samples: int
    calibration_shift: int
    iwdg_pr: int
    iwdg_rlr: int
    watchdog_s: tuple[float, float]
    usart: int
    gpio_enable: int
    pins: tuple[tuple[int, int, int, int, int], ...]
    direction_pin: tuple[int, int] | None
    bench: bool = False
    bench_slew_q16: int = 0
    bench_travel_counts: int = 0
    telemetry_every: int = 0
    telemetry_bytes: int = 0
    encoder_index: bool = False
    encoder_ccmr2: int = 0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _bad(key: str, what: str) -> ConfigError:
    return ConfigError(f"drive.{key}", what)


def _timing(cfg: DriveConfig, board: Board, ts: float) -> tuple[int, int]:
    """(ARR, decimation) of the PWM frequency and the sample time."""
    f = board.clock_hz
    arr = 2 * round(f / (4 * cfg.pwm_hz))           # even: ARR/2 is exact
    if not 200 <= arr <= 0xFFFF:
        raise _bad("pwm_hz", f"{cfg.pwm_hz:g} Hz gives ARR = {arr} at {f / 1e6:g} MHz; "
                   f"the 16-bit timer needs 200 to 65535 (a resolution of 1/100 at least)")
    period = 2 * arr
    n = round(ts * f / period)
    if n < 1 or abs(n * period - ts * f) > 0.5:
        raise _bad("pwm_hz", f"the sample time {ts:g} s is not a whole number of PWM "
                   f"periods of {period} timer clocks ({f / period:g} Hz): choose pwm_hz "
                   f"= k / sample_time")
    return arr, n


def _deadtime(cfg: DriveConfig, f: int) -> tuple[int, int]:
    if cfg.bridge != "complementary":
        return 0, 0
    ticks = math.ceil(cfg.deadtime_ns * 1e-9 * f - 1e-9)
    try:
        dtg = dtg_for(ticks)
    except ValueError:
        raise _bad("deadtime_ns", f"{cfg.deadtime_ns:g} ns is {ticks} timer clocks, more "
                   f"than BDTR.DTG reaches (1008)") from None
    return dtg, dtg_ticks(dtg)


def _deadtime_band(m: Module, vbus: float, dt_ticks: int, f: int) -> tuple[int, float]:
    """(band [codes], band [A]) of the dead-time compensation (module docstring):
    ``I_band = 2 V_bus t_d / L_a``, ``band = max(1, round(I_band / q_i))``."""
    motor = (m.raw.get("model") or {}).get("motor") or {}
    la = motor.get("La")
    if not isinstance(la, (int, float)) or not la > 0:
        raise ConfigError("motor.La", f"the module records no armature inductance "
                          f"({la!r}): the dead-time compensation's band needs it")
    amps = 2.0 * vbus * dt_ticks / (f * float(la))
    return max(1, round(amps / m.observer.current_quantum)), amps


def _watchdog(cfg: DriveConfig, ts: float) -> tuple[int, int, tuple[float, float]]:
    """(PR, RLR, (shortest, longest) timeout [s]) of the IWDG."""
    for pr in range(7):                  # timeout = (RLR + 1) 4 2^PR / f_LSI (19.3.1)
        div = 4 << pr
        rlr = round(cfg.watchdog_ms * 1e-3 * LSI_HZ[1] / div) - 1
        if rlr <= 0xFFF:
            break
    rlr = max(0, rlr)
    span = ((rlr + 1) * div / LSI_HZ[2], (rlr + 1) * div / LSI_HZ[0])
    if span[0] < 2 * ts:
        raise _bad("watchdog_ms", f"{cfg.watchdog_ms:g} ms can be {span[0] * 1e3:.3g} ms on "
                   f"the fastest LSI ({LSI_HZ[2] // 1000} kHz), less than two sample times "
                   f"({2 * ts * 1e3:g} ms): the watchdog would bite a healthy loop")
    return pr, rlr, span


def _current(cfg: DriveConfig, m: Module) -> tuple[int, int, int, float]:
    """(ADC bits, mid-scale code, trip [codes], trip [A])."""
    op = m.observer
    sensors = m.raw.get("sensors") or {}
    bits = int(sensors.get("adc_bits", 12))
    if bits not in _ADC_RES:
        raise ConfigError("sensors.adc_bits", f"the STM32F4's ADC converts 12, 10, 8 or 6 "
                          f"bits, not {bits}")
    q = op.current_quantum
    mid = 1 << (bits - 1)
    full = q * mid
    trip = 0.9 * full if cfg.current_trip is None else cfg.current_trip
    codes = math.floor(trip / q)
    if not 1 <= codes < mid:
        raise _bad("current_trip", f"{trip:g} A is {codes} codes of the ADC's ±{full:g} A "
                   f"range: it must lie inside it")
    return bits, mid, codes, trip


#: The share of the serial link the bench's telemetry may take.
TELEMETRY_LINK_SHARE = 0.5


def _bench(cfg: DriveConfig, m: Module, baud: int) -> dict[str, Any]:
    """The bench mode's numbers (see the module docstring); {} without it."""
    if not cfg.bench:
        return {}
    ts, q = m.sample_time_s, m.observer.theta_quantum
    slew = round(cfg.bench_slew * ts / q * 65536)
    if slew < 1:
        raise _bad("bench_slew", f"{cfg.bench_slew:g} rad/s is less than 2^-16 encoder "
                   f"counts a tick ({q / (65536 * ts):.3g} rad/s)")
    travel = math.floor(cfg.bench_travel / q)
    if not 1 <= travel < 2 ** 30:
        raise _bad("bench_travel", f"{cfg.bench_travel:g} rad is {travel} encoder counts: "
                   f"it must be 1 to 2^30")
    every = max(1, round(1.0 / (ts * cfg.telemetry_hz)))
    nbytes = 6 + 4 * (9 + m.nx)
    need = 10 * nbytes / (every * ts)
    if need > TELEMETRY_LINK_SHARE * baud:
        most = TELEMETRY_LINK_SHARE * baud / (10 * nbytes)
        raise _bad("telemetry_hz", f"{1 / (every * ts):g} frames/s of {nbytes} bytes need "
                   f"{need:.0f} Bd, more than half the link's {baud} Bd (--baud): at most "
                   f"{math.floor(most)} frames/s")
    return {"bench": True, "bench_slew_q16": slew, "bench_travel_counts": travel,
            "telemetry_every": every, "telemetry_bytes": nbytes}


def _pin_rows(pins: dict[str, Pin], cfg: DriveConfig) -> list[tuple[int, int, int, int, int]]:
    roles = ["encoder_a", "encoder_b", "current", "break_in", "pwm_a_high"]
    roles += ["encoder_index"] if cfg.encoder_index else []
    roles += ["direction"] if cfg.bridge == "sign-magnitude" else \
        ["pwm_a_low", "pwm_b_high", "pwm_b_low"]
    rows = []
    for role in roles:
        p = pins[role]
        mode = {"current": _MODE_ANALOG, "direction": _MODE_OUT}.get(role, _MODE_AF)
        pull = 0
        if role == "break_in":
            pull = 1 if cfg.break_polarity == "active-low" else 2   # idle = not tripped
        if role in ("encoder_a", "encoder_b", "encoder_index"):
            pull = 1                          # open-collector encoders
        rows.append((ord(p.port) - ord("A"), p.number, mode, p.af or 0, pull))
    return rows


def _registers(cfg: DriveConfig, dtg: int) -> tuple[int, int, int]:
    """(TIM1 CR2, CCER, BDTR without MOE) of the bridge and the polarities."""
    low = cfg.gate_polarity == "active-low"
    ois = (1 << 8) | (1 << 9) | (1 << 10) | (1 << 11) if low else 0   # OIS1,1N,2,2N
    cr2 = (0b010 << 4) | ois                                     # MMS: update -> TRGO
    p = 1 if low else 0
    if cfg.bridge == "complementary":     # CC1E CC1P CC1NE CC1NP, CC2E CC2P CC2NE CC2NP
        ccer = 0
        for ch in (0, 1):
            ccer |= (1 | (p << 1) | (1 << 2) | (p << 3)) << (4 * ch)
    else:
        ccer = 1 | (p << 1)
    bkp = 1 if cfg.break_polarity == "active-high" else 0
    bdtr = dtg | (1 << 10) | (1 << 11) | (1 << 12) | (bkp << 13)  # OSSI OSSR BKE BKP
    return cr2, ccer, bdtr


def drive_plan(m: Module, board: Board, cfg: DriveConfig,
               baud: int = DEFAULT_BAUD) -> DrivePlan:
    """The drive HAL's registers for module ``m`` on ``board`` (see the module docstring).

    Raises
    ------
    ConfigError
        Naming the ``drive.<key>`` (or ``sensors.<key>``) that cannot be met: a PWM
        frequency that does not divide the sample time or gives a 16-bit ARR out of
        range, a dead time beyond DTG, a watchdog shorter than two ticks, a trip outside
        the ADC's range, a supply below the controller's output range; in bench mode,
        a slew below the reference's resolution, a travel out of range, a telemetry
        rate over half the link's ``baud``; ``motor.La`` when the module records no
        armature inductance (the compensation's band); ``drive.encoder_index`` on a
        board without an ``encoder_index`` pin.
    InputError
        The board has no pin table (``pins``).
    ModuleError
        The module has no TP observer (the drive measures θ and i only).
    """
    if not board.pins:
        raise InputError("--board", f"{board.name} has no pin table ([pins] in its "
                         f"board.toml): no drive HAL for it")
    if not m.has_observer:
        raise ModuleError(str(m.dir), f"{m.name} is a full-state module: the drive "
                          f"measures theta (encoder) and i (ADC) only; emit it with a "
                          f"[sensors] table so its TP observer estimates omega")
    f = board.clock_hz
    arr, n = _timing(cfg, board, m.sample_time_s)
    dtg, dt_ticks = _deadtime(cfg, f)
    u_lim = max(abs(m.output.min), abs(m.output.max))
    vbus = u_lim if cfg.supply_voltage is None else cfg.supply_voltage
    if vbus < u_lim * (1 - 1e-9):
        raise _bad("supply_voltage", f"{vbus:g} V is less than the controller's output "
                   f"range ±{u_lim:g} V: commands beyond it could not be applied")
    sign_mag = cfg.bridge == "sign-magnitude"
    band, band_a = _deadtime_band(m, vbus, dt_ticks, f)
    shift = m.output.frac_bits + DUTY_EXTRA_SHIFT
    duty_m = round(arr * (1 << DUTY_EXTRA_SHIFT) / (vbus if sign_mag else 2 * vbus))
    bits, mid, trip_codes, trip = _current(cfg, m)
    pr, rlr, span = _watchdog(cfg, m.sample_time_s)
    timer = encoder_timer(board.pins)
    if timer not in _ENCODER_TIMERS:
        raise InputError("--board", f"{board.name}: the encoder's timer {timer} is none "
                         f"of {', '.join(_ENCODER_TIMERS)}")
    base, rcc_bit, is32 = _ENCODER_TIMERS[timer]
    if cfg.encoder_index and "encoder_index" not in board.pins:
        raise _bad("encoder_index", f"board {board.name} has no encoder_index pin in its "
                   f"pin table (channel 3 of {timer}): no index to latch")
    enc_ccer = (1 << 1) if cfg.encoder_direction < 0 else 0
    if cfg.encoder_index:
        enc_ccer |= ENC_INDEX_CCER
    ch = adc_channel(board.pins)
    smp = ADC_SAMPLE_CYCLES.index(cfg.adc_sample_cycles)
    rows = _pin_rows(board.pins, cfg)
    cr2, ccer, bdtr = _registers(cfg, dtg)
    d = board.pins["direction"] if sign_mag else None
    return DrivePlan(
        timer_hz=f, arr=arr, pwm_hz=f / (2 * arr), decimation=n, bridge=cfg.bridge,
        deadtime_ticks=dt_ticks, dtg=dtg, deadtime_ns=dt_ticks * 1e9 / f,
        deadtime_comp=(dt_ticks + 1) // 2 if cfg.deadtime_compensation else 0,
        deadtime_band=band, deadtime_band_a=band_a,
        supply_voltage=vbus, duty_m=duty_m, duty_shift=shift,
        duty_max=arr if sign_mag else arr // 2, cr2=cr2, ccer=ccer, bdtr=bdtr,
        encoder_timer=timer, encoder_base=base, encoder_rcc_bit=rcc_bit,
        encoder_32bit=is32, encoder_ccer=enc_ccer, encoder_index=cfg.encoder_index,
        encoder_ccmr2=ENC_INDEX_CCMR2 if cfg.encoder_index else 0,
        adc_channel=ch, adc_smpr_reg=0x0C if ch >= 10 else 0x10,
        adc_smpr=smp << (3 * (ch % 10)), adc_res=_ADC_RES[bits], adc_bits=bits,
        adc_mid=mid, trip_codes=trip_codes, current_trip=trip,
        calibration_samples=cfg.calibration_samples,
        calibration_shift=cfg.calibration_samples.bit_length() - 1,
        iwdg_pr=pr, iwdg_rlr=rlr, watchdog_s=span, usart=uart_number(board.pins),
        gpio_enable=sum(1 << g for g in {r[0] for r in rows}),
        pins=tuple(rows),
        direction_pin=None if d is None else (ord(d.port) - ord("A"), d.number),
        **_bench(cfg, m, baud))


def render_drive_header(plan: DrivePlan, m: Module, board: Board) -> str:
    """``tpgen_drive.h``: the plan's numbers as C macros (templates/drive_config.h.j2)."""
    ctx = {"plan": plan.to_dict(), "name": m.name, "board": board.name,
           "adcpre": ADCPRE_DIV // 2 - 1}
    return jinja_env().get_template("drive_config.h.j2").render(**ctx)


def module_drive_config(m: Module) -> DriveConfig:
    """The module's ``drive`` table (the config's ``[drive]``, recorded by emit), or the
    defaults for a module emitted without one."""
    return parse_drive(m.raw.get("drive") or {})


def drive_options(plan: DrivePlan, options: Mapping[str, Any] | None) -> dict[str, Any]:
    """The build options of a drive image: its serial port is the pin table's USART
    (``--usart`` may only repeat it)."""
    opts = dict(options or {})
    asked = opts.get("usart")
    if asked is not None and asked != plan.usart:
        raise InputError("--usart", f"{asked}: the drive's pin table puts its serial port "
                         f"on USART{plan.usart} (USART{asked}'s pins are PWM or sensor pins "
                         f"of the drive, or not in its table)")
    opts["usart"] = plan.usart
    return opts


def write_drive_header(build_dir: Path, plan: DrivePlan, m: Module, board: Board) -> None:
    """``tpgen_drive.h`` into the build folder (rewritten only when its text changed, so
    make rebuilds nothing for an unchanged plan)."""
    path = Path(build_dir) / DRIVE_HEADER
    text = render_drive_header(plan, m, board)
    if not path.is_file() or path.read_text() != text:
        write_output(path, text.encode(), key="build_dir")
