"""Target stage: a board's pin table, the pins the drive HAL puts its signals on.

``board.toml``'s ``[pins]`` table gives each role of the drive HAL one pin, its
alternate function (AF, the GPIOx_AFRL/AFRH field, RM0090 8.4.9/8.4.10) and the
peripheral signal the datasheet's "Alternate function mapping" table names for
that pin and AF::

    part = "STM32F405RG"                  # the datasheet's order code, up to the package
    package = "LQFP64"                    # which ports and pins exist
    [pins]
    pwm_a_high = { pin = "PA8",  af = 1, signal = "TIM1_CH1" }
    direction  = { pin = "PB5", signal = "GPIO" }         # a plain output: no AF
    encoder_index = { pin = "PB10", af = 1, signal = "TIM2_CH3" }   # optional: Z
    current    = { pin = "PA4",  signal = "ADC12_IN4" }   # analog: no AF
    [reserved]                            # pins the board's own hardware uses
    PA13 = "SWDIO"
    PA2 = { reason = "ST-LINK virtual COM port TX", role = "uart_tx" }

A reserved pin takes no role, unless its entry names the role it is reserved for
(the ST-LINK's VCP pins are reserved for the PIL UART). An empty ``[pins]`` (the
MPS2) means the board has no drive HAL. Every role is required but the optional
``encoder_index`` (:data:`OPTIONAL_ROLES`): the encoder's index (Z) on channel 3 of the
encoder's timer, whose input capture latches the count at the index edge (RM0090
18.3.5).

:func:`parse_pins` checks the table (:func:`tpgen.target.boards.load_board` calls
it); :func:`encoder_timer`, :func:`adc_channel` and :func:`uart_number` give the
drive HAL the peripherals the table implies.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from ..errors import InputError

__all__ = ["Pin", "ROLES", "OPTIONAL_ROLES", "PACKAGES", "DATASHEETS", "datasheet",
           "package_pins", "parse_pins", "parse_reserved", "encoder_timer", "adc_channel",
           "uart_number"]

#: The drive HAL's roles: what must be a PWM output of TIM1, an encoder input, ...
ROLES = ("pwm_a_high", "pwm_a_low", "pwm_b_high", "pwm_b_low", "break_in", "direction",
         "encoder_a", "encoder_b", "current", "uart_tx", "uart_rx", "encoder_index")
#: The roles a pin table may leave out.
OPTIONAL_ROLES = ("encoder_index",)

#: The signal each role must have (a regular expression over the datasheet's name).
_ROLE_SIGNAL = {
    "pwm_a_high": r"TIM1_CH1", "pwm_a_low": r"TIM1_CH1N",
    "pwm_b_high": r"TIM1_CH2", "pwm_b_low": r"TIM1_CH2N", "break_in": r"TIM1_BKIN",
    "direction": r"GPIO",
    "encoder_a": r"TIM[234]_CH1", "encoder_b": r"TIM[234]_CH2",
    "encoder_index": r"TIM[234]_CH3",
    "current": r"ADC(1|12|123)_IN(1[0-5]|[0-9])",
    "uart_tx": r"USART[1-3]_TX", "uart_rx": r"USART[1-3]_RX",
}
#: Roles whose signal is no alternate function: they take no ``af``.
_NO_AF = ("direction", "current")

_PIN_NAME = re.compile(r"P([A-K])(1[0-5]|[0-9])")


def _port(port: str, numbers=range(16)) -> frozenset[str]:
    return frozenset(f"P{port}{n}" for n in numbers)


#: The GPIO pins each package bonds out (DS8626 table 7, DS10693 table 10).
PACKAGES = {
    # STM32F405RG/F446RE: PA0-15, PB0-15, PC0-15, PD2, PH0/PH1 (OSC_IN/OSC_OUT)
    "LQFP64": _port("A") | _port("B") | _port("C") | {"PD2", "PH0", "PH1"},
    # STM32F407VG: ports A to E complete, PH0/PH1
    "LQFP100": _port("A") | _port("B") | _port("C") | _port("D") | _port("E")
    | {"PH0", "PH1"},
}


#: The datasheet whose pin tables ("Alternate function mapping", "pin definitions") a
#: part's pins follow, by the part number's first nine characters.
DATASHEETS = {"STM32F405": "DS8626", "STM32F407": "DS8626", "STM32F446": "DS10693"}


def datasheet(part: str) -> str:
    """The datasheet of ``part`` (``"STM32F446RE"`` -> ``"DS10693"``).

    Raises
    ------
    KeyError
        A part of none of :data:`DATASHEETS`.
    """
    return DATASHEETS[part.upper()[:9]]


def package_pins(part: str, package: str) -> frozenset[str]:
    """The GPIO pins that exist on ``part`` in ``package``.

    The STM32F446 in LQFP64 has no PB11: that pin is VCAP_1 (DS10693 table 10; the
    Nucleo-F446RE's CN10 pin 18 is VCAP_1, not PB11).

    Raises
    ------
    KeyError
        ``package`` is not one of :data:`PACKAGES`.
    """
    pins = PACKAGES[package]
    if package == "LQFP64" and part.upper().startswith("STM32F446"):
        pins = pins - {"PB11"}
    return pins


@dataclass(frozen=True)
class Pin:
    """One role's pin: ``port`` ("A"), ``number`` (0-15), ``af`` (0-15, None for a
    plain GPIO or an analog input) and the datasheet's ``signal`` ("TIM1_CH1")."""

    port: str
    number: int
    af: int | None
    signal: str

    @property
    def name(self) -> str:
        """``PA8``."""
        return f"P{self.port}{self.number}"


def _bad(where: str, key: str, what: str) -> InputError:
    return InputError(f"{where}: {key}", what)


def parse_reserved(t: object, where: str, pins: frozenset[str]) -> dict[str, dict]:
    """``[reserved]``: pin -> ``{"reason": str, "role": str | None}``.

    Raises
    ------
    InputError
        Naming ``<where>: reserved.<pin>``: not a pin of the package, or an entry that
        is neither a reason nor a table with ``reason`` and ``role``.
    """
    if not isinstance(t, dict):
        raise _bad(where, "reserved", "must be a table of pin = reason")
    out = {}
    for pin, v in t.items():
        key = f"reserved.{pin}"
        if pin not in pins:
            raise _bad(where, key, "is no pin of the board's package")
        if isinstance(v, str):
            v = {"reason": v}
        if not (isinstance(v, dict) and isinstance(v.get("reason"), str)
                and set(v) <= {"reason", "role"} and v.get("role") in (None, *ROLES)):
            raise _bad(where, key, "must be a reason, or { reason = \"...\", role = "
                       "\"<role>\" } for a pin reserved for one role")
        out[pin] = {"reason": v["reason"], "role": v.get("role")}
    return out


def _one_pin(role: str, v: object, where: str, pins: frozenset[str]) -> Pin:
    """One ``[pins]`` entry, checked on its own (format, package, af, signal)."""
    key = f"pins.{role}"
    if role not in ROLES:
        raise _bad(where, key, f"is no role; the roles are: {', '.join(ROLES)}")
    if not (isinstance(v, dict) and set(v) <= {"pin", "af", "signal"}
            and isinstance(v.get("pin"), str) and isinstance(v.get("signal"), str)):
        raise _bad(where, key, "must be { pin = \"PA8\", af = 1, signal = \"TIM1_CH1\" }")
    m = _PIN_NAME.fullmatch(v["pin"])
    if m is None:
        raise _bad(where, key, f"pin {v['pin']!r} is no pin name (P<port><0-15>, e.g. PA8)")
    if v["pin"] not in pins:
        raise _bad(where, key, f"pin {v['pin']} does not exist on the board's package")
    af = v.get("af")
    if role in _NO_AF:
        if af is not None:
            raise _bad(where, key, f"takes no af: {role} is no alternate function")
    elif not (isinstance(af, int) and not isinstance(af, bool) and 0 <= af <= 15):
        raise _bad(where, key, f"af must be an integer 0..15, got {af!r}")
    if not re.fullmatch(_ROLE_SIGNAL[role], v["signal"]):
        raise _bad(where, key, f"signal {v['signal']!r} cannot be {role}; it must match "
                   f"{_ROLE_SIGNAL[role]}")
    return Pin(port=m[1], number=int(m[2]), af=af, signal=v["signal"])


def parse_pins(t: object, where: str, pins: frozenset[str],
               reserved: dict[str, dict]) -> dict[str, Pin]:
    """``[pins]``: role -> :class:`Pin`, every role (but :data:`OPTIONAL_ROLES`) or none.

    Checks, naming ``<where>: pins.<role>``: the pin's name, that the package has it,
    ``af`` 0..15 (none for ``direction`` and ``current``), the signal fits the role,
    no pin in two roles, no role on a reserved pin (unless reserved for that role),
    the peripherals consistent: every PWM signal on TIM1, both encoder inputs on one
    of TIM2/TIM3/TIM4 (CH1 and CH2: its encoder mode, RM0090 14.3.16), the index on
    CH3 of the same timer, TX and RX on one USART.

    Raises
    ------
    InputError
    """
    if not isinstance(t, dict):
        raise _bad(where, "pins", "must be a table of role = { pin, af, signal }")
    if not t:
        return {}
    out = {role: _one_pin(role, v, where, pins) for role, v in t.items()}
    for role in ROLES:
        if role not in out and role not in OPTIONAL_ROLES:
            raise _bad(where, f"pins.{role}", "is missing (a pin table gives every role: "
                       f"{', '.join(ROLES)})")
    seen: dict[str, str] = {}
    for role, p in out.items():
        if p.name in seen:
            raise _bad(where, f"pins.{role}", f"pin {p.name} is also {seen[p.name]}")
        seen[p.name] = role
        r = reserved.get(p.name)
        if r is not None and r["role"] != role:
            raise _bad(where, f"pins.{role}", f"pin {p.name} is reserved: {r['reason']}")
    enc_a, enc_b = out["encoder_a"].signal, out["encoder_b"].signal
    if enc_a.split("_")[0] != enc_b.split("_")[0]:
        raise _bad(where, "pins.encoder_b", f"{enc_b} must be on encoder_a's timer "
                   f"({enc_a.split('_')[0]})")
    idx = out.get("encoder_index")
    if idx is not None and idx.signal.split("_")[0] != enc_a.split("_")[0]:
        raise _bad(where, "pins.encoder_index", f"{idx.signal} must be on encoder_a's "
                   f"timer ({enc_a.split('_')[0]})")
    tx, rx = out["uart_tx"].signal, out["uart_rx"].signal
    if tx.split("_")[0] != rx.split("_")[0]:
        raise _bad(where, "pins.uart_rx", f"{rx} must be on uart_tx's USART "
                   f"({tx.split('_')[0]})")
    return out


def encoder_timer(pins: dict[str, Pin]) -> str:
    """The encoder's timer, from ``encoder_a``'s signal: ``"TIM2"``."""
    return pins["encoder_a"].signal.split("_")[0]


def adc_channel(pins: dict[str, Pin]) -> int:
    """The current input's ADC channel, from ``current``'s signal: ADC12_IN4 -> 4."""
    return int(pins["current"].signal.rsplit("_IN", 1)[1])


def uart_number(pins: dict[str, Pin]) -> int:
    """The USART of ``uart_tx``: USART2_TX -> 2."""
    return int(pins["uart_tx"].signal.split("_")[0][len("USART"):])
