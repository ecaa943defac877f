"""PIL/HIL protocol v4 (v3's sessions, replay cache and cycles; NY sensor words of an
observer module: tests/test_pil_observer.py): the firmware header and the host agree;
the HELLO says who the target is and the host refuses another module, model, plan or board in one line naming
both sides; the OK reply's cycles; and on the real firmware under qemu, a repeated SEQ is
answered from the reply cache without stepping the controller twice (an integrator that
would move), and STOP ends the session where there is no semihosting (the next HELLO
starts over: controller re-initialised, SEQ 0)."""

from __future__ import annotations

import importlib.util
import re
import struct
import time
from dataclasses import replace
from pathlib import Path

import pytest

from tpgen.codegen.manifest import Module
from tpgen.target import codec
from tpgen.target.boards import firmware_source_dir
from tpgen.target.codec import (TargetInfo, decode_frame, encode_frame, encode_hello,
                                encode_step, encode_stop, hello_mismatch)
from tpgen.target.firmware import build_firmware, missing_tools, render_glue_header
from tpgen.target.links import QemuTransport
from tpgen.target.pil_loop import module_identity
from tpgen.target.protocol import PilError, PilProtocol
from tests.conftest import qemu_pids
from tests.test_pil import FakeFirmware

FIXTURE = Path(__file__).parent / "fixtures" / "pilmod"
_spec = importlib.util.spec_from_file_location("pilmod_ref_v4", FIXTURE / "pilmod_ref.py")
pilmod_ref = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(pilmod_ref)

_missing = missing_tools("make", "arm-none-eabi-gcc", "qemu-system-arm")
requires_target = pytest.mark.skipif(bool(_missing), reason=f"missing: {_missing}")


# ------------------------------------------------------------ no toolchain


def _defines(text: str) -> dict[str, int]:
    return {m[1]: int(m[2], 0) for m in re.finditer(
        r"#define\s+(PIL_\w+)\s+(0x[0-9A-Fa-f]+|\d+)u?\b", text)}


def test_the_header_and_the_host_agree():
    src = firmware_source_dir()
    defs = _defines((src / "pil_protocol.h").read_text())
    assert defs["PIL_PROTO_VERSION"] == 4 == codec.PIL_PROTO_VERSION
    for name in ("PIL_T_HELLO", "PIL_S_ERR_SESSION", "PIL_REPLAY_DEPTH", "PIL_HELLO_FIXED",
                 "PIL_HELLO_MODEL", "PIL_FLAG_CYCLE_COUNTER", "PIL_FLAG_EXIT_ON_STOP",
                 "PIL_OK_CYCLES_BYTES", "PIL_BYE_BYTES", "PIL_MODEL_HASH_BYTES"):
        assert name in defs, name
    for name, value in defs.items():
        assert getattr(codec, name) == value, name
    hal = (src / "hal_pil_uart.c").read_text()
    assert "replay_u[PIL_REPLAY_DEPTH]" in hal and "CTRL_MODEL_SHA256_PREFIX_INIT" in hal
    # the fixed part of the HELLO, field by field where the header puts it
    info = TargetInfo(4, 3, True, 50000, "dc_servo", nr=1, cycle_counter=True,
                      exits_on_stop=False, clock_hz=168_000_000, clock_status=2, u_frac=-3,
                      x_frac=(29, 17, 22), r_frac=(29,), model_hash="0123456789abcdef",
                      board="stm32f4")
    p = info.to_payload()
    assert p[defs["PIL_HELLO_VERSION"]] == 4 and p[defs["PIL_HELLO_NR"]] == 1
    assert p[defs["PIL_HELLO_NY"]] == 0                        # v4: no sensor words
    assert p[defs["PIL_HELLO_FLAGS"]] == 0x03                  # host-clocked, cycles
    assert struct.unpack_from("<I", p, defs["PIL_HELLO_PERIOD"])[0] == 50000
    assert struct.unpack_from("<I", p, defs["PIL_HELLO_CLOCK_HZ"])[0] == 168_000_000
    assert p[defs["PIL_HELLO_CLOCK_STATUS"]] == 2
    assert struct.unpack_from("<b", p, defs["PIL_HELLO_U_FRAC"])[0] == -3
    fixed = defs["PIL_HELLO_FIXED"]
    assert p[defs["PIL_HELLO_MODEL"]:defs["PIL_HELLO_NY"]] == bytes.fromhex("0123456789abcdef")
    assert defs["PIL_HELLO_NY"] + 1 == fixed
    assert p[fixed:fixed + 4] == bytes([29, 17, 22, 29])
    assert p[fixed + 4:] == b"\x08dc_servo\x07stm32f4"
    assert TargetInfo.from_payload(p) == info
    assert info.clock == "168 MHz (fallback: the PLL did not lock)"
    with pytest.raises(PilError, match=r"malformed HELLO from the target \(30 bytes\)"):
        TargetInfo.from_payload(p[:30])
    fw = FakeFirmware()                          # ... and through the protocol: closed
    fw.info = type("Cut", (), {"to_payload": lambda self: p[:30]})()
    proto = PilProtocol(fw)
    with pytest.raises(PilError, match="malformed HELLO"):
        proto.hello(1.0)
    assert fw.closed and proto.failed.startswith("malformed HELLO")


def test_the_glue_carries_the_model_hash(dsp_dir, manifest):
    text = render_glue_header(Module.from_dir(dsp_dir))
    sha = manifest["model_sha256"]
    want = ", ".join(f"0x{sha[i:i + 2]}u" for i in range(0, 16, 2))
    assert f"#define CTRL_MODEL_SHA256_PREFIX_INIT {{ {want} }}   /* MISRA" in text
    assert module_identity(Module.from_dir(dsp_dir)).model_hash == sha[:16]
    # a hand-written module records none: zeros, and the host does not check it
    bare = render_glue_header(Module.from_dir(FIXTURE))
    assert "#define CTRL_MODEL_SHA256_PREFIX_INIT { " + ", ".join(["0x00u"] * 8) + " }" in bare
    assert module_identity(Module.from_dir(FIXTURE)).model_hash is None


def test_a_target_that_runs_something_else_is_named_with_the_host_side(dsp_dir, manifest):
    want = module_identity(Module.from_dir(dsp_dir), "mps2-an386")
    sha = manifest["model_sha256"][:16]
    right = TargetInfo(4, 3, True, want.sample_period_ns, "dc_servo", u_frac=want.u_frac,
                       x_frac=want.x_frac, model_hash=sha, board="mps2-an386")
    assert hello_mismatch(right, want) is None
    cases = [
        (dict(model_hash="00000000000000ff"),
         f"firmware runs module 'dc_servo' of model 00000000000000ff, the host's 'dc_servo' "
         f"is of model {sha} (another design: build and flash the firmware again)"),
        (dict(name="small_servo"),
         f"firmware runs module 'small_servo' (model {sha}), the host's module is "
         f"'dc_servo' (model {sha})"),
        (dict(x_frac=(29, 17, 21)),
         f"firmware's plan differs from the module's: x frac bits [29, 17, 21] on the "
         f"target, {list(want.x_frac)} in the module"),
        (dict(u_frac=want.u_frac + 1),
         f"firmware's plan differs from the module's: u frac bits {want.u_frac + 1} on the "
         f"target, {want.u_frac} in the module"),
        (dict(sample_period_ns=100000),
         "firmware's plan differs from the module's: sample period 100000 ns on the "
         "target, 50000 ns in the module"),
        (dict(board="stm32f4"),
         "firmware was built for board 'stm32f4', the host expects 'mps2-an386'"),
    ]
    for change, message in cases:
        assert hello_mismatch(replace(right, **change), want) == message
    # the same through the protocol: one line, the link closed
    fw = FakeFirmware(**{f: getattr(replace(right, name="pilmod", board="stm32f4"), f)
                         for f in ("u_frac", "x_frac", "model_hash", "board")})
    with pytest.raises(PilError, match="^firmware was built for board 'stm32f4', the host "
                                       "expects 'mps2-an386'$"):
        PilProtocol(fw).hello(1.0, expect=replace(want, name="pilmod"))
    assert fw.closed


class CyclingFirmware(FakeFirmware):
    """A fake target with a running cycle counter: every OK carries u and the cycles
    (150 + x[0] here, so that they vary)."""

    def _answer(self, seq, u, how):
        x0 = self.cache_x0.get(seq & 15, 0)
        self._put(encode_frame(codec.PIL_SYNC_T2H, codec.PIL_S_OK, seq,
                               struct.pack("<iI", u, 150 + x0)))

    def _handle(self, frame):
        if frame[1] == codec.PIL_T_STEP and len(frame) > 8:
            self.cache_x0 = getattr(self, "cache_x0", {})
            self.cache_x0[frame[2] & 15] = struct.unpack_from("<i", frame, 4)[0]
        return super()._handle(frame)


def test_the_ok_reply_carries_the_step_cycles_when_the_target_counts_them():
    fw = CyclingFirmware(cycle_counter=True)
    p = PilProtocol(fw, timeout=0.05, retries=1)
    assert p.hello(1.0).cycle_counter
    ref = pilmod_ref.PilmodRef()
    xs = [[i, 0, 0] for i in range(10)]
    assert [p.step(x) for x in xs] == [ref.step(x) for x in xs]
    assert list(p.stats.cycles) == [150 + i for i in range(10)]
    assert p.stats.cycle_stats() == {"min": 150, "mean": 154.5, "max": 159, "n": 10}
    assert len(p.stats.rtt) == 10 and p.stats.latency()["max"] >= p.stats.latency()["median"]
    # without the flag an 8-byte OK is wrong: the reply cannot be right, no resend
    fw = CyclingFirmware()
    p = PilProtocol(fw, timeout=0.05, retries=3)
    p.hello(1.0)
    with pytest.raises(PilError, match="^unexpected reply status 0x00 with 8 bytes to frame "
                                       "seq 0$"):
        p.step([1, 2, 3])
    assert p.stats.retries == 0


def test_a_lost_bye_is_asked_again():
    fw = FakeFirmware()
    p = PilProtocol(fw, timeout=0.05, retries=1)
    p.hello(1.0)
    p.step([1, 2, 3])
    real = fw.say

    def lose_first_bye(status, seq, payload, lost=[]):
        if status == codec.PIL_S_BYE and not lost:
            lost.append(1)
            return None
        return real(status, seq, payload)
    fw.say = lose_first_bye
    assert p.stop(1.0) == (1, 0, 0) and p.stats.faults == {"timeout": 1}


# ---------------------------------------------------------------- in qemu


class RawLink:
    """Frames over a QemuTransport by hand: what the host protocol never sends."""

    def __init__(self, elf: Path, machine: str) -> None:
        self.t = QemuTransport(elf, machine=machine).open(15.0)
        self.rx = bytearray()

    def ask(self, frame: bytes, timeout: float = 5.0) -> tuple[int, int, bytes]:
        self.t.send(frame)
        return self.reply(timeout)

    def reply(self, timeout: float = 5.0) -> tuple[int, int, bytes]:
        deadline = time.monotonic() + timeout
        while len(self.rx) < 6 or len(self.rx) < 6 + self.rx[3]:
            chunk = self.t.recv(4096, deadline)
            assert chunk, f"no reply within {timeout} s ({bytes(self.rx)!r})"
            self.rx += chunk
        n = 6 + self.rx[3]
        frame, self.rx = self.rx[:n], self.rx[n:]
        return decode_frame(frame)

    def hello(self, seq: int = 9) -> TargetInfo:
        """HELLO until the firmware is up (the STM32F4's USART drops bytes before its
        init; the MPS2's UART holds them, and answers each request once up): the
        replies that follow are drained, each a HELLO."""
        for _ in range(100):
            self.t.send(encode_hello(seq))
            try:
                kind, rseq, payload = self.reply(0.1)
            except AssertionError:
                continue
            while True:
                assert (kind, rseq) == (codec.PIL_S_HELLO, seq)
                try:
                    kind, rseq, more = self.reply(0.2)
                except AssertionError:
                    return TargetInfo.from_payload(payload)
        raise AssertionError("no HELLO")

    def u(self, frame: bytes) -> int:
        kind, seq, payload = self.ask(frame)
        assert (kind, seq, len(payload)) == (codec.PIL_S_OK, frame[2], 4), (kind, payload)
        return struct.unpack("<i", payload)[0]


@pytest.fixture(scope="module")
def pilmod_images(tmp_path_factory):
    d = tmp_path_factory.mktemp("v3fw")
    return {b: build_firmware(FIXTURE, d / b, board=b) for b in ("mps2-an386", "stm32f4")}


@requires_target
@pytest.mark.parametrize("board", ["mps2-an386", "stm32f4"])
def test_a_repeated_seq_is_answered_without_stepping_twice(pilmod_images, board):
    """pilmod's integrator moves by x[0] >> 4 on every step, and u with it: a STEP sent
    again with its SEQ gets the same u from the cache, and the next STEP's u is the
    model's second step (the integrator moved once). A repeated SEQ with other words,
    or one older than the cache, is refused (ERR_SEQ); BYE counts it all."""
    img = pilmod_images[board]
    before = qemu_pids()
    link = RawLink(img.elf, "mps2-an386" if board == "mps2-an386" else "netduinoplus2")
    try:
        info = link.hello()
        assert (info.name, info.board, info.cycle_counter) == ("pilmod", board, False)
        assert info.exits_on_stop is (board == "mps2-an386")
        ref = pilmod_ref.PilmodRef()
        x = [[300000, 100, 7], [-50000, 3000, -2], [123456, -5000, 9]]
        f0 = encode_step(0, x[0])
        u0 = link.u(f0)
        assert u0 == ref.step(x[0])
        assert link.u(f0) == u0 and link.u(f0) == u0      # twice more: from the cache
        u1 = link.u(encode_step(1, x[1]))
        assert u1 == ref.step(x[1])                       # the integrator moved once
        assert u1 != pilmod_ref.PilmodRef().step(x[1])    # (it did move)
        # seq 0 again but other words: not a retransmission
        kind, seq, payload = link.ask(encode_step(0, x[2]))
        assert (kind, seq, payload) == (codec.PIL_S_ERR_SEQ, 0, struct.pack("<I", 2))
        for k in range(2, 20):                            # 18 more steps: seq 0 falls out
            last = link.u(encode_step(k, x[2]))
            assert last == ref.step(x[2])
        kind, _, _ = link.ask(f0)
        assert kind == codec.PIL_S_ERR_SEQ             # older than the 16 kept
        assert link.u(encode_step(19, x[2])) == last      # the last one: from the cache
        kind, seq, payload = link.ask(encode_stop(42))
        assert (kind, seq) == (codec.PIL_S_BYE, 42)
        assert struct.unpack("<III", payload) == (20, 2, 3)   # steps, rejected, replayed
    finally:
        link.t.close()
    assert qemu_pids() <= before


@requires_target
def test_stop_ends_the_session_and_hello_starts_the_next(pilmod_images):
    """STM32F4 (no semihosting): after STOP the firmware waits for the host; a STEP
    without a session is refused (ERR_SESSION), a new HELLO re-initialises the
    controller and SEQ starts at 0 again; a lost BYE is answered again."""
    img = pilmod_images["stm32f4"]
    before = qemu_pids()
    link = RawLink(img.elf, "netduinoplus2")
    try:
        info = link.hello()
        assert info.clock_hz == 16_000_000 and info.clock_status == 1   # qemu: HSI
        assert link.ask(encode_stop(0))[2] == bytes(12)        # an empty session
        assert link.ask(encode_step(0, [1, 2, 3]))[0] == codec.PIL_S_ERR_SESSION
        link.hello()
        xs = [[20000, 10, 1], [20000, 10, 1], [20000, 10, 1]]
        first = [link.u(encode_step(k, x)) for k, x in enumerate(xs)]
        assert len(set(first)) == 3                    # the integrator moves u
        assert link.ask(encode_stop(3))[0] == codec.PIL_S_BYE
        bye = link.ask(encode_stop(3))                 # BYE lost: STOP again
        assert bye[0] == codec.PIL_S_BYE and struct.unpack("<III", bye[2])[0] == 3
        kind, seq, payload = link.ask(encode_step(3, xs[0]))
        assert (kind, payload) == (codec.PIL_S_ERR_SESSION, bytes(4))
        link.hello(seq=10)
        again = [link.u(encode_step(k, x)) for k, x in enumerate(xs)]
        assert again == first                          # re-initialised, SEQ from 0
        assert link.t.alive                            # it never exited
    finally:
        link.t.close()
    assert qemu_pids() <= before


# ------------------------------------------------------------------ boot frames


class _Replay:
    """A transport that delivers ``data`` to the host once and takes what it sends."""

    def __init__(self, data: bytes):
        self.data = bytearray(data)

    def send(self, data):
        pass

    def recv(self, n, deadline):
        out, self.data = bytes(self.data[:n]), self.data[n:]
        return out

    def close(self):
        pass


def test_a_fault_frame_before_the_hello_is_kept_and_an_exit_fails_the_hello():
    from tpgen.errors import PilError
    from tpgen.target.codec import (PIL_S_EXIT, PIL_S_FAULT, PIL_S_HELLO, PIL_SYNC_T2H,
                                    encode_frame)
    from tpgen.target.protocol import PilProtocol
    words = [0x46415554, 3, 0, 0x40000000, 0, 0, 0x08000100, 0x08000200, 0x01000000, 7, 0]
    fault = encode_frame(PIL_SYNC_T2H, PIL_S_FAULT, 0, struct.pack("<11I", *words))
    info = TargetInfo(4, 3, True, 50000, "dc_servo", nr=0, cycle_counter=True,
                      exits_on_stop=False, clock_hz=168_000_000, clock_status=0, u_frac=-3,
                      x_frac=(29, 17, 22), r_frac=(), model_hash="0123456789abcdef",
                      board="stm32f4")
    hello = encode_frame(PIL_SYNC_T2H, PIL_S_HELLO, 0x40, info.to_payload())
    p = PilProtocol(_Replay(bytes(fault + hello)), timeout=0.5)
    assert p.hello(0.5).name == "dc_servo"
    assert p.boot_fault["reason"] == 3 and p.boot_fault["pc"] == 0x08000100
    # the firmware stopped (the fallback clock) before it could answer
    ex = encode_frame(PIL_SYNC_T2H, PIL_S_EXIT, 0, struct.pack("<4I", 9, 16_000_000, 1, 0))
    with pytest.raises(PilError, match=r"the target stopped before its HELLO: exit status "
                                       r"9 \(on the fallback clock"):
        PilProtocol(_Replay(bytes(ex)), timeout=0.5).hello(0.5)
    clean = PilProtocol(_Replay(bytes(hello)), timeout=0.5)
    clean.hello(0.5)
    assert clean.boot_fault is None
