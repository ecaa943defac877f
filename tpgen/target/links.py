"""Target stage: the links (transports) that carry the PIL/HIL frames' bytes.

:class:`QemuTransport` starts ``qemu-system-arm`` (the board's machine) with a firmware
image and carries the emulated UART over a TCP socket on 127.0.0.1.  qemu always
runs in its own process group and is terminated (then killed) on close, on errors,
on ``KeyboardInterrupt``, at interpreter exit, on SIGTERM/SIGHUP, and by the kernel
if this process dies (``PR_SET_PDEATHSIG``).  :func:`describe_exit` says what
qemu's exit status (the firmware's, through semihosting) means.

:class:`SerialTransport` carries the same bytes over a serial port (a board's USB
serial adapter, or qemu's ``-serial pty``) through pyserial, which is imported only
when a port is opened (``pip install tpgen[hil]``).

A link implements :class:`Transport` (``send``, ``recv(n, deadline)``, ``close``) and
raises :class:`LinkError` when it is gone: the bottom layer of the PIL/HIL stack
(links, then frames over a link, :mod:`tpgen.target.channel`, then the protocol,
:mod:`tpgen.target.protocol`, then the session, :mod:`tpgen.target.session`).
"""

from __future__ import annotations

import atexit
import contextlib
import os
import select
import signal
import socket
import subprocess
import tempfile
import threading
import time
import weakref
from pathlib import Path
from types import FrameType
from typing import IO, Protocol, Sequence

from ..cbuild import die_with_parent
from ..errors import PilError, TargetToolError
from .codec import EXIT_MEANING

__all__ = ["Transport", "LinkError", "QemuTransport", "SerialTransport", "describe_exit"]


# ---- the interface every link implements ------------------------------------------
class LinkError(PilError):
    """The transport is gone: its connection closed or failed, or the emulator exited.

    Parameters
    ----------
    reason : str
        What failed (``"UART connection closed"``, ``"send failed (...)"``).
    exited : str, optional
        How the emulator ended, when it did (``"qemu exited with status 3
        (HardFault)"``).
    log : str
        The emulator's own last words, ready to append (``"; qemu said: ..."``).
    """

    def __init__(self, reason: str, *, exited: str | None = None, log: str = "") -> None:
        self.reason = reason
        self.exited = exited
        self.log = log
        super().__init__(f"{exited}: {reason}{log}" if exited else reason)


class Transport(Protocol):
    """The bytes link the frame protocol speaks over (qemu's UART, a serial port, a
    fake): :class:`tpgen.target.channel.FrameChannel` sends and receives through it.

    ``send`` and ``recv`` raise :class:`LinkError` when the link is gone.
    """

    def send(self, data: bytes | bytearray) -> None:
        """Send all of ``data``.

        Parameters
        ----------
        data : bytes-like
        """

    def recv(self, n: int, deadline: float) -> bytes:
        """Wait for bytes until ``deadline``.

        Parameters
        ----------
        n : int
            Most bytes to return.
        deadline : float
            A ``time.monotonic()`` value.

        Returns
        -------
        bytes
            1 to ``n`` bytes as soon as any have arrived; ``b""`` when the
            deadline passed first (the protocol checks the clock itself).
        """

    def close(self) -> None:
        """Release the link; idempotent, and a closed link raises on use."""


# ---- qemu's exit status (the firmware's, through semihosting) ------------------


def describe_exit(rc: int | None, *, firmware_ran: bool = True) -> str:
    """What qemu's exit status means (the firmware's, through semihosting).

    Parameters
    ----------
    rc : int or None
        qemu's exit status (negative: killed by that signal; None: still running).
    firmware_ran : bool
        False when qemu ended before the firmware could run (its status is then
        qemu's own, not a firmware exit code).

    Returns
    -------
    str
        ``"clean stop"``, ``"HardFault"``, ``"killed by SIGKILL"``, ``"qemu error"``, ...
    """
    if rc is None:
        return "still running"
    if rc < 0:
        try:
            return f"killed by {signal.Signals(-rc).name}"
        except ValueError:
            return f"killed by signal {-rc}"
    return EXIT_MEANING.get(rc, "qemu error") if firmware_ran else "qemu error"


# ---- process safety net ----------------------------------------------------------
_LIVE: "weakref.WeakSet[QemuTransport]" = weakref.WeakSet()


def _cleanup_all() -> None:
    for t in list(_LIVE):
        t.close()


atexit.register(_cleanup_all)


def _on_signal(signum: int, frame: FrameType | None) -> None:  # pragma: no cover
    _cleanup_all()
    signal.signal(signum, signal.SIG_DFL)
    os.kill(os.getpid(), signum)


def _install_signal_handlers() -> None:
    """Kill qemu on SIGTERM/SIGHUP where nobody handles them (default action): checked
    at every session start, so a session after ``tpgen.cli.main`` returned (which
    restores the defaults) is covered too; idempotent."""
    if threading.current_thread() is not threading.main_thread():
        return
    for sig in (signal.SIGTERM, getattr(signal, "SIGHUP", None)):
        if sig is not None and signal.getsignal(sig) in (signal.SIG_DFL, None):
            signal.signal(sig, _on_signal)




def _terminate_group(proc: subprocess.Popen) -> None:
    """SIGTERM the process group of ``proc``, then SIGKILL it if it lingers."""
    for sig, wait in ((signal.SIGTERM, 1.0), (signal.SIGKILL, 5.0)):
        try:
            os.killpg(proc.pid, sig)
        except (ProcessLookupError, PermissionError):
            return
        try:
            proc.wait(timeout=wait)
            return
        except subprocess.TimeoutExpired:
            continue


def _first_line_of(log: IO[bytes] | None, n: int = 300) -> str:
    """qemu's own message (its first line, e.g. 'qemu: fatal: Lockup ...'), ready to append."""
    try:
        log.seek(0)
        data = log.read().decode("utf-8", "replace").strip()
    except (OSError, ValueError, AttributeError):
        return ""
    if not data:
        return ""
    lines = data.splitlines()
    first = lines[0][:n]
    if len(lines) == 1:
        return f"; qemu said: {first}"
    return f"; qemu said: {first} [... {len(lines) - 1} more lines]"


# ---- qemu transport ---------------------------------------------------------------
class QemuTransport:
    """qemu running a firmware image, with its UART0 carried over a local TCP socket.

    qemu runs in its own process group; :meth:`close` terminates the group
    (SIGTERM, then SIGKILL), and so do an error while starting, interpreter
    exit, SIGTERM/SIGHUP and, through ``PR_SET_PDEATHSIG``, the death of
    this process.

    Parameters
    ----------
    elf : path-like
        Firmware image.
    qemu : str
        qemu executable.
    machine : str
        qemu machine (``mps2-an386``: Cortex-M4).
    extra_args : sequence of str
        Additional qemu arguments.

    Attributes
    ----------
    exit_code : int or None
        qemu's exit status once it exited on its own (the firmware's, through
        semihosting); None while running or when it had to be terminated.
    killed : bool
        True if qemu had to be terminated.
    """

    def __init__(self, elf: str | os.PathLike[str], *, qemu: str = "qemu-system-arm",
                 machine: str = "mps2-an386", extra_args: Sequence[str] = ()) -> None:
        self.elf = Path(elf)
        self.qemu = qemu
        self.machine = machine
        self.extra_args = list(extra_args)
        self.exit_code: int | None = None
        self.killed = False
        self._proc: subprocess.Popen | None = None
        self._sock: socket.socket | None = None
        self._log: IO[bytes] | None = None

    @property
    def pid(self) -> int | None:
        """Process id of qemu (also its process-group id), or None."""
        return self._proc.pid if self._proc is not None else None

    @property
    def alive(self) -> bool:
        """True while qemu is running."""
        return self._proc is not None and self._proc.poll() is None

    def command(self, port: int) -> list[str]:
        """The qemu command line, UART0 connecting to ``127.0.0.1:port``.

        The socket chardev sits in a mux (it buffers received bytes for the
        UART) whose escape character is disabled (``-echr 256``: frames carry
        0x01, Ctrl-A); semihosting makes qemu's exit status the firmware's.

        Parameters
        ----------
        port : int
            Local TCP port this process listens on.

        Returns
        -------
        list of str
        """
        return [
            self.qemu, "-M", self.machine, "-nographic", "-monitor", "none",
            "-semihosting-config", "enable=on,target=native",
            "-chardev", f"socket,id=pil,host=127.0.0.1,port={port},nodelay=on,mux=on",
            "-echr", "256",
            "-serial", "chardev:pil",
            *self.extra_args,
            "-kernel", str(self.elf),
        ]

    def open(self, connect_timeout: float) -> "QemuTransport":
        """Start qemu and accept its UART0 connection.

        Parameters
        ----------
        connect_timeout : float
            Seconds to wait for qemu to connect.

        Returns
        -------
        QemuTransport
            ``self``.

        Raises
        ------
        PilError
            Already started, or qemu exited or did not connect in time (qemu
            is then gone).
        """
        if self._proc is not None:
            raise PilError("qemu already started")
        with socket.create_server(("127.0.0.1", 0), backlog=1) as lsock:
            try:
                self._spawn(lsock.getsockname()[1])
                self._sock = self._accept(lsock, connect_timeout)
            except BaseException:
                self.close()
                raise
        return self

    def send(self, data: bytes | bytearray) -> None:
        """Send all of ``data`` to UART0.

        Parameters
        ----------
        data : bytes-like

        Raises
        ------
        LinkError
            The socket failed or qemu exited.
        """
        if self._sock is None:
            raise LinkError("send failed (link closed)")
        try:
            self._sock.sendall(data)
        except OSError as exc:
            raise self._link_error(f"send failed ({exc})") from exc

    def recv(self, n: int, deadline: float) -> bytes:
        """Bytes from UART0 (:meth:`Transport.recv`).

        Parameters
        ----------
        n, deadline
            Most bytes to return; the ``time.monotonic()`` to give up at.

        Returns
        -------
        bytes
            1 to ``n`` bytes, or ``b""`` at the deadline.

        Raises
        ------
        LinkError
            The connection closed or failed (says how qemu exited, if it did).
        """
        if self._sock is None:
            raise LinkError("receive failed (link closed)")
        left = deadline - time.monotonic()
        if left <= 0:
            return b""
        self._sock.settimeout(left)
        try:
            chunk = self._sock.recv(n)
        except socket.timeout:
            return b""
        except ConnectionResetError as exc:     # qemu closed it with our bytes unread
            raise self._link_error("UART connection closed") from exc
        except OSError as exc:
            raise self._link_error(f"receive failed ({exc})") from exc
        if not chunk:
            raise self._link_error("UART connection closed")
        return chunk

    def wait(self, timeout: float) -> bool:
        """Wait for qemu to exit on its own (after the firmware's semihosting exit).

        Parameters
        ----------
        timeout : float
            Seconds.

        Returns
        -------
        bool
            True if qemu is not running (any more).
        """
        if self._proc is None:
            return True
        try:
            self._proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            return False
        return True

    def close(self) -> None:
        """Terminate qemu's process group if it still runs (else keep its exit
        status in :attr:`exit_code`) and close the socket; idempotent."""
        self._end_process()
        if self._sock is not None:
            with contextlib.suppress(OSError):
                self._sock.close()
            self._sock = None
        if self._log is not None and not self.alive:
            with contextlib.suppress(OSError):
                self._log.close()
            self._log = None
        _LIVE.discard(self)

    def __del__(self) -> None:  # pragma: no cover - best effort
        with contextlib.suppress(Exception):
            self.close()

    # -- internals -----------------------------------------------------------------
    def _end_process(self) -> None:
        """Terminate qemu if it runs; if it exited on its own, keep its status."""
        p = self._proc
        if p is None:
            return
        if p.poll() is None:
            self.killed = True
            _terminate_group(p)
        elif not self.killed:
            self.exit_code = p.returncode  # the firmware's semihosting status

    def _spawn(self, port: int) -> None:
        """Start qemu in its own process group, its output into a log file."""
        self._log = tempfile.TemporaryFile(prefix="tpgen-qemu-")
        self._proc = subprocess.Popen(
            self.command(port), stdin=subprocess.DEVNULL, stdout=self._log,
            stderr=subprocess.STDOUT, start_new_session=True,
            preexec_fn=die_with_parent(os.getpid(), signal.SIGKILL), close_fds=True)
        _LIVE.add(self)
        _install_signal_handlers()

    def _accept(self, lsock: socket.socket, timeout: float) -> socket.socket:
        """qemu's UART0 connection; PilError if qemu exits or does not connect in time."""
        deadline = time.monotonic() + timeout
        lsock.settimeout(0.05)
        while True:
            try:
                conn, _ = lsock.accept()
            except socket.timeout:
                if self._proc.poll() is not None:
                    raise self._exited_before_connecting()
                if time.monotonic() > deadline:
                    raise PilError(f"qemu did not connect UART0 within {timeout} s")
                continue
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            return conn

    def _exited_before_connecting(self) -> PilError:
        """The PilError for a qemu that exited before it connected UART0 (its status
        is qemu's own: the firmware never ran)."""
        rc = self._proc.returncode
        return PilError(f"qemu exited with status {rc} "
                        f"({describe_exit(rc, firmware_ran=False)}) "
                        f"before connecting UART0{_first_line_of(self._log)}")

    def _link_error(self, reason: str) -> LinkError:
        """A LinkError for ``reason``, saying how qemu exited if it did (waits 0.5 s)."""
        if self.wait(0.5) and self._proc is not None:
            rc = self._proc.returncode
            return LinkError(reason, exited=f"qemu exited with status {rc} "
                                            f"({describe_exit(rc)})",
                             log=_first_line_of(self._log))
        return LinkError(reason)


# ---- serial port transport ---------------------------------------------------------
#: The baud rate of the PIL/HIL UART (``PIL_BAUD`` of ``firmware/Makefile``).
DEFAULT_BAUD = 921600


def _serial_module():
    """pyserial, or TargetToolError (one line) when it is not installed."""
    try:
        import serial  # noqa: PLC0415 - optional dependency, imported only when used
    except ImportError:
        raise TargetToolError("pyserial is not installed (needed for a serial port): "
                              "pip install tpgen[hil]") from None
    return serial


class SerialTransport:
    """A serial port carrying the frames: a board's UART behind a USB serial adapter,
    or qemu's ``-serial pty`` (8N1, no flow control).

    Parameters
    ----------
    port : str
        The device (``/dev/ttyUSB0``, ``/dev/ttyACM0``, ``COM3``, ``/dev/pts/5``) or
        any pyserial URL (``rfc2217://host:port``).
    baud : int
        Bits per second; the firmware's ``PIL_BAUD`` (921600 by default) must match.
    exclusive : bool
        Lock the port against a second user (POSIX).

    Notes
    -----
    On POSIX :meth:`recv` waits in ``select`` on the port's descriptor and returns
    what has arrived; elsewhere it reads with the port's timeout.  The input buffer
    is emptied when the port is opened (bytes of an earlier session).
    """

    def __init__(self, port: str, baud: int = DEFAULT_BAUD, *, exclusive: bool = True) -> None:
        if not isinstance(port, str) or not port:
            raise ValueError("port must be a non-empty device name")
        if int(baud) != baud or baud <= 0:
            raise ValueError(f"baud must be a positive integer, got {baud!r}")
        self.port = port
        self.baud = int(baud)
        self.exclusive = exclusive
        self._ser = None
        self._fd: int | None = None

    @property
    def is_open(self) -> bool:
        return self._ser is not None

    def open(self, timeout: float | None = None) -> "SerialTransport":
        """Open the port (``timeout`` is unused: opening a port does not wait).

        Returns
        -------
        SerialTransport
            ``self``.

        Raises
        ------
        TargetToolError
            pyserial is not installed.
        PilError
            The port does not exist, is busy or cannot be configured (one line
            naming it).
        """
        serial = _serial_module()
        if self._ser is not None:
            raise PilError(f"serial port {self.port} already open")
        try:
            ser = serial.serial_for_url(self.port, do_not_open=True)
            ser.baudrate = self.baud
            ser.bytesize, ser.parity, ser.stopbits = 8, "N", 1
            ser.timeout, ser.write_timeout = 0, 2.0
            if self.exclusive and hasattr(ser, "exclusive"):
                ser.exclusive = True
            ser.open()
            ser.reset_input_buffer()
        except (serial.SerialException, ValueError, OSError) as exc:
            raise PilError(f"serial port {self.port}: cannot open it at {self.baud} baud: "
                           f"{_serial_reason(exc)}") from None
        self._ser = ser
        try:
            self._fd = ser.fileno() if os.name == "posix" else None
        except Exception:  # noqa: BLE001 - URL handlers without a descriptor
            self._fd = None
        return self

    def send(self, data: bytes | bytearray) -> None:
        """Write all of ``data`` (:meth:`Transport.send`).

        Raises
        ------
        LinkError
            The port is closed or failed (a USB adapter unplugged).
        """
        if self._ser is None:
            raise LinkError("send failed (serial port closed)")
        try:
            self._ser.write(data)
        except Exception as exc:  # noqa: BLE001 - SerialException, SerialTimeoutException, OSError
            raise LinkError(f"send failed on {self.port} ({_serial_reason(exc)})") from exc

    def recv(self, n: int, deadline: float) -> bytes:
        """Bytes from the port (:meth:`Transport.recv`).

        Returns
        -------
        bytes
            1 to ``n`` bytes, or ``b""`` at the deadline.

        Raises
        ------
        LinkError
            The port is closed or failed (its other end hung up: qemu exited, the
            adapter was unplugged).
        """
        if self._ser is None:
            raise LinkError("receive failed (serial port closed)")
        left = deadline - time.monotonic()
        if left <= 0:
            return b""
        try:
            if self._fd is not None:
                ready, _, _ = select.select([self._fd], [], [], left)
                if not ready:
                    return b""
                chunk = os.read(self._fd, n)
                if not chunk:
                    raise OSError("end of file")
                return chunk
            self._ser.timeout = left
            chunk = self._ser.read(1)
            if chunk:
                chunk += self._ser.read(min(n - 1, self._ser.in_waiting))
            return chunk
        except Exception as exc:  # noqa: BLE001 - OSError (EIO: hung up), SerialException
            raise LinkError(f"serial port {self.port} closed or failed "
                            f"({_serial_reason(exc)})") from exc

    def close(self) -> None:
        """Close the port; idempotent."""
        ser, self._ser, self._fd = self._ser, None, None
        if ser is not None:
            with contextlib.suppress(Exception):
                ser.close()

    def __del__(self) -> None:  # pragma: no cover - best effort
        with contextlib.suppress(Exception):
            self.close()


def _serial_reason(exc: BaseException) -> str:
    """pyserial's error without its repetitions: ``[Errno 2] could not open port x:
    [Errno 2] No such file or directory: 'x'`` -> ``No such file or directory``."""
    err = getattr(exc, "errno", None)
    if err:
        return os.strerror(err)
    text = " ".join(str(exc).split())
    for marker in ("] ",):
        if marker in text:
            tail = text.rsplit(marker, 1)[1]
            return tail.split(": '")[0] or text
    return text or type(exc).__name__
