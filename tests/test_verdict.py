"""The one verdict of the verification runs (tpgen.verify.verdict.judge) on hand-made
trajectories: what it names and where (the plant's loops: tests/test_verdict_plant.py)."""

import numpy as np
import pytest

from tpgen.verify.verdict import (BAND_LSB, PASSING, TAIL_MIN_SAMPLES, VERDICTS, Verdict,
                                  judge)

U_MAX = 22.0
TS = 0.01
LSB = (2.0 ** -32, 2.0 ** -28, 2.0 ** -26)


def _run(theta0=-0.1, T=8.0, rate=1.0):
    """First-order convergence θ = θ0 e^(−rate t), ω = θ', a small current and command."""
    t = np.arange(int(round(T / TS)) + 1) * TS
    th = theta0 * np.exp(-rate * t)
    x = np.column_stack([th, -rate * th, 0.1 * np.exp(-t)])
    return x, -100.0 * th[:-1]


def _judge(x, u, **kw):
    return judge(x, u, TS, u_max=U_MAX, lsb=LSB, **kw)


def test_a_converging_run():
    x, u = _run()
    v = _judge(x, u)
    assert isinstance(v, Verdict) and v.verdict == "converged" and v.passed
    assert v.reason is None and v.detail == str(v)
    assert v.tail_samples == TAIL_MIN_SAMPLES            # 20 % of 801 is fewer
    s = v.summary()
    assert s["verdict"] == "converged" and s["pass"] is True and s["band_rad"] == 1e-3
    assert set(PASSING) < set(VERDICTS)


@pytest.mark.parametrize("where", [(0, 0), (400, 1), (800, 2)])
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_a_non_finite_state_fails_first(where, bad):
    x, u = _run()
    x[where] = bad
    v = _judge(x, u)
    assert v.verdict == "diverged" and not v.passed
    assert v.reason == f"state not finite from sample {where[0]} of 800"
    assert str(v) == f"DIVERGED ({v.reason})"


def test_a_non_finite_command_fails():
    x, u = _run()
    u[10] = np.nan
    v = _judge(x, u)
    assert v.verdict == "diverged" and v.reason == "u not finite from sample 10"


def test_the_band_and_its_lsb_floor():
    # 1 % of |theta0|, at least 4 LSB of theta's word
    x, u = _run(theta0=-0.2)
    assert _judge(x, u).band == pytest.approx(2e-3)
    v = judge(x, u, TS, u_max=U_MAX, lsb=(1e-3,) + LSB[1:])
    assert v.band == pytest.approx(BAND_LSB * 1e-3)


def test_an_end_just_outside_the_band_is_not_converged():
    # the old rule passed any |theta(T)| < |theta0|; the band is 1 % of it
    x, u = _run(theta0=-0.2, T=3.0, rate=1.0)       # |theta(T)| = 0.2 e^-3 = 0.01
    v = _judge(x, u)
    assert v.verdict == "inconclusive" and v.needs_duration > 3.0


def test_zero_offset_must_stay_at_zero():
    x = np.zeros((1001, 3))
    u = np.zeros(1000)
    assert _judge(x, u).verdict == "converged"
    x[:, 0] = 0.01 * np.arange(1001) / 1000         # running away from 0
    v = _judge(x, u)
    assert v.verdict == "diverged" and "not below 0.001 rad" in v.reason
    x[-300:, 0] = 0.01                               # away from 0, and frozen there
    v = _judge(x, u)
    assert v.verdict == "stuck" and "steady outside the band" in v.reason


@pytest.mark.parametrize("u_end", [22.0, -22.0, 30.0])
def test_a_command_held_at_the_limit_over_the_tail(u_end):
    # the loop at rest off target with u pinned: stuck (the old rule: u(T) at the limit)
    x = np.column_stack([np.full(801, -0.05), np.zeros(801), np.zeros(801)])
    u = np.full(800, u_end)
    v = _judge(x, u)
    assert v.verdict == "stuck" and v.reason.startswith("u held at the limit (+-22 V)")


def test_the_limit_on_the_way_is_fine():
    x, u = _run()
    u[:500] = 22.0                                  # saturated for the first 5 s
    u[500:] = 1.0
    assert _judge(x, u).verdict == "converged"
    u[-1] = 22.0                                    # at the limit at the last instant only
    assert _judge(x, u).verdict == "converged"


def test_an_empty_run_is_an_error():
    with pytest.raises(ValueError):
        judge(np.empty((0, 3)), [], TS, u_max=U_MAX, lsb=LSB)
    with pytest.raises(ValueError):
        judge(np.zeros((1, 3)), [], 0.0, u_max=U_MAX, lsb=LSB)
