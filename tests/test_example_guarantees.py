"""Every shipped example that emits holds on the plant (issue 20, "Done when"): the plant
inside its TP polytope, a 30 s C loop on the nonlinear plant that settles with no limit
cycle, and for a certified module a measured decay of V on the plant of at least 0.9 x
the certified rate above the floor. The docs' table (docs/verification.md) is printed
by the same function (examples/plant_guarantees.py, through docs/figures.py). Before the plant gate the preset emitted and its 30 s
loop was a limit cycle; before the every-pair certificate dc_servo_lmi claimed 0.50 1/s
and decayed at 0.34."""

import importlib.util

import pytest

from .conftest import ROOT

_spec = importlib.util.spec_from_file_location("plant_guarantees",
                                               ROOT / "examples" / "plant_guarantees.py")
pg = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(pg)

EMITTING = ("dc_servo.toml", "dc_servo_integral.toml", "dc_servo_lmi.toml",
            "my_motor_tuned.toml", "second_motor.toml", "small_servo.toml")


@pytest.mark.parametrize("config", EMITTING)
def test_example_holds_on_the_plant(config):
    r = pg.example_row(config)
    assert r["emits"], r.get("refused")
    assert r["inclusion"] is True
    assert r["plant_max_real_eig"] < 0 and r["plant_max_abs_eig"] < 1
    assert r["verdict"] in ("converged", "tracked"), r["loop"]
    assert r["pass"] and r["mismatches"] == 0
    if r["certified"]:
        assert r["measured_decay"] is not None
        assert r["measured_decay"] >= 0.9 * r["decay_rate"]


@pytest.mark.parametrize("config,key", [("dc-servo", "tp.grid"),
                                        ("my_motor.toml", "control.sample_time")])
def test_refused_examples_name_the_key(config, key):
    r = pg.example_row(config, duration=1.0)
    assert not r["emits"] and r["refused"].startswith(key + ":")


def test_the_table_lists_every_config():
    rows = [{"config": "a", "grid": "refined", "emits": False, "refused": "tp.grid: x"},
            {"config": "b", "grid": "refined", "emits": True, "inclusion": True,
             "plant_max_real_eig": -1.0, "certified": True, "decay_rate": 0.4,
             "floor": 1e-7, "measured_decay": 0.6, "verdict": "converged",
             "final_error": 1e-8}]
    t = pg.table(rows).splitlines()
    assert len(t) == 4 and "emit refuses (`tp.grid`)" in t[2]
    assert "| b | refined | holds | -1 | 0.4 | 1e-07 | 0.6 | converged" in t[3]
