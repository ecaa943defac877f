"""tpgen identify: friction from steady-state runs, J from an open-loop run.

Synthetic data from known parameters plus seeded noise: every model's parameters come
back within 3 reported standard errors, and the standard errors are the real spread
(a Monte Carlo check); bad data exits 2 with one line; the TOML snippets load; the
example files match examples/second_motor.toml.
"""

import importlib.util
import json
import math
import tomllib

import numpy as np
import pytest

from tpgen import cli
from tpgen.control.simulate import plant_function, simulate
from tpgen.model.config import PRESETS, load_config
from tpgen.model.friction import FRICTION_MODELS, Friction, friction_torque
from tpgen.model.identify import (IDENTIFY_MODELS, MIN_EXTRA_POINTS, DataError,
                                  TransientData, fit_friction, fit_transient, min_points,
                                  read_steady_state, read_transient)
from tpgen.model.servo import Motor, Servo

from .conftest import ROOT, toml_of

EXAMPLES = ROOT / "examples"
PRESET = PRESETS["dc-servo"]

#: true parameters per model (a motor unlike the preset and unlike the example)
TRUE = {
    "stribeck-lorentz": {"Fc": 0.2, "Fs": 0.32, "Fv": 2e-3, "ws": 0.8},
    "stribeck-exp": {"Fc": 0.2, "Fs": 0.32, "Fv": 2e-3, "ws": 0.8, "delta": 1.6},
    "coulomb-viscous": {"Fc": 0.2, "Fv": 6e-3, "delta": 0.8},
}
SPEEDS = np.geomspace(0.05, 100.0, 14)        # rad/s, each in both directions
NOISE = 1e-3                                  # N m
KT = 0.5                                      # N m/A of the current form


def _true_torque(model, w):
    return friction_torque(Friction(model=model, sign_gain=None, **TRUE[model]), w)


def _runs(model, seed, speeds=SPEEDS, noise=NOISE):
    rng = np.random.default_rng(seed)
    w = np.concatenate([speeds, -speeds])
    return w, _true_torque(model, w) + rng.normal(0.0, noise, w.size)


def _write_csv(path, header, rows):
    path.write_text(",".join(header) + "\n" + "".join(",".join(repr(float(v)) for v in r)
                                                      + "\n" for r in rows))
    return path


def _text(header, *cols):
    """CSV text: a header line, then one line per row of the columns."""
    return header + "\n" + "".join(",".join(repr(float(v)) for v in row) + "\n"
                                   for row in zip(*cols))


def _main(capsys, *args):
    """tpgen.cli.main in process: (status, stdout, stderr)."""
    rc = cli.main([str(a) for a in args])
    out, err = capsys.readouterr()
    return rc, out, err


def _preset_toml(tmp_path, **motor):
    d = json.loads(json.dumps(PRESET))
    d["motor"].update(motor)
    p = tmp_path / "motor.toml"
    p.write_text(toml_of(d))
    return p


def _within_sigma(res, truth, k=3.0):
    for name, v in truth.items():
        s = res.stderr[name]
        assert math.isfinite(s) and s > 0, (name, s)
        assert abs(res.params[name] - v) < k * s, (name, res.params[name], v, s)


# -- steady state: every model, torque and current ---------------------------------------

@pytest.mark.parametrize("model", IDENTIFY_MODELS)
def test_fit_recovers_known_parameters_within_their_sigma(model):
    w, tau = _runs(model, seed=11)
    res = fit_friction(w, tau, model)
    assert res.names == FRICTION_MODELS[model].params
    _within_sigma(res, TRUE[model])
    for name, v in TRUE[model].items():       # well determined: sigma < 20 % of the value
        assert res.stderr[name] < 0.2 * abs(v), (name, res.stderr[name])
    # the residual is the noise: RMS within 25 % of 1e-3 N m (dof 28 - p)
    assert 0.75 * NOISE < res.residual_rms < 1.25 * NOISE
    assert res.n_points == 28 and not res.at_bound and not res.warnings
    assert not res.outliers
    assert res.residual_rel == pytest.approx(res.residual_rms /
                                             np.sqrt(np.mean(tau ** 2)))


@pytest.mark.parametrize("model", IDENTIFY_MODELS)
def test_current_form_through_the_cli(model, tmp_path, capsys):
    w, tau = _runs(model, seed=12)
    rng = np.random.default_rng(13)
    i = tau / KT + rng.normal(0.0, 2e-3, w.size)
    data = _write_csv(tmp_path / "runs.csv", ["velocity", "current"], zip(w, i))
    cfg = _preset_toml(tmp_path, Kt=KT)
    rc, out, err = _main(capsys, "identify", data, cfg, "--model", model, "--json")
    assert rc == 0, err
    d = json.loads(out, parse_constant=lambda c: pytest.fail(f"non-JSON {c}"))
    assert d["source"] == "current" and d["Kt"] == KT and d["model"] == model
    for name, v in TRUE[model].items():
        assert abs(d["params"][name] - v) < 3 * d["stderr"][name], name
        assert d["stderr"][name] < 0.2 * abs(v)
    # the same as the library fit of Kt * current
    ref = fit_friction(w, KT * i, model)
    for name in TRUE[model]:
        assert d["params"][name] == pytest.approx(ref.params[name], rel=1e-9)
    # the snippet keeps the config's sign choice
    assert 'sign = "smooth"' in d["toml"] and "sign_gain = 500.0" in d["toml"]


def test_sigma_is_the_spread_over_repeated_measurements():
    # 60 measurement sets of the same motor: the standard deviation of each fitted
    # parameter over the sets matches the sigma the fit reports (within the sampling
    # error of a 60-sample standard deviation, ~9 %: bounds 0.7 and 1.4)
    model = "stribeck-lorentz"
    rng = np.random.default_rng(21)
    w = np.concatenate([SPEEDS, -SPEEDS])
    tau = _true_torque(model, w)
    fits = [fit_friction(w, tau + rng.normal(0.0, NOISE, w.size), model) for _ in range(60)]
    for name in TRUE[model]:
        spread = np.std([f.params[name] for f in fits], ddof=1)
        sigma = np.mean([f.stderr[name] for f in fits])
        assert 0.7 < spread / sigma < 1.4, (name, spread, sigma)


def test_an_outlier_is_down_weighted(tmp_path, capsys):
    model = "stribeck-lorentz"
    w, tau = _runs(model, seed=14)
    tau[5] += 40 * NOISE                       # one run read before the speed settled
    res = fit_friction(w, tau, model)
    assert res.outliers == (5,)
    _within_sigma(res, TRUE[model])
    ols = fit_friction(np.delete(w, 5), np.delete(tau, 5), model)
    for name in TRUE[model]:                   # close to the fit without that run
        assert abs(res.params[name] - ols.params[name]) < res.stderr[name]
    data = _write_csv(tmp_path / "runs.csv", ["velocity", "torque"], zip(w, tau))
    rc, out, err = _main(capsys, "identify", data)
    assert rc == 0 and "outliers (down-weighted by the robust loss): line 7" in out


def test_no_stribeck_hump_is_reported_not_invented():
    # Coulomb + viscous data fitted with the Stribeck model: Fs - Fc has no support; the
    # fit says so (Fs held at Fc, or Fs/ws poorly determined) and still gives a valid table
    w = np.concatenate([SPEEDS, -SPEEDS])
    rng = np.random.default_rng(15)
    tau = 0.2 * np.sign(w) + 2e-3 * w + rng.normal(0.0, NOISE, w.size)
    res = fit_friction(w, tau, "stribeck-lorentz")
    assert any(("Fs" in m or "ws" in m) for m in res.warnings), res.warnings
    assert res.params["Fs"] - res.params["Fc"] < 0.01
    assert abs(res.params["Fc"] - 0.2) < 0.01 and abs(res.params["Fv"] - 2e-3) < 1e-4
    d = json.loads(json.dumps(res.to_dict()), parse_constant=lambda c: pytest.fail(c))
    assert set(d["stderr"]) == {"Fc", "Fs", "Fv", "ws"}


def test_a_wrong_model_is_flagged(tmp_path, capsys):
    # Stribeck data fitted with coulomb-viscous: the residuals run in long stretches of
    # one sign along the speed (runs test), and the warning names the other models
    w, tau = _runs("stribeck-lorentz", seed=18)
    data = _write_csv(tmp_path / "runs.csv", ["velocity", "torque"], zip(w, tau))
    rc, out, err = _main(capsys, "identify", data, "--model", "coulomb-viscous", "--json")
    assert rc == 0
    d = json.loads(out)
    assert d["warnings"][0].startswith("the residuals are systematic along the speed (runs "
                                       "test z = ")
    assert d["warnings"][0].endswith("try --model stribeck-lorentz or stribeck-exp")
    assert err.splitlines()[0] == "tpgen: warning: " + d["warnings"][0]
    # the Stribeck models on Coulomb + viscous data through the CLI (numpy errors raise
    # there): exit 0, strict JSON, an undefined sigma is null, Fc and Fv keep theirs
    w, tau = _runs("coulomb-viscous", seed=18)
    data = _write_csv(tmp_path / "cv.csv", ["velocity", "torque"], zip(w, tau))
    found = {}
    for model in ("stribeck-lorentz", "stribeck-exp"):
        rc, out, err = _main(capsys, "identify", data, "--model", model, "--json")
        assert rc == 0, err
        d = found[model] = json.loads(out, parse_constant=lambda c: pytest.fail(c))
        assert d["stderr"]["Fs"] is None and d["stderr"]["ws"] is None
        assert 0 < d["stderr"]["Fc"] < 0.02 and 0 < d["stderr"]["Fv"] < 2e-4
    # Lorentz: no hump at all (Fs held at Fc); exp: the drop hidden below the slowest run
    lor, exp = found["stribeck-lorentz"], found["stribeck-exp"]
    assert "Fs" in lor["at_bound"] and lor["params"]["Fs"] == lor["params"]["Fc"]
    assert any(w.startswith("Fs is held at its bound") for w in lor["warnings"])
    assert exp["params"]["ws"] < 0.05
    assert any(w.startswith("the Stribeck drop lies below the slowest run (ws = ")
               for w in exp["warnings"])


# -- the TOML snippet -----------------------------------------------------------------

@pytest.mark.parametrize("model", IDENTIFY_MODELS)
def test_snippet_round_trips_through_load_config(model, tmp_path):
    w, tau = _runs(model, seed=16)
    res = fit_friction(w, tau, model, sign="smooth", sign_gain=20.0)
    d = json.loads(json.dumps(PRESET))
    del d["friction"]
    p = tmp_path / "cfg.toml"
    p.write_text(toml_of(d) + res.toml)
    cfg = load_config(p)
    fr = cfg.servo.friction
    assert fr.model == model and fr.sign_gain == 20.0
    for name in FRICTION_MODELS[model].params:
        assert getattr(fr, name) == float(f"{res.params[name]:.8g}")
        assert getattr(fr, name) == pytest.approx(res.params[name], rel=1e-7)
    assert tomllib.loads(res.toml)["friction"]["model"] == model


def test_o_writes_the_snippet(tmp_path, capsys):
    w, tau = _runs("stribeck-exp", seed=17)
    data = _write_csv(tmp_path / "runs.csv", ["velocity", "torque"], zip(w, tau))
    out_file = tmp_path / "friction.toml"
    rc, out, err = _main(capsys, "identify", data, "--model", "stribeck-exp", "-o", out_file)
    assert rc == 0, err
    assert f"wrote {out_file}" in out and "[friction]" not in out
    t = tomllib.loads(out_file.read_text())["friction"]
    ref = fit_friction(w, tau, "stribeck-exp")
    assert t["delta"] == pytest.approx(ref.params["delta"], rel=1e-7)
    assert "sign" not in t                 # no config: the sign is left to the design


# -- bad data: exit 2, one line -------------------------------------------------------

def _good_rows(n_per_dir=8, model="stribeck-lorentz"):
    s = np.geomspace(0.1, 50.0, n_per_dir)
    w = np.concatenate([s, -s])
    return w, _true_torque(model, w)


def _bad_cases(tmp_path):
    w, tau = _good_rows()
    cases = []

    def csv(name, text):
        p = tmp_path / name
        p.write_text(text)
        return p
    good = _text("velocity,torque", w, tau)
    pick = [0, 1, 2, 8, 9]
    few = _text("velocity,torque", w[pick], tau[pick])
    cases.append(("too few", [csv("few.csv", few)],
                  "few.csv: 5 runs: too few for the stribeck-lorentz model (4 parameters); "
                  "it needs at least 10 (parameters + 6 for the residual), at least 2 in "
                  "each direction"))
    one = _text("velocity,torque", np.r_[w[:8], 2 * w[:8]], np.r_[tau[:8], tau[:8]])
    cases.append(("one direction", [csv("one.csv", one)],
                  "one.csv: one direction only: 16 runs with positive velocity, 0 with "
                  "negative: measure both directions of motion"))
    lines = good.splitlines()
    lines[4] = f"{float(w[3])!r},nan"
    cases.append(("nan", [csv("nan.csv", "\n".join(lines) + "\n")],
                  "nan.csv: line 5, column torque: 'nan' is not a finite number"))
    lines = good.splitlines()
    lines[2] = "-inf," + lines[2].split(",")[1]
    cases.append(("inf", [csv("inf.csv", "\n".join(lines) + "\n")],
                  "inf.csv: line 3, column velocity: '-inf' is not a finite number"))
    lines = good.splitlines()
    lines[7] = f"{float(w[6])!r},0.3x"
    cases.append(("non-numeric", [csv("text.csv", "\n".join(lines) + "\n")],
                  "text.csv: line 8, column torque: '0.3x' is not a number"))
    cases.append(("missing column", [csv("nocol.csv", good.replace("torque", "force"))],
                  "nocol.csv: no column 'torque' or 'current' (the header has: velocity, "
                  "force)"))
    cases.append(("missing velocity", [csv("novel.csv", good.replace("velocity", "speed"))],
                  "novel.csv: no column 'velocity' (the header has: speed, torque)"))
    same = _text("velocity,torque", np.repeat([2.0, -2.0, 3.0, -3.0], 3),
                 np.repeat([0.3, -0.3, 0.31, -0.31], 3))
    cases.append(("no spread", [csv("same.csv", same)],
                  "same.csv: no velocity spread: only 2 different speeds |velocity| (2 to "
                  "3 rad/s); the stribeck-lorentz model's 4 parameters need runs at 5 "
                  "different speeds at least"))
    cur = good.replace("torque", "current")
    cases.append(("current without Kt", [csv("cur.csv", cur)],
                  "cur.csv: the column 'current' [A] needs the torque constant: give a "
                  "CONFIG (its motor.Kt converts current to torque"))
    cases.append(("empty", [csv("empty.csv", "")],
                  "empty.csv: empty: no header line (expected the columns velocity [rad/s] "
                  "and torque [N m]"))
    cases.append(("only comments", [csv("comments.csv", "# nothing measured\n\n")],
                  "comments.csv: empty: no header line"))
    cases.append(("header only", [csv("header.csv", "velocity,torque\n")],
                  "header.csv: no data rows (only the header)"))
    cases.append(("not CSV (TOML)", [csv("cfg.csv", toml_of(PRESET))],
                  "cfg.csv: not a CSV table: line 1 ('name = \"dc_servo\"') is no "
                  "comma-separated header"))
    b = tmp_path / "binary.csv"
    b.write_bytes(b"\x7fELF\x02\x01\x01\x00\x00\x00")
    cases.append(("binary", [b], "binary.csv: not a CSV file (binary data)"))
    cases.append(("does not exist", [tmp_path / "missing.csv"], "missing.csv: no such file"))
    cases.append(("a folder", [tmp_path], f"{tmp_path}: not a regular file (a folder): the "
                  "measurements must be a CSV file"))
    lines = good.splitlines()
    lines[3] += ",1.0"
    cases.append(("ragged row", [csv("ragged.csv", "\n".join(lines) + "\n")],
                  "ragged.csv: line 4: 3 values, the header (line 1) has 2 columns"))
    lines = good.splitlines()
    lines[6] = "0.0,0.25"
    cases.append(("velocity 0", [csv("zero.csv", "\n".join(lines) + "\n")],
                  "zero.csv: line 7, column velocity: 0 rad/s is no constant-velocity run"))
    flipped = _text("velocity,torque", w, -tau)
    cases.append(("sign convention", [csv("flip.csv", flipped)],
                  "flip.csv: the torque has the opposite sign of the velocity in 16 of 16 "
                  "runs"))
    cases.append(("unit", [csv("rpm.csv", good.replace("velocity", "velocity [rpm]"))],
                  "rpm.csv: line 1: column 'velocity [rpm]' must be in rad/s, not 'rpm'"))
    both = _text("velocity,torque,current", w, tau, np.ones_like(w))
    cases.append(("torque and current", [csv("both.csv", both)],
                  "both.csv: both a 'torque' and a 'current' column: keep one"))
    cases.append(("duplicate column", [csv("dup.csv", good.replace("velocity,torque",
                                                                   "velocity,velocity"))],
                  "dup.csv: line 1: column 'velocity' appears twice in the header"))
    okfile = csv("good.csv", good)
    cases.append(("-o a folder", [okfile, "-o", tmp_path],
                  f"-o: {tmp_path} is a folder, not a file"))
    cases.append(("-o not writable", [okfile, "-o", tmp_path / "no" / "such" / "f.toml"],
                  "-o: cannot write"))
    cases.append(("unknown model", [okfile, "--model", "stribeck"], "arguments: argument "
                  "--model: invalid choice: 'stribeck'"))
    cfg = _preset_toml(tmp_path)
    cases.append(("--transient without config", [okfile, "--transient"],
                  "CONFIG: --transient needs the motor's config"))
    cases.append(("--model with --transient", [okfile, cfg, "--transient", "--model",
                                               "coulomb-viscous"],
                  "--model: not used with --transient"))
    cases.append(("--transient on steady-state data", [okfile, cfg, "--transient"],
                  "good.csv: no column 'time' (the header has: velocity, torque); expected "
                  "time [s], voltage [V], velocity [rad/s], current [A]"))
    t = np.arange(200) * 1e-3
    tr = "time,voltage,velocity,current\n" + "".join(f"{float(a)!r},1.0,0.0,0.1\n" for a in t)
    cases.append(("transient: no motion", [csv("still.csv", tr), cfg, "--transient"],
                  "still.csv: only 0 windows of 21 samples (0.02 s at the median step "
                  "0.001 s) in motion"))
    tl = tr.splitlines()
    tl[50] = "0.02,1.0,0.0,0.1"
    cases.append(("transient: time not increasing", [csv("back.csv", "\n".join(tl) + "\n"),
                                                     cfg, "--transient"],
                  "back.csv: line 51, column time: 0.02 s is not after the previous sample"
                  " (0.048 s): time must increase"))
    return cases


def test_bad_data_exits_2_with_one_line(tmp_path, capsys):
    for what, args, expected in _bad_cases(tmp_path):
        rc, out, err = _main(capsys, "identify", *args)
        assert rc == 2, (what, out, err)
        assert out == "", (what, out)
        assert err.count("\n") == 1 and "Traceback" not in err, (what, err)
        assert err.startswith("tpgen: error: "), (what, err)
        assert expected in err, (what, err)


def test_bad_data_in_a_subprocess_has_no_traceback(cli_, tmp_path):
    p = tmp_path / "bad.csv"
    p.write_text("velocity,torque\n1.0,0.2\n-1.0,abc\n")
    r = cli_("identify", p)
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr == f"tpgen: error: {p}: line 3, column torque: 'abc' is not a number\n"


@pytest.fixture
def cli_(cli):
    return cli


def test_min_points_per_model():
    assert {m: min_points(m) for m in IDENTIFY_MODELS} == {
        "stribeck-lorentz": 4 + MIN_EXTRA_POINTS, "stribeck-exp": 5 + MIN_EXTRA_POINTS,
        "coulomb-viscous": 3 + MIN_EXTRA_POINTS}
    w, tau = _good_rows(n_per_dir=5)           # 10 runs: enough for Lorentz, not for exp
    fit_friction(w, tau + 1e-4 * np.cos(7 * w), "stribeck-lorentz")
    with pytest.raises(DataError, match="10 runs: too few for the stribeck-exp model"):
        fit_friction(w, tau, "stribeck-exp")


def test_reader_comments_units_and_extra_columns(tmp_path):
    w, tau = _good_rows()
    text = ("# a comment\n\nrun, Velocity [rad/s] , current (A),note\n" +
            "".join(f"{k},{float(a)!r},{float(b) / 0.25!r},ok\n"
                    for k, (a, b) in enumerate(zip(w, tau))))
    p = tmp_path / "runs.csv"
    p.write_text(text)
    d = read_steady_state(p, Kt=0.25)
    assert d.source == "current" and d.Kt == 0.25
    np.testing.assert_allclose(d.velocity, w)
    np.testing.assert_allclose(d.torque, tau, rtol=1e-15)
    assert d.lines[0] == 4 and d.lines[-1] == 4 + w.size - 1


# -- transient ------------------------------------------------------------------------

J_TRUE = 2.4e-4
MOTOR = {"J": J_TRUE, "Kt": 0.08, "Ke": 0.08, "Ra": 0.9, "La": 0.6e-3}  # La/Ra 0.67 ms
TRANSIENT_FRICTION = {"model": "stribeck-lorentz", "Fc": 0.025, "Fs": 0.04, "Fv": 1.2e-4,
                      "ws": 1.0}


@pytest.fixture(scope="module")
def transient_run():
    """tpgen's own plant, open loop: u = 0.3 + 3.5 sin(2 pi 1.5 t) V for 1.5 s, held at
    4 kHz, with white noise on velocity (0.04 rad/s) and current (8 mA)."""
    servo = Servo(Motor(**MOTOR), Friction(sign_gain=500.0, **TRANSIENT_FRICTION))

    def u(t):
        return 0.3 + 3.5 * math.sin(2 * math.pi * 1.5 * t)
    res = simulate(plant_function(servo), None, (0.0, 0.0, 0.0), 1.5, sampled=True,
                   sample_time=2.5e-4, input_fn=u)
    rng = np.random.default_rng(31)
    n = res.t.size
    return TransientData(time=res.t, voltage=res.u,
                         velocity=res.x[:, 1] + rng.normal(0.0, 0.04, n),
                         current=res.x[:, 2] + rng.normal(0.0, 8e-3, n), path="run.csv")


def test_transient_recovers_J_within_its_sigma(transient_run):
    fr = Friction(sign_gain=20.0, **TRANSIENT_FRICTION)
    res = fit_transient(transient_run, MOTOR["Kt"], fr, motor=MOTOR)
    assert res.names == ("J", "Fc", "Fv")
    _within_sigma(res, {"J": J_TRUE, "Fc": 0.025, "Fv": 1.2e-4})
    assert res.stderr["J"] < 0.01 * J_TRUE            # J to better than 1 %
    assert res.stderr["Fc"] < 0.05 * 0.025 and res.stderr["Fv"] < 0.2 * 1.2e-4
    assert res.fixed == {"Kt": 0.08, "Fs": 0.04, "ws": 1.0}
    assert res.extra["velocity_noise"] == pytest.approx(0.04, rel=0.15)
    assert res.extra["min_speed"] == pytest.approx(2 * math.atanh(0.999) / 20.0)
    el = res.extra["electrical"]
    assert abs(el["Ra"] - 0.9) < 5 * el["Ra_sigma"] + 0.01 * 0.9
    assert abs(el["Ke"] - 0.08) < 5 * el["Ke_sigma"] + 0.01 * 0.08
    assert not res.warnings
    # the [motor] snippet: the config's table with J replaced
    t = tomllib.loads(res.toml)["motor"]
    assert t["J"] == float(f"{res.params['J']:.8g}")
    assert {k: t[k] for k in ("Kt", "Ke", "Ra", "La")} == {k: MOTOR[k] for k in
                                                           ("Kt", "Ke", "Ra", "La")}


def test_transient_with_a_wrong_Kt_is_flagged(transient_run):
    fr = Friction(sign_gain=20.0, **TRANSIENT_FRICTION)
    res = fit_transient(transient_run, 1.1 * MOTOR["Kt"], fr, motor=MOTOR)
    assert res.params["J"] == pytest.approx(1.1 * J_TRUE, rel=0.02)   # J scales with Kt
    assert any("back-EMF constant Ke" in w and "J scales with Kt" in w for w in res.warnings)


def test_transient_at_a_slow_sample_rate_is_flagged(transient_run):
    d = transient_run
    s = slice(None, None, 8)                 # 500 Hz
    slow = TransientData(d.time[s], d.voltage[s], d.velocity[s], d.current[s], d.path)
    # (2 ms > La/Ra/2 = 0.33 ms)
    res = fit_transient(slow, MOTOR["Kt"], Friction(sign_gain=20.0, **TRANSIENT_FRICTION),
                        motor=MOTOR)
    assert any("electrical time constant" in w for w in res.warnings)


# -- the examples ------------------------------------------------------------------------

def _example_script():
    spec = importlib.util.spec_from_file_location(
        "make_friction_measurements", EXAMPLES / "make_friction_measurements.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_example_files_are_what_the_script_writes():
    mod = _example_script()
    rng = np.random.default_rng(mod.SEED)
    steady = "\n".join(mod.steady_state_rows(rng)) + "\n"
    transient = "\n".join(mod.transient_rows(rng)) + "\n"
    assert (EXAMPLES / "friction_measurements.csv").read_text() == steady
    assert (EXAMPLES / "friction_transient.csv").read_text() == transient


def test_example_fit_matches_second_motor_toml(capsys):
    cfg_path = EXAMPLES / "second_motor.toml"
    cfg = load_config(cfg_path)
    rc, out, err = _main(capsys, "identify", EXAMPLES / "friction_measurements.csv",
                         cfg_path, "--json")
    assert rc == 0 and err == "", err
    d = json.loads(out)
    fr = cfg.servo.friction
    assert d["model"] == fr.model == "stribeck-lorentz"
    for k in ("Fc", "Fs", "Fv", "ws"):
        assert getattr(fr, k) == float(f"{d['params'][k]:.8g}"), k
    assert d["outlier_lines"] == [14]          # run 9, read before the speed settled
    # and the fit finds the motor the script simulated
    mod = _example_script()
    for k in ("Fc", "Fs", "Fv", "ws"):
        assert abs(d["params"][k] - mod.FRICTION[k]) < 3 * d["stderr"][k], k
        assert d["stderr"][k] < 0.1 * mod.FRICTION[k]
    # J in the config is the transient fit's, which finds the simulated J
    rc, out, err = _main(capsys, "identify", "--transient",
                         EXAMPLES / "friction_transient.csv", cfg_path, "--json")
    assert rc == 0 and err == "", err
    t = json.loads(out)
    assert cfg.servo.motor.J == float(f"{t['params']['J']:.8g}")
    assert abs(t["params"]["J"] - mod.MOTOR["J"]) < 3 * t["stderr"]["J"]
    assert t["stderr"]["J"] < 0.005 * mod.MOTOR["J"]


def test_second_motor_designs_without_warning(cli):
    r = cli("design", EXAMPLES / "second_motor.toml", "--json")
    assert r.returncode == 0 and r.stderr == "", r.stderr
    d = json.loads(r.stdout)
    assert d["warnings"] == [] and d["certificate"]["verdict"] == "certified"


def test_example_text_report(capsys):
    rc, out, err = _main(capsys, "identify", EXAMPLES / "friction_transient.csv",
                         EXAMPLES / "second_motor.toml", "--transient")
    assert rc == 0, err
    assert out.startswith("identify --transient friction_transient.csv: 8001 samples")
    assert "electrical check: Ra 0.61" in out and "[motor]" in out
    read_transient(EXAMPLES / "friction_transient.csv")     # the reader alone


@pytest.mark.parametrize("model", IDENTIFY_MODELS)
def test_the_fitted_law_is_the_registry_s(model):
    # the steady-state fit's curve is FRICTION_MODELS' law (through friction_torque, the
    # reference), and its complex-step Jacobian agrees with central differences
    from tpgen.model.identify import _fold_curve, _law_params
    a = np.geomspace(0.05, 100.0, 9)
    p = TRUE[model]
    x = (np.array([p["Fc"], p["Fv"], p["delta"]]) if model == "coulomb-viscous" else
         np.array([p["Fc"], p["Fs"] - p["Fc"], p["Fv"], p["ws"]]
                  + ([p["delta"]] if "delta" in p else [])))
    assert _law_params(model, x) == pytest.approx(p, rel=1e-15)
    h, dh = _fold_curve(model, a)
    ref = friction_torque(Friction(model, sign_gain=None, **p), a)
    assert np.allclose(h(x), ref, rtol=1e-14, atol=0.0)
    J = dh(x)
    for k in range(x.size):
        e = np.zeros(x.size)
        e[k] = 1e-6 * abs(x[k])
        fd = (h(x + e) - h(x - e)) / (2 * e[k])
        assert np.allclose(J[:, k], fd, rtol=1e-6, atol=1e-9 * np.max(np.abs(fd)))
