"""Fault injection: the journal of a module switch (issue 22, finding 1) and the
temporaries a killed write leaves (finding 8).

A switch (:func:`tpgen.util.publish_files`) is killed (SIGKILL) or interrupted
(SIGTERM, SIGINT, as the CLI turns them into exceptions) at every step, forwards and
while it rolls back; renames, restores and the journal's removal fail once or for
good. After each scenario the next run's recovery (:func:`tpgen.util.recover_folder`,
or the next emit or reader) must leave the folder holding exactly the old set or
exactly the new set, byte for byte, with nothing else in it, and every error message
must say truthfully what the folder holds. Small blobs and a subprocess per case keep
it fast; a few end-to-end ``tpgen emit`` runs under ``strace -e inject`` replay the
issue's reproducers.
"""

import fcntl
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tpgen.codegen.manifest import Module, ModuleError
from tpgen.errors import OutputError
from tpgen.util import (JOURNAL, STAGED_SUFFIX, folder_lock, publish_files,
                        recover_folder, write_output)
from tests.conftest import ROOT

OLD = {"a.c": b"/* old a.c */\n", "a.h": b"/* old a.h */\n",
       "gone.c": b"/* old gone.c */\n", "manifest.json": b'{"old": 1}\n'}
# switched in this order (the manifest last); extra.h is created, gone.c removed
NEW = {"a.c": b"/* new a.c */\n", "a.h": b"/* new a.h, longer */\n",
       "extra.h": b"/* new extra.h */\n", "manifest.json": b'{"new": 2}\n'}
REMOVE = ["gone.c"]

# publish_files (or recover_folder) in a process of its own, with the CLI's signal
# handling (SIGTERM raises Terminated, SIGINT KeyboardInterrupt) and its exit statuses
RUN = r"""
import json, sys
from pathlib import Path
from tpgen.cli import Terminated, _signals_end_like_ctrl_c
from tpgen.errors import OutputError
from tpgen.util import folder_lock, publish_files, recover_folder
d, what = Path(sys.argv[1]), sys.argv[2]
try:
    with _signals_end_like_ctrl_c():
        if what == "publish":
            blobs = {n: b.encode() for n, b in json.loads(sys.argv[3]).items()}
            publish_files(d, blobs, remove=lambda _: json.loads(sys.argv[4]))
        else:
            with folder_lock(d):
                recover_folder(d)
except OutputError as exc:
    print(f"tpgen: error: {exc}", file=sys.stderr)
    sys.exit(2)
except Terminated as exc:
    sys.exit(128 + exc.signum)
except KeyboardInterrupt:
    sys.exit(130)
"""
STATUS = {"kill": -9, "term": 143, "int": 130}


def _run(d, what, failpoints, blobs=NEW, remove=REMOVE):
    env = dict(os.environ, PYTHONPATH=str(ROOT), TPGEN_FAILPOINTS=failpoints)
    args = [json.dumps({n: b.decode() for n, b in blobs.items()}), json.dumps(remove)]
    return subprocess.run([sys.executable, "-c", RUN, str(d), what,
                           *(args if what == "publish" else ())],
                          capture_output=True, text=True, env=env, timeout=60)


def _files(d):
    """Everything in folder d (hidden files too), name → bytes."""
    return {p.name: p.read_bytes() for p in sorted(Path(d).iterdir())}


def _recover(d, monkeypatch, failpoints=None):
    """What the next run does first (the next emit or reader), in this process."""
    if failpoints:
        monkeypatch.setenv("TPGEN_FAILPOINTS", failpoints)
    else:
        monkeypatch.delenv("TPGEN_FAILPOINTS", raising=False)
    with folder_lock(d):
        return recover_folder(d)


@pytest.fixture
def folder(tmp_path):
    d = tmp_path / "m"
    d.mkdir()
    for n, b in OLD.items():
        (d / n).write_bytes(b)
    return d


def _journal_back(d):
    return (d / JOURNAL).read_bytes().endswith(b"\nback\n")


# -- a forward switch killed or interrupted at each step ----------------------------------

# the passages of one switch of NEW, in order; from emit.rename#1 on the journal is there
FORWARD = ["emit.write#1", "emit.write#2", "emit.write#3", "emit.write#4", "write#1",
           "write.rename#1", "emit.rename#1", "emit.rename#2", "emit.rename#3",
           "emit.rename#4", "emit.remove#1", "emit.journal#1"]


@pytest.mark.parametrize("signal", ["kill", "term", "int"])
@pytest.mark.parametrize("point", FORWARD)
def test_a_switch_stopped_at_any_step_ends_old_or_new(folder, monkeypatch, point, signal):
    r = _run(folder, "publish", f"{point}={signal}")
    assert r.returncode == STATUS[signal], r.stderr
    committed = FORWARD.index(point) >= FORWARD.index("emit.rename#1")
    assert (folder / JOURNAL).exists() == committed
    if committed:
        assert not _journal_back(folder)               # forward: the next run completes it
    _recover(folder, monkeypatch)
    assert _files(folder) == (NEW if committed else OLD)


# -- a rollback killed or interrupted at each step ----------------------------------------

# a failing step of the switch (emit.rename#K: before the K-th rename; emit.remove#1:
# after every rename) and the restoring steps the rollback then makes
ROLLBACKS = [("emit.rename#1", 0), ("emit.rename#2", 1), ("emit.rename#3", 2),
             ("emit.rename#4", 3), ("emit.remove#1", 4)]
ROLLBACK_STEPS = [(fail, step) for fail, restores in ROLLBACKS
                  for step in ["emit.back#1", *(f"emit.restore#{i}" for i in
                                                range(1, restores + 1)), "emit.journal#1"]]


@pytest.mark.parametrize("signal", ["kill", "term", "int"])
@pytest.mark.parametrize("fail,step", ROLLBACK_STEPS)
def test_a_rollback_stopped_at_any_step_is_finished_backwards(folder, monkeypatch, fail,
                                                              step, signal):
    r = _run(folder, "publish", f"{fail}=eio,{step}={signal}")
    assert r.returncode == STATUS[signal], r.stderr
    assert (folder / JOURNAL).exists()
    # before the mark "back" nothing is restored yet: the switch may still go forward;
    # after it, every later run rolls back (before issue 22: forwards, a mixed module)
    marked = step != "emit.back#1"
    assert _journal_back(folder) == marked
    _recover(folder, monkeypatch)
    assert _files(folder) == (OLD if marked else NEW)


# -- a recovery killed at each step, then run again ----------------------------------------

@pytest.mark.parametrize("signal", ["kill", "term"])
@pytest.mark.parametrize("step", ["emit.rename#1", "emit.rename#2", "emit.rename#3",
                                  "emit.rename#4", "emit.remove#1", "emit.journal#1"])
def test_a_forward_recovery_stopped_at_any_step_can_be_run_again(folder, monkeypatch,
                                                                 step, signal):
    assert _run(folder, "publish", "emit.rename#2=kill").returncode == -9
    assert _run(folder, "recover", f"{step}={signal}").returncode == STATUS[signal]
    _recover(folder, monkeypatch)
    assert _files(folder) == NEW


@pytest.mark.parametrize("signal", ["kill", "term"])
@pytest.mark.parametrize("step", ["emit.restore#1", "emit.restore#2", "emit.restore#3",
                                  "emit.journal#1"])
def test_a_backward_recovery_stopped_at_any_step_can_be_run_again(folder, monkeypatch,
                                                                  step, signal):
    # a.c, a.h and extra.h are switched, manifest.json not; killed before any restore
    assert _run(folder, "publish", "emit.rename#4=eio,emit.restore#1=kill").returncode == -9
    assert _journal_back(folder)
    assert _run(folder, "recover", f"{step}={signal}").returncode == STATUS[signal]
    _recover(folder, monkeypatch)
    assert _files(folder) == OLD


def test_the_next_emit_after_a_killed_rollback_writes_its_own_set(folder, monkeypatch):
    assert _run(folder, "publish", "emit.rename#3=eio,emit.restore#2=kill").returncode == -9
    third = {"a.c": b"/* third */\n", "manifest.json": b'{"third": 3}\n'}
    monkeypatch.delenv("TPGEN_FAILPOINTS", raising=False)
    publish_files(folder, third, remove=lambda d: ["a.h", "gone.c"])
    assert _files(folder) == third


# -- failures that last: the message says what the folder holds ----------------------------

def test_a_persistent_rename_failure_keeps_journal_and_backups_and_says_so(folder,
                                                                           monkeypatch):
    """Before issue 22 it said "the module is as it was" over the new a.c with the old
    a.h and manifest, and had deleted the backups."""
    r = _run(folder, "publish", "emit.rename#3=eio,emit.rename#4=eio,emit.restore=eio")
    assert r.returncode == 2
    msg = r.stderr.strip()
    assert msg.startswith(f"tpgen: error: -o: cannot write {folder / 'extra.h'}: "
                          "Input/output error (injected at emit.rename#3); putting the old "
                          f"module back failed (cannot put back {folder / 'a.c'}: "
                          "Input/output error")
    assert msg.endswith("the folder is between the old and the new module (its journal "
                        "and backups are kept), and the next tpgen run on it restores the "
                        "old module"), msg
    assert "as it was" not in msg and len(msg.splitlines()) == 1
    have = _files(folder)
    assert _journal_back(folder) and have["a.c"] == NEW["a.c"]
    assert sorted(b for n, b in have.items() if n.endswith(".old" + STAGED_SUFFIX)) \
        == sorted(OLD.values())                        # every backup is kept
    with pytest.raises(OutputError, match="cannot finish the interrupted switch .* "
                       "restores the old module"):
        _recover(folder, monkeypatch, "emit.restore=eio")   # still failing: kept again
    _recover(folder, monkeypatch)                    # the disk works again
    assert _files(folder) == OLD


def test_a_rollback_whose_journal_cannot_be_removed_stays_rolled_back(folder, monkeypatch):
    """Before issue 22 the next reader rolled such a folder forward (rename EIO, then
    unlink EIO of the journal)."""
    r = _run(folder, "publish", "emit.rename#3=eio,emit.journal#1=eio")
    assert r.returncode == 2
    assert r.stderr.strip() == (
        f"tpgen: error: -o: cannot write {folder / 'extra.h'}: Input/output error (injected "
        f"at emit.rename#3); the module is as it was, but its journal {folder / JOURNAL} "
        "cannot be removed (Input/output error (injected at emit.journal#1)): the next "
        "tpgen run on the folder removes it")
    assert {n: b for n, b in _files(folder).items() if not n.startswith(".")} == OLD
    assert _recover(folder, monkeypatch) is True
    assert _files(folder) == OLD


def test_a_rollback_that_cannot_be_recorded_restores_nothing_and_says_forward(folder,
                                                                              monkeypatch):
    r = _run(folder, "publish", "emit.rename#3=eio,emit.back#1=enospc")
    assert r.returncode == 2
    assert "the rollback cannot be recorded (No space left on device" in r.stderr
    assert r.stderr.strip().endswith("the next tpgen run on it completes the switch to "
                                     "the new module")
    _recover(folder, monkeypatch)
    assert _files(folder) == NEW


def test_a_forward_recovery_that_fails_keeps_everything_for_the_next(folder, monkeypatch):
    assert _run(folder, "publish", "emit.rename#3=kill").returncode == -9
    with pytest.raises(OutputError) as err:
        _recover(folder, monkeypatch, "emit.rename#3=erofs")
    assert err.value.message == (
        f"cannot finish the interrupted switch of {folder}: cannot write "
        f"{folder / 'extra.h'}: Read-only file system (injected at emit.rename#3); the "
        "folder is between the old and the new module (its journal and backups are kept), "
        "and the next tpgen run on it completes the switch to the new module")
    assert not _journal_back(folder)
    _recover(folder, monkeypatch)
    assert _files(folder) == NEW


def test_the_journal_of_a_done_switch_that_stays_is_removed_next(folder, monkeypatch):
    r = _run(folder, "publish", "emit.journal#1=eio")
    assert r.returncode == 2 and "the new files are in place" in r.stderr
    _recover(folder, monkeypatch)
    assert _files(folder) == NEW


def test_a_forward_switch_whose_staged_file_is_gone_is_rolled_back(folder, monkeypatch):
    assert _run(folder, "publish", "emit.rename#2=kill").returncode == -9
    staged = [p for p in folder.iterdir() if p.name.startswith(".extra.h.")]
    assert len(staged) == 1
    staged[0].unlink()                          # lost: the switch cannot end complete
    _recover(folder, monkeypatch)               # gone.c is removed, then put back
    assert _files(folder) == OLD


def test_a_journal_naming_files_outside_the_folder_is_not_followed(folder, monkeypatch):
    outside = folder.parent / "outside.c"
    outside.write_bytes(b"keep\n")
    (folder / JOURNAL).write_text(json.dumps(
        {"renames": [["a.c", "../outside.c", None]], "backups": [], "removes": []}) + "\n")
    _recover(folder, monkeypatch)
    assert outside.read_bytes() == b"keep\n" and _files(folder) == OLD


def test_a_journal_of_an_older_tpgen_is_still_rolled_forward(folder, monkeypatch):
    """Format 1: [staged, name] pairs, no SHA-256, no direction, no final newline."""
    (folder / ".a.c.t.tpgen-tmp").write_bytes(NEW["a.c"])
    os.link(folder / "a.c", folder / ".a.c.t.old.tpgen-tmp")
    (folder / JOURNAL).write_text(json.dumps(
        {"renames": [[".a.c.t.tpgen-tmp", "a.c"]],
         "backups": [[".a.c.t.old.tpgen-tmp", "a.c"]], "removes": []}))
    _recover(folder, monkeypatch)
    assert _files(folder) == {**OLD, "a.c": NEW["a.c"]}


# -- end to end: tpgen emit under strace -e inject (the reproducers) ---------------

@pytest.fixture(scope="module")
def modules(tmp_path_factory):
    """An old module (the LMI design) and the new one `tpgen emit` writes over it; the
    emit's renames are checked to be the four that E2E counts."""
    base = tmp_path_factory.mktemp("e2e")
    for out, args in (("old", ["--method", "lmi"]), ("warm", [])):  # warm: the cache built
        r = _cli_emit(base / out, *args)
        assert r.returncode == 0, r.stderr
    shutil.copytree(base / "old", base / "new")
    log = base / "strace.txt"
    r = _cli_emit(base / "new", strace=["-e", "trace=rename"], log=log)
    assert r.returncode == 0, r.stderr
    renamed = re.findall(r'rename\("[^"]*", "[^"]*/([^"/]+)"\) = 0', log.read_text())
    assert renamed == [JOURNAL, "dc_servo.c", "dc_servo.h", "manifest.json"], renamed
    return base


def _cli_emit(out, *args, strace=(), failpoints="", log=os.devnull):
    env = dict(os.environ, PYTHONPATH=str(ROOT), TPGEN_FAILPOINTS=failpoints,
               PYTHONDONTWRITEBYTECODE="1")      # no .pyc rename counts with the emit's
    trace = ["/usr/bin/strace", "-f", "-o", str(log), *strace] if strace else []
    return subprocess.run([*trace, sys.executable, "-m", "tpgen.cli", "emit",
                           "--unsafe-unstable-plant", "--target", "dsp", "-o", str(out),
                           "--force", *args], capture_output=True, text=True, env=env,
                          timeout=120)


# renames of this emit: 1 the journal, 2 dc_servo.c, 3 dc_servo.h, 4 manifest.json; a
# rollback after the 2nd: 3 putting dc_servo.c back. (Before issue 22 the rollback renamed
# each backup back, so the when=4 killed it halfway, and the next reader rolled
# the new dc_servo.h and manifest over the old dc_servo.c.)
E2E = [
    ("emit.rename#2=enospc", ["-e", "inject=rename:error=EIO:signal=SIGKILL:when=4"],
     2, "(injected at emit.rename#2); the module is as it was"),
    ("emit.rename#2=enospc", ["-e", "inject=rename:error=EIO:signal=SIGKILL:when=3"],
     -9, None),
    ("", ["-e", "inject=rename:error=EIO:when=3+"], 2,
     "Input/output error; putting the old module back failed (cannot put back"),
    ("", ["-e", "inject=rename:error=EIO:when=3", "-e", "inject=unlink:error=EIO"], 2,
     "the module is as it was, but its journal"),
]


@pytest.mark.parametrize("failpoints,strace,status,says", E2E,
                         ids=["issue-reproducer", "kill-in-rollback", "rename-eio-for-good",
                              "rename-eio-then-unlink-eio"])
def test_tpgen_emit_under_strace_leaves_the_old_module(modules, tmp_path, monkeypatch,
                                                       failpoints, strace, status, says):
    m = tmp_path / "dc_servo"
    shutil.copytree(modules / "old", m)
    r = _cli_emit(m, strace=strace, failpoints=failpoints)
    assert r.returncode == status, r.stderr
    if says:
        errors = [ln for ln in r.stderr.splitlines() if not ln.startswith("tpgen: warning")]
        assert len(errors) == 1 and errors[0].startswith(f"tpgen: error: -o: cannot write "
                                                         f"{m}/dc_servo.h: ")
        assert says in errors[0], errors[0]
    monkeypatch.delenv("TPGEN_FAILPOINTS", raising=False)
    assert Module.from_dir(m).dir == m           # the next reader: a complete module
    assert _files(m) == _files(modules / "old")


def test_a_reader_that_cannot_finish_a_rollback_says_what_the_folder_holds(
        modules, tmp_path, monkeypatch):
    m = tmp_path / "dc_servo"
    shutil.copytree(modules / "old", m)
    r = _cli_emit(m, strace=["-e", "inject=rename:error=EIO:when=3+"])
    assert r.returncode == 2, r.stderr
    monkeypatch.setenv("TPGEN_FAILPOINTS", "emit.restore=eio")   # the disk still fails
    with pytest.raises(ModuleError) as err:
        Module.from_dir(m)
    assert err.value.message == (
        f"an emit into this folder was interrupted: cannot finish the interrupted switch "
        f"of {m}; putting the old module back failed (cannot put back {m}/dc_servo.c: "
        "Input/output error (injected at emit.restore#1)): the folder is between the old "
        "and the new module (its journal and backups are kept), and the next tpgen run on "
        "it restores the old module")
    monkeypatch.delenv("TPGEN_FAILPOINTS")
    Module.from_dir(m)
    assert _files(m) == _files(modules / "old")


# -- finding 8: the temporaries of a killed write_output -----------------------------------

WRITE = r"""
import sys
from tpgen.util import write_output
write_output(sys.argv[1], b"new contents\n")
"""


@pytest.mark.parametrize("point", ["write#1", "write.rename#1"])
def test_the_temporary_of_a_killed_write_is_removed_by_the_next_write(tmp_path, point):
    (tmp_path / "run.csv").write_bytes(b"old\n")
    r = subprocess.run([sys.executable, "-c", WRITE, str(tmp_path / "run.csv")],
                       env=dict(os.environ, PYTHONPATH=str(ROOT),
                                TPGEN_FAILPOINTS=f"{point}=kill"), timeout=60)
    assert r.returncode == -9
    left = [p.name for p in tmp_path.iterdir() if p.name.endswith(STAGED_SUFFIX)]
    assert len(left) == 1 and left[0].startswith(".run.csv.")
    write_output(tmp_path / "other.csv", b"x\n")     # another file of the same folder
    assert _files(tmp_path) == {"other.csv": b"x\n", "run.csv": b"old\n"}


def test_the_temporary_of_a_running_write_is_left_alone(tmp_path):
    busy = tmp_path / ".run.csv.k3y_9abc.tpgen-tmp"
    busy.write_bytes(b"half")
    with open(busy, "rb") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)               # as the writer holds it
        write_output(tmp_path / "other.csv", b"x\n")
        assert busy.exists()
    write_output(tmp_path / "other.csv", b"y\n")     # its writer is gone
    assert _files(tmp_path) == {"other.csv": b"y\n"}


def test_a_write_leaves_an_interrupted_switch_to_its_recovery(folder, monkeypatch):
    assert _run(folder, "publish", "emit.rename#2=kill").returncode == -9
    staged = sorted(p.name for p in folder.iterdir() if p.name.startswith("."))
    write_output(folder / "notes.txt", b"n\n")       # e.g. simulate --csv into it
    assert sorted(p.name for p in folder.iterdir() if p.name.startswith(".")) == staged
    with folder_lock(folder):                        # a switch in progress: none removed
        killed = folder / ".x.y.tpgen-tmp"
        killed.write_bytes(b"")
        write_output(folder / "notes.txt", b"n2\n")
        assert killed.exists()
    _recover(folder, monkeypatch)
    assert _files(folder) == {**NEW, "notes.txt": b"n2\n"}
