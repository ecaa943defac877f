"""The PIL/HIL codec on its own: pure functions over bytes (no link, no clock)."""

from __future__ import annotations

import ast
import struct
from pathlib import Path

import pytest

from tpgen.target import codec
from tpgen.target.codec import (Bye, CorruptFrame, FrameDecoder, decode_bye, decode_ok,
                                describe_rejection, encode_frame)


def _reply(status: int, seq: int, payload: bytes) -> bytes:
    return bytes(encode_frame(codec.PIL_SYNC_T2H, status, seq, payload))


def test_the_codec_does_no_io_and_reads_no_clock():
    tree = ast.parse(Path(codec.__file__).read_text())
    imported = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            imported |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0:
            imported.add(node.module.split(".")[0])
    assert imported <= {"__future__", "struct", "dataclasses", "typing"}, imported


def test_the_decoder_reassembles_a_frame_fed_byte_by_byte_after_noise():
    ok = _reply(codec.PIL_S_OK, 7, struct.pack("<i", -5))
    dec = FrameDecoder()
    dec.max_len = codec.MAX_REPLY_BYTES
    # noise: a stray byte, and a sync byte followed by a LEN no reply has (0x20 > 16)
    stream = b"\x00" + b"\x5a\x00\x01\x20" + ok
    got = []
    for b in stream:
        dec.feed(bytes([b]))
        got.append(dec.next_frame())
    assert got[:-1] == [None] * (len(stream) - 1)
    assert got[-1] == (codec.PIL_S_OK, 7, struct.pack("<i", -5))
    assert dec.noise_bytes == 5 and not dec.buffer
    assert decode_ok(got[-1][2]) == (-5, None)


def test_a_damaged_frame_at_the_head_is_dropped_and_the_next_one_taken():
    first = bytearray(_reply(codec.PIL_S_OK, 1, struct.pack("<iI", 3, 900)))
    first[5] ^= 0x40
    second = _reply(codec.PIL_S_BYE, 2, struct.pack("<III", 10, 1, 2))
    dec = FrameDecoder()
    dec.feed(bytes(first) + second)
    with pytest.raises(CorruptFrame, match=r"^corrupt frame: CRC 0x[0-9A-F]{4} received, "
                                           r"0x[0-9A-F]{4} computed$"):
        dec.next_frame()
    assert dec.noise_bytes == len(first)
    kind, seq, payload = dec.next_frame()
    assert (kind, seq) == (codec.PIL_S_BYE, 2) and decode_bye(payload) == Bye(10, 1, 2)


def test_corrupt_next_damages_exactly_one_frame():
    frame = _reply(codec.PIL_S_OK, 4, struct.pack("<i", 1))
    dec = FrameDecoder()
    dec.corrupt_next = True
    dec.feed(frame[:5])
    assert dec.next_frame() is None and dec.corrupt_next        # not complete yet
    dec.feed(frame[5:] + frame)
    with pytest.raises(CorruptFrame):
        dec.next_frame()
    assert not dec.corrupt_next
    assert dec.next_frame() == (codec.PIL_S_OK, 4, struct.pack("<i", 1))


def test_clear_says_how_much_of_the_head_frame_had_arrived():
    dec = FrameDecoder()
    dec.feed(_reply(codec.PIL_S_OK, 0, b"1234")[:7])
    assert dec.next_frame() is None
    assert dec.clear() == (7, 10) and not dec.buffer
    dec.feed(b"\x5a\x00")
    assert dec.clear() == (2, 4)


def test_ok_payload_with_cycles_and_rejections_in_words():
    assert decode_ok(struct.pack("<iI", -7, 4_000_000_000)) == (-7, 4_000_000_000)
    assert describe_rejection(codec.PIL_S_ERR_SEQ, 4, struct.pack("<I", 3)) == (
        "target rejected frame seq 4: unexpected sequence number (status 0x81, target "
        "expected seq 3)")
    assert codec.CURABLE_REJECTIONS == {codec.PIL_S_ERR_CRC, codec.PIL_S_ERR_SEQ}
