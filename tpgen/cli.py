"""Command line: parses the arguments and dispatches to the pipeline stages; nothing else.

Bad input (config, data, arguments) ends with exit status 2 and one line on stderr that
names the key and what is wrong; nothing is written to stdout in that case. What a
command prints is made by the result it gets (:mod:`tpgen.report.summary`, the SIL, PIL
and HIL results).

Imports: each command's stage modules are imported when that command runs — the one
exception to "imports at the top" (tests/test_structure.py): ``_cmd_<name>`` and the
``_args_<name>`` that declares its arguments import what they use, and only the
command given gets its arguments declared. So ``tpgen --help`` imports no stage and
``tpgen design`` no verify, target or codegen module of its own.
"""

from __future__ import annotations

from . import _blas  # noqa: F401  (first: one BLAS thread, set before numpy loads)

import argparse
import contextlib
import json
import math
import os
import signal
import sys
import threading
import warnings
from pathlib import Path
from typing import Callable, NoReturn, Sequence

import numpy as np

from . import __version__
from .errors import InputError, OutputError

__all__ = ["main"]


class _Parser(argparse.ArgumentParser):
    # one line, exit 2 (argparse prints usage + 2 lines)
    def error(self, message: str) -> NoReturn:
        raise InputError("arguments", message)


#: the subcommands in the order ``tpgen --help`` lists them, with their one-line help
_HELP = {
    "design": "TP model and per-vertex gains",
    "simulate": "simulate a published case",
    "identify": "fit friction (--transient: J) to measurements",
    "emit": "generate the controller module",
    "sil": "software-in-the-loop: C controller in closed loop",
    "firmware": "build the Cortex-M4 firmware around a module",
    "pil": "processor-in-the-loop on the emulated Cortex-M4",
    "hil": "hardware-in-the-loop: the PIL loop with a board over a serial port (extra [hil])",
    "vboard": "the drive image in closed loop on the virtual STM32F4 board (extra [target])",
    "bench": "the drive's bench mode: position set-points out, telemetry in (a board or "
             "--vboard)",
    "flash": "program a firmware build into a board",
    "plot": "the published figures as PNG files (extra [plot])",
    "report": "one self-contained HTML report (extra [plot])",
}


def _parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser: every subcommand listed, the arguments of ``command`` only (the
    others' are declared when they are the command)."""
    ap = _Parser(prog="tpgen", description="TP model transformation of friction servos "
                 "into fixed-point DSP controllers")
    ap.add_argument("--version", action="version", version=f"tpgen {__version__}")
    sub = ap.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for name, text in _HELP.items():
        p = sub.add_parser(name, help=text)
        if name == command:
            _ARGUMENTS[name](p)
    return ap


def _command_of(argv: Sequence[str]) -> str | None:
    """The subcommand named in argv: its first word that is not an option (tpgen's own
    options take no value)."""
    return next((a for a in argv if not a.startswith("-")), None)


def _add_json(p: argparse.ArgumentParser, text: str | None = None) -> None:
    p.add_argument("--json", action="store_true", help=text)


def _add_config(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", nargs="?", default=None,
                   help="TOML config file or preset name (default: the dc-servo preset)")
    p.add_argument("--method", choices=["place", "lmi"], default=None,
                   help="override control.method (place: per-vertex pole placement; lmi: "
                        "PDC design with a common Lyapunov function)")
    p.add_argument("--decay-rate", type=_decay_rate, default=None, metavar="ALPHA",
                   help="override control.decay_rate of the LMI design [1/s]")


def _add_module_dir(p: argparse.ArgumentParser) -> None:
    p.add_argument("dir", nargs="?", default=None, metavar="DIR", type=_path,
                   help="emitted dsp module (default: the only dsp module under build/, "
                        "else build/dc_servo)")


def _add_retries(p: argparse.ArgumentParser) -> None:
    p.add_argument("--retries", type=_retries, default=3, metavar="N",
                   help="resends of a frame after a lost, late or damaged frame or reply; "
                        "N + 1 faults in a row end the run (default 3)")


def _add_board(p: argparse.ArgumentParser) -> None:
    from .target.boards import DEFAULT_BOARD, board_names
    p.add_argument("--board", default=DEFAULT_BOARD, metavar="B",
                   help=f"target board: {' | '.join(board_names())} (default {DEFAULT_BOARD})")


def _add_loop_run(p: argparse.ArgumentParser, duration: float, timeout: float,
                  timeout_help: str) -> None:
    """--case, --duration, --timeout and --retries of ``pil`` and ``hil``."""
    from .target.pil_loop import PIL_CASES
    p.add_argument("--case", default="nm-tp", choices=list(PIL_CASES),
                   help="default nm-tp; step/ramp: tracking from rest, as sil")
    p.add_argument("--duration", type=_duration, default=duration, metavar="S")
    p.add_argument("--timeout", type=_timeout, default=timeout, metavar="S",
                   help=timeout_help)
    _add_retries(p)


def _args_design(p: argparse.ArgumentParser) -> None:
    _add_config(p)
    _add_json(p, "print one JSON object")


def _args_simulate(p: argparse.ArgumentParser) -> None:
    from .control.simulate import CASES
    _add_config(p)
    p.add_argument("--case", required=True, choices=list(CASES),
                   help="the published cases, open-loop, or step/ramp (tracking from rest)")
    p.add_argument("--duration", type=_duration, default=None, metavar="S")
    p.add_argument("--sampled", action="store_true",
                   help="zero-order-hold control at the config's sample time")
    p.add_argument("--csv", metavar="FILE", help="write t, states and u to FILE")
    _add_json(p)


def _args_identify(p: argparse.ArgumentParser) -> None:
    from .model.identify import IDENTIFY_MODELS
    p.add_argument("data", metavar="DATA.csv", type=_path,
                   help="steady state: velocity [rad/s] and torque [N m] or current [A] "
                        "per constant-velocity run; --transient: time [s], voltage [V], "
                        "velocity [rad/s], current [A] of an open-loop run")
    p.add_argument("config", nargs="?", default=None, metavar="CONFIG",
                   help="the motor's config, of which only [motor] is read (motor.Kt for "
                        "current data) and [friction] if there (its sign and sign_gain for "
                        "the snippet; needed by --transient); no preset default")
    p.add_argument("--model", default=None, choices=list(IDENTIFY_MODELS),
                   help=f"friction model of the steady-state fit (default {IDENTIFY_MODELS[0]})")
    p.add_argument("--transient", action="store_true",
                   help="fit J, Fc, Fv to an open-loop run (the CONFIG's Kt, Fs, ws kept)")
    p.add_argument("-o", "--output", metavar="FILE", type=_path,
                   help="write the TOML snippet ([friction]; --transient: [motor]) to FILE")
    _add_json(p, "print one JSON object")


def _args_emit(p: argparse.ArgumentParser) -> None:
    from .control.plantloop import UNSAFE_FLAG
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
    p.add_argument("--board", default=None, metavar="B",
                   help="--target dsp: check the sample time against this board's clock "
                        "(default mps2-an386; `tpgen firmware --board` checks the step's "
                        "counted cycles)")
    _add_json(p, "print the manifest")


def _args_sil(p: argparse.ArgumentParser) -> None:
    from .verify.sil import SIL_CASES
    _add_module_dir(p)
    p.add_argument("--case", default=None, choices=list(SIL_CASES),
                   help="default nm-tp; step/ramp: tracking from rest (not with --sweep)")
    p.add_argument("--duration", type=_duration, default=1.0, metavar="S")
    p.add_argument("--theta-tol", type=_positive, default=None, metavar="RAD",
                   help="pass limit for |theta_C - theta_float| (default 1e-3 |theta0|)")
    p.add_argument("--plant", default=None, choices=["auto", "compiled", "python"],
                   help="plant integrator (default: compiled C plant when the case allows)")
    p.add_argument("--plant-sign", default=None, metavar="SIGN",
                   help="the plant's friction sign: design | exact | a sign gain [s/rad] "
                        "(default simulation.plant_sign, else the design's)")
    p.add_argument("--sweep", type=_count, default=None, metavar="N",
                   help="run N loops with friction ±30 %% and inertia ±20 %% variations")
    p.add_argument("--seed", type=_seed, default=0, help="seed of the sweep's variations")
    p.add_argument("--offset-range", type=_nonneg, default=None, metavar="A",
                   help="a module with a TP observer: each sweep run draws a current offset "
                        "within +-A amperes (default 0: calibrated at start)")
    p.add_argument("--gain-range", type=_nonneg, default=None, metavar="G",
                   help="... and a current gain error within +-G (default 0.02)")
    p.add_argument("--jobs", type=_jobs, default=None, metavar="N",
                   help="worker processes of the sweep (default: every core; at most 4 per core "
                        "and 100 MiB of memory each; the results are the same for any N)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="run the sweep on the Dask cluster of this scheduler (tcp://host:port; "
                        "extra [dask])")
    _add_json(p)


def _args_firmware(p: argparse.ArgumentParser) -> None:
    from .target.links import DEFAULT_BAUD
    _add_module_dir(p)
    p.add_argument("-o", "--output", metavar="BUILD", type=_path,
                   help="build folder (default: <name>_fw beside DIR)")
    p.add_argument("--hal", default="pil", choices=["pil", "skeleton", "drive"],
                   help="pil: UART link to tpgen pil; skeleton: a real board's drivers; "
                        "drive: the STM32F4 drive (PWM, encoder, current ADC, safety; "
                        "the module's [drive] table and the board's pin table)")
    _add_board(p)
    p.add_argument("--usart", type=_option_int, default=None, metavar="N",
                   help="STM32F4: the serial port, 1 (USART1, PA9/PA10) or 2 (USART2, "
                        "PA2/PA3: a Nucleo's ST-LINK virtual COM port); default the board's")
    p.add_argument("--hse-hz", type=_option_int, default=None, metavar="HZ",
                   help="STM32F4: the HSE frequency, 4-26 MHz for a crystal, 1-50 MHz "
                        "with --hse-bypass (a whole number of MHz); default the board's")
    p.add_argument("--hse-bypass", action=argparse.BooleanOptionalAction, default=None,
                   help="STM32F4: the HSE is an external clock on OSC_IN (a Nucleo's "
                        "8 MHz MCO from the ST-LINK), not a crystal; default the board's")
    p.add_argument("--baud", type=_baud, default=DEFAULT_BAUD, metavar="N",
                   help=f"the serial port's bit rate, PIL_BAUD (default {DEFAULT_BAUD}); "
                        "refused when the port cannot keep it at the board's clock")
    p.add_argument("--semihosting", action=argparse.BooleanOptionalAction, default=None,
                   help="report the exit through semihosting (needs a debugger or qemu); "
                        "default: a PIL image where the board allows it. "
                        "--no-semihosting: an image for a bare board (tpgen flash)")
    _add_json(p)


def _args_pil(p: argparse.ArgumentParser) -> None:
    _add_module_dir(p)
    _add_loop_run(p, 0.5, 2.0, "seconds to wait for each reply from the target")
    _add_board(p)
    p.add_argument("-o", "--output", metavar="FILE", type=_path,
                   help="write the run's record (the JSON that --json prints) to FILE")
    _add_json(p)


def _kick(text: str) -> float:
    return _parse_number(text, float, lambda v: math.isfinite(v) and abs(v) <= 1e4,
                         "a finite speed in rad/s, |kick| <= 1e4")


def _args_vboard(p: argparse.ArgumentParser) -> None:
    _add_module_dir(p)
    p.add_argument("--board", default="stm32f4", metavar="B",
                   help="an STM32F4 board with a pin table (default stm32f4)")
    p.add_argument("--duration", type=_duration, default=2.0, metavar="S",
                   help="plant time after the disturbance [s] (default 2)")
    p.add_argument("--kick", type=_kick, default=2.0, metavar="W",
                   help="the motor's speed is set to W rad/s 20 ms after power-on, the "
                        "disturbance the loop must regulate away (default 2)")
    p.add_argument("-o", "--output", metavar="BUILD", type=_path,
                   help="the drive image's build folder (default <name>_drive_<board> "
                        "beside DIR)")
    _add_setpoints(p, "sent over the serial link at S s after the disturbance; the loop "
                      "is judged about the reference")
    _add_json(p)


def _setpoint(text: str) -> tuple[float, float]:
    from .target.bench import parse_setpoint
    try:
        return parse_setpoint(text)
    except InputError as exc:
        raise argparse.ArgumentTypeError(exc.message) from None


def _add_setpoints(p: argparse.ArgumentParser, when: str, required: bool = False) -> None:
    p.add_argument("--setpoint", type=_setpoint, action="append", default=[],
                   metavar="[S:]RAD", required=required,
                   help=f"a position set-point [rad from the position at boot], {when} "
                        f"(repeatable; needs [drive] bench = true)")


def _args_bench(p: argparse.ArgumentParser) -> None:
    from .target.links import DEFAULT_BAUD
    _add_module_dir(p)
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--port", type=_path, metavar="DEVICE",
                       help="the board's serial port (/dev/ttyACM0; extra [hil])")
    where.add_argument("--vboard", action="store_true",
                       help="the drive image on the virtual board instead (extra [target])")
    p.add_argument("--baud", type=_baud, default=DEFAULT_BAUD, metavar="N",
                   help=f"the firmware's baud (default {DEFAULT_BAUD})")
    p.add_argument("--board", default="stm32f4", metavar="B",
                   help="the board the drive image is built for (default stm32f4)")
    _add_setpoints(p, "sent S s (default 0) after the first telemetry frame", required=True)
    p.add_argument("--duration", type=_duration, default=2.0, metavar="S",
                   help="the target's time to record [s] (default 2)")
    p.add_argument("--hold", action="store_true",
                   help="leave the drive on at the end (default: STOP, the outputs off "
                        "until the board's next reset)")
    p.add_argument("--csv", type=_path, metavar="FILE",
                   help="the telemetry in SI units, a row per frame")
    p.add_argument("--timeout", type=_timeout, default=5.0, metavar="S",
                   help="the longest wait for a frame [s] (default 5)")
    p.add_argument("-o", "--output", metavar="BUILD", type=_path,
                   help="--vboard: the drive image's build folder (default "
                        "<name>_drive_<board> beside DIR)")
    _add_json(p)


def _args_hil(p: argparse.ArgumentParser) -> None:
    from .target.boards import board_names
    from .target.links import DEFAULT_BAUD
    _add_module_dir(p)
    p.add_argument("--port", required=True, type=_path, metavar="DEVICE",
                   help="the board's serial port (/dev/ttyACM0, /dev/ttyUSB0, COM3; qemu "
                        "-serial pty: /dev/pts/N)")
    p.add_argument("--baud", type=_baud, default=DEFAULT_BAUD, metavar="N",
                   help=f"bits per second, the firmware's PIL_BAUD (default {DEFAULT_BAUD})")
    p.add_argument("--board", default=None, metavar="B",
                   help=f"the board the firmware must be built for: {' | '.join(board_names())}"
                        " (default: any, as its HELLO says)")
    _add_loop_run(p, 0.5, 0.5, "seconds to wait for each reply before sending the frame "
                  "again")
    _add_json(p)


def _args_flash(p: argparse.ArgumentParser) -> None:
    from .target.boards import board_names
    from .target.flash import PROBES
    p.add_argument("build", nargs="?", default=None, metavar="BUILD", type=_path,
                   help="firmware build folder (default: that of `tpgen firmware` for "
                        "--board: <name>_fw[_<board>] beside the default module)")
    p.add_argument("--board", default=None, metavar="B",
                   help=f"the board: {' | '.join(board_names())} (default: the build's)")
    p.add_argument("--probe", default=PROBES[0], choices=list(PROBES),
                   help=f"the programming tool (default {PROBES[0]})")
    p.add_argument("--verify", action="store_true", help="read the image back and compare")
    p.add_argument("--semihosting-debugger", action="store_true",
                   help="write a semihosting image too: a debugger that serves semihosting "
                        "stays attached (without one such an image halts the board, so it "
                        "is refused)")
    p.add_argument("--dry-run", action="store_true",
                   help="check the build, print the command, run nothing")


def _args_plot(p: argparse.ArgumentParser) -> None:
    _add_config(p)
    p.add_argument("-o", "--output", metavar="DIR", type=_path,
                   help="output folder (default: build/<name>_plots)")
    p.add_argument("--module", metavar="DIR", type=_path, default=None,
                   help="emitted dsp module: adds its fixed-point error along a SIL run "
                        "(default: build/<name> if it exists)")


def _args_report(p: argparse.ArgumentParser) -> None:
    _add_config(p)
    p.add_argument("-o", "--output", metavar="FILE", type=_path,
                   help="the HTML file (default: build/<name>_report.html)")
    p.add_argument("--module", metavar="DIR", type=_path, default=None,
                   help="emitted dsp module to describe, with a short SIL run (default: "
                        "build/<name> if it exists)")


_ARGUMENTS: dict[str, Callable[[argparse.ArgumentParser], None]] = {
    "design": _args_design, "simulate": _args_simulate, "identify": _args_identify,
    "emit": _args_emit, "sil": _args_sil, "firmware": _args_firmware, "pil": _args_pil,
    "vboard": _args_vboard, "bench": _args_bench,
    "hil": _args_hil, "flash": _args_flash, "plot": _args_plot, "report": _args_report}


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
    return _parse_number(text, float, lambda v: math.isfinite(v) and v > 0,
                         "a finite number > 0")


def _nonneg(text: str) -> float:
    return _parse_number(text, float, lambda v: math.isfinite(v) and v >= 0,
                         "a finite number >= 0")


MAX_SWEEP_RUNS = 100_000
MAX_SWEEP_STEPS = 2_000_000_000   # runs x samples of a sweep (~30 min at 1.1 M steps/s)
MAX_TIMEOUT = 3600.0              # s: the longest wait for one PIL reply
MAX_SEED = 2 ** 63 - 1


def _count(text: str) -> int:
    return _parse_number(text, int, lambda v: 1 <= v <= MAX_SWEEP_RUNS,
                         f"between 1 and {MAX_SWEEP_RUNS}")


def _duration(text: str) -> float:
    # the bounds of any run; check_run adds those of the sample time (one sample at
    # least, MAX_SAMPLES, MAX_RK4_STEPS) once the sample time is known
    from .model.config import LIMITS, MAX_DURATION
    lo = LIMITS["simulation.duration"][0]
    return _parse_number(text, float, lambda v: math.isfinite(v) and lo <= v <= MAX_DURATION,
                         f"a finite number of seconds in [{lo:g}, {MAX_DURATION:g}]")


def _timeout(text: str) -> float:
    return _parse_number(text, float, lambda v: math.isfinite(v) and 0 < v <= MAX_TIMEOUT,
                         f"a finite number of seconds in (0, {MAX_TIMEOUT:g}]")


def _jobs(text: str) -> int:
    from .verify.sweep import jobs_bound, max_jobs    # the cores and memory of this machine
    return _parse_number(text, int, lambda v: 1 <= v <= max_jobs(), jobs_bound())


MAX_RETRIES = 100                 # resends of one PIL/HIL frame
MAX_BAUD = 100_000_000


def _retries(text: str) -> int:
    return _parse_number(text, int, lambda v: 0 <= v <= MAX_RETRIES,
                         f"an integer between 0 and {MAX_RETRIES}")


def _baud(text: str) -> int:
    return _parse_number(text, int, lambda v: 50 <= v <= MAX_BAUD,
                         f"a bit rate between 50 and {MAX_BAUD}")


def _option_int(text: str) -> int:
    return _parse_number(text, int, lambda v: v >= 0, "an integer >= 0")


def _seed(text: str) -> int:
    return _parse_number(text, int, lambda v: 0 <= v <= MAX_SEED,
                         f"an integer between 0 and {MAX_SEED}")


def _decay_rate(text: str) -> float:
    from .model.config import LIMITS
    hi = LIMITS["control.decay_rate"][1]
    return _parse_number(text, float, lambda v: math.isfinite(v) and 0 <= v <= hi,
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
def _signals_end_like_ctrl_c(program: bool = False):
    """While a command runs, SIGTERM and SIGHUP raise :class:`Terminated` and SIGINT
    KeyboardInterrupt; the first signal only: later ones are ignored, so a second
    signal cuts neither the cleanup nor main's exit status (130, 128 + signum).

    The previous handlers are restored afterwards, except when ``program`` (main runs
    as the process itself) and a signal ended the command: then the three stay ignored
    until the process exits, which it does at once — a restored default handler would
    let a second signal in those last milliseconds kill the process by the signal.
    Nothing is installed off the main thread (Python allows signal handlers only there)
    or over SIG_IGN (``nohup`` keeps ignoring SIGHUP)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    fired: list[int] = []

    def handler(signum, frame):
        if not fired:
            fired.append(signum)
            raise KeyboardInterrupt() if signum == signal.SIGINT else Terminated(signum)

    old = {}
    try:
        for s in (signal.SIGINT, *_END_SIGNALS):
            prev = signal.getsignal(s)
            if prev is not signal.SIG_IGN:
                old[s] = signal.signal(s, handler)
        yield
    finally:
        for s, prev in old.items():
            signal.signal(s, signal.SIG_IGN if fired and program else
                          signal.SIG_DFL if prev is None else prev)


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


def _short_path(name: object) -> str:
    """A path for a one-line message: a very long one shortened, its length given."""
    text = os.fsdecode(name) if isinstance(name, (str, bytes, os.PathLike)) else str(name)
    if len(text) <= 120:
        return text
    return f"{text[:60]}...{text[-40:]} ({len(text)} characters)"


def _os_error_line(exc: OSError, command: str) -> str:
    """An OSError that reached main (a path too long, under a file, in a folder that
    cannot be entered, an I/O error) as one line: the path and the system's reason."""
    what = exc.strerror or type(exc).__name__
    if exc.filename is not None:
        return f"{_short_path(exc.filename)}: {what}"
    return f"{command}: {what}" + (f" ({exc})" if not exc.strerror else "")


class _GuardedStdout:
    """``sys.stdout`` while a command runs.

    A reader that went away (EPIPE: ``tpgen sil | head``, ``| true``) is no error of
    the command: the rest of its output is dropped and it ends with its own exit status
    (1 for a failing verdict). Any other write error (stdout on a full device) raises
    OutputError (one line, exit 2). Either way the descriptor is pointed at /dev/null,
    so the interpreter's last flush at exit is silent.
    """

    def __init__(self, stream) -> None:
        self.stream = stream
        self.broken = False

    def write(self, text: str) -> int:
        if not self.broken:
            try:
                return self.stream.write(text)
            except OSError as exc:
                self._failed(exc)
        return len(text)

    def flush(self) -> None:
        if not self.broken:
            try:
                self.stream.flush()
            except OSError as exc:
                self._failed(exc)

    def _failed(self, exc: OSError) -> None:
        self.broken = True
        with contextlib.suppress(OSError, ValueError, AttributeError):
            fd = os.open(os.devnull, os.O_WRONLY)
            try:
                os.dup2(fd, self.stream.fileno())
            finally:
                os.close(fd)
        if not isinstance(exc, BrokenPipeError):
            raise OutputError("stdout", f"cannot write: {exc.strerror or exc}") from None

    def __getattr__(self, name: str):
        return getattr(self.stream, name)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command ``argv`` (default: the process's arguments); its exit status.

    0 done, 1 a failing verdict, 2 an error the user can fix (one line on stderr:
    :class:`~tpgen.errors.InputError`, or an OSError of the environment), 130 Ctrl-C,
    128 + signum SIGTERM/SIGHUP. A closed stdout (``| head``) keeps the command's own
    status.
    """
    out = sys.stdout = _GuardedStdout(sys.stdout)
    try:
        rc = _run(argv)
        out.flush()
        return rc
    except InputError as exc:             # stdout failed in the last flush
        print(f"tpgen: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    finally:
        sys.stdout = out.stream


def _run(argv: Sequence[str] | None) -> int:
    command = "arguments"
    try:
        with _signals_end_like_ctrl_c(program=argv is None), _numerics_raise():
            argv = sys.argv[1:] if argv is None else list(argv)
            args = _parser(_command_of(argv)).parse_args(argv)
            command = args.command
            try:
                rc = _COMMANDS[args.command](args)
                sys.stdout.flush()        # a full stdout is this command's error
                return rc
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
    except OSError as exc:                # the environment, not a bug: one line, exit 2
        print(f"tpgen: error: {_one_line(_os_error_line(exc, command))}", file=sys.stderr)
        return 2


# -- commands --------------------------------------------------------------------------

def _config(args):
    from .model.config import load_config, override_control
    return override_control(load_config(args.config), method=args.method,
                            decay_rate=args.decay_rate)


def _warn(lines: Sequence[str]) -> None:
    for w in lines:
        print(f"tpgen: warning: {w}", file=sys.stderr)


def _cmd_design(args) -> int:
    from .pipeline import design_servo
    from .report.summary import DesignReport
    rep = DesignReport.of(design_servo(_config(args)))
    _warn(rep.warnings)
    print(json.dumps(rep.to_dict(), indent=2) + "\n" if args.json else rep.format(), end="")
    return 0


def _cmd_simulate(args) -> int:
    from .control.output_feedback import SENSOR_CASE, sensor_case
    from .control.simulate import run_case
    from .model.config import check_run
    from .model.servo import STATE_NAMES
    from .pipeline import design_servo
    from .report.summary import simulate_text
    from .util import atomic_write_text, check_output
    cfg = _config(args)
    if args.duration is not None:       # before the design: the run is checked first
        check_run(args.duration, cfg.control.sample_time, "--duration")
    if args.csv:                        # a folder, a read-only file: before the work
        check_output(args.csv, key="--csv")
    d = design_servo(cfg)
    if not cfg.sensors.full_state and args.case == SENSOR_CASE:   # through [sensors]
        res = sensor_case(d, duration=args.duration)
        names, rows = res.table()
    else:
        res = run_case(d.cfg, d.model, d.ctrl, args.case, duration=args.duration,
                       sampled=args.sampled)
        names, rows = ["t", *STATE_NAMES, "u"], np.column_stack([res.t, res.x, res.u])
    if args.csv:
        lines = [",".join(names)] + [",".join(repr(float(v)) for v in r) for r in rows]
        # OutputError (one line naming --csv) when it cannot be written
        atomic_write_text(args.csv, "\n".join(lines) + "\n", key="--csv")
    s = res.summary()
    print(json.dumps(s, indent=2) + "\n" if args.json else simulate_text(s), end="")
    return 0


def _fit(args, cfg):
    """The steady-state or transient fit ``tpgen identify`` asks for: (data, result).
    ``cfg`` is the CONFIG's :class:`~tpgen.model.config.MotorConfig` (or None)."""
    from .model.identify import (IDENTIFY_MODELS, fit_friction, fit_transient,
                                 read_steady_state, read_transient)
    name = Path(args.data).name
    progress = None if args.json else _progress("identify")
    if not args.transient:
        data = read_steady_state(args.data, cfg.motor["Kt"] if cfg else None)
        fr = (cfg.friction if cfg else None) or {}
        return data, fit_friction(data.velocity, data.torque, args.model or IDENTIFY_MODELS[0],
                                  sign=fr.get("sign"), sign_gain=fr.get("sign_gain"),
                                  where=args.data, source=name, progress=progress)
    if args.model is not None:
        raise InputError("--model", "not used with --transient: the CONFIG's friction "
                         "model is kept (with its Fs, ws, delta); J, Fc, Fv are fitted")
    if cfg is None:
        raise InputError("CONFIG", "--transient needs the motor's config: its motor.Kt "
                         "converts current to torque, and its friction model is kept")
    if cfg.friction is None:
        raise InputError(f"{args.config}: friction", "missing: --transient keeps the "
                         "config's friction model (its Fs, ws, delta) and fits J, Fc, Fv; "
                         "fit the steady-state runs first and add their [friction] table")
    data = read_transient(args.data)
    return data, fit_transient(data, cfg.motor["Kt"], cfg.friction_model(),
                               motor=dict(cfg.motor), source=name, progress=progress)


def _cmd_identify(args) -> int:
    from .model.config import load_motor_config
    from .model.identify import refusal_message
    from .report.summary import identify_json, identify_text
    from .util import atomic_write_text, check_output
    if args.output:                        # a folder, a read-only file: before the fit
        check_output(args.output, key="-o")
    cfg = load_motor_config(args.config) if args.config is not None else None  # [motor]
    data, res = _fit(args, cfg)
    refused = refusal_message(res, data)   # an absurd fit: one line, exit 1, no snippet
    if refused is not None:
        print(f"tpgen: identify: {refused}", file=sys.stderr)
        return 1
    if args.output:                        # OutputError: one line naming -o
        atomic_write_text(args.output, res.toml, key="-o")
    _warn(res.warnings)
    how = dict(config=args.config, output=args.output, transient=args.transient)
    print(identify_json(res, data, data_path=args.data, **how) if args.json else
          identify_text(res, data, name=Path(args.data).name, **how), end="")
    return 0


def _cmd_emit(args) -> int:
    from .codegen.emit import check_emittable
    from .codegen.fixedpoint import range_warnings
    from .codegen.plant import emit_plant
    from .control.plantloop import UNSAFE_FLAG
    from .model.config import plant_config
    from .pipeline import (certificate_record, certify_servo, design_servo, emit_servo,
                           observer_for, plan_servo, plant_check, plant_gate,
                           quality_warnings, stability_gate)
    from .report.summary import emit_json, emit_text, observer_warnings
    from .target.boards import load_board
    from .target.firmware import check_timing
    from .util import check_folder
    cfg = _config(args)
    if args.output:                      # a file: refused before the work, as firmware -o
        check_folder(args.output, key="-o")
    if args.target == "plant":
        out = Path(args.output) if args.output else Path("build") / f"{cfg.name}_plant"
        m = emit_plant(plant_config(cfg), out, force=args.force).manifest   # plant_sign
        print(emit_json(m) if args.json else emit_text(m, out), end="")
        return 0
    default = cfg.name if args.target == "dsp" else f"{cfg.name}_{args.target}"
    out = Path(args.output) if args.output else Path("build") / default
    check_emittable(cfg, args.target)        # before the design: the host has no observer
    if args.board is not None and args.target != "dsp":
        raise InputError("--board", f"checks a fixed-point controller's timing: use it "
                         f"with --target dsp, not {args.target}")
    if args.target == "dsp":             # SysTick reload and loop overhead, before the design
        check_timing(cfg.control.sample_time,
                     board=load_board(args.board) if args.board is not None else None)
    d = design_servo(cfg)
    cert = certify_servo(d)
    warnings = stability_gate(d, cert, require_certificate=args.require_certificate)
    plan = plan_servo(d)
    obs, ocert = observer_for(d, plan) if d.observer is not None else (None, None)
    check = plant_check(d, plan if args.target == "dsp" else None)
    warnings += plant_gate(d, check, unsafe=args.unsafe_unstable_plant)
    quality = quality_warnings(d, plan.du_bound)
    if args.target == "dsp":                 # the host build's double input never saturates
        quality += range_warnings(cfg, plan) + observer_warnings(d, ocert)
    plant = check.to_dict() | ({"override": UNSAFE_FLAG} if not check.stable else {})
    record = certificate_record(cert, check, d, plan, ocert)
    res = emit_servo(d, args.target, out, force=args.force, certificate=record, plan=plan,
                     warnings=quality, plant_check=plant, observer=obs)
    _warn(warnings + quality)                # only for a module that was written
    print(emit_json(res.manifest) if args.json else emit_text(res.manifest, out, cert),
          end="")
    return 0


def _dsp_module(arg):
    """The validated dsp module in ``DIR`` (default: :func:`_default_module_dir`)."""
    from .codegen.manifest import Module
    return Module.from_dir(arg or _default_module_dir(), target="dsp")


def _default_module_dir(root: str = "build") -> str:
    """DIR when none is given: the only dsp module under ``root`` (a folder whose
    manifest.json says target dsp), else ``root/dc_servo`` if it exists, else an
    InputError listing the candidates."""
    found = _dsp_modules(root)
    if len(found) == 1:
        return found[0]
    fallback = Path(root) / "dc_servo"
    if fallback.exists():
        return str(fallback)
    raise InputError("DIR", (f"{len(found)} dsp modules under {root}/ ({', '.join(found)}): "
                             "name one" if found else f"no dsp module under {root}/: emit "
                             "one with `tpgen emit --target dsp` or name its folder"))


def _dsp_modules(root: str = "build") -> list[str]:
    """The folders under ``root`` whose manifest.json says target dsp, sorted."""
    from .codegen.manifest import read_manifest
    try:
        subs = sorted(p for p in Path(root).iterdir() if p.is_dir())
    except OSError:
        subs = []
    return [str(p) for p in subs if (read_manifest(p) or {}).get("target") == "dsp"]


def _cmd_sil(args) -> int:
    from .model.config import check_run, plant_sign_value
    from .verify.sil import run_sil
    m = _dsp_module(args.dir)
    d = str(m.dir)
    steps = check_run(args.duration, m.sample_time_s, "--duration")
    if args.plant_sign is not None:
        args.plant_sign = plant_sign_value(args.plant_sign, "--plant-sign", text=True)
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
    for opt, v in (("--jobs", args.jobs), ("--scheduler", args.scheduler),
                   ("--offset-range", args.offset_range), ("--gain-range", args.gain_range)):
        if v is not None:
            raise InputError(opt, "only with --sweep")
    args.case = args.case or "nm-tp"
    args.plant = args.plant or "auto"
    if args.plant == "compiled" and args.case == "lm-lf":
        raise InputError("--plant", "lm-lf runs the linear plant: use --plant python/auto")
    res = run_sil(d, case=args.case, duration=args.duration, theta_tol=args.theta_tol,
                  plant=args.plant, plant_sign=args.plant_sign,
                  progress=None if args.json else _progress("sil"))
    print(res.to_json() if args.json else res.format())
    return 0 if res.passed else 1


def _sweep(args, d) -> int:
    from .verify.sil import run_sweep
    bar = None if args.json else _progress("sweep")
    try:
        r = run_sweep(d, args.sweep, duration=args.duration, seed=args.seed, jobs=args.jobs,
                      scheduler=args.scheduler, plant_sign=args.plant_sign, progress=bar,
                      offset_range=args.offset_range, gain_range=args.gain_range)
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


def _cmd_pil(args) -> int:
    from .model.config import check_run
    from .target.boards import load_board
    from .target.pil_loop import run_pil
    from .util import check_output, write_output
    if args.output:                        # a folder, a read-only file: before the run
        check_output(args.output, key="-o")
    m = _dsp_module(args.dir)
    d = str(m.dir)
    check_run(args.duration, m.sample_time_s, "--duration")
    board = load_board(args.board)
    r = run_pil(d, case=args.case, duration=args.duration, timeout=args.timeout,
                progress=None if args.json else _progress("pil"), board=board, retries=args.retries)
    if args.output:                        # OutputError: one line naming -o
        write_output(args.output, (r.to_json() + "\n").encode(), key="-o")
    print(r.to_json() if args.json else r.format())
    return 0 if r["pass"] else 1


def _cmd_vboard(args) -> int:
    from .model.config import check_run
    from .target.boards import load_board
    from .target.vboard.drive_loop import run_drive
    m = _dsp_module(args.dir)
    check_run(args.duration, m.sample_time_s, "--duration")
    board = load_board(args.board)
    r = run_drive(str(m.dir), board=board, duration=args.duration, kick=args.kick,
                  build_dir=args.output, setpoints=args.setpoint)
    print(json.dumps(r.to_dict(), indent=2) if args.json else r.format())
    return 0 if r.passed else 1


def _cmd_bench(args) -> int:
    from .target.bench import BenchScaling, BenchSession
    from .target.boards import load_board
    from .target.drive import drive_plan, module_drive_config
    from .util import check_output
    m = _dsp_module(args.dir)
    board = load_board(args.board)
    plan = drive_plan(m, board, module_drive_config(m), baud=args.baud)
    scaling = BenchScaling.of(m, plan)
    for _, rad in args.setpoint:
        scaling.counts(rad)               # beyond the travel: refused before the link opens
    if args.csv:
        check_output(args.csv, key="--csv")
    transport = _bench_transport(args, m, board)
    try:
        rec = BenchSession(transport, scaling, timeout=args.timeout).run(
            args.setpoint, args.duration, hold=args.hold)
    finally:
        transport.close()
    if args.csv:
        rec.write_csv(args.csv)
    print(json.dumps(rec.summary(), indent=2) if args.json else rec.format())
    return 0 if rec.samples and rec.exit_status is None else 1


def _bench_transport(args, m, board):
    """The serial port (``--port``) or the virtual board's USART (``--vboard``)."""
    if args.vboard:
        from .target.vboard.board import VBoardTransport
        from .target.vboard.drive_loop import drive_board
        d = drive_board(str(m.dir), board=board, duration=args.duration,
                        build_dir=args.output)
        return VBoardTransport(d.vb, f"USART{d.plan.usart}")
    from .target.links import SerialTransport
    return SerialTransport(args.port, args.baud).open()


def _cmd_hil(args) -> int:
    from .model.config import check_run
    from .target.boards import load_board
    from .target.pil_loop import run_hil
    m = _dsp_module(args.dir)
    check_run(args.duration, m.sample_time_s, "--duration")
    board = load_board(args.board) if args.board is not None else None
    r = run_hil(str(m.dir), port=args.port, baud=args.baud, board=board, case=args.case,
                duration=args.duration, timeout=args.timeout, retries=args.retries,
                progress=None if args.json else _progress("hil"))
    print(r.to_json() if args.json else r.format())
    return 0 if r["pass"] else 1


def _cmd_firmware(args) -> int:
    from .report.summary import firmware_json, firmware_text
    from .target.boards import load_board
    from .target.build_options import resolve_options
    from .target.firmware import build_firmware, read_build_record
    from .target.pil_loop import default_build_dir, record_cost, target_cost, timed_cost
    from .util import check_folder
    board = load_board(args.board)
    options = {"usart": args.usart, "hse_hz": args.hse_hz, "hse_bypass": args.hse_bypass}
    resolve_options(board, options)      # a bad option: before the module and the count
    if args.semihosting and not board.semihosting:
        raise InputError("--semihosting", f"board {board.name} does not allow semihosting "
                         "(no debugger catches it on a bare board)")
    m = _dsp_module(args.dir)
    d = str(m.dir)
    if args.output:                      # a file: refused before the count, as emit -o
        check_folder(args.output, key="-o")
    out = Path(args.output) if args.output else default_build_dir(m.dir, m.name, board)
    cost = timed_cost(d, board)          # the sample time fits the target: before the build
    img = build_firmware(d, out, hal=args.hal, board=board, key="-o", options=options,
                         baud=args.baud, semihosting=args.semihosting, cost=cost)
    _warn(img.warnings)                  # what does not hold on the fallback clock
    cost = record_cost(d, cost or target_cost(d), img)
    rec = read_build_record(img.build_dir)
    if args.json:
        j = json.loads(firmware_json(img, board, cost))
        j.update({k: rec.get(k) for k in ("semihosting", "options", "uart", "fallback")})
        print(json.dumps(j, indent=2))
    else:
        print(firmware_text(img, board, cost, out) + _serial_line(rec))
    return 0


def _serial_line(rec: dict) -> str:
    """The build's serial port, baud and build options (the record's), for the text of
    ``tpgen firmware`` and ``tpgen flash``: the port a HIL session opens."""
    u = rec.get("uart") or {}
    opts = ", ".join(f"{k}={json.dumps(v)}" for k, v in (rec.get("options") or {}).items())
    return (f"  serial {u.get('name')} ({u.get('pins')}) at {u.get('baud')} Bd"
            + (f"; options {opts}" if opts else "")
            + ("; semihosting (a debugger or qemu must serve it)"
               if rec.get("semihosting") else ""))


def _cmd_flash(args) -> int:
    from .report.summary import flash_text
    from .target.boards import DEFAULT_BOARD, load_board
    from .target.flash import flash
    from .target.pil_loop import default_build_dir
    build = args.build
    if build is None:                     # where `tpgen firmware [--board B]` builds
        board = load_board(args.board or DEFAULT_BOARD)
        try:
            d = _default_module_dir()
        except InputError:                # one line of its own, not DIR's inside it
            found = _dsp_modules()
            raise InputError("BUILD", "not given, and " + (
                f"build/ holds {len(found)} dsp modules ({', '.join(found)}), so there is "
                "no default" if found else "build/ holds no dsp module whose firmware to "
                "flash") + ": name the build folder (`tpgen firmware` prints it)") from None
        m = _dsp_module(d)                # a bad module: its own one line
        build = default_build_dir(m.dir, m.name, board)
    r = flash(build, board=args.board, probe=args.probe, verify=args.verify,
              dry_run=args.dry_run, semihosting_debugger=args.semihosting_debugger)
    print(flash_text(r, args.dry_run), end="")
    if not args.dry_run:                  # a dry run prints the command alone
        print(_serial_line(r.image.record).strip())
    return 0


def _cmd_plot(args) -> int:
    from .report.plots import require_matplotlib
    from .report.report import write_plots
    from .report.summary import plots_text
    require_matplotlib("plot")             # before any work: exit 2, one line
    print(plots_text(write_plots(_config(args), args.output, module_dir=args.module)),
          end="")
    return 0


def _cmd_report(args) -> int:
    from .report.plots import require_matplotlib
    from .report.report import write_report
    from .report.summary import report_text
    from .util import check_output
    require_matplotlib("report")
    if args.output:                        # a folder, a read-only file: before the work
        check_output(args.output, key="-o")
    path, ctx = write_report(_config(args), args.output, module_dir=args.module,
                             source=args.config or "dc-servo")
    print(report_text(path, ctx), end="")
    return 0


_COMMANDS = {"design": _cmd_design, "simulate": _cmd_simulate, "identify": _cmd_identify,
             "emit": _cmd_emit, "sil": _cmd_sil, "firmware": _cmd_firmware, "pil": _cmd_pil,
             "vboard": _cmd_vboard, "bench": _cmd_bench,
             "hil": _cmd_hil, "flash": _cmd_flash, "plot": _cmd_plot, "report": _cmd_report}


if __name__ == "__main__":
    sys.exit(main())
