"""Fixed-point plan stage (reference): a bit-exact model of the generated arithmetic.

numpy int64, the same operations in the same order as the generated C
(``templates/controller_fixed.c.j2``), driven by the same :class:`~tpgen.codegen.fixedpoint.FixedPointPlan`.
Vectorised over a batch of input vectors. See :mod:`tpgen.codegen.fixedpoint` for the equations.
"""

from __future__ import annotations

import math
from typing import Callable, Sequence

import numpy as np
from numpy.typing import ArrayLike

from .plan import FixedPointPlan, WeightTable

__all__ = ["scalar_quantizer", "saturate_inputs", "lut_weights", "table_cells",
           "table_weights", "vertex_weights", "quantised_gains", "step", "step_unsaturated",
           "quantize_state", "error_words", "integrate", "run", "bumpless",
           "law_accumulator"]


def to_words(v: ArrayLike, frac_bits: int | ArrayLike) -> np.ndarray:
    """Values → words in Q(frac_bits) (one format, or one per last axis): round half up,
    saturated to int32: w = sat32(⌊v · 2^f + ½⌋)."""
    q = np.floor(np.asarray(v, dtype=float) * np.exp2(np.asarray(frac_bits, dtype=float))
                 + 0.5)
    return np.clip(q, -2.0 ** 31, 2.0 ** 31 - 1).astype(np.int64)


def quantize_state(plan: FixedPointPlan, x: ArrayLike) -> np.ndarray:
    """x (…, nx) in SI units → input words: round half up to Q(f_j), saturated to int32
    (:func:`to_words`)."""
    return to_words(x, [i.frac_bits for i in plan.inputs])


def scalar_quantizer(plan: FixedPointPlan) -> Callable[[Sequence[float]], tuple[int, ...]]:
    """:func:`quantize_state` for one state of Python floats, fast enough for a
    per-sample closed loop: ``q((θ, ω, i)) -> (int, int, int)``, the same rounding."""
    scale = [2.0 ** i.frac_bits for i in plan.inputs]
    lo, hi = -2.0 ** 31, 2.0 ** 31 - 1
    floor = math.floor

    def q(x):
        return tuple(int(min(max(floor(v * s + 0.5), lo), hi)) for v, s in zip(x, scale))
    return q


def saturate_inputs(plan: FixedPointPlan, X: ArrayLike) -> np.ndarray:
    """Saturate the law's input words to their word range (±2^30 LSB; with integral
    action the error e to its own ±(2^31 − 1), a range it never leaves)."""
    X = np.asarray(X, dtype=np.int64)
    lo = np.array([i.sat_min for i in plan.law_inputs], dtype=np.int64)
    hi = np.array([i.sat_max for i in plan.law_inputs], dtype=np.int64)
    return np.minimum(np.maximum(X, lo), hi)


def lut_weights(plan: FixedPointPlan, w: ArrayLike, dim: int = 0) -> np.ndarray:
    """Weights (M, I_dim) in Q30 of parameter ``dim`` from its saturated scheduling
    words w (M,); the last is ONE minus the others."""
    return table_weights(plan.luts[dim], w, plan.rnd32)


def table_cells(lut: WeightTable, w: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """The table row (index into ``lut.table``) and the signed fraction s of scheduling
    words w (M,), as the C code computes them:

    d = w − center_q; a = d ^ (d >> 31) (|d|, one less for d < 0);
    p = ((a · pos_mul) >> 32) + pos_add; n = clz(p); nrm = p << n (uint32);
    idx = (n << m) − (nrm >> t_shift); s = (int32)(nrm << m).
    """
    w = np.asarray(w, dtype=np.int64)
    d = w - lut.center_q
    neg = d < 0
    a = d ^ (d >> 63)
    p = ((a * lut.pos_mul) >> 32) + lut.pos_add
    n = 32 - np.frexp(p.astype(np.float64))[1].astype(np.int64)     # clz of p >= 1
    nrm = (p << n) & 0xFFFFFFFF
    m = lut.m
    idx = (n << m) - (nrm >> lut.t_shift)
    s = (nrm << m) & 0xFFFFFFFF
    s = s - ((s >> 31) << 32)                                        # as int32
    if len(lut.sides) == 1:                  # folded, or one side reachable
        side = lut.sides[0]
        return side.first + idx - side.idx_first, s
    pos, negs = lut.sides
    return np.where(neg, negs.first + idx - negs.idx_first,
                    pos.first + idx - pos.idx_first), s


def table_weights(lut: WeightTable, w: ArrayLike, rnd32: int) -> np.ndarray:
    """The weights (M, I) in Q30 one weight table gives for scheduling words w (M,):
    the C lookup (:func:`table_cells`), then per weight the row's line —
    ``packed16``: w = R + ((s · D) >> 16) with D the low 16 bits of the row word R
    (signed; SMLAWB); ``wide32``: w = A + ((s · D + rnd32) >> 32) (SMMLAR / SMMLA) — and
    the last weight ONE minus the others."""
    w = np.asarray(w, dtype=np.int64)
    one = np.int64(1) << 30
    if lut.is_constant:
        return np.full((len(w), 1), one)
    row, s = table_cells(lut, w)
    T = np.asarray(lut.table, dtype=np.int64)[row]                  # (M, row_words)
    if lut.row_format == "packed16":
        D = ((T & 0xFFFF) ^ 0x8000) - 0x8000
        ws = T + ((s[:, None] * D) >> 16)
    else:
        ws = T[:, 0::2] + ((s[:, None] * T[:, 1::2] + rnd32) >> 32)
    last = one - ws.sum(axis=1)
    return np.column_stack([ws, last])


def vertex_weights(plan: FixedPointPlan, X: np.ndarray) -> np.ndarray:
    """Weights (M, R) of the flattened vertices (C order) from saturated words X (M, nx).

    One parameter: the table's weights. N parameters: products in Q30,
    ``w ← ((w · w_n) + RND32) >> 32 << 2`` factor by factor (hi32 with the plan's
    rounding, as the C code's SMMULR/SMMUL), then the last vertex's weight is replaced by
    ONE minus the others.
    """
    ws = [lut_weights(plan, X[:, j], n) for n, j in enumerate(plan.sched)]
    if len(ws) == 1:
        return ws[0]
    W = ws[0]
    for wn in ws[1:]:
        W = (((W[:, :, None] * wn[:, None, :] + plan.rnd32) >> 32) << 2).reshape(len(X), -1)
    one = np.int64(1) << 30
    W[:, -1] = one - W[:, :-1].sum(axis=1)
    return W


def quantised_gains(plan: FixedPointPlan, X: np.ndarray) -> np.ndarray:
    """The quantised table's blended gains (M, nx) in the gain formats Q(F − f_j) from saturated words X:
    K_j = G_j + Σ_{r in blend_j} ((W_r · E_rj + RND32) >> 32) (SMMLAR / SMMLA, in the
    order of ``plan.blend[j]``)."""
    K = np.tile(np.asarray(plan.G, dtype=np.int64), (len(X), 1))
    if plan.n_vertices > 1 and any(plan.blend):
        W = vertex_weights(plan, X)
        for j, rs in enumerate(plan.blend):
            for r in rs:
                K[:, j] = K[:, j] + ((W[:, r] * plan.E[r][j] + plan.rnd32) >> 32)
    return K


def step(plan: FixedPointPlan, X: ArrayLike) -> np.ndarray:
    """u words (M,) for input words X (M, nx), exactly as ``<name>_step`` computes them.

    With integral action X holds the law's inputs: the error words e (see
    :func:`error_words`), the other measured words and the integrator z last."""
    u_pre = step_unsaturated(plan, X)
    U = plan.output.sat_q
    return np.clip(u_pre, -U, U)


def step_unsaturated(plan: FixedPointPlan, X: ArrayLike) -> np.ndarray:
    """The output words before the saturation: ``(acc + RND32) >> 32`` of the
    accumulator (:func:`law_accumulator`; the C code: hi word + bit 31 of the low
    word)."""
    return (law_accumulator(plan, X) + plan.rnd32) >> 32


def law_accumulator(plan: FixedPointPlan, X: ArrayLike) -> np.ndarray:
    """The law's accumulator acc = Σ_j K_j x_j (int64, Q(F)) at the law's input words
    X (M, nx), saturated first (``<name>_law`` of an integral module returns it)."""
    X = saturate_inputs(plan, np.atleast_2d(X))
    K = quantised_gains(plan, X)
    acc = np.zeros(len(X), dtype=np.int64)
    for j in plan.law_terms:
        acc = acc + K[:, j] * X[:, j]
    return acc


def error_words(plan: FixedPointPlan, x: ArrayLike, r: ArrayLike) -> np.ndarray:
    """The tracking error of integral action, e = sat31(x) − sat31(r): the state and
    reference words saturated to the state's 31-bit range, then subtracted (exact in
    int32: e in [−(2^31 − 1), 2^31 − 1], the error's own format, never clipped)."""
    i = plan.inputs[plan.integral.error_of]
    x = np.clip(np.asarray(x, dtype=np.int64), i.sat_min, i.sat_max)
    return x - np.clip(np.asarray(r, dtype=np.int64), i.sat_min, i.sat_max)


def integrate(plan: FixedPointPlan, z: ArrayLike, e: ArrayLike,
              saturated: ArrayLike) -> np.ndarray:
    """The integrator after a sample: z + ((e · dz_mul + dz_rnd) >> dz_shift),
    saturated to its word range, or z unchanged where u was saturated (no windup)."""
    g = plan.integral
    z = np.asarray(z, dtype=np.int64)
    dz = (np.asarray(e, dtype=np.int64) * g.dz_mul + g.dz_rnd) >> g.dz_shift
    zi = plan.inputs[-1]
    return np.where(np.asarray(saturated, dtype=bool), z,
                    np.clip(z + dz, zi.sat_min, zi.sat_max))


def bumpless(plan: FixedPointPlan, x: Sequence[int], r: int, u: int) -> int:
    """The integrator ``<name>_bumpless`` sets so that the next step at (x, r) gives u.

    The law's accumulator is affine in z: acc(z) = acc0 + K_z z, with acc0 = acc(0) and
    the blended gain K_z = acc(1) − acc0 (|K_z| ≤ 2^31 − 1, :func:`tpgen.codegen.
    fixedpoint.prove`). With u clamped to ±U, h = hi(acc0) (floor) and l = acc0 − h·2^32:

    * |u − h| > bump_limit: z = the end of z's range toward sign((u − h) K_z);
    * else n = (u − h)·2^32 + (bump_center − l) (= u·2^32 + bump_center − acc0) and
      z = sign(n K_z) · ⌊(|n| + ⌊|K_z|/2⌋) / |K_z|⌋ (n / K_z rounded half away from 0),
      saturated to z's range;
    * K_z = 0 (u does not depend on z): z = 0.

    Notes
    -----
    Guarantee: when the rounded z lies in z's range, the next step gives u exactly (0
    LSB) for every |u| ≤ U. Proof: |n − K_z z| ≤ |K_z|/2 < 2^30, so acc(z) + RND32 =
    u·2^32 + 2^31 − (n − K_z z) lies in (u·2^32 + 2^30, u·2^32 + 3·2^30), whose high word is
    u, and |u| ≤ U leaves it unsaturated. When |u − h| > 2^30, |n| ≥ 2^62 > 2^31 |K_z|
    (since |bump_center − l| < 2^32), so the quotient is outside z's range and the
    shortcut gives the same z as the division. Otherwise z is saturated, and as acc is
    monotone in z no word of z's range gives a closer command.
    """
    g = plan.integral
    j = g.error_of
    row = [int(v) for v in x]
    row[j] = int(error_words(plan, [x[j]], [r])[0])
    acc0 = int(law_accumulator(plan, [row + [0]])[0])
    kz = int(law_accumulator(plan, [row + [1]])[0]) - acc0
    zi = plan.inputs[-1]
    if kz == 0:
        return 0
    U = plan.output.sat_q
    uc = min(max(int(u), -U), U)
    h = acc0 >> 32
    dh = uc - h
    if abs(dh) > g.bump_limit:
        return zi.sat_max if (dh > 0) == (kz > 0) else zi.sat_min
    n = dh * (1 << 32) + (g.bump_center - (acc0 - h * (1 << 32)))
    m = abs(kz)
    q = (abs(n) + m // 2) // m
    z = q if (n >= 0) == (kz > 0) else -q
    return min(max(z, zi.sat_min), zi.sat_max)


def run(plan: FixedPointPlan, X: ArrayLike, R: ArrayLike,
        z0: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A controller with integral action over a sequence: measured words X (M, n_measured)
    and reference words R (M,) → (u words (M,), integrator before each sample (M,)),
    exactly as successive ``<name>_step`` calls from ``z0``."""
    X = np.atleast_2d(np.asarray(X, dtype=np.int64))
    R = np.asarray(R, dtype=np.int64)
    g = plan.integral
    j = g.error_of
    E = error_words(plan, X[:, j], R)
    rows = X.copy()
    rows[:, j] = E
    # the accumulator is affine in z (the weights and gains depend on the scheduling
    # words only): acc(z) = acc0 + K_z z exactly in int64, as in the C; so every sample's
    # acc0 and K_z come from two batch evaluations and only z is carried one by one
    zero = np.zeros((len(X), 1), dtype=np.int64)
    acc0 = law_accumulator(plan, np.hstack([rows, zero])).tolist()
    kz = (law_accumulator(plan, np.hstack([rows, zero + 1])) - np.asarray(acc0)).tolist()
    zi = plan.inputs[-1]
    dz = ((E * g.dz_mul + g.dz_rnd) >> g.dz_shift).tolist()
    Uq, rnd, lo, hi = plan.output.sat_q, plan.rnd32, zi.sat_min, zi.sat_max
    U = np.empty(len(X), dtype=np.int64)
    Z = np.empty(len(X), dtype=np.int64)
    z = int(z0)
    for k in range(len(X)):
        zs = lo if z < lo else (hi if z > hi else z)      # the input saturation
        u_pre = (acc0[k] + kz[k] * zs + rnd) >> 32
        u = -Uq if u_pre < -Uq else (Uq if u_pre > Uq else u_pre)
        U[k], Z[k] = u, z
        if u == u_pre:                      # no windup: z holds while u saturates
            z = min(max(z + dz[k], lo), hi)
    return U, Z
