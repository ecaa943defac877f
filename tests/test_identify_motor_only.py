"""tpgen identify reads only the motor of a CONFIG (issue 22, item 11).

The steady-state fit needs [motor] (Kt for current) and uses [friction]'s sign when
there is one; --transient needs [motor] and [friction]. No other section is needed or
checked. A CSV with a ``time`` column is an open-loop run: without --transient it is
refused with one line that says to pass --transient, instead of fitted as runs.
"""

import tomllib

import pytest

from tpgen import cli
from tpgen.errors import ConfigError
from tpgen.model.config import load_config, load_motor_config

from .conftest import ROOT

EXAMPLES = ROOT / "examples"
MOTOR = "[motor]\nJ = 1.8e-4\nKt = 0.093\nKe = 0.093\nRa = 0.61\nLa = 0.33e-3\n"


def _friction_table():
    """second_motor.toml's [friction], as TOML text."""
    t = tomllib.loads((EXAMPLES / "second_motor.toml").read_text())["friction"]
    return "[friction]\n" + "".join(f"{k} = {v!r}\n" if not isinstance(v, str) else
                                    f'{k} = "{v}"\n' for k, v in t.items())


def _main(capsys, *args):
    rc = cli.main([str(a) for a in args])
    out, err = capsys.readouterr()
    return rc, out, err


def test_steady_state_needs_only_the_motor(tmp_path, capsys):
    cfg = tmp_path / "motor.toml"
    cfg.write_text(MOTOR)
    rc, out, err = _main(capsys, "identify", EXAMPLES / "friction_measurements.csv", cfg)
    assert rc == 0, err
    assert f"current x Kt = 0.093 N m/A of {cfg}" in out
    assert "Fc = 0.031098588    # N m" in out          # examples/second_motor.toml's fit
    assert "# sign, sign_gain: the design's choice, not fitted" in out


def test_transient_needs_the_motor_and_the_friction(tmp_path, capsys):
    cfg = tmp_path / "motor.toml"
    cfg.write_text(MOTOR + _friction_table())
    run = EXAMPLES / "friction_transient.csv"
    rc, out, err = _main(capsys, "identify", "--transient", run, cfg)
    assert rc == 0, err
    full_rc, full, _ = _main(capsys, "identify", "--transient", run,
                             EXAMPLES / "second_motor.toml")
    assert full_rc == 0 and out.replace(str(cfg), "C") == full.replace(
        str(EXAMPLES / "second_motor.toml"), "C")
    cfg.write_text(MOTOR)                              # no [friction]: one line, exit 2
    rc, out, err = _main(capsys, "identify", "--transient", run, cfg)
    assert rc == 2 and out == ""
    assert err == (f"tpgen: error: {cfg}: friction: missing: --transient keeps the "
                   "config's friction model (its Fs, ws, delta) and fits J, Fc, Fv; fit "
                   "the steady-state runs first and add their [friction] table\n")


def test_the_other_sections_are_not_read(tmp_path):
    cfg = tmp_path / "motor.toml"
    cfg.write_text('name = "1 not a C name"\n' + MOTOR + "[tp]\npoints = \"many\"\n")
    mc = load_motor_config(cfg)
    assert mc.motor == {"J": 1.8e-4, "Kt": 0.093, "Ke": 0.093, "Ra": 0.61, "La": 0.33e-3}
    assert mc.friction is None and mc.friction_model() is None
    with pytest.raises(ConfigError):
        load_config(cfg)
    # the motor is checked as load_config checks it; a misspelt section is still named
    for text, key in ((MOTOR.replace("Kt = 0.093\n", ""), "motor.Kt"),
                      (MOTOR.replace("J = 1.8e-4", "J = -1.0"), "motor.J"),
                      (MOTOR + "[frictoin]\n", "frictoin"), ("[tp]\n", "motor")):
        cfg.write_text(text)
        with pytest.raises(ConfigError) as exc:
            load_motor_config(cfg)
        assert exc.value.key == key
    fr = load_motor_config(EXAMPLES / "second_motor.toml").friction_model()
    assert fr == load_config(EXAMPLES / "second_motor.toml").servo.friction


def test_a_time_column_is_taken_for_a_transient(capsys):
    run = EXAMPLES / "friction_transient.csv"
    rc, out, err = _main(capsys, "identify", run, EXAMPLES / "second_motor.toml")
    assert rc == 2 and out == ""
    assert err == (f"tpgen: error: {run}: a 'time' column: this looks like an open-loop "
                   "run (one row per sample, a transient), not constant-velocity runs; fit "
                   "it with --transient and the CONFIG, or remove the column if each row "
                   "is a run\n")
