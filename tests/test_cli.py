"""The CLI: design/simulate output and every class of bad input (exit 2, one line)."""

import copy
import json

import pytest

from tpgen.model.config import PRESETS

from .conftest import toml_of

PRESET = PRESETS["dc-servo"]


def test_design_json_reproduces_the_paper(cli):
    r = cli("design", "--json")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert d["ranks"] == [2] and d["hull"] == "cno"
    sv = d["singular_values"][0]
    assert abs(sv[0] / 197.32e3 - 1) < 5e-3 and abs(sv[1] / 10.61e3 - 1) < 5e-3
    a22 = [v["A"][1][1] for v in d["vertices"]]
    assert abs(a22[0] / -20.2 - 1) < 5e-3 and abs(a22[1] / -6239 - 1) < 5e-3
    for v in d["vertices"]:
        assert [round(b[0], 9) for b in v["B"]] == [0, 0, 1100]
    assert [round(k, 4) for k in d["gains"][0][0]] == [94.6970, 88.7573, 1.6189]
    assert [round(k, 4) for k in d["gains"][1][0]] == [94.6970, 359.0732, -4.0345]
    for p in d["closed_loop_poles"]:
        assert sorted(round(x) for x in p) == [-2500, -1750, -1]
    assert set(d["tp_error"]) == {"max", "mean"}
    assert d["model"]["motor"]["J"] == pytest.approx(PRESET["motor"]["J"])
    assert d["model"]["friction"]["model"] == "stribeck-lorentz"


def test_design_summary_table(cli):
    r = cli("design")
    assert r.returncode == 0 and "94.6970" in r.stdout and "-6239" in r.stdout


def test_simulate_json_and_csv(cli, tmp_path):
    csv = tmp_path / "nm.csv"
    r = cli("simulate", "--case", "nm-tp", "--duration", "0.2", "--sampled", "--csv", csv,
            "--json")
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["case"] == "nm-tp" and s["t_end"] == pytest.approx(0.2)
    assert set(s["final_state"]) == {"theta", "omega", "current"}
    rows = csv.read_text().splitlines()
    assert rows[0] == "t,theta,omega,current,u"
    assert len(rows) == 1 + 4001
    t, th, *_ = map(float, rows[-1].split(","))
    assert t == pytest.approx(0.2) and th == pytest.approx(s["final_state"]["theta"])


def test_config_file_roundtrip(cli, tmp_path):
    p = tmp_path / "servo.toml"
    p.write_text(toml_of(PRESET))
    r = cli("design", p, "--json")
    assert r.returncode == 0, r.stderr
    assert [round(k, 4) for k in json.loads(r.stdout)["gains"][1][0]] == [94.6970, 359.0732,
                                                                         -4.0345]


def _bad(**changes):
    d = copy.deepcopy(PRESET)
    for path, v in changes.items():
        keys = path.split("__")
        t = d
        for k in keys[:-1]:
            t = t.setdefault(k, {})
        if v is DELETE:
            del t[keys[-1]]
        else:
            t[keys[-1]] = v
    return d


DELETE = object()

BAD = [
    ("unknown section", dict(extra={"a": 1}), "extra"),
    ("unknown key", dict(motor__Jx=1.0), "motor.Jx"),
    ("missing key", dict(motor__La=DELETE), "motor.La"),
    ("missing section", dict(control=DELETE), "control"),
    ("wrong type", dict(motor__J="heavy"), "motor.J"),
    ("nan", dict(motor__Ra=float("nan")), "motor.Ra"),
    ("inf", dict(motor__Kt=float("inf")), "motor.Kt"),
    ("J <= 0", dict(motor__J=0.0), "motor.J"),
    ("La <= 0", dict(motor__La=-1e-3), "motor.La"),
    ("Ra <= 0", dict(motor__Ra=0.0), "motor.Ra"),
    ("negative friction", dict(friction__Fc=-0.1), "friction.Fc"),
    ("Fs < Fc", dict(friction__Fs=1.0), "friction.Fs"),
    ("ws <= 0", dict(friction__ws=0.0), "friction.ws"),
    ("unknown model", dict(friction__model="sticky"), "friction.model"),
    ("reversed domain", dict(tp__domain=[4.0, -4.0]), "tp.domain"),
    ("degenerate domain", dict(tp__domain=[1.0, 1.0]), "tp.domain"),
    ("too few points", dict(tp__points=1), "tp.points"),
    ("absurd points", dict(tp__points=10 ** 9), "tp.points"),
    ("unknown hull", dict(tp__hull="round"), "tp.hull"),
    ("poles length", dict(control__poles=[-1.0, -2.0]), "control.poles"),
    ("not identifier", dict(name="dc-servo"), "name"),
    ("C keyword", dict(name="static"), "name"),
    ("sample_time <= 0", dict(control__sample_time=0.0), "control.sample_time"),
    ("u_max <= 0", dict(control__u_max=-5.0), "control.u_max"),
    ("fixedpoint range without 0", dict(fixedpoint={"theta": [0.1, 0.5]}), "fixedpoint.theta"),
    ("fixedpoint rounding", dict(fixedpoint={"rounding": "banker"}), "fixedpoint.rounding"),
    ("p infinite at a grid point", dict(friction__model="coulomb", friction__Fv=DELETE,
                                        friction__ws=DELETE, friction__sign="exact",
                                        tp__points=3), "tp.points"),
    # within the accepted ranges, friction that overwhelms the motor: the design refuses
    # the vertex (Kt = 1e-300 is now refused by its range, below)
    ("uncontrollable", dict(friction__Fv=1e6), "vertex"),
    ("Kt out of range", dict(motor__La=1.0, motor__Kt=1e-300, motor__Ke=1e-300), "motor.Kt"),
]


@pytest.mark.parametrize("what, changes, key", BAD, ids=[b[0] for b in BAD])
def test_bad_config(cli, tmp_path, what, changes, key):
    p = tmp_path / "bad.toml"
    p.write_text(toml_of(_bad(**changes)).replace("nan", "nan").replace("inf", "inf"))
    r = cli("design", p, "--json")
    assert r.returncode == 2, (what, r.stdout, r.stderr)
    assert r.stdout == ""
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr
    assert key in lines[0], lines[0]


def test_missing_file_and_not_toml(cli, tmp_path):
    r = cli("design", tmp_path / "nope.toml")
    assert r.returncode == 2 and "no such file" in r.stderr and r.stdout == ""
    p = tmp_path / "x.toml"
    p.write_text("name = [unclosed\n")
    r = cli("design", p)
    assert r.returncode == 2 and "not valid TOML" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_bad_arguments(cli):
    for args in (["simulate", "--case", "xx"], ["simulate", "--case", "nm-tp",
                                                "--duration", "-1"], ["frobnicate"]):
        r = cli(*args)
        assert r.returncode == 2 and r.stdout == ""
        assert len(r.stderr.strip().splitlines()) == 1
