/*
 * stm32f4.h - the STM32F4 family's board header, shared by the boards whose
 * board.toml says family = "stm32f4" (their board.h sets the name and the
 * part, then includes this): register map, clock tree, vector table size and
 * the USART that carries the PIL frames (board_if.h lists what a board
 * provides).  Register addresses and bits: RM0090 (F405/F407) and RM0390
 * (F446), which agree on everything used here but the F446's power
 * controller (over-drive) and PLLR.
 *
 * Set by the board's board.h before it includes this:
 *   STM32_F446        1: an STM32F446 (180 MHz with over-drive, 97 external
 *                     interrupts), 0: an STM32F405/F407 (168 MHz, 82)
 *   BOARD_SYSCLK_HZ   168000000u (F405/F407) or 180000000u (F446)
 *   BOARD_FALLBACK_HZ 16000000u, the HSI
 * Build variables (make ... BOARD_DEFS="-DSTM32_HSE_HZ=25000000u"; defaults
 * in the board's board.h, as in its board.toml's [options]):
 *   STM32_HSE_HZ     the crystal or external clock [Hz], a whole number of MHz:
 *                    4-26 MHz for a crystal, 2-50 MHz with STM32_HSE_BYPASS
 *                    (the datasheets' HSE tables; 2 MHz: the PLL's M >= 2)
 *   STM32_HSE_BYPASS 1: an external clock on OSC_IN (Nucleo: the ST-LINK's
 *                    8 MHz MCO), 0: a crystal
 *   STM32_USART      1: USART1 on PA9/PA10 (qemu netduinoplus2's first
 *                    -serial), 2: USART2 on PA2/PA3 (the ST-LINK virtual COM
 *                    port of Nucleo-64 boards; a free pair on the Discovery)
 */
#ifndef TPGEN_STM32F4_H
#define TPGEN_STM32F4_H

#include <stdint.h>

#if !defined(STM32_F446) || !defined(BOARD_SYSCLK_HZ) || !defined(BOARD_FALLBACK_HZ)
#error "stm32_part: board.h must define STM32_F446, BOARD_SYSCLK_HZ, BOARD_FALLBACK_HZ first"
#endif
#ifndef STM32_HSE_HZ
#define STM32_HSE_HZ 8000000u
#endif
#ifndef STM32_HSE_BYPASS
#define STM32_HSE_BYPASS 0
#endif
#ifndef STM32_USART
#define STM32_USART 1
#endif

#if STM32_F446
/* 180 MHz: VCO 360 MHz, P = 2, with over-drive (RM0390 5.1.4, 6.3.2) */
#define STM32_SYSCLK_HZ   180000000u
#define STM32_VCO_MHZ     360u
/* F446: 97 external interrupts (RM0390's vector table: positions 0-96) */
#define BOARD_N_EXT_IRQ   97
#else
/* 168 MHz: VCO 336 MHz, P = 2 (RM0090 6.3.2) */
#define STM32_SYSCLK_HZ   168000000u
#define STM32_VCO_MHZ     336u
/* F405/F407: 82 external interrupts (RM0090's vector table: positions 0-81) */
#define BOARD_N_EXT_IRQ   82
#endif
/* The board's board.h states its clocks (tpgen reads them there): the PLL's
 * and the HSI's. */
#if (BOARD_SYSCLK_HZ != STM32_SYSCLK_HZ) || (BOARD_FALLBACK_HZ != 16000000u)
#error "stm32_board_clock: BOARD_SYSCLK_HZ 168 MHz (F405/F407) or 180 MHz (F446), fallback 16 MHz"
#endif
/* Flash wait states at BOARD_SYSCLK_HZ, 2.7-3.6 V: 5 for 150-168 MHz (RM0090
 * table 10) and for 150-180 MHz (RM0390 table 5). */
#define BOARD_FLASH_WS 5u

/* Why the clock fell back (board_clock_status(), board_if.h). */
#define BOARD_CLOCK_NO_HSE       1u /* fallback: the crystal did not start       */
#define BOARD_CLOCK_NO_PLL       2u /* fallback: the PLL did not lock            */
#define BOARD_CLOCK_NO_SWITCH    3u /* fallback: the switch to the PLL failed    */
#define BOARD_CLOCK_NO_FLASH     4u /* fallback: FLASH_ACR did not take LATENCY  */
#if STM32_F446
/* The F446's power controller (RM0390 5.1.4, 5.4): f446_power.c of the board's
 * own folder (its register macros stay there, out of the F405/F407 builds).
 * stm32f446_power_scale1(): the regulator in scale 1, while the PLL is off;
 * stm32f446_over_drive(): over-drive on, after PLLON: BOARD_CLOCK_NOMINAL, or
 * BOARD_CLOCK_NO_OVERDRIVE (5, its board.h) if it did not come up. */
void stm32f446_power_scale1(void);
uint32_t stm32f446_over_drive(void);
#endif

/* The HSE the oscillator takes (DS8626, DS10693: "HSE 4-26 MHz oscillator
 * characteristics" and "High-speed external user clock characteristics": a
 * crystal 4-26 MHz, an external clock 1-50 MHz) and the PLL needs (a whole
 * number of MHz, >= 2 MHz: HSE / M = 1 or 2 MHz with M >= 2).  Python's
 * tpgen.target.boards.check_hse() has the same rule. */
#if STM32_HSE_BYPASS
#if (STM32_HSE_HZ < 1000000u) || (STM32_HSE_HZ > 50000000u)
#error "stm32_hse_range: an external clock (STM32_HSE_BYPASS=1) must be 1-50 MHz"
#endif
#else
#if (STM32_HSE_HZ < 4000000u) || (STM32_HSE_HZ > 26000000u)
#error "stm32_hse_range: a crystal (STM32_HSE_BYPASS=0) must be 4-26 MHz"
#endif
#endif
#if ((STM32_HSE_HZ % 1000000u) != 0u) || (STM32_HSE_HZ < 2000000u)
#error "stm32_hse_whole_mhz: STM32_HSE_HZ must be a whole number of MHz, at least 2 MHz"
#endif

#define STM32_REG(a) (*(volatile uint32_t *)(a))

/* ---- RCC, flash, GPIOA -------------------------------------------------- */
#define RCC_CR       STM32_REG(0x40023800u)
#define RCC_PLLCFGR  STM32_REG(0x40023804u)
#define RCC_CFGR     STM32_REG(0x40023808u)
#define RCC_AHB1ENR  STM32_REG(0x40023830u)
#define RCC_CR_HSEON  (1u << 16)
#define RCC_CR_HSERDY (1u << 17)
#define RCC_CR_HSEBYP (1u << 18)
#define RCC_CR_PLLON  (1u << 24)
#define RCC_CR_PLLRDY (1u << 25)
#define RCC_CFGR_SW_PLL    2u
#define RCC_CFGR_SWS_MASK  (3u << 2)
#define RCC_CFGR_SWS_PLL   (2u << 2)
#define RCC_CFGR_PPRE1_DIV4 ((uint32_t)5u << 10u)
#define RCC_CFGR_PPRE2_DIV2 ((uint32_t)4u << 13u)
#define FLASH_ACR    STM32_REG(0x40023C00u)
#define FLASH_ACR_LATENCY_MASK 0xFu
#define FLASH_ACR_PRFTEN ((uint32_t)1u << 8u)
#define FLASH_ACR_ICEN   ((uint32_t)1u << 9u)
#define FLASH_ACR_DCEN   ((uint32_t)1u << 10u)
#define GPIOA_MODER   STM32_REG(0x40020000u)
#define GPIOA_OSPEEDR STM32_REG(0x40020008u)
#define GPIOA_PUPDR   STM32_REG(0x4002000Cu)

/* ---- USART (RM0090 30.6) ------------------------------------------------ */
typedef struct {
    volatile uint32_t SR;   /* 0x00 status: RXNE bit 5, TXE bit 7, ORE bit 3 */
    volatile uint32_t DR;   /* 0x04 data                                     */
    volatile uint32_t BRR;  /* 0x08 baud: PCLK / baud (oversampling by 16)   */
    volatile uint32_t CR1;  /* 0x0C UE bit 13, RXNEIE bit 5, TE bit 3, RE bit 2 */
    volatile uint32_t CR2;
    volatile uint32_t CR3;
    volatile uint32_t GTPR;
} stm32_usart_t;
#define USART_SR_ORE  (1u << 3)
#define USART_SR_RXNE (1u << 5)
#define USART_SR_TXE  (1u << 7)
#define USART_CR1_RE     (1u << 2)
#define USART_CR1_TE     (1u << 3)
#define USART_CR1_RXNEIE (1u << 5)
#define USART_CR1_TXEIE  (1u << 7)
#define USART_CR1_UE     (1u << 13)

/* The USART, its bus clock enable (register and bit), its pins on GPIOA and
 * their alternate-function register (AFRL: pins 0-7, AFRH: pins 8-15). */
#if STM32_USART == 1
#define BOARD_USART ((stm32_usart_t *)0x40011000u)  /* APB2 */
#define BOARD_UART_IRQn 37
#define BOARD_UART_IRQ_HANDLER USART1_IRQHandler
#define RCC_USART_ENR     STM32_REG(0x40023844u)     /* RCC_APB2ENR */
#define RCC_USART_EN      ((uint32_t)1u << 4u)       /* USART1EN    */
#define USART_TX_PIN      9u                         /* PA9         */
#define USART_RX_PIN      10u                        /* PA10        */
#define GPIOA_AFR_USART   STM32_REG(0x40020024u)     /* GPIOA_AFRH  */
#define USART_AFR_FIRST_PIN 8u
#elif STM32_USART == 2
#define BOARD_USART ((stm32_usart_t *)0x40004400u)  /* APB1 */
#define BOARD_UART_IRQn 38
#define BOARD_UART_IRQ_HANDLER USART2_IRQHandler
#define RCC_USART_ENR     STM32_REG(0x40023840u)     /* RCC_APB1ENR */
#define RCC_USART_EN      ((uint32_t)1u << 17u)      /* USART2EN    */
#define USART_TX_PIN      2u                         /* PA2         */
#define USART_RX_PIN      3u                         /* PA3         */
#define GPIOA_AFR_USART   STM32_REG(0x40020020u)     /* GPIOA_AFRL  */
#define USART_AFR_FIRST_PIN 0u
#else
#error "STM32_USART must be 1 or 2"
#endif

/* Clock, pins (AF7) and 8N1 at `baud`, receive interrupt on. */
void board_uart_init(uint32_t clock_hz, uint32_t baud);

static inline void board_uart_putc(uint8_t b)
{
    while ((BOARD_USART->SR & USART_SR_TXE) == 0u) {
    }
    BOARD_USART->DR = b;
}

/* Reading SR then DR clears RXNE and an overrun (ORE): nothing else to acknowledge. */
static inline void board_uart_irq_ack(void)
{
}
static inline int board_uart_rx_ready(void)
{
    return (BOARD_USART->SR & (USART_SR_RXNE | USART_SR_ORE)) != 0u;
}
static inline uint8_t board_uart_getc(void) { return (uint8_t)BOARD_USART->DR; }

/* Interrupt-driven transmission (the drive's bench mode, firmware/bench.c): TXE
 * set, DR takes the next byte (RM0090 30.6.1); TXEIE on or off (30.6.4). */
static inline int board_uart_tx_ready(void)
{
    return (BOARD_USART->SR & USART_SR_TXE) != 0u;
}
static inline void board_uart_write(uint8_t b) { BOARD_USART->DR = b; }
static inline void board_uart_tx_irq(uint32_t on)
{
    if (on != 0u) {
        BOARD_USART->CR1 |= USART_CR1_TXEIE;
    } else {
        BOARD_USART->CR1 &= ~USART_CR1_TXEIE;
    }
}

#endif /* TPGEN_STM32F4_H */
