"""Verify stage (reference): bit-exact model of the generated fixed-point arithmetic.

numpy int64, the same operations in the same order as the generated C
(``templates/controller_fixed.c.j2``), driven by the same :class:`~tpgen.codegen.fixedpoint.FixedPointPlan`.
Vectorised over a batch of input vectors. See :mod:`tpgen.codegen.fixedpoint` for the equations.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Callable, Sequence

import numpy as np
from numpy.typing import ArrayLike

if TYPE_CHECKING:
    # fixedpoint imports this module (table_weights): a run-time import would be a cycle
    from .fixedpoint import FixedPointPlan

__all__ = ["scalar_quantizer", "saturate_inputs", "lut_weights", "table_weights", "vertex_weights", "step", "quantize_state"]


def _plan(plan: FixedPointPlan | dict) -> dict:
    return plan if isinstance(plan, dict) else plan.to_dict()


def quantize_state(plan: FixedPointPlan | dict, x: ArrayLike) -> np.ndarray:
    """x (…, nx) in SI units → input words: round half up to Q(f_j), saturated to int32."""
    p = _plan(plan)
    x = np.asarray(x, dtype=float)
    f = np.array([i["frac_bits"] for i in p["inputs"]], dtype=float)
    q = np.floor(x * np.exp2(f) + 0.5)
    return np.clip(q, -2.0 ** 31, 2.0 ** 31 - 1).astype(np.int64)


def scalar_quantizer(plan: FixedPointPlan | dict) -> Callable[[Sequence[float]], tuple[int, ...]]:
    """:func:`quantize_state` for one state of Python floats, fast enough for a
    per-sample closed loop: ``q((θ, ω, i)) -> (int, int, int)``, the same rounding."""
    p = _plan(plan)
    scale = [2.0 ** i["frac_bits"] for i in p["inputs"]]
    lo, hi = -2.0 ** 31, 2.0 ** 31 - 1
    floor = math.floor

    def q(x):
        return tuple(int(min(max(floor(v * s + 0.5), lo), hi)) for v, s in zip(x, scale))
    return q


def saturate_inputs(plan: FixedPointPlan | dict, X: ArrayLike) -> np.ndarray:
    """Saturate input words to their word range (±2^30 LSB)."""
    p = _plan(plan)
    X = np.asarray(X, dtype=np.int64)
    lo = np.array([i["sat_min"] for i in p["inputs"]], dtype=np.int64)
    hi = np.array([i["sat_max"] for i in p["inputs"]], dtype=np.int64)
    return np.minimum(np.maximum(X, lo), hi)


def lut_weights(plan: FixedPointPlan | dict, w: ArrayLike, dim: int = 0) -> np.ndarray:
    """Weights (M, I_dim) in Q30 of parameter ``dim`` from its saturated scheduling
    words w (M,); the last is ONE minus the others."""
    p = _plan(plan)
    return table_weights(p["luts"][dim], p["rnd31"], w)


def table_weights(lut: dict, rnd31: int, w: ArrayLike) -> np.ndarray:
    """The weights (M, I) in Q30 one weight table gives for scheduling words w (M,):
    the C lookup (segment, reciprocal position, linear interpolation with the rounding
    constant ``rnd31``), the last weight ONE minus the others."""
    w = np.asarray(w, dtype=np.int64)
    one = np.int64(1) << 30
    if not lut.get("segments"):
        return np.full((len(w), 1), one)
    a = w - lut["center_q"]
    if lut["folded"]:
        a = np.abs(a)
    if lut["clamp_end"]:
        a = np.minimum(a, lut["end_q"])
    segs = lut["segments"]
    s = np.zeros(a.shape, dtype=np.int64)
    for i in range(1, len(segs)):
        s = np.where(a >= segs[i]["start_q"], i, s)
    mul = np.array([g["mul"] for g in segs], dtype=np.int64)[s]
    base = np.array([g["base"] for g in segs], dtype=np.int64)[s]
    k = lut["k"]
    pos = np.maximum(((a * mul) >> 32) + base, 0)
    row = pos >> k
    frac = ((pos << (32 - k)) & 0xFFFFFFFF) >> 1               # Q31, from uint32
    T = np.asarray(lut["table"], dtype=np.int64)
    t0 = T[row]
    t1 = T[row + 1]
    # hi32 of 2·(t1 − t0)·frac with rounding: SMMULR (nearest) / SMMUL (floor)
    ws = t0 + ((2 * (t1 - t0) * frac[:, None] + 2 * rnd31) >> 32)
    last = one - ws.sum(axis=1)
    return np.column_stack([ws, last])


def vertex_weights(plan: FixedPointPlan | dict, X: np.ndarray) -> np.ndarray:
    """Weights (M, R) of the flattened vertices (C order) from saturated words X (M, nx).

    One parameter: the table's weights. N parameters: products in Q30,
    ``w ← ((w · w_n) + RND32) >> 32 << 2`` factor by factor (hi32 with the plan's
    rounding, as the C code's SMMULR/SMMUL), then the last vertex's weight is replaced by
    ONE minus the others.
    """
    p = _plan(plan)
    ws = [lut_weights(p, X[:, j], n) for n, j in enumerate(p["sched"])]
    if len(ws) == 1:
        return ws[0]
    W = ws[0]
    for wn in ws[1:]:
        W = (((W[:, :, None] * wn[:, None, :] + p["rnd32"]) >> 32) << 2).reshape(len(X), -1)
    one = np.int64(1) << 30
    W[:, -1] = one - W[:, :-1].sum(axis=1)
    return W


def step(plan: FixedPointPlan | dict, X: ArrayLike) -> np.ndarray:
    """u words (M,) for input words X (M, nx), exactly as ``<name>_step`` computes them."""
    p = _plan(plan)
    X = saturate_inputs(p, np.atleast_2d(X))
    R = p["n_vertices"]
    G = np.asarray(p["G"], dtype=np.int64)
    acc = np.zeros(len(X), dtype=np.int64)
    for j in range(p["nx"]):
        acc = acc + G[j] * X[:, j]
    if R > 1:
        W = vertex_weights(p, X)
        E = np.asarray(p["E"], dtype=np.int64)
        for r in range(R - 1):
            b = np.zeros(len(X), dtype=np.int64)
            for j in range(p["nx"]):
                b = b + E[r, j] * X[:, j]
            b = (b + p["rnd32"]) >> 32
            acc = acc + W[:, r] * b
    u = (acc + p["rnd32"]) >> 32
    U = p["output"]["sat_q"]
    return np.clip(u, -U, U)
