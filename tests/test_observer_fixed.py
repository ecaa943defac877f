"""The TP observer in fixed point (issue 23, item 3): its plan and interval proof, the C
``<name>_observe`` word for word against the bit-exact model, the bit-exact model against
the float observer within ``dx_bound``, strict compilers, no floating point, MISRA.

On the walk-through motor (examples/my_motor_tuned.toml) with [sensors]
observer_decay_rate = 1000, a 2000-count encoder and a 12-bit ADC of ±20 A.
"""

from __future__ import annotations

import dataclasses
import json
import re
import shutil
import subprocess
import tomllib

import numpy as np
import pytest

from tpgen.cbuild import CFLAGS, compile_c, load_extension
from tpgen.codegen import bitexact
from tpgen.codegen import observer_bitexact as OB
from tpgen.codegen.observer_plan import (ACC_LIMIT, ObserverPlan, _state_row, dx_bound,
                                         plan_observer, prove_observer, step_error)
from tpgen.codegen.observer_render import render_with_observer
from tpgen.codegen.plan import PlanFormatError
from tpgen.codegen.render import render_plan
from tpgen.control.observer import certify_observer, flat_weights
from tpgen.control.output_feedback import resolved_sensors, run_output_feedback
from tpgen.control.simulate import plant_function, rk4, rk4_substeps
from tpgen.errors import FixedPointError
from tpgen.model.config import config_from_dict
from tpgen.model.sensors import adc_code, encoder_count
from tpgen.pipeline import design_servo, plan_servo
from tests.conftest import ROOT

NAME = "my_motor"
SHA = "0" * 64
STRICT = CFLAGS + ("-Wsign-conversion",)
GLUE = """#include <stddef.h>
#include <stdint.h>
#include "my_motor.h"
void obs_batch(const int32_t *xh, const int32_t *u, const int32_t *y, int32_t *out,
               size_t n, size_t ny) {
    size_t k, j;
    for (k = 0; k < n; ++k) {
        int32_t x[3];
        for (j = 0; j < 3; ++j) x[j] = xh[3 * k + j];
        my_motor_observe(x, u[k], y + ny * k);
        for (j = 0; j < 3; ++j) out[3 * k + j] = x[j];
    }
}
void obs_run(const int32_t *x0, const int32_t *u, const int32_t *y, int32_t *out,
             size_t n, size_t ny) {
    size_t k, j;
    int32_t x[3];
    for (j = 0; j < 3; ++j) { x[j] = x0[j]; out[j] = x[j]; }
    for (k = 0; k < n; ++k) {
        my_motor_observe(x, u[k], y + ny * k);
        for (j = 0; j < 3; ++j) out[3 * (k + 1) + j] = x[j];
    }
}
"""
CDEF = """void obs_batch(const int32_t *xh, const int32_t *u, const int32_t *y, int32_t *out,
               size_t n, size_t ny);
void obs_run(const int32_t *x0, const int32_t *u, const int32_t *y, int32_t *out,
             size_t n, size_t ny);
"""


def motor_config(**sensors):
    d = tomllib.loads((ROOT / "examples" / "my_motor_tuned.toml").read_text())
    d["sensors"] = {"observer_decay_rate": 1000.0, "encoder_cpr": 2000, "adc_bits": 12,
                    "current_full_scale": 20.0, **sensors}
    return config_from_dict(d)


@pytest.fixture(scope="module")
def motor():
    d = design_servo(motor_config())
    plan = plan_servo(d)
    T = d.cfg.control.sample_time
    cert = certify_observer(d.model, d.observer.C, d.observer.L, T)
    s = resolved_sensors(d.cfg)
    return d, plan, cert, s, plan_observer(plan, d.model, d.observer, s, cert)


@pytest.fixture(scope="module")
def files(motor):
    d, plan, cert, s, op = motor
    return render_with_observer(plan, op, SHA)


@pytest.fixture(scope="module")
def cobs(files):
    return c_observer(files, NAME)


def c_observer(files, name):
    """The C observer through cffi: (batch(xhat, u, y), run(x0, U, Y))."""
    mod = load_extension("obsfx", [(f"{name}.c", files[f"{name}.c"])],
                         [(f"{name}.h", files[f"{name}.h"])], CDEF,
                         GLUE.replace("my_motor", name))
    ffi, lib = mod.ffi, mod.lib

    def ptr(a):
        return ffi.cast("int32_t *", a.ctypes.data)

    def batch(X, U, Y):
        X, U, Y = (np.ascontiguousarray(a, dtype=np.int32) for a in (X, U, Y))
        out = np.empty_like(X)
        lib.obs_batch(ptr(X), ptr(U), ptr(Y), ptr(out), len(X), Y.shape[1])
        return out.astype(np.int64)

    def run(x0, U, Y):
        x0, U, Y = (np.ascontiguousarray(a, dtype=np.int32) for a in (x0, U, Y))
        out = np.empty((len(U) + 1, 3), dtype=np.int32)
        lib.obs_run(ptr(x0), ptr(U), ptr(Y), ptr(out), len(U), Y.shape[1])
        return out.astype(np.int64)
    return batch, run


# -- the plan and its proof ---------------------------------------------------------------

def test_the_input_words_span_their_ranges(motor):
    d, plan, cert, s, op = motor
    enc, adc = op.inputs[4], op.inputs[5]
    th = plan.inputs[0]
    # the counts θ's word holds, and not one more
    assert enc.raw_max * s.theta_quantum <= th.max < (enc.raw_max + 1) * s.theta_quantum
    assert (enc.raw_min, enc.raw_max) == (-79, 79)
    assert (adc.raw_min, adc.raw_max, adc.offset) == (0, 4095, 2048)
    for i in (enc, adc):     # the pre-shift fills the 31-bit word: one more bit would not fit
        assert i.bound <= 2 ** 30 < 2 * i.bound
    assert [i.word_lsb for i in op.inputs[:3]] == [2.0 ** -i.frac_bits for i in plan.inputs]


def test_each_shift_is_the_largest_the_proof_passes(motor):
    """s_i + 1 (coefficients one bit finer) overflows int32 or the accumulator: the
    proof refuses the plan built with it."""
    d, plan, cert, s, op = motor
    from tpgen.codegen.observer_plan import word_ratios
    c = word_ratios(d.observer, plan, op.inputs)
    for i in range(op.nx):
        G, E, blend, terms = _state_row(c[:, i, :], op.shift[i] + 1)
        bad = dataclasses.replace(
            op, G=op.G[:i] + (G,) + op.G[i + 1:],
            E=tuple(e[:i] + (E[r],) + e[i + 1:] for r, e in enumerate(op.E)),
            blend=op.blend[:i] + (blend,) + op.blend[i + 1:])
        with pytest.raises(OverflowError, match=op.states[i]):
            prove_observer(bad, plan)
    b = prove_observer(op, plan)
    assert b == op.bounds
    assert all(a + r <= ACC_LIMIT for a, r in zip(b.acc, op.rnd))
    assert max(max(row) for row in b.coef) < 2 ** 31


def test_the_proof_bounds_the_worst_words(motor, cobs):
    """At the words that maximise |acc_i| (every input at the end of its range with the
    sign of its coefficient) the accumulator the model forms stays within the proof's
    bound, and the C gives the same word."""
    d, plan, cert, s, op = motor
    batch, _ = cobs
    for i in range(op.nx):
        for sign in (1, -1):
            raw = []
            for k, inp in enumerate(op.inputs):
                g = op.G[i][k] or 1
                want_hi = (g > 0) == (sign > 0)
                raw.append(inp.raw_max if want_hi else inp.raw_min)
            for om in (plan.inputs[1].sat_min, 0, plan.inputs[1].sat_max):
                row = list(raw)
                row[1] = om
                V = OB.input_words(op, [row[:3]], [row[3]], [row[4:]])
                K = OB.coefficients(op, plan, V)
                acc = int(sum(int(K[0, i, k]) * int(V[0, k]) for k in op.terms[i]))
                assert abs(acc) <= op.bounds.acc[i]
                X, U, Y = np.array([row[:3]]), np.array([row[3]]), np.array([row[4:]])
                assert np.array_equal(batch(X, U, Y), OB.observe(op, plan, X, U, Y))


def test_a_state_that_no_format_holds_is_refused(motor):
    """ω's word 2^40 times finer: the θ and i coefficients of ω⁺ exceed int32 at every
    shift: FixedPointError naming fixedpoint.omega."""
    d, plan, cert, s, op = motor
    om = plan.inputs[1]
    fine = dataclasses.replace(om, frac_bits=om.frac_bits + 40)
    bad = dataclasses.replace(plan, inputs=(plan.inputs[0], fine, plan.inputs[2]))
    with pytest.raises(FixedPointError) as e:
        plan_observer(bad, d.model, d.observer, s, cert)
    assert e.value.key == "fixedpoint.omega"


def test_a_measured_velocity_has_no_sensor_word(motor):
    d, plan, cert, s, op = motor
    s2 = dataclasses.replace(s, measured=("theta", "omega"))
    with pytest.raises(FixedPointError) as e:
        plan_observer(plan, d.model, d.observer, s2, cert)
    assert e.value.key == "sensors.measured"


def test_an_observer_of_another_sample_time_is_refused(motor):
    d, plan, cert, s, op = motor
    other = dataclasses.replace(d.observer, sample_time=2 * d.observer.sample_time)
    with pytest.raises(FixedPointError, match="sampled at") as e:
        plan_observer(plan, d.model, other, s, cert)
    assert e.value.key == "sensors"


def test_the_plan_round_trips_through_json(motor):
    d, plan, cert, s, op = motor
    back = ObserverPlan.from_dict(json.loads(json.dumps(op.to_dict())))
    assert back == op
    with pytest.raises(PlanFormatError):
        ObserverPlan.from_dict(dict(op.to_dict(), surprise=1))
    with pytest.raises(dataclasses.FrozenInstanceError):
        op.shift = (1, 2, 3)


def test_no_certificate_no_bound(motor):
    d, plan, cert, s, op = motor
    none = dataclasses.replace(cert, kind="none", rho=None, P=None)
    assert dx_bound(op, plan, d.model, d.observer, none) is None
    assert dx_bound(op, plan, d.model, d.observer, None) is None
    assert plan_observer(plan, d.model, d.observer, s, None).dx_bound is None
    assert op.dx_bound is not None and all(v > 0 for v in op.dx_bound)


# -- the C against the bit-exact model ------------------------------------------------------

def _random_words(op, n, seed, wide=False):
    rng = np.random.default_rng(seed)
    if wide:
        return (rng.integers(-2 ** 31, 2 ** 31, (n, 3)), rng.integers(-2 ** 31, 2 ** 31, n),
                rng.integers(-2 ** 31, 2 ** 31, (n, op.ny)))
    lo = np.array([i.raw_min for i in op.inputs])
    hi = np.array([i.raw_max for i in op.inputs])
    W = rng.integers(lo, hi + 1, size=(n, len(lo)))
    return W[:, :3], W[:, 3], W[:, 4:]


def test_random_words_match_the_model(motor, cobs):
    d, plan, cert, s, op = motor
    batch, _ = cobs
    for seed, wide in ((1, False), (2, True)):
        X, U, Y = _random_words(op, 50_000, seed, wide)
        assert np.array_equal(batch(X, U, Y), OB.observe(op, plan, X, U, Y))


def test_extreme_words_match_the_model(motor, cobs):
    """The int32 extremes, the clamps' edges and both sides of every table cell end of
    the premise, in every combination with extreme u and sensor words."""
    d, plan, cert, s, op = motor
    batch, _ = cobs
    edges = [-2 ** 31, -2 ** 30 - 1, -2 ** 30, -1, 0, 1, 2 ** 30 - 1, 2 ** 30, 2 ** 31 - 1]
    lut = plan.luts[0]
    om = set(edges)
    for a in list(lut.row_start) + list(lut.row_end) + [0]:
        for da in (-1, 0, 1):
            om.update({lut.center_q + a + da, lut.center_q - a - 1 + da})
    om = sorted(v for v in om if -2 ** 31 <= v < 2 ** 31)
    enc = [-2 ** 31, -80, -79, 0, 79, 80, 2 ** 31 - 1]
    adc = [-2 ** 31, -1, 0, 2048, 4095, 4096, 2 ** 31 - 1]
    rows = [(t, w, c, u, e, a) for w in om for t in (edges[0], 0, edges[-1])
            for c in (edges[0], edges[-1]) for u in (edges[0], 0, edges[-1])
            for e in enc[::3] for a in adc[::3]]
    R = np.array(rows, dtype=np.int64)
    assert len(R) > 5000
    out = batch(R[:, :3], R[:, 3], R[:, 4:])
    assert np.array_equal(out, OB.observe(op, plan, R[:, :3], R[:, 3], R[:, 4:]))
    assert np.all((out >= -2 ** 30) & (out < 2 ** 30))


def _closed_loop(d, plan, op, s, steps, x0=(-0.1, 0.0, 0.0)):
    """The nonlinear plant under the bit-exact controller on the bit-exact observer's
    estimate (delay on: u_k = step(x̂_k)), read through the encoder and the ADC: the
    words (x̂, U, Y) and the true states."""
    f = plant_function(d.cfg.servo)
    T = d.cfg.control.sample_time
    n_sub = rk4_substeps(T)
    fu = 2.0 ** -plan.output.frac_bits
    x = np.array(x0, dtype=float)
    y0 = [int(encoder_count(s, x[0])), int(adc_code(s, x[2]))]
    xh = bitexact.quantize_state(plan, [y0[0] * s.theta_quantum, 0.0,
                                        (y0[1] - 2048) * s.current_quantum])
    Xh, U, Y, Xt = [xh], [], [], [x]
    for _ in range(steps):
        y = [int(encoder_count(s, x[0])), int(adc_code(s, x[2]))]
        u = int(bitexact.step(plan, [Xh[-1]])[0])
        U.append(u)
        Y.append(y)
        Xh.append(OB.observe(op, plan, [Xh[-1]], [u], [y])[0])
        x = np.array(rk4(f, *x, u * fu, T / n_sub, n_sub))
        Xt.append(x)
    return np.array(Xh), np.array(U), np.array(Y), np.array(Xt)


@pytest.fixture(scope="module")
def loop(motor):
    d, plan, cert, s, op = motor
    return _closed_loop(d, plan, op, s, 1500)


def test_a_closed_loop_matches_the_model(motor, cobs, loop):
    """The C observer over the words of a closed loop through the bit-exact model
    (controller and observer) gives every estimate word for word; the loop converges."""
    d, plan, cert, s, op = motor
    _, run = cobs
    Xh, U, Y, Xt = loop
    assert np.array_equal(run(Xh[0], U, Y), Xh)
    assert abs(Xt[-1, 0]) < 2 * s.theta_quantum and abs(Xt[-1, 1]) < 0.5
    # the estimate tracks the true velocity (not trivially zero)
    wl = 2.0 ** -plan.inputs[1].frac_bits
    assert np.max(np.abs(Xh[:, 1])) * wl > 1.0
    assert np.max(np.abs(Xh[200:, 1] * wl - Xt[200:, 1])) < 0.2


def test_the_float_loops_words_match_the_model(motor, cobs):
    """The words of tpgen.control.output_feedback's float run (its u and readings as
    words), through the C and the model from the same start."""
    d, plan, cert, s, op = motor
    _, run = cobs
    r = run_output_feedback(d, d.observer, s, duration=0.05, seed=3)
    U = bitexact.to_words(r.u[:-1], plan.output.frac_bits)
    Y = OB.sensor_words(op, r.y[:-1])
    x0 = bitexact.quantize_state(plan, r.xhat[0])
    ref = OB.run(op, plan, x0, U, Y)
    assert np.array_equal(run(x0, U, Y), ref)
    assert len(np.unique(ref[:, 1])) > 100


# -- the bit-exact model against the float observer -----------------------------------------

def _float_on_the_c_premise(d, plan, op, Xh, U, Y):
    """x̂_float scheduled on the C's premise sequence, fed the values of its words."""
    obs = d.observer
    lsb = np.array([2.0 ** -i.frac_bits for i in plan.inputs])
    u = np.clip(U, -plan.output.sat_q, plan.output.sat_q) * 2.0 ** -plan.output.frac_bits
    V = OB.input_words(op, Xh[:-1], U, Y)
    y = V[:, 4:] * np.array([i.word_lsb for i in op.inputs[4:]])
    xf = [Xh[0] * lsb]
    for k in range(len(U)):
        w = flat_weights(d.model, [Xh[k, 1] * lsb[1]])
        per = (obs.Phi @ xf[-1] + obs.Gamma[:, :, 0] * u[k]
               + obs.L @ (y[k] - obs.C @ xf[-1]))
        xf.append(w @ per)
    return np.array(xf), Xh * lsb


def test_the_model_is_within_dx_bound_of_the_float_observer(motor, loop):
    d, plan, cert, s, op = motor
    Xh, U, Y, _ = loop
    xf, xc = _float_on_the_c_premise(d, plan, op, Xh, U, Y)
    err = np.max(np.abs(xc - xf), axis=0)
    assert np.all(err <= np.array(op.dx_bound)), (err, op.dx_bound)
    assert np.all(err > 0)
    # one step from the same estimate stays within the per-step bound ε
    eps = step_error(op, plan, d.model, d.observer)
    lsb = np.array([2.0 ** -i.frac_bits for i in plan.inputs])
    for k in range(0, len(U), 25):
        xf1 = _one_step(d, plan, op, Xh[k], U[k], Y[k])
        assert np.all(np.abs(Xh[k + 1] * lsb - xf1) <= eps)


def _one_step(d, plan, op, xh, u, y):
    xf, _ = _float_on_the_c_premise(d, plan, op, np.array([xh, xh]), np.array([u]),
                                    np.array([y]))
    return xf[1]


def test_a_biased_rounding_leaves_the_bound(motor, loop):
    """The bound is not vacuous: a rounding constant of ω⁺ off by 2^21 LSB per sample
    (0.125 rad/s) makes the closed-loop words leave it, while the per-step bound ε
    and dx_bound hold for the plan itself (above)."""
    d, plan, cert, s, op = motor
    Xh, U, Y, _ = loop
    biased = dataclasses.replace(op, rnd=(op.rnd[0], op.rnd[1] + (1 << (op.shift[1] + 21)),
                                          op.rnd[2]))
    Xb = OB.run(biased, plan, Xh[0], U, Y)
    xf, xc = _float_on_the_c_premise(d, plan, op, Xb, U, Y)
    err = np.max(np.abs(xc - xf), axis=0)
    assert err[1] > op.dx_bound[1]


# -- the C text --------------------------------------------------------------------------

def test_the_controller_text_is_unchanged(motor, files):
    """The observer is appended: the controller's source (and header) before it are the
    bytes render_plan gives without an observer."""
    d, plan, cert, s, op = motor
    plain = render_plan(plan, "dsp", SHA)
    c, c0 = files[f"{NAME}.c"].decode(), plain[f"{NAME}.c"].decode()
    assert c.startswith(c0) and f"void {NAME}_observe(" in c[len(c0):]
    h, h0 = files[f"{NAME}.h"].decode(), plain[f"{NAME}.h"].decode()
    a, b = h.index("\n\n/**\n * @brief One sample of the TP"), h.rindex("\n\n#ifdef __cplusplus")
    assert h != h0 and h[:a] + h[b:] == h0
    assert c.endswith("}\n") and not c.endswith("\n\n")


def test_no_floating_point_and_every_symbol_prefixed(files, tmp_path):
    text = files[f"{NAME}.c"].decode()
    obs = text[text.rindex("/*", 0, text.index('The TP observer "')):]
    for part in (text, obs):
        code = re.sub(r"/\*.*?\*/", "", part, flags=re.S)
        assert not re.search(r"\b(float|double|long double)\b", code)
        assert not re.search(r"\b\d+\.\d*(e[+-]?\d+)?f?\b", code)
    code = re.sub(r"/\*.*?\*/", "", obs, flags=re.S)
    assert "/" not in code and "%" not in code               # no division, no modulo
    (tmp_path / f"{NAME}.c").write_bytes(files[f"{NAME}.c"])
    (tmp_path / f"{NAME}.h").write_bytes(files[f"{NAME}.h"])
    compile_c("gcc", ["-std=c99", "-O0", "-c", str(tmp_path / f"{NAME}.c"), "-o",
                      str(tmp_path / "m.o")])
    out = subprocess.run(["nm", str(tmp_path / "m.o")], capture_output=True, text=True,
                         check=True).stdout
    syms = [ln.split()[-1] for ln in out.splitlines() if ln.strip()]
    assert f"{NAME}_observe" in syms and f"{NAME}_obs_round" in syms
    assert all(n.startswith(f"{NAME}_") for n in syms), syms


@pytest.mark.parametrize("cc,extra", [("gcc", ()), ("clang", ()),
                                      ("arm-none-eabi-gcc", ("-mcpu=cortex-m4", "-mthumb")),
                                      ("avr-gcc", ("-mmcu=atmega2560", "-O2"))])
def test_strict_warnings(files, tmp_path, cc, extra):
    for n, b in files.items():
        (tmp_path / n).write_bytes(b)
    compile_c(cc, [*STRICT, *extra, "-c", str(tmp_path / f"{NAME}.c"), "-o",
                   str(tmp_path / "m.o")])


def test_misra_findings_are_the_record(files, tmp_path):
    """cppcheck's MISRA addon on the module with the observer, both configurations:
    the findings are the controller's deviation record, nothing more."""
    if shutil.which("cppcheck") is None:
        pytest.fail("cppcheck is not installed")
    from tpgen.codegen.misra_record import misra_record
    from tpgen.verify.misra import compare_record, run_configurations
    for n, b in files.items():
        (tmp_path / n).write_bytes(b)
    paths = sorted(tmp_path.glob("*.[ch]"))
    record = misra_record(files)
    found = run_configurations(paths, [(), ("__ARM_FEATURE_DSP",)],
                               include_dirs=[str(tmp_path)])
    assert compare_record([f for f in found if f.rule], record["deviations"]) == []
    other = [str(f) for f in found if f.rule is None and "unusedFunction" not in str(f)]
    assert other == []


SAN_MAIN = """#include <stdint.h>
#include <stdio.h>
#include "my_motor.h"
int main(void)
{
    int32_t w[6];
    while (fread(w, sizeof w[0], 6, stdin) == 6) {
        int32_t x[3];
        const int32_t y[2] = { w[4], w[5] };
        x[0] = w[0]; x[1] = w[1]; x[2] = w[2];
        my_motor_observe(x, w[3], y);
        if (fwrite(x, sizeof x[0], 3, stdout) != 3) return 1;
    }
    return 0;
}
"""


def test_sanitizers_report_nothing(motor, files, tmp_path):
    """-fsanitize=undefined,address over random and extreme int32 words: no report,
    and the words are the model's (no undefined behaviour for any input)."""
    d, plan, cert, s, op = motor
    for n, b in files.items():
        (tmp_path / n).write_bytes(b)
    (tmp_path / "main.c").write_text(SAN_MAIN)
    exe = tmp_path / "san"
    compile_c("gcc", [*STRICT, "-fsanitize=undefined,address", "-fno-sanitize-recover=all",
                      "-g", "-I", str(tmp_path), str(tmp_path / f"{NAME}.c"),
                      str(tmp_path / "main.c"), "-o", str(exe)])
    X, U, Y = _random_words(op, 20_000, 7, wide=True)
    ext = np.array([-2 ** 31, -2 ** 30 - 1, -1, 0, 2 ** 30, 2 ** 31 - 1])
    E = np.array(np.meshgrid(*[ext] * 6)).reshape(6, -1).T
    W = np.vstack([np.column_stack([X, U, Y]), E]).astype("<i4")
    r = subprocess.run([str(exe)], input=W.tobytes(), capture_output=True, check=False)
    assert r.returncode == 0 and r.stderr == b"", r.stderr[:2000]
    out = np.frombuffer(r.stdout, dtype="<i4").reshape(-1, 3)
    W = W.astype(np.int64)
    assert np.array_equal(out, OB.observe(op, plan, W[:, :3], W[:, 3], W[:, 4:]))


@pytest.mark.parametrize("example,extra", [
    ("dc_servo_integral.toml", {}),
    ("my_motor_tuned.toml", {"fixedpoint": {"rounding": "floor"}}),
], ids=["integral", "floor"])
def test_other_modules_match_the_model(example, extra):
    """The integral-action preset (its u word, its x[] of the measured states, z kept
    by the controller) and floor rounding (rnd 0, SMMLA): a 500-count encoder and a
    10-bit ADC of ±10 A; random words, any int32 words and a sequence, word for word."""
    raw = tomllib.loads((ROOT / "examples" / example).read_text())
    raw["sensors"] = {"observer_decay_rate": 300.0, "encoder_cpr": 500, "adc_bits": 10,
                      "current_full_scale": 10.0}
    for k, v in extra.items():
        raw.setdefault(k, {}).update(v)
    d = design_servo(config_from_dict(raw))
    plan = plan_servo(d)
    op = plan_observer(plan, d.model, d.observer, resolved_sensors(d.cfg), None)
    assert op.rounding == plan.rounding and op.nx == plan.n_measured == 3
    assert (op.rnd == (0, 0, 0)) == (plan.rounding == "floor")
    batch, run = c_observer(render_with_observer(plan, op, SHA), plan.name)
    for seed, wide in ((4, False), (5, True)):
        X, U, Y = _random_words(op, 20_000, seed, wide)
        assert np.array_equal(batch(X, U, Y), OB.observe(op, plan, X, U, Y))
    rng = np.random.default_rng(6)
    U = rng.integers(-plan.output.sat_q, plan.output.sat_q + 1, 400)
    Y = np.column_stack([np.cumsum(rng.integers(-1, 2, 400)),
                         rng.integers(0, 1 << op.adc_bits, 400)])
    x0 = np.zeros(3, dtype=np.int64)
    ref = OB.run(op, plan, x0, U, Y)
    assert np.array_equal(run(x0, U, Y), ref) and len(np.unique(ref[:, 1])) > 100
