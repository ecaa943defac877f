"""Issue 22, finding 15 ("Minor"): each sub-item reproduced, through the function that
holds the fix, or the CLI where the CLI is the subject."""

from __future__ import annotations

import copy
import re
from pathlib import Path

import pytest

from tpgen.errors import ConfigError
from tpgen.model.config import PRESETS, config_from_dict, firmware_names, load_config

ROOT = Path(__file__).resolve().parents[1]
FIRMWARE = ROOT / "firmware"


def _preset(**changes) -> dict:
    data = copy.deepcopy(PRESETS["dc-servo"])
    for dotted, value in changes.items():
        *path, key = dotted.split("__")
        t = data
        for p in path:
            t = t.setdefault(p, {})
        t[key] = value
    return data


# -- a TOML integer too large for a float names its key ---------------------------------

def test_an_integer_too_large_for_a_float_names_its_key(tmp_path):
    text = (ROOT / "examples" / "dc_servo.toml").read_text()
    big = "1" + "0" * 400
    f = tmp_path / "big.toml"
    f.write_text(re.sub(r"(?m)^J = .*$", f"J = {big}", text))
    with pytest.raises(ConfigError) as e:
        load_config(f)
    assert e.value.key == "motor.J"
    assert "401 digits" in str(e.value) and big not in str(e.value)
    # in a list, in any section, through the dict API too; negative as well
    with pytest.raises(ConfigError) as e:
        config_from_dict(_preset(tp__domain=[-(10 ** 309), 4]))
    assert e.value.key == "tp.domain"
    # the largest integer a float holds is a number like any other (then out of range)
    with pytest.raises(ConfigError) as e:
        config_from_dict(_preset(motor__J=int(1.7976931348623157e308)))
    assert e.value.key == "motor.J" and "outside the accepted range" in str(e.value)


# -- names the firmware build uses are refused ------------------------------------------

@pytest.mark.parametrize("name", ["hal", "board", "ctrl"])
def test_a_name_of_the_firmware_is_refused_with_the_reserved_list(name):
    with pytest.raises(ConfigError) as e:
        config_from_dict(_preset(name=name))
    assert e.value.key == "name"
    msg = str(e.value)
    assert f"{name!r} is reserved" in msg
    listed = msg.split("reserved names: ")[1].split(", ")
    assert listed == sorted(firmware_names()) and name in listed


def test_the_reserved_names_are_read_from_the_firmware_sources():
    # each reserved name is the prefix of an identifier the firmware's sources hold and
    # the module's header would declare again: <name>_init, <NAME>_NR, the guard <NAME>_H
    text = "\n".join(p.read_text() for p in [*FIRMWARE.glob("*.[ch]"),
                                             *FIRMWARE.glob("boards/*/*.[ch]")])
    names = firmware_names()
    for n in ("hal", "board", "ctrl", "pil_uart", "board_uart", "tpgen_hal"):
        assert n in names
    for n in names:
        assert re.search(rf"\b({n}_(init|step|state_t)|{n.upper()}_(H|NX|NR|NV))\b", text), n
    # the names of the examples and presets are not reserved
    assert "dc_servo" not in names and "my_motor" not in names
    config_from_dict(_preset(name="main"))      # a firmware file's stem alone does not clash


# -- identify --transient: a 1e-300 s step gives a readable sample count ------------------

def test_a_transient_run_with_tiny_steps_says_its_window_in_g_format(tmp_path):
    from tpgen.errors import InputError
    from tpgen.model.config import load_motor_config
    from tpgen.model.identify import fit_transient, read_transient
    f = tmp_path / "tiny.csv"
    f.write_text("time,voltage,velocity,current\n" + "".join(
        f"{k * 1e-300!r},{12.0 if k > 5 else 0.0},{0.001 * k},0.1\n" for k in range(200)))
    cfg = load_motor_config(ROOT / "examples" / "dc_servo.toml")
    with pytest.raises(InputError) as e:
        fit_transient(read_transient(f), cfg.motor["Kt"], cfg.friction_model(),
                      motor=dict(cfg.motor), source=f.name)
    msg = str(e.value)
    assert "only 0 windows of 2e+298 samples (0.02 s at the median step 1e-300 s)" in msg
    assert not re.search(r"\d{12}", msg) and len(msg) < 400


# -- an output path with a trailing '/' names a folder: refused ---------------------------

def test_an_output_path_ending_with_a_slash_is_refused_before_the_work(tmp_path, capsys):
    from tpgen.cli import main
    from tpgen.errors import OutputError
    from tpgen.util import check_output
    new = tmp_path / "new.csv"
    assert main(["simulate", "--case", "nm-tp", "--csv", f"{new}/"]) == 2
    err = capsys.readouterr().err
    assert err == f"tpgen: error: --csv: {new}/ ends with '/', which names a folder: " \
        "give a file name\n"
    assert not new.exists()
    old = tmp_path / "old.csv"
    old.write_text("kept\n")
    with pytest.raises(OutputError) as e:
        check_output(f"{old}/", key="-o")
    assert e.value.key == "-o" and old.read_text() == "kept\n"
    assert check_output(str(old)) is not None          # without the slash: the file


# -- emit -o FILE and firmware -o FILE: one refusal, one wording ----------------------------

def test_emit_and_firmware_refuse_a_file_for_a_folder_in_the_same_words(tmp_path, capsys,
                                                                      dsp_dir):
    from tpgen.cli import main
    from tpgen.errors import OutputError
    from tpgen.util import output_folder
    f = tmp_path / "afile"
    f.write_text("mine\n")
    want = f"tpgen: error: -o: {f} is a file, not a folder: name a folder (or remove the file)\n"
    for argv in (["emit", "--target", "dsp", "-o", str(f)],
                 ["emit", "--target", "plant", "-o", str(f)],
                 ["firmware", str(dsp_dir), "-o", str(f)]):
        assert main(argv) == 2, argv
        out, err = capsys.readouterr()
        assert (out, err) == ("", want), argv
    # the one place that says it: the plots' and the firmware build's folder too
    with pytest.raises(OutputError) as e:
        output_folder(f, key="-o")
    assert str(e.value) == want[len("tpgen: error: "):-1]
    assert f.read_text() == "mine\n"
    assert output_folder(tmp_path / "a" / "b").is_dir()


# -- flash with several modules: one line naming the problem ----------------------------------

def test_flash_without_a_build_among_several_modules_says_so_in_one_line(
        tmp_path, monkeypatch, capsys, dsp_dir):
    import shutil
    from tpgen.cli import main
    monkeypatch.chdir(tmp_path)
    for name in ("a", "b"):
        shutil.copytree(dsp_dir, tmp_path / "build" / name)
    assert main(["flash", "--dry-run"]) == 2
    out, err = capsys.readouterr()
    assert out == "" and err == (
        "tpgen: error: BUILD: not given, and build/ holds 2 dsp modules (build/a, build/b), "
        "so there is no default: name the build folder (`tpgen firmware` prints it)\n")
    shutil.rmtree(tmp_path / "build")
    assert main(["flash", "--dry-run"]) == 2
    assert capsys.readouterr().err == (
        "tpgen: error: BUILD: not given, and build/ holds no dsp module whose firmware to "
        "flash: name the build folder (`tpgen firmware` prints it)\n")


# -- pil -o FILE: the run's record, as --json prints it ---------------------------------------

class _FakePilRun(dict):
    def to_json(self) -> str:
        import json
        return json.dumps(self, indent=2)

    def format(self) -> str:
        return "PIL fake: PASS"


def test_pil_writes_its_record_to_o_and_refuses_a_folder_before_the_run(
        tmp_path, monkeypatch, capsys, dsp_dir):
    import json
    import tpgen.target.pil_loop as pil_loop
    from tpgen.cli import main
    runs = []

    def fake_run_pil(d, **kw):
        runs.append(kw)
        return _FakePilRun({"pass": True, "case": kw["case"], "steps": 10})
    monkeypatch.setattr(pil_loop, "run_pil", fake_run_pil)
    out = tmp_path / "pil.json"
    assert main(["pil", str(dsp_dir), "-o", str(out)]) == 0
    assert capsys.readouterr().out == "PIL fake: PASS\n"
    assert json.loads(out.read_text()) == {"pass": True, "case": "nm-tp", "steps": 10}
    assert main(["pil", str(dsp_dir), "--json", "--output", str(out)]) == 0
    assert capsys.readouterr().out == out.read_text()          # the same JSON
    assert main(["pil", str(dsp_dir), "-o", str(tmp_path)]) == 2   # a folder
    assert capsys.readouterr().err == f"tpgen: error: -o: {tmp_path} is a folder, not a file\n"
    assert len(runs) == 2                                      # refused before the run


# -- the report: its wording, and the warnings emit printed -------------------------------------

def test_the_report_says_what_an_lmi_design_requests():
    from tpgen.model.config import override_control
    from tpgen.pipeline import design_servo
    from tpgen.report.report import _gains_and_poles
    cfg = override_control(load_config("dc-servo"), method="lmi", decay_rate=2.5)
    lmi = _gains_and_poles(design_servo(cfg))
    assert lmi["method"] == "lmi" and "no poles requested" not in lmi["requested"]
    assert lmi["requested"] == ("gains from LMIs with a common Lyapunov function, decay rate "
                                "at least 2.5 1/s (no poles are placed)")
    place = _gains_and_poles(design_servo(load_config("dc-servo")))
    assert place["requested"] == "requested poles -1, -1750, -2500"
    template = (ROOT / "templates" / "report.html.j2").read_text()
    assert "requested poles {{" not in template          # the phrase is the context's own


@pytest.mark.parametrize("seconds, text", [
    (5.49e-3, "5.49 ms"), (250e-6, "250 µs"), (150e-6, "150 µs"), (1.5, "1.5 s"),
    (999e-9, "999 ns"), (1e-3, "1 ms"), (12.0, "12 s")])
def test_a_latency_is_printed_in_the_unit_of_its_magnitude(seconds, text):
    from tpgen.report.report import _seconds
    assert _seconds(seconds) == text


def test_the_report_counts_and_lists_the_warnings_emit_printed(tmp_path, monkeypatch, capsys):
    from tpgen.cli import main
    from tpgen.pipeline import certify_servo, design_servo
    from tpgen.report.report import emit_warnings, find_module, report_context
    monkeypatch.chdir(tmp_path)
    src = ROOT / "examples" / "dc_servo_integral.toml"
    assert main(["emit", str(src), "--target", "dsp", "-o", "mod"]) == 0
    printed = [ln[len("tpgen: warning: "):] for ln in capsys.readouterr().err.splitlines()]
    assert any("not certified" in w for w in printed)    # the stability gate's warning
    cfg = load_config(src)
    d = design_servo(cfg)
    module = find_module(cfg, "mod")
    assert emit_warnings(d, certify_servo(d), module) == printed
    ctx = report_context(d, module=module)   # was quality_warnings only: "0 warnings"
    assert ctx["warnings"] == printed and ctx["n_warnings"] == str(len(printed))


# -- plot / report on a module emitted with --method / --decay-rate -------------------------

def test_plot_names_the_control_options_a_module_was_emitted_with(tmp_path, capsys):
    from tpgen.cli import main
    from tpgen.errors import InputError
    from tpgen.model.config import override_control
    from tpgen.pipeline import design_servo, emit_servo, plan_servo
    from tpgen.report.report import find_module
    base = load_config("dc-servo")
    lmi = override_control(base, method="lmi", decay_rate=2.5)
    d = design_servo(lmi)
    out = tmp_path / "dc_servo"
    emit_servo(d, "dsp", out, plan=plan_servo(d))
    with pytest.raises(InputError) as e:
        find_module(base, out)
    assert str(e.value) == (f"--module: {out} was emitted from this config with --method lmi "
                            "--decay-rate 2.5: run this command with that too, or emit the "
                            "module again with this command's options")
    with pytest.raises(InputError, match="with --decay-rate 2.5: run this command"):
        find_module(override_control(base, method="lmi"), out)
    assert find_module(lmi, out).dir == out.resolve()
    # a config that differs in more than those options is another config, as before
    other = copy.deepcopy(base.raw)
    other["motor"]["J"] *= 2
    with pytest.raises(InputError, match="was emitted from another config than dc_servo's"):
        find_module(config_from_dict(other), out)
    # the CLI: one line, before any figure is drawn
    assert main(["plot", "--module", str(out), "-o", str(tmp_path / "plots")]) == 2
    assert capsys.readouterr().err == f"tpgen: error: {e.value}\n"
    assert main(["plot", "--method", "lmi", "--decay-rate", "2.5", "--module", str(out),
                 "-o", str(tmp_path / "plots")]) == 0
    assert "fixed_point_error.png" in capsys.readouterr().out


# -- packaging: no "Package would be ignored" -------------------------------------------------

def test_the_wheel_builds_without_setuptools_warnings_and_holds_every_board(tmp_path):
    import shutil
    import subprocess
    import sys
    import zipfile
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info")
    for name in ("tpgen", "templates", "firmware"):
        shutil.copytree(ROOT / name, src / name, ignore=ignore)
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
                        "--no-cache-dir", "-v", "-w", str(tmp_path / "dist"), str(src)],
                       capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert "would be ignored" not in r.stdout + r.stderr
    (wheel,) = (tmp_path / "dist").glob("tpgen-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    for board in FIRMWARE.glob("boards/*/board.toml"):
        for f in board.parent.iterdir():
            assert f"tpgen/firmware_src/boards/{board.parent.name}/{f.name}" in names
    assert "tpgen/firmware_src/main.c" in names and "tpgen/templates/report.html.j2" in names


# -- the walk-through writes under build/, never into the repository's root ---------------------

def test_every_file_the_walkthrough_writes_is_under_build():
    from tests.test_walkthrough import walkthrough_commands, walkthrough_folders
    outputs = [args[args.index(opt) + 1] for args in walkthrough_commands()
               for opt in ("-o", "--output", "--csv") if opt in args]
    assert len(outputs) == 3                      # identify, plot, report
    assert all(Path(o).parts[0] == "build" and len(Path(o).parts) > 1 for o in outputs)
    assert "build" in walkthrough_folders()       # made before identify writes into it
