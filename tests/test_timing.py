"""Timing feasibility (issue 10, item 4): emit --target dsp, firmware and pil check the
sample time against the board built for (its SysTick clock, the 24-bit reload, the
step's worst-case cycles with the board's flash wait states plus the loop overhead
within 50 % of the tick) before anything is built, and refuse with one line naming
control.sample_time."""

import copy
import dataclasses
import re

import pytest

from tests.conftest import ROOT, toml_of
from tpgen.errors import ConfigError
from tpgen.target import firmware as fw
from tpgen.target.boards import board_names, load_board
from tpgen.target.cycles import cycles_record
from tpgen.target.firmware import (BOARD_SYSCLK_HZ, LOOP_OVERHEAD_CYCLES, SYST_MAX_RELOAD,
                                   TICK_BUDGET, check_timing, step_cycles_on, systick_ticks)

BOARDS = [load_board(n) for n in ("mps2-an386", "stm32f4")]
#: The preset's step (tests/test_wcet.py's hand count): 66 cycles at 0 wait states, 71
#: flash accesses, so 421 cycles at the STM32F4's 5 wait states.
PRESET = cycles_record([66], [71], BOARDS)
#: The integral example's worst case (README): 127 cycles, 852 at 5 wait states.
INTEGRAL = cycles_record([127], [145], BOARDS)


def _raw(ts):
    from tpgen.model.config import PRESETS
    raw = copy.deepcopy(PRESETS["dc-servo"])
    raw["control"]["sample_time"] = ts
    raw["simulation"] = {"duration": max(0.05, 2 * ts)}   # the config's run checks pass
    return raw


def _one_error_line(r, key="control.sample_time"):
    assert r.returncode == 2, r.stderr
    lines = r.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"tpgen: error: {key}: "), r.stderr
    assert r.stdout == ""
    return lines[0]


# -- the numbers ---------------------------------------------------------------------

def test_constants_match_the_firmware_sources():
    """The Python timing model reads the same numbers as the firmware: each board's
    clocks (board.h against board.toml), the 24-bit reload, and main.c's reload rule."""
    for name in board_names():
        b = load_board(name)
        h = (b.folder / "board.h").read_text()
        assert int(re.search(r"#define BOARD_SYSCLK_HZ\s+(\d+)u", h).group(1)) == b.clock_hz
        fallback = int(re.search(r"#define BOARD_FALLBACK_HZ\s+(\d+)u", h).group(1))
        assert fallback == (b.fallback_clock_hz or b.clock_hz)
    assert load_board("mps2-an386").clock_hz == BOARD_SYSCLK_HZ
    core = (ROOT / "firmware" / "cortex_m.h").read_text()
    assert int(re.search(r"#define SYST_MAX_RELOAD\s+(0x[0-9A-Fa-f]+)u", core).group(1),
               16) == SYST_MAX_RELOAD == 2 ** 24 - 1
    main = (ROOT / "firmware" / "main.c").read_text()
    # the reload systick_ticks mirrors: round(clock * period_ns / 1e9), reload = ticks - 1
    assert "(((uint64_t)(hz) * CTRL_SAMPLE_PERIOD_NS) + 500000000u) / 1000000000u" in main
    assert "SYST_RVR = systick_ticks - 1u" in main


def test_boards_check_the_reload_at_their_fallback_clock():
    """The STM32F4 runs at 168 MHz, or at 16 MHz when its clock does not come up: the
    reload must fit at 168 MHz (the longest sample time is 0.0999 s, not 0.671 s) and
    the budget is that of 168 MHz."""
    st = load_board("stm32f4")
    r = check_timing(5e-5, PRESET, board=st)
    assert r["clock_hz"] == 168_000_000 and r["cycles_per_tick"] == 8400
    assert check_timing(0.0998, PRESET, board=st)["reload"] == 16_766_399
    with pytest.raises(ConfigError, match=r"0.1 s is 16800000 cycles of the 168 MHz SysTick "
                       r"clock: its reload 16799999 does not fit 24 bits .* longest sample "
                       r"time is 0.0998643 s"):
        check_timing(0.1, PRESET, board=st)
    assert check_timing(0.1, PRESET)["clock_hz"] == 25_000_000        # fits on the MPS2
    # 1 us: 168 cycles at 168 MHz (84 of budget), 16 at the fallback clock
    with pytest.raises(ConfigError, match="more than the 50% of the tick"):
        check_timing(1e-6, PRESET, board=st)


def test_cycles_per_tick():
    assert systick_ticks(5e-5) == 1250          # the preset
    assert systick_ticks(1e-6) == 25
    assert systick_ticks(1.0) == 25_000_000
    assert systick_ticks((SYST_MAX_RELOAD + 1) / BOARD_SYSCLK_HZ) == SYST_MAX_RELOAD + 1


def test_preset_fits_with_its_worst_case_cycles():
    for board in (None, BOARDS[0]):              # the default is the MPS2-AN386
        r = check_timing(5e-5, PRESET, board=board)
        assert r == {"clock_hz": 25_000_000, "cycles_per_tick": 1250, "reload": 1249,
                     "budget_cycles": 625.0, "needed_cycles": 166, "step_cycles": 66,
                     "wait_states": 0}
    r = check_timing(5e-5, PRESET, board=BOARDS[1])
    assert r == {"clock_hz": 168_000_000, "cycles_per_tick": 8400, "reload": 8399,
                 "budget_cycles": 4200.0, "needed_cycles": 521, "step_cycles": 421,
                 "wait_states": 5}
    assert TICK_BUDGET == 0.5 and LOOP_OVERHEAD_CYCLES == 100
    assert not hasattr(fw, "CYCLES_PER_INSTRUCTION")    # no cycles-per-instruction model


def test_preset_shortest_sample_time_per_board():
    """166 cycles need a 332-cycle tick at 25 MHz (13.28 us), 521 a 1042-cycle tick at
    168 MHz (6.2024 us); the printed bounds (3 digits, rounded up) are 13.3 and 6.21 us."""
    mps2, st = BOARDS
    check_timing(1.33e-5, PRESET, board=mps2)                  # 333 cycles, 166.5 of budget
    with pytest.raises(ConfigError, match=r"330 cycles per tick .* \(165 cycles; .*"
                       r"sample time >= 1.33e-05 s on the mps2-an386$"):
        check_timing(1.32e-5, PRESET, board=mps2)
    check_timing(6.21e-6, PRESET, board=st)                    # 1043 cycles, 521.5
    check_timing(6.2e-6, PRESET, board=st)                     # 1042 cycles, 521: just fits
    with pytest.raises(ConfigError, match=r"1040 cycles per tick at 168 MHz: the step needs "
                       r"421 cycles \(worst case, 5 wait states\) .* = 521 cycles, .*"
                       r"\(520 cycles; .*sample time >= 6.21e-06 s on the stm32f4$"):
        check_timing(6.19e-6, PRESET, board=st)


def test_preset_at_10_us_is_refused_on_the_mps2():
    with pytest.raises(ConfigError) as e:
        check_timing(1e-5, PRESET)
    assert e.value.key == "control.sample_time"
    assert e.value.message == (
        "1e-05 s is 250 cycles per tick at 25 MHz: the step needs 66 cycles (worst case, "
        "0 wait states) + 100 cycles of loop overhead = 166 cycles, more than the 50% of "
        "the tick it may use (125 cycles; the rest is the margin for lower-priority "
        "interrupts, the real HAL's drivers and the ART off/on difference); "
        "sample time >= 1.33e-05 s on the mps2-an386")


def test_the_stm32f4_budget_has_its_wait_states():
    """10 us fits the STM32F4 (521 of 840 cycles) and not the MPS2-AN386 (166 of 125):
    its clock is faster than its wait states are slow. At 5 us the STM32F4 refuses the
    step's 421 cycles at 5 wait states, where its 66 cycles at 0 would fit (166 <= 420)."""
    mps2, st = BOARDS
    assert check_timing(1e-5, PRESET, board=st)["needed_cycles"] == 521
    with pytest.raises(ConfigError, match="250 cycles per tick at 25 MHz"):
        check_timing(1e-5, PRESET, board=mps2)
    with pytest.raises(ConfigError, match=r"840 cycles per tick at 168 MHz: the step needs "
                       r"421 cycles \(worst case, 5 wait states\) \+ 100 cycles of loop "
                       r"overhead = 521 cycles, more than the 50% of the tick it may use "
                       r"\(420 cycles; .*\); sample time >= 6.21e-06 s on the stm32f4$"):
        check_timing(5e-6, PRESET, board=st)
    zero = dataclasses.replace(st, flash_wait_states=0)
    assert check_timing(5e-6, PRESET, board=zero)["needed_cycles"] == 166


def test_a_board_the_record_lacks_gets_the_upper_bound():
    """by_board has the count's boards at their wait states; a board added by copying a
    folder (or whose wait states changed since) gets max + W * flash_accesses, which is
    at least every input's core + W * flash."""
    mps2, st = BOARDS
    rec = cycles_record([66, 60], [60, 71], BOARDS)            # two inputs, worst differ
    assert rec["by_board"]["stm32f4"]["cycles"] == 415         # max(66 + 300, 60 + 355)
    assert step_cycles_on(rec, st) == (415, 5)
    assert step_cycles_on(rec, dataclasses.replace(st, name="stm32f4-copy")) == (421, 5)
    assert step_cycles_on(rec, dataclasses.replace(st, flash_wait_states=4)) == (350, 4)
    assert step_cycles_on(rec, mps2) == step_cycles_on(rec) == (66, 0)
    no_boards = {k: v for k, v in rec.items() if k != "by_board"}
    assert step_cycles_on(no_boards, dataclasses.replace(mps2, name="copy")) == (66, 0)
    copy_ = dataclasses.replace(st, name="stm32f4-copy")
    with pytest.raises(ConfigError, match=r"the step needs 421 cycles \(worst case, 5 wait "
                       r"states\)"):
        check_timing(5e-6, rec, board=copy_)
    with pytest.raises(ValueError, match="cycles_per_step"):
        step_cycles_on({"max": 66}, st)                        # no flash_accesses
    with pytest.raises(ValueError, match="cycles_per_step"):
        check_timing(5e-5, 66)                                 # a count is not a record


def test_reload_over_24_bits_is_refused_with_the_longest_sample_time():
    with pytest.raises(ConfigError) as e:
        check_timing(1.0)
    assert e.value.key == "control.sample_time"
    msg = e.value.message
    assert "25000000 cycles" in msg and "reload 24999999" in msg and "16777215" in msg
    longest = float(re.search(r"longest sample time is ([0-9.e+-]+) s", msg).group(1))
    assert check_timing(longest, PRESET)["reload"] <= SYST_MAX_RELOAD   # the bound holds
    with pytest.raises(ConfigError):
        check_timing(0.6711, PRESET)


@pytest.mark.parametrize("board", ["mps2-an386", "stm32f4"])
@pytest.mark.parametrize("ts, rec", [(1e-6, PRESET), (1e-5, INTEGRAL), (1e-6, INTEGRAL),
                                     (1e-6, None)])
def test_a_tick_too_short_is_refused_with_the_shortest_that_fits(ts, rec, board):
    b = load_board(board)
    with pytest.raises(ConfigError) as e:
        check_timing(ts, rec, board=b)
    msg = e.value.message
    assert f"{systick_ticks(ts, b.clock_hz)} cycles per tick at {b.clock_hz / 1e6:g} MHz" \
        in msg and "50%" in msg and "lower-priority interrupts" in msg
    if rec is not None:
        n = rec["by_board"][board]["cycles"]
        assert f"needs {n} cycles (worst case, {b.flash_wait_states} wait states)" in msg
        assert f"= {n + 100} cycles" in msg
    shortest = float(re.search(rf"sample time >= ([0-9.e+-]+) s on the {board}$", msg).group(1))
    check_timing(shortest, rec, board=b)          # the bound printed holds
    # (step + 100) / 50 % / clock, rounded up to 3 digits: 166, 227 and 100 cycles at
    # 25 MHz; 521, 952 and 100 at 168 MHz
    assert shortest == {("mps2-an386", 66): 1.33e-5, ("mps2-an386", 127): 1.82e-5,
                        ("mps2-an386", None): 8e-6, ("stm32f4", 66): 6.21e-6,
                        ("stm32f4", 127): 1.14e-5, ("stm32f4", None): 1.2e-6}[
        board, rec and rec["max"]]


def test_reload_only_when_the_caller_counts_next():
    check_timing(1e-6, cost=False)                # 25 ticks: the reload fits
    with pytest.raises(ConfigError):
        check_timing(1.0, cost=False)
    assert check_timing(8e-8, cost=False)["cycles_per_tick"] == 2
    with pytest.raises(ConfigError):
        check_timing(4e-8, cost=False)            # 1 cycle: no reload at all


# -- the commands --------------------------------------------------------------------

@pytest.mark.parametrize("ts, words", [(1e-6, ["25 cycles per tick", "12.5 cycles"]),
                                        (1.0, ["reload 24999999", "24 bits"])])
def test_emit_dsp_refuses_before_the_design(cli, tmp_path, ts, words):
    p = tmp_path / "c.toml"
    p.write_text(toml_of(_raw(ts)))
    out = tmp_path / "m"
    line = _one_error_line(cli("emit", p, "--target", "dsp", "-o", out))
    assert all(w in line for w in words), line
    assert not out.exists()


@pytest.fixture(scope="module")
def modules(tmp_path_factory):
    """dsp modules of the preset at other sample times, emitted through the library
    (which does not check the target): what a module from elsewhere may hold."""
    from tpgen.model.config import config_from_dict
    from tpgen.pipeline import design_servo, emit_servo
    root = tmp_path_factory.mktemp("timing")
    out = {}
    for ts in (1e-6, 1e-5, 1.0):
        d = root / f"ts{ts:g}" / "dc_servo"
        emit_servo(design_servo(config_from_dict(_raw(ts))), "dsp", d)
        out[ts] = d
    return out


@pytest.mark.parametrize("command", ["firmware", "pil"])
@pytest.mark.parametrize("ts, words", [
    (1e-6, ["1e-06 s is 25 cycles per tick at 25 MHz", "loop overhead alone"]),
    (1e-5, ["250 cycles per tick", "needs 66 cycles (worst case, 0 wait states)",
            "= 166 cycles", "(125 cycles;", "sample time >= 1.33e-05 s"]),
    (1.0, ["reload 24999999 does not fit 24 bits"]),
])
def test_firmware_and_pil_refuse_before_the_build(cli, modules, tmp_path, command, ts, words):
    d = modules[ts]
    args = ["-o", tmp_path / "fw"] if command == "firmware" else ["--duration", "2"]
    line = _one_error_line(cli(command, d, *args))
    assert all(w in line for w in words), line
    assert "systick_reload_fits_24_bits" not in line
    assert not (tmp_path / "fw").exists() and not (d.parent / "dc_servo_fw").exists()


def test_build_firmware_refuses_before_make(modules, tmp_path, monkeypatch):
    """The library entry point checks too (without a count: reload and loop overhead)."""
    monkeypatch.setattr(fw, "_run_make", lambda *a, **k: pytest.fail("make was run"))
    for ts in (1e-6, 1.0):
        with pytest.raises(ConfigError) as e:
            fw.build_firmware(modules[ts], tmp_path / "b")
        assert e.value.key == "control.sample_time"


def test_preset_firmware_is_accepted_with_its_count(cli, dsp_dir, tmp_path):
    r = cli("firmware", dsp_dir, "-o", tmp_path / "fw", "--json")
    assert r.returncode == 0, r.stderr
    import json
    cyc = json.loads(r.stdout)["cycles_per_step"]
    c = check_timing(5e-5, cyc)
    assert c["needed_cycles"] == 166 <= c["budget_cycles"] == 625.0
    assert check_timing(5e-5, cyc, board=load_board("stm32f4"))["needed_cycles"] == 521
