"""Outputs, tracebacks and exit codes of the CLI (issue 22, items 3–6).

The CLI is the subject, so most scenarios run it in a subprocess (with a timeout: a
hang fails the test instead of stopping the suite). Each ends with its exit status and
exactly one line on stderr, no traceback. Nothing here starts qemu.
"""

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
    """The run ended with ``rc`` and one error line on stderr containing ``words``."""
    lines = r.stderr.strip().splitlines()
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
