"""Tests of tpgen.tp.hull: convex hull manipulation of the weighting functions.

Known answers: the two-vertex hull of an affine p(ω) is the pair of normalised
barycentric coordinates of p; a simplex's own vertices are recovered exactly; the
minimal simplices of regular polygons, a parabola arc, a rectangle and a box are known in
closed form.  Properties (SN, NN, exact span, determinism, column order) are checked on
random bases with hypothesis.
"""

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tpgen.tp.hull import HULL_KINDS, HullError, hull

CONVEX = ("snnn", "cno", "ino", "rno")
TIGHT = ("cno", "ino", "rno")


def orth(*cols):
    """Orthonormal basis of the span of the given columns (as the HOSVD would give)."""
    return np.linalg.qr(np.column_stack(cols))[0]


def check_convex(W, U, r_expected=None):
    """SN, NN, exact span, canonical column order."""
    n = U.shape[0]
    assert W.ndim == 2 and W.shape[0] == n
    if r_expected is not None:
        assert W.shape[1] == r_expected
    assert np.all(np.isfinite(W))
    assert W.min() >= -1e-12
    assert np.abs(W.sum(axis=1) - 1).max() <= 1e-12
    T = np.linalg.lstsq(W, U, rcond=None)[0]
    assert np.linalg.norm(W @ T - U) <= 1e-9 * np.linalg.norm(U)
    peaks = np.argmax(W >= W.max(axis=0) - 1e-9, axis=0)
    assert np.all(np.diff(peaks) >= 0), peaks


def simplex_volume(W, P):
    """Volume of the simplex whose barycentric coordinates of the points P are W."""
    A = np.column_stack([np.ones(len(P)), P])
    V = np.linalg.lstsq(W, A, rcond=None)[0]          # rows [1, vertex]: A = W V
    d = P.shape[1]
    return abs(np.linalg.det(V)) / math.factorial(d)


def servo_p(w, a=0.8, c=0.05):
    """Equivalent viscosity of a Coulomb + viscous friction: -(a + c tanh(250 w)/w)."""
    return -(a + c * np.tanh(250.0 * w) / w)


W_GRID = np.linspace(-4.0, 4.0, 1370)


# -- r' = 2: the two extreme samples -----------------------------------------------------

@pytest.mark.parametrize("kind", CONVEX)
def test_servo_two_vertices_are_the_extreme_samples(kind):
    p = servo_p(W_GRID)
    U = orth(np.ones_like(p), p)
    W = hull(U, kind)
    check_convex(W, U, 2)
    # known answer: barycentric coordinates on [min p, max p]; p is largest at the ends
    lo, hi = p.min(), p.max()
    expected = np.column_stack([(p - lo) / (hi - lo), (hi - p) / (hi - lo)])
    assert np.abs(W - expected).max() <= 1e-12
    # 1/0 at argmax p (domain end) and 0/1 at argmin p (next to ω = 0)
    assert np.abs(W[np.argmax(p)] - [1.0, 0.0]).max() <= 1e-12
    assert np.abs(W[np.argmin(p)] - [0.0, 1.0]).max() <= 1e-12
    # the weight peaking at the domain end comes first
    assert W[0, 0] == pytest.approx(1.0, abs=1e-12)
    assert np.argmax(W[:, 1] >= W[:, 1].max() - 1e-9) in (684, 685)


@pytest.mark.parametrize("kind", CONVEX)
def test_two_vertices_exactly_one_and_zero(kind):
    # asymmetric p: unique extremes, so the weights are exactly 1 and 0 there
    p = servo_p(W_GRID) + 0.01 * W_GRID
    U = orth(np.ones_like(p), p)
    W = hull(U, kind)
    i_max, i_min = int(np.argmax(p)), int(np.argmin(p))
    assert sorted(W[i_max].tolist()) == [0.0, 1.0]
    assert sorted(W[i_min].tolist()) == [0.0, 1.0]
    assert not np.array_equal(W[i_max], W[i_min])


def test_constant_outside_span_is_appended():
    p = servo_p(W_GRID)
    W1 = hull(orth(p), "cno")                    # span(U) ∌ 1: r' = r + 1
    W2 = hull(orth(np.ones_like(p), p), "cno")   # same span([U, 1])
    assert W1.shape == (1370, 2)
    assert np.abs(W1 - W2).max() <= 1e-12
    U = orth(W_GRID, W_GRID ** 2)
    W = hull(U, "cno")
    check_convex(W, U, 3)


def test_constant_inside_span_within_tol():
    x = np.linspace(-1, 1, 50)
    U = orth(np.ones_like(x), x, x ** 2)
    assert hull(U, "cno").shape == (50, 3)
    # tol decides: a tiny perturbation of the constant is "in the span" for a loose tol
    U2 = orth(np.ones_like(x) + 1e-9 * x ** 3, x, x ** 2)
    assert hull(U2, "cno", tol=1e-6).shape == (50, 3)
    assert hull(U2, "snnn", tol=0.0).shape == (50, 4)


# -- r' = 3: minimal enclosing triangles with known answers ------------------------------

def test_triangle_with_interior_points_is_recovered_exactly():
    rng = np.random.default_rng(3)
    V = np.array([[0.0, 0.0], [3.0, 0.5], [1.0, 2.0]])
    B = rng.dirichlet(np.ones(3), size=40)          # interior points, known barycentrics
    vertex_rows = [4, 17, 30]
    for row, k in zip(vertex_rows, range(3)):
        B[row] = np.eye(3)[k]
    P = B @ V
    U = orth(np.ones(len(P)), P[:, 0], P[:, 1])
    for kind in TIGHT:
        W = hull(U, kind)
        check_convex(W, U, 3)
        assert np.abs(W - B).max() <= 1e-12, kind     # columns ordered by vertex row
    W = hull(U, "snnn")
    check_convex(W, U, 3)
    assert simplex_volume(W, P) >= simplex_volume(B, P) * (1 - 1e-12)


@pytest.mark.parametrize("k", [6, 9, 12, 30])
def test_regular_polygon_minimal_triangle(k):
    # the least triangle around a regular k-gon (3 | k) is the equilateral one
    # circumscribing its incircle: area 3√3 r², vertex weights peak at
    # (farthest distance from the opposite side) / (3 r)
    th = 2 * np.pi * np.arange(k) / k + 0.1
    P = np.column_stack([np.cos(th), np.sin(th)]) @ np.array([[2.0, 0.3], [-0.4, 1.0]])
    U = orth(np.ones(k), P[:, 0], P[:, 1])
    W = hull(U, "cno")
    check_convex(W, U, 3)
    r = math.cos(math.pi / k)
    area = 3 * math.sqrt(3) * r * r * abs(np.linalg.det([[2.0, 0.3], [-0.4, 1.0]]))
    assert simplex_volume(W, P) == pytest.approx(area, rel=1e-10)
    far = 2 * r if k % 2 == 0 else r + 1
    assert np.allclose(W.max(axis=0), far / (3 * r), atol=1e-10)
    assert np.all(W.min(axis=0) <= 1e-12)


def test_parabola_arc():
    # rows of [1, x, x²] are points of y = x² on [-1, 1]; the least triangle has its apex
    # at (0, -1/3) and the side y = 1 from -2/√3 to 2/√3: maxima 3/4 (apex, at x = 0)
    # and (2 + √3)/4 (at x = ±1)
    x = np.linspace(-1, 1, 201)
    U = orth(np.ones_like(x), x, x ** 2)
    P = np.column_stack([x, x ** 2])
    W = {kind: hull(U, kind) for kind in CONVEX}
    for kind, Wk in W.items():
        check_convex(Wk, U, 3)
    M = {kind: np.sort(Wk.max(axis=0)) for kind, Wk in W.items()}
    outer = (2 + 3 ** 0.5) / 4
    assert M["cno"] == pytest.approx([0.75, outer, outer], abs=2e-3)
    # symmetric input, symmetric answer: the outer weights mirror each other
    assert np.abs(W["cno"][:, 0] - W["cno"][::-1, 2]).max() <= 1e-9
    # tight hull beats the plain SNNN one: smaller, with larger maxima overall
    assert simplex_volume(W["cno"], P) < simplex_volume(W["snnn"], P)
    assert M["cno"].min() > M["snnn"].min() + 0.05
    assert M["cno"].sum() > M["snnn"].sum() + 0.1
    # ino: minima 0, maxima no smaller than cno's
    assert np.all(W["ino"].min(axis=0) <= 1e-12)
    assert np.all(M["ino"] >= M["cno"] - 1e-9)
    # rno: equal maxima, minima 0 (the inverted-relaxed-normal hull exists here)
    assert np.ptp(M["rno"]) <= 1e-7
    assert np.all(W["rno"].min(axis=0) <= 1e-12)
    assert 0.75 < M["rno"][0] < outer


def test_rectangle_minimal_triangle():
    # a box needs twice its area: the sides touch the far corners (contact at the top of
    # both chains, with an edge parallel to the base there)
    g = np.linspace(0.0, 1.0, 4)
    P = np.array([(x, 2.0 * y) for x in g for y in g]) @ np.array([[1.0, 0.2], [0.0, 1.0]])
    U = orth(np.ones(len(P)), P[:, 0], P[:, 1])
    W = hull(U, "cno")
    check_convex(W, U, 3)
    assert simplex_volume(W, P) == pytest.approx(4.0, rel=1e-12)


# -- r' ≥ 4 ------------------------------------------------------------------------------

def test_cubic_r4_symmetric_and_tight():
    x = np.linspace(-1, 1, 101)
    U = orth(np.ones_like(x), x, x ** 2, x ** 3)
    P = np.column_stack([x, x ** 2, x ** 3])
    Wc, Ws = hull(U, "cno"), hull(U, "snnn")
    check_convex(Wc, U, 4)
    check_convex(Ws, U, 4)
    assert np.all(Wc.min(axis=0) <= 1e-12)
    assert simplex_volume(Wc, P) < 0.5 * simplex_volume(Ws, P)
    # x -> -x maps the point set onto itself: the maxima come in equal pairs
    M = Wc.max(axis=0)
    assert M[0] == pytest.approx(M[3], abs=1e-6) and M[1] == pytest.approx(M[2], abs=1e-6)
    assert M.min() > 0.6 and Ws.max(axis=0).min() < 0.3


def test_box_and_simplex_r4():
    # the least simplex around a d-box has volume d^d / d! times the box (d = 3: 9/2)
    g = np.array([[x, y, z] for x in (0, .5, 1) for y in (0, .5, 1) for z in (0, .5, 1)])
    P = g * [1.0, 2.0, 3.0]
    U = orth(np.ones(len(P)), *P.T)
    W = hull(U, "cno")
    check_convex(W, U, 4)
    assert simplex_volume(W, P) == pytest.approx(4.5 * 6.0, rel=1e-8)
    # a simplex's own vertices, with samples inside it, are recovered
    rng = np.random.default_rng(1)
    V = np.vstack([np.eye(3), np.full(3, (1 - 2.0) / 3)])
    B = rng.dirichlet(np.ones(4), size=50)
    B[[2, 9, 30, 44]] = np.eye(4)
    U = orth(np.ones(50), *(B @ V).T)
    for kind in TIGHT:
        assert np.abs(hull(U, kind) - B).max() <= 1e-9, kind


def test_ino_and_rno_improve_on_cno():
    rng = np.random.default_rng(0)
    U = orth(*rng.normal(size=(5, 60)))            # r' = 6
    Wc, Wi, Wr = (hull(U, k) for k in TIGHT)
    for W in (Wc, Wi, Wr):
        check_convex(W, U, 6)
    Mc, Mi, Mr = (np.sort(W.max(axis=0)) for W in (Wc, Wi, Wr))
    assert np.all(Wi.min(axis=0) <= 1e-12)
    assert np.all(Mi >= Mc - 1e-9) and Mi.sum() > Mc.sum() + 1e-3
    assert np.ptp(Mr) <= 1e-7 and Mr[0] > Mc[0]


# -- general properties ------------------------------------------------------------------

def _basis(seed, n, r, with_const, smooth):
    rng = np.random.default_rng(seed)
    x = np.linspace(0.0, 1.0, n)
    if smooth:
        cols = [np.sin((k + 1) * 2.5 * x + rng.uniform(0, 3)) for k in range(r)]
    else:
        cols = list(rng.normal(size=(r, n)))
    if with_const:
        cols[0] = np.ones(n)
    return orth(*cols)


@settings(max_examples=30, deadline=None, database=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2 ** 32 - 1), n=st.integers(5, 60), r=st.integers(1, 3),
       with_const=st.booleans(), smooth=st.booleans(), kind=st.sampled_from(CONVEX))
def test_properties_random_bases(seed, n, r, with_const, smooth, kind):
    U = _basis(seed, n, r, with_const, smooth)
    r_prime = r if with_const else r + 1
    W = hull(U, kind)
    check_convex(W, U, r_prime)
    assert np.array_equal(W, hull(U.copy(order="F"), kind))        # bit-identical
    if r_prime < 2:
        return
    M = np.sort(W.max(axis=0))
    if kind == "rno":
        assert np.ptp(M) <= 1e-7                                    # equal maxima
    else:
        assert np.all(W.min(axis=0) <= 1e-12)                       # every facet touches
    if kind == "ino":
        assert np.all(M >= np.sort(hull(U, "cno").max(axis=0)) - 1e-9)
    if kind == "cno":
        C = U - U.mean(axis=0)          # affine coordinates of the rows (volume ratios
        P = C @ np.linalg.svd(C)[2][:r_prime - 1].T   # are affine invariant)
        assert simplex_volume(W, P) <= simplex_volume(hull(U, "snnn"), P) * (1 + 1e-9)


def test_deterministic_and_fresh_output():
    U = _basis(1, 80, 3, False, True)
    for kind in CONVEX:
        W1, W2 = hull(U, kind), hull(U, kind)
        assert np.array_equal(W1, W2)
        W1[0, 0] = 123.0
        assert not np.array_equal(W1, hull(U, kind))


def test_exactly_r_prime_points_gives_identity():
    P = np.array([[0.0, 0.0], [1.0, 0.0], [0.2, 1.0]])
    U = orth(np.ones(3), P[:, 0], P[:, 1])
    for kind in TIGHT:                       # the points are the vertices
        assert np.abs(hull(U, kind) - np.eye(3)).max() <= 1e-12
    check_convex(hull(U, "snnn"), U, 3)


def test_constant_only_basis():
    U = np.full((7, 1), 1 / math.sqrt(7))
    for kind in CONVEX:
        assert np.array_equal(hull(U, kind), np.ones((7, 1)))


def test_orthonormal_returns_a_copy_of_u():
    U = _basis(2, 30, 2, True, False)
    W = hull(U, "orthonormal")
    assert np.array_equal(W, U) and W is not U
    assert HULL_KINDS == ("snnn", "cno", "ino", "rno", "orthonormal")


def test_default_kind_is_cno():
    U = _basis(4, 40, 2, False, True)
    assert np.array_equal(hull(U), hull(U, "cno"))


@pytest.mark.parametrize("U, kind, tol, word", [
    (np.ones(5), "cno", 1e-12, "U"),                                # 1-D
    (np.ones((2, 2, 2)), "cno", 1e-12, "U"),                        # 3-D
    (np.array([[1.0, np.nan], [0.0, 1.0], [1.0, 1.0]]), "cno", 1e-12, "U"),
    (np.array([[1.0, np.inf], [0.0, 1.0], [1.0, 1.0]]), "cno", 1e-12, "U"),
    (np.zeros((0, 2)), "cno", 1e-12, "U"),
    (np.eye(3)[:2], "cno", 1e-12, "U"),                             # n = 2 < r = 3
    (np.ones((4, 2)), "cno", 1e-12, "U"),                           # rank deficient
    (np.eye(4)[:, :2], "hexagon", 1e-12, "kind"),
    (np.eye(4)[:, :2], None, 1e-12, "kind"),
    (np.eye(4)[:, :2], "cno", -1.0, "tol"),
    (np.eye(4)[:, :2], "cno", float("nan"), "tol"),
    (np.eye(4)[:, :2], "cno", "small", "tol"),
])
def test_invalid_input_names_the_argument(U, kind, tol, word):
    with pytest.raises(HullError, match=rf"^{word}:"):
        hull(U, kind, tol=tol)


def test_hull_error_is_a_value_error():
    assert issubclass(HullError, ValueError)
