"""Long runs show a progress bar on a terminal and stay quiet when piped or with --json
(issue 12): a sweep, pil and identify under a pseudo-terminal as stderr (a single sil run with the
compiled plant is one C call of milliseconds: it has no bar)."""

from __future__ import annotations

import os
import pty
import subprocess
import sys

import pytest

from tests.conftest import ROOT


def _run_on_a_terminal(*args) -> tuple[int, str, bytes]:
    """tpgen with stderr on a pty (a terminal), stdout piped: (status, stdout, stderr)."""
    master, slave = pty.openpty()
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    p = subprocess.Popen([sys.executable, "-m", "tpgen.cli", *map(str, args)],
                         stdout=subprocess.PIPE, stderr=slave, stdin=subprocess.DEVNULL,
                         env=env)
    os.close(slave)
    err = b""
    while True:
        try:
            chunk = os.read(master, 65536)
        except OSError:                         # the pty's other end is closed
            break
        if not chunk:
            break
        err += chunk
    out = p.stdout.read().decode()
    p.wait(timeout=300)
    os.close(master)
    return p.returncode, out, err


@pytest.mark.parametrize("cmd,label", [
    (["sil", "{d}", "--sweep", "3", "--duration", "0.1", "--jobs", "1"], b"sweep ["),
    (["pil", "{d}", "--duration", "0.1"], b"pil ["),
    (["identify", "examples/friction_measurements.csv", "examples/second_motor.toml"],
     b"identify ["),
    (["identify", "--transient", "examples/friction_transient.csv",
      "examples/second_motor.toml"], b"identify ["),
])
def test_progress_on_a_terminal_only(dsp_dir, tmp_path, cmd, label):
    args = [str(dsp_dir) if a == "{d}" else str(ROOT / a) if a.startswith("examples/")
            else a for a in cmd]
    # 0.1 s of the preset's loop is too short to settle (its -1 1/s pole): the sweep and
    # pil finish with INCONCLUSIVE, exit 1; identify exits 0
    ok = 1 if cmd[0] in ("sil", "pil") else 0
    rc, out, err = _run_on_a_terminal(*args)
    assert rc == ok, out + err.decode(errors="replace")
    assert ok == 0 or ("inconclusive" in out or "INCONCLUSIVE" in out), out
    assert label in err and b"100%" in err
    rc, out, err = _run_on_a_terminal(*args, "--json")
    assert rc == ok and label not in err and out.lstrip().startswith("{")
    r = subprocess.run([sys.executable, "-m", "tpgen.cli", *args], capture_output=True,
                       env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert r.returncode == ok and label not in r.stderr         # piped: quiet
