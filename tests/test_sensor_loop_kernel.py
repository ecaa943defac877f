"""The compiled output-feedback loop (tpgen.control.sampled.run_sensor_loop) gives the
Python reference loop's doubles bit for bit, and a short noisy sweep of it converges
where a badly placed observer does not."""

import dataclasses

import numpy as np
import pytest

from tpgen.codegen.fixedpoint import plan_servo
from tpgen.control import output_feedback as OF
from tpgen.control.observer import observer_gains_lmi, observer_gains_place
from tpgen.control.sampled import load_kernel
from tpgen.model.config import load_config
from tpgen.model.sensors import parse_sensors
from tpgen.pipeline import design_servo
from tpgen.verify.sweep import perturbation
from tpgen.verify.verdict import BAND_LSB, judge

from .conftest import ROOT

SAMPLES = 300
FAST = [-9000.0, -10000.0, -11000.0]


@pytest.fixture(scope="module")
def motor():
    return design_servo(load_config(ROOT / "examples" / "my_motor_tuned.toml"))


@pytest.fixture(scope="module")
def refined():
    """The preset on the refined (non-uniform) grid, T = 50 us."""
    return design_servo(load_config(ROOT / "examples" / "dc_servo.toml"))


@pytest.fixture(scope="module")
def uniform():
    """The preset itself (uniform grid)."""
    return design_servo(load_config("dc-servo"))


def _sensors(d, **keys):
    table = {"adc_bits": 12, "observer_poles": FAST, **keys}
    s = parse_sensors(table)
    return OF.resolved_sensors(dataclasses.replace(d.cfg, sensors=s))


def _observer(d, s):
    T = d.cfg.control.sample_time
    if s.observer_method == "lmi":
        return observer_gains_lmi(d.model, s.C, s.observer_decay_rate, T)
    return observer_gains_place(d.model, s.C, s.observer_poles, T)


def _both_ways(monkeypatch, d, s, seed, x0=None):
    """The run compiled (the Python loop forbidden) and in Python: the same doubles."""
    obs = _observer(d, s)
    duration = SAMPLES * d.cfg.control.sample_time

    def boom(*a, **k):
        raise AssertionError("the Python loop ran")
    with monkeypatch.context() as m:
        m.setattr(OF, "_python_loop", boom)
        c = OF.run_output_feedback(d, obs, s, duration=duration, seed=seed, x0=x0)
    with monkeypatch.context() as m:
        m.setattr(OF, "kernel_available", lambda: False)
        p = OF.run_output_feedback(d, obs, s, duration=duration, seed=seed, x0=x0)
    for name in ("x", "xhat", "y", "u"):
        a, b = getattr(c, name), getattr(p, name)
        assert a.shape == b.shape and np.array_equal(a, b), (name, np.max(np.abs(a - b)))
    return c


def test_the_one_build_holds_both_loops():
    lib = load_kernel().lib
    assert hasattr(lib, "tpsim_run") and hasattr(lib, "tpsim_sensor_run")


@pytest.mark.parametrize("which", ["motor", "refined"])
@pytest.mark.parametrize("cpr", [2000, 500])
@pytest.mark.parametrize("delay", [True, False])
@pytest.mark.parametrize("noisy", [False, True])
def test_the_compiled_loop_is_the_python_loop(request, monkeypatch, which, cpr, delay,
                                              noisy):
    d = request.getfixturevalue(which)
    s = _sensors(d, encoder_cpr=cpr, delay=delay)
    if noisy:
        s = dataclasses.replace(s, current_noise=0.01 * s.current_full_scale)
    r = _both_ways(monkeypatch, d, s, seed=7 if noisy else None, x0=(-0.1, 10.0, 2.0))
    # the run crosses encoder counts and ADC codes: the quantisers are exercised
    assert len(np.unique(r.y[:, 0])) > 3 and len(np.unique(r.y[:, 1])) > 20
    assert np.max(np.abs(r.xhat[:, 1])) > 1.0          # omega-hat estimates a motion


def test_noise_offset_gain_error_and_theta_alone_on_the_uniform_grid(monkeypatch,
                                                                      uniform):
    d = uniform
    s = _sensors(d, encoder_cpr=500, current_offset=0.02, current_gain_error=0.03,
                 current_noise=0.05)
    quiet = _both_ways(monkeypatch, d, s, seed=None)
    noisy = _both_ways(monkeypatch, d, s, seed=1)
    assert not np.array_equal(quiet.y[:, 1], noisy.y[:, 1])
    # a current half-way between two codes reads the even one (numpy's round)
    plain = _sensors(d, encoder_cpr=500)
    q = plain.current_quantum
    tie = _both_ways(monkeypatch, d, plain, seed=None, x0=(-0.1, 0.0, 2.5 * q))
    assert tie.y[0, 1] == 2 * q
    lmi = parse_sensors({"measured": ["theta"], "encoder_cpr": 2000,
                         "observer_decay_rate": 1000.0})
    r = _both_ways(monkeypatch, d, lmi, seed=1, x0=(-0.1, 5.0, 1.0))
    assert r.y.shape == (SAMPLES + 1, 1)


def _sweep(d, poles, runs, duration, noise):
    """``runs`` runs on plants drawn as the sweep draws them (seed 0), the current
    noise ``noise`` × the full scale seeded by the run's index: per run, the verdict
    on θ alone (band and oscillation floor one encoder count; the noise moves ω and
    i) and the RMS of |ω − ω̂| over the last 20 %."""
    s = _sensors(d, encoder_cpr=2000, observer_poles=poles)
    s = dataclasses.replace(s, current_noise=noise * s.current_full_scale)
    obs, plan = _observer(d, s), plan_servo(d)
    out = []
    for i in range(runs):
        kf, kj = perturbation(0, i)
        sv = d.cfg.servo
        plant = dataclasses.replace(
            sv, motor=dataclasses.replace(sv.motor, J=sv.motor.J * kj),
            friction=dataclasses.replace(sv.friction, Fc=sv.friction.Fc * kf,
                                         Fs=sv.friction.Fs * kf, Fv=sv.friction.Fv * kf))
        r = OF.run_output_feedback(d, obs, s, duration=duration, seed=i, plant=plant)
        v = judge(r.x, r.u[:-1], d.cfg.control.sample_time, u_max=d.ctrl.u_max,
                  lsb=[s.theta_quantum / BAND_LSB, np.inf, np.inf],
                  u_lsb=2.0 ** -plan.output.frac_bits)
        out.append((v, r.estimation_error(since=0.8 * duration)["omega"]["rms"]))
    return out


def test_a_short_noisy_sweep_converges(motor):
    runs = _sweep(motor, FAST, 5, 1.0, noise=0.01)
    assert [v.verdict for v, _ in runs] == ["converged"] * 5
    assert all(v.final_error < 2 * np.pi / 2000 for v, _ in runs)     # within one count


def test_an_observer_placed_too_slow_hunts(motor):
    """Poles -100, -200, -300 1/s: placed on each vertex, but the blend has no common
    Lyapunov function; on the nonlinear plant its estimate never settles, where the
    certified observer's does to the last bit (no noise: only the sensors' quanta)."""
    good = _sweep(motor, FAST, 5, 1.0, noise=0.0)
    bad = _sweep(motor, [-100.0, -200.0, -300.0], 5, 1.0, noise=0.0)
    assert all(e < 1e-9 for _, e in good)
    assert all(e > 0.1 for _, e in bad)                 # 0.24 rad/s RMS, measured
