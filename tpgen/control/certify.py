"""Verify stage: a stability certificate for the blended TP state feedback.

For vertex systems (A_r, B_r) and vertex gains K_s (pole placement or LMI, any N: the
vertex multi-index is flattened, the product weights are non-negative and sum to one),
the blended loop is

.. math:: \\dot x = \\sum_r \\sum_s w_r w_s H_{rs} x, \\qquad H_{rs} = A_r - B_r K_s .

**Continuous certificate.** A common quadratic Lyapunov function V = xᵀPx, P > 0, with
V̇ ≤ −2αV for every weight trajectory, follows from the relaxed conditions (Tanaka &
Wang 2001, Thm. 2.2)

.. math:: H_{rr}^T P + P H_{rr} + 2\\alpha P < 0,\\qquad
          (H_{rs} + H_{sr})^T P + P (H_{rs} + H_{sr}) + 4\\alpha P \\le 0\\ (r<s).

**Sampled certificate** (the loop the C code runs): the zero-order-hold vertices
Φ_r = e^{A_r T}, Γ_r = ∫₀ᵀ e^{A_r τ} dτ B_r and G_rs = Φ_r − Γ_r K_s, the loop
x⁺ = Σ Σ w_r w_s G_rs x. With Δ_rs = (G_rs − I)/T (delta operator: well conditioned at
fast sampling) and c = (1 − ρ²)/T, Gᵀ P G ≤ ρ² P is, by a Schur complement,

.. math:: N(\\Delta) = \\begin{pmatrix}\\Delta^T P + P\\Delta + cP & \\Delta^T P\\\\
          P\\Delta & -P/T\\end{pmatrix} \\le 0 ,

affine in Δ, so the same relaxation applies to N_rr and N_rs + N_sr. The decay rate
reported is the continuous equivalent −ln(ρ)/T.

The best decay rate is found by bisection; every accepted P is checked by numpy
eigenvalues with a margin (:data:`tpgen.control.lmi.MARGIN`), so the verdict does not rest on
the solver's status. Without the optional extra ``tpgen[lmi]`` no P is searched and the
verdict is "not certified" (with the reason).

**Solver-free obstruction.** If P is a CQLF of two Hurwitz matrices H₁, H₂ it is one of
H₂⁻¹ too (H⁻ᵀ(HᵀP + PH)H⁻¹ = PH⁻¹ + H⁻ᵀP) and of every positive combination, so
H₁ + t H₂⁻¹ must be Hurwitz for all t > 0 (Shorten & Narendra 2003). A t where it is not
proves that no CQLF exists; the sampled loop is tested through the Cayley transform
(G − I)(G + I)⁻¹, which maps a discrete-time CQLF to a continuous one with the same P.

**Frozen view.** The worst eigenvalue of the frozen blended loop at every point of the
parameter grid: max Re λ(A(p) − B(p)K(p)) and max |λ(Φ(p) − Γ(p)K(p))| with the exact
zero-order hold of the frozen system. Necessary for stability, not sufficient.

References
----------
K. Tanaka, H. O. Wang, *Fuzzy Control Systems Design and Analysis*, Wiley 2001.
R. Shorten, K. Narendra, "On common quadratic Lyapunov functions for pairs of stable LTI
systems whose system matrices are in companion form", IEEE TAC 48(4), 2003.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike
from scipy.linalg import expm

from .lmi import (MARGIN, SolverMissing, flat_vertices, gen_max_eig, pairs,
                  require_solver, run_solver, state_scaling, sym)
from ..tp.transform import TPModel

__all__ = ["Certificate", "LyapunovPart", "FrozenView", "certify", "frozen_view",
           "zoh", "cqlf_obstruction", "KIND"]

KIND = ("common quadratic Lyapunov function V = x'Px of the blended loop "
        "sum_r sum_s w_r w_s (A_r - B_r K_s) (Tanaka-Wang relaxed PDC conditions)")
_FROZEN_POINTS = 20_000
_PENCIL_T = np.logspace(-12, 12, 481)


@dataclass
class LyapunovPart:
    """One half of the certificate (continuous or sampled).

    ``decay_rate`` [1/s] is the best the search proved (None: not certified); ``P`` the
    Lyapunov matrix in physical state units; ``rho`` (sampled) the contraction factor
    per sample; ``reason`` why it is not certified.
    """

    certified: bool
    decay_rate: float | None = None
    P: np.ndarray | None = None
    rho: float | None = None
    margin: float | None = None
    reason: str | None = None

    def to_dict(self) -> dict:
        out = {"certified": self.certified, "decay_rate": self.decay_rate,
               "reason": self.reason}
        if self.rho is not None:
            out["rho"] = self.rho
        if self.P is not None:
            out["P"] = self.P.tolist()
            out["margin"] = self.margin
        return out


@dataclass
class FrozenView:
    """Worst frozen-parameter eigenvalues over the grid (and at the vertices)."""

    continuous_max_real: float
    continuous_at: list
    sampled_max_abs: float
    sampled_at: list
    points: int
    vertex_continuous_max_real: list
    vertex_sampled_max_abs: list

    @property
    def continuous_stable(self) -> bool:
        return self.continuous_max_real < 0 and max(self.vertex_continuous_max_real) < 0

    @property
    def sampled_stable(self) -> bool:
        return self.sampled_max_abs < 1 and max(self.vertex_sampled_max_abs) < 1

    def to_dict(self) -> dict:
        return {"points": self.points,
                "continuous": {"max_real_eig": self.continuous_max_real,
                               "at": self.continuous_at,
                               "vertex_max_real_eig": self.vertex_continuous_max_real},
                "sampled": {"max_abs_eig": self.sampled_max_abs, "at": self.sampled_at,
                            "vertex_max_abs_eig": self.vertex_sampled_max_abs}}


@dataclass
class Certificate:
    """The stability certificate of a blended TP state feedback.

    ``verdict`` is "certified" when both the continuous and the sampled loop have a
    verified common quadratic Lyapunov function; ``decay_rate`` is the smaller of the
    two decay rates proved [1/s].
    """

    verdict: str
    kind: str
    decay_rate: float | None
    continuous: LyapunovPart
    sampled: LyapunovPart
    frozen: FrozenView
    sample_time: float

    @property
    def certified(self) -> bool:
        return self.verdict == "certified"

    def to_dict(self) -> dict:
        return {"verdict": self.verdict, "kind": self.kind, "decay_rate": self.decay_rate,
                "sample_time": self.sample_time,
                "continuous": self.continuous.to_dict(), "sampled": self.sampled.to_dict(),
                "frozen": self.frozen.to_dict()}

    def summary(self) -> dict:
        """The short record for a manifest."""
        return {"verdict": self.verdict, "decay_rate": self.decay_rate,
                "continuous_decay_rate": self.continuous.decay_rate,
                "sampled_decay_rate": self.sampled.decay_rate,
                "reason": self.continuous.reason or self.sampled.reason}


def zoh(A: ArrayLike, B: ArrayLike, T: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold discretisation of (A, B) (batched over leading axes)."""
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    k, m = A.shape[-1], B.shape[-1]
    Z = np.zeros(A.shape[:-2] + (k + m, k + m))
    Z[..., :k, :k] = A * T
    Z[..., :k, k:] = B * T
    E = expm(Z)
    return E[..., :k, :k], E[..., :k, k:]


def cqlf_obstruction(H1: ArrayLike, H2: ArrayLike, *, discrete: bool = False) -> dict | None:
    """A solver-free proof that H1 and H2 have no common quadratic Lyapunov function.

    Scans t > 0 (10⁻¹² … 10¹² times the ratio of norms) for an eigenvalue of
    H1 + t·H2⁻¹ or H1 + t·H2 in the closed right half plane. ``discrete``: H1, H2 are
    Schur matrices, tested through their Cayley transforms. Returns ``{"t", "pencil",
    "eigenvalue"}`` of the clearest violation, or None when none is found (which proves
    nothing).
    """
    H1 = np.asarray(H1, dtype=float)
    H2 = np.asarray(H2, dtype=float)
    if discrete:
        eye = np.eye(H1.shape[0])
        H1 = (H1 - eye) @ np.linalg.inv(H1 + eye)
        H2 = (H2 - eye) @ np.linalg.inv(H2 + eye)
    best = None
    for name, M in (("inverse", np.linalg.inv(H2)), ("direct", H2)):
        t = _PENCIL_T * np.linalg.norm(H1, 2) / max(np.linalg.norm(M, 2), 1e-300)
        ev = np.linalg.eigvals(H1[None] + t[:, None, None] * M[None])
        re = ev.real.max(axis=1)
        # a clear violation: Re λ above rounding (relative to the pencil's norm)
        scale = np.linalg.norm(H1, 2) + t * np.linalg.norm(M, 2)
        rel = re / scale
        j = int(np.argmax(rel))
        if rel[j] > 1e-9 and (best is None or rel[j] > best[0]):
            best = (rel[j], {"t": float(t[j]), "pencil": name,
                             "eigenvalue": float(re[j])})
    return None if best is None else best[1]


def _grid_weights(model, max_points: int):
    """Product weights (M, R) at (a subsample of) the grid and the points (M, N)."""
    N = model.n_params
    per = max(2, int(max_points ** (1.0 / N)))
    idx = [np.unique(np.linspace(0, len(g) - 1, min(per, len(g))).round().astype(int))
           for g in model.grid]
    W = np.ones((1, 1))
    pts = np.zeros((1, 0))
    for g, Wn, ix in zip(model.grid, model.grid_weights, idx):
        W = np.einsum("ai,bj->abij", W, Wn[ix]).reshape(W.shape[0] * len(ix), -1)
        pts = np.hstack([np.repeat(pts, len(ix), axis=0), np.tile(g[ix], pts.shape[0])[:, None]])
    return W, pts


def frozen_view(model: TPModel, gains: np.ndarray, sample_time: float, *,
                max_points: int = _FROZEN_POINTS) -> FrozenView:
    """Worst frozen-parameter eigenvalues of the blended loop over the grid."""
    A, B = flat_vertices(model.vertices)
    K = np.asarray(gains, dtype=float).reshape((A.shape[0],) + gains.shape[-2:])
    W, pts = _grid_weights(model, max_points)
    Ap = np.einsum("mr,rij->mij", W, A)
    Bp = np.einsum("mr,rij->mij", W, B)
    Kp = np.einsum("mr,rij->mij", W, K)
    Hc = Ap - Bp @ Kp
    rc = np.linalg.eigvals(Hc).real.max(axis=1)
    Phi, Gam = zoh(Ap, Bp, sample_time)
    rs = np.abs(np.linalg.eigvals(Phi - Gam @ Kp)).max(axis=1)
    Pv, Gv = zoh(A, B, sample_time)
    vc = np.linalg.eigvals(A - B @ K).real.max(axis=1)
    vs = np.abs(np.linalg.eigvals(Pv - Gv @ K)).max(axis=1)
    ic, is_ = int(np.argmax(rc)), int(np.argmax(rs))
    return FrozenView(continuous_max_real=float(rc[ic]), continuous_at=pts[ic].tolist(),
                      sampled_max_abs=float(rs[is_]), sampled_at=pts[is_].tolist(),
                      points=int(W.shape[0]), vertex_continuous_max_real=vc.tolist(),
                      vertex_sampled_max_abs=vs.tolist())


def _continuous(cp, H, ub: float) -> LyapunovPart:
    """Best α with a verified P for the continuous blended loop H (R, R, k, k)."""
    R, k = H.shape[0], H.shape[-1]
    d, s = state_scaling(H.reshape(-1, k, k))
    Ht = H * d[None, None, None, :] / d[None, None, :, None] / s
    P = cp.Variable((k, k), symmetric=True)
    a = cp.Parameter(nonneg=True)
    cons = [P >> np.eye(k)]

    def F(Hm):
        return sym(Hm.T @ P)

    for r, q in pairs(R):
        if r == q:
            cons.append(2 * F(Ht[r, r]) + (2 * a + 4 * MARGIN) * P << 0)
        else:
            cons.append(2 * F(Ht[r, q] + Ht[q, r]) + (4 * a + 8 * MARGIN) * P << 0)
    prob = cp.Problem(cp.Minimize(cp.trace(P)), cons)

    def check(alpha_n, Pt):
        worst = -math.inf
        for r, q in pairs(R):
            if r == q:
                Hm, w = Ht[r, r], 2.0
            else:
                Hm, w = Ht[r, q] + Ht[q, r], 4.0
            worst = max(worst, gen_max_eig(Hm.T @ Pt + Pt @ Hm + w * alpha_n * Pt, Pt) / w)
        return -worst                         # verified extra decay, normalised

    best = _bisect(_verified(cp, prob, P, a, check), ub / s)
    if best is None:
        return LyapunovPart(certified=False, reason="no common quadratic Lyapunov function "
                            "found (the LMI conditions are infeasible)")
    alpha_n, (Pt, mg) = best
    Pphys = Pt / d[:, None] / d[None, :]
    return LyapunovPart(certified=True, decay_rate=float(alpha_n * s), P=Pphys,
                        margin=float(mg * s))


def _sampled(cp, G, T: float) -> LyapunovPart:
    """Best decay with a verified P for the sampled blended loop G (R, R, k, k)."""
    R, k = G.shape[0], G.shape[-1]
    D = (G - np.eye(k)) / T
    d, s = state_scaling(D.reshape(-1, k, k))
    Dt = D * d[None, None, None, :] / d[None, None, :, None] / s
    Tn = T * s
    P = cp.Variable((k, k), symmetric=True)
    c = cp.Parameter(nonneg=True)
    cons = [P >> np.eye(k)]
    Z = np.zeros((k, k))

    def N(Dm, w):
        top = sym(Dm.T @ P) * 2 + (w * c) * P
        return cp.bmat([[top, Dm.T @ P], [P @ Dm, -(w / Tn) * P]])

    def E(w):
        return cp.bmat([[w * P, Z], [Z, w * P]])

    for r, q in pairs(R):
        if r == q:
            cons.append(sym(N(Dt[r, r], 1.0)) + 4 * MARGIN * E(1.0) << 0)
        else:
            cons.append(sym(N(Dt[r, q] + Dt[q, r], 2.0)) + 4 * MARGIN * E(2.0) << 0)
    prob = cp.Problem(cp.Minimize(cp.trace(P)), cons)

    def check(cn, Pt):
        worst = -math.inf
        for r, q in pairs(R):
            Dm, w = (Dt[r, r], 1.0) if r == q else (Dt[r, q] + Dt[q, r], 2.0)
            Nm = np.block([[Dm.T @ Pt + Pt @ Dm + w * cn * Pt, Dm.T @ Pt],
                           [Pt @ Dm, -(w / Tn) * Pt]])
            Em = np.block([[w * Pt, Z], [Z, w * Pt]])
            worst = max(worst, gen_max_eig(Nm, Em) / 2)
        return -worst

    rho_lb = max(float(np.max(np.abs(np.linalg.eigvals(G[r, r])))) for r in range(R))
    ub = min((1.0 - rho_lb ** 2) / Tn, 0.999 / Tn)
    best = _bisect(_verified(cp, prob, P, c, check), ub)
    if best is None:
        return LyapunovPart(certified=False, reason="no common quadratic Lyapunov function "
                            "found for the sampled loop (the LMI conditions are infeasible)")
    cn, (Pt, mg) = best
    rho = math.sqrt(max(1.0 - cn * Tn, 0.0))
    decay = -math.log(rho) / T if rho > 0 else math.inf
    return LyapunovPart(certified=True, decay_rate=float(decay), rho=rho,
                        P=Pt / d[:, None] / d[None, :], margin=float(mg * s))


def _verified(cp, prob, P, param, check):
    """``solve(x)``: the problem at parameter value x; ``(P̃, margin)`` when numpy finds
    the margin of every condition ≥ δ (``check``), else None."""
    def solve(x):
        param.value = x
        if not run_solver(cp, prob) or P.value is None:
            return None
        Pt = (np.asarray(P.value) + np.asarray(P.value).T) / 2
        if np.min(np.linalg.eigvalsh(Pt)) <= 0:
            return None
        mg = check(x, Pt)
        return (Pt, mg) if mg >= MARGIN else None
    return solve


def _bisect(solve, ub: float, rel_tol: float = 1e-4):
    """Largest x in [0, ub] with solve(x) not None (monotone); (x, result) or None."""
    r0 = solve(0.0)
    if r0 is None:
        return None
    lo, best = 0.0, r0
    hi = ub
    r = solve(hi)
    if r is not None:
        return hi, r
    while hi - lo > rel_tol * hi:
        mid = 0.5 * (lo + hi)
        r = solve(mid)
        if r is None:
            hi = mid
        else:
            lo, best = mid, r
    return lo, best


def certify(model: TPModel, gains: np.ndarray, sample_time: float, *,
            frozen: FrozenView | None = None, solver: bool = True) -> Certificate:
    """Search a certificate for the blended loop of ``model`` with vertex ``gains``.

    Parameters
    ----------
    model : TPModel
        Vertices (I_1, …, I_N, k, k + m).
    gains : ndarray (I_1, …, I_N, m, k)
    sample_time : float
        T of the sampled loop [s].
    solver : bool
        False: only the solver-free parts (frozen view, obstruction).

    Returns
    -------
    Certificate
    """
    A, B = flat_vertices(model.vertices)
    R = A.shape[0]
    K = np.asarray(gains, dtype=float).reshape((R,) + np.shape(gains)[-2:])
    H = A[:, None] - np.einsum("rij,sjk->rsik", B, K)            # H[r, s] = A_r − B_r K_s
    Phi, Gam = zoh(A, B, sample_time)
    G = Phi[:, None] - np.einsum("rij,sjk->rsik", Gam, K)
    fz = frozen if frozen is not None else frozen_view(model, gains, sample_time)
    cont = _precheck(H, discrete=False, frozen_ok=fz.continuous_stable)
    samp = _precheck(G, discrete=True, frozen_ok=fz.sampled_stable)
    cp = None
    if solver and (cont is None or samp is None):
        try:
            cp = require_solver()
        except SolverMissing as exc:
            why = f"not searched: {exc.message}"
            cont = cont or LyapunovPart(certified=False, reason=why)
            samp = samp or LyapunovPart(certified=False, reason=why)
    elif not solver:
        cont = cont or LyapunovPart(certified=False, reason="not searched")
        samp = samp or LyapunovPart(certified=False, reason="not searched")
    if cont is None:
        ub = min(-float(np.max(np.linalg.eigvals(H[r, r]).real)) for r in range(R))
        cont = _continuous(cp, H, ub)
    if samp is None:
        samp = _sampled(cp, G, sample_time)
    ok = cont.certified and samp.certified
    decay = min(cont.decay_rate, samp.decay_rate) if ok else None
    return Certificate(verdict="certified" if ok else "not certified", kind=KIND,
                       decay_rate=decay, continuous=cont, sampled=samp, frozen=fz,
                       sample_time=float(sample_time))


def _precheck(H, *, discrete: bool, frozen_ok: bool) -> LyapunovPart | None:
    """A not-certified part when a solver-free argument settles it, else None."""
    R = H.shape[0]
    what = "sampled" if discrete else "continuous"
    if not frozen_ok:
        return LyapunovPart(certified=False, reason=f"the frozen {what} loop is unstable "
                            "at a vertex or grid point: no Lyapunov function exists")
    for r in range(R):
        for q in range(r + 1, R):
            ob = cqlf_obstruction(H[r, r], H[q, q], discrete=discrete)
            if ob is not None:
                pencil = "H1 + t*inv(H2)" if ob["pencil"] == "inverse" else "H1 + t*H2"
                if discrete:
                    pencil += " (Cayley transforms)"
                return LyapunovPart(certified=False, reason=(
                    f"no common quadratic Lyapunov function exists: with H1, H2 the "
                    f"{what} loops of vertices {r + 1} and {q + 1}, {pencil} has an "
                    f"eigenvalue with real part {ob['eigenvalue']:.4g} > 0 at "
                    f"t = {ob['t']:.4g}"))
    return None
