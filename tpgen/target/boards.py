"""Target stage: the boards the firmware runs on, as data.

A board is one folder ``firmware/boards/<board>/`` holding its description,
``board.toml``, and its C files: ``board.h`` (register map, clock, UART, the
``BOARD_*`` macros the common code uses), the board's ``*.c`` (startup and vector
table, clock setup, the UART driver the PIL HAL uses) and ``link.ld``. The control
loop (``firmware/main.c``), the HAL interface (``hal.h``) and the frame protocol
(``hal_pil_uart.c``, ``pil_protocol.h``) are common to every board. Adding a board
means adding a folder with those files and one ``board.toml``; nothing else in
tpgen names a board.

``board.toml``::

    name = "stm32f4"                      # = the folder's name
    title = "STM32F405/F407/F446 ..."     # one line for humans
    core = "cortex-m4"
    cpu_flags = ["-mcpu=cortex-m4", "-mthumb", "-mfloat-abi=soft"]
    clock_hz = 168000000                  # the clock the firmware sets up
    fallback_clock_hz = 16000000          # the clock it falls back to (optional)
    semihosting = false                   # may the PIL image use semihosting?
    flash_wait_states = 5                 # at clock_hz
    [flash]                               # where the image goes
    origin = 0x08000000
    size = 524288
    [ram]
    origin = 0x20000000
    size = 131072
    [uart]                                # the PIL/HIL serial port
    name = "USART1"
    base = 0x40011000
    pins = "PA9 (TX), PA10 (RX), AF7"
    [qemu]                                # optional: the emulated machine
    machine = "netduinoplus2"
    [probe]                               # how `tpgen flash` programs it
    openocd = ["-f", "interface/stlink.cfg", "-f", "target/stm32f4x.cfg"]
    openocd_program = ["program {image} {address} {verify} reset exit"]  # -c commands
    openocd_verify = "verify"             # what {verify} becomes with --verify
    pyocd_target = "stm32f405rgtx"        # pyocd commander --target
    pyocd_program = ["load {image} {address}", "{verify}", "reset"]     # its -c commands
    pyocd_verify = "compare {address} {image}"

The ``[probe]`` commands name the image through placeholders that ``tpgen flash``
fills in (:func:`tpgen.target.flash.flash_command`): ``{image}`` (the ``.bin``),
``{address}`` (the load address), ``{bytes}``, ``{initial_sp}`` and ``{entry}`` (the
image's initial stack pointer and reset handler), ``{verify}``.

:func:`load_board` reads and checks one; :func:`board_names` lists them.
"""

from __future__ import annotations

import tomllib
from importlib.resources import files
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import InputError

__all__ = ["Board", "MemoryRegion", "board_names", "load_board", "boards_dir",
           "DEFAULT_BOARD"]

#: The board of a build that names none (the emulated MPS2-AN386, as before boards).
DEFAULT_BOARD = "mps2-an386"


@dataclass(frozen=True)
class MemoryRegion:
    """A memory region of a board: ``origin`` (bytes address) and ``size`` [bytes]."""

    origin: int
    size: int

    @property
    def end(self) -> int:
        return self.origin + self.size


@dataclass(frozen=True)
class Board:
    """One board's description (``firmware/boards/<name>/board.toml``).

    Attributes
    ----------
    name : str
        The board's name, also its folder's (``--board`` takes it).
    title : str
        One line for humans (``tpgen firmware`` prints it).
    core : str
        The CPU core (``cortex-m4``).
    cpu_flags : tuple of str
        The compiler's core flags; the instruction counter compiles the step with
        the same flags.
    clock_hz : int
        The core and SysTick clock the firmware sets up.
    fallback_clock_hz : int or None
        The clock the firmware falls back to when the configured one does not
        start (STM32F4: the 16 MHz HSI when the crystal or the PLL is not ready).
    semihosting : bool
        Whether a PIL image may report its exit through semihosting (only where a
        debugger or an emulator always catches it).
    flash, ram : MemoryRegion
        Where the image is loaded and where data, bss and the stack live.
    flash_wait_states : int
        Flash wait states at ``clock_hz`` (worst-case timing).
    uart : dict
        The PIL/HIL serial port: ``name``, ``base`` and ``pins`` at least.
    qemu_machine : str or None
        ``qemu-system-arm -M`` machine that emulates the board, None if none does.
    probe : dict
        How ``tpgen flash`` programs the board: the ``[probe]`` table as written
        (``openocd`` arguments, ``openocd_program`` and ``openocd_verify``,
        ``pyocd_target``, ``pyocd_program`` and ``pyocd_verify``); checked by
        :mod:`tpgen.target.flash` when it is used.
    folder : Path
        The board's folder (its C files and ``link.ld``).
    """

    name: str
    title: str
    core: str
    cpu_flags: tuple[str, ...]
    clock_hz: int
    fallback_clock_hz: int | None
    semihosting: bool
    flash: MemoryRegion
    ram: MemoryRegion
    flash_wait_states: int
    uart: dict
    qemu_machine: str | None
    probe: dict = field(default_factory=dict)
    folder: Path = Path()

    @property
    def c_files(self) -> tuple[Path, ...]:
        """The board's C sources, sorted (compiled into every image for it)."""
        return tuple(sorted(self.folder.glob("*.c")))

    @property
    def linker_script(self) -> Path:
        return self.folder / "link.ld"

    def to_dict(self) -> dict:
        """What a manifest or a build record says about the board."""
        return {"name": self.name, "title": self.title, "core": self.core,
                "clock_hz": self.clock_hz, "fallback_clock_hz": self.fallback_clock_hz,
                "flash": {"origin": self.flash.origin, "size": self.flash.size},
                "ram": {"origin": self.ram.origin, "size": self.ram.size},
                "uart": dict(self.uart), "qemu_machine": self.qemu_machine}


def firmware_source_dir() -> Path:
    """Directory of the firmware sources (``Makefile``, ``main.c``, ...).

    Looked up as package data (importlib.resources ``tpgen.firmware_src``, the name
    pyproject gives the repository's ``firmware/`` directory), then in the installed
    package (``tpgen/firmware_src``), then as the repository's top-level ``firmware/``
    directory (source checkout).

    Returns
    -------
    Path

    Raises
    ------
    FileNotFoundError
        If no candidate holds the firmware sources.
    """
    candidates: list[Path] = []
    try:
        candidates.append(Path(str(files("tpgen.firmware_src"))))
    except Exception:  # noqa: BLE001 - not importable as a package in this layout
        pass
    pkg = Path(__file__).resolve().parents[1]            # tpgen/
    candidates += [pkg / "firmware_src", pkg.parent / "firmware"]
    for c in candidates:
        if (c / "Makefile").is_file() and (c / "main.c").is_file() and (c / "hal.h").is_file():
            return c
    raise FileNotFoundError("firmware sources not found; looked in "
                            + ", ".join(str(c) for c in candidates))


def boards_dir() -> Path:
    """``firmware/boards`` of the installed firmware sources."""
    return firmware_source_dir() / "boards"


def board_names() -> list[str]:
    """The boards there are (folders with a ``board.toml``), sorted."""
    d = boards_dir()
    return sorted(p.parent.name for p in d.glob("*/board.toml"))


def _bad(name: str, key: str, what: str) -> InputError:
    return InputError(f"board {name}: {key}", what)


def _int(t: dict, key: str, name: str, *, positive: bool = True) -> int:
    v = t.get(key)
    if not isinstance(v, int) or isinstance(v, bool) or (positive and v <= 0) or v < 0:
        raise _bad(name, key, f"must be a {'positive' if positive else 'non-negative'} "
                   f"integer, got {v!r}")
    return v


def _region(t: dict, key: str, name: str) -> MemoryRegion:
    r = t.get(key)
    if not isinstance(r, dict):
        raise _bad(name, key, "must be a table with origin and size")
    return MemoryRegion(_int(r, "origin", f"{name}: {key}", positive=False),
                        _int(r, "size", f"{name}: {key}"))


def load_board(name: str) -> Board:
    """Read and check the description of board ``name``.

    Raises
    ------
    InputError
        No such board (the message lists the boards there are), or its
        ``board.toml`` is malformed (the message names the key).
    """
    names = board_names()
    if name not in names:
        raise InputError("--board", f"unknown board {name!r}; the boards are: "
                         f"{', '.join(names)}")
    folder = boards_dir() / name
    try:
        t = tomllib.loads((folder / "board.toml").read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise _bad(name, "board.toml", f"cannot be read: {exc}") from None
    if t.get("name") != name:
        raise _bad(name, "name", f"must be the folder's name {name!r}, got {t.get('name')!r}")
    flags = t.get("cpu_flags")
    if not (isinstance(flags, list) and flags and all(isinstance(f, str) for f in flags)):
        raise _bad(name, "cpu_flags", "must be a non-empty list of strings")
    uart = t.get("uart")
    if not (isinstance(uart, dict) and isinstance(uart.get("name"), str)):
        raise _bad(name, "uart", "must be a table with at least a name")
    fallback = t.get("fallback_clock_hz")
    qemu = t.get("qemu", {})
    board = Board(
        name=name, title=str(t.get("title", name)), core=str(t.get("core", "")),
        cpu_flags=tuple(flags), clock_hz=_int(t, "clock_hz", name),
        fallback_clock_hz=None if fallback is None else _int(t, "fallback_clock_hz", name),
        semihosting=bool(t.get("semihosting", False)),
        flash=_region(t, "flash", name), ram=_region(t, "ram", name),
        flash_wait_states=_int(t, "flash_wait_states", name, positive=False)
        if "flash_wait_states" in t else 0,
        uart=dict(uart), qemu_machine=qemu.get("machine") if isinstance(qemu, dict) else None,
        probe=dict(t.get("probe", {})), folder=folder)
    if not board.linker_script.is_file() or not (folder / "board.h").is_file():
        raise _bad(name, "folder", f"{folder} must hold board.h and link.ld")
    return board
