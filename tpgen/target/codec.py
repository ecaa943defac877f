"""Target stage: the PIL/HIL wire format (protocol v4), as pure functions over bytes.

The firmware built with ``hal="pil"`` (:func:`tpgen.target.firmware.build_firmware`)
speaks frames over its UART: every STEP carries the state ``x`` (the controller's
Q-format integers), followed by the reference ``r`` of a module with integral action
(``NR`` words), and its reply the command ``u`` computed by the real Cortex-M4 code
(and the cycles of the step where the core's cycle counter runs).  A module with a TP
observer (HELLO ``NY`` > 0, new in v4) reads no state: its STEP carries the ``NY`` raw
sensor words (encoder count, ADC code) and its OK the command ``u`` and the estimate
x̂ it was computed from (``NX`` words), so that the host checks both word for word
(:func:`ok_lengths`, :func:`decode_ok_estimate`).

Frame format (see ``firmware/README.md``, all multi-byte fields little endian)::

    host -> target : A5 TYPE SEQ LEN payload[LEN] CRC16
    target -> host : 5A STAT SEQ LEN payload[LEN] CRC16

with CRC-16/CCITT-FALSE over everything after the sync byte.  The constants mirror
``firmware/pil_protocol.h`` and ``firmware/fw.h``.

This module is the codec and nothing else: no I/O, no clock.  It encodes the host's
frames (:func:`encode_step`, :func:`encode_hello`, :func:`encode_stop`), checks and
splits the target's (:func:`decode_frame`, and :class:`FrameDecoder` for a stream of
received bytes that may hold noise, partial or damaged frames), and reads their
payloads: the HELLO (:class:`TargetInfo`, compared with the host's module,
:class:`ModuleIdentity`, by :func:`hello_mismatch`), OK (:func:`decode_ok`), BYE
(:class:`Bye`), EXIT (:func:`decode_exit_frame`) and the rejections
(:func:`describe_rejection`).  The state machine that speaks these frames over a link
is :mod:`tpgen.target.protocol`.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import NamedTuple, Sequence

from ..errors import PilError

__all__ = [
    "PIL_PROTO_VERSION",
    "MAX_REPLY_BYTES",
    "HELLO_MIN_BYTES",
    "REPLY_LENGTHS",
    "RX_RING_BYTES",
    "CLOCK_STATUS",
    "EXIT_MEANING",
    "REJECTION_NAMES",
    "CURABLE_REJECTIONS",
    "TargetInfo",
    "ModuleIdentity",
    "Bye",
    "CorruptFrame",
    "FrameDecoder",
    "crc16_ccitt_false",
    "encode_frame",
    "encode_step",
    "encode_stop",
    "encode_hello",
    "restamp",
    "decode_frame",
    "decode_ok",
    "decode_ok_estimate",
    "ok_lengths",
    "decode_bye",
    "decode_exit_frame",
    "describe_exit_frame",
    "FAULT_RECORD_FIELDS",
    "decode_fault_record",
    "describe_fault_record",
    "describe_rejection",
    "hello_mismatch",
    "max_window",
]

# ---- protocol constants (mirror of firmware/pil_protocol.h) -------------
PIL_PROTO_VERSION = 4          # 4: NY sensor words (a TP observer); 3: HELLO on request,
                               # replayed SEQ, cycles, sessions
PIL_SYNC_H2T = 0xA5
PIL_SYNC_T2H = 0x5A
PIL_T_STEP = 0x01
PIL_T_STOP = 0x02
PIL_T_HELLO = 0x03
PIL_T_SETPOINT = 0x04        # the drive's bench mode: int32 target [counts]
PIL_S_OK = 0x00
PIL_S_HELLO = 0x01
PIL_S_BYE = 0x02
PIL_S_EXIT = 0x03
PIL_S_FAULT = 0x04
PIL_S_TELEMETRY = 0x05       # the drive's bench mode (tpgen.target.bench)
PIL_S_ERR_CRC = 0x80
PIL_S_ERR_SEQ = 0x81
PIL_S_ERR_LEN = 0x82
PIL_S_ERR_TYPE = 0x83
PIL_S_ERR_SESSION = 0x84
PIL_HEADER_BYTES = 4
PIL_CRC_BYTES = 2
PIL_MAX_PAYLOAD = 255
PIL_MAX_NAME = 32              # longest module or board name in the HELLO
PIL_OK_BYTES = 4               # OK payload: u
PIL_OK_CYCLES_BYTES = 8        # OK payload: u, cycles
PIL_BYE_BYTES = 12
PIL_REPLAY_DEPTH = 16          # executed STEPs whose replies the target keeps
PIL_HELLO_VERSION = 0
PIL_HELLO_NX = 1
PIL_HELLO_NR = 2
PIL_HELLO_FLAGS = 3
PIL_HELLO_PERIOD = 4
PIL_HELLO_CLOCK_HZ = 8
PIL_HELLO_CLOCK_STATUS = 12
PIL_HELLO_U_FRAC = 13
PIL_HELLO_MODEL = 14
PIL_HELLO_NY = 22              # u8: sensor words per STEP (0: the state words)
PIL_HELLO_FIXED = 23           # HELLO bytes before x_frac[]
PIL_MODEL_HASH_BYTES = 8
PIL_FLAG_HOST_CLOCKED = 0x01   # one tick per STEP
PIL_FLAG_CYCLE_COUNTER = 0x02  # the DWT cycle counter runs: OK carries cycles
PIL_FLAG_EXIT_ON_STOP = 0x04   # the firmware exits after BYE (semihosting)
#: Size of the firmware's UART receive ring (``RX_SIZE`` in hal_pil_uart.c).
RX_RING_BYTES = 256
#: The longest reply once a session runs (an EXIT frame's 16 bytes; a target with a TP
#: observer: the longer of that and its OK, :func:`ok_lengths`): a sync byte followed by
#: a longer LEN is noise.
MAX_REPLY_BYTES = 16
#: The shortest HELLO reply: the part every protocol version's HELLO has (version, NX,
#: NR, flags, period); the rest is checked by :meth:`TargetInfo.from_payload`.
HELLO_MIN_BYTES = PIL_HELLO_PERIOD + 4
#: The LENs a reply of each STAT has (the HELLO: from :data:`HELLO_MIN_BYTES` up to the
#: decoder's ``max_len``).  A sync byte followed by another STAT, or by a LEN its STAT
#: does not have, starts no frame.
REPLY_LENGTHS = {
    PIL_S_OK: frozenset({PIL_OK_BYTES, PIL_OK_CYCLES_BYTES}),
    PIL_S_BYE: frozenset({PIL_BYE_BYTES}),
    PIL_S_EXIT: frozenset({16}),
    PIL_S_FAULT: frozenset({44}),
    PIL_S_TELEMETRY: frozenset(4 * (9 + nx) for nx in range(1, 55)),   # firmware/bench.h
    **{err: frozenset({4}) for err in (PIL_S_ERR_CRC, PIL_S_ERR_SEQ, PIL_S_ERR_LEN,
                                       PIL_S_ERR_TYPE, PIL_S_ERR_SESSION)},
}

# firmware exit codes (mirror of firmware/fw.h)
FW_EXIT_OK = 0
FW_EXIT_PROTOCOL_ERRORS = 1
FW_EXIT_HARDFAULT = 3
FW_EXIT_UNEXPECTED_IRQ = 4
FW_EXIT_MEMMANAGE = 5
FW_EXIT_BUSFAULT = 6
FW_EXIT_USAGEFAULT = 7
FW_EXIT_NMI = 8
FW_EXIT_FALLBACK_CLOCK = 9
FW_EXIT_OVERCURRENT = 16
FW_EXIT_BREAK = 17
FW_EXIT_OVERRUN = 18
FW_EXIT_LATCHED = 19

#: ``board_clock_status()`` (firmware/board_if.h): why the clock is what it is.
CLOCK_STATUS = {0: "nominal", 1: "fallback: the crystal (HSE) did not start",
                2: "fallback: the PLL did not lock",
                3: "fallback: the switch to the PLL failed",
                4: "fallback: FLASH_ACR did not take the wait states",
                5: "fallback: the F446's over-drive did not come up"}

#: What each rejection status means.
REJECTION_NAMES = {
    PIL_S_ERR_CRC: "CRC mismatch",
    PIL_S_ERR_SEQ: "unexpected sequence number",
    PIL_S_ERR_LEN: "wrong payload length",
    PIL_S_ERR_TYPE: "unknown frame type",
    PIL_S_ERR_SESSION: "no session (no HELLO since the target started or stopped)",
}
#: Rejections a resend can cure (the frame was damaged or lost on the way).
CURABLE_REJECTIONS = frozenset({PIL_S_ERR_CRC, PIL_S_ERR_SEQ})


# ---- codec -----------------------------------------------------------------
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


def encode_frame(sync: int, kind: int, seq: int, payload: bytes) -> bytearray:
    """One frame in either direction: ``sync kind seq len payload CRC``.

    Parameters
    ----------
    sync : int
        ``PIL_SYNC_H2T`` (host to target) or ``PIL_SYNC_T2H`` (replies).
    kind : int
        Frame type (host) or status (target).
    seq : int
        Sequence number (taken modulo 256).
    payload : bytes
        At most ``PIL_MAX_PAYLOAD`` bytes.

    Returns
    -------
    bytearray
        The frame, CRC low byte first.

    Raises
    ------
    ValueError
        The payload is too long.
    """
    if len(payload) > PIL_MAX_PAYLOAD:
        raise ValueError(f"payload of {len(payload)} bytes exceeds {PIL_MAX_PAYLOAD}")
    body = bytes((kind, seq & 0xFF, len(payload))) + payload
    crc = crc16_ccitt_false(body)
    return bytearray((sync,)) + body + struct.pack("<H", crc)


def encode_step(seq: int, x: Sequence[int], r: Sequence[int] = ()) -> bytearray:
    """Host-to-target STEP frame carrying the state ``x`` and the reference ``r``
    (int32 each).

    Parameters
    ----------
    seq : int
        Sequence number (taken modulo 256).
    x : sequence of int
        State in the controller's Q formats; each must fit int32.
    r : sequence of int
        Reference words of a module with integral action (``theta_ref`` in theta's
        Q format); empty for a regulation module.

    Returns
    -------
    bytearray
        ``A5 01 SEQ 4*(NX+NR) x[0..NX-1] r[0..NR-1] CRC``.

    Raises
    ------
    ValueError
        A value does not fit int32.
    """
    words = [*x, *r]
    try:
        payload = struct.pack(f"<{len(words)}i", *(int(v) for v in words))
    except struct.error as exc:
        what = "state and reference values" if len(r) else "state values"
        raise ValueError(f"{what} must fit int32: {list(x)!r}"
                         + (f", {list(r)!r}" if len(r) else "")) from exc
    return encode_frame(PIL_SYNC_H2T, PIL_T_STEP, seq, payload)


def encode_stop(seq: int) -> bytearray:
    """Host-to-target STOP frame: ``A5 02 SEQ 00 CRC`` (the target accepts any SEQ)."""
    return encode_frame(PIL_SYNC_H2T, PIL_T_STOP, seq, b"")


def encode_hello(seq: int) -> bytearray:
    """Host-to-target HELLO request: ``A5 03 SEQ 00 CRC``; the reply echoes ``seq``."""
    return encode_frame(PIL_SYNC_H2T, PIL_T_HELLO, seq, b"")


def restamp(frame: bytearray, seq: int) -> bytearray:
    """Give an encoded frame another sequence number (patches SEQ and the CRC)."""
    frame[2] = seq & 0xFF
    frame[-2:] = struct.pack("<H", crc16_ccitt_false(memoryview(frame)[1:-2]))
    return frame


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


def max_window(nx: int, nr: int = 0) -> int:
    """Most STEP frames of ``nx`` state and ``nr`` reference values that fit the
    target's receive ring at once.

    Parameters
    ----------
    nx : int
        Number of state values per frame (of a module with a TP observer: its
        ``NY`` sensor words).
    nr : int
        Number of reference values per frame (integral action).

    Returns
    -------
    int
        ``RX_RING_BYTES // frame_bytes`` (14 for NX = 3, 11 for NX = 3 and NR = 1),
        at most ``PIL_REPLAY_DEPTH`` (every frame in flight can be resent).
    """
    frame = PIL_HEADER_BYTES + 4 * (nx + nr) + PIL_CRC_BYTES
    return min(RX_RING_BYTES // frame, PIL_REPLAY_DEPTH)


# ---- who the target is ---------------------------------------------------------
@dataclass(frozen=True)
class TargetInfo:
    """What the firmware answers to a HELLO request.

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
    nr : int
        Number of reference words a STEP carries after the state (``CTRL_NR``: 1 for
        a module with integral action, 0 for a regulation module).
    cycle_counter : bool
        The core's DWT cycle counter runs: every OK reply carries the cycles of
        ``<name>_step`` (qemu has none).
    exits_on_stop : bool
        The firmware exits after BYE (a semihosting build: qemu's exit status is the
        firmware's); else it waits for the next session.
    clock_hz : int
        The core clock in use (``board_clock_hz()``).
    clock_status : int
        ``board_clock_status()``: 0 nominal, else why it fell back (:data:`CLOCK_STATUS`).
    u_frac, x_frac, r_frac
        Fractional bits of the output, of each state word and of each reference word.
    model_hash : str
        The first ``PIL_MODEL_HASH_BYTES`` bytes of the model's SHA-256, in hex
        (zeros: the module records none).
    board : str
        The board the image was built for (``BOARD_NAME_STR``).
    ny : int
        Sensor words a STEP carries instead of the state (``CTRL_NY``: the encoder
        count and the ADC code of a module with a TP observer; 0: the state words).
    """

    version: int
    nx: int
    host_clocked: bool
    sample_period_ns: int
    name: str
    nr: int = 0
    cycle_counter: bool = False
    exits_on_stop: bool = True
    clock_hz: int = 0
    clock_status: int = 0
    u_frac: int = 0
    x_frac: tuple[int, ...] = ()
    r_frac: tuple[int, ...] = ()
    model_hash: str = "0" * (2 * PIL_MODEL_HASH_BYTES)
    board: str = ""
    ny: int = 0

    @classmethod
    def from_payload(cls, payload: bytes) -> "TargetInfo":
        """Read a HELLO reply payload (see ``firmware/pil_protocol.h``).

        Parameters
        ----------
        payload : bytes

        Returns
        -------
        TargetInfo

        Raises
        ------
        PilError
            Too short, or its lengths disagree (another protocol version, or damage).
        """
        if len(payload) < 1:
            raise PilError("empty HELLO from the target")
        if payload[0] != PIL_PROTO_VERSION:          # a v2 layout: say which, refuse later
            ver, nx, nr, flags, period = struct.unpack_from("<BBBBI", payload.ljust(8, b"\0"))
            return cls(version=ver, nx=nx, nr=nr, host_clocked=bool(flags & 1),
                       sample_period_ns=period,
                       name=payload[8:].decode("ascii", "replace"))
        try:
            ver, nx, nr, flags, period, clock, cstat, ufrac = struct.unpack_from(
                "<BBBBIIBb", payload)
            model = payload[PIL_HELLO_MODEL:PIL_HELLO_NY]
            ny = payload[PIL_HELLO_NY]
            i = PIL_HELLO_FIXED
            xf = struct.unpack_from(f"<{nx}b", payload, i)
            i += nx
            rf = struct.unpack_from(f"<{nr}b", payload, i)
            i += nr
            names = []
            for _ in range(2):
                n = payload[i]
                names.append(payload[i + 1:i + 1 + n].decode("ascii", "replace"))
                i += 1 + n
            if i != len(payload) or len(model) != PIL_MODEL_HASH_BYTES:
                raise IndexError
        except (struct.error, IndexError):
            raise PilError(f"malformed HELLO from the target ({len(payload)} bytes)") from None
        return cls(version=ver, nx=nx, nr=nr, host_clocked=bool(flags & PIL_FLAG_HOST_CLOCKED),
                   sample_period_ns=period, name=names[0],
                   cycle_counter=bool(flags & PIL_FLAG_CYCLE_COUNTER),
                   exits_on_stop=bool(flags & PIL_FLAG_EXIT_ON_STOP),
                   clock_hz=clock, clock_status=cstat, u_frac=ufrac, x_frac=tuple(xf),
                   r_frac=tuple(rf), model_hash=model.hex(), board=names[1], ny=ny)

    def to_payload(self) -> bytes:
        """The HELLO reply payload the firmware sends (the inverse of :meth:`from_payload`).

        Returns
        -------
        bytes
        """
        flags = ((PIL_FLAG_HOST_CLOCKED if self.host_clocked else 0)
                 | (PIL_FLAG_CYCLE_COUNTER if self.cycle_counter else 0)
                 | (PIL_FLAG_EXIT_ON_STOP if self.exits_on_stop else 0))
        xf = tuple(self.x_frac) or (0,) * self.nx
        rf = tuple(self.r_frac) or (0,) * self.nr
        name = self.name.encode("ascii")[:PIL_MAX_NAME]
        board = self.board.encode("ascii")[:PIL_MAX_NAME]
        return (struct.pack("<BBBBIIBb", self.version, self.nx, self.nr, flags,
                            self.sample_period_ns, self.clock_hz, self.clock_status,
                            self.u_frac)
                + bytes.fromhex(self.model_hash) + bytes((self.ny,))
                + struct.pack(f"<{len(xf)}b{len(rf)}b", *xf, *rf)
                + bytes((len(name),)) + name + bytes((len(board),)) + board)

    @property
    def clock(self) -> str:
        """The clock in words: ``"16 MHz (fallback: the crystal (HSE) did not start)"``."""
        why = CLOCK_STATUS.get(self.clock_status, f"status {self.clock_status}")
        return f"{self.clock_hz / 1e6:g} MHz ({why})"


@dataclass(frozen=True)
class ModuleIdentity:
    """What the host's module says the target must be running (each field None: not
    checked).

    Attributes
    ----------
    name : str
        Module name.
    nx, nr : int
        State and reference words per STEP.
    model_hash : str
        The first ``PIL_MODEL_HASH_BYTES`` bytes of the manifest's ``model_sha256``
        in hex; None: the module records none (not checked).
    sample_period_ns : int
    x_frac, r_frac : tuple of int
    u_frac : int
        The plan: fractional bits of every word.
    board : str
        The board the host expects (``--board``).
    ny : int
        Sensor words per STEP (a module with a TP observer; 0: the state words).
    """

    name: str | None = None
    nx: int | None = None
    nr: int | None = None
    model_hash: str | None = None
    sample_period_ns: int | None = None
    x_frac: tuple[int, ...] | None = None
    r_frac: tuple[int, ...] | None = None
    u_frac: int | None = None
    board: str | None = None
    ny: int | None = None


def _model_label(h: str | None) -> str:
    return "none recorded" if not h or set(h) == {"0"} else h


def hello_mismatch(info: TargetInfo, want: ModuleIdentity) -> str | None:
    """Why the target's HELLO disagrees with the host's module (None: it agrees); one
    line naming both sides."""
    if info.version != PIL_PROTO_VERSION:
        return (f"firmware speaks PIL protocol v{info.version}, host v{PIL_PROTO_VERSION}: "
                "build and flash the firmware again with this tpgen")
    if want.ny is not None and info.ny != want.ny:
        return (f"firmware reads NY={info.ny} sensor words per STEP, the module "
                + (f"reads {want.ny} (its TP observer)" if want.ny else
                   "reads the state (no observer)"))
    if want.nx is not None and info.nx != want.nx:
        return f"firmware expects NX={info.nx} state words per STEP, the module has {want.nx}"
    if want.nr is not None and info.nr != want.nr:
        return (f"firmware expects NR={info.nr} reference words per STEP, the module "
                f"takes {want.nr} ({'integral action' if want.nr else 'regulation'})")
    if want.name is not None and info.name != want.name[:PIL_MAX_NAME]:
        return (f"firmware runs module {info.name!r} (model {_model_label(info.model_hash)}),"
                f" the host's module is {want.name!r} (model {_model_label(want.model_hash)})")
    if want.model_hash is not None and info.model_hash != want.model_hash:
        return (f"firmware runs module {info.name!r} of model "
                f"{_model_label(info.model_hash)}, the host's {want.name or info.name!r} is of "
                f"model {_model_label(want.model_hash)} (another design: build and flash "
                "the firmware again)")
    plan = [("sample period", f"{info.sample_period_ns} ns", want.sample_period_ns,
             info.sample_period_ns, lambda v: f"{v} ns"),
            ("x frac bits", list(info.x_frac), want.x_frac, tuple(info.x_frac), list),
            ("r frac bits", list(info.r_frac), want.r_frac, tuple(info.r_frac), list),
            ("u frac bits", info.u_frac, want.u_frac, info.u_frac, lambda v: v)]
    for what, shown, expected, got, fmt in plan:
        if expected is not None and got != (tuple(expected) if isinstance(expected, (list, tuple))
                                            else expected):
            return (f"firmware's plan differs from the module's: {what} {shown} on the "
                    f"target, {fmt(expected)} in the module")
    if want.board is not None and info.board != want.board:
        return f"firmware was built for board {info.board!r}, the host expects {want.board!r}"
    return None


EXIT_MEANING = {
    FW_EXIT_OK: "clean stop",
    FW_EXIT_PROTOCOL_ERRORS: "stopped after rejecting frames",
    FW_EXIT_HARDFAULT: "HardFault",
    FW_EXIT_UNEXPECTED_IRQ: "unexpected interrupt",
    FW_EXIT_MEMMANAGE: "MemManage fault (MPU: the stack guard)",
    FW_EXIT_BUSFAULT: "BusFault",
    FW_EXIT_USAGEFAULT: "UsageFault",
    FW_EXIT_NMI: "NMI (clock security system: the HSE failed)",
    FW_EXIT_FALLBACK_CLOCK: "on the fallback clock: the controller did not start",
    FW_EXIT_OVERCURRENT: "over-current trip (ADC analog watchdog)",
    FW_EXIT_BREAK: "break input (TIM1 BKIN)",
    FW_EXIT_OVERRUN: "control tick overrun",
    FW_EXIT_LATCHED: "the last run ended in a fault or a watchdog reset: the drive stays "
                     "off until the next reset",
}


def decode_exit_frame(payload: bytes) -> dict[str, int]:
    """The EXIT frame's payload (``fw_exit()`` of a build without semihosting):
    ``status`` (``FW_EXIT_*``), ``clock_hz``, ``clock_status``, ``ticks``."""
    status, clock_hz, clock_status, ticks = struct.unpack("<IIII", payload)
    return {"status": status, "clock_hz": clock_hz, "clock_status": clock_status,
            "ticks": ticks}


def describe_exit_frame(payload: bytes) -> str:
    """One phrase for an EXIT frame: ``exit status 3 (HardFault)``."""
    st = decode_exit_frame(payload)["status"]
    return f"exit status {st} ({EXIT_MEANING.get(st, 'unknown')})"


#: The words of the fault record (``firmware/fault.h``, the FAULT frame's payload).
FAULT_RECORD_FIELDS = ("magic", "reason", "cfsr", "hfsr", "mmfar", "bfar", "pc", "lr",
                       "psr", "ticks", "check")


def decode_fault_record(payload: bytes) -> dict[str, int]:
    """A FAULT frame's payload: the record's 11 words by name (:data:`FAULT_RECORD_FIELDS`)."""
    return dict(zip(FAULT_RECORD_FIELDS, struct.unpack("<11I", payload)))


def describe_fault_record(rec: dict[str, int]) -> str:
    """One phrase for a fault record: ``BusFault after 300 ticks at pc 0x08000F1C (CFSR
    0x00008200, BFAR 0x30000000)`` — the fault address only where CFSR says it is valid
    (MMARVALID bit 7, BFARVALID bit 15; ARMv7-M ARM B3.2.15)."""
    r = rec["reason"]
    out = (f"{EXIT_MEANING.get(r, f'reason {r}')} after {rec['ticks']} ticks at pc "
           f"0x{rec['pc']:08X} (CFSR 0x{rec['cfsr']:08X}")
    if rec["cfsr"] & (1 << 7):
        out += f", MMFAR 0x{rec['mmfar']:08X}"
    if rec["cfsr"] & (1 << 15):
        out += f", BFAR 0x{rec['bfar']:08X}"
    return out + ")"


def describe_rejection(kind: int, rseq: int, payload: bytes) -> str:
    """One line for a rejection reply ``kind`` (one of :data:`REJECTION_NAMES`) to frame
    ``rseq``: ``target rejected frame seq 4: unexpected sequence number (status 0x81,
    target expected seq 3)``."""
    extra = ""
    if kind == PIL_S_ERR_SEQ and len(payload) == 4:
        extra = f", target expected seq {struct.unpack('<I', payload)[0]}"
    return (f"target rejected frame seq {rseq}: {REJECTION_NAMES[kind]} "
            f"(status 0x{kind:02X}{extra})")


# ---- the payloads of OK and BYE ---------------------------------------------------
class Bye(NamedTuple):
    """The target's BYE: what it counted in the session."""

    steps: int       #: STEPs executed (the controller stepped)
    rejected: int    #: frames refused with an error status
    replayed: int    #: repeated STEPs answered from the reply cache


def decode_bye(payload: bytes) -> Bye:
    """The BYE payload: three uint32, ``steps rejected replayed``."""
    return Bye(*struct.unpack("<III", payload))


def ok_lengths(estimate_words: int = 0) -> frozenset[int]:
    """The LENs of an OK reply: u (:data:`PIL_OK_BYTES`) or u and the cycles
    (:data:`PIL_OK_CYCLES_BYTES`), and for a target with a TP observer (HELLO NY > 0)
    the ``estimate_words`` = NX words of x̂ after u, before the cycles:
    ``4 + 4 NX`` or ``8 + 4 NX`` bytes."""
    extra = 4 * int(estimate_words)
    return frozenset({PIL_OK_BYTES + extra, PIL_OK_CYCLES_BYTES + extra})


def decode_ok_estimate(payload: bytes, nx: int) -> tuple[int, tuple[int, ...], int | None]:
    """The OK payload of a target with a TP observer: ``(u, xhat, cycles)``, ``u`` the
    command applied over this sample and ``xhat`` (``nx`` int32) the estimate it was
    computed from; ``cycles`` None without a running cycle counter."""
    n = len(payload) // 4
    words = struct.unpack(f"<i{nx}i" + ("I" if n == nx + 2 else ""), payload)
    return words[0], tuple(words[1:1 + nx]), (words[nx + 1] if n == nx + 2 else None)


def decode_ok(payload: bytes) -> tuple[int, int | None]:
    """An OK payload: ``(u, cycles)``; ``cycles`` None for the 4-byte payload of a target
    without a running cycle counter (``PIL_OK_BYTES``), else the uint32 after ``u``."""
    if len(payload) == PIL_OK_BYTES:
        return struct.unpack("<i", payload)[0], None
    u, c = struct.unpack("<iI", payload)
    return u, c


# ---- received bytes to frames ---------------------------------------------------------
class CorruptFrame(PilError):
    """A complete frame whose CRC is wrong.

    Parameters
    ----------
    got, want : int
        The CRC received and the CRC computed over the frame.
    """

    def __init__(self, got: int, want: int) -> None:
        self.got = got
        self.want = want
        super().__init__(f"corrupt frame: CRC 0x{got:04X} received, 0x{want:04X} computed")


class FrameDecoder:
    """The host's receive buffer: bytes in (:meth:`feed`), valid target frames out
    (:meth:`next_frame`), found by searching for the next valid frame.

    A candidate starts at a sync byte; it is a frame when its STAT is one the target
    sends, its LEN one that STAT has (:data:`REPLY_LENGTHS`, at most ``max_len``) and
    its CRC matches.  A candidate that fails is abandoned and the search resumes at
    the byte after its sync byte, so the bytes it spanned are searched again: a reply
    that lost or gained a byte never swallows the start of the reply after it
    (``firmware/hal_pil_uart.c`` searches the host's frames the same way).

    Attributes
    ----------
    buffer : bytearray
        Bytes received and not yet taken.
    max_len : int
        The longest LEN a reply may have: a sync byte followed by a longer LEN is
        noise (``PIL_MAX_PAYLOAD`` until the HELLO, :data:`MAX_REPLY_BYTES` after).
    noise_bytes : int
        Bytes dropped so far outside any valid frame (noise and damaged frames).
    corrupt_next : bool
        Fault injection (tests): the next complete frame is checked with the first
        bit of its payload flipped, so that its CRC fails.
    ok_lengths : frozenset of int
        The LENs an OK reply has (:func:`ok_lengths`; a target with a TP observer's
        carry the estimate too).
    """

    def __init__(self) -> None:
        self.buffer = bytearray()
        self.max_len = PIL_MAX_PAYLOAD
        self.noise_bytes = 0
        self.corrupt_next = False
        self.ok_lengths = REPLY_LENGTHS[PIL_S_OK]

    def feed(self, data: bytes) -> None:
        """Append received bytes."""
        self.buffer += data

    def clear(self) -> tuple[int, int]:
        """Drop every buffered byte.

        Returns
        -------
        tuple of int
            ``(have, need)``: the bytes that were buffered, and the bytes the frame at
            the head needed (its header's LEN; a header's 4 bytes if there was none).
        """
        rx = self.buffer
        have = len(rx)
        need = (PIL_HEADER_BYTES + rx[3] + PIL_CRC_BYTES
                if have >= PIL_HEADER_BYTES and rx[0] == PIL_SYNC_T2H
                else PIL_HEADER_BYTES)
        rx.clear()
        return have, need

    def starts_frame(self, stat: int, ln: int) -> bool:
        """Can a reply have status ``stat`` and LEN ``ln`` (the header check)?"""
        if stat == PIL_S_HELLO:
            return HELLO_MIN_BYTES <= ln <= self.max_len
        if stat == PIL_S_OK:
            return ln <= self.max_len and ln in self.ok_lengths
        return ln <= self.max_len and ln in REPLY_LENGTHS.get(stat, ())

    def next_frame(self) -> tuple[int, int, bytes] | None:
        """Take the first valid frame out of the buffer.

        Returns
        -------
        tuple or None
            ``(status, seq, payload)``; None: no complete frame yet (bytes before a
            sync byte that may still begin one are dropped).

        Raises
        ------
        CorruptFrame
            The candidate at the head is complete and its CRC is wrong: its sync byte
            is dropped (with the bytes up to the next sync byte, which cannot start a
            frame), and the search resumes after it.
        """
        rx = self.buffer
        n = len(rx)
        if n >= 6 and rx[0] == PIL_SYNC_T2H and self.starts_frame(rx[1], rx[3]):
            total = 6 + rx[3]                            # the usual case: one frame
            if n >= total and not self.corrupt_next:
                crc = rx[total - 2] | (rx[total - 1] << 8)
                if crc == crc16_ccitt_false(memoryview(rx)[1:total - 2]):
                    out = (rx[1], rx[2], bytes(rx[4:total - 2]))
                    del rx[:total]
                    return out
        return self._scan()

    def _scan(self) -> tuple[int, int, bytes] | None:
        """:meth:`next_frame` past the usual case: every sync byte is a candidate, and
        one whose header no reply has is passed over; the first valid frame is taken
        (with what came before it), a complete damaged one at the head raises, and the
        first that may still complete is kept with what follows it."""
        rx = self.buffer
        keep = None
        i = rx.find(PIL_SYNC_T2H)
        while i >= 0:
            if len(rx) - i < PIL_HEADER_BYTES:
                keep = i if keep is None else keep
                break
            if self.starts_frame(rx[i + 1], rx[i + 3]):
                total = PIL_HEADER_BYTES + rx[i + 3] + PIL_CRC_BYTES
                if len(rx) - i >= total:
                    got, want = self._crc_of(rx[i:i + total])
                    if got == want:
                        self.noise_bytes += i
                        body = rx[i:i + total]
                        del rx[:i + total]
                        return body[1], body[2], bytes(body[4:-2])
                    if keep is None:                 # a damaged frame at the head
                        self._drop(i + 1)
                        raise CorruptFrame(got, want)
                elif keep is None:
                    keep = i
            i = rx.find(PIL_SYNC_T2H, i + 1)
        self._drop(len(rx) if keep is None else keep)
        return None

    def _crc_of(self, body: bytearray) -> tuple[int, int]:
        """The CRC a complete candidate carries and the one computed over it (with the
        fault of ``corrupt_next`` applied, once)."""
        if self.corrupt_next:                        # fault injection (tests)
            self.corrupt_next = False
            body[PIL_HEADER_BYTES] ^= 0x01
        return body[-2] | (body[-1] << 8), crc16_ccitt_false(memoryview(body)[1:-2])

    def _drop(self, cut: int) -> None:
        """Drop the first ``cut`` bytes, and those after them up to the next sync byte
        (no frame starts there): noise."""
        rx = self.buffer
        nxt = rx.find(PIL_SYNC_T2H, cut) if cut else 0
        cut = len(rx) if nxt < 0 else nxt
        if cut:
            self.noise_bytes += cut
            del rx[:cut]
