"""The compiled sampled loop (tpgen.control.sampled) gives the Python reference loop's
doubles, bit for bit, and each published case is simulated once per design."""

import dataclasses
import math

import numpy as np
import pytest

from tpgen.codegen.fixedpoint import plan_servo
from tpgen.control import quality
from tpgen.control import simulate as S
from tpgen.control.sampled import kernel_available, kernel_headers
from tpgen.model.config import load_config
from tpgen.model.friction import FRICTION_MODELS, Friction
from tpgen.pipeline import design_servo

TS = 5e-5
STEPS = 400                       # 20 ms: 1600 plant evaluations per run

# every law of the registry, with parameters that make each term matter
LAWS = {"coulomb": dict(Fc=0.02, Fs=0.03),
        "viscous": dict(Fv=2e-3),
        "coulomb-viscous": dict(Fc=0.02, Fv=1e-3, delta=0.7),
        "stribeck-exp": dict(Fc=0.02, Fs=0.05, Fv=1e-3, ws=0.3, delta=1.5),
        "stribeck-lorentz": dict(Fc=0.02, Fs=0.05, Fv=1e-3, ws=0.3)}


@pytest.fixture(scope="module")
def refined():
    """The published servo on the refined (non-uniform) grid."""
    return design_servo(load_config("examples/dc_servo.toml"))


@pytest.fixture(scope="module")
def integral():
    return design_servo(load_config("examples/dc_servo_integral.toml"))


def _servo(cfg, law, sign_gain):
    return dataclasses.replace(cfg.servo, friction=Friction(law, sign_gain=sign_gain,
                                                            **LAWS[law]))


def _same(a, b):
    assert a.shape == b.shape and np.array_equal(a, b), np.max(np.abs(a - b))


def _python_only(monkeypatch):
    monkeypatch.setattr(S, "kernel_available", lambda: False)


def _no_python_loop(monkeypatch):
    def boom(*a, **k):
        raise AssertionError("the Python loop ran")
    monkeypatch.setattr(S, "_regulation_loop", boom)
    monkeypatch.setattr(S, "_tracking_loop", boom)


def _tracking_both_ways(monkeypatch, args, kw):
    """simulate_tracking(*args, **kw) in C (the Python loop forbidden) and in Python:
    the same x, u and integrator, bit for bit; returns the C run."""
    with monkeypatch.context() as m:
        _no_python_loop(m)
        c = S.simulate_tracking(*args, **kw)
    with monkeypatch.context() as m:
        _python_only(m)
        p = S.simulate_tracking(*args, **kw)
    np.testing.assert_array_equal(c.x, p.x)          # NaN where both are NaN (ω = NaN)
    np.testing.assert_array_equal(c.u, p.u)
    if kw.get("integral"):
        np.testing.assert_array_equal(c.integrator, p.integrator)
    return c


def test_the_kernel_builds_here_with_every_law():
    assert kernel_available()
    src = kernel_headers()["sampled_friction.h"].decode()
    assert all(f"/* {law}: " in src for law in FRICTION_MODELS)
    assert set(LAWS) == set(FRICTION_MODELS)


@pytest.mark.parametrize("sign_gain", [500.0, None], ids=["smooth", "exact"])
@pytest.mark.parametrize("law", sorted(LAWS))
def test_every_friction_law_and_sign_matches_the_python_loop(preset, law, sign_gain,
                                                             monkeypatch):
    d = preset
    f = S.plant_function(_servo(d.cfg, law, sign_gain))
    ctrl = S.tp_controller(d.model, d.ctrl)
    n_sub = S.rk4_substeps(TS)
    for x0 in ((-0.1, 0.0, 0.0), (0.05, 3.0, -1.0)):       # the second starts moving
        X, U = S._regulation_loop(f, ctrl, x0, TS, STEPS, n_sub)
        with monkeypatch.context() as m:
            _no_python_loop(m)
            r = S.simulate(f, ctrl, x0, STEPS * TS, sampled=True, sample_time=TS)
        _same(r.x, X)
        _same(r.u, U)
        assert np.ptp(X[:, 1]) > 0.0 and np.all(np.isfinite(X))


@pytest.mark.parametrize("which", ["uniform", "refined", "integral"])
@pytest.mark.parametrize("case", ["lm-lf", "nm-lf", "nm-tp", "step", "ramp", "open-loop"])
def test_each_case_matches_the_python_loop(preset, refined, integral, which, case,
                                           monkeypatch):
    d = {"uniform": preset, "refined": refined, "integral": integral}[which]
    assert d.model.uniform[0] == (which == "uniform")
    T = 200 * d.cfg.control.sample_time
    with monkeypatch.context() as m:
        _no_python_loop(m)
        c = S.run_case(d.cfg, d.model, d.ctrl, case, duration=T, sampled=True)
    _python_only(monkeypatch)
    p = S.run_case(d.cfg, d.model, d.ctrl, case, duration=T, sampled=True)
    for a, b in ((c.x, p.x), (c.u, p.u), (c.t, p.t)):
        _same(a, b)
    assert (c.reference is None) == (p.reference is None)
    assert (c.integrator is None) == (p.integrator is None) == (
        not (d.ctrl.integral and case != "open-loop"))
    if c.reference is not None:
        _same(c.reference, p.reference)
    if c.integrator is not None:
        _same(c.integrator, p.integrator)
    assert c.info == p.info


@pytest.mark.parametrize("which", ["uniform", "refined"])
def test_gains_inside_on_and_outside_the_grid_match(preset, refined, which, monkeypatch):
    """K(ω) of the first sample at grid points, their ends, mid-cell, outside the
    domain on both sides and at NaN: the compiled law gives the Python one."""
    d = {"uniform": preset, "refined": refined}[which]
    g = d.model.grid[0]
    lo, hi = float(g[0]), float(g[-1])
    omegas = [lo, hi, float(g[3]), float(g[len(g) // 2]), 0.5 * float(g[5] + g[6]),
              lo - 1.0, hi + 1.0, 3.0 * hi, math.nan]
    f = S.plant_function(d.cfg.servo)
    K = S.blended_gains(d.model, d.ctrl)
    ref = S.Reference("step", size=0.01)
    for w in omegas:
        for integral, anti in ((False, True), (True, True), (True, False)):
            KK = K if d.ctrl.integral == integral else _padded(K, integral)
            args = (f, KK, d.ctrl.u_max, (0.0, w, 0.0), ref, 40 * TS)
            kw = dict(integral=integral, sampled=True, sample_time=TS, anti_windup=anti)
            _tracking_both_ways(monkeypatch, args, kw)


def _padded(K, integral):
    """The 3-column K(ω) with a constant integrator gain (a table of 4 columns), for
    the integral law on a regulator's design."""
    tab, kz = K.table, 0.5
    t4 = dataclasses.replace(
        tab, first=tab.first + (kz,), last=tab.last + (kz,),
        P=np.hstack([tab.P, np.full((len(tab.P), 1), kz)]),
        D=np.hstack([tab.D, np.zeros((len(tab.D), 1))]))

    def K4(om):
        return tuple(K(om)) + (kz,)
    K4.table = t4
    return K4


def test_a_saturating_run_matches(preset, monkeypatch):
    """u at ±u_max for the first samples (a step of 1 rad), without and with windup."""
    d = preset
    f = S.plant_function(d.cfg.servo)
    K = S.constant_gains(list(d.ctrl.gains.reshape(-1, 3)[0]) + [300.0])
    for anti in (True, False):
        args = (f, K, d.ctrl.u_max, (0.0, 0.0, 0.0), S.Reference("step", size=1.0),
                300 * TS)
        kw = dict(integral=True, sampled=True, sample_time=TS, anti_windup=anti)
        c = _tracking_both_ways(monkeypatch, args, kw)
        assert np.sum(np.abs(c.u) == d.ctrl.u_max) > 20


def test_a_foreign_plant_runs_the_python_loop(preset):
    """A plant function not made by plant_function has no compiled form: the Python
    loop runs it (and gives its answer)."""
    d = preset
    calls = []

    def f(a, b, c, u):
        calls.append(1)
        return (b, -10.0 * b + u, 0.0)
    r = S.simulate(f, S.tp_controller(d.model, d.ctrl), (0.1, 0.0, 0.0), 10 * TS,
                   sampled=True, sample_time=TS)
    assert len(calls) == 10 * 4 * S.rk4_substeps(TS) and r.x.shape == (11, 3)


def test_each_case_is_simulated_once_per_design(monkeypatch):
    d = design_servo(load_config("examples/dc_servo_integral.toml"))
    runs = []
    real = S.run_case

    def counted(cfg, model, ctrl, case, **kw):
        runs.append(case)
        return real(cfg, model, ctrl, case, **kw)
    monkeypatch.setattr(S, "run_case", counted)
    plan = plan_servo(d)                                    # what emit does
    quality.emit_warnings(d, plan.du_bound, lambda c, h: d.model)
    assert sorted(runs) == sorted(["lm-lf", "nm-lf", "nm-tp", "step", "ramp"])
    a = S.sampled_run(d, "nm-tp")
    assert S.sampled_run(d, "nm-tp") is a and not a.x.flags.writeable
    assert len(runs) == 5
    d.ctrl = dataclasses.replace(d.ctrl)                    # another controller object
    assert S.sampled_run(d, "nm-tp") is not a and runs[-1] == "nm-tp"
    S.sampled_run(d, "nm-tp", duration=1.0)
    assert len(runs) == 7
