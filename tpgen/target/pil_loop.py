"""Target stage: processor- and hardware-in-the-loop closed loops and the controller's
cost on the target.

:func:`run_pil` builds the firmware for an emitted dsp module, starts it in
``qemu-system-arm -M mps2-an386`` (:class:`tpgen.target.session.PilSession`) and closes the loop:
the host integrates the nonlinear plant (the compiled plant when a C compiler is there,
else Python RK4 — the same integrator), sends the quantised state every sample and
applies the u the Cortex-M4 computed. :func:`run_hil` runs the same loop with a board
that already runs the firmware, over a serial port
(:class:`tpgen.target.links.SerialTransport`) instead of qemu's socket; both report the
link's figures (retries, round trips, target cycles) in a :class:`PilReport` or
:class:`HilReport`, which formats what ``tpgen pil`` and ``tpgen hil`` print.

The loop is the verify stage's (:func:`tpgen.verify.loop.prepare_loop`), the one
``tpgen sil`` runs: the same cases, reference words, quantiser, plant and judgement
(every u against the bit-exact model — for a module with integral action the sequence
model with its integrator carried, :func:`tpgen.codegen.bitexact.run` — and the
verdict); here the target steps the controller. A module with integral action
receives the reference in every STEP frame (``r = 0`` in the regulation cases, as the
sweep does); a regulation module tracks with ``x[0] = θ − θ_ref``.

A module with a TP observer runs the output-feedback loop of
:mod:`tpgen.verify.observer_loop` (nm-tp only, as SIL): the host reads the plant's true
state through the sensors (:func:`tpgen.model.sensors.measure`, the current's noise
seeded with seed 0, as SIL) and sends the raw sensor words; the target's reply carries
the command and the estimate x̂ it was computed from, and every u and x̂ word is checked
against the bit-exact models (:func:`tpgen.verify.observer_loop.judge_observer_run`,
the first estimate against :func:`tpgen.target.firmware.start_estimate`); the loop is
judged on the plant's true state by SIL's rules, and the estimation errors are
reported (:func:`observer_target_run`).

:func:`target_cost` counts the Cortex-M4 instructions of one ``<name>_step``
(:func:`tpgen.target.target_cost.count_step_instructions`) over a representative input set —
the published cases' sampled trajectories, random words in the declared ranges and the
extreme words — and :func:`record_cost` writes it, with the image footprint, into the
module's manifest.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import sys
import time
from typing import Callable
from pathlib import Path

import numpy as np

from ..codegen import bitexact
from ..codegen import observer_bitexact as OB
from ..codegen.manifest import Module, ModuleError
from ..control.simulate import REFERENCE_CASES, run_case
from ..errors import InputError, OutputError
from ..model.config import plant_friction_text
from ..model.sensors import measure
from ..util import failpoint, scratch_folder
from ..cbuild import CACHE_KEY, cache_errors
from ..verify.loop import ClosedLoop, LoopCheck, LoopRun, prepare_loop, verdict_lines
from ..verify.observer_loop import (ObserverRun, compiled_observer_loop,
                                    judge_observer_run, loop_sensors,
                                    run_compiled_observer_loop)
from .firmware import (MODEL_HASH_BYTES, FirmwareImage, build_firmware,
                       check_firmware_module, check_observer_module, check_timing,
                       start_estimate)
from .boards import DEFAULT_BOARD, Board, board_names, load_board
from .cycles import cycles_record
from .links import DEFAULT_BAUD, SerialTransport
from .codec import ModuleIdentity, describe_fault_record
from .session import PilSession, TargetSession
from .target_cost import count_step_instructions, observe_cost

__all__ = ["PIL_CASES", "representative_inputs", "target_cost", "recorded_cost",
           "record_cost", "record_run", "run_record", "RUN_RECORD_KEYS", "source_sha256",
           "firmware_for", "timed_cost", "run_pil", "run_hil", "module_identity", "PilReport",
           "HilReport", "observer_target_run", "judge_observer_target_run"]

PIL_CASES = ("nm-tp", "nm-lf") + REFERENCE_CASES
#: A PIL run's private folder in the temporary folder (``flock``-ed while it runs: the
#: folder of a run killed by SIGKILL is removed by the next run).
PIL_PREFIX = "tpgen-pil-"
#: The cases whose sampled trajectories feed the cost count of a module with integral
#: action (a regulation module's: nm-tp and nm-lf, as before).
_INTEGRAL_COST_CASES = ("step", "ramp", "nm-tp")


def representative_inputs(module_dir: str | os.PathLike, *, n_random: int = 200, stride: int = 400,
                          seed: int = 0) -> np.ndarray:
    """Input words for cost counts: trajectories, random in-range words, extremes.

    Returns
    -------
    ndarray (M, NX + NR), int64
        The state words of each input, followed by its reference words for a module
        with integral action (the words of a PIL STEP frame): the sampled step, ramp
        and NM-TP runs, random words in the declared ranges (the reference's too) and
        every combination of five extreme words. A regulation module: (M, NX), the
        NM-TP and NM-LF runs, random and extreme words.
    """
    return _representative_inputs(Module.from_dir(module_dir, target="dsp"),
                                  n_random=n_random, stride=stride, seed=seed)


def _representative_inputs(m: Module, *, n_random: int = 200, stride: int = 400,
                           seed: int = 0) -> np.ndarray:
    plan = m.plan
    d = m.designed()
    cfg = d.cfg
    refs = m.references
    if refs:
        return _representative_tracking_inputs(m, refs, n_random, stride, seed)
    rows = []
    for case in ("nm-tp", "nm-lf"):
        r = run_case(cfg, d.model, d.ctrl, case, duration=2.0, sampled=True)
        rows.append(bitexact.quantize_state(plan, r.x[::stride]))
    rng = np.random.default_rng(seed)
    lo = np.array([i.declared_min for i in plan.inputs])
    hi = np.array([i.declared_max for i in plan.inputs])
    rows.append(bitexact.quantize_state(plan, lo + (hi - lo) * rng.random((n_random, 3))))
    ext = np.array([-2 ** 31, -2 ** 30, 0, 2 ** 30 - 1, 2 ** 31 - 1], dtype=np.int64)
    rows.append(np.array(np.meshgrid(ext, ext, ext)).reshape(3, -1).T)
    return np.vstack(rows)


def _representative_tracking_inputs(m: Module, refs: tuple, n_random: int, stride: int,
                                    seed: int) -> np.ndarray:
    """:func:`representative_inputs` of a module with integral action: rows of the NX
    measured words and the NR reference words."""
    plan = m.plan
    d = m.designed()
    nx, nr = m.nx, len(refs)
    sig = [*plan.inputs[:nx], *refs]             # the words of a STEP frame: x, then r
    frac = np.array([s.frac_bits for s in sig])
    rows = []
    for case in _INTEGRAL_COST_CASES:
        r = run_case(d.cfg, d.model, d.ctrl, case, duration=2.0, sampled=True)
        theta_ref = np.zeros(len(r.x)) if r.reference is None else r.reference
        rows.append(bitexact.to_words(np.column_stack([r.x, theta_ref])[::stride], frac))
    rng = np.random.default_rng(seed)
    lo = np.array([s.declared_min for s in sig])
    hi = np.array([s.declared_max for s in sig])
    rows.append(bitexact.to_words(lo + (hi - lo) * rng.random((n_random, nx + nr)), frac))
    ext = np.array([-2 ** 31, -2 ** 30, 0, 2 ** 30 - 1, 2 ** 31 - 1], dtype=np.int64)
    rows.append(np.array(np.meshgrid(*[ext] * (nx + nr))).reshape(nx + nr, -1).T)
    return np.vstack(rows).astype(np.int64)


def target_cost(module_dir: str | os.PathLike) -> dict:
    """Instructions per step (min/mean/max over :func:`representative_inputs`), checked
    against the bit-exact model, plus the step's code and stack size.

    ``cycles_per_step`` is the worst-case cycle count of the same runs
    (:func:`tpgen.target.cycles.cycles_record`: min/max with zero wait states and, for
    every board, with its flash wait states, in cycles and microseconds at its clock);
    ``stack_usage_bytes``/``stack_usage_qualifier`` are gcc's ``-fstack-usage`` figures
    along the step's deepest call path (``stack_usage_callees``; helpers without a
    figure in ``stack_usage_unbounded``); ``stack_bytes`` is the painted-stack
    measurement.

    A module with integral action is counted as ``<name>_step(st, x, r)`` over its
    inputs in order, the integrator carried from step to step as in a run, and its
    outputs checked against :func:`tpgen.codegen.bitexact.run` from z = 0 (entry
    ``"integral": true``); a regulation module from a fresh state for every input."""
    return _target_cost(Module.from_dir(module_dir, target="dsp"))


def _target_cost(m: Module) -> dict:
    sha = source_sha256(m)
    W = _representative_inputs(m)
    nr = len(m.references)
    X, R = W[:, :m.nx], W[:, m.nx:]
    if nr:
        r = count_step_instructions(m.dir, X.tolist(), references=R.tolist(),
                                    carry_state=True)
    else:
        r = count_step_instructions(m.dir, X.tolist())
    obs = observe_cost(m.dir) if m.has_observer else None   # the tick's other call
    if source_sha256(m) != sha:
        raise ModuleError(str(m.c_file), "changed while its cost was counted (emitted "
                          "again meanwhile): run again")
    ref = bitexact.run(m.plan, X, R[:, 0])[0] if nr else bitexact.step(m.plan, X)
    mism = int(np.sum(np.asarray(r["outputs"], dtype=np.int64) != ref))
    boards = [load_board(b) for b in board_names()]
    out = {"instructions_per_step": {"min": r["min"], "mean": r["mean"], "max": r["max"],
                                     "n": r["n"]},
           "cycles_per_step": cycles_record(r["cycles"], r["flash_accesses"], boards),
           "step_bytes": r.get("step_bytes"), "stack_bytes": r.get("stack_bytes"),
           "stack_usage_bytes": r["stack_usage_bytes"],
           "stack_usage_qualifier": r["stack_usage_qualifier"],
           "stack_usage_callees": r["stack_usage_callees"],
           "stack_usage_unbounded": r["stack_usage_unbounded"],
           "state_bytes": r.get("state_bytes"), "cflags": r.get("cflags"),
           "mismatches_vs_bit_exact": mism, "source_sha256": sha}
    if nr:
        out["integral"] = True
    if obs is not None:
        out["observe"] = obs
    return out


def source_sha256(m: Module) -> str:
    """The SHA-256 of the module's ``.c`` as it is now; ModuleError when it differs from
    the manifest's (edited since :meth:`Module.from_dir` checked it)."""
    try:
        sha = hashlib.sha256(m.c_file.read_bytes()).hexdigest()
    except OSError:
        raise ModuleError(str(m.c_file), "missing: the module is incomplete") from None
    want = m.files.get(m.c_file.name)
    if want is not None and sha != want:
        raise ModuleError(str(m.c_file), "edited since tpgen wrote it (its SHA-256 "
                          "differs from the manifest's): emit the module again")
    return sha


def recorded_cost(module_dir: str | os.PathLike) -> dict | None:
    """The ``cortex_m4`` cost in the manifest, if it was counted for the current source."""
    return _recorded_cost(Module.from_dir(module_dir, target="dsp"))


def _recorded_cost(m: Module) -> dict | None:
    """The recorded cost, only if its ``source_sha256`` is the SHA-256 of the ``.c``
    (read now, and equal to the manifest's, which :meth:`Module.from_dir` verified)."""
    c = m.annotation("cortex_m4")
    if (isinstance(c, dict) and isinstance(c.get("instructions_per_step"), dict)
            and c.get("source_sha256") == source_sha256(m)):
        return {k: v for k, v in c.items() if k not in ("flash_bytes", "ram_bytes")}
    return None


def _warn(message: str) -> None:
    print(f"tpgen: warning: {' '.join(message.split())}", file=sys.stderr)


def _annotate(module_dir: str | os.PathLike, key: str, what: str, point: str,
              measured: str, entry_for: Callable[[Module], dict]) -> dict:
    """Write ``entry_for(module)`` as the manifest's ``key``; returns the entry.

    A record is a cache of a measurement of one ``.c`` (SHA-256 ``measured``): when it
    cannot be written — a read-only module folder, a module emitted again since the
    measurement, a manifest changed by other runs each time — it is skipped with one
    ``tpgen: warning:`` line on stderr naming ``what``."""
    m = Module.from_dir(module_dir, target="dsp")
    where = m.dir / "manifest.json"
    entry: dict = {}
    for attempt in range(5):
        entry = entry_for(m)
        if measured != source_sha256(m):
            _warn(f"{what} was not recorded in {where}: it was measured for another "
                  f"version of {m.c_file.name} (emitted again meanwhile)")
            return entry
        if m.annotation(key) == entry:                  # recorded by a concurrent run
            return entry
        try:
            failpoint(point)
            m.annotate(key, entry)
            return entry
        except ModuleError:                     # changed while in use: read it again
            m = Module.from_dir(module_dir, target="dsp")
        except (OutputError, OSError) as exc:
            reason = exc.message if isinstance(exc, OutputError) else (exc.strerror or exc)
            _warn(f"{what} was not recorded in {where} ({reason})")
            return entry
    _warn(f"{what} was not recorded in {where}: the manifest kept changing (other tpgen "
          "runs)")
    return entry


def record_cost(module_dir: str | os.PathLike, cost: dict,
                image: FirmwareImage | None = None) -> dict:
    """Write ``cortex_m4`` (cost and, with an image, its footprint) into the manifest;
    returns the entry.

    The entry names the ``.c`` it was counted for (``source_sha256``: the cost's own,
    else the file's now). The record is a cache of the count: when it cannot be
    written (see :func:`_annotate`) it is skipped with one ``tpgen: warning:`` line on
    stderr, and the next run counts again.
    """
    measured = cost.get("source_sha256") or source_sha256(Module.from_dir(module_dir,
                                                                          target="dsp"))
    entry = dict(cost, source_sha256=measured)
    if image is not None:
        entry.update({"flash_bytes": image.flash_bytes, "ram_bytes": image.ram_bytes})
    return _annotate(module_dir, "cortex_m4", "the Cortex-M4 cost", "cost.record", measured,
                     lambda m: entry)


#: The figures of a PIL or HIL report a run record keeps (manifest ``pil``, ``hil``).
RUN_RECORD_KEYS = ("board", "steps", "mismatches", "max_abs_du_lsb", "max_abs_du_float_v",
                   "converged", "convergence", "verdict", "pass", "retries",
                   "steps_per_second", "final_abs_error", "u_mismatches", "xhat_mismatches")


def run_record(report: dict, sample_time_s: float) -> dict:
    """What the manifest keeps of one PIL or HIL run (:func:`run_pil`, :func:`run_hil`):
    :data:`RUN_RECORD_KEYS`, ``duration_s`` (plant time), ``final_theta`` [rad], the
    round trip's median and 99th percentile [s], the target's cycles per step
    (min/mean/max, DWT; None without a counter) and, for HIL, the port and baud."""
    lat = report.get("latency_s") or {}
    cyc = report.get("target_cycles")
    rec = {k: report[k] for k in RUN_RECORD_KEYS if k in report}
    rec.update({"duration_s": report["steps"] * sample_time_s,
                "final_theta": report["final_state"]["theta"],
                "round_trip_median_s": lat.get("median"), "round_trip_p99_s": lat.get("p99"),
                "target_cycles": (None if not cyc else
                                  {k: cyc[k] for k in ("min", "mean", "max") if k in cyc})})
    for k in ("port", "baud", "qemu_machine", "link_rate_hz", "real_time"):
        if k in report:
            rec[k] = report[k]
    return rec


def record_run(module_dir: str | os.PathLike, kind: str, report: dict,
               sample_time_s: float, measured: str) -> dict:
    """Record a PIL (``kind`` ``"pil"``) or HIL (``"hil"``) run in the manifest, under
    ``kind`` and its case: ``{"nm-tp": {...}, "step": {...}}``, each case's latest run
    (:func:`run_record`) with the ``source_sha256`` of the ``.c`` it ran (``measured``,
    taken before the run). Records of
    other cases are kept when they ran the same ``.c``, dropped otherwise. Returns the
    manifest's new ``kind`` entry; a record that cannot be written is skipped with one
    warning line (:func:`_annotate`)."""
    rec = run_record(report, sample_time_s)

    def entry_for(m: Module) -> dict:
        old = m.annotation(kind)
        kept = {c: r for c, r in old.items() if isinstance(r, dict)
                and r.get("source_sha256") == measured} if isinstance(old, dict) else {}
        new = {report["case"]: dict(rec, source_sha256=measured)}
        return dict(sorted((kept | new).items()))
    return _annotate(module_dir, kind, f"the {kind.upper()} result", f"{kind}.record",
                     measured, entry_for)


def timed_cost(module_dir: str | os.PathLike, board: Board | None = None) -> dict | None:
    """The step's Cortex-M4 cost (the manifest's record, else counted now) of a module
    the firmware can take and whose sample time fits the target with that cost
    (:func:`tpgen.target.firmware.check_timing` with the step's worst-case cycles on
    ``board``, its wait states included): what ``tpgen firmware`` and ``tpgen pil``
    check before they build. ``None`` for a module
    without a fixed-point plan (hand-written: not countable against the bit-exact
    model), checked without a count (reload and loop overhead)."""
    m = Module.from_dir(module_dir, target="dsp")
    if not m.has_plan:
        check_firmware_module(m, board=board)
        return None
    return _timed_cost(m, board)


def _timed_cost(m: Module, board: Board | None = None) -> dict:
    cost = _recorded_cost(m)
    if cost is not None and (not isinstance(cost.get("cycles_per_step"), dict) or (
            m.has_observer and not isinstance(cost.get("observe"), dict))):
        cost = None                      # recorded before the worst-case cycles: count
    # the frame's words, SysTick reload, and without a record the loop overhead alone:
    # a sample time no step can fit is refused before the count (its 2 s runs)
    check_firmware_module(m, cost=cost is None, board=board)
    cost = cost or _target_cost(m)
    # the tick budget with the step's worst-case cycles on this board (its wait states)
    check_timing(m.sample_time_s, cost["cycles_per_step"], board=board,
                 observe_cycles=(cost.get("observe") or {}).get("cycles_per_call"))
    return cost


def firmware_for(module_dir: str | os.PathLike, build_dir: str | os.PathLike | None = None,
                 *, hal: str = "pil", key: str = "-o",
                 elf_copy: str | os.PathLike | None = None,
                 board: Board | None = None) -> FirmwareImage:
    """Build (or rebuild: make is incremental) the firmware image of a module for
    ``board`` (default the MPS2-AN386), in ``build_dir`` (errors about it name ``key``)
    or in the build cache. ``elf_copy``: see :func:`tpgen.target.firmware.build_firmware`."""
    m = Module.from_dir(module_dir, target="dsp")
    b = board or load_board(DEFAULT_BOARD)
    if build_dir is None:
        key = CACHE_KEY
        with cache_errors() as cdir:
            build_dir = cdir / "firmware" / f"{m.name}-{b.name}-{hal}-{source_sha256(m)[:16]}"
            build_dir.mkdir(parents=True, exist_ok=True)
    return build_firmware(m.dir, build_dir, hal=hal, key=key, elf_copy=elf_copy, board=b)


def default_build_dir(module_dir: str | os.PathLike, name: str, board: Board | None) -> Path:
    """Where ``tpgen firmware`` and ``tpgen pil`` build by default: ``<name>_fw`` beside
    the module for the MPS2-AN386, ``<name>_fw_<board>`` for another board."""
    tail = "" if board is None or board.name == DEFAULT_BOARD else f"_{board.name}"
    return Path(module_dir).parent / f"{name}_fw{tail}"


def module_identity(m: Module, board: Board | str | None = None) -> ModuleIdentity:
    """What a target running module ``m`` answers to HELLO: its name, the first bytes of
    its model's SHA-256 (the manifest's ``model_sha256``; a module without one is not
    checked on it), the plan (NX, NR, NY, sample period, the frac bits of x, r and u)
    and, when given, the board."""
    refs = m.references
    sha = m.model_sha256
    nhex = 2 * MODEL_HASH_BYTES
    return ModuleIdentity(
        name=m.name, nx=m.nx, nr=len(refs), ny=m.observer.ny if m.has_observer else 0,
        model_hash=sha[:nhex].lower() if isinstance(sha, str) and len(sha) >= nhex else None,
        sample_period_ns=m.sample_period_ns,
        x_frac=tuple(s.frac_bits for s in m.inputs), r_frac=tuple(s.frac_bits for s in refs),
        u_frac=m.output.frac_bits,
        board=board.name if isinstance(board, Board) else board)


def _link_report(session, sample_time_s: float) -> dict:
    """The link's figures of a session: retries and their faults, round trips, the
    target's cycles per step (None: no cycle counter) and clock."""
    st = session.stats
    info = session.info
    out = {"retries": st.retries, "faults": dict(st.faults), "latency_s": st.latency(),
           "noise_bytes": st.noise_bytes, "duplicate_replies": st.duplicates,
           "stray_rejections": st.stray_rejections,
           "target_cycles": st.cycle_stats(),
           "cycle_counter": bool(info.cycle_counter) if info else False,
           "target": None if info is None else {
               "board": info.board, "module": info.name, "model_sha256_prefix": info.model_hash,
               "clock_hz": info.clock_hz, "clock_status": info.clock_status,
               "clock": info.clock, "exits_on_stop": info.exits_on_stop},
           "target_bye": None if session.bye is None else session.bye._asdict(),
           "target_boot_fault": session.boot_fault,
           "controller_rate_hz": 1.0 / sample_time_s}
    lat = out["latency_s"]
    out["link_rate_hz"] = 1.0 / lat["p99"] if lat and lat["p99"] > 0 else None
    return out


def _target_run(loop: ClosedLoop, session: TargetSession, advance: Callable,
                fault_at: dict | None,
                progress: Callable[[int, int], None] | None) -> LoopRun | ObserverRun:
    """The loop with the target stepping the controller: ``session.step`` with the
    state words and, with integral action, the reference word; ``fault_at`` corrupts or
    drops the frames of some samples (tests). A module with a TP observer: the
    output-feedback loop, ``session.sense`` with the sensor words
    (:func:`observer_target_run`)."""
    if loop.module.module.has_observer:
        return observer_target_run(loop, session.sense, advance, fault_at=fault_at,
                                   progress=progress)
    faults = fault_at or {}
    return loop.run(lambda k, w, r: session.step(w, r, fault=faults.get(k)), advance,
                    progress=progress, progress_every=500)


def _loop_report(loop: ClosedLoop, run: LoopRun | ObserverRun) -> dict:
    """A PIL or HIL run's loop figures (:meth:`ClosedLoop.judge`): mismatches against
    the bit-exact model, |u − u_float|, the verdict, the final state, the rate and, for
    a tracking case or a module with integral action, the reference's figures; of an
    output-feedback run (an :class:`ObserverRun`) the checks and figures of
    :func:`judge_observer_target_run` too: ``u_mismatches``, ``xhat_mismatches``,
    ``sensors`` (with the ``estimation_error``) and ``dx_bound``."""
    if isinstance(run, ObserverRun):
        check, info = judge_observer_target_run(loop, run)
        out = _check_report(loop, run.run, check)
        out.update(info)
        out.update({"u_mismatches": check.u_mismatches,
                    "xhat_mismatches": check.xhat_mismatches})
        return out
    return _check_report(loop, run, loop.judge(run))


def _check_report(loop: ClosedLoop, run: LoopRun, check: LoopCheck) -> dict:
    """:func:`_loop_report`'s figures of a judged run."""
    v, steps, wall = check.verdict, loop.steps, run.wall_s
    out = {"case": loop.case, "module": loop.module.name, "steps": steps,
           "mismatches": check.mismatches, "max_abs_du_lsb": check.max_du_exact_lsb,
           "max_abs_du_float_v": check.max_du_float_v,
           "steps_per_second": steps / wall if wall > 0 else None, "wall_s": wall,
           "final_state": dict(zip(("theta", "omega", "current"),
                                   map(float, run.x[run.samples]))),
           "converged": v.passed, "convergence": None if v.passed else v.detail,
           "verdict": v.verdict, "loop": v.summary(),
           "pass": check.mismatches == 0 and v.passed,
           "plant_friction": plant_friction_text(loop.cfg, loop.plant_cfg)}
    out.update(check.info)                          # beside the final state, as sil
    return out


def _pil_firmware(loop: ClosedLoop, module_dir: str | os.PathLike,
                  build_dir: str | os.PathLike | None, board: Board | None,
                  private: Path) -> tuple[dict, FirmwareImage]:
    """The step's cost (checked against the sample time before the build) and the
    firmware image, built beside the module (as ``tpgen firmware``: not for the
    linear variant of nm-lf) or in ``build_dir``, with a private copy of the ELF
    (``private``) taken under the build folder's lock; the cost is recorded."""
    module = loop.module
    key = "build_dir"
    if build_dir is None and loop.case != "nm-lf":   # beside the module, as tpgen firmware
        build_dir = default_build_dir(module_dir, module.name, board)
        key = "firmware build folder"
    cost = _timed_cost(module.module, board)         # refuses before the build
    image = firmware_for(module.manifest_dir, build_dir, key=key, elf_copy=private,
                         board=board)
    record_cost(module.manifest_dir, cost, image)
    return cost, image


def _loop_module(module_dir: str | os.PathLike, case: str) -> Module:
    """The dsp module of a PIL or HIL run of ``case``: refused when the case is unknown
    (ValueError) and, for a module with a TP observer, when the firmware does not run
    its observer (:func:`tpgen.target.firmware.check_observer_module`) or the case is
    not nm-tp (InputError naming ``--case``: the output-feedback loop runs nm-tp only,
    as SIL)."""
    if case not in PIL_CASES:
        raise ValueError(f"case: unknown PIL case {case!r}")
    m = Module.from_dir(module_dir, target="dsp")
    check_observer_module(m)
    if m.has_observer and case != "nm-tp":
        raise InputError("--case", f"{m.name} estimates a state with its observer: the "
                         f"target runs it through the sensors in the nm-tp case only, "
                         f"not {case}")
    return m


def observer_target_run(loop: ClosedLoop, sense: Callable, advance: Callable, *,
                        seed: int = 0, fault_at: dict | None = None,
                        progress: Callable[[int, int], None] | None = None) -> ObserverRun:
    """The output-feedback loop with the target running ``<name>_observe`` and
    ``<name>_step``.

    Parameters
    ----------
    loop : ClosedLoop
        The module's nm-tp loop (:func:`tpgen.verify.loop.prepare_loop`).
    sense : callable
        ``sense(y, fault=None) -> (u, xhat)``: one STEP of the sensor words
        (:meth:`tpgen.target.session.TargetSession.sense`).
    advance : callable
        ``advance(x, u) -> x``: the plant over one sample.
    seed : int
        The seed of the current sensor's noise (SIL's: 0).
    fault_at : dict, optional
        ``{sample: fault}`` link faults (:data:`tpgen.target.codec.FAULTS`, tests).
    progress : callable, optional
        ``progress(done, total)``.

    Returns
    -------
    ObserverRun
        As :func:`tpgen.verify.observer_loop.run_observer_loop`'s: the true states,
        the target's x̂_0 … x̂_n and u_0 … u_{n−1}, the sensor words.

    Notes
    -----
    Per sample k the plant's true state x_k is read through the sensors (the module's
    resolved ``[sensors]``, the current's noise from ``default_rng(seed)``, as SIL
    reads it), the raw words y_k (encoder count, ADC code) are sent, and the reply
    carries u_k (computed at tick k − 1: one computation delay) and the estimate x̂_k it
    was computed from; u_k is applied over [k Ts, (k + 1) Ts). One more STEP, of
    y_n, brings x̂_n (its u is not applied), so that every x̂_{k+1} =
    observe(x̂_k, u_k, y_k) of the run is checked. A state that is no longer finite
    at sample k ends the run at ``samples = k − 1``.
    """
    op = loop.module.module.observer
    s = loop_sensors(loop)
    rng = np.random.default_rng(seed)
    n, nx, faults = loop.steps, op.nx, fault_at or {}
    X = np.full((n + 1, nx), np.nan)
    XH = np.zeros((n + 1, nx), dtype=np.int64)
    UW = np.zeros(n + 1, dtype=np.int64)
    YW = np.zeros((n + 1, op.ny), dtype=np.int64)
    x = tuple(float(v) for v in loop.x0)
    t0 = time.perf_counter()
    done = n
    for k in range(n + 1):
        X[k] = x
        if not all(math.isfinite(v) for v in x):
            done = max(k - 1, 0)
            break
        YW[k] = OB.sensor_words(op, measure(s, np.asarray(x, dtype=float), rng))
        UW[k], XH[k] = sense([int(v) for v in YW[k]], fault=faults.get(k))
        if k < n:
            x = advance(x, int(UW[k]) * loop.u_scale)
        if progress is not None and k % 500 == 0:
            progress(min(k, n), n)
    if progress is not None:
        progress(n, n)
    run = LoopRun(x=X, x_words=XH[:done], u_words=UW[:done], samples=done,
                  wall_s=time.perf_counter() - t0)
    return ObserverRun(run=run, xhat_words=XH[:done + 1], y_words=YW[:done], seed=seed)


def judge_observer_target_run(loop: ClosedLoop, orun: ObserverRun) -> tuple[LoopCheck, dict]:
    """SIL's checks of an output-feedback run on the target.

    Parameters
    ----------
    loop : ClosedLoop
    orun : ObserverRun
        From :func:`observer_target_run`.

    Returns
    -------
    (LoopCheck, dict)
        :func:`tpgen.verify.observer_loop.judge_observer_run`'s: every u and
        x̂_{k+1} word against the bit-exact models, the verdict on the true state (with
        current noise, also that of the same loop without it, run on the host:
        :func:`tpgen.verify.observer_loop.noise_free`), the estimation error;
        ``xhat_mismatches`` also counts the words of the target's
        first estimate x̂_0 that differ from the firmware's integer start from y_0
        (:func:`tpgen.target.firmware.start_estimate`).
    """
    def again(q):                         # the verdict's noise-free twin, on the host
        return run_compiled_observer_loop(loop, compiled_observer_loop(loop), sensors=q)
    check, info = judge_observer_run(loop, orun, twin=again)
    y0 = orun.y_words[0] if len(orun.y_words) else None
    start = 0 if y0 is None else int(np.sum(
        np.asarray(start_estimate(loop.module.module, y0)) != orun.xhat_words[0]))
    return dataclasses.replace(check, xhat_mismatches=check.xhat_mismatches + start), info


def run_pil(module_dir: str | os.PathLike, *, case: str = "nm-tp", duration: float = 0.5,
            build_dir: str | os.PathLike | None = None, timeout: float = 2.0,
            plant: str = "auto", fault_at: dict | None = None,
            progress: Callable[[int, int], None] | None = None,
            board: Board | None = None, retries: int = 3, record: bool = True) -> PilReport:
    """Closed loop with the controller running on the emulated Cortex-M4 of ``board``
    (default the MPS2-AN386; the board's qemu machine runs the image).

    Parameters
    ----------
    module_dir : path
        Emitted dsp module (``nm-lf`` runs its linear variant, as ``tpgen sil`` does).
    case : {"nm-tp", "nm-lf", "step", "ramp"}
        ``step`` and ``ramp`` track the reference of
        :func:`tpgen.control.simulate.case_reference` from rest; the others regulate to
        0 from ``simulation.x0``.
    plant : {"auto", "compiled", "python"}
        :meth:`tpgen.verify.loop.ClosedLoop.plant_stepper`.
    fault_at : dict, optional
        ``{step_index: fault}`` frames to corrupt or drop (tests); see
        :data:`tpgen.target.codec.FAULTS`.
    retries : int
        Resends allowed per frame after a lost, late or damaged frame or reply.
    record : bool
        Record the run in the module's manifest (``pil``, by case:
        :func:`record_run`), where ``tpgen report`` shows it.

    Returns
    -------
    PilReport
        ``steps, mismatches, max_abs_du_lsb`` (against the bit-exact model: for a module
        with integral action the sequence model, its integrator carried from z = 0),
        ``max_abs_du_float_v``, ``instructions_per_step`` (and
        ``instructions_per_observe``: the observer's, None for a full-state module),
        ``flash_bytes``, ``ram_bytes``, ``elf``, ``hex``, ``bin``, ``steps_per_second``, ``final_state``,
        ``verdict`` and ``loop`` (:func:`tpgen.verify.verdict.judge`, as ``tpgen sil``),
        ``converged``, ``convergence`` and ``pass`` (no mismatch and converged); the
        link's figures (``retries``, ``faults``, ``latency_s``, ``target_cycles``,
        ``target``, ``target_bye``); for a tracking case or a module with integral
        action ``reference``, ``final_theta_ref``, ``final_abs_error`` and, with
        integral action, ``final_integrator`` [rad s].

    Notes
    -----
    The loop is :class:`tpgen.verify.loop.ClosedLoop`'s, as SIL runs it: each sample k
    sends the state words and, with integral action, the reference word
    r_k = sat32(⌊θ_ref(k Ts) · 2^f_θ + ½⌋) (θ's format); a regulation module tracks by
    x_0 = θ − θ_ref(k Ts) instead.
    """
    measured = source_sha256(_loop_module(module_dir, case))
    loop = prepare_loop(module_dir, case, duration)
    m = loop.module.module
    nr = len(m.references)          # the module's: the HELLO must agree
    with scratch_folder(PIL_PREFIX) as tmp:          # (and the folders of killed runs)
        # the session runs a private copy: a concurrent build into the build folder
        # cannot change the image under qemu
        private = Path(tmp) / f"{m.name}_fw.elf"
        cost, image = _pil_firmware(loop, module_dir, build_dir, board, private)
        advance, plant_name = loop.plant_stepper(plant)
        with PilSession(dataclasses.replace(image, elf=private, nr=nr),
                        expect=module_identity(m, board or load_board(DEFAULT_BOARD)),
                        timeout=timeout, retries=retries) as s:
            run = _target_run(loop, s, advance, fault_at, progress)
            sps = s.steps_per_second
    out = PilReport(_loop_report(loop, run))
    out.update({"board": image.board, "qemu_machine": s.transport.machine,
                "instructions_per_step": cost["instructions_per_step"],
                "instructions_per_observe": (cost.get("observe") or {}).get(
                    "instructions_per_call"),     # None: a full-state module
                "flash_bytes": image.flash_bytes, "ram_bytes": image.ram_bytes,
                "elf": str(image.elf), "hex": str(image.hex), "bin": str(image.bin),
                "target_steps_per_second": sps, "plant": plant_name})
    out.update(_link_report(s, loop.sample_time))
    if record:
        record_run(module_dir, "pil", out, loop.sample_time, measured)
    return out


def run_hil(module_dir: str | os.PathLike, *, port: str, baud: int = DEFAULT_BAUD,
            board: Board | None = None, case: str = "nm-tp", duration: float = 0.5,
            timeout: float = 0.5, startup_timeout: float = 5.0, retries: int = 3,
            plant: str = "auto", fault_at: dict | None = None,
            progress: Callable[[int, int], None] | None = None,
            record: bool = True) -> HilReport:
    """Hardware-in-the-loop: the closed loop of :func:`run_pil` with the controller on
    a board that already runs the module's PIL firmware, over a serial port.

    The host runs the plant (the compiled C plant, as PIL does), sends the quantised
    state each sample over ``port`` and checks each reply against the bit-exact model.
    Nothing is built or flashed: the board's HELLO must name the module, its model and
    its plan (and ``board``, when given), else the run stops before the first step.

    Parameters
    ----------
    module_dir : path
        The emitted dsp module the board runs.
    port : str
        The serial device (``/dev/ttyACM0``; qemu ``-serial pty``'s ``/dev/pts/N``).
    baud : int
        The firmware's ``PIL_BAUD`` (921600).
    board : Board, optional
        The board the firmware must have been built for (None: any, reported).
    timeout : float
        Seconds to wait for each reply before the frame is sent again.
    startup_timeout : float
        Seconds to wait for the answer to HELLO.
    retries : int
        Resends allowed per frame; ``retries + 1`` faults in a row end the run.
    case, duration, plant, fault_at, progress, record
        As :func:`run_pil` (the record is the manifest's ``hil``).

    Returns
    -------
    HilReport
        :func:`run_pil`'s loop and link figures (no build, so no image), and
        ``port``, ``baud``, ``wire_rate_hz`` (the lock-step exchanges per second the
        UART's bit rate allows: 10 bits per byte of a STEP frame and its reply),
        ``link_rate_hz`` (the lower of that and 1 / the 99th-percentile round trip:
        the highest sample rate the link sustains), ``controller_rate_hz`` (1/Ts),
        ``real_time`` and ``instructions_per_step`` (the manifest's count, when
        recorded).

    Raises
    ------
    PilError
        The port cannot be opened, no answer to HELLO, another module, model or plan
        on the board, or more faults in a row than ``retries`` (one line).
    """
    measured = source_sha256(_loop_module(module_dir, case))
    loop = prepare_loop(module_dir, case, duration)
    m = loop.module.module
    advance, plant_name = loop.plant_stepper(plant)
    with TargetSession(SerialTransport(port, baud), expect=module_identity(m, board),
                       timeout=timeout, startup_timeout=startup_timeout,
                       retries=retries) as s:
        run = _target_run(loop, s, advance, fault_at, progress)
    out = HilReport(_loop_report(loop, run))
    Ts = loop.sample_time
    link = _link_report(s, Ts)
    ny = m.observer.ny if m.has_observer else 0
    frame_bytes = 6 + 4 * (ny or m.nx + len(m.references))
    reply_bytes = 6 + (8 if s.info.cycle_counter else 4) + (4 * m.nx if ny else 0)
    wire = baud / (10.0 * (frame_bytes + reply_bytes))
    rate = min(wire, link["link_rate_hz"]) if link["link_rate_hz"] else None
    cost = _recorded_cost(m)
    out.update({"port": port, "baud": baud, "board": s.info.board, "plant": plant_name,
                "instructions_per_step": cost["instructions_per_step"] if cost else None})
    out.update(link)
    out.update({"wire_rate_hz": wire, "link_rate_hz": rate,
                "real_time": bool(rate and rate >= 1.0 / Ts)})
    if record:
        record_run(module_dir, "hil", out, Ts, measured)
    return out


def _us(seconds: float) -> str:
    return f"{seconds * 1e6:.0f} us" if seconds < 1e-3 else f"{seconds * 1e3:.3g} ms"


def _hz(rate: float) -> str:
    return f"{rate / 1e3:.3g} kHz" if rate >= 1e3 else f"{rate:.3g} Hz"


def _link_line(r: dict) -> str:
    """``link: 2 retries (timeout 1, corrupt reply 1); round trip median ...`` of a
    PIL or HIL report."""
    faults = ", ".join(f"{k} {v}" for k, v in sorted(r["faults"].items()))
    lat = r["latency_s"]
    trip = (f"; round trip median {_us(lat['median'])}, 99 % {_us(lat['p99'])}, max "
            f"{_us(lat['max'])}" if lat else "")
    stray = (f"; {r['stray_rejections']} stray CRC rejections ignored"
             if r.get("stray_rejections") else "")
    return (f"  link: {r['retries']} retries" + (f" ({faults})" if faults else "") + trip
            + stray)


_UNITS = {"theta": "rad", "omega": "rad/s", "current": "A"}


def _mismatch_lines(r: dict) -> list[str]:
    """The checks against the bit-exact model of a PIL or HIL report; of a module with
    a TP observer also the sensors, the x̂ words' mismatches and the estimation error."""
    if "xhat_mismatches" not in r:
        return [f"  mismatches vs bit-exact model: {r['mismatches']} (max |du| "
                f"{r['max_abs_du_lsb']} LSB)"]
    sn = r["sensors"]
    noise = (f", current noise {sn['current_noise']:g} A (seed {sn['seed']})"
             if sn["current_noise"] else "")
    return [f"  sensors: {', '.join(sn['measured'])} measured, one computation delay"
            f"{noise}; the target runs the observer",
            f"  mismatches vs bit-exact models: {r['u_mismatches']} in u, "
            f"{r['xhat_mismatches']} in the estimate words (max |du| "
            f"{r['max_abs_du_lsb']} LSB)",
            "  estimation error |x - xhat|, max / RMS: " + ", ".join(
                f"{n} {e['max']:.3g} / {e['rms']:.3g} {_UNITS[n]}"
                for n, e in sn["estimation_error"].items())]


def _loop_end_lines(r: dict) -> list[str]:
    """The plant's friction, the final state, the reference and the verdict of a PIL or
    HIL report."""
    return [f"  plant friction: {r['plant_friction']}",
            f"  final theta {r['final_state']['theta']:.6g} rad", *verdict_lines(r)]


class PilReport(dict):
    """The report of a PIL run (:func:`run_pil`): a dict of its figures (JSON-ready,
    the keys of :func:`run_pil`'s Returns), with the text ``tpgen pil`` prints."""

    #: The keys ``tpgen pil --json`` prints first.
    FIRST_KEYS = ("steps", "mismatches", "max_abs_du_lsb", "instructions_per_step",
                  "flash_bytes", "ram_bytes", "elf", "hex", "bin")

    def to_json(self) -> str:
        """The report as indented JSON, :attr:`FIRST_KEYS` first."""
        keys = self.FIRST_KEYS
        return json.dumps({k: self[k] for k in keys}
                          | {k: v for k, v in self.items() if k not in keys}, indent=2)

    def format(self) -> str:
        """The run, the mismatches, the step's cost and image size, the link, the final
        state and the verdict."""
        ips, ipo = self["instructions_per_step"], self.get("instructions_per_observe")
        obs = [] if ipo is None else [
            f"  observe: {ipo['min']}/{ipo['mean']:.1f}/{ipo['max']} instructions"]
        return "\n".join([
            f"PIL {self['case']} ({self['module']}) on {self['board']} (qemu "
            f"{self['qemu_machine']}): {self['steps']} steps, "
            f"{self['steps_per_second']:.0f} steps/s",
            *_mismatch_lines(self),
            f"  step: {ips['min']}/{ips['mean']:.1f}/{ips['max']} instructions; flash "
            f"{self['flash_bytes']} B, RAM {self['ram_bytes']} B", *obs,
            _link_line(self), *_loop_end_lines(self)])


class HilReport(dict):
    """The report of a HIL run (:func:`run_hil`): a dict of its figures (JSON-ready,
    the keys of :func:`run_hil`'s Returns), with the text ``tpgen hil`` prints."""

    def to_json(self) -> str:
        """The report as indented JSON."""
        return json.dumps(self, indent=2)

    def format(self) -> str:
        """The run, what the target says it runs, the mismatches, the target's cycles
        per step, the link and the rate it sustains, the final state and the verdict."""
        t, cyc = self["target"], self["target_cycles"]
        out = [f"HIL {self['case']} ({self['module']}) on {self['board']} over "
               f"{self['port']} ({self['baud']} baud): {self['steps']} steps, "
               f"{self['steps_per_second']:.0f} steps/s",
               f"  target: {t['module']} (model {t['model_sha256_prefix']}) on "
               f"{t['board']}, clock {t['clock']}, " + (
                   "cycle counter running" if self["cycle_counter"] else "no cycle counter"),
               *_mismatch_lines(self)]
        if self.get("target_boot_fault"):
            out.insert(2, "  the target's last run ended in a fault: "
                       + describe_fault_record(self["target_boot_fault"]))
        if cyc:
            out.append(f"  step on the target: {cyc['min']}/{cyc['mean']:.1f}/{cyc['max']} "
                       "cycles (min/mean/max, DWT, the call included)")
        out.append(_link_line(self))
        if self["link_rate_hz"]:
            out.append(f"  the link sustains {_hz(self['link_rate_hz'])} (1 / 99 % round "
                       f"trip, at most {_hz(self['wire_rate_hz'])} at {self['baud']} baud); "
                       f"the controller runs at {_hz(self['controller_rate_hz'])}: "
                       + ("real time" if self["real_time"]
                          else "not real time (host-clocked run)"))
        return "\n".join(out + _loop_end_lines(self))
