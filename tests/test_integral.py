"""Integral action: the augmented design, the integrator's fixed-point format, the
bit-exact sequence model (issue 10, item 1)."""

import copy
import dataclasses
import json
import tomllib

import numpy as np
import pytest

from tpgen.codegen import bitexact
from tpgen.codegen.fixedpoint import INTEGRAL_NAME, integral_range, make_plan
from tpgen.codegen.plan import FixedPointPlan
from tpgen.control.design import design
from tpgen.control.simulate import (Reference, blended_gains, plant_function, run_case,
                                   simulate_tracking)
from tpgen.errors import ConfigError
from tpgen.model.config import PRESETS, config_from_dict, load_config
from tpgen.pipeline import design_servo
from tpgen.verify.build import compile_check, load_module
from tpgen.verify.sil import run_sil, run_sweep
from tests.conftest import ROOT, run_cli

EXAMPLE = ROOT / "examples" / "dc_servo_integral.toml"

POLES = [-3.0, -5.0, -1750.0, -2500.0]


@pytest.fixture(scope="module")
def ictrl(preset):
    return design(preset.model, POLES, 22.0, integral=True)


@pytest.fixture(scope="module")
def iplan(preset, ictrl):
    return make_plan(preset.cfg, preset.model, ictrl)


def test_the_integrator_is_the_last_input_with_its_own_format(iplan, ictrl):
    assert iplan.nx == 4 and iplan.n_measured == 3
    z = iplan.inputs[-1]
    assert z.name == INTEGRAL_NAME and z.unit == "rad s"
    kz = ictrl.gains.reshape(-1, 4)[:, 3]
    lo, hi = integral_range(kz, 22.0)
    assert (z.declared_min, z.declared_max) == (lo, hi)
    assert hi == pytest.approx(1.5 * 22.0 / np.min(np.abs(kz)))
    # holds the range with one guard bit, no wasted bit
    assert z.max >= hi and hi * 2.0 ** (z.frac_bits + 1) > 2 ** 30
    g = iplan.integral
    assert g.error_of == 0 and 2 ** 30 <= g.dz_mul < 2 ** 31
    want = iplan.sample_time * 2.0 ** (z.frac_bits - iplan.inputs[0].frac_bits)
    assert g.dz_mul * 2.0 ** -g.dz_shift == pytest.approx(want, rel=2 ** -30)
    assert g.dz_rnd == 1 << (g.dz_shift - 1)          # rounding = nearest
    assert FixedPointPlan.from_dict(iplan.to_dict()) == iplan


def test_regulation_plans_have_no_integral_key(plan):
    assert plan.integral is None and "integral" not in plan.to_dict()
    assert plan.n_measured == plan.nx == 3


def test_bit_exact_sequence_integrates_only_while_unsaturated(iplan):
    g = iplan.integral
    n = 50
    x = np.zeros((n, 3), dtype=np.int64)
    e_word = 1 << 20                                   # θ error of 2^20 LSB (Q32: 2.4e-4 rad)
    x[:, 0] = e_word
    U, Z = bitexact.run(iplan, x, np.zeros(n, dtype=np.int64))
    dz = (e_word * g.dz_mul + g.dz_rnd) >> g.dz_shift
    assert dz > 0 and np.all(np.abs(U) < iplan.output.sat_q)
    assert np.array_equal(Z, np.arange(n) * dz)        # z_k = k·dz: integrates
    # each u is the stateless law at (e, ω, i, z_k)
    assert np.array_equal(U, bitexact.step(iplan, np.column_stack([x, Z])))
    # a huge error saturates u: the integrator holds (no windup)
    x[:, 0] = 2 ** 30 - 1
    U, Z = bitexact.run(iplan, x, np.zeros(n, dtype=np.int64), z0=12345)
    assert np.all(np.abs(U) == iplan.output.sat_q) and np.all(Z == 12345)
    # x and r saturate to 31 bits, then e = x − r in its own 32-bit word: never clips
    e = bitexact.error_words(iplan, [2 ** 31 - 1, -2 ** 31], [-2 ** 31, 2 ** 31 - 1])
    assert e.tolist() == [2 ** 31 - 1, -(2 ** 31 - 1)]


# -- the generated C ----------------------------------------------------------------------

@pytest.fixture(scope="module")
def imodule(tmp_path_factory):
    """examples/dc_servo_integral.toml emitted (dsp) and loaded."""
    d = tmp_path_factory.mktemp("int") / "dc_servo_i"
    r = run_cli("emit", EXAMPLE, "--target", "dsp", "-o", d)
    assert r.returncode == 0, r.stderr
    return load_module(d)


def test_c_sequences_equal_the_bit_exact_model(imodule):
    """Random measured words and references (half of them small, so u is unsaturated
    and z moves): u and the integrator before every step equal, sample for sample."""
    plan = imodule.module.plan
    rng = np.random.default_rng(5)
    n = 40_000
    X = rng.integers(-2 ** 31, 2 ** 31, (n, 3))
    R = rng.integers(-2 ** 31, 2 ** 31, n)
    X[: n // 2] //= 2 ** 12
    R[: n // 2] //= 2 ** 12
    U, Z = imodule.run_ref(X, R)
    Ub, Zb = bitexact.run(plan, X, R)
    assert np.array_equal(U, Ub) and np.array_equal(Z, Zb)
    assert len(np.unique(Z)) > 1000 and np.any(np.abs(U) < plan.output.sat_q)


def test_bumpless_transfer(imodule):
    plan = imodule.module.plan
    tr = imodule.tracker()
    for x, r, u in (([0, 0, 0], 1000, 500_000), ([12345, -4567, 890], -2 ** 20, -300_000),
                    ([2 ** 31 - 1, 0, 0], 0, 0)):
        tr.bumpless(x, (r,), u)
        assert tr.z() == bitexact.bumpless(plan, x, r, u)
        got = tr.step(x, (r,))
        if abs(tr.z()) < 2 ** 30 - 1:           # within the integrator's range
            U = plan.output.sat_q                # exact, the command clamped to ±U
            assert got == min(max(u, -U), U), (x, r, u, got)


@pytest.mark.parametrize("cc", ["gcc", "clang", "arm-none-eabi-gcc"])
def test_the_integral_module_compiles_strict(imodule, cc):
    extra = ("-Wsign-conversion",) + (("-mcpu=cortex-m4", "-mthumb")
                                       if cc.startswith("arm") else ())
    compile_check(imodule.manifest_dir, cc=cc, extra=extra)


# -- closed loop -------------------------------------------------------------------------

@pytest.mark.parametrize("case", ["step", "ramp", "nm-tp"])
def test_sil_tracks_with_zero_steady_state_error(imodule, case):
    """8 s: the C loop equals the bit-exact model (u and z), follows its float
    reference, and ends within 2e-5 rad of the reference (the regulation preset ends
    2.3e-3 rad off: friction holds it without integral action)."""
    r = run_sil(imodule.manifest_dir, case=case, duration=8.0)
    assert r.passed and r.mismatches == 0 and r.max_du_v <= r.du_bound
    err = r.info.get("final_abs_error", abs(r.x[-1, 0]))
    assert err < 2e-5, err
    assert r.max_dtheta < 1e-5


def test_the_regulation_controller_does_not_track_a_step(dsp_dir):
    r = run_sil(dsp_dir, case="step", duration=8.0)
    assert r.mismatches == 0 and not r.converged and not r.passed
    assert r.info["final_abs_error"] > 2e-3          # stiction: 2.3e-3 rad short


def test_steady_state_error_far_below_nm_tp(preset):
    """The published NM case at 8 s: with integral action the offset is > 100 times
    smaller than NM-TP's."""
    cfg = load_config(EXAMPLE)
    d = design_servo(cfg)
    reg = run_case(preset.cfg, preset.model, preset.ctrl, "nm-tp", sampled=True)
    integ = run_case(cfg, d.model, d.ctrl, "nm-tp", sampled=True)
    assert abs(reg.x[-1, 0]) > 2e-3
    assert abs(integ.x[-1, 0]) < abs(reg.x[-1, 0]) / 100


def test_no_windup_after_saturation():
    """A 1 rad step saturates u for 0.17 s: the integrator holds while it does, and the
    overshoot is 4 % — integrating through the saturation (windup) overshoots by 29 %."""
    cfg = load_config(EXAMPLE)
    d = design_servo(cfg)
    cfg = dataclasses.replace(cfg, simulation=dataclasses.replace(cfg.simulation, step=1.0))
    r = run_case(cfg, d.model, d.ctrl, "step", duration=4.0, sampled=True)
    sat = np.abs(r.u[:-1]) >= cfg.control.u_max
    assert sat.sum() > 3000                              # saturated for > 0.15 s
    dz = np.diff(r.integrator)
    assert np.all(dz[sat] == 0) and np.any(dz[~sat] != 0)
    assert np.max(r.x[:, 0]) < 1.06                      # overshoot < 6 %
    assert abs(r.x[-1, 0] - 1.0) < 1e-4
    wound = simulate_tracking(plant_function(cfg.servo), blended_gains(d.model, d.ctrl),
                              cfg.control.u_max, (0.0, 0.0, 0.0), Reference("step", size=1.0),
                              4.0, integral=True, sampled=True, sample_time=5e-5,
                              anti_windup=False)
    assert np.max(wound.x[:, 0]) > 1.2                   # what anti-windup prevents


def test_sweep_of_an_integral_module(imodule):
    # 4 s: the loop settles in about 2 s on the nominal plant; on runs 1 and 2 (friction
    # x1.11 and x1.20) it cycles (u +-0.15 V and +-0.44 V, sustained to 20 s): issue 20
    s = run_sweep(imodule.manifest_dir, 3, duration=4.0)
    assert s.mismatches == 0 and s.verdicts == {"converged": 1, "limit cycle": 2}
    assert [n for n, _ in s.failures] == [1, 2]
    assert all(why.startswith("LIMIT CYCLE (theta +-") for _, why in s.failures)


# -- config and CLI ---------------------------------------------------------------------

def test_integral_needs_four_poles_and_its_own_range_key(tmp_path):
    raw = tomllib.loads(EXAMPLE.read_text())
    raw["control"]["poles"] = raw["control"]["poles"][:3]
    with pytest.raises(ConfigError, match="needs 4 poles") as e:
        config_from_dict(raw)
    assert e.value.key == "control.poles"
    raw = tomllib.loads(EXAMPLE.read_text())
    raw["control"]["integral"] = "yes"
    with pytest.raises(ConfigError, match="true or false"):
        config_from_dict(raw)
    raw = copy.deepcopy(PRESETS["dc-servo"])
    raw["fixedpoint"] = {"integral": [-1.0, 1.0]}
    with pytest.raises(ConfigError, match="only with control.integral"):
        config_from_dict(raw)
    raw = tomllib.loads(EXAMPLE.read_text())
    raw["fixedpoint"] = {"integral": [-0.05, 0.05]}
    p = make_plan(*(lambda d: (d.cfg, d.model, d.ctrl))(design_servo(config_from_dict(raw))))
    assert (p.inputs[-1].declared_min, p.inputs[-1].declared_max) == (-0.05, 0.05)


def test_cli_step_and_sweep_options(imodule, cli):
    r = cli("simulate", EXAMPLE, "--case", "ramp", "--sampled", "--duration", "2", "--json")
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["reference"]["theta"] == pytest.approx(0.2) and s["abs_theta_error"] < 1e-4
    r = cli("sil", imodule.manifest_dir, "--case", "step", "--duration", "3")
    assert r.returncode == 0 and "loop: tracked" in r.stdout and "reference:" in r.stdout
    for opt in (("--case", "nm-lf"), ("--plant", "python")):
        r = cli("sil", imodule.manifest_dir, "--sweep", "2", *opt)
        assert r.returncode == 2 and r.stderr.startswith(f"tpgen: error: {opt[0]}: not used")
        assert len(r.stderr.strip().splitlines()) == 1
