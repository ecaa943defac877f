"""Generated C: integer-for-integer equal to the bit-exact model; strict compilers;
sanitizers; no floating point in the DSP target."""

import re
import shutil

import numpy as np
import pytest

from tpgen.codegen import bitexact
from tpgen.codegen.plan import FixedPointPlan
from tpgen.verify.build import build_harness, compile_check, run_harness

STRICT = ("-Wsign-conversion",)


def random_words(plan, n, seed):
    rng = np.random.default_rng(seed)
    lo = np.array([i.sat_min for i in plan.inputs])
    hi = np.array([i.sat_max for i in plan.inputs])
    return rng.integers(lo, hi + 1, size=(n, 3), dtype=np.int64)


def extreme_words(plan):
    """INT32_MIN/MAX, range edges, zero velocity, both sides of every table cell's ends
    (on both sides of the table's centre)."""
    edges = [-2 ** 31, -2 ** 31 + 1, -2 ** 30 - 1, -2 ** 30, -1, 0, 1, 2 ** 30 - 1, 2 ** 30,
             2 ** 31 - 1]
    om = set(edges)
    lut = plan.luts[0]
    c = lut.center_q
    for a in list(lut.row_start) + list(lut.row_end) + [0]:
        for da in range(-3, 4):
            om.update({c + a + da, c - a - 1 + da})
    om = sorted(v for v in om if -2 ** 31 <= v < 2 ** 31)
    rows = [[a, w, c] for w in om for a in (edges[0], 0, edges[-1], 12345)
            for c in (edges[0], -7, 0, edges[-1])]
    return np.array(rows, dtype=np.int64)


def test_random_inputs_match_bit_exact(dsp_module, manifest):
    plan = FixedPointPlan.from_dict(manifest["plan"])
    X = np.vstack([random_words(plan, 100_000, 1),
                   # and words far outside the saturation range
                   np.random.default_rng(2).integers(-2 ** 31, 2 ** 31, (20_000, 3))])
    u = dsp_module.step_batch(X)
    assert np.array_equal(u, bitexact.step(plan, X))


def test_extreme_inputs_match_bit_exact(dsp_module, manifest):
    plan = FixedPointPlan.from_dict(manifest["plan"])
    X = extreme_words(plan)
    assert len(X) > 10_000
    u = dsp_module.step_batch(X)
    assert np.array_equal(u, bitexact.step(plan, X))
    assert np.all(np.abs(u) <= plan.output.sat_q)


def test_closed_loop_trajectories_match_bit_exact(dsp_dir):
    from tpgen.verify.sil import run_sil
    for case in ("nm-tp", "nm-lf", "lm-lf"):
        r = run_sil(dsp_dir, case=case, duration=0.3)
        assert r.mismatches == 0, case
        assert np.array_equal(bitexact.step(r_plan(r, dsp_dir, case), r.x_words), r.u_words)


def r_plan(r, dsp_dir, case):
    from tpgen.verify.sil import sil_module
    return sil_module(dsp_dir, case)[0].module.plan


@pytest.mark.parametrize("cc", ["gcc", "clang"])
def test_strict_warnings(dsp_dir, cc):
    if shutil.which(cc) is None:
        pytest.skip(f"{cc} not installed")
    compile_check(dsp_dir, cc=cc, extra=STRICT)


def test_strict_warnings_on_the_arm_dsp_path(dsp_dir):
    """The SSAT/SMULL/SMLAL/SMMULR path (__ARM_FEATURE_DSP) is warning-free too."""
    if shutil.which("arm-none-eabi-gcc") is None:
        pytest.skip("arm-none-eabi-gcc not installed")
    compile_check(dsp_dir, cc="arm-none-eabi-gcc", extra=STRICT + ("-mcpu=cortex-m4",
                                                                   "-mthumb"))


@pytest.mark.parametrize("cc", ["gcc", "clang"])
def test_host_target_compiles_strict(preset, plan, tmp_path, cc):
    if shutil.which(cc) is None:
        pytest.skip(f"{cc} not installed")
    from tpgen.pipeline import emit_servo
    emit_servo(preset, "host", tmp_path / "h", plan=plan)
    compile_check(tmp_path / "h", cc=cc, extra=STRICT)


def test_sanitizers_report_nothing(dsp_dir, manifest, tmp_path):
    plan = FixedPointPlan.from_dict(manifest["plan"])
    exe = build_harness(dsp_dir, tmp_path, extra=STRICT + (
        "-fsanitize=undefined,address", "-fno-sanitize-recover=all", "-g"))
    X = np.vstack([random_words(plan, 100_000, 5), extreme_words(plan),
                   np.random.default_rng(6).integers(-2 ** 31, 2 ** 31, (20_000, 3))])
    u = run_harness(exe, X)          # raises on any sanitizer report (stderr) or crash
    assert np.array_equal(u, bitexact.step(plan, X))


def test_dsp_sources_have_no_floating_point(dsp_dir):
    for f in ("dc_servo.c", "dc_servo.h"):
        text = (dsp_dir / f).read_text()
        code = re.sub(r"/\*.*?\*/", "", text, flags=re.S)        # comments may say "float"
        assert not re.search(r"\b(float|double|long double)\b", code), f
        assert not re.search(r"\b(sqrt|exp|log|pow|fabs|floor|ceil|sin|cos|tanh)\s*\(", code)
        assert not re.search(r"\b\d+\.\d*(e[+-]?\d+)?f?\b", code), f   # no FP literals
        includes = re.findall(r"#include\s*[<\"]([^>\"]+)", code)
        assert set(includes) <= {"stdint.h", "dc_servo.h"}
        assert "malloc" not in code


def test_every_symbol_is_prefixed(dsp_dir, tmp_path):
    import subprocess
    obj = tmp_path / "m.o"
    # -O0 keeps the static inline helpers as symbols, so they are checked too
    subprocess.run(["gcc", "-std=c99", "-O0", "-c", str(dsp_dir / "dc_servo.c"), "-o",
                    str(obj)], check=True)
    out = subprocess.run(["nm", str(obj)], capture_output=True, text=True, check=True).stdout
    syms = [ln.split()[-1] for ln in out.splitlines() if ln.strip()]
    assert len(syms) >= 6
    assert all(n.startswith("dc_servo_") for n in syms), syms
    macros = re.findall(r"#define\s+(\w+)", (dsp_dir / "dc_servo.h").read_text() +
                        (dsp_dir / "dc_servo.c").read_text())
    assert macros and all(m.startswith("DC_SERVO_") for m in macros), macros


@pytest.mark.parametrize("domain", [(-20.0, 20.0), (-10.0, 30.0)], ids=["folded", "unfolded"])
def test_user_servo_modules_match_bit_exact(tmp_path, domain):
    """examples/small_servo.toml, with a symmetric (folded table) and an asymmetric
    (two-sided table: cells on either side of the anchor) velocity domain."""
    import tomllib
    from tpgen.verify.build import load_module
    from tpgen.model.config import config_from_dict
    from tpgen.pipeline import design_servo, emit_servo
    from tests.conftest import ROOT
    d = tomllib.loads((ROOT / "examples" / "small_servo.toml").read_text())
    d["tp"]["domain"] = list(domain)
    d["tp"]["grid"] = "uniform"        # the table kinds on a uniform grid (1 KiB budget)
    d["fixedpoint"]["omega"] = list(domain) if domain[0] < 0 else [-1.0, domain[1]]
    emit_servo(design_servo(config_from_dict(d)), "dsp", tmp_path / "m")
    m = load_module(tmp_path / "m")
    plan = m.module.plan
    lut = plan.luts[0]
    assert lut.folded == (domain[0] == -domain[1])
    assert len(lut.sides) == (1 if domain[0] == -domain[1] else 2)
    assert lut.bytes <= 1024 and lut.max_weight_error <= 1e-3
    X = np.vstack([random_words(plan, 50_000, 11), extreme_words(plan)])
    assert np.array_equal(m.step_batch(X), bitexact.step(plan, X))
