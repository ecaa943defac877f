"""tpgen emit: files, manifest, determinism, ownership and atomicity."""

import hashlib
import json

import pytest

from tpgen.codegen.emit import c_ulong, emit_files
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
