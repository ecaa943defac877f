"""Virtual board: the motor-drive timers, TIM1 (advanced control, RM0090 17) and
TIM2/TIM3/TIM4 in encoder mode (RM0090 18.3.12).

:class:`AdvancedTimer` (TIM1) is event-driven: between register writes its counter is a
linear function of core cycles (one counter tick every ``r (PSC + 1)`` cycles, r =
HCLK / f_TIM, RM0090 17.3.1), so the model jumps from one *event phase* of the counter
to the next: the over/underflows and the compare matches. At each it sets the flags
(SR), takes the repetition counter (17.3.3), makes the update event (shadow registers,
UIF, TRGO, 17.3.1 / 17.4.2 MMS) and records the edges of OCxREF (17.3.9 / 17.3.10).
The outputs OCx/OCxN (17.3.11 dead time, 17.3.12 break, Table 94 of 17.4.9) are
computed from the recorded OCxREF edges per PWM period (:meth:`AdvancedTimer.outputs`)
and handed to the bridge (``bus.signal("TIM1_PERIOD", t0, t1)``), so the bridge sees
every gate edge to the cycle.

:class:`EncoderTimer` counts the quadrature edges of an encoder whose index
(quadrature edges since θ = 0, :func:`tpgen.model.sensors.encoder_count`) an
``encoder`` callable gives at a core cycle (RM0090 18.3.12, the counting-direction
table): x4 with SMS = 011, x2 on one input with SMS = 001/010, the direction from the
phase order, CCxP inverting an input and so the direction. Its channel 3 captures the
count at the edges of the encoder's index pulse Z (18.3.5 input capture mode).

Bits a model does not implement raise :class:`~.bus.VBoardError` when written with a
value other than their reset value (``Peripheral.unmodelled``).
"""

from __future__ import annotations

import bisect
from typing import Callable

from .bus import Peripheral, VBoardError, merge_write

__all__ = ["AdvancedTimer", "EncoderTimer", "deadtime_ticks", "IRQ_TIM1_BRK",
           "IRQ_TIM1_UP", "IRQ_TIM1_CC", "ENCODER_IRQ", "CHANNELS"]

IRQ_TIM1_BRK = 24        # TIM1_BRK_TIM9 (RM0090, the vector table)
IRQ_TIM1_UP = 25         # TIM1_UP_TIM10
IRQ_TIM1_CC = 27         # TIM1_CC
ENCODER_IRQ = {"TIM2": 28, "TIM3": 29, "TIM4": 30}

#: TIM1's outputs: OC1, OC1N, OC2, OC2N, OC3, OC3N, OC4 (17.3.11).
CHANNELS = ("CH1", "CH1N", "CH2", "CH2N", "CH3", "CH3N", "CH4")

_OFFSETS = {0x00: "CR1", 0x04: "CR2", 0x08: "SMCR", 0x0C: "DIER", 0x10: "SR", 0x14: "EGR",
            0x18: "CCMR1", 0x1C: "CCMR2", 0x20: "CCER", 0x24: "CNT", 0x28: "PSC",
            0x2C: "ARR", 0x30: "RCR", 0x34: "CCR1", 0x38: "CCR2", 0x3C: "CCR3",
            0x40: "CCR4", 0x44: "BDTR", 0x48: "DCR", 0x4C: "DMAR"}

# the bits each TIM1 register implements (RM0090 17.4.1-17.4.20)
_TIM1_BITS = {"CR1": 0x03F7,        # CEN UDIS URS DIR CMS ARPE CKD (OPM not modelled)
              "CR2": 0x7F70,        # MMS, OIS1..OIS4 (CCPC/CCUS/CCDS/TI1S not modelled)
              "SMCR": 0x0000, "DIER": 0x009F,     # UIE CC1IE..CC4IE BIE
              "CCMR1": 0x7878, "CCMR2": 0x7878,   # OCxPE OCxM; CCxS = 00 (output) only
              "CCER": 0x3FFF, "PSC": 0xFFFF, "ARR": 0xFFFF, "RCR": 0x00FF,
              "CCR1": 0xFFFF, "CCR2": 0xFFFF, "CCR3": 0xFFFF, "CCR4": 0xFFFF,
              "BDTR": 0xFFFF, "DCR": 0x0000, "DMAR": 0x0000, "CNT": 0xFFFF}

# BDTR bits each LOCK level write-protects (17.4.18 LOCK)
_LOCK_BDTR = {0: 0, 1: 0x70FF, 2: 0x7CFF, 3: 0x7CFF}


def deadtime_ticks(dtg: int) -> int:
    """The dead time of BDTR.DTG[7:0] in t_DTS periods (RM0090 17.4.18):

    - DTG[7:5] = 0xx: DT = DTG[7:0] x t_DTS
    - DTG[7:5] = 10x: DT = (64 + DTG[5:0]) x 2 t_DTS
    - DTG[7:5] = 110: DT = (32 + DTG[4:0]) x 8 t_DTS
    - DTG[7:5] = 111: DT = (32 + DTG[4:0]) x 16 t_DTS

    Examples
    --------
    >>> deadtime_ticks(0x05), deadtime_ticks(0x85), deadtime_ticks(0xC5), deadtime_ticks(0xFF)
    (5, 138, 296, 1008)
    """
    if dtg & 0x80 == 0:
        return dtg
    if dtg & 0xC0 == 0x80:
        return (64 + (dtg & 0x3F)) * 2
    if dtg & 0xE0 == 0xC0:
        return (32 + (dtg & 0x1F)) * 8
    return (32 + (dtg & 0x1F)) * 16


def _field(v: int, shift: int, width: int) -> int:
    return (v >> shift) & ((1 << width) - 1)


def _ref_level(mode: int, p: int, ccr: int, arr: int, cms: int, down: int,
               old: int) -> int:
    """OCxREF at counter phase p (17.4.7 OC1M): 000 frozen, 100/101 forced, 110 PWM 1
    (upcounting: active while CNT < CCR; downcounting: inactive while CNT > CCR),
    111 PWM 2 (the inverse). Phases: centre-aligned p in [0, ARR) counts up with CNT = p,
    p in [ARR, 2 ARR) counts down with CNT = 2 ARR - p; edge-aligned CNT = p (up) or
    ARR - p (down)."""
    if mode == 0:
        return old
    if mode in (4, 5):
        return mode - 4
    if cms:
        active = p < ccr if p < arr else (2 * arr - p) <= ccr
    elif down:
        active = (arr - p) <= ccr
    else:
        active = p < ccr
    return int(active) if mode == 6 else int(not active)


def _high_intervals(edges: list[tuple[int, int]], t0: int, t1: int,
                    delay: int, level: int) -> list[tuple[int, int]]:
    """The intervals in [t0, t1) where the signal given by its change points ``edges``
    (cycle, level) has been at ``level`` for at least ``delay`` cycles: the dead-time
    generator's delayed rising edge, a pulse not longer than the delay vanishing
    (RM0090 17.3.11)."""
    out = []
    for k, (t, v) in enumerate(edges):
        if v != level:
            continue
        end = edges[k + 1][0] if k + 1 < len(edges) else t1
        a, b = max(t + delay, t0), min(end, t1)
        if a < b:
            out.append((a, b))
    return out


def _at(intervals: list[tuple[int, int]], t: int) -> int:
    return int(any(a <= t < b for a, b in intervals))


class _Tim1Base(Peripheral):
    """TIM1's time base and compare unit: the counter (17.3.1, 17.3.2), the repetition
    counter (17.3.3), the update event, the compare events and OCxREF (17.3.8-17.3.10).
    :class:`AdvancedTimer` adds the registers, the break and the outputs."""

    name = "TIM1"
    base = 0x40010000
    size = 0x400
    rcc_enable = ("APB2ENR", 0)

    def reset(self) -> None:
        self.r = {n: 0 for n in _OFFSETS.values()}
        self.r["ARR"] = 0xFFFF
        self._cmsv = 0
        self._arr, self._psc, self._ccr, self._rep = 0xFFFF, 0, [0, 0, 0, 0], 0
        self._cnt, self._down = 0, 0
        self._run = False
        self._a_cyc, self._a_p, self._done, self._q = 0, 0, 0, 1
        now = self._now()
        if getattr(self, "_edges", None) is None:         # power-on: no history yet
            self._edges = [[(now, 0)] for _ in range(4)]
            self._cfg = [(now, 0, 0, 0)]      # (cycle, CCER, BDTR, CR2) changes
            self._bkin = 1                    # the BKIN pin's level (outside the chip)
        else:                                 # a system reset: history kept, REF low
            for ch in range(4):
                if self._ref[ch]:
                    self._edges[ch].append((now, 0))
            self._cfg.append((now, 0, 0, 0))
        self._ref = [0, 0, 0, 0]
        self._period_t0 = None
        self._lock = 0

    def __init__(self) -> None:
        super().__init__()
        self.reset()

    def _now(self) -> int:
        return self.bus.now if self.bus is not None else 0

    # -- time base ------------------------------------------------------------
    def _ratio(self) -> int:
        """Core cycles per CK_INT period: HCLK / f_TIM (RM0090 6.2: f_TIM = PCLK2, or
        2 PCLK2 when the APB2 prescaler is above 1)."""
        hclk, ftim = self.bus.clock_hz("HCLK"), self.bus.clock_hz("TIM_APB2")
        r = round(hclk / ftim)
        if r < 1 or abs(r * ftim - hclk) > 1e-6 * hclk:
            raise VBoardError("TIM1", f"timer clock {ftim:g} Hz is not HCLK {hclk:g} Hz "
                              "divided by an integer: not modelled")
        return r

    @property
    def _cms(self) -> int:
        """CR1.CMS (cached: read at every event)."""
        return self._cmsv

    def _period(self) -> int:
        """Counter ticks per counter period: ARR + 1 edge-aligned, 2 ARR centre-aligned
        (17.3.2: 0 .. ARR - 1, overflow, ARR .. 1, underflow)."""
        return 2 * self._arr if self._cms else self._arr + 1

    def _phase_of(self, cnt: int, down: int) -> int:
        if self._cms:
            return 2 * self._arr - cnt if (down and cnt > 0) or cnt >= self._arr else cnt
        return self._arr - cnt if down else cnt

    def _state_at(self, P: int) -> tuple[int, int]:
        """(CNT, DIR) at unwrapped phase P."""
        L = self._period()
        p = P % L
        if self._cms:
            return (p, 0) if p < self._arr else (2 * self._arr - p, 1)
        return (self._arr - p, 1) if self._down else (p, 0)

    def _anchor(self, now: int, cnt: int, down: int) -> None:
        self._cnt, self._down = cnt, down
        if self._run and self._arr > 0:
            if cnt > self._arr:
                raise VBoardError("TIM1.CNT", f"CNT {cnt} above ARR {self._arr}: the "
                                  "count past ARR up to 0xFFFF is not modelled")
            self._q = self._ratio() * (self._psc + 1)
            self._a_cyc, self._a_p = now, self._phase_of(cnt, down)
            self._done = self._a_p

    def _current(self) -> tuple[int, int]:
        if not self._run or self._arr == 0:
            return self._cnt, self._down
        return self._state_at(self._a_p + (self._now() - self._a_cyc) // self._q)

    # -- events ---------------------------------------------------------------
    def _event_phases(self) -> list[int]:
        """The phases of one period at which something happens (sorted), cached per
        (ARR, CCRx, CMS, DIR)."""
        key = (self._arr, *self._ccr, self._cms, self._down)
        if key != getattr(self, "_ph_key", None):
            self._ph_key, self._ph = key, self._phases()
        return self._ph

    def _phases(self) -> list[int]:
        arr, ph = self._arr, {0}
        if self._cms:
            ph.add(arr)
        for c in self._ccr:
            if c <= arr:
                if self._cms:
                    ph.update((c, (2 * arr - c) % (2 * arr)))
                else:
                    ph.add(arr - c if self._down else c)
        return sorted(ph)

    def _next_phase(self, after: int, wake_only: bool) -> int:
        L = self._period()
        base = after - after % L
        for k in (0, 1):
            for p in self._event_phases():
                P = base + k * L + p
                if P > after and (not wake_only or self._wakes(p)):
                    return P
        return base + 2 * L        # (wake_only with no wake in a period: the wrap)

    def _wakes(self, p: int) -> bool:
        """Whether the event at phase p needs the CPU loop to stop there (an interrupt,
        a trigger, a period for the bridge); the others are processed lazily."""
        if p == 0:                                 # a period for the bridge
            return True
        if self._cms and p == self._arr and self._rep == 0:   # the overflow's update
            return True
        dier, mms = self.r["DIER"], _field(self.r["CR2"], 4, 3)
        cnt, _ = self._state_at(p)
        for ch in range(4):
            if cnt == self._ccr[ch] and (dier >> (ch + 1) & 1 or ch == 3 or
                                         mms == 3 and ch == 0 or mms == 4 + ch):
                return True
        return False

    def next_event(self) -> int | None:
        if not self._run or self._arr == 0:
            return None
        P = self._next_phase(self._done, True)
        return self._a_cyc + (P - self._a_p) * self._q

    def advance(self, now: int) -> None:
        while self._run and self._arr > 0:
            P = self._next_phase(self._done, False)
            t = self._a_cyc + (P - self._a_p) * self._q
            if t > now:
                break
            self._done = P
            self._event(P, t)

    def _event(self, P: int, t: int) -> None:
        p = P % self._period()
        cnt, down = self._state_at(P)
        cms, mms = self._cms, _field(self.r["CR2"], 4, 3)
        flow = p == 0 or (cms and p == self._arr)
        for ch in range(4):                       # compare events (17.3.9, CMS 17.4.1)
            if cnt == self._ccr[ch] and self._mode(ch) and self._cc_dir_ok(p, cms):
                self._set_flag(1 << (ch + 1), t)
                if ch == 3:
                    self.bus.signal("TIM1_CC4", t)
                if ch == 0 and mms == 3:
                    self.bus.signal("TIM1_TRGO", t)
        self._refresh(t, P)
        if flow:
            if p == 0:
                if self._period_t0 is not None:
                    self.bus.signal("TIM1_PERIOD", self._period_t0, t)
                self._period_t0 = t
            if self._rep == 0:                    # 17.3.3: UEV when REP_CNT is 0
                self._update(t, from_ug=False)
            else:
                self._rep -= 1

    def _cc_dir_ok(self, p: int, cms: int) -> bool:
        """CMS = 01: flags set counting down only; 10: up only; 11: both (17.4.1)."""
        if cms == 0 or cms == 3:
            return True
        arriving_up = 0 < p <= self._arr
        return arriving_up if cms == 2 else not arriving_up

    def _mode(self, ch: int) -> int:
        return _field(self.r["CCMR1" if ch < 2 else "CCMR2"], 4 + 8 * (ch % 2), 3)

    def _refresh(self, t: int, P: int | None = None) -> None:
        """Re-evaluate OCxREF (after an event or a write) and record its edges; the
        rising edges of OCxREF are TRGO with MMS = 1xx (17.4.2)."""
        mms = _field(self.r["CR2"], 4, 3)
        if P is None:
            cnt, down = self._current()
            P = self._phase_of(cnt, down) if self._arr else 0
        p = P % self._period() if self._arr else 0
        for ch in range(4):
            new = _ref_level(self._mode(ch), p, self._ccr[ch], self._arr, self._cms,
                             self._down, self._ref[ch])
            if new != self._ref[ch]:
                self._ref[ch] = new
                self._edges[ch].append((t, new))
                if new and mms == 4 + ch:
                    self.bus.signal("TIM1_TRGO", t)
            del self._edges[ch][:-64]

    def _update(self, t: int, from_ug: bool) -> None:
        """The update event UEV (17.3.1/17.3.3): preload -> shadow (ARR with ARPE, PSC,
        CCRx with OCxPE), REP_CNT <- RCR, UIF (not for UG with URS = 1), TRGO (MMS 010),
        MOE set again with AOE when the break input is inactive (17.4.18)."""
        if self.r["CR1"] & 0x2:                   # UDIS: no UEV
            return
        cnt, down = (0, self._down) if from_ug else self._state_at(self._done)
        reload = not from_ug and (down if self._cms else self._down)
        self._arr, self._psc = self.r["ARR"], self.r["PSC"]
        if reload:                                 # counting down from the new ARR
            cnt = self._arr
        for ch in range(4):
            self._ccr[ch] = self.r[f"CCR{ch + 1}"]
        self._rep = self.r["RCR"]
        if not (from_ug and self.r["CR1"] & 0x4):
            self._set_flag(0x1, t)
        if _field(self.r["CR2"], 4, 3) == 2:
            self.bus.signal("TIM1_TRGO", t)
        bd = self.r["BDTR"]
        if bd & 0x4000 and not self._break_active():
            self._set_bdtr(bd | 0x8000, t)
        self._anchor(t, cnt, down)
        self._refresh(t, self._a_p if self._run and self._arr else None)

    def _set_flag(self, bit: int, t: int) -> None:
        self.r["SR"] |= bit
        if self.r["DIER"] & bit:
            self.bus.irq(IRQ_TIM1_UP if bit == 1 else IRQ_TIM1_BRK if bit == 0x80
                         else IRQ_TIM1_CC)

    # -- break (17.3.12) -------------------------------------------------------
    def _break_active(self, bdtr: int | None = None) -> bool:
        bd = self.r["BDTR"] if bdtr is None else bdtr
        return bool(bd & 0x1000) and self._bkin == _field(bd, 13, 1)

    def _set_bdtr(self, v: int, t: int) -> None:
        self.r["BDTR"] = v
        self._cfg.append((t, self.r["CCER"], v, self.r["CR2"]))
        del self._cfg[:-64]

class AdvancedTimer(_Tim1Base):
    """TIM1 (RM0090 17): counter, repetition counter, update event, compare channels in
    PWM/forced modes, complementary outputs with dead time, break and MOE.

    Signals sent on the bus: ``"TIM1_TRGO"`` (cycle) per CR2.MMS (17.4.2: 000 reset
    = UG, 010 update, 011 compare pulse, 100-111 the rising edges of OC1REF-OC4REF),
    ``"TIM1_CC4"`` (cycle) at each CC4 compare event (the ADC's JEXTSEL 0000),
    ``"TIM1_PERIOD"`` (t0, t1) at the end of each counter period (the underflow in
    centre-aligned mode, the over/underflow in edge-aligned mode): the bridge reads
    :meth:`outputs` over [t0, t1). :meth:`break_input` is the BKIN pin's level.
    """

    def break_input(self, level: int, t: int | None = None) -> None:
        """The BKIN pin's level. With BKE, the level BKP clears MOE asynchronously and
        sets BIF (interrupt with BIE) when it becomes active; MOE cannot be set while
        it lasts (17.3.12). ``t``: the cycle of the change (default: now)."""
        t = self._now() if t is None else t
        was = self._break_active()
        self._bkin = int(level)
        if self._break_active() and not was:
            self._set_flag(0x80, t)
            self._set_bdtr(self.r["BDTR"] & ~0x8000, t)

    # -- registers --------------------------------------------------------------
    def read(self, offset: int, size: int) -> int:
        name = _OFFSETS.get(offset & ~3)
        if name is None:
            raise VBoardError(f"TIM1+0x{offset:03X}", "register not modelled")
        if name == "CNT":
            v = self._current()[0]
        elif name == "CR1":
            v = (self.r["CR1"] & ~0x10) | (self._current()[1] << 4)
        elif name == "EGR":
            v = 0
        else:
            v = self.r[name]
        return (v >> (8 * (offset & 3))) & ((1 << (8 * size)) - 1)

    def write(self, offset: int, size: int, value: int) -> None:
        name = _OFFSETS.get(offset & ~3)
        if name is None:
            raise VBoardError(f"TIM1+0x{offset:03X}", "register not modelled")
        _, v = merge_write(self._current()[0] if name == "CNT" else self.r[name],
                           offset, size, value)
        t = self._now()
        if name not in ("SR", "EGR"):
            self.unmodelled(name, v, _TIM1_BITS[name], 0xFFFF if name == "ARR" else 0)
        getattr(self, f"_w_{name.lower()}", self._w_plain)(name, v, t)
        self._refresh(t)

    def _w_plain(self, name: str, v: int, t: int) -> None:
        self.r[name] = v
        ch = {"CCR1": 0, "CCR2": 1, "CCR3": 2, "CCR4": 3}.get(name)
        if ch is not None and not self._preload(ch):     # OCxPE = 0: at once (17.3.9)
            self._ccr[ch] = v

    def _preload(self, ch: int) -> int:
        return _field(self.r["CCMR1" if ch < 2 else "CCMR2"], 3 + 8 * (ch % 2), 1)

    def _w_ccmr1(self, name: str, v: int, t: int) -> None:
        for ch in (0, 1) if name == "CCMR1" else (2, 3):
            m = _field(v, 4 + 8 * (ch % 2), 3)
            if m in (1, 2, 3):
                raise VBoardError(f"TIM1.{name}", f"OC{ch + 1}M = {m:03b} (output "
                                  "compare on match): not modelled")
            if self._lock >= 3 and (v ^ self.r[name]) & (0x78 << 8 * (ch % 2)):
                v = (v & ~(0x78 << 8 * (ch % 2))) | (self.r[name] & (0x78 << 8 * (ch % 2)))
        self.r[name] = v

    _w_ccmr2 = _w_ccmr1

    def _w_cr1(self, name: str, v: int, t: int) -> None:
        cnt, down = self._current()
        old = self.r["CR1"]
        if self._run and (old ^ v) & 0x60:
            raise VBoardError("TIM1.CR1", "CMS changed with CEN = 1 (not allowed, 17.4.1)")
        if _field(v, 5, 2):
            v = (v & ~0x10) | (old & 0x10)         # DIR is read-only centre-aligned
        else:
            down = v >> 4 & 1
        self.r["CR1"] = v
        self._cmsv = _field(v, 5, 2)
        was, self._run = self._run, bool(v & 1)
        if self._run and not was:
            self._period_t0 = t
        if self._run != was or down != self._down:
            self._anchor(t, cnt, down)

    def _w_cr2(self, name: str, v: int, t: int) -> None:
        if self._lock >= 1:
            v = (v & ~0x7F00) | (self.r["CR2"] & 0x7F00)    # OISx locked (17.4.18)
        self.r["CR2"] = v
        self._cfg.append((t, self.r["CCER"], self.r["BDTR"], v))

    def _w_ccer(self, name: str, v: int, t: int) -> None:
        if self._lock >= 2:
            v = (v & ~0x2AAA) | (self.r["CCER"] & 0x2AAA)   # CCxP/CCxNP locked
        self.r["CCER"] = v
        self._cfg.append((t, v, self.r["BDTR"], self.r["CR2"]))

    def _w_bdtr(self, name: str, v: int, t: int) -> None:
        locked = _LOCK_BDTR[self._lock] | (0x300 if self._lock else 0)
        v = (v & ~locked) | (self.r["BDTR"] & locked)
        if self._lock == 0:
            self._lock = _field(v, 8, 2)          # LOCK: written once after reset
        was = self._break_active()
        if self._break_active(v):                 # MOE stays 0 while the break lasts
            v &= ~0x8000
            if not was:
                self._set_flag(0x80, t)
        self._set_bdtr(v, t)

    def _w_sr(self, name: str, v: int, t: int) -> None:
        self.r["SR"] &= v | ~0x1EFF                # rc_w0 (17.4.5)

    def _w_dier(self, name: str, v: int, t: int) -> None:
        for bit in (0x1, 0x2, 0x4, 0x8, 0x10, 0x80):   # a flag already set interrupts
            if v & bit and not self.r["DIER"] & bit and self.r["SR"] & bit:
                self.r["DIER"] = v
                self._set_flag(bit, t)
        self.r["DIER"] = v

    def _w_egr(self, name: str, v: int, t: int) -> None:
        self.unmodelled("EGR", v, 0x9F)            # COMG, TG not modelled
        for ch in range(4):                        # CCxG: CCxIF (17.4.6)
            if v >> (ch + 1) & 1:
                self._set_flag(1 << (ch + 1), t)
        if v & 0x80:                               # BG: a software break
            self._set_flag(0x80, t)
            self._set_bdtr(self.r["BDTR"] & ~0x8000, t)
        if v & 1:                                  # UG: counter re-initialised
            down = 0 if self._cms else self.r["CR1"] >> 4 & 1
            cnt = self.r["ARR"] if down else 0
            self._period_t0 = t
            if self.r["CR1"] & 0x2:
                self._anchor(t, cnt, down)
            else:
                self._update(t, from_ug=True)
                self._anchor(t, cnt, down)
            if _field(self.r["CR2"], 4, 3) == 0:
                self.bus.signal("TIM1_TRGO", t)

    def _w_cnt(self, name: str, v: int, t: int) -> None:
        self._anchor(t, v, self._current()[1])

    def _w_arr(self, name: str, v: int, t: int) -> None:
        self.r["ARR"] = v
        if not self.r["CR1"] & 0x80:               # ARPE = 0: at once (17.3.1)
            cnt, down = self._current()
            self._arr = v
            self._anchor(t, cnt, down)

    # -- outputs (17.3.11, Table 94) --------------------------------------------
    def _dts_cycles(self) -> int:
        """t_DTS in core cycles: CKD (1, 2, 4) t_CK_INT (17.4.1 CKD)."""
        return (1, 2, 4, 4)[_field(self.r["CR1"], 8, 2)] * self._ratio()

    def deadtime_cycles(self) -> int:
        """DTG's dead time in core cycles (17.4.18)."""
        return deadtime_ticks(self.r["BDTR"] & 0xFF) * self._dts_cycles()

    def outputs(self, t0: int, t1: int, names: tuple[str, ...] = CHANNELS
                ) -> dict[str, list[tuple[int, int, int | None]]]:
        """The output levels OCx/OCxN over [t0, t1) as segments (a, b, level), level
        None where the timer does not drive the pin (Table 94: "output disabled").

        MOE = 1: CCxE/CCxNE both set: OCx = OCxREF with the rising edge delayed by the
        dead time, OCxN = not OCxREF likewise, each xor its polarity; one set: that
        output = OCxREF xor polarity, the other inactive (OSSR = 1) or not driven.
        MOE = 0: OSSI = 1 idle levels OISx/OISxN, else not driven (the dead time
        before the idle level is not modelled: the idle level applies at once).
        ``names``: the outputs wanted (default all of :data:`CHANNELS`).
        """
        cfg = self._cfg
        first = _config_at(cfg, t0)
        window = [first] + [c for c in cfg if t0 < c[0] < t1]
        scale = self._dts_cycles()               # t_DTS (CKD now) in cycles
        dts = {deadtime_ticks(c[2] & 0xFF) * scale for c in window}   # DTG per change
        out: dict[str, list] = {}
        reach = max(dts)
        for ch in range(4):
            wanted = [neg for neg in ((0, 1) if ch < 3 else (0,))
                      if CHANNELS[2 * ch + neg] in names]
            if not wanted:
                continue
            if not any(c[1] >> (4 * ch) & 0x5 for c in window):    # CCxE = CCxNE = 0
                for neg in wanted:
                    out[CHANNELS[2 * ch + neg]] = [(t0, t1, None)]
                continue
            ed = self._edges[ch]                   # from the last change before t0 - reach
            ed = ed[max(0, bisect.bisect_right(ed, (t0 - reach, 2)) - 1):
                    bisect.bisect_left(ed, (t1, -1))] or ed[-1:]
            if len(window) == 1:                   # one configuration: whole intervals
                c = window[0]
                dt = deadtime_ticks(c[2] & 0xFF) * scale
                for neg in wanted:
                    out[CHANNELS[2 * ch + neg]] = _steady(ch, neg, c, ed, t0, t1, dt)
                continue
            ref = _high_intervals(ed, t0, t1, 0, 1)
            hilo = {dt: (_high_intervals(ed, t0, t1, dt, 1),
                         _high_intervals(ed, t0, t1, dt, 0)) for dt in dts}
            cuts = sorted({t0} | {c[0] for c in window[1:]} |
                          {x for iv in [ref, *(v for p in hilo.values() for v in p)]
                           for a, b in iv for x in (a, b) if t0 < x < t1})
            for neg in wanted:
                segs: list[tuple[int, int, int | None]] = []
                for k, a in enumerate(cuts):
                    b = cuts[k + 1] if k + 1 < len(cuts) else t1
                    c = _config_at(cfg, a)
                    hi, lo = hilo[deadtime_ticks(c[2] & 0xFF) * scale]
                    lvl = _pin_level(ch, neg, c[1], c[2], c[3], _at(ref, a), _at(hi, a),
                                     _at(lo, a))
                    if segs and segs[-1][2] == lvl:
                        segs[-1] = (segs[-1][0], b, lvl)
                    else:
                        segs.append((a, b, lvl))
                out[CHANNELS[2 * ch + neg]] = segs
        return out


def _fill(intervals: list[tuple[int, int]], t0: int, t1: int,
          pol: int) -> list[tuple[int, int, int | None]]:
    """Segments of [t0, t1): 1 xor pol inside ``intervals``, 0 xor pol between them."""
    out, t = [], t0
    for a, b in intervals:
        if a > t:
            out.append((t, a, pol))
        out.append((a, b, 1 ^ pol))
        t = b
    if t < t1:
        out.append((t, t1, pol))
    return out


def _steady(ch: int, neg: int, c: tuple[int, int, int, int], edges: list, t0: int,
            t1: int, dt: int) -> list[tuple[int, int, int | None]]:
    """One output over [t0, t1) under one configuration c = (cycle, CCER, BDTR, CR2):
    :func:`_pin_level` evaluated over whole intervals of OCxREF."""
    ccer, bdtr = c[1], c[2]
    e, p = ccer >> (4 * ch) & 1, ccer >> (4 * ch + 1) & 1
    ne, np_ = (ccer >> (4 * ch + 2) & 1, ccer >> (4 * ch + 3) & 1) if ch < 3 else (0, 0)
    mine, other, pol = (ne, e, np_) if neg else (e, ne, p)
    if mine and bdtr & 0x8000:
        if other:
            return _fill(_high_intervals(edges, t0, t1, dt, 0 if neg else 1), t0, t1, pol)
        return _fill(_high_intervals(edges, t0, t1, 0, 1), t0, t1, pol)
    return [(t0, t1, _pin_level(ch, neg, ccer, bdtr, c[3], 0, 0, 0))]


def _config_at(cfg: list[tuple[int, int, int, int]], t: int) -> tuple[int, int, int, int]:
    """The (cycle, CCER, BDTR, CR2) in force at cycle t (the last change at or before t)."""
    best = cfg[0]
    for c in cfg:
        if c[0] <= t:
            best = c
    return best


def _pin_level(ch: int, neg: int, ccer: int, bdtr: int, cr2: int, ref: int, hi: int,
               lo: int) -> int | None:
    """One output's level by RM0090 17.4.9 Table 94 (see :meth:`AdvancedTimer.outputs`)."""
    e, p = ccer >> (4 * ch) & 1, ccer >> (4 * ch + 1) & 1
    ne, np_ = (ccer >> (4 * ch + 2) & 1, ccer >> (4 * ch + 3) & 1) if ch < 3 else (0, 0)
    moe, ossi, ossr = bdtr >> 15 & 1, bdtr >> 10 & 1, bdtr >> 11 & 1
    if not e and not ne:
        return None
    if not moe:
        return (cr2 >> (8 + 2 * ch + neg) & 1) if ossi else None
    mine, other, pol = (ne, e, np_) if neg else (e, ne, p)
    if mine and other:
        return (lo if neg else hi) ^ pol
    if mine:
        return ref ^ pol
    return pol if ossr else None


# -- encoder timers (RM0090 18.3.12) -------------------------------------------------

_ENC_OFFSETS = {0x00: "CR1", 0x04: "CR2", 0x08: "SMCR", 0x0C: "DIER", 0x10: "SR",
                0x14: "EGR", 0x18: "CCMR1", 0x1C: "CCMR2", 0x20: "CCER", 0x24: "CNT",
                0x28: "PSC", 0x2C: "ARR", 0x3C: "CCR3"}
# DIER: UIE, CC3IE; CCMR2: CC3S, IC3F (IC3PSC = 00 only); CCER: CC1E/P CC1NP, CC2E/P,
# CC3E CC3P CC3NP (18.4.4, 18.4.8, 18.4.9)
_ENC_BITS = {"CR1": 0x0397, "CR2": 0, "SMCR": 0x0007, "DIER": 0x0009, "CCMR1": 0xF3F3,
             "CCMR2": 0x00F3, "CCER": 0x0B33, "PSC": 0, "CNT": 0xFFFFFFFF,
             "ARR": 0xFFFFFFFF, "CCR3": 0}
_SR_UIF, _SR_CC3IF, _SR_CC3OF = 1 << 0, 1 << 3, 1 << 11
_ENC_BASE = {"TIM2": (0x40000000, 0, 32), "TIM3": (0x40000400, 1, 16),
             "TIM4": (0x40000800, 2, 16)}

#: The input filter's (f_SAMPLING divider of f_DTS, N) for ICxF (18.4.7): an edge
#: closer than N sampling periods to the previous one is lost.
IC_FILTER = ((1, 1), (1, 2), (1, 4), (1, 8), (2, 6), (2, 8), (4, 6), (4, 8), (8, 6),
             (8, 8), (16, 5), (16, 6), (16, 8), (32, 5), (32, 6), (32, 8))


def quadrature_count(n: int, sms: int) -> int:
    """Edges counted by the encoder interface after the quadrature index n (18.3.12,
    the counting-direction table): SMS = 011 counts every edge of TI1 and TI2 (n); 001
    the edges of TI1 only (A toggles between n = 0/1 and 2/3: floor((n + 1) / 2)); 010
    those of TI2 (floor(n / 2)). Index n: A = TI1 leads B = TI2 for increasing n.

    Examples
    --------
    >>> [quadrature_count(n, 1) for n in range(-2, 5)], quadrature_count(7, 3)
    ([-1, 0, 0, 1, 1, 2, 2], 7)
    """
    return n if sms == 3 else (n + 1) // 2 if sms == 1 else n // 2


class EncoderTimer(Peripheral):
    """TIM2 (32-bit), TIM3 or TIM4 (16-bit) in encoder interface mode (RM0090 18.3.12).

    ``encoder(cycle) -> n``: the encoder's quadrature index at a core cycle (the
    plant's angle through :func:`tpgen.model.sensors.encoder_count`); ``pins``: the
    (port, number, AF) of TI1 and TI2, whose edges count only while both pins are in
    that AF (none: always). CNT counts the
    edges selected by SMCR.SMS (001/010/011), up when TI1 leads TI2; CC1P or CC2P (an
    inverted input, 18.4.9) swaps the direction. The counter wraps at ARR (a preload
    register with ARPE); an over/underflow is an update (none with UDIS): UIF, the
    interrupt with UIE, the ARR shadow loaded; UG clears CNT and updates (UIF not with
    URS). ICxF is checked: edges closer than the filter's length are a fault (counts
    would be lost, 18.3.5).

    The index: ``index`` = (period, offset) makes the encoder's Z output high while the
    quadrature index n satisfies ``n mod period == offset``: one pulse a revolution
    (period = ``encoder_cpr`` counts), a quarter of a line wide, gated by A and B as a
    real encoder's Z is; ``pins`` may give its pin third (TI3, none: always routed).
    Channel 3 in input capture (18.3.5; CCMR2 CC3S = 01: IC3 on TI3, 18.4.8) with CC3E
    latches CNT into CCR3 at the edge CCER's CC3P/CC3NP selects (00 rising, 01
    falling, 11 both; 10 reserved, 18.4.9), sets CC3IF (and its interrupt with CC3IE),
    and sets CC3OF when CC3IF was still set (18.4.5). Reading CCR3 clears CC3IF; CC3OF
    and CC3IF are rc_w0. The count latched at an edge is the count after the A/B edge
    that makes it (the edge entering the index state, or leaving it). IC3F joins the
    filter check (the pulse is as long as the gap between two A/B edges); IC3PSC must
    be 00 (every edge).
    """

    size = 0x400

    def __init__(self, name: str, encoder: Callable[[int], int] | None = None,
                 pins: tuple[tuple[str, int, int], ...] = (),
                 index: tuple[int, int] | None = None) -> None:
        super().__init__()
        self.pins = tuple(pins)       # (port, n, AF) of TI1, TI2 (and TI3): through the GPIO
        if index is not None and not (index[0] >= 1 and 0 <= index[1] < index[0]):
            raise VBoardError(name, f"index {index!r}: (period >= 1, 0 <= offset < period)")
        self.index = index
        if name not in _ENC_BASE:
            raise VBoardError(name, "not an encoder timer of the board (TIM2, TIM3, TIM4)")
        self.name = name
        self.base, bit, self.bits = _ENC_BASE[name]
        self.rcc_enable = ("APB1ENR", bit)
        self.encoder = encoder or (lambda t: 0)
        self.reset()

    def reset(self) -> None:
        self.r = {n: 0 for n in _ENC_OFFSETS.values()}
        self.top = (1 << self.bits) - 1
        self.r["ARR"] = self.top
        self._cnt, self._dir, self._n, self._ntime = 0, 0, None, 0
        self._win: tuple[int, int] | None = None    # (t_a, t_b] of the last edge
        self._arr = self.top                        # the ARR shadow (ARPE, 18.3.1)
        self.captures: list[int] = []               # CCR3 values latched (a test's view)

    def _counting(self) -> bool:
        return bool(self.r["CR1"] & 1) and _field(self.r["SMCR"], 0, 3) in (1, 2, 3)

    def advance(self, now: int) -> None:
        if not self._counting():
            self._n = None
            return
        n = int(self.encoder(now))
        if self.pins and not self._routed(self.pins[:2]):   # no edges reach TI1/TI2
            self._n, self._ntime = n, now
            return
        if self._n is None:
            self._n, self._ntime = n, now
            return
        sms = _field(self.r["SMCR"], 0, 3)
        d = quadrature_count(n, sms) - quadrature_count(self._n, sms)
        sign = -1 if _field(self.r["CCER"], 1, 1) ^ _field(self.r["CCER"], 5, 1) else 1
        d *= sign
        if n != self._n:
            self._index_edges(self._n, n, sms, sign, self._arr + 1)
        if d:
            self._check_filter(abs(n - self._n), self._ntime, now)
            self._dir = int(d < 0)
            m = self._arr + 1
            raw = self._cnt + d
            self._cnt = raw % m
            if (raw < 0 or raw >= m) and not self.r["CR1"] & 2:    # an update (UDIS = 0)
                self._uev()
        self._n, self._ntime = n, now

    def _uev(self, from_ug: bool = False) -> None:
        """The update event (18.3.1/18.3.2): the ARR shadow from its preload, UIF (not
        for UG with URS = 1) and its interrupt with UIE."""
        self._arr = self.r["ARR"]
        if not (from_ug and self.r["CR1"] & 4):
            self.r["SR"] |= 1
            if self.r["DIER"] & 1:
                self.bus.irq(ENCODER_IRQ[self.name])

    def _index_edges(self, n0: int, n1: int, sms: int, sign: int, m: int) -> None:
        """The captures of channel 3 as the quadrature index moves from n0 to n1 (one
        way: the edges between two samples), in path order (see the class docstring):
        CNT after each edge of Z that CC3P/CC3NP selects, into CCR3 (18.3.5)."""
        ccer, cc3s = self.r["CCER"], _field(self.r["CCMR2"], 0, 2)
        if self.index is None or not ccer & 0x100 or cc3s != 1:
            return
        if len(self.pins) > 2 and not self._routed(self.pins[2:3]):
            return                                 # Z does not reach TI3
        period, offset = self.index
        pol = (ccer >> 9 & 1) | (ccer >> 10 & 2)   # CC3NP:CC3P
        step = 1 if n1 > n0 else -1
        edges = []                                 # (the state after the edge)
        first = n0 + step                          # states entered: n0 + step .. n1
        for s in range(first, n1 + step, step):
            if pol in (0, 3) and s % period == offset:
                edges.append(s)                    # rising: entering the index state
            if pol in (1, 3) and (s - step) % period == offset:
                edges.append(s)                    # falling: leaving it
        for s in edges:
            moved = quadrature_count(s, sms) - quadrature_count(n0, sms)
            cnt = (self._cnt + sign * moved) % m
            if self.r["SR"] & _SR_CC3IF:
                self.r["SR"] |= _SR_CC3OF          # a capture before CCR3 was read
            self.r["CCR3"] = cnt
            self.r["SR"] |= _SR_CC3IF
            self.captures.append(cnt)
            if self.r["DIER"] & 0x8:
                self.bus.irq(ENCODER_IRQ[self.name])

    def _routed(self, pins: tuple[tuple[str, int, int], ...]) -> bool:
        """Whether the encoder's pins are in their timer's AF (RM0090 8.3.2)."""
        for port, n, af in pins:
            pin = self.bus.pin(port, n)
            if pin.mode != "af" or pin.af != af:
                return False
        return True

    def _check_filter(self, edges: int, t_a: int, t_b: int) -> None:
        """Refuse edges certainly closer than the input filter accepts (18.3.5, 18.4.7
        ICxF: N samples at f_SAMPLING): ``edges`` edges in (t_a, t_b] (the encoder is
        sampled only when the timer is advanced) are closer than (t_b - t_a) /
        (edges - 1) somewhere; one edge is closer than t_b - t_p to the last one,
        which came after t_p."""
        last, self._win = self._win, (t_a, t_b)
        if edges >= 2:
            gap = (t_b - t_a) / (edges - 1)
        elif last is not None:
            gap = t_b - last[0]
        else:
            return
        worst = 0
        chans = [("CCMR1", 0), ("CCMR1", 1)]
        if self.index is not None and self.r["CCER"] & 0x100:
            chans.append(("CCMR2", 0))             # the index's IC3F (18.4.8)
        for reg, ch in chans:
            f = _field(self.r[reg], 4 + 8 * ch, 4)
            div, n = IC_FILTER[f]
            # ICxF 0001-0011 sample at f_CK_INT, the others at f_DTS / div (18.4.7)
            ckd = (1, 2, 4, 4)[_field(self.r["CR1"], 8, 2)] if f > 3 else 1
            ratio = self.bus.clock_hz("HCLK") / self.bus.clock_hz("TIM_APB1")
            worst = max(worst, (n * div * ckd if f else 0) * ratio)
        if worst and gap < worst:
            self.bus.fault(f"{self.name}: encoder edges {gap:.1f} cycles apart, closer "
                           f"than the IC filter's {worst:.0f} (18.4.7 ICxF): counts are "
                           "lost")

    def read(self, offset: int, size: int) -> int:
        name = _ENC_OFFSETS.get(offset & ~3)
        if name is None:
            raise VBoardError(f"{self.name}+0x{offset:03X}", "register not modelled")
        v = {"CNT": self._cnt, "EGR": 0,
             "CR1": (self.r["CR1"] & ~0x10) | (self._dir << 4)}.get(name, self.r.get(name))
        if name == "CCR3" and _field(self.r["CCMR2"], 0, 2):
            self.r["SR"] &= ~_SR_CC3IF             # reading the capture clears CC3IF
        return (v >> (8 * (offset & 3))) & ((1 << (8 * size)) - 1)

    def write(self, offset: int, size: int, value: int) -> None:
        name = _ENC_OFFSETS.get(offset & ~3)
        if name is None:
            raise VBoardError(f"{self.name}+0x{offset:03X}", "register not modelled")
        _, v = merge_write(self._cnt if name == "CNT" else self.r[name], offset, size,
                           value)
        if name == "SR":
            self.r["SR"] &= v | ~(_SR_UIF | _SR_CC3IF | _SR_CC3OF)   # rc_w0
            return
        if name == "EGR":
            self.unmodelled("EGR", v, 1)
            if v & 1:                              # UG: CNT cleared (DIR = 0), update
                self._cnt = 0
                if not self.r["CR1"] & 2:
                    self._uev(from_ug=True)
            return
        mask = _ENC_BITS[name] & self.top if name in ("CNT", "ARR") else _ENC_BITS[name]
        self.unmodelled(name, v, mask, self.top if name == "ARR" else 0)
        if name == "CCMR1" and v & 0x0303 and v & 0x0303 != 0x0101:
            raise VBoardError(f"{self.name}.CCMR1", "CC1S/CC2S other than 01 (TI1 on IC1,"
                              " TI2 on IC2, the encoder inputs, 18.3.12): not modelled")
        if name == "CCMR2" and v & 0x3 > 1:
            raise VBoardError(f"{self.name}.CCMR2", "CC3S other than 00 or 01 (IC3 on TI3, "
                              "the index's capture, 18.4.8): not modelled")
        if name == "CCER" and (v >> 9 & 1, v >> 11 & 1) == (0, 1):
            raise VBoardError(f"{self.name}.CCER", "CC3P = 0 with CC3NP = 1 is reserved in "
                              "input mode (18.4.9)")
        if name == "CNT":
            self._cnt = v
        else:
            self.r[name] = v
        if name == "ARR" and not self.r["CR1"] & 0x80:    # ARPE = 0: at once
            self._arr = v
        self._n = None
        self.advance(self.bus.now if self.bus is not None else 0)
