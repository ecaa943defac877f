"""The virtual board's drive peripherals against RM0090, on a bus without a CPU: TIM1
(17), the encoder timers (18.3.12), ADC1's injected group (13) and the H-bridge.

Without an RCC model every bus clock is 16 MHz (``Bus.clock_hz``): one TIM1 tick per
core cycle (PSC = 0), ADCCLK = PCLK2 / 2 = 2 core cycles.
"""

import math

import pytest

from tpgen.model.sensors import SensorsConfig, adc_code
from tpgen.target.vboard.adc import ADC, current_sensor
from tpgen.target.vboard.bridge import HBridge, encoder_input
from tpgen.target.vboard.bus import Bus, VBoardError
from tpgen.target.vboard.timers import (AdvancedTimer, EncoderTimer, deadtime_ticks,
                                        quadrature_count)

T1 = 0x40010000
CR1, CR2, DIER, SR, EGR, CCMR1, CCMR2, CCER, CNT, PSC, ARR, RCR = (
    0x00, 0x04, 0x0C, 0x10, 0x14, 0x18, 0x1C, 0x20, 0x24, 0x28, 0x2C, 0x30)
CCR1, CCR2, CCR4, BDTR = 0x34, 0x38, 0x40, 0x44
A1 = 0x40012000
ASR, ACR1, ACR2, SMPR2, JOFR1, HTR, LTR, JSQR, JDR1, JDR2, ACCR = (
    0x00, 0x04, 0x08, 0x10, 0x14, 0x24, 0x28, 0x38, 0x3C, 0x40, 0x304)


class Rig:
    """A bus with an interrupt recorder and the CPU loop's event stepping."""

    def __init__(self):
        self.bus = Bus()
        self.bus.nvic = self
        self.irqs = []
        self.signals = {}

    def set_pending(self, n):
        self.irqs.append((self.bus.now, n))

    def pend_nmi(self):
        self.irqs.append((self.bus.now, "NMI"))

    def listen(self, name):
        self.signals[name] = []
        self.bus.connect(name, lambda *a: self.signals[name].append(a))

    def w(self, addr, v):
        self.bus.write(addr, 4, v)

    def r(self, addr):
        return self.bus.read(addr, 4)

    def run_to(self, c):
        while True:
            t = self.bus.next_event()
            if t is None or t > c:
                break
            self.bus.clock.cycles = t
            self.bus.advance_all(t)
        self.bus.clock.cycles = c
        self.bus.advance_all(c)

    def irq_times(self, n):
        return [t for t, k in self.irqs if k == n]


def _pwm(rig, arr=100, rcr=1, ccr=(25, 75), dtg=10, ccer=0x55, bdtr=0x8000, cr1=0xA1):
    """The drive HAL's TIM1 set-up: centre-aligned 1, ARPE, RCR, MMS = update, PWM 1
    with preload on CH1/CH2, complementary outputs, MOE; UG then CEN."""
    tim = rig.bus.add(AdvancedTimer())
    rig.w(T1 + ARR, arr)
    rig.w(T1 + RCR, rcr)
    rig.w(T1 + CR2, 0x20)
    rig.w(T1 + CCMR1, 0x6868)
    rig.w(T1 + CCR1, ccr[0])
    rig.w(T1 + CCR2, ccr[1])
    rig.w(T1 + CCER, ccer)
    rig.w(T1 + BDTR, bdtr | dtg)
    rig.w(T1 + DIER, 0x1)
    rig.w(T1 + EGR, 1)
    rig.w(T1 + SR, 0)
    rig.irqs.clear()
    rig.w(T1 + CR1, cr1)
    return tim


def _on_time(segs):
    return sum(b - a for a, b, lvl in segs if lvl)


# -- TIM1 ---------------------------------------------------------------------------

def test_centre_aligned_rcr1_gives_one_update_per_period_at_the_underflow():
    rig = Rig()
    _pwm(rig, arr=100, rcr=1)
    rig.run_to(1000)
    assert rig.irq_times(25) == [200, 400, 600, 800, 1000]     # 2 ARR per period
    rig.bus.clock.cycles = 600
    # at the update CNT is 0 counting up (the underflow, 17.3.3), mid-period it is ARR
    assert rig.r(T1 + SR) & 1


def test_rcr0_updates_at_overflow_and_underflow():
    rig = Rig()
    _pwm(rig, arr=100, rcr=0)
    rig.run_to(400)
    assert rig.irq_times(25) == [100, 200, 300, 400]


def test_counter_value_and_direction_centre_aligned():
    rig = Rig()
    _pwm(rig, arr=100)
    seen = []
    for c in (0, 30, 100, 130, 199, 200):
        rig.run_to(c)
        seen.append((rig.r(T1 + CNT), rig.r(T1 + CR1) >> 4 & 1))
    assert seen == [(0, 0), (30, 0), (100, 1), (70, 1), (1, 1), (0, 0)]


def test_edge_aligned_upcounting_with_prescaler():
    rig = Rig()
    rig.bus.add(AdvancedTimer())
    rig.w(T1 + ARR, 9)
    rig.w(T1 + PSC, 3)
    rig.w(T1 + DIER, 1)
    rig.w(T1 + EGR, 1)          # UG loads PSC (a preload register, 17.3.1)
    rig.w(T1 + SR, 0)
    rig.irqs.clear()
    rig.w(T1 + CR1, 1)
    rig.run_to(100)
    assert rig.irq_times(25) == [40, 80]                       # (ARR + 1)(PSC + 1)
    rig.bus.clock.cycles = 87
    assert rig.r(T1 + CNT) == 1


def test_pwm1_duty_and_deadtime_on_the_complementary_pair():
    rig = Rig()
    tim = _pwm(rig, arr=100, ccr=(25, 75), dtg=10)
    rig.listen("TIM1_PERIOD")
    rig.run_to(400)
    t0, t1 = rig.signals["TIM1_PERIOD"][1]
    o = tim.outputs(t0, t1)
    assert _on_time(o["CH1"]) == 2 * 25 - 10 and _on_time(o["CH1N"]) == 200 - 50 - 10
    assert _on_time(o["CH2"]) == 2 * 75 - 10
    # the dead time sits between the low side's fall and the high side's rise
    ch1n_off = [b for a, b, lvl in o["CH1N"] if lvl][0]
    ch1_on = [a for a, b, lvl in o["CH1"] if lvl and a > t0][0]
    assert ch1_on - ch1n_off == 10


def test_dtg_encoding_0xC5_is_37_times_8_tdts():
    assert deadtime_ticks(0xC5) == (32 + 5) * 8
    rig = Rig()
    tim = _pwm(rig, arr=1000, ccr=(500, 500), dtg=0xC5)
    rig.listen("TIM1_PERIOD")
    rig.run_to(4000)
    o = tim.outputs(*rig.signals["TIM1_PERIOD"][1])
    assert _on_time(o["CH1"]) == 1000 - 296 and _on_time(o["CH1N"]) == 1000 - 296
    tim.r["CR1"] |= 0x100                                  # CKD = 01: t_DTS = 2 t_CK_INT
    assert tim.deadtime_cycles() == 2 * 296


def test_ccr_preload_takes_effect_at_the_next_update_only():
    rig = Rig()
    tim = _pwm(rig, arr=100, ccr=(25, 75))
    rig.listen("TIM1_PERIOD")
    rig.run_to(250)
    rig.w(T1 + CCR1, 50)                                   # mid-period, OC1PE = 1
    rig.run_to(800)
    per = rig.signals["TIM1_PERIOD"]
    assert [_on_time(tim.outputs(a, b)["CH1"]) + 10 for a, b in per[1:3]] == [50, 100]


def test_arr_preload_with_arpe():
    rig = Rig()
    _pwm(rig, arr=100)
    rig.run_to(50)
    rig.w(T1 + ARR, 50)                                    # ARPE = 1: next update
    rig.run_to(600)
    assert rig.irq_times(25) == [200, 300, 400, 500, 600]


def test_polarity_inverts_the_pin_and_pwm2_inverts_ref():
    rig = Rig()
    tim = _pwm(rig, arr=100, ccr=(25, 75), ccer=0x57)      # CC1P
    rig.listen("TIM1_PERIOD")
    rig.run_to(400)
    o = tim.outputs(*rig.signals["TIM1_PERIOD"][1])
    assert _on_time(o["CH1"]) == 200 - (50 - 10)
    rig2 = Rig()
    tim2 = _pwm(rig2, arr=100, ccr=(25, 75), ccer=0x1)
    rig2.w(T1 + CCMR1, 0x6878)                             # OC1M = 111, PWM 2
    rig2.listen("TIM1_PERIOD")
    rig2.run_to(600)
    o2 = tim2.outputs(*rig2.signals["TIM1_PERIOD"][1])
    assert _on_time(o2["CH1"]) == 150                      # CC1E only: no dead time
    assert {lvl for _, _, lvl in o2["CH1N"]} == {None}     # OSSR = 0: not driven


def test_break_input_clears_moe_and_gives_idle_levels():
    rig = Rig()
    tim = _pwm(rig, arr=100, bdtr=0x8000 | 0x1000 | 0x0400)   # BKE, BKP = 0, OSSI
    rig.w(T1 + CR2, 0x20 | 0x0100)                         # OIS1 = 1
    rig.w(T1 + DIER, 0x81)                                 # BIE
    rig.run_to(250)
    tim.break_input(0)                                     # active low
    assert not rig.r(T1 + BDTR) & 0x8000 and rig.r(T1 + SR) & 0x80
    assert rig.irq_times(24) == [250]
    rig.w(T1 + BDTR, rig.r(T1 + BDTR) | 0x8000)            # MOE held 0 while active
    assert not rig.r(T1 + BDTR) & 0x8000
    rig.listen("TIM1_PERIOD")
    rig.run_to(600)
    o = tim.outputs(*rig.signals["TIM1_PERIOD"][1])
    assert o["CH1"] == [(400, 600, 1)] and o["CH1N"] == [(400, 600, 0)]
    tim.break_input(1)
    rig.w(T1 + BDTR, rig.r(T1 + BDTR) & ~0x400)            # OSSI = 0: not driven
    rig.run_to(800)
    o = tim.outputs(*rig.signals["TIM1_PERIOD"][-1])
    assert {lvl for _, _, lvl in o["CH1"] + o["CH2N"]} == {None}


def test_software_break_and_automatic_output_enable():
    rig = Rig()
    _pwm(rig, arr=100, bdtr=0x8000 | 0x4000)               # AOE
    rig.run_to(250)
    rig.w(T1 + EGR, 0x80)                                  # BG
    assert not rig.r(T1 + BDTR) & 0x8000 and rig.r(T1 + SR) & 0x80
    rig.run_to(400)                                        # AOE: MOE again at the UEV
    assert rig.r(T1 + BDTR) & 0x8000


def test_trgo_on_update_and_on_oc4ref():
    rig = Rig()
    _pwm(rig, arr=100)
    rig.listen("TIM1_TRGO")
    rig.run_to(600)
    assert [a[0] for a in rig.signals["TIM1_TRGO"]] == [200, 400, 600]
    rig2 = Rig()
    _pwm(rig2, arr=100)
    rig2.w(T1 + CCMR2, 0x6000)                             # OC4M = PWM 1
    rig2.w(T1 + CCR4, 90)
    rig2.w(T1 + CR2, 0x70)                                 # MMS = 111: OC4REF
    rig2.listen("TIM1_TRGO")
    rig2.run_to(600)
    # OC4REF rises counting down at CNT = CCR4 (17.4.7 PWM 1): 2 ARR - 90 into a period
    assert [a[0] for a in rig2.signals["TIM1_TRGO"]] == [110, 200 + 110, 400 + 110]


def test_urs_and_udis():
    rig = Rig()
    rig.bus.add(AdvancedTimer())
    rig.w(T1 + CR1, 0x4)                                   # URS: UG sets no UIF
    rig.w(T1 + EGR, 1)
    assert rig.r(T1 + SR) & 1 == 0
    rig.w(T1 + CR1, 0x0)
    rig.w(T1 + EGR, 1)
    assert rig.r(T1 + SR) & 1 == 1
    rig.w(T1 + SR, 0)
    rig.w(T1 + CR1, 0x2)                                   # UDIS: no update at all
    rig.w(T1 + EGR, 1)
    assert rig.r(T1 + SR) & 1 == 0


def test_lock_level_1_freezes_the_dead_time():
    rig = Rig()
    rig.bus.add(AdvancedTimer())
    rig.w(T1 + BDTR, 0x0100 | 0x20)                        # LOCK = 1, DTG = 32
    rig.w(T1 + BDTR, 0x0300 | 0x8000 | 0x05)
    assert rig.r(T1 + BDTR) == 0x0100 | 0x8000 | 0x20


def test_unmodelled_bits_raise_naming_register_and_bit():
    rig = Rig()
    rig.bus.add(AdvancedTimer())
    with pytest.raises(VBoardError, match=r"TIM1\.CR1.*bit 3"):
        rig.w(T1 + CR1, 0x8)                               # OPM
    with pytest.raises(VBoardError, match=r"TIM1\.CCMR1"):
        rig.w(T1 + CCMR1, 0x0030)                          # OC1M = 011 toggle
    with pytest.raises(VBoardError, match=r"TIM1\+0x050"):
        rig.r(T1 + 0x50)


# -- encoder timers -----------------------------------------------------------------

class _Angle:
    def __init__(self):
        self.n = 0

    def __call__(self, t):
        return self.n


def _encoder(name="TIM2", sms=3, ccer=0x11, arr=None):
    rig, ang = Rig(), _Angle()
    base = {"TIM2": 0x40000000, "TIM3": 0x40000400, "TIM4": 0x40000800}[name]
    rig.bus.add(EncoderTimer(name, ang))
    rig.w(base + 0x08, sms)
    rig.w(base + CCMR1, 0x3131)                            # CC1S = CC2S = 01, IC1F = IC2F = 3
    rig.w(base + CCER, ccer)
    if arr is not None:
        rig.w(base + ARR, arr)
    rig.w(base + 0x0C, 1)
    rig.w(base + CR1, 1)
    return rig, ang, base


def test_encoder_counts_one_revolution_x4():
    rig, ang, b = _encoder()
    for k in range(1, 2001):
        ang.n = k
        rig.run_to(100 * k)
    assert rig.r(b + CNT) == 2000 and rig.r(b + CR1) >> 4 & 1 == 0


def test_encoder_direction_polarity_and_wrap():
    rig, ang, b = _encoder("TIM2", ccer=0x13)              # CC1P: direction swapped
    ang.n = 5
    rig.run_to(10000)
    assert rig.r(b + CNT) == 0xFFFFFFFB and rig.r(b + CR1) >> 4 & 1 == 1
    assert rig.r(b + SR) & 1 and rig.irq_times(28) == [10000]
    rig, ang, b = _encoder("TIM3", arr=999)
    ang.n = -3
    rig.run_to(10000)
    assert rig.r(b + CNT) == 997


def test_encoder_x2_modes():
    assert [quadrature_count(n, 3) for n in range(5)] == [0, 1, 2, 3, 4]
    rig, ang, b = _encoder("TIM4", sms=1)
    ang.n = 2000
    rig.run_to(10 ** 6)
    assert rig.r(b + CNT) == 1000


def test_encoder_filter_loses_fast_edges():
    rig, ang, b = _encoder("TIM2")                         # IC1F = 0011: 8 samples
    ang.n = 100
    rig.run_to(500)                                        # 5 cycles per edge
    assert rig.bus.faults and "IC filter" in rig.bus.faults[0]


# -- ADC1 injected ------------------------------------------------------------------

def _adc(rig, inputs, jsqr, cr1=0x80, smp=0b011):
    adc = rig.bus.add(ADC(inputs))
    rig.w(A1 + ACCR, 0x0)                                  # ADCPRE = /2
    rig.w(A1 + SMPR2, smp * 0o1111111111)
    rig.w(A1 + JSQR, jsqr)
    rig.w(A1 + ACR1, cr1)
    rig.w(A1 + ACR2, 0x1)
    return adc


def test_jl0_converts_jsq4_not_jsq1():
    rig = Rig()
    _adc(rig, {1: lambda t: 0.5, 5: lambda t: 2.0}, jsqr=(1 << 0) | (5 << 15))
    rig.w(A1 + ACR2, 0x1 | 1 << 22)                        # JSWSTART
    assert rig.r(A1 + ASR) & 0x8                           # JSTRT
    rig.run_to(1000)
    assert rig.r(A1 + JDR1) == round(2.0 / 3.3 * 4096)
    assert rig.r(A1 + ASR) & 0x4 and rig.irq_times(18)


def test_trigger_from_tim1_trgo_and_conversion_time():
    rig = Rig()
    adc = _adc(rig, {3: lambda t: 1.0 + t * 1e-6}, jsqr=3 << 15)
    rig.w(A1 + ACR2, 0x1 | (0b01 << 20) | (0b0001 << 16))  # JEXTEN rising, TIM1_TRGO
    _pwm(rig, arr=1000)
    rig.run_to(5000)
    # 56 + 12 ADCCLK cycles of 2 core cycles after each update: UG at 0 (MMS = 010
    # sends TRGO at UG too), the underflows at 2000, 4000
    assert rig.irq_times(18) == [136, 2000 + 136, 4000 + 136]
    assert [t for t, ch, raw in adc.conversions] == [112, 2000 + 112, 4000 + 112]


def test_jofr_signed_result_and_left_alignment():
    rig = Rig()
    _adc(rig, {0: lambda t: 1.0}, jsqr=0)
    raw = round(1.0 / 3.3 * 4096)
    rig.w(A1 + JOFR1, raw + 7)
    rig.w(A1 + ACR2, 0x1 | 1 << 22)
    rig.run_to(1000)
    assert rig.r(A1 + JDR1) == (-7) & 0xFFFF
    rig.w(A1 + JOFR1, 0)
    rig.w(A1 + ACR2, 0x801 | 1 << 22)                      # ALIGN left
    rig.run_to(2000)
    assert rig.r(A1 + JDR1) == raw << 3


def test_analog_watchdog_single_channel_and_rc_w0():
    rig = Rig()
    cr1 = 0x80 | 0x40 | 0x200 | 0x400000 | 4              # JEOCIE AWDIE AWDSGL JAWDEN ch 4
    _adc(rig, {4: lambda t: 3.0, 2: lambda t: 3.0}, jsqr=(2 << 10) | (4 << 15) | (1 << 20),
         cr1=cr1 | 0x100)
    rig.w(A1 + HTR, 3000)
    rig.w(A1 + ACR2, 0x1 | 1 << 22)
    rig.run_to(1000)
    assert rig.r(A1 + ASR) & 0x1                           # channel 4 above HTR
    rig.w(A1 + ASR, ~0x4 & 0xFFFFFFFF)                     # write 0 to JEOC only
    assert rig.r(A1 + ASR) & 0x5 == 0x1
    rig.w(A1 + ASR, 0)
    rig.w(A1 + ACR1, (cr1 & ~0x1F) | 0x100 | 9)            # AWDCH = 9: not converted
    rig.w(A1 + ACR2, 0x1 | 1 << 22)
    rig.run_to(2000)
    assert rig.r(A1 + ASR) & 0x1 == 0 and rig.r(A1 + ASR) & 0x4


def test_no_conversion_without_adon_and_unmodelled_bits():
    rig = Rig()
    adc = _adc(rig, {0: lambda t: 1.0}, jsqr=0)
    rig.w(A1 + ACR2, 0)
    rig.w(A1 + ACR2, 1 << 22)
    rig.run_to(1000)
    assert adc.conversions == [] and rig.r(A1 + ASR) == 0
    with pytest.raises(VBoardError, match=r"ADC\.CR2.*bit 30"):
        rig.w(A1 + ACR2, 1 << 30)                          # SWSTART: regular group
    with pytest.raises(VBoardError, match=r"ADC\+0x100"):
        rig.r(A1 + 0x100)                                  # ADC2


def test_current_sensor_code_is_the_sensors_adc_code():
    s = SensorsConfig(current_full_scale=6.0, current_offset=0.05, current_gain_error=0.02)

    class Still:
        def __init__(self, i):
            self.i = i

        def state_at(self, t):
            return 0.0, 0.0, self.i
    for i in (-5.5, -0.3, 0.0, 0.77, 4.2):
        v = current_sensor(Still(i), s)(0)
        assert round(v / 3.3 * 4096) == adc_code(s, i)
    v = current_sensor(Still(0.0), s, afe_offset=0.033)(0)
    assert round(v / 3.3 * 4096) == adc_code(s, 0.0) + round(0.033 / 3.3 * 4096)


# -- the bridge ---------------------------------------------------------------------

class _Recorder:
    def __init__(self, i=1.0):
        self.calls = []
        self.i = i

    def __call__(self, x, u, dt):
        self.calls.append((u, dt))
        return (x[0] + 1e-3, 10.0, self.i)


def _bridge(rig, tim, i=1.0, **kw):
    step = _Recorder(i)
    br = rig.bus.add(HBridge(tim, step, vbus=24.0, x0=(0.0, 0.0, i), **kw))
    return br, step


@pytest.mark.parametrize("i", [1.0, -1.0])
def test_full_bridge_average_voltage_with_dead_time_following_the_current(i):
    rig = Rig()
    tim = _pwm(rig, arr=1000, ccr=(700, 300), dtg=20)
    br, step = _bridge(rig, tim, i=i, min_deadtime=100e-9)
    rig.run_to(8000)
    u, dt = step.calls[2]
    N, DT, vb, vd = 1000, 20, 24.0, 0.7
    # i > 0 leaves leg A through its low diode and enters leg B through its high diode
    # during the dead times (two per leg per period); i < 0 the other way round
    da, db = (-vd, vb + vd) if i > 0 else (vb + vd, -vd)
    ua = vb * (1400 - DT) + da * 2 * DT
    ub = vb * (600 - DT) + db * 2 * DT
    assert u == pytest.approx((ua - ub) / (2 * N), rel=1e-12)
    assert dt == pytest.approx(2000 / 16e6)
    assert not rig.bus.faults


class _Hold:
    """A motor held at (0, 0, i): the bridge's mean voltage of each period recorded."""

    def __init__(self, i):
        self.i, self.calls = i, []

    def __call__(self, x, u, dt):
        self.calls.append(u)
        return (x[0], 0.0, self.i)


def _mean_volts(i, c, la=0.5e-3, ra=1.5):
    """The third period's mean V_A - V_B of the walk-through motor's bridge scaled to
    16 MHz: 20 kHz (ARR 400), 500 ns of dead time (DTG 8), CCR1/2 = 200 ± c."""
    rig = Rig()
    tim = _pwm(rig, arr=400, ccr=(200 + c, 200 - c), dtg=8)
    step = _Hold(i)
    rig.bus.add(HBridge(tim, step, vbus=24.0, x0=(0.0, 0.0, i), la=la, ra=ra, ke=0.05))
    rig.run_to(8000)
    assert not rig.bus.faults
    return step.calls[2]


def test_the_dead_time_error_ramps_through_zero_current_with_the_ripple():
    """With La the current is followed through the period (HBridge._ripple): at c = 0
    the first dead interval of the period (both legs floating, -(Vbus + 2 Vd)) takes a
    small current to zero, and the diodes clamp it there, so the period loses L i / T
    (10 Ω · i), not the relay's 2 t_d Vbus / T; beyond 2 Vbus t_d / L (48 mA) the full
    relay of the sign held (la = 0). At i = 0 a pulse 2c shorter than the dead time
    drives nothing (a dead zone), and the drive's compensation c + t_d / 2 by the
    command's sign (tpgen/target/drive.py) gives the ideal 2 c / ARR · Vbus less the
    diodes' share once the current flows (4-9 %)."""
    la, ra, T = 0.5e-3, 1.5, 50e-6
    for i in (-0.02, -0.012, 0.002, 0.012, 0.024):
        decay = math.exp(-T / 4 * ra / la)           # R alone until the first dead interval
        assert _mean_volts(i, 0) == pytest.approx(-la / T * i * decay, rel=1e-3)
    relay = 2 * 8 * (24.0 + 1.4) / 800               # both legs' dead intervals, -sign(i)
    for i in (-0.1, 0.1):
        assert _mean_volts(i, 0) == pytest.approx(-math.copysign(relay, i), rel=1e-9)
    for i in (-0.012, 0.002, 0.012, 0.1):            # the sign held: a relay at any i != 0
        assert _mean_volts(i, 0, la=0.0) == pytest.approx(-math.copysign(relay, i), rel=1e-9)
    assert [_mean_volts(0.0, c) for c in (0, 2, 4, -4)] == [0.0] * 4
    for cu in (2, 4, -4):                            # compensated: 2 cu / 400 * 24 V, -9 %
        c = cu + math.copysign(4, cu)
        assert _mean_volts(0.0, int(c)) == pytest.approx(cu * 0.12, rel=0.1)


def test_dead_time_zero_is_shoot_through():
    rig = Rig()
    tim = _pwm(rig, arr=1000, ccr=(700, 300), dtg=0)
    _bridge(rig, tim)
    rig.run_to(8000)
    assert rig.bus.faults and "shoot-through" in rig.bus.faults[0]
    rig = Rig()
    tim = _pwm(rig, arr=1000, ccr=(700, 300), dtg=1)      # 62.5 ns < 100 ns
    _bridge(rig, tim)
    rig.run_to(8000)
    assert "62 ns" in rig.bus.faults[0] or "63 ns" in rig.bus.faults[0]


def test_both_polarities_swapped_turn_the_dead_time_into_overlap():
    rig = Rig()
    tim = _pwm(rig, arr=1000, ccr=(700, 300), dtg=20, ccer=0xFF)
    _bridge(rig, tim)
    rig.run_to(8000)
    assert "on at once" in rig.bus.faults[0]


def test_polarity_swapped_on_a_complementary_leg_is_shoot_through():
    # CC1P alone: OC1 is on whenever OC1 with dead time is off, over OC1N's on-time
    rig = Rig()
    tim = _pwm(rig, arr=1000, ccr=(700, 500), dtg=20, ccer=0x57)
    _bridge(rig, tim)
    rig.run_to(8000)
    assert "on at once" in rig.bus.faults[0]


def test_sign_magnitude_driver_and_its_polarity():
    for d, ccer, duty in ((1, 0x1, 0.25), (0, 0x1, 0.25), (1, 0x3, 0.75)):
        rig = Rig()
        tim = _pwm(rig, arr=1000, ccr=(250, 0), dtg=0, ccer=ccer)
        br, step = _bridge(rig, tim, kind="sign-magnitude", direction=lambda: d,
                           forward=1)
        rig.run_to(8000)
        assert step.calls[2][0] == pytest.approx((1 if d else -1) * 24.0 * duty)
        assert not rig.bus.faults


def test_motor_state_feeds_encoder_and_idle_steps():
    rig = Rig()
    tim = rig.bus.add(AdvancedTimer())                     # PWM never started
    br, step = _bridge(rig, tim, i=0.0)                    # i = 0, legs floating: no drive
    rig.run_to(int(16e6 * 3.5e-3))
    assert len(step.calls) == 3 and all(u == 0.0 for u, _ in step.calls)
    s = SensorsConfig(encoder_cpr=1000)
    enc = encoder_input(br, s)
    t = br.t_last + int(16e6 * 1e-4)
    assert enc(t) == math.floor((3e-3 + 10.0 * 1e-4) / s.theta_quantum)


def test_the_c_plant_behind_the_bridge_encoder_and_adc():
    """20 kHz centre-aligned PWM at 16 MHz (ARR 400), 80 %/20 % on the legs: the motor is
    the project's C plant stepped per period with the period's mean voltage; TIM2 counts
    its angle, ADC1 samples its current at each update (JEXTSEL TIM1_TRGO)."""
    from tpgen.model.config import load_config
    from tpgen.verify.compiled import CompiledPlant, plant_module_dir
    from tpgen.target.vboard.bridge import c_plant_step
    cfg = load_config("dc-servo")
    s = SensorsConfig(encoder_cpr=4000, current_full_scale=8.0)
    rig = Rig()
    tim = _pwm(rig, arr=400, ccr=(320, 80), dtg=8)
    br = rig.bus.add(HBridge(tim, c_plant_step(cfg), vbus=24.0, ke=cfg.servo.motor.Ke))
    rig.bus.add(EncoderTimer("TIM2", encoder_input(br, s)))
    for reg, v in ((0x08, 3), (CCMR1, 0x0101), (CCER, 0), (CR1, 1)):
        rig.w(0x40000000 + reg, v)
    adc = _adc(rig, {4: current_sensor(br, s, seed=None)}, jsqr=4 << 15, smp=0)
    rig.w(A1 + ACR2, 0x1 | (0b01 << 20) | (0b0001 << 16))
    rig.run_to(int(16e6 * 0.02))
    times, states, volts = br.trajectory()
    assert not rig.bus.faults and len(volts) == 400
    # the same C step, driven directly with the bridge's voltages, gives the same states
    p = CompiledPlant.load(plant_module_dir(cfg))
    p.params = {**p.params, "Ts": 800 / 16e6}
    adv, x = p.stepper(), tuple(states[1])
    for k in range(1, len(volts)):
        x = adv(x, volts[k])
        assert x == tuple(states[k + 1])
    # 60 % of Vbus less the dead time's loss while the current is positive
    assert volts[-1] == pytest.approx(24.0 * 0.6 - (24.0 + 1.4) * 2 * 8 / 800, rel=1e-9)
    assert states[-1][1] > 1.0                              # turning forward
    th = br.state_at(rig.bus.now)[0]
    assert rig.r(0x40000000 + CNT) == math.floor(th / s.theta_quantum) & 0xFFFFFFFF
    # the last conversion done: triggered by the update at the period's start, sampled
    # 3 ADCCLK (6 cycles) later, the current of the motor's state there
    t_s, ch, raw = adc.conversions[-1]
    assert t_s == times[-2] + 6 and raw == adc_code(s, states[-2][2])


class _Gpio:
    """GPIO's view of pins: ``modes[(port, n)] = Pin``; the rest in AF1."""

    def __init__(self):
        self.modes = {}

    def pin(self, port, n):
        from tpgen.target.vboard.bus import Pin
        return self.modes.get((port, n), Pin("af", 1, 0, 0, None))


def test_gate_pins_through_the_gpio():
    from tpgen.target.vboard.bus import Pin
    rig = Rig()
    rig.bus.gpio = _Gpio()
    tim = _pwm(rig, arr=1000, ccr=(700, 300), dtg=20)
    pins = {"CH1": ("A", 8, 1), "CH1N": ("B", 13, 1), "CH2": ("A", 9, 1),
            "CH2N": ("B", 14, 1)}
    br, step = _bridge(rig, tim, pins=pins)
    rig.run_to(6000)
    assert not rig.bus.faults
    u_af = step.calls[-1][0]
    rig.bus.gpio.modes[("B", 13)] = Pin("output", 0, 0, 0, 0)    # CH1N a GPIO output, low
    rig.run_to(10000)
    assert not rig.bus.faults and step.calls[-1][0] != u_af
    # the fault path's defect: PA9 (CH2 high side) in AF7 (USART1 TX) drives the gate
    rig.bus.gpio.modes[("A", 9)] = Pin("af", 7, 0, 0, None)
    rig.run_to(14000)
    assert "AF7" in rig.bus.faults[0]


def test_over_current_comparator_breaks_through_bkin():
    rig = Rig()
    tim = _pwm(rig, arr=1000, bdtr=0x8000 | 0x1000)              # BKE, BKP = 0
    rig.w(T1 + DIER, 0x81)
    br, step = _bridge(rig, tim, i=5.0, trip_current=4.0)
    rig.run_to(6000)
    assert not rig.r(T1 + BDTR) & 0x8000 and rig.irq_times(24) == [2000]


def test_system_reset_keeps_the_outputs_history():
    rig = Rig()
    tim = _pwm(rig, arr=1000, ccr=(700, 300), dtg=20)
    rig.run_to(5000)
    before = tim.outputs(4000, 5000)
    rig.bus.reset()                                               # a system reset
    after = tim.outputs(4000, 6000)
    for name in ("CH1", "CH1N", "CH2", "CH2N"):
        assert [s for s in after[name] if s[0] < 5000] == before[name]
        assert after[name][-1] == (5000, 6000, None)              # then CCxE = 0


def test_encoder_counts_only_with_its_pins_in_the_af():
    from tpgen.target.vboard.bus import Pin
    rig, ang = Rig(), _Angle()
    rig.bus.gpio = _Gpio()
    rig.bus.gpio.modes[("A", 1)] = Pin("input", 0, 0, 0, None)        # PA1 not in AF1
    rig.bus.add(EncoderTimer("TIM2", ang, pins=(("A", 0, 1), ("A", 1, 1))))
    for reg, v in ((0x08, 3), (CCMR1, 0x0101), (CR1, 1)):
        rig.w(0x40000000 + reg, v)
    ang.n = 10
    rig.run_to(10000)
    assert rig.r(0x40000000 + CNT) == 0
    del rig.bus.gpio.modes[("A", 1)]                                  # now AF1
    ang.n = 13
    rig.run_to(20000)
    assert rig.r(0x40000000 + CNT) == 3


def test_lazy_processing_equals_event_by_event():
    """The events between two accesses are processed when the timer is next advanced:
    the outputs and flags are those of a run stopped at every event."""
    outs = []
    for lazy in (False, True):
        rig = Rig()
        tim = _pwm(rig, arr=100, ccr=(25, 75), dtg=5)
        rig.run_to(250)
        rig.w(T1 + CCR1, 60)                               # preloaded: at the next UEV
        rig.w(T1 + ARR, 80)                                # ARPE: at the next UEV too
        end = 400 + 6 * 160 + 80          # OC1REF low there: not its level at the UEV
        if lazy:
            rig.bus.clock.cycles = end
            tim.advance(end)
        else:
            rig.run_to(end)
        outs.append((tim.outputs(0, end), rig.r(T1 + CNT), rig.r(T1 + SR)))
    assert outs[0] == outs[1]


def test_set_state_steps_to_now_first():
    rig = Rig()
    tim = _pwm(rig, arr=1000, ccr=(700, 300), dtg=20)
    br, step = _bridge(rig, tim)
    rig.run_to(5000)                                      # last step at 4000
    br.set_state((1.0, 20.0, 0.5))
    assert br.t_last == 5000 and br.state_at(5000) == (1.0, 20.0, 0.5)
    assert br.state_at(5000 + 16) == pytest.approx((1.0 + 20.0 * 1e-6, 20.0, 0.5))


def test_drive_models_sign_magnitude_reads_the_dir_pin():
    """drive_models(kind="sign-magnitude") on the stm32f4 board: PWM on CH1 (PA8), DIR on
    PB5 (a GPIO output): DIR low drives forward (+Vbus x duty), high reverse."""
    from tpgen.model.config import load_config
    from tpgen.target.boards import load_board
    from tpgen.target.vboard.bus import Pin
    from tpgen.target.vboard.drive import drive_models
    volts = []
    for dir_level in (0, 1):
        rig = Rig()
        rig.bus.gpio = _Gpio()
        rig.bus.gpio.modes[("B", 5)] = Pin("output", 0, dir_level, 0, dir_level)
        s = SensorsConfig(current_full_scale=8.0)
        m = drive_models(load_board("stm32f4"), load_config("dc-servo"), s,
                         kind="sign-magnitude", vbus=12.0)
        for p in m.peripherals:
            rig.bus.add(p)
        _pwm_on(rig, ccr1=250, ccer=0x1)
        rig.run_to(8000)
        assert not rig.bus.faults
        volts.append(m.bridge.volts[2])
    assert volts == [pytest.approx(12.0 * 0.25), pytest.approx(-12.0 * 0.25)]


def _pwm_on(rig, ccr1, ccer):
    """The HAL's TIM1 sequence on an already attached TIM1 (ARR 1000, no dead time)."""
    for reg, v in ((ARR, 1000), (RCR, 1), (CR2, 0x20), (CCMR1, 0x6868), (CCR1, ccr1),
                   (CCR2, 0), (CCER, ccer), (BDTR, 0x8000), (EGR, 1), (SR, 0),
                   (CR1, 0xA1)):
        rig.w(T1 + reg, v)


def test_encoder_arr_preload_and_udis():
    rig, ang, b = _encoder("TIM3", arr=99)
    rig.w(b + CR1, 0x81)                                   # ARPE
    rig.w(b + ARR, 49)                                     # preloaded: 99 until an update
    ang.n = 120
    rig.run_to(10 ** 5)
    assert rig.r(b + CNT) == 20 and rig.r(b + SR) & 1      # wrapped at 99, then ARR = 49
    ang.n = 150
    rig.run_to(2 * 10 ** 5)
    assert rig.r(b + CNT) == 0                             # 20 + 30 wraps at 49
    rig.w(b + SR, 0)
    rig.w(b + CR1, 0x83)                                   # UDIS: no update
    ang.n = 200
    rig.run_to(3 * 10 ** 5)
    assert rig.r(b + CNT) == 0 and rig.r(b + SR) & 1 == 0


def test_all_gates_off_the_current_freewheels_to_zero_and_stops():
    """MOE = 0 (or PWM never started): the diodes return the current to the supply until
    it is 0, then block. Holding the diode voltage over a whole 1 ms idle step would
    drive the current through zero to about -25 A."""
    from tpgen.model.config import load_config
    from tpgen.target.vboard.bridge import c_plant_step
    cfg = load_config("dc-servo")
    m = cfg.servo.motor
    rig = Rig()
    tim = rig.bus.add(AdvancedTimer())
    br = rig.bus.add(HBridge(tim, c_plant_step(cfg), vbus=24.0, ke=m.Ke, la=m.La, ra=m.Ra,
                             x0=(0.0, 0.0, 2.0)))
    rig.run_to(int(16e6 * 3e-3))
    times, states, volts = br.trajectory()
    assert volts[0] < 0 and states[1][2] == 0.0 and states[-1][2] == 0.0


# -- the encoder's index on channel 3 (RM0090 18.3.5 input capture, 18.4.5-18.4.9) ---

CCR3 = 0x3C
CC3IF, CC3OF = 1 << 3, 1 << 11


def _indexed(name="TIM2", ccer=0x111, ccmr2=0x31, period=2000, offset=700, pins=()):
    """An encoder timer with Z high at n mod period == offset, CH3 capturing it (CC3S =
    01, IC3F = 3; CCER CC1E CC2E CC3E, rising); enabled at n = 0, so CNT = n."""
    rig, ang = Rig(), _Angle()
    base = {"TIM2": 0x40000000, "TIM3": 0x40000400}[name]
    enc = rig.bus.add(EncoderTimer(name, ang, pins=pins, index=(period, offset)))
    for reg, v in ((0x08, 3), (CCMR1, 0x3131), (CCMR2, ccmr2), (CCER, ccer), (CR1, 1)):
        rig.w(base + reg, v)
    return rig, ang, base, enc


def _turn(rig, ang, counts, t0=0, dt=100):
    for k, n in enumerate(counts):
        ang.n = n
        rig.run_to(t0 + dt * (k + 1))


def test_the_index_edge_is_captured_with_the_count_at_the_edge():
    """Forward over the index (n = 700), several A/B edges a sample: its rising edge,
    the edge into n = 700, latches CNT = 700 into CCR3 and sets CC3IF while CNT goes
    on; reading CCR3 clears CC3IF. Back over it, the rising edge is the one into 700
    from 701: the count 700 again; nothing on the way out."""
    rig, ang, b, enc = _indexed()
    _turn(rig, ang, range(690, 720, 3))
    assert rig.r(b + CNT) == 717
    assert rig.r(b + SR) & CC3IF and not rig.r(b + SR) & CC3OF
    assert rig.r(b + CCR3) == 700
    assert not rig.r(b + SR) & CC3IF                       # cleared by the read
    assert rig.r(b + CCR3) == 700                          # the capture stays
    rig, ang, b, enc = _indexed()
    _turn(rig, ang, [695, 700, 710, 705, 701, 699, 690])
    assert enc.captures == [700, 700] and rig.r(b + CNT) == 690


def test_the_capture_follows_the_polarity_and_not_without_cc3e():
    rig, ang, b, enc = _indexed(ccer=0x311)                # CC3P: the falling edge
    _turn(rig, ang, [695, 705, 690])
    assert enc.captures == [701, 699]                      # leaving n = 700
    rig, ang, b, enc = _indexed(ccer=0xB11)                # CC3P + CC3NP: both edges
    _turn(rig, ang, [699, 700, 701])
    assert enc.captures == [700, 701] and rig.r(b + SR) & CC3OF
    for ccer, ccmr2 in ((0x011, 0x31), (0x111, 0x00)):     # CC3E off, or CH3 not an input
        rig, ang, b, enc = _indexed(ccer=ccer, ccmr2=ccmr2)
        _turn(rig, ang, [695, 705])
        assert rig.r(b + SR) & CC3IF == 0 and rig.r(b + CCR3) == 0 and enc.captures == []
    rig, ang, b, enc = _indexed(ccer=0x113)                # CC1P: counting down
    _turn(rig, ang, [695, 705])
    assert enc.captures == [-700 % 2 ** 32]
    with pytest.raises(VBoardError, match=r"TIM2.CCER.*reserved"):
        _indexed(ccer=0x911)                               # CC3NP alone
    with pytest.raises(VBoardError, match=r"TIM2.CCMR2: bit 2"):
        _indexed(ccmr2=0x35)                               # IC3PSC = 01: not modelled


def test_a_second_index_edge_before_the_read_is_an_overcapture():
    """Two revolutions without reading CCR3: CC3OF, CCR3 the last edge's count; CC3OF
    stays until written 0 (rc_w0): a 1 written leaves the flags."""
    rig, ang, b, enc = _indexed(period=100, offset=10)
    _turn(rig, ang, [5, 20, 105, 115])
    sr = rig.r(b + SR)
    assert sr & CC3IF and sr & CC3OF and enc.captures == [10, 110]
    assert rig.r(b + CCR3) == 110
    rig.w(b + SR, 0xFFFFFFFF)
    assert rig.r(b + SR) & CC3OF
    rig.w(b + SR, ~CC3OF & 0xFFFFFFFF)
    assert rig.r(b + SR) & CC3OF == 0
    _turn(rig, ang, [205, 215], t0=1000)                   # CC3IF clear: no overcapture
    assert rig.r(b + SR) & CC3OF == 0 and rig.r(b + CCR3) == 210


def test_a_16_bit_timer_captures_modulo_its_arr_and_only_with_the_pin_in_the_af():
    from tpgen.target.vboard.bus import Pin
    rig, ang = Rig(), _Angle()
    rig.bus.gpio = _Gpio()
    rig.bus.gpio.modes[("B", 0)] = Pin("input", 0, 0, 0, None)        # PB0 not in its AF
    pins = (("B", 4, 1), ("B", 5, 1), ("B", 0, 1))        # (_Gpio: the others in AF1)
    enc = rig.bus.add(EncoderTimer("TIM3", ang, pins=pins, index=(2000, 3)))
    for reg, v in ((0x08, 3), (CCMR1, 0x3131), (CCMR2, 0x31), (CCER, 0x111), (CR1, 1)):
        rig.w(0x40000400 + reg, v)
    _turn(rig, ang, [-10, 10])
    assert rig.r(0x40000400 + SR) & CC3IF == 0 and enc.captures == []   # Z not routed
    del rig.bus.gpio.modes[("B", 0)]
    _turn(rig, ang, [9, 5, -1990, -2010], t0=10000, dt=10 ** 6)   # at n = 3, -1997
    assert enc.captures == [3, 65536 - 1997] and rig.r(0x40000400 + CNT) == 65536 - 2010
