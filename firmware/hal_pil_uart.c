/*
 * hal_pil_uart.c - processor/hardware-in-the-loop HAL over the board's UART
 * (board.h: board_uart_*; UART0 on the MPS2-AN386, USART1 on the STM32F4).
 *
 * The host plays the plant: it sends the state x in a STEP frame (followed
 * by the reference r of a module with integral action, CTRL_NR words), the
 * firmware runs one control_tick() and answers with u (and, where the DWT
 * cycle counter runs, the cycles of <name>_step).  The host is the clock
 * (HAL_CLOCK_HOST).  Frame layout: pil_protocol.h / README.md (protocol v4).
 *
 * A module with a TP observer (CTRL_NY > 0) reads the plant through its
 * sensors: the STEP carries the NY raw sensor words (encoder count, ADC code)
 * and the OK reply u and the estimate x_hat it was computed from
 * (hal_write_estimate), so the host checks both against the bit-exact models.
 *
 * Sessions: the target speaks only when spoken to.  A HELLO frame from the
 * host is answered with who the target is (module, model hash, plan, board,
 * clock) and starts a session: the controller is initialised again
 * (HAL_EV_START) and the next STEP carries SEQ 0.  STOP is answered with
 * BYE and ends the session; with semihosting the firmware then exits (qemu's
 * status is the firmware's), without it waits for the next HELLO.
 *
 * Repeated frames: a STEP whose SEQ is one of the last PIL_REPLAY_DEPTH
 * executed ones, with the same CRC, is a retransmission (its reply was lost,
 * corrupt or late): it is answered again from the reply cache and the
 * controller is not stepped twice.
 *
 * Receiving (receive_frame): a frame is found by searching for the next valid
 * one.  A candidate starts at a sync byte; it is a frame only if its TYPE is
 * one the host sends, its LEN is the length that TYPE has (STEP: 4*(NX+NR),
 * HELLO and STOP: 0) and its CRC matches.  A candidate that fails is
 * abandoned and the search starts again at the byte after its sync byte: the
 * candidate is read with rx_peek() from the receive ring, which is the small
 * buffer the search rescans, so no byte is consumed until a frame is valid.
 * After a lost, duplicated or corrupted byte the target therefore never
 * swallows the start of the next frame, nor of the host's retransmission.
 *
 * Why a byte-identical retransmission is enough (no preamble): a false
 * candidate that overlaps the resend but starts before it cannot pass the
 * header check with a byte of the resend in its header.  Starting 1 byte
 * before, its TYPE is the resend's sync 0xA5 (no type); 2 bytes before, its
 * LEN is the resend's TYPE (1, 2 or 3: no LEN, as LEN is 0 or a multiple of
 * 4); 3 bytes before, its LEN is 0xA5 (neither).  So its header is made of
 * damaged bytes only, and it fails its CRC once the resend's bytes complete
 * it (no candidate is longer than a STEP, so it is complete before a resent
 * STEP is); the search then reaches the resend's own sync byte.  Only a
 * 16-bit CRC collision can let a damaged byte cost a second resend, and it
 * does not repeat: the bytes before the next resend are other bytes.
 *
 * Error handling: a candidate whose TYPE and LEN are right but whose CRC is
 * not is answered with ERR_CRC (echoing the SEQ received), so that the host
 * resends without waiting for its timeout; one whose TYPE or LEN is wrong is
 * not answered (ERR_TYPE and ERR_LEN are no longer sent).  A valid frame
 * with an unexpected sequence number, or a STEP outside a session, is not
 * executed; the firmware answers with an error status (echoing the received
 * SEQ) and keeps waiting, still expecting the same sequence number, so a
 * host may retransmit.
 *
 * RX is interrupt driven into a ring buffer (the UART holds one byte);
 * the main loop sleeps in WFI while it waits.  TX is polled.
 */
#include <stdint.h>
#include "ctrl.h"
#include "board_if.h"
#include "fw.h"
#include "hal.h"
#include "pil_frame.h"
#include "pil_protocol.h"

/* Words of a STEP payload: the state x, then the reference r; with an observer
 * the sensor words y.  Words of x_hat in an OK reply: NX with an observer. */
#if CTRL_NY > 0
#define PIL_STEP_WORDS ((uint32_t)CTRL_NY)
#define PIL_EST_WORDS  ((uint32_t)CTRL_NX)
#else
#define PIL_STEP_WORDS ((uint32_t)CTRL_NX + (uint32_t)CTRL_NR)
#define PIL_EST_WORDS  0u
#endif
#define PIL_STEP_BYTES (4u * PIL_STEP_WORDS)
/* What frame_len_of() says of a TYPE no frame has: no LEN byte equals it. */
#define PIL_NOT_A_LEN 0x100u
#if (4 * (CTRL_NX + CTRL_NR + CTRL_NY)) > PIL_MAX_PAYLOAD
#error "pil_step_fits_frame: the state, reference and sensor words do not fit a frame"
#endif
#if (PIL_HELLO_FIXED + CTRL_NX + CTRL_NR + 2u + (2u * PIL_MAX_NAME)) > PIL_MAX_PAYLOAD
#error "pil_nx_nr_fit_hello: the HELLO does not fit a frame"
#endif
#if (PIL_REPLAY_DEPTH & (PIL_REPLAY_DEPTH - 1u)) != 0u
#error "pil_replay_depth_is_a_power_of_two"
#endif

/* ---- RX ring buffer --------------------------------------------------- */
#define RX_SIZE 256u /* power of two */
#if (PIL_HEADER_BYTES + (4 * (CTRL_NX + CTRL_NR)) + PIL_CRC_BYTES) > RX_SIZE
#error "rx_ring_holds_a_step: a STEP frame is longer than the receive ring"
#endif
static volatile uint8_t rx_buf[RX_SIZE];
static volatile uint32_t rx_head; /* written by the ISR */
static volatile uint32_t rx_tail; /* written by the main loop */

void BOARD_UART_IRQ_HANDLER(void);
void BOARD_UART_IRQ_HANDLER(void)
{
    static volatile uint32_t rx_dropped; /* bytes lost to a full ring */
    board_uart_irq_ack();
    while (board_uart_rx_ready() != 0) {
        uint8_t b = board_uart_getc();
        uint32_t h = rx_head;
        if ((h - rx_tail) < RX_SIZE) {
            rx_buf[h & (RX_SIZE - 1u)] = b;
            rx_head = h + 1u;
        } else {
            rx_dropped++;
        }
    }
}

/* The k-th unread byte (0: the next), waiting for it; not consumed. */
static uint8_t rx_peek(uint32_t k)
{
    uint32_t ready = 0u;
    while (ready == 0u) {
        irq_disable();
        if ((rx_head - rx_tail) > k) {
            ready = 1u;
        } else {
            cpu_wfi(); /* wakes on the pending RX interrupt even with PRIMASK set */
        }
        irq_enable();
    }
    return rx_buf[(rx_tail + k) & (RX_SIZE - 1u)];
}

/* Consume the next n unread bytes (rx_peek() has waited for them). */
static void rx_skip(uint32_t n)
{
    rx_tail = rx_tail + n;
}

/* ---- session state ------------------------------------------------------ */
static uint8_t in_session;      /* a HELLO started a session, no STOP since  */
static uint8_t expected_seq;    /* next STEP sequence number executed        */
static uint8_t current_seq;     /* SEQ of the frame being executed           */
static uint16_t current_crc;    /* its CRC (a repetition must carry the same) */
static uint32_t steps_done;     /* STEPs executed in this session            */
static uint32_t frames_rejected;
static uint32_t frames_replayed; /* repeated STEPs answered from the cache   */
static int32_t words_rx[PIL_STEP_WORDS]; /* x[0..NX-1], then r[0..NR-1]; or y */

/* The replies of the last PIL_REPLAY_DEPTH executed STEPs, by SEQ. */
static int32_t replay_u[PIL_REPLAY_DEPTH];
static uint32_t replay_cycles[PIL_REPLAY_DEPTH];
static uint16_t replay_crc[PIL_REPLAY_DEPTH];
#if CTRL_NY > 0
static int32_t estimate_tx[CTRL_NX];                   /* x_hat of this tick's OK */
static int32_t replay_xhat[PIL_REPLAY_DEPTH][CTRL_NX];
#endif

static void send_error(uint8_t status, uint8_t seq, uint32_t detail)
{
    uint8_t p[4];
    frames_rejected++;
    pil_put_u32(p, detail);
    pil_send_frame(status, seq, p, 4u);
}

/* OK of the reply cache's entry k: u, then (an observer) x_hat[0..NX-1], then (a
 * cycle counter) the cycles. */
static void send_ok(uint8_t seq, uint32_t k)
{
    uint8_t p[PIL_OK_CYCLES_BYTES + (4u * PIL_EST_WORDS)];
#if CTRL_NY > 0
    uint32_t i;
    for (i = 0u; i < (uint32_t)CTRL_NX; i++) {
        pil_put_u32(&p[4u + (4u * i)], (uint32_t)replay_xhat[k][i]);
    }
#endif
    pil_put_u32(&p[0], (uint32_t)replay_u[k]);
    pil_put_u32(&p[4u + (4u * PIL_EST_WORDS)], replay_cycles[k]);
    pil_send_frame(PIL_S_OK, seq, p,
                   (uint8_t)(((fw_cycle_counter != 0u) ? PIL_OK_CYCLES_BYTES : PIL_OK_BYTES) +
                             (4u * PIL_EST_WORDS)));
}

/* Append a name of `len` bytes (at most PIL_MAX_NAME are sent) as length u8,
 * bytes; the new length. */
static uint8_t put_name(uint8_t *p, uint8_t n, const char *s, uint32_t len)
{
    const uint8_t k = (len < PIL_MAX_NAME) ? (uint8_t)len : (uint8_t)PIL_MAX_NAME;
    uint8_t i;
    p[n] = k;
    for (i = 0u; i < k; i++) {
        p[(uint32_t)n + 1u + i] = (uint8_t)s[i];
    }
    return (uint8_t)((uint32_t)n + 1u + k);
}

static void send_hello(uint8_t seq)
{
    static const uint8_t model[PIL_MODEL_HASH_BYTES] = CTRL_MODEL_SHA256_PREFIX_INIT;
    static const int8_t x_frac[CTRL_NX] = CTRL_X_FRAC_BITS_INIT;
#if CTRL_NR > 0
    static const int8_t r_frac[CTRL_NR] = CTRL_R_FRAC_BITS_INIT;
#endif
    uint8_t p[PIL_MAX_PAYLOAD];
    uint8_t n = (uint8_t)PIL_HELLO_FIXED;
    uint8_t i;
    uint8_t flags = (uint8_t)PIL_FLAG_HOST_CLOCKED;
    if (fw_cycle_counter != 0u) {
        flags |= (uint8_t)PIL_FLAG_CYCLE_COUNTER;
    }
    if (TPGEN_SEMIHOSTING != 0) {
        flags |= (uint8_t)PIL_FLAG_EXIT_ON_STOP;
    }
    p[PIL_HELLO_VERSION] = (uint8_t)PIL_PROTO_VERSION;
    p[PIL_HELLO_NX] = (uint8_t)CTRL_NX;
    p[PIL_HELLO_NR] = (uint8_t)CTRL_NR;
    p[PIL_HELLO_FLAGS] = flags;
    pil_put_u32(&p[PIL_HELLO_PERIOD], CTRL_SAMPLE_PERIOD_NS);
    pil_put_u32(&p[PIL_HELLO_CLOCK_HZ], board_clock_hz());
    p[PIL_HELLO_CLOCK_STATUS] = (uint8_t)board_clock_status();
    p[PIL_HELLO_U_FRAC] = (uint8_t)(int8_t)CTRL_U_FRAC_BITS;
    p[PIL_HELLO_NY] = (uint8_t)CTRL_NY;
    for (i = 0u; i < PIL_MODEL_HASH_BYTES; i++) {
        p[PIL_HELLO_MODEL + i] = model[i];
    }
    for (i = 0u; i < (uint8_t)CTRL_NX; i++) {
        p[n] = (uint8_t)x_frac[i];
        n++;
    }
#if CTRL_NR > 0
    for (i = 0u; i < (uint8_t)CTRL_NR; i++) {
        p[n] = (uint8_t)r_frac[i];
        n++;
    }
#endif
    n = put_name(p, n, CTRL_NAME_STR, (uint32_t)sizeof(CTRL_NAME_STR) - 1u);
    n = put_name(p, n, BOARD_NAME_STR, (uint32_t)sizeof(BOARD_NAME_STR) - 1u);
    pil_send_frame(PIL_S_HELLO, seq, p, n);
}

static void start_session(void)
{
    in_session = 1u;
    expected_seq = 0u;
    steps_done = 0u;
    frames_rejected = 0u;
    frames_replayed = 0u;
}

/* The little-endian word at p (a STEP's payload). */
static uint32_t get_u32(const uint8_t *p)
{
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8u) | ((uint32_t)p[2] << 16u) |
           ((uint32_t)p[3] << 24u);
}

/* A STEP that passed the CRC and length checks: run it, replay it or refuse it.
 * 1: run control_tick() for it (words_rx holds its words). */
static uint32_t accept_step(uint8_t seq, uint16_t crc, const uint8_t *payload)
{
    const uint8_t back = (uint8_t)(expected_seq - seq); /* 1: the last executed */
    const uint32_t k = (uint32_t)seq & (PIL_REPLAY_DEPTH - 1u);
    uint32_t run = 0u;
    uint32_t i;
    if (in_session == 0u) {
        send_error(PIL_S_ERR_SESSION, seq, 0u);
    } else if (seq == expected_seq) {
        for (i = 0u; i < PIL_STEP_WORDS; i++) {
            words_rx[i] = (int32_t)get_u32(&payload[4u * i]);
        }
        current_seq = seq;
        current_crc = crc;
        expected_seq = (uint8_t)(seq + 1u);
        run = 1u;
    } else if ((back >= 1u) && (back <= PIL_REPLAY_DEPTH) && (back <= steps_done) &&
               (replay_crc[k] == crc)) {
        frames_replayed++;
        send_ok(seq, k);
    } else {
        send_error(PIL_S_ERR_SEQ, seq, expected_seq);
    }
    return run;
}

/* STOP: BYE with the session's counters (answered again if repeated, BYE lost:
 * the counters stay until HELLO); the session ends. */
static void send_bye(uint8_t seq)
{
    uint8_t p[PIL_BYE_BYTES];
    pil_put_u32(&p[0], steps_done);
    pil_put_u32(&p[4], frames_rejected);
    pil_put_u32(&p[8], frames_replayed);
    pil_send_frame(PIL_S_BYE, seq, p, (uint8_t)PIL_BYE_BYTES);
    in_session = 0u;
}

/* ---- HAL interface ------------------------------------------------------ */
void hal_init(void)
{
    pil_uart_init();
    nvic_enable_irq((uint32_t)BOARD_UART_IRQn, 0x80u);
    irq_enable();
}

hal_clock_t hal_clock_source(void) { return HAL_CLOCK_HOST; }

/* The LEN a frame of this TYPE has; PIL_NOT_A_LEN (no byte value) for a TYPE
 * the host never sends. */
static uint32_t frame_len_of(uint8_t type)
{
    uint32_t len = PIL_NOT_A_LEN;
    if (type == PIL_T_STEP) {
        len = PIL_STEP_BYTES;
    } else if ((type == PIL_T_HELLO) || (type == PIL_T_STOP)) {
        len = 0u;
    } else {
        /* no frame */
    }
    return len;
}

/* A valid frame (TYPE, LEN and CRC checked): run it or answer it.  1 and *ev
 * set when the loop has something to do (a STEP to run, a session that
 * starts, the end of the run), else 0. */
static uint32_t execute_frame(uint8_t type, uint8_t seq, uint16_t crc,
                              const uint8_t *payload, hal_event_t *ev)
{
    uint32_t done = 0u;
    if (type == PIL_T_STEP) {
        if (accept_step(seq, crc, payload) != 0u) {
            *ev = HAL_EV_SAMPLE;
            done = 1u;
        }
    } else if (type == PIL_T_HELLO) {
        send_hello(seq);
        start_session();
        *ev = HAL_EV_START;
        done = 1u;
    } else { /* PIL_T_STOP: frame_len_of() knows no other type */
        send_bye(seq);
        if (TPGEN_SEMIHOSTING != 0) {
            *ev = HAL_EV_STOP;
            done = 1u;
        }
    }
    return done;
}

/* The next candidate frame from the host, at a sync byte: executed when valid
 * (1 and *ev set as by execute_frame()), else abandoned with only its sync
 * byte consumed, so that the search resumes at the byte after it (0). */
static uint32_t receive_frame(hal_event_t *ev)
{
    static uint32_t frames_abandoned; /* candidates that were no frame */
    uint32_t done = 0u;
    uint32_t len;

    while (rx_peek(0u) != PIL_SYNC_H2T) {
        rx_skip(1u); /* hunt for the sync byte */
    }
    len = frame_len_of(rx_peek(1u));
    if (len != (uint32_t)rx_peek(3u)) {
        frames_abandoned++; /* no frame has this TYPE and LEN: not answered */
        rx_skip(1u);
    } else {
        static uint8_t buf[PIL_MAX_PAYLOAD];
        uint16_t crc = 0xFFFFu;
        uint16_t crc_rx;
        uint32_t i;
        for (i = 1u; i < PIL_HEADER_BYTES; i++) {
            crc = pil_crc16_byte(crc, rx_peek(i));
        }
        for (i = 0u; i < len; i++) {
            buf[i] = rx_peek(PIL_HEADER_BYTES + i);
            crc = pil_crc16_byte(crc, buf[i]);
        }
        crc_rx = rx_peek(PIL_HEADER_BYTES + len);
        crc_rx = (uint16_t)(crc_rx |
                            (uint16_t)((uint32_t)rx_peek(PIL_HEADER_BYTES + len + 1u) << 8u));
        if (crc_rx != crc) {
            frames_abandoned++;
            send_error(PIL_S_ERR_CRC, rx_peek(2u), crc_rx);
            rx_skip(1u);
        } else {
            const uint8_t type = rx_peek(1u);
            const uint8_t seq = rx_peek(2u);
            rx_skip(PIL_HEADER_BYTES + len + PIL_CRC_BYTES);
            done = execute_frame(type, seq, crc, buf, ev);
        }
    }
    return done;
}

hal_event_t hal_wait_sample(void)
{
    hal_event_t ev = HAL_EV_SAMPLE;
    while (receive_frame(&ev) == 0u) {
        /* the next frame */
    }
    return ev;
}

#if CTRL_NY == 0 /* an observer module reads the sensors instead */
void hal_read_state(int32_t *x, uint32_t nx)
{
    uint32_t i;
    for (i = 0u; (i < nx) && (i < (uint32_t)CTRL_NX) && (i < PIL_STEP_WORDS); i++) {
        x[i] = words_rx[i];
    }
}

void hal_read_reference(int32_t *r, uint32_t nr)
{
    uint32_t i;
    for (i = 0u; (i < nr) && (((uint32_t)CTRL_NX + i) < PIL_STEP_WORDS); i++) {
        r[i] = words_rx[(uint32_t)CTRL_NX + i];
    }
}
#endif

#if CTRL_NY > 0
void hal_read_sensors(int32_t *y, uint32_t ny)
{
    uint32_t i;
    for (i = 0u; (i < ny) && (i < PIL_STEP_WORDS); i++) {
        y[i] = words_rx[i];
    }
}

void hal_write_estimate(const int32_t *xhat, uint32_t nx)
{
    uint32_t i;
    for (i = 0u; (i < nx) && (i < (uint32_t)CTRL_NX); i++) {
        estimate_tx[i] = xhat[i];
    }
}
#endif

void hal_write_command(int32_t u)
{
    const uint32_t k = (uint32_t)current_seq & (PIL_REPLAY_DEPTH - 1u);
    const uint32_t cycles = (fw_cycle_counter != 0u) ? fw_step_cycles : 0u;
#if CTRL_NY > 0
    uint32_t i;
    for (i = 0u; i < (uint32_t)CTRL_NX; i++) {
        replay_xhat[k][i] = estimate_tx[i];
    }
#endif
    replay_u[k] = u;
    replay_cycles[k] = cycles;
    replay_crc[k] = current_crc;
    send_ok(current_seq, k);
    steps_done++;
}

void hal_safe_state(void)
{
    /* No actuator behind the PIL link: nothing to switch off. */
}

int hal_exit_status(void)
{
    return (frames_rejected != 0u) ? FW_EXIT_PROTOCOL_ERRORS : FW_EXIT_OK;
}

void hal_idle(void)
{
    /* host-clocked: main() waits in hal_wait_sample(), never between WFIs */
}
