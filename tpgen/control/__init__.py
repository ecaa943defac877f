"""Control design: pole placement, LMI design, the stability certificate, simulation."""

from __future__ import annotations
