"""Virtual board: worst-case Cortex-M4 cycles of the drive's interrupt handlers.

The virtual board's clock counts one cycle per instruction (:mod:`.cpu`): enough to
order events, not a cycle count. :class:`TickTracer` records, over a window of virtual
time, every instruction each activation of the named handlers executed (the control
tick's PendSV, the ADC interrupt) and the data words it read, and charges each
activation with :func:`tpgen.target.cycles.step_cycles`: the Cortex-M4 TRM's largest
cycles per instruction class with zero wait states, plus every flash access stretched
by the board's flash wait states at its clock (``board.toml`` ``flash_wait_states``,
the ART accelerator taken as off: an upper bound), plus the exception's entry and
return, :data:`EXCEPTION_OVERHEAD` cycles (the TRM's 12-cycle latency each way, the
stacking to SRAM and the vector read from the RAM table, zero wait states).

Only the instructions executed while the handler is the active exception count: an
interrupt that preempts it (the ADC's, inside PendSV) is its own activation. An
activation that ran an instruction the cycle table does not time is not a tick: it is
one that stopped the firmware (a trip or a fault parks the core in ``fw_exit()``'s WFI),
counted in ``stopped`` and not charged.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..boards import Board
from ..cycles import StepCycles, UntimedInstruction
from ..target_cost import disassembly, trace_cycles
from .board import VirtualBoard

__all__ = ["TickTracer", "HandlerCycles", "EXCEPTION_OVERHEAD"]

#: Cycles charged for an exception's entry and its return (12 + 12, an upper bound of
#: the TRM's interrupt latency and return with the frame in zero-wait-state SRAM).
EXCEPTION_OVERHEAD = 24


@dataclass(frozen=True)
class HandlerCycles:
    """The worst activation of one handler over the traced window.

    ``cycles``: its bound at ``wait_states`` (``core + wait_states * flash_accesses +
    EXCEPTION_OVERHEAD``); ``instructions`` its instruction count; ``activations`` how
    many were traced, ``stopped`` of them the ones that stopped the firmware.
    """

    name: str
    activations: int
    instructions: int
    core: int
    flash_accesses: int
    wait_states: int
    cycles: int
    stopped: int = 0

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


class TickTracer:
    """Trace the activations of ``handlers`` (name -> exception number) of ``elf`` on
    ``vb`` between ``t0`` and ``t1`` s of virtual time (see the module docstring)."""

    def __init__(self, vb: VirtualBoard, elf: Path, board: Board,
                 handlers: dict[str, int], t0: float, t1: float) -> None:
        import unicorn
        self.vb, self.board, self.handlers = vb, board, dict(handlers)
        self._by_exc = {v: k for k, v in handlers.items()}
        self.listing = disassembly(elf)
        self.flash = (board.flash.origin, board.flash.origin + board.flash.size)
        self.runs: dict[str, list[list[list]]] = {k: [] for k in handlers}
        self._traces: dict[tuple[int, int], list[list]] = {}   # activation -> its trace
        self._last: list | None = None
        self._hooks: list[int] = []
        self._uc = unicorn
        vb.at(t0, self._start, "trace on")
        vb.at(t1, self._stop, "trace off")

    def _start(self) -> None:
        uc, u = self.vb.uc, self._uc
        self._hooks = [uc.hook_add(u.UC_HOOK_CODE, self._on_code, begin=self.flash[0],
                                   end=self.flash[1] - 1),
                       uc.hook_add(u.UC_HOOK_MEM_READ, self._on_read)]

    def _stop(self) -> None:
        for h in self._hooks:
            self.vb.uc.hook_del(h)
        self._hooks = []
        self._traces.clear()

    def _on_code(self, uc, address: int, size: int, _ud) -> None:
        entered = self.vb.cpu.entered          # the active handlers' (exception, entry cycle)
        act = entered[-1] if entered else None
        name = None if act is None else self._by_exc.get(act[0])
        self._last = None
        if name is None:
            return
        run = self._traces.get(act)            # the same list again after a preemption
        if run is None:
            run = self._traces[act] = []
            self.runs[name].append(run)
        self._last = [address, size, []]
        run.append(self._last)

    def _on_read(self, uc, access, address: int, size: int, value, _ud) -> None:
        if self._last is not None:
            self._last[2].append((address, size))

    def worst(self) -> dict[str, HandlerCycles | None]:
        """Per handler, its worst traced activation (None: none traced)."""
        w = self.board.flash_wait_states
        out: dict[str, HandlerCycles | None] = {}
        for name, runs in self.runs.items():
            best: tuple[int, StepCycles] | None = None
            stopped = 0
            for run in runs:
                try:
                    c = trace_cycles(run, self.listing, self.flash)
                except UntimedInstruction:        # fw_exit()'s WFI: the firmware stopped
                    stopped += 1
                    continue
                if best is None or c.at(w) > best[0]:
                    best = (c.at(w), c)
            out[name] = None if best is None else HandlerCycles(
                name=name, activations=len(runs), instructions=best[1].instructions,
                core=best[1].core, flash_accesses=best[1].flash_accesses, wait_states=w,
                cycles=best[0] + EXCEPTION_OVERHEAD, stopped=stopped)
        return out
