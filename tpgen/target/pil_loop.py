"""Verify stage: processor- and hardware-in-the-loop closed loops and the controller's cost
on the target.

:func:`run_pil` builds the firmware for an emitted dsp module, starts it in
``qemu-system-arm -M mps2-an386`` (:class:`tpgen.target.session.PilSession`) and closes the loop:
the host integrates the nonlinear plant (the compiled plant when a C compiler is there,
else Python RK4 — the same integrator), sends the quantised state every sample and
applies the u the Cortex-M4 computed. Every u is compared with the bit-exact model.
:func:`run_hil` runs the same loop (the same code) with a board that already runs the
firmware, over a serial port (:class:`tpgen.target.links.SerialTransport`) instead of
qemu's socket; both report the link's figures (retries, round trips, target cycles).
The cases are those of ``tpgen sil``: ``nm-tp``, ``nm-lf`` regulate to 0, ``step`` and
``ramp`` track the reference of :func:`tpgen.control.simulate.case_reference`, quantised
per sample as SIL does. A module with integral action receives that reference in every
STEP frame (``r = 0`` in the regulation cases, as the sweep does) and is checked against
the bit-exact sequence model with its integrator carried (:func:`tpgen.codegen.bitexact.run`);
a regulation module tracks with ``x[0] = θ − θ_ref``.

:func:`target_cost` counts the Cortex-M4 instructions of one ``<name>_step``
(:func:`tpgen.target.target_cost.count_step_instructions`) over a representative input set —
the published cases' sampled trajectories, random words in the declared ranges and the
extreme words — and :func:`record_cost` writes it, with the image footprint, into the
module's manifest.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import os
import sys
import tempfile
import time
from typing import Callable
from pathlib import Path

import numpy as np

from ..codegen import bitexact
from ..codegen.manifest import Module, ModuleError
from ..codegen.plan import FixedPointPlan
from ..control.design import Designed
from ..control.simulate import (REFERENCE_CASES, case_reference, plant_function, rk4,
                                rk4_substeps, run_case)
from ..errors import BuildError, OutputError
from ..util import failpoint
from ..verify.build import CACHE_KEY, LoadedModule, cache_errors
from ..verify.compiled import CompiledPlant, plant_module_dir
from ..verify.loop import LoopRun, closed_loop
from ..verify.sil import float_control_batch, sil_module
from ..verify.verdict import judge_module_run
from .firmware import (MODEL_HASH_BYTES, FirmwareImage, build_firmware,
                       check_firmware_module, check_timing, module_references)
from .boards import DEFAULT_BOARD, Board, board_names, load_board
from .cycles import cycles_record
from .links import DEFAULT_BAUD, SerialTransport
from .codec import ModuleIdentity
from .session import PilSession, TargetSession
from .target_cost import count_step_instructions

__all__ = ["PIL_CASES", "representative_inputs", "target_cost", "recorded_cost",
           "record_cost", "record_run", "run_record", "RUN_RECORD_KEYS", "source_sha256",
           "firmware_for", "timed_cost", "run_pil", "run_hil", "module_identity"]

PIL_CASES = ("nm-tp", "nm-lf") + REFERENCE_CASES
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
    refs = module_references(m)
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
    nr = len(module_references(m))
    X, R = W[:, :m.nx], W[:, m.nx:]
    if nr:
        r = count_step_instructions(m.dir, X.tolist(), references=R.tolist(),
                                    carry_state=True)
    else:
        r = count_step_instructions(m.dir, X.tolist())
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
    c = m.raw.get("cortex_m4")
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
        if m.raw.get(key) == entry:                  # recorded by a concurrent run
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
                   "steps_per_second", "final_abs_error")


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
        old = m.raw.get(kind)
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
    if "plan" not in m.raw:
        check_firmware_module(m, board=board)
        return None
    return _timed_cost(m, board)


def _timed_cost(m: Module, board: Board | None = None) -> dict:
    cost = _recorded_cost(m)
    if cost is not None and not isinstance(cost.get("cycles_per_step"), dict):
        cost = None                      # recorded before the worst-case cycles: count
    # the frame's words, SysTick reload, and without a record the loop overhead alone:
    # a sample time no step can fit is refused before the count (its 2 s runs)
    check_firmware_module(m, cost=cost is None, board=board)
    cost = cost or _target_cost(m)
    # the tick budget with the step's worst-case cycles on this board (its wait states)
    check_timing(m.sample_time_s, cost["cycles_per_step"], board=board)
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
    checked on it), the plan (NX, NR, sample period, the frac bits of x, r and u) and,
    when given, the board."""
    refs = module_references(m)
    sha = m.raw.get("model_sha256")
    nhex = 2 * MODEL_HASH_BYTES
    return ModuleIdentity(
        name=m.name, nx=m.nx, nr=len(refs),
        model_hash=sha[:nhex].lower() if isinstance(sha, str) and len(sha) >= nhex else None,
        sample_period_ns=m.sample_period_ns,
        x_frac=tuple(s.frac_bits for s in m.inputs), r_frac=tuple(s.frac_bits for s in refs),
        u_frac=m.output.frac_bits,
        board=board.name if isinstance(board, Board) else board)


@dataclasses.dataclass
class _Loop:
    """One case's closed loop around a module, as ``tpgen sil`` runs it, for a controller
    on a target: what it sends (the quantised state and reference words), and the check
    of every u against the bit-exact model afterwards."""

    module: LoadedModule          # the loaded module (sil_module)
    d: Designed                   # its design
    case: str
    steps: int
    nr: int
    ref: Callable[[float], float]  # theta_ref(t)
    x0: tuple
    RW: np.ndarray                # the reference words of every sample
    quantize: Callable

    @property
    def plan(self) -> FixedPointPlan:
        return self.module.module.plan

    def run(self, session: TargetSession, advance: Callable, faults: dict,
            progress: Callable[[int, int], None] | None) -> tuple[LoopRun, float]:
        """The loop with ``session.step`` as the controller; (LoopRun, wall seconds)."""
        sample = itertools.count()
        nr, RW = self.nr, self.RW

        def step(w):
            k = next(sample)
            return session.step(w, (int(RW[k]),) if nr else (), fault=faults.get(k))
        fu = 2.0 ** -self.plan.output.frac_bits
        t0 = time.perf_counter()
        run = closed_loop(step, advance, self.quantize, self.x0, self.steps, fu,
                          progress=progress, progress_every=500)
        return run, time.perf_counter() - t0

    def report(self, run: LoopRun, wall: float) -> dict:
        """Mismatches against the bit-exact model, the verdict, the final state."""
        plan, cfg, ref = self.plan, self.d.cfg, self.ref
        Ts = cfg.control.sample_time
        fu = 2.0 ** -plan.output.frac_bits
        X, XW, UW = run.x, run.x_words, run.u_words
        n = run.samples                       # < steps: stopped at a non-finite state
        steps, nr = self.steps, self.nr
        x = tuple(X[n])
        t = np.arange(steps + 1) * Ts
        R = np.array([ref(v) for v in t[:n + 1]])
        e = X[:n + 1, 0] - R
        law_in = np.column_stack([e[:n], X[:n, 1:]])
        zq = 2.0 ** -plan.inputs[-1].frac_bits
        zv = None
        if nr:
            ref_u, Z = bitexact.run(plan, XW, self.RW[:n])
            law_in = np.column_stack([law_in, Z * zq])
            # z before each sample (the sequence model's: the target's when no mismatch)
            zv = np.append(Z * zq, np.nan)
        else:
            ref_u = bitexact.step(plan, XW)
        du = np.abs(ref_u - UW)
        uf = float_control_batch(self.d.model, self.d.ctrl, law_in)
        tracking = self.case in REFERENCE_CASES
        verdict = judge_module_run(
            self.module.module, self.case, X[:n + 1], UW * fu, cfg.control.u_max,
            reference=R if tracking else None, z=zv,
            scale=max(abs(ref(steps * Ts)), abs(self.x0[0]), 1e-3) if tracking else None)
        mism = int(np.sum(du != 0))
        out = {"case": self.case, "module": self.module.name, "steps": steps,
               "mismatches": mism, "max_abs_du_lsb": int(du.max(initial=0)),
               "max_abs_du_float_v": float(np.max(np.abs(UW * fu - uf), initial=0.0)),
               "steps_per_second": steps / wall if wall > 0 else None, "wall_s": wall,
               "final_state": dict(zip(("theta", "omega", "current"), map(float, x))),
               "converged": verdict.passed,
               "convergence": None if verdict.passed else verdict.detail,
               "verdict": verdict.verdict, "loop": verdict.summary(),
               "pass": mism == 0 and verdict.passed}
        if nr or self.case in REFERENCE_CASES:          # beside the final state, as sil
            out.update({"reference": self.case, "final_theta_ref": float(ref(steps * Ts)),
                        "final_abs_error": float(abs(e[-1]))})
        if nr:
            out["final_integrator"] = (float(Z[n - 1] * 2.0 ** -plan.inputs[-1].frac_bits)
                                       if n else 0.0)
        return out


def _prepare_loop(module_dir: str | os.PathLike, case: str, duration: float) -> _Loop:
    if case not in PIL_CASES:
        raise ValueError(f"case: unknown PIL case {case!r}")
    module, d = sil_module(module_dir, case)
    plan = module.module.plan
    cfg = d.cfg
    Ts = cfg.control.sample_time
    steps = int(round(duration / Ts))
    ref, x0 = case_reference(cfg, case)
    nr = len(module_references(module.module))     # the module's: the HELLO must agree
    tracking = nr > 0 or case in REFERENCE_CASES
    RW = bitexact.to_words([ref(k * Ts) for k in range(steps)],
                           plan.inputs[plan.integral.error_of if nr else 0].frac_bits)
    q = bitexact.scalar_quantizer(plan)
    quantize = q
    if tracking and not nr:                      # a regulation module: x[0] = θ − θ_ref
        count = itertools.count()

        def quantize(x):
            return q((x[0] - ref(next(count) * Ts), x[1], x[2]))
    return _Loop(module=module, d=d, case=case, steps=steps, nr=nr, ref=ref, x0=x0, RW=RW,
                 quantize=quantize)


def _link_report(session, sample_time_s: float) -> dict:
    """The link's figures of a session: retries and their faults, round trips, the
    target's cycles per step (None: no cycle counter) and clock."""
    st = session.stats
    info = session.info
    out = {"retries": st.retries, "faults": dict(st.faults), "latency_s": st.latency(),
           "noise_bytes": st.noise_bytes, "duplicate_replies": st.duplicates,
           "target_cycles": st.cycle_stats(),
           "cycle_counter": bool(info.cycle_counter) if info else False,
           "target": None if info is None else {
               "board": info.board, "module": info.name, "model_sha256_prefix": info.model_hash,
               "clock_hz": info.clock_hz, "clock_status": info.clock_status,
               "clock": info.clock, "exits_on_stop": info.exits_on_stop},
           "target_bye": None if session.bye is None else session.bye._asdict(),
           "controller_rate_hz": 1.0 / sample_time_s}
    lat = out["latency_s"]
    out["link_rate_hz"] = 1.0 / lat["p99"] if lat and lat["p99"] > 0 else None
    return out


def run_pil(module_dir: str | os.PathLike, *, case: str = "nm-tp", duration: float = 0.5,
            build_dir: str | os.PathLike | None = None, timeout: float = 2.0,
            plant: str = "auto", fault_at: dict | None = None,
            progress: Callable[[int, int], None] | None = None,
            board: Board | None = None, retries: int = 3, record: bool = True) -> dict:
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
    fault_at : dict, optional
        ``{step_index: fault}`` frames to corrupt or drop (tests); see
        :data:`tpgen.target.protocol.FAULTS`.
    retries : int
        Resends allowed per frame after a lost, late or damaged frame or reply.
    record : bool
        Record the run in the module's manifest (``pil``, by case:
        :func:`record_run`), where ``tpgen report`` shows it.

    Returns
    -------
    dict
        ``steps, mismatches, max_abs_du_lsb`` (against the bit-exact model: for a module
        with integral action the sequence model, its integrator carried from z = 0),
        ``max_abs_du_float_v``, ``instructions_per_step``, ``flash_bytes``,
        ``ram_bytes``, ``elf``, ``hex``, ``bin``, ``steps_per_second``, ``final_state``,
        ``verdict`` and ``loop`` (:func:`tpgen.verify.verdict.judge`, as ``tpgen sil``:
        the verdict string and its figures), ``converged`` (the verdict passes) and
        ``convergence`` (None, or the verdict ``LIMIT CYCLE (…)``, …) and ``pass``
        (no mismatch and converged); the link's figures (``retries``, ``faults``,
        ``latency_s``, ``target_cycles``, ``target``, ``target_bye``). A tracking case
        or a module with integral action adds, as ``tpgen sil`` does, ``reference``
        (the case), ``final_theta_ref``, ``final_abs_error`` and, with integral action,
        ``final_integrator`` [rad s].

    Notes
    -----
    Each sample k sends the state words and, with integral action, the reference word
    r_k = sat32(⌊θ_ref(k Ts) · 2^f_θ + ½⌋) (θ's format); a regulation module tracks by
    x_0 = θ − θ_ref(k Ts) instead.
    """
    measured = source_sha256(Module.from_dir(module_dir, target="dsp"))
    loop = _prepare_loop(module_dir, case, duration)
    module = loop.module
    mdir = module.manifest_dir
    key = "build_dir"
    if build_dir is None and case != "nm-lf":      # beside the module, as tpgen firmware
        build_dir = default_build_dir(module_dir, module.name, board)
        key = "firmware build folder"
    b = board or load_board(DEFAULT_BOARD)
    with tempfile.TemporaryDirectory(prefix="tpgen-pil-") as tmp:
        # the session runs a private copy, taken under the build folder's lock: a
        # concurrent build into that folder cannot change the image under qemu
        private = Path(tmp) / f"{module.name}_fw.elf"
        cost = _timed_cost(module.module, board)    # refuses before the build
        image = firmware_for(mdir, build_dir, key=key, elf_copy=private, board=board)
        record_cost(mdir, cost, image)
        advance = _plant_stepper(loop.d.cfg, plant)
        with PilSession(dataclasses.replace(image, elf=private, nr=loop.nr),
                        expect=module_identity(module.module, b), timeout=timeout,
                        retries=retries) as s:
            run, wall = loop.run(s, advance, fault_at or {}, progress)
            sps = s.steps_per_second
    out = loop.report(run, wall)
    out.update({"board": image.board, "qemu_machine": s.transport.machine,
                "instructions_per_step": cost["instructions_per_step"],
                "flash_bytes": image.flash_bytes, "ram_bytes": image.ram_bytes,
                "elf": str(image.elf), "hex": str(image.hex), "bin": str(image.bin),
                "target_steps_per_second": sps,
                "plant": "compiled" if getattr(advance, "compiled", False) else "python-rk4"})
    out.update(_link_report(s, loop.d.cfg.control.sample_time))
    if record:
        record_run(module_dir, "pil", out, loop.d.cfg.control.sample_time, measured)
    return out


def run_hil(module_dir: str | os.PathLike, *, port: str, baud: int = DEFAULT_BAUD,
            board: Board | None = None, case: str = "nm-tp", duration: float = 0.5,
            timeout: float = 0.5, startup_timeout: float = 5.0, retries: int = 3,
            plant: str = "auto", fault_at: dict | None = None,
            progress: Callable[[int, int], None] | None = None,
            record: bool = True) -> dict:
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
    dict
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
    measured = source_sha256(Module.from_dir(module_dir, target="dsp"))
    loop = _prepare_loop(module_dir, case, duration)
    m = loop.module.module
    advance = _plant_stepper(loop.d.cfg, plant)
    transport = SerialTransport(port, baud)
    with TargetSession(transport, expect=module_identity(m, board), timeout=timeout,
                       startup_timeout=startup_timeout, retries=retries) as s:
        run, wall = loop.run(s, advance, fault_at or {}, progress)
    out = loop.report(run, wall)
    Ts = loop.d.cfg.control.sample_time
    link = _link_report(s, Ts)
    frame_bytes = 6 + 4 * (m.nx + loop.nr)
    reply_bytes = 6 + (8 if s.info.cycle_counter else 4)
    wire = baud / (10.0 * (frame_bytes + reply_bytes))
    rate = min(wire, link["link_rate_hz"]) if link["link_rate_hz"] else None
    cost = _recorded_cost(m)
    out.update({"port": port, "baud": baud, "board": s.info.board,
                "plant": "compiled" if getattr(advance, "compiled", False) else "python-rk4",
                "instructions_per_step": cost["instructions_per_step"] if cost else None})
    out.update(link)
    out.update({"wire_rate_hz": wire, "link_rate_hz": rate,
                "real_time": bool(rate and rate >= 1.0 / Ts)})
    if record:
        record_run(module_dir, "hil", out, Ts, measured)
    return out


def _plant_stepper(cfg, plant: str):
    if plant in ("auto", "compiled"):
        try:
            adv = CompiledPlant.load(plant_module_dir(cfg)).stepper()
            adv.compiled = True
            return adv
        except BuildError:                     # no C compiler: fall back unless forced
            if plant == "compiled":
                raise
    f = plant_function(cfg.servo)
    n = rk4_substeps(cfg.control.sample_time)
    h = cfg.control.sample_time / n

    def advance(x, u):
        return rk4(f, x[0], x[1], x[2], u, h, n)
    return advance
