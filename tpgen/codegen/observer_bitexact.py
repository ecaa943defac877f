"""Fixed-point plan stage (reference): a bit-exact model of the generated observer.

numpy int64, the same operations in the same order as ``<name>_observe``
(``templates/observer_fixed.c.j2``), driven by the same
:class:`~tpgen.codegen.observer_plan.ObserverPlan` and the controller's
:class:`~tpgen.codegen.plan.FixedPointPlan` (whose weight table and lookup,
:func:`tpgen.codegen.bitexact.vertex_weights`, give the weights). Batched over input
rows; see :mod:`tpgen.codegen.observer_plan` for the equations.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from . import bitexact
from .observer_plan import BIAS, ObserverPlan
from .plan import FixedPointPlan

__all__ = ["input_words", "weights", "coefficients", "observe", "run", "sensor_words"]


def input_words(op: ObserverPlan, xhat: ArrayLike, u: ArrayLike, y: ArrayLike) -> np.ndarray:
    """The law's input words V (M, nx + 1 + ny): every word clamped to
    [raw_min, raw_max], minus its offset (the ADC's mid-scale), times 2^pre_shift."""
    xhat = np.atleast_2d(np.asarray(xhat, dtype=np.int64))
    M = len(xhat)
    u = np.broadcast_to(np.asarray(u, dtype=np.int64).reshape(-1, 1), (M, 1))
    y = np.asarray(y, dtype=np.int64).reshape(M, -1)
    raw = np.hstack([xhat, u, y])
    lo = np.array([i.raw_min for i in op.inputs], dtype=np.int64)
    hi = np.array([i.raw_max for i in op.inputs], dtype=np.int64)
    off = np.array([i.offset for i in op.inputs], dtype=np.int64)
    a = np.array([i.pre_shift for i in op.inputs], dtype=np.int64)
    return (np.minimum(np.maximum(raw, lo), hi) - off) << a


def weights(op: ObserverPlan, plan: FixedPointPlan, V: np.ndarray) -> np.ndarray:
    """The vertex weights (M, R) in Q30 at the premise: the controller's
    :func:`tpgen.codegen.bitexact.vertex_weights` of x̂'s saturated words (the state
    words the controller would read; the scheduling column is ω̂)."""
    X = np.zeros((len(V), plan.nx), dtype=np.int64)
    X[:, :op.nx] = V[:, :op.nx]
    return bitexact.vertex_weights(plan, X)


def coefficients(op: ObserverPlan, plan: FixedPointPlan, V: np.ndarray) -> np.ndarray:
    """The blended coefficients K (M, nx, m): K_ik = G_ik + Σ_{r in blend_ik}
    ((W_r · E_r,ik + RND32) >> 32), in the order of ``blend[i][k]``."""
    M, m = V.shape
    K = np.broadcast_to(np.asarray(op.G, dtype=np.int64), (M, op.nx, m)).copy()
    if any(any(b) for b in op.blend):
        W = weights(op, plan, V)
        for i in range(op.nx):
            for k in range(m):
                for r in op.blend[i][k]:
                    K[:, i, k] = K[:, i, k] + ((W[:, r] * op.E[r][i][k] + op.rnd32) >> 32)
    return K


def observe(op: ObserverPlan, plan: FixedPointPlan, xhat: ArrayLike, u: ArrayLike,
            y: ArrayLike) -> np.ndarray:
    """x̂⁺ words (M, nx) from x̂ words (M, nx), u words (M,) and the raw sensor words
    y (M, ny) (encoder count, ADC code), exactly as ``<name>_observe``:
    acc_i = Σ_{k in terms_i} K_ik V_k, then ((acc_i + rnd_i + 2^62) >> s_i) −
    2^(62 − s_i), saturated to the state's word range."""
    V = input_words(op, xhat, u, y)
    K = coefficients(op, plan, V)
    out = np.empty((len(V), op.nx), dtype=np.int64)
    for i in range(op.nx):
        acc = np.zeros(len(V), dtype=np.int64)
        for k in op.terms[i]:
            acc = acc + K[:, i, k] * V[:, k]
        v = ((acc + op.rnd[i] + BIAS) >> op.shift[i]) - op.unbias[i]
        out[:, i] = np.clip(v, op.out_min[i], op.out_max[i])
    return out


def run(op: ObserverPlan, plan: FixedPointPlan, xhat0: ArrayLike, U: ArrayLike,
        Y: ArrayLike) -> np.ndarray:
    """Successive ``<name>_observe`` calls from x̂_0 over u words U (n,) and sensor
    words Y (n, ny): the estimates (n + 1, nx), x̂_0 first."""
    U = np.asarray(U, dtype=np.int64)
    Y = np.asarray(Y, dtype=np.int64).reshape(len(U), -1)
    out = np.empty((len(U) + 1, op.nx), dtype=np.int64)
    out[0] = np.asarray(xhat0, dtype=np.int64)
    for k in range(len(U)):
        out[k + 1] = observe(op, plan, out[k:k + 1], U[k:k + 1], Y[k:k + 1])[0]
    return out


def sensor_words(op: ObserverPlan, y: ArrayLike) -> np.ndarray:
    """The raw words (…, ny) of readings y in the order of ``measured`` (the angle
    n q_θ and the current (c − 2^(b−1)) q_i of :func:`tpgen.model.sensors.measure`):
    the encoder count and the ADC code."""
    y = np.asarray(y, dtype=float)
    cols = []
    for j, name in enumerate(op.measured):
        if name == "theta":
            cols.append(np.round(y[..., j] / op.theta_quantum))
        else:
            cols.append(np.round(y[..., j] / op.current_quantum) + (1 << (op.adc_bits - 1)))
    return np.stack(cols, axis=-1).astype(np.int64)
