"""The drive HAL's plan (tpgen/target/drive.py) and the [drive] table (tpgen/model/drive.py):
every register value of firmware/hal_drive.c, computed in integers, and the refusals."""

from __future__ import annotations

import dataclasses
import shutil

import pytest

from tpgen.codegen.manifest import Module, ModuleError
from tpgen.errors import ConfigError, InputError
from tpgen.model.config import load_config
from tpgen.model.drive import DriveConfig, parse_drive
from tpgen.target.boards import load_board
from tpgen.target.drive import drive_plan, dtg_for, dtg_ticks, render_drive_header
from tests.test_observer_sil import SENSORS, _emit

F = 168_000_000


@pytest.fixture(scope="module")
def module(tmp_path_factory):
    out = _emit(tmp_path_factory.mktemp("drv"), SENSORS)[0]
    return Module.from_dir(out, target="dsp")


@pytest.fixture(scope="module")
def board():
    return load_board("stm32f4")


@pytest.mark.parametrize("ticks,dtg", [(0, 0), (84, 84), (127, 127), (128, 0x80),
                                       (129, 0x81), (254, 0xBF), (255, 0xC0), (256, 0xC0),
                                       (257, 0xC1), (504, 0xDF), (505, 0xE0), (1008, 0xFF)])
def test_dtg_is_the_smallest_code_with_at_least_the_dead_time(ticks, dtg):
    """RM0090 17.4.18: DTG[7:5] = 0xx: DTG t_DTS; 10x: (64 + DTG[5:0]) 2 t_DTS; 110:
    (32 + DTG[4:0]) 8 t_DTS; 111: (32 + DTG[4:0]) 16 t_DTS."""
    assert dtg_for(ticks) == dtg
    assert dtg_ticks(dtg) >= ticks
    if dtg not in (0, 0x80, 0xC0, 0xE0):
        assert dtg_ticks(dtg - 1) < ticks


def test_dtg_decodes_the_four_ranges():
    assert [dtg_ticks(d) for d in (0x7F, 0x80, 0xBF, 0xC0, 0xDF, 0xE0, 0xFF)] == \
        [127, 128, 254, 256, 504, 512, 1008]
    with pytest.raises(ValueError):
        dtg_for(1009)


def test_the_walk_through_motors_plan(module, board):
    p = drive_plan(module, board, DriveConfig(pwm_hz=20000, deadtime_ns=500))
    assert (p.arr, p.pwm_hz, p.decimation) == (4200, 20000.0, 2)   # 1e-4 s = 2 periods
    assert (p.dtg, p.deadtime_ticks) == (84, 84)                   # 500 ns at 168 MHz
    assert p.deadtime_comp == 42                                   # t_d / 2 ticks of c
    # the terminal voltage 2c/ARR V_bus: c = u ARR / (2 V_bus), M = ARR 2^16 / (2 V_bus)
    assert p.supply_voltage == 24.0 and p.duty_m == round(4200 * 65536 / 48)
    assert p.duty_shift == module.output.frac_bits + 16 and p.duty_max == 2100
    u = round(6.0 * 2 ** module.output.frac_bits)                  # 6 V
    c = (u * p.duty_m + (1 << (p.duty_shift - 1))) >> p.duty_shift
    assert c == 525                                                # 2 * 525 / 4200 * 24 = 6 V
    assert p.ccer == 0x55 and p.cr2 == 0x20                        # CC1E|CC1NE|CC2E|CC2NE, MMS
    assert p.bdtr == 84 | 1 << 10 | 1 << 11 | 1 << 12              # OSSI OSSR BKE, BKP = 0
    assert (p.encoder_timer, p.encoder_32bit, p.adc_channel) == ("TIM2", True, 4)
    assert p.adc_smpr == 1 << 12 and p.adc_smpr_reg == 0x10        # SMP4 = 15 cycles, SMPR2
    assert (p.adc_mid, p.trip_codes) == (2048, 1843)               # 18 A of +-20 A, 12 bits
    assert (p.iwdg_pr, p.iwdg_rlr) == (0, 39)                      # (39 + 1) 4 / 32 kHz = 5 ms
    assert p.usart == 2


def test_polarities_and_the_sign_magnitude_bridge(module, board):
    low = drive_plan(module, board, DriveConfig(gate_polarity="active-low",
                                                break_polarity="active-high",
                                                encoder_direction=-1))
    assert low.ccer == 0xFF and low.cr2 == 0x20 | 0xF00            # CCxP/CCxNP, OISx = 1
    assert low.bdtr & (1 << 13) and low.encoder_ccer == 2           # BKP, CC1P
    off = drive_plan(module, board, DriveConfig(deadtime_compensation=False))
    assert off.deadtime_comp == 0 and off.dtg == 84
    sm = drive_plan(module, board, DriveConfig(bridge="sign-magnitude"))
    assert sm.ccer == 1 and sm.dtg == 0 and sm.duty_max == sm.arr
    assert sm.duty_m == round(4200 * 65536 / 24) and sm.direction_pin == (1, 5)
    roles = {(g, n) for g, n, *_ in sm.pins}
    assert (1, 5) in roles and (1, 13) not in roles                # DIR, no low gates


def test_the_encoder_index(module, board):
    """encoder_index = true: TIM2's CH3 an input capture of TI3 (CC3S = 01, IC3F =
    0011 as A and B), CC3E on its rising edge (CC3P = CC3NP = 0), PB10 in AF1 with a
    pull-up; off by default (CCMR2 0, no CC3E, PB10 left alone); a board without the
    pin refuses it naming the key."""
    p = drive_plan(module, board, DriveConfig(encoder_index=True, encoder_direction=-1))
    assert (p.encoder_index, p.encoder_ccmr2, p.encoder_ccer) == (True, 0x31, 0x102)
    assert (1, 10, 2, 1, 1) in p.pins
    h = render_drive_header(p, module, board)
    assert "#define DRV_ENC_INDEX       1 " in h and "#define DRV_ENC_CCMR2       0x0031u" in h
    assert "#define DRV_ENC_CCER        0x0102u" in h
    off = drive_plan(module, board, DriveConfig())
    assert (off.encoder_index, off.encoder_ccmr2, off.encoder_ccer) == (False, 0, 0)
    assert not any(r[:2] == (1, 10) for r in off.pins)
    assert "#define DRV_ENC_INDEX       0 " in render_drive_header(off, module, board)
    bare = dataclasses.replace(board, pins={k: v for k, v in board.pins.items()
                                            if k != "encoder_index"})
    assert not drive_plan(module, bare, DriveConfig()).encoder_index
    with pytest.raises(ConfigError, match=r"drive.encoder_index: board stm32f4 has no "
                       r"encoder_index pin"):
        drive_plan(module, bare, DriveConfig(encoder_index=True))
    disc = drive_plan(module, load_board("stm32f4-discovery"), DriveConfig(encoder_index=True))
    assert (disc.encoder_timer, disc.encoder_32bit) == ("TIM3", False)
    assert (1, 0, 2, 2, 1) in disc.pins                            # PB0, AF2
    assert parse_drive({"encoder_index": True}).encoder_index
    with pytest.raises(ConfigError, match="drive.encoder_index: must be true or false"):
        parse_drive({"encoder_index": 1})


@pytest.mark.parametrize("cfg,key", [
    (DriveConfig(pwm_hz=15000), "drive.pwm_hz"),                   # 1e-4 s is 1.5 periods
    (DriveConfig(pwm_hz=1000), "drive.pwm_hz"),                    # ARR 84000 > 16 bits
    (DriveConfig(watchdog_ms=0.25), "drive.watchdog_ms"),          # 0.17 ms at 47 kHz < 2 ticks
    (DriveConfig(current_trip=25.0), "drive.current_trip"),        # beyond +-20 A
    (DriveConfig(supply_voltage=12.0), "drive.supply_voltage"),    # u reaches 24 V
    (DriveConfig(deadtime_ns=7000), "drive.deadtime_ns"),          # 1176 clocks > 1008
])
def test_a_plan_that_cannot_be_met_is_refused_naming_the_key(module, board, cfg, key):
    with pytest.raises(ConfigError, match=key):
        drive_plan(module, board, cfg)


def test_a_board_without_pins_or_a_full_state_module_is_refused(module, board, dsp_dir):
    with pytest.raises(InputError, match="no pin table"):
        drive_plan(module, load_board("mps2-an386"), DriveConfig())
    with pytest.raises(ModuleError, match="full-state"):
        drive_plan(Module.from_dir(dsp_dir), board, DriveConfig())


def test_the_header_prints_the_plan(module, board):
    p = drive_plan(module, board, DriveConfig())
    h = render_drive_header(p, module, board)
    assert "#define DRV_TIM1_ARR        4200u" in h
    assert "#define DRV_DUTY_M          INT64_C(5734400)" in h
    assert "#define DRV_TIM1_BDTR       0x00001C54u" in h
    assert "{ 0u, 4u, 3u, 0u, 0u }" in h                           # PA4 analog


def test_the_dead_time_compensations_band(module, board):
    """The compensation adds t_d / 2 ticks by the current code's sign beyond the band
    and by the command's inside it (tpgen/target/drive.py, hal_write_command): the
    band is the ripple of the period's two dead intervals, I_band = 2 V_bus t_d / L_a,
    in codes of the current's LSB, and the header prints both numbers."""
    q = module.observer.current_quantum
    assert q == 20.0 / 2048
    for ns, band in ((500, 5), (1000, 10), (0, 1)):
        p = drive_plan(module, board, DriveConfig(pwm_hz=20000, deadtime_ns=ns))
        amps = 2 * 24.0 * p.deadtime_ticks / F / 0.5e-3           # La = 0.5 mH
        assert p.deadtime_band_a == pytest.approx(amps, rel=1e-12)
        assert p.deadtime_band == band == max(1, round(amps / q))
        assert p.deadtime_comp == (p.deadtime_ticks + 1) // 2
    h = render_drive_header(drive_plan(module, board, DriveConfig()), module, board)
    assert "#define DRV_DT_COMP         42 " in h and "#define DRV_DT_BAND         5 " in h
    raw = {**module.raw, "model": {**module.raw["model"], "motor": {"J": 5e-5}}}
    with pytest.raises(ConfigError, match="motor.La"):
        drive_plan(dataclasses.replace(module, raw=raw), board, DriveConfig())


@pytest.mark.parametrize("table,key", [
    ({"pwm": 1}, "drive.pwm"), ({"bridge": "half"}, "drive.bridge"),
    ({"pwm_hz": 500}, "drive.pwm_hz"), ({"encoder_direction": 2}, "drive.encoder_direction"),
    ({"adc_sample_cycles": 16}, "drive.adc_sample_cycles"),
    ({"bridge": "sign-magnitude", "deadtime_ns": 100}, "drive.deadtime_ns"),
    ({"watchdog_ms": "5"}, "drive.watchdog_ms"),
    ({"deadtime_compensation": 1}, "drive.deadtime_compensation")])
def test_the_drive_table_is_validated(table, key):
    with pytest.raises(ConfigError, match=key):
        parse_drive(table)


def test_a_config_with_a_drive_table_records_it_and_one_without_keeps_its_hash(tmp_path):
    from tests.conftest import ROOT
    base = (ROOT / "examples" / "my_motor_tuned.toml").read_text()
    (tmp_path / "a.toml").write_text(base)
    (tmp_path / "b.toml").write_text(base + "\n[drive]\npwm_hz = 10000\n")
    a, b = load_config(tmp_path / "a.toml"), load_config(tmp_path / "b.toml")
    assert a.drive is None and "drive" not in a.raw
    assert b.drive.pwm_hz == 10000 and b.raw["drive"]["pwm_hz"] == 10000
    assert a.sha256() != b.sha256()
