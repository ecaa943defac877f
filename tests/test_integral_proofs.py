"""Integral action in the fixed-point proofs (issue 20, item 6): the tracking error has
its own format, so du_bound covers every (θ, θ_ref) pair of θ's words, and
``<name>_bumpless`` gives the next command exactly.

The narrow-θ case is examples/dc_servo_integral.toml with ``[fixedpoint] theta =
[-0.01, 0.01]``: θ in Q36, whose word holds ±0.0156 rad, while θ − θ_ref reaches ±0.02.

How each test was seen to fail (the code broken once, then restored):

* e clipped again (``<name>_error`` returning ``ssat31(ssat31(a) − ssat31(b))``, and
  ``bitexact.error_words`` the same): the direct test's max |u_C − u_float| rose to
  18.7 V and the closed loop's to 3.16 V, against du_bound 0.241 V (with the fix:
  0.0018 V and 0.0036 V);
* the former bumpless (slope probed at z = 2^24, then one division; C and model
  alike): misses of up to 33 LSB on the grid and on the random words, where the tests
  ask for 0;
* the C's error formed as before (``a − b`` in int64, then sat31) against today's
  model: the C's u, z and bumpless words differ from the bit-exact model's (every
  test but the format's fails).
"""

import tomllib

import numpy as np
import pytest

from tpgen.codegen import bitexact
from tpgen.codegen.emit import emit_servo
from tpgen.codegen.fixedpoint import make_plan
from tpgen.codegen.plan import FixedPointPlan
from tpgen.control.design import control_law_batch
from tpgen.model.config import config_from_dict
from tpgen.model.servo import SCHED
from tpgen.pipeline import design_servo
from tpgen.verify.build import load_module
from tpgen.verify.compiled import CompiledPlant, plant_module_dir
from tpgen.verify.loop import closed_loop
from tests.conftest import ROOT

EXAMPLE = ROOT / "examples" / "dc_servo_integral.toml"
NARROW = [-0.01, 0.01]           # θ's declared range [rad]


@pytest.fixture(scope="module")
def narrow(tmp_path_factory):
    """(designed servo, plan, loaded dsp module) of the narrow-θ integral case."""
    raw = tomllib.loads(EXAMPLE.read_text())
    raw["fixedpoint"] = {"theta": NARROW}
    d = design_servo(config_from_dict(raw))
    plan = make_plan(d.cfg, d.model, d.ctrl)
    out = tmp_path_factory.mktemp("narrow") / d.cfg.name
    emit_servo(d, "dsp", out, plan=plan)
    m = load_module(out)
    assert m.module.plan == plan
    return d, plan, m


def _u_float(d, plan, E, XW, Z):
    """The float law (saturated) at e [rad], the measured words' ω, i and the C's z."""
    f = [i.frac_bits for i in plan.inputs]
    V = np.column_stack([E, XW[:, 1] * 2.0 ** -f[1], XW[:, 2] * 2.0 ** -f[2],
                         np.asarray(Z) * 2.0 ** -f[3]])
    return control_law_batch(d.model, d.ctrl, V[:, list(SCHED)], V)[:, 0]


def _c_steps(m, XW, RW, Z):
    """u of one C step per row, each from its own state with the integrator Z[k]."""
    x, r = m.ffi.new("int32_t[]", 3), m.ffi.new("int32_t[]", 1)
    fn = getattr(m.lib, f"{m.name}_step")
    U = np.empty(len(XW), dtype=np.int64)
    for k in range(len(XW)):
        st = m.new_state()
        st.z = int(Z[k])
        for j in range(3):
            x[j] = int(XW[k, j])
        r[0] = int(RW[k])
        U[k] = fn(st, x, r)
    return U


def test_the_error_has_its_own_format(narrow):
    """e = sat31(θ) − sat31(θ_ref): θ's fractional bits in a full int32 word that holds
    every difference of two θ words, and the declared difference range."""
    _, plan, _ = narrow
    th, e = plan.inputs[0], plan.integral.error
    assert (th.declared_min, th.declared_max) == tuple(NARROW)
    assert e.frac_bits == th.frac_bits and e.word_bits == 32
    assert (e.sat_min, e.sat_max) == (th.sat_min - th.sat_max, th.sat_max - th.sat_min)
    assert e.max >= NARROW[1] - NARROW[0] > th.max          # the difference leaves θ's word
    assert plan.law_inputs[0] == e and plan.law_inputs[1:] == plan.inputs[1:]
    assert plan.bounds.input_words[0] == 2 ** 31 - 1          # the proof covers e's word
    assert FixedPointPlan.from_dict(plan.to_dict()) == plan


def test_du_bound_holds_where_the_difference_leaves_thetas_format(narrow):
    """One C step per row, θ and θ_ref words (extremes and random) whose difference
    exceeds θ's word (|θ − θ_ref| > 2^30 LSB), z chosen so that u mostly stays off the
    limit: |u_C − u_float| ≤ du_bound, and the C equals the bit-exact model."""
    d, plan, m = narrow
    th, z = plan.inputs[0], plan.inputs[3]
    rng = np.random.default_rng(20)
    n = 6000
    lo, hi = th.sat_min, th.sat_max
    T = rng.integers(lo, hi + 1, n)
    T[:4] = [hi, lo, hi, lo]
    R = np.where(T >= 0, rng.integers(lo, 1, n), rng.integers(0, hi + 1, n))
    R[:4] = [lo, hi, lo + 1, hi - 1]
    keep = np.abs(T - R) > 2 ** 30
    T, R = T[keep], R[keep]
    n = len(T)
    om, cu = plan.inputs[1:3]
    XW = np.column_stack([T, rng.integers(om.sat_min, om.sat_max, n) // 2 ** 10,
                          rng.integers(cu.sat_min, cu.sat_max, n) // 2 ** 6])
    XW[:8, 1:] = [[om.sat_max, cu.sat_min]] * 4 + [[om.sat_min, cu.sat_max]] * 4
    E = (T - R) * 2.0 ** -th.frac_bits
    # z that puts the linear law near a random command in ±0.8 u_max
    f = [i.frac_bits for i in plan.inputs]
    V = np.column_stack([E, XW[:, 1] * 2.0 ** -f[1], XW[:, 2] * 2.0 ** -f[2], np.zeros(n)])
    W = d.model.weights_batch(V[:, [SCHED[0]]])[0]
    Kp = W @ d.ctrl.gains.reshape(len(W[0]), -1)
    target = rng.uniform(-0.8, 0.8, n) * plan.u_max
    zf = (-target - np.sum(Kp[:, :3] * V[:, :3], axis=1)) / Kp[:, 3]
    Z = np.clip(np.round(zf * 2.0 ** f[3]), z.sat_min, z.sat_max).astype(np.int64)
    U = _c_steps(m, XW, R, Z)
    law = np.column_stack([bitexact.error_words(plan, T, R), XW[:, 1:], Z])
    assert np.array_equal(U, bitexact.step(plan, law))
    du = np.abs(U * 2.0 ** -plan.output.frac_bits - _u_float(d, plan, E, XW, Z))
    unsat = np.abs(U) < plan.output.sat_q
    assert n > 2000 and unsat.sum() > n // 2            # most rows off the limit
    assert np.max(np.abs(E)) > 1.25 * th.max             # far beyond θ's word
    print(f"\nnarrow theta, one step per row: max |du| {np.max(du):.3g} V, du_bound "
          f"{plan.du_bound:.4g} V")
    assert np.max(du) <= plan.du_bound, (np.max(du), plan.du_bound)


def test_du_bound_holds_in_a_closed_loop_with_a_reversing_reference(narrow):
    """The C loop on the nonlinear plant (the compiled plant of SIL), θ_ref = +9 mrad
    and then −9 mrad: after the reversal θ − θ_ref ≈ 18 mrad exceeds θ's word (15.6
    mrad). u and z equal the bit-exact sequence, and |u_C − u_float| ≤ du_bound."""
    d, plan, m = narrow
    th = plan.inputs[0]
    Ts = d.cfg.control.sample_time
    steps = 16_000                                      # 0.8 s
    flip = 8_000
    ref = np.where(np.arange(steps) < flip, 0.009, -0.009)
    RW = bitexact.to_words(ref, th.frac_bits)
    tr = m.tracker()
    zs = []

    def step(w):
        zs.append(tr.z())
        return tr.step(w, (int(RW[len(zs) - 1]),))
    q = bitexact.scalar_quantizer(plan)
    advance = CompiledPlant.load(plant_module_dir(d.cfg)).stepper()
    run = closed_loop(step, advance, lambda x: q(x)[:3], (0.0, 0.0, 0.0), steps,
                      2.0 ** -plan.output.frac_bits)
    assert run.samples == steps
    Z = np.asarray(zs, dtype=np.int64)
    Ub, Zb = bitexact.run(plan, run.x_words, RW)
    assert np.array_equal(Ub, run.u_words) and np.array_equal(Zb, Z)
    E = run.x[:steps, 0] - ref
    assert np.max(np.abs(run.x[:steps, 0])) <= NARROW[1]     # θ stays in its range
    assert np.max(np.abs(run.x_words[:, 0] - RW)) > 2 ** 30     # e beyond θ's word
    du = np.abs(run.u_words * 2.0 ** -plan.output.frac_bits
                - _u_float(d, plan, E, run.x_words, Z))
    print(f"\nnarrow theta, closed loop: max |e| {np.max(np.abs(E)):.4g} rad, max |du| "
          f"{np.max(du):.3g} V, du_bound {plan.du_bound:.4g} V")
    assert np.max(du) <= plan.du_bound, (np.max(du), plan.du_bound)


def _grid(plan, rng):
    """States, references and commands: every word's ends, halves, ±1 and 0; small ω
    and i words too (where z can compensate the state); commands at and beyond ±U and
    random ones; a few state and reference words beyond the 31-bit range (any int32)."""
    th, om, cu = plan.inputs[:3]
    U = plan.output.sat_q

    def ends(inp, small):
        s = inp.sat_max // small
        return [inp.sat_min, -s, 0, s, inp.sat_max]
    t = [th.sat_min, th.sat_min // 2, -1, 0, 1, th.sat_max // 2, th.sat_max]
    w = ends(om, 2 ** 12) + [int(rng.integers(om.sat_min, om.sat_max)) // 2 ** 12]
    cmd = [-U, -1, 0, 1, U, -2 ** 31, 2 ** 31 - 1] + rng.integers(-U, U + 1, 2).tolist()
    G = np.array(np.meshgrid(t, w, ends(cu, 2 ** 8), t, cmd,
                             indexing="ij")).reshape(5, -1).T
    G[::97, 0] = 2 ** 31 - 1
    G[::89, 3] = -2 ** 31
    return G


def test_bumpless_gives_the_command_exactly(narrow):
    """``<name>_bumpless`` over a grid of states, references and commands (extremes
    included): the C's z equals ``bitexact.bumpless`` word for word, the next C step
    equals the bit-exact one, and it gives the command clamped to ±U exactly wherever
    the z that gives it lies in the integrator's range (the proof of
    :func:`tpgen.codegen.bitexact.bumpless`). Where z saturates, the ideal z (exact
    rational arithmetic) lies beyond the end it took."""
    d, plan, m = narrow
    G = _grid(plan, np.random.default_rng(7))
    tr = m.tracker()
    zi = plan.inputs[3]
    U = plan.output.sat_q
    hit = sat = 0
    for x0, x1, x2, r, u in G.tolist():
        x = [x0, x1, x2]
        tr.bumpless(x, (r,), u)
        z = tr.z()
        assert z == bitexact.bumpless(plan, x, r, u), (x, r, u)
        got = tr.step(x, (r,))
        assert got == int(bitexact.run(plan, [x], [r], z0=z)[0][0])
        want = min(max(u, -U), U)
        row = [int(bitexact.error_words(plan, [x0], [r])[0]), x1, x2]
        acc0 = int(bitexact.law_accumulator(plan, [row + [0]])[0])
        kz = int(bitexact.law_accumulator(plan, [row + [1]])[0]) - acc0
        assert kz != 0                                   # every vertex uses z
        ideal = (want * 2 ** 32 + 2 ** 31 - plan.rnd32 - acc0) / kz
        if zi.sat_min < z < zi.sat_max:
            assert got == want, (x, r, u, got)
            hit += 1
        else:
            assert ideal > zi.sat_max - 0.5 if z == zi.sat_max else ideal < zi.sat_min + 0.5
            sat += 1
    assert hit > 0.35 * len(G) and sat > 0               # both cases met (41 %: hits)


@pytest.mark.parametrize("rounding", ["nearest", "floor"])
def test_bumpless_on_the_shipped_example_and_random_words(tmp_path, rounding):
    """The shipped example (default ranges; both roundings: the accumulator's target
    moves by bump_center) on random in-range words: the command is hit exactly (0 LSB)
    on every row where z is not saturated."""
    raw = tomllib.loads(EXAMPLE.read_text())
    raw["fixedpoint"] = {"rounding": rounding}
    d = design_servo(config_from_dict(raw))
    plan = make_plan(d.cfg, d.model, d.ctrl)
    assert plan.integral.bump_center == (1 << 31) - plan.rnd32
    emit_servo(d, "dsp", tmp_path / "m", plan=plan)
    tr = load_module(tmp_path / "m").tracker()
    rng = np.random.default_rng(3)
    U = plan.output.sat_q
    misses, hit = [], 0
    for _ in range(3000):
        x = [int(v) // 2 ** int(rng.integers(0, 12)) for v in rng.integers(-2 ** 30, 2 ** 30, 3)]
        r = int(rng.integers(-2 ** 30, 2 ** 30)) // 2 ** int(rng.integers(0, 12))
        u = int(rng.integers(-U, U + 1))
        tr.bumpless(x, (r,), u)
        z = tr.z()
        assert z == bitexact.bumpless(plan, x, r, u)
        if plan.inputs[3].sat_min < z < plan.inputs[3].sat_max:
            misses.append(abs(tr.step(x, (r,)) - u))
            hit += 1
    assert hit > 1500 and max(misses) == 0
