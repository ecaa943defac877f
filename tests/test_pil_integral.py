"""Processor-in-the-loop of a module with integral action (examples/dc_servo_integral.toml):
the reference word in every STEP frame, NR in the HELLO, the firmware's reference input,
the instruction count of <name>_step(st, x, r), and the loop against the bit-exact
sequence model with the integrator carried."""

from __future__ import annotations

import json
import re
import shutil
import struct
import subprocess

import numpy as np
import pytest

from tpgen import cli as tpgen_cli
from tpgen.codegen import bitexact
from tpgen.codegen.manifest import Module
from tpgen.target import pil_loop
from tpgen.target.codec import encode_step, max_window
from tpgen.target.firmware import (build_firmware, check_no_float, firmware_source_dir,
                                   missing_tools, render_glue_header)
from tpgen.target.protocol import PilError, PilProtocol
from tpgen.verify.sil import run_sil
from tests.conftest import ROOT, qemu_pids, run_cli
from tests.test_pil import FakeFirmware

EXAMPLE = ROOT / "examples" / "dc_servo_integral.toml"

_missing = missing_tools("make", "arm-none-eabi-gcc", "arm-none-eabi-objcopy",
                         "arm-none-eabi-size", "arm-none-eabi-nm")
requires_arm = pytest.mark.skipif(
    bool(_missing), reason=f"ARM toolchain missing: {', '.join(_missing)} not on PATH")
try:
    import unicorn  # noqa: F401
    _has_unicorn = True
except ImportError:
    _has_unicorn = False
requires_target = pytest.mark.skipif(
    bool(_missing) or bool(missing_tools("qemu-system-arm")) or not _has_unicorn,
    reason="ARM toolchain, qemu-system-arm or unicorn missing")

STRICT = ("-Wall", "-Wextra", "-Wconversion", "-Wsign-conversion", "-Werror")


@pytest.fixture(scope="module")
def imod(tmp_path_factory):
    """examples/dc_servo_integral.toml emitted (dsp): theta Q2.29, NR = 1."""
    d = tmp_path_factory.mktemp("pil_int") / "dc_servo_i"
    r = run_cli("emit", EXAMPLE, "--target", "dsp", "-o", d)
    assert r.returncode == 0, r.stderr
    return d


# ------------------------------------------------------------ no toolchain


def test_the_glue_of_an_integral_module_passes_the_reference(imod, dsp_dir):
    m = Module.from_dir(imod)
    refs = m.references
    assert [(s.name, s.frac_bits) for s in refs] == [("theta_ref", 29)]
    text = render_glue_header(m)
    assert "#define CTRL_NR DC_SERVO_I_NR\n" in text
    assert "#define CTRL_R0_FRAC_BITS 29 /* theta_ref [rad]" in text
    assert "#define CTRL_STEP_CALL(st, x, r) dc_servo_i_step((st), (x), (r))   /* MISRA" in text
    assert "#if CTRL_NR != 1\n#error " in text
    # a regulation module's glue takes ctrl.h's defaults (NR 0, a call without r)
    reg = render_glue_header(Module.from_dir(dsp_dir))
    assert Module.from_dir(dsp_dir).references == ()
    assert "CTRL_NR" not in reg and "CTRL_STEP_CALL" not in reg
    ctrl = (firmware_source_dir() / "ctrl.h").read_text()
    assert "#define CTRL_STEP_CALL(st, x, r) CTRL_STEP((st), (x))" in ctrl


def test_a_step_frame_carries_x_then_r():
    fr = encode_step(5, [1, -2, 3], [0x06666666])
    assert fr[:4] == bytes([0xA5, 0x01, 5, 16]) and len(fr) == 22
    assert struct.unpack("<4i", fr[4:20]) == (1, -2, 3, 0x06666666)
    assert encode_step(5, [1, -2, 3], ()) == encode_step(5, [1, -2, 3])   # regulation
    assert (max_window(3), max_window(3, 1)) == (14, 11)   # 256 // 18, 256 // 22


def test_the_protocol_sends_r_and_checks_nr():
    fw = FakeFirmware(nr=1)                 # rejects a STEP whose LEN is not 4 * (3 + 1)
    p = PilProtocol(fw, timeout=0.05)
    assert p.hello(1.0, nx=3, name="pilmod", nr=1).nr == 1
    ref = FakeFirmware().model
    assert p.step([10, 20, 30], [7]) == ref.step([10, 20, 30])
    xs = [[i, 2 * i, -i] for i in range(30)]
    assert p.run(xs, [[i] for i in range(30)], window=11) == [ref.step(x) for x in xs]
    assert fw.max_in_flight == 11 and fw.rejected == 0
    with pytest.raises(ValueError, match="expected 1 reference values, got 0"):
        p.step([1, 2, 3])
    with pytest.raises(ValueError, match=r"window must be in 1\.\.11 for NX=3, NR=1"):
        p.run(xs, [[0]] * 30, window=12)
    with pytest.raises(ValueError, match="30 state vectors but 2 references"):
        p.run(xs, [[0], [0]])
    assert p.in_sync and p.stop(1.0) == (31, 0, 0)
    with pytest.raises(PilError, match=r"^firmware expects NR=0 reference words per STEP, "
                                       r"the module takes 1 \(integral action\)$"):
        PilProtocol(FakeFirmware()).hello(1.0, nx=3, nr=1)


# ---------------------------------------------------------------- toolchain


@requires_arm
@pytest.mark.parametrize("hal", ["pil", "skeleton"])
def test_integral_firmware_builds_strict_without_float(imod, dsp_dir, hal, tmp_path):
    img = build_firmware(imod, tmp_path / "fw", hal=hal, extra_cflags=STRICT)
    assert (img.name, img.nx, img.nr) == ("dc_servo_i", 3, 1)
    assert check_no_float(img.elf) == [] and img.float_symbols == ()
    syms = subprocess.run(["arm-none-eabi-nm", str(img.elf)], capture_output=True,
                          text=True, check=True).stdout.split()
    assert {"hal_read_reference", "ctrl_r", "dc_servo_i_step"} <= set(syms)
    # the regulation image: r is never read, so hal_read_reference is not linked
    reg = build_firmware(dsp_dir, tmp_path / "reg", hal=hal, extra_cflags=STRICT)
    assert reg.nr == 0 and check_no_float(reg.elf) == []
    syms = subprocess.run(["arm-none-eabi-nm", str(reg.elf)], capture_output=True,
                          text=True, check=True).stdout.split()
    assert "hal_read_reference" not in syms and "ctrl_r" not in syms
    assert img.flash_bytes > reg.flash_bytes
    # what changed for the reference is also -Wpedantic clean (startup.c's vector table
    # uses a GNU range initialiser and is left out)
    src = firmware_source_dir()
    for glue in (img.build_dir, reg.build_dir):
        subprocess.run(["arm-none-eabi-gcc", "-mcpu=cortex-m4", "-mthumb", "-std=c99",
                        "-fsyntax-only", *STRICT, "-Wpedantic", "-I", str(glue),
                        "-I", str(imod), "-I", str(dsp_dir), "-I", str(src / "boards" / "mps2-an386"), "-I", str(src),
                        str(src / "main.c"), str(src / f"hal_{'pil_uart' if hal == 'pil' else hal}.c")],
                       check=True, capture_output=True)


@requires_arm
@pytest.mark.skipif(not _has_unicorn, reason="unicorn not installed")
def test_the_integral_step_is_counted_against_the_sequence_model(imod):
    """``<name>_step(st, x, r)`` on the emulated Cortex-M4: the integrator carried from
    step to step (a run) or reset before every input; both equal the bit-exact model."""
    from tpgen.target.target_cost import count_step_instructions
    plan = Module.from_dir(imod).plan
    rng = np.random.default_rng(1)
    X = rng.integers(-2 ** 22, 2 ** 22, (40, 3))
    R = rng.integers(-2 ** 22, 2 ** 22, (40, 1))
    X[30:] *= 64                                      # the last ten saturate u
    seq = count_step_instructions(imod, X.tolist(), references=R.tolist(), carry_state=True)
    U, Z = bitexact.run(plan, X, R[:, 0])
    assert seq["outputs"] == U.tolist()
    sat = np.abs(U) == plan.output.sat_q
    assert not sat[:30].any() and sat[30:].sum() >= 5
    assert len(set(Z[:31].tolist())) == 31            # z moves while u is not saturated
    assert min(seq["counts"]) < max(seq["counts"])    # the integrator update is skipped
    one = count_step_instructions(imod, X.tolist(), references=R.tolist())
    assert one["outputs"] == [int(bitexact.run(plan, X[k:k + 1], R[k])[0][0])
                              for k in range(40)]
    assert one["outputs"] != seq["outputs"]           # z = 0 each time vs z carried
    assert seq["state_bytes"] == 8                    # u_last and z
    with pytest.raises(ValueError, match="takes 1 reference word"):
        count_step_instructions(imod, X.tolist())


@requires_target
def test_firmware_cli_counts_the_integral_step(imod, tmp_path):
    r = run_cli("firmware", imod, "-o", tmp_path / "fw", "--json")
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    ips = s["instructions_per_step"]
    # 3 x 101 sampled points of the step, ramp and NM-TP runs, 200 random, 5^4 extremes
    assert ips["n"] == 3 * 101 + 200 + 5 ** 4
    assert 37 < ips["min"] <= ips["mean"] <= ips["max"] <= 80    # the regulation step: 37
    assert s["integral"] is True and s["mismatches_vs_bit_exact"] == 0
    m = json.loads((imod / "manifest.json").read_text())
    assert m["cortex_m4"]["instructions_per_step"] == ips


@pytest.fixture(scope="module")
def pil_copy(imod, tmp_path_factory):
    d = tmp_path_factory.mktemp("pil_int_run") / "dc_servo_i"
    shutil.copytree(imod, d)
    return d


@requires_target
def test_pil_step_equals_the_bit_exact_model_and_sil(pil_copy):
    """0.4 s of the 0.1 rad step: every u of the Cortex-M4 equals the bit-exact sequence
    model, and the loop is SIL's to the last bit (same reference words, same plant):
    the same final state, integrator and tracking verdict (not yet within 1 % at 0.4 s)."""
    r = run_cli("pil", pil_copy, "--case", "step", "--duration", "0.4", "--json")
    assert r.returncode == 1, r.stderr                 # FAIL: not tracked yet
    s = json.loads(r.stdout)
    assert s["steps"] == 8000 and s["mismatches"] == 0 and s["max_abs_du_lsb"] == 0
    assert s["reference"] == "step" and s["final_theta_ref"] == 0.1
    sil = run_sil(pil_copy, case="step", duration=0.4)
    assert sil.mismatches == 0
    assert s["final_state"]["theta"] == float(sil.x[-1, 0])
    assert s["final_integrator"] == sil.info["final_integrator"]
    assert s["final_abs_error"] == sil.info["final_abs_error"]
    assert s["converged"] is False and s["convergence"] == sil.convergence
    assert s["convergence"].startswith("INCONCLUSIVE (needs about ")
    assert s["pass"] is False


@requires_target
def test_pil_ramp_tracks(pil_copy):
    """1 s of the 0.1 rad/s ramp: 20 000 frames, 0 mismatches, tracked within 1 %
    (|e(1 s)| = 3.0e-4 rad of 0.1 rad, as SIL)."""
    before = qemu_pids()
    r = run_cli("pil", pil_copy, "--case", "ramp", "--duration", "1.0")
    assert r.returncode == 0, r.stderr
    out = r.stdout
    assert "PIL ramp (dc_servo_i) on mps2-an386 (qemu mps2-an386): 20000 steps" in out
    assert "mismatches vs bit-exact model: 0 (max |du| 0 LSB)" in out
    m = re.search(r"reference: theta_ref\(T\) 0.1 rad, \|error\(T\)\| ([0-9.e-]+) rad", out)
    # tracked: under 1 % of 0.1 rad (3.51e-4 on the refined grid, 3.0e-4 on the uniform)
    assert m and 2.5e-4 < float(m[1]) < 4e-4, out
    assert out.endswith("  loop: tracked (band +-0.001 rad, tail 0.2 s = 4001 samples)\n"
                        "  PASS\n")
    assert qemu_pids() <= before


@requires_target
def test_pil_regulation_case_of_an_integral_module_sends_r_zero(pil_copy):
    r = pil_loop.run_pil(pil_copy, case="nm-tp", duration=0.2)
    assert r["steps"] == 4000 and r["mismatches"] == 0 and r["max_abs_du_lsb"] == 0
    assert r["reference"] == "nm-tp" and r["final_theta_ref"] == 0.0
    # 0.2 s: too short to settle (it does by about 2 s): inconclusive, as sil says
    assert r["verdict"] == "inconclusive" and r["pass"] is False
    assert r["convergence"] == run_sil(pil_copy, case="nm-tp", duration=0.2).convergence
    assert r["final_abs_error"] == abs(r["final_state"]["theta"])


@requires_target
def test_a_target_with_another_nr_is_refused_in_one_line(pil_copy, dsp_dir, tmp_path,
                                                         monkeypatch, capsys):
    """The image under qemu is a regulation module's (NR = 0) while the module takes a
    reference: the HELLO check stops the run, exit 2, one line naming NR."""
    build = pil_loop.firmware_for

    def wrong_image(module_dir, build_dir=None, **kw):
        return build(dsp_dir, tmp_path / "regfw", **kw)
    monkeypatch.setattr(pil_loop, "firmware_for", wrong_image)
    before = qemu_pids()
    rc = tpgen_cli.main(["pil", str(pil_copy), "--case", "step", "--duration", "0.01"])
    out, err = capsys.readouterr()
    assert rc == 2 and out == ""
    assert err == ("tpgen: error: firmware expects NR=0 reference words per STEP, the "
                   "module takes 1 (integral action)\n")
    assert qemu_pids() <= before

