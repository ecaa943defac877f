"""tpgen's largest LMI decay rate against an independent formulation of the same LMIs.

The independent formulation (written here, sharing no code with tpgen.control.lmi):
cvxpy with Clarabel; every pair (r, s) of the imperfect-premise-matching conditions
(Lam & Narimani 2009) with one common X = P⁻¹ and Y_s = K_s X,

    A_r X + X A_rᵀ − B_r Y_s − Y_sᵀ B_rᵀ + 2 α X < 0   (all r, s),

plus, when the config bounds the input, φ² I ≤ X and [X Y_sᵀ; Y_s μ² I] ≥ 0
(Tanaka & Wang 2001, Thm. 3.3). Its own scaling: states by the square roots of the
diagonal of the inverse of the α-shifted LQR Riccati solution of the mean vertex (a
Lyapunov matrix of a nominal loop at rate α), time by α + the largest scaled vertex
norm; bisection on α, each answer re-checked with numpy.
"""

import dataclasses

import cvxpy as cp
import numpy as np
import pytest
from scipy.linalg import solve_continuous_are

from tpgen.control import lmi
from tpgen.control.design import lmi_spec
from tpgen.model.config import load_config
from tpgen.pipeline import _transform


def _vertices(path, hull="cno"):
    cfg = load_config(path)
    V = np.asarray(_transform(cfg, hull).vertices, float)
    V = V.reshape((-1,) + V.shape[-2:])
    k = V.shape[1]
    return V[:, :, :k], V[:, :, k:], lmi_spec(cfg.control)


def _scaling(A, B, alpha):
    """D = diag(sqrt(diag(P⁻¹))), P the LQR Riccati solution of the mean vertex + αI."""
    Am, Bm = A.mean(0), B.mean(0)
    k = Am.shape[0]
    t = alpha + np.abs(Am).max()                       # the Riccati equation in units of t
    P = solve_continuous_are(Am / t + alpha / t * np.eye(k), Bm / t, np.eye(k),
                             np.eye(Bm.shape[1]))
    return np.sqrt(np.diag(np.linalg.inv(P)))


def _feasible(A, B, spec, alpha):
    """Solve the LMIs at α on the test's scaling; True only if numpy confirms them."""
    R, k, m = B.shape
    d = _scaling(A, B, alpha)
    At = A * d[None, None, :] / d[None, :, None]
    tau = alpha + np.linalg.norm(At, 2, axis=(1, 2)).max()
    At, Bt = At / tau, B / d[None, :, None] / tau
    X = cp.Variable((k, k), symmetric=True)
    Y = [cp.Variable((m, k)) for _ in range(R)]
    eps = 1e-7
    cons = []
    for r in range(R):
        for s in range(R):
            G = At[r] @ X + X @ At[r].T - Bt[r] @ Y[s] - Y[s].T @ Bt[r].T + 2 * alpha / tau * X
            cons.append((G + G.T) / 2 << -eps * X)
    if spec.input_bound is not None:
        cons.append(X >> np.diag(spec.initial_radius ** 2 / d ** 2))
        for s in range(R):
            cons.append(cp.bmat([[X, Y[s].T], [Y[s], spec.input_bound ** 2 * np.eye(m)]]) >> 0)
    else:
        cons.append(X >> np.eye(k))
    prob = cp.Problem(cp.Minimize(cp.trace(X) if spec.input_bound is None else 0), cons)
    try:
        prob.solve(solver="CLARABEL")
    except cp.error.SolverError:
        return False
    if X.value is None:
        return False
    Xv = (X.value + X.value.T) / 2
    if np.linalg.eigvalsh(Xv).min() <= 0:
        return False
    Li = np.linalg.inv(np.linalg.cholesky(Xv))
    for r in range(R):
        for s in range(R):
            G = At[r] @ Xv + Xv @ At[r].T - Bt[r] @ Y[s].value - Y[s].value.T @ Bt[r].T \
                + 2 * alpha / tau * Xv
            if np.linalg.eigvalsh(Li @ ((G + G.T) / 2) @ Li.T).max() >= 0:
                return False
    if spec.input_bound is not None:
        Xp = Xv * d[:, None] * d[None, :]
        if np.linalg.eigvalsh(Xp).min() < spec.initial_radius ** 2 * (1 - 1e-6):
            return False
        if max(np.linalg.norm(Y[s].value @ Li.T, 2) for s in range(R)) > \
                spec.input_bound * (1 + 1e-6):
            return False
    return True


def _independent_max(A, B, spec, cap):
    """Bisection on α for the largest α ≤ cap the independent formulation verifies."""
    lo, hi = 0.0, 1e-3
    while _feasible(A, B, spec, hi):
        lo, hi = hi, 2 * hi
        if lo >= cap:
            return cap
        hi = min(hi, cap)
    while hi - lo > 1e-3 * hi:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if _feasible(A, B, spec, mid) else (lo, mid)
    return lo


CASES = [
    # (config, extra [control] bounds, search cap [1/s])
    ("examples/my_motor_tuned.toml", {}, 3e4),
    ("examples/second_motor.toml", {}, 3e4),
    ("examples/my_motor_tuned.toml", {"input_bound": 24.0, "initial_radius": 1.0}, None),
    ("examples/second_motor.toml", {"input_bound": 48.0, "initial_radius": 1.0}, None),
    ("examples/dc_servo_lmi.toml", {}, None),
]


@pytest.mark.parametrize("path, bounds, cap", CASES)
def test_max_decay_rate_matches_the_independent_formulation(path, bounds, cap):
    A, B, spec = _vertices(path)
    spec = dataclasses.replace(spec, decay_rate=0.0, **bounds)
    V = np.concatenate([A, B], axis=2)
    ours, capped = lmi.max_decay_rate(V, spec, cap=cap)
    ref = _independent_max(A, B, spec, cap=np.inf if cap is None else cap)
    assert ours is not None and ref > 0
    assert abs(ours - ref) <= 0.05 * ref, (ours, ref)
    assert ours <= ref * 1.005, (ours, ref)          # tpgen never claims more
    assert capped == (cap is not None)               # unbounded: every α up to the cap
    # the gains designed at 0.95 x the largest rate pass a numpy re-check of the LMIs
    alpha = 0.95 * ours
    res = lmi.lmi_design(V, dataclasses.replace(spec, decay_rate=alpha))
    assert res.decay_rate == alpha
    X, K = res.X, res.gains
    P = np.linalg.inv(X)
    Li = np.linalg.inv(np.linalg.cholesky(P))
    for r in range(len(A)):
        for s in range(len(A)):
            H = A[r] - B[r] @ K[s]
            L = H.T @ P + P @ H + 2 * alpha * P
            assert np.linalg.eigvalsh(Li @ ((L + L.T) / 2) @ Li.T).max() < 0
    if spec.input_bound is not None:
        assert np.linalg.eigvalsh(X).min() >= spec.initial_radius ** 2
        Lx = np.linalg.cholesky(X)
        assert max(np.linalg.norm(Ks @ Lx, 2) for Ks in K) <= spec.input_bound
