"""tpgen hil: the PIL loop over a serial port, against qemu started with a pty serial
port (``-chardev pty``: qemu prints "char device redirected to /dev/pts/N", which pyserial
opens as it opens a USB serial adapter), for both boards; a proxy between the host and
qemu's pty (an os.openpty() pair bridged by a thread) drops, corrupts and delays bytes:
the run recovers with retries and ends in the clean run's state, or ends with exit 2 and
one line naming the fault; a board running another module is refused; qemu is always
gone afterwards."""

from __future__ import annotations

import contextlib
import json
import os
import re
import select
import signal
import subprocess
import sys
import threading
import time
import tty
from collections import deque
from dataclasses import replace
from pathlib import Path

import pytest

from tpgen import cli
from tpgen.target.boards import load_board
from tpgen.target.firmware import build_firmware, missing_tools
from tpgen.verify.sil import run_sil
from tpgen.model.config import config_from_dict
from tpgen.pipeline import emit_servo
from tests.conftest import qemu_pids, run_cli

pytest.importorskip("serial", reason="pyserial (the hil extra) is not installed")
_missing = missing_tools("make", "arm-none-eabi-gcc", "qemu-system-arm")
pytestmark = pytest.mark.skipif(bool(_missing), reason=f"missing: {_missing}")

BOARDS = ("mps2-an386", "stm32f4")


@contextlib.contextmanager
def qemu_on_a_pty(elf: Path, board: str):
    """qemu running ``elf`` with its UART on a new pty (buffered by a mux, as PIL's socket
    is); yields (process, /dev/pts/N). qemu is killed on the way out."""
    b = load_board(board)
    cmd = ["qemu-system-arm", "-M", b.qemu_machine, "-nographic", "-monitor", "none",
           "-chardev", "pty,id=pil,mux=on", "-echr", "256", "-serial", "chardev:pil",
           "-kernel", str(elf)]
    if b.semihosting:
        cmd[6:6] = ["-semihosting-config", "enable=on,target=native"]
    p = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, start_new_session=True)
    try:
        line = p.stdout.readline().decode()
        m = re.search(r"char device redirected to (/dev/pts/\d+)", line)
        assert m, line
        yield p, m[1]
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
        p.wait(timeout=10)
        p.stdout.close()


class LineFaults:
    """A serial line with faults: a new pty (``port``, what the host opens) bridged to
    qemu's pty by a thread, frame by frame.

    ``replies`` and ``frames`` map the index of an OK reply (target to host) or of a
    STEP frame (host to target) on the wire to a fault: ``"drop"`` (the whole frame),
    ``"corrupt"`` (a payload bit), ``"lose_byte"`` (a byte in its middle),
    ``("delay", s)`` (held back ``s`` seconds, and what follows it with it).
    ``silent_from``: from that OK reply on, the target's bytes never arrive.
    """

    def __init__(self, qemu_dev: str, *, replies=None, frames=None, silent_from=None):
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        self.port = os.ttyname(self.slave)
        self.q = os.open(qemu_dev, os.O_RDWR | os.O_NOCTTY)
        tty.setraw(self.q)
        self.faults = {"t2h": dict(replies or {}), "h2t": dict(frames or {})}
        self.silent_from = silent_from
        self.count = {"t2h": 0, "h2t": 0}
        self.applied: list[tuple[str, int, object]] = []
        self._stop = False
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def close(self):
        self._stop = True
        self._t.join(5)
        for fd in (self.master, self.slave, self.q):
            with contextlib.suppress(OSError):
                os.close(fd)

    def _frames(self, buf: bytearray, sync: int):
        while buf:
            i = buf.find(sync)
            if i < 0:
                yield None, bytes(buf)
                buf.clear()
                return
            if i:
                yield None, bytes(buf[:i])
                del buf[:i]
            if len(buf) < 4 or len(buf) < 6 + buf[3]:
                return
            n = 6 + buf[3]
            yield buf[1], bytes(buf[:n])
            del buf[:n]

    def _fault(self, way: str, kind, frame: bytes):
        """The bytes to pass on and their delay."""
        counted = (way == "t2h" and kind == 0x00) or (way == "h2t" and kind == 0x01)
        if not counted:
            return frame, 0.0
        k = self.count[way]
        self.count[way] += 1
        if way == "t2h" and self.silent_from is not None and k >= self.silent_from:
            return b"", 0.0
        f = self.faults[way].get(k)
        if f is None:
            return frame, 0.0
        self.applied.append((way, k, f))
        if f == "drop":
            return b"", 0.0
        if f == "corrupt":
            return frame[:5] + bytes([frame[5] ^ 0x10]) + frame[6:], 0.0
        if f == "lose_byte":
            return frame[:5] + frame[6:], 0.0
        return frame, f[1]

    def _run(self):
        bufs = {"h2t": bytearray(), "t2h": bytearray()}
        queues = {"h2t": deque(), "t2h": deque()}          # (release time, bytes)
        src = {"h2t": self.master, "t2h": self.q}
        dst = {"h2t": self.q, "t2h": self.master}
        sync = {"h2t": 0xA5, "t2h": 0x5A}
        while not self._stop:
            now = time.monotonic()
            for way, qd in queues.items():
                while qd and qd[0][0] <= now:
                    try:
                        os.write(dst[way], qd.popleft()[1])
                    except OSError:
                        return
            try:
                ready, _, _ = select.select([self.master, self.q], [], [], 0.002)
            except (OSError, ValueError):
                return
            for way in ("h2t", "t2h"):
                if src[way] not in ready:
                    continue
                try:
                    data = os.read(src[way], 4096)
                except OSError:                  # qemu exited (its pty hung up)
                    return
                bufs[way] += data
                for kind, frame in self._frames(bufs[way], sync[way]):
                    out, delay = self._fault(way, kind, frame)
                    last = queues[way][-1][0] if queues[way] else 0.0
                    if out:
                        queues[way].append((max(time.monotonic() + delay, last), out))


@pytest.fixture(scope="module")
def images(dsp_dir, tmp_path_factory):
    """The images as a board without a debugger runs them: no semihosting (an image
    that exits through it after BYE makes qemu close its pty at once, and Linux drops
    what the host has not read yet: the BYE)."""
    d = tmp_path_factory.mktemp("hilfw")
    return {b: build_firmware(dsp_dir, d / b, board=b, semihosting=False) for b in BOARDS}


def hil(capsys, *args):
    """``tpgen hil ARGS`` in this process: (exit status, stdout, stderr)."""
    rc = cli.main(["hil", *map(str, args)])
    out, err = capsys.readouterr()
    return rc, out, err


def sil_final(dsp_dir, duration):
    return float(run_sil(dsp_dir, case="nm-tp", duration=duration).x[-1, 0])


@pytest.mark.parametrize("board", BOARDS)
def test_hil_nm_tp_over_a_pty(images, dsp_dir, board, capsys):
    """0.5 s of NM-TP over qemu's pty: 0 mismatches, the loop SIL's to the last bit. The
    firmware then waits for the next session: a second `tpgen hil` (the command line, its
    text) on the same port runs from a controller initialised again."""
    before = qemu_pids()
    with qemu_on_a_pty(images[board].elf, board) as (q, dev):
        rc, out, err = hil(capsys, dsp_dir, "--port", dev, "--board", board,
                           "--duration", "0.5", "--json")
        # 0.5 s is too short for the preset's -1 1/s pole: INCONCLUSIVE, exit 1, as sil
        assert rc == 1, err
        r = json.loads(out)
        assert r["steps"] == 10_000 and r["mismatches"] == 0 and r["max_abs_du_lsb"] == 0
        assert r["retries"] == 0 and r["faults"] == {} and r["pass"] is False
        assert r["verdict"] == "inconclusive" and r["loop"]["needs_duration_s"] > 0.5
        assert r["final_state"]["theta"] == sil_final(dsp_dir, 0.5)
        assert r["target_bye"] == {"steps": 10_000, "rejected": 0, "replayed": 0}
        assert r["board"] == board and r["port"] == dev and r["baud"] == 921600
        assert r["target"]["module"] == "dc_servo" and r["cycle_counter"] is False
        assert r["target_cycles"] is None                  # qemu: no cycle counter
        lat = r["latency_s"]
        assert 0 < lat["median"] <= lat["p99"] <= lat["max"] < 0.5
        assert r["controller_rate_hz"] == 20_000.0
        assert r["wire_rate_hz"] == pytest.approx(921600 / (10 * (18 + 10)))
        assert 0 < r["link_rate_hz"] <= r["wire_rate_hz"] and r["real_time"] is False
        clock = ("25 MHz (nominal)" if board == "mps2-an386" else
                 "16 MHz (fallback: the crystal (HSE) did not start)")
        assert r["target"]["clock"] == clock and r["target"]["exits_on_stop"] is False
        assert q.poll() is None                            # still waiting for a host
        c = run_cli("hil", dsp_dir, "--port", dev, "--duration", "0.05")
        assert c.returncode == 1, c.stderr
        lines = c.stdout.splitlines()
        assert lines[0].startswith(f"HIL nm-tp (dc_servo) on {board} over {dev} (921600 "
                                   "baud): 1000 steps, ")
        assert lines[1].startswith("  target: dc_servo (model ") and \
            lines[1].endswith(f"on {board}, clock {clock}, no cycle counter")
        assert lines[2] == "  mismatches vs bit-exact model: 0 (max |du| 0 LSB)"
        assert lines[3].startswith("  link: 0 retries; round trip median ")
        assert "the controller runs at 20 kHz: not real time" in lines[4]
        assert lines[5] == "  plant friction: the design's (smooth sign, sign_gain 500 s/rad)"
        assert lines[6] == f"  final theta {sil_final(dsp_dir, 0.05):.6g} rad"
        assert lines[-3].startswith("  loop: INCONCLUSIVE (needs about ")
        assert lines[-1] == "  FAIL"
        # the latest run of the case is in the manifest, for the report
        m = json.loads((dsp_dir / "manifest.json").read_text())
        rec = m["hil"]["nm-tp"]
        assert rec["source_sha256"] == m["files"]["dc_servo.c"]
        assert (rec["steps"], rec["mismatches"], rec["pass"]) == (1000, 0, False)
        assert rec["convergence"].startswith("INCONCLUSIVE")
        assert (rec["board"], rec["port"], rec["baud"]) == (board, dev, 921600)
        assert rec["final_theta"] == sil_final(dsp_dir, 0.05) and rec["real_time"] is False
    assert qemu_pids() <= before


@pytest.mark.parametrize("board", BOARDS)
def test_a_faulty_line_is_survived_with_retries(images, dsp_dir, board, capsys):
    """Replies dropped, corrupted, cut and held back beyond the timeout, frames to the
    target corrupted and cut: each is resent with its SEQ, the board answers the ones
    it had executed from its cache, and the loop is the clean one to the last bit:
    the controller stepped exactly once per sample."""
    before = qemu_pids()
    replies = {100: "drop", 200: "corrupt", 300: "lose_byte", 400: ("delay", 0.25)}
    frames = {500: "corrupt", 600: "lose_byte", 700: "drop"}
    with qemu_on_a_pty(images[board].elf, board) as (q, dev):
        line = LineFaults(dev, replies=replies, frames=frames)
        try:
            rc, out, err = hil(capsys, dsp_dir, "--port", line.port, "--duration", "0.05",
                               "--timeout", "0.1", "--retries", "5", "--json")
        finally:
            line.close()
        assert rc == 1, err                              # 0.05 s: inconclusive
        r = json.loads(out)
        assert {(w, k) for w, k, _ in line.applied} == \
            {("t2h", k) for k in replies} | {("h2t", k) for k in frames}
        assert r["steps"] == 1000 and r["mismatches"] == 0 and r["verdict"] == "inconclusive"
        assert r["final_state"]["theta"] == sil_final(dsp_dir, 0.05)
        bye = r["target_bye"]
        assert bye["steps"] == 1000                      # never stepped twice
        assert bye["replayed"] >= 4                      # the four lost or late replies
        assert r["retries"] >= 7 and sum(r["faults"].values()) == r["retries"]
        assert {"timeout", "corrupt reply"} <= set(r["faults"])
        assert r["duplicate_replies"] >= 1               # the late reply's twin
        assert r["latency_s"]["max"] >= 0.1              # a step that waited its timeout
    assert qemu_pids() <= before


def test_a_reply_that_never_comes_ends_the_run_naming_the_fault(images, dsp_dir, capsys):
    before = qemu_pids()
    with qemu_on_a_pty(images["stm32f4"].elf, "stm32f4") as (q, dev):
        line = LineFaults(dev, silent_from=50)
        try:
            t0 = time.monotonic()
            rc, out, err = hil(capsys, dsp_dir, "--port", line.port, "--duration", "0.05",
                               "--timeout", "0.1", "--retries", "2")
            took = time.monotonic() - t0
        finally:
            line.close()
    assert rc == 2 and out == ""
    assert err == ("tpgen: error: timeout: no complete reply to frame seq 50 within 0.1 s "
                   "(frame lost, or target stalled); 0 of 4 bytes received; gave up after "
                   "3 failures in a row\n")
    assert took < 10
    assert qemu_pids() <= before


def test_a_board_running_another_module_is_refused(images, dsp_dir, preset, plan, tmp_path,
                                                  capsys):
    """The board runs dc_servo's firmware; the host is given small_servo (another name)
    or a dc_servo of another model (same name, another config: its model hash differs):
    exit 2, one line naming both sides, before any step."""
    before = qemu_pids()
    small = tmp_path / "small_servo"
    r = run_cli("emit", Path(__file__).resolve().parents[1] / "examples" / "small_servo.toml",
                "--target", "dsp", "-o", small)
    assert r.returncode == 0, r.stderr
    raw = json.loads(json.dumps(preset.cfg.raw))
    raw["simulation"]["step"] = 0.2                  # the same controller, another config
    cfg = config_from_dict(raw)
    other = tmp_path / "dc_servo"
    emit_servo(replace(preset, cfg=cfg), "dsp", other, plan=plan)
    sha = json.loads((dsp_dir / "manifest.json").read_text())["model_sha256"][:16]
    sha2 = json.loads((other / "manifest.json").read_text())["model_sha256"][:16]
    assert sha != sha2
    sha_small = json.loads((small / "manifest.json").read_text())["model_sha256"][:16]
    with qemu_on_a_pty(images["stm32f4"].elf, "stm32f4") as (q, dev):
        rc, out, err = hil(capsys, small, "--port", dev, "--duration", "0.01")
        assert rc == 2 and out == ""
        assert err == (f"tpgen: error: firmware runs module 'dc_servo' (model {sha}), the "
                       f"host's module is 'small_servo' (model {sha_small})\n")
        rc, out, err = hil(capsys, other, "--port", dev, "--duration", "0.01")
        assert rc == 2 and out == ""
        assert err == (f"tpgen: error: firmware runs module 'dc_servo' of model {sha}, the "
                       f"host's 'dc_servo' is of model {sha2} (another design: build and "
                       "flash the firmware again)\n")
        rc, out, err = hil(capsys, dsp_dir, "--port", dev, "--board", "mps2-an386",
                           "--duration", "0.01")
        assert rc == 2 and err == ("tpgen: error: firmware was built for board 'stm32f4', "
                                   "the host expects 'mps2-an386'\n")
        rc, out, err = hil(capsys, dsp_dir, "--port", dev, "--duration", "0.01")
        assert rc == 1 and "mismatches vs bit-exact model: 0" in out, err   # it runs (0.01
        assert "  loop: INCONCLUSIVE" in out                               # s: too short)
    assert qemu_pids() <= before


def test_bad_port_silent_board_and_missing_pyserial(dsp_dir, tmp_path, capsys, monkeypatch):
    rc, out, err = hil(capsys, dsp_dir, "--port", tmp_path / "ttyNONE", "--duration", "0.01")
    assert rc == 2 and out == ""
    assert err == (f"tpgen: error: serial port {tmp_path / 'ttyNONE'}: cannot open it at "
                   "921600 baud: No such file or directory\n")
    master, slave = os.openpty()                     # a port with nothing behind it
    try:
        rc, out, err = hil(capsys, dsp_dir, "--port", os.ttyname(slave), "--duration", "0.01")
    finally:
        os.close(master)
        os.close(slave)
    assert rc == 2 and err.startswith("tpgen: error: timeout: no reply to HELLO within 5 s (")
    assert err.count("\n") == 1
    monkeypatch.setitem(sys.modules, "serial", None)  # pyserial not installed
    rc, out, err = hil(capsys, dsp_dir, "--port", "/dev/ttyACM0", "--duration", "0.01")
    assert rc == 2 and err == ("tpgen: error: pyserial is not installed (needed for a serial "
                               "port): pip install tpgen[hil]\n")
