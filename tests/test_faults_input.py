"""Input without limits (issue 9, items 6, 9, 10, 11 and "Limits before work", "Signals").

Every scenario through the CLI: exit 2 and exactly one line on stderr naming the key or
value (no traceback, no numpy warning, nothing on stdout), within seconds for special
files; SIGTERM/SIGHUP end a command like Ctrl-C with one line and 128 + signum; a config
the validator accepts emits C that passes the -Werror build.
"""

import copy
import json
import math
import os
import re
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from tpgen import cli as tpgen_cli
from tpgen.control.simulate import MAX_SUBSTEP
from tpgen.errors import ConfigError
from tpgen.model import config as config_mod
from tpgen.model.config import (LIMITS, MAX_CONFIG_BYTES, MAX_RK4_STEPS, MAX_SAMPLES, PRESETS,
                                check_run, config_from_dict, load_config)
from tpgen.verify.build import compile_check

from .conftest import ROOT, toml_of

PRESET = PRESETS["dc-servo"]


def _env():
    e = dict(os.environ)
    e["PYTHONPATH"] = str(ROOT) + os.pathsep + e.get("PYTHONPATH", "")
    return e


def _run(*args, timeout=60, cwd=None):
    """``python -m tpgen.cli ARGS`` with a timeout; (CompletedProcess, seconds)."""
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-m", "tpgen.cli", *map(str, args)],
                       capture_output=True, text=True, env=_env(), timeout=timeout, cwd=cwd)
    return r, time.monotonic() - t0


def _one_line_error(r, key):
    """Exit 2, nothing on stdout, one stderr line naming ``key``, no traceback."""
    assert r.returncode == 2, (r.returncode, r.stdout[-500:], r.stderr[-2000:])
    assert r.stdout == ""
    assert "Traceback" not in r.stderr and "Warning" not in r.stderr, r.stderr
    lines = r.stderr.splitlines()
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith("tpgen: error: ") and key in lines[0], lines[0]
    return lines[0]


def _changed(**changes):
    """The preset with ``section__key=value`` changes (value None deletes)."""
    d = copy.deepcopy(PRESET)
    for path, v in changes.items():
        *head, last = path.split("__")
        t = d
        for k in head:
            t = t.setdefault(k, {})
        if v is None:
            t.pop(last, None)
        else:
            t[last] = v
    return d


def _config_file(tmp_path, d, name="c.toml"):
    p = tmp_path / name
    p.write_text(toml_of(d))
    return p


# -- reading the config file ------------------------------------------------------------

def test_fifo_without_writer_fails_at_once(tmp_path):
    fifo = tmp_path / "servo.toml"
    os.mkfifo(fifo)
    r, dt = _run("design", fifo, timeout=20)
    line = _one_line_error(r, str(fifo))
    assert "not a regular file (a FIFO)" in line
    assert dt < 10


@pytest.mark.parametrize("path, kind", [("/dev/zero", "a character device"),
                                        ("/dev/null", "a character device")])
def test_device_fails_fast_without_reading(path, kind):
    r, dt = _run("design", path, timeout=20)
    assert kind in _one_line_error(r, path)
    assert dt < 10


def test_symlink_to_dev_zero_fails_fast(tmp_path):
    link = tmp_path / "servo.toml"
    link.symlink_to("/dev/zero")
    r, dt = _run("design", link, timeout=20)
    assert "not a regular file" in _one_line_error(r, str(link))
    assert dt < 10


def test_folder_is_not_a_config(tmp_path):
    r, _ = _run("design", tmp_path, timeout=20)
    assert "a folder" in _one_line_error(r, str(tmp_path))


def test_config_larger_than_the_cap(tmp_path):
    p = tmp_path / "big.toml"
    p.write_text(toml_of(PRESET) + ("# padding " + "x" * 100 + "\n") * (MAX_CONFIG_BYTES // 100))
    assert p.stat().st_size > MAX_CONFIG_BYTES
    r, _ = _run("design", p, timeout=20)
    assert "larger than a config may be" in _one_line_error(r, str(p))


def test_config_just_under_the_cap_is_read(tmp_path):
    text = toml_of(PRESET)
    p = tmp_path / "padded.toml"
    p.write_text(text + "#" * (MAX_CONFIG_BYTES - len(text) - 1) + "\n")
    assert p.stat().st_size == MAX_CONFIG_BYTES
    assert load_config(p).name == "dc_servo"


@pytest.mark.parametrize("text", ["x = " + "[" * 3000 + "]" * 3000,
                                  "x = " + "{a = " * 3000 + "1" + "}" * 3000])
def test_deeply_nested_toml(tmp_path, text):
    p = tmp_path / "deep.toml"
    p.write_text(text + "\n")
    r, _ = _run("design", p, timeout=30)
    assert "nested too deeply" in _one_line_error(r, str(p))


def test_empty_config_path():
    r, _ = _run("design", "")
    assert "the config path is empty" in _one_line_error(r, "config")


# -- numeric ranges of the config ------------------------------------------------------

SMALL = 1e-308
HUGE = 1e308
RANGE_CASES = [
    # (id, changes, key)
    ("sign_gain huge", dict(friction__sign_gain=HUGE), "friction.sign_gain"),
    ("J tiny", dict(motor__J=SMALL), "motor.J"),
    ("J huge", dict(motor__J=HUGE), "motor.J"),
    ("La tiny", dict(motor__La=SMALL), "motor.La"),
    ("Kt huge", dict(motor__Kt=HUGE), "motor.Kt"),
    ("Ke tiny", dict(motor__Ke=SMALL), "motor.Ke"),
    ("Ra huge", dict(motor__Ra=HUGE), "motor.Ra"),
    ("Fc huge", dict(friction__Fc=HUGE), "friction.Fc"),
    ("Fs huge", dict(friction__Fs=HUGE), "friction.Fs"),
    ("Fv huge", dict(friction__Fv=HUGE), "friction.Fv"),
    ("ws tiny", dict(friction__ws=SMALL), "friction.ws"),
    ("ws huge", dict(friction__ws=HUGE), "friction.ws"),
    ("delta huge", dict(friction__model="stribeck-exp", friction__delta=1e3),
     "friction.delta"),
    ("domain huge", dict(tp__domain=[-1e300, 1e300]), "tp.domain"),
    ("domain narrow", dict(tp__domain=[0.0, 1e-300]), "tp.domain"),
    ("keep huge", dict(tp__tol=None, tp__keep=10 ** 9), "tp.keep"),
    ("tol tiny", dict(tp__tol=SMALL), "tp.tol"),
    ("pole 0", dict(control__poles=[0.0, -1750.0, -2500.0]), "control.poles"),
    ("pole -1e-308", dict(control__poles=[-SMALL, -1750.0, -2500.0]), "control.poles"),
    ("pole +1e-308", dict(control__poles=[SMALL, -1750.0, -2500.0]), "control.poles"),
    ("pole imaginary", dict(control__poles=[-1.0, [0.0, 5.0], [0.0, -5.0]]),
     "control.poles"),
    ("pole huge", dict(control__poles=[-1.0, -1750.0, -1e12]), "control.poles"),
    ("sample_time tiny", dict(control__sample_time=1e-12), "control.sample_time"),
    ("sample_time too long", dict(control__sample_time=2.0), "control.sample_time"),
    ("u_max huge", dict(control__u_max=HUGE), "control.u_max"),
    ("fixedpoint too small", dict(fixedpoint={"theta": [-SMALL, SMALL]}), "fixedpoint.theta"),
    ("fixedpoint too large", dict(fixedpoint={"omega": [-1e300, 1e300]}), "fixedpoint.omega"),
    ("duration tiny", dict(simulation={"duration": SMALL}), "simulation.duration"),
    ("duration 1e9", dict(simulation={"duration": 1e9}), "simulation.duration"),
    ("duration 1e308", dict(simulation={"duration": HUGE}), "simulation.duration"),
    ("duration under one sample", dict(simulation={"duration": 1e-5}), "simulation.duration"),
    ("too many samples", dict(simulation={"duration": 1000.0}), "simulation.duration"),
    ("default duration at the fastest sample time", dict(control__sample_time=1e-7),
     "simulation.duration"),
    ("too many RK4 steps", dict(control__sample_time=1.0, simulation={"duration": 1e4}),
     "simulation.duration"),
    ("x0 huge", dict(simulation={"x0": [HUGE, 0.0, 0.0]}), "simulation.x0"),
    ("amplitude huge", dict(simulation={"amplitude": HUGE}), "simulation.amplitude"),
    ("frequency tiny", dict(simulation={"frequency": SMALL}), "simulation.frequency"),
]


@pytest.mark.parametrize("changes, key", [c[1:] for c in RANGE_CASES],
                         ids=[c[0] for c in RANGE_CASES])
def test_out_of_range_config_names_its_key(tmp_path, changes, key):
    p = _config_file(tmp_path, _changed(**changes))
    r, dt = _run("design", p, "--json", timeout=60)
    _one_line_error(r, key)
    assert dt < 30


def test_lmi_values_are_bounded(tmp_path):
    d = load_config(ROOT / "examples" / "dc_servo_lmi.toml").to_dict()
    for key, value in (("decay_rate", HUGE), ("input_bound", HUGE), ("initial_radius", SMALL)):
        dd = copy.deepcopy(d)
        dd["control"][key] = value
        r, _ = _run("design", _config_file(tmp_path, dd), timeout=60)
        _one_line_error(r, f"control.{key}")
    dd = copy.deepcopy(d)
    dd["control"].update(output_matrix=[[HUGE, 0.0, 0.0]], output_bound=1.0)
    r, _ = _run("design", _config_file(tmp_path, dd), timeout=60)
    _one_line_error(r, "control.output_matrix")


def test_every_limit_is_accepted_at_its_edges():
    """The limits themselves are valid values (the validator alone: no design)."""
    single = {"motor": ("J", "Kt", "Ke", "Ra", "La"),
              "friction": ("Fc", "Fv", "ws", "sign_gain")}
    for section, keys in single.items():
        for k in keys:
            lo, hi, _ = LIMITS[f"{section}.{k}"]
            for v in (lo, hi):
                d = _changed(**{f"{section}__{k}": v})
                if k == "Fc":
                    d["friction"]["Fs"] = max(v, d["friction"]["Fs"])
                config_from_dict(d)
    lo, hi, _ = LIMITS["control.poles"]
    assert (lo, hi) == (1e-6, 1e8)
    config_from_dict(_changed(control__poles=[-1e-6, -1750.0, -1e8]))
    config_from_dict(_changed(control__poles=[-1.0, [-6e7, 8e7], [-6e7, -8e7]]))   # |p| = 1e8
    config_from_dict(_changed(fixedpoint={"theta": [-1e-30, 1e-30], "omega": [-1e30, 1e30]}))
    config_from_dict(_changed(control__sample_time=1e-7, simulation={"duration": 0.4}))
    config_from_dict(_changed(control__sample_time=1.0, simulation={"duration": 500.0}))


def test_examples_and_presets_are_accepted():
    for name in PRESETS:
        load_config(name)
    for p in sorted((ROOT / "examples").glob("*.toml")):
        load_config(p)


def test_check_run_limits():
    assert config_mod._RK4_STEP == MAX_SUBSTEP      # the sampled loop's substep
    assert check_run(8.0, 5e-5) == 160_000
    assert check_run(MAX_SAMPLES * 5e-5, 5e-5, "--duration") == MAX_SAMPLES
    for bad in (0.0, -1.0, math.inf, math.nan, 1e5, 2e-5):
        with pytest.raises(ConfigError, match="--duration"):
            check_run(bad, 5e-5, "--duration")
    with pytest.raises(ConfigError, match="samples"):
        check_run(201.0, 5e-5)
    with pytest.raises(ConfigError, match="integration steps"):
        check_run(MAX_RK4_STEPS * 25e-6 + 1.0, 1.0)


# -- CLI values ---------------------------------------------------------------------------

ARG_CASES = [
    ("simulate --duration 1e9", ["simulate", "--case", "nm-tp", "--duration", "1e9"],
     "--duration"),
    ("simulate --duration 1e-9", ["simulate", "--case", "nm-tp", "--duration", "1e-9"],
     "--duration"),
    ("simulate --duration inf", ["simulate", "--case", "nm-tp", "--duration", "inf"],
     "--duration"),
    ("simulate --duration nan", ["simulate", "--case", "nm-tp", "--duration", "nan"],
     "--duration"),
    ("open-loop --duration 1e5", ["simulate", "--case", "open-loop", "--duration", "1e5"],
     "--duration"),
    ("sampled run above the sample cap", ["simulate", "--case", "nm-tp", "--sampled",
                                          "--duration", "300"], "--duration"),
    ("simulate under one sample", ["simulate", "--case", "nm-tp", "--duration", "1e-5"],
     "--duration"),
    ("sil --duration 1e9", ["sil", "--duration", "1e9"], "--duration"),
    ("sil --duration 1e-9", ["sil", "--duration", "1e-9"], "--duration"),
    ("sweep --duration 1e9", ["sil", "--sweep", "3", "--duration", "1e9"], "--duration"),
    ("sweep --seed -5", ["sil", "--sweep", "3", "--seed", "-5"], "--seed"),
    ("sweep runs 0", ["sil", "--sweep", "0"], "--sweep"),
    ("sweep runs 1e6", ["sil", "--sweep", "1000000"], "--sweep"),
    ("pil --duration 1e9", ["pil", "--duration", "1e9"], "--duration"),
    ("pil --duration 1e-9", ["pil", "--duration", "1e-9"], "--duration"),
    ("pil --timeout 1e308", ["pil", "--timeout", "1e308"], "--timeout"),
    ("pil --timeout 0", ["pil", "--timeout", "0"], "--timeout"),
    ("pil --timeout nan", ["pil", "--timeout", "nan"], "--timeout"),
    ("emit -o ''", ["emit", "--target", "dsp", "-o", ""], "-o"),
    ("emit plant -o ''", ["emit", "--target", "plant", "-o", ""], "-o"),
    ("firmware -o ''", ["firmware", "-o", ""], "-o"),
    ("sil DIR ''", ["sil", ""], "DIR"),
    ("decay rate huge", ["design", "--method", "lmi", "--decay-rate", "1e300"],
     "--decay-rate"),
]


@pytest.mark.parametrize("args, key", [c[1:] for c in ARG_CASES], ids=[c[0] for c in ARG_CASES])
def test_bad_argument_value(tmp_path, args, key):
    r, dt = _run(*args, timeout=60, cwd=tmp_path)
    _one_line_error(r, key)
    assert dt < 30
    assert list(tmp_path.iterdir()) == []          # nothing written (no default folder)


@pytest.mark.parametrize("args", [["sil", "--duration", "1e-6"],
                                  ["sil", "--sweep", "2", "--duration", "1e-6"],
                                  ["pil", "--duration", "1e-6"],
                                  ["sil", "--duration", "300"]],
                         ids=["sil under one sample", "sweep under one sample",
                              "pil under one sample", "sil above the sample cap"])
def test_duration_against_the_module_sample_time(dsp_dir, args):
    r, dt = _run(args[0], dsp_dir, *args[1:], timeout=60)
    _one_line_error(r, "--duration")
    assert dt < 30


def test_sweep_work_is_bounded(dsp_dir):
    r, dt = _run("sil", dsp_dir, "--sweep", "100000", "--duration", "100", timeout=60)
    assert "more than a sweep may take" in _one_line_error(r, "--sweep")
    assert dt < 30


@pytest.mark.parametrize("state, rng", [("theta", [-1e-20, 1e-20]), ("omega", [-1e12, 1e12])])
def test_range_an_int32_word_cannot_hold(tmp_path, state, rng):
    """Inside the config's limits but beyond an int32 word: the fixed-point plan refuses
    it, naming the key."""
    p = _config_file(tmp_path, _changed(fixedpoint={state: rng}))
    r, _ = _run("emit", p, "--target", "dsp", "-o", tmp_path / "out", timeout=120)
    _one_line_error(r, f"fixedpoint.{state}")
    assert not (tmp_path / "out").exists()


def test_failed_emit_writes_nothing(tmp_path):
    p = _config_file(tmp_path, _changed(friction__sign_gain=HUGE))
    out = tmp_path / "out"
    r, _ = _run("emit", p, "--target", "dsp", "-o", out)
    _one_line_error(r, "friction.sign_gain")
    assert not out.exists()


# -- numerical failures ---------------------------------------------------------------

def test_numpy_warning_becomes_one_line(monkeypatch, capsys):
    def overflowing(args):
        np.float64(1e308) * np.float64(10.0)   # would print a RuntimeWarning
        return 0

    monkeypatch.setitem(tpgen_cli._COMMANDS, "design", overflowing)
    before = np.geterr()
    assert tpgen_cli.main(["design"]) == 2
    out, err = capsys.readouterr()
    assert out == ""
    assert err.count("\n") == 1
    assert err.startswith("tpgen: error: numerical failure in design: ") and "overflow" in err
    assert np.geterr() == before                      # errstate restored


def test_python_overflow_and_warnings_become_one_line(monkeypatch, capsys):
    def python_overflow(args):
        return math.exp(1e4)

    def runtime_warning(args):
        warnings.warn("Mean of empty slice", RuntimeWarning)
        return 0

    for fn in (python_overflow, runtime_warning):
        monkeypatch.setitem(tpgen_cli._COMMANDS, "design", fn)
        filters = list(warnings.filters)
        assert tpgen_cli.main(["design"]) == 2
        _, err = capsys.readouterr()
        assert err.count("\n") == 1 and "numerical failure in design" in err, err
        assert warnings.filters == filters            # warning filters restored


def test_stalled_continuous_run_is_one_line(monkeypatch, capsys):
    """The continuous integrator's work budget: a run that would take hours stops with
    one line (budget lowered here so that it stalls at once)."""
    import tpgen.control.simulate as sim
    monkeypatch.setattr(sim, "MAX_RHS_EVALS", 200)
    assert tpgen_cli.main(["simulate", "--case", "nm-tp", "--duration", "1"]) == 2
    out, err = capsys.readouterr()
    assert out == "" and err.count("\n") == 1
    assert "simulation: the continuous run stalled" in err and "--sampled" in err


def test_chattering_run_stops_on_its_pace(capsys):
    """The 24 V motor's continuous NM-TP run chatters at ω = 0 (~2.5 M plant evaluations
    per simulated second): it stops once its pace projects beyond the budget, after the
    warm-up's evaluations, not after spending the whole budget (issue 10: 21 s before)."""
    import tpgen.control.simulate as sim
    motor = Path(__file__).resolve().parent.parent / "examples" / "my_motor.toml"
    assert tpgen_cli.main(["simulate", str(motor), "--case", "nm-tp"]) == 2
    out, err = capsys.readouterr()
    assert out == "" and err.count("\n") == 1, err
    m = re.search(r"stalled at t = ([0-9.e+-]+) s of 8 s \((\d+) plant evaluations so far, "
                  r"on course for ([0-9.e+]+) against a budget of 1e\+07", err)
    assert m, err
    t, evals, projected = float(m[1]), int(m[2]), float(m[3])
    assert evals == sim.STALL_WARMUP and 0.0 < t < 0.5 and projected > sim.MAX_RHS_EVALS


# -- signals ---------------------------------------------------------------------------

def _caught(pid, sig):
    """Whether process ``pid`` has a handler installed for ``sig`` (/proc SigCgt)."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("SigCgt:"):
                    return bool(int(line.split()[1], 16) & (1 << (sig - 1)))
    except FileNotFoundError:
        pass
    return False


def _start(*args, cwd=None):
    return subprocess.Popen([sys.executable, "-m", "tpgen.cli", *map(str, args)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=_env(), cwd=cwd)


def _wait_running(proc, sig, timeout=60.0, extra=None):
    """Until tpgen's handler for ``sig`` is installed (its main runs) and ``extra()``."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()
        if _caught(proc.pid, sig) and (extra is None or extra()):
            return
        time.sleep(0.05)
    proc.kill()
    pytest.fail(f"tpgen did not start: {proc.communicate()}")


def _ended_by(proc, sig):
    t0 = time.monotonic()
    proc.send_signal(sig)
    try:
        out, err = proc.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        pytest.fail(f"did not end after {sig!r}: {err}")
    assert time.monotonic() - t0 < 20
    assert proc.returncode == 128 + sig, (proc.returncode, err)
    assert out == ""
    assert err.splitlines() == [f"tpgen: terminated by {signal.Signals(sig).name}"], err
    return err


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP], ids=["SIGTERM", "SIGHUP"])
def test_signal_ends_simulate_with_one_line_and_no_output(tmp_path, sig):
    csv = tmp_path / "run.csv"
    proc = _start("simulate", "--case", "nm-tp", "--sampled", "--duration", "150",
                  "--csv", csv, cwd=tmp_path)
    _wait_running(proc, sig)
    time.sleep(1.0)                                   # into the design/simulation
    _ended_by(proc, sig)
    assert list(tmp_path.iterdir()) == []             # no CSV, no temporary file


def test_sighup_ends_sil(dsp_dir):
    proc = _start("sil", dsp_dir, "--duration", "150", "--plant", "python")
    _wait_running(proc, signal.SIGHUP)
    time.sleep(1.0)
    _ended_by(proc, signal.SIGHUP)


def _children(pid):
    kids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
            except (FileNotFoundError, ProcessLookupError, IndexError):
                continue
            if int(fields[1]) == pid:
                kids.append(int(d.name))
    return kids


def _qemu_children(pid):
    out = []
    for k in _children(pid):
        try:
            if "qemu" in Path(f"/proc/{k}/cmdline").read_bytes().decode(errors="replace"):
                out.append(k)
        except FileNotFoundError:
            pass
    return out


def _gone(pid):
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return True
    return state == "Z"


def test_sigterm_ends_pil_and_stops_qemu(dsp_dir, tmp_path):
    """tpgen's handler and the PIL link's qemu safety net compose: the link installs its
    own handler only over SIG_DFL, so under the CLI the Terminated exception unwinds the
    session, whose close stops qemu; then one line and 143."""
    proc = _start("pil", dsp_dir, "--duration", "200", "--timeout", "30")
    qemu = []

    def qemu_running():
        qemu[:] = _qemu_children(proc.pid)
        return bool(qemu)

    _wait_running(proc, signal.SIGTERM, timeout=240, extra=qemu_running)
    time.sleep(0.5)
    _ended_by(proc, signal.SIGTERM)
    deadline = time.monotonic() + 10
    while not all(_gone(q) for q in qemu) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert all(_gone(q) for q in qemu), qemu


def test_main_restores_the_signal_handlers(capsys):
    def mine(signum, frame):
        pass

    old_term = signal.signal(signal.SIGTERM, mine)
    old_hup = signal.signal(signal.SIGHUP, signal.SIG_IGN)     # as under nohup
    try:
        assert tpgen_cli.main(["simulate", "--case", "nope"]) == 2
        assert signal.getsignal(signal.SIGTERM) is mine
        assert signal.getsignal(signal.SIGHUP) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGTERM, old_term)
        signal.signal(signal.SIGHUP, old_hup)
    capsys.readouterr()


def test_signal_raised_in_process_is_reported(monkeypatch, capsys):
    """The handler main installs raises Terminated: the command's finally blocks run,
    main prints one line and returns 128 + signum."""
    cleaned = []

    def command(args):
        try:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)                               # interrupted by the handler
            return 0
        finally:
            cleaned.append(True)

    monkeypatch.setitem(tpgen_cli._COMMANDS, "design", command)
    before = signal.getsignal(signal.SIGTERM)
    assert tpgen_cli.main(["design"]) == 128 + signal.SIGTERM
    assert cleaned == [True]
    _, err = capsys.readouterr()
    assert err == "tpgen: terminated by SIGTERM\n"
    assert signal.getsignal(signal.SIGTERM) == before


# -- item 11: an accepted config emits C that compiles with -Werror --------------------

def test_zero_gain_column_compiles_under_werror(tmp_path):
    """A theta range so narrow that every theta gain quantises to 0 in the plan's
    format: the step function reads x0 nowhere and consumes it with (void)."""
    p = _config_file(tmp_path, _changed(fixedpoint={"theta": [-1e-9, 1e-9]}))
    for target in ("dsp", "host"):
        out = tmp_path / target
        r, _ = _run("emit", p, "--target", target, "-o", out, "--json",
                    "--unsafe-unstable-plant", timeout=120)
        assert r.returncode == 0, r.stderr
        m = json.loads(r.stdout)
        compile_check(out)                       # -Wall -Wextra ... -Werror
        src = (out / f"{m['name']}.c").read_text()
        if target == "dsp":
            plan = json.loads((out / "manifest.json").read_text())["plan"]
            assert 0 not in plan["law_terms"] and not plan["blend"][0]
            assert "(void)x0;" in src


def test_preset_c_has_no_void_inputs(dsp_dir):
    assert "(void)x" not in (dsp_dir / "dc_servo.c").read_text()
