"""Every figure the documentation quotes, measured on the code it documents.

``make docs`` (and so CI) runs this before ``sphinx-build``; nothing in ``docs/`` writes
a figure by hand. It writes ``docs/_generated/`` (git-ignored):

* ``figures.json``: the inline figures, which ``docs/conf.py`` hands to MyST as
  substitutions (``{{ name }}`` in a page);
* ``*.txt``: what a command prints (``tpgen design``, ``emit``, ``sil``), for
  ``literalinclude``;
* ``*.md``: tables (the firmware images, what holds on the plant), for ``include``.

The jobs run the real functions (the CLI's ``main`` in-process where a page quotes a
command's output) on two worker processes::

    python docs/figures.py [OUT_DIR]
"""

from __future__ import annotations

import contextlib
import io
import json
import re
import sys
import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"
OUT = ROOT / "docs" / "_generated"
sys.path.insert(0, str(ROOT))

#: every inline figure the pages may quote ({{ name }}); tests/test_docs.py checks that
#: the pages use no other name and that each job fills its own
KEYS = {
    "design": ("preset_sv_line", "preset_tp_error_max", "lmi_gains", "lmi_decay_rate"),
    "module": ("fp_steps", "fp_max_du", "fp_max_du_lsb", "fp_du_bound",
               "demo_du_bound", "stm32f4_flash", "stm32f4_ram", "mps2_flash", "mps2_ram"),
    "guarantees": (),
    "verdicts": ("verdict_cost_s", "preset_limit_cycle", "preset_1s_loop",
                 "preset_1s_reason", "refined_30s_loop", "refined_sweep", "integral_sweep",
                 "lmi_decay_line", "small101_omega", "small101_re_eig"),
    "identify": ("exp_delta", "exp_robust_sigma", "lorentz_robust_sigma", "cv_unexplained"),
    "cost": ("int_insn_min", "int_insn_mean", "int_insn_max", "int_tick_mps2", "int_inputs", "int_cycles_min",
             "int_cycles_max", "int_us_mps2", "int_cycles_stm32", "int_us_stm32",
             "int_stack"),
}


def cli(*args: str) -> str:
    """What ``tpgen ARGS`` prints (stdout, then stderr), run in this process; a non-zero
    status is an error of the docs build."""
    from tpgen.cli import main
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        status = main(list(args))
    if status not in (0, 1):
        raise RuntimeError(f"tpgen {' '.join(args)} exited {status}: {err.getvalue()}")
    return out.getvalue() + err.getvalue()


def _line(text: str, start: str) -> str:
    return next(ln for ln in text.splitlines() if ln.startswith(start))


# -- jobs: each returns ({file name: text}, {figure name: value}) ------------------------

def design_job() -> tuple[dict[str, str], dict[str, str]]:
    """``tpgen design`` of the preset and of examples/dc_servo_lmi.toml."""
    preset = cli("design")
    lmi = cli("design", str(EXAMPLES / "dc_servo_lmi.toml"))
    gains = re.findall(r"^\s+\d+\s+\S+\s+(\[[^\]]+\])", lmi, re.M)
    rate = re.search(r"stability: certified, decay rate (\S+) 1/s", lmi)
    values = {
        "preset_sv_line": _line(preset, "singular values:"),
        "preset_tp_error_max": re.search(r"TP error .*: max (\S+),", preset)[1],
        "lmi_gains": " = ".join(dict.fromkeys(gains)),     # one gain when both agree
        "lmi_decay_rate": rate[1],
    }
    return {"design_preset.txt": f"$ tpgen design\n{preset}",
            "design_lmi.txt": f"$ tpgen design examples/dc_servo_lmi.toml\n{lmi}"}, values


def _fixed_point_error(module_dir: Path) -> dict[str, str]:
    """The fixed-point figure of ``tpgen plot`` (its SIL run and its |u_C - u_float|)."""
    import numpy as np
    from tpgen.codegen.manifest import Module
    from tpgen.report.plots import SIL_DURATION
    from tpgen.verify.sil import float_control_batch, run_sil
    module = Module.from_dir(module_dir)
    sil = run_sil(module_dir, case="nm-tp", duration=SIL_DURATION)
    d = module.designed()
    lsb = 2.0 ** -module.output.frac_bits
    n = len(sil.u_words)
    du = np.abs(np.asarray(sil.u_words, float) * lsb
                - float_control_batch(d.model, d.ctrl, sil.x[:n]))
    worst = float(du.max())
    return {"fp_steps": f"{n:,}".replace(",", " "), "fp_max_du": f"{worst:.3g}",
            "fp_max_du_lsb": f"{worst / lsb:.3g}", "fp_du_bound": f"{module.plan.du_bound:.3g}"}


def _images(modules: dict[str, Path], build: Path) -> tuple[str, dict[str, str]]:
    """Flash and RAM of the PIL image of each module on each board."""
    from tpgen.target.boards import board_names
    from tpgen.target.firmware import build_firmware
    rows = ["| image | " + " | ".join(f"{b} flash / RAM" for b in board_names()) + " |",
            "| --- |" + " --- |" * len(board_names())]
    sizes = {}
    for label, mdir in modules.items():
        cells = []
        for board in board_names():
            img = build_firmware(mdir, build / f"{mdir.name}_{board}", board=board)
            sizes[(label, board)] = img
            cells.append(f"{img.flash_bytes:,} B / {img.ram_bytes:,} B".replace(",", " "))
        rows.append(f"| {label} | " + " | ".join(cells) + " |")
    demo = next(iter(modules))
    values = {"stm32f4_flash": str(sizes[(demo, "stm32f4")].flash_bytes),
              "stm32f4_ram": str(sizes[(demo, "stm32f4")].ram_bytes),
              "mps2_flash": str(sizes[(demo, "mps2-an386")].flash_bytes),
              "mps2_ram": str(sizes[(demo, "mps2-an386")].ram_bytes)}
    return "\n".join(rows) + "\n", values


def module_job() -> tuple[dict[str, str], dict[str, str]]:
    """``make demo``'s module (examples/dc_servo.toml): emit, sil, the fixed-point
    figure, and the firmware images of it and of the integral example."""
    with tempfile.TemporaryDirectory() as tmp:
        demo, integral = Path(tmp) / "dc_servo", Path(tmp) / "dc_servo_i"
        emit = cli("emit", str(EXAMPLES / "dc_servo.toml"), "--target", "dsp", "-o", str(demo))
        cli("emit", str(EXAMPLES / "dc_servo_integral.toml"), "--target", "dsp",
            "-o", str(integral))
        sil = cli("sil", str(demo), "--duration", "30")          # as make demo
        values = _fixed_point_error(demo)
        table, sizes = _images({"`examples/dc_servo.toml`": demo,
                                "`examples/dc_servo_integral.toml`": integral}, Path(tmp))
    emit = emit.replace(tmp, "build")
    values |= sizes | {"demo_du_bound": re.search(r"\|u_C - u_float\| <= (\S+) V", emit)[1]}
    return {"emit_dc_servo.txt": "$ tpgen emit examples/dc_servo.toml --target dsp\n" + emit,
            "sil_dc_servo.txt": "$ tpgen sil build/dc_servo --duration 30\n"
                                + sil.replace(tmp, "build"),
            "image_sizes.md": table}, values


def cost_job() -> tuple[dict[str, str], dict[str, str]]:
    """The step's cost on the Cortex-M4: ``tpgen firmware``'s two cost lines for make
    demo's module, and the integral example's figures (``target_cost``)."""
    from tpgen.target.firmware import LOOP_OVERHEAD_CYCLES
    from tpgen.target.pil_loop import target_cost
    with tempfile.TemporaryDirectory() as tmp:
        demo, integral = Path(tmp) / "dc_servo", Path(tmp) / "dc_servo_i"
        cli("emit", str(EXAMPLES / "dc_servo.toml"), "--target", "dsp", "-o", str(demo))
        cli("emit", str(EXAMPLES / "dc_servo_integral.toml"), "--target", "dsp",
            "-o", str(integral))
        fw = cli("firmware", str(demo), "-o", f"{tmp}/fw")
        c = target_cost(integral)
    lines = [ln for ln in fw.splitlines() if "_step: " in ln or ln.lstrip().startswith(
        "worst case ")]
    text = ("$ tpgen emit examples/dc_servo.toml --target dsp\n"
            "$ tpgen firmware build/dc_servo\n  ...\n" + "\n".join(lines) + "\n")
    ins, cyc = c["instructions_per_step"], c["cycles_per_step"]
    mps2, stm = cyc["by_board"]["mps2-an386"], cyc["by_board"]["stm32f4"]
    values = {"int_insn_min": str(ins["min"]), "int_insn_max": str(ins["max"]),
              "int_insn_mean": f"{ins['mean']:.1f}",
              "int_tick_mps2": str(cyc["max"] + LOOP_OVERHEAD_CYCLES),
              "int_inputs": str(ins["n"]), "int_cycles_min": str(cyc["min"]),
              "int_cycles_max": str(cyc["max"]), "int_us_mps2": f"{mps2['microseconds']:.2f}",
              "int_cycles_stm32": str(stm["cycles"]), "int_us_stm32": f"{stm['microseconds']:.2f}",
              "int_stack": str(c["stack_usage_bytes"])}
    return {"firmware_cost.txt": text}, values


def _truth() -> dict[str, float]:
    """The true motor and friction of examples/make_friction_measurements.py."""
    import importlib.util
    spec = importlib.util.spec_from_file_location(
        "make_friction_measurements", EXAMPLES / "make_friction_measurements.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.MOTOR | {k: v for k, v in module.FRICTION.items() if k != "model"}


def identify_job() -> tuple[dict[str, str], dict[str, str]]:
    """``tpgen identify`` of the two files of examples/ (the second motor): what it
    prints, and its fits against the true values."""
    data, motor = "examples/friction_measurements.csv", "examples/second_motor.toml"
    transient = "examples/friction_transient.csv"
    steady = cli("identify", str(ROOT / data), str(ROOT / motor))
    trans = cli("identify", "--transient", str(ROOT / transient), str(ROOT / motor))
    exp = cli("identify", str(ROOT / data), str(ROOT / motor), "--model", "stribeck-exp")
    cv = cli("identify", str(ROOT / data), str(ROOT / motor), "--model", "coulomb-viscous")
    fits = {"steady-state": json.loads(cli("identify", str(ROOT / data), str(ROOT / motor),
                                           "--json")),
            "transient": json.loads(cli("identify", "--transient", str(ROOT / transient),
                                        str(ROOT / motor), "--json"))}
    truth = _truth()
    rows = ["| fit | parameter | true | fitted ± σ | (fitted − true) / σ |",
            "| --- | --- | --- | --- | --- |"]
    for kind, fit in fits.items():
        for name in fit["names"]:
            v, sd = fit["params"][name], fit["stderr"][name]
            rows.append(f"| {kind} | {name} | {truth[name]:g} | {v:.5g} ± {sd:.2g} | "
                        f"{(v - truth[name]) / sd:+.1f} |")
    text = "\n".join([f"$ tpgen identify {data} {motor}", steady.rstrip(),
                      f"$ tpgen identify --transient {transient} {motor}", trans])
    values = {"exp_delta": " ± ".join(re.search(r"^\s+delta\s+(\S+)\s+(\S+)", exp, re.M)
                                      .groups()),
              "exp_robust_sigma": re.search(r"robust sigma (\S+) N m", exp)[1],
              "lorentz_robust_sigma": re.search(r"robust sigma (\S+) N m", steady)[1],
              "cv_unexplained": re.search(r"RMS \S+ N m \((\S+ %) of", cv)[1]}
    return {"identify.txt": text.replace(str(ROOT) + "/", ""),
            "identify_truth.md": "\n".join(rows) + "\n"}, values


#: the budgets of the weight-table page, and the preset's declared ranges (its [fixedpoint]
#: table, as tests/test_weight_tol.py takes them)
WEIGHT_TOLS = (1e-2, 3e-3, 1e-3, 3e-4, 1e-4, 3e-5, 1e-5)
PRESET_RANGES = {"theta": [-0.2, 0.2], "omega": [-4.0, 4.0], "current": [-12.35, 12.35]}


#: a change that emits the config's own gains with this supply (control.u_max): a motor
#: that cannot break away, which design refuses, as a sweep's heavier friction can make it
WEAK_SUPPLY = "emitted with control.u_max"

#: the runs of the verdict examples (docs/verification.md): (config, its changes
#: (section.key = value on a copy of its raw dict), emitted with --unsafe-unstable-plant,
#: the ``tpgen sil`` arguments of each run); the config is a file in examples/ or "preset"
VERDICT_RUNS = (
    ("preset", {}, True, ("--duration 30", "--duration 1")),
    ("preset", {"tp.grid": "refined"}, False,
     ("--duration 30", "--duration 10", "--duration 1", "--sweep 4 --duration 30 --jobs 1")),
    ("preset", {"tp.grid": "refined", "fixedpoint": PRESET_RANGES, WEAK_SUPPLY: 0.05},
     False, ("--duration 5",)),
    ("small_servo.toml", {"friction.sign_gain": 500.0, "tp.grid": "uniform",
                          "tp.points": 101}, True, ("--duration 1",)),
    ("small_servo.toml", {"friction.sign_gain": 500.0, "tp.grid": "uniform"}, False,
     ("--duration 1",)),
    ("small_servo.toml", {"friction.sign_gain": 500.0}, False, ("--duration 4",)),
    ("dc_servo_integral.toml", {"tp.grid": "uniform"}, True,
     ("--case step --duration 5", "--case step --duration 0.05",
      "--case step --duration 0.1", "--case step --duration 0.2")),
    ("dc_servo_integral.toml", {}, False,
     ("--case step --duration 3", "--case ramp --duration 8",
      "--sweep 3 --duration 4 --jobs 1")),
    ("dc_servo_lmi.toml", {}, False, ("--duration 30",)),
)


def _varied(config: str, changes: dict) -> dict:
    """The raw dict of ``config`` (a copy) with ``changes`` applied."""
    import copy
    from tpgen.model.config import PRESETS, load_config
    raw = copy.deepcopy(PRESETS["dc-servo"] if config == "preset"
                        else load_config(EXAMPLES / config).raw)
    for key, value in changes.items():
        if key == WEAK_SUPPLY:
            continue
        section, _, name = key.partition(".")
        if name:
            raw.setdefault(section, {})[name] = value
        else:
            raw[section] = copy.deepcopy(value)
    return raw


def _emit_dsp(raw: dict, out: Path, unsafe: bool, weak: float | None = None) -> list[str]:
    """``tpgen emit --target dsp`` of a raw config dict (as the CLI's emit does); returns
    the plant gate's warnings (the module emitted anyway). ``weak``: the gains designed
    on ``raw`` emitted with that ``control.u_max`` (:data:`WEAK_SUPPLY`)."""
    import dataclasses
    from tpgen.control.plantloop import UNSAFE_FLAG
    from tpgen.model.config import config_from_dict
    from tpgen.pipeline import (certificate_record, certify_servo, design_servo,
                                emit_servo, plan_servo, plant_check, plant_gate,
                                quality_warnings, stability_gate)
    d = design_servo(config_from_dict(raw))
    if weak is not None:
        cfg = config_from_dict({**raw, "control": {**raw["control"], "u_max": weak}})
        d = dataclasses.replace(d, cfg=cfg, ctrl=dataclasses.replace(d.ctrl, u_max=weak))
    cert = certify_servo(d)
    stability_gate(d, cert)
    plan = plan_servo(d)
    check = plant_check(d, plan)
    gate = plant_gate(d, check, unsafe=unsafe)
    plant = check.to_dict() | ({"override": UNSAFE_FLAG} if not check.stable else {})
    emit_servo(d, "dsp", out, plan=plan, certificate=certificate_record(cert, check, d, plan),
               warnings=quality_warnings(d, plan.du_bound), plant_check=plant)
    return gate


def _verdict_lines(text: str) -> list[str]:
    """What ``tpgen sil`` prints from its verdict on: the settling figures of a tracking
    case, the ``loop:`` line and its reason, the decay check, a sweep's counts and first
    failure, PASS/FAIL."""
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    first = next(i for i, ln in enumerate(lines)
                 if ln.startswith(("settling time", "loop:", "converged:")))
    return lines[first:]


def _config_cell(config: str, changes: dict, unsafe: bool) -> str:
    name = "the preset" if config == "preset" else f"`examples/{config}`"
    sets = [f"`{k} = {json.dumps(v)}`" if "." in k else f"`[{k}]` " + ", ".join(
            f"`{n} = {json.dumps(r)}`" for n, r in v.items()) for k, v in changes.items()
            if k != WEAK_SUPPLY]
    if WEAK_SUPPLY in changes:
        sets.append(f"its gains {WEAK_SUPPLY} = {changes[WEAK_SUPPLY]:g} (a motor that "
                    "cannot break away: `tpgen design` refuses it)")
    return ", ".join([name] + sets + (["emitted with `--unsafe-unstable-plant`"]
                                      if unsafe else []))


def _cell(lines: list[str]) -> str:
    return "<br>".join("`" + ln.replace("|", "\\|") + "`" for ln in lines)


def _verdict_cost(module_dir: Path, duration: float) -> str:
    """CPU seconds of the verdict (``judge_module_run``) of a ``duration`` SIL run."""
    import time
    import numpy as np
    from tpgen.codegen.manifest import Module
    from tpgen.verify.sil import run_sil
    from tpgen.verify.verdict import judge_module_run
    sil = run_sil(module_dir, case="nm-tp", duration=duration)
    module = Module.from_dir(module_dir)
    u, lsb = module.designed().cfg.control.u_max, 2.0 ** -module.output.frac_bits
    t0 = time.process_time()
    judge_module_run(module, "nm-tp", sil.x, np.asarray(sil.u_words, float) * lsb, u)
    return f"{time.process_time() - t0:.2g}"


def verdict_job() -> tuple[dict[str, str], dict[str, str]]:
    """The verdict examples: each run of :data:`VERDICT_RUNS` emitted and run by
    ``tpgen sil`` (compiled plant), its verdict lines as printed."""
    rows = ["| config | `tpgen sil` | what it prints |", "| --- | --- | --- |"]
    out: dict[tuple, list[str]] = {}
    gate: dict[int, list[str]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for i, (config, changes, unsafe, runs) in enumerate(VERDICT_RUNS):
            mdir = Path(tmp) / f"m{i}"
            gate[i] = _emit_dsp(_varied(config, changes), mdir, unsafe,
                                changes.get(WEAK_SUPPLY))
            for args in runs:
                out[i, args] = _verdict_lines(cli("sil", str(mdir), *args.split()))
                rows.append(f"| {_config_cell(config, changes, unsafe)} | `{args}` | "
                            f"{_cell(out[i, args])} |")
        cost = _verdict_cost(Path(tmp) / "m0", 30.0)
    loop = {k: next(ln for ln in v if ln.startswith(("loop:", "converged:")))
            for k, v in out.items()}
    lines = {"preset_limit_cycle": loop[0, "--duration 30"].removeprefix("loop: "),
             "preset_1s_loop": loop[0, "--duration 1"],
             "preset_1s_reason": out[0, "--duration 1"][1],
             "refined_30s_loop": loop[1, "--duration 30"],
             "refined_sweep": loop[1, "--sweep 4 --duration 30 --jobs 1"],
             "integral_sweep": loop[7, "--sweep 3 --duration 4 --jobs 1"],
             "lmi_decay_line": out[8, "--duration 30"][1]}
    small = re.search(r"unstable at omega = -?(\S+) rad/s \(max Re\(eig\) = (\S+) 1/s",
                      gate[3][0])                 # small_servo, 101 uniform points
    values = {"verdict_cost_s": cost, "small101_omega": f"{float(small[1]):.2g}",
              "small101_re_eig": small[2]}
    return {"verdicts.md": "\n".join(rows) + "\n"}, values | {
        k: f"`{v}`" for k, v in lines.items()}                   # the lines verbatim


def weight_table_job() -> tuple[dict[str, str], dict[str, str]]:
    """The weight table and ``du_bound`` of the preset and of examples/small_servo.toml
    for each ``[fixedpoint] weight_tol`` (``make_plan``, as emit plans them)."""
    from tpgen.codegen.fixedpoint import make_plan
    from tpgen.errors import InputError
    from tpgen.model.config import PRESETS, config_from_dict, load_config
    from tpgen.pipeline import design_servo
    small = load_config(EXAMPLES / "small_servo.toml").raw
    cases = [(PRESETS["dc-servo"], PRESET_RANGES), (small, None)]
    cols = []
    for raw, ranges in cases:
        d = design_servo(config_from_dict(raw))
        cells = []
        for tol in WEIGHT_TOLS:
            r = dict(raw, fixedpoint=dict(raw.get("fixedpoint", {}), weight_tol=tol))
            try:
                p = make_plan(config_from_dict(r), d.model, d.ctrl, ranges)
            except InputError as exc:
                cells.append(f"refused (`{exc.key}`)")
                continue
            cells.append(f"{p.lut.bytes} B ({p.lut.rows} rows, {p.lut.row_format}), "
                         f"{p.lut.max_weight_error:.2g}, {p.du_bound:.2g} V")
        cols.append(cells)
    rows = ["| `[fixedpoint] weight_tol` | preset: table, max weight error, du_bound "
            "| `examples/small_servo.toml` |", "| --- | --- | --- |"]
    rows += [f"| {tol:g}{' (default)' if tol == 1e-3 else ''} | {a} | {b} |"
             for tol, a, b in zip(WEIGHT_TOLS, *cols)]
    return {"weight_tol.md": "\n".join(rows) + "\n"}, {}


def guarantee_job(config: str) -> dict:
    """One row of examples/plant_guarantees.py's table."""
    return _plant_guarantees().example_row(config)


def _plant_guarantees():
    import importlib.util
    spec = importlib.util.spec_from_file_location("plant_guarantees",
                                                  EXAMPLES / "plant_guarantees.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def timing_table() -> str:
    """The commands of ``make bench`` (:data:`benchmarks.run.COMMANDS`), whole process,
    best of 3 after a warm-up run, measured here and now before the other jobs start:
    the wall time, its ratio to the 0.2.0 baseline and the target."""
    import os
    import tempfile as tf
    from benchmarks.run import BASELINE_DATE, COMMANDS, _command_times
    rows = [f"| command (whole process) | wall time here | CPU time | 0.2.0 "
            f"({BASELINE_DATE}) | target |", "| --- | --- | --- | --- | --- |"]
    load = os.getloadavg()[0]
    with tf.TemporaryDirectory() as tmp:
        module = f"{tmp}/sil_module"
        _command_times(["emit", "examples/dc_servo.toml", "--target", "dsp", "-o", module],
                       repeat=0)
        for name, argv, base, target in COMMANDS:
            wall, cpu, _ = _command_times([a.format(tmp=tmp, module=module) for a in argv],
                                          repeat=3)
            was = "—" if base is None else f"{base:g} s ({wall / base:.2f} ×)"
            rows.append(f"| `tpgen {name}` | {wall:.2f} s | {cpu:.2f} s | {was} | "
                        f"≤ {target:g} s |")
    return ("\n".join(rows) + f"\n\n(Measured by `docs/figures.py` on {os.cpu_count()} "
            f"cores at a load average of {load:.1f}, best of 3 runs after a warm-up.)\n")


# -- main ---------------------------------------------------------------------------------

def _run(job):
    fn, *args = job
    try:
        return fn(*args)
    except Exception as exc:                  # tpgen's errors do not pickle back: say it here
        raise RuntimeError(f"{fn.__name__}{tuple(args)}: {type(exc).__name__}: {exc}") from None


def generate(out: Path = OUT, workers: int = 2) -> dict[str, str]:
    """Run every job and write ``out``; returns the inline figures."""
    timing = timing_table()
    pg = _plant_guarantees()
    jobs = [(verdict_job,)] + [(guarantee_job, c) for c in pg.CONFIGS] + [
        (module_job,), (design_job,), (weight_table_job,), (cost_job,),
        (identify_job,)]                                                  # longest first
    with ProcessPoolExecutor(workers) as ex:
        results = list(ex.map(_run, jobs))
    n = len(pg.CONFIGS)
    files = {"plant_guarantees.md": pg.table(results[1:n + 1]) + "\n", "timing.md": timing}
    values: dict[str, str] = {}
    for f, v in results[:1] + results[n + 1:]:
        files |= f
        values |= v
    missing = {k for ks in KEYS.values() for k in ks} - set(values)
    if missing:
        raise RuntimeError(f"figures not produced: {sorted(missing)}")
    out.mkdir(parents=True, exist_ok=True)
    for name, text in files.items():
        (out / name).write_text(text, encoding="utf-8")
    (out / "figures.json").write_text(json.dumps(values, indent=1, sort_keys=True) + "\n",
                                      encoding="utf-8")
    return values


if __name__ == "__main__":
    for k, v in sorted(generate(Path(sys.argv[1]) if len(sys.argv) > 1 else OUT).items()):
        print(f"{k} = {v}")
