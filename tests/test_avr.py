"""tpgen.verify.avr: the dsp module on a 16-bit-int core (avr-gcc, simavr) is
warning-free under the strict flags and integer-for-integer equal to the bit-exact model,
and the check finds a dependence on a 32-bit int that the host build cannot see."""

import hashlib
import json
import shutil
import tomllib

import numpy as np
import pytest

from tpgen.codegen import bitexact
from tpgen.codegen.manifest import SEAL_KEY, Module
from tpgen.errors import BuildError, InputError
from tpgen.verify import avr
from tests.conftest import ROOT

HAVE_AVR = shutil.which("avr-gcc") is not None and shutil.which("simavr") is not None
needs_avr = pytest.mark.skipif(not HAVE_AVR, reason="avr-gcc or simavr not installed "
                               "(Debian gcc-avr, avr-libc, simavr)")

INT32_MIN, INT32_MAX = -2 ** 31, 2 ** 31 - 1


def _emit(cfg, out):
    from tpgen.pipeline import design_servo, emit_servo
    emit_servo(design_servo(cfg), "dsp", out)
    return out


@pytest.fixture(scope="module")
def small_dir(tmp_path_factory):
    from tpgen.model.config import load_config
    return _emit(load_config(str(ROOT / "examples" / "small_servo.toml")),
                 tmp_path_factory.mktemp("avr") / "small_servo")


@pytest.fixture(scope="module")
def small_two_sided_dir(tmp_path_factory):
    """small_servo with an asymmetric velocity domain: the two-sided table."""
    from tpgen.model.config import config_from_dict
    d = tomllib.loads((ROOT / "examples" / "small_servo.toml").read_text())
    d["tp"]["domain"] = [-10.0, 30.0]
    d["fixedpoint"]["omega"] = [-1.0, 30.0]
    return _emit(config_from_dict(d), tmp_path_factory.mktemp("avr") / "small_servo")


@pytest.fixture(scope="module")
def integral_dir(tmp_path_factory):
    from tpgen.model.config import load_config
    return _emit(load_config(str(ROOT / "examples" / "dc_servo_integral.toml")),
                 tmp_path_factory.mktemp("avr") / "dc_servo_i")


def edge_words(sig) -> list[int]:
    """The extreme words of one input: int32's ends, the saturation edges, the declared
    range's edges, zero and ±1, each with its neighbours."""
    lo, hi = sig.sat_min, sig.sat_max
    dlo = int(np.floor(sig.declared_min * 2.0 ** sig.frac_bits + 0.5))
    dhi = int(np.floor(sig.declared_max * 2.0 ** sig.frac_bits + 0.5))
    w = {INT32_MIN, INT32_MIN + 1, INT32_MAX - 1, INT32_MAX, -1, 0, 1}
    for e in (lo, hi, dlo, dhi):
        w.update({e - 1, e, e + 1})
    return sorted(v for v in w if INT32_MIN <= v <= INT32_MAX)


def regulation_inputs(module_dir, seed=0) -> np.ndarray:
    """≥ 10 000 input vectors of a regulation module: every combination of the edge
    words, both sides of every table cell's ends, random words over the whole int32
    range, over the saturation range and over the declared ranges, and the closed-loop
    trajectories (:func:`tpgen.target.pil_loop.representative_inputs`)."""
    from tpgen.target.pil_loop import representative_inputs
    plan = Module.from_dir(module_dir).plan
    rows = [np.array(np.meshgrid(*[edge_words(s) for s in plan.inputs]))
            .reshape(len(plan.inputs), -1).T]
    lut, j = plan.luts[0], plan.sched[0]
    om = set()
    for a in list(lut.row_start) + list(lut.row_end) + [0]:
        for da in (-1, 0, 1):
            om.update({lut.center_q + a + da, lut.center_q - a - 1 + da})
    om = np.array(sorted(v for v in om if INT32_MIN <= v <= INT32_MAX), dtype=np.int64)
    for fill in (0, INT32_MAX, 12345):
        r = np.full((len(om), len(plan.inputs)), fill, dtype=np.int64)
        r[:, j] = om
        rows.append(r)
    rng = np.random.default_rng(seed)
    rows.append(rng.integers(INT32_MIN, INT32_MAX + 1, (4000, len(plan.inputs))))
    lo = np.array([s.sat_min for s in plan.inputs])
    hi = np.array([s.sat_max for s in plan.inputs])
    rows.append(rng.integers(lo, hi + 1, (3000, len(plan.inputs))))
    rows.append(representative_inputs(module_dir, n_random=2000, stride=40, seed=seed))
    return np.vstack(rows).astype(np.int64)


# -- strict build ---------------------------------------------------------------------------

@needs_avr
@pytest.mark.parametrize("opt", ["-O2", "-Os"])
@pytest.mark.parametrize("which", ["preset", "small_servo", "small_servo two-sided",
                                   "integral"])
def test_the_avr_build_is_warning_free(which, opt, dsp_dir, small_dir, small_two_sided_dir,
                                       integral_dir):
    d = {"preset": dsp_dir, "small_servo": small_dir, "small_servo two-sided":
         small_two_sided_dir, "integral": integral_dir}[which]
    avr.compile_check_avr(d, opt=opt)        # any diagnostic raises


# -- equal to the bit-exact model -----------------------------------------------------------

@needs_avr
@pytest.mark.parametrize("which", ["preset", "small_servo", "small_servo two-sided"])
def test_avr_outputs_equal_the_bit_exact_model(which, dsp_dir, small_dir,
                                               small_two_sided_dir):
    d = {"preset": dsp_dir, "small_servo": small_dir,
         "small_servo two-sided": small_two_sided_dir}[which]
    plan = Module.from_dir(d).plan
    X = regulation_inputs(d)
    assert len(X) >= 10_000
    assert X.min() == INT32_MIN and X.max() == INT32_MAX
    r = avr.run_avr(d, X)
    assert r.batches > 1 and r.z is None
    want = bitexact.step(plan, X)
    bad = np.flatnonzero(r.u != want)
    assert bad.size == 0, (f"{bad.size} of {len(X)} differ, first x = {X[bad[0]].tolist()}: "
                           f"AVR {r.u[bad[0]]}, model {want[bad[0]]}")
    assert np.all(np.abs(r.u) <= plan.output.sat_q)
    assert 0 < r.cycles_min <= r.cycles_mean <= r.cycles_max


@needs_avr
def test_avr_integral_sequences_equal_the_bit_exact_model(integral_dir):
    """The integral-action module as one sequence across images (the integrator the AVR
    ends an image with starts the next): trajectories of step, ramp and NM-TP, random
    words in the declared ranges, every combination of extreme words of x and r,
    random int32 words, and small errors so that u is unsaturated and z moves. u and z
    before every step equal :func:`tpgen.codegen.bitexact.run`."""
    from tpgen.target.pil_loop import representative_inputs
    m = Module.from_dir(integral_dir)
    plan = m.plan
    rep = representative_inputs(integral_dir, n_random=2000, stride=40)
    sig = [*plan.inputs[:m.nx], plan.inputs[plan.integral.error_of]]
    ext = np.array(np.meshgrid(*[edge_words(s)[::2] for s in sig])).reshape(len(sig), -1).T
    rng = np.random.default_rng(7)
    full = rng.integers(INT32_MIN, INT32_MAX + 1, (3000, m.nx + 1))
    small = rng.integers(-2 ** 12, 2 ** 12, (3000, m.nx + 1))
    rows = np.vstack([rep, ext, full, small]).astype(np.int64)
    assert len(rows) >= 10_000
    X, R = rows[:, :m.nx], rows[:, m.nx]
    r = avr.run_avr(integral_dir, X, R)
    U, Z = bitexact.run(plan, X, R)
    assert r.batches > 1
    assert np.array_equal(r.u, U), np.flatnonzero(r.u != U)[:5]
    assert np.array_equal(r.z, Z), np.flatnonzero(r.z != Z)[:5]
    assert len(np.unique(Z)) > 100                 # the integrator did move


@needs_avr
def test_avr_bumpless_equals_the_bit_exact_model(integral_dir):
    """``<name>_bumpless`` (an int64 division on the AVR) sets the integrator the model's
    :func:`tpgen.codegen.bitexact.bumpless` sets, and the step after it gives the same u,
    for random states, references and commands (half of them within ±u_max)."""
    m = Module.from_dir(integral_dir)
    plan = m.plan
    rng = np.random.default_rng(11)
    n = 1500
    lo = np.array([s.sat_min for s in plan.inputs[:m.nx]])
    hi = np.array([s.sat_max for s in plan.inputs[:m.nx]])
    X = np.vstack([rng.integers(lo, hi + 1, (n // 2, m.nx)),
                   rng.integers(-2 ** 16, 2 ** 16, (n - n // 2, m.nx))])
    R = rng.integers(-2 ** 16, 2 ** 16, n)
    U = np.concatenate([rng.integers(INT32_MIN, INT32_MAX + 1, n // 2),
                        rng.integers(-plan.output.sat_q, plan.output.sat_q + 1, n - n // 2)])
    r = avr.run_avr(integral_dir, X, R, U=U)
    Z = np.array([bitexact.bumpless(plan, X[k].tolist(), int(R[k]), int(U[k]))
                  for k in range(n)])
    assert np.array_equal(r.z, Z), np.flatnonzero(r.z != Z)[:5]
    want = np.array([bitexact.run(plan, X[k:k + 1], R[k:k + 1], z0=int(Z[k]))[0][0]
                     for k in range(n)])
    assert np.array_equal(r.u, want), np.flatnonzero(r.u != want)[:5]
    assert np.count_nonzero(r.u == U) > 100              # the command reached exactly


# -- the check can fail ---------------------------------------------------------------------

def _altered(src_dir, dst, old, new):
    """A copy of the module with ``old`` replaced by ``new`` in its .c, passed off as
    hand-written C (the manifest's hash updated, its generator and plan dropped: a
    generated module must be what its plan renders)."""
    shutil.copytree(src_dir, dst)
    m = Module.from_dir(dst)
    c = m.c_file
    text = c.read_text()
    assert text.count(old) == 1, old
    c.write_text(text.replace(old, new))
    raw = json.loads((dst / "manifest.json").read_text())
    raw["files"][c.name] = hashlib.sha256(c.read_bytes()).hexdigest()
    for key in ("generator", "generator_version", "format", "plan", SEAL_KEY):
        raw.pop(key)
    (dst / "manifest.json").write_text(json.dumps(raw, indent=2))
    return dst


@needs_avr
def test_a_silent_16_bit_int_dependence_is_found(dsp_dir, tmp_path):
    """2^15 written as ``1 << 15`` in the packed row's sign extension: an int on a
    32-bit-int host (32768, the module still equals the model there, no warning on
    either compiler) but INT_MIN on the AVR (−32768: every weight's slope is wrong)."""
    from tpgen.verify.build import build_harness, run_harness
    bad = _altered(dsp_dir, tmp_path / "dc_servo", " - 32768;", " - (1 << 15);")
    plan = Module.from_dir(dsp_dir).plan
    rng = np.random.default_rng(3)
    lo = np.array([s.sat_min for s in plan.inputs])
    hi = np.array([s.sat_max for s in plan.inputs])
    X = rng.integers(lo, hi + 1, (500, 3))
    host = run_harness(build_harness(bad, tmp_path / "host"), X)
    assert np.array_equal(host, bitexact.step(plan, X))
    avr.compile_check_avr(bad)                         # no warning: silent
    r = avr.run_avr(bad, X)
    assert np.count_nonzero(r.u != bitexact.step(plan, X)) > 100


@needs_avr
def test_a_shift_past_a_16_bit_int_fails_the_strict_build(dsp_dir, tmp_path):
    """``1u << 16`` is 0 with a 16-bit unsigned int: avr-gcc warns, the build fails."""
    bad = _altered(dsp_dir, tmp_path / "dc_servo", "0x00010000u", "(1u << 16)")
    with pytest.raises(BuildError, match="shift count >= width"):
        avr.compile_check_avr(bad)
    with pytest.raises(BuildError, match="avr-gcc"):
        avr.run_avr(bad, np.zeros((1, 3), dtype=np.int64))


@needs_avr
def test_the_header_constants_keep_their_value_with_a_16_bit_int(dsp_dir, tmp_path):
    """The sample time is ``50000UL`` in the module header and in tpgen_glue.h: with a
    16-bit int ``50000u * 2`` wraps (to 34464, the first check), the UL constants do
    not; the signed ones too big for an int are a long by themselves."""
    import subprocess
    from tpgen.target.firmware import render_glue_header
    (tmp_path / "tpgen_glue.h").write_text(render_glue_header(Module.from_dir(dsp_dir)))
    checks = ["50000u * 2u != 100000UL",
              "DC_SERVO_SAMPLE_TIME_NS * 2u == 100000UL",
              "CTRL_SAMPLE_PERIOD_NS * 2u == 100000UL",
              "sizeof(CTRL_SAMPLE_PERIOD_NS) == sizeof(unsigned long)",
              "DC_SERVO_U_MAX_Q * 2 == 2883584L", "CTRL_U_MIN_Q * 2 == -2883584L"]
    src = tmp_path / "t.c"
    src.write_text('#include "dc_servo.h"\n#include "tpgen_glue.h"\n' + "".join(
        f"typedef char check{i}[({c}) ? 1 : -1];\n" for i, c in enumerate(checks)))
    r = subprocess.run(["avr-gcc", f"-mmcu={avr.DEFAULT_MCU}", *avr.AVR_CFLAGS,
                        "-Wno-unused-local-typedefs", "-I", str(dsp_dir), "-I",
                        str(tmp_path), "-fsyntax-only", str(src)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


# -- the run is bounded and fails clearly ---------------------------------------------------

@needs_avr
def test_a_hanging_image_is_killed_after_the_timeout(tmp_path):
    src = tmp_path / "hang.c"
    src.write_text("int main(void)\n{\n    for (;;) {\n    }\n}\n")
    elf = tmp_path / "hang.elf"
    avr._avr_gcc([f"-mmcu={avr.DEFAULT_MCU}", "-O2", *avr.AVR_CFLAGS, str(src), "-o",
                  str(elf)], "hang")
    with pytest.raises(BuildError, match=r"did not finish within 1 s \(killed\)"):
        avr.run_simavr(elf, name="hang", n=1, timeout=1.0)


@needs_avr
def test_a_short_or_foreign_output_is_refused(dsp_dir, tmp_path):
    m = Module.from_dir(dsp_dir)
    elf = avr.build_avr_image(m, np.zeros((5, 3), dtype=np.int64), tmp_path)
    assert len(avr.run_simavr(elf, name=m.name, n=5).u) == 5
    with pytest.raises(BuildError, match="no start line"):
        avr.run_simavr(elf, name=m.name, n=6)
    with pytest.raises(BuildError, match="no start line"):
        avr.run_simavr(elf, name="other", n=5)


def test_missing_tools_name_their_debian_packages(monkeypatch, dsp_dir):
    monkeypatch.setenv("PATH", "/nonexistent")
    with pytest.raises(BuildError, match="gcc-avr"):
        avr.compile_check_avr(dsp_dir)
    monkeypatch.setattr(avr.shutil, "which",
                        lambda name: None if name == "simavr" else "/usr/bin/avr-gcc")
    with pytest.raises(BuildError, match="package simavr"):
        avr.avr_tools()


def test_bad_arguments_name_the_argument(dsp_dir, integral_dir):
    with pytest.raises(InputError, match="^X: must be integer words of shape"):
        avr.run_avr(dsp_dir, np.zeros((4, 2), dtype=np.int64))
    with pytest.raises(InputError, match="^X: words must lie in the int32 range"):
        avr.run_avr(dsp_dir, np.full((4, 3), 2 ** 31, dtype=np.int64))
    with pytest.raises(InputError, match="^R: .*regulation module"):
        avr.run_avr(dsp_dir, np.zeros((4, 3), dtype=np.int64), np.zeros(4, dtype=np.int64))
    with pytest.raises(InputError, match="^R: .*integral action"):
        avr.run_avr(integral_dir, np.zeros((4, 3), dtype=np.int64))
    with pytest.raises(InputError, match="^U: .*regulation module"):
        avr.run_avr(dsp_dir, np.zeros((4, 3), dtype=np.int64), U=np.zeros(4, dtype=np.int64))
    with pytest.raises(InputError, match="^U: must be integer words"):
        avr.run_avr(integral_dir, np.zeros((4, 3), dtype=np.int64),
                    np.zeros(4, dtype=np.int64), U=np.zeros(3, dtype=np.int64))
    with pytest.raises(InputError, match="^batch_size"):
        avr.run_avr(dsp_dir, np.zeros((4, 3), dtype=np.int64), batch_size=10 ** 6)
    with pytest.raises(InputError, match="^opt"):
        avr.compile_check_avr(dsp_dir, opt="-O9")
