"""tpgen: TP model transformation of friction servos into fixed-point DSP firmware.

Pipeline: config → friction/servo model → TP transform → design → simulate →
fixed-point plan → emit → verify.

The package's face is :func:`tpgen.transform` and :class:`tpgen.TPModel` (the TP
stage, :mod:`tpgen.tp.transform`). They are loaded on first use (PEP 562): importing
``tpgen`` — as every submodule and the command line do — costs no scipy import, so
``tpgen --help`` starts at once.

Versions
--------
``__version__`` is the release; each file format tpgen writes and reads back has its
own number, which changes whenever that format changes, and a file of another number
is refused on read with one line saying to write it again
(:class:`tpgen.errors.FormatVersionError`): :data:`tpgen.codegen.manifest.MANIFEST_FORMAT`
(``manifest.json``) and :data:`tpgen.codegen.plan.PLAN_FORMAT` (its ``plan``).
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.3.0"

__all__ = ["__version__", "transform", "TPModel"]

_LAZY = {"transform": "tpgen.tp.transform", "TPModel": "tpgen.tp.transform"}


def __getattr__(name: str) -> Any:
    """``tpgen.transform`` and ``tpgen.TPModel``, imported when first asked for."""
    if name not in _LAZY:
        raise AttributeError(f"module 'tpgen' has no attribute {name!r}")
    value = getattr(importlib.import_module(_LAZY[name]), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
