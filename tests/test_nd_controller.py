"""Two scheduling parameters: one weight table per dimension, weights multiplied.

A synthetic 3-state LPV system scheduled by x0 and x1 (not the servo, whose LPV form
has one parameter), through the same plan, templates and bit-exact model.
"""

import shutil

import numpy as np
import pytest

from tpgen.codegen import bitexact
from tpgen.verify.build import compile_check, load_module
from tpgen.control.design import design
from tpgen.codegen.emit import emit_files, manifest_for_plan
from tpgen.codegen.render import render_plan
from tpgen.codegen.fixedpoint import plan_controller, weight_errors
from tpgen.tp.transform import transform

RANGES = [(-1.0, 1.0), (-2.0, 2.0), (-5.0, 5.0)]


def S(P):
    P = np.atleast_2d(P)
    p1, p2 = P[:, 0], P[:, 1]
    out = np.zeros((len(P), 3, 4))
    out[:, 0, 1] = 1.0
    out[:, 1, 0] = -1.0 - 2.0 * p1 ** 2
    out[:, 1, 1] = -0.5 - 1.0 / (1.0 + 4.0 * p2 ** 2)
    out[:, 1, 2] = 1.0
    out[:, 2, 1] = -5.0
    out[:, 2, 2] = -20.0
    out[:, 2, 3] = 10.0
    return out


S.vectorized = True


@pytest.fixture(scope="module")
def nd(tmp_path_factory):
    model = transform(S, RANGES[:2], [41, 81], hull="cno")
    ctrl = design(model, [-2.0, -5.0, -30.0], u_max=10.0)
    K = ctrl.gains.reshape(-1, 3)
    signals = [{"name": f"x{j}", "unit": "-", "range": r} for j, r in enumerate(RANGES)]
    plan = plan_controller("nd_demo", model, K, sched=[0, 1], signals=signals, u_max=10.0,
                           sample_time=1e-3)
    out = tmp_path_factory.mktemp("nd")
    for target in ("dsp", "host"):
        files = render_plan(plan, target, "0" * 64)
        emit_files(out / target, files, manifest_for_plan(plan, target, files, "0" * 64))
    return model, K, plan, out


def test_plan_has_one_table_per_parameter(nd):
    model, K, plan, _ = nd
    assert model.ranks == (2, 2) and plan.n_vertices == 4 and plan.dims == (2, 2)
    assert len(plan.luts) == 2 and [t.suffix for t in plan.luts] == ["_d0", "_d1"]
    s = plan.lut_summary()
    assert s["bytes"] <= 1024 and s["max_weight_error"] <= 1e-3
    assert plan.vertex_index == ((0, 0), (0, 1), (1, 0), (1, 1))


def test_vertex_weights_are_products_summing_to_one(nd):
    model, K, plan, _ = nd
    rng = np.random.default_rng(0)
    x = np.column_stack([rng.uniform(-1, 1, 5000), rng.uniform(-2, 2, 5000), np.zeros(5000)])
    X = bitexact.saturate_inputs(plan, bitexact.quantize_state(plan, x))
    W = bitexact.vertex_weights(plan, X)
    assert np.all(W.sum(axis=1) == 2 ** 30)                     # exactly ONE
    w0 = bitexact.lut_weights(plan, X[:, 0], 0) / 2.0 ** 30
    w1 = bitexact.lut_weights(plan, X[:, 1], 1) / 2.0 ** 30
    prod = (w0[:, :, None] * w1[:, None, :]).reshape(-1, 4)
    assert np.max(np.abs(W / 2.0 ** 30 - prod)) < 4 * 2.0 ** -28
    for n in range(2):
        pts = rng.uniform(*RANGES[n], 2000)
        assert np.max(weight_errors(plan, model, pts, dim=n)) <= 1e-3


def test_c_equals_bit_exact(nd):
    _, _, plan, out = nd
    m = load_module(out / "dsp")
    rng = np.random.default_rng(1)
    lo = np.array([i.sat_min for i in plan.inputs])
    hi = np.array([i.sat_max for i in plan.inputs])
    X = np.vstack([rng.integers(lo, hi + 1, size=(50_000, 3)),
                   rng.integers(-2 ** 31, 2 ** 31, size=(10_000, 3)),
                   np.array(np.meshgrid(*[[-2 ** 31, -2 ** 30, -1, 0, 1, 2 ** 30 - 1, 2 ** 31 - 1]]
                                        * 3)).reshape(3, -1).T])
    assert np.array_equal(m.step_batch(X), bitexact.step(plan, X))


def test_c_against_the_float_tp_law(nd):
    model, K, plan, out = nd
    m = load_module(out / "dsp")
    rng = np.random.default_rng(2)
    x = np.column_stack([rng.uniform(*r, 20_000) for r in RANGES])
    uc = m.step_batch(bitexact.quantize_state(plan, x)) * 2.0 ** -plan.output.frac_bits
    w = model.weights_batch(x[:, :2])
    W = (w[0][:, :, None] * w[1][:, None, :]).reshape(len(x), -1)
    uf = np.clip(-np.einsum("mr,rj,mj->m", W, K, x), -10, 10)
    assert np.max(np.abs(uc - uf)) <= plan.du_bound
    # the double-precision host build has the same tables, so only their layout error
    # remains: inside the same bound, and closer than the fixed-point build
    h = load_module(out / "host")
    dh = np.max(np.abs(h.step_batch(x) - uf))
    assert 0 < dh <= plan.du_bound


@pytest.mark.parametrize("cc", ["gcc", "clang", "arm-none-eabi-gcc"])
def test_strict_compile(nd, cc):
    if shutil.which(cc) is None:
        pytest.skip(f"{cc} not installed")
    _, _, _, out = nd
    arm = ("-mcpu=cortex-m4", "-mthumb") if cc.startswith("arm") else ()
    for target in ("dsp",) if arm else ("dsp", "host"):
        compile_check(out / target, cc=cc, extra=("-Wsign-conversion",) + arm)


def test_arm_dsp_path_equals_bit_exact(nd):
    pytest.importorskip("unicorn")
    if shutil.which("arm-none-eabi-gcc") is None:
        pytest.skip("arm-none-eabi-gcc not installed")
    from tpgen.target.target_cost import count_step_instructions
    _, _, plan, out = nd
    X = np.random.default_rng(4).integers(-2 ** 31, 2 ** 31, size=(200, 3))
    r = count_step_instructions(out / "dsp", X.tolist())
    assert np.array_equal(np.asarray(r["outputs"]), bitexact.step(plan, X))
    assert r["max"] < 200
