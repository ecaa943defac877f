"""Outputs, tracebacks and exit codes of the CLI (issue 22, items 3–6).

The CLI is the subject, so most scenarios run it in a subprocess (with a timeout: a
hang fails the test instead of stopping the suite). Each ends with its exit status and
exactly one line on stderr, no traceback. Nothing here starts qemu.
"""

import contextlib
import errno
import os
import signal
import stat
import subprocess
import sys
import time

import pytest

from tpgen import cli as tpgen_cli
from tpgen.util import check_output
from tpgen.errors import OutputError

from .conftest import ROOT

# a small steady-state data set: 20 constant-velocity runs, Coulomb + viscous friction
STEADY = "velocity,torque\n" + "".join(
    f"{w:g},{(0.1 if w > 0 else -0.1) + 0.001 * w:.6g}\n"
    for w in [-100, -80, -60, -40, -20, -10, -5, -2, -1, -0.5,
              0.5, 1, 2, 5, 10, 20, 40, 60, 80, 100])


def _env(**extra):
    e = dict(os.environ)
    e["PYTHONPATH"] = str(ROOT) + os.pathsep + e.get("PYTHONPATH", "")
    e.update(extra)
    return e


def _run(*args, timeout=60, stdout=subprocess.PIPE, env=None, cwd=None):
    return subprocess.run([sys.executable, "-m", "tpgen.cli", *map(str, args)],
                          stdout=stdout, stderr=subprocess.PIPE, text=True,
                          env=env or _env(), cwd=cwd, timeout=timeout)


def _one_line(r, *words, rc=2):
    """The run ended with ``rc`` and one error line on stderr containing ``words`` (and
    no other line but the design's warnings)."""
    lines = [s for s in r.stderr.strip().splitlines() if not s.startswith("tpgen: warning: ")]
    assert r.returncode == rc, (r.returncode, r.stderr[-2000:])
    assert len(lines) == 1 and lines[0].startswith("tpgen: error: "), r.stderr[-2000:]
    for w in words:
        assert w in lines[0], lines[0]
    return lines[0]


@pytest.fixture
def steady_csv(tmp_path):
    p = tmp_path / "runs.csv"
    p.write_text(STEADY)
    return p


# -- item 3: a FIFO without a reader, a block device --------------------------------------

@pytest.mark.parametrize("how", ["simulate", "identify"])
def test_fifo_without_reader_is_refused_at_once(tmp_path, steady_csv, how):
    fifo = tmp_path / "out"
    os.mkfifo(fifo)
    args = (("simulate", "--case", "nm-tp", "--duration", "0.01", "--csv", fifo)
            if how == "simulate" else ("identify", steady_csv, "-o", fifo))
    r = _run(*args, timeout=30)                   # before: blocked forever in open()
    _one_line(r, str(fifo), "FIFO that no process reads")
    assert r.stdout == "" and stat.S_ISFIFO(os.lstat(fifo).st_mode)


def test_check_output_refuses_folders_and_sockets(tmp_path):
    import socket
    sock = tmp_path / "s"
    with socket.socket(socket.AF_UNIX) as s:
        s.bind(str(sock))
        with pytest.raises(OutputError, match="is a socket, not a file"):
            check_output(sock, key="--csv")
    with pytest.raises(OutputError, match="is a folder"):
        check_output(tmp_path, key="--csv")
    assert check_output(tmp_path / "new.csv") is None
    assert stat.S_ISCHR(check_output("/dev/null").st_mode)   # written through


# -- item 4: a read-only file ------------------------------------------------------------

@pytest.mark.parametrize("how", ["simulate", "identify", "report"])
def test_read_only_output_is_refused_before_the_work(tmp_path, steady_csv, how):
    out = tmp_path / "kept.txt"
    out.write_text("mine\n")
    out.chmod(0o444)
    args = {"simulate": ("simulate", "--case", "nm-tp", "--duration", "0.01", "--csv", out),
            "identify": ("identify", steady_csv, "-o", out),
            "report": ("report", "-o", out)}[how]
    t0 = time.monotonic()
    r = _run(*args)
    _one_line(r, str(out), "read-only (mode 0444)")
    assert time.monotonic() - t0 < 20
    assert out.read_text() == "mine\n" and stat.S_IMODE(out.stat().st_mode) == 0o444
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["kept.txt", "runs.csv"])


def test_writable_output_is_still_replaced(tmp_path, steady_csv):
    out = tmp_path / "fit.toml"
    out.write_text("old\n")
    out.chmod(0o640)
    r = _run("identify", steady_csv, "-o", out)
    assert r.returncode == 0, r.stderr
    assert "[friction]" in out.read_text() and stat.S_IMODE(out.stat().st_mode) == 0o640


# -- item 5: one line, exit 2, instead of a traceback ------------------------------------

def test_stdout_on_a_full_device_is_one_line():
    with open("/dev/full", "w") as full:
        r = _run("design", stdout=full)
    _one_line(r, "stdout: cannot write: No space left on device")


def test_a_path_too_long_is_one_line(tmp_path):
    long = str(tmp_path / ("a" * 5000))
    for args in (("design", long), ("sil", long)):
        line = _one_line(_run(*args))
        assert "File name too long" in line or "too long" in line, line
        assert len(line) < 400


def test_a_config_under_a_file_is_one_line(tmp_path):
    (tmp_path / "file").write_text("")
    _one_line(_run("design", tmp_path / "file" / "servo.toml"), "Not a directory")


def test_a_folder_that_cannot_be_entered_is_one_line(monkeypatch, capsys, tmp_path):
    """As root (these tests run as root), a mode-0000 folder can be entered anyway, so
    the kernel's EACCES is injected: every lookup under ``locked`` raises
    PermissionError, as it does for a user without search permission there."""
    locked = tmp_path / "locked"
    real_stat, real_open = os.stat, os.open

    def refuse(real):
        def call(path, *a, **k):
            if isinstance(path, (str, os.PathLike)) and str(path).startswith(str(locked)):
                raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(path))
            return real(path, *a, **k)
        return call
    monkeypatch.setattr(os, "stat", refuse(real_stat))
    monkeypatch.setattr(os, "open", refuse(real_open))
    for argv in (["design", str(locked / "servo.toml")], ["sil", str(locked / "module")]):
        assert tpgen_cli.main(argv) == 2, argv
        out, err = capsys.readouterr()
        assert out == "" and err.count("\n") == 1 and err.startswith("tpgen: error: "), err
        assert "Permission denied" in err and str(locked) in err, err


def test_identify_with_a_velocity_of_1e308_is_one_line(tmp_path):
    p = tmp_path / "runs.csv"
    p.write_text(STEADY + "1e308,0.2\n")
    _one_line(_run("identify", p), "line 22, column velocity", "1e308", "1e+06 rad/s")


def test_identify_with_a_huge_csv_field_is_one_line(tmp_path):
    p = tmp_path / "runs.csv"
    p.write_text("velocity,torque\n1," + "1" * 140_000 + "\n" + STEADY.split("\n", 1)[1])
    _one_line(_run("identify", p), "line 2: not a CSV row", "field limit")


def test_journal_that_cannot_be_removed_is_one_line_and_the_module_completes(tmp_path):
    module = tmp_path / "m"
    r = _run("emit", "--unsafe-unstable-plant", "--target", "dsp", "-o", module,
             env=_env(TPGEN_FAILPOINTS="emit.journal=eio"))
    _one_line(r, "cannot remove the journal", "the new files are in place")
    from tpgen.codegen.manifest import Module
    from tpgen.util import JOURNAL, folder_lock, recover_folder
    with folder_lock(module):                    # what the next run does first
        assert recover_folder(module) is True
    assert not (module / JOURNAL).exists()
    assert Module.from_dir(module).name == "dc_servo"


# -- item 6: exit codes: a closed stdout, a second signal --------------------------------

def _closed_stdout(*args):
    """Run the CLI with a stdout pipe whose reader is gone (as ``| true`` after it
    exited): every write is EPIPE."""
    rfd, wfd = os.pipe()
    os.close(rfd)
    try:
        return _run(*args, stdout=wfd)
    finally:
        os.close(wfd)


def test_a_failing_verdict_into_a_closed_pipe_exits_1(dsp_dir):
    r = _closed_stdout("sil", dsp_dir, "--duration", "0.05", "--theta-tol", "1e-9")
    assert r.returncode == 1, r.stderr               # before: 0, the verdict dropped
    assert "Traceback" not in r.stderr and "Broken pipe" not in r.stderr, r.stderr


def test_a_passing_command_into_a_closed_pipe_exits_0():
    r = _closed_stdout("design", "--json")
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr


def _caught(pid, sig):
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("SigCgt:"):
                return bool(int(line.split()[1], 16) & (1 << (sig - 1)))
    return False


@pytest.mark.parametrize("sig, rc, line", [
    (signal.SIGTERM, 143, "tpgen: terminated by SIGTERM"),
    (signal.SIGINT, 130, "tpgen: interrupted")], ids=["SIGTERM", "SIGINT"])
def test_a_burst_of_signals_still_exits_with_the_first_ones_status(tmp_path, sig, rc, line):
    """The first signal ends the command; the ones that follow every millisecond until
    the process is gone (through the cleanup, main's return and the interpreter's exit)
    are ignored. Before: the handlers were restored to the default while the process
    was ending, and a second signal killed it (returncode -15 / -2)."""
    proc = subprocess.Popen([sys.executable, "-m", "tpgen.cli", "simulate", "--case", "nm-tp",
                             "--sampled", "--duration", "150"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=_env(), cwd=tmp_path)
    try:
        deadline = time.monotonic() + 60
        while not _caught(proc.pid, signal.SIGTERM):      # main's handlers are installed
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
            time.sleep(0.02)
        time.sleep(0.5)                                     # into the design
        while proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                proc.send_signal(sig)
            time.sleep(0.001)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == rc, (proc.returncode, err)
    assert [s for s in err.splitlines() if not s.startswith("tpgen: warning: ")] == [line], err
