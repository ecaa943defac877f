"""Design quality checks (issue 10, item 2): the warnings of tpgen.control.quality and
tp.grid = "refined", on the 24 V motor of examples/my_motor.toml and the preset."""

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from tpgen.control import quality
from tpgen.model.config import config_from_dict, load_config
from tpgen.pipeline import _transform, design_servo, plan_servo, quality_warnings
from tpgen.tp.transform import is_uniform

from .conftest import run_cli

MY_MOTOR = Path(__file__).resolve().parent.parent / "examples" / "my_motor.toml"
MY_MOTOR_TUNED = MY_MOTOR.with_name("my_motor_tuned.toml")


def _with(cfg, **tp):
    return dataclasses.replace(cfg, tp=dataclasses.replace(cfg.tp, **tp))


def _toml(tmp_path, name, edit):
    p = tmp_path / name
    p.write_text(edit(MY_MOTOR.read_text()))
    return p


@pytest.fixture(scope="module")
def motor():
    return load_config(MY_MOTOR)


@pytest.fixture(scope="module")
def preset_designed():
    return design_servo(load_config("dc-servo"))


def test_preset_warns_only_of_its_tp_error(preset_designed):
    """The preset's uniform grid of 1370 points misses the peak of p(omega) at 0 (the
    plant gate's finding too): its TP error max, 3125, is 58.6 % of the RMS norm of S(p)
    over the grid (5335), the only quality warning; parity 0.51, NM-TP settles better."""
    d = preset_designed
    assert quality.tp_error_ratio(d.model) == pytest.approx(0.586, abs=1e-3)
    assert quality.parity_change(d.cfg, d.model, _transform) < quality.PARITY_TOL  # 0.51
    assert quality.check_nm_cases(d) == []
    plan = plan_servo(d)
    assert quality_warnings(d, plan.du_bound) == quality.check_tp_error(d.model, d.cfg)


def test_tp_error_and_parity_warn_for_the_motor(motor):
    for n in (1000, 1001):
        d = design_servo(_with(motor, points=n))
        assert quality.tp_error_ratio(d.model) > 5                    # 1580 % and 880 %
        (w,) = quality.check_tp_error(d.model, d.cfg)
        assert 'tp.grid = "refined"' in w and "sign_gain" in w
        assert quality.parity_change(d.cfg, d.model, _transform) > 10  # a22 -5940 / -75000
        (w,) = quality.check_parity(d.cfg, d.model, _transform)
        assert "parity" in w and 'tp.grid = "refined"' in w


def test_nm_tp_worse_than_nm_lf_warns(motor):
    d = design_servo(motor)
    (w,) = quality.check_nm_cases(d)
    assert "NM-TP" in w and "NM-LF" in w and "sign_gain" in w


def test_du_bound_warning():
    assert quality.check_du_bound(0.021, 24.0) == []
    (w,) = quality.check_du_bound(2.69, 24.0)
    assert "11.2 %" in w and "[fixedpoint]" in w


def test_du_bound_warning_on_a_real_module(tmp_path):
    """The motor with sign_gain 100 on the uniform grid, ω declared ±25 rad/s and a loose
    weight table (weight_tol = 0.01: 60 bytes, max weight error 4.5e-3): the vertex gains
    differ by ~100 V per rad/s, so the table's weight error times that difference at the
    speeds it reaches is 1.26 V, over 2 % of the 24 V supply (the default budget's table
    proves 0.26 V: no warning)."""
    cfg = _toml(tmp_path, "m.toml", lambda t: t.replace(
        '# sign = "smooth"', 'sign_gain = 100\n# sign = "smooth"')
        + '\n[fixedpoint]\nomega = [-25.0, 25.0]\nweight_tol = 0.01\n')
    out = tmp_path / "mod"
    r = run_cli("emit", cfg, "--target", "dsp", "-o", out)     # the plant gate refuses it
    assert r.returncode == 2 and "control.poles" in r.stderr
    r = run_cli("emit", cfg, "--target", "dsp", "-o", out, "--unsafe-unstable-plant")
    assert r.returncode == 0, r.stderr
    m = json.loads((out / "manifest.json").read_text())
    du = m["plan"]["du_bound"]
    assert 0.02 * 24.0 < du < 0.1 * 24.0
    (w,) = [w for w in m["warnings"] if "u_max" in w]
    assert f"{100 * du / 24.0:.3g} %" in w and "[fixedpoint]" in w and "control.poles" in w
    assert f"tpgen: warning: {w}" in r.stderr
    # the design alone knows no du_bound: design does not print this warning
    r = run_cli("design", cfg)
    assert r.returncode == 0 and "u_max" not in r.stderr


def _theta_range_warnings(stderr: str) -> list[str]:
    """The warnings of an undeclared [fixedpoint] theta (tpgen.codegen.fixedpoint
    .range_warnings) among tpgen's stderr lines."""
    head = "tpgen: warning: [fixedpoint] theta is not set: "
    return [ln.removeprefix("tpgen: warning: ") for ln in stderr.splitlines()
            if ln.startswith(head)]


def test_tuned_motor_is_clean_and_sweeps_20_of_20(tmp_path):
    """examples/my_motor_tuned.toml (the README's advice applied to the 24 V motor:
    refined grid, sign_gain 20, LMI design): no quality warning from design or emit
    (emit says where the undeclared theta range came from), a certified blend, and
    every run of `sil --sweep 20` converges."""
    r = run_cli("design", MY_MOTOR_TUNED, "--json")
    assert r.returncode == 0 and r.stderr == "", r.stderr
    d = json.loads(r.stdout)
    assert d["warnings"] == []
    out = tmp_path / "mod"
    r = run_cli("emit", MY_MOTOR_TUNED, "--target", "dsp", "-o", out)
    # no quality warning; only where the undeclared theta range came from (item 14)
    (w,) = _theta_range_warnings(r.stderr)
    assert r.returncode == 0 and r.stderr == f"tpgen: warning: {w}\n", r.stderr
    assert "stability: certified" in r.stdout
    m = json.loads((out / "manifest.json").read_text())
    assert m["warnings"] == [w] and m["plan"]["du_bound"] < 1e-6
    r = run_cli("sil", out, "--sweep", "20", "--json")
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["converged"] == 20 and s["mismatches"] == 0 and s["pass"] is True
    assert s["worst_final_abs_theta"] < 1e-4
    # the untuned pole-placement design at sign_gain 20 is what the advice improves on
    cfg = _toml(tmp_path, "m.toml", lambda t: t.replace('grid = "uniform"', 'grid = "refined"')
                .replace('# sign = "smooth"', 'sign_gain = 20\n# sign = "smooth"'))
    r = run_cli("emit", cfg, "--target", "dsp", "-o", tmp_path / "place")
    assert r.returncode == 0, r.stderr
    # 8 s runs (the untuned loop is slow on some plants): it limit-cycles on several
    r = run_cli("sil", tmp_path / "place", "--sweep", "20", "--duration", "8", "--json")
    s = json.loads(r.stdout)
    assert r.returncode == 1 and s["converged"] < 20 and s["verdicts"]["limit cycle"] >= 1


def test_refined_grid_is_parity_free(motor):
    """Odd and even counts give the same vertices within REFINED_PARITY_TOL (relative to
    the largest vertex entry); the uniform grid moves them by more than 10 times."""
    ref = [design_servo(_with(motor, points=n, grid="refined")).model for n in (1000, 1001)]
    V0, V1 = (m.vertices for m in ref)
    assert np.max(np.abs(V0 - V1)) / np.max(np.abs(V0)) < quality.REFINED_PARITY_TOL
    for m in ref:
        g = m.grid[0]
        assert 0.0 in g and g[0] == -50.0 and g[-1] == 50.0 and not is_uniform(g)
        assert m.error["max"] < 1e-3 * m.singular_values[0][0]        # 42 against 5.6e5
    d = design_servo(_with(motor, points=1000, grid="refined"))
    assert quality.check_parity(d.cfg, d.model, _transform) == []
    assert quality.check_tp_error(d.model, d.cfg) == []


def test_refined_weights_interpolate_on_the_grid(motor):
    from tpgen.control.simulate import blended_gains
    d = design_servo(_with(motor, points=1001, grid="refined", ))
    m = d.model
    g = m.grid[0]
    for j in (0, 499, 500, 501, 1000):                      # at grid points: the rows
        assert np.allclose(m.weight([g[j]])[0], m.grid_weights[0][j], atol=1e-12)
    mid = 0.5 * (g[510] + g[511])
    assert np.allclose(m.weight([mid])[0], 0.5 * (m.grid_weights[0][510]
                                                  + m.grid_weights[0][511]), atol=1e-12)
    K = blended_gains(m, d.ctrl)
    Kref = np.einsum("i,imk->mk", m.weight([mid])[0], d.ctrl.gains)[0]
    assert np.allclose(K(mid), Kref, rtol=1e-12)


def test_refined_is_the_default_and_the_example_keeps_uniform(motor):
    assert motor.tp.grid == "uniform" and motor.raw["tp"]["grid"] == "uniform"
    raw = {k: dict(v) if isinstance(v, dict) else v for k, v in motor.raw.items()}
    del raw["tp"]["grid"]
    assert config_from_dict(raw).tp.grid == "refined"


def test_cli_design_prints_warnings(tmp_path):
    r = run_cli("design", MY_MOTOR)
    assert r.returncode == 0, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln]
    # the unstable sampled loop first, then the plant gate's finding (emit refuses this
    # design for both), then the quality checks
    assert len(lines) == 5 and all(ln.startswith("tpgen: warning: ") for ln in lines)
    assert "sampled loop" in lines[0] and lines[0].endswith("[control.sample_time]")
    assert "plant's closed loop is unstable" in lines[1] and lines[1].endswith("[tp.grid]")
    r = run_cli("design", MY_MOTOR, "--json")
    assert r.returncode == 0
    ws = json.loads(r.stdout)["warnings"]
    assert len(ws) == 5 and any("parity" in w for w in ws)
    r = run_cli("design", "--json")    # the preset: the plant gate's finding, the TP error
    assert r.returncode == 0
    w, e = json.loads(r.stdout)["warnings"]
    assert w.endswith("[tp.grid]") and "TP model is poor" in e and "58.6 %" in e
    assert r.stderr == f"tpgen: warning: {w}\ntpgen: warning: {e}\n"


def test_cli_refined_emit_and_sil_are_clean(tmp_path):
    cfg = _toml(tmp_path, "m.toml", lambda t: t.replace('grid = "uniform"', 'grid = "refined"')
                .replace('# sign = "smooth"', 'sign_gain = 20\n# sign = "smooth"'))
    r = run_cli("design", cfg)
    assert r.returncode == 0 and "warning" not in r.stderr, r.stderr
    out = tmp_path / "mod"
    r = run_cli("emit", cfg, "--target", "dsp", "-o", out)
    assert r.returncode == 0, r.stderr
    # only the certificate's warning (no common Lyapunov function) and the undeclared
    # theta range's (item 14), no quality warning
    (w,) = _theta_range_warnings(r.stderr)
    assert [ln for ln in r.stderr.splitlines() if "not certified" not in ln] == [
        f"tpgen: warning: {w}"]
    m = json.loads((out / "manifest.json").read_text())
    assert m["warnings"] == [w]
    r = run_cli("sil", out, "--duration", "2")
    assert r.returncode == 0 and "PASS" in r.stdout, r.stdout + r.stderr


def test_cli_emit_records_warnings(tmp_path):
    cfg = _toml(tmp_path, "m.toml", lambda t: t.replace("points = 1001", "points = 1000"))
    out = tmp_path / "mod"
    r = run_cli("emit", cfg, "--target", "host", "-o", out, "--unsafe-unstable-plant")
    assert r.returncode == 0, r.stderr
    m = json.loads((out / "manifest.json").read_text())
    assert len(m["warnings"]) == 2 and any("parity" in w for w in m["warnings"])
    assert all(f"tpgen: warning: {w}" in r.stderr for w in m["warnings"])
