"""Target stage: the host side of the PIL/HIL frame protocol (v4), over any link.

The host is the clock: one STEP frame is one sample.  The protocol is a state machine
over a :class:`~tpgen.target.channel.FrameChannel` (frames over a
:class:`~tpgen.target.links.Transport`), speaking the frames of
:mod:`tpgen.target.codec`, in four pieces with one job each:

* the handshake (:func:`request_hello`, :func:`stop_session`): the host opens a
  session with a HELLO request, which the target answers with who it is
  (:class:`~tpgen.target.codec.TargetInfo`), compared with the module the host runs
  (:class:`~tpgen.target.codec.ModuleIdentity`); STOP is answered with BYE (steps,
  rejected, replayed) and ends the session;
* windowed stepping (:class:`StepWindow`): sequence numbers, up to a window of STEP
  frames in flight, the checks of every reply, and resending (go-back-N): a STEP that
  repeats one of the last executed sequence numbers is answered again from the
  target's reply cache without stepping the controller, so the host may resend a
  frame whose reply was lost, corrupt or late;
* fault injection for tests (:data:`FAULTS`, :func:`first_transmission`);
* the link's figures (:class:`~tpgen.target.channel.LinkStats`).

A target whose HELLO has NY > 0 runs a TP observer: :meth:`PilProtocol.sense` sends
it the raw sensor words and returns the command and the estimate of its OK reply;
:meth:`PilProtocol.step` sends the state words of a full-state target.

:class:`PilProtocol` puts them together.  A failure it cannot recover from -- a
fault repeated more than ``retries`` times in a row, a rejected or impossible reply,
a dead link (:class:`~tpgen.target.links.LinkError`) -- raises :class:`PilError`; the
transport is then closed.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import replace
from typing import Iterable, Sequence

from ..errors import PilError
from .channel import CurableFault, FrameChannel, LinkStats
from .codec import (CURABLE_REJECTIONS, MAX_REPLY_BYTES, PIL_BYE_BYTES, PIL_HEADER_BYTES,
                    PIL_S_BYE, PIL_S_ERR_CRC, PIL_S_EXIT, PIL_S_FAULT,
                    PIL_S_HELLO, PIL_S_OK, REJECTION_NAMES, Bye, FrameDecoder,
                    ModuleIdentity, TargetInfo, decode_bye, decode_exit_frame,
                    decode_fault_record, decode_ok,
                    decode_ok_estimate, describe_exit_frame, describe_rejection,
                    encode_hello, encode_step, encode_stop, hello_mismatch, max_window,
                    ok_lengths, restamp)
from .links import Transport

__all__ = [
    "PilError",
    "PilProtocol",
    "StepWindow",
    "FAULTS",
    "first_transmission",
    "request_hello",
    "stop_session",
]

#: HELLO requests are repeated after these waits [s] (then every last one) until the
#: startup timeout: a target that was still booting, or a lost request or reply.
_HELLO_WAITS = (0.05, 0.1, 0.2, 0.4, 0.8)


# ---- fault injection (tests) -------------------------------------------------------
#: Fault-injection modes of :meth:`PilProtocol.step` (and
#: :meth:`tpgen.target.session.TargetSession.step`), for tests; each applies to the
#: frame's first transmission (a resend is clean): ``"corrupt"``: flip a payload bit
#: after the CRC is computed (the target rejects it); ``"drop"``: do not send the
#: frame (the reply times out); ``"truncate"``: send only the first half of the
#: frame (timeout); ``"bad_seq"``: send with the wrong sequence number (the target
#: rejects it); ``"corrupt_reply"``: flip a bit of the received reply before checking
#: it (the host's CRC check catches it).
FAULTS = frozenset({"corrupt", "drop", "truncate", "bad_seq", "corrupt_reply"})


def first_transmission(fault: str, frame: bytearray, decoder: FrameDecoder) -> bytearray:
    """The bytes of a stamped STEP ``frame``'s first transmission with ``fault`` applied.

    Parameters
    ----------
    fault : str
        One of :data:`FAULTS`.
    frame : bytearray
        The frame as it will be resent (kept clean: the result is a copy).
    decoder : FrameDecoder
        The receive buffer; ``"corrupt_reply"`` arms its ``corrupt_next``.

    Returns
    -------
    bytearray
        What to send instead of ``frame`` (empty: ``"drop"``).
    """
    decoder.corrupt_next = fault == "corrupt_reply"
    bad = bytearray(frame)
    if fault == "bad_seq":
        return restamp(bad, frame[2] + 1)
    if fault == "corrupt":
        bad[PIL_HEADER_BYTES] ^= 0x01
    elif fault == "truncate":
        bad = bad[: len(bad) // 2]
    elif fault == "drop":
        bad = bytearray()
    return bad


def _check_fault(fault: str | None) -> None:
    if fault is not None and fault not in FAULTS:
        raise ValueError(f"fault must be one of {sorted(FAULTS)}, got {fault!r}")


# ---- the arguments of a step -------------------------------------------------------
def _check_kind(info: TargetInfo, sensors: bool) -> None:
    """ValueError when the STEP's words are not what the target reads: the sensor words
    (``sense``) of a target with a TP observer (HELLO NY > 0), else the state (``step``)."""
    if info.ny and not sensors:
        raise ValueError(f"the target runs a TP observer: it reads {info.ny} sensor "
                         "words per STEP (sense()), not the state")
    if sensors and not info.ny:
        raise ValueError("the target reads the state (no observer): use step()")


def _check_words(x: Sequence[int], r: Sequence[int], info: TargetInfo) -> None:
    if info.ny:
        if len(x) != info.ny:
            raise ValueError(f"expected {info.ny} sensor words, got {len(x)}")
    elif len(x) != info.nx:
        raise ValueError(f"expected {info.nx} state values, got {len(x)}")
    if len(r) != info.nr:
        raise ValueError(f"expected {info.nr} reference values, got {len(r)}")


def _checked(xs: Iterable[Sequence[int]], rs: Iterable[Sequence[int]] | None,
             info: TargetInfo) -> list[tuple[Sequence[int], Sequence[int]]]:
    """The (x, r) rows of a run; ``rs`` None: no reference (a regulation target)."""
    xs = list(xs)
    rs = [()] * len(xs) if rs is None else list(rs)
    if len(rs) != len(xs):
        raise ValueError(f"{len(xs)} state vectors but {len(rs)} references")
    for x, r in zip(xs, rs):
        _check_words(x, r, info)
    return list(zip(xs, rs))


# ---- the handshake -------------------------------------------------------------------
def request_hello(channel: FrameChannel, timeout: float,
                  faults: list[bytes] | None = None) -> TargetInfo:
    """Send HELLO requests until the target answers; its answer, read.

    A FAULT frame received meanwhile (a target that boots after a fault reports its
    record first, ``firmware/pil_frame.c``) is appended to ``faults``; an EXIT frame
    (the target stopped: the fallback clock, a latched drive) fails the channel with
    its status.

    The requests are repeated (after 0.05, 0.1, 0.2, 0.4, 0.8 s, then every 0.8 s): a
    target still booting, or a request or reply lost, is no failure until
    ``timeout``.  Only the answer to the latest request counts.

    Parameters
    ----------
    channel : FrameChannel
        Called inside one of its exchanges.
    timeout : float
        Seconds to wait for an answer.

    Returns
    -------
    TargetInfo

    Raises
    ------
    PilError
        No answer in time, or a malformed one (the channel has failed).
    """
    end = time.monotonic() + timeout
    k = 0
    while True:
        seq = (0x40 + k) & 0xFF
        channel.send(encode_hello(seq))
        channel.stats.hello_requests += 1
        wait = _HELLO_WAITS[min(k, len(_HELLO_WAITS) - 1)]
        got = _await_hello(channel, seq, min(end, time.monotonic() + wait), faults)
        if got is not None:
            break
        if time.monotonic() >= end:
            channel.fail(f"timeout: no reply to HELLO within {timeout:.3g} s "
                         f"({k + 1} requests sent): is the firmware running, with "
                         "the PIL HAL, at this baud rate?")
        k += 1
    try:
        return TargetInfo.from_payload(got)
    except PilError as exc:
        channel.fail(str(exc))


def _await_hello(channel: FrameChannel, seq: int, deadline: float,
                 faults: list[bytes] | None = None) -> bytes | None:
    """The payload of the HELLO answering request ``seq`` (None: not before
    ``deadline``); a FAULT frame meanwhile goes to ``faults``, an EXIT frame fails the
    channel, everything else is dropped."""
    while True:
        try:
            kind, rseq, payload = channel.next_frame(deadline, "HELLO", keep=True)
        except CurableFault:
            if time.monotonic() >= deadline:
                return None                          # a frame still arriving is kept
            continue                                 # a damaged frame: wait on
        if kind == PIL_S_HELLO and rseq == seq:
            return payload
        if kind == PIL_S_FAULT and faults is not None:
            faults.append(payload)
        elif kind == PIL_S_EXIT:
            channel.fail(f"the target stopped before its HELLO: "
                         f"{describe_exit_frame(payload)}")


def stop_session(window: StepWindow, timeout: float) -> Bye:
    """Send STOP and read the firmware's BYE (STOP is sent again after a lost or
    corrupt BYE, as often as the window's ``retries`` allow: the target answers it
    again).

    Parameters
    ----------
    window : StepWindow
        The session's stepping (its next SEQ, what was resent, its retries).
    timeout : float
        Seconds to wait for BYE.

    Returns
    -------
    Bye

    Raises
    ------
    PilError
        No BYE in time or the link died (the transport is closed), or another
        well-formed reply (the link stays up).
    """
    channel = window.channel
    seq = window.seq
    failures = 0
    with channel.exchange():
        while True:
            channel.send(encode_stop(seq))
            try:
                kind, _, payload = _await_bye(window, seq, time.monotonic() + timeout)
                break
            except CurableFault as f:
                failures += 1
                window.count_fault(f, failures, 1)
    if kind != PIL_S_BYE or len(payload) != PIL_BYE_BYTES:
        raise PilError(f"expected BYE, got status 0x{kind:02X}")
    return decode_bye(payload)


def _await_bye(window: StepWindow, seq: int, deadline: float) -> tuple[int, int, bytes]:
    """The reply to STOP ``seq``, past stale duplicates of resent STEPs and ERR_CRCs
    naming another SEQ (a false frame's, or a damaged SEQ's: the STOP is then resent
    after the timeout); CurableFault for a lost or damaged STOP or BYE."""
    channel = window.channel
    while True:
        kind, rseq, payload = channel.next_frame(deadline, "BYE")
        if kind == PIL_S_EXIT and len(payload) == 16:
            channel.fail(f"the firmware stopped: {describe_exit_frame(payload)}")
        if (kind == PIL_S_OK or kind in CURABLE_REJECTIONS) and rseq != seq \
                and window.resent(rseq):
            channel.stats.duplicates += 1            # a late reply to a resent STEP
            continue
        if kind == PIL_S_ERR_CRC:
            if rseq == seq:
                raise CurableFault("rejected: CRC mismatch",
                                   describe_rejection(kind, rseq, payload))
            channel.stats.stray_rejections += 1      # no STOP of ours: see _other_reply
            continue
        return kind, rseq, payload


# ---- windowed stepping ----------------------------------------------------------------
class _Pending:
    """A STEP frame in flight: its sequence number, bytes and first transmission."""

    __slots__ = ("seq", "frame", "t0")

    def __init__(self, seq: int, frame: bytearray, t0: float) -> None:
        self.seq = seq
        self.frame = frame
        self.t0 = t0


class StepWindow:
    """STEP frames in flight over a channel, and their replies, in order.

    Up to ``window`` frames are in flight at once; every reply is checked.  A fault --
    a reply lost, late (none within ``timeout``), corrupt or out of sequence, a frame
    the target rejected as damaged (CRC) or out of sequence -- is cured by sending
    the frames in flight again with the same sequence numbers (go-back-N); ``retries
    + 1`` faults in a row, or a reply that cannot be right (another status, a rejected
    length or type, no session, a stopped firmware), fail the channel.  An ERR_CRC
    naming no frame in flight is ignored (``stats.stray_rejections``): the target sends
    one for a false frame in the bytes of a damaged one, or for a frame whose SEQ byte
    was damaged, and the frames in flight are still answered, or time out.

    Parameters
    ----------
    channel : FrameChannel
    timeout : float
        Seconds to wait for each reply.
    retries : int
        Resends allowed per frame.

    Attributes
    ----------
    seq : int
        The sequence number of the next new frame.
    """

    def __init__(self, channel: FrameChannel, *, timeout: float, retries: int) -> None:
        self.channel = channel
        self.timeout = timeout
        self.retries = retries
        self.seq = 0
        self._sends = [0] * 256        # transmissions of each recent SEQ (duplicates)
        self._ok_len = min(ok_lengths())
        self._estimate = 0             # x̂ words in an OK (a target with an observer)
        self._flight: deque[_Pending] = deque()   # the frames in flight (transfer)

    def restart(self, cycle_counter: bool, estimate_words: int = 0) -> None:
        """A new session: SEQ from 0, nothing sent; OK replies carry the cycles when
        the target's ``cycle_counter`` runs, and ``estimate_words`` words of x̂ (a
        target with a TP observer: NX)."""
        self.seq = 0
        self._sends = [0] * 256
        lens = sorted(ok_lengths(estimate_words))
        self._ok_len = lens[1] if cycle_counter else lens[0]
        self._estimate = int(estimate_words)

    def resent(self, seq: int) -> bool:
        """Was the recent frame ``seq`` sent more than once (a reply may be a duplicate)?"""
        return self._sends[seq] > 1

    def count_fault(self, fault: CurableFault, failures: int, resends: int) -> None:
        """Count ``fault``, the ``failures``-th in a row, cured by ``resends`` frames
        sent again; more than ``retries`` in a row fail the channel."""
        stats = self.channel.stats
        stats.faults[fault.kind] += 1
        if failures > self.retries:
            self.channel.fail(fault.message if self.retries == 0 else
                              f"{fault.message}; gave up after {failures} failures in a row")
        stats.retries += resends

    def transfer(self, frames: deque[bytearray], window: int, fault: str | None) -> list[int]:
        """Send ``frames`` with up to ``window`` in flight and collect their replies'
        ``u`` in order (``fault``: injected into the first frame's first transmission);
        of a target with a TP observer, ``(u, xhat)`` each."""
        out: list = []
        pending: deque[_Pending] = deque()
        self._flight = pending
        failures = 0
        stats = self.channel.stats
        clock = time.perf_counter
        while frames or pending:
            if frames and len(pending) < window:
                fault = self._fill(frames, pending, window, fault)
            head = pending[0]
            try:
                u, cycles = self._await_ok(head.seq)
            except CurableFault as f:
                failures += 1
                self.count_fault(f, failures, len(pending))
                self._resend(pending)
                continue
            failures = 0
            pending.popleft()
            out.append(u)
            stats.rtt.append(clock() - head.t0)
            if cycles is not None:
                stats.cycles.append(cycles)
            stats.steps += 1
        return out

    def _fill(self, frames: deque[bytearray], pending: deque[_Pending], window: int,
              fault: str | None) -> str | None:
        """Stamp and send new frames until ``window`` are in flight, in one burst; the
        fault not yet injected (None once it was)."""
        burst = bytearray()
        now = time.perf_counter()
        while frames and len(pending) < window:
            fr = frames.popleft()
            pending.append(_Pending(self._stamp(fr), fr, now))
            if fault is not None:            # the first transmission only
                burst += first_transmission(fault, fr, self.channel.decoder)
                fault = None
            else:
                burst += fr
        self.channel.send(burst)
        return fault

    def _resend(self, pending: deque[_Pending]) -> None:
        """Send every frame in flight again, in one burst (go-back-N).

        The same bytes again, without a preamble: both receivers search the bytes of a
        frame they dropped again from the byte after its sync byte, and a false frame
        that overlaps a resend cannot have a byte of the resend in its header, so one
        damaged byte cannot make the resend fail the same way twice
        (``firmware/README.md``, "Resynchronisation")."""
        burst = bytearray()
        for p in pending:
            self._sends[p.seq] += 1
            burst += p.frame
        self.channel.send(burst)

    def _stamp(self, frame: bytearray) -> int:
        """Number a new STEP frame with the next SEQ; the SEQ."""
        seq = self.seq
        if frame[2] != seq:                     # encoded for another SEQ
            restamp(frame, seq)
        self._sends[seq] = 1
        self._sends[(seq + 32) & 0xFF] = 0      # forget the SEQ's use 256 frames ago
        self.seq = (seq + 1) & 0xFF
        return seq

    def _await_ok(self, seq: int) -> tuple:
        """The head's OK reply ``(u, cycles)`` (a target with a TP observer: ``((u,
        xhat), cycles)``); CurableFault for what a resend may cure, PilError (link
        closed) for what it cannot."""
        channel = self.channel
        deadline = time.monotonic() + self.timeout
        what = f"reply to frame seq {seq}"
        while True:
            kind, rseq, payload = channel.next_frame(deadline, what)
            if rseq == seq and kind == PIL_S_OK:
                if len(payload) == self._ok_len and self._estimate:
                    u, xhat, cycles = decode_ok_estimate(payload, self._estimate)
                    return (u, xhat), cycles
                if len(payload) == self._ok_len:
                    return decode_ok(payload)
                channel.fail(f"unexpected reply status 0x{kind:02X} with {len(payload)} "
                             f"bytes to frame seq {seq}")
            self._other_reply(seq, kind, rseq, payload)

    def _other_reply(self, seq: int, kind: int, rseq: int, payload: bytes) -> None:
        """A well-formed reply that is not the OK the head waits for: ignore a stale
        duplicate (a reply to a frame sent more than once), else a fault or a failure."""
        channel = self.channel
        if kind == PIL_S_EXIT and len(payload) == 16:
            channel.fail(f"the firmware stopped: {describe_exit_frame(payload)}")
        if (rseq != seq and self.resent(rseq)
                and (kind == PIL_S_OK or kind in CURABLE_REJECTIONS)):
            channel.stats.duplicates += 1
            return
        if kind == PIL_S_ERR_CRC and all(p.seq != rseq for p in self._flight):
            # no frame in flight has this SEQ: the target abandoned a false frame (a
            # header in the bytes of a damaged frame) or a frame whose SEQ byte was
            # damaged; the frames in flight are still answered, or time out
            channel.stats.stray_rejections += 1
            return
        if kind in REJECTION_NAMES:
            msg = describe_rejection(kind, rseq, payload)
            if kind in CURABLE_REJECTIONS:
                raise CurableFault(f"rejected: {REJECTION_NAMES[kind]}", msg)
            channel.fail(msg)
        if kind == PIL_S_OK:
            raise CurableFault("out of sequence",
                               f"out-of-sequence reply: expected seq {seq}, got {rseq}")
        channel.fail(f"unexpected reply status 0x{kind:02X} with {len(payload)} bytes "
                     f"to frame seq {seq}")


# ---- the protocol ------------------------------------------------------------------
class PilProtocol:
    """The host side of the PIL/HIL frame protocol (v4) over any :class:`Transport`:
    the handshake, windowed stepping and fault injection over one
    :class:`~tpgen.target.channel.FrameChannel`.

    A fault is cured by sending the frames in flight again (:class:`StepWindow`).
    ``retries + 1`` faults in a row, a reply that cannot be right, a dead link, and any
    other exception in the middle of an exchange (``KeyboardInterrupt``, a bug) close
    the transport; a failure of the protocol raises :class:`PilError`, and every later
    call raises too.

    Parameters
    ----------
    transport : Transport
        The byte link (:mod:`tpgen.target.links`, or any object with its ``send``,
        ``recv`` and ``close``).
    timeout : float
        Seconds to wait for each reply before declaring the frame lost.
    retries : int
        Resends allowed per frame (0: the first fault ends the session).

    Attributes
    ----------
    info : TargetInfo or None
        The firmware's HELLO, once :meth:`hello` has read it.
    bye, boot_fault : Bye or None, dict or None
        What the firmware counted, from its BYE frame; the fault record it reported at
        boot (its last run's, :func:`~tpgen.target.codec.decode_fault_record`).
    channel : FrameChannel
        The frames over the transport, and the link's state.
    window : StepWindow
        The STEP frames in flight.
    """

    def __init__(self, transport: Transport, *, timeout: float = 2.0, retries: int = 0) -> None:
        if timeout <= 0:
            raise ValueError("timeouts must be positive")
        if int(retries) != retries or retries < 0:
            raise ValueError(f"retries must be a non-negative integer, got {retries!r}")
        self.transport, self.timeout, self.retries = transport, float(timeout), int(retries)
        self.info: TargetInfo | None = None
        self.bye: Bye | None = None
        self.boot_fault: dict[str, int] | None = None
        self.channel = FrameChannel(transport)
        self.window = StepWindow(self.channel, timeout=self.timeout, retries=self.retries)

    @property
    def stats(self) -> LinkStats:
        """Round trips, cycles, retries and faults."""
        return self.channel.stats

    @property
    def failed(self) -> str | None:
        """Why the link was shut down, after a failure."""
        return self.channel.failed

    @property
    def closed(self) -> bool:
        """True once :meth:`close` was called."""
        return self.channel.closed

    @property
    def steps(self) -> int:
        """Number of successful steps so far."""
        return self.channel.stats.steps

    @property
    def steps_per_second(self) -> float:
        """Successful steps per second of wall time spent in :meth:`step` / :meth:`run`."""
        return self.channel.stats.steps_per_second

    @property
    def in_sync(self) -> bool:
        """True when no exchange is under way and none has failed (a STOP can be sent)."""
        return self.channel.in_sync

    def hello(self, timeout: float, *, expect: ModuleIdentity | None = None,
              nx: int | None = None, name: str | None = None,
              nr: int | None = None) -> TargetInfo:
        """Open a session: HELLO (:func:`request_hello`), and its answer checked
        against the host's module (:func:`~tpgen.target.codec.hello_mismatch`).

        Parameters
        ----------
        timeout : float
            Seconds to wait for an answer.
        expect : ModuleIdentity, optional
            What the target must run.
        nx, name, nr : optional
            Shorthands that fill the same fields of ``expect``.

        Returns
        -------
        TargetInfo
            Also kept as :attr:`info`.

        Raises
        ------
        PilError
            No answer in time, or a protocol version, module, model or plan that
            disagrees (the message names both sides).
        """
        want = replace(expect or ModuleIdentity(), **{k: v for k, v in (
            ("nx", nx), ("name", name), ("nr", nr)) if v is not None})
        faults: list[bytes] = []
        with self.channel.exchange():
            info = request_hello(self.channel, timeout, faults)
            self.boot_fault = decode_fault_record(faults[-1]) if faults else None
            problem = hello_mismatch(info, want)
            if problem is not None:
                self.info = info
                self.channel.fail(problem)
        self.info = info
        est = info.nx if info.ny else 0
        self.window.restart(info.cycle_counter, est)
        self.channel.decoder.ok_lengths = ok_lengths(est)
        self.channel.decoder.max_len = max(MAX_REPLY_BYTES, *ok_lengths(est))
        return info

    def step(self, x: Sequence[int], r: Sequence[int] = (), *,
             fault: str | None = None) -> int:
        """Run one control period on the target.

        Parameters
        ----------
        x : sequence of int
            State in the controller's Q formats (``NX`` int32 values).
        r : sequence of int
            Reference (``NR`` int32 values: ``theta_ref`` in theta's format for a module
            with integral action; empty for a regulation module).
        fault : str, optional
            Fault injection for tests, one of :data:`FAULTS`, applied to the frame's
            first transmission: with ``retries`` the step recovers, without it ends in
            :class:`PilError` and a closed transport.

        Returns
        -------
        int
            The controller output ``u`` (Q format of the output).

        Raises
        ------
        PilError
            More faults in a row than ``retries`` allows, a reply that cannot be
            right, or the link died.
        ValueError
            ``x`` or ``r`` has the wrong length or a value outside int32, or
            ``fault`` is unknown (the link stays up).
        """
        return self._exchange(x, r, fault, sensors=False)

    def sense(self, y: Sequence[int], *, fault: str | None = None
              ) -> tuple[int, tuple[int, ...]]:
        """Run one control period on a target with a TP observer (HELLO NY > 0).

        Parameters
        ----------
        y : sequence of int
            The raw sensor words of this sample (``NY`` int32: the encoder count and
            the ADC code, in the order of the module's ``measured``).
        fault : str, optional
            As :meth:`step`.

        Returns
        -------
        (u, xhat) : tuple
            The command applied over this sample (computed at the previous tick: one
            computation delay) and the estimate x̂ (``NX`` words) it was computed
            from, as the firmware's OK reply carries them.

        Raises
        ------
        PilError, ValueError
            As :meth:`step`; ValueError also for a full-state target.
        """
        return self._exchange(y, (), fault, sensors=True)

    def _exchange(self, words: Sequence[int], r: Sequence[int], fault: str | None, *,
                  sensors: bool):
        """One STEP frame of ``words`` (and ``r``) and its checked reply; ``sensors``:
        the words are sensor words (a target with an observer) or the state."""
        info = self._ready()
        _check_kind(info, sensors)
        _check_words(words, r, info)
        _check_fault(fault)
        frame = encode_step(self.window.seq, words, r)     # stamped as it will be sent
        t0 = time.perf_counter()
        with self.channel.exchange():
            reply = self.window.transfer(deque((frame,)), 1, fault)[0]
        self.stats.step_seconds += time.perf_counter() - t0
        return reply

    def run(self, xs: Iterable[Sequence[int]], rs: Iterable[Sequence[int]] | None = None,
            *, window: int = 4) -> list[int]:
        """Run many steps, keeping up to ``window`` frames in flight.

        The firmware still executes strictly one frame at a time, in order;
        pipelining only hides the round-trip latency.  Every reply is checked
        exactly as in :meth:`step`; after a fault every frame in flight is sent
        again (the target answers the ones it executed from its reply cache).

        Parameters
        ----------
        xs : iterable of sequence of int
            State vectors, one per sample.
        rs : iterable of sequence of int, optional
            References, one per sample (a target with NR > 0); None: none.
        window : int
            Maximum number of unanswered frames (1 = lock-step), at most
            :func:`~tpgen.target.codec.max_window` (14 for NX = 3, 11 with NR = 1).

        Returns
        -------
        list
            ``u`` for each state vector, in order (a target with a TP observer, whose
            vectors are sensor words: ``(u, xhat)`` for each).

        Raises
        ------
        PilError
            As :meth:`step`.
        ValueError
            A vector of the wrong length, or ``window`` out of range.
        """
        info = self._ready()
        most = max_window(info.ny or info.nx, info.nr)
        if not 1 <= window <= most:
            raise ValueError(f"window must be in 1..{most} for NX={info.nx}"
                             + (f", NR={info.nr}" if info.nr else ""))
        frames = deque(encode_step(0, x, r) for x, r in _checked(xs, rs, info))
        t0 = time.perf_counter()
        try:
            with self.channel.exchange():
                return self.window.transfer(frames, window, None)
        finally:
            self.stats.step_seconds += time.perf_counter() - t0

    def stop(self, timeout: float) -> Bye:
        """Send STOP and read the firmware's BYE (:func:`stop_session`).

        Parameters
        ----------
        timeout : float
            Seconds to wait for BYE.

        Returns
        -------
        Bye
            ``(steps, rejected, replayed)`` counted by the firmware (also :attr:`bye`).

        Raises
        ------
        PilError
            No BYE in time or the link died (the transport is closed), or
            another well-formed reply (the link stays up).
        """
        self._ready()
        self.bye = stop_session(self.window, timeout)
        return self.bye

    def read_exit(self, timeout: float) -> dict[str, int]:
        """Read the EXIT frame that a build without semihosting sends from
        ``fw_exit()`` (on a fault): :func:`~tpgen.target.codec.decode_exit_frame`.

        Raises
        ------
        PilError
            No EXIT frame in time (the link is closed), or another frame.
        """
        with self.channel.exchange():
            try:
                kind, _, payload = self.channel.next_frame(time.monotonic() + timeout,
                                                           "EXIT")
            except CurableFault as f:
                self.channel.fail(f.message)
        if kind != PIL_S_EXIT or len(payload) != 16:
            raise PilError(f"expected EXIT, got status 0x{kind:02X}")
        return decode_exit_frame(payload)

    def close(self) -> None:
        """Close the transport; later calls raise :class:`PilError`."""
        self.channel.close()

    def abort(self, reason: str = "aborted") -> None:
        """Close the transport now, recording ``reason`` as the failure.

        Parameters
        ----------
        reason : str
            Kept as :attr:`failed` (unless an earlier failure is recorded).
        """
        self.channel.abort(reason)

    def _ready(self) -> TargetInfo:
        """The HELLO, when the link can carry a frame; else PilError saying why not."""
        self.channel.check_open()
        if self.info is None:
            raise PilError("no HELLO from the firmware yet: call hello() first")
        return self.info
