"""The published closed-loop cases and the open-loop response."""

import warnings

import numpy as np
import pytest

from tpgen.control.simulate import run_case


@pytest.fixture(scope="module")
def runs(preset):
    with warnings.catch_warnings():
        warnings.simplefilter("error")          # no overflow or other warnings
        return {c: run_case(preset.cfg, preset.model, preset.ctrl, c, duration=8.0)
                for c in ("lm-lf", "nm-lf", "nm-tp")}


def test_lm_lf_converges(runs):
    r = runs["lm-lf"]
    # dominant pole −1: θ(8) ≈ −0.1 e^−8
    assert abs(r.x[-1, 0]) < 1e-4
    assert r.x[-1, 0] == pytest.approx(-0.1 * np.exp(-8.0), rel=0.05)


def test_nm_lf_keeps_a_steady_state_error(runs):
    r = runs["nm-lf"]
    th = r.x[:, 0]
    assert abs(th[-1]) > 0.1 * 0.1                   # > 10 % of the initial offset left
    # the linear model with the same gain is essentially at the target by then
    assert abs(th[-1]) > 100 * abs(runs["lm-lf"].x[-1, 0])
    # nearly stuck: over the last 2 s it moves far slower than the linear loop's e^-t
    assert abs(th[-1] - th[-2001]) < 0.5 * abs(th[-1])


def test_nm_tp_beats_nm_lf_at_8s(runs):
    assert abs(runs["nm-tp"].x[-1, 0]) < 0.5 * abs(runs["nm-lf"].x[-1, 0])


def test_nm_tp_without_stick_slip(runs):
    r = runs["nm-tp"]
    w = r.x[r.t > 0.5, 1]
    # no reversal of motion: the approach is monotone (ω never changes sign after 0.5 s)
    assert np.all(w >= -1e-6)


def test_sampled_matches_continuous(preset):
    c = run_case(preset.cfg, preset.model, preset.ctrl, "nm-tp", duration=1.0)
    s = run_case(preset.cfg, preset.model, preset.ctrl, "nm-tp", duration=1.0, sampled=True)
    assert s.sampled and s.sample_time == 5e-5 and len(s.t) == 20001
    # ZOH at 20 kHz against continuous control: close, not identical
    assert abs(s.x[-1, 0] - c.x[-1, 0]) < 1e-3
    assert s.x[-1, 0] != c.x[-1, 0]


def test_open_loop_break_away_and_stick(preset):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        r = run_case(preset.cfg, preset.model, preset.ctrl, "open-loop", duration=2.0)
    u, w = r.u, r.x[:, 1]
    moving = np.abs(w) > 0.05
    # the first time the motor moves, the voltage is close to the 2 V break-away
    k = int(np.argmax(moving))
    assert 1.7 < abs(u[k]) < 2.6
    # while moving, the motor needs more than the Coulomb level (~1.4 V): it sticks below
    assert np.min(np.abs(u[moving])) > 1.2
