"""The one convergence rule of the verification runs, on hand-made trajectories."""

import numpy as np
import pytest

from tpgen.control.simulate import LoopVerdict, loop_verdict

U_MAX = 22.0


def _run(theta0=-0.1, T=8.0, rate=1.0, n=801):
    """First-order convergence θ = θ0 e^(−rate t), ω = θ', a small current and command."""
    t = np.linspace(0.0, T, n)
    th = theta0 * np.exp(-rate * t)
    x = np.column_stack([th, -rate * th, 0.1 * np.exp(-t)])
    u = -100.0 * th
    return x, u


def test_a_converging_run():
    x, u = _run()
    v = loop_verdict(x, u, x[0], U_MAX, 8.0)
    assert v == LoopVerdict(True, None) and v.converged and v.reason is None
    assert str(v) == "converged"


@pytest.mark.parametrize("where", [(0, 0), (400, 1), (800, 2)])
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_a_non_finite_state_fails_first(where, bad):
    x, u = _run()
    x[where] = bad
    x[-1, 0] = 5.0                           # θ grew too: the non-finite state is named
    v = loop_verdict(x, u, (-0.1, 0.0, 0.0), U_MAX, 8.0)
    assert not v.converged
    assert v.reason == f"state not finite from sample {where[0]} of 800"
    assert str(v) == f"DIVERGED ({v.reason})"


def test_a_non_finite_command_fails():
    x, u = _run()
    u[10] = np.nan
    v = loop_verdict(x, u, x[0], U_MAX, 8.0)
    assert not v.converged and v.reason == "u not finite from sample 10"


@pytest.mark.parametrize("theta_end", [-0.4, 0.4, -0.2, 0.2])
def test_theta_must_shrink(theta_end):
    x, u = _run(theta0=-0.2)
    x[-1] = (theta_end, 0.0, 0.0)
    v = loop_verdict(x, u, (-0.2, 0.0, 0.0), U_MAX, 8.0)
    assert not v.converged
    assert v.reason == f"|theta(T)| = {abs(theta_end):g} rad >= |theta0| = 0.2 rad"


def test_theta_just_inside():
    x, u = _run(theta0=-0.2)
    x[-1] = (0.19999, 0.0, 0.0)             # overshoot, but less than the offset
    assert loop_verdict(x, u, (-0.2, 0.0, 0.0), U_MAX, 8.0).converged


def test_zero_offset_must_stay_at_zero():
    x = np.zeros((11, 3))
    u = np.zeros(10)
    assert loop_verdict(x, u, (0.0, 0.0, 0.0), U_MAX, 1.0).converged
    x[-1, 0] = 1e-6
    v = loop_verdict(x, u, (0.0, 0.0, 0.0), U_MAX, 1.0)
    assert not v.converged and v.reason.startswith("|theta(T)| = 1e-06 rad >= |theta0| = 0")


def test_omega_not_settled_long_run():
    x, u = _run(theta0=-0.2, T=10.0)
    x[-1, 1] = 0.5                          # θ(T) small, still moving: a swing or a hunt
    v = loop_verdict(x, u, (-0.2, 0.0, 0.0), U_MAX, 10.0)
    assert not v.converged
    assert v.reason == "|omega(T)| = 0.5 rad/s > 0.1 rad/s (max(0.1, |theta0|/T))"


def test_omega_limit_boundaries():
    x, u = _run(theta0=-0.2, T=10.0)
    for w, ok in [(0.1, True), (-0.1, True), (0.1000001, False), (-0.1000001, False)]:
        x[-1, 1] = w
        assert loop_verdict(x, u, (-0.2, 0.0, 0.0), U_MAX, 10.0).converged is ok, w


def test_omega_limit_scales_with_a_short_run():
    # the preset's dominant pole is −1 s⁻¹: after 0.1 s it still moves at ≈ |θ0|
    x, u = _run(theta0=-0.1, T=0.1, rate=1.0, n=11)
    x[-1, 1] = 0.5                          # above the 0.1 floor, below |θ0|/T = 1
    assert loop_verdict(x, u, (-0.1, 0.0, 0.0), U_MAX, 0.1).converged
    x[-1, 1] = 1.5
    v = loop_verdict(x, u, (-0.1, 0.0, 0.0), U_MAX, 0.1)
    assert not v.converged and v.reason.startswith("|omega(T)| = 1.5 rad/s > 1 rad/s")


@pytest.mark.parametrize("T", [0.001, 0.01, 0.1, 1.0, 10.0])
def test_every_first_order_convergence_passes(T):
    # |ω(T)| = λ|θ0| e^(−λT) ≤ |θ0|/(eT) for every rate λ: the limit never rejects one
    for rate in np.logspace(-3, 4, 57):
        x, _ = _run(theta0=-0.1, T=T, rate=rate, n=51)
        assert loop_verdict(x, [0.0], (-0.1, 0.0, 0.0), U_MAX, T).converged, rate


@pytest.mark.parametrize("u_end", [22.0, -22.0, 30.0])
def test_command_pinned_at_the_limit(u_end):
    x, u = _run()
    u[-1] = u_end
    v = loop_verdict(x, u, x[0], U_MAX, 8.0)
    assert not v.converged
    assert v.reason == f"|u(T)| = {abs(u_end):g} V at the limit u_max = 22 V"


def test_command_below_the_limit():
    x, u = _run()
    u[:-1] = 22.0                           # saturated on the way is fine
    u[-1] = 21.99
    assert loop_verdict(x, u, x[0], U_MAX, 8.0).converged


def test_an_empty_run_is_an_error():
    with pytest.raises(ValueError):
        loop_verdict(np.empty((0, 3)), [], (-0.1, 0, 0), U_MAX, 1.0)
    with pytest.raises(ValueError):
        loop_verdict(np.zeros((1, 3)), [], (-0.1, 0, 0), U_MAX, 0.0)
