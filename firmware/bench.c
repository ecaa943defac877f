/*
 * bench.c - the drive's bench mode: set-points in, telemetry out (bench.h).
 *
 * Built into a drive image whose plan has DRV_BENCH 1 (tpgen_drive.h; firmware/
 * Makefile BENCH=1, set by tpgen.target.firmware from the same plan).  The
 * UART's interrupt, below the ADC's and above the control tick's (PendSV),
 * moves bytes between the USART and two rings; the frames are parsed and
 * encoded in the thread loop (hal_idle()), so the tick only stores words.
 *
 * Rings: single producer, single consumer; a free-running index each, written
 * by one side only, the slot written before the index moves (a 32-bit store is
 * atomic on the Cortex-M4).  The snapshot: the tick writes it only while
 * snap_full is 0 and then sets it; the thread reads it only while it is 1 and
 * then clears it.
 */
#include <stdint.h>
#include "ctrl.h"
#include "board_if.h"
#include "bench.h"
#include "hal.h"
#include "pil_frame.h"
#include "pil_protocol.h"
#include "tpgen_drive.h"

#if DRV_BENCH == 0
#error "bench_without_bench: bench.c belongs to a drive planned with [drive] bench = true"
#endif

#define RX_SIZE 64u                                 /* powers of two */
#define TX_SIZE 256u
#define TLM_WORDS (9u + (uint32_t)CTRL_NX)
#define TLM_BYTES (4u * TLM_WORDS)
#define TLM_FRAME (PIL_HEADER_BYTES + TLM_BYTES + PIL_CRC_BYTES)
#define SETPOINT_BYTES 4u
#define BENCH_FLAG_DROPPED_MASK   0x0000FFFFu /* the flags word: bench.h */
#define BENCH_FLAG_REJECTED_SHIFT 16u
#define BENCH_FLAG_STOPPED        0x80000000u
/* the same sizes for the preprocessor (no casts there) */
#if (4u * (9u + CTRL_NX)) > PIL_MAX_PAYLOAD
#error "telemetry_fits_a_frame: too many states for one telemetry frame"
#endif
#if (PIL_HEADER_BYTES + (4u * (9u + CTRL_NX)) + PIL_CRC_BYTES) > TX_SIZE
#error "telemetry_fits_the_ring: a telemetry frame is longer than the transmit ring"
#endif

void BOARD_UART_IRQ_HANDLER(void);

static volatile uint8_t rx_buf[RX_SIZE];
static volatile uint32_t rx_head;        /* the UART interrupt's */
static volatile uint32_t rx_tail;        /* the thread's         */
static volatile uint8_t tx_buf[TX_SIZE];
static volatile uint32_t tx_head;        /* the thread's         */
static volatile uint32_t tx_tail;        /* the UART interrupt's */

static volatile int32_t bench_target;    /* counts: the thread writes it          */
static volatile int32_t bench_ref;       /* counts: the ADC interrupt writes it   */
static int64_t bench_ref_q16;            /* the reference, counts * 2^16 (ADC ISR) */
static volatile uint32_t snap[TLM_WORDS];
static volatile uint32_t snap_full;
static uint32_t tlm_phase;               /* ticks since the last snapshot (PendSV) */
static volatile uint32_t tlm_dropped;
static volatile uint32_t bench_rejected;
static volatile uint32_t bench_stop;

/* round(r / 2^16) for |r| < 2^62: the bias 2^62 makes the shift one of an
 * unsigned value (no right shift of a negative number). */
static int32_t round_q16(int64_t r)
{
    const uint64_t b = (uint64_t)r + ((uint64_t)1u << 15u) + ((uint64_t)1u << 62u);
    const uint64_t q = b >> 16u;
    const uint64_t unbias = (uint64_t)1u << 46u;
    const int64_t v = (int64_t)q - (int64_t)unbias;
    return (int32_t)v;                   /* |v| <= DRV_BENCH_TRAVEL < 2^31 */
}

void BOARD_UART_IRQ_HANDLER(void)
{
    while (board_uart_rx_ready() != 0) {
        const uint8_t b = board_uart_getc();
        const uint32_t h = rx_head;
        if ((h - rx_tail) < RX_SIZE) {
            rx_buf[h & (RX_SIZE - 1u)] = b;
            rx_head = h + 1u;
        }                                /* a full ring loses the byte: the CRC tells */
    }
    if (board_uart_tx_ready() != 0) {
        const uint32_t t = tx_tail;
        if (t != tx_head) {
            board_uart_write(tx_buf[t & (TX_SIZE - 1u)]);
            tx_tail = t + 1u;
        } else {
            board_uart_tx_irq(0u);       /* nothing left: TXE would keep firing */
        }
    }
}

void bench_init(void)
{
    rx_head = 0u;
    rx_tail = 0u;
    tx_head = 0u;
    tx_tail = 0u;
    bench_target = 0;
    bench_ref = 0;
    bench_ref_q16 = 0;
    snap_full = 0u;
    tlm_phase = 0u;
    tlm_dropped = 0u;
    bench_rejected = 0u;
    bench_stop = 0u;
    nvic_enable_irq((uint32_t)BOARD_UART_IRQn, 0x40u);  /* below the ADC (0) */
}

int32_t bench_reference(void)
{
    const int64_t target = (int64_t)bench_target * 65536;
    const int64_t step = (int64_t)DRV_BENCH_SLEW_Q16;
    int64_t r = bench_ref_q16;
    if (target > (r + step)) {
        r += step;
    } else if (target < (r - step)) {
        r -= step;
    } else {
        r = target;
    }
    bench_ref_q16 = r;
    bench_ref = round_q16(r);
    return bench_ref;
}

static uint32_t bench_flags(void)
{
    const uint32_t rejected = (bench_rejected > 0xFFu) ? 0xFFu : bench_rejected;
    return tlm_dropped | (rejected << BENCH_FLAG_REJECTED_SHIFT) |
           ((bench_stop != 0u) ? BENCH_FLAG_STOPPED : 0u);
}

void bench_capture(uint32_t tick, int32_t count, int32_t code, int32_t u,
                   const int32_t *xhat, int32_t index_count, uint32_t index_seen)
{
    tlm_phase++;
    if (tlm_phase >= DRV_TELEMETRY_EVERY) {
        tlm_phase = 0u;
        if (snap_full != 0u) {
            if (tlm_dropped < BENCH_FLAG_DROPPED_MASK) {
                tlm_dropped++;           /* the last frame is not sent yet */
            }
        } else {
            uint32_t j;
            snap[0] = tick;
            snap[1] = (uint32_t)bench_target;
            snap[2] = (uint32_t)bench_ref;
            snap[3] = (uint32_t)count;
            snap[4] = (uint32_t)code;
            snap[5] = (uint32_t)u;
            for (j = 0u; j < (uint32_t)CTRL_NX; j++) {
                snap[6u + j] = (uint32_t)xhat[j];
            }
            snap[6u + (uint32_t)CTRL_NX] = (uint32_t)index_count;
            snap[7u + (uint32_t)CTRL_NX] = index_seen;
            snap[8u + (uint32_t)CTRL_NX] = bench_flags();
            snap_full = 1u;
        }
    }
}

static uint8_t rx_at(uint32_t k) { return rx_buf[(rx_tail + k) & (RX_SIZE - 1u)]; }

static void reject(void)
{
    if (bench_rejected < 0xFFu) {
        bench_rejected++;
    }
}

/* A frame of type `type` whose CRC checked: act on it. */
static void bench_act(uint8_t type)
{
    if (type == PIL_T_STOP) {
        bench_stop = 1u;
        hal_safe_state();                /* MOE off; nothing sets it again */
    } else {
        const uint32_t w = (uint32_t)rx_at(4u) | ((uint32_t)rx_at(5u) << 8u) |
                           ((uint32_t)rx_at(6u) << 16u) | ((uint32_t)rx_at(7u) << 24u);
        const int32_t t = (int32_t)w;
        if ((t > DRV_BENCH_TRAVEL) || (t < -DRV_BENCH_TRAVEL)) {
            reject();                    /* beyond the travel: the target stays */
        } else {
            bench_target = t;
        }
    }
}

/* The payload length of a frame type the bench takes, 0xFF for the others. */
static uint32_t frame_len(uint8_t type)
{
    uint32_t len = 0xFFu;
    if (type == PIL_T_SETPOINT) {
        len = SETPOINT_BYTES;
    } else if (type == PIL_T_STOP) {
        len = 0u;
    } else {
        /* not a bench frame */
    }
    return len;
}

/* One step of the receiver: 1 when it consumed bytes (call again), 0 when it
 * waits for more. */
static uint32_t bench_receive_one(void)
{
    const uint32_t n = rx_head - rx_tail;
    uint32_t more = 0u;
    if ((n > 0u) && (rx_at(0u) != PIL_SYNC_H2T)) {
        rx_tail = rx_tail + 1u;          /* hunt for the sync byte */
        more = 1u;
    } else if (n >= PIL_HEADER_BYTES) {
        const uint8_t type = rx_at(1u);
        const uint32_t len = frame_len(type);
        if (len != (uint32_t)rx_at(3u)) {
            reject();
            rx_tail = rx_tail + 1u;
            more = 1u;
        } else if (n >= (PIL_HEADER_BYTES + len + PIL_CRC_BYTES)) {
            uint16_t crc = 0xFFFFu;
            uint32_t i;
            uint16_t got;
            for (i = 1u; i < (PIL_HEADER_BYTES + len); i++) {
                crc = pil_crc16_byte(crc, rx_at(i));
            }
            got = (uint16_t)((uint32_t)rx_at(PIL_HEADER_BYTES + len) |
                             ((uint32_t)rx_at(PIL_HEADER_BYTES + len + 1u) << 8u));
            if (got == crc) {
                bench_act(type);
                rx_tail = rx_tail + PIL_HEADER_BYTES + len + PIL_CRC_BYTES;
            } else {
                reject();
                rx_tail = rx_tail + 1u;
            }
            more = 1u;
        } else {
            /* the rest of the frame is on its way */
        }
    } else {
        /* less than a header */
    }
    return more;
}

static void tx_put(uint8_t b)
{
    const uint32_t h = tx_head;
    tx_buf[h & (TX_SIZE - 1u)] = b;
    tx_head = h + 1u;
}

/* The snapshot as a PIL_S_TELEMETRY frame in the transmit ring, when it fits. */
static void bench_transmit(void)
{
    if ((snap_full != 0u) && ((TX_SIZE - (tx_head - tx_tail)) >= TLM_FRAME)) {
        static uint8_t tlm_seq;          /* frames sent, mod 256 (the frame's seq) */
        uint8_t p[TLM_BYTES];
        uint16_t crc = 0xFFFFu;
        uint32_t k;
        for (k = 0u; k < TLM_WORDS; k++) {
            pil_put_u32(&p[4u * k], snap[k]);
        }
        snap_full = 0u;                  /* the tick may write the next one */
        crc = pil_crc16_byte(crc, PIL_S_TELEMETRY);
        crc = pil_crc16_byte(crc, tlm_seq);
        crc = pil_crc16_byte(crc, (uint8_t)TLM_BYTES);
        for (k = 0u; k < TLM_BYTES; k++) {
            crc = pil_crc16_byte(crc, p[k]);
        }
        tx_put(PIL_SYNC_T2H);
        tx_put(PIL_S_TELEMETRY);
        tx_put(tlm_seq);
        tx_put((uint8_t)TLM_BYTES);
        for (k = 0u; k < TLM_BYTES; k++) {
            tx_put(p[k]);
        }
        tx_put((uint8_t)crc);
        tx_put((uint8_t)((uint32_t)crc >> 8u));
        tlm_seq = (uint8_t)(tlm_seq + 1u);
        board_uart_tx_irq(1u);
    }
}

void bench_poll(void)
{
    while (bench_receive_one() != 0u) {
    }
    bench_transmit();
}
