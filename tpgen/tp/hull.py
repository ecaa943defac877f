"""TP transform stage: convex hull manipulation of the weighting functions.

The HOSVD of the sampled LPV system gives, for every parameter, an orthonormal basis
``U`` (n grid points × r columns) of the discretised weighting functions.  Any basis
``W = B M`` with ``B`` a basis of :math:`\\mathrm{span}([U, 1])` and ``M`` invertible
describes the same TP model once ``T = W^+ U`` is folded into the core tensor.  This
module chooses ``M`` so that the weighting functions are convex (sum-normalised and
non-negative) and, for the tight kinds, so that the polytope of vertex systems is small.

Geometrically the rows of an SN basis are points on an (r'−1)-dimensional affine
hyperplane; a convex basis is the matrix of barycentric coordinates of these points with
respect to an enclosing simplex.  Every kind below is such a simplex:

``"snnn"``
    the corner simplex of the principal coordinates (shift to non-negative, append the
    complement) — the classical SN/NN transformation.
``"cno"``
    the minimal-volume enclosing simplex (MVS): exact for r' = 2 (the two extreme
    samples) and r' = 3 (minimal enclosing triangle, via the flush-edge theorem), a
    deterministic barrier-Newton local optimum for r' ≥ 4.
``"ino"``
    starting from ``"cno"``: every minimum kept at 0 and every maximum kept at least as
    large, while the sum of the maxima is made as large as possible (linear programme).
``"rno"``
    starting from ``"cno"``: all maxima exactly equal and as large as possible (linear
    programmes over a few choices of the peak samples), with the minima at 0
    (inverted-relaxed-normal, IRNO) whenever feasible.
``"orthonormal"``
    ``U`` itself (not convex; for analysis).

For r' = 2 every convex kind is the same segment [min, max] of the samples (the only
enclosing 1-simplex whose ends touch them); r' = 1 gives the constant weight 1.

The equations of the kinds, in the notation of :func:`hull` (``W = A Q`` with
:math:`A = [1, Y]` the samples' affine coordinates, :math:`Q\\mathbf{1} = e_1`):

* snnn: :math:`z_i = y_i - \\min_k y_k`, :math:`s = \\max_i \\mathbf{1}^T z_i`,
  :math:`W = [\\,1 - \\mathbf{1}^T z / s,\\ z / s\\,]`.
* cno: :math:`\\max_Q \\log|\\det Q|` s.t. :math:`AQ \\ge 0,\\ Q\\mathbf{1} = e_1`.
  For r' = 2, :math:`w_2 = (y - y_{\\min})/(y_{\\max} - y_{\\min})`,
  :math:`w_1 = 1 - w_2`.  For r' = 3 some minimal triangle has a side flush with an
  edge :math:`e` of the convex hull; with :math:`\\omega_e(h)` the hull's chord
  length parallel to :math:`e` at distance :math:`h` from it, the least triangle on
  that side has area :math:`2 \\max_h h\\,\\omega_e(h)` (apex at height
  :math:`2h^*`, the other two sides touching the hull at their midpoints).  For
  r' ≥ 4 the log-barrier problem
  :math:`\\max \\log|\\det Q| + \\mu \\sum_{ij} \\log (AQ)_{ij}` is followed by
  damped Newton steps for :math:`\\mu \\to 0` (two starts: a greedy inscribed
  simplex and the snnn one, two :math:`\\mu` schedules; the smallest result wins —
  a local optimum, the problem being non-convex).
* ino: with :math:`p_j` / :math:`q_j` the arg-max / arg-min samples of the current
  :math:`w_j` and :math:`M_j` its maximum,
  :math:`\\max \\sum_j (AQ)_{p_j j}` s.t. :math:`AQ \\ge 0`, :math:`Q\\mathbf{1} = e_1`,
  :math:`(AQ)_{p_j j} \\ge M_j`, :math:`(AQ)_{q_j j} = 0`, repeated while it improves.
* rno: :math:`\\max t` s.t. :math:`0 \\le AQ \\le t`, :math:`(AQ)_{p_j j} = t`,
  :math:`Q\\mathbf{1} = e_1` and, if feasible, :math:`(AQ)_{q_j j} = 0`; the LPs
  add the per-sample rows lazily (cutting planes) and run on the HiGHS dual simplex
  (deterministic).

References: P. Baranyi, "TP model transformation as a way to LMI-based controller
design", IEEE Trans. Ind. Electron. 51(2), 2004 (SN, NN, NO/CNO, RNO, INO types);
P. Baranyi, Y. Yam, P. Várlaki, *Tensor Product Model Transformation in Polytopic
Model-Based Control*, CRC Press, 2013; J. Kuti, P. Galambos, P. Baranyi, "Minimal volume
simplex (MVS) approach for convex hull generation in TP model transformation", IEEE INES
2014; J. O'Rourke, A. Aggarwal, S. Maddila, M. Baldwin, "An optimal algorithm for
finding minimal enclosing triangles", J. Algorithms 7, 1986 (flush-edge and midpoint
properties); T.-H. Chan et al., "A convex analysis-based minimum-volume enclosing simplex
algorithm for hyperspectral unmixing", IEEE Trans. Signal Process. 57(11), 2009.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg import cho_factor, cho_solve
from scipy.optimize import linprog
from scipy.spatial import ConvexHull

from ..errors import HullError

__all__ = ["HULL_KINDS", "hull", "HullError"]

HULL_KINDS = ("snnn", "cno", "ino", "rno", "orthonormal")

# Absolute tolerance on weight values (weights live in [0, 1]) used to decide which grid
# point a weight "peaks" at when ordering the columns.
_PEAK_TOL = 1e-9
# A linear programme's answer is accepted only if W stays this well conditioned.
_MAX_COND = 1e8


def hull(U: np.ndarray, kind: str = "cno", *, tol: float = 1e-12) -> np.ndarray:
    """Convex (SN, NN) weighting functions spanning the same space as ``[U, 1]``.

    Parameters
    ----------
    U : ndarray, shape (n, r)
        Columns: the (orthonormal) HOSVD basis of one mode, i.e. the discretised
        weighting functions sampled at ``n`` grid points.  Only its column space is used;
        it must have full column rank.
    kind : {"cno", "snnn", "ino", "rno", "orthonormal"}
        Type of the convex hull, see the module docstring.
    tol : float, keyword-only
        The constant vector is taken to lie in ``span(U)`` when its relative residual
        :math:`\\|1 - U U^+ 1\\|_2 / \\sqrt{n}` is at most ``tol`` (the reconstruction
        ``W T = U`` is then exact up to that residual).

    Returns
    -------
    W : ndarray, shape (n, r')
        ``r' = r`` if the constant lies in ``span(U)``, otherwise ``r' = r + 1`` (the
        constant is appended first, as TPtool does).  ``span(W) = span([U, 1])`` exactly,
        so ``T = lstsq(W, U)`` reconstructs ``U = W T``.  For the convex kinds every row
        sums to 1, every entry is ≥ 0 and the columns are ordered by the index of the
        grid point where each weight attains its maximum (ties: larger maximum first,
        then the index of the minimum).  ``kind="orthonormal"`` returns a copy of ``U``.

    Raises
    ------
    HullError
        If ``U`` is not a finite 2-D array of full column rank, ``n < r'``, ``kind`` is
        unknown or ``tol`` is not a finite non-negative number.

    Notes
    -----
    Let :math:`A = [1, Y] \\in \\mathbb{R}^{n \\times r'}` hold the affine coordinates of
    the samples: :math:`Y` are the whitened principal coordinates of the rows of
    :math:`U` with the constant direction removed, so :math:`\\mathrm{span}(A) =
    \\mathrm{span}([U, 1])`.  Every result is

    .. math::

        W = A Q, \\qquad Q \\mathbf{1} = e_1, \\qquad \\det Q \\neq 0,

    so :math:`W\\mathbf{1} = A e_1 = \\mathbf{1}` (SN) and the span is kept.  Row
    :math:`i` of :math:`W` are the barycentric coordinates of the point :math:`y_i` with
    respect to the simplex with vertices :math:`[1, V] = Q^{-1}`; NN
    (:math:`W \\ge 0`) means the simplex encloses all points.  Its volume is
    :math:`\\mathrm{vol} = 1 / ((r'-1)!\\,|\\det Q|)`.

    The equations of each kind are in the module docstring (:mod:`tpgen.tp.hull`); a
    facet that round-off left slightly inside a sample is then moved out exactly.

    Examples
    --------
    The quadratics on five points; the minimal simplex gives hat-like weights:

    >>> import numpy as np
    >>> x = np.linspace(-1.0, 1.0, 5)
    >>> U = np.linalg.qr(np.column_stack([np.ones(5), x, x ** 2]))[0]
    >>> W = hull(U, "cno")
    >>> W.round(3)
    array([[1.   , 0.   , 0.   ],
           [0.5  , 0.5  , 0.   ],
           [0.167, 0.667, 0.167],
           [0.   , 0.5  , 0.5  ],
           [0.   , 0.   , 1.   ]])
    >>> bool(np.allclose(W.sum(axis=1), 1.0)), bool((W >= 0).all())
    (True, True)
    """
    U = _check_input(U, kind, tol)
    if kind == "orthonormal":
        return U.copy()
    A, Y = _affine_coordinates(U, tol)
    n, K = A.shape
    if n < K:
        raise HullError("U", f"needs at least r' = {K} grid points (rows) for {K} convex "
                        f"weighting functions, got n = {n}")
    if K == 1:
        return np.ones((n, 1))
    return _finish(_simplex_weights(A, Y, kind))


def _simplex_weights(A: np.ndarray, Y: np.ndarray, kind: str) -> np.ndarray:
    """The barycentric coordinates W = A Q of the samples in the simplex of ``kind``
    (r' ≥ 2), before :func:`_finish`."""
    if A.shape[1] == 2:
        return _segment(Y[:, 0])
    if kind == "snnn":
        return A @ _corner_simplex(Y)
    Q, rows = _mvs(A, Y)
    if kind == "ino":
        Q = _ino(A, Q, rows)
    elif kind == "rno":
        Q = _rno(A, Q, rows)
    return A @ Q


# -- input and coordinates ---------------------------------------------------------------

def _check_input(U, kind, tol) -> np.ndarray:
    if not isinstance(kind, str) or kind not in HULL_KINDS:
        raise HullError("kind", f"unknown hull kind {kind!r}; expected one of "
                        f"{', '.join(HULL_KINDS)}")
    if isinstance(tol, bool) or not isinstance(tol, (int, float, np.floating, np.integer)) \
            or not math.isfinite(float(tol)) or tol < 0:
        raise HullError("tol", f"must be a finite number >= 0, got {tol!r}")
    try:
        U = np.array(U, dtype=float, order="C")   # layout-independent results
    except (TypeError, ValueError) as exc:
        raise HullError("U", f"must be a numeric 2-D array ({exc})") from None
    if U.ndim != 2:
        raise HullError("U", f"must be a 2-D array (n grid points × r functions), "
                        f"got shape {U.shape}")
    n, r = U.shape
    if n == 0 or r == 0:
        raise HullError("U", f"must be non-empty, got shape {U.shape}")
    if not np.all(np.isfinite(U)):
        raise HullError("U", "contains non-finite values (NaN or inf)")
    if n < r:
        raise HullError("U", f"needs at least as many grid points as columns, got shape "
                        f"{U.shape}")
    s = np.linalg.svd(U, compute_uv=False)
    if s[0] == 0 or s[-1] <= max(n, r) * np.finfo(float).eps * s[0]:
        raise HullError("U", f"must have full column rank (singular values "
                        f"{s[0]:.3g} … {s[-1]:.3g})")
    return U


def _affine_coordinates(U: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """``A = [1, Y]`` with ``span(A) = span([U, 1])`` and ``Y`` whitened, centred.

    Barycentric coordinates are affine invariant, so whitening changes no result but
    makes every simplex computation well conditioned.
    """
    n, r = U.shape
    one = np.ones(n)
    c = np.linalg.lstsq(U, one, rcond=None)[0]
    residual = np.linalg.norm(one - U @ c) / math.sqrt(n)
    if residual <= tol:
        # coefficient directions orthogonal to c: with 1 they span span(U)
        basis = np.linalg.qr(np.column_stack([c, np.eye(r)]))[0]
        X = U @ basis[:, 1:r]
    else:
        X = U
    if X.shape[1] == 0:
        return one[:, None], np.zeros((n, 0))
    Xc = X - X.mean(axis=0)
    P, s, _ = np.linalg.svd(Xc, full_matrices=False)
    if s[-1] <= n * np.finfo(float).eps * max(s[0], 1.0):
        raise HullError("U", "[U, 1] is numerically rank deficient; adjust tol")
    Y = P * math.sqrt(n)
    return np.column_stack([one, Y]), Y


# -- the kinds ---------------------------------------------------------------------------

def _segment(y: np.ndarray) -> np.ndarray:
    """r' = 2: barycentric coordinates on [min y, max y]; exactly 1/0 at the extremes."""
    lo, hi = y.min(), y.max()
    t = (y - lo) / (hi - lo)
    return np.column_stack([1.0 - t, t])


def _corner_simplex(Y: np.ndarray) -> np.ndarray:
    """Q of the SNNN corner simplex: z = y - min y, W = [1 - sum z / s, z / s]."""
    d = Y.shape[1]
    ymin = Y.min(axis=0)
    s = (Y - ymin).sum(axis=1).max()
    Q = np.zeros((d + 1, d + 1))
    Q[0, 0] = 1.0 + ymin.sum() / s
    Q[1:, 0] = -1.0 / s
    Q[0, 1:] = -ymin / s
    Q[1:, 1:] = np.eye(d) / s
    return Q


def _mvs(A: np.ndarray, Y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Minimal-volume enclosing simplex; returns Q and the rows that bound it."""
    n, d = Y.shape
    if d == 2:
        rows, V = _hull_2d(Y)
        if len(rows) == 3:
            Q = np.linalg.inv(np.column_stack([np.ones(3), V]))
        else:
            Q = _min_triangle(V)
        return Q, rows
    # Not a convex problem: follow the barrier path from two deterministic starts with
    # two schedules and keep the smallest simplex; the starts themselves compete too,
    # so the result is never larger than the SNNN corner simplex.
    rows = np.arange(n)
    starts = (_greedy_simplex(A, Y), _corner_simplex(Y))
    candidates = list(starts)
    for mu0, shrink in ((1.0, 20.0), (100.0, 10.0)):
        candidates += [_touch(A, _barrier_mvs(A, Q0, mu0=mu0, shrink=shrink))
                       for Q0 in starts]
    logdet = [np.linalg.slogdet(Q)[1] for Q in candidates]
    return candidates[int(np.argmax(logdet))], rows


def _touch(A: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """Move every facet (in or out) until it touches the samples: min_i W_ij = 0."""
    m = (A @ Q).min(axis=0)
    e1 = np.zeros(len(Q))
    e1[0] = 1.0
    return (Q - np.outer(e1, m)) / (1.0 - m.sum())


# -- r' = 3: exact minimal enclosing triangle --------------------------------------------

def _hull_2d(Y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Indices and coordinates of the convex hull vertices, counter-clockwise."""
    rows = ConvexHull(Y).vertices          # counter-clockwise for 2-D input
    return rows, Y[rows]


class _EdgeFrames:
    """The convex polygon V (CCW) seen from each of its h edges at once.

    In the frame of edge e (origin V[e], abscissa along the edge, height along its
    inward normal) the polygon is bounded by a "right" chain (V[e+1] … antipode) and a
    "left" chain (V[e] … antipode, backwards), both monotone in height. A chain is
    addressed by a start index into the polygon repeated three times and a direction
    (+1 right, −1 left), so its vertex indices never need a modulo; every method takes
    arrays of one entry per edge.
    """

    def __init__(self, V: np.ndarray):
        h = len(V)
        E = np.roll(V, -1, axis=0) - V
        self.t = E / np.linalg.norm(E, axis=1)[:, None]
        self.nx, self.ny = -self.t[:, 1], self.t[:, 0]     # inward normal (CCW polygon)
        self.tx, self.ty = self.t[:, 0], self.t[:, 1]
        self.Vx3, self.Vy3 = np.tile(V[:, 0], 3), np.tile(V[:, 1], 3)
        self.cn = V[:, 0] * self.nx + V[:, 1] * self.ny
        self.ct = V[:, 0] * self.tx + V[:, 1] * self.ty
        self.flat = 1e-12 * float(np.abs(V).max())     # edges rising less: horizontal
        e_idx = np.arange(h)
        a = self._antipodes(h, e_idx)
        self.n_r = (a - e_idx - 1) % h + 1       # right chain V[e+1] … V[a]: index e+1+i
        self.n_l = (e_idx - a) % h + 1           # left chain V[e] … V[a]: index e+h-i
        self.r0, self.l0 = e_idx + 1, e_idx + h

    def _antipodes(self, h: int, e_idx: np.ndarray) -> np.ndarray:
        """The antipodal vertex of every edge: the support point in the inward normal
        direction (an angle search, then polished against round-off)."""
        theta = np.unwrap(np.arctan2(-self.ny, -self.nx))  # outward normals, increasing
        ext = np.concatenate([theta, theta + 2 * np.pi, theta + 4 * np.pi])
        a = np.searchsorted(ext, theta + np.pi) % h
        for _ in range(2):
            cand = np.stack([(a - 1) % h, a, (a + 1) % h])
            a = cand[np.argmax(self.hgt(cand), axis=0), e_idx]
        return a

    def hgt(self, k: np.ndarray) -> np.ndarray:
        """Height of vertex k (index into the repeated polygon) above each edge."""
        return self.Vx3[k] * self.nx + self.Vy3[k] * self.ny - self.cn

    def xat(self, k: np.ndarray) -> np.ndarray:
        """Abscissa of vertex k along each edge."""
        return self.Vx3[k] * self.tx + self.Vy3[k] * self.ty - self.ct

    def edge(self, base: np.ndarray, sgn: np.ndarray, i: np.ndarray) -> tuple:
        """Chain vertex i: height, abscissa; edge i → i+1: top height, slope dx/dy and
        whether it rises (a horizontal edge can only be the top of a chain)."""
        k0 = base + sgn * i
        k1 = k0 + sgn
        y0, y1, x0, x1 = self.hgt(k0), self.hgt(k1), self.xat(k0), self.xat(k1)
        dy = y1 - y0
        up = dy > self.flat
        return y0, y1, x0, np.where(up, (x1 - x0) / np.where(up, dy, 1.0), 0.0), up

    def locate(self, base: np.ndarray, sgn: np.ndarray, y: np.ndarray, lo: np.ndarray,
               hi: np.ndarray) -> np.ndarray:
        """Largest chain edge i in [lo, hi] with height(i) ≤ y (lo qualifies)."""
        for _ in range(int((hi - lo).max() + 1).bit_length()):
            mid = (lo + hi + 1) // 2
            ok = self.hgt(base + sgn * mid) <= y
            lo = np.where(ok, mid, lo)
            hi = np.where(ok, hi, mid - 1)
        return lo


def _min_triangle(V: np.ndarray) -> np.ndarray:
    """Q of a minimal-area triangle enclosing the convex polygon V (CCW, h ≥ 4).

    For each edge e the least triangle with a side on line(e) has area
    2 max_y y ω_e(y) (ω_e: chord length parallel to e at height y).  The chord is
    bounded by the right and the left chain of :class:`_EdgeFrames`; g(y) = y ω_e(y) is
    log-concave, so g'(y+) > 0 holds exactly for the breakpoints below its maximiser.
    A binary search over the longer chain (each test locating that height on the other
    chain, within a bracket that shrinks with the outer one) finds the edge of that
    chain holding the maximiser (:func:`_outer_peak_edge`), a second search the edge of
    the other (:func:`_inner_peak_edge`); g is a quadratic on their overlap
    (:func:`_peak_on_overlap`).  All edges are handled at once with vectorised
    searches: O(h log² h) work, O(log² h) numpy calls.
    """
    fr = _EdgeFrames(V)
    h = len(V)
    # sigma = +1: the outer (longer) chain is the right one
    right_outer = fr.n_r >= fr.n_l
    sigma = np.where(right_outer, 1.0, -1.0)
    osg = np.where(right_outer, 1, -1)
    outer = (np.where(right_outer, fr.r0, fr.l0), osg, np.maximum(fr.n_r, fr.n_l))
    inner = (np.where(right_outer, fr.l0, fr.r0), -osg, np.minimum(fr.n_r, fr.n_l))
    lo_o, phi = _outer_peak_edge(fr, outer, inner, sigma)
    out_edge = fr.edge(outer[0], outer[1], lo_o)
    lo_i = _inner_peak_edge(fr, inner, out_edge, phi, sigma)
    in_edge = fr.edge(inner[0], inner[1], lo_i)
    ystar, area = _peak_on_overlap(out_edge, in_edge, sigma)
    e = int(np.argmin(area))
    rchain = (fr.r0[e] + np.arange(fr.n_r[e])) % h
    lchain = (fr.l0[e] - np.arange(fr.n_l[e])) % h
    return _triangle_on_edge(V, e, ystar[e], fr.t[e], np.array([fr.nx[e], fr.ny[e]]),
                             rchain, lchain)


def _outer_peak_edge(fr: _EdgeFrames, outer: tuple, inner: tuple,
                     sigma: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Step 1 of :func:`_min_triangle`: per edge, the edge of the outer chain holding
    the maximiser of g (its last vertex with g'(y+) > 0; each test locates that height
    on the inner chain within a bracket that shrinks with the outer one). Returns that
    outer edge and the upper end of the inner bracket."""
    ob, osg, n_o = outer
    ib, isg, n_i = inner
    zero = np.zeros(len(ob), dtype=int)
    lo, hi = zero, n_o - 2                       # answer in [lo, hi]
    plo, phi = zero, n_i - 2                     # inner edges at heights y(lo), y(hi+1)
    for _ in range(int(n_o.max()).bit_length()):
        mid = (lo + hi + 1) // 2
        y, _, x, s, up = fr.edge(ob, osg, mid)
        j = fr.locate(ib, isg, y, plo, phi)
        yi, _, xi, si, _ = fr.edge(ib, isg, j)
        # g'(y+) > 0; never at a horizontal (top) edge, where g has no right derivative
        ok = ((sigma * ((x - xi - si * (y - yi)) + y * (s - si)) > 0) & up) | (mid == lo)
        lo, plo = np.where(ok, mid, lo), np.where(ok, j, plo)
        hi, phi = np.where(ok, hi, mid - 1), np.where(ok, phi, j)
    return lo, phi


def _inner_peak_edge(fr: _EdgeFrames, inner: tuple, out_edge: tuple, phi: np.ndarray,
                     sigma: np.ndarray) -> np.ndarray:
    """Step 2 of :func:`_min_triangle`: per edge, the edge of the inner chain holding
    the maximiser, searched over the height range of the outer edge ``out_edge``
    (where the outer chain is linear)."""
    ib, isg, n_i = inner
    yo0, yo1, xo0, so, _ = out_edge
    lo, hi = fr.locate(ib, isg, yo0, np.zeros(len(ib), dtype=int), n_i - 2), phi
    for _ in range(int((hi - lo).max() + 1).bit_length()):
        mid = (lo + hi + 1) // 2
        y, _, x, s, up = fr.edge(ib, isg, mid)
        ok = ((sigma * ((xo0 + so * (y - yo0) - x) + y * (so - s)) > 0) & up
              & (y < yo1)) | (mid == lo)
        lo = np.where(ok, mid, lo)
        hi = np.where(ok, hi, mid - 1)
    return lo


def _peak_on_overlap(out_edge: tuple, in_edge: tuple,
                     sigma: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Step 3 of :func:`_min_triangle`: on the overlap of the two edges the chord is
    ω(y) = α + β y; the maximiser y* of y ω(y) and the least area 2 y* ω(y*)."""
    yo0, yo1, xo0, so, _ = out_edge
    yi0, yi1, xi0, si, _ = in_edge
    ylo, yhi = np.maximum(yo0, yi0), np.minimum(yo1, yi1)
    ylo = np.minimum(ylo, yhi)                   # empty only by round-off
    beta = sigma * (so - si)
    alpha = sigma * ((xo0 - so * yo0) - (xi0 - si * yi0))
    neg = beta < 0
    ystat = np.where(neg, -alpha / np.where(neg, 2 * beta, -1.0), yhi)
    ystar = np.clip(ystat, ylo, yhi)
    return ystar, 2.0 * ystar * (alpha + beta * ystar)


def _triangle_on_edge(V, e, ystar, t, nrm, rchain, lchain) -> np.ndarray:
    """Q of the triangle with base on line(e), apex at height 2 y*, sides touching the
    polygon at height y* (their midpoints)."""
    D = V - V[e]
    ys, xs = D @ nrm, D @ t
    flat = 1e-12 * float(np.abs(V).max())

    def contact(chain):
        """Abscissa of the chain at height y* and the range of slopes dx/dy of its
        supporting lines there."""
        y, x = ys[chain], xs[chain]
        dy = np.diff(y)
        up = dy > flat
        slope = np.where(up, np.diff(x) / np.where(up, dy, 1.0), 0.0)
        near = up & (y[:-1] - flat <= ystar) & (ystar <= y[1:] + flat)
        i = int(np.argmax(up & (y[1:] >= ystar - flat)))   # lowest rising edge to y*
        xc = x[i] + slope[i] * (min(ystar, y[i + 1]) - y[i])
        s = slope[near] if near.any() else slope[i:i + 1]
        return xc, float(s.min()), float(s.max())

    xr, sr_lo, sr_hi = contact(rchain)
    xl, sl_lo, sl_hi = contact(lchain)
    # apex abscissa X: both sides through (X, 2y*) and their contact points must be
    # supporting lines, i.e. X in both slope intervals (they meet at the optimum).  When
    # y* is the top of both chains (a top edge parallel to the base) the intervals are
    # open beyond the last slopes; the middle of the gap between the two finite ends is
    # then the middle of the true intersection, so the same rule serves.
    lo = max(xr + ystar * sr_lo, xl + ystar * sl_lo)
    hi = min(xr + ystar * sr_hi, xl + ystar * sl_hi)
    X = 0.5 * (lo + hi)
    local = np.array([[2 * xl - X, 0.0], [2 * xr - X, 0.0], [X, 2 * ystar]])
    verts = V[e] + local[:, :1] * t + local[:, 1:] * nrm
    return np.linalg.inv(np.column_stack([np.ones(3), verts]))


# -- r' ≥ 4: barrier Newton --------------------------------------------------------------

def _greedy_simplex(A: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """Q of a large inscribed simplex of samples (successive farthest points), with its
    facets then moved out to touch the samples."""
    n, d = Y.shape
    idx = [int(np.argmax(np.einsum("ij,ij->i", Y, Y)))]
    D = Y - Y[idx[0]]
    for _ in range(d):
        norm2 = np.einsum("ij,ij->i", D, D)
        j = int(np.argmax(norm2))
        idx.append(j)
        v = D[j] / math.sqrt(norm2[j])
        D = D - np.outer(D @ v, v)
    return _touch(A, np.linalg.inv(A[idx]))


def _barrier_mvs(A: np.ndarray, Q: np.ndarray, *, shrink: float = 20.0,
                 gap: float = 1e-9, max_iter: int = 300, mu0: float = 1.0) -> np.ndarray:
    """Maximise log|det Q| + mu sum log(AQ) by damped Newton steps, mu -> 0.

    Q = [Z, e1 - Z 1] keeps Q 1 = e1; the Newton system lives in vec(Z).  The log-det
    term is not concave: the Hessian's eigenvalues are replaced by their moduli (with a
    floor) to keep an ascent direction, and a backtracking line search, started inside
    the feasible step, keeps AQ > 0.  Deterministic, at most ``max_iter`` steps.
    """
    m, K = A.shape
    e1 = np.zeros(K)
    e1[0] = 1.0
    Q = 0.999 * Q + 0.001 / K * np.outer(e1, np.ones(K))      # strictly inside
    Et = np.hstack([np.eye(K - 1), -np.ones((K - 1, 1))])        # dQ = dZ Et
    # vec(dQ) = L vec(dZ) with L = Et^T ⊗ I_K (column-major vec); L is applied by blocks

    def objective(Q, mu):
        return np.linalg.slogdet(Q)[1] + mu * np.log(A @ Q).sum()

    mu = mu0 / A.size
    it = 0
    while it < max_iter:
        for _ in range(50):
            it += 1
            W = A @ Q
            R = np.linalg.inv(Q)
            G = R.T + mu * (A.T @ (1.0 / W))
            g = (G[:, :K - 1] - G[:, K - 1:]).ravel(order="F")        # L^T vec(G)
            H = -np.einsum("da,bc->badc", R, R).reshape(K * K, K * K)
            for b in range(K):
                Ab = A / W[:, b:b + 1]
                H[b * K:(b + 1) * K, b * K:(b + 1) * K] -= mu * (Ab.T @ Ab)
            # L^T H L by blocks (L = Et^T ⊗ I): H_ij − H_iK − H_Kj + H_KK, i, j < K
            H4 = H.reshape(K, K, K, K)
            Hz = -(H4[:K - 1, :, :K - 1, :] - H4[:K - 1, :, K - 1:, :]
                   - H4[K - 1:, :, :K - 1, :] + H4[K - 1:, :, K - 1:, :]
                   ).reshape((K - 1) * K, (K - 1) * K)
            Hz = 0.5 * (Hz + Hz.T)
            try:                                   # concave here: a Newton step
                dz = cho_solve(cho_factor(Hz, check_finite=False), g, check_finite=False)
            except np.linalg.LinAlgError:          # not: eigenvalues by their moduli
                ev, Vz = np.linalg.eigh(Hz)
                ev = np.maximum(np.abs(ev), 1e-12 * np.abs(ev).max())
                dz = Vz @ ((Vz.T @ g) / ev)
            dec = float(g @ dz)
            if dec < 1e-10:
                break
            dQ = dz.reshape(K - 1, K).T @ Et
            dW = A @ dQ
            shrinking = dW < 0
            step = 1.0
            if shrinking.any():
                step = min(1.0, 0.99 * float((W[shrinking] / -dW[shrinking]).min()))
            f0 = objective(Q, mu)
            while step > 1e-12 and objective(Q + step * dQ, mu) < f0 + 0.25 * step * dec:
                step *= 0.5
            if step <= 1e-12 or it >= max_iter:
                break
            Q = Q + step * dQ
        if mu * A.size < gap:
            break
        mu /= shrink
    return Q


# -- ino and rno: linear programmes around the cno simplex -------------------------------

def _peaks(W: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Arg-max rows, arg-min rows (first occurrence) and maxima of each column."""
    return np.argmax(W, axis=0), np.argmin(W, axis=0), W.max(axis=0)


def _weight_rows(A: np.ndarray, pts: np.ndarray, nv: int) -> np.ndarray:
    """Rows mapping x = [vec(Q) (row-major), extra] to W[pts[j], j]: shape (K, nv)."""
    K = A.shape[1]
    out = np.zeros((K, nv))
    for j in range(K):
        out[j, j:K * K:K] = A[pts[j]]
    return out


def _sn_rows(K: int, nv: int) -> tuple[np.ndarray, np.ndarray]:
    """Equalities Q 1 = e1 on x."""
    out = np.zeros((K, nv))
    out[:, :K * K] = np.kron(np.eye(K), np.ones((1, K)))
    rhs = np.zeros(K)
    rhs[0] = 1.0
    return out, rhs


def _cutting_plane_lp(A, rows, seed, c, A_eq, b_eq, A_ub=None, b_ub=None, *,
                      upper=False, max_rounds=30):
    """Solve an LP in x = [vec(Q), (t)] with the per-sample constraints W[i, :] >= 0
    (and W[i, :] <= t if ``upper``) for all i in ``rows``.

    The per-sample rows are added lazily: start from ``seed``, add the most violated
    samples until none is violated (then the answer is that of the full LP).  Returns
    x, or None if the LP is infeasible or fails.
    """
    K = A.shape[1]
    nv = len(c)
    A_ub = np.zeros((0, nv)) if A_ub is None else A_ub
    b_ub = np.zeros(0) if b_ub is None else b_ub
    options = {"primal_feasibility_tolerance": 1e-10, "dual_feasibility_tolerance": 1e-10}
    S = np.unique(seed)
    for _ in range(max_rounds):
        blk = np.zeros((len(S) * K, nv))
        blk[:, :K * K] = np.kron(-A[S], np.eye(K))       # -W[i, j] <= 0
        blocks = [A_ub, blk]
        if upper:
            up = -blk
            up[:, -1] = -1.0                              # W[i, j] - t <= 0
            blocks.append(up)
        ub = np.vstack(blocks)
        rhs = np.concatenate([b_ub, np.zeros(len(ub) - len(b_ub))])
        res = linprog(c, A_ub=ub, b_ub=rhs, A_eq=A_eq, b_eq=b_eq, bounds=(None, None),
                      method="highs-ds", options=options)
        if res.status != 0:
            return None
        x = res.x
        W = A[rows] @ x[:K * K].reshape(K, K)
        viol = -W.min(axis=1)
        if upper:
            viol = np.maximum(viol, W.max(axis=1) - x[-1])
        bad = np.nonzero(viol > 1e-9)[0]
        if len(bad) == 0:
            return x
        worst = bad[np.argsort(-viol[bad], kind="stable")[:4 * K]]
        S = np.union1d(S, rows[worst])
    return None


def _seed_rows(rows: np.ndarray, p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Initial sample set of a cutting-plane LP: the peaks, the zeros and a sparse
    uniform subset (keeps the first relaxation from being far too loose)."""
    step = max(1, len(rows) // 32)
    return np.unique(np.concatenate([rows[::step], p, q]))


def _acceptable(A: np.ndarray, Q: np.ndarray) -> bool:
    W = A @ Q
    return bool(np.all(np.isfinite(W)) and W.min() > -1e-7
                and np.linalg.cond(W) < _MAX_COND)


def _ino(A: np.ndarray, Q: np.ndarray, rows: np.ndarray, max_rounds: int = 8) -> np.ndarray:
    """Keep minima at 0 and maxima >= the current ones; maximise the sum of maxima."""
    K = A.shape[1]
    nv = K * K
    sn, e1 = _sn_rows(K, nv)
    p, q, M = _peaks(A @ Q)
    best = M.sum()
    for _ in range(max_rounds):
        P = _weight_rows(A, p, nv)
        x = _cutting_plane_lp(A, rows, _seed_rows(rows, p, q), -P.sum(axis=0),
                              np.vstack([sn, _weight_rows(A, q, nv)]),
                              np.concatenate([e1, np.zeros(K)]), -P, -M)
        if x is None:
            break
        Qn = x.reshape(K, K)
        if not _acceptable(A, Qn):
            break
        pn, qn, Mn = _peaks(_touch_out(A @ Qn))
        if Mn.sum() <= best + 1e-12:
            break
        Q, best = Qn, Mn.sum()
        if np.array_equal(pn, p) and np.array_equal(qn, q):
            break
        p, q, M = pn, qn, Mn
    return Q


def _rno(A: np.ndarray, Q: np.ndarray, rows: np.ndarray, max_rounds: int = 4) -> np.ndarray:
    """All maxima equal to t, t as large as possible; minima at 0 when feasible.

    The peak samples p_j are fixed in each LP; ties between samples decide how far t
    can rise, so both the exact arg-max and the first sample within _PEAK_TOL of the
    maximum are tried, each then re-solved with the peaks of its own answer (t cannot
    decrease: the previous answer stays feasible).  The best answer wins, touching
    (IRNO) ones first; if no LP is usable the cno simplex is dilated instead.
    """
    W = A @ Q
    p_exact, q, M = _peaks(W)
    best = None                                        # ((touching, t), Q)
    tried = set()
    for p in (p_exact, _first_peaks(W)):
        for _ in range(max_rounds):
            if tuple(p) in tried:
                break
            tried.add(tuple(p))
            found = _rno_lp(A, rows, p, q)
            if found is None:
                break
            if best is None or found[0] > best[0]:
                best = found
            p = _first_peaks(A @ found[1])
    return _dilate_to_equal_maxima(Q, M) if best is None else best[1]


def _first_peaks(W: np.ndarray) -> np.ndarray:
    """First sample of each column within _PEAK_TOL of its maximum."""
    return np.argmax(W >= W.max(axis=0) - _PEAK_TOL, axis=0)


def _rno_lp(A: np.ndarray, rows: np.ndarray, p: np.ndarray, q: np.ndarray):
    """max t s.t. 0 <= W <= t, W[p_j, j] = t (and W[q_j, j] = 0 if feasible).

    Returns ((touching, t), Q) or None."""
    K = A.shape[1]
    nv = K * K + 1                                     # x = [vec(Q), t]
    sn, e1 = _sn_rows(K, nv)
    peak = _weight_rows(A, p, nv)
    peak[:, -1] = -1.0                                 # W[p_j, j] - t = 0
    c = np.zeros(nv)
    c[-1] = -1.0
    for touching in (True, False):
        A_eq = np.vstack([sn, peak] + ([_weight_rows(A, q, nv)] if touching else []))
        b_eq = np.concatenate([e1, np.zeros(len(A_eq) - K)])
        x = _cutting_plane_lp(A, rows, _seed_rows(rows, p, q), c, A_eq, b_eq, upper=True)
        if x is not None:
            Qn = x[:-1].reshape(K, K)
            if _acceptable(A, Qn):
                return (touching, float(x[-1])), Qn
    return None


def _dilate_to_equal_maxima(Q: np.ndarray, M: np.ndarray) -> np.ndarray:
    """Scale the simplex about an inner point so that all maxima become equal.

    W' = beta + (W - beta) / lam row-wise; max w'_j = beta_j + (M_j - beta_j) / lam is the
    same for all j with lam = 1 + K max M - sum M and beta_j = (lam mu - M_j)/(lam - 1),
    mu = max M / lam (beta >= 0, sum beta = 1).
    """
    K = len(M)
    lam = 1.0 + K * M.max() - M.sum()
    if lam <= 1.0 + 1e-15:
        return Q
    beta = (M.max() - M) / (lam - 1.0)
    e1 = np.zeros(K)
    e1[0] = 1.0
    return Q / lam + (1.0 - 1.0 / lam) * np.outer(e1, beta)


# -- finishing ---------------------------------------------------------------------------

def _touch_out(W: np.ndarray) -> np.ndarray:
    """Move facets that cut samples (min < 0) out until they touch; others unchanged."""
    m = np.minimum(W.min(axis=0), 0.0)
    if np.any(m < 0):
        W = (W - m) / (1.0 - m.sum())
    return W


def _finish(W: np.ndarray) -> np.ndarray:
    """Exact NN repair, renormalisation, round-off clipping, canonical column order.

    A facet that round-off left slightly inside a sample is moved out exactly,
    :math:`W \\leftarrow (W - \\mathbf{1} m^T) / (1 - \\mathbf{1}^T m)` with
    :math:`m_j = \\min(0, \\min_i W_{ij})`; rows are renormalised and residual
    round-off negatives (|w| ≤ 1e-12) are set to zero.
    """
    W = _touch_out(W)
    W = W / W.sum(axis=1, keepdims=True)
    W[(W < 0) & (W >= -1e-12)] = 0.0
    if W.min() < 0:   # cannot happen after _touch_out; guards against silent garbage
        raise RuntimeError(f"hull: internal error, weight {W.min():.3g} < 0")
    M = W.max(axis=0)
    peak = np.argmax(W >= M - _PEAK_TOL, axis=0)
    low = np.argmax(W <= W.min(axis=0) + _PEAK_TOL, axis=0)
    order = np.lexsort((np.arange(W.shape[1]), low, -M, peak))
    return np.ascontiguousarray(W[:, order])
