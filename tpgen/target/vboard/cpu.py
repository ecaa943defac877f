"""Virtual board: the run loop of the Cortex-M4 and its exception model.

unicorn executes the instructions (UC_ARCH_ARM, UC_MODE_THUMB | UC_MODE_MCLASS, CPU
model Cortex-M4) but takes no exceptions (/work/shared/reference/virtual-board.md):
:class:`Cpu` does that part of the ARMv7-M Architecture Reference Manual (DDI 0403E):

- exception entry (B1.5.6): the 8-word basic frame r0-r3, r12, lr, return address,
  xPSR pushed on the main stack, 8-byte aligned with CCR.STKALIGN (xPSR bit 9 records
  the padding), LR = EXC_RETURN (0xFFFFFFF1 from a handler, 0xFFFFFFF9 from thread mode),
  PC from the vector table at VTOR + 4 x number;
- exception return (B1.5.8): a branch to EXC_RETURN (unicorn stops on the fetch from
  0xFFFFFFxx) pops the frame; a pending exception that may preempt then is taken at
  once (the effect of tail-chaining, B1.5.12, without its saved cycles);
- preemption by group priority (B1.5.4) against the execution priority (active
  exceptions, PRIMASK, FAULTMASK, BASEPRI);
- WFI (B1.5.19): the core sleeps until an exception would preempt with PRIMASK clear;
  the virtual time jumps to the next event instead of executing idle cycles;
- faults (B1.5.14-B1.5.16): an access to unmapped memory is a BusFault (loads and
  fetches precise, BFSR PRECISERR/IBUSERR with BFAR; a store IMPRECISERR, no BFAR, taken
  after the store as on the Cortex-M4's write buffer), an undefined instruction a
  UsageFault (UNDEFINSTR), BKPT without a debugger a HardFault (HFSR.DEBUGEVT); a
  configurable fault that is disabled or cannot preempt escalates to HardFault with
  HFSR.FORCED; a fault at priority -1 or -2 (in HardFault, NMI or with FAULTMASK) is
  a lockup (B1.5.15): reported, the run stops;
- SVC (B1.5.2): SVCall, taken at once (a HardFault when it cannot preempt).

Time: one core cycle per executed instruction (Cortex-M4 TRM 3.3.1 gives one for most;
loads, taken branches and flash wait states add some; an IT instruction is folded into
the next one and costs none, as qemu, which does not count it either), counted with a
block hook and the Thumb instruction lengths (ARMv7-M ARM A5.1: a half-word with
0b11101/0b11110/0b11111 in bits [15:11] starts a 32-bit instruction). Interrupts are
taken between the chunks the loop runs, which end at each peripheral's next event, so
an interrupt is taken at the cycle its event happens.

Not modelled (raises or is reported): the process stack (CONTROL.SPSEL = 1), the
FPU's extended frame (the images are built -mfloat-abi=soft), MRS of IPSR from code
outside the image (code copied to RAM: reads 0), sleep-on-exit; the MPU (:mod:`.mpu`)
does not check the stacking.
"""

from __future__ import annotations

import bisect
import ctypes

from .bus import VBoardError
from .codescan import scan_code
from .mpu import MpuWatch
from .nvic import (BUSFAULT, CFSR_BITS, HARDFAULT, HFSR_DEBUGEVT, HFSR_FORCED, MEMMANAGE,
                   SVCALL, USAGEFAULT, Exceptions, Scs)

__all__ = ["Cpu", "Lockup", "EXC_RETURN_HANDLER", "EXC_RETURN_THREAD"]

EXC_RETURN_HANDLER = 0xFFFFFFF1     # return to handler mode, main stack (B1.5.8)
EXC_RETURN_THREAD = 0xFFFFFFF9      # return to thread mode, main stack
_CHUNK = 200_000                    # at most this many cycles between interrupt checks
_WFI = 0xBF30                       # A7.7.261


class Lockup(Exception):
    """The core locked up (B1.5.15): a fault at priority -1 or below."""


def _uc():
    import unicorn
    from unicorn import arm_const
    return unicorn, arm_const


class CycleCounter:
    """Virtual time of the core (and its register and memory access helpers): one cycle
    per executed instruction, counted per translation block (UC_HOOK_BLOCK) and, inside
    the block that runs, up to PC.

    ``now()`` is exact to the instruction during ``emu_start`` (an MMIO callback sees
    the cycle of its load or store); :meth:`stop_soon` ends the emulation at the next
    block (a stop inside an MMIO callback would leave PC at the store, which would
    then run again on resumption).
    """

    def __init__(self, uc, bus) -> None:
        self.uc, self.bus = uc, bus
        self.uni, self.a = _uc()
        self._blocks: dict[int, tuple[int, list[int]]] = {}
        self._base = 0                            # cycles before the current block
        self._blk: tuple[int, int, list[int]] = (0, 0, [])   # (addr, size, offsets)
        self._running = False
        self._stop_soon = False
        from unicorn.unicorn_py3.unicorn import uclib
        self._uclib, self._pc_buf = uclib, ctypes.c_uint32()
        self._pc_ref = ctypes.byref(self._pc_buf)
        uc.hook_add(self.uni.UC_HOOK_BLOCK, self._on_block)
        bus.set_time_source(self.now)

    def _offsets(self, addr: int, size: int) -> list[int]:
        hit = self._blocks.get(addr)
        if hit is not None and hit[0] == size:
            return hit[1]
        code = bytes(self.uc.mem_read(addr, size))
        offs, i = [], 0
        while i < size:
            hw = code[i] | (code[i + 1] << 8) if i + 1 < size else 0
            if not (hw & 0xFF00 == 0xBF00 and hw & 0xF):    # IT (A7.7.38) is folded
                offs.append(i)
            i += 4 if (hw >> 11) in (0b11101, 0b11110, 0b11111) else 2
        self._blocks[addr] = (size, offs)
        return offs

    def reg(self, name: str) -> int:
        return self.uc.reg_read(getattr(self.a, f"UC_ARM_REG_{name}"))

    def set_reg(self, name: str, value: int) -> None:
        self.uc.reg_write(getattr(self.a, f"UC_ARM_REG_{name}"), value & 0xFFFFFFFF)

    def stamp(self) -> float:
        """Virtual seconds now (for the log: the clock may change later)."""
        return self.bus.clock.seconds(self.now())

    def _word(self, addr: int) -> int:
        return int.from_bytes(self.uc.mem_read(addr, 4), "little")

    def _insn_len(self, pc: int) -> int:
        hw = int.from_bytes(self.uc.mem_read(pc, 2), "little")
        return 4 if (hw >> 11) in (0b11101, 0b11110, 0b11111) else 2

    def _on_block(self, uc, addr: int, size: int, _ud) -> None:
        self._base += len(self._blk[2])
        self._blk = (addr, size, self._offsets(addr, size))
        if self._stop_soon:                   # the block does not run: PC = addr
            self._stop_soon = False
            uc.emu_stop()

    def stop_soon(self) -> None:
        """Stop at the next translation block. (A stop inside an MMIO callback would
        leave PC at the store, which then runs again on resumption.)"""
        if self._running:
            self._stop_soon = True

    def now(self) -> int:
        """Cycles since power-on at the instruction executing now."""
        if not self._running:
            return self.bus.clock.cycles
        return self._count_to_pc()

    def _pc(self) -> int:
        """PC through the C library directly (the binding's reg_read costs ~10 us)."""
        self._uclib.uc_reg_read(self.uc._uch, self.a.UC_ARM_REG_PC, self._pc_ref)
        return self._pc_buf.value

    def _count_to_pc(self) -> int:
        addr, size, offs = self._blk
        pc = self._pc()
        if addr <= pc < addr + size:
            return self._base + bisect.bisect_left(offs, pc - addr)
        return self._base + len(offs)

    def _settle(self) -> None:
        self.bus.clock.cycles = self._count_to_pc()
        self._base, self._blk = self.bus.clock.cycles, (0, 0, [])


class Cpu(CycleCounter):
    """The core: unicorn plus the exception model, over a :class:`~.bus.Bus`.

    Parameters
    ----------
    uc : unicorn.Uc
        The emulator, memory already mapped.
    bus : Bus
        Its ``now`` becomes this loop's exact cycle count.
    scs : Scs
        NVIC/SCB/SysTick state.
    """

    def __init__(self, uc, bus, scs: Scs) -> None:
        self.uc, self.bus, self.scs = uc, bus, scs
        self.ex: Exceptions = scs.ex
        super().__init__(uc, bus)
        self.log: list[tuple[float, str]] = []   # (seconds, what): faults, resets, lockup
        self.stop: str | None = None
        self.sleeping, self._unmapped = False, None               # bool, (access, addr)
        self.handler_cycles: dict[int, int] = {}  # exception -> worst cycles in it
        self.entered: list[tuple[int, int]] = []  # the active: (exception, cycle entered)
        a = self.a
        uc.hook_add(self.uni.UC_HOOK_INTR, self._on_intr)
        uc.hook_add(self.uni.UC_HOOK_MEM_UNMAPPED | self.uni.UC_HOOK_MEM_PROT, self._on_unmapped)
        self._intr: int | None = None
        self._regs = [getattr(a, f"UC_ARM_REG_R{i}") for i in range(4)] + \
            [a.UC_ARM_REG_R12, a.UC_ARM_REG_LR]
        bus.on_fault = self._model_fault
        bus.on_write = self._after_store
        bus.on_irq = self._after_pend
        self._deadline = 0
        self.mpu = MpuWatch(uc, scs.mpu, self.stop_soon)
        self.executed = 0                         # instructions executed (not slept)
        self._mask_hooks: set[int] = set()
        self._mrs_rd: int | None = None

    def watch_masks(self, base: int, code: bytes) -> None:
        """Hook the instruction after each unmasking instruction of ``code`` (at
        ``base``; B1.5.4: the next instruction sees the change) and each MRS of IPSR
        (its register gets the active exception's number), :mod:`.codescan`."""
        unmask, mrs = scan_code(base, code)
        hook = self.uni.UC_HOOK_CODE
        for nxt in sorted(set(unmask) - self._mask_hooks):
            self._mask_hooks.add(nxt)
            self.uc.hook_add(hook, self._after_unmask, begin=nxt, end=nxt)
        for at, rd in mrs:
            self.uc.hook_add(hook, self._on_mrs, user_data=rd, begin=at, end=at)
            self.uc.hook_add(hook, self._after_mrs, begin=at + 4, end=at + 4)

    def _on_mrs(self, uc, addr: int, size: int, rd: int) -> None:
        self._mrs_rd = rd

    def _after_mrs(self, uc, addr: int, size: int, _ud) -> None:
        rd, self._mrs_rd = self._mrs_rd, None
        if rd is not None and self.ex.active:             # IPSR = the active exception
            self.set_reg(f"R{rd}", (self.reg(f"R{rd}") & ~0x1FF) | self.ex.active[-1])

    def _after_unmask(self, uc, addr: int, size: int, _ud) -> None:
        best = self.ex.best_pending()
        if best is not None and self.ex.priority(best) < self._exec_priority():
            uc.emu_stop()

    def _after_store(self, p) -> None:
        """A store that moves an event before the chunk's end or pends an exception (an
        SCS store) stops the chunk at the end of its translation block (an ISB ends one)."""
        t = p.next_event() if self._running else None
        if self._running and ((t is not None and t < self._deadline) or p is self.scs):
            self._stop_soon = True

    def _after_pend(self) -> None:
        self.stop_soon()

    # -- hooks --------------------------------------------------------------
    def _on_intr(self, uc, intno: int, _ud) -> None:
        self._intr = intno
        uc.emu_stop()

    def _on_unmapped(self, uc, access: int, addr: int, size: int, value: int, _ud) -> bool:
        self._unmapped = (access, addr)
        return False

    def _model_fault(self, reason: str) -> None:
        self.stop = self.stop or f"model fault: {reason}"
        self.log.append((self.stamp(), self.stop))
        self.stop_soon()

    # -- registers ----------------------------------------------------------
    def _exec_priority(self, primask: bool = True) -> int:
        return self.ex.execution_priority(self.reg("PRIMASK") if primask else 0,
                                          self.reg("FAULTMASK"), self.reg("BASEPRI"))

    # -- reset --------------------------------------------------------------
    def reset(self) -> None:
        """Take the reset vector (B1.5.5): MSP from word 0, PC from word 1 of the
        table at address 0 (the boot alias of flash, RM0090 2.4)."""
        self.ex.active.clear()
        self.sleeping, self.entered = False, []
        for r in [f"R{i}" for i in range(13)] + ["PRIMASK", "FAULTMASK", "BASEPRI", "CONTROL"]:
            self.set_reg(r, 0)
        self.set_reg("SP", self._word(0) & ~3)
        self.set_reg("LR", 0xFFFFFFFF)
        pc = self._word(4)
        self.set_reg("PC", pc & ~1)
        self.set_reg("XPSR", 0x01000000)

    # -- exceptions ---------------------------------------------------------
    def _enter(self, exc: int, ret: int) -> None:
        """Exception entry (B1.5.6) to ``exc`` with return address ``ret``."""
        if self.reg("CONTROL") & 2:
            raise VBoardError("CONTROL.SPSEL", "the process stack is not modelled")
        xpsr = (self.reg("XPSR") & ~0x1FF) | (self.ex.active[-1] if self.ex.active else 0)
        sp = self.reg("SP")
        frame = (sp - 32) & ~7 if self.scs.ccr & 0x200 else sp - 32
        if frame != sp - 32:
            xpsr |= 1 << 9
        words = [self.uc.reg_read(r) for r in self._regs] + [ret & ~1, xpsr]
        try:
            self.uc.mem_write(frame, b"".join(w.to_bytes(4, "little") for w in words))
        except self.uni.UcError:
            self._lockup(f"stacking for exception {exc} at SP 0x{frame:08X} failed")
            return
        self.set_reg("SP", frame)
        self.set_reg("LR", EXC_RETURN_HANDLER if self.ex.active else EXC_RETURN_THREAD)
        self.ex.pending[exc] = False
        self.ex.active.append(exc)
        self.entered.append((exc, self.bus.clock.cycles))
        vec = self._word((self.scs.vtor + 4 * exc) & 0xFFFFFFFF)
        self.set_reg("XPSR", 0x01000000 | (xpsr & 0xF8000000))
        self.set_reg("PC", vec & ~1)
        self.sleeping = False

    def _return(self, exc_return: int) -> None:
        """Exception return (B1.5.8) with the EXC_RETURN value ``exc_return``."""
        if not self.ex.active or exc_return not in (EXC_RETURN_HANDLER, EXC_RETURN_THREAD):
            self._fault(USAGEFAULT, "INVPC", self.reg("LR"))
            return
        exc = self.ex.active.pop()
        if exc >= 16 and self.bus.irq_level(exc - 16):
            self.ex.pending[exc] = True           # the line is still high (B3.4.1)
        e, t0 = self.entered.pop()
        self.handler_cycles[e] = max(self.handler_cycles.get(e, 0), self.bus.clock.cycles - t0)
        sp = self.reg("SP")
        w = [int.from_bytes(self.uc.mem_read(sp + 4 * i, 4), "little") for i in range(8)]
        for r, v in zip(self._regs, w):
            self.uc.reg_write(r, v)
        self.set_reg("SP", sp + 32 + (4 if w[7] >> 9 & 1 else 0))
        self.set_reg("XPSR", w[7] & ~0x3FF)
        self.set_reg("PC", w[6] & ~1)
        if (exc_return == EXC_RETURN_THREAD) != (not self.ex.active):
            self.log.append((self.stamp(), f"return from {exc}: EXC_RETURN "
                             f"0x{exc_return:08X} does not match the nesting"))

    def _fault(self, kind: int, bit: str, ret: int, addr: int | None = None,
               addr_valid: str | None = None) -> None:
        """A synchronous fault of ``kind`` with CFSR bit ``bit`` (B1.5.14, B3.2.15)."""
        prio = self._exec_priority()
        what = f"{('', '', 'NMI', 'HardFault', 'MemManage', 'BusFault', 'UsageFault')[kind]}" \
               f" {bit} at PC 0x{ret:08X}" + (f", address 0x{addr:08X}" if addr is not None else "")
        self.log.append((self.stamp(), what))
        if prio <= -1:
            self._lockup(f"{what} at priority {prio}")
            return
        if bit in CFSR_BITS:
            self.ex.cfsr |= 1 << CFSR_BITS[bit]
        if addr is not None and addr_valid:
            self.ex.cfsr |= 1 << CFSR_BITS[addr_valid]
            if kind == BUSFAULT:
                self.ex.bfar = addr
            else:
                self.ex.mmfar = addr
        target, forced = self.ex.fault_target(kind, prio)
        if forced:
            self.ex.hfsr |= HFSR_FORCED
        self._enter(target, ret)

    def _lockup(self, why: str) -> None:
        self.stop = f"lockup: {why}"
        self.log.append((self.stamp(), self.stop))

    def _take_pending(self) -> None:
        """Take the pending exception that preempts the execution priority, if any."""
        while self.stop is None:
            best = self.ex.best_pending()
            if best is None or self.ex.priority(best) >= self._exec_priority():
                return
            self._enter(best, self.reg("PC"))

    # -- the loop -----------------------------------------------------------
    def run(self, end_s: float) -> str | None:
        """Run until the virtual time ``end_s`` [s] or a stop (lockup, a model's fault)
        or a reset request (for the board): the reason of the stop, or None. The end's
        cycle is recomputed at each step: the firmware may change the clock."""
        clock = self.bus.clock
        while self.stop is None and self.bus.reset_request is None and \
                clock.cycles < (end := clock.cycle_at(end_s)):
            self._take_pending()
            if self.stop is not None:
                break
            nxt = self.bus.next_event()
            deadline = min(end, clock.cycles + _CHUNK, nxt if nxt is not None else end)
            if self.sleeping:
                # to the next event (at least one cycle on: time moves forward)
                clock.cycles = max(clock.cycles + 1, end if nxt is None else min(end, nxt))
                self.bus.advance_all(clock.cycles)
                best = self.ex.best_pending()
                if best is not None and self.ex.priority(best) < self._exec_priority(False):
                    self.sleeping = False
                continue
            self._chunk(max(1, deadline - clock.cycles))
            self.bus.advance_all(clock.cycles)
        return self.stop

    def _chunk(self, count: int) -> None:
        """Execute up to ``count`` instructions and act on how the emulator stopped."""
        start = self.bus.clock.cycles
        self._base, self._blk = start, (0, 0, [])
        self._intr = self._unmapped = None
        pc = self.reg("PC")
        err = None
        self.mpu.sync()
        self._deadline, self._running, self._stop_soon = start + count, True, False
        try:
            self.uc.emu_start(pc | 1, 0xFFFFFFFF, count=count)
        except self.uni.UcError as e:
            err = e
        finally:
            self._running = False
        self._settle()
        self.executed += self.bus.clock.cycles - start
        if self.bus.error is not None:
            e, self.bus.error = self.bus.error, None
            raise e
        if self.bus.reset_request is not None:
            return
        mpu = self.mpu.take()
        if self.stop is not None:
            return
        if mpu is not None:               # B3.2.15: IACCVIOL, or DACCVIOL with MMFAR
            self._fault(MEMMANAGE, *(("IACCVIOL", mpu[1]) if mpu[0] == "fetch" else
                                     ("DACCVIOL", self.reg("PC"), mpu[1], "MMARVALID")))
        elif err is not None:
            self._on_error(err)
        elif self._intr is not None:
            self._on_exception(self._intr)
        else:
            self._maybe_wfi(start, count)

    def _maybe_wfi(self, start: int, count: int) -> None:
        """Sleep when the chunk stopped right after a WFI (qemu ends the emulation there)."""
        pc = self.reg("PC")
        try:
            prev = int.from_bytes(self.uc.mem_read(pc - 2, 2), "little")
        except self.uni.UcError:
            return
        if prev == _WFI:            # stopped after a WFI (early, or as the last of the chunk)
            self.sleeping = True

    def _on_exception(self, intno: int) -> None:
        """unicorn's exception numbers (qemu's EXCP_*): 2 SVC, 7 BKPT, 8 the fetch of
        an EXC_RETURN address."""
        pc = self.reg("PC")
        if intno == 8 or pc >= 0xFFFFFFE0:
            self._return(pc | 1)
        elif intno == 2:
            prio = self._exec_priority()
            if self.ex.priority(SVCALL) < prio:
                self._enter(SVCALL, pc)
            else:
                self.ex.hfsr |= HFSR_FORCED           # SVC escalated (B1.5.14)
                self._fault(HARDFAULT, "SVC", pc)
        elif intno == 7:
            self.ex.hfsr |= HFSR_DEBUGEVT
            self._fault(HARDFAULT, "BKPT", pc)
        else:
            self._fault(USAGEFAULT, f"CPU exception {intno}", pc)

    def _on_error(self, err) -> None:
        u = self.uni
        pc = self.reg("PC")
        code = err.errno
        if code == u.UC_ERR_EXCEPTION and pc >= 0xFFFFFFE0:
            self._return(pc | 1)
        elif code in (u.UC_ERR_READ_UNMAPPED, u.UC_ERR_READ_PROT):
            self._fault(BUSFAULT, "PRECISERR", pc, self._addr(), "BFARVALID")
        elif code in (u.UC_ERR_FETCH_UNMAPPED, u.UC_ERR_FETCH_PROT):
            if pc >= 0xFFFFFFE0:
                self._return(pc | 1)
            else:
                self._fault(BUSFAULT, "IBUSERR", pc)
        elif code in (u.UC_ERR_WRITE_UNMAPPED, u.UC_ERR_WRITE_PROT):
            self._fault(BUSFAULT, "IMPRECISERR", pc + self._insn_len(pc), self._addr())
        elif code == u.UC_ERR_INSN_INVALID:
            self._fault(USAGEFAULT, "UNDEFINSTR", pc)
        else:
            self._fault(HARDFAULT, f"emulator error {err}", pc)

    def _addr(self) -> int | None:
        return self._unmapped[1] if self._unmapped else None
