"""The virtual board's core (issue 24 item 3, tpgen.target.vboard): small bare-metal
programs (tests/fixtures/vboard/*.c, built with arm-none-eabi-gcc and their own
startup) run on :class:`VirtualBoard` and check what the ARMv7-M ARM and RM0090 say:
exception stacking, preemption and return, WFI sleeping to the next event, faults and
their status registers, lockup, the IWDG reset, the USART, the RCC (the project's
STM32F4 board.c comes up at 168 MHz, or on the 16 MHz HSI without an HSE; the CSS
NMI), and a bit that is not modelled refused by name."""

from __future__ import annotations

from pathlib import Path

import pytest

from tpgen.cbuild import run_tool
from tpgen.target.vboard import VBoardError, VirtualBoard

FIX = Path(__file__).parent / "fixtures" / "vboard"
CFLAGS = ("-mcpu=cortex-m4", "-mthumb", "-mfloat-abi=soft", "-O2", "-Wall", "-Wextra",
          "-Werror", "-ffreestanding", "-nostdlib")


@pytest.fixture(scope="session")
def vb_build(tmp_path_factory):
    """build(program, *defines) -> (bin path, {symbol: (address, size)})."""
    out = tmp_path_factory.mktemp("vboard")
    done: dict = {}

    def build(prog: str, *defs: str):
        key = (prog, defs)
        if key not in done:
            stem = out / "_".join([prog, *(d.replace("-D", "").replace("=", "") for d in defs)])
            run_tool(["arm-none-eabi-gcc", *CFLAGS, "-T", str(FIX / "vb.ld"), f"-I{FIX}", *defs,
                      str(FIX / "vb_startup.c"), str(FIX / f"{prog}.c"), "-o", f"{stem}.elf",
                      "-lgcc"], errors="build")
            run_tool(["arm-none-eabi-objcopy", "-O", "binary", f"{stem}.elf", f"{stem}.bin"],
                     errors="objcopy")
            syms = {}
            for line in run_tool(["arm-none-eabi-nm", "-S", f"{stem}.elf"]).stdout.splitlines():
                f = line.split()
                if len(f) == 4:
                    syms[f[3]] = (int(f[0], 16), int(f[1], 16))
                elif len(f) == 3 and len(f[0]) == 8:
                    syms[f[2]] = (int(f[0], 16), 0)
            done[key] = (Path(f"{stem}.bin"), syms)
        return done[key]
    return build


def _word(vb, syms, name, i=0):
    return vb.read_word(syms[name][0] + 4 * i)


def test_exception_entry_return_priorities_and_wfi(vb_build):
    binf, s = vb_build("core_irq")
    vb = VirtualBoard(binf, "stm32f4")
    r = vb.run(20.0)
    assert r.stop is None and r.log == []
    # entry/return keep r0-r3, r12, lr, pc and the flags: the checksum computed under a
    # SysTick every 97 cycles equals the one computed with interrupts off
    assert _word(vb, s, "ticks") > 300
    assert _word(vb, s, "sum_on") == _word(vb, s, "sum_off")
    # the period in DWT_CYCCNT cycles is RVR + 1 (B3.3; CYCCNT = core cycles, C1.8.6)
    assert _word(vb, s, "tick_cyc", 1) - _word(vb, s, "tick_cyc", 0) == 97
    # IRQ 3 (0x20) preempts IRQ 5 (0x80) at once, both active then (IABR); PendSV (0xF0)
    # waits until IRQ 5 returns
    assert bytes(vb.uc.mem_read(s["order"][0], 4)) == b"ABCD"
    assert _word(vb, s, "nested_iabr") == (1 << 3) | (1 << 5)
    assert _word(vb, s, "pendsv_ipsr") == 14 and _word(vb, s, "thread_ipsr") == 0
    assert _word(vb, s, "vb_unexpected") == 0
    # WFI: SysTick at HCLK / 8 with RVR 2^24 - 1 wakes the core every 8 x 2^24 cycles,
    # 8.39 s at 16 MHz: twice in 20 s; the idle time is skipped, not executed
    assert _word(vb, s, "wakes") == 2
    assert r.cycles == 20 * 16_000_000
    assert vb.cpu.executed < 100_000
    assert r.handler_cycles[15] > 0 and set(r.handler_cycles) == {14, 15, 16 + 3, 16 + 5}


@pytest.mark.parametrize("case, exc, cfsr, hfsr, bfar", [
    (1, 5, (1 << 9) | (1 << 15), 0, 0x30000000),                 # BusFault PRECISERR|BFARVALID
    (2, 3, (1 << 9) | (1 << 15), 1 << 30, 0x30000000),           # escalated: FORCED
    (3, 3, 1 << 16, 1 << 30, 0),                                 # UNDEFINSTR, FORCED
])
def test_faults_set_the_status_registers(vb_build, case, exc, cfsr, hfsr, bfar):
    binf, s = vb_build("core_fault", f"-DCASE={case}")
    vb = VirtualBoard(binf, "stm32f4")
    r = vb.run(0.01)
    assert r.stop is None
    assert _word(vb, s, "f_count") == 1
    assert _word(vb, s, "f_exc") == exc                          # ICSR.VECTACTIVE
    assert _word(vb, s, "f_cfsr") == cfsr and _word(vb, s, "f_hfsr") == hfsr
    assert _word(vb, s, "f_bfar") == bfar
    pc = _word(vb, s, "f_pc")                                    # the stacked PC ...
    where = "SysTick_Handler" if case < 3 else "main"
    lo, size = s[where]
    assert lo & ~1 <= pc < (lo & ~1) + size                      # ... is the faulting one
    insn = int.from_bytes(vb.uc.mem_read(pc, 2), "little")
    if case == 3:
        assert insn == 0xDE07                                    # udf #7
        assert _word(vb, s, "f_after") == 0x600D                 # stepped over, returned
    else:
        assert insn >> 11 == 0b01101                             # ldr rt, [rn, #imm]


def test_a_fault_in_the_hardfault_handler_locks_up(vb_build):
    binf, _ = vb_build("core_fault", "-DCASE=4")
    r = VirtualBoard(binf, "stm32f4").run(0.01)
    assert r.stop is not None and r.stop.startswith("lockup: BusFault PRECISERR")
    assert "address 0x30000000 at priority -1" in r.stop
    assert r.seconds < 0.001                                     # it stopped there


def test_iwdg_not_kicked_resets_with_iwdgrstf_and_keeps_ram(vb_build):
    binf, s = vb_build("sys_iwdg")
    vb = VirtualBoard(binf, "stm32f4")
    r = vb.run(0.05)
    assert r.stop is None and r.resets == ["IWDGRST"]
    (t_reset, what), = [e for e in r.log if "reset" in e[1]]
    assert what == "system reset (IWDGRST)"
    assert 0.0100 <= t_reset < 0.0101                            # (79 + 1) x 4 / 32 kHz
    assert _word(vb, s, "boots") == 2                            # .noinit kept
    assert _word(vb, s, "csr_at_boot", 0) == 0x0E000000          # PORRSTF|PINRSTF|BORRSTF
    assert _word(vb, s, "csr_at_boot", 1) == (1 << 29) | (1 << 26)   # IWDGRSTF|PINRSTF
    assert _word(vb, s, "kicks") >= 39                           # then kicked: no reset
    # at a slower LSI the same program resets later
    r2 = VirtualBoard(binf, "stm32f4", lsi_hz=20e3).run(0.05)
    (t2, _), = [e for e in r2.log if "reset" in e[1]]
    assert 0.0160 <= t2 < 0.0161


def test_usart_sends_and_receives_with_rxne_interrupts(vb_build):
    binf, s = vb_build("sys_usart")
    vb = VirtualBoard(binf, "stm32f4", host_baud=115200)
    r = vb.run(0.001)
    assert r.uart["USART1"] == b"hello"
    vb.host_send(b"abc")
    r = vb.run(0.002)
    assert r.uart["USART1"] == b"hellobcd" and _word(vb, s, "rx_irqs") == 3
    # 10 bit times per byte: 5 bytes at 16 MHz / 139 take 434 us; after 0.4 ms only 4
    early = VirtualBoard(binf, "stm32f4").run(0.0004)
    assert early.uart["USART1"] == b"hell"
    # a host at 9600 Bd against the USART's 115 108 Bd: every byte garbled
    bad = VirtualBoard(binf, "stm32f4", host_baud=9600)
    assert bad.run(0.002).uart["USART1"] not in (b"hello", b"")
    assert bad.usarts["USART1"].framing_errors == 5


def test_css_nmi_on_hse_failure(vb_build):
    binf, s = vb_build("sys_css")
    vb = VirtualBoard(binf, "stm32f4", hse_fail_at=0.01)
    r = vb.run(0.005)
    assert _word(vb, s, "up") == 1 and r.sysclk_hz == 168e6 and _word(vb, s, "nmis") == 0
    r = vb.run(0.01)
    assert r.stop is None and _word(vb, s, "nmis") == 1
    assert _word(vb, s, "nmi_cir") & (1 << 7)                    # CSSF
    assert _word(vb, s, "nmi_cfgr") & 0xF == 0                   # SW, SWS: HSI
    assert _word(vb, s, "nmi_cr") & ((1 << 16) | (1 << 24)) == 0   # HSE and PLL off
    assert _word(vb, s, "cir_after") & (1 << 7) == 0             # CSSC cleared it
    assert r.sysclk_hz == 16e6


def test_unmodelled_bits_and_blocks_are_refused(vb_build):
    binf, _ = vb_build("sys_usart")
    vb = VirtualBoard(binf, "stm32f4")
    with pytest.raises(VBoardError, match=r"RCC\.CFGR: bit 21 written as 1"):
        vb.bus.write(0x40023808, 4, 1 << 21)                     # MCO1: not modelled
    with pytest.raises(VBoardError, match="0x40026000: no peripheral model"):
        vb.bus.read(0x40026000, 4)                               # DMA1
    vb.bus.write(0x40023808, 4, 0)                               # the reset value is fine
    # a peripheral whose clock is off reads 0 and ignores writes (RM0090 6.3.10-6.3.14)
    assert vb.bus.read(0x40011008, 4) == 0
    vb.bus.write(0x40011008, 4, 0x1234)
    vb.bus.write(0x40023844, 4, 1 << 4)                          # USART1EN
    assert vb.bus.read(0x40011008, 4) == 0


@pytest.fixture(scope="module")
def st_image(dsp_dir, tmp_path_factory):
    """The project's STM32F4 PIL image (firmware/boards/stm32f4, board.c's clock code),
    built as `tpgen firmware --board stm32f4` builds it."""
    from tpgen.target.firmware import build_firmware
    img = build_firmware(dsp_dir, tmp_path_factory.mktemp("vb-st") / "fw", board="stm32f4")
    syms = {}
    for line in run_tool(["arm-none-eabi-nm", str(img.elf)]).stdout.splitlines():
        f = line.split()
        if len(f) == 3:
            syms[f[2]] = (int(f[0], 16), 0)
    return img, syms


@pytest.mark.parametrize("hse, sysclk, status, brr", [
    (8e6, 168e6, 0, 91),           # NOMINAL: PLL 168 MHz, APB2 84 MHz / 921600 Bd
    (None, 16e6, 1, 17),           # NO_HSE: the HSI fallback, 16 MHz / 921600 Bd
])
def test_board_c_brings_up_the_clock(st_image, hse, sysclk, status, brr):
    img, syms = st_image
    vb = VirtualBoard(img.bin, "stm32f4", hse_hz=hse)
    r = vb.run(0.2)
    assert r.stop is None and r.log == [] and r.resets == []
    assert r.sysclk_hz == sysclk
    assert _word(vb, syms, "clock_status") == status
    assert vb.usarts["USART1"].brr == brr and vb.bus.clock_hz("PCLK2") == sysclk / (2 if hse else 1)
    assert vb.bus.pin("A", 9).mode == "af" and vb.bus.pin("A", 9).af == 7


def test_pil_frames_over_the_virtual_usart(st_image, dsp_module):
    """The PIL image's frames over USART1 at 921 600 Bd: a TargetSession on a
    VBoardTransport (vboard_pil_session) checks the HELLO against the image, steps the
    controller and gets the bit-exact model's u, and ends with BYE."""
    from tpgen.target.vboard.board import vboard_pil_session
    img, _ = st_image
    s, vb = vboard_pil_session(img)
    step = dsp_module.stepper()
    xs = [[0, 0, 0], [1000, -2000, 300], [-50000, 12345, -7], [2**20, -2**19, 2**18]]
    with s:
        assert s.info.name == img.name
        got = [s.step(x) for x in xs]
    assert got == [step(x) for x in xs]
    assert s.bye is not None
    assert vb.usarts["USART1"].framing_errors == 0
    assert vb.ex.enabled[16 + 37]                    # USART1's RXNE interrupt took them


def test_sysresetreq_resets_with_sftrstf_and_svc_is_taken(vb_build):
    binf, s = vb_build("core_reset")
    vb = VirtualBoard(binf, "stm32f4")
    r = vb.run(0.001)
    assert r.stop is None and r.resets == ["SFTRST"]          # once: boot 2 does not
    assert _word(vb, s, "boots") == 2 and _word(vb, s, "svcs") == 1
    assert _word(vb, s, "csr_at_boot", 0) == 0x0E000000       # power-on
    assert _word(vb, s, "csr_at_boot", 1) == (1 << 28) | (1 << 26)   # SFTRSTF|PINRSTF
    assert _word(vb, s, "ignored_write_survived") == 1        # AIRCR without VECTKEY ignored
    assert r.handler_cycles[11] > 0                           # SVCall


def test_the_old_clock_sequence_comes_up_and_a_missing_latency_is_refused(vb_build):
    binf, s = vb_build("sys_clock_old")
    vb = VirtualBoard(binf, "stm32f4")
    r = vb.run(0.01)
    assert r.stop is None and _word(vb, s, "up") == 1 and r.sysclk_hz == 168e6
    assert vb.bus.clock_hz("PCLK1") == 42e6 and vb.bus.clock_hz("TIM_APB2") == 168e6
    bad, _ = vb_build("sys_clock_old", "-DBAD_LATENCY")
    with pytest.raises(VBoardError, match=r"FLASH\.ACR: LATENCY 0 wait states at HCLK "
                                          r"168 MHz: 5 needed"):
        VirtualBoard(bad, "stm32f4").run(0.01)


def test_mpu_guard_region_gives_memmanage_with_mmfar(vb_build):
    binf, s = vb_build("core_mpu")
    vb = VirtualBoard(binf, "stm32f4")
    r = vb.run(0.001)
    assert r.stop is None and _word(vb, s, "done") == 1
    assert _word(vb, s, "m_count") == 1 and _word(vb, s, "m_exc") == 4      # MemManage
    assert _word(vb, s, "m_cfsr") == (1 << 1) | (1 << 7)                    # DACCVIOL|MMARVALID
    assert _word(vb, s, "m_mmfar") == s["guard"][0] + 12
    lo, size = s["poke"]
    assert lo & ~1 <= _word(vb, s, "m_pc") < (lo & ~1) + size               # the store
    assert _word(vb, s, "next_to_guard") == 1
    assert vb.ex.cfsr == 0                                                  # cleared (w1c)


def test_f446_board_comes_up_at_180_mhz_with_over_drive(dsp_dir, tmp_path):
    """nucleo-f446re's image: HSE bypass, scale 1, PLL 360 MHz / 2, over-drive (ODEN ->
    ODRDY, ODSWEN -> ODSWRDY, RM0390 5.1.4), USART2 at 45 MHz / 921 600 Bd."""
    from tpgen.target.firmware import build_firmware
    img = build_firmware(dsp_dir, tmp_path / "fw", board="nucleo-f446re")
    vb = VirtualBoard(img.bin, "nucleo-f446re")
    assert vb.f446 and vb.ex.n_irq == 97
    r = vb.run(0.2)
    assert r.stop is None and r.log == [] and r.sysclk_hz == 180e6
    pwr = vb.bus["PWR"]
    assert pwr.cr & (3 << 16) == 3 << 16 and pwr.csr & (3 << 16) == 3 << 16
    assert vb.usarts["USART2"].brr == 49 and vb.bus.clock_hz("PCLK1") == 45e6
    # on an F405 the image is refused: its PWR_CR has no VOS bit 15 (RM0090 5.4.1)
    with pytest.raises(VBoardError, match=r"PWR\.CR: bit 15 written as 1"):
        VirtualBoard(img.bin, "nucleo-f446re", f446=False).run(0.2)


def test_option_bytes_bor_level_reads_back(vb_build):
    binf, _ = vb_build("sys_usart")
    for lev in (0, 1, 2, 3):
        vb = VirtualBoard(binf, "stm32f4", bor_lev=lev)
        optcr = vb.bus.read(0x40023C14, 4)
        assert optcr >> 2 & 3 == lev and optcr & 1                  # BOR_LEV, OPTLOCK
    with pytest.raises(VBoardError, match="bor_lev"):
        VirtualBoard(binf, "stm32f4", bor_lev=4)


def test_an_interrupt_line_still_high_at_return_pends_again(vb_build):
    binf, s = vb_build("sys_usart", "-DLAZY")
    vb = VirtualBoard(binf, "stm32f4")
    vb.run(0.001)
    vb.host_send(b"ab")
    r = vb.run(0.002)
    assert r.uart["USART1"] == b"hellobc"
    assert _word(vb, s, "entries") == 6 and _word(vb, s, "rx_irqs") == 2


def test_clearing_the_pending_state_of_a_line_still_high_pends_it_again(vb_build):
    """NVIC_ICPR on an interrupt whose line is still asserted (a USART with RXNE and
    RXNEIE: a byte that came before the firmware enabled its interrupt) leaves it
    pending (B3.4.1): cleared, a level-sensitive line would lose that byte's interrupt
    and the receiver would never run. With the line low, ICPR clears it."""
    binf, s = vb_build("sys_usart", "-DLAZY")
    vb = VirtualBoard(binf, "stm32f4")
    vb.run(0.001)                                   # USART1 up, RXNEIE set
    u, n = vb.usarts["USART1"], 37
    u.sr |= 0x20                                    # RXNE, as a received byte sets it,
    u._irq()                                        # and the line it asserts
    assert vb.bus.irq_level(n)
    vb.scs.write(0x280 + 4 * (n // 32), 4, 1 << (n % 32))       # NVIC_ICPR1
    assert vb.scs.ex.pending[16 + n]
    u.sr &= ~0x20
    u._irq()
    vb.scs.write(0x280 + 4 * (n // 32), 4, 1 << (n % 32))
    assert not vb.scs.ex.pending[16 + n]


def test_hse_failure_without_css_stops_the_core(vb_build):
    binf, _ = vb_build("sys_css", "-DNO_CSS")
    r = VirtualBoard(binf, "stm32f4", hse_fail_at=0.01).run(0.02)
    assert r.stop == ("model fault: the HSE failed with the CSS off: SYSCLK stopped "
                      "(RM0090 6.2.7)")
    assert 0.0099 < r.seconds < 0.0101


def test_gpio_bsrr_and_the_lock_sequence(vb_build):
    binf, _ = vb_build("sys_usart")
    vb = VirtualBoard(binf, "stm32f4")
    bus = vb.bus
    bus.write(0x40023830, 4, 1 << 1)                            # GPIOBEN
    gpiob = 0x40020400
    bus.write(gpiob + 0x00, 4, 0x00000280 | 1 << 0)             # PB0 output
    bus.write(gpiob + 0x18, 4, (1 << 0) | (1 << 16))            # BS0 and BR0: set wins
    assert bus.read(gpiob + 0x14, 4) & 1 == 1 and bus.read(gpiob + 0x10, 4) & 1 == 1
    bus.write(gpiob + 0x1A, 2, 1)                               # BR0 as a half-word
    assert bus.read(gpiob + 0x14, 4) & 1 == 0
    assert bus.read(gpiob + 0x10, 4) >> 3 & 1 == 0              # PB3: AF (debug) at reset
    bus.drive_pin("B", 3, 1)                                    # the input buffer samples it
    assert bus.read(gpiob + 0x10, 4) >> 3 & 1 == 1 and bus.pin("B", 3).level == 1
    # LCKR (8.4.8): LCKK = 1, 0, 1 with LCK0, then a read: PB0's mode is frozen
    for v in ((1 << 16) | 1, 1, (1 << 16) | 1):
        bus.write(gpiob + 0x1C, 4, v)
    assert bus.read(gpiob + 0x1C, 4) == (1 << 16) | 1
    bus.write(gpiob + 0x00, 4, 0x00000280 | 3 << 0 | 1 << 2)    # PB0 analog, PB1 output
    assert bus.read(gpiob + 0x00, 4) == 0x00000280 | 1 << 0 | 1 << 2
    assert bus.pin("B", 0).mode == "output" and bus.pin("B", 1).mode == "output"


def test_read_modify_writes_keep_read_only_bits(vb_build):
    """A read-modify-write writes back the read-only flags it read (RCC_CSR's reset
    flags, RCC_CFGR.SWS, SYST_CSR.COUNTFLAG, ICSR.VECTPENDING): accepted, not taken
    for unmodelled bits."""
    binf, _ = vb_build("sys_css")
    vb = VirtualBoard(binf, "stm32f4")
    bus = vb.bus
    bus.write(0xE000E014, 4, 1000)                                 # SysTick, no interrupt
    bus.write(0xE000E010, 4, 5)
    vb.run(0.005)                                                  # on the PLL: SWS = 10
    assert bus.read(0xE000E010, 4) >> 16 & 1 == 1                  # COUNTFLAG (then clear)
    vb.run(0.001)
    for addr in (0x40023874, 0x40023808, 0xE000E010, 0xE000ED04):
        bus.write(addr, 4, bus.read(addr, 4))
    assert bus.read(0x40023808, 4) & 0xC == 0x8 and vb.rcc.sysclk() == 168e6
    bus.write(0x40023874, 4, bus.read(0x40023874, 4) | 1 << 24)   # RMVF
    assert bus.read(0x40023874, 4) >> 24 == 0
