"""The closed loop SIL, PIL and HIL share (tpgen.verify.loop): the driver, the prepared
loop and its judgement, and the reports' text."""

import json
import math

import numpy as np
import pytest

from tpgen.codegen import bitexact
from tpgen.target.pil_loop import HilReport, PilReport
from tpgen.verify.loop import closed_loop, prepare_loop, verdict_lines
from tpgen.verify.sil import run_sil
from tests.conftest import ROOT


def _quantize(x):
    return [int(math.floor(v * 256 + 0.5)) for v in x]


def test_driver_against_a_hand_written_loop():
    step = lambda w: -(w[0] // 2) - w[1]                  # noqa: E731 - integer law
    advance = lambda x, u: (x[0] + 0.01 * x[1], x[1] + u)  # noqa: E731 - a double integrator
    run = closed_loop(step, advance, _quantize, (1.0, 0.0), 50, 1 / 256)
    x, X, U = (1.0, 0.0), [], []
    for _ in range(50):
        w = _quantize(x)
        X.append(w)
        U.append(step(w))
        x = advance(x, U[-1] / 256)
    assert run.samples == 50
    assert run.x_words.tolist() == X and run.u_words.tolist() == U
    assert tuple(run.x[-1]) == x


def test_driver_stops_at_a_non_finite_state():
    calls = []

    def advance(x, u):
        calls.append(u)
        return (math.nan,) if len(calls) == 3 else (x[0] + u,)
    seen = []
    run = closed_loop(lambda w: 1, advance, _quantize, (0.0,), 10, 1.0,
                      progress=lambda d, t: seen.append((d, t)), progress_every=1)
    assert run.samples == 3 and len(run.u_words) == 3 and len(calls) == 3
    assert np.isnan(run.x[3, 0]) and np.all(np.isnan(run.x[4:]))
    assert run.x[:3, 0].tolist() == [0.0, 1.0, 2.0]
    assert seen[0] == (0, 10)


# -- the prepared loop SIL, PIL and HIL share (ClosedLoop) --------------------------------


@pytest.fixture(scope="module")
def idir(tmp_path_factory):
    """examples/dc_servo_integral.toml emitted (dsp): a module with integral action."""
    from tpgen.model.config import load_config
    from tpgen.pipeline import design_servo, emit_servo, plan_servo
    d = design_servo(load_config(str(ROOT / "examples" / "dc_servo_integral.toml")))
    out = tmp_path_factory.mktemp("loop_int") / "dc_servo_i"
    emit_servo(d, "dsp", out, plan=plan_servo(d))
    return out


def test_a_ramp_loop_sends_the_reference_words_and_tracks_by_the_error(dsp_dir):
    loop = prepare_loop(dsp_dir, "ramp", 0.01)
    Ts, rate = loop.sample_time, loop.cfg.simulation.ramp
    f = loop.plan.inputs[0].frac_bits
    assert loop.steps == round(0.01 / Ts) and not loop.integral and loop.tracking
    assert loop.r_words.tolist() == [math.floor(rate * k * Ts * 2 ** f + 0.5)
                                     for k in range(loop.steps)]
    q = loop.quantizer()                # the regulation module gets x_0 = θ − θ_ref(k Ts)
    assert q((0.0, 0.0, 0.0))[0] == 0                             # k = 0: θ_ref = 0
    assert q((rate * Ts, 0.0, 0.0))[0] == 0                       # k = 1: on the ramp
    assert q((0.0, 0.0, 0.0))[0] == -loop.r_words[2]              # k = 2: behind it
    assert loop.quantizer()((rate * Ts, 0.0, 0.0))[0] == loop.r_words[1]   # a fresh count
    reg = prepare_loop(dsp_dir, "nm-tp", 0.01)
    assert not reg.r_words.any() and reg.x0 == tuple(reg.cfg.simulation.x0)
    assert reg.scale == max(abs(reg.x0[0]), 1e-3)
    with pytest.raises(ValueError, match="unknown case 'open-loop'"):
        prepare_loop(dsp_dir, "open-loop", 0.01)


def test_the_bit_exact_model_stepping_the_loop_reproduces_sil(dsp_dir):
    # only the controller's step differs between SIL, PIL and HIL: the Python bit-exact
    # model in its place runs the C loop's words and states exactly
    sil = run_sil(dsp_dir, case="step", duration=0.01, plant="python")
    loop = prepare_loop(dsp_dir, "step", 0.01)
    advance, name = loop.plant_stepper("python")
    run = loop.run(lambda k, w, r: int(bitexact.step(loop.plan, [w])[0]), advance)
    assert name == "python-rk4" and run.samples == sil.steps
    np.testing.assert_array_equal(run.x_words, sil.x_words)
    np.testing.assert_array_equal(run.u_words, sil.u_words)
    np.testing.assert_array_equal(run.x, sil.x)
    check = loop.judge(run)
    assert check.mismatches == 0 and check.verdict.verdict == sil.verdict.verdict
    assert check.max_du_float_v == sil.max_du_v
    assert check.info == {k: sil.info[k] for k in check.info}
    assert set(check.info) == {"reference", "final_theta_ref", "final_abs_error"}


def test_the_compiled_and_the_python_plant_step_alike(dsp_dir):
    loop = prepare_loop(dsp_dir, "nm-tp", 0.01)
    (fc, nc), (fp, np_) = loop.plant_stepper("compiled"), loop.plant_stepper("python")
    assert (nc, np_) == ("compiled", "python-rk4")
    x = loop.x0
    for u in (3.0, -5.0, 0.5):
        xc, xp = fc(x, u), fp(x, u)
        np.testing.assert_allclose(xc, xp, rtol=1e-12, atol=1e-15)
        x = xp
    lin = prepare_loop(dsp_dir, "lm-lf", 0.01)
    assert lin.plant_stepper("auto")[1] == "python-rk4"         # the linear plant
    fl = lin.plant_stepper()[0]
    assert fl(lin.x0, 1.0) != fp(lin.x0, 1.0)


def test_judge_counts_a_wrong_output_and_a_wrong_integrator_word(idir):
    loop = prepare_loop(idir, "step", 0.005)
    assert loop.integral and loop.r_words.any()
    tr = loop.module.tracker()
    zs = []

    def controller(k, w, r):
        assert r == (int(loop.r_words[k]),)                      # (x, r) with integral action
        zs.append(tr.z())
        return tr.step(w, r)
    run = loop.run(controller, loop.plant_stepper("python")[0])
    zs.append(tr.z())
    clean, read = loop.judge(run), loop.judge(run, zs)
    assert clean.mismatches == read.mismatches == 0
    # the sequence model's integrator is the module's; only the one after the run is
    # known to a reader of the controller (SIL), not to PIL and HIL
    assert clean.info == read.info and clean.info["final_integrator"] != 0.0
    bad_u = run.u_words.copy()
    bad_u[3] += 2
    check = loop.judge(type(run)(x=run.x, x_words=run.x_words, u_words=bad_u,
                                 samples=run.samples))
    assert (check.u_mismatches, check.z_mismatches, check.max_du_exact_lsb) == (1, 0, 2)
    bad_z = list(zs)
    bad_z[4] += 1
    check = loop.judge(run, bad_z)
    assert (check.u_mismatches, check.z_mismatches, check.mismatches) == (0, 1, 1)


def _report(**kw):
    r = {"case": "step", "module": "m", "board": "mps2-an386", "qemu_machine": "mps2-an386",
         "steps": 100, "steps_per_second": 1234.4, "mismatches": 0, "max_abs_du_lsb": 0,
         "instructions_per_step": {"min": 49, "mean": 55.0, "max": 68, "n": 9},
         "flash_bytes": 9000, "ram_bytes": 3000, "elf": "a.elf", "hex": "a.hex",
         "bin": "a.bin",
         "retries": 2, "faults": {"timeout": 1, "corrupt reply": 1},
         "latency_s": {"median": 4e-4, "p99": 2.5e-3, "max": 0.012},
         "final_state": {"theta": 0.0999}, "final_theta_ref": 0.1, "final_abs_error": 1e-4,
         "loop": {"verdict": "tracked", "text": "TRACKED", "settling_time_s": 0.05,
                  "band_rad": 0.001, "overshoot": 0.02, "decay": None}, "pass": True,
         "plant_friction": "the design's (smooth sign, sign_gain 500 s/rad)"}
    r.update(kw)
    return r


def test_the_reports_print_the_run():
    lines = verdict_lines(_report())
    assert lines == ["  reference: theta_ref(T) 0.1 rad, |error(T)| 0.0001 rad",
                     "  settling time 0.05 s (band +-0.001 rad), overshoot 2 %",
                     "  loop: TRACKED", "  PASS"]
    pil = PilReport(_report()).format().splitlines()
    assert pil[:4] == [
        "PIL step (m) on mps2-an386 (qemu mps2-an386): 100 steps, 1234 steps/s",
        "  mismatches vs bit-exact model: 0 (max |du| 0 LSB)",
        "  step: 49/55.0/68 instructions; flash 9000 B, RAM 3000 B",
        "  link: 2 retries (corrupt reply 1, timeout 1); round trip median 400 us, 99 % "
        "2.5 ms, max 12 ms"]
    assert pil[4:] == ["  plant friction: the design's (smooth sign, sign_gain 500 s/rad)",
                       "  final theta 0.0999 rad"] + lines
    stray = PilReport(_report(stray_rejections=2)).format().splitlines()[3]
    assert stray.endswith("max 12 ms; 2 stray CRC rejections ignored")
    assert list(json.loads(PilReport(_report()).to_json()))[:3] == ["steps", "mismatches",
                                                                     "max_abs_du_lsb"]
    hil = dict(_report(), port="/dev/ttyACM0", baud=921600, cycle_counter=False,
               target={"module": "m", "model_sha256_prefix": "ab", "board": "b",
                       "clock": "25 MHz"}, target_cycles=None, link_rate_hz=400.0,
               wire_rate_hz=2000.0, controller_rate_hz=20000.0, real_time=False)
    text = HilReport(hil).format()
    assert ("  the link sustains 400 Hz (1 / 99 % round trip, at most 2 kHz at 921600 baud); "
            "the controller runs at 20 kHz: not real time (host-clocked run)") in text
    assert "the link sustains" not in HilReport(hil, link_rate_hz=None).format()
