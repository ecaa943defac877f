"""LMI design of a PDC on TP vertices: feasibility, verified guarantees, infeasibility."""

import dataclasses
import sys

import numpy as np
import pytest

from tpgen.control import lmi
from tpgen.errors import DesignError

from .conftest import ten_vertex_model

# Inverted pendulum on a cart, two-rule T-S model (Wang, Tanaka & Griffin, IEEE TFS 1996;
# Tanaka & Wang 2001, Example 2.2): x = (angle, angular velocity), a textbook polytope
# with a known feasible PDC design.
A1 = np.array([[0.0, 1.0], [17.2941, 0.0]])
B1 = np.array([[0.0], [-0.1765]])
A2 = np.array([[0.0, 1.0], [14.4706, 0.0]])
B2 = np.array([[0.0], [-0.0052]])
PENDULUM = np.stack([np.hstack([A1, B1]), np.hstack([A2, B2])])


def _blend(A, B, K, w):
    """Σ_r Σ_s w_r w_s (A_r − B_r K_s)."""
    return sum(w[r] * w[s] * (A[r] - B[r] @ K[s]) for r in range(len(w)) for s in range(len(w)))


def _random_weights(rng, R, n):
    W = rng.dirichlet(np.ones(R), size=n)
    return np.vstack([np.eye(R), W])


def test_pendulum_decay_rate_design_is_verified_independently():
    alpha = 1.0
    res = lmi.lmi_design(PENDULUM, lmi.LMISpec(decay_rate=alpha))
    A, B = lmi.flat_vertices(PENDULUM)
    K = res.gains
    assert K.shape == (2, 1, 2)
    # every vertex loop and random convex blends decay faster than α
    rng = np.random.default_rng(1)
    for w in _random_weights(rng, 2, 500):
        assert np.linalg.eigvals(_blend(A, B, K, w)).real.max() < -alpha
    # the Lyapunov inequalities, with P = X⁻¹, checked by numpy alone
    P = np.linalg.inv(res.X)
    assert np.linalg.eigvalsh(P).min() > 0
    for w in _random_weights(rng, 2, 500):
        H = _blend(A, B, K, w)
        L = H.T @ P + P @ H + 2 * alpha * P
        assert np.linalg.eigvalsh((L + L.T) / 2).max() < 0
    for r in range(2):
        H = A[r] - B[r] @ K[r]
        assert np.linalg.eigvalsh(H.T @ P + P @ H + 2 * alpha * P).max() < 0
    Hp = A[0] - B[0] @ K[1] + A[1] - B[1] @ K[0]
    assert np.linalg.eigvalsh(Hp.T @ P + P @ Hp + 4 * alpha * P).max() <= 1e-12 * np.abs(P).max()
    assert res.margins["decay_vertex"] >= lmi.DESIGN_MARGIN * res.time_scale
    assert res.margins["decay_pairs"] >= lmi.DESIGN_MARGIN * res.time_scale


def test_decay_rate_beyond_reach_is_infeasible():
    spec = lmi.LMISpec(input_bound=1000.0, initial_radius=0.1)
    best, capped = lmi.max_decay_rate(PENDULUM, spec)
    assert best is not None and not capped and best > 0
    lmi.lmi_design(PENDULUM, dataclasses.replace(spec, decay_rate=0.9 * best))
    with pytest.raises(DesignError) as e:
        lmi.lmi_design(PENDULUM, dataclasses.replace(spec, decay_rate=1.2 * best))
    assert "infeasible" in str(e.value)


def test_input_bound_too_tight_is_infeasible_and_names_the_bound():
    with pytest.raises(DesignError) as e:
        lmi.lmi_design(PENDULUM, lmi.LMISpec(decay_rate=0.0, input_bound=1e-3,
                                             initial_radius=0.5))
    assert e.value.key == "control.input_bound"


def _simulate_polytope(A, B, K, x0, W, T=5.0, h=1e-3):
    """ẋ = Σ Σ w_r w_s (A_r − B_r K_s) x with the weights of the angle W(x) (RK4)."""
    x = np.array(x0, float)
    us = []
    for _ in range(int(T / h)):
        def f(x):
            w = W(x)
            return _blend(A, B, K, w) @ x
        w = W(x)
        us.append(float(-(sum(w[s] * K[s] for s in range(len(w))) @ x)[0]))
        k1 = f(x); k2 = f(x + h / 2 * k1); k3 = f(x + h / 2 * k2); k4 = f(x + h * k3)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x, np.array(us)


def test_input_bound_holds_from_the_worst_initial_states():
    mu, phi = 1000.0, 0.1
    res = lmi.lmi_design(PENDULUM, lmi.LMISpec(decay_rate=0.1, input_bound=mu,
                                               initial_radius=phi))
    A, B = lmi.flat_vertices(PENDULUM)
    K = res.gains

    def W(x):                       # a state-dependent convex blend of the two rules
        a = min(1.0, abs(x[0]) / 1.0)
        return np.array([1.0 - a, a])
    peak = 0.0
    for r in range(2):
        v = K[r, 0] / np.linalg.norm(K[r, 0])          # the largest initial input
        for x0 in (phi * v, -phi * v):
            xT, us = _simulate_polytope(A, B, K, x0, W)
            peak = max(peak, np.abs(us).max())
            assert np.linalg.norm(xT) < 0.5 * phi
    assert peak <= mu
    assert peak > 0.2 * mu            # the bound is not vacuous


def test_output_bound():
    C = np.array([[1.0, 0.0]])
    res = lmi.lmi_design(PENDULUM, lmi.LMISpec(decay_rate=0.2, output_matrix=C,
                                               output_bound=0.6, initial_radius=0.5))
    # ‖C x(t)‖ ≤ λ on the invariant ellipsoid x'X⁻¹x ≤ 1: ‖C X^½‖ ≤ λ
    L = np.linalg.cholesky(res.X)
    assert np.linalg.norm(C @ L, 2) <= 0.6
    assert np.linalg.eigvalsh(res.X).min() >= 0.5 ** 2
    with pytest.raises(DesignError) as e:
        lmi.lmi_design(PENDULUM, lmi.LMISpec(output_matrix=C, output_bound=0.4,
                                             initial_radius=0.5))
    assert e.value.key == "control.output_bound"


def test_ten_vertex_four_state_model():
    V = ten_vertex_model()
    res = lmi.lmi_design(V, lmi.LMISpec(decay_rate=0.1))
    A, B = lmi.flat_vertices(V)
    P = np.linalg.inv(res.X)
    for w in _random_weights(np.random.default_rng(4), 10, 200):
        H = _blend(A, B, res.gains, w)
        L = H.T @ P + P @ H + 0.2 * P
        assert np.linalg.eigvalsh((L + L.T) / 2).max() < 0


def test_scaling_is_exact_powers_of_two():
    A = np.array([[[0, 1, 0], [0, -20.2, 42], [0, -4600, -2450]]], float) * [1, 1, 1]
    A[0, 2, 0] = -1e5
    d, s = lmi.state_scaling(A)
    assert np.all(np.log2(d) == np.round(np.log2(d)))
    assert s > 0 and np.all(np.isfinite(d))


def test_missing_solver_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "cvxpy", None)
    with pytest.raises(lmi.SolverMissing) as e:
        lmi.lmi_design(PENDULUM, lmi.LMISpec())
    assert "tpgen[lmi]" in str(e.value)


def test_decay_rate_zero_chooses_the_slowest_open_loop_mode():
    # the gentlest α = 0 design barely stabilises (a pole near 0); decay rate 0 instead
    # designs for the slowest open-loop mode |λ| = √14.4706 = 3.804 1/s of vertex 2
    res = lmi.lmi_design(PENDULUM, lmi.LMISpec())
    assert res.decay_rate == pytest.approx(np.sqrt(14.4706), rel=1e-9)
    assert "slowest open-loop mode" in res.info["decay_rate_rule"]
    A, B = lmi.flat_vertices(PENDULUM)
    for r in range(2):
        for s in range(2):
            assert np.linalg.eigvals(A[r] - B[r] @ res.gains[s]).real.max() < -res.decay_rate


def test_decay_rate_zero_under_a_tight_bound_takes_half_the_reachable_rate():
    spec = lmi.LMISpec(input_bound=1000.0, initial_radius=0.1)
    best, _ = lmi.max_decay_rate(PENDULUM, spec)
    assert best < 2 * np.sqrt(14.4706)               # the bound, not the mode, limits α
    res = lmi.lmi_design(PENDULUM, spec)
    assert res.decay_rate == pytest.approx(0.5 * best, rel=2e-2)
    assert res.margins["input_bound"] >= 0


class FakePanic(BaseException):
    """Like pyo3's PanicException (Clarabel's Rust panics): not an Exception."""


def _failing_solve(monkeypatch, every=1):
    """Make cvxpy's solve raise FakePanic on every ``every``-th call."""
    import cvxpy
    real = cvxpy.Problem.solve
    calls = {"n": 0}

    def solve(self, *a, **kw):
        calls["n"] += 1
        if calls["n"] % every == 0:
            raise FakePanic("thread panicked at 'index out of bounds'")
        return real(self, *a, **kw)
    monkeypatch.setattr(cvxpy.Problem, "solve", solve)
    return calls


def test_a_solver_panic_is_a_design_error_naming_the_method(monkeypatch):
    cp = lmi.require_solver()
    _failing_solve(monkeypatch)
    X = cp.Variable((2, 2), symmetric=True)
    assert lmi.run_solver(cp, cp.Problem(cp.Minimize(cp.trace(X)), [X >> np.eye(2)])) is False
    with pytest.raises(DesignError) as e:
        lmi.lmi_design(PENDULUM, lmi.LMISpec(decay_rate=1.0))
    assert e.value.key == "control.method"
    assert "\n" not in str(e.value)
    assert lmi.max_decay_rate(PENDULUM, lmi.LMISpec()) == (None, False)


def test_a_flaky_solver_does_not_shorten_the_bisection(monkeypatch):
    spec = lmi.LMISpec(input_bound=1000.0, initial_radius=0.1)
    clean, _ = lmi.max_decay_rate(PENDULUM, spec)
    calls = _failing_solve(monkeypatch, every=2)        # every second solve panics
    flaky, capped = lmi.max_decay_rate(PENDULUM, spec)
    assert calls["n"] > 10 and not capped
    assert flaky == pytest.approx(clean, rel=2e-3)


def test_cli_prints_one_line_and_exits_2_on_a_solver_panic(monkeypatch, capsys):
    from tpgen.cli import main
    _failing_solve(monkeypatch)
    assert main(["design", "--method", "lmi"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("tpgen: error: control.method")
