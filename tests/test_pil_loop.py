"""tpgen firmware / tpgen pil: the published case on the emulated Cortex-M4."""

import json
import os
import shutil
import tomllib
from pathlib import Path

import pytest

from tpgen.target.firmware import check_no_float
from tests.conftest import qemu_pids

needs_target = pytest.mark.skipif(
    not (shutil.which("arm-none-eabi-gcc") and shutil.which("qemu-system-arm")),
    reason="ARM toolchain or qemu-system-arm not installed")


@pytest.fixture(scope="module")
def module_copy(dsp_dir, tmp_path_factory):
    d = tmp_path_factory.mktemp("pil") / "dc_servo"
    shutil.copytree(dsp_dir, d)
    return d


@needs_target
def test_pil_nm_tp_half_second(cli, module_copy):
    r = cli("pil", module_copy, "--case", "nm-tp", "--duration", "0.5", "--json")
    assert r.returncode == 1, r.stderr      # 0.5 s: too short for the -1 1/s pole
    s = json.loads(r.stdout)
    assert s["steps"] == 10_000 and s["mismatches"] == 0 and s["max_abs_du_lsb"] == 0
    for k in ("elf", "bin", "hex"):
        assert os.path.getsize(s[k]) > 0
    assert check_no_float(s["elf"]) == []
    ips = s["instructions_per_step"]
    assert ips["max"] <= 60 and ips["min"] > 20 and ips["n"] > 100
    assert s["flash_bytes"] > 0 and s["ram_bytes"] > 0
    assert s["verdict"] == "inconclusive" and s["pass"] is False
    assert s["convergence"].startswith("INCONCLUSIVE (needs about ")
    m = json.loads((module_copy / "manifest.json").read_text())
    assert m["cortex_m4"]["instructions_per_step"] == ips
    # the run is recorded by case, for the .c it ran, where `tpgen report` reads it
    rec = m["pil"]["nm-tp"]
    assert rec["source_sha256"] == m["files"]["dc_servo.c"]
    assert (rec["steps"], rec["mismatches"], rec["max_abs_du_lsb"]) == (10_000, 0, 0)
    assert rec["duration_s"] == pytest.approx(0.5) and rec["pass"] is False
    assert rec["verdict"] == "inconclusive"
    assert rec["final_theta"] == s["final_state"]["theta"]
    assert rec["board"] == "mps2-an386" and rec["qemu_machine"] == "mps2-an386"
    assert rec["retries"] == 0 and rec["target_cycles"] is None
    assert 0 < rec["round_trip_median_s"] <= rec["round_trip_p99_s"]
    from tpgen.codegen.manifest import Module
    from tpgen.report.report import module_context
    mod = Module.from_dir(module_copy, target="dsp")
    pil = module_context(mod, mod.designed().cfg)["pil"]
    assert [(r["case"], r["verdict"]) for r in pil] == [("nm-tp", "FAIL")]
    assert {r["key"]: r["value"] for r in pil[0]["rows"]}["steps, plant time"] == \
        "10000, 0.5 s"


@needs_target
def test_pil_fails_a_diverging_loop(cli, tmp_path):
    from tpgen.model.config import config_from_dict
    from tpgen.pipeline import design_servo, emit_servo
    from tpgen.target.pil_loop import run_pil
    from tpgen.verify.sil import run_sil
    raw = tomllib.loads((Path(__file__).resolve().parents[1] / "examples" /
                         "small_servo.toml").read_text())
    raw["control"]["sample_time"] = 0.5          # the sampled loop is unstable
    d = tmp_path / "small_servo"
    emit_servo(design_servo(config_from_dict(raw)), "dsp", d)
    r = run_pil(d, duration=1.0)
    assert r["steps"] == 2 and r["mismatches"] == 0      # the target computes what it should
    assert r["final_state"]["theta"] < -39.0
    assert r["converged"] is False and r["pass"] is False
    assert r["verdict"] == "diverged"
    assert r["convergence"] == run_sil(d, duration=1.0).convergence     # SIL's verdict
    assert r["convergence"].startswith("DIVERGED (|theta| = ")
    c = cli("pil", d, "--duration", "1.0")
    assert c.returncode == 1, c.stderr
    assert "mismatches vs bit-exact model: 0" in c.stdout
    assert f"  loop: {r['convergence']}\n  FAIL" in c.stdout
    rec = json.loads((d / "manifest.json").read_text())["pil"]
    assert list(rec) == ["nm-tp"] and rec["nm-tp"]["pass"] is False
    assert rec["nm-tp"]["convergence"] == r["convergence"]
    # a run that is not to be recorded leaves the manifest alone
    before = (d / "manifest.json").read_bytes()
    run_pil(d, duration=1.0, case="step", record=False)
    assert (d / "manifest.json").read_bytes() == before


@needs_target
def test_firmware_cli(cli, module_copy, tmp_path):
    r = cli("firmware", module_copy, "-o", tmp_path / "fw", "--json")
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["instructions_per_step"]["max"] <= 60
    assert s["mismatches_vs_bit_exact"] == 0          # the ARM DSP path equals the model
    for k in ("elf", "bin", "hex", "map"):
        assert os.path.isfile(s[k])
    r = cli("firmware", module_copy, "-o", tmp_path / "fw")
    assert r.returncode == 0 and "Cortex-M4 instructions" in r.stdout


@needs_target
@pytest.mark.parametrize("fault", ["corrupt", "drop"])
def test_pil_detects_faults_and_cleans_up(module_copy, fault):
    """Without retries a fault ends the run; with them (the default) the frame goes
    again and the loop is the clean run's to the last bit."""
    from tpgen.target.protocol import PilError
    from tpgen.target.pil_loop import run_pil
    before = qemu_pids()
    with pytest.raises(PilError) as e:
        run_pil(module_copy, duration=0.05, timeout=0.5, fault_at={300: fault}, retries=0)
    assert ("CRC" if fault == "corrupt" else "timeout") in str(e.value)
    assert qemu_pids() <= before                     # no qemu left behind
    r = run_pil(module_copy, duration=0.05, timeout=0.2, fault_at={300: fault})
    clean = run_pil(module_copy, duration=0.05)
    assert r["retries"] == 1 and r["faults"] == {"rejected: CRC mismatch" if fault == "corrupt"
                                                 else "timeout": 1}
    assert r["target_bye"] == {"steps": 1000, "rejected": int(fault == "corrupt"),
                               "replayed": 0}
    assert r["mismatches"] == 0 and r["final_state"] == clean["final_state"]
    assert clean["retries"] == 0 and clean["faults"] == {}
    assert qemu_pids() <= before




def test_pil_missing_module_is_bad_input(cli, tmp_path):
    r = cli("pil", tmp_path / "nothing")
    assert r.returncode == 2 and r.stdout == "" and len(r.stderr.strip().splitlines()) == 1


def test_pil_runs_the_plant_friction_the_config_names(tmp_path):
    """[simulation] plant_sign reaches the PIL loop's simulated plant, and the report
    says which friction it had (issue 22, item 14)."""
    from tpgen.model.config import config_from_dict
    from tpgen.pipeline import design_servo, emit_servo
    from tpgen.target.pil_loop import run_pil
    raw = tomllib.loads((Path(__file__).parent.parent / "examples" /
                         "my_motor_tuned.toml").read_text())
    raw["simulation"] = {"plant_sign": "exact"}
    emit_servo(design_servo(config_from_dict(raw)), "dsp", tmp_path / "m")
    r = run_pil(tmp_path / "m", duration=0.05, build_dir=tmp_path / "fw", record=False)
    assert r["plant_friction"] == "exact sign (the design has smooth sign, sign_gain 20 s/rad)"
    assert "  plant friction: exact sign (the design has" in r.format()
    assert r["mismatches"] == 0 and r["stray_rejections"] == 0
