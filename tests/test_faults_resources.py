"""Resources a run may take or leave behind (issue 22, item 8).

* ``--jobs`` is bounded by this machine's cores and memory (``--jobs 1024`` was 94 GB
  of workers on 2 cores);
* a measurement file is read by a vectorised parser (a 64 MiB CSV took 73 s and
  0.98 GB), and a steady-state file of more runs than a fit takes is refused;
* a ``kill -9`` leaves no ``tpgen-pil-*`` folder that the next run does not remove, and
  no compiler, make or simulator it started.

The kill scenarios run tpgen in a subprocess and watch only the processes that
subprocess started (other runs on this machine may compile or run qemu meanwhile).
"""

import contextlib
import csv
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tpgen import cli as tpgen_cli
from tpgen.errors import InputError
from tpgen.model import identify
from tpgen.model.identify import MAX_RUNS, DataError, read_steady_state, read_transient
from tpgen.verify import sweep

from .conftest import ROOT


# -- --jobs -------------------------------------------------------------------------------

@pytest.fixture
def machine(monkeypatch):
    """Pretend this process may use ``cores`` cores and ``gib`` GiB of memory."""
    def set_(cores, gib):
        monkeypatch.setattr(sweep, "default_jobs", lambda: cores)
        monkeypatch.setattr(sweep, "_memory_bytes", lambda: int(gib * 2**30))
    return set_


@pytest.mark.parametrize("cores, gib, bound", [(2, 24, 8), (64, 1, 10), (1, 0.05, 1)])
def test_jobs_beyond_the_machine_is_one_line_naming_the_bound(machine, capsys, tmp_path,
                                                              cores, gib, bound):
    machine(cores, gib)
    for jobs in (bound + 1, 1024):
        rc = tpgen_cli.main(["sil", str(tmp_path), "--sweep", "2", "--jobs", str(jobs)])
        out, err = capsys.readouterr()
        assert rc == 2 and out == "" and err.count("\n") == 1, err
        assert err.startswith("tpgen: error: arguments: argument --jobs: must be an "
                              f"integer between 1 and {bound} ("), err
        assert f"of the {cores} this process may use" in err and f"got '{jobs}'" in err


def test_jobs_at_the_bound_is_taken(machine, capsys, tmp_path):
    machine(2, 24)
    rc = tpgen_cli.main(["sil", str(tmp_path / "none"), "--sweep", "2", "--jobs", "8"])
    err = capsys.readouterr().err
    assert rc == 2 and "--jobs" not in err and "none" in err, err   # the module's error


def test_execute_refuses_more_workers_than_the_bound(machine):
    machine(2, 24)
    with pytest.raises(InputError, match=r"between 1 and 8 .*got 9") as e:
        sweep.execute(None, 10, jobs=9)        # refused before the spec is looked at
    assert e.value.key == "--jobs"


def test_the_bound_follows_cores_and_memory(machine):
    machine(2, 24)
    assert sweep.max_jobs() == 2 * sweep.WORKERS_PER_CORE
    machine(64, 2)
    assert sweep.max_jobs() == (2 << 30) // sweep.WORKER_BYTES == 20


# -- reading a measurement file ---------------------------------------------------------

def _reference(path):
    """The reader before issue 22 item 8 (csv over every line, float over every value),
    for a ``velocity,torque[,...]`` file: (velocity, torque, lines) or the message."""
    text = Path(path).read_bytes().decode("utf-8-sig")
    rows, lineno = [], 0
    try:
        for lineno, f in enumerate(csv.reader(text.splitlines()), 1):
            if f and not all(not x.strip() for x in f) and not f[0].lstrip().startswith("#"):
                rows.append((lineno, f))
    except csv.Error as exc:
        return f"line {lineno + 1}: not a CSV row ({exc})"
    (hline, head), rows = rows[0], rows[1:]
    for ln, f in rows:
        if len(f) != len(head):
            return f"line {ln}: {len(f)} values, the header (line {hline}) has {len(head)} columns"
    out = []
    for j, name in enumerate(("velocity", "torque")):
        col = []
        for ln, f in rows:
            s = f[j].strip()
            try:
                v = float(s)
            except ValueError:
                return (f"line {ln}, column {name}: "
                        + (f"{s[:40]!r} is not a number" if s else "empty value"))
            if not math.isfinite(v):
                return f"line {ln}, column {name}: {s!r} is not a finite number"
            if abs(v) > 1e6:
                return f"line {ln}, column {name}: {s[:40]} is larger in magnitude"
            col.append(v)
        out.append(np.array(col))
    return out[0], out[1], np.array([ln for ln, _ in rows])


def _values(rng, n):
    """n nonzero values in the spellings a logger may write."""
    fmt = ["{!r}", "{:.17g}", "{:e}", "{:+.3f}", "{:.6E}", " {:g}\t", "{:.0f}.", "0{:.4f}"]
    fixed = np.isin(np.arange(n) % len(fmt), [3, 6, 7])  # few decimals: |v| >= 1
    v = (rng.choice([-1.0, 1.0], n) * rng.uniform(1.0, 300.0, n)
         * 10.0 ** np.where(fixed, rng.integers(0, 3, n), rng.integers(-6, 3, n)))
    return [fmt[k % len(fmt)].format(abs(x) if fmt[k % len(fmt)] == "0{:.4f}" else x)
            for k, x in enumerate(v.tolist())]


def _variants():
    rng = np.random.default_rng(22)
    w, tau = _values(rng, 400), _values(rng, 400)
    rows = [f"{a},{b},run{k}" for k, (a, b) in enumerate(zip(w, tau))]
    plain = "# runs\n\nvelocity [rad/s],torque,note\n" + "\n".join(rows) + "\n"
    mid = "\n".join(rows[:200] + ["# a comment between the rows", "  ", ",,"] + rows[200:])
    out = {
        "plain": plain,
        "CRLF": plain.replace("\n", "\r\n"),
        "blank tail": plain + "\n \n\t\n",
        "no final newline": plain.rstrip("\n"),
        "comment, blank and empty rows between": "velocity,torque,note\n" + mid + "\n",
        "a quoted field": plain.replace(",run7\n", ',"run, 7"\n'),
        "BOM, N·m header": "\ufeffvelocity,torque [N·m],note\n" + "\n".join(rows) + "\n",
        "underscore digits": plain.replace(f"\n{w[5]},", "\n1_0.5,"),
        "lone CR lines": plain.replace("\n", "\r"),
        "form feed splits a line": plain.replace(",run3\n", ",run3\x0c"),
        "NEL in a note": plain.replace(",run4\n", ",r\x85un4\n"),
        "huge unused field": plain.replace(",run9\n", "," + "x" * 140_000 + "\n"),
        "huge used field": plain.replace(f"\n{w[11]},", "\n" + "1" * 140_000 + ","),
        "nan": plain.replace(f",{tau[30]},", ",nan,"),
        "1e308": plain.replace(f"\n{w[40]},", "\n1e308,"),
        "empty value": plain.replace(f",{tau[50]},", ", ,"),
        "ragged row": plain.replace(",run60\n", ",run60,x\n"),
        "a quote in a number": plain.replace(f"\n{w[70]},", f'\n"{w[70]}",'),
        "a line break in quotes": plain.replace(",run80\n", ',"run\n80"\n'),
        "a hash in a number": plain.replace(f",{tau[90]},", ",#3,"),
        "non-ASCII digits": plain.replace(f"\n{w[95]},", "\n١٢,"),
    }
    return out


VARIANTS = _variants()


@pytest.mark.parametrize("name", list(VARIANTS))
def test_reading_gives_the_numbers_and_messages_of_the_csv_reader(tmp_path, name):
    p = tmp_path / "runs.csv"
    p.write_bytes(VARIANTS[name].encode("utf-8"))
    want = _reference(p)
    try:
        d = read_steady_state(p)
    except DataError as exc:
        assert isinstance(want, str), (name, exc.message)
        assert exc.message.startswith(want), (name, exc.message, want)
        return
    assert not isinstance(want, str), (name, want)
    w, tau, lines = want
    assert d.velocity.tobytes() == w.tobytes() and d.torque.tobytes() == tau.tobytes(), name
    assert d.lines.tolist() == lines.tolist(), name


def test_a_plain_file_is_parsed_without_a_python_loop_over_its_rows(tmp_path, monkeypatch):
    """The exact reader yields only the header of a plain file: its rows go to
    numpy.loadtxt, so a 64 MiB file takes about 1 s (benchmarks/run.py identify_read)."""
    seen = []
    real = identify._records

    def counted(*args, **kw):
        for rec in real(*args, **kw):
            seen.append(rec[0])
            yield rec
    monkeypatch.setattr(identify, "_records", counted)
    p = tmp_path / "run.csv"
    t = np.arange(20_000) / 4000.0
    p.write_text("# a run\ntime,voltage,velocity,current\n" + "".join(
        f"{a!r},{math.sin(a)!r},{math.cos(a)!r},0.1\n" for a in t.tolist()))
    d = read_transient(p)
    assert seen == [2] and d.time.tobytes() == t.tobytes()
    p.write_text(p.read_text().replace("\n0.5,", "\n# a note\n0.5,"))
    seen.clear()
    d = read_transient(p)                      # the comment: the exact reader, row by row
    assert len(seen) == 1 + 20_000 + 20_000 and d.time.tobytes() == t.tobytes()


def test_more_steady_state_rows_than_runs_is_one_line(tmp_path):
    p = tmp_path / "samples.csv"
    k = np.arange(1, MAX_RUNS + 2)
    w = np.where(k % 2 == 0, 1.0, -1.0) * (1.0 + k % 100)
    p.write_text("velocity,torque\n" + "".join(f"{a:g},{0.01 * a:g}\n" for a in w))
    with pytest.raises(DataError) as e:
        read_steady_state(p)
    assert e.value.message == (f"{MAX_RUNS + 1} rows: more constant-velocity runs than a "
                               f"fit takes ({MAX_RUNS}); give one row per run (its mean "
                               "velocity and torque), not every sample")
    p.write_text("velocity,torque\n" + "".join(f"{a:g},{0.01 * a:g}\n" for a in w[:-1]))
    assert read_steady_state(p).velocity.size == MAX_RUNS


# -- kill -9: no folder, compiler, make or qemu left --------------------------------------

def _env(**extra):
    e = dict(os.environ)
    e["PYTHONPATH"] = str(ROOT) + os.pathsep + e.get("PYTHONPATH", "")
    e.update({k: str(v) for k, v in extra.items()})
    return e


def _children() -> dict[int, list[int]]:
    """The machine's processes by parent pid (from /proc)."""
    out: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            with contextlib.suppress(OSError, IndexError, ValueError):
                ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
                out.setdefault(ppid, []).append(int(d.name))
    return out


def _descendants(pid: int) -> set[int]:
    tree, todo, seen = _children(), [pid], set()
    while todo:
        for c in tree.get(todo.pop(), []):
            if c not in seen:
                seen.add(c)
                todo.append(c)
    return seen


def _alive(pids, wait=5.0) -> set[int]:
    """Those of ``pids`` still running (not gone, not a zombie) after up to ``wait`` s."""
    def running(p):
        try:
            return Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
        except OSError:
            return False
    end = time.monotonic() + wait
    while True:
        left = {p for p in pids if running(p)}
        if not left or time.monotonic() > end:
            return left
        time.sleep(0.05)


def _kill_9_when(argv, ready, env, timeout=60.0) -> set[int]:
    """Start ``argv``; once ``ready(descendants)`` holds, SIGKILL it. Returns the
    processes it had started that are still running 5 s later (and kills them)."""
    proc = subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    kids: set[int] = set()
    try:
        end = time.monotonic() + timeout
        while not ready(kids):
            assert proc.poll() is None, f"ended before the kill: {proc.stderr.read()[-2000:]}"
            assert time.monotonic() < end, "never ready"
            time.sleep(0.05)
            kids |= _descendants(proc.pid)
        kids |= _descendants(proc.pid)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
        return _alive(kids)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for p in _alive(kids, wait=0):
            with contextlib.suppress(OSError):
                os.kill(p, signal.SIGKILL)


FAKE_TOOL = """#!/bin/sh
if [ "$1" = "--version" ]; then echo "fake 1.0"; exit 0; fi
sleep 300 &
echo $$ $! > "$TOOL_PIDS"
wait
"""


def _fake_tool(path: Path) -> Path:
    path.write_text(FAKE_TOOL)
    path.chmod(0o755)
    return path


def _ready_when_written(pids: Path):
    return lambda kids: pids.exists() and len(pids.read_text().split()) == 2


def test_kill_9_of_a_build_leaves_no_compiler(tmp_path):
    """load_extension's compiler and what it started (gcc's cc1; here a sleep) die with
    the build (they ran on for 300 s)."""
    cc, pids = _fake_tool(tmp_path / "cc"), tmp_path / "pids"
    code = ("from tpgen.cbuild import load_extension; load_extension('kill9', "
            "[('k.c', b'int k(void) { return 1; }')], [], 'int k(void);', "
            f"'int k(void);', cc={str(cc)!r})")
    left = _kill_9_when([sys.executable, "-c", code], _ready_when_written(pids),
                        _env(TOOL_PIDS=pids, TPGEN_CACHE_DIR=tmp_path / "cache"))
    assert left == set() and _alive(_tool_pids(pids), wait=0) == set()


def _tool_pids(pids: Path) -> set[int]:
    """The fake tool's pid and its sleep's, as it wrote them."""
    return {int(p) for p in pids.read_text().split()}


def test_kill_9_of_a_firmware_build_leaves_no_make(tmp_path, dsp_dir):
    """tpgen firmware's make and its children die with tpgen."""
    bin_, pids = tmp_path / "bin", tmp_path / "pids"
    bin_.mkdir()
    _fake_tool(bin_ / "make")
    env = _env(TOOL_PIDS=pids, PATH=f"{bin_}{os.pathsep}{os.environ['PATH']}")
    left = _kill_9_when([sys.executable, "-m", "tpgen.cli", "firmware", dsp_dir, "-o",
                         tmp_path / "fw"], _ready_when_written(pids), env)
    assert left == set() and _alive(_tool_pids(pids), wait=0) == set()


def test_kill_9_of_pil_leaves_no_qemu_and_the_next_run_removes_its_folder(tmp_path, dsp_dir):
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    env = _env(TMPDIR=tmp)

    def qemu_up(kids):
        names = set()
        for p in kids:
            with contextlib.suppress(OSError):
                names.add(Path(f"/proc/{p}/comm").read_text().strip())
        return any(n.startswith("qemu") for n in names) and any(tmp.glob("tpgen-pil-*"))
    pil = [sys.executable, "-m", "tpgen.cli", "pil", dsp_dir]
    left = _kill_9_when([*pil, "--duration", "20"], qemu_up, env)
    assert left == set()
    killed = sorted(tmp.glob("tpgen-pil-*"))
    assert len(killed) == 1 and (killed[0] / "dc_servo_fw.elf").exists()
    r = subprocess.run([*pil, "--duration", "0.02"], env=env, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode in (0, 1), r.stderr[-2000:]
    assert sorted(tmp.glob("tpgen-pil-*")) == []          # the killed run's, and its own


# -- every scratch folder of tpgen is cleaned after a kill -9 --------------------------------

def test_a_scratch_folder_left_by_a_killed_run_is_removed_by_the_next(tmp_path, monkeypatch):
    import tempfile
    from tpgen.util import private_folder, scratch_folder
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    left = tmp_path / "tpgen-avr-killed"        # a killed run's: nobody holds its lock
    left.mkdir()
    (left / "m.o").write_bytes(b"x")
    with private_folder(tmp_path, "tpgen-avr-") as live:     # a live run's: kept
        with scratch_folder("tpgen-avr-") as mine:
            assert not left.exists() and live.is_dir() and mine.is_dir()
        assert not mine.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_no_stage_makes_a_temporary_folder_a_kill_would_leave():
    # every work folder goes through util.scratch_folder (or private_folder): a
    # tempfile.TemporaryDirectory is removed only when the process ends normally
    users = [p.relative_to(ROOT) for p in (ROOT / "tpgen").rglob("*.py")
             if "TemporaryDirectory(" in p.read_text() or "mkdtemp(" in p.read_text()]
    assert users == [Path("tpgen/util.py")]     # private_folder's own mkdtemp
