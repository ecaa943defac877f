"""TP model transformation: the published figures and a 2-parameter system with known ranks."""

import numpy as np
import pytest

from tpgen.errors import TransformError
from tpgen.tp.hull import HULL_KINDS
from tpgen.tp.transform import transform

A0 = np.array([[0.0, 1.0, 0.5], [-2.0, -3.0, 1.0]])
A1 = np.array([[1.0, 0.0, 0.0], [0.0, 2.0, -1.0]])
A2 = np.array([[0.0, 0.0, 3.0], [1.0, 0.0, 0.0]])
A3 = np.array([[0.0, 0.5, 0.0], [0.0, 0.0, 1.0]])
DOM = [(-1.0, 2.0), (0.5, 3.0)]


def S2(p):
    """S(p) = A0 + p1 A1 + p2² A2 + p1 p2² A3: ranks (2, 2) exactly."""
    p1, p2 = p
    return A0 + p1 * A1 + p2 ** 2 * A2 + p1 * p2 ** 2 * A3


def S2_vec(P):
    P = np.asarray(P)
    p1, p2 = P[:, 0, None, None], P[:, 1, None, None]
    return A0 + p1 * A1 + p2 ** 2 * A2 + p1 * p2 ** 2 * A3


S2_vec.vectorized = True


# -- the published example ------------------------------------------------------------

def test_preset_singular_values(preset):
    sv = preset.model.singular_values[0]
    assert preset.model.ranks == (2,)
    assert sv[0] == pytest.approx(197.32e3, rel=5e-3)
    assert sv[1] == pytest.approx(10.61e3, rel=5e-3)
    assert np.all(sv[2:] <= 1e-10 * sv[0])
    assert len(sv) == 12                     # unfolding 1370 × (3·4)


def test_preset_vertices(preset):
    V = preset.model.vertices
    assert V.shape == (2, 3, 4)
    assert V[0, 1, 1] == pytest.approx(-20.2, rel=5e-3)
    assert V[1, 1, 1] == pytest.approx(-6239, rel=5e-3)
    for r in range(2):
        assert np.allclose(V[r, :, 3], [0, 0, 1100], rtol=1e-9, atol=1e-6)
        assert np.allclose(V[r, 1, 2], 42) and np.allclose(V[r, 2, 1:3], [-4600, -2450])


def test_preset_weights_extremes(preset):
    m = preset.model
    W = m.grid_weights[0]
    assert W[0] == pytest.approx([1, 0], abs=1e-12)       # ω = −4: vertex 1 only
    assert W[685] == pytest.approx([0, 1], abs=1e-12)     # ω = +0.0029: vertex 2 only
    w = m.weight([0.0])[0]                                # between ±0.0029: flat
    assert w == pytest.approx([0, 1], abs=1e-12)


def test_preset_samples_only_the_varying_element(preset):
    # one evaluation at the base point plus 1370 for element (1, 1); none for the rest
    assert preset.model.evaluations == 1 + 1370


# -- a 2-parameter system with known ranks --------------------------------------------

@pytest.mark.parametrize("hull", [h for h in HULL_KINDS if h != "orthonormal"])
def test_hull_properties_and_exact_reconstruction(hull):
    m = transform(S2_vec, DOM, [31, 27], hull=hull)
    assert m.ranks == (2, 2)
    for W in m.grid_weights:
        assert W.min() >= -1e-12
        assert np.allclose(W.sum(axis=1), 1.0, atol=1e-12)
    G1, G2 = np.meshgrid(m.grid[0], m.grid[1], indexing="ij")
    P = np.column_stack([G1.ravel(), G2.ravel()])
    exact = S2_vec(P)
    approx = m.evaluate_batch(P)
    assert np.max(np.abs(approx - exact)) <= 1e-9 * np.max(np.abs(exact))


def test_orthonormal_bases():
    m = transform(S2_vec, DOM, [31, 27], hull="orthonormal")
    for W in m.grid_weights:
        assert np.allclose(W.T @ W, np.eye(W.shape[1]), atol=1e-12)


def test_weight_and_evaluate_between_grid_points():
    m = transform(S2_vec, DOM, [31, 27], hull="cno")
    p = np.array([0.37, 1.91])                       # not a grid point
    ws = m.weight(p)
    for n in range(2):
        g = m.grid[n]
        k = int(np.searchsorted(g, p[n])) - 1
        t = (p[n] - g[k]) / (g[k + 1] - g[k])
        assert 0 < t < 1
        want = (1 - t) * m.grid_weights[n][k] + t * m.grid_weights[n][k + 1]
        assert ws[n] == pytest.approx(want, abs=1e-14)
    S_tp = np.einsum("i,j,ijrc->rc", ws[0], ws[1], m.vertices)
    assert m.evaluate(p) == pytest.approx(S_tp, abs=1e-12)
    # p1 enters linearly (exact between grid points); p2² has the linear-interpolation
    # error h²/4 · |A2 + p1 A3| ≤ 0.0962²/4 · 5 = 0.0116
    assert np.max(np.abs(m.evaluate(p) - S2(p))) < 0.0116
    # clamped outside the domain
    assert m.weight([5.0, -1.0])[0] == pytest.approx(m.grid_weights[0][-1])
    assert m.weight([5.0, -1.0])[1] == pytest.approx(m.grid_weights[1][0])


def test_error_figure_is_seeded_and_small():
    a = transform(S2_vec, DOM, [31, 27])
    b = transform(S2_vec, DOM, [31, 27])
    assert a.error == b.error
    # bounded by the p2² interpolation error (see above), and not zero
    assert 1e-4 < a.error["max"] < 0.0116 and a.error["mean"] < a.error["max"]


def test_per_point_callable_gives_the_same_model():
    a = transform(S2_vec, DOM, [11, 9])
    b = transform(S2, DOM, [11, 9])
    assert np.allclose(a.vertices, b.vertices, atol=1e-10)
    assert np.allclose(a.grid_weights[0], b.grid_weights[0], atol=1e-12)


def test_sampling_is_per_element():
    calls = []

    def S(p):
        calls.append(1)
        return S2(p)
    m = transform(S, DOM, [41, 37], error_points=0)
    full = 41 * 37
    # elements depending on p1 only, on p2 only, on both: sub-grids, not the full grid
    # (here every varying element depends on both except A1's, so at most one full grid)
    assert m.ranks == (2, 2)
    assert len(calls) <= full + 41 + 37 + 80

    def S_sep(p):                 # no element depends on both parameters
        calls.append(1)
        return A0 + p[0] * A1 + p[1] ** 2 * A2
    calls.clear()
    m = transform(S_sep, DOM, [401, 301], error_points=0)
    assert len(calls) < 401 + 301 + 100     # probes + two sub-grids, never 401·301
    assert m.ranks == (2, 2)


def test_keep_and_tol():
    m = transform(S2_vec, DOM, [21, 21], keep=[1, 2], hull="snnn")
    assert m.ranks == (1, 2)
    # a rank-1 basis does not span the constant: the hull adds it (2 weights)
    assert m.vertices.shape[:2] == (2, 2)
    m = transform(S2_vec, DOM, [21, 21], tol=0.5)     # σ2/σ1 = 0.30 and 0.15 < 0.5
    assert m.ranks == (1, 1)


@pytest.mark.parametrize("kwargs, key", [
    (dict(domain=[(1.0, 1.0)], grid=[5]), "domain[0]"),
    (dict(domain=[(2.0, 1.0)], grid=[5]), "domain[0]"),
    (dict(domain=[(0.0, 1.0)], grid=[1]), "grid[0]"),
    (dict(domain=[(0.0, 1.0)], grid=[10 ** 6]), "grid[0]"),
    (dict(domain=[(0.0, 1.0)], grid=[5, 5]), "grid"),
    (dict(domain=[(0.0, 1.0)], grid=[5], hull="xyz"), "hull"),
    (dict(domain=[(0.0, 1.0)], grid=[5], tol=2.0), "tol"),
])
def test_bad_arguments(kwargs, key):
    with pytest.raises(TransformError) as e:
        transform(lambda p: np.eye(2) * p[0], **kwargs)
    assert e.value.key == key


def test_non_finite_model_is_reported():
    with pytest.raises(TransformError, match="non-finite"):
        transform(lambda p: np.array([[np.inf if p[0] == 0 else 1.0 / p[0]]]),
                  [(-1.0, 1.0)], [3])
