/*
 * hal_drive.c - the STM32F4 drive: TIM1 PWM into an H bridge, an encoder timer,
 * ADC1's injected current conversion, the watchdog and the trips.
 *
 * Every register value comes from the generated tpgen_drive.h (the drive plan,
 * tpgen/target/drive.py); this file only sequences them.  RM0090 sections:
 * TIM1 17, the encoder timer 17.3.16/18.3.12, ADC 13, IWDG 19, RCC 6.
 *
 * Timing: TIM1 counts up and down (centre-aligned mode 1) with RCR = 1, so its
 * update event -- TRGO -- comes once per PWM period, at the underflow, and
 * starts ADC1's injected conversion of the current.  The ADC interrupt (JEOC,
 * the highest priority) latches the code and the encoder count together; every
 * DRV_DECIMATION-th conversion it pends PendSV (the lowest priority), whose
 * handler is the control tick: main.c's control_tick() (hal_read_sensors, the
 * command of the previous tick written, <name>_observe, <name>_step).  The new
 * compare values are preloaded and take effect at the next update.
 *
 * Safety:
 *  - the outputs: MOE is set only after the current's zero is calibrated with
 *    the outputs off; OSSI/OSSR with the idle levels OISx of the gate polarity,
 *    so MOE = 0 forces every gate off (RM0090 17.3.11, table 93);
 *  - hal_safe_state() clears MOE (one store, no interrupt needed); a break on
 *    BKIN clears it in hardware and interrupts (FW_EXIT_BREAK);
 *  - the ADC's analog watchdog on the injected channel trips at the zero +-
 *    DRV_TRIP_CODES: a software break (EGR.BG clears MOE in hardware), then
 *    the fault record (FW_EXIT_OVERCURRENT);
 *  - a tick that has not finished when the next one is due: FW_EXIT_OVERRUN;
 *  - the IWDG is kicked at the end of each tick only: a loop that stops
 *    ticking resets the part (its pins back to inputs: the gates off);
 *  - latched: after a fault record or a watchdog reset the next boot reports
 *    it and stays off (FW_EXIT_LATCHED); the reset after that starts again;
 *  - the clock security system on the HSE: its NMI is a fault (fault.c).
 *
 * Bench mode (DRV_BENCH 1, bench.h): the encoder count handed to the loop is
 * the count minus the tick's reference (bench_reference(), a slew-limited
 * step towards the set-point received over the serial link), and every
 * DRV_TELEMETRY_EVERY-th tick leaves its words for a telemetry frame.
 *
 * Encoder index (DRV_ENC_INDEX 1): channel 3 of the encoder timer captures
 * the count at the index's rising edge into CCR3 in hardware (RM0090 18.3.5,
 * CCMR2 CC3S = 01, CCER CC3E), exact at any speed; the tick's latch reads it
 * when CC3IF is set (the read clears CC3IF, 18.4.5) into drv_index_count, the
 * count at the last index edge, and counts the edges read in drv_index_seen.
 */
#include <stdint.h>
#include "ctrl.h"
#include "board_if.h"
#include "cortex_m.h"
#include "fault.h"
#include "fw.h"
#include "hal.h"
#include "pil_frame.h"
#include "pil_protocol.h"
#include "tpgen_drive.h"
#include "drive_regs.h"
#include "bench.h"

#if CTRL_NY == 0
#error "drive_needs_an_observer: the drive measures theta and i only (emit with [sensors])"
#endif

/* ---- registers: drive_regs.h ------------------------------------------- */
#define DRV_POLLS       100000u    /* bounded waits: ~1 ms at 168 MHz */
#define DRV_N_VECTORS   (16u + (uint32_t)BOARD_N_EXT_IRQ)

typedef void (*drv_vector_t)(void);

/* The ADC's and the break's handlers are static: only the RAM vector table
 * (vectors_setup()) names them; PendSV_Handler replaces startup.c's weak one. */
static void ADC_IRQHandler(void);
static void TIM1_BRK_TIM9_IRQHandler(void);
void PendSV_Handler(void);
static void trip(uint32_t reason) __attribute__((noreturn));

static volatile int32_t drv_count;    /* the encoder count latched with the code   */
static volatile int32_t drv_code;     /* the ADC code latched, zero at mid-scale   */
static volatile uint32_t drv_busy;    /* 1 from a tick's trigger to its end        */
static uint32_t drv_phase;            /* conversions since the last tick           */
static int32_t drv_zero;              /* the code at zero current (calibrated)     */
#if DRV_BENCH
/* the last estimate and command, for the bench's telemetry (PendSV) */
static volatile int32_t drv_last_xhat[CTRL_NX];
static volatile int32_t drv_last_u;
static volatile int32_t drv_raw_count; /* the encoder count latched, before the reference */
#endif
#if DRV_ENC_32BIT == 0
static uint32_t enc_last;             /* a 16-bit counter extended to 32 bits      */
static int32_t enc_total;
#endif
#if DRV_ENC_INDEX
/* the count at the last index edge and the edges read (`used`: a debugger's) */
static volatile int32_t drv_index_count __attribute__((used));
static volatile uint32_t drv_index_seen __attribute__((used));
#endif

/* A fault found in software (a trip): interrupts off, then the fault record
 * with no stacked frame (fault.h: safe state first, then fw_exit(reason)). */
static void trip(uint32_t reason)
{
    irq_disable();
    fault_entry((const uint32_t *)0, reason);
}

/* The encoder's signed 32-bit count since start. */
static int32_t encoder_count(void)
{
#if DRV_ENC_32BIT
    return (int32_t)ENC->CNT;
#else
    const uint32_t now = ENC->CNT & 0xFFFFu;
    const uint32_t d = (now - enc_last) & 0xFFFFu;   /* modulo 2^16 */
    enc_last = now;
    enc_total += (d >= 0x8000u) ? ((int32_t)d - 65536) : (int32_t)d;
    return enc_total;
#endif
}

#if DRV_ENC_INDEX
/* After encoder_count(): the count captured at the last index edge, if CC3IF
 * says there is a new one.  A 16-bit counter's capture is extended like its
 * count: the 32-bit count latched minus (CNT - CCR3) mod 2^16 as a signed
 * difference (an edge captured after CNT was read is one count ahead). */
static void index_latch(void)
{
    const uint32_t cc3if = 0x0008u;              /* SR bit 3: a capture (RM0090 18.4.5) */
    const uint32_t cc3of = 0x0800u;              /* SR bit 11: a capture over one unread */
    const uint32_t sr = ENC->SR;
    if ((sr & cc3if) != 0u) {
        const uint32_t ccr3 = ENC->CCR3;         /* the read clears CC3IF */
#if DRV_ENC_32BIT
        drv_index_count = (int32_t)ccr3;
#else
        const uint32_t d = (enc_last - ccr3) & 0xFFFFu;
        drv_index_count = enc_total - ((d >= 0x8000u) ? ((int32_t)d - 65536) : (int32_t)d);
#endif
        drv_index_seen = drv_index_seen + 1u;
        if ((sr & cc3of) != 0u) {
            ENC->SR = ~cc3of;                    /* rc_w0: only CC3OF cleared */
        }
    }
}
#endif

#if DRV_BENCH
/* a - b, saturated to int32 (the loop's count relative to the reference). */
static int32_t count_minus(int32_t a, int32_t b)
{
    const int64_t d = (int64_t)a - (int64_t)b;
    return (d > INT32_MAX) ? INT32_MAX : ((d < INT32_MIN) ? INT32_MIN : (int32_t)d);
}
#endif

/* round(u * M / 2^S), |.| <= DRV_DUTY_MAX: |u * M| < 2^62, so the sum with the
 * bias 2^62 lies in (0, 2^63) and the shift is of an unsigned value. */
static int32_t duty(int32_t u)
{
    const int64_t p = (int64_t)u * DRV_DUTY_M;
    const uint64_t b = (uint64_t)p + ((uint64_t)1u << (DRV_DUTY_SHIFT - 1u)) +
                       ((uint64_t)1u << 62u);
    const uint64_t s = b >> DRV_DUTY_SHIFT;
    const uint64_t bias = (uint64_t)1u << (62u - DRV_DUTY_SHIFT);
    const int64_t q = (int64_t)s - (int64_t)bias;
    int32_t c = (int32_t)DRV_DUTY_MAX;
    if (q < -(int64_t)DRV_DUTY_MAX) {
        c = -(int32_t)DRV_DUTY_MAX;
    } else if (q <= (int64_t)DRV_DUTY_MAX) {
        c = (int32_t)q;
    } else {
        c = (int32_t)DRV_DUTY_MAX;
    }
    return c;
}

/* ---- interrupts --------------------------------------------------------- */
static void ADC_IRQHandler(void)
{
    const uint32_t sr = ADC1->SR;
    if ((sr & ADC_SR_AWD) != 0u) {
        TIM1->EGR = TIM_EGR_BG;                 /* MOE off in hardware, now */
        trip((uint32_t)FW_EXIT_OVERCURRENT);
    }
    if ((sr & ADC_SR_JEOC) != 0u) {
        const uint32_t raw = ADC1->JDR1 & 0xFFFFu;
        const int32_t code = (int32_t)raw;
        const int32_t count = encoder_count();
        /* rc_w0: a 0 clears JEOC and JSTRT, a 1 leaves the other flags */
        ADC1->SR = ADC_SR_AWD | ADC_SR_EOC | ADC_SR_STRT | ADC_SR_OVR;
        drv_phase++;
        if (drv_phase >= DRV_DECIMATION) {
            drv_phase = 0u;
            if (drv_busy != 0u) {
                trip((uint32_t)FW_EXIT_OVERRUN);
            }
            drv_code = (code - drv_zero) + (int32_t)DRV_ADC_MID;
#if DRV_ENC_INDEX
            index_latch();
#endif
#if DRV_BENCH
            drv_raw_count = count;
            drv_count = count_minus(count, bench_reference());
#else
            drv_count = count;
#endif
            drv_busy = 1u;
            SCB_ICSR = ICSR_PENDSVSET;
        }
    }
}

static void TIM1_BRK_TIM9_IRQHandler(void)
{
    trip((uint32_t)FW_EXIT_BREAK);              /* MOE is already off */
}

/* The control tick, below every interrupt; the watchdog kicked at its end. */
void PendSV_Handler(void)
{
    static volatile uint32_t drv_tick_max_cycles; /* the worst tick, DWT cycles (debugger) */
    const uint32_t c0 = DWT_CYCCNT;
    uint32_t c1;
    uint32_t dt;
    control_tick();
#if DRV_BENCH
    {
        int32_t xhat[CTRL_NX];
        uint32_t j;
        for (j = 0u; j < (uint32_t)CTRL_NX; j++) {
            xhat[j] = drv_last_xhat[j];
        }
#if DRV_ENC_INDEX
        bench_capture(fw_tick_count, drv_raw_count, drv_code - (int32_t)DRV_ADC_MID,
                      drv_last_u, xhat, drv_index_count, drv_index_seen);
#else
        bench_capture(fw_tick_count, drv_raw_count, drv_code - (int32_t)DRV_ADC_MID,
                      drv_last_u, xhat, 0, 0u);
#endif
    }
#endif
    c1 = DWT_CYCCNT;
    dt = c1 - c0;
    if (dt > drv_tick_max_cycles) {
        drv_tick_max_cycles = dt;
    }
    drv_busy = 0u;
    IWDG->KR = 0xAAAAu;
}

/* ---- bring-up ----------------------------------------------------------- */
static void clocks_on(void)
{
    DRV_RCC_AHB1ENR |= DRV_GPIO_ENABLE;
    cpu_dsb();                                  /* ES0182 2.1.13 */
    DRV_RCC_APB2ENR |= (1u << 0) | (1u << 8);   /* TIM1EN, ADC1EN */
    cpu_dsb();
    DRV_RCC_APB1ENR |= (uint32_t)1u << DRV_ENC_RCC_BIT;
    cpu_dsb();
}

/* TIM1 with the outputs off (MOE = 0): configured before its pins are AF. */
static void pwm_setup(void)
{
    TIM1->CR1 = 0u;
    TIM1->PSC = 0u;
    TIM1->ARR = DRV_TIM1_ARR;
    TIM1->RCR = 1u;
    TIM1->CCMR1 = TIM_CCMR1_PWM1;
    TIM1->CCR1 = (DRV_SIGN_MAGNITUDE != 0) ? 0u : DRV_TIM1_HALF;
    TIM1->CCR2 = (DRV_SIGN_MAGNITUDE != 0) ? 0u : DRV_TIM1_HALF;
    TIM1->CR2 = DRV_TIM1_CR2;
    TIM1->BDTR = DRV_TIM1_BDTR;
    TIM1->CCER = DRV_TIM1_CCER;
    TIM1->EGR = TIM_EGR_UG;                     /* load ARR, RCR and the compares */
    TIM1->SR = 0u;
    TIM1->DIER = TIM_DIER_BIE;
    TIM1->CR1 = TIM_CR1_CMS_1 | TIM_CR1_ARPE;
}

static void pins_setup(void)
{
    static const uint8_t rows[DRV_N_PINS][5] = DRV_PINS_INIT;
    const uint32_t mask2 = 3u;                  /* a 2-bit field of MODER, ... */
    const uint32_t mask4 = 0xFu;                /* a 4-bit field of AFRL/AFRH  */
    uint32_t k;
    for (k = 0u; k < DRV_N_PINS; k++) {
        drv_gpio_t *const g = DRV_GPIO(rows[k][0]);
        const uint32_t pin = rows[k][1];
        const uint32_t two = 2u * pin;
        const uint32_t four = 4u * (pin & 7u);
        if (pin < 8u) {
            g->AFRL = (g->AFRL & ~(mask4 << four)) | ((uint32_t)rows[k][3] << four);
        } else {
            g->AFRH = (g->AFRH & ~(mask4 << four)) | ((uint32_t)rows[k][3] << four);
        }
        g->PUPDR = (g->PUPDR & ~(mask2 << two)) | ((uint32_t)rows[k][4] << two);
        g->OSPEEDR = (g->OSPEEDR & ~(mask2 << two)) | ((uint32_t)2u << two);
        g->MODER = (g->MODER & ~(mask2 << two)) | ((uint32_t)rows[k][2] << two);
    }
}

static void encoder_setup(void)
{
    ENC->CR1 = 0u;
    ENC->SMCR = TIM_SMCR_ENC3;
    ENC->CCMR1 = TIM_CCMR1_ENC;
    ENC->CCMR2 = DRV_ENC_CCMR2;                 /* the index: IC3 on TI3 (or off) */
    ENC->CCER = DRV_ENC_CCER;
    ENC->ARR = (DRV_ENC_32BIT != 0) ? 0xFFFFFFFFu : 0xFFFFu;
    ENC->CNT = 0u;
    ENC->CR1 = TIM_CR1_CEN;
#if DRV_ENC_32BIT == 0
    enc_last = 0u;
    enc_total = 0;
#endif
#if DRV_ENC_INDEX
    drv_index_count = 0;
    drv_index_seen = 0u;
    ENC->SR = 0u;                               /* no capture before the start */
#endif
}

/* One software-started injected conversion: its code, or -1 if it never ends. */
static int32_t adc_convert_once(void)
{
    uint32_t n = 0u;
    int32_t code = -1;
    ADC1->CR2 |= ADC_CR2_JSWSTART;
    while ((code < 0) && (n < DRV_POLLS)) {
        if ((ADC1->SR & ADC_SR_JEOC) != 0u) {
            const uint32_t raw = ADC1->JDR1 & 0xFFFFu;
            code = (int32_t)raw;
            ADC1->SR = ADC_SR_AWD | ADC_SR_EOC | ADC_SR_STRT | ADC_SR_OVR;
        }
        n++;
    }
    return code;
}

/* The ADC on, and the current's zero measured with the outputs off: the mean of
 * DRV_CAL_SAMPLES conversions, rounded.  0: an ADC that does not convert. */
static uint32_t adc_setup(void)
{
    volatile uint32_t settle;
    uint32_t k;
    uint32_t sum = 0u;
    uint32_t ok = 1u;
    int32_t lo;
    int32_t hi;
    ADC_CCR = (uint32_t)DRV_ADC_ADCPRE << 16u;
    ADC1->CR1 = (uint32_t)DRV_ADC_RES << 24u;   /* RES: the resolution */
    if (DRV_ADC_SMPR_OFFSET == 0x0Cu) {
        ADC1->SMPR1 = DRV_ADC_SMPR;
    } else {
        ADC1->SMPR2 = DRV_ADC_SMPR;
    }
    ADC1->JSQR = (uint32_t)DRV_ADC_CHANNEL << 15u; /* JL = 0: JSQ4 is converted */
    ADC1->CR2 = ADC_CR2_ADON;
    for (settle = 0u; settle < 1000u; settle++) {
    }                                           /* t_STAB (3 us) */
    for (k = 0u; k < DRV_CAL_SAMPLES; k++) {
        const int32_t c = adc_convert_once();
        if (c < 0) {
            ok = 0u;
        } else {
            sum += (uint32_t)c;
        }
    }
    /* the mean of the codes, at most 0xFFFF: exact in int32_t (README.md, 10.8) */
    drv_zero = (int32_t)((sum + (DRV_CAL_SAMPLES / 2u)) >> DRV_CAL_SHIFT);
    lo = drv_zero - DRV_TRIP_CODES;
    hi = drv_zero + DRV_TRIP_CODES;
    ADC1->LTR = (lo < 0) ? 0u : (uint32_t)lo;
    ADC1->HTR = (hi > 4095) ? 4095u : (uint32_t)hi;
    /* the watchdog on the injected channel, and the interrupts, to RES */
    ADC1->CR1 |= ADC_CR1_JAWDEN | ADC_CR1_AWDSGL | ADC_CR1_AWDIE | ADC_CR1_JEOCIE |
                 DRV_ADC_CHANNEL;
    ADC1->CR2 = ADC_CR2_ADON | ADC_CR2_JEXT_TRGO;
    return ok;
}

/* The IWDG started: once started nothing but a reset stops it (RM0090 19.3). */
static void watchdog_setup(void)
{
    uint32_t n = 0u;
    IWDG->KR = 0xCCCCu;
    IWDG->KR = 0x5555u;
    IWDG->PR = DRV_IWDG_PR;
    IWDG->RLR = DRV_IWDG_RLR;
    while (((IWDG->SR & 3u) != 0u) && (n < DRV_POLLS)) {
        n++;
    }
    IWDG->KR = 0xAAAAu;
}

/* The vector table in RAM: the flash table's, with the ADC's and the break's
 * handlers (the flash table names only the UART's).  VTOR needs the table
 * aligned to its size rounded up to a power of two (ARMv7-M ARM B3.2.5). */
static void vectors_setup(void)
{
    static drv_vector_t drv_vectors[128] __attribute__((aligned(512)));
    const drv_vector_t *const flash = (const drv_vector_t *)(uintptr_t)SCB_VTOR;
    uint32_t k;
    for (k = 0u; k < DRV_N_VECTORS; k++) {
        drv_vectors[k] = flash[k];
    }
    drv_vectors[16u + ADC_IRQn] = ADC_IRQHandler;
    drv_vectors[16u + TIM1_BRK_IRQn] = TIM1_BRK_TIM9_IRQHandler;
    cpu_dsb();
    SCB_VTOR = (uint32_t)(uintptr_t)&drv_vectors[0];
    cpu_dsb();
}

/* ---- HAL interface ------------------------------------------------------ */
void hal_init(void)
{
    const uint32_t watchdog_reset = DRV_RCC_CSR & RCC_CSR_IWDGRSTF;
    pil_uart_init();                            /* and a FAULT frame of the last run's record */
    /* the next reset starts afresh: RMVF, LSION kept; the flags are read-only */
    DRV_RCC_CSR = (DRV_RCC_CSR & RCC_CSR_LSION) | RCC_CSR_RMVF;
    if ((fw_last_fault.magic == FW_FAULT_MAGIC) || (watchdog_reset != 0u)) {
        /* latched: a trip or a fault (the record), or a loop that stopped ticking
         * (the watchdog), is not followed by a restart of the bridge on its own;
         * its pins stay inputs until a reset that finds no record */
        fw_exit(FW_EXIT_LATCHED);
    }
    if (board_clock_status() != BOARD_CLOCK_NOMINAL) {
        /* every timer value is the plan's at BOARD_SYSCLK_HZ: on the fallback
         * clock the PWM, the dead time and the tick would all be wrong, so the
         * bridge is never enabled (its pins stay inputs) */
        fw_exit(FW_EXIT_FALLBACK_CLOCK);
    }
    clocks_on();
    pwm_setup();
    pins_setup();
    encoder_setup();
    if (adc_setup() == 0u) {
        trip((uint32_t)FW_EXIT_OVERCURRENT);    /* no current reading: no drive */
    }
    vectors_setup();
    SCB_SHPR3 = (SCB_SHPR3 & 0xFF00FFFFu) | 0x00FF0000u;   /* PendSV: the lowest */
    nvic_enable_irq(ADC_IRQn, 0u);
    nvic_enable_irq(TIM1_BRK_IRQn, 0u);
    if (board_clock_status() == BOARD_CLOCK_NOMINAL) {
        DRV_RCC_CR |= RCC_CR_CSSON;             /* an HSE that fails: NMI */
    }
    watchdog_setup();
    drv_phase = 0u;
    drv_busy = 0u;
#if DRV_BENCH
    bench_init();                               /* the UART's interrupt on */
#endif
    TIM1->EGR = TIM_EGR_UG;
    TIM1->CR1 |= TIM_CR1_CEN;
    TIM1->BDTR |= TIM_BDTR_MOE;                 /* the outputs live: u = 0 */
    irq_enable();
}

hal_clock_t hal_clock_source(void) { return HAL_CLOCK_DRIVE; }

hal_event_t hal_wait_sample(void) { return HAL_EV_STOP; }

void hal_read_sensors(int32_t *y, uint32_t ny)
{
    static const uint8_t state[CTRL_NY] = CTRL_Y_STATE_INIT;
    uint32_t j;
    for (j = 0u; (j < ny) && (j < (uint32_t)CTRL_NY); j++) {
        y[j] = (state[j] == 0u) ? drv_count : drv_code;
    }
}

void hal_write_estimate(const int32_t *xhat, uint32_t nx)
{
#if DRV_BENCH == 0
    /* the last estimate, for a debugger (`used`: nothing here reads it) */
    static volatile int32_t drv_last_xhat[CTRL_NX] __attribute__((used));
#endif
    uint32_t j;
    for (j = 0u; (j < nx) && (j < (uint32_t)CTRL_NX); j++) {
        drv_last_xhat[j] = xhat[j];
    }
}

void hal_write_command(int32_t u)
{
#if DRV_BENCH == 0
    /* the last command, for a debugger (`used`: nothing here reads it) */
    static volatile int32_t drv_last_u __attribute__((used));
#endif
    int32_t v = u;
    if (v > CTRL_U_MAX_Q) {
        v = CTRL_U_MAX_Q;
    }
    if (v < CTRL_U_MIN_Q) {
        v = CTRL_U_MIN_Q;
    }
    drv_last_u = v;
#if DRV_SIGN_MAGNITUDE
    {
        const int32_t c = duty((v < 0) ? -v : v);
        drv_gpio_t *const g = DRV_GPIO(DRV_DIR_GPIO);
        g->BSRR = (v < 0) ? ((uint32_t)1u << DRV_DIR_PIN) : ((uint32_t)1u << (DRV_DIR_PIN + 16u));
        TIM1->CCR1 = (uint32_t)c;
    }
#else
    {
        /* the dead time's loss added back (tpgen/target/drive.py): DRV_DT_COMP
         * ticks in the direction of the current in the dead intervals -- the
         * sign of the current latched with this tick beyond +-DRV_DT_BAND codes,
         * inside that band (the ripple crosses zero, the diodes clamp it there)
         * the sign of the command -- then the duty limit */
        const int32_t i = drv_code - (int32_t)DRV_ADC_MID;
        int32_t c = duty(v);
        int32_t ccr1;
        int32_t ccr2;
        if (i >= (int32_t)DRV_DT_BAND) {
            c += (int32_t)DRV_DT_COMP;
        } else if (i <= -(int32_t)DRV_DT_BAND) {
            c -= (int32_t)DRV_DT_COMP;
        } else if (c > 0) {
            c += (int32_t)DRV_DT_COMP;
        } else if (c < 0) {
            c -= (int32_t)DRV_DT_COMP;
        } else {
            /* no current beyond the band and no command: no correction */
        }
        if (c > (int32_t)DRV_DUTY_MAX) {
            c = (int32_t)DRV_DUTY_MAX;
        } else if (c < -(int32_t)DRV_DUTY_MAX) {
            c = -(int32_t)DRV_DUTY_MAX;
        } else {
            /* inside the limit */
        }
        ccr1 = (int32_t)DRV_TIM1_HALF + c;
        ccr2 = (int32_t)DRV_TIM1_HALF - c;
        TIM1->CCR1 = (uint32_t)ccr1;
        TIM1->CCR2 = (uint32_t)ccr2;
    }
#endif
}

/* MOE off: every gate to its idle (off) level at once (OSSI = 1). */
void hal_safe_state(void)
{
    TIM1->BDTR &= ~TIM_BDTR_MOE;
}

int hal_exit_status(void) { return FW_EXIT_OK; }

void hal_idle(void)
{
#if DRV_BENCH
    bench_poll();                               /* set-points in, telemetry out */
#endif
}
