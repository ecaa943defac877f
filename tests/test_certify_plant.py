"""The certificate holds for the plant: any weight mismatch, the C's forward-Euler
integrator, a search that finds P where one exists, and the ultimate bound (issue 20).

Each test was checked to fail against the previous certify.py (relaxed Tanaka–Wang
conditions, ZOH integrator, absolute margins); the comment of each says how.
"""

import copy
import tomllib
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg as sl

from tpgen.control import certify as C
from tpgen.control.lmi import flat_vertices, gen_max_eig
from tpgen.model.config import config_from_dict, load_config
from tpgen.model.servo import servo_lpv
from tpgen.pipeline import design_servo
from tpgen.tp.transform import TPModel

ROOT = Path(__file__).resolve().parents[1]


def one_param_model(V: np.ndarray) -> TPModel:
    """A TP model with vertices V (2, k, k + m) and weights (1 − p, p) on [0, 1]."""
    g = np.linspace(0.0, 1.0, 11)
    return TPModel(domain=[(0.0, 1.0)], grid=[g], singular_values=[np.ones(2)],
                   ranks=(2,), hull="test", vertices=np.asarray(V, dtype=float),
                   grid_weights=[np.stack([1 - g, g], axis=1)], bases=[])


def recheck(cert, A, B, K, T, euler_c=None):
    """numpy, independently of certify.py: P > 0 and every H_rs inequality at the
    certified α; the sampled P contracts every G = Φ(θ) − Γ(θ) K_s by ρ, θ on the
    lattice j/8 of the edge (R = 2), (Φ, Γ) by scipy's expm (Euler z with euler_c)."""
    P = cert.continuous.P
    assert np.linalg.eigvalsh(P).min() > 0
    a = cert.continuous.decay_rate
    for r in range(len(A)):
        for s in range(len(A)):
            H = A[r] - B[r] @ K[s]
            assert gen_max_eig(H.T @ P + P @ H + 2 * a * P, P) < 0
    Ps, rho = cert.sampled.P, cert.sampled.rho
    assert np.linalg.eigvalsh(Ps).min() > 0
    for th in np.linspace(0, 1, 9):
        At, Bt = (1 - th) * A[0] + th * A[1], (1 - th) * B[0] + th * B[1]
        for s in range(2):
            G = euler_loop(At, Bt, K[s], T, euler_c)
            assert np.sqrt(gen_max_eig(G.T @ Ps @ G, Ps)) <= rho * (1 + 1e-12)


def euler_loop(A, B, K, T, c=None):
    """Φ − ΓK: the ZOH of (A, B), or, with c, the servo part by ZOH and z by Euler."""
    k, m = A.shape[0], B.shape[1]
    n = k if c is None else k - 1
    Z = np.zeros((n + m, n + m))
    Z[:n, :n], Z[:n, n:] = A[:n, :n] * T, B[:n] * T
    E = sl.expm(Z)
    Phi, Gam = np.eye(k), np.zeros((k, m))
    Phi[:n, :n], Gam[:n] = E[:n, :n], E[:n, n:]
    if c is not None:
        Phi[n, :n] = T * c
        Phi[n, n] = 1.0
    return Phi - Gam @ K


@pytest.fixture(scope="module")
def lqr_case():
    # LQR per vertex of the preset, Q = I (3), R = 1: the loops have a pole at
    # −0.0027 1/s. The previous certify() said "infeasible" here (absolute margins
    # 1e-6 × s ≈ 0.008 1/s larger than the decay rate itself).
    d = design_servo(load_config("dc-servo"))
    A, B = flat_vertices(d.model.vertices)
    K = np.stack([B[r].T @ sl.solve_continuous_are(A[r], B[r], np.eye(3), np.eye(1))
                  for r in range(2)])
    return d, A, B, K


def test_lqr_gains_on_the_preset_vertices_are_certified(lqr_case):
    d, A, B, K = lqr_case
    c = C.certify(d.model, K.reshape(d.ctrl.gains.shape), 5e-5)
    ub = min(-np.linalg.eigvals(A[r] - B[r] @ K[s]).real.max()
             for r in range(2) for s in range(2))
    assert c.certified
    # the α = 0.002 exists; the search comes within 1 % of the slowest loop
    assert 0.99 * ub <= c.continuous.decay_rate < ub and ub < 0.003
    assert 0.99 * ub <= c.sampled.decay_rate
    recheck(c, A, B, K, 5e-5)


def test_mismatched_weights_the_relaxed_conditions_overclaim():
    # b ∈ [1, 2], K_r = [4, 4]/b_r: every matched blend has the double pole −2, but the
    # plant at b = 1 with the gain of b = 2 has s² + 2s + 2 (decay 1). The relaxed
    # conditions certified 1.38 1/s here (checked against the previous certify.py).
    A0 = np.array([[0.0, 1.0], [0.0, 0.0]])
    V = np.stack([np.hstack([A0, [[0.0], [b]]]) for b in (1.0, 2.0)])
    K = np.stack([np.array([[4.0, 4.0]]) / b for b in (1.0, 2.0)])
    c = C.certify(one_param_model(V), K, 1e-3)
    worst = max(np.linalg.eigvals(A0 - np.array([[0.0], [bp]]) @
                                  ((1 - t) * K[0] + t * K[1])).real.max()
                for bp in np.linspace(1, 2, 21) for t in np.linspace(0, 1, 21))
    assert worst == pytest.approx(-1.0)
    assert c.certified and 0.95 <= c.continuous.decay_rate <= -worst
    assert c.sampled.decay_rate <= -worst
    A, B = flat_vertices(V)
    recheck(c, A, B, K, 1e-3)


def test_small_servo_is_not_certified_because_a_mismatched_loop_diverges():
    # The previous certify.py certified this example at 8.57 1/s; with the gain of
    # vertex 2 at vertex 1 the loop has an eigenvalue with Re > 0.
    d = design_servo(load_config(ROOT / "examples" / "small_servo.toml"))
    A, B = flat_vertices(d.model.vertices)
    K = d.ctrl.gains.reshape(2, 1, 3)
    assert np.linalg.eigvals(A[0] - B[0] @ K[1]).real.max() > 1.0
    c = C.certify(d.model, d.ctrl.gains, d.cfg.control.sample_time)
    assert not c.certified and "mismatched continuous loop" in c.continuous.reason


def test_integral_sampled_certificate_uses_the_c_forward_euler_integrator():
    # my_motor_tuned with integral action at Ts = 1 ms (the case). The previous
    # certificate's P, ρ = 0.99038 were for the ZOH of z' = e; its P contracts the C's
    # Euler loop only by 0.99087 (> ρ), so the Euler check below failed on it.
    raw = tomllib.loads((ROOT / "examples" / "my_motor_tuned.toml").read_text())
    raw["control"].update(integral=True, sample_time=1e-3)
    d = design_servo(config_from_dict(raw))
    T = 1e-3
    c = C.certify(d.design_model, d.ctrl.gains, T)
    A, B = flat_vertices(d.design_model.vertices)
    K = d.ctrl.gains.reshape(2, 1, 4)
    e1 = np.array([1.0, 0.0, 0.0])
    recheck(c, A, B, K, T, euler_c=e1)
    assert c.integral and c.certified
    # the explicit closed loop: ρ is at least every Euler loop's spectral radius
    rad = max(np.abs(np.linalg.eigvals(euler_loop(A[r], B[r], K[s], T, e1))).max()
              for r in range(2) for s in range(2))
    assert rad <= c.sampled.rho < 1
    assert c.sampled.decay_rate == pytest.approx(-np.log(c.sampled.rho) / T, rel=1e-9)
    s = c.summary()
    assert s["rho"] == c.sampled.rho and np.allclose(s["P"], c.sampled.P)
    assert s["decay_rate"] == min(c.continuous.decay_rate, c.sampled.decay_rate)


def test_dc_servo_lmi_on_a_polytope_holding_the_plant_claims_no_more_than_it_decays():
    # The design (uniform grid: ω = 0 missed, a22(0) = −9425.6 outside the
    # vertices). On its own TP vertices it is certified at ≈ 0.51 1/s; the plant's frozen
    # loop at ω = 0 decays at 0.33–0.34 1/s. On the polytope enclosing the plant's A(ω)
    # (a22 over a dense grid with ω = 0) the certificate must not exceed it. The previous
    # certify.py passes this too: the over-claim came from the polytope missing ω = 0
    # (inclusion), not from the relaxed conditions. Checked to fail with an unsound
    # verification (a verified rate 0.2 1/s too high) and with the TP model's vertices.
    raw = tomllib.loads((ROOT / "examples" / "dc_servo_lmi.toml").read_text())
    raw["tp"].update(grid="uniform", hull="cno")
    d = design_servo(config_from_dict(raw))
    S = servo_lpv(d.cfg.servo)
    w = np.concatenate([np.linspace(-4, 4, 4001), [0.0]])
    M = np.asarray(S(w[:, None]))
    vary = np.argwhere(np.ptp(M, axis=0) > 0)
    assert vary.tolist() == [[1, 1]]                  # only a22 varies with ω
    V = d.model.vertices.copy()
    V[0, 1, 1], V[1, 1, 1] = M[:, 1, 1].max(), M[:, 1, 1].min()
    assert d.model.vertices[1, 1, 1] > M[:, 1, 1].min() + 3000   # the TP model misses it
    enc = copy.copy(d.model)
    enc.vertices = V
    K = d.ctrl.gains.reshape(2, 1, 3)
    Kw = np.einsum("r,rij->ij", d.model.weight([0.0])[0], K)
    M0 = np.asarray(S(np.array([[0.0]])))[0]
    plant = -np.linalg.eigvals(M0[:, :3] - M0[:, 3:] @ Kw).real.max()
    own = C.certify(d.model, d.ctrl.gains, d.cfg.control.sample_time)
    assert own.certified and own.decay_rate > plant + 0.1
    c = C.certify(enc, d.ctrl.gains, d.cfg.control.sample_time)
    assert c.certified and c.decay_rate <= plant
    A, B = flat_vertices(V)
    recheck(c, A, B, K, d.cfg.control.sample_time)


def test_ultimate_bound_of_a_first_order_loop_is_its_steady_state():
    # x' = −x + b (u_law + d), K = 0: |x| settles at b·δ; the bound is exact when ρ is
    # e^{−T} (the certificate's P is then any scalar). Checked to fail with the ball
    # computed from P instead of P⁻¹ and with 1 + ρ in the denominator.
    b, T, du = 3.0, 1e-3, 0.05
    one = TPModel(domain=[(0.0, 1.0)], grid=[np.linspace(0, 1, 3)],
                  singular_values=[np.ones(1)], ranks=(1,), hull="test",
                  vertices=np.array([[[-1.0, b]]]), grid_weights=[np.ones((3, 1))],
                  bases=[])
    c = C.certify(one, np.zeros((1, 1, 1)), T)
    assert c.certified and c.sampled.rho == pytest.approx(np.exp(-T), rel=1e-9)
    fl = C.ultimate_bound(c, one, du, T)
    assert fl["ball"][0] == pytest.approx(b * du, rel=1e-4)
    assert fl["V"] == pytest.approx(c.sampled.P[0, 0] * (b * du) ** 2, rel=1e-4)
    assert C.ultimate_bound(c, one, 0.0, T)["ball"] == [0.0]


def test_ultimate_bound_contains_the_worst_disturbed_trajectory():
    # x'' + 2x' + 100x = u + d with K = 0: the greedy worst d = δ sign(Γ'P G x) from
    # x = 0 must stay inside V <= V* and inside the per-state ball, and reach a good
    # part of it (the bound is not vacuous). Checked to fail with the ball computed from
    # P instead of P⁻¹.
    T, du = 1e-3, 0.1
    V = np.array([[[0.0, 1.0, 0.0], [-100.0, -2.0, 1.0]]])
    one = TPModel(domain=[(0.0, 1.0)], grid=[np.linspace(0, 1, 3)],
                  singular_values=[np.ones(1)], ranks=(1,), hull="test", vertices=V,
                  grid_weights=[np.ones((3, 1))], bases=[])
    c = C.certify(one, np.zeros((1, 1, 2)), T)
    fl = C.ultimate_bound(c, one, du, T)
    G = euler_loop(V[0, :, :2], V[0, :, 2:], np.zeros((1, 2)), T)
    Gam = euler_loop(V[0, :, :2], V[0, :, 2:], -np.eye(1, 2), T) - G    # Γ [1, 0]
    Gam = Gam[:, :1]
    P = c.sampled.P
    x, Vmax, xmax = np.zeros(2), 0.0, np.zeros(2)
    for _ in range(20000):
        x = G @ x + Gam[:, 0] * du * np.sign(Gam[:, 0] @ P @ G @ x or 1.0)
        Vmax, xmax = max(Vmax, x @ P @ x), np.maximum(xmax, np.abs(x))
    assert Vmax <= fl["V"] and np.all(xmax <= np.array(fl["ball"]))
    assert Vmax >= 0.05 * fl["V"] and np.all(xmax >= 0.2 * np.array(fl["ball"]))
