"""Errors shared by every stage: bad input is reported, programming errors raise.

Every exception a user can cause — bad input (config, data, CLI arguments) or an
environment the user can fix (a missing compiler or tool, a module that does not build,
a broken target link) — derives from :class:`InputError`; the CLI turns it into one
line on stderr and exit status 2 in one place.
"""

from __future__ import annotations

from typing import Iterable

from . import __version__

__all__ = ["InputError", "ConfigError", "TransformError", "HullError", "DesignError",
           "UncontrollableError", "FixedPointError", "OutputError", "EmitError", "BuildError", "TargetToolError",
           "FirmwareBuildError", "FloatLinkedError", "PilError", "FormatVersionError"]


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


class UncontrollableError(DesignError):
    """A vertex system ``(A, B)`` is not controllable (numerically: the PBH test), so no
    gain places its poles. ``A`` and ``B`` are kept for a caller that can say why (the
    servo pipeline names the friction parameters that make the vertex so stiff)."""

    def __init__(self, key: str, message: str, A=None, B=None) -> None:
        super().__init__(key, message)
        self.A, self.B = A, B


class FixedPointError(InputError):
    """The declared signal ranges admit no safe fixed-point plan."""


class OutputError(InputError):
    """An output cannot be written (a read-only or full file system, a folder where a
    file goes, a lock held too long); the key is the option or path that names it."""


class EmitError(OutputError):
    """Generated files cannot be written (foreign file in the way, bad directory)."""


class FormatVersionError(InputError):
    """A file tpgen wrote in another version of its format (a module's
    ``manifest.json``, its ``plan``): it is refused, never half-read.

    Parameters
    ----------
    key : str
        The file (and the part of it) that is refused.
    what : str
        The format's name ("manifest", "plan").
    found : int or None
        The file's format number (None: written before formats were numbered, by
        ``generator`` when it says so).
    expected : int
        The format this tpgen reads.
    remedy : str
        What to do, e.g. "emit the module again".
    generator : str, optional
        Who wrote the file ("tpgen 0.2.0"), when the file says so.
    """

    def __init__(self, key: str, what: str, found: int | None, expected: int,
                 remedy: str, generator: str | None = None) -> None:
        self.found, self.expected = found, expected
        by = f" (written by {generator})" if generator else ""
        have = (f"{what} format {found}{by}" if found is not None else
                f"{what} without a format number{by}, older than format {expected}")
        super().__init__(key, f"{have}; tpgen {__version__} reads {what} format "
                         f"{expected} only: {remedy}")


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
