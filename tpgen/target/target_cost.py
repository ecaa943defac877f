"""Target stage: the controller step's cost on the Cortex-M4, counted in an emulator.

:func:`count_step_instructions` compiles ``<name>.c`` with the firmware's
code-generation flags (:data:`tpgen.target.firmware.TARGET_CFLAGS`, i.e.
``arm-none-eabi-gcc -mcpu=cortex-m4 -mthumb -mfloat-abi=soft -O2``), links
it alone at a fixed address, loads it into the unicorn CPU emulator
(``UC_ARCH_ARM``, ``UC_MODE_THUMB | UC_MODE_MCLASS``, CPU model Cortex-M4)
and calls ``<name>_step(&state, x)`` directly (``<name>_step(&state, x, r)`` for a
module with integral action, ``r`` its reference words): the program counter starts at
the function's entry and the run ends when it returns to a stub address, so
exactly the instructions of the step (and of the run-time helpers it calls,
e.g. ``__aeabi_ldivmod``) are counted, one per executed instruction (an
instruction skipped by an IT block counts too, as on the core).  No harness
code runs.  The count is deterministic: same module, flags and input, same
number.

The same run records every executed instruction and the data words it read; its
worst-case cycles follow from the Cortex-M4 TRM's instruction timings with a board's
flash wait states as a parameter (:mod:`tpgen.target.cycles`, decoded with
``arm-none-eabi-objdump -d`` of the image). The stack depth of the step comes from
gcc's ``-fstack-usage`` and ``-fcallgraph-info=su`` (:func:`stack_usage`) and,
measured, from painting the stack before each call (``stack_bytes``).

A module with a TP observer: :func:`count_observe_instructions` calls
``<name>_observe(xhat, u, y)`` of the same image the same way, and :func:`observe_cost`
gives its record (the manifest's ``cortex_m4.observe``) over :func:`observe_inputs`,
inputs that drive every path of its code: its only data-dependent branches are the
saturations of its estimate words, and the interval proof says which of them can
happen.

:func:`step_footprint` reports the code and data sizes (``arm-none-eabi-nm``
/ ``size``); it needs only the toolchain, not unicorn.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from .boards import board_names, load_board
from .firmware import (
    ARM_PREFIX,
    TARGET_CFLAGS,
    FirmwareBuildError,
    TargetToolError,
    first_error_line,
    require_arm_build_tools,
    require_tools,
)
from .cycles import StepCycles, TraceInsn, cycles_record, step_cycles
from ..cbuild import run_tool
from ..codegen import observer_bitexact
from ..codegen.manifest import Module
from ..codegen.observer_plan import BIAS
from ..util import scratch_folder

__all__ = ["CostImage", "build_cost_image", "step_footprint", "count_step_instructions",
           "count_observe_instructions", "observe_inputs", "observe_cost", "stack_usage",
           "StackUsage", "disassembly", "trace_cycles", "CODE_BASE", "RAM_BASE", "RETURN_STUB"]

COST_PREFIX = "tpgen-cost-"          # the private folders of cost images

#: Load address of the cost image (inside the MPS2 ZBT SSRAM1 window).
CODE_BASE = 0x00001000
#: Base of the emulated RAM (stack, state, x), the MPS2 SSRAM2/3 window.
RAM_BASE = 0x20000000
#: Address the step returns to (``LR = RETURN_STUB | 1``); holds ``b .``.
RETURN_STUB = 0x00000100
_CODE_SIZE = 0x00100000
_RAM_SIZE = 0x00100000
_STACK_TOP = RAM_BASE + 0x10000
_STACK_PROBE = 0x4000  # bytes below _STACK_TOP painted to measure stack use
_STATE_ADDR = RAM_BASE + 0x10000
_STATE_MAX = 0x10000
_X_ADDR = RAM_BASE + 0x20000
_R_ADDR = RAM_BASE + 0x30000
_PAINT = 0xA5
_MAX_INSNS = 10_000_000

_LINKER_SCRIPT = f"""\
/* tpgen cost image: everything in one RWX region at a fixed address. */
MEMORY
{{
    CODE (rwx) : ORIGIN = 0x{CODE_BASE:08X}, LENGTH = 0x{_CODE_SIZE - CODE_BASE:08X}
}}
SECTIONS
{{
    .text : {{ __tpgen_flash_start = .; *(.text .text.*) *(.rodata .rodata.*) KEEP(*(.tpgen_info)) . = ALIGN(4); }} > CODE
    .ARM.exidx : {{ *(.ARM.exidx*) }} > CODE
    __tpgen_flash_end = .;       /* code and constants: flash on a board */
    .data : {{ *(.data .data.*) . = ALIGN(4); }} > CODE
    .bss (NOLOAD) : {{ __bss_start = .; *(.bss .bss.*) *(COMMON) . = ALIGN(4); __bss_end = .; }} > CODE
}}
"""


@dataclass(frozen=True)
class CostImage:
    """The step function linked alone for counting.

    Attributes
    ----------
    spec : Module
        The module.
    elf : Path
        Linked image (code at :data:`CODE_BASE`).
    bin : Path
        Raw image of ``.text`` + ``.data`` from :data:`CODE_BASE`.
    obj : Path
        The module's object file (same flags as the firmware).
    symbols : dict
        ``name -> (address, size)`` of every sized symbol of the ELF.
    bss : tuple of int
        ``(start, end)`` of the zero-initialised data.
    state_bytes : int
        ``sizeof(<name>_state_t)``.
    nr : int
        Reference words the step takes after the state (``<NAME>_NR``; 0: regulation).
    stack_usage : Path or None
        gcc's ``-fstack-usage`` file of the module's compile (``<name>.su``; the call
        graph ``<name>.ci`` of ``-fcallgraph-info=su`` is beside it).
    """

    spec: Module
    elf: Path
    bin: Path
    obj: Path
    symbols: dict[str, tuple[int, int]]
    bss: tuple[int, int]
    state_bytes: int
    nr: int = 0
    stack_usage: Path | None = None

    @property
    def flash(self) -> tuple[int, int]:
        """``[start, end)`` of the image's code and constants (``.text``, ``.rodata``,
        ``.ARM.exidx``): what a board keeps in flash (``.data``, ``.bss`` go to RAM)."""
        return (self.symbols["__tpgen_flash_start"][0], self.symbols["__tpgen_flash_end"][0])

    def address(self, name: str) -> int:
        """Address of a symbol (without the Thumb bit)."""
        return self.symbols[name][0] & ~1


def _cost_folder():
    """A private folder ``tpgen-cost-*`` in the temporary folder for a cost image
    (:func:`tpgen.util.private_folder`), after removing those of killed runs."""
    return scratch_folder(COST_PREFIX)


def _run(cmd: Sequence[str], what: str) -> str:
    proc = run_tool(list(cmd))            # the compiler dies with this process
    if proc.returncode != 0:
        log = proc.stdout + proc.stderr
        raise FirmwareBuildError(f"{what} failed: {first_error_line(log)}", log=log,
                                 command=list(cmd))
    return proc.stdout


def _nm_symbols(elf: Path) -> dict[str, tuple[int, int]]:
    out = _run([f"{ARM_PREFIX}nm", "-S", str(elf)], "nm")
    syms: dict[str, tuple[int, int]] = {}
    for ln in out.splitlines():
        parts = ln.split()
        if len(parts) == 4:
            syms[parts[3]] = (int(parts[0], 16), int(parts[1], 16))
        elif len(parts) == 3 and parts[1] not in ("U", "w"):
            syms.setdefault(parts[2], (int(parts[0], 16), 0))
    return syms


def build_cost_image(module_dir: str | os.PathLike, work_dir: str | os.PathLike) -> CostImage:
    """Compile and link ``<name>.c`` alone for instruction counting.

    Parameters
    ----------
    module_dir : path-like
        Generated module directory (``manifest.json``, ``<name>.c/.h``).
    work_dir : path-like
        Directory for the object, ELF and binary (created).

    Returns
    -------
    CostImage

    Raises
    ------
    TargetToolError
        The Arm toolchain is missing.
    FirmwareBuildError
        The module does not compile or link on its own.
    """
    spec = Module.from_dir(module_dir)
    nr = len(spec.references)
    require_arm_build_tools()
    wdir = Path(work_dir).resolve()
    wdir.mkdir(parents=True, exist_ok=True)
    gcc = f"{ARM_PREFIX}gcc"
    obj = wdir / f"{spec.name}.o"
    # -fstack-usage and -fcallgraph-info=su write <name>.su and <name>.ci (the call
    # graph with each frame) beside the object; they do not change the code
    _run([gcc, *TARGET_CFLAGS, "-fstack-usage", "-fcallgraph-info=su", "-I", str(spec.dir),
          "-c", str(spec.c_file), "-o", str(obj)], f"compiling {spec.c_file.name}")
    info_c = wdir / "tpgen_cost_info.c"
    up = spec.name.upper()
    info = [f"(uint32_t)sizeof({spec.name}_state_t)", f"(uint32_t)({up}_NX)"]
    if nr:                                  # integral action: the header's NR too
        info.append(f"(uint32_t)({up}_NR)")
    info_c.write_text(
        f'#include <stdint.h>\n#include "{spec.name}.h"\n'
        f'__attribute__((section(".tpgen_info"), used))\n'
        f"const uint32_t tpgen_cost_info[{len(info)}] = {{ {', '.join(info)} }};\n")
    info_o = wdir / "tpgen_cost_info.o"
    _run([gcc, *TARGET_CFLAGS, "-I", str(spec.dir), "-c", str(info_c), "-o", str(info_o)],
         "compiling the size probe")
    ld = wdir / "cost.ld"
    ld.write_text(_LINKER_SCRIPT)
    elf = wdir / f"{spec.name}_cost.elf"
    _run([gcc, *TARGET_CFLAGS, "-nostdlib", "-T", str(ld), f"-Wl,-e,{spec.name}_step",
          f"-Wl,--undefined={spec.name}_init", str(obj), str(info_o),
          "-Wl,--start-group", "-lc_nano", "-lgcc", "-Wl,--end-group", "-o", str(elf)],
         "linking the cost image")
    binp = wdir / f"{spec.name}_cost.bin"
    _run([f"{ARM_PREFIX}objcopy", "-O", "binary", "-R", ".bss", str(elf), str(binp)], "objcopy")
    syms = _nm_symbols(elf)
    for need in (f"{spec.name}_step", f"{spec.name}_init", "tpgen_cost_info",
                 "__tpgen_flash_start", "__tpgen_flash_end"):
        if need not in syms:
            raise FirmwareBuildError(f"symbol {need} missing from the cost image")
    data = binp.read_bytes()
    off = syms["tpgen_cost_info"][0] - CODE_BASE
    state_bytes = int.from_bytes(data[off:off + 4], "little")
    nx = int.from_bytes(data[off + 4:off + 8], "little")
    if nx != spec.nx:
        raise ValueError(f"{spec.h_file.name}: {up}_NX = {nx}, manifest: {spec.nx}")
    if nr:
        got = int.from_bytes(data[off + 8:off + 12], "little")
        if got != nr:
            raise ValueError(f"{spec.h_file.name}: {up}_NR = {got}, manifest: {nr} "
                             "references")
    bss = (syms.get("__bss_start", (0, 0))[0], syms.get("__bss_end", (0, 0))[0])
    su = obj.with_suffix(".su")
    return CostImage(spec=spec, elf=elf, bin=binp, obj=obj, symbols=syms, bss=bss,
                     state_bytes=state_bytes, nr=nr,
                     stack_usage=su if su.is_file() else None)


def _object_sizes(obj: Path) -> dict[str, int]:
    out = _run([f"{ARM_PREFIX}size", "-B", "-d", str(obj)], "size").splitlines()
    text, data, bss = (int(v) for v in out[1].split()[:3])
    return {"text": text, "data": data, "bss": bss}


def _footprint(img: CostImage) -> dict[str, Any]:
    name = img.spec.name
    own = set(_nm_symbols(img.obj))
    lib = {s: sz for s, (_, sz) in img.symbols.items()
           if sz and s not in own and s != "tpgen_cost_info"}
    sizes = _object_sizes(img.obj)
    return {
        "name": name,
        "step_bytes": img.symbols[f"{name}_step"][1],
        "init_bytes": img.symbols[f"{name}_init"][1],
        "module_text_bytes": sizes["text"],
        "module_data_bytes": sizes["data"],
        "module_bss_bytes": sizes["bss"],
        "state_bytes": img.state_bytes,
        "library_bytes": sum(lib.values()),
        "library_symbols": dict(sorted(lib.items())),
        "cflags": " ".join(TARGET_CFLAGS),
    }


def step_footprint(module_dir: str | os.PathLike) -> dict[str, Any]:
    """Code and data footprint of the controller on the Cortex-M4.

    Parameters
    ----------
    module_dir : path-like
        Generated module directory.

    Returns
    -------
    dict
        ``step_bytes`` / ``init_bytes`` (nm symbol sizes),
        ``module_text_bytes`` (code + constants of ``<name>.o``),
        ``module_data_bytes``, ``module_bss_bytes``, ``state_bytes``
        (``sizeof(<name>_state_t)``), ``library_bytes`` and
        ``library_symbols`` (run-time helpers the module pulls in, e.g.
        ``__aeabi_ldivmod``), ``cflags``.
    """
    with _cost_folder() as tmp:
        return _footprint(build_cost_image(module_dir, tmp))


@dataclass(frozen=True)
class StackUsage:
    """The deepest stack of a function from gcc's ``-fstack-usage`` and
    ``-fcallgraph-info=su`` figures (:func:`stack_usage`).

    Attributes
    ----------
    bytes : int
        The frames of the deepest call path from the function, its own included.
    qualifier : str
        gcc's qualifier, the weakest on that path: ``static`` (every frame exact),
        ``dynamic,bounded`` (an upper bound) or ``dynamic`` (not bounded; also for a
        recursive call graph).
    callees : tuple of str
        The functions below it on that path, outermost first.
    unbounded : tuple of str
        Functions it may call that have no figure (run-time helpers of libgcc,
        e.g. ``__aeabi_ldivmod``): their frames are not in ``bytes``.
    """

    bytes: int
    qualifier: str
    callees: tuple[str, ...] = ()
    unbounded: tuple[str, ...] = ()


_QUALIFIERS = ("static", "dynamic,bounded", "dynamic")
_CI_NODE = re.compile(r'node: \{ title: "([^"]*)" label: "([^"]*)"')
_CI_EDGE = re.compile(r'edge: \{ sourcename: "([^"]*)" targetname: "([^"]*)"')
_CI_SIZE = re.compile(r"(\d+) bytes \(([^)]*)\)")


def stack_usage(img: CostImage, function: str) -> StackUsage:
    """Deepest stack of ``function``: its frame and those of the functions it calls.

    Reads the ``.ci`` call graph gcc writes with ``-fcallgraph-info=su`` beside the
    ``.su`` file of the module's compile (every frame is gcc's ``-fstack-usage``
    figure) and takes the deepest path from ``function``.

    Returns
    -------
    StackUsage

    Raises
    ------
    FirmwareBuildError
        The compile wrote no call graph, or it has no node for ``function``.
    """
    ci = img.stack_usage.with_suffix(".ci") if img.stack_usage is not None else None
    if ci is None or not ci.is_file():
        raise FirmwareBuildError(f"gcc -fcallgraph-info=su wrote no .ci file for "
                                 f"{img.obj.name}")
    text = ci.read_text(encoding="utf-8", errors="replace")
    nodes: dict[str, tuple[str, int | None, str | None]] = {}
    for title, label in _CI_NODE.findall(text):
        parts = label.split("\\n")
        size = _CI_SIZE.search(label)
        nodes[title] = (parts[0], int(size.group(1)) if size else None,
                        size.group(2) if size else None)
    edges: dict[str, list[str]] = {}
    for src, dst in _CI_EDGE.findall(text):
        if dst not in edges.setdefault(src, []):
            edges[src].append(dst)
    root = next((t for t, (name, _, _) in nodes.items() if name == function), None)
    if root is None or nodes[root][1] is None:
        raise FirmwareBuildError(f"{ci.name} has no stack figure for {function}")
    unbounded: set[str] = set()

    def deepest(title: str, seen: tuple[str, ...]) -> tuple[int, int, tuple[str, ...]]:
        """(bytes, qualifier index, path of names) of the deepest path from ``title``."""
        name, size, kind = nodes.get(title, (title, None, None))
        if title in seen:                       # recursion: no bound
            return 0, len(_QUALIFIERS) - 1, ()
        if size is None:                        # a helper without a figure
            unbounded.add(name)
            return 0, 0, ()
        worst = _QUALIFIERS.index(kind) if kind in _QUALIFIERS else len(_QUALIFIERS) - 1
        best, below = 0, ()
        for callee in edges.get(title, []):
            b, k, p = deepest(callee, seen + (title,))
            worst = max(worst, k)
            if b > best:
                best, below = b, p
        return size + best, worst, (name,) + below

    total, kind, path = deepest(root, ())
    return StackUsage(bytes=total, qualifier=_QUALIFIERS[kind], callees=path[1:],
                      unbounded=tuple(sorted(unbounded)))


_OBJDUMP_LINE = re.compile(r"^\s*([0-9a-f]+):\t([0-9a-f ]+?)\s*\t(\S+)(?:\t(.*))?$")


def disassembly(elf: Path) -> dict[int, tuple[int, str, str]]:
    """``address -> (bytes, mnemonic, operands)`` of every instruction of the image
    (``arm-none-eabi-objdump -d``; literal-pool words are listed as ``.word``)."""
    require_tools(f"{ARM_PREFIX}objdump")
    out = _run([f"{ARM_PREFIX}objdump", "-d", str(elf)], "objdump")
    insns: dict[int, tuple[int, str, str]] = {}
    for line in out.splitlines():
        m = _OBJDUMP_LINE.match(line)
        if m:
            nbytes = len(m.group(2).replace(" ", "")) // 2
            insns[int(m.group(1), 16)] = (nbytes, m.group(3), (m.group(4) or "").strip())
    return insns


def _import_unicorn():
    try:
        import unicorn
        from unicorn import arm_const
    except ImportError as exc:
        raise TargetToolError(
            "unicorn not installed: pip install unicorn (or tpgen[target])") from exc
    return unicorn, arm_const


class _Emu:
    """Unicorn Cortex-M4 with the cost image loaded; calls functions and counts."""

    def __init__(self, img: CostImage):
        uc_mod, a = _import_unicorn()
        self.a = a
        self.UcError = uc_mod.UcError
        self.uc = uc_mod.Uc(uc_mod.UC_ARCH_ARM, uc_mod.UC_MODE_THUMB | uc_mod.UC_MODE_MCLASS)
        self.uc.ctl_set_cpu_model(a.UC_CPU_ARM_CORTEX_M4)
        self.uc.mem_map(0, _CODE_SIZE)
        self.uc.mem_map(RAM_BASE, _RAM_SIZE)
        self.image = img.bin.read_bytes()
        self.bss = img.bss
        self.uc.mem_write(RETURN_STUB, b"\xfe\xe7")  # b .
        self.count = 0
        self._it_skip: frozenset[int] = frozenset()
        self._it_cache: dict[int, frozenset[int] | None] = {}
        #: the last call's executed instructions: [address, bytes, [(read addr, bytes)]]
        self.trace: list[list] = []
        self._at: dict[int, int] = {}   # address of an IT block's insn -> its trace index
        self._cur = -1                  # trace index of the executing instruction
        self.uc.hook_add(uc_mod.UC_HOOK_CODE, self._on_insn)
        self.uc.hook_add(uc_mod.UC_HOOK_MEM_READ, self._on_read)
        self.reset_memory()

    def _it_block(self, address: int) -> frozenset[int] | None:
        """Addresses of the instructions governed by the IT at ``address`` (else None)."""
        if address not in self._it_cache:
            hw = int.from_bytes(self.uc.mem_read(address, 2), "little")
            block = None
            if (hw & 0xFF00) == 0xBF00 and (hw & 0x000F):
                mask = hw & 0xF
                n = 4 - ((mask & -mask).bit_length() - 1)  # 1..4 instructions
                addrs, a = [], address + 2
                for _ in range(n):
                    addrs.append(a)
                    first = int.from_bytes(self.uc.mem_read(a, 2), "little")
                    a += 4 if (first >> 11) in (0b11101, 0b11110, 0b11111) else 2
                block = frozenset(addrs)
            self._it_cache[address] = block
        return self._it_cache[address]

    def _on_insn(self, uc, address, size, user):
        # unicorn (like qemu's translator) does not call the code hook for an
        # instruction of an IT block whose condition fails, although the core
        # executes it (as a NOP, taking its issue slot).  So an IT counts its
        # whole block and the hooks of its passing instructions are ignored.
        # The trace holds every instruction of the block too, passing or not.
        if address in self._it_skip:
            self._cur = self._at[address]
            return
        self._it_skip = frozenset()
        self.trace.append([address, size, []])
        self._cur = len(self.trace) - 1
        if size == 2:
            block = self._it_block(address)
            if block is not None:
                self.count += 1 + len(block)
                self._it_skip = block
                self._at = {}
                for a in sorted(block):
                    first = int.from_bytes(self.uc.mem_read(a, 2), "little")
                    n = 4 if (first >> 11) in (0b11101, 0b11110, 0b11111) else 2
                    self._at[a] = len(self.trace)
                    self.trace.append([a, n, []])
                return
        self.count += 1

    def _on_read(self, uc, access, address, size, value, user):
        if self._cur >= 0:
            self.trace[self._cur][2].append((address, size))

    def reset_memory(self) -> None:
        self.uc.mem_write(CODE_BASE, self.image)
        lo, hi = self.bss
        if hi > lo:
            self.uc.mem_write(lo, bytes(hi - lo))

    def call(self, addr: int, args: Sequence[int]) -> tuple[int, int, int]:
        """Call ``addr`` with up to 4 args; return (r0, instructions, stack bytes used)."""
        a, uc = self.a, self.uc
        uc.mem_write(_STACK_TOP - _STACK_PROBE, bytes([_PAINT]) * _STACK_PROBE)
        regs = (a.UC_ARM_REG_R0, a.UC_ARM_REG_R1, a.UC_ARM_REG_R2, a.UC_ARM_REG_R3)
        for r, v in zip(regs, args):
            uc.reg_write(r, v & 0xFFFFFFFF)
        uc.reg_write(a.UC_ARM_REG_SP, _STACK_TOP)
        uc.reg_write(a.UC_ARM_REG_LR, RETURN_STUB | 1)
        self.count = 0
        self._it_skip = frozenset()
        self.trace, self._cur = [], -1
        try:
            uc.emu_start(addr | 1, RETURN_STUB, count=_MAX_INSNS)
        except self.UcError as exc:
            pc = uc.reg_read(a.UC_ARM_REG_PC)
            raise RuntimeError(f"emulation fault at pc=0x{pc:08X}: {exc}") from exc
        pc = uc.reg_read(a.UC_ARM_REG_PC)
        if pc != RETURN_STUB:
            raise RuntimeError(f"function at 0x{addr:08X} did not return within "
                               f"{_MAX_INSNS} instructions (pc=0x{pc:08X})")
        stack = bytes(uc.mem_read(_STACK_TOP - _STACK_PROBE, _STACK_PROBE))
        used = next((_STACK_PROBE - i for i, b in enumerate(stack) if b != _PAINT), 0)
        r0 = uc.reg_read(a.UC_ARM_REG_R0)
        return r0 - (1 << 32) if r0 & 0x80000000 else r0, self.count, used


def count_step_instructions(
    module_dir: str | os.PathLike,
    inputs: Sequence[Sequence[int]],
    *,
    references: Sequence[Sequence[int]] | None = None,
    carry_state: bool = False,
    work_dir: str | os.PathLike | None = None,
) -> dict[str, Any]:
    """Cortex-M4 instructions executed by one ``<name>_step`` call.

    Parameters
    ----------
    module_dir : path-like
        Generated module directory (``manifest.json``, ``<name>.c/.h``).
    inputs : sequence of sequence of int
        State vectors ``x`` (NX int32 values in the controller's Q formats).
    references : sequence of sequence of int, optional
        A module with integral action: the reference ``r`` of each input (NR int32
        values, ``theta_ref`` in theta's format); the step is called as
        ``<name>_step(&state, x, r)``.  Required then, and not allowed otherwise.
    carry_state : bool
        False (default): reset memory and call ``<name>_init`` before every
        input, so each count depends on that input only.  True: init once
        and step through ``inputs`` in order, as in a run (the integrator of a
        module with integral action carried from step to step).
    work_dir : path-like, optional
        Keep the build files here instead of a temporary directory.

    Returns
    -------
    dict
        ``n``, ``min``, ``max``, ``mean`` of the per-call instruction
        counts; ``counts`` (one per input, in order); ``outputs`` (``u`` of
        each call); ``init_instructions``; ``stack_bytes`` (deepest stack use
        of a step, painted); ``cycles`` and ``flash_accesses`` (per input: the
        worst-case cycles with zero wait states and the flash accesses each wait
        state stretches, :func:`tpgen.target.cycles.step_cycles`);
        ``stack_usage_bytes``, ``stack_usage_qualifier``, ``stack_usage_callees``
        and ``stack_usage_unbounded`` (:func:`stack_usage` of the step: gcc's
        figures along its deepest call path); plus the :func:`step_footprint`
        fields.

    Raises
    ------
    TargetToolError
        unicorn or the Arm toolchain is missing (message names it).
    ValueError
        An input or reference has the wrong length or a value outside int32, or
        references are missing for a module with integral action (or given for one
        without).
    FirmwareBuildError
        The module does not compile on its own.
    """
    _import_unicorn()  # fail early, before compiling
    rows = [list(r) for r in inputs]
    if not rows:
        raise ValueError("inputs is empty")
    with _cost_folder() as tmp:
        img = build_cost_image(module_dir, work_dir if work_dir is not None else tmp)
        _check_inputs(rows, img.spec.nx)
        refs = _checked_references(references, len(rows), img.nr)
        if img.state_bytes > _STATE_MAX:
            raise ValueError(f"state of {img.state_bytes} bytes exceeds {_STATE_MAX}")
        calls = _run_steps(img, rows, refs, carry_state)
        su = stack_usage(img, f"{img.spec.name}_step")
        counts = calls["counts"]
        result: dict[str, Any] = {
            "n": len(counts),
            "min": min(counts),
            "max": max(counts),
            "mean": sum(counts) / len(counts),
            **calls,
            "stack_usage_bytes": su.bytes,
            "stack_usage_qualifier": su.qualifier,
            "stack_usage_callees": list(su.callees),
            "stack_usage_unbounded": list(su.unbounded),
        }
        result.update(_footprint(img))
        return result


def _run_steps(img: CostImage, rows: list[list[int]], refs: list[list[int]] | None,
               carry_state: bool) -> dict[str, Any]:
    """Call ``<name>_step`` in the emulator once per input row (after ``<name>_init``:
    once, or before every row unless ``carry_state``), tracing every call.

    Returns
    -------
    dict
        ``counts`` and ``outputs`` (instructions and ``u`` of each call),
        ``init_instructions``, ``stack_bytes`` (the deepest painted stack use),
        ``cycles`` and ``flash_accesses`` of each call (:func:`_trace_cycles`), in
        the key order of :func:`count_step_instructions`'s result.
    """
    emu = _Emu(img)
    name = img.spec.name
    init, step = img.address(f"{name}_init"), img.address(f"{name}_step")
    counts, outputs, stack = [], [], 0
    cycles, flash = [], []
    listing = disassembly(img.elf)
    _, init_count, _ = emu.call(init, [_STATE_ADDR])
    for i, r in enumerate(rows):
        if not carry_state and i > 0:
            emu.reset_memory()
            emu.uc.mem_write(_STATE_ADDR, bytes(img.state_bytes))
            emu.call(init, [_STATE_ADDR])
        emu.uc.mem_write(_X_ADDR, _words(r))
        if refs is None:
            u, n, used = emu.call(step, [_STATE_ADDR, _X_ADDR])
        else:
            emu.uc.mem_write(_R_ADDR, _words(refs[i]))
            u, n, used = emu.call(step, [_STATE_ADDR, _X_ADDR, _R_ADDR])
        counts.append(n)
        outputs.append(u)
        stack = max(stack, used)
        c = trace_cycles(emu.trace, listing, img.flash)
        cycles.append(c.core)
        flash.append(c.flash_accesses)
    return {"counts": counts, "outputs": outputs, "init_instructions": init_count,
            "stack_bytes": stack, "cycles": cycles, "flash_accesses": flash}


def trace_cycles(trace: list[list], listing: dict[int, tuple[int, str, str]],
                  flash: tuple[int, int]) -> StepCycles:
    """:func:`tpgen.target.cycles.step_cycles` of one call's trace (decoded with the
    image's objdump listing; data reads in ``flash`` are flash accesses)."""
    insns = []
    for address, size, reads in trace:
        got = listing.get(address)
        if got is None or got[0] != size:
            raise RuntimeError(f"executed 0x{address:08X} ({size} bytes) is not an "
                               "instruction of the objdump listing")
        insns.append(TraceInsn(address, size, got[1], got[2], tuple(reads)))
    return step_cycles(insns, flash=flash)


def _words(values: Sequence[int]) -> bytes:
    """int32 values as little-endian bytes (the step's x[] or r[])."""
    return b"".join(int(v).to_bytes(4, "little", signed=True) for v in values)


def _check_inputs(rows: list[list[int]], nx: int) -> None:
    """ValueError unless every input row is ``nx`` int32 values (the step's x[])."""
    for r in rows:
        if len(r) != nx or any(not (-(2**31) <= int(v) < 2**31) for v in r):
            raise ValueError(f"each input needs {nx} int32 values, got {r!r}")


def _checked_references(references: Sequence[Sequence[int]] | None, n: int,
                        nr: int) -> list[list[int]] | None:
    """The reference rows for ``n`` inputs of a step taking ``nr`` reference words
    (None for a regulation step); ValueError when they do not fit the step."""
    if not nr:
        if references is not None and len(references):
            raise ValueError("references given, but the module's step takes none "
                             "(no integral action)")
        return None
    if references is None:
        raise ValueError(f"the module's step takes {nr} reference word(s) "
                         "(integral action): pass references")
    refs = [list(r) for r in references]
    if len(refs) != n:
        raise ValueError(f"{n} inputs but {len(refs)} references")
    for r in refs:
        if len(r) != nr or any(not (-(2**31) <= int(v) < 2**31) for v in r):
            raise ValueError(f"each reference needs {nr} int32 values, got {r!r}")
    return refs


def count_observe_instructions(
    module_dir: str | os.PathLike,
    xhat: Sequence[Sequence[int]],
    u: Sequence[int],
    y: Sequence[Sequence[int]],
    *,
    work_dir: str | os.PathLike | None = None,
) -> dict[str, Any]:
    """Cortex-M4 instructions executed by one ``<name>_observe(xhat, u, y)`` call.

    The image of :func:`build_cost_image` holds the observer beside the step (one
    ``.c``); the emulator calls ``<name>_observe`` directly, as :func:`count_step_instructions`
    calls the step: ``xhat`` and ``y`` in RAM, ``u`` in ``r1``, the run from its entry to
    its return, the run-time helpers it calls included. The observer keeps no state, so
    every call depends on its own input only.

    Parameters
    ----------
    module_dir : path-like
        Generated module directory with a TP observer.
    xhat : sequence of sequence of int
        The estimate words of each call (NX int32 values, the controller's Q formats).
    u : sequence of int
        The command word of each call.
    y : sequence of sequence of int
        The raw sensor words of each call (encoder count, ADC code: NY int32 values).
    work_dir : path-like, optional
        Keep the build files here instead of a temporary directory.

    Returns
    -------
    dict
        ``n``, ``min``, ``max``, ``mean``, ``counts`` (instructions per call);
        ``outputs`` (x̂⁺ words of each call); ``stack_bytes`` (painted); ``cycles`` and
        ``flash_accesses`` per call (:func:`tpgen.target.cycles.step_cycles`);
        ``stack_usage_bytes``, ``stack_usage_qualifier``, ``stack_usage_callees``,
        ``stack_usage_unbounded`` (:func:`stack_usage` of ``<name>_observe``);
        ``observe_bytes`` (its code, nm's size).

    Raises
    ------
    TargetToolError
        unicorn or the Arm toolchain is missing.
    ValueError
        The module has no observer, or an input has the wrong length or a value
        outside int32.
    FirmwareBuildError
        The module does not compile on its own.
    """
    _import_unicorn()
    rows = [list(r) for r in xhat]
    us, ys = [int(v) for v in u], [list(r) for r in y]
    if not rows or len(us) != len(rows) or len(ys) != len(rows):
        raise ValueError(f"xhat, u and y need one entry per call and at least one: "
                         f"{len(rows)}, {len(us)}, {len(ys)}")
    with _cost_folder() as tmp:
        img = build_cost_image(module_dir, work_dir if work_dir is not None else tmp)
        op = img.spec.observer
        if op is None:
            raise ValueError(f"{img.spec.name} has no observer ({img.spec.name}_observe)")
        name = f"{img.spec.name}_observe"
        if name not in img.symbols:
            raise FirmwareBuildError(f"symbol {name} missing from the cost image")
        _check_inputs(rows, op.nx)
        _check_inputs([[v] for v in us], 1)
        _check_inputs(ys, len(op.measured))
        calls = _run_observes(img, rows, us, ys)
        su = stack_usage(img, name)
        counts = calls["counts"]
        return {"n": len(counts), "min": min(counts), "max": max(counts),
                "mean": sum(counts) / len(counts), **calls,
                "stack_usage_bytes": su.bytes, "stack_usage_qualifier": su.qualifier,
                "stack_usage_callees": list(su.callees),
                "stack_usage_unbounded": list(su.unbounded),
                "observe_bytes": img.symbols[name][1]}


def _run_observes(img: CostImage, rows: list[list[int]], us: list[int],
                  ys: list[list[int]]) -> dict[str, Any]:
    """Call ``<name>_observe(xhat, u, y)`` in the emulator once per input, tracing each
    call (``xhat`` at the state vector's address, ``y`` at the reference's).

    Returns
    -------
    dict
        ``counts``, ``outputs`` (the x̂ words it wrote), ``stack_bytes``, ``cycles`` and
        ``flash_accesses`` of each call (:func:`_trace_cycles`).
    """
    emu = _Emu(img)
    nx = len(rows[0])
    observe = img.address(f"{img.spec.name}_observe")
    listing = disassembly(img.elf)
    counts, outputs, cycles, flash, stack = [], [], [], [], 0
    for xh, u, y in zip(rows, us, ys):
        emu.uc.mem_write(_X_ADDR, _words(xh))
        emu.uc.mem_write(_R_ADDR, _words(y))
        _, n, used = emu.call(observe, [_X_ADDR, u, _R_ADDR])
        out = bytes(emu.uc.mem_read(_X_ADDR, 4 * nx))
        outputs.append([int.from_bytes(out[4 * i:4 * i + 4], "little", signed=True)
                        for i in range(nx)])
        counts.append(n)
        stack = max(stack, used)
        c = trace_cycles(emu.trace, listing, img.flash)
        cycles.append(c.core)
        flash.append(c.flash_accesses)
    return {"counts": counts, "outputs": outputs, "stack_bytes": stack, "cycles": cycles,
            "flash_accesses": flash}


#: A saturation outcome of an observer output: below its range, inside, above.
_LOW, _IN, _HIGH = 0, 1, 2


def _possible_outcomes(m: Module) -> list[tuple[int, ...]]:
    """Per estimate word, the saturation outcomes the interval proof leaves possible:
    the accumulator bound A_i of the proof gives the word's extremes
    ((±A_i + rnd_i + 2^62) >> s_i) − unbias_i; an outcome beyond the word's range is
    possible only when an extreme passes it (all three without a proof)."""
    op = m.observer
    out = []
    for i in range(op.nx):
        if op.bounds is None:
            out.append((_LOW, _IN, _HIGH))
            continue
        a, rnd, s, ub = op.bounds.acc[i], op.rnd[i], op.shift[i], op.unbias[i]
        lo, hi = ((-a + rnd + BIAS) >> s) - ub, ((a + rnd + BIAS) >> s) - ub
        out.append(tuple(k for k, ok in ((_LOW, lo < op.out_min[i]), (_IN, True),
                                         (_HIGH, hi > op.out_max[i])) if ok))
    return out


def observe_inputs(module_dir: str | os.PathLike, *, candidates: int = 20_000,
                   per_path: int = 4, n_random: int = 40, seed: int = 0) -> dict[str, Any]:
    """Inputs of ``<name>_observe`` that drive every path of its code, for its count.

    The observer has no loop, and its only data-dependent branches are the saturations
    of its estimate words (``<name>_obs_round``: below, inside or above the word's
    range); the input clamps and |ω̂| compile to IT blocks, counted whole whatever
    their condition. So a call's path is the tuple of its outputs' saturation outcomes,
    and every input of one path executes the same instructions (checked:
    ``tests/test_observer_cost.py``). The outcomes an output can take come from the
    interval proof's accumulator bound; the inputs are ``per_path`` of each possible
    path, picked by the bit-exact model among ``candidates`` random int32 inputs, then
    ``n_random`` random inputs inside the declared word ranges and the 2^(NX+1+NY)
    corners of those ranges.

    Returns
    -------
    dict
        ``xhat`` (M, NX), ``u`` (M,), ``y`` (M, NY) int64 arrays; ``paths`` (the
        possible paths, each a tuple of outcomes 0 low, 1 inside, 2 high) and
        ``missing`` (possible paths no candidate reached).
    """
    return _observe_inputs(Module.from_dir(module_dir, target="dsp"), candidates=candidates,
                           per_path=per_path, n_random=n_random, seed=seed)


def _observe_inputs(m: Module, *, candidates: int = 20_000, per_path: int = 4,
                    n_random: int = 40, seed: int = 0) -> dict[str, Any]:
    op, plan = m.observer, m.plan
    if op is None:
        raise ValueError(f"{m.name} has no observer ({m.name}_observe)")
    rng = np.random.default_rng(seed)
    width = op.nx + 1 + len(op.measured)
    W = rng.integers(-2 ** 31, 2 ** 31, (candidates, width), dtype=np.int64)
    out = observer_bitexact.observe(op, plan, W[:, :op.nx], W[:, op.nx], W[:, op.nx + 1:])
    lo, hi = np.array(op.out_min), np.array(op.out_max)
    path = np.where(out <= lo, _LOW, np.where(out >= hi, _HIGH, _IN))
    possible = [tuple(p) for p in np.array(np.meshgrid(*_possible_outcomes(m),
                                                       indexing="ij")).reshape(op.nx, -1).T]
    rows, missing = [], []
    for p in possible:
        hit = np.flatnonzero((path == np.array(p)).all(axis=1))[:per_path]
        (rows.append(W[hit]) if len(hit) else missing.append(p))
    wlo = np.array([i.raw_min for i in op.inputs], dtype=np.int64)
    whi = np.array([i.raw_max for i in op.inputs], dtype=np.int64)
    rows.append(wlo + (rng.random((n_random, width)) * (whi - wlo + 1)).astype(np.int64))
    corners = np.array(np.meshgrid(*zip(wlo, whi), indexing="ij")).reshape(width, -1).T
    rows.append(corners.astype(np.int64))
    X = np.vstack(rows)
    return {"xhat": X[:, :op.nx], "u": X[:, op.nx], "y": X[:, op.nx + 1:],
            "paths": possible, "missing": missing}


def observe_cost(module_dir: str | os.PathLike) -> dict[str, Any]:
    """The observer's record in the manifest's ``cortex_m4`` (key ``observe``): its
    instructions and worst-case cycles per call over :func:`observe_inputs`, checked
    word for word against :func:`tpgen.codegen.observer_bitexact.observe`.

    Returns
    -------
    dict
        ``instructions_per_call`` (``min``, ``mean``, ``max``, ``n``),
        ``cycles_per_call`` (:func:`tpgen.target.cycles.cycles_record`: zero wait
        states and every board's bound), ``observe_bytes``, ``stack_bytes``
        (painted), ``stack_usage_bytes`` / ``_qualifier`` / ``_callees`` /
        ``_unbounded`` (gcc's), ``mismatches_vs_bit_exact``, ``paths`` (the possible
        saturation paths and how many were counted) and ``worst_input`` (the words
        of the call with the most cycles at zero wait states).
    """
    m = Module.from_dir(module_dir, target="dsp")
    ins = _observe_inputs(m)
    r = count_observe_instructions(m.dir, ins["xhat"].tolist(), ins["u"].tolist(),
                                   ins["y"].tolist())
    ref = observer_bitexact.observe(m.observer, m.plan, ins["xhat"], ins["u"], ins["y"])
    worst = int(np.argmax(np.asarray(r["cycles"]) * (1 << 20) + np.asarray(
        r["flash_accesses"])))
    boards = [load_board(b) for b in board_names()]
    return {
        "instructions_per_call": {"min": r["min"], "mean": r["mean"], "max": r["max"],
                                  "n": r["n"]},
        "cycles_per_call": cycles_record(r["cycles"], r["flash_accesses"], boards),
        "observe_bytes": r["observe_bytes"], "stack_bytes": r["stack_bytes"],
        **{k: r[k] for k in ("stack_usage_bytes", "stack_usage_qualifier",
                             "stack_usage_callees", "stack_usage_unbounded")},
        "mismatches_vs_bit_exact": int(np.sum(np.asarray(r["outputs"]) != ref)),
        "paths": {"possible": len(ins["paths"]),
                  "counted": len(ins["paths"]) - len(ins["missing"]),
                  "missing": [list(p) for p in ins["missing"]]},
        "worst_input": {"xhat": ins["xhat"][worst].tolist(), "u": int(ins["u"][worst]),
                        "y": ins["y"][worst].tolist()},
    }
