"""Worst-case cycles and stack of <name>_step on the Cortex-M4 (issue 14): the cycle
table, a hand count of the preset's listing, branch-free inputs, -fstack-usage."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from tests.conftest import run_cli
from tests.test_target_cost import requires_arm, requires_unicorn, triv_dir  # noqa: F401
from tpgen.target import cycles as cy
from tpgen.target import target_cost as tc
from tpgen.target.boards import load_board
from tpgen.target.cycles import TraceInsn, step_cycles, timing_row

# =====================================================================================
# HAND COUNT of dc_servo_step (the default preset, `tpgen emit --target dsp`), as
# `arm-none-eabi-objdump -d` lists it after `arm-none-eabi-gcc -mcpu=cortex-m4 -mthumb
# -mfloat-abi=soft -O2`. UPDATE THIS TABLE when the controller template changes the
# listing (test_hand_table_is_the_preset_listing says so, and shows the new listing).
#
# Per instruction: (mnemonic, operands, core cycles, flash accesses), charged by hand
# from the Cortex-M4 TRM (ARM DDI 0439) Table 3-1 / 3-2 and section 3.3.2, with the
# model's rules (tpgen/target/cycles.py): P = 3; LDR 2 (+1 from [pc]); LDRD 1 + N = 3;
# STR 2; PUSH 1 + N; POP with PC 1 + N + P; IT 1. Flash accesses: 1 fetch word for a
# 16-bit and 2 for a 32-bit instruction, + 1 per data word read from flash (literal
# pool, the static const block), + 1 + 3 for the refill of the return. x, the state
# and the stack are in RAM (no flash access).
# No load here uses a register the instruction just before it wrote (no +1 stall:
# r6 is loaded six instructions before the first LDRD).
HAND_COUNT = (
    ("push", "{r4, r5, r6, r7, lr}", 6, 1),       # 1 + N, N = 5
    ("ldr", "r3, [r1, #4]", 2, 1),                # x[1] from RAM
    ("ldr", "r6, [pc, #108]", 3, 1 + 1),          # 2 + 1 literal; literal in flash
    ("ssat", "ip, #31, r3", 1, 2),
    ("ldr", "r3, [r1, #0]", 2, 1),
    ("ssat", "lr, #31, r3", 1, 2),
    ("mov", "r4, r0", 1, 1),
    ("eor.w", "r2, ip, ip, asr #31", 1, 2),
    ("ldrd", "r3, r0, [r6]", 3, 2 + 2),           # 2 words of the const block
    ("smmla", "r2, r2, r3, r0", 1, 2),
    ("clz", "r0, r2", 1, 2),
    ("lsls", "r2, r0", 1, 1),
    ("lsrs", "r3, r2, #28", 1, 1),
    ("rsb", "r3, r3, r0, lsl #3", 1, 2),
    ("ldr", "r5, [pc, #76]", 3, 1 + 1),           # -u_max from the literal pool
    ("ldr.w", "r3, [r6, r3, lsl #2]", 2, 2 + 1),  # the weight row (r3: 2 insns back)
    ("ldr", "r1, [r1, #8]", 2, 1),
    ("ssat", "r1, #31, r1", 1, 2),
    ("lsls", "r2, r2, #3", 1, 1),
    ("smlawb", "r2, r2, r3, r3", 1, 2),
    ("ldrd", "r3, r0, [r6, #8]", 3, 2 + 2),
    ("smmlar", "r7, r2, r3, r0", 1, 2),
    ("ldrd", "r0, r3, [r6, #16]", 3, 2 + 2),
    ("smmlar", "r2, r2, r0, r3", 1, 2),
    ("ldr", "r6, [r6, #24]", 2, 1 + 1),
    ("smull", "r0, r3, r6, lr", 1, 2),
    ("smlal", "r0, r3, r7, ip", 1, 2),
    ("smlal", "r0, r3, r2, r1", 1, 2),
    ("add.w", "r0, r3, r0, lsr #31", 1, 2),
    ("cmp", "r0, r5", 1, 1),
    ("it", "lt", 1, 1),
    ("movlt", "r0, r5", 1, 1),
    ("cmp.w", "r0, #1441792", 1, 2),
    ("it", "ge", 1, 1),
    ("movge.w", "r0, #1441792", 1, 2),
    ("str", "r0, [r4, #0]", 2, 1),                # the state, RAM
    ("pop", "{r4, r5, r6, r7, pc}", 9, 1 + 4),    # 1 + N + P; refill: target + 3
)
HAND_CORE = sum(c for _, _, c, _ in HAND_COUNT)        # cycles at 0 wait states
HAND_FLASH = sum(f for _, _, _, f in HAND_COUNT)       # accesses each wait state stretches
# =====================================================================================


# -- the cycle table -----------------------------------------------------------------

@pytest.mark.parametrize("mnemonic, trm, kind", [
    ("adds", "1; 1 + P to PC", "alu"),
    ("mul", "1", "alu"),
    ("smull", "1", "alu"),
    ("umlal", "1", "alu"),
    ("smmlar", "1", "alu"),
    ("sdiv", "2 to 12", "div"),
    ("ssat", "1", "alu"),
    ("clz", "1", "alu"),
    ("ldr.w", "2; 2 + P to PC", "load"),
    ("ldrd", "1 + N", "load2"),
    ("str", "2", "store"),
    ("pop", "1 + N; 1 + N + P with PC", "ldm"),
    ("push", "1 + N", "stm"),
    ("bne.n", "1 + P (conditional: 1 not taken)", "branch"),
    ("ite", "1 (0 when folded)", "it"),
])
def test_table_rows(mnemonic, trm, kind):
    row, _, _ = timing_row(mnemonic)
    assert (row.trm, row.kind) == (trm, kind)
    assert "TRM" in row.ref


def test_suffixes_pick_the_right_row():
    assert timing_row("bls")[0].kind == "branch" and timing_row("bls")[2] == "ls"
    assert timing_row("blt.n")[0].kind == "branch"
    assert timing_row("bl")[1] == "bl" and timing_row("blx")[1] == "blx"
    assert timing_row("mls")[1] == "mls" and timing_row("muls")[1] == "mul"
    assert timing_row("ldrhi")[1:] == ("ldr", "hi")
    assert timing_row("ldrsb.w")[1] == "ldrsb"
    assert timing_row("movt")[1] == "movt" and timing_row("movge.w")[1:] == ("mov", "ge")
    with pytest.raises(cy.UntimedInstruction, match="wfi"):
        timing_row("wfi")
    with pytest.raises(cy.UntimedInstruction):
        timing_row("vadd.f32")


def _t(*rows):
    """A trace of (mnemonic, operands) at consecutive addresses (32-bit if .w)."""
    out, a = [], 0x1000
    for mn, ops, *size in rows:
        n = size[0] if size else (4 if mn.endswith(".w") else 2)
        out.append(TraceInsn(a, n, mn, ops))
        a += n
    return out


def test_charges_of_small_traces():
    one = step_cycles(_t(("ldr", "r0, [r1, #4]")))
    assert (one.core, one.flash_accesses) == (2, 1)
    lit = step_cycles(_t(("ldr", "r0, [pc, #8]")))                 # + fetch contention
    assert lit.core == 3
    dep = step_cycles(_t(("adds", "r1, #4"), ("ldr", "r0, [r1]")))  # address dependency
    assert [c.cycles for c in dep.insns] == [1, 3]
    nodep = step_cycles(_t(("adds", "r2, #4"), ("ldr", "r0, [r1]")))
    assert [c.cycles for c in nodep.insns] == [1, 2]
    assert step_cycles(_t(("sdiv", "r0, r1, r2", 4))).core == cy.DIV_MAX == 12
    assert step_cycles(_t(("push", "{r4, r5, r6, r7, lr}"))).core == 6
    pop = step_cycles(_t(("pop", "{r4, pc}")))                     # 1 + N + P
    assert (pop.core, pop.flash_accesses) == (1 + 2 + cy.P_MAX, 1 + 1 + cy.PREFETCH_WORDS)
    assert step_cycles(_t(("bx", "lr"))).core == 1 + cy.P_MAX
    # a conditional branch not taken: 1 cycle, its speculative target fetch is charged
    nt = step_cycles(_t(("bne.n", "1008"), ("nop", "")))
    assert [(c.cycles, c.flash_accesses) for c in nt.insns] == [(1, 2), (1, 1)]
    taken = step_cycles([TraceInsn(0x1000, 2, "bne.n", "1008"), TraceInsn(0x1008, 2, "nop")])
    assert taken.insns[0].cycles == 1 + cy.P_MAX and taken.insns[0].refill
    assert step_cycles(_t(("ldrd", "r0, r1, [r2]", 4), ("str", "r0, [r3]"))).core == 3 + 2
    assert step_cycles(_t(("it", "ge"), ("movge", "r0, r1"))).core == 2   # never folded
    # data words read from the flash range are flash accesses, RAM reads are not
    reads = TraceInsn(0x1000, 4, "ldrd", "r0, r1, [r2]",
                      ((0x1100, 4), (0x1104, 4)))
    assert step_cycles([reads], flash=(0x1000, 0x2000)).flash_accesses == 2 + 2
    assert step_cycles([reads], flash=(0x2000, 0x3000)).flash_accesses == 2
    s = step_cycles(_t(("ldr", "r0, [pc, #8]"), ("bx", "lr")))
    assert s.at(0) == s.core and s.at(5) == s.core + 5 * s.flash_accesses
    assert cy.worst_case_cycles(_t(("bx", "lr")), 2) == 4 + 2 * (1 + 1 + cy.PREFETCH_WORDS)
    with pytest.raises(ValueError, match="wait_states"):
        s.at(-1)


@requires_arm
@requires_unicorn
def test_emulated_loop_with_branches_and_it(triv_dir):                # noqa: F811
    """The trace of the emulator, charged: triv_step's loop (bgt taken n - 1 times), its
    IT block and its return, against a count by hand."""
    n = 3
    r = tc.count_step_instructions(triv_dir, [[n, 0]])
    # ldr 2, movs 1; per pass adds 1, subs 1, bgt 4 taken / 1 not; cmp 1, it 1,
    # movgt 1, bx lr 1 + P
    core = 2 + 1 + n * 2 + (n - 1) * (1 + cy.P_MAX) + 1 + 1 + 1 + 1 + (1 + cy.P_MAX)
    insns = 2 + 3 * n + 4                                 # all 16-bit: 1 fetch word each
    refills = (n - 1) + 1
    flash = insns + refills * (1 + cy.PREFETCH_WORDS) + n  # + speculative bgt targets
    assert r["counts"] == [insns]
    assert r["cycles"] == [core]
    assert r["flash_accesses"] == [flash]
    assert r["stack_usage_bytes"] == 0 and r["stack_bytes"] == 0    # naked, no frame


# -- the preset through the CLI: emit, firmware, the manifest --------------------------

@pytest.fixture(scope="module")
def preset_fw(tmp_path_factory):
    d = tmp_path_factory.mktemp("wcet") / "dc_servo"
    r = run_cli("emit", "--unsafe-unstable-plant", "--target", "dsp", "-o", d)
    assert r.returncode == 0, r.stderr
    r = run_cli("firmware", d, "-o", d.parent / "fw")
    assert r.returncode == 0, r.stderr
    return d, r.stdout, json.loads((d / "manifest.json").read_text())["cortex_m4"]


def _clean(ops: str) -> str:
    return " ".join(ops.split("@")[0].split())


@requires_arm
def test_hand_table_is_the_preset_listing(preset_fw, tmp_path):
    d, _, _ = preset_fw
    img = tc.build_cost_image(d, tmp_path)
    lo = img.address("dc_servo_step")
    hi = lo + img.symbols["dc_servo_step"][1]
    listing = [(mn, _clean(ops)) for a, (_, mn, ops) in sorted(tc.disassembly(img.elf).items())
               if lo <= a < hi and not mn.startswith(".")]
    while listing and listing[-1][0] == "nop":      # alignment padding after the return
        listing.pop()
    want = [(mn, ops) for mn, ops, _, _ in HAND_COUNT]
    assert listing == want, ("the preset's step changed: update HAND_COUNT in "
                             "tests/test_wcet.py to\n" + "\n".join(map(str, listing)))


@requires_arm
@requires_unicorn
def test_preset_cycles_in_the_manifest_equal_the_hand_count(preset_fw):
    _, out, rec = preset_fw
    assert rec["instructions_per_step"]["max"] == len(HAND_COUNT)
    c = rec["cycles_per_step"]
    assert c["min"] == c["max"] == HAND_CORE
    assert c["flash_accesses"] == HAND_FLASH and c["wait_states"] == 0
    for name, want_ws in (("mps2-an386", 0), ("stm32f4", 5)):
        b = load_board(name)
        assert b.flash_wait_states == want_ws
        got = c["by_board"][name]
        cycles = HAND_CORE + want_ws * HAND_FLASH
        assert got == {"wait_states": want_ws, "cycles": cycles, "clock_hz": b.clock_hz,
                       "microseconds": round(cycles / b.clock_hz * 1e6, 4)}
    line = next(ln for ln in out.splitlines() if "worst case" in ln)
    assert f"{HAND_CORE} cycles (0 wait states) = {HAND_CORE / 25:.2f} us at 25 MHz on " \
           "mps2-an386" in line
    assert f"{HAND_CORE + 5 * HAND_FLASH} cycles (5 wait states) = " \
           f"{(HAND_CORE + 5 * HAND_FLASH) / 168:.2f} us at 168 MHz on stm32f4" in line
    assert re.search(r"stack 20 B \(-fstack-usage, static\)$", line)


@requires_arm
@requires_unicorn
def test_preset_stack_static_and_painted_agree(preset_fw):
    """gcc's -fstack-usage figure is static (exact) and the painted stack of every input
    does not exceed it: here they agree (5 registers pushed, no callees)."""
    _, _, rec = preset_fw
    assert rec["stack_usage_qualifier"] == "static"
    assert rec["stack_usage_callees"] == [] and rec["stack_usage_unbounded"] == []
    assert rec["stack_bytes"] <= rec["stack_usage_bytes"]
    assert rec["stack_bytes"] == rec["stack_usage_bytes"] == 20
    assert HAND_COUNT[0] == ("push", "{r4, r5, r6, r7, lr}", 6, 1)       # 5 * 4 bytes


@requires_arm
@requires_unicorn
def test_branch_free_every_input_class_same_count(preset_fw):
    """The step is branch-free: the trajectories, the random words and the extreme words
    each take the same instructions and the same worst-case cycles."""
    from tpgen.codegen.manifest import Module
    from tpgen.target.pil_loop import _representative_inputs
    d, _, _ = preset_fw
    m = Module.from_dir(d, target="dsp")
    W = _representative_inputs(m)
    n_ext, n_rand = 5 ** 3, 200
    classes = {"trajectory": W[:-(n_ext + n_rand)], "random": W[-(n_ext + n_rand):-n_ext],
               "extreme": W[-n_ext:]}
    assert all(len(v) for v in classes.values())
    ext = np.array([-2 ** 31, -2 ** 30, 0, 2 ** 30 - 1, 2 ** 31 - 1])
    assert np.isin(classes["extreme"], ext).all()
    for name, rows in classes.items():
        r = tc.count_step_instructions(d, rows.tolist())
        assert set(r["counts"]) == {len(HAND_COUNT)}, name
        assert set(r["cycles"]) == {HAND_CORE}, name
        assert set(r["flash_accesses"]) == {HAND_FLASH}, name


@requires_arm
@requires_unicorn
def test_stack_of_a_step_with_a_callee(tmp_path):
    """The integral module's step calls <name>_law (not inlined): -fstack-usage's figure
    is the deepest call path (the step's frame + the law's), static, and the painted
    stack does not exceed it (here: equal)."""
    from tests.conftest import ROOT
    d = tmp_path / "m"
    r = run_cli("emit", "--unsafe-unstable-plant", "--target", "dsp", ROOT / "examples" / "dc_servo_integral.toml",
                "-o", d)
    assert r.returncode == 0, r.stderr
    img = tc.build_cost_image(d, tmp_path / "cost")
    name = img.spec.name
    su = tc.stack_usage(img, f"{name}_step")
    own = tc.stack_usage(img, f"{name}_law")
    assert su.qualifier == "static" and su.callees == (f"{name}_law",) and not su.unbounded
    assert su.bytes > own.bytes > 0
    x = [[0, 0, 0], [1 << 20, -(1 << 18), 1 << 16], [-(2 ** 31), 2 ** 31 - 1, 0]]
    res = tc.count_step_instructions(d, x, references=[[0], [1 << 22], [2 ** 31 - 1]],
                                     carry_state=True)
    assert res["stack_usage_bytes"] == su.bytes
    assert 0 < res["stack_bytes"] <= su.bytes
    assert res["stack_bytes"] == su.bytes
    # a helper without a figure (libgcc's) is named, not counted
    bump = tc.stack_usage(img, f"{name}_bumpless")
    assert "__aeabi_ldivmod" in bump.unbounded
