"""Fault injection on the PIL/HIL link (issue 22, finding 2): one byte lost, doubled or
corrupted at every offset of a frame, in either direction, and the run still ends with
the clean run's results after a bounded number of resends.

Before the fix one such byte could end any run, whatever ``--retries`` was. In a STEP
whose CRC low byte is 0xA5 (the host's sync byte), a lost or doubled SEQ byte made the
firmware take that CRC byte for a sync byte and read the resend's first bytes as the
rest of a header. Every byte-identical resend was then misread the same way ("target
rejected frame seq 165: CRC mismatch (status 0x80); gave up after 21 failures in a
row"). The host's receiver had the same weakness with a reply's 0x5A. Now both
receivers (``receive_frame`` in ``firmware/hal_pil_uart.c`` and the host's
:class:`~tpgen.target.codec.FrameDecoder`) search for the next valid frame. A candidate
whose TYPE (STAT), LEN or CRC is wrong is dropped, and the search starts again at the
byte after its sync byte.

A proxy between the host's protocol and the target damages one byte of one frame. The
target is either a Python model of the firmware's receiver (every offset, every kind of
damage, both directions, lock-step and pipelined) or the real firmware under qemu
(every offset of STEP frames whose CRC low byte is 0xA5).
"""

from __future__ import annotations

import struct

import pytest

from tpgen.target import codec
from tpgen.target.codec import (CorruptFrame, FrameDecoder, ModuleIdentity,
                                crc16_ccitt_false, encode_frame, encode_step)
from tpgen.target.firmware import build_firmware, missing_tools
from tpgen.target.links import QemuTransport
from tpgen.target.protocol import PilProtocol
from tpgen.target.session import TargetSession
from tests.conftest import qemu_pids
from tests.test_pil import FIXTURE, FakeFirmware, pilmod_ref

#: How a byte is damaged: lost, sent twice, all its bits flipped, or turned into the
#: sync byte of its direction (the most misleading corruption).
KINDS = ("drop", "dup", "flip", "sync")
SYNC = {"h2t": codec.PIL_SYNC_H2T, "t2h": codec.PIL_SYNC_T2H}
#: The step (and SEQ) whose frame or reply is damaged, of ``STEPS`` in a run.
HIT, STEPS = 3, 8
#: The most resend rounds one damaged byte may cost: a timeout (the frame lost a byte,
#: or its header one), then the ERR_CRC of the damaged frame that the resend completed.
BOUND = 2


def damage(frame: bytes, kind: str, offset: int, sync: int) -> bytes | None:
    """``frame`` with the byte at ``offset`` damaged by ``kind`` (None: the damage would
    change nothing, the byte being the sync byte already)."""
    b = bytearray(frame)
    if kind == "drop":
        del b[offset]
    elif kind == "dup":
        b.insert(offset, b[offset])
    elif kind == "flip":
        b[offset] ^= 0xFF
    elif b[offset] == sync:
        return None
    else:
        b[offset] = sync
    return bytes(b)


def scenarios(frame: bytes, sync: int) -> list[tuple[str, int]]:
    """Every (kind, offset) that changes ``frame``."""
    return [(k, off) for k in KINDS for off in range(len(frame))
            if damage(frame, k, off, sync) is not None]


def frames_in(buf: bytearray, sync: int):
    """Cut the complete frames of an undamaged stream (frames back to back) off the
    front of ``buf``."""
    while len(buf) >= 4 and len(buf) >= 6 + buf[3]:
        assert buf[0] == sync, bytes(buf)
        n = 6 + buf[3]
        yield bytes(buf[:n])
        del buf[:n]


class ResyncFirmware(FakeFirmware):
    """The firmware's receiver as ``receive_frame`` in ``hal_pil_uart.c`` has it. A
    candidate at a sync byte is a frame when its TYPE is STEP, HELLO or STOP, its LEN
    is the one of that TYPE and its CRC is right. Otherwise it is dropped (with an
    ERR_CRC reply when only the CRC is wrong) and the search starts again at the byte
    after its sync byte."""

    def _next_frame(self) -> bytes | None:
        rx = self.rx
        lengths = {codec.PIL_T_STEP: 4 * (self.info.nx + self.info.nr),
                   codec.PIL_T_HELLO: 0, codec.PIL_T_STOP: 0}
        while True:
            i = rx.find(codec.PIL_SYNC_H2T)
            del rx[:len(rx) if i < 0 else i]
            if len(rx) < 4:
                return None
            n = lengths.get(rx[1])
            if n != rx[3]:
                del rx[0]
                continue
            if len(rx) < 6 + n:
                return None
            frame = bytes(rx[:6 + n])
            crc = frame[-2] | frame[-1] << 8
            if crc != crc16_ccitt_false(frame[1:-2]):
                self._reject(codec.PIL_S_ERR_CRC, frame[2], crc)
                del rx[0]
                continue
            del rx[:6 + n]
            return frame


class LineProxy:
    """A transport between the host and ``target`` that damages the first
    transmission of one frame in each direction. ``h2t`` maps the (TYPE, SEQ) of a
    host frame, and ``t2h`` the (STAT, SEQ) of a reply, to ``(kind, offset)``.
    ``applied`` lists what was damaged, as (direction, frame, damaged bytes)."""

    def __init__(self, target, *, h2t=None, t2h=None) -> None:
        self.target = target
        self.faults = {"h2t": dict(h2t or {}), "t2h": dict(t2h or {})}
        self.applied: list[tuple[str, bytes, bytes]] = []
        self._tx, self._rx, self._out = bytearray(), bytearray(), bytearray()

    def _pass(self, way: str, frame: bytes) -> bytes:
        fault = self.faults[way].pop((frame[1], frame[2]), None)
        if fault is None:
            return frame
        bad = damage(frame, *fault, SYNC[way])
        self.applied.append((way, frame, bad))
        return bad

    def open(self, timeout: float) -> "LineProxy":
        opener = getattr(self.target, "open", None)
        if opener is not None:
            opener(timeout)
        return self

    def send(self, data: bytes | bytearray) -> None:
        self._tx += data
        self.target.send(b"".join(self._pass("h2t", f) for f in frames_in(self._tx, SYNC["h2t"])))

    def recv(self, n: int, deadline: float) -> bytes:
        while not self._out:
            chunk = self.target.recv(n, deadline)
            if not chunk:
                return b""
            self._rx += chunk
            for f in frames_in(self._rx, SYNC["t2h"]):
                self._out += self._pass("t2h", f)
        out = bytes(self._out[:n])
        del self._out[:n]
        return out

    def close(self) -> None:
        self.target.close()


# ---------------------------------------------------------------- the frames hit


def x_whose_step_crc_low_is(seq: int, value: int) -> list[int]:
    """The first state [a, 1, 2] (a = 1, 2, ...) whose STEP frame ``seq`` has the CRC
    low byte ``value``."""
    return next([a, 1, 2] for a in range(1, 1 << 20)
                if encode_step(seq, [a, 1, 2])[-2] == value)


def rows(hit_x: list[int]) -> list[list[int]]:
    """The states of a run: ``hit_x`` at step HIT."""
    xs = [[20000 * i - 50000, 300 * i, 7 - i] for i in range(STEPS)]
    xs[HIT] = hit_x
    return xs


def u_of(xs) -> list[int]:
    """The model's u for each state of a run (the controller from its start)."""
    ref = pilmod_ref.PilmodRef()
    return [ref.step(x) for x in xs]


def ok_reply(xs) -> bytes:
    """The OK reply to the STEP at HIT of the run ``xs``."""
    return bytes(encode_frame(codec.PIL_SYNC_T2H, codec.PIL_S_OK, HIT,
                              struct.pack("<i", u_of(xs)[HIT])))


def x_whose_reply_crc_low_is(value: int) -> list[int]:
    """A state [a, 1, 2] at step HIT whose OK reply has the CRC low byte ``value``."""
    return next([a, 1, 2] for a in range(1, 1 << 20)
                if ok_reply(rows([a, 1, 2]))[-2] == value)


#: The frames damaged: (direction, (TYPE or STAT, SEQ), the states of the run). The
#: issue's STEP (its CRC low byte is the host's sync byte), a STEP whose payload holds a
#: false STEP header with the next SEQ (a5 01 04 0c), an OK whose CRC low byte is the
#: target's sync byte, a plain OK, the first HELLO request (SEQ 0x40), STOP and BYE
#: (SEQ 8, after 8 steps).
FRAMES = {
    "STEP, CRC low byte 0xA5": ("h2t", (codec.PIL_T_STEP, HIT),
                                rows(x_whose_step_crc_low_is(HIT, codec.PIL_SYNC_H2T))),
    "STEP, a false header inside": ("h2t", (codec.PIL_T_STEP, HIT),
                                    rows([0x0C0401A5, 77, -3])),
    "OK, CRC low byte 0x5A": ("t2h", (codec.PIL_S_OK, HIT),
                              rows(x_whose_reply_crc_low_is(codec.PIL_SYNC_T2H))),
    "OK": ("t2h", (codec.PIL_S_OK, HIT), rows([5000, -40, 9])),
    "HELLO request": ("h2t", (codec.PIL_T_HELLO, 0x40), rows([5000, -40, 9])),
    "STOP": ("h2t", (codec.PIL_T_STOP, STEPS), rows([5000, -40, 9])),
    "BYE": ("t2h", (codec.PIL_S_BYE, STEPS), rows([5000, -40, 9])),
}


def frame_bytes(name: str) -> bytes:
    """The bytes of ``FRAMES[name]`` as its sender sends them."""
    way, (kind, seq), xs = FRAMES[name]
    if way == "h2t":
        return bytes(encode_step(seq, xs[HIT]) if kind == codec.PIL_T_STEP
                     else encode_frame(codec.PIL_SYNC_H2T, kind, seq, b""))
    if kind == codec.PIL_S_OK:
        return ok_reply(xs)
    return bytes(encode_frame(codec.PIL_SYNC_T2H, kind, seq, struct.pack("<III", STEPS, 0, 0)))


def test_the_frames_hit_are_the_adversarial_ones():
    """The issue's frame is x = [1, 1, 2] at SEQ 3, with CRC low byte 0xA5. Another
    STEP carries a header that a receiver searching its payload finds first. An OK
    ends in 0x5A."""
    assert frame_bytes("STEP, CRC low byte 0xA5").hex() == \
        "a501030c010000000100000002000000a5ca"
    assert frame_bytes("STEP, a false header inside")[4:8] == bytes([0xA5, 1, HIT + 1, 12])
    assert frame_bytes("OK, CRC low byte 0x5A")[-2] == codec.PIL_SYNC_T2H
    assert codec.PIL_SYNC_T2H not in frame_bytes("OK")[1:]


def test_the_host_searches_a_damaged_reply_again_for_the_next_one():
    """A doubled sync byte before a reply: the candidate 5a 5a 00 03 has no STAT 0x5A,
    so it is passed over. A reply that lost its last byte, followed by the next reply:
    the candidate completes with the next reply's sync byte and fails its CRC, and the
    next reply is still found. (The old decoder dropped the whole damaged candidate,
    and with it the start of the reply after it.)"""
    ok3 = bytes(encode_frame(codec.PIL_SYNC_T2H, codec.PIL_S_OK, 3, struct.pack("<i", 9)))
    ok4 = bytes(encode_frame(codec.PIL_SYNC_T2H, codec.PIL_S_OK, 4, struct.pack("<i", -9)))
    dec = FrameDecoder()
    dec.max_len = codec.MAX_REPLY_BYTES
    dec.feed(b"\x5a" + ok3)
    assert dec.next_frame() == (codec.PIL_S_OK, 3, struct.pack("<i", 9))
    assert dec.noise_bytes == 1
    dec.feed(ok3[:-1] + ok4)
    with pytest.raises(CorruptFrame):
        dec.next_frame()
    assert dec.next_frame() == (codec.PIL_S_OK, 4, struct.pack("<i", -9))
    assert dec.noise_bytes == 1 + len(ok3) - 1 and not dec.buffer
    # a header no reply has: an OK of 5 bytes, a BYE of 4; the OK after them is taken
    dec.feed(b"\x5a\x00\x01\x05" + b"\x5a\x02\x01\x04" + ok4)
    assert dec.next_frame() == (codec.PIL_S_OK, 4, struct.pack("<i", -9))


# ------------------------------------------------------------ against the model


def run_model(xs, *, mode: str, h2t=None, t2h=None):
    """A session with ResyncFirmware over the proxy: HELLO, ``xs`` stepped (lock-step
    or 4 frames in flight), STOP. Returns (us, stats, bye, proxy)."""
    proxy = LineProxy(ResyncFirmware(), h2t=h2t, t2h=t2h)
    # the model answers inside send(): no reply is ever late, so a timeout happens only
    # where no reply can come, and a short one changes no count
    p = PilProtocol(proxy, timeout=0.002, retries=5)
    p.hello(1.0, nx=3, name="pilmod")
    us = p.run(xs, window=4) if mode == "pipelined" else [p.step(x) for x in xs]
    bye = p.stop(0.005)
    return us, p.stats, bye, proxy


def sweep(name: str, mode: str) -> tuple[int, int, list[str]]:
    """Every offset of frame ``name`` damaged by every kind, one run each. Returns (the
    runs, the most resend rounds a run took, the runs that went wrong)."""
    way, key, xs = FRAMES[name]
    frame = frame_bytes(name)
    want = u_of(xs)
    runs = scenarios(frame, SYNC[way])
    worst, problems = 0, []
    for kind, off in runs:
        where = f"{kind} at offset {off}"
        try:
            us, stats, bye, proxy = run_model(xs, mode=mode, **{way: {key: (kind, off)}})
        except Exception as exc:                        # noqa: BLE001 - the report
            problems.append(f"{where}: {exc}")
            continue
        assert [(w, f) for w, f, _ in proxy.applied] == [(way, frame)], where
        # a round: the frames in flight resent after a fault, or a HELLO request
        # repeated after no answer came
        rounds = sum(stats.faults.values()) + stats.hello_requests - 1
        worst = max(worst, rounds)
        if us != want or bye.steps != len(xs) or rounds > BOUND:
            problems.append(f"{where}: u {'right' if us == want else 'WRONG'}, "
                            f"{bye.steps} steps, {rounds} rounds {dict(stats.faults)}")
    return len(runs), worst, problems


#: (frame, mode) swept: every frame lock-step, STEP and OK also with 4 in flight.
SWEPT = [(name, mode) for name in FRAMES for mode in ("lock-step", "pipelined")
         if mode == "lock-step" or name.startswith(("STEP", "OK"))]


@pytest.mark.parametrize("name, mode", SWEPT)
def test_one_damaged_byte_anywhere_costs_at_most_two_resends(name, mode):
    """Each run is HELLO, 8 steps and STOP through the proxy, with one byte of one
    frame lost, doubled, flipped or made a sync byte. In every run each step's u is
    the model's, the target stepped 8 times, and at most two rounds were resent."""
    runs, worst, problems = sweep(name, mode)
    assert problems == []
    assert runs >= 4 * len(frame_bytes(name)) - 3 and 1 <= worst <= BOUND
    print(f"\n{name}, {mode}: {runs} runs held, at most {worst} resend rounds")


# ------------------------------------------------------- the real firmware, in qemu

_missing = missing_tools("make", "arm-none-eabi-gcc", "qemu-system-arm")
requires_target = pytest.mark.skipif(bool(_missing), reason=f"missing: {_missing}")


@pytest.fixture(scope="module")
def image(tmp_path_factory):
    return build_firmware(FIXTURE, tmp_path_factory.mktemp("linkfw"))


@requires_target
@pytest.mark.parametrize("kind", KINDS)
def test_the_firmware_finds_the_resend_after_any_damaged_byte(image, kind):
    """The real firmware (pilmod on the MPS2 under qemu), one session. Every second
    STEP has the CRC low byte 0xA5 (its x chosen for its SEQ), and each of these has
    one byte damaged by ``kind``, each time at the next offset. Before the fix the
    first lost or doubled SEQ byte ended the run whatever the retries. Now each step's
    u is the model's, the controller stepped once per sample, and each damaged frame
    cost at most two resend rounds."""
    xs, h2t, offsets = [], {}, []
    for off in range(len(encode_step(0, [0, 0, 0]))):
        seq = len(xs) + 1
        x = x_whose_step_crc_low_is(seq, codec.PIL_SYNC_H2T)
        if damage(bytes(encode_step(seq, x)), kind, off, codec.PIL_SYNC_H2T) is None:
            continue                                  # a sync byte made a sync byte
        xs += [[1000 * off, -20 * off, 3], x]
        h2t[(codec.PIL_T_STEP, seq)] = (kind, off)
        offsets.append(off)
    xs.append([0, 0, 0])
    assert len(offsets) == (16 if kind == "sync" else 18)
    before = qemu_pids()
    proxy = LineProxy(QemuTransport(image.elf, machine="mps2-an386"), h2t=h2t)
    us, rounds = [], []
    with TargetSession(proxy, expect=ModuleIdentity(name="pilmod", nx=3), timeout=0.15,
                       retries=4) as s:
        for x in xs:
            done = sum(s.stats.faults.values())
            us.append(s.step(x))
            rounds.append(sum(s.stats.faults.values()) - done)
    assert us == u_of(xs)
    assert len(proxy.applied) == len(offsets) and not proxy.faults["h2t"]
    assert all(f[-2] == codec.PIL_SYNC_H2T for _, f, _ in proxy.applied)
    assert s.bye.steps == len(xs)                   # never stepped twice
    assert max(rounds[1::2]) <= BOUND               # each damaged frame's resends
    print(f"\n{kind}: {len(offsets)} damaged frames held, {sum(rounds)} resend rounds "
          f"{dict(s.stats.faults)}, BYE {tuple(s.bye)}")
    assert qemu_pids() <= before
