"""The one reader of manifest.json: typed, validated, and it refuses stale modules."""

import hashlib
import json
import shutil
from pathlib import Path

import pytest

from tpgen import __version__
from tpgen.codegen.manifest import (MANIFEST_FORMAT, SEAL_KEY, Module, ModuleError,
                                    ModuleFormatError, Signal, read_manifest, seal)
from tpgen.codegen.plan import PLAN_FORMAT, FixedPointPlan, PlanFormatError
from tpgen.errors import FormatVersionError
from tpgen.verify.build import cached_module

FIXTURE = Path(__file__).parent / "fixtures" / "pilmod"


@pytest.fixture
def copy_of(dsp_dir, tmp_path):
    d = tmp_path / "dc_servo"
    shutil.copytree(dsp_dir, d)
    return d


def test_generated_module_is_typed(dsp_dir):
    m = Module.from_dir(dsp_dir, target="dsp")
    assert (m.name, m.target, m.nx, m.sample_period_ns) == ("dc_servo", "dsp", 3, 50000)
    assert [s.name for s in m.inputs] == ["theta", "omega", "current"]
    assert isinstance(m.output, Signal) and m.output.frac_bits == 16
    assert m.inputs[1].frac_bits == 28 and m.inputs[1].declared_max == 4.0
    assert m.q_range(1) == (-(2 ** 30), 2 ** 30 - 1)
    assert m.plan.name == "dc_servo" and m.model["name"] == "dc_servo"
    assert set(m.files) == {"dc_servo.c", "dc_servo.h"}


def test_the_recorded_fields_are_typed(preset, plan, tmp_path):
    from tpgen.pipeline import emit_servo
    dsp_dir = tmp_path / "dc_servo"          # its own: other tests annotate the shared one
    emit_servo(preset, "dsp", dsp_dir, plan=plan)
    m = Module.from_dir(dsp_dir, target="dsp")
    assert m.format == MANIFEST_FORMAT == 3 and m.to_dict()["plan"]["format"] == PLAN_FORMAT
    assert m.generator == f"tpgen {__version__}" and m.has_plan
    assert m.model_sha256 == preset.cfg.sha256() and len(m.manifest_sha256) == 64
    assert m.integrator is None and not m.integral and m.references == ()
    assert m.du_bound == m.plan.du_bound > 0
    assert m.lut["points"] == m.plan.lut_summary()["points"]
    assert m.annotation("cortex_m4") is None and m.substeps is None
    assert read_manifest(dsp_dir)["target"] == "dsp" and read_manifest(FIXTURE.parent) is None


def test_an_integral_modules_fields(tmp_path):
    from tpgen.model.config import load_config
    from tpgen.pipeline import design_servo, emit_servo
    root = Path(__file__).resolve().parents[1]
    d = design_servo(load_config(str(root / "examples" / "dc_servo_integral.toml")))
    m = Module.from_dir(emit_servo(d, "dsp", tmp_path / "i").out_dir)
    assert m.integral and m.integrator.name == "integral" and m.nx == 3
    assert m.integrator.unit == "rad s" and m.integrator.declared_max > 0
    assert [r.name for r in m.references] == ["theta_ref"]
    assert m.references[0].frac_bits == m.inputs[0].frac_bits
    assert set(m.declared_ranges()) == {"theta", "omega", "current", "integral"}


def _sealed_as(d, fmt, **changes):
    """Write d's manifest as another tpgen would have: format ``fmt`` (None: no number,
    before formats were numbered), sealed as tpgen seals."""
    m = json.loads((d / "manifest.json").read_text())
    m.pop(SEAL_KEY)
    m.pop("format")
    m.update(changes)
    if fmt is not None:
        m["format"] = fmt
    m[SEAL_KEY] = hashlib.sha256(json.dumps(m, sort_keys=True, separators=(",", ":"))
                                 .encode()).hexdigest()
    (d / "manifest.json").write_text(json.dumps(m))


def test_a_manifest_of_an_older_format_is_refused(copy_of, cli):
    _sealed_as(copy_of, 2)
    with pytest.raises(ModuleFormatError) as exc:
        Module.from_dir(copy_of)
    assert isinstance(exc.value, FormatVersionError) and isinstance(exc.value, ModuleError)
    assert exc.value.key == str(copy_of.resolve() / "manifest.json")
    assert (exc.value.found, exc.value.expected) == (2, MANIFEST_FORMAT)
    assert (f"manifest format 2 (written by tpgen {__version__}); tpgen {__version__} "
            f"reads manifest format {MANIFEST_FORMAT} only: emit the module again"
            in str(exc.value))
    r = cli("sil", copy_of, "--duration", "0.01")
    assert r.returncode == 2 and r.stdout == "" and "manifest format 2" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_a_manifest_before_format_numbers_is_refused(copy_of):
    _sealed_as(copy_of, None, generator_version="0.2.0")
    with pytest.raises(ModuleFormatError, match=r"manifest without a format number "
                       r"\(written by tpgen 0.2.0\), older than format 3"):
        Module.from_dir(copy_of)


def test_a_plan_of_another_format_is_refused(copy_of, plan):
    old = dict(plan.to_dict(), format=2)
    with pytest.raises(FormatVersionError, match="plan format 2; .* reads plan format 3"):
        FixedPointPlan.from_dict(old, where="x/manifest.json")
    with pytest.raises(PlanFormatError):           # a malformed one is another error
        FixedPointPlan.from_dict(dict(plan.to_dict(), surprise=1))
    assert FixedPointPlan.from_dict(plan.to_dict()) == plan
    _edit_plan(copy_of, lambda p: p.update(format=2))
    with pytest.raises(ModuleFormatError, match="plan format 2") as exc:
        Module.from_dir(copy_of)
    assert exc.value.key.endswith("manifest.json")


def test_the_build_cache_emits_an_older_format_again(copy_of, dsp_dir):
    _sealed_as(copy_of, 2)
    emitted = []

    def emit(folder):
        emitted.append(folder)
        shutil.rmtree(folder)
        shutil.copytree(dsp_dir, folder)
    assert cached_module(copy_of, "dsp", emit).format == MANIFEST_FORMAT
    assert emitted == [copy_of]


def test_hand_written_module_needs_four_keys():
    m = Module.from_dir(FIXTURE)
    assert m.target is None and m.files == {} and m.nx == 3
    with pytest.raises(ModuleError, match="'plan' missing"):
        m.plan


def test_an_edited_file_is_refused(copy_of, cli):
    with open(copy_of / "dc_servo.c", "a") as fh:
        fh.write("/* edited */\n")
    with pytest.raises(ModuleError, match="edited since tpgen wrote it"):
        Module.from_dir(copy_of)
    r = cli("sil", copy_of, "--duration", "0.01")
    assert r.returncode == 2 and "edited since" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and r.stdout == ""


@pytest.mark.parametrize("damage,match", [
    (lambda d: (d / "dc_servo.h").unlink(), "missing"),
    (lambda d: (d / "manifest.json").write_text("{not json"), "not a readable JSON"),
    (lambda d: (d / "manifest.json").write_text("[]"), "JSON object"),
    (lambda d: _edit(d, sample_time_s=0), "sample_time_s"),
    (lambda d: _edit(d, inputs=[]), "inputs"),
    (lambda d: _edit(d, name="dc-servo"), "C identifier"),
    (lambda d: _edit(d, files=["dc_servo.c"]), "'files'"),
    (lambda d: _edit(d, files={"../x/dc_servo.c": "0" * 64}), "own folder"),
    (lambda d: _edit_plan(d, lambda p: p.pop("G")), "'plan' is malformed"),
    (lambda d: _edit_plan(d, lambda p: p["luts"][0]["sides"][0].pop("offset")),
     "'plan' is malformed"),
    (lambda d: _edit_plan(d, lambda p: p.update(nx=4)), "'plan' is for 'dc_servo' with 4"),
])
def test_malformed_modules_are_one_error(copy_of, damage, match):
    damage(copy_of)
    with pytest.raises(ModuleError, match=match):
        Module.from_dir(copy_of)


def _edit_plan(d, change):
    m = json.loads((d / "manifest.json").read_text())
    change(m["plan"])
    (d / "manifest.json").write_text(json.dumps(seal(m)))


def test_a_malformed_plan_is_one_line_and_exit_2(copy_of, cli):
    _edit_plan(copy_of, lambda p: p["output"].pop("sat_q"))
    r = cli("sil", copy_of, "--duration", "0.01")
    assert r.returncode == 2 and "'plan' is malformed" in r.stderr and "sat_q" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def _edit(d, **changes):
    """Change keys and reseal: what the field checks see (the seal is tested apart)."""
    m = json.loads((d / "manifest.json").read_text())
    m.update(changes)
    (d / "manifest.json").write_text(json.dumps(seal(m)))


@pytest.mark.parametrize("change", [
    lambda m: m["files"].update({"dc_servo.c": "0" * 64}),      # a wrong hash
    lambda m: m.update(du_bound=1.0),                          # a loosened claim
    lambda m: m["plan"]["luts"][0]["table"][3].__setitem__(0, 0),
])
def test_a_hand_edited_manifest_is_refused(copy_of, cli, change):
    m = json.loads((copy_of / "manifest.json").read_text())
    change(m)
    (copy_of / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(ModuleError, match="manifest_sha256 does not match"):
        Module.from_dir(copy_of)
    for cmd in (("sil", copy_of, "--duration", "0.01"), ("pil", copy_of),
                ("firmware", copy_of, "-o", copy_of.parent / "fw")):
        r = cli(*cmd)
        assert r.returncode == 2 and "does not match" in r.stderr, cmd
        assert len(r.stderr.strip().splitlines()) == 1


def test_target_is_checked(cli, tmp_path):
    out = tmp_path / "h"
    assert cli("emit", "--unsafe-unstable-plant", "--target", "host", "-o", out).returncode == 0
    with pytest.raises(ModuleError, match="need 'dsp'"):
        Module.from_dir(out, target="dsp")
    assert Module.from_dir(out, target=("dsp", "host")).target == "host"
    r = cli("pil", out)
    assert r.returncode == 2 and "module target is 'host'" in r.stderr


def test_plant_module(tmp_path):
    from tpgen.model.config import load_config
    from tpgen.codegen.plant import emit_plant
    emit_plant(load_config(), tmp_path / "p")
    m = Module.from_dir(tmp_path / "p", target="plant")
    assert m.c_file.name == "dc_servo_plant.c" and m.inputs == () and m.output is None
    with pytest.raises(ModuleError, match="need 'dsp'"):
        Module.from_dir(tmp_path / "p", target="dsp")


def test_the_recorded_design_is_the_design(preset, dsp_dir):
    import numpy as np
    d = Module.from_dir(dsp_dir).designed()
    assert d.cfg.sha256() == preset.cfg.sha256()
    assert np.array_equal(d.ctrl.gains, preset.ctrl.gains)
    assert np.array_equal(d.model.vertices, preset.model.vertices)
    assert all(np.array_equal(a, b) for a, b in zip(d.model.grid_weights,
                                                     preset.model.grid_weights))
    P = np.linspace(-5, 5, 1001)[:, None]
    assert np.array_equal(d.model.evaluate_batch(P), preset.model.evaluate_batch(P))


def test_verification_never_designs_again(dsp_dir, monkeypatch):
    import tpgen.pipeline
    from tpgen.target.pil_loop import representative_inputs
    from tpgen.verify.sil import run_sil, run_sweep

    def refuse(*a, **k):
        raise AssertionError("verification re-ran the design")
    monkeypatch.setattr(tpgen.pipeline, "design_servo", refuse)
    monkeypatch.setattr(tpgen.pipeline, "_transform", refuse)
    for case in ("nm-tp", "nm-lf", "lm-lf"):
        r = run_sil(dsp_dir, case=case, duration=0.05)     # too short: inconclusive
        assert r.mismatches == 0 and r.verdict.verdict == "inconclusive"
    assert run_sweep(dsp_dir, 1, duration=0.05).mismatches == 0
    assert representative_inputs(dsp_dir).shape[1] == 3
