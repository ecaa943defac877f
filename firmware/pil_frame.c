/*
 * pil_frame.c - frame encoding on the target (see pil_frame.h).
 */
#include <stdint.h>
#include "board_if.h"
#include "fault.h"
#include "fw.h"
#include "pil_frame.h"
#include "pil_protocol.h"

/* The UART's baud rate (firmware/Makefile: PIL_BAUD); qemu ignores it, a real
 * board's serial port must match. */
#ifndef PIL_BAUD
#define PIL_BAUD 921600u
#endif

#if TPGEN_SEMIHOSTING == 0
/* 1 once pil_uart_init() has run: fw_exit() reports on the UART only then
 * (with semihosting it reports to the debugger and never asks). */
static uint32_t uart_up;
#endif

static void report_last_fault(void);

/* A skeleton image without TICK_LIMIT links this file for fw_exit()'s EXIT
 * frame but never brings the UART up (hal_skeleton.c), so nothing calls it
 * there; the other images do (where the first suppression is unmatched). */
/* cppcheck-suppress unusedFunction */
/* cppcheck-suppress unmatchedSuppression */
void pil_uart_init(void)
{
    board_uart_init(board_clock_hz(), PIL_BAUD);
#if TPGEN_SEMIHOSTING == 0
    uart_up = 1u;
#endif
    report_last_fault();
}

#if TPGEN_SEMIHOSTING == 0
uint32_t pil_uart_ready(void) { return uart_up; }
#endif

uint16_t pil_crc16_byte(uint16_t crc, uint8_t b)
{
    /* CRC-16/CCITT-FALSE, nibble table (32 bytes of flash). */
    static const uint16_t crc_nib[16] = {
        0x0000u, 0x1021u, 0x2042u, 0x3063u, 0x4084u, 0x50A5u, 0x60C6u, 0x70E7u,
        0x8108u, 0x9129u, 0xA14Au, 0xB16Bu, 0xC18Cu, 0xD1ADu, 0xE1CEu, 0xF1EFu,
    };
    const uint16_t c = (uint16_t)(((uint32_t)crc << 4u) ^
                                  crc_nib[((uint32_t)crc >> 12u) ^ ((uint32_t)b >> 4u)]);
    return (uint16_t)(((uint32_t)c << 4u) ^
                      crc_nib[((uint32_t)c >> 12u) ^ ((uint32_t)b & 0x0Fu)]);
}

void pil_put_u32(uint8_t *p, uint32_t v)
{
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8u);
    p[2] = (uint8_t)(v >> 16u);
    p[3] = (uint8_t)(v >> 24u);
}

/* A fault record left by the previous run (moved to fw_last_fault by main.c's
 * fault_boot_check()): one FAULT frame as the UART comes up, before any other
 * (the PIL HAL's HELLO, the drive's latch), so the host sees how the last run
 * ended (tpgen hil, tpgen bench, tpgen vboard). */
static void report_last_fault(void)
{
    const fw_fault_record_t *const r = &fw_last_fault;
    if (r->magic == FW_FAULT_MAGIC) {
        const uint32_t w[FW_FAULT_WORDS] = {r->magic, r->reason, r->cfsr, r->hfsr, r->mmfar,
                                            r->bfar, r->pc, r->lr, r->psr, r->ticks, r->check};
        uint8_t p[4u * FW_FAULT_WORDS];
        uint32_t k;
        for (k = 0u; k < FW_FAULT_WORDS; k++) {
            pil_put_u32(&p[4u * k], w[k]);
        }
        pil_send_frame(PIL_S_FAULT, 0u, p, (uint8_t)(4u * FW_FAULT_WORDS));
    }
}

void pil_send_frame(uint8_t status, uint8_t seq, const uint8_t *payload, uint8_t len)
{
    uint16_t crc = 0xFFFFu;
    uint8_t i;
    crc = pil_crc16_byte(crc, status);
    crc = pil_crc16_byte(crc, seq);
    crc = pil_crc16_byte(crc, len);
    for (i = 0u; i < len; i++) {
        crc = pil_crc16_byte(crc, payload[i]);
    }
    board_uart_putc(PIL_SYNC_T2H);
    board_uart_putc(status);
    board_uart_putc(seq);
    board_uart_putc(len);
    for (i = 0u; i < len; i++) {
        board_uart_putc(payload[i]);
    }
    board_uart_putc((uint8_t)crc);
    board_uart_putc((uint8_t)((uint32_t)crc >> 8u));
}
