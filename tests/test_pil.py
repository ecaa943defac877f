"""Processor-in-the-loop: frame codec, host-side detection, and runs in qemu."""

from __future__ import annotations

import importlib.util
import os
import random
import re
import signal
import socket
import struct
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from tpgen.target import pil
from tpgen.target.firmware import build_firmware, firmware_source_dir, missing_tools
from tpgen.target.pil import (
    FAULTS,
    PilError,
    PilSession,
    TargetInfo,
    crc16_ccitt_false,
    decode_frame,
    encode_step,
    encode_stop,
)

FIXTURE = Path(__file__).parent / "fixtures" / "pilmod"
_spec = importlib.util.spec_from_file_location("pilmod_ref", FIXTURE / "pilmod_ref.py")
pilmod_ref = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(pilmod_ref)

_missing = missing_tools("make", "arm-none-eabi-gcc", "arm-none-eabi-objcopy",
                         "arm-none-eabi-size", "arm-none-eabi-nm", "qemu-system-arm")
requires_target = pytest.mark.skipif(
    bool(_missing), reason=f"ARM toolchain / qemu missing: {', '.join(_missing)} not on PATH")


def gone(pid: int) -> bool:
    """No such process, or only a zombie waiting for its (new) parent to reap it."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return True
    return stat.rsplit(")", 1)[1].split()[0] in ("Z", "X")


@pytest.fixture(scope="module")
def image(tmp_path_factory):
    return build_firmware(FIXTURE, tmp_path_factory.mktemp("pilfw"))


# ------------------------------------------------------------ codec, no qemu


def test_crc16_ccitt_false_check_value():
    assert crc16_ccitt_false(b"123456789") == 0x29B1
    assert crc16_ccitt_false(b"") == 0xFFFF


def test_step_frame_layout_and_roundtrip():
    fr = encode_step(7, [1, -2, 0x7FFFFFFF])
    assert fr[:4] == bytes([0xA5, 0x01, 7, 12]) and len(fr) == 18
    assert fr[4:16] == struct.pack("<3i", 1, -2, 0x7FFFFFFF)
    assert crc16_ccitt_false(fr[1:-2]) == fr[-2] | fr[-1] << 8
    kind, seq, payload = decode_frame(fr, sync=0xA5)
    assert (kind, seq, struct.unpack("<3i", payload)) == (1, 7, (1, -2, 0x7FFFFFFF))
    assert encode_stop(300)[:4] == bytes([0xA5, 0x02, 300 % 256, 0])
    with pytest.raises(ValueError, match="int32"):
        encode_step(0, [2**31])


def test_decode_detects_corruption_sync_and_length():
    fr = encode_step(1, [5, 6, 7])
    for i in range(1, len(fr)):           # every single-bit error is caught
        bad = bytearray(fr)
        bad[i] ^= 0x10
        with pytest.raises(PilError):
            decode_frame(bad, sync=0xA5)
    with pytest.raises(PilError, match="framing error"):
        decode_frame(fr)                   # host->target sync where a reply is expected
    with pytest.raises(PilError, match="length"):
        decode_frame(fr[:-1], sync=0xA5)


def test_protocol_constants_match_firmware_headers():
    src = firmware_source_dir()
    ring = re.search(r"#define RX_SIZE (\d+)u", (src / "hal_pil_uart.c").read_text())
    assert int(ring.group(1)) == pil.RX_RING_BYTES
    defs = {}
    for h in ("pil_protocol.h", "fw.h"):
        for m in re.finditer(r"#define\s+((?:PIL|FW_EXIT)_\w+)\s+(0x[0-9A-Fa-f]+|\d+)u?\b",
                             (src / h).read_text()):
            defs[m.group(1)] = int(m.group(2), 0)
    assert len(defs) >= 20
    for name, value in defs.items():
        assert getattr(pil, name) == value, name


def _host_side_session(tmp_path):
    """A session object wired to a socketpair instead of qemu (host checks only)."""
    elf = tmp_path / "dummy.elf"
    elf.write_bytes(b"\x7fELF")
    s = PilSession(elf, timeout=0.2)
    a, b = socket.socketpair()
    s._sock = a
    s.info = TargetInfo(version=1, nx=3, host_clocked=True, sample_period_ns=1, name="x")
    return s, b


def _reply(status, seq, payload):
    body = bytes((status, seq, len(payload))) + payload
    return bytes((0x5A,)) + body + struct.pack("<H", crc16_ccitt_false(body))


@pytest.mark.parametrize("wire, match", [
    (_reply(0x00, 4, struct.pack("<i", -9)), "out-of-sequence reply: expected seq 5, got 4"),
    (b"", "timeout: no complete reply"),                                   # lost / late
    (_reply(0x00, 5, struct.pack("<i", -9))[:-1], "timeout"),               # truncated
    (bytes([0x5A, 0, 5, 4, 1, 2, 3, 4, 0, 0]), "corrupt frame: CRC"),       # corrupt
    (b"\x00" + _reply(0x00, 5, b"1234"), "framing error"),                  # stray byte
    (_reply(0x81, 5, struct.pack("<I", 3)), "unexpected sequence number"),  # target reject
])
def test_host_detects_bad_replies(tmp_path, wire, match):
    s, peer = _host_side_session(tmp_path)
    peer.sendall(wire)
    with pytest.raises(PilError, match=match):
        s._read_reply(5, time.monotonic() + 0.2)
    assert s._failed is not None
    peer.close()


def test_good_reply_accepted(tmp_path):
    s, peer = _host_side_session(tmp_path)
    peer.sendall(_reply(0x00, 5, struct.pack("<i", -123456)))
    assert s._read_reply(5, time.monotonic() + 1.0) == -123456
    peer.close()


# ----------------------------------------------------------------- in qemu


@requires_target
def test_pil_random_steps_match_reference(image):
    xs = pilmod_ref.random_inputs(random.Random(20261212), 3000)
    ref = pilmod_ref.PilmodRef()
    with PilSession(image, timeout=5.0) as s:
        pid = s.pid
        assert s.info == TargetInfo(1, 3, True, 50000, "pilmod")
        mismatches = sum(s.step(x) != ref.step(x) for x in xs[:2000])
        lockstep_rate = s.steps_per_second
        t0 = time.perf_counter()
        us = s.run(xs[2000:], window=8)
        pipelined_rate = len(us) / (time.perf_counter() - t0)
        mismatches += sum(u != ref.step(x) for u, x in zip(us, xs[2000:]))
    print(f"\nPIL through qemu: {lockstep_rate:.0f} steps/s lock-step, "
          f"{pipelined_rate:.0f} steps/s with 8 frames in flight")
    assert mismatches == 0
    assert s.exit_code == 0 and not s.killed
    assert s.bye == (3000, 0)
    assert gone(pid)
    with pytest.raises(PilError, match="closed"):
        s.step(xs[0])
    assert lockstep_rate > 300  # typically ~3000/s; generous for loaded CI machines


@requires_target
def test_binary_bytes_pass_unescaped(image):
    """0x01 is qemu's mux escape (Ctrl-A): 'Ctrl-A x' must not stop qemu."""
    xs = [[0x7801, 0x6301, 0x01780178], [0x01010101, 0x78017801, 0x63016301]]
    ref = pilmod_ref.PilmodRef()
    with PilSession(image) as s:
        assert [s.step(x) for x in xs] == [ref.step(x) for x in xs]
        with pytest.raises(ValueError, match="window must be in 1..14"):
            s.run(xs, window=15)   # 15 x 18 bytes would overrun the 256-byte RX ring
    assert s.exit_code == 0


@requires_target
@pytest.mark.parametrize("fault", sorted(FAULTS))
def test_fault_detected_and_qemu_gone(image, fault):
    with PilSession(image, timeout=0.5) as s:
        pid = s.pid
        for i in range(3):
            s.step([i, 1, 2])
        with pytest.raises(PilError) as ei:
            s.step([1, 2, 3], fault=fault)
        assert gone(pid), "qemu must be shut down by the error"
        with pytest.raises(PilError, match="earlier error"):
            s.step([1, 2, 3])
    expected = {"corrupt": "CRC mismatch", "drop": "timeout", "truncate": "timeout",
                "bad_seq": "unexpected sequence number", "corrupt_reply": "corrupt frame"}
    assert expected[fault] in str(ei.value)
    assert gone(pid)


@requires_target
def test_qemu_death_is_detected(image):
    with PilSession(image, timeout=2.0) as s:
        s.step([0, 0, 0])
        os.kill(s.pid, signal.SIGKILL)
        with pytest.raises(PilError, match="qemu exited with status -9"):
            s.step([0, 0, 0])


@requires_target
def test_hardfault_exit_status_reported(tmp_path):
    d = tmp_path / "faulty"
    d.mkdir()
    for f in ("pilmod.h", "manifest.json"):
        (d / f).write_text((FIXTURE / f).read_text())
    (d / "pilmod.c").write_text(textwrap.dedent("""\
        #include "pilmod.h"
        void pilmod_init(pilmod_state_t *st) { st->integ = 0; }
        int32_t pilmod_step(pilmod_state_t *st, const int32_t x[PILMOD_NX])
        {
            (void)st;
            if (x[0] == 13) __builtin_trap();   /* UDF -> UsageFault -> HardFault */
            return x[0];
        }
        """))
    img = build_firmware(d, tmp_path / "b")
    with PilSession(img, timeout=2.0) as s:
        assert s.step([1, 0, 0]) == 1
        with pytest.raises(PilError, match=r"status 3 \(HardFault\)"):
            s.step([13, 0, 0])
    assert s.exit_code == 3


@requires_target
def test_keyboard_interrupt_kills_qemu(image):
    with pytest.raises(KeyboardInterrupt):
        with PilSession(image) as s:
            pid = s.pid
            s.step([1, 2, 3])
            raise KeyboardInterrupt
    assert gone(pid) and s.killed


@requires_target
def test_wrong_image_rejected_at_hello(image):
    from dataclasses import replace

    with pytest.raises(PilError, match="NX=3, image says 4"):
        PilSession(replace(image, nx=4)).start()


@requires_target
def test_qemu_dies_with_its_parent(image, tmp_path):
    """PR_SET_PDEATHSIG: a SIGKILLed host process leaves no qemu behind."""
    code = textwrap.dedent(f"""\
        import sys, time
        from tpgen.target.pil import PilSession
        s = PilSession({str(image.elf)!r}).start()
        print(s.pid, flush=True)
        time.sleep(60)
        """)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(Path(__file__).resolve().parents[1]), os.environ.get("PYTHONPATH", "")]))
    child = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True,
                             env=env)
    try:
        pid = int(child.stdout.readline())
        assert not gone(pid)
    finally:
        child.kill()
        child.wait()
    deadline = time.monotonic() + 5
    while not gone(pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert gone(pid)
