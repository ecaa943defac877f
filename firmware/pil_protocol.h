/*
 * pil_protocol.h - processor/hardware-in-the-loop frame protocol constants.
 *
 * Mirrored by tpgen/target/codec.py; tests/test_pil.py and
 * tests/test_protocol_v4.py check that both agree.
 * See firmware/README.md ("Frame protocol") for the byte layout.
 *
 * host -> target:  SYNC_H2T TYPE SEQ LEN payload[LEN] CRC_LO CRC_HI
 * target -> host:  SYNC_T2H STAT SEQ LEN payload[LEN] CRC_LO CRC_HI
 * CRC = CRC-16/CCITT-FALSE over TYPE|STAT .. last payload byte.
 */
#ifndef TPGEN_PIL_PROTOCOL_H
#define TPGEN_PIL_PROTOCOL_H

#define PIL_PROTO_VERSION 4 /* 4: a module with a TP observer (HELLO NY > 0):
                               STEP carries NY sensor words, OK u and x_hat;
                               3: HELLO on request (who the target is), a repeated
                               SEQ answered from the reply cache, cycles in OK,
                               STOP ends the session (2: STEP carries r after x) */

#define PIL_SYNC_H2T 0xA5u
#define PIL_SYNC_T2H 0x5Au

/* host -> target frame types */
#define PIL_T_STEP  0x01u /* payload: NX x int32 LE state x, then NR x int32 LE
                             reference r; with an observer (NY > 0) instead NY
                             x int32 LE raw sensor words y (encoder count, ADC
                             code); triggers one control_tick()               */
#define PIL_T_STOP  0x02u /* payload: none; target replies BYE and ends the
                             session (with semihosting: then exits)           */
#define PIL_T_HELLO 0x03u /* payload: none; target replies HELLO (same SEQ) and
                             starts a new session: controller re-initialised,
                             next STEP SEQ 0                                  */
#define PIL_T_SETPOINT 0x04u /* the drive's bench mode (bench.h): payload int32 LE
                                target [encoder counts]; no reply (the
                                telemetry carries the target)                */

/* target -> host status codes */
#define PIL_S_OK       0x00u /* payload: int32 LE u, then (NY > 0) NX x int32
                                LE x_hat, the estimate u was computed from,
                                then (HELLO flag PIL_FLAG_CYCLE_COUNTER) u32
                                cycles of the step (NY > 0: of the last
                                observe and step)                             */
#define PIL_S_HELLO    0x01u /* payload: see PIL_HELLO_* below                 */
#define PIL_S_BYE      0x02u /* payload: steps u32, rejected u32, replayed u32 */
#define PIL_S_EXIT     0x03u /* payload: status u32 (FW_EXIT_*), clock_hz u32,
                                clock_status u32, ticks u32: fw_exit() on a
                                build without semihosting (seq 0)            */
#define PIL_S_FAULT    0x04u /* payload: the fault record of fault.h, 11 u32
                                (magic, reason, CFSR, HFSR, MMFAR, BFAR, PC,
                                LR, xPSR, ticks, check): sent once at boot by
                                the drive HAL after a fault (seq 0)          */
#define PIL_S_TELEMETRY 0x05u /* the drive's bench mode (bench.h): tick u32,
                                target, reference, count, current code, u
                                i32, x_hat NX x i32, flags u32; seq counts
                                the frames sent (mod 256)                   */
#define PIL_S_ERR_CRC     0x80u /* payload: u32 detail = CRC received        */
#define PIL_S_ERR_SEQ     0x81u /* payload: u32 detail = SEQ expected        */
#define PIL_S_ERR_LEN     0x82u /* payload: u32 detail = LEN expected        */
#define PIL_S_ERR_TYPE    0x83u /* payload: u32 detail = TYPE received       */
#define PIL_S_ERR_SESSION 0x84u /* payload: u32 detail 0: STEP before HELLO  */

#define PIL_HEADER_BYTES 4u
#define PIL_CRC_BYTES    2u
#define PIL_MAX_PAYLOAD  255u
#define PIL_MAX_NAME     32u  /* longest module or board name in the HELLO  */
#define PIL_OK_BYTES        4u /* OK payload: u (NY > 0: + 4 NX, x_hat)      */
#define PIL_OK_CYCLES_BYTES 8u /* OK payload: u, cycles (NY > 0: + 4 NX)     */
#define PIL_BYE_BYTES      12u
#define PIL_REPLAY_DEPTH   16u /* replies kept: a STEP repeating one of the
                                  last 16 executed SEQs is answered again,
                                  the controller is not stepped twice       */

/* HELLO reply payload: byte offsets of its fixed part, then
 *   x_frac[NX] int8, r_frac[NR] int8, name_len u8, name, board_len u8, board */
#define PIL_HELLO_VERSION      0u  /* u8: PIL_PROTO_VERSION                     */
#define PIL_HELLO_NX           1u  /* u8                                         */
#define PIL_HELLO_NR           2u  /* u8: reference words per STEP              */
#define PIL_HELLO_FLAGS        3u  /* u8: PIL_FLAG_*                             */
#define PIL_HELLO_PERIOD       4u  /* u32: sample period [ns]                    */
#define PIL_HELLO_CLOCK_HZ     8u  /* u32: core clock in use, board_clock_hz()   */
#define PIL_HELLO_CLOCK_STATUS 12u /* u8: board_clock_status() (BOARD_CLOCK_*)   */
#define PIL_HELLO_U_FRAC       13u /* int8: frac bits of u                       */
#define PIL_HELLO_MODEL        14u /* u8[8]: model SHA-256, first 8 bytes        */
#define PIL_HELLO_NY           22u /* u8: sensor words per STEP (0: state words) */
#define PIL_HELLO_FIXED        23u /* bytes before x_frac[]                      */
#define PIL_MODEL_HASH_BYTES   8u

#define PIL_FLAG_HOST_CLOCKED  0x01u /* one tick per STEP                          */
#define PIL_FLAG_CYCLE_COUNTER 0x02u /* the DWT cycle counter runs: OK has cycles  */
#define PIL_FLAG_EXIT_ON_STOP  0x04u /* the firmware exits after BYE (semihosting) */

#endif /* TPGEN_PIL_PROTOCOL_H */
