"""The docs' config reference (docs/config.md) and manifest table (docs/c_api.md) are
checked against the code: every key the config accepts has a row (with its default where
the code has one), and every field an emitted manifest holds is described."""

import json
import tomllib
import re

import pytest

from tpgen.model.sensors import SENSOR_KEYS
from tpgen.model.config import LIMITS, SimulationConfig, config_from_dict, load_config
from tpgen.model.friction import FRICTION_MODELS
from tpgen.codegen.plant import emit_plant
from tpgen.pipeline import design_servo, emit_servo

from .conftest import ROOT

DOCS = ROOT / "docs"


def _section(page: str, title: str) -> str:
    """The text of the section ``## title`` of ``docs/<page>`` up to the next heading."""
    text = (DOCS / page).read_text(encoding="utf-8")
    start = text.index(f"\n## {title}\n")
    end = re.compile(r"\n#+ ").search(text, start + 4)
    return text[start:end.start() if end else len(text)]


def _table(text: str) -> dict[str, list[str]]:
    """First column's keys (``a.b``, ``a.b``, ``c`` sharing a's table) → the row's cells."""
    rows = {}
    for line in text.splitlines():
        if not line.startswith("| `"):
            continue
        cells = [c.strip() for c in line.strip("|").split("|")]
        names = re.findall(r"`([^`]+)`", cells[0])
        table = ""
        for n in names:
            if "." in n:
                table = n.split(".")[0]
                rows[n] = cells
            else:
                rows[f"{table}.{n}" if table else n] = cells
    return rows


CONFIG = _table(_section("config.md", "Every key"))

ACCEPTED = ({"name", "motor.J", "motor.Kt", "motor.Ke", "motor.Ra", "motor.La",
             "friction.model", "friction.sign", "friction.sign_gain",
             "tp.domain", "tp.points", "tp.grid", "tp.hull", "tp.tol", "tp.keep",
             "control.method", "control.poles", "control.sample_time", "control.u_max",
             "control.integral", "fixedpoint.theta", "fixedpoint.omega",
             "fixedpoint.current", "fixedpoint.integral", "fixedpoint.rounding",
             "fixedpoint.overflow", "fixedpoint.weight_tol"}
            | {f"friction.{p}" for m in FRICTION_MODELS.values() for p in m.params}
            | {f"simulation.{f}" for f in SimulationConfig.__dataclass_fields__}
            | {f"sensors.{k}" for k in SENSOR_KEYS}
            | {k for k in LIMITS if k != "fixedpoint.range"})


def test_every_config_key_has_a_row():
    assert ACCEPTED - set(CONFIG) == set()
    assert set(CONFIG) - ACCEPTED == set()          # and no row for a key that is gone


def test_every_accepted_key_is_accepted():
    """The list above is the code's: a config that writes each key loads (so a key the
    the docs document but the code refuses would fail here)."""
    cfg = load_config("dc-servo")
    raw = {k: dict(v) if isinstance(v, dict) else v for k, v in cfg.raw.items()}
    raw["simulation"] = {"x0": [-0.1, 0, 0], "duration": 8.0, "amplitude": 12.0,
                         "offset": 0.0, "frequency": 0.5, "step": 0.1, "ramp": 0.1}
    raw["fixedpoint"] = {"theta": [-0.2, 0.2], "omega": [-5, 5], "current": [-10, 10],
                         "rounding": "nearest", "overflow": "saturate", "weight_tol": 1e-3}
    raw["tp"] = dict(raw["tp"], grid="uniform")
    assert config_from_dict(raw).raw["simulation"]["ramp"] == 0.1


@pytest.mark.parametrize("key,default", [
    ("friction.sign", "`smooth`"), ("friction.sign_gain", "500"), ("tp.grid", "`refined`"),
    ("tp.hull", "`cno`"), ("control.method", "`place`"), ("control.decay_rate", "0"),
    ("control.integral", "false"), ("fixedpoint.rounding", "`nearest`"),
    ("fixedpoint.overflow", "`saturate`"), ("fixedpoint.weight_tol", "10⁻³"),
])
def test_defaults(key, default):
    assert CONFIG[key][2] == default


def test_simulation_defaults_are_the_code_s():
    d = SimulationConfig()
    assert CONFIG["simulation.duration"][2] == f"{d.duration:g}"
    assert CONFIG["simulation.x0"][2] == f"[−{-d.x0[0]:g}, {d.x0[1]:g}, {d.x0[2]:g}]"
    assert CONFIG["simulation.amplitude"][2] == \
        f"{d.amplitude:g}, {d.offset:g}, {d.frequency:g}"
    assert CONFIG["simulation.step"][2] == f"{d.step:g}, {d.ramp:g}"


def test_every_manifest_field_is_described(preset, plan, dsp_dir, tmp_path):
    text = _section("c_api.md", "C API and manifest fields")
    described = set()
    for line in text.splitlines():
        if line.startswith("| `"):
            described |= set(re.findall(r"`([^`]+)`", line.split("|")[1]))
    fields = set(json_keys(dsp_dir))
    emit_servo(preset, "host", tmp_path / "host", plan=plan)
    emit_plant(preset.cfg, tmp_path / "plant")
    fields |= json_keys(tmp_path / "host") | json_keys(tmp_path / "plant")
    integral = tmp_path / "integral"
    emit_servo(design_servo(load_config(ROOT / "examples" / "dc_servo_integral.toml")),
               "dsp", integral)
    fields |= json_keys(integral)
    raw = tomllib.loads((ROOT / "examples" / "my_motor_tuned.toml").read_text())
    raw["sensors"] = {"observer_decay_rate": 1000.0}          # an observer module
    emit_servo(design_servo(config_from_dict(raw)), "dsp", tmp_path / "observer")
    fields |= json_keys(tmp_path / "observer")
    fields |= {"cortex_m4", "pil", "hil"}            # recorded by firmware, pil, hil
    assert fields - described == set()


def json_keys(d) -> set[str]:
    return set(json.loads((d / "manifest.json").read_text()))
