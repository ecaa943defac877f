"""[sensors] in the config, the observer in `tpgen design` (issue 23, first steps)."""

import copy
import json

import numpy as np
import pytest

from tpgen import cli
from tpgen.control.observer import check_certificate, ObserverCertificate
from tpgen.model.config import config_from_dict, load_config
from tpgen.pipeline import design_servo
from tpgen.report.summary import DesignReport

from .conftest import ROOT

MOTOR = ROOT / "examples" / "my_motor_tuned.toml"


def _raw(**sensors):
    raw = copy.deepcopy(load_config(MOTOR).raw)
    raw["sensors"] = sensors
    return raw


def test_a_config_without_sensors_is_full_state_and_keeps_its_hash():
    cfg = load_config(MOTOR)
    assert cfg.sensors.full_state and "sensors" not in cfg.raw
    with_s = config_from_dict(_raw(observer_poles=[-3000, -4000, -5000]))
    assert with_s.sha256() != cfg.sha256()
    assert with_s.raw["sensors"]["encoder_cpr"] == 2000          # resolved, defaults in
    assert config_from_dict(copy.deepcopy(with_s.raw)).sha256() == with_s.sha256()


def test_design_places_the_observer_on_every_vertex():
    d = design_servo(config_from_dict(_raw(observer_poles=[-3000, -4000, -5000])))
    z = np.sort(np.exp(np.array([-3000, -4000, -5000]) * 1e-4))
    assert d.observer is not None and d.observer.L.shape == (2, 3, 2)
    for e in d.observer.eigenvalues:
        assert np.allclose(np.sort(np.abs(e)), z, rtol=1e-9, atol=0)
    assert design_servo(load_config(MOTOR)).observer is None


def test_the_reported_observer_certificate_is_rechecked_by_numpy():
    d = design_servo(config_from_dict(_raw(observer_decay_rate=1000.0)))
    rep = DesignReport.of(d)
    js = rep.to_dict()
    ob = js["certificate"]["observer"]
    assert ob["kind"] == "common-lyapunov" and ob["decay_rate"] >= 1000.0
    cert = ObserverCertificate(kind=ob["kind"], rho=ob["rho"], decay_rate=ob["decay_rate"],
                               P=np.array(ob["P"]), claim=ob["claim"],
                               sample_time=ob["sample_time"], vertices=ob["vertices"])
    L = np.array(js["observer"]["gains"])
    C = np.array(js["observer"]["C"])
    assert check_certificate(cert, d.model, C, L, 1e-4)
    bad = ObserverCertificate(**{**cert.__dict__, "rho": cert.rho * 0.5})
    assert not check_certificate(bad, d.model, C, L, 1e-4)
    assert "observer certificate: common quadratic Lyapunov function, rho" in rep.format()
    assert not any("observer" in w for w in rep.warnings)


def test_an_uncertified_placed_observer_warns_with_the_key(tmp_path, capsys):
    cfg = tmp_path / "s.toml"
    cfg.write_text(MOTOR.read_text() + "\n[sensors]\nobserver_poles = [-100, -200, -300]\n")
    assert cli.main(["design", str(cfg)]) == 0
    out, err = capsys.readouterr()
    assert "observer certificate: none (no common quadratic Lyapunov function" in out
    assert "tpgen: warning: the observer is not certified" in err
    assert "sensors.observer_decay_rate" in err
    assert cli.main(["design", str(cfg), "--json"]) == 0
    js = json.loads(capsys.readouterr().out)
    assert js["certificate"]["observer"]["kind"] == "none"
    assert js["observer"]["estimated"] == ["omega"]


def test_emit_refuses_an_observer_for_the_host_target(tmp_path, capsys):
    cfg = tmp_path / "s.toml"
    cfg.write_text(MOTOR.read_text() + "\n[sensors]\nobserver_decay_rate = 500.0\n")
    rc = cli.main(["emit", str(cfg), "--target", "host", "-o", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("tpgen: error: --target: omega is estimated")
    assert err.count("\n") == 1 and not (tmp_path / "out").exists()


@pytest.mark.parametrize("table, key", [
    ("encoder_cpr = 0", "sensors.encoder_cpr"),
    ("bogus = 1", "sensors.bogus"),
    ("measured = [\"omega\"]", "sensors.measured"),
    ("observer_poles = [-1, -2]", "sensors.observer_poles"),
])
def test_bad_sensors_are_one_line_naming_the_key(tmp_path, capsys, table, key):
    cfg = tmp_path / "s.toml"
    cfg.write_text(MOTOR.read_text() + f"\n[sensors]\n{table}\n")
    assert cli.main(["design", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"tpgen: error: {key}: ") and err.count("\n") == 1


def test_simulate_runs_nm_tp_through_the_sensors(tmp_path, capsys):
    cfg = tmp_path / "s.toml"
    cfg.write_text(MOTOR.read_text() + "\n[sensors]\nencoder_cpr = 500\n"
                   "observer_poles = [-3000, -4000, -5000]\n")
    csv = tmp_path / "run.csv"
    assert cli.main(["simulate", str(cfg), "--case", "nm-tp", "--duration", "0.3",
                     "--csv", str(csv), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    q = 2 * np.pi / 500
    # held in the encoder's first cell, where the full-state loop reaches 0
    assert 0.5 * q < s["final_state"]["theta"] < q
    assert s["sensors"]["measured"] == ["theta", "current"]
    assert s["sensors"]["estimation_error"]["theta"]["max"] >= 0.9 * q
    head, first = csv.read_text().splitlines()[:2]
    assert head == ("t,theta,omega,current,u,theta_hat,omega_hat,current_hat,"
                    "theta_read,current_read")
    row = [float(v) for v in first.split(",")]
    assert row[8] == -8 * q and row[5] == row[8]    # floor(-0.1 / q) = -8; x̂0 = the reading
    full = tmp_path / "full.toml"
    full.write_text(MOTOR.read_text())
    assert cli.main(["simulate", str(full), "--case", "nm-tp", "--duration", "0.3",
                     "--sampled", "--json"]) == 0
    assert abs(json.loads(capsys.readouterr().out)["final_state"]["theta"]) < 0.05 * q


def test_the_sensor_loop_refuses_integral_action_in_one_line(tmp_path, capsys):
    cfg = tmp_path / "s.toml"
    text = MOTOR.read_text().replace("[control]\n", "[control]\nintegral = true\n", 1)
    cfg.write_text(text + "\n[sensors]\nobserver_decay_rate = 500.0\n")
    assert cli.main(["simulate", str(cfg), "--case", "nm-tp", "--duration", "0.1"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("tpgen: error: sensors: the sensor loop does not take integral")
