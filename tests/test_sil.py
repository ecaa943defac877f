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


@pytest.fixture(scope="module")
def settling(tmp_path_factory):
    """examples/small_servo.toml on its uniform grid: a loop that settles in 0.32 s."""
    from tpgen.model.config import config_from_dict
    from tpgen.pipeline import design_servo, emit_servo
    raw = tomllib.loads((ROOT / "examples" / "small_servo.toml").read_text())
    raw["tp"]["grid"] = "uniform"
    out = tmp_path_factory.mktemp("settling") / "small_servo"
    emit_servo(design_servo(config_from_dict(raw)), "dsp", out)
    return out


def test_nm_tp_2s_tracks_the_float_loop(nm_tp_2s):
    r = nm_tp_2s
    assert r.steps == 40000                       # 20 kHz
    assert r.mismatches == 0
    assert r.max_dtheta <= 1e-5
    assert r.max_du_v <= r.du_bound
    # the C agrees, but 2 s is too short for the -1 1/s pole to settle: not a pass
    assert r.verdict.verdict == "inconclusive" and not r.passed
    assert r.verdict.needs_duration > 4.0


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
    assert r.returncode == 1, r.stderr             # too short to settle: inconclusive
    s = json.loads(r.stdout)
    assert s["case"] == "nm-lf" and s["steps"] == 4000 and s["mismatches"] == 0
    assert s["pass"] is False and s["max_abs_du_v"] <= s["du_bound"]
    assert s["converged"] is False and s["verdict"] == "inconclusive"
    assert s["loop"]["needs_duration_s"] > 0.2 and s["loop"]["band_rad"] == 1e-3
    assert s["convergence"].startswith("INCONCLUSIVE (needs about ")
    r = cli("sil", out, "--duration", "0.1")       # short for the −1 s⁻¹ pole
    assert r.returncode == 1 and "FAIL" in r.stdout and "0 mismatches" in r.stdout
    assert "  loop: INCONCLUSIVE (needs about " in r.stdout


def test_sil_cli_passes_a_loop_that_settles(cli, settling):
    r = cli("sil", settling, "--duration", "1")
    assert r.returncode == 0, r.stdout + r.stderr
    assert ("  loop: converged (band +-0.002 rad, tail 0.2 s = 2001 samples)\n  PASS\n"
            in r.stdout)
    r = cli("sil", settling, "--case", "step", "--duration", "1")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "  settling time 0." in r.stdout and "  loop: tracked (band" in r.stdout


def test_a_settling_loop_converges_in_every_case(settling):
    for case, T in (("nm-tp", 1.0), ("lm-lf", 1.0), ("nm-lf", 3.0), ("step", 1.0)):
        r = run_sil(settling, case=case, duration=T)
        assert r.converged and r.passed, (case, r.convergence)
        assert r.convergence is None and r.summary()["verdict"] in ("converged", "tracked")


def test_the_preset_is_inconclusive_in_every_short_case(dsp_dir, nm_tp_2s):
    assert not nm_tp_2s.converged and nm_tp_2s.convergence.startswith("INCONCLUSIVE")
    for case in ("nm-lf", "lm-lf"):
        r = run_sil(dsp_dir, case=case, duration=0.1)
        assert r.verdict.verdict == "inconclusive" and r.mismatches == 0, case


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
    assert s["verdict"] == "diverged"
    assert s["convergence"] == ("DIVERGED (|theta| = 45.3 rad in the tail, not below 0.2 rad"
                                " (the offset at the start))")
    r = cli("sil", slow_sampled)
    assert r.returncode == 1 and r.stderr == ""
    assert "C vs bit-exact model:  0 mismatches" in r.stdout
    assert (f"  loop: {s['convergence']}\n  FAIL\n" in r.stdout)
    assert "PASS" not in r.stdout


def test_sil_fails_an_unstable_pole(tmp_path):
    d = diverging_module(tmp_path / "small_servo", poles=[1.0, -300.0, -1500.0])
    r = run_sil(d, duration=0.2)
    assert r.mismatches == 0 and r.max_du_v <= r.du_bound and r.max_dtheta <= r.theta_tol
    assert not r.converged and not r.passed
    assert r.verdict.verdict == "diverged"
    assert r.convergence.startswith("DIVERGED (|theta| = 0.2")
    assert r.convergence.endswith(" rad in the tail, not below 0.2 rad (the offset at the start))")
    assert r.summary()["convergence"] == r.convergence


def test_sweep_counts_diverging_runs(slow_sampled):
    r = run_sweep(slow_sampled, 3, duration=1.0, seed=1)
    assert r.converged == 0 and not r.all_converged and r.mismatches == 0
    assert [n for n, _ in r.failures] == [0, 1, 2]
    f = r.summary()["first_failure"]
    assert f["run"] == 0 and f["reason"].startswith("DIVERGED (|theta| = ")
    assert f["reason"].endswith("rad in the tail, not below 0.2 rad (the offset at the start))")
    assert r.verdicts == {"diverged": 3} and r.summary()["verdicts"] == {"diverged": 3}
    # run i's factors are drawn from (seed, i) alone (tpgen.verify.sweep.perturbation)
    assert (f["friction_factor"], f["inertia_factor"]) == perturbation(1, 0)
    assert [tuple(v) for v in r.factors] == [perturbation(1, i) for i in range(3)]


def test_sweep_cli_reports_the_first_failure(cli, slow_sampled):
    r = cli("sil", slow_sampled, "--sweep", "2", "--duration", "1")
    assert r.returncode == 1
    assert "converged: 0/2 (diverged 2)" in r.stdout and "first failure: run 0 (" in r.stdout
    assert r.stdout.rstrip().endswith("FAIL")


def test_sil_cli_bad_dir(cli, tmp_path):
    r = cli("sil", tmp_path)
    assert r.returncode == 2 and "manifest.json" in r.stderr and r.stdout == ""
