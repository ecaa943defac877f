"""tpgen emit: files, manifest, determinism, ownership and atomicity."""

import hashlib
import json

import pytest

from tpgen.codegen.emit import emit_files
from tpgen.codegen.render import c_ulong
from tpgen.errors import EmitError
from tpgen.model.config import PRESETS

from .conftest import toml_of

PRESET = PRESETS["dc-servo"]


def test_emit_writes_module_and_manifest(cli, tmp_path):
    out = tmp_path / "m"
    r = cli("emit", "--unsafe-unstable-plant", "--target", "dsp", "-o", out)
    assert r.returncode == 0, r.stderr
    names = sorted(p.name for p in out.iterdir())
    assert names == ["dc_servo.c", "dc_servo.h", "manifest.json"]
    m = json.loads((out / "manifest.json").read_text())
    for k in ("name", "target", "generator_version", "model_sha256", "sample_time_s",
              "inputs", "output", "lut", "du_bound", "files"):
        assert k in m
    assert m["name"] == "dc_servo" and m["target"] == "dsp" and m["sample_time_s"] == 5e-5
    assert [i["name"] for i in m["inputs"]] == ["theta", "omega", "current"]
    for i in m["inputs"] + [m["output"]]:
        assert set(i) >= {"name", "unit", "frac_bits", "word_bits", "min", "max"}
    assert m["lut"]["bytes"] <= 1024 and m["lut"]["max_weight_error"] <= 1e-3
    for n, h in m["files"].items():
        assert hashlib.sha256((out / n).read_bytes()).hexdigest() == h
    header = (out / "dc_servo.h").read_text()
    for needle in ("theta", "rad/s", "Q3.28", "5e-05 s", m["model_sha256"],
                   m["generator_version"], "#define DC_SERVO_NX 3",
                   "int32_t dc_servo_step(dc_servo_state_t *st, const int32_t x[DC_SERVO_NX]);"):
        assert needle in header


def test_default_output_dir(cli, tmp_path):
    r = cli("emit", "--unsafe-unstable-plant", "--target", "host", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    # the host variant has its own folder: it cannot land on the dsp module's
    assert (tmp_path / "build" / "dc_servo_host" / "dc_servo.c").is_file()
    assert not (tmp_path / "build" / "dc_servo").exists()


def test_byte_identical_across_processes_and_folders(cli, tmp_path):
    a, b = tmp_path / "a" / "x", tmp_path / "b" / "y"
    assert cli("emit", "--unsafe-unstable-plant", "--target", "dsp", "-o", a, env={"PYTHONHASHSEED": "1"}).returncode == 0
    assert cli("emit", "--unsafe-unstable-plant", "--target", "dsp", "-o", b, env={"PYTHONHASHSEED": "987"},
               cwd=tmp_path).returncode == 0
    for n in ("dc_servo.c", "dc_servo.h", "manifest.json"):
        assert (a / n).read_bytes() == (b / n).read_bytes(), n


def test_refuses_foreign_file_then_force(cli, tmp_path):
    out = tmp_path / "m"
    out.mkdir()
    (out / "dc_servo.c").write_text("/* my own code */\n")
    r = cli("emit", "--unsafe-unstable-plant", "--target", "dsp", "-o", out)
    assert r.returncode == 2 and "--force" in r.stderr and r.stdout == ""
    assert len(r.stderr.strip().splitlines()) == 1
    assert (out / "dc_servo.c").read_text() == "/* my own code */\n"
    assert sorted(p.name for p in out.iterdir()) == ["dc_servo.c"]
    r = cli("emit", "--unsafe-unstable-plant", "--target", "dsp", "-o", out, "--force")
    assert r.returncode == 0 and "tpgen" in (out / "dc_servo.c").read_text()
    # its own files it overwrites freely; an edited one is foreign again
    assert cli("emit", "--unsafe-unstable-plant", "--target", "dsp", "-o", out).returncode == 0
    with open(out / "dc_servo.h", "a") as fh:
        fh.write("/* edited */\n")
    assert cli("emit", "--unsafe-unstable-plant", "--target", "dsp", "-o", out).returncode == 2


def test_failed_emit_leaves_nothing(cli, tmp_path):
    cfg = dict(PRESET)
    cfg["fixedpoint"] = {"current": [-1e12, 1e12]}
    p = tmp_path / "bad.toml"
    p.write_text(toml_of(cfg))
    out = tmp_path / "m"
    r = cli("emit", p, "--target", "dsp", "-o", out)
    assert r.returncode == 2 and "fixedpoint.current" in r.stderr
    assert not out.exists() or not any(out.iterdir())


def test_non_convex_hull_is_refused_for_design_and_emit(cli, tmp_path):
    cfg = dict(PRESET)
    cfg["tp"] = dict(PRESET["tp"], hull="orthonormal")
    p = tmp_path / "orth.toml"
    p.write_text(toml_of(cfg))
    r = cli("design", p)
    assert r.returncode == 2 and "tp.hull" in r.stderr
    r = cli("emit", p, "--target", "dsp", "-o", tmp_path / "m")
    assert r.returncode == 2 and "tp.hull" in r.stderr and not (tmp_path / "m").exists()


def test_write_failure_midway_leaves_old_files(tmp_path, monkeypatch):
    """A full disk while staging the second file (injected ENOSPC): the old module
    stays, nothing staged is left."""
    out = tmp_path / "m"
    old = {"a.c": b"old a", "a.h": b"old h"}
    emit_files(out, old, {"generator": "tpgen", "name": "a", "target": "dsp",
                          "files": {n: hashlib.sha256(b).hexdigest() for n, b in old.items()}})
    monkeypatch.setenv("TPGEN_FAILPOINTS", "emit.write#2=enospc")
    with pytest.raises(EmitError, match="No space"):
        emit_files(out, {"a.c": b"new a", "a.h": b"new h"},
                   {"generator": "tpgen", "name": "a", "target": "dsp", "files": {}})
    monkeypatch.delenv("TPGEN_FAILPOINTS")
    assert (out / "a.c").read_bytes() == b"old a" and (out / "a.h").read_bytes() == b"old h"
    assert sorted(p.name for p in out.iterdir()) == ["a.c", "a.h", "manifest.json"]


def test_unsigned_long_literals():
    """A time in ns is an unsigned long whatever its value (16-bit-int targets)."""
    assert c_ulong(50000) == "50000UL"
    assert c_ulong(0) == "0UL" and c_ulong(2**32 - 1) == "4294967295UL"
    for bad in (-1, 2**32, 1.0, True):
        with pytest.raises(ValueError, match="sample_time_ns must be an int"):
            c_ulong(bad, "sample_time_ns")


def test_same_name_other_model_is_refused_then_force(cli, tmp_path):
    """Two configs that share a ``name`` (examples/my_motor.toml and
    my_motor_tuned.toml do) are two models: ownership is the config hash, so the
    second emit into the first's folder is refused; the same model again is not."""
    out = tmp_path / "m"
    assert cli("emit", "--unsafe-unstable-plant", "--target", "dsp", "-o", out).returncode == 0
    first = {p.name: p.read_bytes() for p in out.iterdir()}
    tuned = tmp_path / "tuned.toml"
    tuned.write_text(toml_of(dict(PRESET, control=dict(PRESET["control"], u_max=21.0))))
    r = cli("emit", tuned, "--unsafe-unstable-plant", "--target", "dsp", "-o", out)
    assert r.returncode == 2 and r.stdout == "", r.stderr
    line, = r.stderr.strip().splitlines()
    old_sha = json.loads(first["manifest.json"])["model_sha256"]
    assert str(out) in line and "another model" in line and "--force" in line
    assert old_sha[:12] in line and line.count("'dc_servo' (config sha256 ") == 2
    assert {p.name: p.read_bytes() for p in out.iterdir()} == first
    # the same model again replaces its own module silently
    assert cli("emit", "--unsafe-unstable-plant", "--target", "dsp", "-o", out).returncode == 0
    assert {p.name: p.read_bytes() for p in out.iterdir()} == first
    r = cli("emit", tuned, "--unsafe-unstable-plant", "--target", "dsp", "-o", out, "--force")
    assert r.returncode == 0, r.stderr
    assert json.loads((out / "manifest.json").read_text())["model_sha256"] != old_sha


def test_ownership_is_the_model_hash(tmp_path):
    """Through emit_files: same name and another model_sha256 is refused (the module
    and its records stay), the same hash is replaced, a hash-less module (hand-made
    manifests) is judged by its name as before."""
    out = tmp_path / "m"
    files = {"a.c": b"c", "a.h": b"h"}

    def manifest(sha, **extra):
        return {"generator": "tpgen", "name": "a", "target": "dsp", "model_sha256": sha,
                "files": {n: hashlib.sha256(b).hexdigest() for n, b in files.items()}} | extra

    emit_files(out, files, manifest("1" * 64, pil={"verdict": "PASS"}))
    with pytest.raises(EmitError, match=r"another model, 'a' \(config sha256 1{12}\), "
                                        r"not 'a' \(config sha256 2{12}\)"):
        emit_files(out, files, manifest("2" * 64))
    assert json.loads((out / "manifest.json").read_text())["pil"] == {"verdict": "PASS"}
    emit_files(out, files, manifest("1" * 64))
    assert "pil" not in json.loads((out / "manifest.json").read_text())
    emit_files(out, files, manifest(None))
    emit_files(out, files, manifest("2" * 64))
    emit_files(out, files, manifest("3" * 64), force=True)
    assert json.loads((out / "manifest.json").read_text())["model_sha256"] == "3" * 64
