"""The plant you really have (issue 22, item 14): ``[simulation] plant_sign`` and
``tpgen sil --plant-sign`` verify a design against a friction sign sharper than its
own smoothing (the exact sign, or a larger sign gain), in SIL and the sweeps; the
report says which friction the plant had; and ``emit`` says where an undeclared θ
range came from.

The motor is the walk-through user's (examples/my_motor_tuned.toml: sign_gain 20, an
LMI design certified at 10 1/s), a pole-placement design of the same motor (P-D: no
integral action) and the tuned design with integral action."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import numpy as np
import pytest

from tpgen.errors import ConfigError
from tpgen.model.config import config_from_dict, load_config, plant_config
from tpgen.codegen.fixedpoint import range_warnings
from tpgen.codegen.plant import plant_params
from tpgen.model.friction import friction_torque
from tpgen.pipeline import certify_servo, design_servo, emit_servo, plan_servo
from tpgen.verify.compiled import CompiledPlant, plant_module_dir
from tpgen.verify.sil import run_sil, run_sweep
from tpgen.verify.verdict import BAND_REL

from .conftest import ROOT, run_cli

TUNED = ROOT / "examples" / "my_motor_tuned.toml"


def _raw(path: Path = TUNED) -> dict:
    return tomllib.loads(path.read_text())


def _pd() -> dict:
    """my_motor.toml on the refined grid with sign_gain 20: the poles -20, -200,
    -1000 by pole placement, a P-D state feedback with no integral action."""
    raw = _raw(ROOT / "examples" / "my_motor.toml")
    raw["tp"]["grid"] = "refined"
    raw["friction"]["sign_gain"] = 20.0
    return raw


def _integral() -> dict:
    raw = _raw()
    raw["name"] = "my_motor_i"
    raw["control"]["integral"] = True
    return raw


def _emit(raw: dict, out: Path) -> Path:
    d = design_servo(config_from_dict(raw))
    emit_servo(d, "dsp", out, plan=plan_servo(d), certificate=certify_servo(d).summary(),
               force=True)
    return out


@pytest.fixture(scope="module")
def tuned(tmp_path_factory):
    return _emit(_raw(), tmp_path_factory.mktemp("tuned") / "my_motor")


# -- the option and its validation -------------------------------------------------------

def test_the_default_plant_is_the_design_and_the_hash_is_unchanged():
    cfg = load_config(TUNED)
    assert cfg.simulation.plant_sign == "design" and "plant_sign" not in cfg.raw["simulation"]
    assert plant_config(cfg) is cfg and plant_config(cfg, 20.0) is cfg   # its own sign
    raw = _raw()
    raw.setdefault("simulation", {})["plant_sign"] = "design"
    assert config_from_dict(raw).sha256() != cfg.sha256()   # written: recorded


def test_the_option_changes_the_plant_not_the_design():
    cfg = load_config(TUNED)
    exact, sharp = plant_config(cfg, "exact"), plant_config(cfg, 2000.0)
    assert exact.servo.friction.sign_gain is None and sharp.servo.friction.sign_gain == 2000
    assert plant_params(cfg)["sign_gain"] == 20.0 and plant_params(exact)["sign_gain"] == 0.0
    for c in (exact, sharp):                         # the motor, the law, the grid: as designed
        assert c.servo.motor == cfg.servo.motor and c.tp == cfg.tp
        assert c.servo.friction.Fs == cfg.servo.friction.Fs
    # one step of the compiled plant from omega = 0.1 rad/s, u = 0: it slows by about
    # tau_f(0.1) Ts / J, with tau_f = 0.0111 N m on tanh(10 omega), 0.0146 N m exact
    w0, Ts, J = 0.1, cfg.control.sample_time, cfg.servo.motor.J
    dw = [CompiledPlant.load(plant_module_dir(c)).stepper()((0.0, w0, 0.0), 0.0)[1] - w0
          for c in (cfg, exact)]
    tau = [float(friction_torque(c.servo.friction, w0)) for c in (cfg, exact)]
    assert tau[0] == pytest.approx(0.0111, abs=1e-4) and tau[1] == pytest.approx(0.0146,
                                                                                  abs=1e-4)
    for d, t in zip(dw, tau):
        assert d == pytest.approx(-t * Ts / J, rel=0.1)
    assert dw[1] < 1.2 * dw[0]                       # -0.029 against -0.021 rad/s


@pytest.mark.parametrize("value, why", [
    ("sharp", "unknown value 'sharp'"), (0, "must be a finite number > 0"),
    (-20.0, "must be a finite number > 0"), (1e7, "outside the accepted range"),
    (True, "got bool"), ([20.0], "got list")])
def test_a_bad_plant_sign_is_refused_naming_the_key(value, why):
    raw = _raw()
    raw.setdefault("simulation", {})["plant_sign"] = value
    with pytest.raises(ConfigError) as e:
        config_from_dict(raw)
    assert e.value.key == "simulation.plant_sign" and why in str(e.value)


def test_cli_refuses_a_bad_plant_sign_with_one_line(tuned, tmp_path):
    for value in ("sharp", "-1", "nan"):
        r = run_cli("sil", tuned, "--plant-sign", value, "--duration", "0.01")
        assert r.returncode == 2 and r.stdout == "", r.stdout
        assert r.stderr.count("\n") == 1 and r.stderr.startswith(
            "tpgen: error: --plant-sign: "), r.stderr
    bad = tmp_path / "bad.toml"
    bad.write_text(TUNED.read_text() + '\n[simulation]\nplant_sign = "sharp"\n')
    r = run_cli("emit", bad, "--target", "dsp", "-o", tmp_path / "m")
    assert r.returncode == 2 and r.stderr.startswith(
        "tpgen: error: simulation.plant_sign: unknown value 'sharp'"), r.stderr


# -- SIL and the sweeps on the sharper plant ---------------------------------------------

def test_sil_on_the_exact_plant_reports_the_error_the_design_plant_hides(tuned):
    """The tuned motor at 2 s: on its own plant (tanh(10 omega)) the error is 3e-10 rad
    and the loop passes; with the exact sign it is still 1.75 mrad, outside the band
    (1 % of |theta0| = 1 mrad), and SIL fails, saying which friction the plant had."""
    own = run_sil(tuned, duration=2.0)
    assert own.passed and abs(own.x[-1, 0]) < 1e-8
    assert own.summary()["plant_friction"] == "the design's (smooth sign, sign_gain 20 s/rad)"
    ex = run_sil(tuned, duration=2.0, plant_sign="exact")
    s = ex.summary()
    assert not ex.passed and s["verdict"] == "inconclusive"
    assert 1.5e-3 < abs(s["final_theta_c"]) < 2e-3
    assert abs(s["final_theta_c"]) > BAND_REL * 0.1 == s["loop"]["band_rad"]
    assert s["plant_friction"] == "exact sign (the design has smooth sign, sign_gain 20 s/rad)"
    assert "plant friction: exact sign" in ex.format()
    # the certificate is the design plant's: not checked on another plant
    assert own.verdict.decay is not None and ex.verdict.decay is None
    # the float reference ran on the same plant: the C loop follows it
    assert abs(s["final_theta_float"] - s["final_theta_c"]) < 1e-5
    sharp = run_sil(tuned, duration=2.0, plant_sign=2000.0)
    assert not sharp.passed and 1.5e-3 < abs(sharp.x[-1, 0]) < 2e-3
    assert sharp.max_dtheta <= sharp.theta_tol                     # smooth: judged


def test_a_pd_design_cycles_on_the_exact_plant(tmp_path):
    """Pole placement (-20, -200, -1000) on tanh(10 omega): the gains rely on the
    viscous slope of the smoothed sign at omega = 0 (p(0) = -(Fv + 10 Fs)/J); on the
    exact sign the loop hunts around theta = 0 (theta +-0.23 mrad, omega +-0.3 rad/s,
    period 5.5 ms) and SIL says LIMIT CYCLE."""
    out = _emit(_pd(), tmp_path / "my_motor")
    assert run_sil(out, duration=2.0).passed
    r = run_sil(out, duration=2.0, plant_sign="exact")
    assert not r.passed and r.verdict.verdict == "limit cycle"
    assert r.mismatches == 0 and r.max_du_v <= r.du_bound          # the C is right
    assert "LIMIT CYCLE" in r.format()


def test_integral_action_settles_on_the_exact_plant(tmp_path):
    """The tuned design with integral action hunts through zero on the exact sign
    (|theta| 0.8 mrad at 2 s: inconclusive) and settles by 8 s (|theta| < 1e-5 rad):
    converged. The C and the float loop part on the exact sign (one LSB decides when
    the axis breaks away): max |dtheta| is reported and not judged."""
    out = _emit(_integral(), tmp_path / "my_motor_i")
    r = run_sil(out, duration=8.0, plant_sign="exact")
    assert r.verdict.verdict == "converged" and r.passed, r.format()
    assert abs(r.x[-1, 0]) < 1e-5
    assert r.theta_tol is None and r.summary()["theta_tol"] is None
    assert "not judged" in r.format()
    assert r.mismatches == 0 and r.max_du_v <= r.du_bound


def test_the_sweep_uses_the_plant_sign(tuned):
    own = run_sweep(tuned, 4, duration=2.0, jobs=1)
    ex = run_sweep(tuned, 4, duration=2.0, jobs=1, plant_sign="exact")
    assert own.passed and own.summary()["plant_friction"].startswith("the design's")
    assert not ex.passed and ex.summary()["plant_friction"].startswith("exact sign")
    assert np.max(np.abs(ex.final_theta)) > 1e-3 > 1e-6 > np.max(np.abs(own.final_theta))
    assert "plant friction: exact sign" in ex.format()


def test_the_config_key_is_the_default_of_sil(tmp_path):
    raw = _raw()
    raw["simulation"] = {"plant_sign": "exact"}
    out = _emit(raw, tmp_path / "my_motor")
    r = run_sil(out, duration=2.0)
    assert r.plant_friction.startswith("exact sign") and not r.passed
    assert 1.5e-3 < abs(r.x[-1, 0]) < 2e-3
    r = run_sil(out, duration=2.0, plant_sign="design")            # --plant-sign design
    assert r.passed and r.plant_friction.startswith("the design's")


# -- the theta range: declared, or said where it came from -------------------------------

def test_an_undeclared_theta_range_is_a_warning_naming_its_origin():
    """x0 = -0.1 rad: the plan reads theta within [-0.25, 0.25] rad (2 x 0.1 rad = 0.2
    rad, held by a Q32 word), and emit says so, naming [fixedpoint] theta."""
    d = design_servo(load_config(TUNED))
    plan = plan_servo(d)
    (w,) = range_warnings(d.cfg, plan)
    assert w.startswith("[fixedpoint] theta is not set: the controller reads theta "
                        "within [-0.25, 0.25] rad")
    assert "simulation.x0 = [-0.1, 0, 0]" in w and "+-0.2 rad" in w
    assert "Declare [fixedpoint] theta = [min, max]" in w
    raw = _raw()
    raw["fixedpoint"] = {"theta": [-3.0, 3.0]}          # the travel of the axis
    d = design_servo(config_from_dict(raw))
    plan = plan_servo(d)
    assert plan.inputs[0].declared_max == 3.0 and range_warnings(d.cfg, plan) == []


def test_emit_prints_and_records_the_theta_warning(tmp_path):
    r = run_cli("emit", TUNED, "--target", "dsp", "-o", tmp_path / "a")
    assert r.returncode == 0, r.stderr
    (w,) = json.loads((tmp_path / "a" / "manifest.json").read_text())["warnings"]
    assert w.startswith("[fixedpoint] theta is not set") and r.stderr == (
        f"tpgen: warning: {w}\n")
