"""Code generation: the fixed-point plan, the bit-exact model, rendering and the module description."""

from __future__ import annotations
