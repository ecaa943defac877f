"""Per-vertex pole placement and the blended law, against the published gains."""

import numpy as np
import pytest

from tpgen.control.design import blend_gain, control_law, place
from tpgen.errors import DesignError

POLES = [-1.0, -1750.0, -2500.0]
K_LIN = [94.6970, 88.7573, 1.6189]
K_2 = [94.6970, 359.0732, -4.0345]


def test_published_gains_to_printed_digits(preset):
    K = preset.ctrl.gains
    assert np.round(K[0, 0], 4).tolist() == K_LIN
    assert np.round(K[1, 0], 4).tolist() == K_2


def test_closed_loop_poles_of_every_vertex(preset):
    for r in range(2):
        V = preset.model.vertices[r]
        cl = np.sort(np.linalg.eigvals(V[:, :3] - V[:, 3:] @ preset.ctrl.gains[r]).real)
        assert cl == pytest.approx(sorted(POLES), rel=1e-9)


def test_mimo_with_repeated_poles():
    A = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, -2.0, -3.0]])
    B = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    K = place(A, B, [-2.0, -2.0, -5.0])
    assert K.shape == (2, 3)
    assert np.sort(np.linalg.eigvals(A - B @ K).real) == pytest.approx([-5, -2, -2], abs=1e-6)


def test_complex_poles():
    A = np.array([[0.0, 1.0], [2.0, -1.0]])
    B = np.array([[0.0], [1.0]])
    K = place(A, B, [-1 + 2j, -1 - 2j])
    ev = np.sort_complex(np.linalg.eigvals(A - B @ K))
    assert ev == pytest.approx(np.array([-1 - 2j, -1 + 2j]), abs=1e-9)


def test_uncontrollable_vertex_is_reported():
    A = np.diag([-1.0, -2.0])
    B = np.array([[1.0], [0.0]])
    with pytest.raises(DesignError, match="uncontrollable"):
        place(A, B, [-3.0, -4.0], label="vertex 2")


def test_single_input_takes_any_pole_multiplicity():
    A = np.array([[0.0, 1.0], [0.0, 0.0]])
    B = np.array([[0.0], [1.0]])
    # double integrator, (s + 1)²: the unique gain of Ackermann's formula is [1, 2]
    assert place(A, B, [-1.0, -1.0]) == pytest.approx(np.array([[1.0, 2.0]]), abs=1e-12)


def test_repeated_poles_on_the_servo_vertices(preset):
    # Ackermann on the balanced vertex: the characteristic polynomial is (s + 300)³
    for r in range(2):
        V = preset.model.vertices[r]
        A, B = V[:, :3], V[:, 3:]
        K = place(A, B, [-300.0] * 3)
        assert np.poly(A - B @ K) == pytest.approx(np.poly([-300.0] * 3), rel=1e-9)


def test_pole_pairs_as_re_im_from_the_config():
    from tpgen.model.config import PRESETS, config_from_dict
    from tpgen.pipeline import design_servo
    import copy
    raw = copy.deepcopy(PRESETS["dc-servo"])
    raw["control"]["poles"] = [-40.0, [-600.0, 300.0], [-600.0, -300.0]]
    d = design_servo(config_from_dict(raw))
    want = np.sort_complex(np.array([-40.0, -600 + 300j, -600 - 300j]))
    for cl in d.ctrl.closed_loop_poles:
        assert cl == pytest.approx(want, abs=1e-6)


def test_impossible_pole_sets():
    A = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, -2.0, -3.0]])
    B = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    with pytest.raises(DesignError, match="repeated"):
        place(A, B, [-2.0, -2.0, -2.0])       # two inputs: multiplicity 3 > rank(B) = 2
    A = np.array([[0.0, 1.0], [0.0, 0.0]])
    B = np.array([[0.0], [1.0]])
    with pytest.raises(DesignError, match="poles"):
        place(A, B, [-1.0])
    with pytest.raises(DesignError, match="conjugate"):
        place(A, B, [-1 + 1j, -2.0])


def test_blended_gain_and_saturation(preset):
    m, c = preset.model, preset.ctrl
    # at |ω| = 4 only vertex 1, at ω = 0.0029 only vertex 2, in between a convex blend
    assert blend_gain(m, c, [4.0])[0] == pytest.approx(K_LIN, abs=1e-4)
    assert blend_gain(m, c, [0.0029218407596784957])[0] == pytest.approx(K_2, abs=1e-4)
    w = m.weight([0.5])[0]
    assert blend_gain(m, c, [0.5])[0] == pytest.approx(w[0] * c.gains[0, 0] + w[1] * c.gains[1, 0])
    assert control_law(m, c, [0.0], [-10.0, 0.0, 0.0]) == pytest.approx([22.0])
    assert control_law(m, c, [0.0], [10.0, 0.0, 0.0]) == pytest.approx([-22.0])


def test_integral_design_places_the_augmented_poles(preset):
    """With integral action the gains act on (e, ω, i, z), ż = e: every vertex of the
    augmented model gets the four requested poles, and the certificate machinery works
    on that model unchanged."""
    from tpgen.control.design import Designed, design, integral_model
    from tpgen.pipeline import certify_servo
    m = integral_model(preset.model)
    assert m.vertices.shape[-2:] == (4, 5)
    V = m.vertices.reshape(-1, 4, 5)
    assert np.array_equal(V[:, :3, :3], preset.model.vertices.reshape(-1, 3, 4)[:, :, :3])
    assert np.all(V[:, 3, :] == [1, 0, 0, 0, 0]) and np.all(V[:, :3, 3] == 0)
    poles = [-3.0, -5.0, -1750.0, -2500.0]
    c = design(preset.model, poles, 22.0, integral=True)
    assert c.integral and c.gains.shape == (2, 1, 4)
    for (A, B), K in zip(((v[:, :4], v[:, 4:]) for v in V), c.gains.reshape(-1, 1, 4)):
        assert np.sort(np.linalg.eigvals(A - B @ K).real) == pytest.approx(sorted(poles),
                                                                            rel=1e-6)
    d = Designed(cfg=preset.cfg, model=preset.model, ctrl=c)
    assert d.design_model.vertices.shape[-2:] == (4, 5)
    cert = certify_servo(d)
    assert cert.frozen.continuous_stable and cert.frozen.sampled_stable
    back = type(c).from_dict(c.to_dict())
    assert back.integral and np.array_equal(back.gains, c.gains)
    assert "integral" not in preset.ctrl.to_dict()       # regulation manifests unchanged
