"""The output-feedback loop's float reference (issue 23): the nonlinear plant read
through the encoder and the ADC, the TP observer, the TP controller on the estimate."""

import numpy as np
import pytest

from tpgen.control.observer import observer_gains_place
from tpgen.control.output_feedback import run_output_feedback
from tpgen.control.simulate import tp_controller
from tpgen.model.config import load_config
from tpgen.model.sensors import parse_sensors
from tpgen.pipeline import design_servo

from .conftest import ROOT


@pytest.fixture(scope="module")
def motor():
    return design_servo(load_config(ROOT / "examples" / "my_motor_tuned.toml"))


def _sensors(cpr=2000, delay=True, noise=0.0):
    return parse_sensors({"encoder_cpr": cpr, "current_full_scale": 20.0, "delay": delay,
                          "current_noise": noise,
                          "observer_poles": [-3000.0, -4000.0, -5000.0]})


def _run(d, s, duration=0.6, seed=None):
    obs = observer_gains_place(d.model, s.C, s.observer_poles, d.cfg.control.sample_time)
    return run_output_feedback(d, obs, s, duration=duration, seed=seed)


@pytest.mark.parametrize("cpr", [2000, 500])
def test_the_loop_settles_within_one_encoder_count(motor, cpr):
    s = _sensors(cpr)
    r = _run(motor, s)
    q = s.theta_quantum
    # from theta = -0.1 rad the axis stops where the encoder reads 0, in [0, q): held
    # there by the quantisation, near the far edge (0.988 q at 2000, 0.961 q at 500
    # counts), where the full-state loop reaches 1e-16 rad
    assert r.y[-1, 0] == 0.0 and 0.5 * q < r.x[-1, 0] < q
    assert np.all(np.abs(r.x[r.t > 0.4, 0]) < q)           # and stays: no limit cycle
    assert np.abs(r.x[-1, 1]) < 1e-9                       # at rest
    assert r.estimation_error(since=0.4)["omega"]["max"] < 1e-6


def test_the_observer_finds_the_velocity_it_does_not_measure(motor):
    r = _run(motor, _sensors(), duration=0.2)
    # x̂0 has omega = 0 and the plant starts at rest too, but the first commands
    # accelerate it: the estimate follows within the observer's 1/3000 s
    e = np.abs(r.x[:, 1] - r.xhat[:, 1])
    moving = np.abs(r.x[:, 1]) > 0.5
    assert moving.sum() > 100
    assert np.max(e[moving & (r.t > 0.01)]) < 0.05 * np.max(np.abs(r.x[:, 1]))


def test_the_delay_decides_which_estimate_commands(motor):
    law = tp_controller(motor.model, motor.ctrl)
    d1 = _run(motor, _sensors(delay=True), duration=0.02)
    assert all(d1.u[k] == law(*d1.xhat[k]) for k in range(len(d1.t)))
    d0 = _run(motor, _sensors(delay=False), duration=0.02)
    fresh = d0.xhat.copy()
    fresh[:, [0, 2]] = d0.y
    assert all(d0.u[k] == law(*fresh[k]) for k in range(len(d0.t)))
    assert not np.array_equal(d0.u, d1.u)


def test_seeded_noise_repeats_and_changes_the_run(motor):
    s = _sensors(noise=0.05)
    a, b = _run(motor, s, 0.05, seed=3), _run(motor, s, 0.05, seed=3)
    c = _run(motor, s, 0.05, seed=4)
    assert np.array_equal(a.x, b.x) and not np.array_equal(a.x, c.x)
