"""[fixedpoint] weight_tol: the weight table is the smallest layout whose max weight
error, measured bit-exactly, is within the user's budget; a tighter budget gives a
larger and more accurate table."""

from __future__ import annotations

import copy
import json
import tomllib

import numpy as np
import pytest

from tpgen.codegen import bitexact
from tpgen.codegen.fixedpoint import (LUT_MAX_BYTES, WEIGHT_TOL, make_plan, plan_controller,
                                      weight_errors)
from tpgen.errors import ConfigError, FixedPointError
from tpgen.model.config import PRESETS, config_from_dict
from tpgen.pipeline import design_servo

from .conftest import GOLDEN, ROOT, toml_of

TOLS = (1e-2, 3e-3, 1e-3, 3e-4, 1e-4, 3e-5, 1e-5)
PRESET_RANGES = {"theta": [-0.2, 0.2], "omega": [-4.0, 4.0], "current": [-12.35, 12.35]}


def _with_tol(raw: dict, tol: float | None) -> dict:
    raw = copy.deepcopy(raw)
    fp = raw.setdefault("fixedpoint", {})
    if tol is not None:
        fp["weight_tol"] = tol
    return raw


def _small_servo_raw() -> dict:
    """small_servo on its former uniform grid: the budgets down to 3e-4 fit 4 KiB there
    (on the refined grid, dense at the peak of p(omega), 3e-4 does not)."""
    raw = tomllib.loads((ROOT / "examples" / "small_servo.toml").read_text())
    raw["tp"]["grid"] = "uniform"
    return raw


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    return design_servo(config_from_dict(_small_servo_raw()))


def _plans(d, raw, ranges):
    return [make_plan(config_from_dict(_with_tol(raw, t)), d.model, d.ctrl, ranges)
            for t in TOLS]


@pytest.mark.parametrize("value, match", [
    (0, "must be > 0"), (-1e-3, "must be > 0"), (0.2, r"outside the accepted range \[0, 0.1\]"),
    ("1e-3", "must be a number"), (True, "must be a number"), (float("nan"), "finite"),
])
def test_bad_weight_tol_is_refused_naming_the_key(value, match):
    with pytest.raises(ConfigError, match=match) as e:
        config_from_dict(_with_tol(PRESETS["dc-servo"], value))
    assert e.value.key == "fixedpoint.weight_tol"


def test_bad_weight_tol_exits_2_with_one_line(cli, tmp_path):
    raw = _with_tol(PRESETS["dc-servo"], 0.5)
    p = tmp_path / "c.toml"
    p.write_text(toml_of(raw))
    r = cli("design", p)
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.strip().splitlines() == [r.stderr.strip()]
    assert "fixedpoint.weight_tol" in r.stderr


def test_the_default_is_not_written_into_the_model(preset):
    """A config that does not set weight_tol keeps its model hash (the golden modules'),
    and one that sets the default explicitly plans the same table."""
    cfg = config_from_dict(copy.deepcopy(PRESETS["dc-servo"]))
    assert cfg.fixedpoint.weight_tol == WEIGHT_TOL == 1e-3
    assert "weight_tol" not in cfg.raw.get("fixedpoint", {})
    golden = json.loads((GOLDEN / "dc_servo" / "dsp" / "manifest.json").read_text())
    assert cfg.sha256() == golden["model_sha256"]
    assert golden["plan"]["weight_tol"] == 1e-3 and golden["lut"]["weight_tol"] == 1e-3
    explicit = config_from_dict(_with_tol(PRESETS["dc-servo"], 1e-3))
    assert explicit.sha256() != cfg.sha256()
    a = make_plan(cfg, preset.model, preset.ctrl, PRESET_RANGES)
    b = make_plan(explicit, preset.model, preset.ctrl, PRESET_RANGES)
    assert a.lut == b.lut and a.block == b.block


def test_the_preset_table_within_the_default_budget(plan):
    """The published figure: at most 256 bytes at a max weight error of at most 1e-3."""
    lut = plan.lut
    assert lut.weight_tol == 1e-3 and lut.bytes <= 256
    assert lut.max_weight_error <= 1e-3
    s = plan.lut_summary()
    assert s["bytes"] == lut.bytes and s["points"] == lut.rows and s["weight_tol"] == 1e-3


def _assert_budget_and_monotone(plans):
    sizes = [p.lut.bytes for p in plans]
    errors = [p.lut.max_weight_error for p in plans]
    for tol, p in zip(TOLS, plans):
        assert p.lut.weight_tol == tol and p.lut.max_weight_error <= tol, tol
    assert sizes == sorted(sizes) and sizes[-1] > sizes[0]       # tighter: larger
    assert errors == sorted(errors, reverse=True)                # tighter: more accurate
    assert all(s <= LUT_MAX_BYTES for s in sizes)
    return sizes, errors


def test_preset_budget_held_and_monotone(preset):
    plans = _plans(preset, PRESETS["dc-servo"], PRESET_RANGES)
    sizes, errors = _assert_budget_and_monotone(plans)
    # a loose budget packs a row into one word, a tight one needs the wide rows
    assert plans[0].lut.row_format == "packed16" and plans[-1].lut.row_format == "wide32"
    print("\npreset weight tables:", ", ".join(f"{t:g}: {s} B / {e:.2g}"
                                               for t, s, e in zip(TOLS, sizes, errors)))


def test_small_servo_budget_held_and_monotone(small):
    ranges = {k: v for k, v in _small_servo_raw()["fixedpoint"].items()
              if isinstance(v, list)}
    plans = _plans(small, _small_servo_raw(), ranges)
    sizes, errors = _assert_budget_and_monotone(plans)
    print("\nsmall_servo weight tables:", ", ".join(f"{t:g}: {s} B / {e:.2g}"
                                                    for t, s, e in zip(TOLS, sizes, errors)))


@pytest.mark.parametrize("tol", [3e-3, 1e-4])
def test_the_reported_error_is_the_measured_maximum(preset, tol):
    """An independent scan — 1 M random reachable words and every word within 20 LSB of
    each cell end and grid point — finds nothing above the reported error plus the
    slack, and the reported error is attained."""
    p = make_plan(config_from_dict(_with_tol(PRESETS["dc-servo"], tol)), preset.model,
                  preset.ctrl, PRESET_RANGES)
    lut, inp = p.lut, p.inputs[1]
    lsb = 2.0 ** -inp.frac_bits
    cells = np.concatenate([lut.row_start, np.asarray(lut.row_end) + 1]) * lsb
    knots = np.concatenate([preset.model.grid[0], cells, -cells - lsb])
    near = (np.round(knots / lsb)[:, None] + np.arange(-20, 21)[None, :]).ravel() * lsb
    w = np.concatenate([np.random.default_rng(4).uniform(inp.min, inp.max, 1_000_000), near])
    w = w[(w >= inp.min) & (w <= inp.max)]
    got = float(np.max(weight_errors(p, preset.model, w)))
    assert lut.max_weight_error - 1e-12 <= got <= lut.max_weight_error + lut.rounding_slack


@pytest.mark.parametrize("tol", [1e-2, 1e-3, 1e-4])
def test_du_bound_holds_for_every_budget(preset, tol):
    """|u_C − u_float| ≤ du_bound (the bit-exact model is the C) on random states, and a
    looser budget's bound grows with its table's error."""
    from tpgen.verify.sil import float_control_batch
    p = make_plan(config_from_dict(_with_tol(PRESETS["dc-servo"], tol)), preset.model,
                  preset.ctrl, PRESET_RANGES)
    rng = np.random.default_rng(11)
    lo = np.array([i.min for i in p.inputs])
    hi = np.array([i.max for i in p.inputs])
    x = lo + (hi - lo) * rng.random((100_000, 3))
    x[:20_000, 1] *= 0.02                             # and many near zero velocity
    u_c = bitexact.step(p, bitexact.quantize_state(p, x)) * 2.0 ** -p.output.frac_bits
    u_f = float_control_batch(preset.model, preset.ctrl, x)
    assert np.max(np.abs(u_c - u_f)) <= p.du_bound
    assert p.du_bound > p.lut.max_weight_error          # the table's error is in it


def test_a_wide_row_module_is_bit_exact(tmp_path):
    """A budget below what the packed rows can hold (their quantisation is ~5e-5):
    wide32 rows (SMMLAR interpolation), C equal to the bit-exact model."""
    from tpgen.pipeline import emit_servo
    from tpgen.verify.build import compile_check, load_module
    from .test_generated_c import STRICT, extreme_words, random_words
    raw = _with_tol(PRESETS["dc-servo"], 2e-5)
    raw["fixedpoint"].update(PRESET_RANGES)
    emit_servo(design_servo(config_from_dict(raw)), "dsp", tmp_path / "w")
    m = load_module(tmp_path / "w")
    plan = m.module.plan
    assert plan.lut.row_format == "wide32" and plan.lut.max_weight_error <= 2e-5
    X = np.vstack([random_words(plan, 50_000, 3), extreme_words(plan)])
    assert np.array_equal(m.step_batch(X), bitexact.step(plan, X))
    for cc in ("gcc", "clang"):
        import shutil
        if shutil.which(cc):
            compile_check(tmp_path / "w", cc=cc, extra=STRICT)


def test_a_budget_no_table_reaches_names_weight_tol(preset, cli, tmp_path):
    with pytest.raises(FixedPointError) as e:
        make_plan(config_from_dict(_with_tol(PRESETS["dc-servo"], 1e-8)), preset.model,
                  preset.ctrl, PRESET_RANGES)
    assert e.value.key == "fixedpoint.weight_tol"
    assert "no weight table of omega" in e.value.message and "closest" in e.value.message
    raw = _with_tol(PRESETS["dc-servo"], 1e-8)
    raw["fixedpoint"].update(PRESET_RANGES)
    p = tmp_path / "tight.toml"
    p.write_text(toml_of(raw))
    r = cli("emit", p, "--target", "dsp", "-o", tmp_path / "m")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    assert "fixedpoint.weight_tol" in r.stderr


@pytest.mark.parametrize("tol", [0.0, -1.0, 0.5, float("inf")])
def test_plan_controller_checks_weight_tol(preset, tol):
    K = preset.ctrl.gains[:, 0, :]
    signals = [{"name": n, "unit": u, "range": PRESET_RANGES[n]}
               for n, u in zip(("theta", "omega", "current"), ("rad", "rad/s", "A"))]
    with pytest.raises(FixedPointError) as e:
        plan_controller("m", preset.model, K, sched=[1], signals=signals, u_max=22.0,
                        sample_time=5e-5, weight_tol=tol)
    assert e.value.key == "fixedpoint.weight_tol"
