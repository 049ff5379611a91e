/*
 * fp_protocol.h - the Jetson <-> STM32 serial protocol (firmware_protocol/SPEC.md), C99.
 *
 * Frame on the wire: 0x00 | COBS( header(5) | payload(N) | check ) | 0x00
 *   header: version u8, type u8, payload length u8, seq u16 (little-endian)
 *   check:  CRC-32C (Castagnoli, reflected poly 0x82F63B78, init and final xor 0xFFFFFFFF) over
 *           header+payload, u32 little-endian; a Hello frame (type 0x01, frozen for all versions) has
 *           CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no final xor), u16 little-endian.
 *
 * No malloc, no floating point, no library calls beyond <stdint.h>/<stddef.h>/<string.h>.
 * The decoder takes one byte at a time (UART RX ISR or a DMA ring-buffer drain loop); all its state,
 * including the frame buffer (FP_MAX_RAW bytes), lives in an fp_decoder_t the caller allocates statically.
 */
#ifndef FP_PROTOCOL_H
#define FP_PROTOCOL_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define FP_PROTOCOL_VERSION 2u
/* CRC-32 (zlib) of the schema text (python -m firmware_protocol schema); carried in Hello. */
#define FP_SCHEMA_HASH 0xAE385576ul

#define FP_HEADER_LEN 5u
#define FP_CRC_LEN 4u       /* CRC-32C: every frame but Hello */
#define FP_HELLO_CRC_LEN 2u /* CRC-16: Hello frames */
#define FP_MAX_PAYLOAD 64u
#define FP_MAX_RAW (FP_HEADER_LEN + FP_MAX_PAYLOAD + FP_CRC_LEN) /* 73 */
#define FP_MAX_ENCODED (FP_MAX_RAW + 1u)                      /* 74: COBS adds one byte below 254 */
#define FP_MAX_FRAME (FP_MAX_ENCODED + 2u)                    /* 76: with both 0x00 delimiters */

/* Message type ids (SPEC.md section 5) */
enum {
    FP_HELLO = 0x01,
    FP_ACK = 0x02,
    FP_PING = 0x03,
    FP_PONG = 0x04,
    FP_CONFIG = 0x05,
    FP_ARM = 0x06,
    FP_DISARM = 0x07,
    FP_TORQUE_COMMAND = 0x10,
    FP_TELEMETRY = 0x20,
    FP_FAULT_REPORT = 0x21,
    FP_MCU_STATS = 0x22
};

/* Payload lengths, fixed per type */
enum {
    FP_LEN_HELLO = 9,
    FP_LEN_ACK = 4,
    FP_LEN_PING = 8,
    FP_LEN_PONG = 16,
    FP_LEN_CONFIG = 6,
    FP_LEN_ARM = 0,
    FP_LEN_DISARM = 0,
    FP_LEN_TORQUE_COMMAND = 9,
    FP_LEN_TELEMETRY = 38,
    FP_LEN_FAULT_REPORT = 12,
    FP_LEN_MCU_STATS = 20
};

/* Telemetry.status bits */
#define FP_STATUS_ARMED (1u << 0)
#define FP_STATUS_ENABLED (1u << 1)
#define FP_STATUS_HELLO_OK (1u << 2)
#define FP_STATUS_FAULT (1u << 3)
#define FP_STATUS_CMD_TIMEOUT (1u << 4)
#define FP_STATUS_TORQUE_LIMITED (1u << 5)

/* Fault bits (Telemetry.faults, FaultReport) */
#define FP_FAULT_WATCHDOG (1u << 0)
#define FP_FAULT_OVERCURRENT (1u << 1)
#define FP_FAULT_IMU (1u << 2)
#define FP_FAULT_ENCODER (1u << 3)
#define FP_FAULT_UNDERVOLTAGE (1u << 4)
#define FP_FAULT_RX_OVERRUN (1u << 5)
#define FP_FAULT_VERSION (1u << 6)
/* faults that disarm (every one except RX_OVERRUN, which is only reported) */
#define FP_FAULTS_DISARMING (FP_FAULT_WATCHDOG | FP_FAULT_OVERCURRENT | FP_FAULT_IMU | FP_FAULT_ENCODER | \
                             FP_FAULT_UNDERVOLTAGE | FP_FAULT_VERSION)

/* Ack.status */
enum {
    FP_ACK_OK = 0,
    FP_ACK_REFUSED_NO_HELLO = 1,
    FP_ACK_REFUSED_VERSION = 2,
    FP_ACK_REFUSED_FAULT = 3,
    FP_ACK_REFUSED_ARMED = 4,
    FP_ACK_OUT_OF_RANGE = 5
};

/* Config ranges and power-on defaults */
#define FP_WATCHDOG_MS_MIN 10u
#define FP_WATCHDOG_MS_MAX 1000u
#define FP_WATCHDOG_MS_DEFAULT 100u
#define FP_TORQUE_LIMIT_MNM_MAX 32767u
#define FP_TORQUE_LIMIT_MNM_DEFAULT 2000u
#define FP_TELEMETRY_HZ_MIN 1u
#define FP_TELEMETRY_HZ_MAX 1000u
#define FP_TELEMETRY_HZ_DEFAULT 200u
#define FP_STATS_PERIOD_MS 1000u

typedef struct {
    uint8_t protocol_version;
    uint32_t firmware_id;
    uint32_t schema_hash;
} fp_hello_t;

typedef struct {
    uint8_t acked_type;
    uint16_t acked_seq;
    uint8_t status;
} fp_ack_t;

typedef struct {
    uint64_t host_time_us;
} fp_ping_t;

typedef struct {
    uint64_t host_time_us;
    uint32_t mcu_rx_us;
    uint32_t mcu_tx_us;
} fp_pong_t;

typedef struct {
    uint16_t watchdog_ms;
    uint16_t torque_limit_mnm;
    uint16_t telemetry_hz;
} fp_config_t;

typedef struct {
    int16_t torque_mnm[4]; /* front-left, rear-left, front-right, rear-right; 1 mN*m per LSB */
    uint8_t enable;        /* bit 0; bits 1-7 reserved (sent 0, ignored) */
} fp_torque_command_t;

typedef struct {
    uint32_t mcu_time_us;
    int32_t encoder_counts[4];
    int16_t gyro_raw[3];
    int16_t accel_raw[3];
    uint16_t status;
    uint16_t faults;
    uint16_t last_cmd_seq;
} fp_telemetry_t;

typedef struct {
    uint16_t fault;
    uint16_t faults;
    uint32_t mcu_time_us;
    uint32_t detail;
} fp_fault_report_t;

typedef struct {
    uint32_t rx_frames;
    uint16_t crc_errors;
    uint16_t framing_errors;
    uint16_t length_errors;
    uint16_t version_errors;
    uint16_t unknown_type;
    uint16_t seq_lost;
    uint16_t tx_overflows;
    uint16_t watchdog_trips;
} fp_mcu_stats_t;

typedef struct {
    uint8_t type;    /* FP_HELLO ... */
    uint8_t version; /* header version (decoded frames); the encoder always sends FP_PROTOCOL_VERSION */
    uint16_t seq;
    union {
        fp_hello_t hello;
        fp_ack_t ack;
        fp_ping_t ping;
        fp_pong_t pong;
        fp_config_t config;
        fp_torque_command_t torque_command;
        fp_telemetry_t telemetry;
        fp_fault_report_t fault_report;
        fp_mcu_stats_t mcu_stats;
    } u;
} fp_msg_t;

/* CRC-16/CCITT-FALSE (the check of Hello frames); fp_crc16(0xFFFF, "123456789", 9) == 0x29B1 */
uint16_t fp_crc16(uint16_t crc, const uint8_t *data, size_t len);

/* CRC-32C (the check of every other frame); crc: 0 to start, or a previous result to continue.
 * fp_crc32c(0, "123456789", 9) == 0xE3069283. A 64-byte table, two lookups per byte. */
uint32_t fp_crc32c(uint32_t crc, const uint8_t *data, size_t len);

/* COBS-encode len bytes (len <= 253) into out (len + 1 bytes, no 0x00). Returns the encoded length. */
size_t fp_cobs_encode(const uint8_t *in, size_t len, uint8_t *out);

/* Payload length of a type id, or -1 for an unknown type. */
int fp_payload_len(uint8_t type);

/* Encode one message as a complete frame (both delimiters) into out. Returns its length (at most
 * FP_MAX_FRAME), or 0 if the type is unknown or cap is too small. */
size_t fp_encode(const fp_msg_t *msg, uint8_t *out, size_t cap);

/* Encoder with a sequence counter: stamps msg->seq = next seq, encodes, advances. */
typedef struct {
    uint16_t next_seq;
} fp_encoder_t;
size_t fp_encoder_encode(fp_encoder_t *enc, fp_msg_t *msg, uint8_t *out, size_t cap);

/* Receive-side counters (SPEC.md section 9); same meaning as the Python DecoderCounters. */
typedef struct {
    uint32_t bytes_in;
    uint32_t frames;
    uint32_t crc_errors;
    uint32_t framing_errors;
    uint32_t length_errors;
    uint32_t version_errors;
    uint32_t unknown_type;
    uint32_t bytes_dropped;
    uint32_t resyncs;
    uint32_t seq_lost;
} fp_counters_t;

typedef struct {
    uint8_t buf[FP_MAX_RAW];
    uint8_t n;            /* raw (decoded) bytes in buf */
    uint8_t block_left;   /* bytes left in the current COBS block; 0: the next byte is a code byte */
    uint8_t pending_zero; /* the previous block ended with an implicit 0x00 (emitted if another block follows) */
    uint8_t discarding;   /* chunk too long: drop everything up to the next 0x00 */
    uint32_t chunk_len;   /* encoded bytes since the last delimiter */
    uint8_t have_seq;
    uint16_t last_seq;
    fp_counters_t counters;
} fp_decoder_t;

void fp_decoder_init(fp_decoder_t *d);
/* Forget a partial frame and the sequence history; keeps counters. */
void fp_decoder_reset(fp_decoder_t *d);
/* Push one received byte. Returns 1 and fills *out when it completed a valid frame, else 0. Never fails. */
int fp_decoder_push(fp_decoder_t *d, uint8_t byte, fp_msg_t *out);

#ifdef __cplusplus
}
#endif
#endif /* FP_PROTOCOL_H */
