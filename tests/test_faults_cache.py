"""Fault injection: the build cache and the target side (issue 9, items 4, 7, 8, 9).

A damaged cache entry (a truncated, foreign or empty ``.so``, a damaged record, an
empty cached manifest, a truncated cached source) is rebuilt and the run passes; a run
killed while it builds (``TPGEN_FAILPOINTS``, see :func:`tpgen.util.failpoint`) leaves
nothing the next run trusts and the next run removes its leftovers; cold runs at once
share the cache; a cache that cannot be used is one line naming it and
``TPGEN_CACHE_DIR``. On the target side: ``pil`` runs at once on one module, a cost that
cannot be recorded, ``firmware -o`` a file, a ``.c`` that does not compile, the
recorded cost reused only for the file it was counted for, and every command refusing
an edited ``.c``. Each error: exit 2, one line, no traceback, no stray file.
"""

import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tpgen.codegen.manifest import Module, ModuleError, seal
from tpgen.util import JOURNAL, STAGED_SUFFIX
from tests.conftest import ROOT, qemu_pids, run_cli

PILMOD = ROOT / "tests" / "fixtures" / "pilmod"
SHORT = ("--duration", "0.05")


# -- helpers -------------------------------------------------------------------------------

def _strays(*folders):
    """Leftovers of a build or a write: private build folders, staged files, journals."""
    return sorted(str(p) for d in folders if Path(d).exists() for p in Path(d).rglob("*")
                  if p.name.startswith(".build-") or p.name.endswith(STAGED_SUFFIX)
                  or p.name == JOURNAL)


def _passes(r):
    """The run went through and the C is right (0 mismatches); its loop verdict is
    INCONCLUSIVE, exit 1: these runs of the preset are too short for its -1 1/s pole."""
    out = r.stdout
    assert r.returncode == 1 and "FAIL" in out, out + r.stderr
    assert ("INCONCLUSIVE" in out and ("0 mismatches" in out or "model: 0 (" in out)
            or "converged: 0/1 (inconclusive 1)" in out and "bit-exact: 0 mismatches" in out), \
        out + r.stderr
    assert "Traceback" not in r.stderr


def _one_error(r, *words):
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    assert "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("tpgen: error:"), r.stderr
    for w in words:
        assert str(w) in lines[0], (w, lines[0])
    return lines[0]


def _entries_verify(cache):
    """Every cached extension matches its record (size and SHA-256)."""
    sos = sorted(Path(cache).glob("_tpgen_*.so"))
    assert sos
    for so in sos:
        rec = json.loads(so.with_name(so.name.split(".")[0] + ".json").read_text())
        data = so.read_bytes()
        assert (rec["file"], rec["size"], rec["sha256"]) == (
            so.name, len(data), hashlib.sha256(data).hexdigest()), so


def _popen(args, env):
    e = dict(os.environ, PYTHONPATH=str(ROOT), **env)
    return subprocess.Popen([sys.executable, "-m", "tpgen.cli", *map(str, args)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=e)


def _at_once(n, args, env=None):
    """Start n runs of the CLI together; their CompletedProcesses."""
    procs = [_popen(args, env or {}) for _ in range(n)]
    out = []
    for p in procs:
        so, se = p.communicate(timeout=300)
        out.append(subprocess.CompletedProcess(p.args, p.returncode, so, se))
    return out




def _zero_unreached_row(module):
    """Zero one row of the weight table (|omega| from 3.69 to 4 rad/s, which the short
    runs never reach): the module still builds and would pass; only its hash tells."""
    c = module / "dc_servo.c"
    lines = c.read_text().splitlines(keepends=True)
    row = next(i for i, ln in enumerate(lines) if "|omega| in [3.69" in ln)
    value, note = lines[row].split(",", 1)
    assert value.strip().isdigit()
    lines[row] = "    0," + note
    c.write_text("".join(lines))
    return c


def _break_and_reseal(module, *, plan: bool = True):
    """A generated module whose .c does not compile, with a manifest that agrees with
    it (hashes and seal updated, as if written so); ``plan=False`` drops the plan, so
    the module is the user's own C (what the plan renders is not checked) and the
    compiler is what finds the error."""
    c = module / "dc_servo.c"
    c.write_text(c.read_text() + "#error this module does not compile\n")
    m = json.loads((module / "manifest.json").read_text())
    m["files"]["dc_servo.c"] = hashlib.sha256(c.read_bytes()).hexdigest()
    if not plan:
        m.pop("plan")
    (module / "manifest.json").write_text(json.dumps(seal(m), indent=2))
    return c


@pytest.fixture
def module(dsp_dir, tmp_path):
    """A copy of the session's module as emit wrote it: without the records (the
    cost, PIL and HIL results) other tests' runs left in the shared one, so that
    a run here records them (and a failure to record is seen), in any test order."""
    d = tmp_path / "dc_servo"
    shutil.copytree(dsp_dir, d)
    data = json.loads((d / "manifest.json").read_text())
    for key in ("cortex_m4", "pil", "hil"):
        data.pop(key, None)
    (d / "manifest.json").write_text(json.dumps(seal(data), indent=2, sort_keys=True)
                                     + "\n")
    return d


@pytest.fixture(scope="module")
def warm_cache(dsp_dir, tmp_path_factory):
    """A private cache filled by one nm-lf run and one sweep: the controller, its linear
    variant and host variant, both plants and every loop extension."""
    cache = tmp_path_factory.mktemp("warm") / "cache"
    env = {"TPGEN_CACHE_DIR": str(cache)}
    _passes(run_cli("sil", dsp_dir, "--case", "nm-lf", *SHORT, env=env))
    _passes(run_cli("sil", dsp_dir, *SHORT, env=env))
    _passes(run_cli("sil", dsp_dir, "--sweep", "1", *SHORT, env=env))
    return cache


@pytest.fixture
def cache(warm_cache, tmp_path):
    """A copy of the warm cache this test may damage, and the env that selects it."""
    d = tmp_path / "cache"
    shutil.copytree(warm_cache, d)
    return d, {"TPGEN_CACHE_DIR": str(d)}


# -- item 7: a damaged cache is detected and rebuilt ----------------------------------------

DAMAGE = {
    "truncated": lambda so: so.write_bytes(so.read_bytes()[:len(so.read_bytes()) // 2]),
    "garbage": lambda so: so.write_bytes(os.urandom(len(so.read_bytes()))),   # same size
    "empty": lambda so: so.write_bytes(b""),
    "record-garbage": lambda so: so.with_name(so.name.split(".")[0] + ".json")
    .write_text("{"),
    "record-missing": lambda so: so.with_name(so.name.split(".")[0] + ".json").unlink(),
}


@pytest.mark.parametrize("damage", sorted(DAMAGE))
def test_a_damaged_extension_is_rebuilt(module, cache, cli, damage):
    cdir, env = cache
    sos = sorted(cdir.glob("_tpgen_dc_servo_dsp*.so"))      # the controller and its loop
    assert len(sos) == 2
    for so in sos:
        DAMAGE[damage](so)
    r = cli("sil", module, *SHORT, env=env)
    _passes(r)
    _entries_verify(cdir)
    assert _strays(cdir) == []


def test_a_truncated_cached_source_is_not_compiled(module, cache, cli):
    """The audit: a truncated cached loop .c made `sil` blame the module, for good. The
    loop driver is now compiled from memory (the bytes its key hashes); a cached plant
    .c that was truncated fails its manifest's hash and is emitted again."""
    cdir, env = cache
    loops = cdir / "loops"
    loops.mkdir(exist_ok=True)
    (loops / "dc_servo_loop_000000000000.c").write_text("long dc_servo_loop_run(")
    for c in [*loops.glob("*.c"), *cdir.glob("plants/dc_servo-*/*.c")]:
        c.write_bytes(c.read_bytes()[:100])
    for so in cdir.glob("_tpgen_*loop*.so"):                # force the loops' rebuild
        so.unlink()
    r = cli("sil", module, *SHORT, env=env)
    _passes(r)
    (plant,) = cdir.glob("plants/dc_servo-*")
    Module.from_dir(plant, target="plant")                 # complete again
    assert _strays(cdir) == []


@pytest.mark.parametrize("what,args", [
    ("plants/dc_servo-*/manifest.json", ()),
    ("plants/dc_servo-*/dc_servo_plant.h", ()),
    ("variants/dc_servo_lf-*/manifest.json", ("--case", "nm-lf")),
    ("variants/dc_servo_lf-*/dc_servo_lf.c", ("--case", "nm-lf")),
    ("variants/dc_servo-host-*/manifest.json", ("--sweep", "2")),
], ids=["plant-manifest", "plant-header", "variant-manifest", "variant-c", "host-variant"])
def test_a_damaged_cached_module_is_emitted_again(module, cache, cli, what, args):
    cdir, env = cache
    (f,) = cdir.glob(what)
    f.write_bytes(b"")                                     # empty: invalid JSON / truncated
    r = cli("sil", module, *args, *SHORT, env=env)
    _passes(r)
    Module.from_dir(f.parent)
    assert f.stat().st_size > 0 and _strays(cdir) == []


def test_a_module_changed_after_its_check_is_not_compiled(module, tmp_path, monkeypatch):
    """The bytes compiled are the bytes read, checked against the manifest when read: a
    .c changed after Module.from_dir checked it does not slip into the build."""
    from tpgen.verify.build import load_module
    monkeypatch.setenv("TPGEN_CACHE_DIR", str(tmp_path / "cache"))
    m = Module.from_dir(module)
    c = _zero_unreached_row(module)
    with pytest.raises(ModuleError, match="SHA-256") as e:
        load_module(m)
    assert str(c) in str(e.value)
    assert not list((tmp_path / "cache").glob("_tpgen_*.so"))


# -- item 8: killed and concurrent cold runs ------------------------------------------------

@pytest.mark.parametrize("point", ["build.compile#1", "build.compile#3", "install#1",
                                   "build.record#1", "emit.write#1", "emit.rename#2"])
def test_a_cold_run_killed_while_it_builds(module, tmp_path, cli, point):
    """Killed while it compiles, installs the .so or its record, or emits the plant."""
    cdir = tmp_path / "cache"
    env = {"TPGEN_CACHE_DIR": str(cdir)}
    r = cli("sil", module, *SHORT, env={**env, "TPGEN_FAILPOINTS": f"{point}=kill"})
    assert r.returncode == -9, r.stderr                     # SIGKILL, as kill -9
    if point.startswith(("build.compile", "install")):
        assert list(cdir.glob(".build-*"))                  # the dead build's folder
    r = cli("sil", module, *SHORT, env=env)
    _passes(r)
    _entries_verify(cdir)
    assert _strays(cdir) == []                              # removed by the next run


def test_three_cold_sils_at_once_share_a_fresh_cache(module, tmp_path):
    cdir = tmp_path / "cache"
    runs = _at_once(3, ["sil", module, "--case", "nm-lf", *SHORT],
                    {"TPGEN_CACHE_DIR": str(cdir)})
    for r in runs:
        _passes(r)
        assert r.stderr == ""
    _entries_verify(cdir)
    assert _strays(cdir, module) == []


# -- item 9: a cache that cannot be used -----------------------------------------------------

@pytest.mark.parametrize("how", ["a-file", "under-a-file", "write#1=erofs",
                                 "emit.write#1=enospc", "install#1=enospc",
                                 "build.compile#1=erofs"])
def test_an_unusable_cache_is_one_line(module, tmp_path, cli, how):
    cdir = tmp_path / "cache"
    env = {"TPGEN_CACHE_DIR": str(cdir)}
    if how == "a-file":
        cdir.write_text("not a folder\n")
    elif how == "under-a-file":
        (tmp_path / "file").write_text("x\n")
        cdir = tmp_path / "file" / "cache"
        env = {"TPGEN_CACHE_DIR": str(cdir)}
    else:
        env["TPGEN_FAILPOINTS"] = how
    r = cli("sil", module, *SHORT, env=env)
    _one_error(r, "TPGEN_CACHE_DIR", cdir)
    if how == "a-file":
        assert cdir.read_text() == "not a folder\n"
    assert _strays(tmp_path) == []


def test_a_complete_cache_is_used_without_writing(module, cache, cli):
    """A read-only (here: every write failing) but complete cache serves every run."""
    cdir, env = cache
    fail = ",".join(f"{p}=erofs" for p in ("write", "emit.write", "install",
                                           "build.compile"))
    for args in ((), ("--case", "nm-lf"), ("--sweep", "2")):
        r = cli("sil", module, *args, *SHORT, env={**env, "TPGEN_FAILPOINTS": fail})
        _passes(r)


# -- target side --------------------------------------------------------------------------

def test_three_pils_at_once_on_one_module(module):
    before = qemu_pids()
    runs = _at_once(3, ["pil", module, *SHORT])
    for r in runs:
        _passes(r)
    assert qemu_pids() <= before                          # no qemu left behind
    m = Module.from_dir(module)
    assert m.annotation("cortex_m4")["source_sha256"] == m.files["dc_servo.c"]
    assert _strays(module, module.parent / "dc_servo_fw") == []


@pytest.mark.parametrize("command", ["pil", "firmware"])
def test_a_cost_that_cannot_be_recorded_is_one_warning(module, cli, tmp_path, command):
    """A read-only module folder (the write fails: EROFS injected where the cost and
    the PIL result are recorded): the records are caches, the run goes on, one warning
    line for each."""
    before = (module / "manifest.json").read_bytes()
    args = [command, module, *(SHORT if command == "pil" else ("-o", tmp_path / "fw"))]
    r = cli(*args, env={"TPGEN_FAILPOINTS": "cost.record=erofs,pil.record=erofs"})
    # pil: the preset's short run is INCONCLUSIVE (exit 1), its C right
    assert r.returncode == (1 if command == "pil" else 0), r.stderr
    assert command != "pil" or "loop: INCONCLUSIVE" in r.stdout
    assert "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    what = ["the Cortex-M4 cost"] + (["the PIL result"] if command == "pil" else [])
    assert len(lines) == len(what), r.stderr
    for line, w in zip(lines, what):
        assert line.startswith(f"tpgen: warning: {w} was not recorded in {module}/manifest.json"
                               " ("), line
    assert (module / "manifest.json").read_bytes() == before
    assert _strays(module) == []


@pytest.mark.parametrize("where", ["a-file", "under-a-file"])
def test_firmware_o_a_regular_file_is_one_line(module, cli, tmp_path, where):
    f = tmp_path / "image"
    f.write_text("keep me\n")
    out = f if where == "a-file" else f / "fw"
    r = cli("firmware", module, "-o", out)
    _one_error(r, "-o", f)
    assert f.read_text() == "keep me\n" and _strays(tmp_path) == []


def test_a_hand_written_c_that_does_not_compile_is_one_line(cli, tmp_path):
    d = tmp_path / "pilmod"
    shutil.copytree(PILMOD, d)
    with open(d / "pilmod.c", "a") as fh:
        fh.write("#error this module does not compile\n")
    _one_error(cli("firmware", d, "-o", tmp_path / "fw"), "firmware build failed",
               "pilmod.c")
    _one_error(cli("pil", d, *SHORT), d)       # pil needs a generated module's design


@pytest.mark.parametrize("command", ["sil", "pil", "firmware"])
def test_a_resealed_c_that_is_not_its_plan_is_one_line(module, cli, command):
    _break_and_reseal(module)
    r = cli(command, module, *(SHORT if command != "firmware" else ()))
    _one_error(r, "dc_servo.c", "does not match its plan")


def test_a_plan_less_c_that_does_not_compile_is_one_line(module, cli):
    """The user's own C (no plan): firmware compiles it, and the compiler's first
    error is the one line."""
    _break_and_reseal(module, plan=False)
    r = cli("firmware", module)
    _one_error(r, "dc_servo.c", "error")
    assert "does not match its plan" not in r.stderr


def test_the_recorded_cost_is_reused_only_for_the_files_sha(module, tmp_path):
    from tpgen.target.pil_loop import record_cost, recorded_cost
    fake = {"instructions_per_step": {"min": 1, "mean": 1.0, "max": 1, "n": 1}}
    m = Module.from_dir(module)
    m.annotate("cortex_m4", dict(fake, source_sha256="0" * 64))
    assert recorded_cost(module) is None                   # counted for another .c
    m = Module.from_dir(module)
    m.annotate("cortex_m4", dict(fake, source_sha256=m.files["dc_servo.c"]))
    assert recorded_cost(module)["instructions_per_step"] == fake["instructions_per_step"]
    # a hand-written module lists no file hashes: the entry must name the file's own
    hand = tmp_path / "pilmod"
    shutil.copytree(PILMOD, hand)
    h = Module.from_dir(hand)
    h.annotate("cortex_m4", fake)                           # no source_sha256
    assert recorded_cost(hand) is None
    sha = hashlib.sha256((hand / "pilmod.c").read_bytes()).hexdigest()
    Module.from_dir(hand).annotate("cortex_m4", dict(fake, source_sha256=sha))
    assert recorded_cost(hand) is not None
    with open(hand / "pilmod.c", "a") as fh:                # then the file changes
        fh.write("/* edited */\n")
    assert recorded_cost(hand) is None
    # a cost counted for another version of the file is not recorded
    entry = record_cost(module, dict(fake, source_sha256="1" * 64))
    assert Module.from_dir(module).annotation("cortex_m4")["source_sha256"] != entry["source_sha256"]


@pytest.mark.parametrize("args", [("sil",), ("sil", "--case", "nm-lf"),
                                  ("sil", "--sweep", "2"), ("pil",), ("firmware",)])
def test_every_command_refuses_an_edited_c(module, cli, args):
    """Item 4: a table row zeroed that the run never reaches passed sil, the sweep and
    pil. Each command now refuses the module, naming the file."""
    c = _zero_unreached_row(module)
    r = cli(args[0], module, *args[1:], *(SHORT if args[0] != "firmware" else ()))
    _one_error(r, c, "SHA-256")
    assert not (module.parent / "dc_servo_fw").exists()
