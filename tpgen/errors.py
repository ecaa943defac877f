"""Errors shared by every stage: bad input is reported, programming errors raise.

Every exception a user can cause — bad input (config, data, CLI arguments) or an
environment the user can fix (a missing compiler or tool, a module that does not build,
a broken target link) — derives from :class:`InputError`; the CLI turns it into one
line on stderr and exit status 2 in one place.
"""

from __future__ import annotations

from typing import Iterable

__all__ = ["InputError", "ConfigError", "TransformError", "HullError", "DesignError",
           "FixedPointError", "OutputError", "EmitError", "BuildError", "TargetToolError",
           "FirmwareBuildError", "FloatLinkedError", "PilError"]


class InputError(ValueError):
    """Bad input that the user can fix. ``key`` names the offending key or argument."""

    def __init__(self, key: str, message: str) -> None:
        self.key = key
        self.message = message
        super().__init__(f"{key}: {message}" if key else message)


class ConfigError(InputError):
    """A config file or config value is missing, mistyped or out of range."""


class TransformError(InputError):
    """Bad arguments to the TP model transformation."""


class DesignError(InputError):
    """A vertex system cannot be given the requested closed-loop poles."""


class FixedPointError(InputError):
    """The declared signal ranges admit no safe fixed-point plan."""


class OutputError(InputError):
    """An output cannot be written (a read-only or full file system, a folder where a
    file goes, a lock held too long); the key is the option or path that names it."""


class EmitError(OutputError):
    """Generated files cannot be written (foreign file in the way, bad directory)."""


class HullError(TransformError):
    """Bad input to a convex hull manipulation (``key`` names the argument)."""


class _StageError(InputError):
    """An error of the user's environment or target whose message names what is wrong
    (a tool, a file, a frame): no separate key."""

    def __init__(self, message: str) -> None:
        super().__init__("", message)


class BuildError(_StageError):
    """The host C compiler is missing or rejected a generated module (message: its
    first error line)."""


class TargetToolError(_StageError):
    """A tool needed for the target stage is missing (the message names it)."""


class FirmwareBuildError(_StageError):
    """Compiling or linking the firmware failed.

    Attributes
    ----------
    log : str
        Complete output of ``make``.
    command : list of str
        The command that failed.
    """

    def __init__(self, message: str, log: str = "", command: Iterable[str] = ()) -> None:
        super().__init__(message)
        self.log = log
        self.command = list(command)


class FloatLinkedError(FirmwareBuildError):
    """The image links floating-point helpers; ``symbols`` lists them."""

    def __init__(self, message: str, symbols: Iterable[str] = ()) -> None:
        super().__init__(message)
        self.symbols = list(symbols)


class PilError(_StageError):
    """The PIL link failed: lost, late, corrupt, rejected or out-of-sequence frame,
    protocol mismatch, or qemu died."""
