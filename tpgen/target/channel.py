"""Target stage: PIL/HIL frames over a link, and what the link did.

The layer between the bytes and the protocol: a :class:`FrameChannel` sends encoded
frames over a :class:`~tpgen.target.links.Transport` and receives the target's frames
by a deadline (through the codec's :class:`~tpgen.target.codec.FrameDecoder`), and it
holds the link's state: failed (why), closed, or in the middle of an exchange.  A
timeout or a damaged frame is a :class:`CurableFault` (a resend may cure it: the
protocol decides, :mod:`tpgen.target.protocol`); a dead link, an interrupted exchange
or a fault the protocol gives up on shuts the link down and raises
:class:`~tpgen.errors.PilError`.  :class:`LinkStats` are the link's figures: round
trips, the target's cycles, retries, faults, noise, steps.
"""

from __future__ import annotations

import contextlib
import math
import time
from array import array
from collections import Counter
from dataclasses import dataclass, field
from typing import Iterator, NoReturn

from ..errors import PilError
from .codec import CorruptFrame, FrameDecoder
from .links import LinkError, Transport

__all__ = ["FrameChannel", "LinkStats", "CurableFault"]

#: Bytes asked of the transport per read (a read returns what has arrived).
_RECV_CHUNK = 4096


@dataclass
class LinkStats:
    """What a session's link did, step by step.

    Attributes
    ----------
    rtt : array of float
        Round trip of every step [s]: its first transmission to its accepted reply
        (a retried step includes its waits).
    cycles : array of int
        Cycles of ``<name>_step`` reported by the target for every step (empty when
        the target has no running cycle counter).
    retries : int
        Frames sent again after a fault (STEP and STOP).
    faults : Counter
        The faults that caused them, by kind (``"timeout"``, ``"corrupt reply"``,
        ``"rejected: CRC mismatch"``, ...).
    noise_bytes : int
        Received bytes outside any valid frame (skipped while hunting the sync byte).
    duplicates : int
        Replies to resent frames that had already been answered (ignored).
    stray_rejections : int
        ERR_CRC replies naming no frame in flight (ignored): the target abandoned a
        false frame in the bytes of a damaged one, or a frame whose SEQ was damaged.
    hello_requests : int
        HELLO requests sent until the target answered.
    steps : int
        Steps the target answered.
    step_seconds : float
        Wall time spent stepping [s] (:attr:`steps_per_second`).
    """

    rtt: array = field(default_factory=lambda: array("d"))
    cycles: array = field(default_factory=lambda: array("L"))
    retries: int = 0
    faults: Counter = field(default_factory=Counter)
    noise_bytes: int = 0
    duplicates: int = 0
    stray_rejections: int = 0
    hello_requests: int = 0
    steps: int = 0
    step_seconds: float = 0.0

    @property
    def steps_per_second(self) -> float:
        """Steps per second of wall time spent stepping (0 before any)."""
        return self.steps / self.step_seconds if self.step_seconds > 0 else 0.0

    def latency(self) -> dict[str, float] | None:
        """Round trip [s]: ``median``, ``p99`` and ``max`` over the steps (None: none)."""
        if not len(self.rtt):
            return None
        v = sorted(self.rtt)
        n = len(v)
        p99 = v[min(n - 1, max(0, math.ceil(0.99 * n) - 1))]      # nearest rank
        return {"median": (v[(n - 1) // 2] + v[n // 2]) / 2, "p99": p99, "max": v[-1]}

    def cycle_stats(self) -> dict[str, float] | None:
        """Cycles of the step on the target: ``min``, ``mean``, ``max``, ``n`` (None:
        the target reported none)."""
        if not len(self.cycles):
            return None
        c = self.cycles
        return {"min": min(c), "mean": sum(c) / len(c), "max": max(c), "n": len(c)}

    def to_dict(self) -> dict:
        """JSON-friendly summary (no per-step arrays)."""
        return {"retries": self.retries, "faults": dict(self.faults),
                "noise_bytes": self.noise_bytes, "duplicates": self.duplicates,
                "stray_rejections": self.stray_rejections,
                "hello_requests": self.hello_requests, "latency_s": self.latency(),
                "target_cycles": self.cycle_stats()}


class CurableFault(Exception):
    """A fault a resend may cure: ``kind`` for the figures, ``message`` for the user."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind
        self.message = message


class FrameChannel:
    """Frames over a transport, and the state of the link.

    Parameters
    ----------
    transport : Transport
        The byte link (:mod:`tpgen.target.links`, or any object with its ``send``,
        ``recv`` and ``close``).

    Attributes
    ----------
    transport : Transport
    decoder : FrameDecoder
        The receive buffer.
    stats : LinkStats
        The link's figures.
    failed : str or None
        Why the link was shut down, after a failure.
    closed : bool
        True once :meth:`close` was called.
    """

    def __init__(self, transport: Transport) -> None:
        self.transport = transport
        self.decoder = FrameDecoder()
        self.stats = LinkStats()
        self.failed: str | None = None
        self.closed = False
        self._busy = False

    @property
    def in_sync(self) -> bool:
        """True when no exchange is under way and none has failed."""
        return not self._busy and self.failed is None

    def check_open(self) -> None:
        """PilError when the link can carry no frame: it failed or was closed."""
        if self.failed is not None:
            raise PilError(f"session is shut down after an earlier error: {self.failed}")
        if self.closed:
            raise PilError("session is closed")

    @contextlib.contextmanager
    def exchange(self) -> Iterator[None]:
        """One exchange with the target: anything but a PilError (Ctrl-C, a bug)
        aborts, so the transport never outlives an interrupted exchange."""
        self._busy = True
        try:
            yield
        except BaseException as exc:
            if not isinstance(exc, PilError):
                self.abort(f"interrupted by {type(exc).__name__}")
            raise
        finally:
            self._busy = False

    def send(self, data: bytes | bytearray) -> None:
        """Send ``data`` (nothing when empty); a dead link fails the channel."""
        if not data:
            return
        try:
            self.transport.send(data)
        except LinkError as exc:
            self._link_down(exc, exc.reason)

    def next_frame(self, deadline: float, what: str,
                   keep: bool = False) -> tuple[int, int, bytes]:
        """The next complete, CRC-valid frame received.

        Parameters
        ----------
        deadline : float
            A ``time.monotonic()`` value.
        what : str
            What is awaited, for the messages (``"reply to frame seq 3"``).
        keep : bool
            At the deadline keep the bytes of a frame still arriving (the handshake,
            whose replies carry the request's seq: a frame that straddles one wait is
            read in the next, such as the FAULT frame a target sends as it boots).

        Returns
        -------
        tuple
            ``(status, seq, payload)``.

        Raises
        ------
        CurableFault
            ``"timeout"`` at ``deadline`` (the buffer is then dropped unless ``keep``), or ``"corrupt
            reply"`` for a damaged frame (skipped).
        PilError
            The link died (the channel has failed).
        """
        budget = max(0.0, deadline - time.monotonic())
        while True:
            got = self._take(what)
            if got is not None:
                return got
            if time.monotonic() >= deadline:
                have, need = (len(self.decoder.buffer), "its") if keep else \
                    self.decoder.clear()
                raise CurableFault("timeout", f"timeout: no complete {what} within "
                                   f"{budget:.3g} s (frame lost, or target stalled); "
                                   f"{have} of {need} bytes received")
            try:
                self.decoder.feed(self.transport.recv(_RECV_CHUNK, deadline))
            except LinkError as exc:
                self._link_down(exc, f"{exc.reason} while waiting for {what}")

    def fail(self, msg: str) -> NoReturn:
        """Record the failure, close the transport and raise PilError(msg)."""
        self.abort(msg)
        raise PilError(msg)

    def abort(self, reason: str = "aborted") -> None:
        """Close the transport now, recording ``reason`` as the failure (unless an
        earlier failure is recorded)."""
        if self.failed is None:
            self.failed = reason
        self.transport.close()

    def close(self) -> None:
        """Close the transport; the channel carries no frame after it."""
        self.closed = True
        self.transport.close()

    def _take(self, what: str) -> tuple[int, int, bytes] | None:
        """The decoder's next frame; a damaged one is a CurableFault."""
        decoder = self.decoder
        try:
            return decoder.next_frame()
        except CorruptFrame as exc:
            raise CurableFault("corrupt reply", f"{exc} in {what}") from None
        finally:
            self.stats.noise_bytes = decoder.noise_bytes

    def _link_down(self, exc: LinkError, reason: str) -> NoReturn:
        if exc.exited:
            self.fail(f"{exc.exited} at step {self.stats.steps}: {reason}{exc.log}")
        self.fail(f"{reason} at step {self.stats.steps}")
