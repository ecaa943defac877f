"""Stability certificate of the blended loop: verdicts checked by independent arguments."""

import copy
import dataclasses
from fractions import Fraction

import numpy as np
import pytest

from tpgen.control import certify
from tpgen.model.config import PRESETS, config_from_dict
from tpgen.control.lmi import flat_vertices
from tpgen.pipeline import certify_servo, design_servo


def lmi_preset(**control):
    raw = copy.deepcopy(PRESETS["dc-servo"])
    del raw["control"]["poles"]
    raw["control"].update(method="lmi", decay_rate=0.5, input_bound=22.0,
                          initial_radius=0.1, **control)
    return config_from_dict(raw)


@pytest.fixture(scope="module")
def preset_cert(preset):
    return certify_servo(preset)


@pytest.fixture(scope="module")
def lmi_designed():
    return design_servo(lmi_preset())


# -- exact arithmetic: an argument independent of numpy's eigenvalues and of any solver --

def _exact(M):
    return [[Fraction(float(v)) for v in row] for row in np.asarray(M)]


def _inv3(M):
    a, b, c = M[0]
    d, e, f = M[1]
    g, h, i = M[2]
    det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
    adj = [[e * i - f * h, c * h - b * i, b * f - c * e],
           [f * g - d * i, a * i - c * g, c * d - a * f],
           [d * h - e * g, b * g - a * h, a * e - b * d]]
    return [[x / det for x in row] for row in adj]


def _hurwitz3(M) -> bool:
    """Routh–Hurwitz for det(sI − M) = s³ + a2 s² + a1 s + a0, in exact rationals."""
    tr = M[0][0] + M[1][1] + M[2][2]
    minors = (M[0][0] * M[1][1] - M[0][1] * M[1][0] + M[0][0] * M[2][2] - M[0][2] * M[2][0]
              + M[1][1] * M[2][2] - M[1][2] * M[2][1])
    det = (M[0][0] * (M[1][1] * M[2][2] - M[1][2] * M[2][1])
           - M[0][1] * (M[1][0] * M[2][2] - M[1][2] * M[2][0])
           + M[0][2] * (M[1][0] * M[2][1] - M[1][1] * M[2][0]))
    a2, a1, a0 = -tr, minors, -det
    return a2 > 0 and a0 > 0 and a2 * a1 > a0


def test_published_gains_are_not_certified_and_exact_arithmetic_agrees(preset, preset_cert):
    c = preset_cert
    assert c.verdict == "not certified" and c.decay_rate is None
    assert "no common quadratic Lyapunov function exists" in c.continuous.reason
    # Independent proof: if P were a CQLF of H1 and H2, then for every t > 0
    # (H1 + t H2⁻¹)ᵀP + P(H1 + t H2⁻¹) < 0, so H1 + t H2⁻¹ would be Hurwitz. Exact
    # rational Routh–Hurwitz on the float matrices finds a t where it is not.
    A, B = flat_vertices(preset.model.vertices)
    K = preset.ctrl.gains.reshape(2, 1, 3)
    H1, H2 = (_exact(A[r] - B[r] @ K[r]) for r in range(2))
    assert _hurwitz3(H1) and _hurwitz3(H2)          # both vertex loops are stable
    H2i = _inv3(H2)
    ts = [Fraction(10) ** e for e in range(-3, 10)]
    bad = [t for t in ts
           if not _hurwitz3([[H1[i][j] + t * H2i[i][j] for j in range(3)] for i in range(3)])]
    assert bad, "expected a t > 0 with H1 + t inv(H2) not Hurwitz"
    # and the frozen loop is stable everywhere on the grid (stable, not certified)
    assert c.frozen.continuous_stable and c.frozen.sampled_stable
    assert c.frozen.points == 1370


def test_lmi_design_of_the_preset_is_certified_with_a_checkable_P(lmi_designed):
    d = lmi_designed
    c = certify_servo(d)
    assert c.verdict == "certified"
    A, B = flat_vertices(d.model.vertices)
    K = d.ctrl.gains.reshape(2, 1, 3)
    # the design's 0.5 1/s assumes matched weights; the certificate holds for any
    # mismatch, so it is bounded by the slowest loop A_r - B_r K_s (-0.5002 1/s)
    slowest = min(-np.linalg.eigvals(A[r] - B[r] @ K[s]).real.max()
                  for r in range(2) for s in range(2))
    assert 0.99 * slowest <= c.decay_rate < slowest
    # continuous: every pair's condition with the reported P, by numpy
    P = np.array(c.continuous.to_dict()["P"])
    a = c.continuous.decay_rate
    Dn = np.diag(1 / np.sqrt(np.diag(P)))           # congruence for a well-scaled check
    for r in range(2):
        for q in range(2):
            H = A[r] - B[r] @ K[q]
            L = Dn @ (H.T @ P + P @ H + 2 * a * P) @ Dn
            assert np.linalg.eigvalsh((L + L.T) / 2).max() < 0
    # sampled: G_rrᵀ P G_rr < ρ² P at the vertices of the ZOH loop
    Ps = np.array(c.sampled.to_dict()["P"])
    rho = c.sampled.rho
    Phi, Gam = certify.zoh(A, B, d.cfg.control.sample_time)
    Ds = np.diag(1 / np.sqrt(np.diag(Ps)))
    for r in range(2):
        G = Phi[r] - Gam[r] @ K[r]
        L = Ds @ (G.T @ Ps @ G - rho ** 2 * Ps) @ Ds
        assert np.linalg.eigvalsh((L + L.T) / 2).max() < 0
    assert c.sampled.decay_rate == pytest.approx(-np.log(rho) / 5e-5)


def test_lmi_preset_converges_in_nm_tp_from_the_published_state(lmi_designed):
    from tpgen.control.simulate import run_case
    r = run_case(lmi_designed.cfg, lmi_designed.model, lmi_designed.ctrl, "nm-tp",
                 duration=8.0)
    assert abs(r.x[-1, 0]) < 0.01 * 0.1 and np.all(np.isfinite(r.x))
    assert np.abs(r.u).max() <= 22.0


def test_lmi_input_bound_holds_from_the_worst_state_on_the_sphere(lmi_designed):
    from tpgen.control.simulate import run_case
    d = lmi_designed
    phi, mu = 0.1, 22.0
    K = d.ctrl.gains.reshape(2, 3)
    r = int(np.argmax(np.linalg.norm(K, axis=1)))
    v = K[r] / np.linalg.norm(K[r])                     # largest |K x0| on the sphere
    peak = 0.0
    for x0 in (phi * v, -phi * v, np.array([-phi, 0, 0])):
        sim = dataclasses.replace(d.cfg.simulation, x0=tuple(x0))
        cfg = dataclasses.replace(d.cfg, simulation=sim)
        res = run_case(cfg, d.model, d.ctrl, "nm-tp", duration=2.0)
        peak = max(peak, float(np.abs(res.u).max()))
    assert 0.5 * mu < peak <= mu


def test_unstable_sampling_is_seen_by_the_frozen_view(preset):
    fz = certify.frozen_view(preset.model, preset.ctrl.gains, 0.01)
    assert not fz.sampled_stable and fz.sampled_max_abs > 1
    assert fz.continuous_stable


def test_obstruction_only_when_no_cqlf():
    # a pair with a common P = I: both symmetric negative definite
    assert certify.cqlf_obstruction(-np.eye(2), np.array([[-2.0, 0.5], [0.5, -1.0]])) is None
    # a classic pair without a CQLF: each is Hurwitz, a convex combination is not
    H1 = np.array([[-1.0, 10.0], [0.0, -1.0]])
    H2 = np.array([[-1.0, 0.0], [10.0, -1.0]])
    ob = certify.cqlf_obstruction(H1, H2)
    assert ob is not None and ob["eigenvalue"] > 0


def test_two_parameter_model_certificate():
    """N = 2: a mass–spring–damper with stiffness and damping scheduled separately."""
    import tpgen
    from tpgen.control.design import design_lmi
    from tpgen.control.lmi import LMISpec

    def S(p):
        k, c = 1.0 + 0.5 * np.sin(p[0]), 0.2 + 0.1 * p[1] ** 2
        return np.array([[0.0, 1.0, 0.0], [-k, -c, 1.0]])
    m = tpgen.transform(S, [(-1.0, 1.0), (-1.0, 1.0)], [21, 21], hull="cno")
    assert m.vertices.shape[:2] == (2, 2)
    ctrl = design_lmi(m, LMISpec(decay_rate=1.0), u_max=10.0)
    c = certify.certify(m, ctrl.gains, 0.01)
    # the bisection resolves the decay rate to 10⁻⁴ of its bracket
    assert c.verdict == "certified" and c.continuous.decay_rate >= 1.0 * (1 - 1e-3)
    assert 0.9 < c.sampled.decay_rate              # the ZOH at T = 0.01 s costs a little
    assert c.frozen.points == 441 and c.frozen.continuous_max_real < -1.0
