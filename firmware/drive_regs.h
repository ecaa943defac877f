/*
 * drive_regs.h - the STM32F4 registers the drive HAL (hal_drive.c, its only
 * user) sequences: TIM1 and the encoder timer, ADC1, the IWDG, the GPIO
 * ports, RCC's enables and reset flags, and the core's ICSR.  Addresses and
 * bits: RM0090 (2.3 memory map; TIM1 17.4, ADC 13.13, IWDG 19.4, GPIO 8.4,
 * RCC 6.3), ARMv7-M ARM B3.2.4 (ICSR).  Each block is a struct of its
 * registers in address order, one volatile 32-bit word per register, as
 * board.h does for the USART; every access is one finding of MISRA rule 11.4
 * (firmware/README.md, the deviation record).
 *
 * ENC needs DRV_ENC_BASE, the encoder timer the drive plan chose
 * (tpgen_drive.h), where it is used.  The index's status bits (SR CC3IF,
 * CC3OF) are local constants of hal_drive.c's index_latch(): a macro here
 * would be unused in every image without the index (MISRA rule 2.5).
 */
#ifndef TPGEN_DRIVE_REGS_H
#define TPGEN_DRIVE_REGS_H

#include <stdint.h>

/* An advanced or general-purpose timer (RM0090 17.4.21, 18.4.21). */
typedef struct {
    volatile uint32_t CR1;   /* 0x00 control 1: CEN, CMS, ARPE           */
    volatile uint32_t CR2;   /* 0x04 control 2: MMS (TRGO), OISx         */
    volatile uint32_t SMCR;  /* 0x08 slave mode: the encoder mode        */
    volatile uint32_t DIER;  /* 0x0C interrupt enables: BIE              */
    volatile uint32_t SR;    /* 0x10 status (rc_w0)                      */
    volatile uint32_t EGR;   /* 0x14 event generation: UG, BG            */
    volatile uint32_t CCMR1; /* 0x18 capture/compare mode, channels 1-2  */
    volatile uint32_t CCMR2; /* 0x1C capture/compare mode, channels 3-4  */
    volatile uint32_t CCER;  /* 0x20 capture/compare enables, polarities */
    volatile uint32_t CNT;   /* 0x24 counter                             */
    volatile uint32_t PSC;   /* 0x28 prescaler                           */
    volatile uint32_t ARR;   /* 0x2C auto-reload                         */
    volatile uint32_t RCR;   /* 0x30 repetition counter (TIM1, TIM8)     */
    volatile uint32_t CCR1;  /* 0x34 compare 1                           */
    volatile uint32_t CCR2;  /* 0x38 compare 2                           */
    volatile uint32_t CCR3;  /* 0x3C compare 3 (the encoder's index capture) */
    volatile uint32_t CCR4;  /* 0x40 compare 4                           */
    volatile uint32_t BDTR;  /* 0x44 break and dead time: MOE, OSSI/OSSR */
    volatile uint32_t DCR;   /* 0x48 DMA control                         */
    volatile uint32_t DMAR;  /* 0x4C DMA address                         */
} drv_tim_t;

/* ADC1 (RM0090 13.13.18). */
typedef struct {
    volatile uint32_t SR;    /* 0x00 status (rc_w0): AWD, EOC, JEOC, ... */
    volatile uint32_t CR1;   /* 0x04 control 1: RES, watchdog, JEOCIE    */
    volatile uint32_t CR2;   /* 0x08 control 2: ADON, JEXTSEL/JEXTEN     */
    volatile uint32_t SMPR1; /* 0x0C sample times, channels 10-18        */
    volatile uint32_t SMPR2; /* 0x10 sample times, channels 0-9          */
    volatile uint32_t JOFR1; /* 0x14 injected offset 1                   */
    volatile uint32_t JOFR2; /* 0x18 injected offset 2                   */
    volatile uint32_t JOFR3; /* 0x1C injected offset 3                   */
    volatile uint32_t JOFR4; /* 0x20 injected offset 4                   */
    volatile uint32_t HTR;   /* 0x24 watchdog high threshold             */
    volatile uint32_t LTR;   /* 0x28 watchdog low threshold              */
    volatile uint32_t SQR1;  /* 0x2C regular sequence 1                  */
    volatile uint32_t SQR2;  /* 0x30 regular sequence 2                  */
    volatile uint32_t SQR3;  /* 0x34 regular sequence 3                  */
    volatile uint32_t JSQR;  /* 0x38 injected sequence                   */
    volatile uint32_t JDR1;  /* 0x3C injected data 1                     */
    volatile uint32_t JDR2;  /* 0x40 injected data 2                     */
    volatile uint32_t JDR3;  /* 0x44 injected data 3                     */
    volatile uint32_t JDR4;  /* 0x48 injected data 4                     */
    volatile uint32_t DR;    /* 0x4C regular data                        */
} drv_adc_t;

/* The independent watchdog (RM0090 19.4.5). */
typedef struct {
    volatile uint32_t KR;    /* 0x00 key: 0xCCCC start, 0x5555 unlock, 0xAAAA kick */
    volatile uint32_t PR;    /* 0x04 prescaler                           */
    volatile uint32_t RLR;   /* 0x08 reload                              */
    volatile uint32_t SR;    /* 0x0C status: PVU, RVU                    */
} drv_iwdg_t;

/* A GPIO port (RM0090 8.4.11). */
typedef struct {
    volatile uint32_t MODER;   /* 0x00 mode, 2 bits a pin                */
    volatile uint32_t OTYPER;  /* 0x04 output type                       */
    volatile uint32_t OSPEEDR; /* 0x08 output speed, 2 bits a pin        */
    volatile uint32_t PUPDR;   /* 0x0C pull-up / pull-down, 2 bits a pin */
    volatile uint32_t IDR;     /* 0x10 input data                        */
    volatile uint32_t ODR;     /* 0x14 output data                       */
    volatile uint32_t BSRR;    /* 0x18 bit set (0-15) / reset (16-31)    */
    volatile uint32_t LCKR;    /* 0x1C lock                              */
    volatile uint32_t AFRL;    /* 0x20 alternate function, pins 0-7      */
    volatile uint32_t AFRH;    /* 0x24 alternate function, pins 8-15     */
} drv_gpio_t;

#define TIM1     ((drv_tim_t *)0x40010000u)
#define ENC      ((drv_tim_t *)DRV_ENC_BASE)
#define ADC1     ((drv_adc_t *)0x40012000u)
#define ADC_CCR  (*(volatile uint32_t *)0x40012304u)
#define IWDG     ((drv_iwdg_t *)0x40003000u)
#define DRV_GPIO(i) ((drv_gpio_t *)(0x40020000u + (0x400u * (i))))
#define DRV_RCC_CR      (*(volatile uint32_t *)0x40023800u)
#define DRV_RCC_AHB1ENR (*(volatile uint32_t *)0x40023830u)
#define DRV_RCC_APB1ENR (*(volatile uint32_t *)0x40023840u)
#define DRV_RCC_APB2ENR (*(volatile uint32_t *)0x40023844u)
#define DRV_RCC_CSR     (*(volatile uint32_t *)0x40023874u)
#define SCB_ICSR        (*(volatile uint32_t *)0xE000ED04u)

#define TIM_CR1_CEN     (1u << 0)
#define TIM_CR1_CMS_1   (1u << 5)  /* centre-aligned mode 1 */
#define TIM_CR1_ARPE    (1u << 7)
#define TIM_EGR_UG      (1u << 0)
#define TIM_EGR_BG      (1u << 7)
#define TIM_DIER_BIE    (1u << 7)
#define TIM_BDTR_MOE    (1u << 15)
#define TIM_CCMR1_PWM1  ((6u << 4) | (1u << 3) | (6u << 12) | (1u << 11)) /* OC1M, OC1PE, OC2M, OC2PE */
#define TIM_CCMR1_ENC   (1u | (3u << 4) | (1u << 8) | (3u << 12)) /* CC1S = CC2S = TIn, filter N = 8 */
#define TIM_SMCR_ENC3   3u         /* encoder mode 3: both edges of both inputs */
#define ADC_SR_AWD      (1u << 0)
#define ADC_SR_EOC      (1u << 1)
#define ADC_SR_JEOC     (1u << 2)
#define ADC_SR_STRT     (1u << 4)
#define ADC_SR_OVR      (1u << 5)
#define ADC_CR1_AWDIE   (1u << 6)
#define ADC_CR1_JEOCIE  (1u << 7)
#define ADC_CR1_AWDSGL  (1u << 9)
#define ADC_CR1_JAWDEN  (1u << 22)
#define ADC_CR2_ADON    (1u << 0)
#define ADC_CR2_JEXT_TRGO ((1u << 16) | (1u << 20)) /* JEXTSEL = TIM1_TRGO, JEXTEN = rising */
#define ADC_CR2_JSWSTART (1u << 22)
#define RCC_CR_CSSON    (1u << 19)
#define RCC_CSR_LSION   (1u << 0)
#define RCC_CSR_RMVF    (1u << 24)   /* clears the reset flags (RM0090 6.3.21) */
#define RCC_CSR_IWDGRSTF (1u << 29)
#define ICSR_PENDSVSET  (1u << 28)
#define ADC_IRQn        18u          /* ADC1-3 global (RM0090 10.2, the vector table) */
#define TIM1_BRK_IRQn   24u          /* TIM1 break and TIM9 global                    */

#endif /* TPGEN_DRIVE_REGS_H */
