"""The polytope's inclusion of the plant and the frozen plant loop: the gate of `tpgen
emit` (issue 20). Each test fails on the code before the gate: the preset emitted with
exit 0 and no record of its unstable equilibrium."""

import copy
import json

import numpy as np
import pytest

from tpgen.model.config import PRESETS, config_from_dict, load_config
from tpgen.model.servo import servo_lpv
from tpgen.pipeline import design_servo, plan_servo, plant_check, plant_gate
from tpgen.control.plantloop import UNSAFE_FLAG, plant_loop_check
from tpgen.errors import DesignError
from tpgen.tp.inclusion import hull_excess, polytope_inclusion

from .conftest import ROOT, toml_of

P0 = -9425.629290431367          # the preset's p(0) = -(Fv + 250 Fs)/J [1/s]


def _preset(**tp):
    raw = copy.deepcopy(PRESETS["dc-servo"])
    raw["tp"].update(tp)
    return raw


@pytest.fixture(scope="module")
def refined():
    return design_servo(config_from_dict(_preset(grid="refined")))


def test_hull_excess_is_the_distance_in_one_and_two_dimensions():
    seg = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
    exc, size, d = hull_excess(seg, np.array([[1, 0, 0], [-1, 0, 0], [3, 4, 0], [1, 0, 2]]))
    assert d == 1 and size == 2.0
    assert exc.tolist() == pytest.approx([0.0, 1.0, np.hypot(1, 4), 2.0])
    tri = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    exc, _, d = hull_excess(tri, np.array([[0.2, 0.2], [-0.5, 0.3], [1.0, 1.0]]))
    assert d == 2
    assert exc.tolist() == pytest.approx([0.0, 0.5, 1 / np.sqrt(2)])


def test_nd_inclusion_finds_the_corner_outside():
    def S(P):                                   # S(p) = [[p1, p2 p1]] on [-1, 1]^2
        P = np.asarray(P, dtype=float)
        return np.stack([P[:, 0], P[:, 1] * P[:, 0]], axis=1)[:, None, :]
    box = np.array([[[a, b]] for a in (-1.0, 1.0) for b in (-1.0, 1.0)])
    assert polytope_inclusion(S, box, [(-1, 1), (-1, 1)]).holds
    small = 0.5 * box                           # the square [-0.5, 0.5]^2: corners leave it
    r = polytope_inclusion(S, small, [(-1, 1), (-1, 1)])
    assert not r.holds and r.dimension == 2
    assert r.worst_excess == pytest.approx(np.hypot(0.5, 0.5))
    assert [abs(v) for v in r.worst_point] == [1.0, 1.0]
    assert r.points > 100_000


def test_the_uniform_preset_leaves_its_polytope_at_omega_zero(preset):
    r = polytope_inclusion(servo_lpv(preset.cfg.servo), preset.model.vertices,
                           preset.model.domain)
    assert not r.holds
    assert r.worst_point == [0.0]
    a22 = preset.model.vertices[..., 1, 1].ravel()
    assert r.worst_excess == pytest.approx(a22.min() - P0, rel=1e-9)    # 3186.6 [1/s]


def test_the_refined_preset_contains_the_plant(refined):
    r = polytope_inclusion(servo_lpv(refined.cfg.servo), refined.model.vertices,
                           refined.model.domain)
    assert r.holds and r.worst_excess == 0.0
    assert refined.model.vertices[..., 1, 1].min() == pytest.approx(P0, rel=1e-12)


def test_the_preset_plant_loop_is_unstable_at_the_equilibrium(preset):
    c = plant_loop_check(preset)
    assert c.continuous_at == 0.0
    assert c.continuous_max_real == pytest.approx(252.08, abs=0.05)
    assert c.equilibrium["sampled_max_abs_eig"] > 1.0
    assert not c.stable


def test_the_table_gains_are_the_interpolated_gains(refined):
    """The module's quantised weight table blends within its weight error of the model."""
    table = plant_check(refined, plan_servo(refined))
    interp = plant_check(refined)
    assert table.gains == "table" and table.stable and interp.stable
    assert table.continuous_max_real == pytest.approx(interp.continuous_max_real, rel=0.05)
    assert table.continuous_max_real < 0 and table.sampled_max_abs < 1


def test_gate_names_the_grid_for_the_preset(preset):
    with pytest.raises(DesignError) as e:
        plant_gate(preset, plant_loop_check(preset))
    assert e.value.key == "tp.grid"
    assert 'tp.grid = "refined"' in e.value.message and UNSAFE_FLAG in e.value.message
    w = plant_gate(preset, plant_loop_check(preset), unsafe=True)
    assert w[0].startswith(f"emitted with {UNSAFE_FLAG}")


def test_a_coarse_uniform_grid_blames_the_weights(tmp_path):
    """small_servo at 101 points: unstable inside the polytope (the weights between its
    coarse grid points are not the plant's coordinates): the grid, not the poles."""
    raw = load_config(str(ROOT / "examples" / "small_servo.toml")).raw
    raw = copy.deepcopy(raw)
    raw["tp"].update(points=101, grid="uniform")
    d = design_servo(config_from_dict(raw))
    c = plant_loop_check(d)
    assert not c.stable and c.continuous_max_real > 100
    with pytest.raises(DesignError) as e:
        plant_gate(d, c)
    assert e.value.key == "tp.grid" and "weights miss the plant" in e.value.message


def test_config_grid_defaults_to_refined_but_uniform_for_the_exact_sign():
    raw = copy.deepcopy(PRESETS["dc-servo"])
    del raw["tp"]["grid"]
    assert config_from_dict(raw).tp.grid == "refined"
    raw["friction"]["sign"] = "exact"
    raw["tp"]["points"] = 1000
    assert config_from_dict(raw).tp.grid == "uniform"
    assert load_config("dc-servo").tp.grid == "uniform"      # the paper's, explicitly


def test_cli_emit_of_the_preset_exits_2_naming_the_grid(cli, tmp_path):
    out = tmp_path / "m"
    r = cli("emit", "--target", "dsp", "-o", out)
    assert r.returncode == 2, r.stderr
    line, = r.stderr.strip().splitlines()
    assert line.startswith("tpgen: error: tp.grid: the plant's closed loop is unstable at "
                           "omega = 0 rad/s")
    assert 'set tp.grid = "refined"' in line and UNSAFE_FLAG in line
    assert not out.exists()


def test_cli_emit_with_the_override_records_the_risk(cli, tmp_path):
    out = tmp_path / "m"
    r = cli("emit", "--target", "dsp", "-o", out, UNSAFE_FLAG)
    assert r.returncode == 0, r.stderr
    assert f"warning: emitted with {UNSAFE_FLAG}: the plant's closed loop is unstable" \
        in r.stderr
    m = json.loads((out / "manifest.json").read_text())
    pc = m["plant_check"]
    assert pc["override"] == UNSAFE_FLAG and pc["stable"] is False
    assert pc["continuous"]["at"] == 0.0 and pc["continuous"]["max_real_eig"] > 250
    assert pc["gains"] == "table"
    inc = m["certificate"]["inclusion"]
    assert inc["holds"] is False and inc["worst_point"] == [0.0]
    assert inc["worst_excess"] == pytest.approx(3186.63, abs=0.01)


def test_cli_design_warns_with_the_key_and_keeps_the_paper(cli):
    r = cli("design", "--json")
    assert r.returncode == 0
    rep = json.loads(r.stdout)
    assert any(w.endswith("[tp.grid]") and "unstable at omega = 0" in w
               for w in rep["warnings"])
    assert rep["plant"]["stable"] is False
    assert rep["certificate"]["inclusion"]["holds"] is False
    assert [round(v["A"][1][1], 1) for v in rep["vertices"]] == [-20.2, -6239.0]
    assert rep["gains"][1][0] == pytest.approx([94.6970, 359.0732, -4.0345], abs=1e-4)


def test_integral_example_on_the_uniform_grid_is_refused(cli, tmp_path):
    """dc_servo_integral on the paper's grid: equilibrium Re λ ≈ +207 (issue 20)."""
    raw = copy.deepcopy(load_config(str(ROOT / "examples" / "dc_servo_integral.toml")).raw)
    raw["tp"]["grid"] = "uniform"
    d = design_servo(config_from_dict(raw))
    c = plant_loop_check(d)
    assert c.equilibrium["continuous_max_real_eig"] == pytest.approx(207.29, abs=0.05)
    p = tmp_path / "i.toml"
    p.write_text(toml_of(raw))
    r = cli("emit", p, "--target", "dsp", "-o", tmp_path / "m")
    assert r.returncode == 2 and "tp.grid" in r.stderr


def test_the_overridden_preset_limit_cycles_in_sil(cli, tmp_path):
    """issue 20, Done when: with the override the module is written, and a 30 s SIL run
    on the plant reports the limit cycle and exits non-zero (it said PASS before)."""
    out = tmp_path / "m"
    assert cli("emit", "--target", "dsp", "-o", out, UNSAFE_FLAG).returncode == 0
    r = cli("sil", out, "--duration", "30")
    assert r.returncode == 1, r.stdout + r.stderr
    assert "loop: LIMIT CYCLE (theta +-0.000176 rad" in r.stdout and "FAIL" in r.stdout
