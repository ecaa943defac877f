/*
 * bench.h - the drive's bench mode (hal_drive.c with [drive] bench = true): a
 * position set-point received over the serial link and a telemetry frame
 * streamed back, for the first turns of a motor on the bench.
 *
 * Frames (pil_protocol.h's framing: sync, type, seq, len, payload, CRC-16):
 *   host -> target  PIL_T_SETPOINT  int32 target [encoder counts from the
 *                                   position at boot], |target| <= DRV_BENCH_TRAVEL
 *                   PIL_T_STOP      the outputs off (MOE = 0) until the next
 *                                   reset; the loop and the telemetry go on
 *   target -> host  PIL_S_TELEMETRY every DRV_TELEMETRY_EVERY-th tick:
 *                   tick u32, target i32, reference i32, count i32 (the
 *                   encoder since boot), current code i32 (the calibrated
 *                   zero at 0), u i32 (the command word), x_hat NX x i32
 *                   (relative to the reference), index count i32 (the
 *                   count at the encoder's last index edge, 0 before one or
 *                   without an index), index edges seen u32, flags u32: bits 0-15 the
 *                   telemetry frames not sent, 16-23 the set-points refused
 *                   (beyond the travel, a bad CRC or length; both saturate),
 *                   bit 31 the host sent STOP
 *
 * The reference follows the target at DRV_BENCH_SLEW_Q16 / 2^16 counts per
 * tick at most (rounded to whole counts); the loop regulates the encoder count
 * minus the reference, so the controller and its observer see the same words
 * as when regulating about the position at boot.
 *
 * Who runs what: the ADC interrupt takes the tick's reference
 * (bench_reference()); the control tick (PendSV) leaves a snapshot of its
 * words (bench_capture(), a few stores); the thread loop (bench_poll(), from
 * hal_idle()) reads set-points from the receive ring and turns a snapshot into
 * a frame in the transmit ring, which the UART interrupt sends.  No CRC and no
 * UART register in the tick.
 */
#ifndef TPGEN_BENCH_H
#define TPGEN_BENCH_H

#include <stdint.h>


/* Rings empty, the reference at 0, the UART's interrupt on (the UART is up). */
void bench_init(void);

/* The ADC interrupt, once per tick: the reference moved one slew step towards
 * the target; returns it [counts]. */
int32_t bench_reference(void);

/* The control tick's words, for the next telemetry frame (every
 * DRV_TELEMETRY_EVERY-th call; dropped when the last one is not sent yet). */
void bench_capture(uint32_t tick, int32_t count, int32_t code, int32_t u,
                   const int32_t *xhat, int32_t index_count, uint32_t index_seen);

/* The thread loop: set-points and STOP in, telemetry out. */
void bench_poll(void);

#endif /* TPGEN_BENCH_H */
