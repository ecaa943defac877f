"""Design stage: LMI design of a parallel distributed compensator (PDC) on TP vertices.

For the vertices (A_r, B_r), r = 1…R, of a TP model (the multi-index flattened: the
weights ∏_n w_{n,i_n} are non-negative and sum to one, whatever N) the PDC law
u = −Σ_s ŵ_s K_s x gives the closed loop ẋ = Σ_r Σ_s w_r ŵ_s (A_r − B_r K_s) x. The
plant's convex coordinates w_r and the controller's weights ŵ_s (interpolated, then
quantised in the C table) differ, so the design uses conditions that hold whatever
the two weight vectors are (imperfect premise matching, Lam & Narimani 2009): with
X = P⁻¹ > 0 and M_s = K_s X, V = xᵀX⁻¹x decays at least as e^{−2αt} when every
H_rs = A_r − B_r K_s meets the decay inequality with the one common X,

.. math::

    G_{rs} = A_r X + X A_r^T - B_r M_s - M_s^T B_r^T + 2\\alpha X < 0
    \\qquad (r, s = 1, …, R).

(The Tanaka–Wang relaxation G_rr < 0, G_rs + G_sr ≤ 0 assumes ŵ = w and is not used.)
Optional constraints (Tanaka & Wang 2001, Thm. 3.3 and 3.4): with ‖x(0)‖ ≤ φ,

* input bound |u(t)| ≤ μ:  φ² I ≤ X  and  [X  M_rᵀ; M_r  μ² I] ≥ 0;
* output bound ‖y(t)‖ ≤ λ, y = C x:  φ² I ≤ X  and  [X  X Cᵀ; C X  λ² I] ≥ 0.

The LMIs are monotone in α (G_rs falls with α), so the largest decay rate is bisected.
Without an input or output bound they are homogeneous in (X, M_s), and for the servo's
strict-feedback structure (the varying entry a22 is reached by i, and i by u) they are
feasible for every α: the search then stops at its cap and says so.

Numerics. The problem is modelled with cvxpy and solved by Clarabel (optional extra
``tpgen[lmi]``). States are scaled by a power-of-two diagonal D (``x = D x̃``: exact in
floating point) and time by τ = max(s, α), s the largest scaled vertex norm, so that
every LMI is O(1); the gains are unscaled after. D starts from balancing the vertex
matrices (:func:`state_scaling`) and is refined from the solver's own answer,
D ← D·diag(X̃)^½ rounded to powers of two, so that X̃ stays near the identity however
fast the requested decay (at α = 10⁶ 1/s the servo's i and θ scales differ by 10⁹).
The solver's status is never trusted: every LMI is solved with a margin 2δτ (the
conditions are solved for α(1 + 2ρ) + 2δτ, δ = :data:`DESIGN_MARGIN` = 10⁻⁸ of the
problem's own rate scale and ρ = :data:`REL_MARGIN` = 0.2 % of α, so that no absolute
constant dominates a slow α on fast vertices) and the returned X, M_s are verified by
numpy eigenvalues to hold for α(1 + ρ) + δτ, and the input/output bounds by the norms
they stand for. An answer that fails the check, an inaccurate status or a solver
exception is a *failure*, not infeasibility:
it is retried on the refined scaling, and only Clarabel's certificate of infeasibility
counts as "infeasible". The bisection keeps a verified design at its lower end.

References
----------
H. K. Lam, M. Narimani, "Stability analysis and performance design for fuzzy-model-based
control system under imperfect premise matching", IEEE Trans. Fuzzy Syst. 17(4), 2009,
pp. 949–961.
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

from ..errors import DesignError, InputError

if TYPE_CHECKING:
    import cvxpy                 # the optional extra: only its types

__all__ = ["LMISpec", "LMIDesign", "SolverMissing", "lmi_design", "max_decay_rate",
           "slowest_mode", "all_pairs", "flat_vertices", "state_scaling", "require_solver",
           "run_solver", "pairs", "MARGIN", "DESIGN_MARGIN", "REL_MARGIN"]

MARGIN = 1e-6          # the certificate's verification margin (tpgen.control.certify)
DESIGN_MARGIN = 1e-8   # δ: the design's verification margin, in units of τ
REL_MARGIN = 2e-3      # ρ: and a fraction of α (the certificate then proves α)
_SOLVER_FAILED = "the solver failed (an exception or non-finite values)"
_RETRIES = 6           # solves per decay rate: the first scaling, then refined ones
_MAX_BOOST = 1e4       # the widest solve margin of a retry: 2δτ·10⁴ (still ≪ τ)
AUTO_FRACTION = 0.5    # decay rate 0: this fraction of the largest reachable, if lower
_SOLVER_OPTS = {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10,
                "max_iter": 200}
_BOUND_SLACK = 1e-3    # μ and λ are solved for (1 − slack)·bound, φ for (1 + slack)·φ


@dataclass(frozen=True)
class LMISpec:
    """What the LMI design must guarantee.

    Attributes
    ----------
    decay_rate : float
        α ≥ 0 [1/s]: V(x(t)) ≤ e^{−2αt} V(x(0)).
    input_bound : float or None
        μ [input units]: |u(t)| ≤ μ for every ‖x(0)‖ ≤ ``initial_radius``.
    initial_radius : float or None
        φ: the ball of initial states the bounds hold for (needed by either bound).
    output_matrix : ndarray (p, k) or None
        C of the bounded output y = C x.
    output_bound : float or None
        λ: ‖y(t)‖ ≤ λ for every ‖x(0)‖ ≤ φ.
    """

    decay_rate: float = 0.0
    input_bound: float | None = None
    initial_radius: float | None = None
    output_matrix: np.ndarray | None = None
    output_bound: float | None = None

    def bounded(self) -> bool:
        return self.input_bound is not None or self.output_bound is not None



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
        The smallest verified margin of each condition group: ``decay_vertex`` (r = s),
        ``decay_pairs`` (r ≠ s) in 1/s (the conditions hold for α + margin; at least
        ρα + δτ), and ``initial_ball``, ``input_bound``, ``output_bound`` as fractions
        of the bound.
    scaling : ndarray (k,)
        The state scaling D used by the solver.
    time_scale : float
        τ = max(s, α) of the solve.
    info : dict
        ``decay_rate_rule``: how α was chosen ("requested", or the rule of decay rate
        0); ``conditions``; ``vertices``.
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
    """Solve with Clarabel at tight tolerances; False on a solver failure of any kind.

    A failure is a ``SolverError``, any exception raised inside ``prob.solve`` (Clarabel's
    Rust ``PanicException`` derives from ``BaseException``: it is caught too; only
    ``KeyboardInterrupt``, ``SystemExit`` and ``MemoryError`` pass) or a solution with
    non-finite values. Its warnings ("solution may be inaccurate") are silenced: the
    caller verifies every answer.
    """
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            prob.solve(solver="CLARABEL", **_SOLVER_OPTS)
    except (KeyboardInterrupt, SystemExit, MemoryError):
        raise
    except BaseException:            # noqa: BLE001 - SolverError, PanicException, …
        return False
    for v in prob.variables():
        if v.value is not None and not np.all(np.isfinite(v.value)):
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


def pairs(R: int) -> list[tuple[int, int]]:
    """The index pairs of the Tanaka–Wang relaxed PDC conditions: (r, r), then r < s.
    (The design uses every pair (r, s), :func:`all_pairs`; the relaxation assumes the
    plant's and the controller's weights are equal.)"""
    return [(r, r) for r in range(R)] + [(r, q) for r in range(R) for q in range(r + 1, R)]


def all_pairs(R: int) -> list[tuple[int, int]]:
    """Every (r, s): the conditions valid under imperfect premise matching."""
    return [(r, q) for r in range(R) for q in range(R)]


@dataclass
class _Attempt:
    """One solve at one decay rate: its verdict ("feasible", "infeasible": Clarabel's
    certificate, or "failed": anything else), the scaling D and time scale τ it used,
    the design when feasible and the scaling its X̃ suggests (D·diag(X̃)^½)."""

    verdict: str
    why: str
    d: np.ndarray
    tau: float
    result: tuple | None = None
    refined: np.ndarray | None = None


def _scaled(A, B, d, alpha):
    """D⁻¹ A_r D / τ, D⁻¹ B_r e / τ, τ = max(largest ‖D⁻¹ A_r D‖₂, α) and the input
    scale e (u = e ũ, a power of two making the largest ‖D⁻¹ B_r e‖ about τ)."""
    Di = 1.0 / d
    At = Di[None, :, None] * A * d[None, None, :]
    s = max(float(np.max(np.linalg.norm(At, 2, axis=(1, 2)))), 1e-12)
    tau = max(s, alpha)
    Bd = Di[None, :, None] * B
    nb = float(np.max(np.linalg.norm(Bd, 2, axis=(1, 2))))
    e = float(np.exp2(np.round(np.log2(tau / nb)))) if nb > 0 else 1.0
    return At / tau, Bd * e / tau, tau, e


def _build(cp, At, Bt, d, e, spec: LMISpec, alpha_n: float, boost: float = 1.0):
    """The cvxpy problem of every G_rs < 0 at α_n + 2δ·boost, the bounds, least gain."""
    R, k, _ = At.shape
    m = Bt.shape[2]
    X = cp.Variable((k, k), symmetric=True)
    M = [cp.Variable((m, k)) for _ in range(R)]
    kappa = cp.Variable(nonneg=True)
    rate = 2 * (alpha_n * (1 + 2 * REL_MARGIN) + 2 * DESIGN_MARGIN * boost)
    cons = [sym(X @ At[r].T + At[r] @ X - Bt[r] @ M[q] - M[q].T @ Bt[r].T) + rate * X << 0
            for r, q in all_pairs(R)]
    if spec.bounded():
        phi = spec.initial_radius * (1 + _BOUND_SLACK)
        cons.append(X >> np.diag(phi ** 2 / d ** 2))
        if spec.input_bound is not None:
            mu2 = (spec.input_bound * (1 - _BOUND_SLACK) / e) ** 2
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
    return cp.Problem(cp.Minimize(kappa), cons), X, M


def _verify(At, Bt, d, e, spec: LMISpec, Xt, Mt, alpha_n) -> tuple[dict, str | None]:
    """Check X̃, M̃ against every LMI with numpy; returns (margins, failure or None).
    The decay margins are in units of τ: the conditions hold for α_n + margin."""
    R = At.shape[0]
    margins: dict = {}
    if np.min(np.linalg.eigvalsh(Xt)) <= 0:
        return margins, "X is not positive definite"
    worst = {True: -math.inf, False: -math.inf}              # r == s, r != s
    for r, q in all_pairs(R):
        G = (Xt @ At[r].T + At[r] @ Xt - Bt[r] @ Mt[q] - Mt[q].T @ Bt[r].T
             + 2 * alpha_n * (1 + REL_MARGIN) * Xt)
        worst[r == q] = max(worst[r == q], gen_max_eig(G, Xt) / 2)
    margins["decay_vertex"] = -worst[True]
    if R > 1:
        margins["decay_pairs"] = -worst[False]
    w = max(worst.values()) if R > 1 else worst[True]
    if w > -DESIGN_MARGIN:
        return margins, (f"decay-rate conditions hold only with margin {-w:.3g} < "
                         f"{DESIGN_MARGIN:g}")
    if spec.bounded():
        X = Xt * d[:, None] * d[None, :]
        ratio = spec.initial_radius ** 2 / float(np.min(np.linalg.eigvalsh(X)))
        margins["initial_ball"] = 1 - ratio
        if ratio > 1 - _BOUND_SLACK / 2:
            return margins, "the ellipsoid x'X^-1 x <= 1 does not contain the initial ball"
        L = np.linalg.cholesky(Xt)
        if spec.input_bound is not None:
            peak = e * max(float(np.linalg.norm(M @ np.linalg.inv(L).T, 2)) for M in Mt)
            margins["input_bound"] = 1 - peak / spec.input_bound
            if peak > spec.input_bound * (1 - _BOUND_SLACK / 2):
                return margins, f"the input bound is met only up to {peak:.6g}"
        if spec.output_bound is not None:
            Ct = np.asarray(spec.output_matrix, dtype=float) * d[None, :]
            peak = float(np.linalg.norm(Ct @ L, 2))
            margins["output_bound"] = 1 - peak / spec.output_bound
            if peak > spec.output_bound * (1 - _BOUND_SLACK / 2):
                return margins, f"the output bound is met only up to {peak:.6g}"
    return margins, None


def _refine(d: np.ndarray, Xt: np.ndarray, homogeneous: bool) -> np.ndarray | None:
    """D·diag(X̃)^½ in powers of two (largest entry 1 for homogeneous LMIs: no bound),
    or None if X̃ gives none."""
    x = np.diag(Xt)
    if not (np.all(np.isfinite(x)) and np.all(x > 0)):
        return None
    e = np.round(np.log2(d * np.sqrt(x)))
    return np.exp2(e - e.max() if homogeneous else e)


def _attempt(cp, A, B, spec: LMISpec, alpha: float, d: np.ndarray,
             boost: float = 1.0) -> _Attempt:
    """Solve (margin 2ρα + 2δτ·boost) and verify (at α(1 + ρ) + δτ) at decay rate α [1/s]
    on the scaling D."""
    At, Bt, tau, e = _scaled(A, B, d, alpha)
    prob, X, M = _build(cp, At, Bt, d, e, spec, alpha / tau, boost)
    if not run_solver(cp, prob):
        return _Attempt("failed", _SOLVER_FAILED, d, tau)
    if X.value is None or any(m.value is None for m in M):
        verdict = "infeasible" if prob.status == "infeasible" else "failed"
        return _Attempt(verdict, f"solver status {prob.status}", d, tau)
    Xt = np.asarray(X.value, dtype=float)
    Xt = (Xt + Xt.T) / 2
    Mt = [np.asarray(m.value, dtype=float) for m in M]
    refined = _refine(d, Xt, not spec.bounded())
    margins, fail = _verify(At, Bt, d, e, spec, Xt, Mt, alpha / tau)
    if fail is not None:
        return _Attempt("failed", f"{fail} (solver status {prob.status})", d, tau,
                        refined=refined)
    Xi = np.linalg.inv(Xt)
    gains = np.stack([e * (m @ Xi) / d[None, :] for m in Mt])   # K = e K̃ D⁻¹
    for key in ("decay_vertex", "decay_pairs"):                # units of τ → 1/s
        if key in margins:
            margins[key] *= tau
    return _Attempt("feasible", "", d, tau, result=(gains, Xt * d[:, None] * d[None, :],
                                                    margins), refined=refined)


def _solve(cp, A, B, spec: LMISpec, alpha: float, scalings) -> _Attempt:
    """Up to :data:`_RETRIES` attempts at α: the given scalings in turn; after a failed
    answer its refined scaling, or (the same scaling) a solve margin 100 times wider
    (the check stays at α + δτ), or after a solver exception the same solve once more.
    "infeasible" only when every attempt got Clarabel's certificate of infeasibility at
    the plain margin; a failure is never taken for infeasibility."""
    queue = [(np.asarray(s, dtype=float), 1.0) for s in scalings if s is not None]
    tried: list = []
    last, again = None, True
    for _ in range(_RETRIES):
        while queue and any(np.array_equal(queue[0][0], t[0]) and queue[0][1] == t[1]
                            for t in tried):
            queue.pop(0)
        if not queue:
            break
        d, boost = queue.pop(0)
        tried.append((d, boost))
        at = _attempt(cp, A, B, spec, alpha, d, boost)
        if at.verdict == "feasible":
            return at
        if at.verdict == "infeasible" and boost > 1:
            at.verdict = "failed"                     # not a proof for the plain margin
        if at.why == _SOLVER_FAILED and again:          # an exception: the same once more
            tried.pop()
            queue.insert(0, (d, boost))
            again = False
        elif at.verdict == "failed":                    # the refined scaling, or wider
            nd = d if at.refined is None else at.refined
            if any(np.array_equal(nd, t[0]) and t[1] == boost for t in tried):
                boost *= 100
            if boost <= _MAX_BOOST:
                queue.insert(0, (nd, boost))
        if last is None or last.verdict == "infeasible":
            last = at
    return last


@dataclass
class _Search:
    """A bisection's bracket: ``lo`` verified (``best`` its design), ``hi`` not (``kind``
    "infeasible": Clarabel's certificate, "failed": unverified, "cap": not searched)."""

    lo: float
    best: _Attempt
    hi: float
    kind: str

    @property
    def capped(self) -> bool:
        return self.kind == "cap"


def _next_scaling(best: _Attempt, d0: np.ndarray) -> list:
    """The scalings to try next to a verified design: its refined one, its own, D₀."""
    return [best.refined, best.d, d0]


def _search(cp, A, B, spec: LMISpec, at0: _Attempt, d0: np.ndarray, cap: float,
            rel_tol: float = 1e-3) -> _Search:
    """Bisect for the largest verified α ≤ ``cap``, from a design ``at0`` verified at 0.

    The upper end grows tenfold from 10⁻³ s while verified (each solve starting from
    the scaling the last verified design suggests), then the bracket halves until
    hi − lo ≤ rel_tol·hi. Monotonicity (G_rs falls with α) makes every α < lo feasible.
    """
    lo, best = 0.0, at0
    a = min(1e-3 * at0.tau, cap)
    while True:
        at = _solve(cp, A, B, spec, a, _next_scaling(best, d0))
        if at.verdict != "feasible":
            hi, kind = a, at.verdict
            break
        lo, best = a, at
        if a >= cap:
            return _Search(lo, best, cap, "cap")
        a = min(10 * a, cap)
    while hi - lo > rel_tol * hi:
        mid = 0.5 * (lo + hi)
        at = _solve(cp, A, B, spec, mid, _next_scaling(best, d0))
        if at.verdict == "feasible":
            lo, best = mid, at
        else:
            hi, kind = mid, at.verdict
    return _Search(lo, best, hi, kind)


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


def slowest_mode(A: ArrayLike) -> float | None:
    """The smallest |λ| over the vertices' non-zero open-loop eigenvalues [1/s] (an
    eigenvalue below 10⁻⁹ of the largest is an integrator, left out); None if none."""
    lam = np.abs(np.linalg.eigvals(np.asarray(A, dtype=float))).ravel()
    big = float(lam.max()) if lam.size else 0.0
    lam = lam[lam > 1e-9 * big]
    return float(lam.min()) if lam.size and big > 0 else None


def _auto(cp, A, B, spec: LMISpec, at0: _Attempt, d0) -> tuple[float, _Attempt, str]:
    """Decay rate 0 (the default): α = min(ω₀, ½ α_max), ω₀ = :func:`slowest_mode`.

    The closed loop is then at least as fast as the motor's slowest open-loop mode,
    unless an input or output bound holds the reachable rate α_max below 2 ω₀.
    """
    w0 = slowest_mode(A)
    if w0 is None:
        w0 = at0.tau                     # pure integrators: the matrices' own rate scale
    sr = _search(cp, A, B, spec, at0, d0, cap=w0 / AUTO_FRACTION, rel_tol=1e-2)
    alpha = w0 if sr.capped else AUTO_FRACTION * sr.lo
    rule = (f"decay rate 0: the slowest open-loop mode {w0:.4g} 1/s" if sr.capped else
            f"decay rate 0: {AUTO_FRACTION:g} x the largest reachable {sr.lo:.4g} 1/s "
            f"(below 2 x the slowest open-loop mode {w0:.4g} 1/s)")
    if alpha <= 0:
        return 0.0, at0, "decay rate 0: no positive decay rate is reachable"
    at = _solve(cp, A, B, spec, alpha, _next_scaling(sr.best, d0))
    if at.verdict != "feasible":                     # a verified design at or above α
        return sr.lo, sr.best, rule + f"; {alpha:.4g} 1/s failed, {sr.lo:.4g} 1/s kept"
    return alpha, at, rule


def lmi_design(vertices: ArrayLike, spec: LMISpec) -> LMIDesign:
    """Verified PDC gains K_r for the TP model's vertices (see the module docstring).

    Parameters
    ----------
    vertices : ndarray (I_1, …, I_N, k, k + m)
        The TP model's vertex systems [A_r B_r].
    spec : LMISpec
        ``decay_rate`` 0 (the config's default) lets the design choose α (Notes).

    Returns
    -------
    LMIDesign
        Gains in flat vertex order; reshape to the vertex grid for a TPController.
        ``decay_rate`` is the α designed for; ``info["decay_rate_rule"]`` says how it
        was chosen.

    Raises
    ------
    DesignError
        The conditions are infeasible or no solver answer passes verification: key
        ``control.decay_rate``, ``control.input_bound``, ``control.output_bound``, or
        ``control.method`` when the solver fails even at α = 0.
    SolverMissing
        cvxpy or Clarabel is not installed.

    Notes
    -----
    Among the feasible designs the solver returns the one with the least bound κ on
    the scaled gains ‖M̃_r‖ ≤ κ (with X̃ ≥ I, ‖K̃_r‖ ≤ κ): the gentlest controller that
    meets the guarantees. At α = 0 that is a loop barely faster than the plant's
    integrator (a pole near −0.007 1/s on the preset), so decay rate 0 chooses

    .. math:: \\alpha = \\min(\\omega_0, \\tfrac12\\,\\alpha_{max}),

    ω₀ the smallest modulus of a non-zero open-loop eigenvalue of the vertices (the
    motor's slowest mode) and α_max the largest reachable rate (searched only up to 2ω₀).
    """
    cp = require_solver()
    A, B = flat_vertices(vertices)
    _check(A, B, spec)
    d0, _ = state_scaling(A)
    alpha, rule = spec.decay_rate, "requested"
    at = _solve(cp, A, B, spec, alpha, [d0])
    if alpha == 0:
        if at.verdict != "feasible":
            raise DesignError(*_infeasible(spec, at, None))
        alpha, at, rule = _auto(cp, A, B, spec, at, d0)
    elif at.verdict != "feasible":
        at0 = _solve(cp, A, B, spec, 0.0, [d0])
        if at0.verdict != "feasible":
            raise DesignError(*_infeasible(spec, at0, None))
        sr = _search(cp, A, B, spec, at0, d0, cap=alpha)
        if not sr.capped:
            raise DesignError(*_infeasible(spec, at, sr))
        at = sr.best
    gains, X, margins = at.result
    return LMIDesign(gains=gains, X=X, decay_rate=float(alpha), margins=margins,
                     scaling=at.d, time_scale=at.tau,
                     info={"vertices": A.shape[0], "decay_rate_rule": rule,
                           "conditions": "every pair (r, s), common P"})


def _infeasible(spec: LMISpec, at: _Attempt, sr: _Search | None) -> tuple[str, str]:
    """The key and one-line message of a failed design: a decay rate beyond reach (with
    the largest one verified), bounds too tight even for α = 0, or a solver failure."""
    head = (f"LMI design infeasible for decay rate {spec.decay_rate:g} 1/s"
            f"{_bounds_text(spec)}")
    if sr is not None:
        beyond = ("the solver proves a larger one infeasible" if sr.kind == "infeasible"
                  else f"beyond it no solver answer passes verification ({at.why})")
        return "control.decay_rate", (f"{head}: beyond reach, the largest decay rate "
                                      f"these conditions reach is {sr.lo:.4g} 1/s "
                                      f"({beyond})")
    if at.verdict == "infeasible" and spec.bounded():
        key = "control.input_bound" if spec.input_bound is not None else \
            "control.output_bound"
        return key, f"{head}: the bounds cannot be met even with decay rate 0 ({at.why})"
    if at.verdict == "infeasible":
        return "control.decay_rate", f"{head}: infeasible even with decay rate 0"
    return "control.method", (f"LMI design failed{_bounds_text(spec)}: no solver "
                              f"answer passes verification even at decay rate 0 "
                              f"({at.why})")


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

    Bisection on α (the conditions are monotone in α); the lower end is always a
    verified design, a solver failure is never taken for infeasibility (module
    docstring). Returns ``(alpha, capped)``: ``alpha`` None when even α = 0 has no
    verified design; ``capped`` True when the search stopped at ``cap`` (default
    10³ × the time scale s) still feasible: no input or output bound limits the gains.
    """
    cp = require_solver()
    A, B = flat_vertices(vertices)
    _check(A, B, dataclasses.replace(spec, decay_rate=0.0))
    d0, s = state_scaling(A)
    at0 = _solve(cp, A, B, spec, 0.0, [d0])
    if at0.verdict != "feasible":
        return None, False
    sr = _search(cp, A, B, spec, at0, d0, cap=1e3 * s if cap is None else cap,
                 rel_tol=rel_tol)
    return sr.lo, sr.capped
