/*
 * bridge.h - the plant bridge of the emulated board (boards/qemu, USART2): sensors in, PWM duties out.
 *
 * Frames have the header and framing of firmware_protocol/SPEC.md §3-§4 (version, type, length, seq, payload,
 * check; COBS between 0x00 delimiters), built with fp_cobs_encode of fp_protocol.c; the check is the
 * CRC-16/CCITT-FALSE of Hello frames (fp_crc16), little-endian, whatever the host protocol's check is. The types
 * 0x30-0x3F are not part of the host protocol (SPEC.md §5): they never appear on the link to the host. The
 * Python side is hil_mock/bridge.py. All fields little-endian except the MPU6050 register image (as the chip
 * sends it: big-endian words).
 *
 *   0x30 Sensors  plant -> MCU  25 B: u16 encoder_cnt[4] (TIMx_CNT as wired), u8 mpu[14] (ACCEL_XOUT_H ..
 *                               GYRO_ZOUT_L), u16 supply_mv, u8 flags (bit 0: the MPU6050 answers)
 *   0x31 Drive    MCU -> plant   9 B: i16 duty[4] (1/10000 of the period, sign = direction pin), u8 flags
 *                               (bit 0: drivers enabled)
 *   0x32 I2cWrite MCU -> plant   3 B: u8 device address, u8 register, u8 value
 *   0x34 Sample   MCU -> plant   0 B: sample the sensors now and answer with Sensors (same seq)
 *   0x35 Route    plant -> MCU   1 B: u8 flags, bit 0: the plant writes each Sensors frame into the file
 *                               "sensors.bin" of QEMU's working directory, read by semihosting; bit 1: it
 *                               appends the host's bytes to the file "link.bin" instead of sending them on
 *                               USART1 (read by semihosting from the main loop); bit 2: the firmware
 *                               writes its bytes, each frame in one SYS_WRITE, into the FIFOs
 *                               "link_tx.fifo" (to the host) and "bridge_tx.fifo" (to the plant)
 *                 MCU -> plant   1 B: the same flags, those in effect (the answer to every Route)
 *   0x33 Boot     MCU -> plant  20 B: u32 firmware_id, u32 kt (µN·m/A), u32 winding resistance (mΩ),
 *                               u16 gear ratio x100, u16 encoder counts per wheel revolution, u16 duty_max,
 *                               u8 motor_neg (bit k: MOTOR_SIGN[k] is -1), u8 encoder_neg (ENCODER_SIGN)
 */
#ifndef FW_BRIDGE_H
#define FW_BRIDGE_H

#include <stddef.h>
#include <stdint.h>

#include "fp_protocol.h"

#define BR_SENSORS 0x30u
#define BR_DRIVE 0x31u
#define BR_I2C_WRITE 0x32u
#define BR_BOOT 0x33u
#define BR_SAMPLE 0x34u
#define BR_ROUTE 0x35u
#define BR_LEN_SENSORS 25u
#define BR_LEN_DRIVE 9u
#define BR_LEN_I2C_WRITE 3u
#define BR_LEN_BOOT 20u
#define BR_LEN_SAMPLE 0u
#define BR_LEN_ROUTE 1u
#define BR_SENSORS_FRAME_LEN (FP_HEADER_LEN + BR_LEN_SENSORS + BR_CHECK_LEN + 3u) /* 35, fixed */
#define BR_MAX_PAYLOAD 25u
#define BR_CHECK_LEN 2u
#define BR_MAX_RAW (FP_HEADER_LEN + BR_MAX_PAYLOAD + BR_CHECK_LEN)
#define BR_MAX_FRAME (BR_MAX_RAW + 3u)

typedef struct {
    uint8_t type;
    uint8_t len;
    uint16_t seq;
    uint8_t payload[BR_MAX_PAYLOAD];
} br_frame_t;

typedef struct {
    uint8_t enc[BR_MAX_RAW + 1u]; /* COBS bytes since the last 0x00 */
    uint8_t n;
    uint8_t overflow;
    uint32_t frames, errors;
} br_decoder_t;

/* Payload length of a bridge type, or -1. */
int br_payload_len(uint8_t type);
/* One complete frame with both delimiters into out (cap >= BR_MAX_FRAME); returns its length, 0 on error. */
size_t br_encode(uint8_t type, uint16_t seq, const uint8_t *payload, uint8_t len, uint8_t *out, size_t cap);
void br_decoder_init(br_decoder_t *d);
/* Push one byte; 1 and *out when a valid frame completed. */
int br_decoder_push(br_decoder_t *d, uint8_t byte, br_frame_t *out);

static inline void br_put16(uint8_t *p, uint16_t v)
{
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
}
static inline void br_put32(uint8_t *p, uint32_t v)
{
    br_put16(p, (uint16_t)v);
    br_put16(p + 2, (uint16_t)(v >> 16));
}
static inline uint16_t br_get16(const uint8_t *p) { return (uint16_t)(p[0] | ((uint16_t)p[1] << 8)); }

#endif /* FW_BRIDGE_H */
