"""tpgen: TP model transformation of friction servos into fixed-point DSP firmware.

Pipeline: config → friction/servo model → TP transform → design → simulate →
fixed-point plan → emit → verify.
"""

from __future__ import annotations

__version__ = "0.2.0"

from .tp.transform import TPModel, transform  # noqa: E402

__all__ = ["__version__", "transform", "TPModel"]
