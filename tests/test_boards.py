"""Boards as data (issue 11): firmware/boards/<board>/ with one board.toml, the STM32F4
image on qemu's netduinoplus2 (an STM32F405RG) through the SysTick self-test and the PIL
loop with the same results as the MPS2-AN386 image, load addresses in the .hex and .bin,
the build record, and a third board that is only a folder."""

from __future__ import annotations

import csv
import dataclasses
import json
import re
import shutil
import subprocess
import time
from pathlib import Path

import pytest

from tpgen.errors import FirmwareBuildError, InputError
from tpgen.target import boards as boards_mod
from tpgen.target import firmware as fw
from tpgen.target.boards import MemoryRegion, board_names, load_board
from tpgen.target.firmware import (build_firmware, check_no_float, firmware_source_dir,
                                   read_build_record)
from tpgen.target.pil_loop import run_pil
from tpgen.target.codec import PIL_S_EXIT, decode_exit_frame, decode_frame
from tests.conftest import qemu_pids, run_cli
from tests.test_flash import _hex_records as _raw_hex_records

STRICT = ("-Wall", "-Wextra", "-Wconversion", "-Wsign-conversion", "-Werror")


def _region_of(ld: str, name: str) -> tuple[int, int]:
    m = re.search(rf"{name}\s*\([rwx]+\)\s*:\s*ORIGIN = (0x[0-9A-Fa-f]+), LENGTH = (\d+)([KM])",
                  ld)
    assert m, name
    return int(m[1], 16), int(m[2]) * (1024 if m[3] == "K" else 1024 * 1024)


def test_boards_are_folders_with_one_description():
    assert board_names() == ["mps2-an386", "nucleo-f446re", "stm32f4", "stm32f4-discovery"]
    for name in board_names():
        b = load_board(name)
        assert b.folder == firmware_source_dir() / "boards" / name
        ld = b.linker_script.read_text()
        assert _region_of(ld, "FLASH") == (b.flash.origin, b.flash.size)
        assert _region_of(ld, "RAM") == (b.ram.origin, b.ram.size)
        assert "INCLUDE sections.ld" in ld
        h = (b.folder / "board.h").read_text()
        assert f'#define BOARD_NAME_STR "{name}"' in h
    st = load_board("stm32f4")
    assert st.flash.origin == 0x0800_0000 and st.qemu_machine == "netduinoplus2"
    assert st.semihosting is False and st.fallback_clock_hz == 16_000_000
    assert st.uart["name"] == "USART1" and st.uart["base"] == 0x4001_1000


def test_unknown_board_is_one_line(tmp_path, dsp_dir):
    r = run_cli("firmware", dsp_dir, "--board", "stm32f9", "-o", tmp_path / "fw")
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr == ("tpgen: error: --board: unknown board 'stm32f9'; the boards are: "
                        "mps2-an386, nucleo-f446re, stm32f4, stm32f4-discovery\n")
    assert not (tmp_path / "fw").exists()
    with pytest.raises(InputError, match="unknown board"):
        load_board("../boards")


def _hex_records(path):
    """(address, data) of every data record of an Intel HEX file, at absolute addresses
    (the records parsed and checked by tests/test_flash.py's reader)."""
    base, out = 0, []
    for kind, addr, data in _raw_hex_records(path):
        if kind == 0x00:
            out.append((base + addr, data))
        elif kind == 0x04:                                   # extended linear address
            base = int.from_bytes(data, "big") << 16
        elif kind == 0x02:                                   # extended segment address
            base = int.from_bytes(data, "big") << 4
    return out


@pytest.fixture(scope="module")
def st_image(dsp_dir, tmp_path_factory):
    return build_firmware(dsp_dir, tmp_path_factory.mktemp("st") / "fw", board="stm32f4")


def test_stm32f4_image_has_the_boards_load_address(st_image):
    img = st_image
    assert img.board == "stm32f4" and img.semihosting is False
    assert check_no_float(img.elf) == []
    recs = _hex_records(img.hex)
    lo = min(a for a, _ in recs)
    hi = max(a + len(d) for a, d in recs)
    assert lo == 0x0800_0000 and hi - lo == img.bin.stat().st_size
    blob = bytearray(hi - lo)
    for a, d in recs:
        blob[a - lo:a - lo + len(d)] = d
    assert bytes(blob) == img.bin.read_bytes()        # the .bin is the image from 0x08000000
    # the vector table: initial MSP at the top of the stack in SRAM, reset in flash (thumb)
    msp, reset = int.from_bytes(blob[0:4], "little"), int.from_bytes(blob[4:8], "little")
    assert 0x2000_0000 < msp <= 0x2002_0000 and reset & 1 and 0x0800_0000 < reset < hi
    dis = subprocess.run(["arm-none-eabi-objdump", "-d", str(img.elf)], capture_output=True,
                         text=True, check=True).stdout
    assert "bkpt" not in dis                     # no semihosting: a bare board would fault
    rec = read_build_record(img.build_dir)
    assert rec["board"]["name"] == "stm32f4" and rec["load_address"] == 0x0800_0000
    assert rec["images"]["bin"]["bytes"] == img.bin.stat().st_size
    assert rec["hal"] == "pil" and rec["module"] == "dc_servo"
    glue = (img.build_dir / "tpgen_glue.h").read_text()
    assert '#define CTRL_BOARD_STR "stm32f4"' in glue


def test_every_rcc_clock_enable_is_followed_by_a_dsb(st_image):
    """Errata ES0182 2.1.13: a peripheral read in the cycles after its RCC clock enable
    can return 0, and GPIOA_MODER's read-modify-write would then take PA13/PA14 off
    SWD. Every store to an RCC_*ENR in board.c is followed by cpu_dsb(), and the
    image's board_uart_init has the two DSBs."""
    srcs = {p for b in ("stm32f4", "nucleo-f446re") for p in load_board(b).c_files}
    n = 0
    for p in sorted(srcs):                          # board.c, the F446's f446_power.c
        lines = [ln.split("/*")[0].strip() for ln in p.read_text().splitlines()]
        enables = [i for i, ln in enumerate(lines) if re.match(r"RCC_\w*ENR\s*\|?=", ln)]
        assert all(lines[i + 1] == "cpu_dsb();" for i in enables), p
        n += len(enables)
    assert n == 3                                   # USART, GPIOA, PWR (F446)
    dis = subprocess.run(["arm-none-eabi-objdump", "-d", "--disassemble=board_uart_init",
                          str(st_image.elf)], capture_output=True, text=True,
                         check=True).stdout
    assert len(re.findall(r"\tdsb\b", dis)) == 2


def test_mps2_image_loads_at_0(dsp_dir, tmp_path):
    img = build_firmware(dsp_dir, tmp_path / "fw")
    recs = _hex_records(img.hex)
    assert min(a for a, _ in recs) == 0 and img.board == "mps2-an386" and img.semihosting
    assert read_build_record(img.build_dir)["load_address"] == 0


@pytest.mark.parametrize("hal", ["pil", "skeleton"])
@pytest.mark.parametrize("usart", ["1", "2"])
@pytest.mark.parametrize("board", ["stm32f4", "nucleo-f446re", "stm32f4-discovery"])
def test_stm32f4_sources_are_strict_warning_free(tmp_path, dsp_dir, st_image, hal, usart,
                                                 board):
    """The board's C (the family's, with the board's headers) and the common firmware
    under the strict flags, for both USARTs and both HALs (the build itself uses -Wall
    -Wextra)."""
    src = firmware_source_dir()
    files = [src / f for f in ("main.c", "startup.c", "pil_frame.c", f"hal_{hal}.c"
                               if hal == "skeleton" else "hal_pil_uart.c")]
    b = load_board(board)
    files += list(b.c_files)
    incs = [a for d in b.include_dirs for a in ("-I", str(d))]
    subprocess.run(["arm-none-eabi-gcc", "-mcpu=cortex-m4", "-mthumb", "-std=c99",
                    "-fsyntax-only", *STRICT, f"-DSTM32_USART={usart}",
                    "-I", str(st_image.build_dir), "-I", str(dsp_dir), *incs,
                    "-I", str(src), *map(str, files)],
                   check=True, capture_output=True, text=True)


def test_image_too_large_for_the_board_is_refused(dsp_dir, tmp_path):
    tiny = dataclasses.replace(load_board("stm32f4"), flash=MemoryRegion(0x0800_0000, 1024))
    with pytest.raises(FirmwareBuildError, match=r"the image needs \d+ B of flash, the "
                       r"board stm32f4 has 1024 B"):
        build_firmware(dsp_dir, tmp_path / "fw", board=tiny)
    assert not (tmp_path / "fw" / "firmware.json").exists()


def _exit_frame(path, timeout=20.0):
    """Wait for qemu's serial file to hold the EXIT frame; its payload."""
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        data = path.read_bytes() if path.exists() else b""
        i = data.find(bytes([0x5A, PIL_S_EXIT, 0x00, 16]))
        if i >= 0 and len(data) >= i + 22:
            kind, _, payload = decode_frame(bytearray(data[i:i + 22]))
            assert kind == PIL_S_EXIT
            return decode_exit_frame(payload)
        time.sleep(0.05)
    raise AssertionError(f"no EXIT frame in {path}: {data!r}")


def test_stm32f4_systick_self_test_runs_in_qemu(dsp_dir, tmp_path):
    """The SysTick-clocked loop on the emulated STM32F405: 200 periods, then fw_exit(0)
    sends its EXIT frame on USART1 (no semihosting). qemu does not model the clock
    controller, so the clock setup gives up on the crystal after its bounded wait and
    runs on the 16 MHz HSI, and says so."""
    img = build_firmware(dsp_dir, tmp_path / "st", hal="skeleton", tick_limit=200,
                         board="stm32f4")
    out = tmp_path / "usart1.bin"
    before = qemu_pids()
    p = subprocess.Popen(["qemu-system-arm", "-M", "netduinoplus2", "-nographic", "-monitor",
                          "none", "-serial", f"file:{out}", "-kernel", str(img.elf)],
                         stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE)
    try:
        ex = _exit_frame(out)
    finally:
        p.kill()
        p.wait()
    assert ex == {"status": 0, "clock_hz": 16_000_000, "clock_status": 1, "ticks": 200}
    assert qemu_pids() <= before


def test_pil_on_both_boards_gives_the_same_loop(dsp_dir, tmp_path):
    """The PIL loop on the STM32F4 image (qemu netduinoplus2, USART1) and on the MPS2-AN386
    image: 0 mismatches against the bit-exact model and the same final state."""
    before = qemu_pids()
    a = run_pil(dsp_dir, duration=0.1, build_dir=tmp_path / "a")
    b = run_pil(dsp_dir, duration=0.1, build_dir=tmp_path / "b", board=load_board("stm32f4"))
    assert a["board"] == "mps2-an386" and b["board"] == "stm32f4"
    assert b["qemu_machine"] == "netduinoplus2"
    assert a["steps"] == b["steps"] == 2000
    assert a["mismatches"] == b["mismatches"] == 0
    assert a["final_state"] == b["final_state"]
    assert a["instructions_per_step"] == b["instructions_per_step"]
    assert a["verdict"] == b["verdict"] == "inconclusive"     # 0.1 s: too short to settle
    assert a["loop"] == b["loop"] and not a["pass"]
    assert qemu_pids() <= before


def test_cli_firmware_and_pil_take_the_board(dsp_dir, tmp_path):
    r = run_cli("firmware", dsp_dir, "--board", "stm32f4", "-o", tmp_path / "fw", "--json")
    assert r.returncode == 0, r.stderr
    j = json.loads(r.stdout)
    assert j["board"] == "stm32f4" and j["load_address"] == 0x0800_0000
    assert j["instructions_per_step"]["max"] == 37
    r = run_cli("pil", dsp_dir, "--board", "stm32f4", "--duration", "0.05")
    assert r.returncode == 1 and "loop: INCONCLUSIVE" in r.stdout, r.stdout + r.stderr
    assert "PIL nm-tp (dc_servo) on stm32f4 (qemu netduinoplus2): 1000 steps" in r.stdout


def test_a_third_board_is_one_folder(tmp_path, dsp_dir, monkeypatch):
    """A copy of the firmware sources with one more folder, boards/my-f405 (the STM32F4's
    files, its own board.toml and name): tpgen lists it and builds for it; nothing else
    changes."""
    src = tmp_path / "firmware"
    shutil.copytree(firmware_source_dir(), src)
    new = src / "boards" / "my-f405"
    shutil.copytree(src / "boards" / "stm32f4", new)
    toml = (new / "board.toml").read_text().replace('name = "stm32f4"', 'name = "my-f405"')
    (new / "board.toml").write_text(toml)
    h = (new / "board.h").read_text().replace('"stm32f4"', '"my-f405"')
    (new / "board.h").write_text(h)
    monkeypatch.setattr(fw, "firmware_source_dir", lambda: src)
    monkeypatch.setattr(boards_mod, "firmware_source_dir", lambda: src)
    assert board_names() == ["mps2-an386", "my-f405", "nucleo-f446re", "stm32f4",
                             "stm32f4-discovery"]
    img = build_firmware(dsp_dir, tmp_path / "fw", board="my-f405")
    assert img.board == "my-f405" and _hex_records(img.hex)[0][0] == 0x0800_0000
    assert read_build_record(img.build_dir)["board"]["name"] == "my-f405"
    assert boards_mod.load_board("my-f405").folder == new


# ---- options, pin tables (issue 24) -------------------------------------------------

def _board_copy(tmp_path, monkeypatch, edit, name="stm32f4"):
    """A copy of the firmware sources whose board ``name`` has board.toml edited by
    ``edit(text) -> text``; load_board reads the copy."""
    src = tmp_path / "firmware"
    shutil.copytree(firmware_source_dir(), src)
    toml = src / "boards" / name / "board.toml"
    toml.write_text(edit(toml.read_text()))
    monkeypatch.setattr(boards_mod, "firmware_source_dir", lambda: src)
    return src


def test_options_and_pins_of_the_boards():
    st = load_board("stm32f4")
    assert st.options == {"usart": 1, "hse_hz": 8_000_000, "hse_bypass": False}
    assert st.part == "STM32F405RG" and st.package == "LQFP64"
    assert st.pins["pwm_a_high"] == boards_mod.Pin("A", 8, 1, "TIM1_CH1")
    assert st.pins["direction"] == boards_mod.Pin("B", 5, None, "GPIO")
    assert st.pins["encoder_index"] == boards_mod.Pin("B", 10, 1, "TIM2_CH3")
    assert st.pins["current"].af is None and st.pins["pwm_b_high"].name == "PA9"
    assert (st.encoder_timer, st.adc_channel, st.pin_usart) == ("TIM2", 4, 2)
    assert st.reserved["PA13"] == {"reason": "SWDIO", "role": None}
    mps2 = load_board("mps2-an386")
    assert mps2.options == {} and mps2.pins == {} and mps2.reserved == {}
    with pytest.raises(dataclasses.FrozenInstanceError):
        st.pins["current"].af = 3


@pytest.mark.parametrize("old, new, key, what", [
    ('pin = "PA8", ', 'pin = "PA16", ', "pins.pwm_a_high", "is no pin name"),
    ('pin = "PA8", ', 'pin = "A8", ', "pins.pwm_a_high", "is no pin name"),
    ('pin = "PA8", ', 'pin = "PE9", ', "pins.pwm_a_high", "does not exist on the board's"),
    ('pin = "PA8",  af = 1', 'pin = "PA8",  af = 16', "pins.pwm_a_high", "0..15"),
    ('pin = "PA1",  af = 1', 'pin = "PA1"', "pins.encoder_b", "af must be an integer"),
    ('signal = "GPIO" }', 'signal = "GPIO", af = 0 }', "pins.direction", "takes no af"),
    ('pin = "PA1", ', 'pin = "PA0", ', "pins.encoder_b", "pin PA0 is also encoder_a"),
    ('pin = "PB5",  signal', 'pin = "PA13", signal', "pins.direction", "is reserved: SWDIO"),
    ('"TIM2_CH3"', '"TIM3_CH3"', "pins.encoder_index", "must be on encoder_a's timer (TIM2)"),
    ('"TIM2_CH3"', '"TIM2_CH4"', "pins.encoder_index", "cannot be encoder_index"),
    ('"TIM1_CH2N"', '"TIM8_CH2N"', "pins.pwm_b_low", "cannot be pwm_b_low"),
    ('"TIM2_CH2"', '"TIM3_CH2"', "pins.encoder_b", "must be on encoder_a's timer (TIM2)"),
    ('"TIM2_CH2"', '"TIM2_CH3"', "pins.encoder_b", "cannot be encoder_b"),
    ('"TIM2_CH1"', '"TIM5_CH1"', "pins.encoder_a", "cannot be encoder_a"),
    ('"USART2_RX"', '"USART1_RX"', "pins.uart_rx", "must be on uart_tx's USART"),
    ('current    = { pin = "PA4",  signal = "ADC12_IN4" }', '', "pins.current", "is missing"),
    ('PA13 = "SWDIO"', 'PE13 = "SWDIO"', "reserved.PE13", "is no pin of the board's"),
    ('package = "LQFP64"', 'package = "BGA7"', "package", "a pin table needs part"),
    ('PA13 = "SWDIO"', 'PA13 = { reason = "SWDIO", role = "swd" }', "reserved.PA13",
     "must be a reason"),
    ('[pins]', '[pins]\nbrake = { pin = "PC0", signal = "GPIO" }', "pins.brake", "is no role"),
])
def test_a_bad_pin_table_is_refused_naming_the_role(tmp_path, monkeypatch, old, new, key,
                                                    what):
    def edit(s):
        assert old in s
        return s.replace(old, new, 1)
    _board_copy(tmp_path, monkeypatch, edit)
    with pytest.raises(InputError) as exc:
        boards_mod.load_board("stm32f4")
    assert exc.value.key == f"stm32f4/board.toml: {key}" and what in exc.value.message


def test_the_encoder_index_is_an_optional_role(tmp_path, monkeypatch):
    line = 'encoder_index = { pin = "PB10", af = 1, signal = "TIM2_CH3" }'
    _board_copy(tmp_path, monkeypatch, lambda s: s.replace(line, "") if line in s else 1 / 0)
    b = boards_mod.load_board("stm32f4")
    assert "encoder_index" not in b.pins and len(b.pins) == 11



def test_an_index_on_a_board_without_the_pin_is_one_line_exit_2(tmp_path, monkeypatch,
                                                                  capsys):
    from tpgen import cli
    from tests.test_vboard_loop import _emit
    m = _emit(tmp_path / "m", {"pwm_hz": 20000, "encoder_index": True})
    line = 'encoder_index = { pin = "PB10", af = 1, signal = "TIM2_CH3" }'
    _board_copy(tmp_path, monkeypatch, lambda s: s.replace(line, ""))
    capsys.readouterr()
    assert cli.main(["firmware", str(m), "--hal", "drive", "--board", "stm32f4",
                     "-o", str(tmp_path / "fw")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "drive.encoder_index: board stm32f4 has no encoder_index " \
        "pin" in err[0], err


def test_a_role_may_use_a_pin_reserved_for_it(tmp_path, monkeypatch):
    _board_copy(tmp_path, monkeypatch, lambda s: s.replace(
        'PA13 = "SWDIO"', 'PA13 = "SWDIO"\nPA2 = { reason = "VCP TX", role = "uart_tx" }'))
    assert boards_mod.load_board("stm32f4").reserved["PA2"]["role"] == "uart_tx"
    _board_copy(tmp_path / "b", monkeypatch, lambda s: s.replace(
        'PA13 = "SWDIO"', 'PA13 = "SWDIO"\nPA2 = { reason = "VCP TX", role = "uart_rx" }'))
    with pytest.raises(InputError, match=r"pins.uart_tx: pin PA2 is reserved: VCP TX"):
        boards_mod.load_board("stm32f4")


@pytest.mark.parametrize("hz, bypass, ok", [
    (8_000_000, False, True), (4_000_000, False, True), (26_000_000, False, True),
    (3_000_000, False, False), (27_000_000, False, False), (25_000_000, True, True),
    (50_000_000, True, True), (51_000_000, True, False), (2_000_000, True, True),
    (1_000_000, True, False), (8_500_000, False, False), (8_000_000, 1, False),
    (True, True, False)])
def test_check_hse_takes_the_datasheets_ranges(hz, bypass, ok):
    st = load_board("stm32f4")
    if ok:
        boards_mod.check_hse(st, hz, bypass)
        return
    with pytest.raises(InputError) as exc:
        boards_mod.check_hse(st, hz, bypass)
    assert exc.value.key in ("--hse-hz", "--hse-bypass")
    with pytest.raises(InputError, match="board mps2-an386 takes no HSE option"):
        boards_mod.check_hse(load_board("mps2-an386"), 8_000_000, False)


def test_a_board_default_hse_outside_the_range_is_refused(tmp_path, monkeypatch):
    _board_copy(tmp_path, monkeypatch, lambda s: s.replace("hse_hz = 8000000",
                                                           "hse_hz = 30000000"))
    with pytest.raises(InputError, match=r"board stm32f4: options.hse_hz: 30000000 Hz is "
                       r"outside 4-26 MHz for a crystal"):
        boards_mod.load_board("stm32f4")


# ---- the pin tables against the datasheets' alternate-function tables ----------------

AF_TABLE = Path(__file__).parent / "data" / "stm32f4_af.csv"


def _af_rows() -> set[tuple[str, str, int | None, str]]:
    """tests/data/stm32f4_af.csv: (datasheet, pin, af or None for analog, signal)."""
    lines = [ln for ln in AF_TABLE.read_text().splitlines() if ln and not ln.startswith("#")]
    rows = list(csv.DictReader(lines))
    assert len(rows) > 100
    return {(r["datasheet"], r["pin"], int(r["af"]) if r["af"] else None, r["signal"])
            for r in rows}


def _af_problems(part: str, pins: dict, rows) -> list[str]:
    """The roles of ``pins`` whose (pin, af, signal) the datasheet of ``part`` does not
    have: an alternate function at that af on that pin, an analog input as an additional
    function of the pin (af None); a GPIO on any pin."""
    ds = boards_mod._pins.datasheet(part)
    return [f"{role}: {p.name} af {p.af} {p.signal}" for role, p in pins.items()
            if p.signal != "GPIO" and (ds, p.name, p.af, p.signal) not in rows]


@pytest.mark.parametrize("name", ["stm32f4", "nucleo-f446re", "stm32f4-discovery"])
def test_pin_tables_match_the_datasheets(name):
    b = load_board(name)
    rows = _af_rows()
    assert len(b.pins) == 12 and _af_problems(b.part, b.pins, rows) == []
    # a wrong af, a wrong pin, an analog input on a pin without it: each is caught
    for role, change in (("pwm_a_high", {"af": 7}), ("pwm_b_high", {"number": 10}),
                         ("uart_rx", {"af": 1}), ("current", {"number": 8}),
                         ("encoder_b", {"signal": "TIM4_CH2"}),
                         ("encoder_index", {"af": 3 - b.pins["encoder_index"].af})):
        bad = dict(b.pins, **{role: dataclasses.replace(b.pins[role], **change)})
        assert [p.split(":")[0] for p in _af_problems(b.part, bad, rows)] == [role]


def test_board_parts_and_packages():
    nu, disc = load_board("nucleo-f446re"), load_board("stm32f4-discovery")
    assert (nu.part, nu.package, disc.part, disc.package) == (
        "STM32F446RE", "LQFP64", "STM32F407VG", "LQFP100")
    assert "PB11" not in boards_mod._pins.package_pins("STM32F446RE", "LQFP64")
    assert "PB11" in boards_mod._pins.package_pins("STM32F405RG", "LQFP64")
    assert "PE9" in boards_mod._pins.package_pins("STM32F407VG", "LQFP100")
    assert disc.reserved["PA9"]["reason"].startswith("VBUS_FS, 4.7 uF")
    assert disc.reserved["PD12"]["reason"] == "LED LD4 (green)"
    assert nu.reserved["PA2"]["role"] == "uart_tx" and nu.reserved["PA5"]["role"] is None
    assert (disc.encoder_timer, disc.adc_channel, disc.pin_usart) == ("TIM3", 11, 2)
    assert nu.options == {"usart": 2, "hse_hz": 8_000_000, "hse_bypass": True}
    assert disc.options == {"usart": 2, "hse_hz": 8_000_000, "hse_bypass": False}
    assert nu.uart["name"] == disc.uart["name"] == "USART2"
    assert nu.qemu_machine is None and disc.qemu_machine is None
    assert (nu.clock_hz, nu.flash.size, disc.clock_hz, disc.flash.size) == (
        180_000_000, 512 * 1024, 168_000_000, 1024 * 1024)


# ---- the new boards' images and the clock setup (issue 24) ---------------------------

RCC_CR, RCC_PLLCFGR, RCC_CFGR, RCC_APB1ENR = 0x4002_3800, 0x4002_3804, 0x4002_3808, 0x4002_3840
FLASH_ACR, PWR_CR, PWR_CSR = 0x4002_3C00, 0x4000_7000, 0x4000_7004


@pytest.fixture(scope="module")
def board_images(dsp_dir, tmp_path_factory):
    """A PIL image for each STM32F4-family board, built as `tpgen firmware` builds it."""
    d = tmp_path_factory.mktemp("boards")
    return {b: build_firmware(dsp_dir, d / b, board=b)
            for b in ("stm32f4", "nucleo-f446re", "stm32f4-discovery")}


def _symbols(elf) -> dict[str, int]:
    out = subprocess.run(["arm-none-eabi-nm", str(elf)], capture_output=True, text=True,
                         check=True).stdout
    return {f[2]: int(f[0], 16) for f in map(str.split, out.splitlines()) if len(f) == 3}


def _board_init_in_unicorn(img, *, latency_sticks=True, over_drive=True):
    """Run the image's board_init() in unicorn against a fake RCC, PWR and flash
    interface (RM0090 6.3, RM0390 5.4/6.3): HSERDY follows HSEON, PLLRDY PLLON, SWS
    the SW field, ODRDY/ODSWRDY ODEN/ODSWEN (unless not ``over_drive``), FLASH_ACR
    keeps what is written (its LATENCY reads 0 unless ``latency_sticks``).

    Returns the peripheral writes in order, ``[(address, value)]``, and
    board_clock_status() after it."""
    unicorn = pytest.importorskip("unicorn")
    from unicorn import arm_const
    sym = _symbols(img.elf)
    uc = unicorn.Uc(unicorn.UC_ARCH_ARM, unicorn.UC_MODE_THUMB | unicorn.UC_MODE_MCLASS)
    uc.mem_map(0x0800_0000, 0x10_0000)
    uc.mem_write(0x0800_0000, img.bin.read_bytes())
    uc.mem_map(0x2000_0000, 0x2_0000)
    uc.mem_map(0x4000_0000, 0x3_0000)
    regs = {RCC_CR: 0x83, RCC_PLLCFGR: 0x2400_3010, PWR_CR: 0xC000}   # reset values
    writes = []

    def on_write(uc, access, addr, size, value, data):
        writes.append((addr, value & 0xFFFF_FFFF))
        regs[addr] = value & 0xFFFF_FFFF
        if addr == FLASH_ACR and not latency_sticks:
            regs[addr] &= ~0xF

    def on_read(uc, access, addr, size, value, data):
        v = regs.get(addr, 0)
        if addr == RCC_CR:
            v |= (((v >> 16) & 1) << 17) | (((v >> 24) & 1) << 25)
        elif addr == RCC_CFGR:
            v = (v & ~0xC) | ((v & 3) << 2)
        elif addr == PWR_CSR and over_drive:
            v = ((regs.get(PWR_CR, 0) >> 16) & 3) << 16
        uc.mem_write(addr, v.to_bytes(4, "little"))

    uc.hook_add(unicorn.UC_HOOK_MEM_WRITE, on_write, begin=0x4000_0000, end=0x4002_FFFF)
    uc.hook_add(unicorn.UC_HOOK_MEM_READ, on_read, begin=0x4000_0000, end=0x4002_FFFF)

    def call(fn):
        stop = 0x2001_0000
        uc.reg_write(arm_const.UC_ARM_REG_SP, 0x2001_F000)
        uc.reg_write(arm_const.UC_ARM_REG_LR, stop | 1)
        uc.emu_start(sym[fn] | 1, stop, count=20_000_000)
        return uc.reg_read(arm_const.UC_ARM_REG_R0)
    call("board_init")
    return writes, call("board_clock_status")


def _pllcfgr(m, n, p_field, q, r):
    return m | (n << 6) | (p_field << 16) | (1 << 22) | (q << 24) | (r << 28)


@pytest.mark.parametrize("name, pll, over_drive", [
    # M = 8 MHz / 2 MHz = 4 (VCO input 2 MHz), N = 336 / 2 or 360 / 2, P = 2, Q = 7 / 8, R = 2
    ("stm32f4", _pllcfgr(4, 168, 0, 7, 2), False),
    ("stm32f4-discovery", _pllcfgr(4, 168, 0, 7, 2), False),
    ("nucleo-f446re", _pllcfgr(4, 180, 0, 8, 2), True)])
def test_board_init_programs_the_clock_tree_in_order(board_images, name, pll, over_drive):
    """The register writes of board_init(), in order: HSE on (bypass on the Nucleo), on
    the F446 the regulator's scale 1 and over-drive (ODEN, then ODSWEN, RM0390 5.1.4),
    the PLL (VCO input 2 MHz, RM0090 6.3.2; PLLR = 2), 5 wait states, the prescalers,
    then the switch in a second write; the clock comes up nominal."""
    img = board_images[name]
    writes, status = _board_init_in_unicorn(img)
    assert status == 0
    at = {a: [v for w, v in writes if w == a] for a in {w for w, _ in writes}}
    order = [a for a, _ in writes]
    hse = 0x1 << 16 | (0x1 << 18 if name == "nucleo-f446re" else 0)
    assert at[RCC_CR][0] & (0x5 << 16) == hse
    assert at[RCC_PLLCFGR] == [pll]
    assert pll >> 28 & 7 == 2 and (0x2400_3010 >> 28) & 7 == 2    # PLLR: as the reset
    assert at[FLASH_ACR][0] & 0xF == 5 and at[FLASH_ACR][0] & 0x700 == 0x700
    cfgr = at[RCC_CFGR]
    assert cfgr == [5 << 10 | 4 << 13, 5 << 10 | 4 << 13 | 2]    # prescalers, then SW
    assert order.index(FLASH_ACR) < order.index(RCC_CFGR)
    pwr = at.get(PWR_CR, [])
    if over_drive:
        assert RCC_APB1ENR in at and at[RCC_APB1ENR][0] & (1 << 28)      # PWREN
        assert pwr[0] & (3 << 14) == 3 << 14                             # VOS scale 1
        assert [v >> 16 & 3 for v in pwr[1:]] == [1, 3]                  # ODEN, ODSWEN
        i_pll_on = max(i for i, (a, v) in enumerate(writes) if a == RCC_CR and v >> 24 & 1)
        i_vos = order.index(PWR_CR)
        assert order.index(RCC_PLLCFGR) > i_vos and i_pll_on > i_vos     # VOS: PLL off
        i_od = [i for i, a in enumerate(order) if a == PWR_CR][1:]
        assert i_pll_on < i_od[0] < i_od[1] < order.index(FLASH_ACR)
    else:
        assert pwr == [] and RCC_APB1ENR not in at


@pytest.mark.parametrize("name", ["stm32f4-discovery", "nucleo-f446re"])
def test_board_init_falls_back_when_the_wait_states_do_not_take(board_images, name):
    """RM0090 3.5.1: LATENCY read back; if it did not take, no switch: the HSI, status
    BOARD_CLOCK_NO_FLASH (4), PLL and HSE off."""
    writes, status = _board_init_in_unicorn(board_images[name], latency_sticks=False)
    assert status == 4
    cfgr = [v for a, v in writes if a == RCC_CFGR]
    assert cfgr == [0]                                           # fall_back() only
    assert [v for a, v in writes if a == RCC_CR][-1] & (1 << 24 | 1 << 16) == 0


def test_f446_over_drive_not_ready_falls_back(board_images):
    writes, status = _board_init_in_unicorn(board_images["nucleo-f446re"], over_drive=False)
    assert status == 5                                           # BOARD_CLOCK_NO_OVERDRIVE
    assert FLASH_ACR not in [a for a, _ in writes]
    assert [v for a, v in writes if a == RCC_CFGR] == [0]


def test_new_board_images_link_at_the_flash_origin_and_fit(board_images):
    """Each STM32F4-family board's PIL image: loaded at 0x08000000, within its flash
    and RAM, the board's name in the glue header, the family's board.c in it, and the
    F446's over-drive code (f446_power.c) only in the Nucleo's."""
    for name, img in board_images.items():
        b = load_board(name)
        recs = _hex_records(img.hex)
        assert min(a for a, _ in recs) == b.flash.origin == 0x0800_0000
        assert 0 < img.flash_bytes <= b.flash.size and 0 < img.ram_bytes <= b.ram.size
        assert f'#define CTRL_BOARD_STR "{name}"' in (img.build_dir /
                                                     "tpgen_glue.h").read_text()
        sym = _symbols(img.elf)
        assert {"board_init", "board_uart_init", "Reset_Handler"} <= set(sym)
        f446 = name == "nucleo-f446re"
        assert ("stm32f446_over_drive" in sym) == f446 == ("stm32f446_power_scale1" in sym)
        if f446:                  # PWR_CR's address in the over-drive's literal pool
            dis = subprocess.run(["arm-none-eabi-objdump", "-d",
                                  "--disassemble=stm32f446_over_drive", str(img.elf)],
                                 capture_output=True, text=True, check=True).stdout
            assert "40007000" in dis
        rec = read_build_record(img.build_dir)
        assert rec["board"]["name"] == name and rec["load_address"] == 0x0800_0000
        blob = img.bin.read_bytes()
        msp = int.from_bytes(blob[0:4], "little")
        assert b.ram.origin < msp <= b.ram.end


@pytest.mark.parametrize("defs, rule", [
    (["-DSTM32_HSE_HZ=27000000u", "-DSTM32_HSE_BYPASS=0"],
     "a crystal (STM32_HSE_BYPASS=0) must be 4-26 MHz"),
    (["-DSTM32_HSE_HZ=3000000u", "-DSTM32_HSE_BYPASS=0"],
     "a crystal (STM32_HSE_BYPASS=0) must be 4-26 MHz"),
    (["-DSTM32_HSE_HZ=51000000u", "-DSTM32_HSE_BYPASS=1"],
     "an external clock (STM32_HSE_BYPASS=1) must be 1-50 MHz"),
    (["-DSTM32_HSE_HZ=1000000u", "-DSTM32_HSE_BYPASS=1"], "at least 2 MHz"),
    (["-DSTM32_HSE_HZ=8500000u", "-DSTM32_HSE_BYPASS=0"], "whole number of MHz"),
    ([], None), (["-DSTM32_HSE_HZ=25000000u", "-DSTM32_HSE_BYPASS=0"], None),
    (["-DSTM32_HSE_HZ=27000000u", "-DSTM32_HSE_BYPASS=1"], None),
    (["-DSTM32_HSE_HZ=50000000u", "-DSTM32_HSE_BYPASS=1"], None),
    (["-DSTM32_HSE_HZ=2000000u", "-DSTM32_HSE_BYPASS=1"], None)])
def test_hse_rule_is_a_compile_time_error(tmp_path, st_image, defs, rule):
    """board.h's #error for an HSE the oscillator or the PLL cannot take, the rule of
    check_hse(); board.c itself strict and pedantic (C99) for the part of each board."""
    for board in ("stm32f4", "nucleo-f446re"):
        b = load_board(board)
        incs = [a for d in b.include_dirs for a in ("-I", str(d))]
        r = subprocess.run(["arm-none-eabi-gcc", "-mcpu=cortex-m4", "-mthumb", "-std=c99",
                            "-fsyntax-only", *STRICT, "-Wpedantic", *defs, *incs,
                            "-I", str(firmware_source_dir()), str(b.c_files[0])],
                           capture_output=True, text=True)
        if rule is None:
            assert r.returncode == 0, r.stderr
        else:
            assert r.returncode != 0 and rule in r.stderr, r.stderr
        if defs:                                   # check_hse() agrees with the #error
            hz, bypass = int(defs[0].split("=")[1].rstrip("u")), defs[1].endswith("=1")
            if rule is None:
                boards_mod.check_hse(b, hz, bypass)
            else:
                with pytest.raises(InputError):
                    boards_mod.check_hse(b, hz, bypass)


@pytest.mark.parametrize("name", ["nucleo-f446re", "stm32f4-discovery"])
def test_board_h_defaults_are_the_board_toml_options(name, tmp_path):
    """What a plain `make BOARD=<name>` builds (board.h's defaults) is what board.toml's
    [options] say."""
    b = load_board(name)
    incs = [a for d in b.include_dirs for a in ("-I", str(d))]
    src = tmp_path / "probe.c"
    src.write_text('#include "board.h"\nint probe_usart = STM32_USART; unsigned probe_hse = '
                   'STM32_HSE_HZ; int probe_bypass = STM32_HSE_BYPASS; unsigned probe_f = '
                   'BOARD_SYSCLK_HZ;\n')
    out = subprocess.run(["arm-none-eabi-gcc", "-E", "-P", *incs, str(src)],
                         capture_output=True, text=True, check=True).stdout
    vals = dict(re.findall(r"probe_(\w+) = (\w+);", out))
    assert vals == {"usart": str(b.options["usart"]), "hse": f"{b.options['hse_hz']}u",
                    "bypass": str(int(b.options["hse_bypass"])), "f": f"{b.clock_hz}u"}


def test_makefile_gives_each_board_its_sources_and_headers(tmp_path):
    """`make print-sources`: the family's board.c for the new boards (as
    Board.c_files), their own folder's headers first, then the family's."""
    src = firmware_source_dir()
    for name in ("nucleo-f446re", "stm32f4-discovery", "stm32f4", "mps2-an386"):
        b = load_board(name)
        out = subprocess.run(["make", "-s", "-C", str(src), "print-sources", f"BOARD={name}",
                              "NAME=x", f"MODULE_DIR={tmp_path}"], capture_output=True,
                             text=True, check=True).stdout
        srcs = re.search(r"^SRCS=(.*)$", out, re.M)[1].split()
        assert [Path(s) for s in srcs if "/boards/" in s] == list(b.c_files)
        incs = re.findall(r"-I(\S+/boards/\S+)", out)
        assert [Path(i) for i in incs] == list(b.include_dirs)
