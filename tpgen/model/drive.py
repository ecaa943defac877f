"""Config stage: the ``[drive]`` table — the power stage and the safety limits of the
STM32F4 drive HAL (``tpgen firmware --hal drive``).

::

    [drive]
    pwm_hz = 20000              # TIM1 centre-aligned PWM frequency [Hz]
    bridge = "complementary"    # or "sign-magnitude" (PWM + a direction pin)
    deadtime_ns = 500           # complementary only: the gap between a leg's gates
    deadtime_compensation = true  # add the dead time's loss back by the current's sign
    supply_voltage = 24.0       # the bridge's bus voltage [V] (default: control.u_max)
    current_trip = 15.0         # over-current trip [A] (default: 90 % of the ADC's range)
    watchdog_ms = 5.0           # IWDG timeout [ms]
    encoder_direction = 1       # -1: the encoder counts the other way (TIM CC1P)
    encoder_index = false       # true: the index (Z) latched on the board's encoder_index pin
    gate_polarity = "active-high"   # TIM1 CCxP/CCxNP
    break_polarity = "active-low"   # TIM1 BKP: a driver's nFAULT pulls BKIN low
    adc_sample_cycles = 15      # ADC sampling time [ADC clocks]: 3, 15, 28, 56, 84, 112, 144, 480
    calibration_samples = 64    # conversions averaged for the current's zero (PWM off)
    bench = false               # bench mode: a position set-point over the serial link
    bench_slew = 1.0            # the reference's speed towards a new set-point [rad/s]
    bench_travel = 6.283        # set-points beyond ± this [rad] are refused
    telemetry_hz = 200.0        # telemetry frames per second in bench mode

Only the values live here; :mod:`tpgen.target.drive` turns them, with the board and the
module, into register values. Validation follows :mod:`tpgen.model.config`: every error
is a :class:`~tpgen.errors.ConfigError` naming ``drive.<key>`` in one line.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

from ..errors import ConfigError
from .checks import checked_number

__all__ = ["DriveConfig", "parse_drive", "drive_raw", "DRIVE_KEYS", "BRIDGES",
           "ADC_SAMPLE_CYCLES"]

SECTION = "drive"
BRIDGES = ("complementary", "sign-magnitude")
#: The ADC's sampling times, SMPx codes 0..7 (RM0090 13.13.4/13.13.5).
ADC_SAMPLE_CYCLES = (3, 15, 28, 56, 84, 112, 144, 480)
POLARITIES = ("active-high", "active-low")
DRIVE_KEYS = ("pwm_hz", "bridge", "deadtime_ns", "deadtime_compensation", "supply_voltage",
              "current_trip",
              "watchdog_ms", "encoder_direction", "encoder_index", "gate_polarity",
              "break_polarity",
              "adc_sample_cycles", "calibration_samples", "bench", "bench_slew",
              "bench_travel", "telemetry_hz")
MAX_PWM_HZ = 100_000         # the bridge's switching losses, not the timer, set this
CALIBRATION_SAMPLES = (16, 32, 64, 128, 256)
_BENCH_KEYS = ("bench_slew", "bench_travel", "telemetry_hz")    # with bench = true only


@dataclass(frozen=True)
class DriveConfig:
    """The validated ``[drive]`` table (see the module docstring for each key).

    ``supply_voltage`` and ``current_trip`` None: taken from the module at build time
    (``control.u_max``, 90 % of the current sensor's full scale).
    """

    pwm_hz: float = 20000.0
    bridge: str = "complementary"
    deadtime_ns: float = 500.0
    deadtime_compensation: bool = True
    supply_voltage: float | None = None
    current_trip: float | None = None
    watchdog_ms: float = 5.0
    encoder_direction: int = 1
    encoder_index: bool = False
    gate_polarity: str = "active-high"
    break_polarity: str = "active-low"
    adc_sample_cycles: int = 15
    calibration_samples: int = 64
    bench: bool = False
    bench_slew: float = 1.0
    bench_travel: float = 6.283
    telemetry_hz: float = 200.0


def _name(key: str) -> str:
    return f"{SECTION}.{key}"


def _choice(table: dict, key: str, choices: tuple) -> object:
    v = table[key]
    if v not in choices or isinstance(v, bool):
        raise ConfigError(_name(key), f"must be one of {', '.join(map(repr, choices))}, "
                          f"got {v!r}")
    return v


def _numbers(table: dict) -> dict:
    out: dict = {}
    if "pwm_hz" in table:
        out["pwm_hz"] = checked_number(table["pwm_hz"], _name("pwm_hz"), positive=True)
        if not 1000 <= out["pwm_hz"] <= MAX_PWM_HZ:
            raise ConfigError(_name("pwm_hz"), f"must be 1 kHz to {MAX_PWM_HZ // 1000} "
                              f"kHz, got {out['pwm_hz']:g}")
    for key, lo, hi in (("deadtime_ns", 0.0, 10000.0), ("watchdog_ms", 0.5, 2000.0)):
        if key in table:
            out[key] = checked_number(table[key], _name(key), nonneg=True)
            if not lo <= out[key] <= hi:
                raise ConfigError(_name(key), f"must be {lo:g} to {hi:g}, got {out[key]:g}")
    for key in ("supply_voltage", "current_trip", "bench_slew", "bench_travel",
                "telemetry_hz"):
        if key in table:
            out[key] = checked_number(table[key], _name(key), positive=True)
    return out


def parse_drive(table: dict | None) -> DriveConfig | None:
    """The validated ``[drive]`` table, or None when the config has none.

    Raises
    ------
    ConfigError
        Naming ``drive.<key>``: an unknown key, a wrong type or a value out of range.

    Examples
    --------
    >>> parse_drive({"bridge": "sign-magnitude", "pwm_hz": 16000}).pwm_hz
    16000.0
    >>> parse_drive({"pwm": 1})
    Traceback (most recent call last):
    ...
    tpgen.errors.ConfigError: drive.pwm: unknown key; expected one of pwm_hz, bridge, deadtime_ns, deadtime_compensation, supply_voltage, current_trip, watchdog_ms, encoder_direction, encoder_index, gate_polarity, break_polarity, adc_sample_cycles, calibration_samples, bench, bench_slew, bench_travel, telemetry_hz
    """
    if table is None:
        return None
    if not isinstance(table, dict):
        raise ConfigError(SECTION, f"must be a table ([{SECTION}]), got "
                          f"{type(table).__name__}")
    for k in table:
        if k not in DRIVE_KEYS:
            raise ConfigError(_name(k), f"unknown key; expected one of {', '.join(DRIVE_KEYS)}")
    out = _numbers(table)
    if "bridge" in table:
        out["bridge"] = _choice(table, "bridge", BRIDGES)
    for key in ("gate_polarity", "break_polarity"):
        if key in table:
            out[key] = _choice(table, key, POLARITIES)
    for key in ("deadtime_compensation", "bench", "encoder_index"):
        if key in table:
            if not isinstance(table[key], bool):
                raise ConfigError(_name(key), f"must be true or false, got {table[key]!r}")
            out[key] = table[key]
    if "encoder_direction" in table:
        out["encoder_direction"] = _choice(table, "encoder_direction", (1, -1))
    if "adc_sample_cycles" in table:
        out["adc_sample_cycles"] = _choice(table, "adc_sample_cycles", ADC_SAMPLE_CYCLES)
    if "calibration_samples" in table:
        out["calibration_samples"] = _choice(table, "calibration_samples",
                                             CALIBRATION_SAMPLES)
    cfg = DriveConfig(**out)
    for key in _BENCH_KEYS:
        if key in table and not cfg.bench:
            raise ConfigError(_name(key), "belongs to the bench mode: set bench = true, or "
                              "leave it out")
    if cfg.bridge == "sign-magnitude" and "deadtime_ns" in table:
        raise ConfigError(_name("deadtime_ns"), "a sign-magnitude bridge has no "
                          "complementary gates: its driver makes its own dead time")
    return cfg


_COMPLEMENTARY_KEYS = ("deadtime_ns", "deadtime_compensation")


def drive_raw(cfg: DriveConfig) -> dict:
    """The table as the manifest records it, which :func:`parse_drive` takes back: None
    values left out, the bench mode's keys without it, the dead time's on a
    sign-magnitude bridge (whose driver makes its own).

    >>> drive_raw(parse_drive({"bridge": "sign-magnitude"}))["bridge"]
    'sign-magnitude'
    >>> "deadtime_ns" in drive_raw(parse_drive({"bridge": "sign-magnitude"}))
    False
    """
    sign_mag = cfg.bridge == "sign-magnitude"
    return {k: v for k, v in asdict(cfg).items()
            if v is not None and (cfg.bench or k not in _BENCH_KEYS)
            and not (sign_mag and k in _COMPLEMENTARY_KEYS)}
