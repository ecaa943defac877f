"""The loop verdicts (tpgen.verify.verdict) on hand-made trajectories and on real C loops
against the plant: settled in a band over the tail window, LIMIT CYCLE, INCONCLUSIVE,
stuck, and the certificate's decay check (issue 20, What to build item 4).

Each test was checked to fail on a broken verdict (the cycle test, the command's dither
rule and the decay check disabled in turn); the old rule (|theta(T)| < |theta0|,
omega(T) small, u(T) off the limit) passed the preset's 30 s cycle and the loop that
cannot move."""

import copy
import dataclasses
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
from scipy.linalg import solve_continuous_lyapunov

from tpgen.codegen.manifest import Module
from tpgen.errors import DesignError
from tpgen.control.simulate import blended_gains
from tpgen.model.servo import servo_matrices
from tpgen.model.config import PRESETS, config_from_dict
from tpgen.pipeline import design_servo, emit_servo
from tpgen.verify.sil import run_sil
from tpgen.verify.verdict import decay_check, judge

ROOT = Path(__file__).resolve().parents[1]
TS = 1e-3
LSB = (2.0 ** -32, 2.0 ** -28, 2.0 ** -26)      # the preset's input words
U_MAX = 22.0


def _judge(x, u=None, **kw):
    x = np.asarray(x, dtype=float)
    u = np.zeros(len(x) - 1) if u is None else u
    return judge(x, u, TS, u_max=U_MAX, lsb=LSB, **kw)


def _decaying(T, rate=5.0, theta0=-0.1):
    t = np.arange(int(round(T / TS)) + 1) * TS
    th = theta0 * np.exp(-rate * t)
    return t, np.column_stack([th, -rate * th, 0.3 * th])


# -- synthetic trajectories --------------------------------------------------------------

def test_a_decaying_run_converges_and_a_short_one_is_inconclusive():
    t, x = _decaying(4.0)
    v = _judge(x)
    assert v.verdict == "converged" and v.passed and v.reason is None
    assert v.band == pytest.approx(1e-3) and v.tail_samples == 801
    # |e| = 0.1 e^(-5t) enters the band at ln(100)/5 = 0.921 s
    assert v.settling_time == pytest.approx(math.log(100) / 5, abs=TS)
    assert str(v) == "converged (band +-0.001 rad, tail 0.801 s = 801 samples)"
    # too short to decide: the old rule passed it (|theta(T)| < |theta0|, omega small)
    t, x = _decaying(0.3)
    v = _judge(x)
    assert v.verdict == "inconclusive" and not v.passed
    assert str(v).startswith("INCONCLUSIVE (needs about ")
    assert "shrinking at 5 1/s" in v.reason
    # the duration it names decides: a run that long converges (estimate: exact decay)
    need = v.summary()["needs_duration_s"]
    assert 0.3 < need < 2.0
    assert _judge(_decaying(need)[1]).verdict == "converged"


def test_a_sustained_oscillation_inside_the_band_is_a_limit_cycle():
    # theta +-1e-4 rad: 10 % of the band, the old rule and a band alone both pass it
    t = np.arange(30001) * TS
    w = 2 * np.pi / 0.75
    x = np.column_stack([1e-4 * np.sin(w * t), 1e-4 * w * np.cos(w * t),
                         0.2 * np.sin(w * t + 1.0)])
    v = _judge(x)
    assert v.verdict == "limit cycle" and not v.passed
    assert v.period == pytest.approx(0.75, rel=0.01)
    assert v.amplitude["theta"] == pytest.approx(1e-4, rel=0.01)
    assert v.amplitude["current"] == pytest.approx(0.2, rel=0.01)
    assert str(v).startswith("LIMIT CYCLE (theta +-0.0001 rad, omega +-0.000838 rad/s, "
                             "i +-0.2 A, period 0.75 s)")
    # the same oscillation decaying (e^-t: 45 % lost between the halves) settles
    xd = x * np.exp(-0.2 * t)[:, None]
    assert _judge(xd).verdict == "converged"
    # below the floor (4 LSB of each word) it is no cycle either
    tiny = np.column_stack([3 * LSB[0] * np.sin(w * t), 3 * LSB[1] * np.cos(w * t),
                            3 * LSB[2] * np.sin(w * t)])
    assert _judge(tiny).verdict == "converged"


def test_a_cycle_in_one_state_only_is_found():
    # the preset's cycle is 0.18 % of theta0 in theta, clear in omega and i: here only
    # the current cycles (theta settles), as a buzz the position would not show
    t, x = _decaying(30.0, rate=1.0)
    x[:, 2] += 0.05 * np.sin(2 * np.pi * 10 * t)
    v = _judge(x)
    assert v.verdict == "limit cycle" and v.period == pytest.approx(0.1, rel=0.01)
    assert v.amplitude["current"] == pytest.approx(0.05, rel=0.02)


def test_a_drift_or_a_staircase_is_no_cycle():
    # a slow monotone approach with quantised steps reverses nowhere: no cycle; the
    # detrended line of a curved drift would look like one
    t = np.arange(20001) * TS
    th = -1e-3 * np.exp(-0.05 * t)               # outside the band, creeping in
    i = np.round(0.3 * np.exp(-0.05 * t) / 1e-5) * 1e-5
    x = np.column_stack([th, 0.05 * -th, i])
    v = _judge(x, scale=0.01)
    assert v.verdict == "inconclusive" and v.amplitude is None


def test_a_command_dithering_by_one_lsb_is_no_cycle():
    # a ramp tracked at constant speed: u toggles between two adjacent words, the
    # current ripples by ~80 LSB of its word (measured on the integral example's ramp);
    # that is the output's quantisation, not a limit cycle. A command swinging by 8 LSB
    # with the same ripple is one (checked: without the command test both are cycles)
    t = np.arange(8001) * TS
    ul = 2.0 ** -16
    sq = (np.floor(t / 0.0031) % 2)                       # 1-LSB toggles
    x = np.column_stack([np.zeros(t.size), np.zeros(t.size), 80 * LSB[2] * (sq - 0.5)])
    kw = dict(u_max=U_MAX, lsb=LSB, u_lsb=ul)
    assert judge(x, 0.7 + ul * sq[:-1], TS, **kw).verdict == "converged"
    v = judge(x, 0.7 + 8 * ul * sq[:-1], TS, **kw)
    assert v.verdict == "limit cycle" and v.period == pytest.approx(0.0062, rel=0.05)


def test_stuck_at_the_limit():
    # u_max = 0.05 V: the loop crawls at 1e-4 rad/s with u held at the limit; the old
    # rule passed it (|theta| shrank, omega small, and u(T) was just below u_max)
    t = np.arange(5001) * TS
    x = np.column_stack([-0.1 + 1e-4 * t, np.full(t.size, 1e-4), np.full(t.size, 0.02)])
    u = np.full(t.size - 1, 0.05)
    v = judge(x, u, TS, u_max=0.05, lsb=LSB, u_lsb=2.0 ** -16)
    assert v.verdict == "stuck" and not v.passed
    assert v.reason.startswith("u held at the limit (+-0.05 V) over the tail")
    # saturated on the way, then released, it converges
    t2, x2 = _decaying(4.0)
    u2 = np.where(t2[:-1] < 0.5, 0.05, 0.01)
    assert judge(x2, u2, TS, u_max=0.05, lsb=LSB).verdict == "converged"
    # at rest outside the band (a friction offset): stuck as well
    th = -0.01 - 0.09 * np.exp(-10 * t)
    x3 = np.column_stack([th, np.gradient(th, TS), np.zeros(t.size)])
    v3 = _judge(x3)
    assert v3.verdict == "stuck" and "steady outside the band" in v3.reason


def test_tracking_with_the_overshoot_at_the_last_instant():
    # a step answered by a damped swing: e(T) = 0 at the end, so the old verdict (|e(T)|
    # within 1 % of the step) said tracked; the tail window is not inside the band
    step = 0.1
    t = np.arange(2001) * TS
    e = -step * np.exp(-2 * t) * np.cos(2 * np.pi * t / 0.8 + 0.5 * np.pi / 2)
    T_zero = t[np.argmin(np.abs(e[1500:])) + 1500]
    t = t[t <= T_zero]
    e = e[:t.size]
    assert abs(e[-1]) < 1e-3 * step
    x = np.column_stack([step + e, np.gradient(e, TS), np.zeros(t.size)])
    v = _judge(x, reference=np.full(t.size, step))
    assert v.verdict == "inconclusive" and not v.passed and v.tracking
    assert v.overshoot == pytest.approx(float(np.max(e)) / step, rel=1e-6)
    assert v.overshoot > 0.1 and v.settling_time > t[-1] - v.tail_s
    # the same swing run long enough settles: tracked, with its settling time
    t = np.arange(8001) * TS
    e = -step * np.exp(-2 * t) * np.cos(2 * np.pi * t / 0.8 + 0.5 * np.pi / 2)
    x = np.column_stack([step + e, np.gradient(e, TS), np.zeros(t.size)])
    v = _judge(x, reference=np.full(t.size, step))
    assert v.verdict == "tracked" and v.settling_time is not None
    assert 1.5 < v.settling_time < math.log(100) / 2 + 0.01


def test_a_non_finite_or_growing_run_diverged():
    t, x = _decaying(2.0)
    x[700:] = np.nan
    v = _judge(x[:701])
    assert v.verdict == "diverged" and v.reason == "state not finite from sample 700 of 700"
    t, x = _decaying(2.0, rate=-1.0)               # growing from theta0
    v = _judge(x)
    assert v.verdict == "diverged" and "not below 0.1 rad" in v.reason


def test_the_decay_check_on_a_synthetic_certificate():
    # V = x'x of x0 e^(-a t): the measured rate is a exactly
    t, x = _decaying(3.0, rate=2.0)
    z = 0.5 * x[:, 0]
    P3, P4 = np.eye(3), np.diag([1.0, 1.0, 1.0, 4.0])
    cert = {"verdict": "certified", "decay_rate": 2.0 / 0.9 * 0.999, "P": P3.tolist()}
    d = decay_check(x, t, cert, LSB)
    assert d["measured_rate"] == pytest.approx(2.0, rel=1e-9) and d["ok"]
    v = _judge(x, certificate=cert)
    assert v.verdict == "converged" and v.decay["ok"]
    # certified faster than the plant decays: the run fails naming both rates
    bad = dict(cert, decay_rate=2.0 / 0.9 * 1.01)
    v = _judge(x, certificate=bad)
    assert v.verdict == "decay too slow" and not v.passed
    assert "V decays at 2 1/s" in v.reason and "certified 2.24 1/s" in v.reason
    # not certified, or no P: nothing claimed, nothing checked
    assert _judge(x, certificate=dict(bad, verdict="not certified")).decay is None
    assert _judge(x, certificate={k: bad[k] for k in ("verdict", "decay_rate")}).decay is None
    # a 4x4 P takes the integrator's values
    d4 = decay_check(x, t, dict(cert, P=P4.tolist()), LSB + (2.0 ** -20,), z=z)
    assert "skipped" not in d4 and d4["measured_rate"] == pytest.approx(2.0, rel=1e-9)


def test_the_decay_floor():
    # V decays at 2 1/s to a stall at 1e-6 of V0 (a quantised loop): above the floor the
    # claim holds, without a floor the stall fails it
    t, x = _decaying(6.0, rate=2.0)
    x[t > 3.0] = x[np.searchsorted(t, 3.0)]
    V0 = float(x[0] @ x[0])
    cert = {"verdict": "certified", "decay_rate": 2.0, "P": np.eye(3).tolist()}
    assert not decay_check(x, t, cert, LSB)["ok"]
    ok = decay_check(x, t, dict(cert, floor=1e-5 * V0), LSB)
    assert ok["ok"] and ok["measured_rate"] == pytest.approx(2.0, rel=1e-3)


# -- real loops: the C module against the plant ---------------------------------------------

def _emit(raw: dict, out: Path) -> Path:
    emit_servo(design_servo(config_from_dict(raw)), "dsp", out, force=True)
    return out


def _example(name: str) -> dict:
    raw = tomllib.loads((ROOT / "examples" / f"{name}.toml").read_text())
    if name == "small_servo":        # as the issue measured it (the example is at 200 now)
        raw["friction"]["sign_gain"] = 500.0
    return raw


def _small_uniform() -> dict:
    """examples/small_servo.toml on its uniform grid of 1000 points: a loop that
    settles in 0.32 s (on the refined grid it cycles)."""
    raw = _example("small_servo")
    raw["tp"]["grid"] = "uniform"
    return raw


def test_the_preset_limit_cycles_at_30s(dsp_dir):
    # the uniform grid misses omega = 0: from about 10 s the C loop circles the origin;
    # the old verdict said converged, PASS (checked: it does on this run)
    r = run_sil(dsp_dir, case="nm-tp", duration=30.0)
    assert r.mismatches == 0 and r.max_du_v <= r.du_bound
    assert r.verdict.verdict == "limit cycle" and not r.passed
    a = r.verdict.amplitude
    assert a["theta"] == pytest.approx(1.76e-4, rel=0.05)
    assert a["omega"] == pytest.approx(1.22e-3, rel=0.05)
    assert a["current"] == pytest.approx(0.236, rel=0.05)
    assert r.verdict.period == pytest.approx(0.77, rel=0.05)
    s = r.summary()
    assert s["verdict"] == "limit cycle" and s["pass"] is False
    assert s["loop"]["period_s"] == r.verdict.period
    assert s["convergence"].startswith("LIMIT CYCLE (theta +-0.000176 rad, omega ")


def test_small_servo_with_101_points_limit_cycles(tmp_path):
    raw = _example("small_servo")
    raw["tp"].update(points=101, grid="uniform")
    r = run_sil(_emit(raw, tmp_path / "small_servo"), duration=2.0)
    assert r.verdict.verdict == "limit cycle" and not r.passed
    assert r.verdict.amplitude["current"] == pytest.approx(6.0, rel=0.05)
    assert r.verdict.period == pytest.approx(1 / 133, rel=0.05)
    # on 1000 uniform points it settles: the verdict passes a good loop
    r = run_sil(_emit(_small_uniform(), tmp_path / "ok"), duration=1.0)
    assert r.verdict.verdict == "converged" and r.passed
    assert r.verdict.settling_time == pytest.approx(0.32, abs=0.02)


def test_small_servo_on_the_refined_grid_limit_cycles(tmp_path):
    # tp.grid = "refined" (the default since the plant gate) on small_servo at sign_gain
    # 500: a ~360 Hz cycle, i +-0.6 A, sustained (0.5976 A from 3 s to 5 s); the example
    # now uses sign_gain 200, where it settles (tests/test_example_guarantees.py)
    raw = _example("small_servo")
    raw["tp"]["grid"] = "refined"
    r = run_sil(_emit(raw, tmp_path / "small_servo"), duration=4.0)
    assert r.verdict.verdict == "limit cycle" and not r.passed
    assert r.verdict.amplitude["current"] == pytest.approx(0.6, rel=0.05)
    assert 1 / r.verdict.period == pytest.approx(357, rel=0.05)


def test_a_loop_that_cannot_move_fails(tmp_path):
    raw = copy.deepcopy(PRESETS["dc-servo"])
    raw["control"]["u_max"] = 0.05
    weak = config_from_dict(raw)
    # tpgen refuses to design it (Kt u_max / Ra = 0.094 N m < Fs = 3.75 N m, issue 22);
    # the verdict must still say so of such a loop (a sweep's heavier friction): the
    # same gains (they do not depend on u_max), emitted with the weak supply
    with pytest.raises(DesignError, match="cannot break away"):
        design_servo(weak)
    d = design_servo(config_from_dict(PRESETS["dc-servo"]))
    d = dataclasses.replace(d, cfg=weak, ctrl=dataclasses.replace(d.ctrl, u_max=0.05))
    emit_servo(d, "dsp", tmp_path / "weak", force=True)
    r = run_sil(tmp_path / "weak", duration=5.0)
    # the old verdict: |theta(T)| = 0.0995 < 0.1 and u(T) one LSB under the limit: PASS
    assert r.verdict.verdict == "stuck" and not r.passed
    assert r.convergence.startswith("STUCK (u held at the limit (+-0.05 V) over the tail")


@pytest.fixture(scope="module")
def integral_uniform(tmp_path_factory):
    raw = _example("dc_servo_integral")
    raw["tp"]["grid"] = "uniform"                 # the example as the issue measured it
    return _emit(raw, tmp_path_factory.mktemp("intu") / "dc_servo_i")


@pytest.mark.parametrize("module", ["preset", "integral"])
def test_step_verdicts_agree_across_durations(module, dsp_dir, integral_uniform):
    # issue 20: the old verdict said tracked / NOT TRACKED / tracked at 0.05 / 0.1 / 0.2 s
    # for the integral example, by where the overshoot was at the last instant
    d = dsp_dir if module == "preset" else integral_uniform
    got = []
    for T in (0.05, 0.1, 0.2):
        v = run_sil(d, case="step", duration=T).verdict
        assert v.verdict == "inconclusive", (T, v.detail)
        assert v.needs_duration > T
        got.append(v.verdict)
    assert len(set(got)) == 1


def test_the_integral_example_cycles_on_the_uniform_grid(integral_uniform):
    r = run_sil(integral_uniform, case="step", duration=5.0)
    assert r.verdict.verdict == "limit cycle" and not r.passed
    assert r.verdict.amplitude["theta"] == pytest.approx(1.9e-5, rel=0.05)
    assert 1 / r.verdict.period == pytest.approx(10.6, rel=0.05)      # about 10 Hz


def _frozen_P(d):
    """A Lyapunov matrix of the loop frozen at omega = 0: H'P + PH = -I."""
    A, B = servo_matrices(d.cfg.servo, 0.0)
    H = A - B @ np.array([blended_gains(d.model, d.ctrl)(0.0)])
    return solve_continuous_lyapunov(H.T, -np.eye(3))


def test_a_certified_module_is_checked_against_its_certificate(tmp_path):
    # a synthetic certificate in the manifest of a module that settles (small_servo):
    # first claiming little (passes, reports the measured rate), then 1.2 x the
    # measured rate / 0.9 (fails, naming both rates); without the check both pass
    d = design_servo(config_from_dict(_small_uniform()))
    out = tmp_path / "small_servo"
    emit_servo(d, "dsp", out)
    P = _frozen_P(d)
    m = Module.from_dir(out).annotate("certificate", {"verdict": "certified",
                                                      "decay_rate": 1e-3, "P": P.tolist(),
                                                      "floor": None})
    r = run_sil(out, duration=1.0)
    dc = r.verdict.decay
    assert r.passed and dc["ok"] and dc["certified_rate"] == 1e-3
    measured = dc["measured_rate"]
    # V = x'Px of A'P + PA = -I decays at x'x / (2 x'Px) at the start: slowly
    assert 1e-3 < measured < 1.0 and dc["samples"] > 1000
    assert r.summary()["loop"]["decay"]["measured_rate"] == measured
    m.annotate("certificate", dict(m.certificate, decay_rate=1.2 * measured / 0.9))
    r = run_sil(out, duration=1.0)
    assert r.verdict.verdict == "decay too slow" and not r.passed
    assert f"V decays at {measured:.3g} 1/s" in r.convergence
    # the linear variant is not what the certificate is about: not checked
    assert run_sil(out, case="lm-lf", duration=1.0).verdict.decay is None
