"""Friction models against hand-computed values, including p's limit at ω = 0."""

import math
import warnings

import numpy as np
import pytest

from tpgen.model.friction import (FRICTION_MODELS, Friction, equivalent_viscosity,
                            friction_torque, smooth_sign)


def test_smooth_sign_is_eq15_without_overflow():
    w = np.array([-10.0, -1.5, -0.001, 0.0, 0.002, 3.0])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        s = smooth_sign(w, 500.0)
    # 2/(1+e^(-500w)) - 1 evaluated where it does not overflow
    for wi, si in zip(w, s):
        if wi > -1.4:
            assert si == pytest.approx(2.0 / (1.0 + math.exp(-500.0 * wi)) - 1.0, abs=1e-15)
    assert s[0] == -1.0 and s[3] == 0.0
    assert list(smooth_sign(w, None)) == [-1, -1, -1, 0, 1, 1]


@pytest.mark.parametrize("w, want", [
    # stribeck-lorentz, Fc=1, Fs=3, Fv=0.5, ws=0.2, k=500:
    # tau = (1 + 2/(1+(w/0.2)^2)) tanh(250 w) + 0.5 w
    (0.1, (1 + 2 / 1.25) * math.tanh(25.0) + 0.05),
    (-0.4, -((1 + 2 / 5.0) * math.tanh(100.0) + 0.2)),
    (0.001, (1 + 2 / (1 + 0.005 ** 2)) * math.tanh(0.25) + 0.0005),
])
def test_stribeck_lorentz_torque(w, want):
    fr = Friction("stribeck-lorentz", Fc=1.0, Fs=3.0, Fv=0.5, ws=0.2)
    assert friction_torque(fr, w) == pytest.approx(want, rel=1e-14)


def test_stribeck_exp_torque_and_exponent():
    fr = Friction("stribeck-exp", Fc=1.0, Fs=3.0, Fv=0.5, ws=0.2, delta=2.0, sign_gain=None)
    # (1 + 2 exp(-(0.1/0.2)^2)) * 1 + 0.05
    assert friction_torque(fr, 0.1) == pytest.approx(1 + 2 * math.exp(-0.25) + 0.05)
    fr1 = Friction("stribeck-exp", Fc=1.0, Fs=3.0, Fv=0.0, ws=0.2, delta=1.0, sign_gain=None)
    assert friction_torque(fr1, -0.2) == pytest.approx(-(1 + 2 * math.exp(-1.0)))


def test_coulomb_viscous_power_law():
    fr = Friction("coulomb-viscous", Fc=0.5, Fv=2.0, delta=0.5, sign_gain=None)
    assert friction_torque(fr, 4.0) == pytest.approx(0.5 + 2.0 * 2.0)
    assert friction_torque(fr, -4.0) == pytest.approx(-4.5)


def test_coulomb_static_friction_at_rest_balances_load():
    fr = Friction("coulomb", Fc=1.0, Fs=1.5, sign_gain=None)
    tau = friction_torque(fr, np.array([0.0, 0.0, 0.0, 2.0]), applied=np.array([0.7, -3.0, 2.0, 9.0]))
    assert list(tau) == [0.7, -1.5, 1.5, 1.0]


def test_viscous():
    fr = Friction("viscous", Fv=0.3)
    assert friction_torque(fr, -2.0) == pytest.approx(-0.6)
    assert np.all(equivalent_viscosity(fr, 2.0, [-1.0, 0.0, 5.0]) == -0.15)


@pytest.mark.parametrize("model", ["stribeck-lorentz", "stribeck-exp"])
def test_p_limit_at_zero_is_exact(model):
    fr = Friction(model, Fc=1.0, Fs=3.0, Fv=0.5, ws=0.2, delta=1.5, sign_gain=500.0)
    J = 2.0
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        p0 = equivalent_viscosity(fr, J, 0.0)
        near = equivalent_viscosity(fr, J, 1e-9)
    assert p0 == pytest.approx(-(0.5 + 250.0 * 3.0) / J, rel=1e-15)
    assert near == pytest.approx(p0, rel=1e-9)


def test_p_matches_definition_away_from_zero():
    w = np.array([-3.0, -0.05, 0.0029, 0.7])
    for model in FRICTION_MODELS:
        fr = Friction(model, Fc=1.0, Fs=2.0, Fv=0.4, ws=0.3, delta=1.3)
        assert np.allclose(equivalent_viscosity(fr, 1.7, w),
                           -friction_torque(fr, w) / (1.7 * w), rtol=1e-12)


def test_p_limit_exact_sign_is_minus_inf_without_warning():
    fr = Friction("coulomb", Fc=1.0, Fs=1.0, sign_gain=None)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        p = equivalent_viscosity(fr, 1.0, np.array([0.0, 2.0]))
    assert p[0] == -np.inf and p[1] == -0.5
    fr = Friction("coulomb-viscous", Fc=0.0, Fv=1.0, delta=2.0, sign_gain=None)
    assert equivalent_viscosity(fr, 1.0, 0.0) == 0.0        # |w|^(d-1) -> 0
