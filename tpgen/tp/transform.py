"""TP transform stage: sample an LPV system on a grid, HOSVD, convex hull → TP model.

Implements the TP model transformation (paper section 3, eq. 11):

.. math::

    S(p) \\approx \\sum_{i_1=1}^{I_1}\\cdots\\sum_{i_N=1}^{I_N}
        \\prod_{n=1}^{N} w_{n,i_n}(p_n)\\; S_{i_1 \\ldots i_N}

1. *Sampling.* S is sampled on the hyper-rectangular grid (uniform, both ends
   included). Each matrix element is sampled only over the parameters it depends on:
   the sampled tensor is held element by element, never expanded to the full grid.
2. *HOSVD.* For every parameter mode n the singular values and left singular vectors of
   the mode-n unfolding are computed from a thin factor :math:`F_n` with
   :math:`F_n F_n^T = X_{(n)} X_{(n)}^T`, built from the element samples (exact, not the
   squared-conditioned Gram matrix). Singular values below ``tol`` (relative) are
   dropped, or ``keep`` are kept.
3. *Hull.* The orthonormal bases :math:`U_n` are transformed into convex weighting
   functions :math:`W_n` (:func:`tpgen.tp.hull.hull`); with :math:`U_n = W_n T_n` the
   vertices are :math:`\\mathcal{S} = \\mathcal{C} \\times_1 T_1 \\cdots \\times_N T_N` where
   :math:`\\mathcal{C} = \\mathcal{S}^D \\times_1 U_1^T \\cdots \\times_N U_N^T` is the core.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np
from numpy.typing import ArrayLike

from ..errors import TransformError
from .hull import HULL_KINDS, hull as hull_weights

__all__ = ["TPModel", "transform", "uniform_grid", "refined_grid", "is_uniform",
           "nonzero_count", "system_matrix", "GRID_KINDS", "MAX_GRID_POINTS", "NONZERO_RTOL"]

GRID_KINDS = ("uniform", "refined")

MAX_GRID_POINTS = 100_000          # per mode
NONZERO_RTOL = 1e-12               # a singular value above this times the largest is nonzero
_PROBES = 8                        # probe evaluations per parameter and base point


@dataclass
class TPModel:
    """A TP (polytopic) model: vertex systems and their weighting functions.

    :func:`transform` returns it; :meth:`evaluate` gives the TP approximation
    :math:`S_{TP}(p) = \\sum_{i_1 \\ldots i_N} \\prod_n w_{n,i_n}(p_n)\\,
    S_{i_1 \\ldots i_N}` (eq. 11) with the weights interpolated linearly between the
    grid points.

    Attributes
    ----------
    domain : list of (a, b)
        The parameter box Ω, one interval per mode.
    grid : list of ndarray
        The grid points of every mode.
    singular_values : list of ndarray
        Per mode, the singular values of the mode-n unfolding of the sampled tensor,
        descending (structural zeros included).
    ranks : tuple of int
        Singular values kept per mode.
    hull : str
        The hull kind of the weights (:data:`tpgen.tp.hull.HULL_KINDS`).
    vertices : ndarray, shape (I_1, ..., I_N, rows, cols)
        The vertex systems :math:`S_{i_1 \\ldots i_N}`.
    grid_weights : list of ndarray, shape (points_n, I_n)
        The discretised weighting functions.
    bases : list of ndarray, shape (points_n, ranks_n)
        The HOSVD bases :math:`U_n` (not serialised: :meth:`from_dict` leaves it empty).
    error : dict
        ``{"max", "mean", "points", "seed"}``: spectral norm of S(p) − S_TP(p) at seeded
        uniformly random points of the domain.
    evaluations : int
        Calls of S per point (sampling, probing and the error figure).
    states : int or None
        When S returned state-space systems (python-control ``StateSpace``, or anything
        with ``A, B, C, D``): the number of states n, the vertices being the system
        matrices [[A, B], [C, D]] (n rows of A and B first). None for a matrix S.
    uniform : list of bool
        Per mode, whether its grid is uniform (derived from ``grid``).

    Examples
    --------
    >>> import numpy as np
    >>> m = transform(lambda p: np.array([[p[0] ** 2]]), [(-1.0, 1.0)], 11)
    >>> m.ranks, m.vertices.shape                   # two vertices, [[1]] and [[0]]
    ((1,), (2, 1, 1))
    >>> m.vertices.ravel().round(6) + 0.0
    array([1., 0.])
    >>> print(round(float(m.evaluate([0.55])[0, 0]), 6))     # exact: 0.3025
    0.31
    """

    domain: list
    grid: list
    singular_values: list
    ranks: tuple
    hull: str
    vertices: np.ndarray
    grid_weights: list
    bases: list = field(repr=False)
    error: dict = field(default_factory=dict)
    evaluations: int = 0
    states: int | None = None
    uniform: list = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        # per mode: is the grid uniform (the weights' cell is found by arithmetic) or
        # not (found by bisection); derived from the grid, not serialised
        self.uniform = [is_uniform(g) for g in self.grid]

    def to_dict(self) -> dict:
        """The model as a JSON-serialisable dict: every field but the HOSVD bases
        (floats exact in JSON).

        Returns
        -------
        dict
            ``domain``, ``grid``, ``singular_values``, ``ranks``, ``hull``,
            ``vertex_shape``, ``vertices`` (flattened), ``grid_weights``, ``error``,
            ``evaluations`` and, for state-space vertices, ``states``.

        Examples
        --------
        >>> import json
        >>> import numpy as np
        >>> m = transform(lambda p: np.array([[p[0] ** 2]]), [(-1.0, 1.0)], 11)
        >>> d = json.loads(json.dumps(m.to_dict()))
        >>> d["ranks"], d["vertex_shape"], d["hull"]
        ([1], [2, 1, 1], 'cno')
        """
        return {"domain": [list(map(float, d)) for d in self.domain],
                "grid": [g.tolist() for g in self.grid],
                "singular_values": [np.asarray(s).tolist() for s in self.singular_values],
                "ranks": list(self.ranks), "hull": self.hull,
                "vertex_shape": list(self.vertices.shape),
                "vertices": self.vertices.ravel().tolist(),
                "grid_weights": [W.tolist() for W in self.grid_weights],
                "error": dict(self.error), "evaluations": int(self.evaluations),
                **({} if self.states is None else {"states": int(self.states)})}

    @classmethod
    def from_dict(cls, d: dict) -> "TPModel":
        """The model of :meth:`to_dict` (without the bases: they are not needed to
        evaluate it).

        Parameters
        ----------
        d : dict
            As :meth:`to_dict` writes it.

        Returns
        -------
        TPModel

        Examples
        --------
        >>> import numpy as np
        >>> m = transform(lambda p: np.array([[p[0] ** 2]]), [(-1.0, 1.0)], 11)
        >>> back = TPModel.from_dict(m.to_dict())
        >>> bool(np.array_equal(back.evaluate([0.3]), m.evaluate([0.3]))), back.bases
        (True, [])
        """
        return cls(domain=[tuple(x) for x in d["domain"]],
                   grid=[np.asarray(g, dtype=float) for g in d["grid"]],
                   singular_values=[np.asarray(s, dtype=float) for s in d["singular_values"]],
                   ranks=tuple(d["ranks"]), hull=d["hull"],
                   vertices=np.asarray(d["vertices"], dtype=float).reshape(d["vertex_shape"]),
                   grid_weights=[np.asarray(W, dtype=float) for W in d["grid_weights"]],
                   bases=[], error=dict(d.get("error", {})),
                   evaluations=int(d.get("evaluations", 0)), states=d.get("states"))

    @property
    def n_params(self) -> int:
        """The number N of parameters (modes)."""
        return len(self.domain)

    def weight(self, p: ArrayLike) -> list[np.ndarray]:
        """The weights at one point p: one vector per mode, linear interpolation between
        grid points, clamped at the domain ends.

        Parameters
        ----------
        p : array_like, shape (N,)

        Returns
        -------
        list of ndarray, shape (I_n,)
            Convex: non-negative, summing to 1.

        Raises
        ------
        TransformError
            p has not N elements (key ``p``).

        Examples
        --------
        >>> import numpy as np
        >>> m = transform(lambda p: np.array([[p[0] ** 2]]), [(-1.0, 1.0)], 11)
        >>> m.weight([0.5])[0].round(6)         # of the vertices [[1]] and [[0]]
        array([0.26, 0.74])
        """
        p = _as_point(p, self.n_params)
        return [_interp_rows(g, W, np.array([pn]), u)[0]
                for g, W, pn, u in zip(self.grid, self.grid_weights, p, self.uniform)]

    def weights_batch(self, P: ArrayLike) -> list[np.ndarray]:
        """The weights at many points, as :meth:`weight`.

        Parameters
        ----------
        P : array_like, shape (M, N)

        Returns
        -------
        list of ndarray, shape (M, I_n)

        Examples
        --------
        >>> import numpy as np
        >>> m = transform(lambda p: np.array([[p[0] ** 2]]), [(-1.0, 1.0)], 11)
        >>> m.weights_batch([[0.0], [0.5], [2.0]])[0].round(6)   # 2.0 is clamped to 1
        array([[0.  , 1.  ],
               [0.26, 0.74],
               [1.  , 0.  ]])
        """
        P = np.atleast_2d(np.asarray(P, dtype=float))
        return [_interp_rows(g, W, P[:, n], u)
                for n, (g, W, u) in enumerate(zip(self.grid, self.grid_weights,
                                                  self.uniform))]

    def evaluate(self, p: ArrayLike) -> np.ndarray:
        """The TP approximation at one point.

        Parameters
        ----------
        p : array_like, shape (N,)

        Returns
        -------
        ndarray, shape (rows, cols)

        Notes
        -----
        .. math:: S_{TP}(p) = \\sum_{i_1 \\ldots i_N} \\prod_{n=1}^N w_{n,i_n}(p_n)\\,
                  S_{i_1 \\ldots i_N}  \\quad \\text{(eq. 11)}

        Examples
        --------
        >>> import numpy as np
        >>> def S(p):
        ...     return np.array([[0.0, 1.0], [-1.0 - p[0] ** 2, -p[1]]])
        >>> m = transform(S, [(-1.0, 1.0), (0.0, 2.0)], [21, 11])
        >>> m.evaluate([0.55, 1.0]).round(6) + 0.0     # exact: -1.3025 at (1, 0)
        array([[ 0.   ,  1.   ],
               [-1.305, -1.   ]])
        """
        return self.evaluate_batch(np.asarray(p, dtype=float)[None, :])[0]

    def evaluate_batch(self, P: ArrayLike) -> np.ndarray:
        """The TP approximation at many points, as :meth:`evaluate`.

        Parameters
        ----------
        P : array_like, shape (M, N)

        Returns
        -------
        ndarray, shape (M, rows, cols)

        Examples
        --------
        >>> import numpy as np
        >>> m = transform(lambda p: np.array([[p[0] ** 2]]), [(-1.0, 1.0)], 11)
        >>> m.evaluate_batch([[0.0], [0.5], [1.0]])[:, 0, 0].round(6) + 0.0
        array([0.  , 0.26, 1.  ])
        """
        ws = self.weights_batch(P)
        V = self.vertices
        out = V
        # contract mode by mode: out[m, i2.., r, c]
        out = np.tensordot(ws[0], V, axes=([1], [0]))            # (M, I2, ..., r, c)
        for w in ws[1:]:
            out = np.einsum("mi,mi...->m...", w, out)
        return out


def uniform_grid(a: float, b: float, n: int) -> np.ndarray:
    """``n`` equally spaced points from a to b, both included.

    A point that is zero but for rounding (the middle of a symmetric domain with an odd
    count: ``linspace`` gives ±1e-16) is exactly 0.0, so a model that is singular at 0
    is sampled at 0, not beside it.

    Parameters
    ----------
    a, b : float
        The ends, a < b.
    n : int
        Points, at least 2.

    Returns
    -------
    ndarray, shape (n,)

    Examples
    --------
    >>> import numpy as np
    >>> float(np.linspace(-0.9, 0.9, 7)[3]), float(uniform_grid(-0.9, 0.9, 7)[3])
    (-1.1102230246251565e-16, 0.0)
    """
    g = np.linspace(a, b, n)
    g[np.abs(g) <= 8 * np.finfo(float).eps * max(abs(a), abs(b))] = 0.0
    return g


def is_uniform(g: ArrayLike) -> bool:
    """Whether the points g are equally spaced.

    Parameters
    ----------
    g : array_like, shape (n,)
        Increasing points.

    Returns
    -------
    bool
        Every spacing within 1e-9 (relative) of the mean spacing: a
        :func:`uniform_grid` is, up to rounding. Fewer than 3 points are uniform.

    Examples
    --------
    >>> is_uniform(uniform_grid(0.0, 1.0, 11)), is_uniform([0.0, 1.0, 3.0])
    (True, False)
    """
    g = np.asarray(g, dtype=float)
    if len(g) < 3:
        return True
    d = np.diff(g)
    h = (g[-1] - g[0]) / (len(g) - 1)
    return bool(np.all(np.abs(d - h) <= 1e-9 * abs(h)))


#: Ratio of the widths of successive zones of :func:`refined_grid` (each zone is uniform)
REFINED_ZONE_RATIO = 8.0
#: Share of the points of :func:`refined_grid` spread by zone count (the rest by width)
REFINED_ZONE_SHARE = 0.5


def refined_grid(f: Callable, a: float, b: float, n: int) -> np.ndarray:
    r"""``n`` points from a to b, dense where the scalar function f changes fast, always
    including its extremum; piecewise uniform.

    f is the one ω-dependent entry of the LPV system (the servo's equivalent viscosity
    p(ω)), vectorised. Construction:

    1. *Anchor* z: 0 when a < 0 < b (p is even, its extremum is at 0), else the end
       where :math:`|f - \operatorname{median} f|` is largest on a dense sample.
    2. *Peak half-width* c: the smallest distance from z at which
       :math:`|f(z \pm c) - f_{\text{end}}| \le \tfrac12 |f(z) - f_{\text{end}}|` (on either
       side; the dense sample is geometric around z, from 1e-12 of the width), at most the
       shorter side.
    3. *Zones*: on each side of z, [0, c], [c, 8c], [8c, 64c], … (ratio
       :data:`REFINED_ZONE_RATIO`) up to the end; each zone is uniform. A tail ~ 1/ω
       (Coulomb friction over ω) is then sampled with a relative step that is about the
       same in every zone.
    4. *Counts*: the n − 1 points besides z go to the zones in proportion to
       :math:`\tfrac12\,1/N_{zones} + \tfrac12\,\text{width}/(b - a)` (largest remainder,
       at least one point each: its far end), so z and the ends are points for every n,
       odd or even, and n and n + 1 differ by one point of one zone.

    A symmetric domain with an odd n gives a symmetric grid (the weight table folds).

    Parameters
    ----------
    f : callable
        ``f(w) -> ndarray``, vectorised over a 1-D array of points.
    a, b : float
        The domain, a < b.
    n : int
        Points, at least the number of zones + 1.

    Returns
    -------
    ndarray, shape (n,)
        Strictly increasing, from a to b.

    Raises
    ------
    TransformError
        f is not finite on [a, b] (key ``S``: e.g. the exact sign's p(0) = −∞), or n is
        below the number of zones + 1 (key ``grid``).

    Examples
    --------
    A Lorentzian peak of half-width 0.05 at 0: zones [0, 0.05], [0.05, 0.4], [0.4, 2]
    on each side, two points each besides 0.

    >>> g = refined_grid(lambda w: 1.0 / (1.0 + (w / 0.05) ** 2), -2.0, 2.0, 11)
    >>> g.round(3).tolist()
    [-2.0, -1.2, -0.4, -0.225, -0.05, 0.0, 0.05, 0.225, 0.4, 1.2, 2.0]
    """
    a, b = float(a), float(b)
    with np.errstate(all="ignore"):
        z = _refined_anchor(f, a, b)
        c = _peak_half_width(f, a, b, z)
    edges = _zone_edges(a, b, z, c)
    zones = [(s, i) for s in (0, 1) for i in range(len(edges[s]) - 1)]
    if n < len(zones) + 1:
        raise TransformError("grid", f"the refined grid on [{a:g}, {b:g}] has {len(zones)}"
                             f" zones: it needs at least {len(zones) + 1} points, got {n}")
    cnt = _zone_counts(edges, zones, n, b - a)
    side_offsets = [[], []]
    for (s, i), m in zip(zones, cnt):
        lo, hi = edges[s][i], edges[s][i + 1]
        side_offsets[s].append(np.linspace(lo, hi, m + 1)[1:])
    left = z - np.concatenate(side_offsets[0])[::-1] if side_offsets[0] else np.array([])
    right = z + np.concatenate(side_offsets[1]) if side_offsets[1] else np.array([])
    g = np.concatenate([left, [z], right])
    g[0], g[-1] = a, b
    return g


def _refined_anchor(f: Callable, a: float, b: float) -> float:
    """Step 1 of :func:`refined_grid`: 0 inside the domain, else the end where
    :math:`|f - \\operatorname{median} f|` is largest on 4097 uniform points."""
    if a < 0.0 < b:
        return 0.0
    fd = np.asarray(f(np.linspace(a, b, 4097)), dtype=float)
    if not np.all(np.isfinite(fd)):
        raise TransformError("S", "the refined grid needs a finite function")
    dev = np.abs(fd - np.median(fd))
    return a if dev[0] >= dev[-1] else b


def _peak_half_width(f: Callable, a: float, b: float, z: float) -> float:
    """Step 2 of :func:`refined_grid`: the smallest offset c from z (either side) where
    :math:`|f(z \\pm c) - f_{\\text{end}}|` has fallen to half of
    :math:`|f(z) - f_{\\text{end}}|`, at most the shorter side."""
    width = b - a
    offs = np.unique(np.concatenate([np.geomspace(1e-12 * width, width, 4001),
                                     np.linspace(0.0, width, 4001)]))
    fz = float(np.asarray(f(np.array([z])), dtype=float)[0])
    c = min(L for L in (z - a, b - z) if L > 0)
    for sgn, L in ((-1.0, z - a), (1.0, b - z)):
        if L <= 0:
            continue
        o = offs[offs <= L]
        fo = np.asarray(f(z + sgn * o), dtype=float)
        if not (np.all(np.isfinite(fo)) and math.isfinite(fz)):
            raise TransformError("S", f"is not finite near {z:g}: the refined grid "
                                 "needs a finite function (its extremum is a point)")
        fend = fo[-1]
        half = np.abs(fo - fend) <= 0.5 * abs(fz - fend)
        if abs(fz - fend) > 0 and np.any(half & (o > 0)):
            c = min(c, float(o[np.argmax(half & (o > 0))]))
    return c


def _zone_edges(a: float, b: float, z: float, c: float) -> list[np.ndarray]:
    """Step 3 of :func:`refined_grid`: per side of z (left, right) the zone edges as
    offsets from z, 0, c, 8c, 64c, … up to the side's length (empty side: [0])."""
    edges = []
    for L in (z - a, b - z):
        e = [0.0]
        if L > 0:
            w = c
            while w < L * (1 - 1e-9):
                e.append(w)
                w *= REFINED_ZONE_RATIO
            e.append(L)
        edges.append(np.array(e))
    return edges


def _zone_counts(edges: list[np.ndarray], zones: list[tuple[int, int]], n: int,
                 width: float) -> np.ndarray:
    """Step 4 of :func:`refined_grid`: the points of each zone (its far end included),
    n − 1 in all, shared by count and by width with the largest remainder."""
    share = np.array([REFINED_ZONE_SHARE / len(zones) + (1 - REFINED_ZONE_SHARE)
                      * (edges[s][i + 1] - edges[s][i]) / width for s, i in zones])
    free = n - 1 - len(zones)
    exact = share / share.sum() * free
    cnt = np.floor(exact).astype(int)
    rest = free - int(cnt.sum())
    order = sorted(range(len(zones)), key=lambda j: (-(exact[j] - cnt[j]), j))
    for j in order[:rest]:
        cnt[j] += 1
    return cnt + 1                             # every zone: its far end


def transform(S: Callable, domain: Sequence, grid: Sequence[int] | int, *,
              keep: int | Sequence[int] | None = None, tol: float | None = None,
              hull: str = "cno", vectorized: bool | None = None,
              depends: dict | None = None, error_points: int = 1000,
              seed: int = 0) -> TPModel:
    """TP model transformation of an LPV system matrix function.

    Parameters
    ----------
    S : callable
        ``S(p)`` with p of length N returns a 2-D array, or a state-space system (a
        python-control ``StateSpace``, or any object with ``A, B, C, D``), taken as its
        system matrix [[A, B], [C, D]] (``TPModel.states`` = n; see
        :mod:`tpgen.tp.interop` for the way back). A *vectorised* S (attribute
        ``S.vectorized = True`` or ``vectorized=True``) takes a batch (M, N) and returns
        (M, rows, cols), so sampling is one call. A matrix S without the attribute is
        asked once: if S(P) of 8 seeded points returns the (8, rows, cols) array that S
        gives point by point, bit for bit, it is used as vectorised
        (``S.vectorized = False`` or ``vectorized=False`` keeps it per point).
    domain : sequence of (a, b)
        The closed hypercube Ω = [a₁, b₁] × … × [a_N, b_N].
    grid : sequence of int or of 1-D arrays
        Points per mode (uniform, both ends included), each in [2, 100000]; or, per
        mode, the grid itself (strictly increasing, from a to b: e.g.
        :func:`refined_grid`).
    keep : int or sequence of int, optional
        Singular values kept per mode (exact ranks).
    tol : float, optional
        Drop singular values below ``tol`` × the largest of that mode (default 1e-10).
    hull : {"cno", "snnn", "ino", "rno", "orthonormal"}
    depends : dict, optional
        ``{(row, col): (n, ...)}``: the parameters each element depends on; unlisted
        elements are constant. Default: ``S.depends`` if present, otherwise found by
        probing S at seeded random grid points (an element is taken as independent of
        p_n only when every probe gives a bit-identical value).
    error_points, seed : int
        Random points for the error figure ``TPModel.error``.

    Returns
    -------
    TPModel

    Raises
    ------
    TransformError
        On a bad argument (names it) or when S returns non-finite values.

    Examples
    --------
    >>> import numpy as np
    >>> def S(p):                          # one element varies with p_0, one with p_1
    ...     return np.array([[0.0, 1.0], [-1.0 - p[0] ** 2, -p[1]]])
    >>> m = transform(S, [(-1.0, 1.0), (0.0, 2.0)], [21, 11])
    >>> m.ranks, m.vertices.shape          # 2 x 2 vertex systems
    ((2, 2), (2, 2, 2, 2))
    >>> print(f"{m.error['max']:.4f}")     # max ‖S − S_TP‖ at 1000 random points
    0.0025
    """
    dom, sizes, keeps, tol = _check_args(domain, grid, keep, tol, hull)
    if vectorized is None:
        vectorized = bool(getattr(S, "vectorized", False))
    S, states = (S, None) if vectorized else _matrix_function(S, dom)
    if not vectorized and states is None and not hasattr(S, "vectorized"):
        vectorized = _accepts_batches(S, dom, seed)
    grids = [uniform_grid(a, b, I) if isinstance(I, int) else I
             for (a, b), I in zip(dom, sizes)]
    sizes = [len(g) for g in grids]
    sampler = _Sampler(S, grids, vectorized)
    blocks, shape = _sample(sampler, sizes, depends, seed)
    sv, bases = _hosvd(blocks, sizes, shape, keeps, tol)
    Ws, vertices = _hull_vertices(_core(blocks, bases, sizes, shape), bases, hull)
    model = TPModel(domain=[tuple(d) for d in dom], grid=grids, singular_values=sv,
                    ranks=tuple(b.shape[1] for b in bases), hull=hull, vertices=vertices,
                    grid_weights=Ws, bases=bases, evaluations=sampler.count,
                    states=states)
    model.error = _error(S, model, vectorized, error_points, seed)
    return model


def _check_args(domain: Sequence, grid: Sequence[int] | int,
                keep: int | Sequence[int] | None, tol: float | None,
                hull: str) -> tuple[list, list[int], list[int] | None, float]:
    """The checked domain, points per mode, ranks to keep (None: by ``tol``) and ``tol``
    (default 1e-10); TransformError naming the first bad argument."""
    dom = _check_domain(domain)
    N = len(dom)
    sizes = _check_grid(grid, N, dom)
    keeps = _check_keep(keep, N)
    if keeps is not None and tol is not None:
        raise TransformError("keep", "give either keep or tol, not both")
    if tol is None:
        tol = 1e-10
    if not (isinstance(tol, (int, float)) and 0 < tol < 1):
        raise TransformError("tol", f"must be a number in (0, 1), got {tol!r}")
    if hull not in HULL_KINDS:
        raise TransformError("hull", f"unknown hull {hull!r}; expected one of "
                             f"{', '.join(HULL_KINDS)}")
    return dom, sizes, keeps, tol


def _sample(sampler: _Sampler, sizes: list[int], depends: dict | None,
            seed: int) -> tuple[list, tuple[int, int]]:
    """Step 1, sampling: S at the first grid point (its shape), the parameters each
    element depends on (``depends``, else ``S.depends``, else probed), and the
    element samples grouped by dependency (:func:`_sample_blocks`).

    Returns ``(blocks, shape)``.
    """
    base = tuple(0 for _ in range(len(sizes)))
    S0 = sampler.eval_indices(np.array([base]))[0]
    if S0.ndim != 2:
        raise TransformError("S", f"must return a 2-D array, got shape {S0.shape}")
    shape = S0.shape
    if depends is None:
        depends = getattr(sampler.S, "depends", None)
    deps = (_check_depends(depends, shape, len(sizes)) if depends is not None
            else _probe_depends(sampler, sizes, shape, seed))
    return _sample_blocks(sampler, deps, sizes, shape, S0), shape


def _hosvd(blocks: list, sizes: list[int], shape: tuple[int, int],
           keeps: list[int] | None, tol: float) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Step 2, HOSVD: per mode n the singular values of the mode-n unfolding (padded
    with the structural zeros to its full count) and the kept left singular vectors
    :math:`U_n`, signs fixed.

    Returns ``(singular_values, bases)``.
    """
    sv, bases = [], []
    for n in range(len(sizes)):
        F = _mode_factor(blocks, n, sizes)
        U, s, _ = np.linalg.svd(F, full_matrices=False)
        full_len = min(sizes[n], math.prod(sizes) // sizes[n] * shape[0] * shape[1])
        s_full = np.zeros(full_len)
        s_full[: min(len(s), full_len)] = s[:full_len]
        sv.append(s_full)
        r = _rank(s_full, keeps[n] if keeps else None, tol, n)
        bases.append(_fix_signs(U[:, :r]))
    return sv, bases


def _hull_vertices(core: np.ndarray, bases: list[np.ndarray],
                   hull: str) -> tuple[list[np.ndarray], np.ndarray]:
    """Step 3, hull: the convex weights :math:`W_n` of every basis and, with
    :math:`U_n = W_n T_n`, the vertices :math:`\\mathcal{C} \\times_1 T_1 \\cdots
    \\times_N T_N`.

    Returns ``(weights, vertices)``.
    """
    Ws, vertices = [], core
    for n, U in enumerate(bases):
        W = hull_weights(U, hull)
        T = np.linalg.lstsq(W, U, rcond=None)[0]            # U = W T
        vertices = np.moveaxis(np.tensordot(T, vertices, axes=([1], [n])), 0, n)
        Ws.append(W)
    return Ws, vertices


# -- sampling --------------------------------------------------------------------------

def _is_state_space(v) -> bool:
    return all(hasattr(v, k) for k in ("A", "B", "C", "D"))


def system_matrix(sys: Any) -> np.ndarray:
    """The system matrix [[A, B], [C, D]] of a state-space system.

    Parameters
    ----------
    sys : object
        A python-control ``StateSpace`` or anything with ``A, B, C, D``.

    Returns
    -------
    ndarray, shape (n + outputs, n + inputs)

    Examples
    --------
    >>> from types import SimpleNamespace
    >>> sys = SimpleNamespace(A=[[0.0, 1.0], [-2.0, -3.0]], B=[[0.0], [1.0]],
    ...                       C=[[1.0, 0.0]], D=[[0.0]])
    >>> system_matrix(sys)
    array([[ 0.,  1.,  0.],
           [-2., -3.,  1.],
           [ 1.,  0.,  0.]])
    """
    A, B, C, D = (np.atleast_2d(np.asarray(getattr(sys, k), dtype=float))
                  for k in ("A", "B", "C", "D"))
    return np.block([[A, B], [C, D]])


def _matrix_function(S: Callable, dom: list) -> tuple[Callable, int | None]:
    """S itself when it returns matrices; when it returns state-space systems (probed
    once at the domain's lower corner), the function of their system matrices and the
    number of states. The wrapper keeps S's ``depends`` (indices into the system
    matrix)."""
    try:
        v = S(np.array([a for a, _ in dom]))
    except Exception:                       # noqa: BLE001 - sampling reports it
        return S, None
    if not _is_state_space(v):
        return S, None

    def f(p):
        return system_matrix(S(p))
    if hasattr(S, "depends"):
        f.depends = S.depends
    return f, int(np.atleast_2d(np.asarray(v.A)).shape[0])


def _accepts_batches(S: Callable, dom: list, seed: int, m: int = 8) -> bool:
    """Ask once whether a per-point S also takes a batch: S(P) for ``m`` seeded points
    P (m, N) of the domain must return an array (m, rows, cols) equal, bit for bit, to
    S at each point. Any exception, another shape or another value means no (S is then
    called per point, as declared). ``S.vectorized = False`` skips the question."""
    rng = np.random.default_rng(seed)
    lo = np.array([a for a, _ in dom])
    hi = np.array([b for _, b in dom])
    P = lo + (hi - lo) * rng.random((m, len(dom)))
    try:
        with np.errstate(all="ignore"):
            batch = np.asarray(S(P), dtype=float)
            if batch.ndim != 3 or batch.shape[0] != m:
                return False
            each = np.stack([np.asarray(S(p), dtype=float) for p in P])
    except Exception:                       # noqa: BLE001 - a per-point S
        return False
    return batch.shape == each.shape and bool(np.array_equal(batch, each, equal_nan=True))


class _Sampler:
    """Evaluates S at grid indices, counting evaluations, checking finiteness."""

    def __init__(self, S, grids, vectorized):
        self.S, self.grids, self.vectorized, self.count = S, grids, vectorized, 0

    def eval_points(self, P: np.ndarray) -> np.ndarray:
        self.count += len(P)
        if self.vectorized:
            out = np.asarray(self.S(P), dtype=float)
            if out.ndim != 3 or out.shape[0] != len(P):
                raise TransformError("S", f"vectorised S must return (M, rows, cols) for "
                                     f"M = {len(P)} points, got shape {out.shape}")
        else:
            out = self._pointwise(P)
        if not np.all(np.isfinite(out)):
            bad = P[np.unique(np.nonzero(~np.isfinite(out))[0])[0]]
            raise TransformError("S", f"returned a non-finite value at p = {bad.tolist()}")
        return out

    def eval_indices(self, idx: np.ndarray) -> np.ndarray:
        P = np.column_stack([g[idx[:, n]] for n, g in enumerate(self.grids)])
        return self.eval_points(P)

    def _pointwise(self, P: np.ndarray) -> np.ndarray:
        """S at each row of P, written into one preallocated array (no per-point array
        conversion or stacking: the per-point cost is S's own)."""
        S = self.S
        first = np.asarray(S(P[0]), dtype=float)
        if first.ndim != 2:
            raise TransformError("S", f"must return a 2-D array, got shape {first.shape}")
        out = np.empty((len(P),) + first.shape)
        out[0] = first
        try:
            for i in range(1, len(P)):
                out[i] = S(P[i])
        except ValueError as exc:            # a result of another shape
            raise TransformError("S", f"returned an array of another shape than "
                                 f"{first.shape} at p = {P[i].tolist()}: {exc}") from None
        return out


def _probe_depends(sampler, sizes, shape, seed) -> dict:
    """Find which parameters each element depends on by varying one at a time."""
    rng = np.random.default_rng(seed)
    N = len(sizes)
    deps: dict = {}
    for _ in range(2):                                   # two random base points
        base = np.array([rng.integers(I) for I in sizes])
        for n in range(N):
            vals = np.unique(np.concatenate([[0, sizes[n] - 1],
                                             rng.integers(sizes[n], size=_PROBES)]))
            idx = np.tile(base, (len(vals), 1))
            idx[:, n] = vals
            out = sampler.eval_indices(idx)
            varies = np.any(out != out[:1], axis=0)
            for r, c in zip(*np.nonzero(varies)):
                deps.setdefault((int(r), int(c)), set()).add(n)
    return {k: tuple(sorted(v)) for k, v in deps.items()}


def _sample_blocks(sampler, deps, sizes, shape, S0):
    """Samples grouped by dependency set: list of (params, elements, values).

    ``values`` has shape (I_p1, ..., I_pk, n_elements); the constant elements form the
    block with params = (). The groups share evaluations (:func:`_sampling_passes`):
    each pass evaluates S once per point of its host group's grid, and the groups riding
    on it are read off the same evaluations."""
    groups: dict = {}
    for (r, c), P in sorted(deps.items()):
        groups.setdefault(tuple(P), []).append((r, c))
    const = [(r, c) for r in range(shape[0]) for c in range(shape[1])
             if (r, c) not in deps or not deps[(r, c)]]
    groups.pop((), None)
    blocks = []
    if const:
        blocks.append(((), const, np.array([S0[r, c] for r, c in const])))
    found = {}
    for idx, riders in _sampling_passes(list(groups), sizes):
        out = sampler.eval_indices(idx)
        for P, take in riders:
            elems = groups[P]
            rows, cols = zip(*elems)
            sub = [sizes[n] for n in P]
            found[P] = out[take][:, list(rows), list(cols)].reshape(sub + [len(elems)])
    for P in sorted(groups):
        blocks.append((P, groups[P], found[P]))
    return blocks


def _mixed_radix(i: np.ndarray, radices: list[int]) -> np.ndarray:
    """Digits (len(i), len(radices)) of the integers i in the mixed radix ``radices``
    (the last digit fastest, as ``np.indices(...).reshape`` enumerates)."""
    digits = np.empty((len(i), len(radices)), dtype=np.int64)
    for k in range(len(radices) - 1, -1, -1):
        digits[:, k] = i % radices[k]
        i = i // radices[k]
    return digits


def _sampling_passes(groups: list[tuple], sizes: list[int]) -> list:
    """Evaluation passes that cover every dependency group's full grid with as few
    evaluations as the groups allow.

    A pass enumerates the full grid of its host group H (the largest group not yet
    covered). A group G rides on it when the host's parameters outside G (F = H − G)
    have at least as many combinations as G's parameters outside the host (E = G − H),
    and no earlier rider of the pass set E: at each point, E's indices are then the
    mixed-radix digits of (F's combination number mod |E|), so for every combination of
    G ∩ H all of E's combinations occur. Parameters in no group of the pass stay at
    their first grid point. pend2's groups (a, b, da), (a, b, db) and (a, b) take one
    pass of 81·81·21 evaluations instead of two.

    Returns a list of ``(idx, riders)``: ``idx`` (M, N) grid indices to evaluate,
    ``riders`` a list of ``(group, take)`` with ``take`` the rows of the pass that give
    the group's grid in its enumeration order.
    """
    N = len(sizes)
    todo = sorted(groups, key=lambda P: (-math.prod(sizes[n] for n in P), P))
    passes = []
    while todo:
        H = todo.pop(0)
        hsub = [sizes[n] for n in H]
        mesh = np.indices(hsub).reshape(len(H), -1).T              # host enumeration
        idx = np.zeros((len(mesh), N), dtype=np.int64)
        idx[:, list(H)] = mesh
        assigned = set(H)
        riders = [(H, np.arange(len(mesh)))]
        strides = np.cumprod([1] + hsub[::-1])[:-1][::-1]         # host mixed radix
        for G in list(todo):
            F = [n for n in H if n not in G]
            E = [n for n in G if n not in H]
            nF = math.prod(sizes[n] for n in F)
            nE = math.prod(sizes[n] for n in E)
            if nF < nE or assigned & set(E):
                continue
            fpos = [H.index(n) for n in F]
            fnum = np.zeros(len(mesh), dtype=np.int64)            # F's combination number
            for k in fpos:
                fnum = fnum * hsub[k] + mesh[:, k]
            if E:
                idx[:, E] = _mixed_radix(fnum % nE, [sizes[n] for n in E])
            # G's grid in its own order: shared coordinates and E's digits; the host row
            # with those shared coordinates and F's combination number = E's number
            gsub = [sizes[n] for n in G]
            gmesh = np.indices(gsub).reshape(len(G), -1).T
            host_coords = np.zeros((len(gmesh), len(H)), dtype=np.int64)
            for j, n in enumerate(G):
                if n in H:
                    host_coords[:, H.index(n)] = gmesh[:, j]
            enum = np.zeros(len(gmesh), dtype=np.int64)
            for j, n in enumerate(E):
                enum = enum * sizes[n] + gmesh[:, G.index(n)]
            fdig = _mixed_radix(enum, [hsub[k] for k in fpos])
            for j, k in enumerate(fpos):
                host_coords[:, k] = fdig[:, j]
            riders.append((G, host_coords @ strides))
            assigned |= set(E)
            todo.remove(G)
        passes.append((idx, riders))
    return passes


# -- HOSVD -----------------------------------------------------------------------------

def _mode_factor(blocks, n, sizes) -> np.ndarray:
    """F with F F^T equal to the mode-n Gram matrix of the (virtual) full tensor."""
    In = sizes[n]
    cols = []
    const_sq = 0.0
    for P, _, vals in blocks:
        rep = math.prod(I for m, I in enumerate(sizes) if m not in P and m != n)
        if n in P:
            ax = P.index(n)
            M = np.moveaxis(vals, ax, 0).reshape(In, -1)
            cols.append(M * math.sqrt(rep))
        else:
            const_sq += float(np.sum(vals * vals)) * rep
    if const_sq > 0:
        cols.append(np.full((In, 1), math.sqrt(const_sq)))
    if not cols:
        return np.zeros((In, 1))
    F = np.hstack(cols)
    if F.shape[1] > 2 * In:                               # compress: same F F^T
        F = np.linalg.qr(F.T, mode="r").T
    return F


def nonzero_count(s: np.ndarray) -> int:
    """The number of numerically nonzero singular values of a mode.

    Parameters
    ----------
    s : ndarray
        Singular values, sorted descending (``TPModel.singular_values[n]``).

    Returns
    -------
    int
        Those above :data:`NONZERO_RTOL` times the largest (0 when all are 0).

    Examples
    --------
    >>> import numpy as np
    >>> nonzero_count(np.array([3.0, 0.5, 1e-14, 0.0])), nonzero_count(np.zeros(2))
    (2, 0)
    """
    s = np.asarray(s)
    return int(np.sum(s > NONZERO_RTOL * s[0])) if s.size and s[0] > 0 else 0


def _rank(s, keep, tol, n) -> int:
    """Columns of U_n kept: ``keep`` of the nonzero singular values (:func:`nonzero_count`),
    else those above ``tol`` times the largest. ``s`` is the listed sequence (padded with
    the structural zeros)."""
    if keep is not None:
        nonzero = nonzero_count(s)
        if not nonzero:                  # S constant in p_n: one basis function
            return 1
        if keep > nonzero:
            raise TransformError("keep", f"mode {n} has {nonzero} nonzero singular "
                                 f"value{'s' if nonzero > 1 else ''} (of the {len(s)} "
                                 f"listed, the rest are 0): keep counts the nonzero "
                                 f"singular values kept, at most {nonzero}, not the "
                                 f"vertices (the convex hull has keep + 1 of them, or "
                                 f"keep when the kept basis sums to a constant)")
        return keep
    if s.size == 0 or s[0] == 0:
        return 1
    return max(1, int(np.sum(s > tol * s[0])))


def _fix_signs(U):
    """Deterministic signs: each column's largest-magnitude entry is positive."""
    idx = np.argmax(np.abs(U), axis=0)
    sgn = np.sign(U[idx, np.arange(U.shape[1])])
    sgn[sgn == 0] = 1.0
    return U * sgn


def _core(blocks, bases, sizes, shape):
    """C = S^D ×_1 U_1^T … ×_N U_N^T, element block by element block."""
    N = len(sizes)
    ranks = [U.shape[1] for U in bases]
    ones_proj = [U.sum(axis=0) for U in bases]              # U_n^T 1
    core = np.zeros(tuple(ranks) + shape)
    for P, elems, vals in blocks:
        arr = vals                                          # (I_p..., E)
        for n in P:
            arr = np.tensordot(arr, bases[n], axes=([0], [0]))  # moves r_n to the end
        # arr axes: (E, r_p1, ..., r_pk)
        arr = np.moveaxis(arr, 0, -1)
        full_shape = [ranks[n] if n in P else 1 for n in range(N)] + [len(elems)]
        arr = arr.reshape(full_shape)
        for n in range(N):
            if n not in P:
                sh = [1] * (N + 1)
                sh[n] = ranks[n]
                arr = arr * ones_proj[n].reshape(sh)
        for e, (r, c) in enumerate(elems):
            core[(Ellipsis, r, c)] = arr[..., e]
    return core


# -- evaluation ------------------------------------------------------------------------

def _interp_rows(g, W, x, uniform=True):
    """Linear interpolation of the rows of W (defined at grid g) at points x, clamped.
    A uniform grid finds the cell by arithmetic, another by bisection."""
    x = np.clip(np.asarray(x, dtype=float), g[0], g[-1])
    if not uniform:
        k = np.clip(np.searchsorted(g, x, side="right") - 1, 0, len(g) - 2)
        t = ((x - g[k]) / (g[k + 1] - g[k]))[:, None]
        return W[k] * (1.0 - t) + W[k + 1] * t
    h = (g[-1] - g[0]) / (len(g) - 1)
    pos = (x - g[0]) / h
    k = np.clip(np.floor(pos).astype(np.int64), 0, len(g) - 2)
    t = (pos - k)[:, None]
    return W[k] * (1.0 - t) + W[k + 1] * t


def _error(S, model, vectorized, n_points, seed) -> dict:
    if n_points <= 0:
        return {"max": None, "mean": None, "points": 0, "seed": seed}
    rng = np.random.default_rng(seed)
    lo = np.array([a for a, _ in model.domain])
    hi = np.array([b for _, b in model.domain])
    P = lo + (hi - lo) * rng.random((n_points, len(lo)))
    exact = _Sampler(S, model.grid, vectorized).eval_points(P)
    diff = exact - model.evaluate_batch(P)
    err = np.linalg.norm(diff, ord=2, axis=(1, 2))
    return {"max": float(err.max()), "mean": float(err.mean()), "points": n_points,
            "seed": seed}


# -- argument checks -------------------------------------------------------------------

def _as_point(p, N):
    p = np.atleast_1d(np.asarray(p, dtype=float))
    if p.shape != (N,):
        raise TransformError("p", f"must have {N} elements, got shape {p.shape}")
    return p


def _check_domain(domain):
    try:
        dom = [tuple(float(v) for v in d) for d in domain]
    except (TypeError, ValueError):
        raise TransformError("domain", "must be a sequence of (a, b) pairs") from None
    if not dom:
        raise TransformError("domain", "needs at least one parameter")
    for n, d in enumerate(dom):
        if len(d) != 2 or not all(math.isfinite(v) for v in d):
            raise TransformError(f"domain[{n}]", f"must be a finite pair (a, b), got {d}")
        if not d[0] < d[1]:
            raise TransformError(f"domain[{n}]", f"reversed or degenerate interval {d}")
    return dom


def _check_grid(grid, N, dom=None):
    """Per mode a point count (int) or an explicit grid (float ndarray, checked)."""
    if isinstance(grid, (int, np.integer)):
        grid = [int(grid)] * N
    grid = list(grid)
    if len(grid) != N:
        raise TransformError("grid", f"needs {N} point counts (one per parameter), "
                             f"got {len(grid)}")
    out = []
    for n, I in enumerate(grid):
        if isinstance(I, (np.ndarray, list, tuple)):
            g = np.asarray(I, dtype=float)
            if g.ndim != 1 or not 2 <= len(g) <= MAX_GRID_POINTS:
                raise TransformError(f"grid[{n}]", f"must have 2 to {MAX_GRID_POINTS} "
                                     "points")
            if not (np.all(np.isfinite(g)) and np.all(np.diff(g) > 0)):
                raise TransformError(f"grid[{n}]", "must be finite and strictly increasing")
            if dom is not None and (g[0] != dom[n][0] or g[-1] != dom[n][1]):
                raise TransformError(f"grid[{n}]", f"must run from {dom[n][0]} to "
                                     f"{dom[n][1]}")
            out.append(g)
            continue
        if isinstance(I, bool) or not isinstance(I, (int, np.integer)):
            raise TransformError(f"grid[{n}]", f"must be an integer, got {I!r}")
        if not 2 <= I <= MAX_GRID_POINTS:
            raise TransformError(f"grid[{n}]", f"must be in [2, {MAX_GRID_POINTS}], got {I}")
        out.append(int(I))
    return out


def _check_keep(keep, N):
    if keep is None:
        return None
    ks = [keep] * N if isinstance(keep, (int, np.integer)) else list(keep)
    if len(ks) != N or any(isinstance(k, bool) or not isinstance(k, (int, np.integer))
                           or k < 1 for k in ks):
        raise TransformError("keep", f"must be a positive integer or {N} of them")
    return [int(k) for k in ks]


def _check_depends(depends, shape, N):
    out = {}
    for key, P in dict(depends).items():
        r, c = key
        if not (0 <= r < shape[0] and 0 <= c < shape[1]):
            raise TransformError("depends", f"element {key} outside the {shape} matrix")
        P = tuple(sorted(set(int(n) for n in P)))
        if any(not 0 <= n < N for n in P):
            raise TransformError("depends", f"element {key}: parameter index out of range")
        out[(int(r), int(c))] = P
    return out
