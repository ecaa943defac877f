"""One reference for each piece of physics and law; every fast path is held to it.

* friction: :data:`tpgen.model.friction.FRICTION_MODELS` is the one table (parameters and
  formula) that config validation and the plant's documentation read;
  :func:`tpgen.model.friction.friction_torque` is the reference, the scalar fast path
  :func:`tpgen.control.simulate.scalar_friction` agrees with it to ``FRICTION_RTOL`` and the C
  plant agrees with the scalar path bit for bit;
* the TP law: :func:`tpgen.control.design.control_law` is the reference,
  :func:`tpgen.control.design.control_law_batch`, :func:`tpgen.verify.sil.float_control_batch` and
  :func:`tpgen.control.simulate.tp_controller` agree with it to ``LAW_RTOL`` of the size of
  the sum they saturate (inside and outside the domain, on and beside the grid points).

All inputs are seeded.
"""

import copy
import dataclasses
import math
import shutil
import subprocess

import numpy as np
import pytest

from tpgen.cbuild import CFLAGS
from tpgen.model.config import PRESETS, config_from_dict, load_config
from tpgen.control.design import TPController, control_law, control_law_batch
from tpgen.errors import ConfigError
from tpgen.model.friction import FRICTION_MODELS, Friction, friction_torque, scalar_friction
from tpgen.pipeline import design_servo
from tpgen.codegen.plant import render_plant
from tpgen.model.servo import SCHED, STATE_NAMES
from tpgen.verify.sil import float_control_batch
from tpgen.control.simulate import tp_controller
from tpgen.tp.transform import transform

from .conftest import ROOT

# measured: ≤ 6e-16 (numpy's and libm's tanh/exp/pow differ by a few ulp)
FRICTION_RTOL = 1e-13
# relative to Σ_j max_r |K_rj| |x_j|, the size of the sum before saturation
LAW_RTOL = 1e-12

PARAMS = {"Fc": 1.0, "Fs": 2.5, "Fv": 0.4, "ws": 0.03, "delta": 1.7}
SIGNS = {"smooth": 500.0, "exact": None}


def _velocities(seed=0, n=20_000):
    """Seeded ω of every scale (10⁻⁹ to 10² rad/s, both signs) and ±0."""
    rng = np.random.default_rng(seed)
    w = rng.standard_normal(n) * 10.0 ** rng.uniform(-9.0, 2.0, n)
    return np.concatenate([w, [0.0, -0.0, PARAMS["ws"], -PARAMS["ws"], 1e3, -1e3]])


def _friction_cfg(model: str, sign: str, name: str = "fr_test", delta: float | None = None):
    raw = copy.deepcopy(PRESETS["dc-servo"])
    vals = dict(PARAMS, **({} if delta is None else {"delta": delta}))
    raw["name"] = name
    raw["friction"] = {"model": model, "sign": sign,
                       **{k: vals[k] for k in FRICTION_MODELS[model].params}}
    return config_from_dict(raw)


# -- friction: the one table -----------------------------------------------------------

def test_friction_table_names_friction_fields_only():
    fields = {f.name for f in dataclasses.fields(Friction)}
    for model, spec in FRICTION_MODELS.items():
        assert set(spec.params) <= fields, model
        assert len(set(spec.params)) == len(spec.params), model
        assert spec.formula, model


@pytest.mark.parametrize("model", list(FRICTION_MODELS))
def test_config_takes_the_parameters_of_the_table(model):
    spec = FRICTION_MODELS[model]
    base = copy.deepcopy(PRESETS["dc-servo"])
    base["friction"] = {"model": model, **{k: PARAMS[k] for k in spec.required}}
    config_from_dict(base)                                   # required only: accepted
    base["friction"].update({k: PARAMS[k] for k in spec.optional})
    config_from_dict(base)                                   # with the optional ones
    for k in spec.required:                                  # each required one: missing
        raw = copy.deepcopy(base)
        del raw["friction"][k]
        with pytest.raises(ConfigError) as e:
            config_from_dict(raw)
        assert e.value.key == f"friction.{k}"
    for k in set(PARAMS) - set(spec.params):                 # an unused one: unknown key
        raw = copy.deepcopy(base)
        raw["friction"][k] = PARAMS[k]
        with pytest.raises(ConfigError) as e:
            config_from_dict(raw)
        assert e.value.key == f"friction.{k}"


@pytest.mark.parametrize("model", list(FRICTION_MODELS))
def test_plant_header_prints_the_formula_of_the_table(model):
    cfg = _friction_cfg(model, "smooth")
    h = render_plant(cfg)[f"{cfg.name}_plant.h"].decode()
    assert f" *   tau_f    = {FRICTION_MODELS[model].formula}\n" in h


# -- friction: the scalar fast path and the C plant against the reference ----------------

@pytest.mark.parametrize("sign", list(SIGNS))
@pytest.mark.parametrize("model, delta", [(m, d) for m in FRICTION_MODELS
                                          for d in ((0.6, 1.0, 2.3)
                                                    if "delta" in FRICTION_MODELS[m].params
                                                    else (1.0,))])
def test_scalar_friction_matches_friction_torque(model, delta, sign):
    fr = Friction(model, **dict(PARAMS, delta=delta), sign_gain=SIGNS[sign])
    w = _velocities()
    ref = friction_torque(fr, w)
    tau = scalar_friction(fr)
    fast = np.array([tau(float(x)) for x in w])
    assert np.all(np.isfinite(ref))
    nz = ref != 0.0
    assert np.array_equal(fast == 0.0, ~nz)                  # zero exactly where it is
    rel = np.abs(fast[nz] - ref[nz]) / np.abs(ref[nz])
    assert rel.max() <= FRICTION_RTOL
    assert np.array_equal(np.sign(fast), np.sign(w))          # it opposes motion
    # ω = 0 (either zero): no torque with either sign, in both
    for z in (0.0, -0.0):
        assert tau(z) == 0.0 and friction_torque(fr, z) == 0.0


def test_scalar_friction_is_a_wrong_formula_detector():
    # the tolerance catches a fast path whose ws is off by 1e-9 (relative)
    fr = Friction("stribeck-lorentz", **PARAMS)
    w = _velocities(seed=1, n=2000)
    ref = friction_torque(fr, w)
    wrong = np.array([scalar_friction(dataclasses.replace(fr, ws=fr.ws * (1 + 1e-9)))(x)
                      for x in w])
    nz = ref != 0.0
    assert np.max(np.abs(wrong[nz] - ref[nz]) / np.abs(ref[nz])) > FRICTION_RTOL


@pytest.mark.skipif(shutil.which("gcc") is None, reason="needs gcc")
def test_c_plant_friction_is_the_scalar_path_bit_for_bit(tmp_path):
    """The C plant's tau (templates/plant.c.j2) for every model and both signs: equal to
    :func:`scalar_friction` bit for bit (the two plants are one), so within
    ``FRICTION_RTOL`` of the reference; 0 at ω = 0."""
    cases, lines = [], ["#include <stdio.h>", "#include <stdlib.h>"]
    for model in FRICTION_MODELS:
        for sign in SIGNS:
            cfg = _friction_cfg(model, sign, name=f"fr{len(cases)}")
            for fn, b in render_plant(cfg).items():
                (tmp_path / fn).write_bytes(b)
            lines.append(f'#include "{cfg.name}_plant.c"')
            cases.append(cfg)
    lines.append("int main(int argc, char **argv)\n{\n    double w, t;\n"
                 "    const int c = argc > 1 ? atoi(argv[1]) : -1;")
    for i, cfg in enumerate(cases):
        n = cfg.name
        lines.append(f"    if (c == {i}) {{\n        {n}_plant_params_t p;\n"
                     f"        {n}_plant_default_params(&p);\n"
                     f"        while (fread(&w, sizeof w, 1, stdin) == 1) {{\n"
                     f"            t = {n}_plant_tau(&p, w);\n"
                     f"            fwrite(&t, sizeof t, 1, stdout);\n        }}\n    }}")
    lines.append("    return 0;\n}\n")
    (tmp_path / "tau.c").write_text("\n".join(lines))
    r = subprocess.run(["gcc", *CFLAGS, "tau.c", "-o", "tau", "-lm"], cwd=tmp_path,
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    w = _velocities(seed=2, n=100_000)
    for i, cfg in enumerate(cases):
        fr = cfg.servo.friction
        out = subprocess.run([str(tmp_path / "tau"), str(i)], input=w.tobytes(),
                             capture_output=True, check=True).stdout
        c = np.frombuffer(out, dtype=float)
        tau = scalar_friction(fr)
        fast = np.array([tau(float(x)) for x in w])
        assert np.array_equal(c, fast), (fr.model, fr.sign_gain)
        ref = friction_torque(fr, w)
        nz = ref != 0.0
        assert np.array_equal(c == 0.0, ~nz)
        assert np.max(np.abs(c[nz] - ref[nz]) / np.abs(ref[nz])) <= FRICTION_RTOL
        assert np.all(c[w == 0.0] == 0.0)


# -- the TP law: batch form, the servo's batch form, the scalar fast path ---------------

def _two_parameter_model():
    """A 2-parameter, 2-input TP model (scheduled by p1, p2) with seeded gains."""
    def S(P):
        P = np.atleast_2d(P)
        out = np.zeros((len(P), 3, 5))
        out[:, 0, 1] = 1.0
        out[:, 1, 0] = -1.0 - 2.0 * P[:, 0] ** 2
        out[:, 1, 1] = -0.5 - 1.0 / (1.0 + 4.0 * P[:, 1] ** 2)
        out[:, 2, 2] = -20.0
        out[:, 1:, 3:] = np.eye(2)
        return out
    S.vectorized = True
    model = transform(S, [(-1.0, 1.0), (-2.0, 2.0)], [21, 41], hull="cno")
    rng = np.random.default_rng(4)
    dims = model.vertices.shape[:-2]
    ctrl = TPController(gains=rng.normal(0.0, 50.0, dims + (2, 3)),
                        poles=np.zeros(0, complex),
                        closed_loop_poles=np.zeros(dims + (3,), complex), u_max=30.0)
    return model, ctrl


def _law_scale(ctrl, X):
    """Σ_j max_r |K_rj| |x_j| per row and input: bounds |K(p) x| before saturation."""
    Kr = np.abs(ctrl.gains.reshape((-1,) + ctrl.gains.shape[-2:])).max(axis=0)   # (m, k)
    return np.abs(X) @ Kr.T


@pytest.fixture(scope="module")
def servo_designs(preset):
    raw = copy.deepcopy(PRESETS["dc-servo"])
    raw["tp"].update(domain=[-1.5, 4.0], points=101)         # asymmetric, coarse
    return {"dc-servo": preset,
            "small_servo": design_servo(load_config(str(ROOT / "examples" / "small_servo.toml"))),
            "asymmetric": design_servo(config_from_dict(raw))}


def _omegas(model, seed):
    """ω inside and outside the domain, on every grid point and one ulp either side."""
    rng = np.random.default_rng(seed)
    g = model.grid[0]
    a, b = model.domain[0]
    span = b - a
    return np.concatenate([
        rng.uniform(a, b, 4000),
        rng.uniform(a - 10 * span, a, 500), rng.uniform(b, b + 10 * span, 500),
        g, np.nextafter(g, -np.inf), np.nextafter(g, np.inf),
        [a, b, 0.0, -0.0, np.nextafter(a, -np.inf), np.nextafter(b, np.inf)],
        rng.standard_normal(1000) * 1e-3])


def _servo_states(model, seed):
    rng = np.random.default_rng(seed)
    om = _omegas(model, seed)
    n = len(om)
    big = rng.random(n) < 0.1                                # some of them saturate
    th = rng.uniform(-0.3, 0.3, n) * np.where(big, 30.0, 1.0)
    cu = rng.uniform(-15.0, 15.0, n)
    return np.column_stack([th, om, cu])


def test_servo_is_scheduled_by_omega(plan):
    assert SCHED == (1,) and STATE_NAMES[SCHED[0]] == "omega"
    assert plan.sched == tuple(SCHED)


def test_control_law_batch_is_the_reference_row_by_row(preset):
    m = preset.model
    X = _servo_states(m, seed=5)
    rng = np.random.default_rng(6)
    P = rng.permutation(X[:, 1])[:, None]        # parameters independent of the states
    for c in (preset.ctrl, dataclasses.replace(preset.ctrl, u_max=math.inf)):
        U = control_law_batch(m, c, P, X)
        assert U.shape == (len(X), 1)
        ref = np.array([control_law(m, c, p, x) for p, x in zip(P, X)])
        assert np.all(np.abs(U - ref) <= LAW_RTOL * _law_scale(c, X))
    assert np.any(np.abs(U) > preset.ctrl.u_max) and np.any(np.abs(U) < preset.ctrl.u_max)


def test_control_law_batch_two_parameters_two_inputs():
    m, c = _two_parameter_model()
    rng = np.random.default_rng(7)
    n = 3000
    P = np.column_stack([rng.uniform(-1.5, 1.5, n), rng.uniform(-3.0, 3.0, n)])
    P[:200] = np.column_stack([rng.choice(m.grid[0], 200), rng.choice(m.grid[1], 200)])
    X = rng.uniform(-1.0, 1.0, (n, 3))
    U = control_law_batch(m, c, P, X)
    assert U.shape == (n, 2)
    ref = np.array([control_law(m, c, p, x) for p, x in zip(P, X)])
    assert np.all(np.abs(U - ref) <= LAW_RTOL * _law_scale(c, X))
    assert np.any(np.abs(ref) == c.u_max) and np.any(np.abs(ref) < c.u_max)


def _servo_law(d, seed):
    """A design's model, seeded states, and its controller with and without the limit
    (at large |ω| nearly every state saturates), each with the reference u."""
    m = d.model
    X = _servo_states(m, seed)
    for c in (d.ctrl, dataclasses.replace(d.ctrl, u_max=math.inf)):
        ref = np.array([control_law(m, c, x[list(SCHED)], x)[0] for x in X])
        yield m, c, X, ref, LAW_RTOL * _law_scale(c, X)[:, 0]


@pytest.mark.parametrize("which", ["dc-servo", "small_servo", "asymmetric"])
def test_float_control_batch_is_the_law_at_p_from_sched(servo_designs, which):
    for m, c, X, ref, tol in _servo_law(servo_designs[which], seed=8):
        u = float_control_batch(m, c, X)
        assert u.shape == (len(X),)
        assert np.array_equal(u, control_law_batch(m, c, X[:, list(SCHED)], X)[:, 0])
        assert np.all(np.abs(u - ref) <= tol)


@pytest.mark.parametrize("which", ["dc-servo", "small_servo", "asymmetric"])
def test_tp_controller_matches_control_law(servo_designs, which):
    sat = 0
    for m, c, X, ref, tol in _servo_law(servo_designs[which], seed=9):
        f = tp_controller(m, c)
        fast = np.array([f(float(th), float(om), float(cu)) for th, om, cu in X])
        err = np.abs(fast - ref)
        assert np.all(err <= tol), (c.u_max, float(err.max()))
        sat += int(np.sum(np.abs(ref) == c.u_max))
    assert sat > 0                                           # saturation is covered


def test_tp_controller_non_finite_omega_as_the_reference(preset):
    m, c = preset.model, preset.ctrl
    f = tp_controller(m, c)
    for om in (math.inf, -math.inf, math.nan):
        x = [-0.1, om, 1.0]
        with np.errstate(invalid="ignore"):             # the reference casts NaN
            want = control_law(m, c, [om], x)[0]
        got = f(*x)
        assert (math.isnan(got) and math.isnan(want)) or got == want, om


def test_tp_controller_is_a_wrong_law_detector(preset):
    # the tolerance catches a fast path that blends at the wrong ω by 1e-6 rad/s
    m, c = preset.model, preset.ctrl
    X = _servo_states(m, seed=10)
    f = tp_controller(m, c)
    fast = np.array([f(th, om + 1e-6, cu) for th, om, cu in X])
    ref = float_control_batch(m, c, X)
    assert np.any(np.abs(fast - ref) > LAW_RTOL * _law_scale(c, X)[:, 0])

