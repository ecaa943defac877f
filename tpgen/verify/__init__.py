"""Verification on the host: the cffi build, the compiled plant loop, SIL and sweeps."""

from __future__ import annotations
