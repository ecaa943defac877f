"""Target stage: build the Cortex-M4 firmware image around a generated controller.

The generated controller module (``DIR/<name>.c``, ``DIR/<name>.h``,
``DIR/manifest.json``) is compiled together with the firmware sources of the
repository's ``firmware/`` directory (startup code, vector table, linker
script, control loop and a HAL) for the ARM MPS2 board with the AN386 image
(Cortex-M4, ``qemu-system-arm -M mps2-an386``), with ``arm-none-eabi-gcc``
and ``make``.  The result is an ``.elf``, ``.bin``, ``.hex`` and ``.map``.

Floating point is not allowed on the target: the image is built with the
soft-float ABI, so any float or double operation links a helper of the
run-time library (``__aeabi_fadd``, ``__aeabi_d2iz``, ...), and
:func:`check_no_float` finds those helpers (and libm functions) in the ELF.
:func:`build_firmware` refuses an image that contains any.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import shutil
import subprocess
from dataclasses import asdict, dataclass, field, replace
from functools import lru_cache
from pathlib import Path
from typing import Any, Iterable, Mapping


from ..errors import (ConfigError, FirmwareBuildError, FloatLinkedError, InputError,
                      OutputError, TargetToolError)
from ..codegen.manifest import Module, ModuleError
from ..codegen.render import c_ulong, jinja_env
from ..codegen.misra_record import markers
from ..cbuild import run_tool
from ..util import folder_lock, output_folder, write_output
from .baud import check_baud, serial_timing
from .boards import DEFAULT_BOARD, Board, firmware_source_dir, load_board
from .build_options import option_defines, resolve_options
from .codec import PIL_MAX_PAYLOAD as _PIL_MAX_PAYLOAD
from .drive import drive_options, drive_plan, module_drive_config, write_drive_header
from .links import DEFAULT_BAUD

__all__ = [
    "TARGET_CPU_FLAGS",
    "TARGET_OPT",
    "TARGET_CFLAGS",
    "HALS",
    "TargetToolError",
    "FirmwareBuildError",
    "FloatLinkedError",
    "FirmwareImage",
    "firmware_source_dir",
    "missing_tools",
    "require_tools",
    "render_glue_header",
    "build_firmware",
    "check_no_float",
    "image_size",
    "elf_symbols",
    "first_error_line",
    "require_arm_build_tools",
    "BOARD_SYSCLK_HZ",
    "SYST_MAX_RELOAD",
    "TICK_BUDGET",
    "LOOP_OVERHEAD_CYCLES",
    "OBSERVE_GLUE_CYCLES",
    "OBSERVE_GLUE_FLASH_ACCESSES",
    "OBSERVER_TICK_STEPS",
    "systick_ticks",
    "step_cycles_on",
    "tick_cycles_on",
    "check_timing",
    "fallback_timing",
    "describe_fallback",
    "check_firmware_module",
    "read_build_record",
    "BUILD_RECORD",
    "SensorScaling",
    "sensor_scaling",
    "start_estimate",
]

#: CPU flags of every target compilation (firmware and instruction counting).
#: Must match ``CPU_FLAGS`` in ``firmware/Makefile``.
TARGET_CPU_FLAGS: tuple[str, ...] = ("-mcpu=cortex-m4", "-mthumb", "-mfloat-abi=soft")
#: Optimisation level of every target compilation; ``OPT`` in the Makefile.
TARGET_OPT: str = "-O2"
#: Full code-generation flags used for the controller module on the target.
TARGET_CFLAGS: tuple[str, ...] = (
    *TARGET_CPU_FLAGS,
    TARGET_OPT,
    "-std=c99",
    "-ffunction-sections",
    "-fdata-sections",
)
#: Available HAL implementations (``firmware/hal_<file>.c``).
HALS: dict[str, str] = {"pil": "hal_pil_uart.c", "skeleton": "hal_skeleton.c",
                        "drive": "hal_drive.c"}

ARM_PREFIX = "arm-none-eabi-"

# Symbols of the soft-float run-time (ARM EABI names and libgcc's generic
# names) and of libm.  Keep in sync with FLOAT_SYMS in firmware/Makefile.
_FLOAT_SYM = re.compile(
    r"^(?:"
    r"__aeabi_c?[fd][a-z0-9]+"          # __aeabi_fadd, __aeabi_dmul, __aeabi_cfcmple, ...
    r"|__aeabi_u?[il]2[fd]"             # __aeabi_i2f, __aeabi_ul2d, ...
    r"|__aeabi_[fd]2[a-z0-9]+"          # __aeabi_f2iz, __aeabi_d2f, ...
    r"|__[a-z]+[sd]f[0-9]"              # __addsf3, __floatsidf, __fixdfsi, __extendsfdf2
    r"|(?:sin|cos|tan|asin|acos|atan|atan2|sinh|cosh|tanh|exp|exp2|expm1|log|log2|log10"
    r"|log1p|pow|sqrt|cbrt|hypot|floor|ceil|fabs|fmod|round|lround|trunc|rint|ldexp|frexp"
    r"|modf|fmin|fmax|copysign)[fl]?"
    r")$"
)


@dataclass(frozen=True)
class FirmwareImage:
    """A built firmware image and its footprint.

    Attributes
    ----------
    name : str
        Controller module name.
    nx : int
        Number of state inputs of the module.
    hal : str
        HAL the image was built with (``"pil"`` or ``"skeleton"``).
    elf, bin, hex, map : Path
        The build outputs.
    flash_bytes : int
        Code + constants + initialised data image (``text + data`` of
        ``arm-none-eabi-size``).
    ram_bytes : int
        ``data + bss``, including the reserved main stack ``stack_bytes``.
    stack_bytes : int
        Size of the main stack reserved by the linker script.
    sample_time_s : float
        Controller sample time from the manifest.
    build_dir : Path
        Directory holding the outputs and object files.
    module_dir : Path
        Directory of the controller module.
    float_symbols : tuple of str
        Floating-point helpers linked (only with ``allow_float``).
    nr : int
        Number of reference words the step takes after the state (``<NAME>_NR``:
        1 with integral action, 0 for a regulation module); a PIL STEP frame carries
        ``nx + nr`` words.
    board : str
        The board it was built for (``firmware/boards/<board>/``).
    semihosting : bool
        Whether the image reports its exit through semihosting (only on a board
        whose description allows it: a bare board would fault on it).
    ny : int
        Sensor words a PIL STEP frame carries instead of the state (a module with a
        TP observer: its encoder count and ADC code; 0: full state).
    options : dict
        The board's build options as used, defaults included
        (:func:`tpgen.target.build_options.resolve_options`).
    baud : int
        The serial port's baud rate (``PIL_BAUD``).
    fallback_tick_ok : bool
        The glue's ``CTRL_FALLBACK_TICK_OK``: the controller may run on the board's
        fallback clock (:func:`fallback_timing`; True for a board without one).
    warnings : tuple of str
        What the build found worth a warning line: the tick or the baud rate that
        does not hold on the fallback clock.
    """

    name: str
    nx: int
    hal: str
    elf: Path
    bin: Path
    hex: Path
    map: Path
    flash_bytes: int
    ram_bytes: int
    stack_bytes: int
    sample_time_s: float
    build_dir: Path
    module_dir: Path
    float_symbols: tuple[str, ...] = field(default=())
    nr: int = 0
    board: str = DEFAULT_BOARD
    semihosting: bool = True
    ny: int = 0
    options: dict = field(default_factory=dict)
    baud: int = DEFAULT_BAUD
    fallback_tick_ok: bool = True
    warnings: tuple[str, ...] = field(default=())

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly view (paths as strings)."""
        d = asdict(self)
        return {k: (str(v) if isinstance(v, Path) else v) for k, v in d.items()}


# --------------------------------------------------------------------------
# timing feasibility
# --------------------------------------------------------------------------

#: Core and SysTick clock of the MPS2-AN386 image (``BOARD_SYSCLK_HZ`` in
#: ``firmware/board.h``; SysTick runs on the processor clock).
BOARD_SYSCLK_HZ: int = 25_000_000
#: Largest SysTick reload value (24 bits, ``SYST_MAX_RELOAD`` in ``firmware/board.h``).
SYST_MAX_RELOAD: int = 0x00FFFFFF
#: Fraction of a tick the control tick may take (the step's worst-case cycles and the
#: loop overhead). The step's instruction timings and the board's flash wait states are
#: in the bound (:mod:`tpgen.target.cycles`); the rest of the tick is the margin for
#: what it leaves out: interrupts of lower priority delayed, the real HAL's drivers, and
#: the ART-off/on difference of the loop overhead (counted at one access per cycle, not
#: bounded with the wait states as the step is).
TICK_BUDGET: float = 0.5
#: Core cycles of one control tick besides the step: SysTick exception entry and exit
#: (12 + 10 cycles), the handler's cycle bookkeeping, ``hal_read_state``,
#: ``hal_read_reference`` (integral action) and ``hal_write_command`` (the skeleton
#: HAL's) and ``control_tick`` itself. An estimate, not a bound (no wait states).
LOOP_OVERHEAD_CYCLES: int = 100
#: Cycles (zero wait states) a tick of a module with a TP observer spends in
#: ``observer_tick`` of ``firmware/main.c`` besides ``<name>_observe``, its steps and the
#: HAL's sensor read and command write (those are in the loop overhead): the calls, the
#: PIL HAL's ``hal_write_estimate``, the command kept for the next sample, and on the
#: first tick of a session ``observer_prime``'s conversion of the sensor words
#: (``sensor_word``). A bound of every path of the built image's code by
#: :mod:`tpgen.target.cycles` (190 cycles and 169 flash accesses on the walk-through
#: motor's first tick), rounded up; ``tests/test_observer_cost.py`` checks it.
OBSERVE_GLUE_CYCLES: int = 200
#: Flash accesses of that glue (each pays the board's wait states).
OBSERVE_GLUE_FLASH_ACCESSES: int = 180
#: Steps a tick of a module with a TP observer may run: the first tick of a session
#: primes the estimate and runs ``<name>_step`` for u_0 (``observer_prime``), then, as
#: every tick, for the next sample's command.
OBSERVER_TICK_STEPS: int = 2
#: What the cycle bound is on when ``check_timing`` has no board: the MPS2-AN386
#: (``DEFAULT_BOARD``), whose code runs from zero-wait-state SSRAM.
_DEFAULT_WAIT_STATES: int = 0


def _round_sig(v: float, to, digits: int) -> float:
    """``v`` rounded to ``digits`` significant digits by ``to`` (math.floor or ceil):
    a bound that still holds once printed."""
    e = math.floor(math.log10(v)) - digits + 1
    return float(to(v / 10.0 ** e) * 10.0 ** e)


def systick_ticks(sample_time_s: float, clock_hz: int = BOARD_SYSCLK_HZ) -> int:
    """Core cycles per sample: ``SYSTICK_TICKS_AT(clock_hz)`` of ``firmware/main.c``
    (the sample period rounded to whole ns, times the clock, rounded half up), in exact
    integers. ``clock_hz`` defaults to the MPS2-AN386's 25 MHz."""
    period_ns = int(round(float(sample_time_s) * 1e9))
    return (int(clock_hz) * period_ns + 500_000_000) // 1_000_000_000


def _count(record: Mapping[str, Any], key: str) -> int:
    v = record.get(key)
    if isinstance(v, bool) or not isinstance(v, int) or v < 0:
        raise ValueError(f"cycles_per_step[{key!r}] must be a count (an int >= 0), "
                         f"not {v!r}")
    return v


def step_cycles_on(cycles_per_step: Mapping[str, Any], board: Board | None = None
                   ) -> tuple[int, int]:
    """The step's worst-case cycles on ``board`` and the flash wait states they include.

    Parameters
    ----------
    cycles_per_step : mapping
        The manifest's ``cortex_m4.cycles_per_step``
        (:func:`tpgen.target.cycles.cycles_record`).
    board : Board or None
        The board built for; None: the MPS2-AN386 (0 wait states).

    Returns
    -------
    (cycles, wait_states) : tuple of int
        ``by_board[board.name].cycles`` when the record has the board at its current
        ``flash_wait_states``; otherwise (a board added after the count, or its wait
        states changed since) ``max + W * flash_accesses``, an upper bound of the same
        figure (the worst input's core cycles and the most flash accesses of any input,
        not necessarily the same input's).

    Raises
    ------
    ValueError
        ``cycles_per_step`` is not such a record.

    Notes
    -----
    ``cycles(W) = core + W * flash_accesses`` (:meth:`tpgen.target.cycles.StepCycles.at`).
    """
    if not isinstance(cycles_per_step, Mapping):
        raise ValueError(f"cycles_per_step must be the manifest's cortex_m4.cycles_per_step "
                         f"record, not {cycles_per_step!r}")
    name = DEFAULT_BOARD if board is None else board.name
    w = _DEFAULT_WAIT_STATES if board is None else int(board.flash_wait_states)
    by_board = cycles_per_step.get("by_board")
    entry = by_board.get(name) if isinstance(by_board, Mapping) else None
    if isinstance(entry, Mapping) and entry.get("wait_states") == w:
        return _count(entry, "cycles"), w
    return _count(cycles_per_step, "max") + w * _count(cycles_per_step, "flash_accesses"), w


def tick_cycles_on(cycles_per_step: Mapping[str, Any],
                   observe_cycles: Mapping[str, Any] | None = None,
                   board: Board | None = None) -> dict[str, Any]:
    """The counted part of a control tick on ``board``: the step's worst-case cycles,
    and for a module with a TP observer those of ``<name>_observe``, its glue and a
    second step (the first tick of a session runs two, :data:`OBSERVER_TICK_STEPS`).

    Parameters
    ----------
    cycles_per_step : mapping
        The manifest's ``cortex_m4.cycles_per_step``.
    observe_cycles : mapping or None
        The manifest's ``cortex_m4.observe.cycles_per_call`` (the same kind of record,
        :func:`tpgen.target.target_cost.observe_cost`); None: a full-state module.
    board : Board or None
        As for :func:`step_cycles_on`.

    Returns
    -------
    dict
        ``step``, ``steps`` (1, or :data:`OBSERVER_TICK_STEPS` with an observer),
        ``observe`` (None without an observer), ``glue`` (with an observer
        :data:`OBSERVE_GLUE_CYCLES` + W × :data:`OBSERVE_GLUE_FLASH_ACCESSES`, else 0),
        ``cycles`` and ``wait_states``.

    Notes
    -----
    ``cycles = steps * step(W) + observe(W) + glue(W)``: each bound is a worst case over
    its own inputs (or paths), so the sum bounds the tick's calls whatever their
    inputs.
    """
    step, w = step_cycles_on(cycles_per_step, board)
    if observe_cycles is None:
        return {"step": step, "steps": 1, "observe": None, "glue": 0, "cycles": step,
                "wait_states": w}
    obs = step_cycles_on(observe_cycles, board)[0]
    glue = OBSERVE_GLUE_CYCLES + w * OBSERVE_GLUE_FLASH_ACCESSES
    return {"step": step, "steps": OBSERVER_TICK_STEPS, "observe": obs, "glue": glue,
            "cycles": OBSERVER_TICK_STEPS * step + obs + glue, "wait_states": w}


def _tick_needs(tick: dict[str, Any] | None) -> str:
    """What a tick needs, in words, for the refusal of :func:`check_timing`."""
    if tick is None:
        return (f"the loop overhead alone (SysTick entry/exit, HAL read/write) is "
                f"{LOOP_OVERHEAD_CYCLES} cycles, before the step")
    needed = tick["cycles"] + LOOP_OVERHEAD_CYCLES
    w = tick["wait_states"]
    if tick["observe"] is None:
        return (f"the step needs {tick['step']} cycles (worst case, {w} wait states) + "
                f"{LOOP_OVERHEAD_CYCLES} cycles of loop overhead = {needed} cycles")
    return (f"the step needs {tick['step']} cycles ({tick['steps']} steps on the first "
            f"tick of a session) and the observer {tick['observe']} (worst case, {w} wait "
            f"states) + {tick['glue']} cycles of its glue + {LOOP_OVERHEAD_CYCLES} cycles "
            f"of loop overhead = {needed} cycles")


def _check_reload(ts: float, clocks: list[int], clock: int, key: str) -> None:
    """ConfigError naming ``key`` when the sample time is under 2 cycles of a fallback
    clock (one of ``clocks`` other than ``clock``) or its SysTick reload does not fit
    24 bits at one of ``clocks``."""
    for hz in clocks:                    # the fastest clock has the largest reload
        n = systick_ticks(ts, hz)
        if n < 2 and hz != clock:
            raise ConfigError(key, f"{ts:g} s is {n} cycles of the {hz / 1e6:g} MHz "
                              f"fallback clock: the SysTick period needs at least 2")
        if n - 1 > SYST_MAX_RELOAD:
            longest = _round_sig((SYST_MAX_RELOAD + 1) / hz, math.floor, 6)
            raise ConfigError(key, f"{ts:g} s is {n} cycles of the {hz / 1e6:g} MHz "
                              f"SysTick clock: its reload {n - 1} does not fit 24 bits "
                              f"(at most {SYST_MAX_RELOAD}); the longest sample time is "
                              f"{longest:g} s")


def check_timing(sample_time_s: float, cycles_per_step: Mapping[str, Any] | None = None, *,
                 key: str = "control.sample_time", cost: bool = True,
                 board: Board | None = None,
                 observe_cycles: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Refuse a sample time the target cannot keep, before anything is built.

    Two checks, both with the firmware's own numbers (``firmware/main.c``, the board's
    ``board.h``; ``board`` None: the MPS2-AN386 at 25 MHz, 0 wait states):

    * the SysTick reload ``ticks - 1`` (``ticks`` = :func:`systick_ticks` at the
      board's clock, and at its fallback clock where it has one) fits 24 bits and
      ``ticks >= 2``;
    * the control tick fits its budget at the board's clock: ``tick +
      LOOP_OVERHEAD_CYCLES <= TICK_BUDGET * ticks``, where ``tick`` is the step's
      worst-case cycles on the board, its flash wait states included; for a module
      with a TP observer :data:`OBSERVER_TICK_STEPS` steps, ``<name>_observe``'s and
      the glue's (:data:`OBSERVE_GLUE_CYCLES` + W × :data:`OBSERVE_GLUE_FLASH_ACCESSES`)
      (:func:`tick_cycles_on` of ``cycles_per_step`` and ``observe_cycles``, the
      manifest's ``cortex_m4.cycles_per_step`` and ``cortex_m4.observe.cycles_per_call``).
      ``cycles_per_step`` None (at emit time, before any count, or a hand-written
      module that cannot be counted) checks the loop overhead alone, a lower bound of
      the tick's cost. ``cost=False``: the reload only (a caller about to count).

    The instruction timings and the wait states are in the bound, so the other
    ``1 - TICK_BUDGET`` of the tick is the margin for interrupts of lower priority
    delayed, the real HAL's drivers, and the ART-off/on difference of the loop
    overhead (an estimate, not bounded with the wait states).

    Returns
    -------
    dict
        ``clock_hz, cycles_per_tick, reload, budget_cycles, needed_cycles,
        step_cycles, wait_states`` (the last two ``None`` when not counted), and with
        ``observe_cycles`` given ``observe_cycles`` (``<name>_observe``'s cycles on the
        board, in ``needed_cycles`` with the glue).

    Raises
    ------
    ConfigError
        Naming ``key``, with the numbers: the reload that does not fit 24 bits, or the
        cycles per tick available against those needed and the shortest sample time
        that would fit.
    ValueError
        ``cycles_per_step`` or ``observe_cycles`` is not a cycle record.
    """
    ts = float(sample_time_s)
    clock = BOARD_SYSCLK_HZ if board is None else board.clock_hz
    clocks = [clock] if board is None or board.fallback_clock_hz is None else \
        sorted({clock, board.fallback_clock_hz}, reverse=True)
    _check_reload(ts, clocks, clock, key)
    ticks = systick_ticks(ts, clock)
    budget = TICK_BUDGET * ticks
    counted = cost and cycles_per_step is not None
    tick = tick_cycles_on(cycles_per_step, observe_cycles, board) if counted else None
    needed = (tick["cycles"] if counted else 0) + LOOP_OVERHEAD_CYCLES
    if ticks < 2 or (cost and needed > budget):
        shortest = _round_sig(needed / TICK_BUDGET / clock, math.ceil, 3)
        raise ConfigError(key, f"{ts:g} s is {ticks} cycles per tick at {clock / 1e6:g} "
                          f"MHz: {_tick_needs(tick)}, "
                          f"more than the {TICK_BUDGET:.0%} of the tick it may use "
                          f"({budget:g} cycles; the rest is the margin for lower-priority "
                          f"interrupts, the real HAL's drivers and the ART off/on "
                          f"difference); sample time >= {shortest:g} s on the "
                          f"{DEFAULT_BOARD if board is None else board.name}")
    out = {"clock_hz": clock, "cycles_per_tick": ticks, "reload": ticks - 1,
           "budget_cycles": budget, "needed_cycles": needed,
           "step_cycles": tick["step"] if counted else None,
           "wait_states": tick["wait_states"] if counted else None}
    if observe_cycles is not None:
        out["observe_cycles"] = tick["observe"] if counted else None
    return out


def fallback_timing(sample_time_s: float, cycles_per_step: Mapping[str, Any] | None = None,
                    *, board: Board | None,
                    observe_cycles: Mapping[str, Any] | None = None) -> dict[str, Any] | None:
    """The control tick's budget at the board's fallback clock: does it fit there?

    A board with a fallback clock (the STM32F4's 16 MHz HSI, when the crystal or the
    PLL does not come up) runs the same image slower. :func:`check_timing` refuses a
    sample time whose tick does not fit at the board's clock; at the fallback clock it
    is not refused but decided here, with the same rule: ``tick + LOOP_OVERHEAD_CYCLES
    <= TICK_BUDGET * ticks_fallback`` (``ticks_fallback`` = :func:`systick_ticks` at
    ``board.fallback_clock_hz``). The tick's cycles are those at the board's flash wait
    states: board.c sets them before it starts the PLL and leaves them when the PLL or
    the switch fails, so they bound every fallback path (fewer wait states only take
    fewer cycles). Without a count (``cycles_per_step`` None) the loop overhead alone
    is checked, as :func:`check_timing` does at emit time: a lower bound, and the
    result says ``counted: false``.

    The rule of what follows (``firmware/main.c``, the glue's
    ``CTRL_FALLBACK_TICK_OK``): a tick that does not fit at the fallback is built, but
    the SysTick-clocked firmware does not run the controller there: it stays in the
    safe state, does not start the tick and reports ``FW_EXIT_FALLBACK_CLOCK``. A
    host-clocked (PIL/HIL) image is not affected: the host, not SysTick, is its clock.

    Returns
    -------
    dict or None
        ``clock_hz, cycles_per_tick, budget_cycles, needed_cycles, wait_states,
        counted, tick_ok`` and, when ``tick_ok`` is false, ``shortest_sample_time_s``
        (the shortest that would fit there); None for a board without a fallback clock
        (the MPS2-AN386, or ``board`` None).

    Examples
    --------
    The issue's case: 7 us on the STM32F4 is 112 cycles at 16 MHz against the preset's
    421 + 100 (5 wait states): built, not run on the fallback.

    >>> from tpgen.target.boards import load_board
    >>> from tpgen.target.cycles import cycles_record
    >>> st = load_board("stm32f4")
    >>> rec = cycles_record([66], [71], [st])
    >>> t = fallback_timing(7e-6, rec, board=st)
    >>> t["cycles_per_tick"], t["needed_cycles"], t["tick_ok"], t["shortest_sample_time_s"]
    (112, 521, False, 6.52e-05)
    """
    if board is None or board.fallback_clock_hz is None or \
            board.fallback_clock_hz == board.clock_hz:
        return None
    ts, hz = float(sample_time_s), int(board.fallback_clock_hz)
    ticks = systick_ticks(ts, hz)
    counted = cycles_per_step is not None
    tick = tick_cycles_on(cycles_per_step, observe_cycles, board) if counted else None
    needed = (tick["cycles"] if counted else 0) + LOOP_OVERHEAD_CYCLES
    budget = TICK_BUDGET * ticks
    out = {"clock_hz": hz, "cycles_per_tick": ticks, "budget_cycles": budget,
           "needed_cycles": needed,
           "wait_states": tick["wait_states"] if counted else None,
           "counted": counted, "tick_ok": needed <= budget}
    if not out["tick_ok"]:
        out["shortest_sample_time_s"] = _round_sig(needed / TICK_BUDGET / hz, math.ceil, 3)
    return out


def describe_fallback(t: Mapping[str, Any], board: Board) -> str:
    """The warning line of a tick that does not fit at the fallback clock."""
    return (f"control.sample_time: the tick needs {t['needed_cycles']} cycles, more than "
            f"the {TICK_BUDGET:.0%} of the {t['cycles_per_tick']} cycles per tick at the "
            f"{t['clock_hz'] / 1e6:g} MHz fallback clock ({t['budget_cycles']:g}); at "
            f"{board.clock_hz / 1e6:g} MHz it fits. The image runs the controller only "
            f"at {board.clock_hz / 1e6:g} MHz: on the fallback it stays in the safe state "
            f"and reports FW_EXIT_FALLBACK_CLOCK (sample time >= "
            f"{t['shortest_sample_time_s']:g} s would run there too)")


# --------------------------------------------------------------------------
# module manifest
# --------------------------------------------------------------------------

# --------------------------------------------------------------------------
# tools and sources
# --------------------------------------------------------------------------

_TOOL_HINTS = {
    "make": "install GNU make (Debian: apt-get install make)",
    "qemu-system-arm": "install qemu (Debian: apt-get install qemu-system-arm)",
    "openocd": "install OpenOCD (Debian: apt-get install openocd)",
}
_ARM_HINT = "install the Arm GNU toolchain (Debian: apt-get install gcc-arm-none-eabi libnewlib-arm-none-eabi)"


def missing_tools(*tools: str) -> list[str]:
    """Names among ``tools`` that are not found on ``PATH``.

    Parameters
    ----------
    *tools : str
        Executable names, e.g. ``"arm-none-eabi-gcc"``, ``"qemu-system-arm"``.

    Returns
    -------
    list of str
        The missing ones, in the order given (empty when all are present).
    """
    return [t for t in tools if shutil.which(t) is None]


def require_tools(*tools: str) -> None:
    """Raise :class:`TargetToolError` naming the first missing tool.

    Parameters
    ----------
    *tools : str
        Executable names.

    Raises
    ------
    TargetToolError
        One-line message: the tool and how to install it.
    """
    for t in missing_tools(*tools):
        hint = _TOOL_HINTS.get(t, _ARM_HINT if t.startswith(ARM_PREFIX) else "install it")
        raise TargetToolError(f"{t} not found on PATH: {hint}")


@lru_cache(maxsize=None)
def _newlib_present(gcc: str) -> bool:
    try:
        out = subprocess.run([gcc, *TARGET_CPU_FLAGS, "-print-file-name=libc_nano.a"],
                             capture_output=True, text=True, timeout=30).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return False
    return os.path.isabs(out) and os.path.isfile(out)


def require_arm_build_tools() -> None:
    require_tools("make", f"{ARM_PREFIX}gcc", f"{ARM_PREFIX}objcopy", f"{ARM_PREFIX}size",
                  f"{ARM_PREFIX}nm")
    gcc = shutil.which(f"{ARM_PREFIX}gcc") or f"{ARM_PREFIX}gcc"
    if not _newlib_present(gcc):
        raise TargetToolError(
            "libnewlib-arm-none-eabi not found (no libc_nano.a for cortex-m4): "
            "apt-get install libnewlib-arm-none-eabi")


def _c_int(v: int) -> str:
    return "-2147483647 - 1" if v == -(2**31) else str(v)


def render_glue_header(spec: Module, board: Board | None = None, *,
                       fallback_tick_ok: bool = True) -> str:
    """Render ``tpgen_glue.h`` (``templates/firmware_glue.h.j2``) for a module.

    All numbers are decided here; the template only places them.

    Parameters
    ----------
    spec : Module
        The module (:meth:`tpgen.codegen.manifest.Module.from_dir`).
    board : Board, optional
        The board of the build: the header then names it (``CTRL_BOARD_STR``).
    fallback_tick_ok : bool
        ``CTRL_FALLBACK_TICK_OK``: whether the SysTick-clocked firmware may run the
        controller on the board's fallback clock (:func:`fallback_timing`;
        :func:`build_firmware` decides it).

    Returns
    -------
    str
        The header text.
    """
    env = jinja_env()
    u_lo, u_hi = spec.output.q_range()
    refs = spec.references
    ctx = {
        "manifest_path": f"{spec.name}/manifest.json",
        "name": spec.name,
        "name_upper": spec.name.upper(),
        "nx": spec.nx,
        "sample_time_s": repr(spec.sample_time_s),
        "sample_period_ns": c_ulong(spec.sample_period_ns, "sample_period_ns"),
        "inputs": [{"name": s.name, "unit": s.unit, "frac_bits": s.frac_bits,
                    "min": s.min, "max": s.max} for s in spec.inputs],
        "x_frac_bits": [s.frac_bits for s in spec.inputs],
        "output": {"name": spec.output.name, "unit": spec.output.unit,
                   "frac_bits": spec.output.frac_bits},
        "u_min_q": _c_int(u_lo),
        "u_max_q": _c_int(u_hi),
        "nr": len(refs),
        "references": [{"name": s.name, "unit": s.unit, "frac_bits": s.frac_bits,
                        "min": s.min, "max": s.max} for s in refs],
        "r_frac_bits": [s.frac_bits for s in refs],
        "board": None if board is None else board.name,
        "board_title": None if board is None else board.title,
        "misra": markers(),
        "observer": _observer_context(spec),
        "fallback_tick_ok": int(bool(fallback_tick_ok)),
        **_model_hash_context(spec),
    }
    return env.get_template("firmware_glue.h.j2").render(**ctx)


def _observer_context(spec: Module) -> dict[str, Any] | None:
    """The glue's observer: NY, what each sensor word is, and the scaling of the first
    estimate (:func:`sensor_scaling`); None without an observer."""
    if not spec.has_observer:
        return None
    op = spec.observer
    sc = sensor_scaling(spec)
    return {"ny": op.ny,
            "what": ["encoder count" if op.inputs[op.nx + 1 + j].kind == "encoder"
                     else "ADC code" for j in range(op.ny)],
            "state": [s.state for s in sc], "raw_min": [_c_int(s.raw_min) for s in sc],
            "raw_max": [_c_int(s.raw_max) for s in sc], "offset": [s.offset for s in sc],
            "scale": [f"INT64_C({s.scale})" for s in sc], "shift": [s.shift for s in sc]}


#: Bytes of the model's SHA-256 a HELLO carries (``PIL_MODEL_HASH_BYTES``).
MODEL_HASH_BYTES = 8


def _model_hash_context(spec: Module) -> dict[str, Any]:
    """The glue's model hash: the first :data:`MODEL_HASH_BYTES` bytes of the manifest's
    ``model_sha256`` as C byte constants (zeros for a module that records none)."""
    sha = spec.model_sha256
    ok = isinstance(sha, str) and len(sha) >= 2 * MODEL_HASH_BYTES
    try:
        raw = bytes.fromhex(sha[:2 * MODEL_HASH_BYTES]) if ok else bytes(MODEL_HASH_BYTES)
    except ValueError:
        ok, raw = False, bytes(MODEL_HASH_BYTES)
    return {"model_sha256_prefix": [f"0x{b:02x}u" for b in raw],
            "model_sha256_note": (f"manifest model_sha256 {sha[:2 * MODEL_HASH_BYTES]}..."
                                  if ok else "the manifest records no model_sha256: zeros")}


# --------------------------------------------------------------------------
# build
# --------------------------------------------------------------------------

def first_error_line(log: str) -> str:
    lines = log.splitlines()
    for pat in (r"\berror:", r"\*\*\*", r"\berror\b", r"undefined reference"):
        for ln in lines:
            if re.search(pat, ln, re.IGNORECASE):
                return ln.strip()
    return lines[-1].strip() if lines else "(no output)"


def image_size(elf: str | os.PathLike) -> dict[str, int]:
    """Berkeley sizes of an ELF (``arm-none-eabi-size -B``).

    Parameters
    ----------
    elf : path-like
        Linked image.

    Returns
    -------
    dict
        ``text``, ``data``, ``bss``, ``flash`` (text + data) and
        ``ram`` (data + bss).
    """
    require_tools(f"{ARM_PREFIX}size")
    out = subprocess.run([f"{ARM_PREFIX}size", "-B", "-d", str(elf)], capture_output=True,
                         text=True, check=True).stdout.splitlines()
    text, data, bss = (int(v) for v in out[1].split()[:3])
    return {"text": text, "data": data, "bss": bss, "flash": text + data, "ram": data + bss}


def elf_symbols(elf: str | os.PathLike) -> dict[str, int]:
    """Every symbol of an image with its address (``arm-none-eabi-nm``): one run."""
    out = subprocess.run([f"{ARM_PREFIX}nm", str(elf)], capture_output=True, text=True,
                         check=True).stdout
    return {p[2]: int(p[0], 16) for p in (ln.split() for ln in out.splitlines())
            if len(p) == 3}


def build_firmware(module_dir: str | os.PathLike, build_dir: str | os.PathLike, *,
                   hal: str = "pil", tick_limit: int | None = None,
                   semihosting: bool | None = None, allow_float: bool = False,
                   extra_cflags: Iterable[str] = (), jobs: int | None = None,
                   key: str = "build_dir", elf_copy: str | os.PathLike | None = None,
                   board: str | Board = DEFAULT_BOARD,
                   board_defs: Iterable[str] = (),
                   options: Mapping[str, Any] | None = None, baud: int = DEFAULT_BAUD,
                   cost: Mapping[str, Any] | None = None) -> FirmwareImage:
    """Build the firmware image for a generated controller module.

    Parameters
    ----------
    module_dir, build_dir : path-like
        The module (``<name>.c``, ``<name>.h``, ``manifest.json``); the output folder,
        created and locked (:func:`tpgen.util.folder_lock`), which receives
        ``tpgen_glue.h``, the objects, ``<name>_fw.{elf,bin,hex,map}`` and the build's
        record ``firmware.json`` (:func:`read_build_record`).
    hal : {"pil", "skeleton", "drive"}
        ``"pil"``: processor-in-the-loop over the UART, host-clocked
        (:class:`tpgen.target.session.PilSession`); ``"skeleton"``: the SysTick loop
        with the driver skeleton; ``"drive"``: the STM32F4 drive HAL, its
        ``tpgen_drive.h`` from :func:`tpgen.target.drive.drive_plan` (the module's
        ``drive`` table, the board's pins; its USART the pin table's).
    tick_limit, semihosting, allow_float
        A skeleton self-test's SysTick periods before it exits (status 0); the exit
        reported through semihosting (default: ``"pil"`` or a ``tick_limit`` where the
        board allows it); floating point allowed to link (tests).
    jobs, key, elf_copy, board
        ``make -j``; what an OutputError about ``build_dir`` names; a path the ELF is
        copied to under the lock (a PIL session's); the board (default the MPS2-AN386).
    extra_cflags, board_defs : iterable of str
        More compiler flags, and more ``-D`` options of make's ``BOARD_DEFS``; a build
        option's macro is refused there (pass ``options``, which the record keeps).
    options : mapping, optional
        The board's build options (:attr:`Board.options`), over its defaults
        (:func:`tpgen.target.build_options.resolve_options`), passed to make, recorded.
    baud : int
        The serial port's baud (``PIL_BAUD``); refused when the port cannot keep it at
        the board's clock, reported at the fallback (:mod:`tpgen.target.baud`).
    cost : mapping, optional
        The manifest's ``cortex_m4`` record: decides the tick on the fallback clock
        (:func:`fallback_timing`, ``CTRL_FALLBACK_TICK_OK``); None: the loop overhead.

    Returns
    -------
    FirmwareImage

    Raises
    ------
    TargetToolError, OutputError, FirmwareBuildError, FloatLinkedError
        No toolchain; ``build_dir`` unusable; the compiler's first error; floating
        point linked without ``allow_float``.
    InputError, ConfigError
        A build option or baud the board does not take (naming its flag); for
        ``"drive"``, a board without pins or a ``drive`` table it cannot meet.
    ValueError, FileNotFoundError
        Bad arguments or module directory.
    """
    b = board if isinstance(board, Board) else load_board(board)
    spec = _checked_module(module_dir, hal, tick_limit, b)
    drive, options = _drive(spec, b, hal, options, baud)
    clocks = _clock_plan(spec, b, hal, options, baud, cost, board_defs)
    require_arm_build_tools()
    src = firmware_source_dir()
    bdir = _prepare_build_dir(build_dir, spec, src, key)
    semihosting = _semihosting(b, hal, tick_limit, semihosting)
    cmd = _make_command(src, bdir, spec, hal=hal, tick_limit=tick_limit,
                        semihosting=semihosting, extra_cflags=extra_cflags, jobs=jobs,
                        board=b, board_defs=[*option_defines(clocks["options"]), *board_defs],
                        baud=baud, bench=drive is not None and drive.bench)
    with folder_lock(bdir, key=key):
        if drive is not None:
            write_drive_header(bdir, drive, spec, b)
        image = _link_image(cmd, bdir, spec, b, hal=hal, semihosting=semihosting,
                            allow_float=allow_float, key=key, clocks=clocks)
        if elf_copy is not None:
            _copy_elf(image.elf, elf_copy)
    return image


def _drive(spec: Module, board: Board, hal: str, options: Mapping[str, Any] | None,
           baud: int) -> tuple[Any, Mapping[str, Any] | None]:
    """(the drive plan, the build options) of a ``"drive"`` image; (None, options)
    for the others."""
    if hal != "drive":
        return None, options
    plan = drive_plan(spec, board, module_drive_config(spec), baud=baud)
    return plan, drive_options(plan, options)


#: The macros of the build options (:mod:`tpgen.target.build_options`): not taken from
#: ``board_defs``, where the record would not see them.
_OPTION_MACRO = re.compile(r"^-D\s*(STM32_USART|STM32_HSE_HZ|STM32_HSE_BYPASS|PIL_BAUD)\b")


#: The HALs whose loop the host clocks (HAL_CLOCK_HOST: a STEP frame per tick, no
#: SysTick); the others' SysTick loop is what ``CTRL_FALLBACK_TICK_OK`` stops.
HOST_CLOCKED_HALS: frozenset[str] = frozenset({"pil"})


def _clock_plan(spec: Module, board: Board, hal: str, options: Mapping[str, Any] | None,
                baud: int, cost: Mapping[str, Any] | None,
                board_defs: Iterable[str]) -> dict[str, Any]:
    """The clocks an image runs on, decided before the build: the resolved build
    options, the serial port and its baud error at each clock (refused at the board's
    clock, :func:`tpgen.target.baud.check_baud`) and the tick on the fallback clock
    (:func:`fallback_timing`), with the warning lines of what does not hold there that
    matters to the image: the tick for a SysTick-clocked one (its controller does not
    run there), the baud rate for a host-clocked one (its link)."""
    for d in board_defs:
        m = _OPTION_MACRO.match(str(d))
        if m:
            raise ValueError(f"board_defs: {m.group(1)} is a build option: pass it as "
                             "options= (or baud=), which the build record keeps")
    if isinstance(baud, bool) or not isinstance(baud, int) or baud <= 0:
        raise InputError("--baud", f"must be a positive integer, got {baud!r}")
    opts = resolve_options(board, options)
    serial = serial_timing(board, opts, baud)
    host = hal in HOST_CLOCKED_HALS
    baud_lines = check_baud(serial, board)       # refused at the board's clock
    warnings = baud_lines if host else []
    cycles = cost.get("cycles_per_step") if isinstance(cost, Mapping) else None
    obs = cost.get("observe") if isinstance(cost, Mapping) else None
    tick = fallback_timing(spec.sample_time_s, cycles, board=board,
                           observe_cycles=obs.get("cycles_per_call")
                           if isinstance(obs, Mapping) else None)
    if tick is not None:
        tick["controller_runs"] = host or bool(tick["tick_ok"])
        if not tick["controller_runs"]:
            warnings.append(describe_fallback(tick, board))
    return {"options": opts, "serial": serial, "tick": tick, "warnings": warnings}


def _link_image(cmd: list[str], bdir: Path, spec: Module, board: Board, *, hal: str,
                semihosting: bool, allow_float: bool, key: str,
                clocks: dict[str, Any]) -> FirmwareImage:
    """The build proper, in a locked build folder: the glue header, ``make``, the
    float check, the image and its fit on the board, and the build record."""
    tick_ok = clocks["tick"] is None or bool(clocks["tick"]["tick_ok"])
    _write_glue_header(bdir, spec, key, board, fallback_tick_ok=tick_ok)
    outs = _run_make(cmd, bdir / f"{spec.name}_fw")
    floats = _float_link_check(outs["elf"], allow_float)
    image = _firmware_image(spec, hal, outs, bdir, floats, board, semihosting)
    image = replace(image, options=dict(clocks["options"]),
                    baud=clocks["serial"]["port"]["baud"], fallback_tick_ok=tick_ok,
                    warnings=tuple(clocks["warnings"]))
    _check_fits(image, board)
    _write_build_record(image, board, spec, key, clocks)
    return image


def _semihosting(board: Board, hal: str, tick_limit: int | None,
                 asked: bool | None) -> bool:
    """Does the image report its exit through semihosting?  ``asked`` None: where the
    board allows it, for a PIL image or a skeleton self-test (``tick_limit``);
    ValueError when asked on a board that does not allow it."""
    if asked is None:
        return board.semihosting and (hal == "pil" or tick_limit is not None)
    if asked and not board.semihosting:
        raise ValueError(f"board {board.name} does not allow semihosting (a bare board "
                         "faults on it)")
    return asked


def _copy_elf(elf: Path, dest: str | os.PathLike) -> None:
    """Copy the built ELF to ``dest`` (OutputError naming ``dest`` when it cannot)."""
    try:
        shutil.copyfile(elf, dest)
    except OSError as exc:
        raise OutputError(str(dest), f"cannot copy the image "
                          f"{elf.name}: {exc.strerror or exc}") from None


def _checked_module(module_dir: str | os.PathLike, hal: str,
                    tick_limit: int | None, board: Board | None = None) -> Module:
    """The controller module to build, once the build arguments are valid.

    Raises ValueError for an unknown ``hal`` or a ``tick_limit`` that is not a
    positive integer, and whatever :meth:`Module.from_dir` raises for the module.
    """
    if hal not in HALS:
        raise ValueError(f"hal must be one of {sorted(HALS)}, got {hal!r}")
    if tick_limit is not None and (int(tick_limit) != tick_limit or tick_limit < 1):
        raise ValueError(f"tick_limit must be a positive integer, got {tick_limit!r}")
    m = Module.from_dir(module_dir)
    check_firmware_module(m, board=board)
    return m


def check_firmware_module(m: Module, *, cost: bool = True, board: Board | None = None) -> None:
    """Refuse, before any work, a module the firmware cannot take: malformed
    reference inputs (:attr:`Module.references`), more state and reference words than
    a PIL frame holds, or a sample time the SysTick reload cannot hold or the tick
    cannot fit even without the step (:func:`check_timing` without a count;
    ``cost=False``: the reload only, for a caller that counts the step and checks
    again with it), or a module with a TP observer the firmware does not run
    (:func:`check_observer_module`)."""
    check_observer_module(m)
    words = m.nx + len(m.references)
    if 4 * words > _PIL_MAX_PAYLOAD:
        raise ModuleError(str(m.dir), f"{m.nx} state and {words - m.nx} reference words "
                          f"are {4 * words} bytes, more than a PIL frame carries "
                          f"({_PIL_MAX_PAYLOAD})")
    check_timing(m.sample_time_s, cost=cost, board=board)


def check_observer_module(m: Module) -> None:
    """Refuse (ModuleError naming the module) a module with a TP observer that the
    firmware's tick does not run: one without the computation delay (``sensors.delay
    = false``: its step would read the measured states' words of this sample's
    readings, which the firmware has no integer conversion for) or with integral
    action (the sensor loop does not take it yet, as in SIL). A module without an
    observer passes."""
    if not m.has_observer:
        return
    sensors = m.raw.get("sensors") if isinstance(m.raw.get("sensors"), dict) else {}
    if sensors.get("delay", True) is not True:
        raise ModuleError(str(m.dir), f"{m.name} runs its observer without the "
                          "computation delay (sensors.delay = false), which the firmware "
                          "does not: emit it with sensors.delay = true")
    if m.references:
        raise ModuleError(str(m.dir), f"{m.name}: the firmware's sensor loop does not "
                          "take integral action yet (control.integral)")


@dataclass(frozen=True)
class SensorScaling:
    """How the firmware turns one raw sensor word into the controller's word of the
    state it measures, for the first estimate of a session (:func:`sensor_scaling`).

    Attributes
    ----------
    state : int
        The index of the measured state in x.
    raw_min, raw_max : int
        The observer's clamp of the raw word.
    offset : int
        Subtracted from the clamped word (the ADC's mid-scale; 0 for the encoder).
    scale : int
        M, an int64 multiplier.
    shift : int
        S: the word is ⌊(d · M + 2^(S−1)) / 2^S⌋, d = clamp(raw) − offset, saturated to
        int32.
    """

    state: int
    raw_min: int
    raw_max: int
    offset: int
    scale: int
    shift: int

    def word(self, raw: int) -> int:
        """The controller's word of the raw word ``raw`` (Python integers: the same
        as the firmware's ``sensor_word``)."""
        d = min(max(int(raw), self.raw_min), self.raw_max) - self.offset
        v = (d * self.scale + (1 << (self.shift - 1))) >> self.shift
        return min(max(v, -2 ** 31), 2 ** 31 - 1)


def sensor_scaling(m: Module) -> tuple[SensorScaling, ...]:
    """Per sensor word of a module with a TP observer, the integer scaling of the
    first estimate.

    Parameters
    ----------
    m : Module
        A module with an observer.

    Returns
    -------
    tuple of SensorScaling
        In the order of the observer's ``measured`` (the glue's ``CTRL_Y_*_INIT``).

    Raises
    ------
    ModuleError
        A sensor's quantum in its state's Q format has no int64 scaling.

    Notes
    -----
    The word of a reading of d quanta q (q_θ = 2π/(cpr · gear) for the encoder, q_i
    for the ADC) in the state's Q(f) is round(d q 2^f). With c = q 2^f (a double) and
    B = max |clamp(raw) − offset|, S is the largest shift ≤ 62 with
    B · M + 2^(S−1) < 2^62 for M = round(c 2^S): the product fits an int64 and adds
    the firmware's bias 2^62 without overflow, and M carries about 62 − log2 B bits
    of c. The word differs from SIL's double rounding ⌊d q 2^f + ½⌋ only when d q 2^f
    lies within about B · 2^−S of a half LSB.
    """
    op = m.observer
    out = []
    for j, name in enumerate(op.measured):
        inp = op.inputs[op.nx + 1 + j]
        state = op.states.index(name)
        q = op.theta_quantum if inp.kind == "encoder" else op.current_quantum
        c = math.ldexp(float(q), m.inputs[state].frac_bits)
        bound = max(abs(inp.raw_min - inp.offset), abs(inp.raw_max - inp.offset), 1)
        shift = 62
        while shift > 1 and bound * round(math.ldexp(c, shift)) + (1 << (shift - 1)) >= 2 ** 62:
            shift -= 1
        scale = round(math.ldexp(c, shift))
        if bound * scale + (1 << (shift - 1)) >= 2 ** 62:
            raise ModuleError(str(m.dir), f"{m.name}: the {name} sensor's word "
                              f"{q:g} x 2^{m.inputs[state].frac_bits} has no int64 scaling")
        out.append(SensorScaling(state=state, raw_min=inp.raw_min, raw_max=inp.raw_max,
                                 offset=inp.offset, scale=scale, shift=shift))
    return tuple(out)


def start_estimate(m: Module, y: Iterable[int]) -> list[int]:
    """The firmware's first estimate of a session.

    Parameters
    ----------
    m : Module
        A module with an observer.
    y : iterable of int
        The session's first raw sensor words.

    Returns
    -------
    list of int
        x̂_0: the measured states' words (:meth:`SensorScaling.word`), 0 in the
        estimated ones (as SIL starts, :mod:`tpgen.verify.observer_loop`, there with
        the double rounding).
    """
    xhat = [0] * m.nx
    for sc, raw in zip(sensor_scaling(m), y):
        xhat[sc.state] = sc.word(raw)
    return xhat


def _prepare_build_dir(build_dir: str | os.PathLike, spec: Module, src: Path,
                       key: str = "build_dir") -> Path:
    """The build directory, resolved and created; OutputError (naming ``key``) when it
    is not a folder or cannot be created; FirmwareBuildError when it, the module's or
    the firmware sources' path holds whitespace (make cannot take it)."""
    if str(build_dir) == "":
        raise OutputError(key, "the firmware build folder is empty")
    bdir = output_folder(build_dir, key=key).resolve()   # emit -o's wording of a file
    for p in (bdir, spec.dir, src):
        if any(ch.isspace() for ch in str(p)):
            raise FirmwareBuildError(f"path with whitespace not supported by make: {p}")
    return bdir


def _write_glue_header(bdir: Path, spec: Module, key: str = "build_dir",
                       board: Board | None = None, *, fallback_tick_ok: bool = True) -> None:
    """Render ``tpgen_glue.h`` into ``bdir`` (atomically); rewrite it only when its text
    changed (an unchanged file keeps its time stamp, so make rebuilds nothing)."""
    glue = bdir / "tpgen_glue.h"
    text = render_glue_header(spec, board, fallback_tick_ok=fallback_tick_ok)
    try:
        same = glue.is_file() and glue.read_text() == text
    except (OSError, UnicodeDecodeError):
        same = False
    if not same:
        write_output(glue, text.encode(), key=key)


def _make_command(src: Path, bdir: Path, spec: Module, *, hal: str, tick_limit: int | None,
                  semihosting: bool, extra_cflags: Iterable[str],
                  jobs: int | None, board: Board, board_defs: Iterable[str] = (),
                  baud: int = DEFAULT_BAUD, bench: bool = False) -> list[str]:
    """The ``make`` command line that compiles and links the image in ``bdir``.

    ``bench``: the drive plan's bench mode, which links ``bench.c`` (``BENCH=1``).

    ``ALLOW_FLOAT=1``: the Makefile's float check only reports; the image is refused
    afterwards, by :func:`_float_link_check`, which names the symbols.
    """
    return [
        "make", "--no-print-directory", "-f", str(src / "Makefile"), "-C", str(bdir),
        f"-j{jobs or os.cpu_count() or 1}",
        f"NAME={spec.name}", f"MODULE_DIR={spec.dir}", f"GLUE_DIR={bdir}",
        f"BUILD_DIR={bdir}", f"HAL={hal}", f"SEMIHOSTING={int(bool(semihosting))}",
        f"TICK_LIMIT={'' if tick_limit is None else int(tick_limit)}",
        f"CPU_FLAGS={' '.join(board.cpu_flags)}", f"OPT={TARGET_OPT}",
        f"BOARD={board.name}", f"BOARD_DEFS={' '.join(board_defs)}", f"PIL_BAUD={int(baud)}",
        f"BENCH={int(bool(bench))}",
        f"EXTRA_CFLAGS={' '.join(extra_cflags)}", "ALLOW_FLOAT=1", "all",
    ]


def _run_make(cmd: list[str], stem: Path) -> dict[str, Path]:
    """Run the build; the outputs ``stem.{elf,bin,hex,map}`` by extension.

    Raises FirmwareBuildError (the compiler's first error, the log and the command)
    when make fails or an output is missing.
    """
    proc = run_tool(cmd)                  # make and its compilers die with this process
    log = proc.stdout + proc.stderr
    if proc.returncode != 0:
        raise FirmwareBuildError(f"firmware build failed: {first_error_line(proc.stderr or log)}",
                                 log=log, command=cmd)
    outs = {ext: stem.with_suffix(f".{ext}") for ext in ("elf", "bin", "hex", "map")}
    for p in outs.values():
        if not p.is_file():
            raise FirmwareBuildError(f"firmware build produced no {p.name}", log=log, command=cmd)
    return outs


def _float_link_check(elf: Path, allow_float: bool) -> list[str]:
    """The floating-point symbols linked into ``elf``; FloatLinkedError if there are
    any and ``allow_float`` is false."""
    floats = check_no_float(elf)
    if floats and not allow_float:
        raise FloatLinkedError(
            f"floating point linked into {elf.name}: {', '.join(floats)}", floats)
    return floats


def _firmware_image(spec: Module, hal: str, outs: dict[str, Path], bdir: Path,
                    floats: list[str], board: Board, semihosting: bool) -> FirmwareImage:
    """The built image's record: its outputs, footprint and reserved stack."""
    elf = outs["elf"]
    sizes = image_size(elf)
    sym = elf_symbols(elf)
    sstack, estack = sym.get("_sstack"), sym.get("_estack")
    return FirmwareImage(
        name=spec.name, nx=spec.nx, nr=len(spec.references),
        ny=spec.observer.ny if spec.has_observer else 0, hal=hal, elf=elf, bin=outs["bin"], hex=outs["hex"],
        map=outs["map"], flash_bytes=sizes["flash"], ram_bytes=sizes["ram"],
        stack_bytes=(estack - sstack) if sstack is not None and estack is not None else 0,
        sample_time_s=spec.sample_time_s, build_dir=bdir, module_dir=spec.dir,
        float_symbols=tuple(floats), board=board.name, semihosting=bool(semihosting),
    )


def _check_fits(image: FirmwareImage, board: Board) -> None:
    """Refuse an image larger than the board's flash or RAM (the linker checks the
    regions of ``link.ld``; this checks the description's, which ``tpgen flash``
    trusts)."""
    for what, used, region in (("flash", image.flash_bytes, board.flash),
                               ("RAM", image.ram_bytes, board.ram)):
        if used > region.size:
            raise FirmwareBuildError(f"the image needs {used} B of {what}, the board "
                                     f"{board.name} has {region.size} B")


#: The build record's file name, in the firmware build folder.
BUILD_RECORD = "firmware.json"


def _write_build_record(image: FirmwareImage, board: Board, spec: Module, key: str,
                        clocks: dict[str, Any]) -> None:
    """``firmware.json``: what was built, for which board, from which module, so that
    ``tpgen flash`` and ``tpgen hil`` can check an image before they use it; with the
    build options used (``options``), the serial port (``uart``: name, pins, baud and
    the baud error at the board's clock) and what holds on the fallback clock
    (``fallback``: ``tick_ok`` and the tick's figures, ``baud_ok`` and the baud's;
    None for a board without one)."""
    def entry(p: Path) -> dict[str, Any]:
        data = p.read_bytes()
        return {"file": p.name, "bytes": len(data),
                "sha256": hashlib.sha256(data).hexdigest()}

    rec = {"format": 1, "board": board.to_dict(), "module": spec.name,
           "module_dir": str(spec.dir), "model_sha256": spec.model_sha256,
           "hal": image.hal, "semihosting": image.semihosting, "nx": image.nx,
           "nr": image.nr, "sample_time_s": image.sample_time_s,
           "load_address": board.flash.origin,
           "flash_bytes": image.flash_bytes, "ram_bytes": image.ram_bytes,
           "stack_bytes": image.stack_bytes,
           "images": {k: entry(getattr(image, k)) for k in ("elf", "hex", "bin")},
           **_clock_record(clocks, board)}
    write_output(image.build_dir / BUILD_RECORD, (json.dumps(rec, indent=2) + "\n").encode(),
                 key=key)


def _clock_record(clocks: dict[str, Any], board: Board) -> dict[str, Any]:
    """The build record's ``options``, ``uart``, ``fallback`` and ``warnings``."""
    serial, tick, fb = clocks["serial"], clocks["tick"], clocks["serial"]["fallback"]
    fallback = None
    if tick is not None or fb is not None:
        fallback = {"clock_hz": board.fallback_clock_hz,
                    "tick_ok": None if tick is None else tick["tick_ok"], "tick": tick,
                    "baud_ok": None if fb is None else fb["ok"], "baud": fb}
    return {"options": dict(clocks["options"]),
            "uart": dict(serial["port"], at_clock=serial["nominal"]),
            "fallback": fallback, "warnings": list(clocks["warnings"])}


def read_build_record(build_dir: str | os.PathLike) -> dict[str, Any]:
    """The record ``firmware.json`` of a firmware build folder.

    Raises
    ------
    InputError
        The folder has no record (not a firmware build: run ``tpgen firmware``), or
        it cannot be read or parsed (the message names the file).
    """
    p = Path(build_dir) / BUILD_RECORD
    try:
        rec = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(str(build_dir), f"not a firmware build (no {BUILD_RECORD}); "
                         "run `tpgen firmware` first") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(str(p), f"cannot be read: {exc}") from None
    if not isinstance(rec, dict) or not isinstance(rec.get("board"), dict):
        raise InputError(str(p), "is not a firmware build record (no board)")
    return rec


def check_no_float(elf: str | os.PathLike) -> list[str]:
    """Floating-point symbols linked into an image.

    Parameters
    ----------
    elf : path-like
        A linked ELF (or an object file).

    Returns
    -------
    list of str
        Sorted names of soft-float helpers (``__aeabi_f*``, ``__aeabi_d*``,
        ``__aeabi_i2f``, ``__addsf3``, ...) and libm functions (``sinf``,
        ``sqrt``, ...) found by ``arm-none-eabi-nm``, defined or undefined.
        Empty means no floating point.

    Raises
    ------
    TargetToolError
        ``arm-none-eabi-nm`` is missing.
    FileNotFoundError
        ``elf`` does not exist.
    """
    path = Path(elf)
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found")
    require_tools(f"{ARM_PREFIX}nm")
    out = subprocess.run([f"{ARM_PREFIX}nm", str(path)], capture_output=True, text=True,
                         check=True).stdout
    found = set()
    for ln in out.splitlines():
        parts = ln.split()
        if parts and _FLOAT_SYM.match(parts[-1]):
            found.add(parts[-1])
    return sorted(found)
