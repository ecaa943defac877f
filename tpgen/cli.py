"""Command line: parses arguments and calls the pipeline stages; nothing else.

Bad input (config, data, arguments) ends with exit status 2 and one line on stderr that
names the key and what is wrong; nothing is written to stdout in that case.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shlex
import signal
import sys
import threading
import warnings
from pathlib import Path
from typing import NoReturn, Sequence

import numpy as np

from . import __version__
from .model.config import LIMITS, MAX_DURATION, check_run, load_config, override_control
from .model.identify import (IDENTIFY_MODELS, fit_friction, fit_transient, read_steady_state,
                             read_transient)
from .control.certify import Certificate
from .control.design import Designed
from .errors import InputError
from .codegen.manifest import Module
from .target.firmware import check_timing
from .target.boards import DEFAULT_BOARD, board_names, load_board
from .target.flash import PROBES, flash
from .target.links import DEFAULT_BAUD
from .target.pil_loop import (PIL_CASES, default_build_dir, firmware_for, record_cost,
                              run_hil, run_pil, target_cost, timed_cost)
from .control.plantloop import UNSAFE_FLAG
from .pipeline import (certify_servo, design_servo, emit_servo, plan_servo, quality_warnings,
                       plant_check, plant_gate, plant_warnings, certificate_record,
                       stability_gate)
from .codegen.plant import emit_plant
from .model.servo import STATE_NAMES
from .tp.transform import nonzero_count
from .verify.sil import SIL_CASES, run_sil, run_sweep
from .control.simulate import CASES, REFERENCE_CASES, run_case
from .util import atomic_write_text
from .report.plots import require_matplotlib
from .report.report import write_plots, write_report

__all__ = ["main"]


class _Parser(argparse.ArgumentParser):
    # one line, exit 2 (argparse prints usage + 2 lines)
    def error(self, message: str) -> NoReturn:
        raise InputError("arguments", message)


def _add_module_dir(p):
    p.add_argument("dir", nargs="?", default=None, metavar="DIR", type=_path,
                   help="emitted dsp module (default: the only dsp module under build/, "
                        "else build/dc_servo)")


def _add_config(p):
    p.add_argument("config", nargs="?", default=None,
                   help="TOML config file or preset name (default: the dc-servo preset)")
    p.add_argument("--method", choices=["place", "lmi"], default=None,
                   help="override control.method (place: per-vertex pole placement; lmi: "
                        "PDC design with a common Lyapunov function)")
    p.add_argument("--decay-rate", type=_decay_rate, default=None, metavar="ALPHA",
                   help="override control.decay_rate of the LMI design [1/s]")


def _parser() -> argparse.ArgumentParser:
    ap = _Parser(prog="tpgen", description="TP model transformation of friction servos "
                 "into fixed-point DSP controllers")
    ap.add_argument("--version", action="version", version=f"tpgen {__version__}")
    sub = ap.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("design", help="TP model and per-vertex gains")
    _add_config(p)
    p.add_argument("--json", action="store_true", help="print one JSON object")

    p = sub.add_parser("simulate", help="simulate a published case")
    _add_config(p)
    p.add_argument("--case", required=True, choices=list(CASES),
                   help="the published cases, open-loop, or step/ramp (tracking from rest)")
    p.add_argument("--duration", type=_duration, default=None, metavar="S")
    p.add_argument("--sampled", action="store_true",
                   help="zero-order-hold control at the config's sample time")
    p.add_argument("--csv", metavar="FILE", help="write t, states and u to FILE")
    p.add_argument("--json", action="store_true")

    p = sub.add_parser("identify", help="fit friction (--transient: J) to measurements")
    p.add_argument("data", metavar="DATA.csv", type=_path,
                   help="steady state: velocity [rad/s] and torque [N m] or current [A] "
                        "per constant-velocity run; --transient: time [s], voltage [V], "
                        "velocity [rad/s], current [A] of an open-loop run")
    p.add_argument("config", nargs="?", default=None, metavar="CONFIG",
                   help="the motor's config: motor.Kt (current data, --transient), the "
                        "friction's sign and sign_gain for the snippet (no preset default)")
    p.add_argument("--model", default=None, choices=list(IDENTIFY_MODELS),
                   help=f"friction model of the steady-state fit (default {IDENTIFY_MODELS[0]})")
    p.add_argument("--transient", action="store_true",
                   help="fit J, Fc, Fv to an open-loop run (the CONFIG's Kt, Fs, ws kept)")
    p.add_argument("-o", "--output", metavar="FILE", type=_path,
                   help="write the TOML snippet ([friction]; --transient: [motor]) to FILE")
    p.add_argument("--json", action="store_true", help="print one JSON object")

    p = sub.add_parser("emit", help="generate the controller module")
    _add_config(p)
    p.add_argument("--target", required=True, choices=["dsp", "host", "plant"],
                   help="dsp: fixed-point controller; host: the same in double; plant: "
                        "the nonlinear servo for HIL")
    p.add_argument("-o", "--output", metavar="DIR", type=_path,
                   help="output folder (default: build/<name> for dsp, build/<name>_host, "
                        "build/<name>_plant)")
    p.add_argument("--force", action="store_true",
                   help="overwrite files tpgen did not write, a hand-edited manifest, or "
                        "another model's or target's module (whose files are removed)")
    p.add_argument("--require-certificate", action="store_true",
                   help="refuse a controller whose stability is not certified")
    p.add_argument(UNSAFE_FLAG, action="store_true", dest="unsafe_unstable_plant",
                   help="write the module even when its frozen loop on the plant is "
                        "unstable at some velocity (it will limit-cycle or diverge there); "
                        "the manifest records the risk")
    p.add_argument("--json", action="store_true", help="print the manifest")

    p = sub.add_parser("sil", help="software-in-the-loop: C controller in closed loop")
    _add_module_dir(p)
    p.add_argument("--case", default=None, choices=list(SIL_CASES),
                   help="default nm-tp; step/ramp: tracking from rest (not with --sweep)")
    p.add_argument("--duration", type=_duration, default=1.0, metavar="S")
    p.add_argument("--theta-tol", type=_positive, default=None, metavar="RAD",
                   help="pass limit for |theta_C - theta_float| (default 1e-3 |theta0|)")
    p.add_argument("--plant", default=None, choices=["auto", "compiled", "python"],
                   help="plant integrator (default: compiled C plant when the case allows)")
    p.add_argument("--sweep", type=_count, default=None, metavar="N",
                   help="run N loops with friction ±30 %% and inertia ±20 %% variations")
    p.add_argument("--seed", type=_seed, default=0, help="seed of the sweep's variations")
    p.add_argument("--jobs", type=_jobs, default=None, metavar="N",
                   help="worker processes of the sweep (default: every core; the results "
                        "are the same for any N)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="run the sweep on the Dask cluster of this scheduler (tcp://host:port; "
                        "extra [dask])")
    p.add_argument("--json", action="store_true")

    p = sub.add_parser("firmware", help="build the Cortex-M4 firmware around a module")
    _add_module_dir(p)
    p.add_argument("-o", "--output", metavar="BUILD", type=_path,
                   help="build folder (default: <name>_fw beside DIR)")
    p.add_argument("--hal", default="pil", choices=["pil", "skeleton"],
                   help="pil: UART link to tpgen pil; skeleton: a real board's drivers")
    _add_board(p)
    p.add_argument("--json", action="store_true")

    p = sub.add_parser("pil", help="processor-in-the-loop on the emulated Cortex-M4")
    _add_module_dir(p)
    p.add_argument("--case", default="nm-tp", choices=list(PIL_CASES),
                   help="default nm-tp; step/ramp: tracking from rest, as sil")
    p.add_argument("--duration", type=_duration, default=0.5, metavar="S")
    p.add_argument("--timeout", type=_timeout, default=2.0, metavar="S",
                   help="seconds to wait for each reply from the target")
    _add_retries(p)
    _add_board(p)
    p.add_argument("--json", action="store_true")

    p = sub.add_parser("hil", help="hardware-in-the-loop: the PIL loop with a board over "
                                   "a serial port (extra [hil])")
    _add_module_dir(p)
    p.add_argument("--port", required=True, type=_path, metavar="DEVICE",
                   help="the board's serial port (/dev/ttyACM0, /dev/ttyUSB0, COM3; qemu "
                        "-serial pty: /dev/pts/N)")
    p.add_argument("--baud", type=_baud, default=DEFAULT_BAUD, metavar="N",
                   help=f"bits per second, the firmware's PIL_BAUD (default {DEFAULT_BAUD})")
    p.add_argument("--board", default=None, metavar="B",
                   help=f"the board the firmware must be built for: {' | '.join(board_names())}"
                        " (default: any, as its HELLO says)")
    p.add_argument("--case", default="nm-tp", choices=list(PIL_CASES),
                   help="default nm-tp; step/ramp: tracking from rest, as sil")
    p.add_argument("--duration", type=_duration, default=0.5, metavar="S")
    p.add_argument("--timeout", type=_timeout, default=0.5, metavar="S",
                   help="seconds to wait for each reply before sending the frame again")
    _add_retries(p)
    p.add_argument("--json", action="store_true")

    p = sub.add_parser("flash", help="program a firmware build into a board")
    p.add_argument("build", nargs="?", default=None, metavar="BUILD", type=_path,
                   help="firmware build folder (default: that of `tpgen firmware` for "
                        "--board: <name>_fw[_<board>] beside the default module)")
    p.add_argument("--board", default=None, metavar="B",
                   help=f"the board: {' | '.join(board_names())} (default: the build's)")
    p.add_argument("--probe", default=PROBES[0], choices=list(PROBES),
                   help=f"the programming tool (default {PROBES[0]})")
    p.add_argument("--verify", action="store_true", help="read the image back and compare")
    p.add_argument("--dry-run", action="store_true",
                   help="check the build, print the command, run nothing")

    p = sub.add_parser("plot", help="the published figures as PNG files (extra [plot])")
    _add_config(p)
    p.add_argument("-o", "--output", metavar="DIR", type=_path,
                   help="output folder (default: build/<name>_plots)")
    p.add_argument("--module", metavar="DIR", type=_path, default=None,
                   help="emitted dsp module: adds its fixed-point error along a SIL run "
                        "(default: build/<name> if it exists)")

    p = sub.add_parser("report", help="one self-contained HTML report (extra [plot])")
    _add_config(p)
    p.add_argument("-o", "--output", metavar="FILE", type=_path,
                   help="the HTML file (default: build/<name>_report.html)")
    p.add_argument("--module", metavar="DIR", type=_path, default=None,
                   help="emitted dsp module to describe, with a short SIL run (default: "
                        "build/<name> if it exists)")
    return ap


def _add_retries(p: argparse.ArgumentParser) -> None:
    p.add_argument("--retries", type=_retries, default=3, metavar="N",
                   help="resends of a frame after a lost, late or damaged frame or reply; "
                        "N + 1 faults in a row end the run (default 3)")


def _add_board(p: argparse.ArgumentParser) -> None:
    p.add_argument("--board", default=DEFAULT_BOARD, metavar="B",
                   help=f"target board: {' | '.join(board_names())} (default {DEFAULT_BOARD})")


def _parse_number(text: str, kind, ok, what: str):
    try:
        v = kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not {'an integer' if kind is int else 'a number'}:"
                                         f" {text!r}") from None
    if not ok(v):
        raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}")
    return v


def _positive(text: str) -> float:
    return _parse_number(text, float, lambda v: np.isfinite(v) and v > 0,
                         "a finite number > 0")


def _nonneg(text: str) -> float:
    return _parse_number(text, float, lambda v: np.isfinite(v) and v >= 0,
                         "a finite number >= 0")


MAX_SWEEP_RUNS = 100_000
MAX_SWEEP_STEPS = 2_000_000_000   # runs x samples of a sweep (~30 min at 1.1 M steps/s)
MAX_TIMEOUT = 3600.0              # s: the longest wait for one PIL reply
MAX_SEED = 2 ** 63 - 1
MAX_JOBS = 1024                   # worker processes of a sweep


def _count(text: str) -> int:
    return _parse_number(text, int, lambda v: 1 <= v <= MAX_SWEEP_RUNS,
                         f"between 1 and {MAX_SWEEP_RUNS}")


def _duration(text: str) -> float:
    # the bounds of any run; check_run adds those of the sample time (one sample at
    # least, MAX_SAMPLES, MAX_RK4_STEPS) once the sample time is known
    lo = LIMITS["simulation.duration"][0]
    return _parse_number(text, float, lambda v: np.isfinite(v) and lo <= v <= MAX_DURATION,
                         f"a finite number of seconds in [{lo:g}, {MAX_DURATION:g}]")


def _timeout(text: str) -> float:
    return _parse_number(text, float, lambda v: np.isfinite(v) and 0 < v <= MAX_TIMEOUT,
                         f"a finite number of seconds in (0, {MAX_TIMEOUT:g}]")


def _jobs(text: str) -> int:
    return _parse_number(text, int, lambda v: 1 <= v <= MAX_JOBS,
                         f"an integer between 1 and {MAX_JOBS}")


MAX_RETRIES = 100                 # resends of one PIL/HIL frame
MAX_BAUD = 100_000_000


def _retries(text: str) -> int:
    return _parse_number(text, int, lambda v: 0 <= v <= MAX_RETRIES,
                         f"an integer between 0 and {MAX_RETRIES}")


def _baud(text: str) -> int:
    return _parse_number(text, int, lambda v: 50 <= v <= MAX_BAUD,
                         f"a bit rate between 50 and {MAX_BAUD}")


def _seed(text: str) -> int:
    return _parse_number(text, int, lambda v: 0 <= v <= MAX_SEED,
                         f"an integer between 0 and {MAX_SEED}")


def _decay_rate(text: str) -> float:
    hi = LIMITS["control.decay_rate"][1]
    return _parse_number(text, float, lambda v: np.isfinite(v) and 0 <= v <= hi,
                         f"a finite number in [0, {hi:g}] 1/s")


def _path(text: str) -> str:
    if not text:
        raise argparse.ArgumentTypeError("the path is empty")
    return text


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP, raised in the main thread where Ctrl-C raises
    KeyboardInterrupt, so every finally block and context manager runs on the way out
    (a PIL session stops qemu, a build removes its temporary folder)."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


_END_SIGNALS = tuple(getattr(signal, n) for n in ("SIGTERM", "SIGHUP") if hasattr(signal, n))


@contextlib.contextmanager
def _signals_end_like_ctrl_c():
    """While a command runs, SIGTERM and SIGHUP raise :class:`Terminated` (the first
    one: a second signal during the cleanup is ignored); the previous handlers are
    restored afterwards. Nothing is installed off the main thread (Python allows signal
    handlers only there) or over SIG_IGN (``nohup`` keeps ignoring SIGHUP)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    fired: list[int] = []

    def handler(signum, frame):
        if not fired:
            fired.append(signum)
            raise Terminated(signum)

    old = {}
    try:
        for s in _END_SIGNALS:
            prev = signal.getsignal(s)
            if prev is not signal.SIG_IGN:
                old[s] = signal.signal(s, handler)
        yield
    finally:
        for s, prev in old.items():
            signal.signal(s, signal.SIG_DFL if prev is None else prev)


@contextlib.contextmanager
def _numerics_raise():
    """numpy floating-point errors (overflow, invalid, division by zero) and runtime
    warnings raise instead of printing lines on stderr; main reports them as one line."""
    with np.errstate(over="raise", divide="raise", invalid="raise"), \
            warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        yield


def _one_line(text: str) -> str:
    return ' '.join(str(text).split())[:500]


def main(argv: Sequence[str] | None = None) -> int:
    command = "arguments"
    try:
        with _signals_end_like_ctrl_c(), _numerics_raise():
            args = _parser().parse_args(argv)
            command = args.command
            try:
                return _COMMANDS[args.command](args)
            except (FloatingPointError, OverflowError, RuntimeWarning) as exc:
                raise InputError(f"numerical failure in {command}",
                                 f"{exc} ({type(exc).__name__}; a value of the config "
                                 "or the arguments is out of range)") from None
    except InputError as exc:             # every error a user can cause: one line
        print(f"tpgen: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except Terminated as exc:             # SIGTERM, SIGHUP: as Ctrl-C, named
        print(f"tpgen: terminated by {signal.Signals(exc.signum).name}", file=sys.stderr)
        return 128 + exc.signum
    except KeyboardInterrupt:
        print("tpgen: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:               # e.g. `tpgen design --json | head`
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


# -- commands --------------------------------------------------------------------------

def _config(args):
    return override_control(load_config(args.config), method=args.method,
                            decay_rate=args.decay_rate)


def _designed(args):
    return design_servo(_config(args))


def _poles_json(cl):
    return [[float(z.real), float(z.imag)] if abs(z.imag) > 0 else float(z.real)
            for z in cl]


def design_report(d: Designed, cert: Certificate | None = None) -> dict:
    """The JSON object of ``tpgen design --json``."""
    m, c = d.model, d.ctrl
    k = m.vertices.shape[-2]
    flat_v = m.vertices.reshape((-1,) + m.vertices.shape[-2:])
    flat_k = c.gains.reshape((-1,) + c.gains.shape[-2:])
    flat_p = c.closed_loop_poles.reshape(-1, c.closed_loop_poles.shape[-1])
    out = {
        "model": d.cfg.to_dict(),
        "singular_values": [s.tolist() for s in m.singular_values],
        "ranks": list(m.ranks),
        "nonzero_singular_values": [nonzero_count(s) for s in m.singular_values],
        "vertices_per_mode": [int(W.shape[1]) for W in m.grid_weights],
        "hull": m.hull,
        "vertices": [{"A": V[:, :k].tolist(), "B": V[:, k:].tolist()} for V in flat_v],
        "gains": [K.tolist() for K in flat_k],
        "closed_loop_poles": [_poles_json(p) for p in flat_p],
        "tp_error": {"max": m.error["max"], "mean": m.error["mean"]},
        "method": c.method,
    }
    if c.lmi is not None:
        out["lmi"] = {"decay_rate": c.lmi.decay_rate, "X": c.lmi.X.tolist(),
                      "margins": c.lmi.margins, "solver": c.lmi.solver}
    if d.hulls:
        out["hulls"] = d.hulls
    if cert is not None:
        out["certificate"] = cert.to_dict()
    return out


def _cmd_design(args) -> int:
    d = _designed(args)
    cert = certify_servo(d)
    check = plant_check(d)
    rep = design_report(d, cert)
    rep["plant"] = check.to_dict()
    rep["certificate"]["inclusion"] = certificate_record(cert, check)["inclusion"]
    rep["warnings"] = plant_warnings(d, check) + quality_warnings(d)
    for w in rep["warnings"]:
        print(f"tpgen: warning: {w}", file=sys.stderr)
    if args.json:
        print(json.dumps(rep, indent=2))
        return 0
    m = d.model
    print(f"model {d.cfg.name}: {d.cfg.servo.friction.model} friction, "
          f"{m.grid[0].size} grid points on {list(m.domain[0])}, hull {m.hull}")
    sv = m.singular_values[0]
    nv = m.grid_weights[0].shape[1]
    print(f"singular values: {', '.join(f'{s:.6g}' for s in sv[:max(m.ranks[0] + 1, 3)])}"
          f"  ({rep['nonzero_singular_values'][0]} nonzero of {sv.size}; kept {m.ranks[0]}"
          f" -> {nv} vertices" + (": the convex hull adds the constant to the kept basis)"
                                  if nv > m.ranks[0] else ")"))
    print(f"TP error (spectral norm, {m.error['points']} random points): "
          f"max {m.error['max']:.4g}, mean {m.error['mean']:.4g}")
    print(f"{'vertex':>6} {'a22':>12}  {'K':<40} closed-loop poles")
    for r, (v, K, p) in enumerate(zip(rep["vertices"], rep["gains"],
                                      rep["closed_loop_poles"]), 1):
        ks = "[" + ", ".join(f"{x:.4f}" for x in K[0]) + "]"
        ps = ", ".join(f"{x:.6g}" if not isinstance(x, list) else f"{x[0]:.6g}{x[1]:+.6g}j"
                       for x in p)
        print(f"{r:>6} {v['A'][1][1]:>12.6g}  {ks:<40} {ps}")
    for h in d.hulls:
        reach = ("infeasible" if h["max_decay_rate"] is None else
                 f"decay rate up to {h['max_decay_rate']:.4g} 1/s" + (" (search cap)"
                                                                        if h["capped"] else ""))
        print(f"hull {h['hull']:<5} {reach}" + ("  <- chosen" if h["hull"] == m.hull else ""))
    _print_certificate(cert)
    return 0


def _print_certificate(cert) -> None:
    fz = cert.frozen
    print(f"frozen loop over {fz.points} grid points: max Re(eig) {fz.continuous_max_real:.6g}"
          f" 1/s, sampled max |eig| {fz.sampled_max_abs:.8g}")
    for name, part in (("continuous", cert.continuous), ("sampled", cert.sampled)):
        if part.certified:
            print(f"certificate ({name}): common quadratic Lyapunov function, decay rate "
                  f"{part.decay_rate:.6g} 1/s")
        else:
            print(f"certificate ({name}): none ({part.reason})")
    print(f"stability: {cert.verdict}" + (f", decay rate {cert.decay_rate:.6g} 1/s"
                                          if cert.certified else ""))


def _cmd_simulate(args) -> int:
    cfg = _config(args)
    if args.duration is not None:       # before the design: the run is checked first
        check_run(args.duration, cfg.control.sample_time, "--duration")
    d = design_servo(cfg)
    res = run_case(d.cfg, d.model, d.ctrl, args.case, duration=args.duration,
                   sampled=args.sampled)
    if args.csv:
        lines = ["t," + ",".join(STATE_NAMES) + ",u"]
        lines += [",".join(repr(float(v)) for v in (t, *x, u))
                  for t, x, u in zip(res.t, res.x, res.u)]
        # OutputError (one line naming --csv) when it cannot be written
        atomic_write_text(args.csv, "\n".join(lines) + "\n", key="--csv")
    s = res.summary()
    if args.json:
        print(json.dumps(s, indent=2))
        return 0
    print(f"case {s['case']}: {'sampled at ' + format(s['sample_time'], 'g') + ' s' if s['sampled'] else 'continuous'}"
          f" control, t_end {s['t_end']:g} s")
    for n, v in s["final_state"].items():
        print(f"  {n:<8} {v: .6e}")
    print(f"  max |u|  {s['max_abs_u']:.4f} V")
    return 0


def _cmd_identify(args) -> int:
    cfg = load_config(args.config) if args.config is not None else None
    name = Path(args.data).name
    if args.transient:
        if args.model is not None:
            raise InputError("--model", "not used with --transient: the CONFIG's friction "
                             "model is kept (with its Fs, ws, delta); J, Fc, Fv are fitted")
        if cfg is None:
            raise InputError("CONFIG", "--transient needs the motor's config: its motor.Kt "
                             "converts current to torque, and its friction model is kept")
        data = read_transient(args.data)
        res = fit_transient(data, cfg.servo.motor.Kt, cfg.servo.friction,
                            motor=cfg.raw["motor"], source=name,
                            progress=None if args.json else _progress("identify"))
    else:
        data = read_steady_state(args.data, cfg.servo.motor.Kt if cfg else None)
        fr = cfg.raw["friction"] if cfg else {}
        res = fit_friction(data.velocity, data.torque, args.model or IDENTIFY_MODELS[0],
                           sign=fr.get("sign"), sign_gain=fr.get("sign_gain"),
                           where=args.data, source=name,
                           progress=None if args.json else _progress("identify"))
    if args.output:                        # OutputError: one line naming -o
        atomic_write_text(args.output, res.toml, key="-o")
    for w in res.warnings:
        print(f"tpgen: warning: {w}", file=sys.stderr)
    lines = (data.lines[list(res.outliers)].tolist() if not args.transient else [])
    if args.json:
        out = {"data": args.data, "config": args.config, **res.to_dict()}
        if not args.transient:
            out |= {"source": data.source, "Kt": data.Kt, "outlier_lines": lines}
        out["output"] = args.output
        print(json.dumps(out, indent=2))
        return 0
    units = {"Fc": "N m", "Fs": "N m", "Fv": "N m s/rad", "ws": "rad/s", "delta": "",
             "J": "kg m^2"}
    if args.transient:
        x = res.extra
        print(f"identify --transient {name}: {data.time.size} samples over "
              f"{data.time[-1] - data.time[0]:.4g} s; {res.n_points} windows of "
              f"{x['window_s'] * 1e3:.3g} ms in motion (|w| > {x['min_speed']:.3g} rad/s, "
              f"velocity noise {x['velocity_noise']:.2g} rad/s)")
    else:
        w = data.velocity
        how = ("torque" if data.source == "torque" else
               f"current x Kt = {data.Kt:.6g} N m/A of {args.config}")
        print(f"identify {name}: {res.model} friction from {res.n_points} constant-velocity "
              f"runs ({how}); {int((w > 0).sum())} with w > 0, {int((w < 0).sum())} with "
              f"w < 0, |w| {abs(w).min():.3g} to {abs(w).max():.3g} rad/s")
    print(f"  {'':<6} {'value':>14} {'sigma':>10} {'sigma/value':>12}  unit")
    for k in res.names:
        v, s = res.params[k], res.stderr[k]
        rel = (f"{100 * s / abs(v):.2g} %" if v and np.isfinite(s) else "-")
        sig = f"{s:.2g}" if np.isfinite(s) else "at bound"
        print(f"  {k:<6} {v:>14.6g} {sig:>10} {rel:>12}  {units[k]}")
    if res.fixed:
        print("  kept from " + str(args.config) + ": " + ", ".join(
            f"{k} {v:.6g}" for k, v in res.fixed.items()))
    d = res.by_direction
    print(f"  residual: RMS {res.residual_rms:.3g} N m ({100 * res.residual_rel:.3g} % of the "
          f"RMS {'drive ' if args.transient else ''}torque), robust sigma "
          f"{res.f_scale / 3:.2g} N m per {'window' if args.transient else 'run'}; mean "
          f"{d['positive']:+.2g} N m (w > 0), {d['negative']:+.2g} N m (w < 0)")
    if res.outliers:
        which = (f"line{'s' * (len(lines) > 1)} {', '.join(map(str, lines))}" if lines
                 else f"{len(res.outliers)} windows")
        print(f"  outliers (down-weighted by the robust loss): {which}")
    el = res.extra.get("electrical")
    if el:
        cf = el.get("config", {})
        print(f"  electrical check: Ra {el['Ra']:.4g} +- {el['Ra_sigma']:.2g} ohm (config "
              f"{cf.get('Ra', float('nan')):.4g}), Ke {el['Ke']:.4g} +- {el['Ke_sigma']:.2g}"
              f" V s/rad (config {cf.get('Ke', float('nan')):.4g}, Kt "
              f"{res.fixed['Kt']:.4g})")
    if args.output:
        print(f"wrote {args.output}")
    else:
        print()
        print(res.toml, end="")
    return 0


def _cmd_emit(args) -> int:
    cfg = _config(args)
    if args.target == "plant":
        out = Path(args.output) if args.output else Path("build") / f"{cfg.name}_plant"
        m = emit_plant(cfg, out, force=args.force).manifest
        if args.json:
            print(json.dumps({k: v for k, v in m.items() if k != "model"}, indent=2,
                             sort_keys=True))
        else:
            print(f"wrote {out}/ (plant): " + ", ".join(sorted(m["files"])) +
                  f", manifest.json; RK4, {m['substeps']} substeps per "
                  f"{m['sample_time_s']:g} s sample")
        return 0
    default = cfg.name if args.target == "dsp" else f"{cfg.name}_{args.target}"
    out = Path(args.output) if args.output else Path("build") / default
    if args.target == "dsp":             # SysTick reload and loop overhead, before the design
        check_timing(cfg.control.sample_time)
    d = design_servo(cfg)
    cert = certify_servo(d)
    warnings = stability_gate(d, cert, require_certificate=args.require_certificate)
    plan = plan_servo(d)
    check = plant_check(d, plan if args.target == "dsp" else None)
    warnings += plant_gate(d, check, unsafe=args.unsafe_unstable_plant)
    quality = quality_warnings(d, plan.du_bound)
    plant = check.to_dict() | ({"override": UNSAFE_FLAG} if not check.stable else {})
    res = emit_servo(d, args.target, out, force=args.force,
                     certificate=certificate_record(cert, check, d, plan), plan=plan,
                     warnings=quality, plant_check=plant)
    for w in warnings + quality:             # only for a module that was written
        print(f"tpgen: warning: {w}", file=sys.stderr)
    m = res.manifest
    if args.json:
        print(json.dumps({k: v for k, v in m.items() if k not in ("plan", "model")},
                         indent=2, sort_keys=True))
        return 0
    print(f"wrote {out}/ ({args.target}): " + ", ".join(sorted(m["files"])) + ", manifest.json")
    print(f"{'signal':<10} {'unit':<6} {'Q':>7} {'range':>28}")
    extra = m.get("references", []) + ([m["integrator"]] if "integrator" in m else [])
    for s in m["inputs"] + extra + [m["output"]]:
        q = f"Q{31 - s['frac_bits']}.{s['frac_bits']}"
        print(f"{s['name']:<10} {s['unit']:<6} {q:>7} [{s['min']:.6g}, {s['max']:.6g}]")
    lut = m["lut"]
    print(f"weight table: {lut['points']} points, {lut['bytes']} bytes, max weight error "
          f"{lut['max_weight_error']:.3g}; |u_C - u_float| <= {m['du_bound']:.3g} V")
    print(f"stability: {cert.verdict}" + (f", decay rate {cert.decay_rate:.6g} 1/s"
                                          if cert.certified else ""))
    return 0


def _dsp_module(arg):
    """The validated dsp module in ``DIR`` (default: :func:`_default_module_dir`)."""
    return Module.from_dir(arg or _default_module_dir(), target="dsp")


def _default_module_dir(root: str = "build") -> str:
    """DIR when none is given: the only dsp module under ``root`` (a folder whose
    manifest.json says target dsp), else ``root/dc_servo`` if it exists, else an
    InputError listing the candidates."""
    found = []
    try:
        subs = sorted(p for p in Path(root).iterdir() if p.is_dir())
    except OSError:
        subs = []
    for p in subs:
        try:
            with open(p / "manifest.json", "rb") as f:
                target = json.loads(f.read(1 << 24)).get("target")
        except (OSError, ValueError, AttributeError):
            continue
        if target == "dsp":
            found.append(str(p))
    if len(found) == 1:
        return found[0]
    fallback = Path(root) / "dc_servo"
    if fallback.exists():
        return str(fallback)
    raise InputError("DIR", (f"{len(found)} dsp modules under {root}/ ({', '.join(found)}): "
                             "name one" if found else f"no dsp module under {root}/: emit "
                             "one with `tpgen emit --target dsp` or name its folder"))


def _cmd_sil(args) -> int:
    m = _dsp_module(args.dir)
    d = str(m.dir)
    steps = check_run(args.duration, m.sample_time_s, "--duration")
    if args.sweep and args.sweep * steps > MAX_SWEEP_STEPS:
        raise InputError("--sweep", f"{args.sweep} runs of {steps} samples are "
                         f"{args.sweep * steps} loop steps, more than a sweep may take "
                         f"({MAX_SWEEP_STEPS}): fewer runs or a shorter --duration")
    if args.sweep:
        for opt, v in (("--case", args.case), ("--plant", args.plant)):
            if v is not None:
                raise InputError(opt, "not used with --sweep (every sweep run is nm-tp on "
                                 "the compiled plant, beside its host double build)")
        if args.jobs is not None and args.scheduler is not None:
            raise InputError("--jobs", "not used with --scheduler (the cluster's workers "
                             "run the sweep)")
        return _sweep(args, d)
    for opt, v in (("--jobs", args.jobs), ("--scheduler", args.scheduler)):
        if v is not None:
            raise InputError(opt, "only with --sweep")
    args.case = args.case or "nm-tp"
    args.plant = args.plant or "auto"
    if args.plant == "compiled" and args.case == "lm-lf":
        raise InputError("--plant", "lm-lf runs the linear plant: use --plant python/auto")
    res = run_sil(d, case=args.case, duration=args.duration, theta_tol=args.theta_tol,
                  plant=args.plant, progress=None if args.json else _progress("sil"))
    print(res.to_json() if args.json else res.format())
    return 0 if res.passed else 1


def _sweep(args, d) -> int:
    bar = None if args.json else _progress("sweep")
    try:
        r = run_sweep(d, args.sweep, duration=args.duration, seed=args.seed, jobs=args.jobs,
                      scheduler=args.scheduler, progress=bar)
    except KeyboardInterrupt as exc:      # Ctrl-C, SIGTERM, SIGHUP: the workers are stopped
        if bar is not None:
            sys.stderr.write("\n")
        if getattr(exc, "sweep", None) is not None:
            _print_sweep(exc.sweep, args)   # the runs finished so far, on stdout as usual
        raise                               # main: one line on stderr, exit 130 / 128 + signal
    return _print_sweep(r, args)


def _print_sweep(r, args) -> int:
    print(r.to_json() if args.json else r.format(), flush=True)
    return 0 if r.passed else 1


def _progress(label):
    """A progress bar on stderr when it is a terminal, else nothing."""
    if not sys.stderr.isatty():
        return None

    def show(done, total):
        n = 30 * done // max(total, 1)
        sys.stderr.write(f"\r{label} [{'#' * n}{'.' * (30 - n)}] {100 * done // max(total, 1):3d}%")
        if done >= total:
            sys.stderr.write("\n")
        sys.stderr.flush()
    return show


def _cmd_firmware(args) -> int:
    board = load_board(args.board)
    m = _dsp_module(args.dir)
    d = str(m.dir)
    out = Path(args.output) if args.output else default_build_dir(m.dir, m.name, board)
    cost = timed_cost(d, board)          # the sample time fits the target: before the build
    img = firmware_for(d, out, hal=args.hal, board=board)
    cost = record_cost(d, cost or target_cost(d), img)
    ips = cost["instructions_per_step"]
    if args.json:
        print(json.dumps({"elf": str(img.elf), "bin": str(img.bin), "hex": str(img.hex),
                          "map": str(img.map), "hal": img.hal, "board": img.board,
                          "load_address": board.flash.origin,
                          "flash_bytes": img.flash_bytes,
                          "ram_bytes": img.ram_bytes, **cost}, indent=2))
        return 0
    print(f"firmware {img.name} ({img.hal} HAL) for {board.name}: {board.title}, in {out}/")
    for k in ("elf", "bin", "hex", "map"):
        print(f"  {k:<4} {getattr(img, k)}")
    print(f"  flash {img.flash_bytes} B, RAM {img.ram_bytes} B (stack {img.stack_bytes} B)")
    print(f"  {img.name}_step: {ips['min']}/{ips['mean']:.1f}/{ips['max']} Cortex-M4 "
          f"instructions (min/mean/max over {ips['n']} inputs), {cost['step_bytes']} B code,"
          f" {cost['stack_bytes']} B stack")
    cyc = cost.get("cycles_per_step") or {}
    bounds = [f"{b['cycles']} cycles ({b['wait_states']} wait states) = "
              f"{b['microseconds']:.2f} us at {b['clock_hz'] / 1e6:g} MHz on {name}"
              for name, b in cyc.get("by_board", {}).items()]
    if bounds:
        via = "".join(f", with {c}" for c in cost.get("stack_usage_callees", []))
        via += "".join(f", {c} not counted" for c in cost.get("stack_usage_unbounded", []))
        print(f"  worst case {'; '.join(bounds)}; stack {cost['stack_usage_bytes']} B "
              f"(-fstack-usage, {cost['stack_usage_qualifier']}{via})")
    return 0


def _cmd_pil(args) -> int:
    m = _dsp_module(args.dir)
    d = str(m.dir)
    check_run(args.duration, m.sample_time_s, "--duration")
    board = load_board(args.board)
    r = run_pil(d, case=args.case, duration=args.duration, timeout=args.timeout,
                progress=None if args.json else _progress("pil"), board=board, retries=args.retries)
    print(r.to_json() if args.json else r.format())
    return 0 if r["pass"] else 1


def _cmd_hil(args) -> int:
    m = _dsp_module(args.dir)
    check_run(args.duration, m.sample_time_s, "--duration")
    board = load_board(args.board) if args.board is not None else None
    r = run_hil(str(m.dir), port=args.port, baud=args.baud, board=board, case=args.case,
                duration=args.duration, timeout=args.timeout, retries=args.retries,
                progress=None if args.json else _progress("hil"))
    print(r.to_json() if args.json else r.format())
    return 0 if r["pass"] else 1


def _cmd_flash(args) -> int:
    build = args.build
    if build is None:                     # where `tpgen firmware [--board B]` builds
        board = load_board(args.board or DEFAULT_BOARD)
        try:
            m = _dsp_module(None)
        except InputError as exc:
            raise InputError("BUILD", f"not given, and the default build folder has no "
                             f"module to follow ({exc}): name the build folder") from None
        build = default_build_dir(m.dir, m.name, board)
    r = flash(build, board=args.board, probe=args.probe, verify=args.verify,
              dry_run=args.dry_run)
    if args.dry_run:
        print(shlex.join(r.command))
        return 0
    img = r.image
    print(f"flashed {img.bin.name} ({img.size} B at 0x{img.address:08x}) into "
          f"{img.board.name} through {r.probe}{', verified' if r.verified else ''}; "
          "the board runs it")
    return 0


def _cmd_plot(args) -> int:
    require_matplotlib("plot")             # before any work: exit 2, one line
    for p in write_plots(_config(args), args.output, module_dir=args.module):
        print(f"wrote {p.path} ({p.width}x{p.height} px, {len(p.png)} B): {p.title}")
    return 0


def _cmd_report(args) -> int:
    require_matplotlib("report")
    path, ctx = write_report(_config(args), args.output, module_dir=args.module,
                             source=args.config or "dc-servo")
    mod = ctx["module"]
    print(f"wrote {path} ({path.stat().st_size} B): {len(ctx['figures'])} figures, "
          f"stability {ctx['certificate']['verdict']}, {len(ctx['warnings'])} warning"
          f"{'' if len(ctx['warnings']) == 1 else 's'}, "
          + (f"module {mod['dir']} (SIL {mod['sil_verdict']})" if mod else "no module"))
    return 0


_COMMANDS = {"design": _cmd_design, "simulate": _cmd_simulate, "emit": _cmd_emit,
             "sil": _cmd_sil, "firmware": _cmd_firmware, "pil": _cmd_pil,
             "flash": _cmd_flash}

_COMMANDS["identify"] = _cmd_identify
_COMMANDS["plot"] = _cmd_plot
_COMMANDS["report"] = _cmd_report
_COMMANDS["hil"] = _cmd_hil


if __name__ == "__main__":
    sys.exit(main())
