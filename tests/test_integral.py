"""Integral action: the augmented design, the integrator's fixed-point format, the
bit-exact sequence model (issue 10, item 1)."""

import numpy as np
import pytest

from tpgen.codegen import bitexact
from tpgen.codegen.fixedpoint import INTEGRAL_NAME, integral_range, make_plan
from tpgen.codegen.plan import FixedPointPlan
from tpgen.control.design import design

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
    # the error is formed in int64 and saturated: x − r never wraps
    e = bitexact.error_words(iplan, [2 ** 31 - 1, -2 ** 31], [-2 ** 31, 2 ** 31 - 1])
    assert e.tolist() == [2 ** 30 - 1, -2 ** 30]
