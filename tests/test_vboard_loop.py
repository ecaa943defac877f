"""The drive image in closed loop on the virtual board (tpgen/target/vboard/drive_loop.py).

The walk-through motor (examples/my_motor_tuned.toml) with [sensors] (a 2000-count
encoder, a 12-bit ADC of ±20 A, the LMI observer) and a [drive] table, built with
``hal="drive"`` for the stm32f4 board: the same .bin ``tpgen flash`` writes, run by
unicorn with TIM1, TIM2, ADC1 and the H-bridge in front of the C plant.

The loop must pass on a clean drive, and each mutation (of the wiring, the [drive]
table or the firmware's source) must make it fail with its reason.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import shutil
import struct

import numpy as np
import pytest

import tpgen.target.firmware as firmware_mod
import tpgen.target.vboard.drive_loop as drive_loop
from tpgen import cli
from tpgen.target.codec import (FW_EXIT_BUSFAULT, FW_EXIT_FALLBACK_CLOCK, FW_EXIT_LATCHED,
                                FW_EXIT_OVERRUN, PIL_S_EXIT)
from tpgen.target.firmware import build_firmware, firmware_source_dir
from tpgen.target.vboard.drive_loop import run_drive
from tests.conftest import ROOT
from tests.test_observer_sil import SENSORS

pytest.importorskip("unicorn")
pytestmark = pytest.mark.xdist_group("vboard_loop")

MOE = 1 << 15


def _emit(tmp, drive: dict):
    text = (ROOT / "examples" / "my_motor_tuned.toml").read_text()
    rows = lambda d: "\n".join(f"{k} = {json.dumps(v)}" for k, v in d.items())  # noqa: E731
    text += f"\n[sensors]\n{rows(SENSORS)}\n\n[drive]\n{rows(drive)}\n"
    tmp.mkdir(parents=True, exist_ok=True)
    (tmp / "m.toml").write_text(text)
    out = tmp / "my_motor"
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        assert cli.main(["emit", str(tmp / "m.toml"), "--target", "dsp", "-o", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def ideal(tmp_path_factory):
    """A bridge without dead time (deadtime_ns = 0 and no switching delay)."""
    return _emit(tmp_path_factory.mktemp("vbl") / "ideal", {"pwm_hz": 20000, "deadtime_ns": 0})


@pytest.fixture(scope="module")
def real(tmp_path_factory):
    return _emit(tmp_path_factory.mktemp("vbl") / "real", {"pwm_hz": 20000,
                                                            "deadtime_ns": 500})


@pytest.fixture(scope="module")
def ideal_image(ideal, tmp_path_factory):
    return build_firmware(ideal, tmp_path_factory.mktemp("vbi") / "fw", board="stm32f4",
                          hal="drive")


@pytest.fixture(scope="module")
def clean(ideal, ideal_image):
    return run_drive(ideal, duration=0.3, image=ideal_image, min_deadtime=0.0)


def test_the_loop_closes_through_the_drive_image(clean):
    """The speed kick of 20 rad/s is regulated away; every u and x̂ word the firmware
    computed from the sensor words it read is the bit-exact models'; the current's zero
    is calibrated; the tick fits its budget."""
    r = clean
    assert r.passed, r.reasons
    assert r.verdict == "converged"
    assert r.check.u_mismatches == 0 and r.check.xhat_mismatches == 0
    assert r.ticks == pytest.approx(10000 * (0.02 + 0.3), abs=50)   # 10 kHz from boot
    assert r.zero_code == r.true_zero_code == 2073              # 0.02 V of front end
    err = r.info["sensors"]["estimation_error"]
    assert err["omega"]["max"] == pytest.approx(20.0, abs=0.1)  # the kick itself
    assert err["omega"]["rms"] < 2.0 and err["theta"]["max"] < 0.01
    assert 100 < r.worst_tick_instructions < r.worst_tick_cycles < r.budget_cycles == 8400
    assert r.frames == [] and r.resets == []


@pytest.fixture(scope="module")
def real_image(real, tmp_path_factory):
    return build_firmware(real, tmp_path_factory.mktemp("vbr") / "fw", board="stm32f4",
                          hal="drive")


@pytest.mark.parametrize("kick", [20.0, 5.0])
def test_the_dead_time_is_compensated_and_the_loop_converges(real, real_image, kick):
    """500 ns of dead time on the real bridge: each leg's dead intervals follow the
    current, a relay of ±t_d/ARR·V_bus beyond the ripple's band (2 V_bus t_d / L_a =
    48 mA, 5 codes) and, at i = 0, a dead zone of t_d / 2 ticks of the command. The
    compensation adds t_d / 2 ticks by the current code's sign beyond the band and by
    the command's inside it: the kick is regulated away, and the motor creeps to its
    target (the tail within 0.82 mrad) and stands still 0.019 mrad (1/160 of a count)
    from it with no current, no cycle and no dither.
    (By the code's sign alone the tail chattered, ±3 codes at 4 kHz, or stuck 1 count
    off; measured with this compensation: 0.3, 1 and 2 s converged 0.019 mrad off,
    1000 ns and 1 s 0.003 mrad. The kick of 5 rad/s was not tuned on.)"""
    r = run_drive(real, duration=0.3, kick=kick, image=real_image)
    assert (r.plan.deadtime_comp, r.plan.deadtime_band) == (42, 5)
    assert r.passed, r.reasons
    assert r.verdict == "converged" and r.check.verdict.dither is None
    assert r.check.u_mismatches == 0 and r.check.xhat_mismatches == 0
    e = r.check.error
    assert np.max(np.abs(e[-len(e) // 5:])) < 1e-3      # the tail: 0.82 / 0.02 mrad at most
    assert abs(e[-1]) < 1e-4 and np.ptp(e[-50:]) < 1e-6  # 0.019 mrad, standing for 5 ms
    assert r.frames == [] and r.resets == []


def test_the_firmware_compensates_the_dead_time_as_the_plan_says(real, real_image,
                                                                  monkeypatch):
    """Every CCR1/CCR2 pair hal_write_command writes is ARR/2 ± (the duty of u, then
    deadtime_comp in the plan's direction: the current code's sign beyond
    ±deadtime_band codes, the command's inside, none at c = 0, then the duty limit),
    over a run that visits the three cases. CCR1 at a call's entry is the previous
    call's (the preload register)."""
    seen = []
    command = drive_loop._Recorder._command

    def spy(self, uc, address, size, user):
        command(self, uc, address, size, user)
        seen.append((self.u[-1], self._word("drv_code"), self.tim1.read(0x34, 4),
                     self.tim1.read(0x38, 4)))
    monkeypatch.setattr(drive_loop._Recorder, "_command", spy)
    p = run_drive(real, duration=0.3, image=real_image).plan

    def limit(c):
        return max(-p.duty_max, min(p.duty_max, c))

    def expected(u, code):
        c = limit((u * p.duty_m + (1 << (p.duty_shift - 1))) >> p.duty_shift)
        i = code - p.adc_mid
        if abs(i) >= p.deadtime_band:
            d, case = (1 if i > 0 else -1), "beyond"
        else:
            d, case = (c > 0) - (c < 0), ("inside" if c else "none")
        return p.arr // 2 + limit(c + d * p.deadtime_comp), case
    cases = {}
    for (u, code, _, _), (_, _, ccr1, ccr2) in zip(seen, seen[1:]):
        want, case = expected(u, code)
        assert (ccr1, ccr2) == (want, p.arr - want), (u, code)
        cases[case] = cases.get(case, 0) + 1
    assert set(cases) == {"beyond", "inside", "none"} and sum(cases.values()) > 3000


def test_a_sign_magnitude_bridge_closes_the_loop(tmp_path):
    """bridge = "sign-magnitude" (PWM on CH1, the direction on PB5, the driver's own
    dead time): the module emits (its manifest's [drive] parses back, no dead time
    recorded) and the loop converges word for word."""
    d = _emit(tmp_path / "sm", {"pwm_hz": 20000, "bridge": "sign-magnitude"})
    r = run_drive(d, duration=0.3, build_dir=tmp_path / "fw")
    assert r.passed, r.reasons
    assert (r.plan.bridge, r.plan.deadtime_ns, r.plan.direction_pin) == ("sign-magnitude",
                                                                         0.0, (1, 5))
    assert r.check.u_mismatches == 0 and r.check.xhat_mismatches == 0


def test_without_the_compensation_the_dead_time_holds_the_motor_off(tmp_path):
    """The same bridge, deadtime_compensation = false: the relay (and at i = 0 the
    dead zone) acts as friction in the voltage, and the motor stops 21 mrad (6.8
    counts) from its target, frozen: "stuck" (a frozen error is not "diverged", however
    small the start's offset, here 0)."""
    d = _emit(tmp_path / "nocomp", {"pwm_hz": 20000, "deadtime_ns": 500,
                                    "deadtime_compensation": False})
    r = run_drive(d, duration=0.3, build_dir=tmp_path / "fw")
    assert r.plan.deadtime_comp == 0 and not r.passed
    assert r.verdict == "stuck"
    e = r.check.error
    assert abs(e[-1]) > 6 * 2 * math.pi / 2000 and np.ptp(e[-len(e) // 5:]) < 1e-9


# ------------------------------------------------------------------ mutations


def test_an_encoder_wired_backwards_fails(ideal, ideal_image):
    r = run_drive(ideal, duration=0.15, image=ideal_image, min_deadtime=0.0, encoder_sign=-1)
    assert not r.passed
    assert any("over-current" in x or "did not converge" in x for x in r.reasons), r.reasons


def test_a_dead_time_of_zero_on_a_real_bridge_shoots_through(ideal, ideal_image):
    r = run_drive(ideal, duration=0.05, image=ideal_image)          # 100 ns switching delay
    assert any("shoot" in x for x in r.reasons), r.reasons


def test_swapped_pwm_polarity_shoots_through(tmp_path):
    d = _emit(tmp_path / "low", {"pwm_hz": 20000, "deadtime_ns": 500,
                                 "gate_polarity": "active-low"})
    r = run_drive(d, duration=0.05, build_dir=tmp_path / "fw")
    assert any("shoot" in x for x in r.reasons), r.reasons


def _mutant(tmp_path, monkeypatch, ideal, old: str, new: str):
    """The drive image built from a copy of firmware/ with hal_drive.c's ``old`` made
    ``new``."""
    fw = tmp_path / "firmware"
    shutil.copytree(firmware_source_dir(), fw, ignore=shutil.ignore_patterns("__pycache__"))
    src = fw / "hal_drive.c"
    text = src.read_text()
    assert text.count(old) == 1, old
    src.write_text(text.replace(old, new))
    monkeypatch.setattr(firmware_mod, "firmware_source_dir", lambda: fw)
    return build_firmware(ideal, tmp_path / "fw", board="stm32f4", hal="drive")


def test_an_uncalibrated_adc_offset_fails(tmp_path, monkeypatch, ideal):
    img = _mutant(tmp_path, monkeypatch, ideal,
                  "drv_zero = (int32_t)((sum + (DRV_CAL_SAMPLES / 2u)) >> DRV_CAL_SHIFT);",
                  "drv_zero = (int32_t)DRV_ADC_MID; (void)sum;")
    r = run_drive(ideal, duration=0.05, image=img, min_deadtime=0.0)
    assert any("ADC offset not calibrated: the firmware's zero is code 2048, the sensor's "
               "2073" in x for x in r.reasons), r.reasons


def test_a_watchdog_not_kicked_resets_the_part(tmp_path, monkeypatch, ideal):
    img = _mutant(tmp_path, monkeypatch, ideal, "    drv_busy = 0u;\n    IWDG->KR = 0xAAAAu;",
                  "    drv_busy = 0u;")
    r = run_drive(ideal, duration=0.05, image=img, min_deadtime=0.0)
    assert r.resets == ["IWDGRST"]
    assert any("the watchdog was not kicked" in x for x in r.reasons), r.reasons
    exits = [int.from_bytes(p[:4], "little") for k, p in r.frames if k == PIL_S_EXIT]
    assert exits == [FW_EXIT_LATCHED]                        # and stays off after it


def test_the_ticks_worst_case_cycles_follow_its_instructions(tmp_path, monkeypatch, ideal,
                                                             clean):
    """Ten cpu_nop4() more in every tick: 40 NOPs of 16 bits, each one cycle and one flash
    fetch of 5 wait states (tpgen.target.cycles), so the worst tick's bound grows by
    40 x 6 cycles, less the address-dependency stall (1) of the load after them that
    now follows a NOP, and its instructions and flash accesses by 40; the ADC
    interrupt's is unchanged. (Traced: every tick from power-on to 50 ms after the kick.)"""
    img = _mutant(tmp_path, monkeypatch, ideal, "    control_tick();\n",
                  "    control_tick();\n" + "    cpu_nop4();\n" * 10)
    r = run_drive(ideal, duration=0.3, image=img, min_deadtime=0.0)
    t0, t1 = clean.tick_bound, r.tick_bound
    assert t1.wait_states == 5 and t1.activations == t0.activations > 600
    assert (t1.instructions - t0.instructions, t1.cycles - t0.cycles) == (40, 239)
    assert t1.flash_accesses - t0.flash_accesses == 40
    assert r.adc_bound == clean.adc_bound
    assert r.worst_tick_cycles == t1.cycles + 2 * r.adc_bound.cycles


def test_a_tick_overrunning_its_period_stops_the_drive(tmp_path, monkeypatch, ideal):
    img = _mutant(tmp_path, monkeypatch, ideal, "    control_tick();\n",
                  "    { volatile uint32_t k; for (k = 0u; k < 20000u; k++) { } }\n"
                  "    control_tick();\n")
    r = run_drive(ideal, duration=0.05, image=img, min_deadtime=0.0)
    exits = [int.from_bytes(p[:4], "little") for k, p in r.frames if k == PIL_S_EXIT]
    # the trip parks the core, the watchdog resets it, and the drive stays off (latched)
    assert exits == [FW_EXIT_OVERRUN, FW_EXIT_LATCHED] and r.resets == ["IWDGRST"]
    assert any("control tick overrun" in x for x in r.reasons), r.reasons
    assert any("a fault record at boot: control tick overrun" in x for x in r.reasons)
    # the ADC interrupt that tripped parked the core in fw_exit(): not a tick to bound
    assert r.adc_bound.stopped == 1 and r.tick_bound.stopped == 0


def test_a_fault_in_the_tick_leaves_the_bridge_safe_and_a_record(tmp_path, monkeypatch, ideal):
    img = _mutant(tmp_path, monkeypatch, ideal, "    control_tick();\n",
                  "    control_tick();\n    if (fw_tick_count == 300u) {\n"
                  "        (void)*(volatile uint32_t *)0x30000000u;\n    }\n")
    r = run_drive(ideal, duration=0.05, image=img, min_deadtime=0.0)
    exits = [int.from_bytes(p[:4], "little") for k, p in r.frames if k == PIL_S_EXIT]
    assert exits == [FW_EXIT_BUSFAULT, FW_EXIT_LATCHED], r.reasons
    rec = r.extra["boot_fault"]
    assert rec["reason"] == FW_EXIT_BUSFAULT and rec["bfar"] == 0x30000000
    assert rec["cfsr"] & (1 << 15)                           # BFARVALID
    assert rec["ticks"] == 300
    # fw_exit ran with the outputs already off (fault_entry's safe state came first)
    (t, status, bdtr), latched = r.extra["exits"][0], r.extra["exits"][1]
    assert status == FW_EXIT_BUSFAULT and bdtr & MOE == 0
    assert latched[1] == FW_EXIT_LATCHED
    assert r.ticks == 300


def test_the_drive_refuses_the_fallback_clock(ideal, ideal_image):
    r = run_drive(ideal, duration=0.4, image=ideal_image, min_deadtime=0.0, hse_hz=None)
    exits = [int.from_bytes(p[:4], "little") for k, p in r.frames if k == PIL_S_EXIT]
    assert exits == [FW_EXIT_FALLBACK_CLOCK]
    assert r.ticks == 0 and r.extra["tim1_bdtr"] & MOE == 0


def test_the_preset_lmi_design_converges_on_a_real_bridge(preset_lmi, tmp_path):
    """The published servo's LMI design (examples/dc_servo_lmi.toml, 20 kHz sample time:
    one PWM period per tick) with the LMI observer and 500 ns of dead time: the kick of
    2 rad/s is regulated away, word for word as the bit-exact models compute."""
    r = run_drive(preset_lmi, duration=0.5, kick=2.0, build_dir=tmp_path / "fw")
    assert r.passed, r.reasons
    assert r.plan.decimation == 1 and r.plan.deadtime_ns == 500.0
    assert r.check.u_mismatches == 0 and r.check.xhat_mismatches == 0
    assert r.worst_tick_instructions < r.budget_cycles == 4200
    # worst case (5 wait states, ART off), the first tick's two steps: 60 % of the period
    assert r.budget_cycles < r.worst_tick_cycles < r.period_cycles == 8400


def test_tpgen_vboard_prints_the_run(real, ideal, tmp_path, capsys):
    status = cli.main(["vboard", str(real), "--duration", "0.1", "--json", "-o",
                       str(tmp_path / "fw")])
    d = json.loads(capsys.readouterr().out)
    assert status == (0 if d["pass"] else 1) and d["pass"] == (d["reasons"] == [])
    assert d["image"]["flash_bytes"] > 4000 and d["plan"]["decimation"] == 2
    assert d["zero_code"] == d["true_zero_code"] == 2073
    assert d["u_mismatches"] == 0 and d["xhat_mismatches"] == 0
    assert d["ticks"] == pytest.approx(10000 * 0.12, abs=50) and d["verdict"] is not None
    # the ideal module has no dead time: on the real power stage (100 ns) it shoots through
    assert cli.main(["vboard", str(ideal), "--duration", "0.02", "-o",
                     str(tmp_path / "fw2")]) == 1
    assert "shoot-through: leg A" in capsys.readouterr().out
    assert cli.main(["vboard", str(ideal), "--kick", "nan"]) == 2


@pytest.fixture(scope="module")
def preset_lmi(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("vbp")
    text = (ROOT / "examples" / "dc_servo_lmi.toml").read_text() + (
        "\n[sensors]\nobserver_decay_rate = 1000.0\nencoder_cpr = 2000\nadc_bits = 12\n"
        "\n[drive]\npwm_hz = 20000\ndeadtime_ns = 500\n")
    (tmp / "p.toml").write_text(text)
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        assert cli.main(["emit", str(tmp / "p.toml"), "--target", "dsp", "-o",
                         str(tmp / "mod")]) == 0
    return tmp / "mod"


@pytest.mark.parametrize("board,timer,arr", [("stm32f4-discovery", "TIM3", 4200),
                                             ("nucleo-f446re", "TIM2", 4500)])
def test_the_other_boards_close_the_loop(preset_lmi, tmp_path, board, timer, arr):
    """The Discovery's pin table puts the bridge on port E and the encoder on TIM3 (16
    bits, extended in software); the Nucleo-F446RE runs at 180 MHz (ARR 4500)."""
    r = run_drive(preset_lmi, board=board, duration=0.3, kick=2.0, build_dir=tmp_path / "fw")
    assert r.passed, r.reasons
    assert (r.plan.encoder_timer, r.plan.arr) == (timer, arr)
    assert r.check.u_mismatches == 0 and r.check.xhat_mismatches == 0
