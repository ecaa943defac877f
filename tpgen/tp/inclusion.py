"""TP transform stage: does the polytope of a TP model contain the LPV system it models?

A TP model says S(p) ≈ Σ_r w_r(p) S_r with convex weights. Everything proved on the
vertices (a common Lyapunov function, a decay rate) holds for the *system* only where
S(p) itself lies in the convex hull conv{S_r}: then some convex coordinates λ(p) exist
with S(p) = Σ_r λ_r(p) S_r exactly, whatever the TP weights are. Between grid points,
and at an extremum the grid misses (the servo's ω = 0 on an even uniform grid), S(p) can
leave the hull; :func:`polytope_inclusion` measures by how much.

The test is exact, not an LP per point: the vertices span an affine subspace of
dimension d (SVD of the centred vertices); a point's distance from that subspace is its
*orthogonal excess*; inside it, conv{S_r} is an interval (d = 1) or a polytope whose
facets qhull gives (d ≥ 2), and the largest signed distance beyond a facet plane is the
*in-plane excess*; for the :data:`EXACT_WORST` points furthest out it is replaced by
the exact distance (a non-negative least-squares problem over the convex coordinates).
The excess of a point is the root sum of squares of the two, in the units of S's
entries (the Frobenius norm of the matrix difference): 0 inside the hull, the exact
distance for d ≤ 1 and for the worst points, a lower bound for the rest.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
from numpy.typing import ArrayLike
from scipy.optimize import minimize_scalar, nnls
from scipy.spatial import ConvexHull

__all__ = ["Inclusion", "polytope_inclusion", "hull_excess", "inclusion_points"]

#: A point is inside when its excess is at most this fraction of the hull's size
#: (the largest of its diameter and the norm of its centroid): rounding, not geometry.
REL_TOL = 1e-9
#: Dense points per parameter for a 1-parameter model; random points for N parameters.
DENSE_1D = 20001
RANDOM_ND = 100_000
#: Points outside (d ≥ 2) whose exact distance replaces the facet bound, largest first.
EXACT_WORST = 64


@dataclass
class Inclusion:
    """Whether S(p) lies in the hull of the vertices over the checked points.

    Attributes
    ----------
    holds : bool
        Every checked point is inside (excess ≤ :data:`REL_TOL` × the hull's size).
    worst_point : list of float
        The parameters of the largest excess.
    worst_excess : float
        Its excess, in the units of S's entries (0.0 when every point is inside; inf
        where S is not finite).
    worst_excess_rel : float
        worst_excess over the hull's size.
    points : int
        Points checked.
    dimension : int
        Dimension of the vertices' affine span.

    Examples
    --------
    >>> import numpy as np
    >>> S = lambda P: np.asarray(P)[:, :, None] ** 2          # S(p) = [[p^2]]
    >>> r = polytope_inclusion(S, np.array([[[0.0]], [[1.0]]]), [(-2.0, 1.0)])
    >>> r.holds, r.worst_point, r.worst_excess, r.dimension
    (False, [-2.0], 3.0, 1)
    """

    holds: bool
    worst_point: list
    worst_excess: float
    worst_excess_rel: float
    points: int
    dimension: int

    def to_dict(self) -> dict:
        """The result as a JSON-serialisable dict of its attributes; an infinite excess
        (S not finite at the worst point: the exact sign's p(0) = −∞) is null.

        Returns
        -------
        dict

        Examples
        --------
        >>> r = Inclusion(holds=False, worst_point=[0.0], worst_excess=float("inf"),
        ...               worst_excess_rel=float("inf"), points=3, dimension=1)
        >>> r.to_dict()["worst_excess"] is None
        True
        """
        def num(v):
            return v if math.isfinite(v) else None
        return {"holds": self.holds, "worst_point": list(self.worst_point),
                "worst_excess": num(self.worst_excess),
                "worst_excess_rel": num(self.worst_excess_rel), "points": self.points,
                "dimension": self.dimension}


def hull_excess(vertices: ArrayLike, X: ArrayLike) -> tuple[np.ndarray, float, int]:
    """Excess of each point of X beyond conv{vertices} (see the module docstring).

    Parameters
    ----------
    vertices : array_like, shape (R, ...)
        The vertex systems (any trailing shape; flattened).
    X : array_like, shape (M, ...)
        The points, of the vertices' trailing shape.

    Returns
    -------
    excess : ndarray (M,)
        ≥ 0; 0 inside the hull.
    size : float
        The hull's size: the largest of its diameter, the norm of its centroid and
        1e-300.
    dimension : int
        The dimension d of the vertices' affine span.

    Examples
    --------
    >>> import numpy as np
    >>> V = np.array([[0.0, 0.0], [2.0, 0.0]])          # a segment of the x axis
    >>> hull_excess(V, np.array([[1.0, 0.0], [3.0, 0.0], [1.0, 0.5]]))[0]
    array([0. , 1. , 0.5])
    """
    V = np.asarray(vertices, dtype=float).reshape(np.shape(vertices)[0], -1)
    X = np.asarray(X, dtype=float).reshape(np.shape(X)[0], -1)
    c = V.mean(axis=0)
    Vc, Xc = V - c, X - c
    diam = max((float(np.linalg.norm(a - b)) for a in V for b in V), default=0.0)
    size = max(diam, float(np.linalg.norm(c)), 1e-300)
    if V.shape[0] == 1 or diam == 0.0:
        return np.linalg.norm(Xc, axis=1), size, 0
    _, s, Vt = np.linalg.svd(Vc, full_matrices=False)
    d = int(np.sum(s > 1e-12 * s[0]))
    U = Vt[:d]                                   # orthonormal basis of the span (d, q)
    Y = Xc @ U.T                                  # in-plane coordinates (M, d)
    ortho = np.linalg.norm(Xc - Y @ U, axis=1)
    Yv = Vc @ U.T
    if d == 1:
        lo, hi = float(Yv.min()), float(Yv.max())
        inplane = np.maximum(np.maximum(lo - Y[:, 0], Y[:, 0] - hi), 0.0)
    else:
        hull = ConvexHull(Yv)
        eq = hull.equations                      # unit normal · y + offset ≤ 0 inside
        inplane = np.maximum((Y @ eq[:, :-1].T + eq[:, -1]).max(axis=1), 0.0)
        out = np.argsort(inplane)[::-1][:EXACT_WORST]
        out = out[inplane[out] > 0.0]
        for i in out:                            # the exact distance of the worst ones
            inplane[i] = _distance(Yv, Y[i], size)
    return np.hypot(ortho, inplane), size, d


def _distance(Yv: np.ndarray, y: np.ndarray, size: float) -> float:
    """Distance of y from conv{rows of Yv}: min ‖Yvᵀλ − y‖ over λ ≥ 0, Σλ = 1, by NNLS
    with the sum as a row weighted 10⁶ over the hull's size."""
    rho = 1e6 * max(size, 1.0)
    M = np.vstack([Yv.T, np.full(Yv.shape[0], rho)])
    lam, _ = nnls(M, np.concatenate([y, [rho]]))
    return float(np.linalg.norm(Yv.T @ (lam / lam.sum()) - y))


def _extrema_1d(S: Callable, a: float, b: float, grid: np.ndarray) -> list[float]:
    """The local extrema of every entry of S over [a, b], located by a bounded scalar
    search between the neighbours of each sampled extremum (and the ends)."""
    vals = np.asarray(S(grid[:, None]), dtype=float).reshape(grid.size, -1)
    found = [a, b]
    for j in range(vals.shape[1]):
        f = vals[:, j]
        if np.ptp(f) == 0.0:
            continue
        df = np.diff(f)
        turn = np.nonzero(np.sign(df[:-1]) * np.sign(df[1:]) < 0)[0] + 1
        for i in turn:
            lo, hi = grid[max(i - 1, 0)], grid[min(i + 1, grid.size - 1)]
            sgn = 1.0 if df[i - 1] < 0 else -1.0         # a minimum: minimise f
            res = minimize_scalar(lambda t: sgn * float(np.asarray(
                S(np.array([[t]]))).reshape(-1)[j]), bounds=(lo, hi), method="bounded",
                options={"xatol": 1e-12 * max(1.0, abs(hi - lo))})
            found.append(float(res.x))
    return found


def inclusion_points(S: Callable, domain: Sequence[tuple[float, float]], *,
                     extra: Sequence[Sequence[float]] = (), seed: int = 0) -> np.ndarray:
    """The points :func:`polytope_inclusion` checks.

    One parameter: :data:`DENSE_1D` uniform points first, then the located extrema of
    every entry (and the ends), and 0 when it is inside the domain. N parameters: the
    2^N corners, the centre, :data:`RANDOM_ND` seeded uniform points, then per parameter
    a dense line of 2001 points through the centre with its located extrema.
    ``extra`` points (the model's own grid, the equilibrium) are added last.

    Parameters
    ----------
    S : callable
        Vectorised LPV system: ``S(P)`` with P (M, N) gives (M, rows, cols).
    domain : sequence of (a, b)
    extra : array_like (K, N), optional
    seed : int
        For the random points of an N-parameter domain.

    Returns
    -------
    ndarray, shape (M, N)

    Examples
    --------
    >>> import numpy as np
    >>> S = lambda P: np.asarray(P)[:, :, None] ** 2          # S(p) = [[p^2]]
    >>> P = inclusion_points(S, [(-1.0, 2.0)], extra=[[0.5]])
    >>> P.shape                         # 20001 + the ends, the minimum, 0, the extra
    (20006, 1)
    >>> P[DENSE_1D:, 0].round(6) + 0.0
    array([-1. ,  2. ,  0. ,  0. ,  0.5])
    """
    dom = [(float(lo), float(hi)) for lo, hi in domain]
    N = len(dom)
    if N == 1:
        a, b = dom[0]
        g = np.linspace(a, b, DENSE_1D)
        pts = list(g) + _extrema_1d(S, a, b, g) + ([0.0] if a < 0.0 < b else [])
        P = np.asarray(pts, dtype=float)[:, None]
    else:
        rng = np.random.default_rng(seed)
        lo = np.array([d[0] for d in dom])
        hi = np.array([d[1] for d in dom])
        centre = (lo + hi) / 2
        corners = np.array(np.meshgrid(*dom, indexing="ij")).reshape(N, -1).T
        rows = [corners, centre[None], lo + (hi - lo) * rng.random((RANDOM_ND, N))]
        for n in range(N):
            line = np.linspace(lo[n], hi[n], 2001)

            def along(t, n=n):
                p = np.repeat(centre[None], np.shape(t)[0], axis=0)
                p[:, n] = np.asarray(t).ravel()
                return S(p)

            ts = np.concatenate([line, _extrema_1d(along, lo[n], hi[n], line)])
            p = np.repeat(centre[None], ts.size, axis=0)
            p[:, n] = ts
            rows.append(p)
        P = np.vstack(rows)
    if len(extra):
        P = np.vstack([P, np.asarray(extra, dtype=float).reshape(-1, N)])
    return P


def polytope_inclusion(S: Callable, vertices: ArrayLike,
                       domain: Sequence[tuple[float, float]], *,
                       extra: Sequence[Sequence[float]] = (), seed: int = 0,
                       points: ArrayLike | None = None) -> Inclusion:
    """Check that S(p) ∈ conv{S_r} over the domain.

    Parameters
    ----------
    S : callable
        Vectorised LPV system: ``S(P)`` with P (M, N) gives (M, rows, cols).
    vertices : array_like, shape (I_1, ..., I_N, rows, cols)
        The TP model's vertex systems.
    domain : sequence of (a, b)
    extra : points (M, N) to check besides :func:`inclusion_points`' own.
    seed : int
        For the random points of an N-parameter domain.
    points : array_like (M, N), optional
        The points to check instead (a caller that computed :func:`inclusion_points`
        already); ``extra`` and ``seed`` are then not used.

    Returns
    -------
    Inclusion

    Notes
    -----
    Inside means excess ≤ :data:`REL_TOL` · size, with the excess and size of
    :func:`hull_excess`. The check is necessary and sufficient on the points it checks;
    between them it relies on the density of the points and on the located extrema.

    Examples
    --------
    >>> import numpy as np
    >>> S = lambda P: np.asarray(P)[:, :, None] ** 2          # S(p) = [[p^2]]
    >>> V = np.array([[[0.0]], [[1.0]]])                      # hull [0, 1]
    >>> polytope_inclusion(S, V, [(-1.0, 1.0)]).holds
    True
    >>> r = polytope_inclusion(S, V, [(-2.0, 1.0)])
    >>> r.holds, r.worst_point, r.worst_excess
    (False, [-2.0], 3.0)
    """
    V = np.asarray(vertices, dtype=float)
    Vf = V.reshape((-1,) + V.shape[-2:])
    P = (inclusion_points(S, domain, extra=extra, seed=seed) if points is None
         else np.asarray(points, dtype=float))
    with np.errstate(all="ignore"):
        X = np.asarray(S(P), dtype=float)
    finite = np.all(np.isfinite(X.reshape(X.shape[0], -1)), axis=1)
    exc, size, d = hull_excess(Vf, np.where(finite[:, None, None], X, 0.0))
    exc = np.where(finite, exc, math.inf)
    j = int(np.argmax(exc))
    worst = float(exc[j])
    holds = bool(worst <= REL_TOL * size)
    return Inclusion(holds=holds, worst_point=[float(v) for v in P[j]],
                     worst_excess=0.0 if holds else worst,
                     worst_excess_rel=0.0 if holds else worst / size,
                     points=int(P.shape[0]), dimension=d)
