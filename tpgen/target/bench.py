"""Target stage: the drive's bench mode seen from the host — set-points out, telemetry in.

A drive image built from a module whose ``[drive]`` table says ``bench = true``
(``firmware/bench.h``) takes a position set-point over its serial link and streams a
telemetry frame every ``telemetry_every`` control ticks (:mod:`tpgen.target.drive`).
This module is the host's side of that link:

* the frames: :func:`encode_setpoint` (``PIL_T_SETPOINT``: int32 target in encoder
  counts from the position at boot), :func:`tpgen.target.codec.encode_stop` (the
  outputs off until the next reset) and :func:`decode_telemetry` (``PIL_S_TELEMETRY``:
  the tick, the target, the slew-limited reference, the encoder count, the current
  code, the command word u, the estimate x̂ relative to the reference, the count at the
  encoder's last index edge and the index edges seen, and the flags);
* :class:`BenchScaling`: counts, codes and words to SI units, from the module and
  its drive plan — θ = count · q_θ, i = code · q_i, u = word · 2^−u_frac,
  x̂_j = word_j · 2^−frac_j (+ reference · q_θ for θ̂), the index at index_count · q_θ;
* :class:`BenchSession`: a set-point profile run over any transport
  (:class:`tpgen.target.links.Transport`: a serial port for ``tpgen bench --port``, the
  virtual board's USART for ``--vboard``), timed by the target's own tick counter, so
  a profile means the same on a board and on the emulator however fast it runs.
"""

from __future__ import annotations

import csv
import math
import struct
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

from ..codegen.manifest import Module
from ..errors import InputError
from .codec import (EXIT_MEANING, PIL_S_EXIT, PIL_S_FAULT, PIL_S_TELEMETRY, PIL_SYNC_H2T,
                    PIL_T_SETPOINT, CorruptFrame, FrameDecoder, decode_exit_frame,
                    decode_fault_record, describe_fault_record, encode_frame, encode_stop)
from .drive import DrivePlan
from .links import LinkError, Transport

__all__ = ["Telemetry", "decode_telemetry", "encode_setpoint", "BenchScaling",
           "BenchRecord", "BenchSession", "parse_setpoint", "FLAG_STOPPED"]

FLAG_DROPPED_MASK = 0x0000FFFF       # firmware/bench.h BENCH_FLAG_*
FLAG_REJECTED_SHIFT = 16
FLAG_STOPPED = 0x80000000
_FIXED_WORDS = 9     # tick, target, reference, count, code, u, index count, index seen, flags


@dataclass(frozen=True)
class Telemetry:
    """One ``PIL_S_TELEMETRY`` frame (``firmware/bench.h``), as the target sent it.

    ``tick``: the control ticks run when it was taken (the k-th tick's frame has
    ``tick`` k + 1); ``target``, ``reference``, ``count`` [encoder counts since boot];
    ``code``: the current code, the calibrated zero at 0; ``u`` and ``xhat``: the
    command word the tick wrote and the estimate it was computed from (θ̂ relative to
    ``reference``); ``dropped``, ``rejected``: frames not sent, set-points refused so
    far (saturating); ``stopped``: the host sent STOP; ``index_count`` [encoder counts
    since boot]: the count the encoder timer captured at the last index edge (0 before
    the first, and without an index, ``[drive] encoder_index``), ``index_seen``: the
    index edges read so far.
    """

    tick: int
    target: int
    reference: int
    count: int
    code: int
    u: int
    xhat: tuple[int, ...]
    dropped: int
    rejected: int
    stopped: bool
    index_count: int = 0
    index_seen: int = 0


def decode_telemetry(payload: bytes) -> Telemetry:
    """A telemetry frame's payload (its n_x from its length, ``4 (9 + n_x)`` bytes)."""
    n, rem = divmod(len(payload), 4)
    if rem or n < _FIXED_WORDS + 1:
        raise ValueError(f"a telemetry payload of {len(payload)} bytes: expected 4 (9 + nx)")
    tick, target, ref, count, code, u = struct.unpack_from("<I5i", payload)
    xhat = struct.unpack_from(f"<{n - _FIXED_WORDS}i", payload, 24)
    index_count, index_seen, flags = struct.unpack_from("<iII", payload, 4 * (n - 3))
    return Telemetry(tick=tick, target=target, reference=ref, count=count, code=code, u=u,
                     xhat=tuple(xhat), dropped=flags & FLAG_DROPPED_MASK,
                     rejected=(flags >> FLAG_REJECTED_SHIFT) & 0xFF,
                     stopped=bool(flags & FLAG_STOPPED), index_count=index_count,
                     index_seen=index_seen)


def encode_setpoint(seq: int, counts: int) -> bytearray:
    """Host-to-target ``PIL_T_SETPOINT``: ``A5 04 SEQ 04 target(int32 LE) CRC``."""
    return encode_frame(PIL_SYNC_H2T, PIL_T_SETPOINT, seq & 0xFF,
                        struct.pack("<i", int(counts)))


def parse_setpoint(text: str) -> tuple[float, float]:
    """``--setpoint`` ``RAD`` (at 0 s) or ``SECONDS:RAD``: ``(seconds, rad)``.

    Raises InputError naming ``--setpoint`` for anything else.
    """
    parts = text.split(":")
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        vals = []
    if len(vals) not in (1, 2) or not all(math.isfinite(v) for v in vals) or \
            (len(vals) == 2 and vals[0] < 0):
        raise InputError("--setpoint", f"{text!r}: expected RAD or SECONDS:RAD (finite, "
                         f"SECONDS >= 0)")
    return (0.0, vals[0]) if len(vals) == 1 else (vals[0], vals[1])


@dataclass(frozen=True)
class BenchScaling:
    """Counts, codes and words of the telemetry in SI units (see the module docstring)."""

    sample_time: float
    theta_quantum: float
    current_quantum: float
    u_frac: int
    x_names: tuple[str, ...]
    x_frac: tuple[int, ...]
    travel_counts: int
    telemetry_every: int

    @classmethod
    def of(cls, m: Module, plan: DrivePlan) -> "BenchScaling":
        """The scaling of module ``m``'s drive image with ``plan``.

        Raises InputError when the plan has no bench mode.
        """
        if not plan.bench:
            raise InputError("[drive] bench", f"{m.name}: the drive has no bench mode; "
                             f"set bench = true in the config's [drive] and emit again")
        op = m.observer
        return cls(sample_time=m.sample_time_s, theta_quantum=op.theta_quantum,
                   current_quantum=op.current_quantum, u_frac=m.output.frac_bits,
                   x_names=tuple(f.name for f in m.inputs),
                   x_frac=tuple(f.frac_bits for f in m.inputs),
                   travel_counts=plan.bench_travel_counts,
                   telemetry_every=plan.telemetry_every)

    def counts(self, theta: float) -> int:
        """A position [rad] in encoder counts, refused beyond the drive's travel."""
        c = round(theta / self.theta_quantum)
        if abs(c) > self.travel_counts:
            raise InputError("--setpoint", f"{theta:g} rad is {c} counts, beyond the drive's "
                             f"travel ±{self.travel_counts} (drive.bench_travel)")
        return c

    def row(self, s: Telemetry) -> dict[str, float]:
        """One frame in SI units: t [s] since boot, the positions [rad], i [A], u [V],
        the estimate (θ̂ absolute), and ``index`` [rad], the angle of the count at the
        last index edge (NaN, an empty CSV cell, before the first)."""
        q = self.theta_quantum
        out = {"t": s.tick * self.sample_time, "target": s.target * q,
               "reference": s.reference * q, "theta": s.count * q,
               "current": s.code * self.current_quantum, "u": math.ldexp(s.u, -self.u_frac)}
        for j, (name, frac) in enumerate(zip(self.x_names, self.x_frac)):
            v = math.ldexp(s.xhat[j], -frac)
            out[f"{name}_hat"] = v + s.reference * q if j == 0 else v
        out["index"] = s.index_count * q if s.index_seen else math.nan
        return out


@dataclass
class BenchRecord:
    """What a bench run received: the telemetry, the set-points sent, the target's
    EXIT or FAULT frames (``events``), the EXIT frame's status (``exit_status``, None
    while the target runs)."""

    scaling: BenchScaling
    samples: list[Telemetry] = field(default_factory=list)
    setpoints: list[tuple[float, float, int]] = field(default_factory=list)
    events: list[str] = field(default_factory=list)
    stopped_by_host: bool = False
    exit_status: int | None = None

    def rows(self) -> list[dict[str, float]]:
        return [self.scaling.row(s) for s in self.samples]

    def write_csv(self, path: str | Path) -> None:
        """The telemetry in SI units, a row per frame (``index`` empty before the first
        index edge)."""
        rows = [{k: "" if isinstance(v, float) and math.isnan(v) else v for k, v in r.items()}
                for r in self.rows()]
        with open(path, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(rows[0]) if rows else ["t"])
            w.writeheader()
            w.writerows(rows)

    def summary(self) -> dict[str, Any]:
        rows = self.rows()
        last = rows[-1] if rows else {}
        return {"frames": len(rows),
                "dropped": self.samples[-1].dropped if self.samples else 0,
                "rejected": self.samples[-1].rejected if self.samples else 0,
                "target": last.get("target"), "theta": last.get("theta"),
                "error": None if not rows else last["theta"] - last["target"],
                "peak_current": max((abs(r["current"]) for r in rows), default=None),
                "index_seen": self.samples[-1].index_seen if self.samples else 0,
                "index": None if not rows or math.isnan(last["index"]) else last["index"],
                "setpoints": [{"t": t, "rad": r, "counts": c} for t, r, c in self.setpoints],
                "events": list(self.events), "stopped": self.stopped_by_host}

    def format(self) -> str:
        d = self.summary()
        lines = [f"telemetry: {d['frames']} frames, {d['dropped']} dropped; "
                 f"{len(d['setpoints'])} set-points sent, {d['rejected']} refused"]
        if d["frames"]:
            lines.append(f"last: target {d['target']:.6g} rad, theta {d['theta']:.6g} rad "
                         f"(error {d['error']:+.3g} rad); peak current {d['peak_current']:.3g} A")
        if d["index_seen"]:
            lines.append(f"index: {d['index']:.6g} rad (count {self.samples[-1].index_count}"
                         f"), {d['index_seen']} edges seen")
        lines += [f"target: {e}" for e in d["events"]]
        if d["stopped"]:
            lines.append("outputs off (STOP sent): reset the board to drive again")
        return "\n".join(lines)


class BenchSession:
    """The bench protocol over ``transport`` (see the module docstring).

    ``timeout``: the longest wait [s, wall clock] for the next frame; a silent link is
    a :class:`~tpgen.target.links.LinkError`.
    """

    def __init__(self, transport: Transport, scaling: BenchScaling, *,
                 timeout: float = 5.0) -> None:
        self.transport, self.scaling, self.timeout = transport, scaling, timeout
        self.decoder = FrameDecoder()
        self._seq = 0

    def setpoint(self, theta: float) -> int:
        """Send the set-point ``theta`` [rad]; returns it in counts."""
        c = self.scaling.counts(theta)
        self.transport.send(encode_setpoint(self._seq, c))
        self._seq += 1
        return c

    def stop(self) -> None:
        """The outputs off (MOE = 0) until the board's next reset."""
        self.transport.send(encode_stop(self._seq & 0xFF))
        self._seq += 1

    def next_frame(self) -> tuple[int, bytes]:
        """The next valid frame from the target: ``(status, payload)``."""
        deadline = time.monotonic() + self.timeout
        while True:
            try:
                f = self.decoder.next_frame()
            except CorruptFrame:
                continue
            if f is not None:
                return f[0], f[2]
            data = self.transport.recv(256, deadline)
            if not data and time.monotonic() >= deadline:
                raise LinkError(f"no frame from the drive in {self.timeout:g} s (is it a "
                                f"bench image, the port and the baud right?)")
            self.decoder.feed(data)

    def run(self, profile: Sequence[tuple[float, float]], duration: float, *,
            hold: bool = False) -> BenchRecord:
        """Send each ``(seconds, rad)`` of ``profile`` when the target's time since the
        first frame reaches ``seconds``; record the telemetry for ``duration`` s of the
        target's time, then (unless ``hold``) send STOP. An EXIT frame ends the run."""
        rec = BenchRecord(self.scaling)
        todo = sorted(profile)
        t0 = None
        while True:
            kind, payload = self.next_frame()
            if kind in (PIL_S_EXIT, PIL_S_FAULT):
                rec.events.append(_describe(kind, payload))
                if kind == PIL_S_EXIT:
                    rec.exit_status = decode_exit_frame(payload)["status"]
                    return rec
                continue
            if kind != PIL_S_TELEMETRY:
                continue
            s = decode_telemetry(payload)
            rec.samples.append(s)
            t0 = s.tick if t0 is None else t0
            now = (s.tick - t0) * self.scaling.sample_time
            while todo and todo[0][0] <= now:
                t, rad = todo.pop(0)
                rec.setpoints.append((t, rad, self.setpoint(rad)))
            if now >= duration:
                break
        if not hold:
            self.stop()
            rec.stopped_by_host = True
        return rec


def _describe(kind: int, payload: bytes) -> str:
    """An EXIT or FAULT frame in one line (the codec's decoders)."""
    if kind == PIL_S_EXIT:
        status = decode_exit_frame(payload)["status"]
        return f"EXIT status {status}: {EXIT_MEANING.get(status, 'unknown')}"
    return "FAULT record of the last run: " + describe_fault_record(decode_fault_record(payload))
