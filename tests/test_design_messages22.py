"""Design and emit messages that name the right thing (issue 22, items 10 and 13).

* A friction that makes a vertex uncontrollable is named by its ``[friction]`` keys
  (the identify snippet of item 10: coulomb-viscous with delta 9.99958, Fv 1e-10).
* A friction at rest the motor cannot overcome is refused naming ``friction.Fs``.
* ``emit --board`` checks the sample time against the board the user builds for.
"""

import dataclasses

import pytest

from tpgen import cli
from tpgen.errors import DesignError
from tpgen.model.config import load_config
from tpgen.model.friction import Friction
from tpgen.model.servo import check_breakaway, friction_stiffness, stall_torque
from tpgen.pipeline import design_servo

from .conftest import ROOT

MOTOR = ROOT / "examples" / "my_motor_tuned.toml"


def _with_friction(cfg, **kw):
    fr = dataclasses.replace(cfg.servo.friction, **kw)
    return dataclasses.replace(cfg, servo=dataclasses.replace(cfg.servo, friction=fr))


def test_the_identify_snippet_of_item_10_names_fv_and_delta():
    cfg = load_config(ROOT / "examples" / "my_motor.toml")
    cfg = _with_friction(cfg, model="coulomb-viscous", Fc=0.01, Fs=0.0, Fv=1e-10,
                         delta=9.99958)
    with pytest.raises(DesignError) as e:
        design_servo(cfg)
    msg = str(e.value)
    assert msg.startswith("vertex 1: uncontrollable (controllable rank 2 of 3)")
    assert "check friction.Fv, friction.delta" in msg
    # the viscous power at the domain's edge: 1e-10 * 50**9.99958 / 5e-5 = 3.9e9 1/s
    assert "a22 = -3.9e+09 1/s" in msg and "omega = -50 rad/s" in msg


def test_stiffness_is_named_by_the_part_that_makes_it():
    cfg = load_config(MOTOR)
    p, w, keys = friction_stiffness(cfg.servo, cfg.tp.domain)
    # k = 20: p(0) = -(Fv + 10 Fs) / J = -(1e-5 + 0.15) / 5e-5 = -3000.2 1/s at rest
    assert w == 0.0 and p == pytest.approx(-3000.2)
    assert keys == ("friction.Fc", "friction.Fs", "friction.sign_gain")
    visc = _with_friction(cfg, Fv=10.0)           # viscous 2e5 1/s everywhere beats it
    assert friction_stiffness(visc.servo, cfg.tp.domain)[2] == ("friction.Fv",)


def test_a_motor_that_cannot_break_away_is_refused_naming_fs():
    cfg = load_config(MOTOR)
    stall = stall_torque(cfg.servo.motor, cfg.control.u_max)
    assert stall == pytest.approx(0.05 * 24.0 / 1.5)          # 0.8 N m
    check_breakaway(cfg.servo, cfg.control.u_max)              # Fs = 0.015: fine
    stuck = _with_friction(cfg, Fc=0.5, Fs=0.9)
    with pytest.raises(DesignError) as e:
        design_servo(stuck)
    assert e.value.key == "friction.Fs"
    assert "0.9 N m, is not below the motor's stall torque" in e.value.message
    coulomb = Friction("coulomb", Fc=1.0, sign_gain=20.0)
    with pytest.raises(DesignError, match="friction.Fc"):
        check_breakaway(dataclasses.replace(cfg.servo, friction=coulomb), 24.0)


def _emit(capsys, tmp_path, ts, *extra):
    cfg = tmp_path / "m.toml"
    cfg.write_text(MOTOR.read_text().replace("sample_time = 1e-4 ", f"sample_time = {ts} "))
    rc = cli.main(["emit", str(cfg), "--target", "dsp", "-o", str(tmp_path / "out"),
                   *extra])
    return rc, capsys.readouterr()


def test_emit_board_checks_the_board_built_for(tmp_path, capsys):
    rc, io = _emit(capsys, tmp_path, "7e-6")
    assert rc == 2 and "175 cycles per tick at 25 MHz" in io.err
    assert io.err.rstrip().endswith("sample time >= 8e-06 s on the mps2-an386")
    rc, io = _emit(capsys, tmp_path, "7e-6", "--board", "stm32f4")
    assert rc == 0 and (tmp_path / "out" / "my_motor.c").is_file()


def test_emit_board_is_for_dsp_only(tmp_path, capsys):
    rc = cli.main(["emit", str(MOTOR), "--target", "host", "-o", str(tmp_path / "h"),
                   "--board", "stm32f4"])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("tpgen: error: --board: ") and "--target dsp" in err
    assert not (tmp_path / "h").exists()
