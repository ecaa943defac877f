"""The drive's bench mode: set-points in, telemetry out (firmware/bench.c,
tpgen/target/bench.py, ``tpgen bench``, ``tpgen vboard --setpoint``).

The walk-through motor (examples/my_motor_tuned.toml) with [sensors] and [drive]
bench = true, with 500 ns of dead time, built
for the stm32f4 board and run on the virtual board: the set-points go in over USART1
as the host would send them, the telemetry frames come back out of it.
"""

from __future__ import annotations

import csv
import json
import math
import shutil
import struct

import pytest

import tpgen.target.firmware as firmware_mod
from tpgen.codegen.manifest import Module
from tpgen.errors import ConfigError, InputError
from tpgen.model.drive import parse_drive
from tpgen.target.bench import (BenchScaling, BenchSession, decode_telemetry,
                                encode_setpoint, parse_setpoint)
from tpgen.target.boards import load_board
from tpgen.target.codec import PIL_S_TELEMETRY, crc16_ccitt_false
from tpgen.target.drive import drive_plan, module_drive_config
from tpgen.target.firmware import build_firmware, elf_symbols, firmware_source_dir
from tpgen.target.vboard.board import VBoardTransport
from tpgen.target.vboard.drive_loop import drive_board, run_drive
from tests.test_vboard_loop import _emit

pytest.importorskip("unicorn")
pytestmark = pytest.mark.xdist_group("vboard_bench")

Q = 2 * math.pi / 2000                    # the encoder's rad per count
MOE = 1 << 15


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    return _emit(tmp_path_factory.mktemp("bench") / "b", {
        "pwm_hz": 20000, "deadtime_ns": 500, "bench": True, "bench_slew": 2.0})


@pytest.fixture(scope="module")
def bench_image(bench, tmp_path_factory):
    return build_firmware(bench, tmp_path_factory.mktemp("benchfw") / "fw", board="stm32f4",
                          hal="drive")


# ------------------------------------------------------------------ the plan, the frames


def test_the_plan_of_the_bench(bench):
    """Slew 2 rad/s at 10 kHz: 2 · 1e-4 / q · 2^16 = 4172.1 → 4172 (counts · 2^16 a tick);
    the travel ⌊6.283 / q⌋ = 1999 counts; 200 frames/s of 6 + 4 (9 + 3) bytes: every
    50th tick, 108 kBd of the 921.6 kBd link."""
    m = Module.from_dir(bench)
    plan = drive_plan(m, load_board("stm32f4"), module_drive_config(m))
    assert (plan.bench, plan.bench_slew_q16, plan.bench_travel_counts) == (True, 4172, 1999)
    assert (plan.telemetry_every, plan.telemetry_bytes) == (50, 54)
    # 115 200 Bd carries at most 0.5 · 115200 / 540 = 106.7 frames/s of 54 bytes
    with pytest.raises(ConfigError, match=r"drive.telemetry_hz: 200 frames/s of 54 bytes "
                       r"need 108000 Bd, more than half the link's 115200 Bd \(--baud\): at "
                       r"most 106 frames/s"):
        drive_plan(m, load_board("stm32f4"), module_drive_config(m), baud=115200)
    off = drive_plan(m, load_board("stm32f4"), parse_drive({"deadtime_ns": 500}))
    assert not off.bench and off.telemetry_every == 0


def test_the_bench_keys_are_checked():
    assert parse_drive({"bench": True, "telemetry_hz": 50}).telemetry_hz == 50
    with pytest.raises(ConfigError, match="drive.bench_slew: belongs to the bench mode"):
        parse_drive({"bench_slew": 1.0})
    with pytest.raises(ConfigError, match="drive.bench: must be true or false, got 1"):
        parse_drive({"bench": 1})
    with pytest.raises(ConfigError, match="drive.bench_travel"):
        parse_drive({"bench": True, "bench_travel": -1.0})


def test_the_frames():
    f = encode_setpoint(3, -1234)
    assert bytes(f[:4]) == bytes([0xA5, 0x04, 3, 4])
    assert struct.unpack_from("<i", f, 4)[0] == -1234
    assert int.from_bytes(f[8:10], "little") == crc16_ccitt_false(bytes(f[1:8]))
    p = struct.pack("<I5i3iiII", 51, 64, 10, 9, -3, 777, -5, 6, -7, -1234, 3,
                    0x80000000 | (2 << 16) | 4)
    s = decode_telemetry(p)
    assert (s.tick, s.target, s.reference, s.count, s.code, s.u) == (51, 64, 10, 9, -3, 777)
    assert s.xhat == (-5, 6, -7) and (s.dropped, s.rejected, s.stopped) == (4, 2, True)
    assert (s.index_count, s.index_seen) == (-1234, 3)
    with pytest.raises(ValueError, match="4 \\(9 \\+ nx\\)"):
        decode_telemetry(p[:-2])
    assert parse_setpoint("0.5") == (0.0, 0.5) and parse_setpoint("0.2:-1") == (0.2, -1.0)
    for bad in ("x", "1:2:3", "-1:0.5", "nan"):
        with pytest.raises(InputError, match="--setpoint"):
            parse_setpoint(bad)


# ------------------------------------------------------------------ on the virtual board


def test_set_points_are_followed_and_every_frame_is_its_ticks(bench, bench_image):
    """0.2 rad at 10 ms, then −0.1 rad at 0.15 s: the reference ramps at 2 rad/s, the
    loop is judged as tracking it (every word the bit-exact models'), and each of the
    telemetry frames carries the words of its tick."""
    r = run_drive(bench, duration=0.5, kick=0.0, image=bench_image,
                  setpoints=[(0.01, 0.2), (0.15, -0.1)])
    assert r.passed, r.reasons
    assert r.verdict == "tracked"
    assert r.check.u_mismatches == 0 and r.check.xhat_mismatches == 0
    tl = r.extra["telemetry"]
    assert len(tl) == r.ticks // 50 and all(s.dropped == 0 for s in tl)
    assert [s.tick % 50 for s in tl] == [0] * len(tl)
    assert tl[-1].target == round(-0.1 / Q) == -32 and tl[-1].reference == -32
    assert abs(tl[-1].count - tl[-1].reference) <= 1
    # the ramp: 2 rad/s is 0.0637 counts a tick, 3.18 counts between frames
    steps = [b.reference - a.reference for a, b in zip(tl, tl[1:])]
    assert max(abs(d) for d in steps) == 3 or max(abs(d) for d in steps) == 4
    up = next(k for k, s in enumerate(tl) if s.reference == 64)
    start = next(k for k, s in enumerate(tl) if s.target == 64)
    assert (up - start) * 50e-4 == pytest.approx(64 * Q / 2.0, abs=0.011)
    assert r.worst_adc_instructions < 150 and r.worst_tick_cycles < r.budget_cycles


def _session(bench, bench_image):
    d = drive_board(bench, duration=1.0, image=bench_image)
    m = Module.from_dir(bench)
    s = BenchSession(VBoardTransport(d.vb, f"USART{d.plan.usart}"),
                     BenchScaling.of(m, d.plan))
    return d, s


def _next_telemetry(s):
    while True:
        kind, payload = s.next_frame()
        if kind == PIL_S_TELEMETRY:
            return decode_telemetry(payload)


def test_bad_set_points_are_refused_and_stop_turns_the_outputs_off(bench, bench_image):
    d, s = _session(bench, bench_image)
    first = _next_telemetry(s)
    assert (first.target, first.rejected, first.stopped) == (0, 0, False)
    s.transport.send(encode_setpoint(0, 5000))            # beyond the travel (1999)
    bad = bytearray(encode_setpoint(1, 10))
    bad[-1] ^= 0xFF                                       # a damaged CRC
    s.transport.send(bad)
    s.transport.send(encode_setpoint(2, 20))              # and a good one after them
    for _ in range(3):
        last = _next_telemetry(s)
    assert (last.target, last.rejected) == (20, 2)
    assert d.models.tim1.read(0x44, 4) & MOE
    s.stop()
    for _ in range(2):
        last = _next_telemetry(s)
    assert last.stopped and d.models.tim1.read(0x44, 4) & MOE == 0
    assert d.vb.resets == []                              # still ticking: the watchdog fed


def test_wrong_telemetry_words_fail_the_run(bench, tmp_path, monkeypatch):
    """A firmware whose telemetry carries u + 1: the run fails, naming the frames."""
    fw = tmp_path / "firmware"
    shutil.copytree(firmware_source_dir(), fw, ignore=shutil.ignore_patterns("__pycache__"))
    src = fw / "bench.c"
    text = src.read_text()
    old = "snap[5] = (uint32_t)u;"
    assert text.count(old) == 1
    src.write_text(text.replace(old, "snap[5] = (uint32_t)u + 1u;"))
    monkeypatch.setattr(firmware_mod, "firmware_source_dir", lambda: fw)
    img = build_firmware(bench, tmp_path / "fw", board="stm32f4", hal="drive")
    r = run_drive(bench, duration=0.05, kick=0.0, image=img,
                  setpoints=[(0.0, 0.05)])
    assert any("telemetry frames differ from their tick's words (first at tick 50)" in x
               for x in r.reasons), r.reasons


def test_only_a_bench_image_links_the_bench(bench_image, tmp_path):
    plain = _emit(tmp_path / "plain", {"pwm_hz": 20000, "deadtime_ns": 500})
    img = build_firmware(plain, tmp_path / "fw", board="stm32f4", hal="drive")
    assert "bench_poll" in elf_symbols(bench_image.elf)
    assert "bench_poll" not in elf_symbols(img.elf)
    with pytest.raises(InputError, match=r"\[drive\] bench: my_motor: the drive has no bench"):
        run_drive(plain, duration=0.01, image=img, setpoints=[(0.0, 0.1)])


def test_tpgen_bench_on_the_virtual_board(bench, bench_image, tmp_path, capsys):
    from tpgen import cli
    out = tmp_path / "t.csv"
    assert cli.main(["bench", str(bench), "--vboard", "-o", str(bench_image.build_dir),
                     "--setpoint", "0.1", "--duration", "0.3", "--csv", str(out),
                     "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["frames"] >= 60 and d["dropped"] == 0 and d["rejected"] == 0 and d["stopped"]
    assert d["setpoints"] == [{"t": 0.0, "rad": 0.1, "counts": 32}]
    assert abs(d["error"]) <= 2 * Q
    rows = list(csv.DictReader(out.open()))
    assert len(rows) == d["frames"]
    assert set(rows[0]) == {"t", "target", "reference", "theta", "current", "u",
                            "theta_hat", "omega_hat", "current_hat", "index"}
    assert rows[-1]["index"] == "" and d["index"] is None and d["index_seen"] == 0
    assert float(rows[-1]["target"]) == pytest.approx(32 * Q)
    # refused before a link is opened: one line, exit 2
    assert cli.main(["bench", str(bench), "--vboard", "--setpoint", "7"]) == 2
    assert "--setpoint: 7 rad is 2228 counts, beyond the drive's travel ±1999" in \
        capsys.readouterr().err
    assert cli.main(["bench", str(bench), "--vboard", "--setpoint", "a:b"]) == 2
    assert cli.main(["bench", str(bench), "--setpoint", "0.1"]) == 2     # no --port/--vboard


# ------------------------------------------------------------------ the encoder's index

INDEX_AT = 1234                           # the index's count from θ = 0 (0.617 rev)


@pytest.fixture(scope="module")
def indexed(tmp_path_factory):
    return _emit(tmp_path_factory.mktemp("index") / "i", {
        "pwm_hz": 20000, "deadtime_ns": 500, "bench": True, "bench_slew": 10.0,
        "bench_travel": 8.0, "encoder_index": True})


def _index_run(module, image, board="stm32f4", duration=1.0):
    """1.2 revolutions (7.54 rad of the 8 rad travel) at 10 rad/s, over the index at
    count 1234 (0.39 s in), once: the board and the record."""
    d = drive_board(module, board=board, duration=1.2, image=image)
    d.models.encoder.index = (2000, INDEX_AT)
    s = BenchSession(VBoardTransport(d.vb, f"USART{d.plan.usart}"),
                     BenchScaling.of(Module.from_dir(module), d.plan))
    rec = s.run([(0.0, 1.2 * 2 * math.pi)], duration=duration, hold=True)
    return d, rec


@pytest.mark.parametrize("board", ["stm32f4", "stm32f4-discovery"])
def test_the_index_count_is_the_count_at_the_index(indexed, tmp_path, board):
    """TIM2's 32-bit capture (stm32f4) and TIM3's 16-bit one extended by the latch
    (the Discovery): the telemetry carries the count at the index edge, exactly, with
    one edge seen; the frames before it none; the CSV's index in rad."""
    img = build_firmware(indexed, tmp_path / "fw", board=board, hal="drive")
    d, rec = _index_run(indexed, img, board)
    tl = rec.samples
    assert not rec.events and tl[-1].target == round(1.2 * 2000) == 2400
    assert abs(tl[-1].count - 2400) <= 2
    first = next(k for k, s in enumerate(tl) if s.index_seen)
    assert all(s.index_count == 0 for s in tl[:first])
    assert tl[first - 1].count < INDEX_AT <= tl[first].count
    assert (tl[-1].index_count, tl[-1].index_seen) == (INDEX_AT, 1)
    assert d.models.encoder.captures[-1] == INDEX_AT
    assert rec.rows()[-1]["index"] == pytest.approx(INDEX_AT * Q)
    assert rec.summary()["index_seen"] == 1
    assert f"index: {INDEX_AT * Q:.6g} rad (count 1234), 1 edges seen" in rec.format()


@pytest.mark.parametrize("old, new, got", [
    ("ENC->CCER = DRV_ENC_CCER;", "ENC->CCER = DRV_ENC_CCER | (1u << 9);",    # falling
     lambda s: (s.index_count, s.index_seen) == (INDEX_AT + 1, 1)),
    ("const uint32_t ccr3 = ENC->CCR3;", "const uint32_t ccr3 = ENC->CNT;",   # no CCR3 read
     lambda s: s.index_seen > 1 and s.index_count != INDEX_AT),
])
def test_a_wrong_index_capture_fails(indexed, tmp_path, monkeypatch, old, new, got):
    """CC3P set (the falling edge: the count leaving the index, 1235) or the ISR not
    reading CCR3 (the count at the tick, CC3IF never cleared): the index count is not
    the count at the index."""
    fw = tmp_path / "firmware"
    shutil.copytree(firmware_source_dir(), fw, ignore=shutil.ignore_patterns("__pycache__"))
    src = fw / "hal_drive.c"
    text = src.read_text()
    assert text.count(old) == 1
    src.write_text(text.replace(old, new))
    monkeypatch.setattr(firmware_mod, "firmware_source_dir", lambda: fw)
    img = build_firmware(indexed, tmp_path / "fw", board="stm32f4", hal="drive")
    _, rec = _index_run(indexed, img, duration=0.6)
    last = rec.samples[-1]
    assert (last.index_count, last.index_seen) != (INDEX_AT, 1) and got(last), last
