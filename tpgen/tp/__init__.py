"""TP model transformation: sampling, HOSVD, convex hulls (a library for any LPV model)."""

from __future__ import annotations
