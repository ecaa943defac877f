"""The fault path of the Cortex-M4 images (firmware/fault.c, startup.c fw_exit()).

Each image's HardFault handler is entered in unicorn the way the core enters it (an
8-word frame on the main stack, lr = EXC_RETURN 0xFFFFFFF9) and run until it parks in
WFI, with every peripheral write recorded:

* it must leave the PWM pins alone: the old fw_exit() re-initialised the PIL UART after
  the safe state, which puts PA9/PA10 (TIM1_CH2/CH3, AF1: the usual PWM pins) into
  USART1's AF7 with TX idling high;
* it keeps a fault record in .noinit (reason, the stacked PC/LR/xPSR, CFSR/HFSR,
  check word) that the next boot's fault_boot_check() moves to fw_last_fault once;
* a frame outside RAM (a stack overflow) is not read;
* an image whose HAL brought the UART up still reports the EXIT frame on it.
"""

from __future__ import annotations

import struct

import pytest

from tpgen.target.codec import PIL_S_EXIT, FrameDecoder
from tpgen.target.firmware import build_firmware, elf_symbols

unicorn = pytest.importorskip("unicorn")
from unicorn import arm_const  # noqa: E402

GPIO_BASE, GPIO_END = 0x40020000, 0x40022400        # GPIOA .. GPIOI
USART1_SR, USART1_DR = 0x40011000, 0x40011004
WFI = 0xBF30
FRAME_PC, FRAME_LR, FRAME_PSR = 0x08000ABC, 0x08000DEF, 0x01000000


class _Core:
    """The image in unicorn: flash, RAM, and the peripheral / system space as plain
    memory whose writes are recorded (USART1 SR reads TXE so the EXIT frame goes out)."""

    def __init__(self, img):
        self.sym = elf_symbols(img.elf)
        uc = unicorn.Uc(unicorn.UC_ARCH_ARM, unicorn.UC_MODE_THUMB | unicorn.UC_MODE_MCLASS)
        uc.ctl_set_cpu_model(arm_const.UC_CPU_ARM_CORTEX_M4)
        uc.mem_map(0x08000000, 1 << 20)
        uc.mem_map(0x20000000, 128 << 10)
        uc.mem_map(0x40000000, 0x80000)
        uc.mem_map(0xE0000000, 0x100000)
        uc.mem_write(0x08000000, img.bin.read_bytes())
        uc.mem_write(USART1_SR, struct.pack("<I", 0xC0))     # TXE | TC
        self.writes: list[tuple[int, int]] = []
        self.tx = bytearray()
        uc.hook_add(unicorn.UC_HOOK_MEM_WRITE, self._on_write, begin=0x40000000,
                    end=0x4007FFFF)
        uc.hook_add(unicorn.UC_HOOK_CODE, self._on_code)
        self.uc = uc

    def _on_write(self, uc, access, address, size, value, user):
        self.writes.append((address, value))
        if address == USART1_DR:
            self.tx.append(value & 0xFF)

    def _on_code(self, uc, address, size, user):
        if int.from_bytes(uc.mem_read(address, 2), "little") == WFI:
            uc.emu_stop()

    def word(self, address: int) -> int:
        return struct.unpack("<I", self.uc.mem_read(address, 4))[0]

    def hard_fault(self, sp: int) -> None:
        """Enter HardFault with the frame at ``sp`` (not written when outside RAM)."""
        if 0x20000000 <= sp < 0x20020000:
            frame = [0, 1, 2, 3, 12, FRAME_LR, FRAME_PC, FRAME_PSR]
            self.uc.mem_write(sp, struct.pack("<8I", *frame))
        self.uc.reg_write(arm_const.UC_ARM_REG_SP, sp)
        self.uc.reg_write(arm_const.UC_ARM_REG_LR, 0xFFFFFFF9)
        self.uc.emu_start(self.sym["HardFault_Handler"] | 1, 0, count=200000)

    def call(self, name: str) -> int:
        """Call a function of the image, returning r0 (at a `b .` stub)."""
        stub = 0x2001FF00
        self.uc.mem_write(stub, b"\xfe\xe7")
        self.uc.reg_write(arm_const.UC_ARM_REG_SP, self.sym["_estack"])
        self.uc.reg_write(arm_const.UC_ARM_REG_LR, stub | 1)
        self.uc.emu_start(self.sym[name] | 1, stub, count=100000)
        return self.uc.reg_read(arm_const.UC_ARM_REG_R0)

    def record(self) -> list[int]:
        """The .noinit fault record's 11 words (fault.h)."""
        a = self.sym["fault_noinit"]
        return [self.word(a + 4 * i) for i in range(11)]


@pytest.fixture(scope="module")
def images(dsp_dir, tmp_path_factory):
    root = tmp_path_factory.mktemp("fault")
    return {hal: build_firmware(dsp_dir, root / hal, board="stm32f4", hal=hal)
            for hal in ("skeleton", "pil")}


@pytest.mark.parametrize("hal", ["skeleton", "pil"])
def test_the_fault_path_leaves_the_gpio_alone(images, hal):
    core = _Core(images[hal])
    core.hard_fault(core.sym["_estack"] - 32)
    gpio = [(hex(a), hex(v)) for a, v in core.writes if GPIO_BASE <= a < GPIO_END]
    assert gpio == [], f"the fault path wrote GPIO registers: {gpio}"
    assert core.tx == b"", "no UART was up, so nothing may be sent"


def test_the_fault_record_holds_the_frame_and_survives_to_the_next_boot(images):
    core = _Core(images["skeleton"])
    core.uc.mem_write(0xE000ED2C, struct.pack("<I", 1 << 30))    # HFSR.FORCED
    core.hard_fault(core.sym["_estack"] - 32)
    rec = core.record()
    magic, reason, cfsr, hfsr, mmfar, bfar, pc, lr, psr, ticks, check = rec
    assert magic == 0x46415554 and reason == 3
    assert (pc, lr, psr) == (FRAME_PC, FRAME_LR, FRAME_PSR)
    assert hfsr == 1 << 30
    assert check == (~sum(rec[:10])) & 0xFFFFFFFF
    assert core.call("fault_boot_check") == 1
    last = core.sym["fw_last_fault"]
    assert [core.word(last + 4 * i) for i in range(11)] == rec
    assert core.call("fault_boot_check") == 0, "a record is reported once"
    # a corrupted record (power-on RAM) is no record
    core.uc.mem_write(core.sym["fault_noinit"], struct.pack("<10I", *rec[:10]))
    core.uc.mem_write(core.sym["fault_noinit"] + 40, struct.pack("<I", rec[10] ^ 1))
    assert core.call("fault_boot_check") == 0


def test_a_frame_below_the_stack_is_not_read(images):
    core = _Core(images["skeleton"])
    core.uc.mem_map(0x1FFF0000, 0x10000)          # so only the firmware's check stops it
    core.uc.mem_write(0x1FFFFFE0, struct.pack("<8I", *range(8)))
    core.hard_fault(0x1FFFFFE0)
    rec = core.record()
    assert rec[0] == 0x46415554 and (rec[6], rec[7], rec[8]) == (0, 0, 0)


def test_a_hal_that_brought_the_uart_up_still_reports_the_exit(images):
    core = _Core(images["pil"])
    core.uc.mem_write(core.sym["uart_up"], struct.pack("<I", 1))
    core.hard_fault(core.sym["_estack"] - 32)
    dec = FrameDecoder()
    dec.feed(bytes(core.tx))
    kind, _, payload = dec.next_frame()                          # one whole EXIT frame
    assert kind == PIL_S_EXIT and struct.unpack("<I", payload[:4])[0] == 3
    assert dec.next_frame() is None and dec.noise_bytes == 0
    assert not [a for a, _ in core.writes if GPIO_BASE <= a < GPIO_END]


def test_the_stack_is_at_the_bottom_of_ram(images):
    sym = elf_symbols(images["pil"].elf)
    assert sym["_sstack"] == 0x20000000
    assert sym["_estack"] <= sym.get("_sdata", sym["_sbss"])


def test_a_pil_image_reports_the_last_fault_before_its_hello(images):
    """A record left in .noinit by the last run (a BusFault after 300 ticks): the next
    boot's PIL image sends it as a FAULT frame as its UART comes up, and the host's
    session keeps it (``tpgen hil`` prints it); a record with a wrong check is none."""
    from tpgen.target.codec import describe_fault_record
    from tpgen.target.pil_loop import _link_report
    from tpgen.target.vboard.board import vboard_pil_session
    words = [0x46415554, 6, 0x8200, 0x40000000, 0, 0x30000000, 0x08000F1C, 0x08000DEF,
             0x01000000, 300]
    for check, expect in ((~sum(words) & 0xFFFFFFFF, True), (0x12345678, False)):
        session, vb = vboard_pil_session(images["pil"], startup_timeout=30.0)
        a = elf_symbols(images["pil"].elf)["fault_noinit"]
        vb.uc.mem_write(a, struct.pack("<11I", *words, check))
        with session:
            rec = session.boot_fault
            link = _link_report(session, 1e-4)
        if not expect:
            assert rec is None and link["target_boot_fault"] is None
            continue
        assert rec["reason"] == 6 and rec["bfar"] == 0x30000000 and rec["ticks"] == 300
        assert link["target_boot_fault"] == rec
        assert describe_fault_record(rec) == ("BusFault after 300 "
                                              "ticks at pc 0x08000F1C (CFSR 0x00008200, "
                                              "BFAR 0x30000000)")
