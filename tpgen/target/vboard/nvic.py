"""Virtual board: the Cortex-M4's system control space (NVIC, SCB, SysTick, MPU) and
the DWT cycle counter, as the ARMv7-M Architecture Reference Manual (DDI 0403E)
describes them.

:class:`Exceptions` is the exception state the CPU loop (:mod:`.cpu`) enters and
returns from: pending, active and enabled flags and the priority of each exception
number (1 reset, 2 NMI, 3 HardFault, 4 MemManage, 5 BusFault, 6 UsageFault, 11 SVCall,
12 DebugMonitor, 14 PendSV, 15 SysTick, 16 + n external interrupt n; B1.5.2).
:class:`Scs` decodes the registers of 0xE000_E000-0xE000_EFFF into it;
:class:`Dwt` is DWT_CTRL/DWT_CYCCNT (C1.8).

The STM32F4 implements 4 priority bits (RM0090 10.1.1 / PM0214 4.2.7): a priority
byte keeps bits [7:4], the others read 0.
"""

from __future__ import annotations

from .bus import Peripheral, VBoardError
from .mpu import Mpu

__all__ = ["Exceptions", "Scs", "Dwt", "NMI", "HARDFAULT", "MEMMANAGE", "BUSFAULT",
           "USAGEFAULT", "SVCALL", "PENDSV", "SYSTICK", "CFSR_BITS"]

NMI, HARDFAULT, MEMMANAGE, BUSFAULT, USAGEFAULT = 2, 3, 4, 5, 6
SVCALL, DEBUGMON, PENDSV, SYSTICK = 11, 12, 14, 15
_PRIO_MASK = 0xF0              # 4 implemented priority bits (PM0214 4.2.7)
_SHCSR_ENA = {MEMMANAGE: 16, BUSFAULT: 17, USAGEFAULT: 18}          # B3.2.13
_SHCSR_ACT = {MEMMANAGE: 0, BUSFAULT: 1, USAGEFAULT: 3, SVCALL: 7, DEBUGMON: 8,
              PENDSV: 10, SYSTICK: 11}
_SHCSR_PEND = {USAGEFAULT: 12, MEMMANAGE: 13, BUSFAULT: 14, SVCALL: 15}
#: CFSR bits (B3.2.15): MMFSR [7:0], BFSR [15:8], UFSR [31:16].
CFSR_BITS = {"IACCVIOL": 0, "DACCVIOL": 1, "MMARVALID": 7, "IBUSERR": 8, "PRECISERR": 9,
             "IMPRECISERR": 10, "UNSTKERR": 11, "STKERR": 12, "BFARVALID": 15,
             "UNDEFINSTR": 16, "INVSTATE": 17, "INVPC": 18, "NOCP": 19,
             "UNALIGNED": 24, "DIVBYZERO": 25}
HFSR_VECTTBL, HFSR_FORCED, HFSR_DEBUGEVT = 1 << 1, 1 << 30, 1 << 31   # B3.2.16


class Exceptions:
    """Pending/active/enabled state and priorities of every exception (B1.5).

    Parameters
    ----------
    n_irq : int
        External interrupts of the part (82 on the F405/F407, 97 on the F446).
    """

    def __init__(self, n_irq: int = 97) -> None:
        self.n_irq = n_irq
        self.n = 16 + n_irq
        self.reset()

    def reset(self) -> None:
        self.pending = [False] * self.n
        self.active: list[int] = []          # nesting order, innermost last
        self.enabled = [False] * self.n      # NVIC_ISER for 16 + n; SHCSR for 4-6
        self.prio = [0] * self.n             # the priority byte (bits [7:4])
        self.prigroup = 0                    # AIRCR.PRIGROUP (B3.2.6)
        for fixed in (NMI, HARDFAULT):
            self.enabled[fixed] = True
        for always in (SVCALL, DEBUGMON, PENDSV, SYSTICK):
            self.enabled[always] = True
        self.cfsr = self.hfsr = self.mmfar = self.bfar = 0

    def priority(self, exc: int) -> int:
        """The group (preemption) priority of ``exc`` (B1.5.4: -3 reset, -2 NMI,
        -1 HardFault; else the byte with its subpriority bits [PRIGROUP:0] cleared)."""
        if exc == NMI:
            return -2
        if exc == HARDFAULT:
            return -1
        return self.prio[exc] & ~((2 << self.prigroup) - 1) & 0xFF

    def execution_priority(self, primask: int, faultmask: int, basepri: int) -> int:
        """B1.5.4: the lowest of the active exceptions' group priorities and the masks
        (PRIMASK: 0, FAULTMASK: -1, BASEPRI: its group priority); 256 in thread mode
        with nothing masked."""
        p = min((self.priority(e) for e in self.active), default=256)
        if basepri & _PRIO_MASK:
            p = min(p, basepri & _PRIO_MASK & ~((2 << self.prigroup) - 1))
        if primask & 1:
            p = min(p, 0)
        if faultmask & 1:
            p = min(p, -1)
        return p

    def set_pending(self, n: int) -> None:
        """External interrupt ``n`` pending (NVIC_ISPR, B3.4.5)."""
        if not 0 <= n < self.n_irq:
            raise VBoardError(f"IRQ{n}", f"not an interrupt of the part (0..{self.n_irq - 1})")
        self.pending[16 + n] = True

    def pend_nmi(self) -> None:
        self.pending[NMI] = True

    def best_pending(self) -> int | None:
        """The enabled pending exception to take next: lowest group priority, then the
        lowest subpriority byte, then the lowest number (B1.5.4)."""
        best, key = None, None
        for e in range(2, self.n):
            if self.pending[e] and self.enabled[e] and e not in self.active:
                k = (self.priority(e), self.prio[e] if e > HARDFAULT else -4 + e, e)
                if key is None or k < key:
                    best, key = e, k
        return best

    def fault_target(self, exc: int, exec_prio: int) -> tuple[int, bool]:
        """Where a synchronous fault of kind ``exc`` goes (B1.5.14 / B3.2.16): itself when
        enabled and of higher priority than the execution priority, else HardFault
        (``forced`` True when escalated from a configurable fault)."""
        if exc in _SHCSR_ENA and self.enabled[exc] and self.priority(exc) < exec_prio:
            return exc, False
        return HARDFAULT, exc != HARDFAULT

    def shcsr(self) -> int:
        v = 0
        for e, bit in _SHCSR_ENA.items():
            v |= int(self.enabled[e]) << bit
        for e, bit in _SHCSR_ACT.items():
            v |= int(e in self.active) << bit
        for e, bit in _SHCSR_PEND.items():
            v |= int(self.pending[e]) << bit
        return v

    def write_shcsr(self, value: int, owner: Peripheral) -> None:
        owner.unmodelled("SHCSR", value, 0x70000, self.shcsr())
        for e, bit in _SHCSR_ENA.items():
            self.enabled[e] = bool(value >> bit & 1)

    def icsr(self) -> int:
        """B3.2.4: VECTACTIVE [8:0], RETTOBASE 11, VECTPENDING [20:12], ISRPENDING 22,
        PENDSTSET 26, PENDSVSET 28, NMIPENDSET 31."""
        v = self.active[-1] if self.active else 0
        v |= int(len(self.active) <= 1) << 11
        best = self.best_pending()
        v |= (best or 0) << 12
        v |= int(any(self.pending[16:])) << 22
        v |= int(self.pending[SYSTICK]) << 26 | int(self.pending[PENDSV]) << 28
        return v | int(self.pending[NMI]) << 31

    def write_icsr(self, value: int) -> None:
        if value >> 31 & 1:
            self.pending[NMI] = True
        if value >> 28 & 1:
            self.pending[PENDSV] = True
        if value >> 27 & 1:
            self.pending[PENDSV] = False
        if value >> 26 & 1:
            self.pending[SYSTICK] = True
        if value >> 25 & 1:
            self.pending[SYSTICK] = False


class SysTick:
    """SYST_CSR/RVR/CVR/CALIB (B3.3). The counter counts down from RVR at the core
    clock (CLKSOURCE = 1) or at HCLK / 8 (CLKSOURCE = 0: the STM32's external
    reference, RM0090 6.2 figure 21), both whole core cycles here; reaching 0 sets
    COUNTFLAG and, with TICKINT, pends SysTick; it reloads on the next count."""

    CALIB = 0x40000000 | 21000     # PM0214 4.5.4: 1 ms at HCLK / 8 = 21 MHz, SKEW

    def __init__(self, ex: Exceptions) -> None:
        self.ex = ex
        self.reset()

    def reset(self) -> None:
        self.csr = 0
        self.rvr = 0
        self._cvr = 0          # CVR at cycle _t0 (when counting)
        self._t0 = 0
        self._next_wrap = None

    def _div(self) -> int:
        return 1 if self.csr & 4 else 8

    def cvr(self, now: int) -> int:
        if not self.csr & 1:
            return self._cvr
        ticks = (now - self._t0) // self._div()
        if ticks <= self._cvr:
            return self._cvr - ticks
        period = self.rvr + 1
        return self.rvr - ((ticks - self._cvr - 1) % period) if self.rvr else 0

    def advance(self, now: int) -> None:
        """COUNTFLAG and the SysTick exception at each 1 -> 0 transition up to ``now``."""
        while self._next_wrap is not None and self._next_wrap <= now:
            self.csr |= 1 << 16
            if self.csr & 2:
                self.ex.pending[SYSTICK] = True
            self._next_wrap = (self._next_wrap + (self.rvr + 1) * self._div()) if self.rvr else None

    def _restart(self, now: int, cvr: int) -> None:
        self._cvr, self._t0 = cvr, now
        self._next_wrap = None
        if self.csr & 1 and (cvr or self.rvr):
            first = cvr if cvr else self.rvr + 1   # from 0 it reloads first
            self._next_wrap = now + first * self._div()

    def next_event(self) -> int | None:
        return self._next_wrap

    def read_csr(self, now: int) -> int:
        v = self.csr
        self.csr &= ~(1 << 16)             # COUNTFLAG clears on read (B3.3.3)
        return v

    def write_csr(self, now: int, value: int, owner: Peripheral) -> None:
        owner.unmodelled("SYST_CSR", value, 0x10007)       # COUNTFLAG: read-only
        cvr = self.cvr(now)
        self.csr = (self.csr & (1 << 16)) | (value & 7)
        self._restart(now, cvr)

    def write_rvr(self, now: int, value: int) -> None:
        cvr = self.cvr(now)
        self.rvr = value & 0xFFFFFF
        self._restart(now, cvr)

    def write_cvr(self, now: int) -> None:
        """Any write clears CVR and COUNTFLAG (B3.3.5)."""
        self.csr &= ~(1 << 16)
        self._restart(now, 0)


class Scs(Peripheral):
    """The system control space 0xE000_E000-0xE000_EFFF (B3.2): SysTick at +0x010,
    NVIC at +0x100 (ISER/ICER/ISPR/ICPR/IABR/IPR, B3.4), SCB at +0xD00 (CPUID, ICSR,
    VTOR, AIRCR, SCR, CCR, SHPR1-3, SHCSR, CFSR, HFSR, MMFAR, BFAR), the MPU at +0xD90
    (B3.5, :class:`.mpu.Mpu`) and DEMCR at +0xDFC (C1.6.5, TRCENA only).

    ``on_reset`` is called on AIRCR.SYSRESETREQ (B3.2.6): the board resets the system.
    """

    name = "SCS"
    base = 0xE000E000
    size = 0x1000
    CPUID = 0x410FC241          # Cortex-M4 r0p1 (Cortex-M4 TRM 4.3.1)

    def __init__(self, ex: Exceptions) -> None:
        super().__init__()
        self.ex = ex
        self.systick = SysTick(ex)
        self.mpu = Mpu()
        self.on_reset = None
        self.reset()

    def reset(self) -> None:
        self.ex.reset()
        self.systick.reset()
        self.mpu.reset()
        self.vtor = 0
        self.ccr = 0x200            # STKALIGN (B3.2.8; r0p1 resets it to 1)
        self.scr = 0
        self.demcr = 0
        self.cpacr = 0

    def next_event(self) -> int | None:
        return self.systick.next_event()

    def advance(self, now: int) -> None:
        self.systick.advance(now)

    def read(self, offset: int, size: int) -> int:
        if 0x400 <= offset < 0x400 + self.ex.n_irq:        # NVIC_IPR, byte accessible
            word = offset & ~3
            v = 0
            for i in range(4):
                n = word - 0x400 + i
                v |= (self.ex.prio[16 + n] if n < self.ex.n_irq else 0) << (8 * i)
            return v >> (8 * (offset & 3))
        if 0xD18 <= offset < 0xD24:                         # SHPR1-3
            word = offset & ~3
            v = 0
            for i in range(4):
                e = 4 + (word - 0xD18) + i
                v |= self.ex.prio[e] << (8 * i)
            return v >> (8 * (offset & 3))
        if size != 4 or offset & 3:
            raise VBoardError(f"SCS+0x{offset:03X}", f"a {size}-byte access is not modelled")
        return self._read_word(offset)

    def _read_word(self, offset: int) -> int:
        ex, now = self.ex, self.bus.now
        if offset == 0x010:
            return self.systick.read_csr(now)
        if offset == 0x014:
            return self.systick.rvr
        if offset == 0x018:
            return self.systick.cvr(now)
        if offset == 0x01C:
            return SysTick.CALIB
        if 0x100 <= offset < 0x380 and (offset & 0x7F) < 4 * ((ex.n_irq + 31) // 32):
            bank, kind = (offset & 0x7F) // 4, (offset - 0x100) // 0x80
            flags = (ex.enabled, ex.enabled, ex.pending, ex.pending, None, None)[kind]
            if kind == 4:                                      # IABR
                return sum(1 << (e - 16 - 32 * bank) for e in ex.active
                           if 16 + 32 * bank <= e < 48 + 32 * bank)
            return sum(int(flags[16 + 32 * bank + i]) << i for i in range(32)
                       if 32 * bank + i < ex.n_irq)
        regs = {0xD00: lambda: self.CPUID, 0xD04: ex.icsr, 0xD08: lambda: self.vtor,
                0xD0C: lambda: 0xFA050000 | ex.prigroup << 8, 0xD10: lambda: self.scr,
                0xD14: lambda: self.ccr, 0xD24: ex.shcsr, 0xD28: lambda: ex.cfsr,
                0xD2C: lambda: ex.hfsr, 0xD34: lambda: ex.mmfar, 0xD38: lambda: ex.bfar,
                0xD3C: lambda: 0, 0xD88: lambda: self.cpacr,
                0xDFC: lambda: self.demcr, 0x004: lambda: 2}
        if 0xD90 <= offset < 0xDBC:
            return self.mpu.read(offset - 0xD90)
        if offset in regs:
            return regs[offset]()
        raise VBoardError(f"SCS+0x{offset:03X}", "register not modelled")

    def write(self, offset: int, size: int, value: int) -> None:
        ex = self.ex
        if 0x400 <= offset < 0x400 + self.ex.n_irq or 0xD18 <= offset < 0xD24:
            first = 16 + offset - 0x400 if offset < 0xD00 else 4 + offset - 0xD18
            for i in range(size):
                e = first + i
                byte = value >> (8 * i) & 0xFF
                if e < ex.n:
                    ex.prio[e] = byte & _PRIO_MASK
            return
        if size != 4 or offset & 3:
            raise VBoardError(f"SCS+0x{offset:03X}", f"a {size}-byte store is not modelled")
        self._write_word(offset, value)

    def _write_word(self, offset: int, value: int) -> None:
        ex, now = self.ex, self.bus.now
        if 0x010 <= offset <= 0x018:
            (lambda: self.systick.write_csr(now, value, self),
             lambda: self.systick.write_rvr(now, value),
             lambda: self.systick.write_cvr(now))[(offset - 0x10) // 4]()
        elif 0x100 <= offset < 0x300 and (offset & 0x7F) < 4 * ((ex.n_irq + 31) // 32):
            bank, kind = (offset & 0x7F) // 4, (offset - 0x100) // 0x80
            flags = ex.enabled if kind < 2 else ex.pending
            for i in range(32):
                n = 32 * bank + i
                if value >> i & 1 and n < ex.n_irq:
                    flags[16 + n] = kind in (0, 2)     # set / clear enable, pending
                    if kind == 3 and self.bus.irq_level(n):
                        flags[16 + n] = True   # a line still asserted pends again (B3.4.1)
        elif offset == 0xD04:
            self.unmodelled("ICSR", value, 0x9E5FF9FF)   # VECTACTIVE etc. read-only
            ex.write_icsr(value)
        elif offset == 0xD08:
            self.vtor = value & 0xFFFFFE00     # TBLOFF (B3.2.5; 98+ vectors: 512 B aligned)
        elif offset == 0xD0C:
            self._write_aircr(value)
        elif offset == 0xD10:
            self.unmodelled("SCR", value, 0)     # SLEEPONEXIT, SLEEPDEEP, SEVONPEND
        elif offset == 0xD14:
            self.unmodelled("CCR", value, 0x200, 0x200)
        elif offset == 0xD24:
            ex.write_shcsr(value, self)
        elif offset == 0xD28:
            ex.cfsr &= ~value                     # write 1 to clear (B3.2.15)
        elif offset == 0xD2C:
            ex.hfsr &= ~value                     # B3.2.16
        elif offset in (0xD34, 0xD38):
            setattr(ex, "mmfar" if offset == 0xD34 else "bfar", value)
        elif 0xD90 <= offset < 0xDBC:
            self.mpu.write(offset - 0xD90, value, self)
        elif offset == 0xDFC:
            self.unmodelled("DEMCR", value, 1 << 24)
            self.demcr = value & (1 << 24)
        else:
            self.unmodelled(f"+0x{offset:03X}", value, 0)   # MPU, CPACR, STIR, ...

    def _write_aircr(self, value: int) -> None:
        """B3.2.6: ignored without VECTKEY 0x05FA; PRIGROUP [10:8]; SYSRESETREQ bit 2."""
        if value >> 16 != 0x05FA:
            return
        self.unmodelled("AIRCR", value & 0xFFFF, 0x0704)
        self.ex.prigroup = value >> 8 & 7
        if value & 4 and self.on_reset is not None:
            self.on_reset("SYSRESETREQ")


class Dwt(Peripheral):
    """DWT_CTRL / DWT_CYCCNT (ARMv7-M ARM C1.8.3, C1.8.6): CYCCNT counts core cycles
    while DEMCR.TRCENA and CTRL.CYCCNTENA are set, wrapping at 2^32; writable.
    NUMCOMP (CTRL [31:28]) reads 4. Other DWT registers are not modelled."""

    name = "DWT"
    base = 0xE0001000
    size = 0x1000

    def __init__(self, scs: Scs) -> None:
        super().__init__()
        self.scs = scs
        self.reset()

    def reset(self) -> None:
        self.ctrl = 0x40000000
        self._count = 0          # CYCCNT at cycle _t0 while counting
        self._t0 = 0

    def _on(self) -> bool:
        return bool(self.ctrl & 1 and self.scs.demcr >> 24 & 1)

    def cyccnt(self, now: int) -> int:
        return (self._count + (now - self._t0 if self._on() else 0)) & 0xFFFFFFFF

    def read(self, offset: int, size: int) -> int:
        if offset == 0:
            return self.ctrl
        if offset == 4:
            return self.cyccnt(self.bus.now)
        raise VBoardError(f"DWT+0x{offset:03X}", "register not modelled")

    def write(self, offset: int, size: int, value: int) -> None:
        now = self.bus.now
        if offset == 0:
            self.unmodelled("CTRL", value, 0xF0000001, self.ctrl)   # NUMCOMP read-only
            self._count, self._t0 = self.cyccnt(now), now
            self.ctrl = (self.ctrl & ~1) | (value & 1)
        elif offset == 4:
            self._count, self._t0 = value, now
        else:
            raise VBoardError(f"DWT+0x{offset:03X}", "register not modelled")
