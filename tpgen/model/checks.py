"""Config stage (helper): the one check of a number read from a config table, shared by
:mod:`tpgen.model.config` and :mod:`tpgen.model.sensors` (which the config imports, so
neither can import the other's helpers)."""

from __future__ import annotations

import math

from ..errors import ConfigError

__all__ = ["checked_number"]


def checked_number(value: object, name: str, *, positive: bool = False,
                   nonneg: bool = False, integer: bool = False) -> float:
    """``value`` as a float (an int with ``integer``), or ConfigError naming ``name``:
    not a number (a bool is not one), not an integer when one is needed, not finite
    (an integer beyond the float range included), not > 0 with ``positive``, < 0 with
    ``nonneg``.

    Examples
    --------
    >>> checked_number(3, "motor.J")
    3.0
    >>> checked_number(True, "motor.J")
    Traceback (most recent call last):
    ...
    tpgen.errors.ConfigError: motor.J: must be a number, got bool
    """
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(name, f"must be a number, got {type(value).__name__}")
    if integer and not isinstance(value, int):
        raise ConfigError(name, f"must be an integer, got {value!r}")
    try:
        finite = math.isfinite(value)
    except OverflowError:                   # an integer beyond the float range
        finite = False
    if not finite:
        raise ConfigError(name, f"must be finite, got {value!r}")
    if positive and not value > 0:
        raise ConfigError(name, f"must be > 0, got {value!r}")
    if nonneg and value < 0:
        raise ConfigError(name, f"must be >= 0, got {value!r}")
    return int(value) if integer else float(value)
