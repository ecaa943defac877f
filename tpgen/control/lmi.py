"""Design stage: LMI design of a parallel distributed compensator (PDC) on TP vertices.

For the vertices (A_r, B_r), r = 1…R, of a TP model (the multi-index flattened: the
weights ∏_n w_{n,i_n} are non-negative and sum to one, whatever N) the PDC law
u = −Σ_s w_s K_s x gives the closed loop ẋ = Σ_r Σ_s w_r w_s (A_r − B_r K_s) x.
With X = P⁻¹ > 0 and M_s = K_s X (Tanaka & Wang 2001, Thm. 2.2 relaxed; TPtool's
``lmi_alpha_decay``), V = xᵀX⁻¹x decays at least as e^{−2αt} when

.. math::

    G_{rr} < 0, \\qquad G_{rs} + G_{sr} \\le 0 \\quad (r < s),\\qquad
    G_{rs} = X A_r^T + A_r X - B_r M_s - M_s^T B_r^T + 2\\alpha X .

Optional constraints (Tanaka & Wang 2001, Thm. 3.3 and 3.4): with ‖x(0)‖ ≤ φ,

* input bound |u(t)| ≤ μ:  φ² I ≤ X  and  [X  M_rᵀ; M_r  μ² I] ≥ 0;
* output bound ‖y(t)‖ ≤ λ, y = C x:  φ² I ≤ X  and  [X  X Cᵀ; C X  λ² I] ≥ 0.

Numerics. The problem is modelled with cvxpy and solved by Clarabel (optional extra
``tpgen[lmi]``). States are scaled by a power-of-two diagonal D (``x = D x̃``, from
balancing the vertex matrices: exact in floating point) and time by s (the largest
vertex norm), so that every LMI is O(1); the gains are unscaled after. The solver's
status is never trusted: every LMI is solved with a margin 2δ (in units of the
normalised decay rate: the conditions are solved for α + 2δ) and the returned X, M_r are
verified by numpy eigenvalues to hold for α + δ, and the input/output bounds by the norms they stand for. A design that fails
the check is reported infeasible.

References
----------
K. Tanaka, H. O. Wang, *Fuzzy Control Systems Design and Analysis*, Wiley 2001, ch. 2–3.
P. Baranyi, *TP-Model Transformation-Based-Control Design Frameworks*, Springer 2016.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from dataclasses import dataclass, field
from types import ModuleType
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike
from scipy.linalg import matrix_balance

from ..model.config import LMISpec
from ..errors import DesignError, InputError

if TYPE_CHECKING:
    import cvxpy                 # the optional extra: only its types

__all__ = ["LMISpec", "LMIDesign", "SolverMissing", "lmi_design", "max_decay_rate",
           "flat_vertices", "state_scaling", "require_solver", "run_solver", "pairs",
           "MARGIN"]

MARGIN = 1e-6          # δ: verification margin, in units of the normalised decay rate
_SOLVER_OPTS = {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10,
                "max_iter": 200}
_BOUND_SLACK = 1e-3    # μ and λ are solved for (1 − slack)·bound, φ for (1 + slack)·φ


class SolverMissing(InputError):
    """The optional LMI extra (cvxpy with Clarabel) is not installed."""


@dataclass
class LMIDesign:
    """A verified LMI design.

    Attributes
    ----------
    gains : ndarray (R, m, k)
        K_r = M_r X⁻¹ in physical units, flat vertex order.
    X : ndarray (k, k)
        The common X = P⁻¹ (physical units).
    decay_rate : float
        The α the design is verified for.
    margins : dict
        The smallest verified margin of each condition group: ``decay_vertex``,
        ``decay_pairs`` in 1/s (the conditions hold for α + margin; at least δ·s), and
        ``initial_ball``, ``input_bound``, ``output_bound`` as fractions of the bound.
    scaling : ndarray (k,)
        The state scaling D used by the solver.
    """

    gains: np.ndarray
    X: np.ndarray
    decay_rate: float
    margins: dict
    scaling: np.ndarray
    time_scale: float
    solver: str = "CLARABEL"
    info: dict = field(default_factory=dict)


def require_solver(key: str = "control.method") -> ModuleType:
    """cvxpy with Clarabel, or :class:`SolverMissing` naming the extra."""
    try:
        import cvxpy as cp
    except ImportError:
        raise SolverMissing(key, "LMI design and certificates need the optional extra "
                            "'lmi': pip install 'tpgen[lmi]' (cvxpy, clarabel)") from None
    if "CLARABEL" not in cp.installed_solvers():
        raise SolverMissing(key, "the Clarabel solver is missing: pip install "
                            "'tpgen[lmi]' (cvxpy, clarabel)")
    return cp


def flat_vertices(vertices: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (I_1, …, I_N, k, k + m) → A (R, k, k), B (R, k, m), C order."""
    V = np.asarray(vertices, dtype=float)
    k = V.shape[-2]
    V = V.reshape((-1,) + V.shape[-2:])
    if V.shape[-1] <= k:
        raise DesignError("model", f"vertices of shape {V.shape[-2:]} hold no input column")
    return V[:, :, :k], V[:, :, k:]


def state_scaling(mats: ArrayLike) -> tuple[np.ndarray, float]:
    """A power-of-two state scaling D and a time scale s for a set of k × k matrices.

    D balances Σ|M| (LAPACK gebal, no permutation), so D⁻¹ M D has rows and columns of
    comparable norm; a floor of 10⁻³ max|M| on every entry keeps a structurally zero
    row or column (an integrator state) from being scaled without bound. s is the
    largest ‖D⁻¹ M D‖₂ (at least 1e-12).
    """
    mats = np.asarray(mats, dtype=float)
    k = mats.shape[-1]
    S = np.sum(np.abs(mats.reshape(-1, k, k)), axis=0)
    S = S + 1e-3 * max(float(S.max()), 1e-300)
    _, (d, _) = matrix_balance(S, permute=False, separate=True)
    d = np.asarray(d, dtype=float)
    scaled = mats.reshape(-1, k, k) * d[None, None, :] / d[None, :, None]   # D⁻¹ M D
    s = max(float(np.max(np.linalg.norm(scaled, 2, axis=(1, 2)))), 1e-12)
    return d, s


def run_solver(cp: ModuleType, prob: cvxpy.Problem) -> bool:
    """Solve with Clarabel at tight tolerances; False on a solver failure. Its warnings
    ("solution may be inaccurate") are silenced: the caller verifies every answer."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            prob.solve(solver="CLARABEL", **_SOLVER_OPTS)
    except cp.error.SolverError:
        return False
    return True


def sym(E: cvxpy.Expression) -> cvxpy.Expression:
    """(E + Eᵀ)/2 for a cvxpy expression (cvxpy checks symmetry of PSD constraints)."""
    return (E + E.T) / 2


def gen_max_eig(F: np.ndarray, E: np.ndarray) -> float:
    """Largest generalised eigenvalue of (F, E), E > 0: max xᵀFx / xᵀEx (numpy)."""
    F = (F + F.T) / 2
    E = (E + E.T) / 2
    try:
        L = np.linalg.cholesky(E)
    except np.linalg.LinAlgError:
        return math.inf
    Li = np.linalg.inv(L)
    return float(np.max(np.linalg.eigvalsh(Li @ F @ Li.T)))


@dataclass
class _Problem:
    """A compiled cvxpy problem of the PDC conditions with α as a parameter."""

    prob: object
    alpha: object
    X: object
    M: list
    At: np.ndarray
    Bt: np.ndarray
    d: np.ndarray
    s: float
    spec: LMISpec


def pairs(R: int) -> list[tuple[int, int]]:
    """The condition index pairs of the relaxed PDC conditions: (r, r), then r < s."""
    return [(r, r) for r in range(R)] + [(r, q) for r in range(R) for q in range(r + 1, R)]


def _build(cp, A, B, spec: LMISpec) -> _Problem:
    R, k, _ = A.shape
    m = B.shape[2]
    d, s = state_scaling(A)
    Di = 1.0 / d
    At = Di[None, :, None] * A * d[None, None, :] / s          # D⁻¹ A D / s
    Bt = Di[None, :, None] * B / s
    X = cp.Variable((k, k), symmetric=True)
    M = [cp.Variable((m, k)) for _ in range(R)]
    alpha = cp.Parameter(nonneg=True)
    kappa = cp.Variable(nonneg=True)
    cons = []

    def G(r, q):
        return sym(X @ At[r].T + At[r] @ X - Bt[r] @ M[q] - M[q].T @ Bt[r].T) + 2 * alpha * X

    for r, q in pairs(R):
        if r == q:
            cons.append(G(r, r) + 4 * MARGIN * X << 0)          # decay rate α + 2δ
        else:
            cons.append(G(r, q) + G(q, r) + 8 * MARGIN * X << 0)
    if spec.bounded():
        phi = spec.initial_radius * (1 + _BOUND_SLACK)
        cons.append(X >> np.diag(phi ** 2 * Di ** 2))
        if spec.input_bound is not None:
            mu2 = (spec.input_bound * (1 - _BOUND_SLACK)) ** 2
            for r in range(R):
                cons.append(cp.bmat([[X, M[r].T], [M[r], mu2 * np.eye(m)]]) >> 0)
        if spec.output_bound is not None:
            Ct = np.asarray(spec.output_matrix, dtype=float) * d[None, :]
            lam2 = (spec.output_bound * (1 - _BOUND_SLACK)) ** 2
            CX = Ct @ X
            cons.append(cp.bmat([[X, CX.T], [CX, lam2 * np.eye(Ct.shape[0])]]) >> 0)
    else:
        cons.append(X >> np.eye(k))                         # the LMIs are homogeneous
    # the least gain that meets the conditions: ‖M̃_r‖ ≤ κ (so ‖K̃_r‖ ≤ κ when X̃ ≥ I)
    for r in range(R):
        cons.append(cp.bmat([[kappa * np.eye(k), M[r].T], [M[r], kappa * np.eye(m)]]) >> 0)
    prob = cp.Problem(cp.Minimize(kappa), cons)
    return _Problem(prob=prob, alpha=alpha, X=X, M=M, At=At, Bt=Bt, d=d, s=s, spec=spec)


def _verify(p: _Problem, Xt, Mt, alpha_n) -> tuple[dict, str | None]:
    """Check X̃, M̃ against every LMI with numpy; returns (margins, failure or None)."""
    R = p.At.shape[0]
    margins: dict = {}
    Xt = (Xt + Xt.T) / 2
    if not np.all(np.isfinite(Xt)) or not all(np.all(np.isfinite(M)) for M in Mt):
        return margins, "the solver returned non-finite values"
    if np.min(np.linalg.eigvalsh(Xt)) <= 0:
        return margins, "X is not positive definite"

    def G(r, q):
        E = Xt @ p.At[r].T + p.At[r] @ Xt - p.Bt[r] @ Mt[q] - Mt[q].T @ p.Bt[r].T
        return E + 2 * alpha_n * Xt

    worst_v = worst_p = -math.inf
    for r, q in pairs(R):
        if r == q:
            worst_v = max(worst_v, gen_max_eig(G(r, r), Xt) / 2)
        else:
            worst_p = max(worst_p, gen_max_eig(G(r, q) + G(q, r), Xt) / 4)
    margins["decay_vertex"] = -worst_v
    if R > 1:
        margins["decay_pairs"] = -worst_p
    if worst_v > -MARGIN or (R > 1 and worst_p > -MARGIN):
        return margins, (f"decay-rate conditions hold only with margin "
                         f"{-max(worst_v, worst_p):.3g} < {MARGIN:g}")
    spec = p.spec
    if spec.bounded():
        X = Xt * p.d[:, None] * p.d[None, :]
        ratio = spec.initial_radius ** 2 / float(np.min(np.linalg.eigvalsh(X)))
        margins["initial_ball"] = 1 - ratio
        if ratio > 1 - _BOUND_SLACK / 2:
            return margins, "the ellipsoid x'X^-1 x <= 1 does not contain the initial ball"
        L = np.linalg.cholesky(Xt)
        if spec.input_bound is not None:
            peak = max(float(np.linalg.norm(M @ np.linalg.inv(L).T, 2)) for M in Mt)
            margins["input_bound"] = 1 - peak / spec.input_bound
            if peak > spec.input_bound * (1 - _BOUND_SLACK / 2):
                return margins, f"the input bound is met only up to {peak:.6g}"
        if spec.output_bound is not None:
            Ct = np.asarray(spec.output_matrix, dtype=float) * p.d[None, :]
            peak = float(np.linalg.norm(Ct @ L, 2))
            margins["output_bound"] = 1 - peak / spec.output_bound
            if peak > spec.output_bound * (1 - _BOUND_SLACK / 2):
                return margins, f"the output bound is met only up to {peak:.6g}"
    return margins, None


def _solve(cp, p: _Problem, alpha: float):
    """Solve at decay rate α [1/s]; returns (gains, X, margins) or (None, reason)."""
    p.alpha.value = alpha / p.s
    if not run_solver(cp, p.prob):
        return None, "solver failure"
    if p.X.value is None:
        return None, f"solver status {p.prob.status}"
    Xt = np.asarray(p.X.value, dtype=float)
    Mt = [np.asarray(M.value, dtype=float) for M in p.M]
    margins, fail = _verify(p, Xt, Mt, alpha / p.s)
    if fail is not None:
        return None, f"{fail} (solver status {p.prob.status})"
    Xi = np.linalg.inv((Xt + Xt.T) / 2)
    gains = np.stack([(M @ Xi) / p.d[None, :] for M in Mt])     # K = K̃ D⁻¹
    X = Xt * p.d[:, None] * p.d[None, :]
    return (gains, X, margins), None


def _check(A, B, spec: LMISpec):
    if A.ndim != 3 or A.shape[1] != A.shape[2] or B.shape[:2] != A.shape[:2]:
        raise DesignError("model", f"vertices need A (R, k, k) and B (R, k, m), got "
                          f"{A.shape} and {B.shape}")
    if not (math.isfinite(spec.decay_rate) and spec.decay_rate >= 0):
        raise DesignError("control.decay_rate", f"must be finite and >= 0, got "
                          f"{spec.decay_rate}")
    if spec.bounded() and not (spec.initial_radius and spec.initial_radius > 0):
        raise DesignError("control.initial_radius", "an input or output bound needs the "
                          "radius of the initial-state ball (> 0)")
    if spec.output_bound is not None:
        C = np.asarray(spec.output_matrix, dtype=float)
        if C.ndim != 2 or C.shape[1] != A.shape[1]:
            raise DesignError("control.output_matrix", f"must have {A.shape[1]} columns")


def lmi_design(vertices: ArrayLike, spec: LMISpec) -> LMIDesign:
    """Verified PDC gains K_r for the TP model's vertices (see the module docstring).

    Parameters
    ----------
    vertices : ndarray (I_1, …, I_N, k, k + m)
        The TP model's vertex systems [A_r B_r].
    spec : LMISpec

    Returns
    -------
    LMIDesign
        Gains in flat vertex order; reshape to the vertex grid for a TPController.

    Raises
    ------
    DesignError
        The conditions are infeasible (or the solver's answer fails verification): key
        ``control.decay_rate``, ``control.input_bound`` or ``control.output_bound``.
    SolverMissing
        cvxpy or Clarabel is not installed.

    Notes
    -----
    Among the feasible designs the solver returns the one with the least bound κ on
    the scaled gains ‖M̃_r‖ ≤ κ (with X̃ ≥ I, ‖K̃_r‖ ≤ κ): the gentlest controller that
    meets the guarantees.
    """
    cp = require_solver()
    A, B = flat_vertices(vertices)
    _check(A, B, spec)
    p = _build(cp, A, B, spec)
    res, why = _solve(cp, p, spec.decay_rate)
    if res is None:
        raise DesignError(*_infeasible(cp, p, spec, why))
    gains, X, margins = res
    for k in ("decay_vertex", "decay_pairs"):             # normalised → 1/s
        if k in margins:
            margins[k] *= p.s
    return LMIDesign(gains=gains, X=X, decay_rate=spec.decay_rate, margins=margins,
                     scaling=p.d, time_scale=p.s,
                     info={"status": p.prob.status, "vertices": A.shape[0]})


def _infeasible(cp, p: _Problem, spec: LMISpec, why: str) -> tuple[str, str]:
    """The key and message of an infeasible request: a decay rate beyond reach (with
    the largest one reachable) or bounds too tight even for α = 0."""
    head = (f"LMI design infeasible for decay rate {spec.decay_rate:g} 1/s"
            f"{_bounds_text(spec)}")
    if spec.decay_rate > 0 and _solve(cp, p, 0.0)[0] is not None:
        best, _ = _max_alpha(cp, p)
        return "control.decay_rate", (f"{head}: beyond reach, the largest decay rate "
                                      f"these conditions reach is {best:.4g} 1/s")
    if spec.bounded():
        key = "control.input_bound" if spec.input_bound is not None else \
            "control.output_bound"
        return key, f"{head}: the bounds cannot be met even with decay rate 0 ({why})"
    return "control.decay_rate", f"{head}: {why}"


def _bounds_text(spec: LMISpec) -> str:
    out = ""
    if spec.input_bound is not None:
        out += f", |u| <= {spec.input_bound:g}"
    if spec.output_bound is not None:
        out += f", |y| <= {spec.output_bound:g}"
    if spec.bounded():
        out += f" for |x0| <= {spec.initial_radius:g}"
    return out


def max_decay_rate(vertices: ArrayLike, spec: LMISpec, *, rel_tol: float = 1e-3,
                   cap: float | None = None) -> tuple[float | None, bool]:
    """The largest decay rate α the PDC LMIs reach with ``spec``'s other constraints.

    Bisection on α (the conditions are monotone in α). Returns ``(alpha, capped)``:
    ``alpha`` None when even α = 0 is infeasible; ``capped`` True when the search
    stopped at ``cap`` (default 10³ × the time scale s) still feasible — no input or
    output bound limits the gains.
    """
    cp = require_solver()
    A, B = flat_vertices(vertices)
    _check(A, B, dataclasses.replace(spec, decay_rate=0.0))
    p = _build(cp, A, B, spec)
    if _solve(cp, p, 0.0)[0] is None:
        return None, False
    return _max_alpha(cp, p, rel_tol=rel_tol, cap=cap)


def _max_alpha(cp, p: _Problem, *, rel_tol: float = 1e-3, cap: float | None = None):
    """Bisection for the largest feasible α of a built problem feasible at α = 0."""
    cap = 1e3 * p.s if cap is None else cap
    lo, hi = 0.0, p.s * 1e-3
    while _solve(cp, p, hi)[0] is not None:
        lo, hi = hi, hi * 10
        if lo >= cap:
            return lo, True
    while hi - lo > rel_tol * max(hi, 1e-12 * p.s):
        mid = 0.5 * (lo + hi)
        if _solve(cp, p, mid)[0] is not None:
            lo = mid
        else:
            hi = mid
    return lo, False
