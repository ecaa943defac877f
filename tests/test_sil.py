"""Software-in-the-loop: the compiled C controller in closed loop with the plant."""

import json
import tomllib
from pathlib import Path

import pytest

from tpgen.verify.sil import run_sil, run_sweep
from tpgen.verify.sweep import perturbation

ROOT = Path(__file__).resolve().parents[1]


def diverging_module(out, **control):
    """examples/small_servo.toml with ``control`` changed, emitted through the library
    (which, unlike `tpgen design`, has no stability gate)."""
    from tpgen.model.config import config_from_dict
    from tpgen.pipeline import design_servo, emit_servo
    raw = tomllib.loads((ROOT / "examples" / "small_servo.toml").read_text())
    raw["control"].update(control)
    emit_servo(design_servo(config_from_dict(raw)), "dsp", out)
    return out


@pytest.fixture(scope="module")
def slow_sampled(tmp_path_factory):
    # Ts = 0.5 s: the sampled loop is unstable (θ runs from −0.2 to −39.9 rad)
    return diverging_module(tmp_path_factory.mktemp("div") / "small_servo", sample_time=0.5)


@pytest.fixture(scope="module")
def nm_tp_2s(dsp_dir):
    return run_sil(dsp_dir, case="nm-tp", duration=2.0)


def test_nm_tp_2s_tracks_the_float_loop(nm_tp_2s):
    r = nm_tp_2s
    assert r.steps == 40000                       # 20 kHz
    assert r.mismatches == 0
    assert r.max_dtheta <= 1e-5
    assert r.max_du_v <= r.du_bound
    assert r.passed


def test_c_tp_beats_c_lf_at_8s(dsp_dir):
    tp = run_sil(dsp_dir, case="nm-tp", duration=8.0)
    lf = run_sil(dsp_dir, case="nm-lf", duration=8.0)
    assert tp.mismatches == 0 and lf.mismatches == 0
    assert abs(tp.x[-1, 0]) < 0.5 * abs(lf.x[-1, 0])
    # and the C loops end where the float loops end
    assert tp.x[-1, 0] == pytest.approx(tp.x_float[-1, 0], abs=1e-5)
    assert lf.x[-1, 0] == pytest.approx(lf.x_float[-1, 0], abs=1e-5)


def test_sil_cli_json(cli, tmp_path):
    out = tmp_path / "m"
    assert cli("emit", "--unsafe-unstable-plant", "--target", "dsp", "-o", out).returncode == 0
    r = cli("sil", out, "--case", "nm-lf", "--duration", "0.2", "--json")
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["case"] == "nm-lf" and s["steps"] == 4000 and s["mismatches"] == 0
    assert s["pass"] is True and s["max_abs_du_v"] <= s["du_bound"]
    assert s["converged"] is True and s["convergence"] is None
    r = cli("sil", out, "--duration", "0.1")       # short for the −1 s⁻¹ pole: still settled
    assert r.returncode == 0 and "PASS" in r.stdout and "0 mismatches" in r.stdout
    assert "  loop: converged\n" in r.stdout


def test_preset_converges_in_every_case(dsp_dir, nm_tp_2s):
    assert nm_tp_2s.converged and nm_tp_2s.convergence is None
    for case in ("nm-lf", "lm-lf"):
        r = run_sil(dsp_dir, case=case, duration=0.1)
        assert r.converged and r.passed, (case, r.convergence)


def test_sil_fails_a_diverging_loop_that_c_reproduces(cli, slow_sampled):
    r = cli("sil", slow_sampled, "--json")
    assert r.returncode == 1, r.stderr
    s = json.loads(r.stdout)
    # C equals the bit-exact model and tracks its float reference ...
    assert s["mismatches"] == 0 and s["max_abs_du_v"] <= s["du_bound"]
    assert s["max_abs_dtheta"] <= s["theta_tol"]
    # ... but the loop runs away, so the run fails
    assert s["final_theta_c"] < -39.0
    assert s["converged"] is False and s["pass"] is False
    assert s["convergence"] == "|theta(T)| = 39.9 rad >= |theta0| = 0.2 rad"
    r = cli("sil", slow_sampled)
    assert r.returncode == 1 and r.stderr == ""
    assert "C vs bit-exact model:  0 mismatches" in r.stdout
    assert ("  loop: DIVERGED (|theta(T)| = 39.9 rad >= |theta0| = 0.2 rad)\n  FAIL\n"
            in r.stdout)
    assert "PASS" not in r.stdout


def test_sil_fails_an_unstable_pole(tmp_path):
    d = diverging_module(tmp_path / "small_servo", poles=[1.0, -300.0, -1500.0])
    r = run_sil(d, duration=0.2)
    assert r.mismatches == 0 and r.max_du_v <= r.du_bound and r.max_dtheta <= r.theta_tol
    assert not r.converged and not r.passed
    assert r.convergence.startswith("|theta(T)| = 0.226 rad >= |theta0| = 0.2 rad")
    assert r.summary()["convergence"] == r.convergence


def test_sweep_counts_diverging_runs(slow_sampled):
    r = run_sweep(slow_sampled, 3, duration=1.0, seed=1)
    assert r.converged == 0 and not r.all_converged and r.mismatches == 0
    assert [n for n, _ in r.failures] == [0, 1, 2]
    f = r.summary()["first_failure"]
    assert f["run"] == 0 and f["reason"].startswith("|theta(T)| = ")
    assert f["reason"].endswith("rad >= |theta0| = 0.2 rad")
    # run i's factors are drawn from (seed, i) alone (tpgen.verify.sweep.perturbation)
    assert (f["friction_factor"], f["inertia_factor"]) == perturbation(1, 0)
    assert [tuple(v) for v in r.factors] == [perturbation(1, i) for i in range(3)]


def test_sweep_cli_reports_the_first_failure(cli, slow_sampled):
    r = cli("sil", slow_sampled, "--sweep", "2", "--duration", "1")
    assert r.returncode == 1
    assert "converged: 0/2" in r.stdout and "first failure: run 0 (" in r.stdout
    assert r.stdout.rstrip().endswith("FAIL")


def test_sil_cli_bad_dir(cli, tmp_path):
    r = cli("sil", tmp_path)
    assert r.returncode == 2 and "manifest.json" in r.stderr and r.stdout == ""
