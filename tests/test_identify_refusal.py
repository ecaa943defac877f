"""tpgen identify refuses an absurd fit (issue 22, item 10).

A fit whose residual is beyond RESIDUAL_LIMIT of the RMS torque, whose curve is held
by a limit of the config's range, or whose Jacobian is singular in a level parameter
exits 1 with one line naming the model, the reason and the model that fits, and writes
nothing. The robust stage of the least squares never ends uphill of its start.
"""

import dataclasses
import math

import numpy as np
import pytest

from tpgen import cli
from tpgen.model.friction import Friction, friction_torque
from tpgen.model.identify import (IDENTIFY_MODELS, RESIDUAL_LIMIT, best_model,
                                  fit_friction, fit_refusal, fit_transient,
                                  read_steady_state, read_transient)
from tpgen.model.config import load_config

from .conftest import ROOT

EXAMPLES = ROOT / "examples"
SPEEDS = np.geomspace(0.05, 100.0, 14)        # rad/s, each in both directions


def _stribeck_runs(ratio, ws=0.3, seed=1):
    """Runs of a motor with a Stribeck hump Fs/Fc = ratio at ws, noise 1 mN m."""
    fr = Friction("stribeck-lorentz", Fc=0.02, Fs=0.02 * ratio, Fv=1e-4, ws=ws,
                  sign_gain=None)
    w = np.concatenate([SPEEDS, -SPEEDS])
    rng = np.random.default_rng(seed)
    return w, friction_torque(fr, w) + rng.normal(0.0, 1e-3, w.size)


def _csv(path, w, tau):
    path.write_text("velocity,torque\n" + "".join(f"{float(a)!r},{float(b)!r}\n"
                                                  for a, b in zip(w, tau)))
    return path


def _main(capsys, *args):
    rc = cli.main([str(a) for a in args])
    out, err = capsys.readouterr()
    return rc, out, err


def test_the_robust_stage_never_ends_uphill():
    # coulomb-viscous on a small hump: the ordinary fit ends at delta = 10, Fv ~ 1e-23
    # (23.6 % residual); the cauchy stage used to jump from there to Fv = 1e-10, a
    # residual 9.6e10 times the RMS torque, and that was the result
    w, tau = _stribeck_runs(2.0)
    res = fit_friction(w, tau, "coulomb-viscous")
    assert 0.2 < res.residual_rel < 0.3
    assert abs(res.params["Fc"] - 0.0267) < 1e-3


def test_an_absurd_residual_exits_1_writes_nothing_and_names_the_model_that_fits(
        tmp_path, capsys):
    w, tau = _stribeck_runs(10.0)             # Fs = 10 Fc: no Coulomb-viscous curve
    data = _csv(tmp_path / "runs.csv", w, tau)
    out_file = tmp_path / "friction.toml"
    rc, out, err = _main(capsys, "identify", data, "--model", "coulomb-viscous",
                         "-o", out_file)
    assert rc == 1 and out == "" and not out_file.exists()
    assert len(err.splitlines()) == 1
    assert err.startswith(f"tpgen: identify: the coulomb-viscous fit of {data} is "
                          "refused, nothing written: its residual RMS ")
    assert "79.2 % of the RMS torque (the limit is 50 %)" in err
    assert err.rstrip().endswith("--model stribeck-lorentz fits them (residual 0.892 % "
                                 "of the RMS torque)")
    rc, out, err = _main(capsys, "identify", data, "--model", "stribeck-lorentz",
                         "-o", out_file)
    assert rc == 0 and out_file.exists()


def test_a_curve_held_by_its_range_limit_is_refused(tmp_path, capsys):
    # the small hump again: coulomb-viscous bends its fast runs with delta = 10, the
    # end of the config's range, not a value of the data
    w, tau = _stribeck_runs(2.0)
    data = _csv(tmp_path / "runs.csv", w, tau)
    rc, out, err = _main(capsys, "identify", data, "--model", "coulomb-viscous", "--json")
    assert rc == 1 and out == ""
    assert "delta = 10 ended at a limit of its range [0.01, 10]: the range holds it " \
           "there, not the data; --model stribeck-lorentz fits them" in err


def test_no_model_fits_samples_of_a_run(tmp_path, capsys):
    # an open-loop run's samples (time column dropped) read as constant-velocity runs
    run = read_transient(EXAMPLES / "friction_transient.csv")
    data = _csv(tmp_path / "samples.csv", run.velocity, 0.093 * run.current)
    rc, out, err = _main(capsys, "identify", data, "--model", "coulomb-viscous")
    assert rc == 1 and out == ""
    assert "71 % of the RMS torque" in err
    assert "no other model (stribeck-lorentz, stribeck-exp) fits these data either" in err
    assert best_model(run.velocity, 0.093 * run.current, exclude="coulomb-viscous") is None


def _fit(model="stribeck-lorentz"):
    w, tau = _stribeck_runs(2.0)
    return fit_friction(w, tau, model)


def test_the_thresholds():
    res = _fit()
    assert fit_refusal(res) is None
    ok = dataclasses.replace(res, residual_rel=RESIDUAL_LIMIT)
    assert fit_refusal(ok) is None
    for rel in (RESIDUAL_LIMIT * 1.001, math.inf, math.nan):
        why = fit_refusal(dataclasses.replace(res, residual_rel=rel))
        assert why.startswith("its residual RMS ")
    # ws at its range limit refuses while the hump is there, not when it vanished
    held = dataclasses.replace(res, params=dict(res.params, ws=1e-6))
    assert fit_refusal(held).startswith("ws = 1e-06 ended at a limit of its range")
    flat = dataclasses.replace(held, params=dict(held.params, Fs=held.params["Fc"]))
    assert fit_refusal(flat) is None
    # a singular Jacobian in Fc (infinite sigma) refuses, one in ws does not
    sing = dataclasses.replace(res, stderr=dict(res.stderr, Fc=math.inf))
    assert fit_refusal(sing) == ("the fit's Jacobian is singular: Fc is not determined "
                                 "by these data")
    assert fit_refusal(dataclasses.replace(res, stderr=dict(res.stderr, ws=math.inf))) \
        is None


@pytest.mark.parametrize("model", IDENTIFY_MODELS)
def test_the_shipped_examples_fit(model):
    cfg = load_config(EXAMPLES / "second_motor.toml")
    data = read_steady_state(EXAMPLES / "friction_measurements.csv", cfg.servo.motor.Kt)
    assert fit_refusal(fit_friction(data.velocity, data.torque, model)) is None
    if model == IDENTIFY_MODELS[0]:
        run = read_transient(EXAMPLES / "friction_transient.csv")
        res = fit_transient(run, cfg.servo.motor.Kt, cfg.servo.friction,
                            motor=cfg.to_dict()["motor"])
        assert fit_refusal(res) is None


def test_a_suggestion_that_fails_numerically_is_skipped(monkeypatch):
    import tpgen.model.identify as identify
    w, tau = _stribeck_runs(10.0)
    real = identify.fit_friction

    def fit(velocity, torque, model, **kw):
        if model == "stribeck-lorentz":
            raise FloatingPointError("overflow encountered in square")
        return real(velocity, torque, model, **kw)
    monkeypatch.setattr(identify, "fit_friction", fit)
    assert best_model(w, tau, exclude="coulomb-viscous").model == "stribeck-exp"
