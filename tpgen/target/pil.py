"""verify stage: processor-in-the-loop (PIL) run of the firmware in qemu.

:class:`PilSession` starts ``qemu-system-arm -M mps2-an386`` on a firmware
image built with ``hal="pil"`` (:func:`tpgen.target.firmware.build_firmware`),
connects the emulated UART0 to a TCP socket on 127.0.0.1 and exchanges
frames with it: every :meth:`PilSession.step` sends the state ``x`` (the
controller's Q-format integers) and returns the command ``u`` computed by the
real Cortex-M4 code.  The host is the clock: one frame is one sample.

Frame format (see ``firmware/README.md``, all multi-byte fields little endian)::

    host -> target : A5 TYPE SEQ LEN payload[LEN] CRC16
    target -> host : 5A STAT SEQ LEN payload[LEN] CRC16

with CRC-16/CCITT-FALSE over everything after the sync byte.  Lost, late
(timeout), corrupt, out-of-sequence or rejected frames and a dying qemu
raise :class:`PilError`; the session is then shut down.  qemu always runs in
its own process group and is terminated (then killed) on close, on errors,
on ``KeyboardInterrupt``, at interpreter exit, on SIGTERM/SIGHUP, and by
the kernel if this process dies (``PR_SET_PDEATHSIG``).
"""

from __future__ import annotations

import atexit
import ctypes
import contextlib
import os
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
import weakref
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

from ..errors import PilError
from .firmware import FirmwareImage, require_tools

__all__ = [
    "PilError",
    "PilSession",
    "TargetInfo",
    "FAULTS",
    "crc16_ccitt_false",
    "encode_step",
    "encode_stop",
    "decode_frame",
    "PIL_PROTO_VERSION",
]

# ---- protocol constants (mirror of firmware/pil_protocol.h) -------------
PIL_PROTO_VERSION = 1
PIL_SYNC_H2T = 0xA5
PIL_SYNC_T2H = 0x5A
PIL_T_STEP = 0x01
PIL_T_STOP = 0x02
PIL_S_OK = 0x00
PIL_S_HELLO = 0x01
PIL_S_BYE = 0x02
PIL_S_ERR_CRC = 0x80
PIL_S_ERR_SEQ = 0x81
PIL_S_ERR_LEN = 0x82
PIL_S_ERR_TYPE = 0x83
PIL_HEADER_BYTES = 4
PIL_CRC_BYTES = 2
PIL_MAX_PAYLOAD = 255
PIL_MAX_NAME = 32
#: Size of the firmware's UART receive ring (``RX_SIZE`` in hal_pil_uart.c).
RX_RING_BYTES = 256

# firmware exit codes (mirror of firmware/fw.h)
FW_EXIT_OK = 0
FW_EXIT_PROTOCOL_ERRORS = 1
FW_EXIT_HARDFAULT = 3
FW_EXIT_UNEXPECTED_IRQ = 4
_EXIT_MEANING = {
    FW_EXIT_OK: "clean stop",
    FW_EXIT_PROTOCOL_ERRORS: "stopped after rejecting frames",
    FW_EXIT_HARDFAULT: "HardFault",
    FW_EXIT_UNEXPECTED_IRQ: "unexpected interrupt",
}

def _describe_exit(rc: int | None) -> str:
    if rc is None:
        return "still running"
    if rc < 0:
        try:
            return f"killed by {signal.Signals(-rc).name}"
        except ValueError:
            return f"killed by signal {-rc}"
    return _EXIT_MEANING.get(rc, "qemu error")


_ERR_NAMES = {
    PIL_S_ERR_CRC: "CRC mismatch",
    PIL_S_ERR_SEQ: "unexpected sequence number",
    PIL_S_ERR_LEN: "wrong payload length",
    PIL_S_ERR_TYPE: "unknown frame type",
}

#: Fault-injection modes of :meth:`PilSession.step` (for tests):
#: ``"corrupt"``: flip a payload bit after the CRC is computed (the target
#: must reject it); ``"drop"``: do not send the frame (the reply must time
#: out); ``"truncate"``: send only the first half of the frame (timeout);
#: ``"bad_seq"``: send with the wrong sequence number (target rejects it);
#: ``"corrupt_reply"``: flip a bit of the received reply before checking it
#: (the host's CRC check must catch it).
FAULTS = frozenset({"corrupt", "drop", "truncate", "bad_seq", "corrupt_reply"})


def _crc_table() -> tuple[int, ...]:
    tab = []
    for i in range(256):
        c = i << 8
        for _ in range(8):
            c = ((c << 1) ^ 0x1021) if c & 0x8000 else (c << 1)
        tab.append(c & 0xFFFF)
    return tuple(tab)


_CRC_TAB = _crc_table()


def crc16_ccitt_false(data: bytes | bytearray | memoryview, crc: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no xorout).

    Parameters
    ----------
    data : bytes-like
        Bytes to checksum.
    crc : int
        Initial value (to continue a running CRC).

    Returns
    -------
    int
        The CRC; ``crc16_ccitt_false(b"123456789") == 0x29B1``.
    """
    tab = _CRC_TAB
    for b in bytes(data):
        crc = ((crc << 8) & 0xFFFF) ^ tab[(crc >> 8) ^ b]
    return crc


def _frame(sync: int, kind: int, seq: int, payload: bytes) -> bytearray:
    if len(payload) > PIL_MAX_PAYLOAD:
        raise ValueError(f"payload of {len(payload)} bytes exceeds {PIL_MAX_PAYLOAD}")
    body = bytes((kind, seq & 0xFF, len(payload))) + payload
    crc = crc16_ccitt_false(body)
    return bytearray((sync,)) + body + struct.pack("<H", crc)


def encode_step(seq: int, x: Sequence[int]) -> bytearray:
    """Host-to-target STEP frame carrying the state ``x`` (int32 each).

    Parameters
    ----------
    seq : int
        Sequence number (taken modulo 256).
    x : sequence of int
        State in the controller's Q formats; each must fit int32.

    Returns
    -------
    bytearray
        ``A5 01 SEQ 4*NX x[0..NX-1] CRC``.
    """
    try:
        payload = struct.pack(f"<{len(x)}i", *(int(v) for v in x))
    except struct.error as exc:
        raise ValueError(f"state values must fit int32: {list(x)!r}") from exc
    return _frame(PIL_SYNC_H2T, PIL_T_STEP, seq, payload)


def encode_stop(seq: int) -> bytearray:
    """Host-to-target STOP frame (``A5 02 SEQ 00 CRC``)."""
    return _frame(PIL_SYNC_H2T, PIL_T_STOP, seq, b"")


def decode_frame(buf: bytes | bytearray, *, sync: int = PIL_SYNC_T2H) -> tuple[int, int, bytes]:
    """Check and split one complete frame.

    Parameters
    ----------
    buf : bytes-like
        Exactly one frame, sync byte to CRC.
    sync : int
        Expected sync byte (``0x5A`` for target replies).

    Returns
    -------
    tuple
        ``(status_or_type, seq, payload)``.

    Raises
    ------
    PilError
        Wrong sync byte, inconsistent length or CRC mismatch.
    """
    if len(buf) < PIL_HEADER_BYTES + PIL_CRC_BYTES:
        raise PilError(f"short frame of {len(buf)} bytes")
    if buf[0] != sync:
        raise PilError(f"framing error: expected sync 0x{sync:02X}, got 0x{buf[0]:02X}")
    n = buf[3]
    if len(buf) != PIL_HEADER_BYTES + n + PIL_CRC_BYTES:
        raise PilError(f"frame length {len(buf)} does not match LEN={n}")
    got = buf[-2] | (buf[-1] << 8)
    want = crc16_ccitt_false(memoryview(buf)[1:-2])
    if got != want:
        raise PilError(f"corrupt frame: CRC 0x{got:04X} received, 0x{want:04X} computed")
    return buf[1], buf[2], bytes(buf[4:-2])


@dataclass(frozen=True)
class TargetInfo:
    """What the firmware announces in its HELLO frame at boot.

    Attributes
    ----------
    version : int
        Protocol version (``PIL_PROTO_VERSION``).
    nx : int
        Number of state inputs the firmware expects.
    host_clocked : bool
        One control tick per frame (always true for the PIL HAL).
    sample_period_ns : int
        Controller sample time compiled into the image.
    name : str
        Controller module name.
    """

    version: int
    nx: int
    host_clocked: bool
    sample_period_ns: int
    name: str


# ---- process safety net ---------------------------------------------------
_LIVE: "weakref.WeakSet[PilSession]" = weakref.WeakSet()
_SIGNALS_INSTALLED = False


def _cleanup_all() -> None:
    for s in list(_LIVE):
        s._kill()


atexit.register(_cleanup_all)


def _on_signal(signum, frame):  # pragma: no cover - exercised via subprocess only
    _cleanup_all()
    signal.signal(signum, signal.SIG_DFL)
    os.kill(os.getpid(), signum)


def _install_signal_handlers() -> None:
    global _SIGNALS_INSTALLED
    if _SIGNALS_INSTALLED or threading.current_thread() is not threading.main_thread():
        return
    _SIGNALS_INSTALLED = True
    for sig in (signal.SIGTERM, getattr(signal, "SIGHUP", None)):
        if sig is not None and signal.getsignal(sig) in (signal.SIG_DFL, None):
            signal.signal(sig, _on_signal)


if sys.platform.startswith("linux"):

    try:
        _prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):  # pragma: no cover
        _prctl = None
else:  # pragma: no cover
    _prctl = None


def _make_preexec(parent_pid: int):
    def _preexec() -> None:
        if _prctl is not None:
            _prctl(1, int(signal.SIGKILL))  # PR_SET_PDEATHSIG: die with the parent
            if os.getppid() != parent_pid:
                os._exit(1)

    return _preexec


# ---- session ----------------------------------------------------------------
class PilSession:
    """A processor-in-the-loop session with the firmware running in qemu.

    Parameters
    ----------
    image : FirmwareImage or path-like
        Image built with ``hal="pil"``, or the path of its ``.elf`` (the
        name and NX then come from the firmware's HELLO frame).
    timeout : float
        Seconds to wait for each reply before declaring the frame lost.
    startup_timeout : float
        Seconds to wait for qemu to connect and the firmware to say HELLO.
    qemu : str
        qemu executable.
    machine : str
        qemu machine (``mps2-an386``: Cortex-M4).
    extra_args : sequence of str
        Additional qemu arguments.

    Attributes
    ----------
    info : TargetInfo or None
        The firmware's HELLO, once started.
    exit_code : int or None
        The firmware's exit status, reported through semihosting and
        returned by qemu, once qemu has exited on its own: 0 clean stop,
        1 frames were rejected, 3 HardFault, 4 unexpected interrupt.  None
        while running or when the session had to kill qemu.
    killed : bool
        True if qemu had to be terminated (error, abort, missing exit).
    bye : tuple of int or None
        ``(steps, rejected)`` counted by the firmware, from its BYE frame.

    Examples
    --------
    >>> with PilSession(image, timeout=1.0) as s:       # doctest: +SKIP
    ...     u = s.step([x0, x1, x2])
    ...     print(s.steps_per_second)
    """

    def __init__(
        self,
        image: FirmwareImage | str | os.PathLike,
        *,
        timeout: float = 2.0,
        startup_timeout: float = 15.0,
        qemu: str = "qemu-system-arm",
        machine: str = "mps2-an386",
        extra_args: Sequence[str] = (),
    ):
        if isinstance(image, FirmwareImage):
            if image.hal != "pil":
                raise ValueError(f"PIL needs an image built with hal='pil', not {image.hal!r}")
            self.elf = Path(image.elf)
            self._want_nx: int | None = image.nx
            self._want_name: str | None = image.name
        else:
            self.elf = Path(image)
            self._want_nx = self._want_name = None
        if not self.elf.is_file():
            raise FileNotFoundError(f"firmware image {self.elf} not found")
        if timeout <= 0 or startup_timeout <= 0:
            raise ValueError("timeouts must be positive")
        self.timeout = float(timeout)
        self.startup_timeout = float(startup_timeout)
        self.qemu = qemu
        self.machine = machine
        self.extra_args = list(extra_args)
        self.info: TargetInfo | None = None
        self.exit_code: int | None = None
        self.bye: tuple[int, int] | None = None
        self.killed = False
        self._proc: subprocess.Popen | None = None
        self._sock: socket.socket | None = None
        self._log = None
        self._rx = bytearray()
        self._seq = 0
        self._steps = 0
        self._t_steps = 0.0
        self._failed: str | None = None
        self._in_step = False
        self._closed = False

    # -- public properties --------------------------------------------------
    @property
    def pid(self) -> int | None:
        """Process id of qemu (also its process-group id), or None."""
        return self._proc.pid if self._proc is not None else None

    @property
    def alive(self) -> bool:
        """True while qemu is running."""
        return self._proc is not None and self._proc.poll() is None

    @property
    def nx(self) -> int:
        """Number of state inputs of the firmware."""
        if self.info is None:
            raise PilError("session not started")
        return self.info.nx

    @property
    def steps(self) -> int:
        """Number of successful steps so far."""
        return self._steps

    @property
    def steps_per_second(self) -> float:
        """Successful steps per second of wall time spent in :meth:`step` / :meth:`run`."""
        return self._steps / self._t_steps if self._t_steps > 0 else 0.0

    # -- lifecycle ------------------------------------------------------------
    def __enter__(self) -> "PilSession":
        return self.start()

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        elif issubclass(exc_type, Exception) and not self._in_step and self._failed is None:
            # the link is in sync: a polite stop still collects the exit code
            self.close(check=False, stop_timeout=min(self.timeout, 1.0))
        else:
            self.abort(f"aborted by {exc_type.__name__}")

    def __del__(self):  # pragma: no cover - best effort
        try:
            self._kill()
        except Exception:
            pass

    def start(self) -> "PilSession":
        """Start qemu, accept its UART connection and read the HELLO frame.

        Returns
        -------
        PilSession
            ``self``.

        Raises
        ------
        TargetToolError
            ``qemu-system-arm`` is missing.
        PilError
            qemu failed to start, did not connect, or the firmware's HELLO
            is missing or disagrees with the image (NX, name, version).
        """
        if self._proc is not None:
            raise PilError("session already started")
        require_tools(self.qemu)
        lsock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            lsock.bind(("127.0.0.1", 0))
            lsock.listen(1)
            port = lsock.getsockname()[1]
            cmd = [
                self.qemu, "-M", self.machine, "-nographic", "-monitor", "none",
                "-semihosting-config", "enable=on,target=native",
                "-chardev", f"socket,id=pil,host=127.0.0.1,port={port},nodelay=on,mux=on", "-echr", "256",
                "-serial", "chardev:pil",
                *self.extra_args,
                "-kernel", str(self.elf),
            ]
            self._log = tempfile.TemporaryFile(prefix="tpgen-qemu-")
            self._proc = subprocess.Popen(
                cmd, stdin=subprocess.DEVNULL, stdout=self._log, stderr=subprocess.STDOUT,
                start_new_session=True, preexec_fn=_make_preexec(os.getpid()), close_fds=True)
            _LIVE.add(self)
            _install_signal_handlers()
            deadline = time.monotonic() + self.startup_timeout
            lsock.settimeout(0.05)
            while True:
                try:
                    conn, _ = lsock.accept()
                    break
                except socket.timeout:
                    if self._proc.poll() is not None:
                        rc = self._proc.returncode
                        self._fail(f"qemu exited with status {rc} ({_describe_exit(rc)}) "
                                   f"before connecting UART0{self._log_tail()}")
                    if time.monotonic() > deadline:
                        self._fail(f"qemu did not connect UART0 within {self.startup_timeout} s")
        except BaseException:
            lsock.close()
            self._kill()
            raise
        lsock.close()
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._sock = conn
        try:
            kind, seq, payload = self._read_frame(time.monotonic() + self.startup_timeout, "HELLO")
            if kind != PIL_S_HELLO or len(payload) < 8:
                self._fail(f"expected HELLO from the firmware, got status 0x{kind:02X}")
            ver, nx, flags, period = struct.unpack_from("<BBHI", payload)
            self.info = TargetInfo(version=ver, nx=nx, host_clocked=bool(flags & 1),
                                   sample_period_ns=period,
                                   name=payload[8:].decode("ascii", "replace"))
            if ver != PIL_PROTO_VERSION:
                self._fail(f"firmware speaks PIL protocol v{ver}, host v{PIL_PROTO_VERSION}")
            if self._want_nx is not None and nx != self._want_nx:
                self._fail(f"firmware expects NX={nx}, image says {self._want_nx}")
            if self._want_name is not None and self.info.name != self._want_name[:PIL_MAX_NAME]:
                self._fail(f"firmware runs module {self.info.name!r}, image says "
                           f"{self._want_name!r}")
        except BaseException:
            self._kill()
            raise
        return self

    def step(self, x: Sequence[int], *, fault: str | None = None) -> int:
        """Run one control period on the target.

        Parameters
        ----------
        x : sequence of int
            State in the controller's Q formats (``NX`` int32 values).
        fault : str, optional
            Fault injection for tests, one of :data:`FAULTS`.  Any fault
            ends in :class:`PilError` and a shut-down session.

        Returns
        -------
        int
            The controller output ``u`` (Q format of the output).

        Raises
        ------
        PilError
            Lost or late reply (timeout), corrupt reply, out-of-sequence
            reply, frame rejected by the target, or qemu died.
        ValueError
            ``x`` has the wrong length or a value outside int32.
        """
        self._check_open()
        if len(x) != self.info.nx:
            raise ValueError(f"expected {self.info.nx} state values, got {len(x)}")
        if fault is not None and fault not in FAULTS:
            raise ValueError(f"fault must be one of {sorted(FAULTS)}, got {fault!r}")
        frame = encode_step(self._seq, x)
        seq = self._seq
        if fault == "corrupt":
            frame[PIL_HEADER_BYTES] ^= 0x01
        elif fault == "bad_seq":
            frame = encode_step(seq + 1, x)
        elif fault == "truncate":
            frame = frame[: len(frame) // 2]
        t0 = time.perf_counter()
        with self._exchange():
            if fault != "drop":
                self._send(frame)
            u = self._read_reply(seq, time.monotonic() + self.timeout,
                                 corrupt=(fault == "corrupt_reply"))
        self._t_steps += time.perf_counter() - t0
        self._steps += 1
        self._seq = (seq + 1) & 0xFF
        return u

    def run(self, xs: Iterable[Sequence[int]], *, window: int = 4) -> list[int]:
        """Run many steps, keeping up to ``window`` frames in flight.

        The firmware still executes strictly one frame at a time, in order;
        pipelining only hides the host's round-trip latency.  Every reply is
        checked exactly as in :meth:`step`.

        Parameters
        ----------
        xs : iterable of sequence of int
            State vectors, one per sample.
        window : int
            Maximum number of unanswered frames (1 = lock-step).  At most
            ``RX_RING_BYTES // frame_bytes`` (14 for NX = 3), so frames in
            flight always fit the target's receive ring, also on a real UART.

        Returns
        -------
        list of int
            ``u`` for each state vector, in order.
        """
        self._check_open()
        max_window = RX_RING_BYTES // (PIL_HEADER_BYTES + 4 * self.info.nx + PIL_CRC_BYTES)
        if not 1 <= window <= max_window:
            raise ValueError(f"window must be in 1..{max_window} for NX={self.info.nx}")
        frames = [encode_step(0, x) for x in _checked(xs, self.info.nx)]
        out: list[int] = []
        pending: list[int] = []
        t0 = time.perf_counter()
        try:
            with self._exchange():
                i = 0
                while i < len(frames) or pending:
                    burst = bytearray()
                    while i < len(frames) and len(pending) < window:
                        fr = frames[i]
                        fr[2] = self._seq  # patch SEQ and CRC
                        fr[-2:] = struct.pack("<H", crc16_ccitt_false(memoryview(fr)[1:-2]))
                        burst += fr
                        pending.append(self._seq)
                        self._seq = (self._seq + 1) & 0xFF
                        i += 1
                    if burst:
                        self._send(burst)
                    out.append(self._read_reply(pending.pop(0),
                                                time.monotonic() + self.timeout))
                    self._steps += 1
        finally:
            self._t_steps += time.perf_counter() - t0
        return out

    @contextlib.contextmanager
    def _exchange(self):
        """One exchange with the target: anything but a PilError (Ctrl-C, a bug)
        aborts the session, so qemu never outlives an interrupted exchange."""
        self._in_step = True
        try:
            yield
        except BaseException as exc:
            if not isinstance(exc, PilError):
                self.abort(f"interrupted by {type(exc).__name__}")
            raise
        finally:
            self._in_step = False

    def close(self, *, check: bool = True, stop_timeout: float | None = None) -> int | None:
        """Send the STOP frame, wait for the firmware's semihosting exit.

        Parameters
        ----------
        check : bool
            Raise :class:`PilError` if the firmware did not stop cleanly
            (BYE missing or a non-zero exit status).
        stop_timeout : float, optional
            Seconds to wait for BYE and for qemu to exit (default: the
            step timeout, at least 2 s for the exit).

        Returns
        -------
        int or None
            qemu's exit status (see :attr:`exit_code`).
        """
        if self._closed:
            return self.exit_code
        problem = None
        t = self.timeout if stop_timeout is None else stop_timeout
        if self._failed is None and self.alive and self._sock is not None:
            try:
                self._send(encode_stop(self._seq))
                kind, seq, payload = self._read_frame(time.monotonic() + t, "BYE")
                if kind != PIL_S_BYE or len(payload) != 8:
                    problem = f"expected BYE, got status 0x{kind:02X}"
                else:
                    self.bye = struct.unpack("<II", payload)
            except PilError as exc:
                problem = str(exc)
            if self._proc is not None:
                try:
                    self._proc.wait(timeout=max(t, 2.0))
                except subprocess.TimeoutExpired:
                    problem = problem or "qemu did not exit after STOP"
        self._kill()
        if check and problem is None and self.exit_code not in (0, None):
            problem = (f"firmware exited with status {self.exit_code} "
                       f"({_describe_exit(self.exit_code)})")
        if check and problem is not None:
            raise PilError(f"PIL close: {problem}")
        return self.exit_code

    def abort(self, reason: str = "aborted") -> None:
        """Kill qemu now without the STOP handshake; the session is failed."""
        if self._failed is None:
            self._failed = reason
        self._kill()

    # -- internals -----------------------------------------------------------
    def _check_open(self) -> None:
        if self._proc is None or self.info is None:
            raise PilError("session not started (use `with PilSession(...)` or start())")
        if self._failed is not None:
            raise PilError(f"session is shut down after an earlier error: {self._failed}")
        if self._closed:
            raise PilError("session is closed")

    def _fail(self, msg: str):
        """Record the failure, shut qemu down and raise PilError(msg)."""
        self.abort(msg)
        raise PilError(msg)

    def _log_tail(self, n: int = 300) -> str:
        """qemu's own message (its first line, e.g. 'qemu: fatal: Lockup ...') and the end."""
        try:
            self._log.seek(0)
            data = self._log.read().decode("utf-8", "replace").strip()
        except (OSError, ValueError, AttributeError):
            return ""
        if not data:
            return ""
        lines = data.splitlines()
        first = lines[0][:n]
        if len(lines) == 1:
            return f"; qemu said: {first}"
        return f"; qemu said: {first} [... {len(lines) - 1} more lines]"

    def _send(self, data: bytes | bytearray) -> None:
        try:
            self._sock.sendall(data)
        except OSError as exc:
            self._dead_or_fail(f"send failed ({exc})")

    def _dead_or_fail(self, what: str):
        if self._proc is not None:
            try:
                self._proc.wait(timeout=0.5)
            except subprocess.TimeoutExpired:
                pass
        if self._proc is not None and self._proc.poll() is not None:
            rc = self._proc.returncode
            self._fail(f"qemu exited with status {rc} ({_describe_exit(rc)}) "
                       f"at step {self._steps}: "
                       f"{what}{self._log_tail()}")
        self._fail(f"{what} at step {self._steps}")

    def _fill(self, need: int, deadline: float, what: str) -> None:
        while len(self._rx) < need:
            left = deadline - time.monotonic()
            if left <= 0:
                self._fail(f"timeout: no complete {what} within {self._cur_timeout:.3g} s "
                           f"(frame lost, or target stalled); {len(self._rx)} of {need} "
                           f"bytes received")
            self._sock.settimeout(left)
            try:
                chunk = self._sock.recv(4096)
            except socket.timeout:
                continue
            except OSError as exc:
                self._dead_or_fail(f"receive failed ({exc})")
            if not chunk:
                self._dead_or_fail(f"UART connection closed while waiting for {what}")
            self._rx += chunk

    _cur_timeout = 0.0

    def _read_frame(self, deadline: float, what: str, corrupt: bool = False):
        self._cur_timeout = max(0.0, deadline - time.monotonic())
        self._fill(PIL_HEADER_BYTES, deadline, what)
        if self._rx[0] != PIL_SYNC_T2H:
            self._fail(f"framing error in {what}: expected sync 0x{PIL_SYNC_T2H:02X}, "
                       f"got 0x{self._rx[0]:02X}")
        total = PIL_HEADER_BYTES + self._rx[3] + PIL_CRC_BYTES
        self._fill(total, deadline, what)
        buf = self._rx[:total]
        del self._rx[:total]
        if corrupt:
            buf[PIL_HEADER_BYTES] ^= 0x01
        try:
            return decode_frame(buf)
        except PilError as exc:
            self._fail(f"{exc} in {what}")

    def _read_reply(self, seq: int, deadline: float, corrupt: bool = False) -> int:
        what = f"reply to frame seq {seq}"
        kind, rseq, payload = self._read_frame(deadline, what, corrupt)
        if kind in _ERR_NAMES:
            detail = struct.unpack("<I", payload)[0] if len(payload) == 4 else None
            extra = f", target expected seq {detail}" if kind == PIL_S_ERR_SEQ else ""
            self._fail(f"target rejected frame seq {rseq}: {_ERR_NAMES[kind]} "
                       f"(status 0x{kind:02X}{extra})")
        if rseq != seq:
            self._fail(f"out-of-sequence reply: expected seq {seq}, got {rseq}")
        if kind != PIL_S_OK or len(payload) != 4:
            self._fail(f"unexpected reply status 0x{kind:02X} with {len(payload)} bytes "
                       f"to frame seq {seq}")
        return struct.unpack("<i", payload)[0]

    def _kill(self) -> None:
        p = self._proc
        if p is not None:
            if p.poll() is None:
                self.killed = True
                for sig, wait in ((signal.SIGTERM, 1.0), (signal.SIGKILL, 5.0)):
                    try:
                        os.killpg(p.pid, sig)
                    except (ProcessLookupError, PermissionError):
                        break
                    try:
                        p.wait(timeout=wait)
                        break
                    except subprocess.TimeoutExpired:
                        continue
            elif not self.killed:
                # exited on its own: this is the firmware's semihosting status
                self.exit_code = p.returncode
        if self._sock is not None:
            try:
                self._sock.close()
            except OSError:
                pass
            self._sock = None
        if self._log is not None and (p is None or p.poll() is not None):
            try:
                self._log.close()
            except OSError:
                pass
            self._log = None
        self._closed = p is None or p.poll() is not None
        _LIVE.discard(self)


def _checked(xs: Iterable[Sequence[int]], nx: int) -> list[Sequence[int]]:
    rows = list(xs)
    for r in rows:
        if len(r) != nx:
            raise ValueError(f"expected {nx} state values, got {len(r)}")
    return rows
