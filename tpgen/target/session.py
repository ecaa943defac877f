"""Target stage: a session with the firmware, over qemu (PIL) or a serial port (HIL).

A session runs a firmware image built with ``hal="pil"``
(:func:`tpgen.target.firmware.build_firmware`) and exchanges frames with it: every
:meth:`TargetSession.step` sends the state ``x`` (the controller's Q-format integers)
and, for a module with integral action, the reference ``r``, and returns the command
``u`` computed by the real Cortex-M4 code; for a module with a TP observer,
:meth:`TargetSession.sense` sends the raw sensor words and returns ``u`` and the
estimate x̂.  The host is the clock: one frame is one
sample.  The session is the top of four layers:

* a transport moves the bytes (:mod:`tpgen.target.links`): a
  :class:`~tpgen.target.links.QemuTransport` (qemu and its UART socket; qemu never
  outlives the session) or a :class:`~tpgen.target.links.SerialTransport` (a board's
  serial port, or qemu's ``-serial pty``);
* a :class:`~tpgen.target.channel.FrameChannel` carries frames over it (the receive
  buffer, deadlines, the link's state and figures, :mod:`tpgen.target.channel`),
  encoded and decoded by the pure codec :mod:`tpgen.target.codec` (CRC, frames, the
  HELLO, OK, BYE and EXIT payloads);
* a :class:`tpgen.target.protocol.PilProtocol` speaks the frame protocol over the
  channel (HELLO and the identity check, sequence numbers, resending, the checks of
  every reply, the pipelining window, fault injection);
* the session opens the transport, opens the protocol's session, and closes both,
  checking the firmware's BYE and exit status.

:class:`TargetSession` is the session over any transport; :class:`PilSession` is the
one whose transport is qemu running the image.  Faults the protocol cannot cure and a
dying link raise :class:`PilError`; the transport is then closed.
"""

from __future__ import annotations

import os
from pathlib import Path
from types import TracebackType
from typing import Iterable, Sequence

from ..errors import PilError
from .boards import DEFAULT_BOARD, load_board
from .channel import LinkStats
from .codec import FW_EXIT_OK, FW_EXIT_PROTOCOL_ERRORS, Bye, ModuleIdentity, TargetInfo
from .firmware import FirmwareImage, require_tools
from .links import QemuTransport, Transport, describe_exit
from .protocol import PilProtocol

__all__ = ["TargetSession", "PilSession"]


class TargetSession:
    """A session with the firmware over any transport: HELLO, steps, STOP.

    Parameters
    ----------
    transport : Transport
        The byte link; its ``open(timeout)`` (if it has one) is called by
        :meth:`start`.
    expect : ModuleIdentity, optional
        What the target must run (module, model, plan, board); None: not checked.
    timeout : float
        Seconds to wait for each reply before declaring the frame lost.
    startup_timeout : float
        Seconds to wait for the link to open and the firmware to answer HELLO.
    retries : int
        Resends allowed per frame after a fault (0: the first fault ends the session).

    Attributes
    ----------
    info : TargetInfo or None
        The firmware's HELLO, once started.
    transport : Transport
    protocol : PilProtocol
        The frame protocol over the transport.

    Examples
    --------
    A board on a serial port (not run as a doctest: it needs the board)::

        from tpgen.target.links import SerialTransport
        with TargetSession(SerialTransport("/dev/ttyACM0"), retries=3) as s:
            u = s.step([x0, x1, x2])
            print(s.stats.latency())
    """

    def __init__(self, transport: Transport, *, expect: ModuleIdentity | None = None,
                 timeout: float = 2.0, startup_timeout: float = 15.0,
                 retries: int = 0) -> None:
        if timeout <= 0 or startup_timeout <= 0:
            raise ValueError("timeouts must be positive")
        self.timeout = float(timeout)
        self.startup_timeout = float(startup_timeout)
        self.expect = expect
        self.info: TargetInfo | None = None
        self.transport = transport
        self.protocol = PilProtocol(transport, timeout=self.timeout, retries=retries)
        self._closed = False
        self._started_once = False

    # -- public properties --------------------------------------------------
    @property
    def bye(self) -> Bye | None:
        """``(steps, rejected, replayed)`` counted by the firmware, from its BYE frame."""
        return self.protocol.bye

    @property
    def stats(self) -> LinkStats:
        """Round trips, target cycles, retries and faults of the session."""
        return self.protocol.stats

    @property
    def boot_fault(self) -> dict[str, int] | None:
        """The fault record the target reported at boot (how its last run ended:
        :func:`tpgen.target.codec.decode_fault_record`), None when it had none."""
        return self.protocol.boot_fault

    @property
    def nx(self) -> int:
        """Number of state inputs of the firmware."""
        if self.info is None:
            raise PilError("session not started")
        return self.info.nx

    @property
    def nr(self) -> int:
        """Number of reference words per STEP of the firmware (0: regulation)."""
        if self.info is None:
            raise PilError("session not started")
        return self.info.nr

    @property
    def steps(self) -> int:
        """Number of successful steps so far."""
        return self.protocol.steps

    @property
    def steps_per_second(self) -> float:
        """Successful steps per second of wall time spent in :meth:`step` / :meth:`run`."""
        return self.protocol.steps_per_second

    @property
    def exit_code(self) -> int | None:
        """The firmware's status at the end of the session: from its BYE, 0 (clean
        stop) or 1 (frames were rejected); None before."""
        if self.bye is None:
            return None
        return FW_EXIT_PROTOCOL_ERRORS if self.bye.rejected else FW_EXIT_OK

    # -- lifecycle ------------------------------------------------------------
    def __enter__(self) -> "TargetSession":
        return self.start()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if exc_type is None:
            self.close()
        elif issubclass(exc_type, Exception) and self.protocol.in_sync and self.info:
            # the link is in sync: a polite stop still collects the firmware's counts
            self.close(check=False, stop_timeout=min(self.timeout, 1.0))
        else:
            self.abort(f"aborted by {exc_type.__name__}")

    def start(self) -> "TargetSession":
        """Open the link and the session: HELLO, and the identity check.

        Returns
        -------
        TargetSession
            ``self``.

        Raises
        ------
        TargetToolError
            A tool the transport needs is missing (qemu, pyserial).
        PilError
            The link did not open, the firmware did not answer HELLO, or it runs
            another module, model or plan (the message names both sides).
        """
        if self._started_once:
            raise PilError("session already started")
        self._started_once = True
        self._open_transport()
        self.info = self.protocol.hello(self.startup_timeout, expect=self.expect)
        return self

    def step(self, x: Sequence[int], r: Sequence[int] = (), *,
             fault: str | None = None) -> int:
        """Run one control period on the target.

        Parameters
        ----------
        x, r, fault
            As :meth:`PilProtocol.step`.

        Returns
        -------
        int
            The controller output ``u`` (Q format of the output).

        Raises
        ------
        PilError
            As :meth:`PilProtocol.step`, or the session is not started.
        """
        return self._started().step(x, r, fault=fault)

    def sense(self, y: Sequence[int], *, fault: str | None = None
              ) -> tuple[int, tuple[int, ...]]:
        """Run one control period on a target with a TP observer: send the raw sensor
        words ``y``, get ``(u, xhat)`` (:meth:`PilProtocol.sense`).

        Raises
        ------
        PilError
            As :meth:`step`.
        """
        return self._started().sense(y, fault=fault)

    def run(self, xs: Iterable[Sequence[int]], rs: Iterable[Sequence[int]] | None = None,
            *, window: int = 4) -> list[int]:
        """Run many steps, keeping up to ``window`` frames in flight.

        Parameters
        ----------
        xs, rs, window
            As :meth:`PilProtocol.run`.

        Returns
        -------
        list of int
            ``u`` for each state vector, in order.
        """
        return self._started().run(xs, rs, window=window)

    def close(self, *, check: bool = True, stop_timeout: float | None = None) -> int | None:
        """Send STOP, read the firmware's BYE, and end the link.

        Parameters
        ----------
        check : bool
            Raise :class:`PilError` if the session did not end cleanly: no BYE, a
            firmware that stepped the controller another number of times than the
            host counted, frames rejected that no fault of the link explains, or
            a non-zero exit status.
        stop_timeout : float, optional
            Seconds to wait for BYE (and for qemu to exit; default: the step
            timeout, at least 2 s for the exit).

        Returns
        -------
        int or None
            The firmware's status (see :attr:`exit_code`).

        Raises
        ------
        PilError
            With ``check``: as above.
        """
        if self._closed or self.protocol.failed is not None:
            self._closed = True
            self.transport.close()
            return self.exit_code
        self._closed = True
        t = self.timeout if stop_timeout is None else stop_timeout
        problem = None
        if self.info is not None and self.protocol.in_sync and self._link_up():
            problem = self._stop(t)
        problem = self._finish(t) or problem
        self.protocol.close()
        if check and problem is None:
            problem = self._end_problem()
        if check and problem is not None:
            raise PilError(f"{self._close_label} close: {problem}")
        return self.exit_code

    def abort(self, reason: str = "aborted") -> None:
        """Close the link now without the STOP handshake; the session is failed.

        Parameters
        ----------
        reason : str
            Why (repeated by every later call).
        """
        self.protocol.abort(reason)

    # -- what a transport's session adds -------------------------------------------
    _close_label = "session"

    def _link_up(self) -> bool:
        return True

    def _finish(self, timeout: float) -> str | None:
        """After BYE (or without it): end the link; what went wrong (None: nothing)."""
        self.transport.close()
        return None

    # -- internals -----------------------------------------------------------
    def _open_transport(self) -> None:
        """Open the link; any failure (or interrupt) shuts the session down, recorded
        as the protocol's failure, and propagates."""
        opener = getattr(self.transport, "open", None)
        if opener is None:
            return
        try:
            opener(self.startup_timeout)
        except BaseException as exc:
            self.abort(str(exc) if isinstance(exc, PilError)
                       else f"interrupted by {type(exc).__name__}")
            raise

    def _started(self) -> PilProtocol:
        if self.info is None:
            raise PilError("session not started (use `with ...Session(...)` or start())")
        return self.protocol

    def _stop(self, timeout: float) -> str | None:
        """STOP and BYE; what went wrong (None: nothing)."""
        try:
            self.protocol.stop(timeout)
        except PilError as exc:
            return str(exc)
        return None

    def _end_problem(self) -> str | None:
        """What the BYE says went wrong (None: nothing): the controller stepped another
        number of times than the host counted, or frames rejected without a fault of
        the link to explain them."""
        bye = self.bye
        if bye is None:
            return None
        if bye.steps != self.steps:
            return (f"the firmware stepped the controller {bye.steps} times, the host "
                    f"counted {self.steps} steps")
        if bye.rejected and not self.stats.retries:
            return (f"the firmware rejected {bye.rejected} frames that the host did not "
                    "see rejected")
        return None


def _image_target(image: FirmwareImage | str | os.PathLike[str]
                  ) -> tuple[Path, ModuleIdentity | None]:
    """The ELF of ``image`` and what its HELLO must announce.

    A bare path promises nothing (None: the HELLO is not checked).  ValueError for an
    image not built with ``hal="pil"``, FileNotFoundError when the ELF is missing.
    """
    if isinstance(image, FirmwareImage):
        if image.hal != "pil":
            raise ValueError(f"PIL needs an image built with hal='pil', not {image.hal!r}")
        elf = Path(image.elf)
        want = ModuleIdentity(name=image.name, nx=image.nx, nr=image.nr, ny=image.ny)
    else:
        elf, want = Path(image), None
    if not elf.is_file():
        raise FileNotFoundError(f"firmware image {elf} not found")
    return elf, want


class PilSession(TargetSession):
    """A processor-in-the-loop session with the firmware running in qemu.

    A :class:`QemuTransport` (qemu and its UART socket) and a :class:`PilProtocol`
    (the frames) over it.

    Parameters
    ----------
    image : FirmwareImage or path-like
        Image built with ``hal="pil"``, or the path of its ``.elf`` (nothing is
        then checked in its HELLO).
    expect : ModuleIdentity, optional
        What the HELLO must say (default: the image's module name, NX and NR).
    timeout, startup_timeout, retries
        As :class:`TargetSession`.
    qemu, machine, extra_args
        qemu executable, machine (default: the image's board's) and more
        arguments (:class:`QemuTransport`).

    Examples
    --------
    A firmware image under qemu (not run as a doctest: it needs a built image)::

        with PilSession(image, timeout=1.0) as s:
            u = s.step([x0, x1, x2])              # a regulation module
            u = s.step([x0, x1, x2], [theta_ref])  # integral action (NR = 1)
            print(s.steps_per_second)
    """

    _close_label = "PIL"

    def __init__(
        self,
        image: FirmwareImage | str | os.PathLike[str],
        *,
        expect: ModuleIdentity | None = None,
        timeout: float = 2.0,
        startup_timeout: float = 15.0,
        retries: int = 0,
        qemu: str = "qemu-system-arm",
        machine: str | None = None,
        extra_args: Sequence[str] = (),
    ) -> None:
        self.elf, want = _image_target(image)
        board = load_board(image.board if isinstance(image, FirmwareImage) else DEFAULT_BOARD)
        if machine is None:
            if board.qemu_machine is None:
                raise ValueError(f"board {board.name} has no qemu machine")
            machine = board.qemu_machine
        super().__init__(QemuTransport(self.elf, qemu=qemu, machine=machine,
                                       extra_args=extra_args),
                         expect=expect if expect is not None else want, timeout=timeout,
                         startup_timeout=startup_timeout, retries=retries)

    # -- qemu's process ---------------------------------------------------------
    @property
    def pid(self) -> int | None:
        """Process id of qemu (also its process-group id), or None."""
        return self.transport.pid

    @property
    def alive(self) -> bool:
        """True while qemu is running."""
        return self.transport.alive

    @property
    def killed(self) -> bool:
        """True if qemu had to be terminated (error, abort, missing exit, or a
        firmware that waits for the next session after STOP)."""
        return self.transport.killed

    @property
    def exit_code(self) -> int | None:
        """The firmware's exit status.  A semihosting image (the HELLO's
        ``exits_on_stop``) reports it through qemu's own exit status: 0 clean stop,
        1 frames were rejected, 3 HardFault, 4 unexpected interrupt; None while
        running or when the session had to kill qemu.  An image without semihosting
        keeps running after STOP (the host then stops qemu): its status comes from
        the BYE (:attr:`TargetSession.exit_code`)."""
        if self.info is not None and not self.info.exits_on_stop:
            return super().exit_code
        return self.transport.exit_code

    def start(self) -> "PilSession":
        """Start qemu, accept its UART connection and open the session (HELLO).

        Raises
        ------
        TargetToolError
            ``qemu-system-arm`` is missing.
        PilError
            qemu failed to start, did not connect, or the firmware's HELLO
            is missing or disagrees with the image (NX, NR, name, version).
        """
        if self.transport.pid is not None:
            raise PilError("session already started")
        require_tools(self.transport.qemu)
        super().start()
        return self

    def _link_up(self) -> bool:
        return self.alive

    def _finish(self, timeout: float) -> str | None:
        """A semihosting firmware exits after BYE (qemu's status is its own): wait for
        it; one without goes back to waiting for a HELLO: stop qemu."""
        if self.info is not None and self.info.exits_on_stop and self.bye is not None:
            if not self.transport.wait(max(timeout, 2.0)):
                self.transport.close()
                return "qemu did not exit after STOP"
        self.transport.close()
        return None

    def _end_problem(self) -> str | None:
        problem = super()._end_problem()
        if problem is not None:
            return problem
        rc = self.exit_code
        if rc in (0, None) or (rc == FW_EXIT_PROTOCOL_ERRORS and self.stats.retries):
            return None
        return f"firmware exited with status {rc} ({describe_exit(rc)})"
