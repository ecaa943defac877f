"""The generated C under cppcheck's MISRA C:2012 addon, cppcheck --enable=all and the Clang
static analyzer: every finding is in the module's deviation record (manifest ``misra``),
on a line that carries the deviation's marker, every record entry is found, and nothing
else is reported.

Modules: the preset (dsp, host, plant), examples/small_servo.toml, the integral-action
example, a two-sided table, floor rounding and a two-parameter module; with them the
firmware glue header, the SIL loop driver and the stand-alone harness. The dsp modules
are checked in both configurations: the portable C99 path (no define) and the ARM DSP
path (``__ARM_FEATURE_DSP``: inline asm).
"""

from __future__ import annotations

import copy
import shutil
import tomllib
from pathlib import Path

import pytest

from tpgen.codegen.emit import emit_files, manifest_for_plan, render_harness
from tpgen.codegen.render import render_plan
from tpgen.codegen.manifest import Module
from tpgen.codegen.misra_record import CHECKER, DEVIATIONS, marker_lines, misra_record
from tpgen.codegen.plant import emit_plant, render_plant
from tpgen.target.firmware import missing_tools, render_glue_header
from tpgen.verify.compiled import render_sil_loop
from tpgen.verify.misra import (Finding, checker_name, compare_record, run_configurations,
                                scan_build)

from .conftest import ROOT

pytestmark = pytest.mark.skipif(bool(missing_tools("cppcheck", "scan-build", "clang")),
                                reason="needs cppcheck and clang-tools (scan-build)")

PORTABLE = [()]
BOTH = [(), ("__ARM_FEATURE_DSP",)]

#: A caller of the entry points that Python (cffi) and the integrator call: the SIL loop's
#: run, the plant's default parameters and, with integral action, the bumpless transfer
#: (written here, outside the generated files; its own findings are not counted).
DRIVER = """#include <stdint.h>
#include "{name}.h"
#include "{pname}_plant.h"

long {name}_loop_run(const {pname}_plant_params_t *pp, const double x0[3], long steps,
                  double *x_out, double *u_out, int32_t *xw_out, int32_t *uw_out);

int main(void)
{{
    {pname}_plant_params_t pp;
    static const double x0[3] = {{ 0.0, 0.0, 0.0 }};
    double x_out[9];
    double u_out[2];
    long n;
{bumpless}
    {pname}_plant_default_params(&pp);
    n = {name}_loop_run(&pp, x0, 2L, x_out, u_out, (int32_t *)0, (int32_t *)0);
    return (n == 2L) ? 0 : 1;
}}
"""
BUMPLESS = {"dsp": """    {{
        {name}_state_t st;
        static const int32_t x[3] = {{ 0, 0, 0 }};
        static const int32_t r[1] = {{ 0 }};
        {name}_init(&st);
        {name}_bumpless(&st, x, r, 0);
    }}""", "host": """    {{
        {name}_state_t st;
        static const double x[3] = {{ 0.0, 0.0, 0.0 }};
        static const double r[1] = {{ 0.0 }};
        {name}_init(&st);
        {name}_bumpless(&st, x, r, 0.0);
    }}"""}


def _emit_servo(raw: dict, out: Path) -> None:
    from tpgen.model.config import config_from_dict
    from tpgen.pipeline import design_servo, emit_servo
    cfg = config_from_dict(raw)
    d = design_servo(cfg)
    for target in ("dsp", "host"):
        emit_servo(d, target, out / target)
    emit_plant(cfg, out / "plant")


def _example(name: str) -> dict:
    return tomllib.loads((ROOT / "examples" / name).read_text())


def _nd(out: Path) -> None:
    from tpgen.codegen.fixedpoint import plan_controller
    from tpgen.control.design import design
    from tpgen.tp.transform import transform
    from .test_nd_controller import RANGES, S
    model = transform(S, RANGES[:2], [41, 81], hull="cno")
    ctrl = design(model, [-2.0, -5.0, -30.0], u_max=10.0)
    signals = [{"name": f"x{j}", "unit": "-", "range": r} for j, r in enumerate(RANGES)]
    plan = plan_controller("nd_demo", model, ctrl.gains.reshape(-1, 3), sched=[0, 1],
                           signals=signals, u_max=10.0, sample_time=1e-3)
    for target in ("dsp", "host"):
        files = render_plan(plan, target, "0" * 64)
        emit_files(out / target, files, manifest_for_plan(plan, target, files, "0" * 64))


def _two_sided() -> dict:
    raw = _example("small_servo.toml")
    raw["tp"]["domain"] = [-10.0, 30.0]
    raw["fixedpoint"]["omega"] = [-1.0, 30.0]
    return raw


def _floor() -> dict:
    from tpgen.model.config import PRESETS
    raw = copy.deepcopy(PRESETS["dc-servo"])
    raw["fixedpoint"] = {"rounding": "floor", "theta": [-0.2, 0.2], "omega": [-4.0, 4.0],
                         "current": [-12.35, 12.35]}
    return raw


SERVOS = ["small", "integral", "two-sided", "floor"]


@pytest.fixture(scope="module")
def modules(dsp_dir, preset, tmp_path_factory):
    """Module folders by (case, target): the preset's dsp module is the session's."""
    root = tmp_path_factory.mktemp("misra")
    from tpgen.pipeline import emit_servo
    emit_servo(preset, "host", root / "preset" / "host")
    emit_plant(preset.cfg, root / "preset" / "plant")
    dirs = {("preset", "dsp"): Path(dsp_dir), ("preset", "host"): root / "preset" / "host",
            ("preset", "plant"): root / "preset" / "plant"}
    raws = {"small": _example("small_servo.toml"),
            "integral": _example("dc_servo_integral.toml"),
            "two-sided": _two_sided(), "floor": _floor()}
    for case in SERVOS:
        _emit_servo(raws[case], root / case)
        for t in ("dsp", "host", "plant"):
            dirs[(case, t)] = root / case / t
    _nd(root / "nd")
    dirs[("nd", "dsp")], dirs[("nd", "host")] = root / "nd" / "dsp", root / "nd" / "host"
    return dirs


CASES = [("preset", "dsp"), ("preset", "host"), ("preset", "plant")] + \
    [(c, t) for c in SERVOS for t in ("dsp", "host", "plant")] + [("nd", "dsp"), ("nd", "host")]


def _sources(d: Path) -> list[Path]:
    return sorted(p for p in d.iterdir() if p.suffix in (".c", ".h"))


def _check(files: list[Path], record: dict, configurations, *, counted=None) -> list[Finding]:
    """Run cppcheck over ``files`` (together), assert the MISRA findings of the
    ``counted`` files (default: all) match ``record`` exactly with each on a line marked
    for its rule, and return the non-MISRA findings (of every file)."""
    counted = {str(f) for f in (files if counted is None else counted)}
    findings = run_configurations(files, configurations,
                                  include_dirs=sorted({str(f.parent) for f in files}))
    mine = [f for f in findings if f.file in counted]
    assert compare_record(mine, record["deviations"]) == []
    marked = {(str(f), n, DEVIATIONS[i].rule) for f in files if str(f) in counted
              for n, i in marker_lines(f.read_text())}
    unmarked = [str(f) for f in mine if f.rule and (f.file, f.line, f.rule) not in marked]
    assert unmarked == [], "findings on lines without their deviation marker"
    return [f for f in findings if f.rule is None]


def test_the_record_names_the_checker_it_was_verified_with():
    assert checker_name() == CHECKER


@pytest.mark.parametrize("case,target", CASES, ids=[f"{c}-{t}" for c, t in CASES])
def test_misra_findings_are_the_manifest_record(modules, case, target):
    """The MISRA run over the module's own files equals the manifest's record, rule by
    rule (a finding not in it fails, an entry not found fails)."""
    d = modules[(case, target)]
    m = Module.from_dir(d, target=target)
    record = m.misra
    assert record["checker"] == CHECKER
    files = {p.name: p.read_bytes() for p in _sources(d)}
    assert record == misra_record(files)                       # what emit counted
    _check(_sources(d), record, BOTH if target == "dsp" else PORTABLE)


@pytest.mark.parametrize("case,target", [c for c in CASES if c[1] != "plant"],
                         ids=[f"{c}-{t}" for c, t in CASES if t != "plant"])
def test_with_its_callers_nothing_else_is_reported(modules, case, target, tmp_path):
    """The module with the plant, the SIL loop (and the harness): cppcheck --enable=all
    reports nothing but the recorded MISRA deviations — unusedFunction sees the calls —
    and scan-build reports nothing."""
    d = modules[(case, target)]
    m = Module.from_dir(d, target=target)
    work = tmp_path / "w"
    work.mkdir()
    for p in _sources(d):
        shutil.copy(p, work)
    plant = modules.get((case, "plant")) or modules[("preset", "plant")]
    pm = Module.from_dir(plant, target="plant")
    for p in _sources(plant):
        shutil.copy(p, work)
    loop = work / "sil_loop.c"
    loop.write_bytes(render_sil_loop(m, pm))
    integral = m.integral
    driver = work / "driver.c"
    driver.write_text(DRIVER.format(name=m.name, pname=pm.name,
                                    bumpless=BUMPLESS[target].format(name=m.name)
                                    if integral else ""))
    generated = sorted(p for p in work.iterdir() if p != driver)
    record = misra_record({p.name: p.read_bytes() for p in generated})
    other = _check(generated + [driver], record,
                   BOTH if target == "dsp" else PORTABLE, counted=generated)
    assert [str(f) for f in other] == []
    c_files = [p for p in generated if p.suffix == ".c"]
    assert scan_build(c_files + [driver], include_dirs=[work]) == []
    if target == "dsp" and not integral:
        h = tmp_path / "h"
        h.mkdir()
        for p in _sources(d):
            shutil.copy(p, h)
        (h / "harness.c").write_bytes(render_harness(m.to_dict()))
        files = _sources(h)
        record = misra_record({p.name: p.read_bytes() for p in files})
        assert [r["id"] for r in record["deviations"]] == \
            [r["id"] for r in m.misra["deviations"]] + ["D5"]
        assert [str(f) for f in _check(files, record, BOTH)] == []
        assert scan_build([p for p in files if p.suffix == ".c"], include_dirs=[h]) == []


@pytest.mark.parametrize("case", ["preset", "integral"])
def test_glue_header(modules, case, tmp_path):
    """tpgen_glue.h with the module: only its recorded CTRL_* macros (D4: the firmware
    uses them), nothing else."""
    d = modules[(case, "dsp")]
    for p in _sources(d):
        shutil.copy(p, tmp_path)
    glue = tmp_path / "tpgen_glue.h"
    glue.write_text(render_glue_header(Module.from_dir(d)))
    files = _sources(tmp_path)
    record = misra_record({p.name: p.read_bytes() for p in files})
    assert "D4" in [r["id"] for r in record["deviations"]]
    assert [str(f) for f in _check(files, record, BOTH) if f.id != "unusedFunction"] == []


@pytest.mark.parametrize("model", ["coulomb", "viscous", "coulomb-viscous", "stribeck-exp",
                                   "stribeck-lorentz"])
@pytest.mark.parametrize("smooth", [False, True], ids=["sign", "tanh"])
def test_plant_of_every_friction_model(model, smooth, tmp_path):
    from tpgen.model.config import PRESETS, config_from_dict
    from tpgen.model.friction import FRICTION_MODELS
    raw = copy.deepcopy(PRESETS["dc-servo"])
    values = dict(raw["friction"], delta=1.5)
    raw["friction"] = {k: values[k] for k in FRICTION_MODELS[model].params} | {
        "model": model, "sign": "smooth" if smooth else "exact", "sign_gain": 500.0}
    cfg = config_from_dict(raw)
    files = render_plant(cfg)
    for n, b in files.items():
        (tmp_path / n).write_bytes(b)
    record = misra_record(files)
    other = _check(_sources(tmp_path), record, PORTABLE)
    assert [f.id for f in other] == ["unusedFunction"] * 3     # the API, called by the rig


def test_a_violation_is_caught(modules, tmp_path):
    """A rendered module with one more violation (an unmarked rule 12.1, a removed
    marker) no longer matches its record."""
    d = modules[("preset", "dsp")]
    for p in _sources(d):
        shutil.copy(p, tmp_path)
    record = Module.from_dir(d).misra
    c = tmp_path / "dc_servo.c"
    src = c.read_text()
    bad = src.replace("u = (u > 1441792) ? 1441792 : ((u < -1441792) ? -1441792 : u);",
                      "u = u > 1441792 ? 1441792 : (u < -1441792 ? -1441792 : u);")
    assert bad != src
    c.write_text(bad)
    findings = run_configurations(_sources(tmp_path), BOTH, include_dirs=[tmp_path])
    problems = compare_record(findings, record["deviations"])
    assert len(problems) == 1 and problems[0].startswith("rule 12.1: 1 finding(s) not in "
                                                         "the deviation record")
    # a recorded deviation that is no longer there
    c.write_text(src)
    more = record["deviations"] + [{"rule": "10.1", "count": 1}]
    findings = run_configurations(_sources(tmp_path), BOTH, include_dirs=[tmp_path])
    assert compare_record(findings, more) == ["rule 10.1: in the deviation record (1) but "
                                              "not found"]
