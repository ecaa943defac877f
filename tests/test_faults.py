"""Fault injection: kill -9 at every step of an emit, concurrent emits, failing and
special outputs, ownership of a module folder (issue 9, items 1–5).

The kills and I/O errors are injected at named points (``TPGEN_FAILPOINTS``, see
:func:`tpgen.util.failpoint`), not left to timing luck. After each scenario: the old
module intact or the new one complete, no staged file left after the next run, and
every error one line with exit 2.
"""

import json
import os
import re
import shutil
import stat
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from tpgen.codegen.manifest import Module, ModuleError
from tpgen.util import JOURNAL, STAGED_SUFFIX, write_output
from tests.conftest import ROOT

# emit_files of a variant of the module in SRC into OUT (another body, the same model)
VARIANT = r"""
import hashlib, json, sys
from pathlib import Path
from tpgen.codegen.emit import emit_files
src, out, tag = Path(sys.argv[1]), sys.argv[2], sys.argv[3]
m = json.loads((src / "manifest.json").read_text())
files = {n: (src / n).read_bytes() + f"/* {tag} */\n".encode() for n in sorted(m["files"])}
m["files"] = {n: hashlib.sha256(b).hexdigest() for n, b in files.items()}
m.pop("manifest_sha256", None)
m.pop("plan")          # another body is not what the plan renders: a plan-less module
emit_files(out, files, m)
"""


def _python(*args, env=None):
    e = dict(os.environ, PYTHONPATH=str(ROOT))
    e.update(env or {})
    return subprocess.run([sys.executable, *map(str, args)], capture_output=True,
                          text=True, env=e, timeout=120)


def _variant(src, out, tag, failpoints=None):
    return _python("-c", VARIANT, src, out, tag,
                   env={"TPGEN_FAILPOINTS": failpoints} if failpoints else None)


def _snapshot(d):
    return {p.name: p.read_bytes() for p in sorted(Path(d).iterdir()) if p.is_file()}


def _tag_of(d):
    """Which variant the module in d is ("" for the original), checked complete: every
    file of one generation, each matching the manifest (Module.from_dir)."""
    m = Module.from_dir(d)
    tags = {(re.search(rb"/\* (v\d+) \*/\n$", (m.dir / n).read_bytes()) or [b"", b""])[1]
            for n in m.files}
    assert len(tags) == 1, "a module of mixed generations"
    return tags.pop().decode()


def _strays(d):
    return sorted(p.name for p in Path(d).iterdir()
                  if p.name.endswith(STAGED_SUFFIX) or p.name == JOURNAL)


@pytest.fixture
def module(dsp_dir, tmp_path):
    d = tmp_path / "dc_servo"
    shutil.copytree(dsp_dir, d)
    return d


# -- item 2: kill -9 at each step --------------------------------------------------------

STEPS = ["emit.write#1", "emit.write#2", "emit.write#3", "write#1", "write.rename#1",
         "emit.rename#1", "emit.rename#2", "emit.rename#3", "emit.journal#1"]


@pytest.mark.parametrize("point", STEPS)
def test_kill_at_each_step_leaves_old_or_new_complete(module, tmp_path, point):
    old = _snapshot(module)
    src = tmp_path / "src"
    shutil.copytree(module, src)
    r = _variant(src, module, "v2", f"{point}=kill")
    assert r.returncode == -9, r.stderr                   # SIGKILL, as kill -9
    committed = point.startswith(("emit.rename", "emit.journal"))
    # a reader sees a complete module: the old one, or (journal written) the new one
    assert _tag_of(module) == ("v2" if committed else "")
    if not committed:
        assert {n: b for n, b in _snapshot(module).items() if n in old} == old
    # the next emit completes normally and leaves nothing staged
    r = _variant(src, module, "v3")
    assert r.returncode == 0, r.stderr
    assert _tag_of(module) == "v3" and _strays(module) == []


def test_kill_between_renames_then_tpgen_emit_and_sil_work(module, cli, tmp_path):
    """The failure the audit found: a kill between the renames, then `emit` without
    --force refused tpgen's own file and `sil` reported mismatches."""
    src = tmp_path / "src"
    shutil.copytree(module, src)
    assert _variant(src, module, "v2", "emit.rename#2=kill").returncode == -9
    assert (module / JOURNAL).exists()                      # the switch is half done
    r = cli("emit", "--unsafe-unstable-plant", "--target", "dsp", "-o", module)
    assert r.returncode == 0, r.stderr
    assert _strays(module) == [] and _tag_of(module) == ""
    r = cli("sil", module, "--duration", "0.05")         # too short to settle: exit 1
    assert r.returncode == 1 and "loop: INCONCLUSIVE" in r.stdout, r.stdout + r.stderr
    assert "C vs bit-exact model:  0 mismatches" in r.stdout


# -- items 2, 9: failing writes and renames -----------------------------------------------

@pytest.mark.parametrize("point", ["emit.write#2=enospc", "emit.write#1=erofs",
                                   "write#1=enospc", "emit.rename#2=eio",
                                   "emit.rename#3=erofs"])
def test_failing_io_is_one_line_and_the_module_unchanged(module, cli, point):
    old = _snapshot(module)
    r = cli("emit", "--unsafe-unstable-plant", "--target", "dsp", "-o", module, "--force",
            env={"TPGEN_FAILPOINTS": point})
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and str(module) in r.stderr
    assert _snapshot(module) == old and _strays(module) == []


def test_a_folder_where_the_manifest_goes_is_refused_with_force(module, cli):
    (module / "manifest.json").unlink()
    (module / "manifest.json").mkdir()
    old = _snapshot(module)
    r = cli("emit", "--unsafe-unstable-plant", "--target", "dsp", "-o", module, "--force")
    assert r.returncode == 2 and "is a folder" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert _snapshot(module) == old and _strays(module) == []


# -- item 3: concurrent emits -------------------------------------------------------------

def test_concurrent_emits_into_one_folder_end_complete(module, tmp_path):
    src = tmp_path / "src"
    shutil.copytree(module, src)
    results = {}

    def run(tag):
        results[tag] = _variant(src, module, tag)
    threads = [threading.Thread(target=run, args=(f"v{n}",)) for n in range(2, 8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert all(r.returncode == 0 for r in results.values()), \
        [r.stderr for r in results.values()]
    assert _tag_of(module) in results and _strays(module) == []


# -- item 1: special files and symlinks as outputs ----------------------------------------

def test_csv_into_a_pipe_writes_through(cli, tmp_path):
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    got = {}

    def reader():
        with open(fifo, "rb") as fh:
            got["data"] = fh.read()
    t = threading.Thread(target=reader)
    t.start()
    r = cli("simulate", "--case", "nm-tp", "--duration", "0.01", "--csv", fifo)
    t.join(timeout=60)
    assert r.returncode == 0, r.stderr
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode)           # still the pipe
    assert got["data"].startswith(b"t,theta,omega,current,u\n")


def test_csv_to_dev_full_is_one_line_and_dev_full_survives(cli):
    before = os.stat("/dev/full")
    r = cli("simulate", "--case", "nm-tp", "--duration", "0.01", "--csv", "/dev/full")
    assert r.returncode == 2 and "--csv" in r.stderr and "No space" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    after = os.stat("/dev/full")
    assert stat.S_ISCHR(after.st_mode) and after.st_rdev == before.st_rdev


def test_csv_through_a_symlink_updates_the_target(cli, tmp_path):
    target = tmp_path / "data" / "run.csv"
    target.parent.mkdir()
    target.write_text("old\n")
    link = tmp_path / "latest.csv"
    link.symlink_to(target)
    r = cli("simulate", "--case", "nm-tp", "--duration", "0.01", "--csv", link)
    assert r.returncode == 0, r.stderr
    assert link.is_symlink() and os.readlink(link) == str(target)
    assert target.read_text().startswith("t,theta")
    assert [p.name for p in target.parent.iterdir()] == ["run.csv"]


def test_csv_to_a_folder_is_refused(cli, tmp_path):
    r = cli("simulate", "--case", "nm-tp", "--duration", "0.01", "--csv", tmp_path)
    assert r.returncode == 2 and "is a folder" in r.stderr and "--csv" in r.stderr


# -- item 5: ownership ---------------------------------------------------------------------

def test_a_hand_edited_manifest_is_not_overwritten(module, cli):
    m = json.loads((module / "manifest.json").read_text())
    m["note"] = "my notes"
    (module / "manifest.json").write_text(json.dumps(m))
    r = cli("emit", "--unsafe-unstable-plant", "--target", "dsp", "-o", module)
    assert r.returncode == 2 and "edited by hand" in r.stderr
    assert json.loads((module / "manifest.json").read_text())["note"] == "my notes"
    assert cli("emit", "--unsafe-unstable-plant", "--target", "dsp", "-o", module, "--force").returncode == 0


def test_another_targets_module_is_not_overwritten(module, cli):
    old = _snapshot(module)
    r = cli("emit", "--unsafe-unstable-plant", "--target", "host", "-o", module)
    assert r.returncode == 2 and "holds the dsp module" in r.stderr
    assert _snapshot(module) == old


def test_another_models_module_is_not_overwritten_and_force_removes_it(module, cli,
                                                                       tmp_path):
    small = ROOT / "examples" / "small_servo.toml"
    old = _snapshot(module)
    r = cli("emit", small, "--target", "dsp", "-o", module)
    assert r.returncode == 2 and "another model" in r.stderr and "'dc_servo'" in r.stderr
    assert _snapshot(module) == old
    r = cli("emit", small, "--target", "dsp", "-o", module, "--force")
    assert r.returncode == 0, r.stderr
    m = Module.from_dir(module)
    # the other model's .c/.h are gone with its manifest: no orphans
    assert sorted(p.name for p in module.iterdir()) == sorted([*m.files, "manifest.json"])
    assert "dc_servo.c" not in m.files


def test_each_target_has_its_own_default_folder(cli, tmp_path):
    for target, folder in (("dsp", "dc_servo"), ("host", "dc_servo_host")):
        r = cli("emit", "--unsafe-unstable-plant", "--target", target, cwd=tmp_path)
        assert r.returncode == 0, r.stderr
        assert Module.from_dir(tmp_path / "build" / folder).target == target
    r = cli("emit", "--unsafe-unstable-plant", "--target", "plant", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert Module.from_dir(tmp_path / "build" / "dc_servo_plant").target == "plant"


def test_a_reader_completes_an_interrupted_switch(module, tmp_path):
    src = tmp_path / "src"
    shutil.copytree(module, src)
    assert _variant(src, module, "v2", "emit.rename#1=kill").returncode == -9
    m = Module.from_dir(module)                    # rolls the switch forward
    assert _strays(module) == [] and _tag_of(m.dir) == "v2"


def test_an_interrupted_switch_in_a_read_only_folder_is_one_error(module, tmp_path,
                                                                  monkeypatch):
    src = tmp_path / "src"
    shutil.copytree(module, src)
    assert _variant(src, module, "v2", "emit.rename#1=kill").returncode == -9
    monkeypatch.setenv("TPGEN_FAILPOINTS", "emit.rename#1=erofs")
    with pytest.raises(ModuleError, match="interrupted"):
        Module.from_dir(module)


def test_written_files_get_the_mode_of_a_file_written_in_place(tmp_path):
    """write_output stages in a private 0600 temp file; the result has the mode a plain
    open() would give: 0666 less the umask when new, its own mode when replaced."""
    old = os.umask(0o027)
    try:
        new = tmp_path / "report.html"
        write_output(new, b"<html></html>\n")
        assert stat.S_IMODE(new.stat().st_mode) == 0o640
        kept = tmp_path / "data.csv"
        kept.write_bytes(b"t,u\n")
        os.chmod(kept, 0o604)
        write_output(kept, b"t,u\n0,1\n")
        assert stat.S_IMODE(kept.stat().st_mode) == 0o604 and kept.read_bytes() == b"t,u\n0,1\n"
    finally:
        os.umask(old)
    write_output(tmp_path / "b.txt", b"x")
    assert stat.S_IMODE((tmp_path / "b.txt").stat().st_mode) == 0o666 & ~old
