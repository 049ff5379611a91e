/* fp_protocol.c - framing, CRC, COBS, message layouts (firmware_protocol/SPEC.md). C99, no malloc, no float. */
#include "fp_protocol.h"

#include <string.h>

static const uint16_t crc_table[256] = {
    0x0000, 0x1021, 0x2042, 0x3063, 0x4084, 0x50A5, 0x60C6, 0x70E7,
    0x8108, 0x9129, 0xA14A, 0xB16B, 0xC18C, 0xD1AD, 0xE1CE, 0xF1EF,
    0x1231, 0x0210, 0x3273, 0x2252, 0x52B5, 0x4294, 0x72F7, 0x62D6,
    0x9339, 0x8318, 0xB37B, 0xA35A, 0xD3BD, 0xC39C, 0xF3FF, 0xE3DE,
    0x2462, 0x3443, 0x0420, 0x1401, 0x64E6, 0x74C7, 0x44A4, 0x5485,
    0xA56A, 0xB54B, 0x8528, 0x9509, 0xE5EE, 0xF5CF, 0xC5AC, 0xD58D,
    0x3653, 0x2672, 0x1611, 0x0630, 0x76D7, 0x66F6, 0x5695, 0x46B4,
    0xB75B, 0xA77A, 0x9719, 0x8738, 0xF7DF, 0xE7FE, 0xD79D, 0xC7BC,
    0x48C4, 0x58E5, 0x6886, 0x78A7, 0x0840, 0x1861, 0x2802, 0x3823,
    0xC9CC, 0xD9ED, 0xE98E, 0xF9AF, 0x8948, 0x9969, 0xA90A, 0xB92B,
    0x5AF5, 0x4AD4, 0x7AB7, 0x6A96, 0x1A71, 0x0A50, 0x3A33, 0x2A12,
    0xDBFD, 0xCBDC, 0xFBBF, 0xEB9E, 0x9B79, 0x8B58, 0xBB3B, 0xAB1A,
    0x6CA6, 0x7C87, 0x4CE4, 0x5CC5, 0x2C22, 0x3C03, 0x0C60, 0x1C41,
    0xEDAE, 0xFD8F, 0xCDEC, 0xDDCD, 0xAD2A, 0xBD0B, 0x8D68, 0x9D49,
    0x7E97, 0x6EB6, 0x5ED5, 0x4EF4, 0x3E13, 0x2E32, 0x1E51, 0x0E70,
    0xFF9F, 0xEFBE, 0xDFDD, 0xCFFC, 0xBF1B, 0xAF3A, 0x9F59, 0x8F78,
    0x9188, 0x81A9, 0xB1CA, 0xA1EB, 0xD10C, 0xC12D, 0xF14E, 0xE16F,
    0x1080, 0x00A1, 0x30C2, 0x20E3, 0x5004, 0x4025, 0x7046, 0x6067,
    0x83B9, 0x9398, 0xA3FB, 0xB3DA, 0xC33D, 0xD31C, 0xE37F, 0xF35E,
    0x02B1, 0x1290, 0x22F3, 0x32D2, 0x4235, 0x5214, 0x6277, 0x7256,
    0xB5EA, 0xA5CB, 0x95A8, 0x8589, 0xF56E, 0xE54F, 0xD52C, 0xC50D,
    0x34E2, 0x24C3, 0x14A0, 0x0481, 0x7466, 0x6447, 0x5424, 0x4405,
    0xA7DB, 0xB7FA, 0x8799, 0x97B8, 0xE75F, 0xF77E, 0xC71D, 0xD73C,
    0x26D3, 0x36F2, 0x0691, 0x16B0, 0x6657, 0x7676, 0x4615, 0x5634,
    0xD94C, 0xC96D, 0xF90E, 0xE92F, 0x99C8, 0x89E9, 0xB98A, 0xA9AB,
    0x5844, 0x4865, 0x7806, 0x6827, 0x18C0, 0x08E1, 0x3882, 0x28A3,
    0xCB7D, 0xDB5C, 0xEB3F, 0xFB1E, 0x8BF9, 0x9BD8, 0xABBB, 0xBB9A,
    0x4A75, 0x5A54, 0x6A37, 0x7A16, 0x0AF1, 0x1AD0, 0x2AB3, 0x3A92,
    0xFD2E, 0xED0F, 0xDD6C, 0xCD4D, 0xBDAA, 0xAD8B, 0x9DE8, 0x8DC9,
    0x7C26, 0x6C07, 0x5C64, 0x4C45, 0x3CA2, 0x2C83, 0x1CE0, 0x0CC1,
    0xEF1F, 0xFF3E, 0xCF5D, 0xDF7C, 0xAF9B, 0xBFBA, 0x8FD9, 0x9FF8,
    0x6E17, 0x7E36, 0x4E55, 0x5E74, 0x2E93, 0x3EB2, 0x0ED1, 0x1EF0,
};

uint16_t fp_crc16(uint16_t crc, const uint8_t *data, size_t len)
{
    size_t i;
    for (i = 0; i < len; i++) {
        crc = (uint16_t)((crc << 8) ^ crc_table[((crc >> 8) ^ data[i]) & 0xFFu]);
    }
    return crc;
}

/* CRC-32C, reflected, four bits at a time: crc32c_nibble[n] is the remainder of nibble n. */
static const uint32_t crc32c_nibble[16] = {
    0x00000000ul, 0x105EC76Ful, 0x20BD8EDEul, 0x30E349B1ul, 0x417B1DBCul, 0x5125DAD3ul, 0x61C69362ul, 0x7198540Dul,
    0x82F63B78ul, 0x92A8FC17ul, 0xA24BB5A6ul, 0xB21572C9ul, 0xC38D26C4ul, 0xD3D3E1ABul, 0xE330A81Aul, 0xF36E6F75ul,
};

uint32_t fp_crc32c(uint32_t crc, const uint8_t *data, size_t len)
{
    size_t i;
    crc ^= 0xFFFFFFFFul;
    for (i = 0; i < len; i++) {
        crc ^= data[i];
        crc = (crc >> 4) ^ crc32c_nibble[crc & 0x0Fu];
        crc = (crc >> 4) ^ crc32c_nibble[crc & 0x0Fu];
    }
    return crc ^ 0xFFFFFFFFul;
}

/* Check bytes of a frame of this type: CRC-16 for Hello (frozen), CRC-32C for every other type. */
static size_t check_len(uint8_t type) { return type == FP_HELLO ? FP_HELLO_CRC_LEN : FP_CRC_LEN; }

size_t fp_cobs_encode(const uint8_t *in, size_t len, uint8_t *out)
{
    size_t code_pos = 0, o = 1, i;
    uint8_t code = 1;
    for (i = 0; i < len; i++) {
        if (in[i] == 0) {
            out[code_pos] = code;
            code_pos = o++;
            code = 1;
        } else {
            out[o++] = in[i];
            code++;
            /* len <= 253 in this protocol, so a block never reaches 254 data bytes */
        }
    }
    out[code_pos] = code;
    return o;
}

int fp_payload_len(uint8_t type)
{
    switch (type) {
    case FP_HELLO: return FP_LEN_HELLO;
    case FP_ACK: return FP_LEN_ACK;
    case FP_PING: return FP_LEN_PING;
    case FP_PONG: return FP_LEN_PONG;
    case FP_CONFIG: return FP_LEN_CONFIG;
    case FP_ARM: return FP_LEN_ARM;
    case FP_DISARM: return FP_LEN_DISARM;
    case FP_TORQUE_COMMAND: return FP_LEN_TORQUE_COMMAND;
    case FP_TELEMETRY: return FP_LEN_TELEMETRY;
    case FP_FAULT_REPORT: return FP_LEN_FAULT_REPORT;
    case FP_MCU_STATS: return FP_LEN_MCU_STATS;
    default: return -1;
    }
}

/* little-endian put/get */
static uint8_t *put16(uint8_t *p, uint16_t v)
{
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
    return p + 2;
}
static uint8_t *put32(uint8_t *p, uint32_t v)
{
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
    p[2] = (uint8_t)(v >> 16);
    p[3] = (uint8_t)(v >> 24);
    return p + 4;
}
static uint8_t *put64(uint8_t *p, uint64_t v)
{
    p = put32(p, (uint32_t)v);
    return put32(p, (uint32_t)(v >> 32));
}
static uint16_t get16(const uint8_t *p) { return (uint16_t)(p[0] | (p[1] << 8)); }
static uint32_t get32(const uint8_t *p)
{
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24);
}
static uint64_t get64(const uint8_t *p) { return (uint64_t)get32(p) | ((uint64_t)get32(p + 4) << 32); }
/* two's complement conversions without implementation-defined casts of out-of-range values */
static int16_t s16(uint16_t v) { return v >= 0x8000u ? (int16_t)(-(int32_t)(0x10000ul - v)) : (int16_t)v; }
static int32_t s32(uint32_t v)
{
    return v >= 0x80000000ul ? (int32_t)(-(int32_t)(0xFFFFFFFFul - v) - 1) : (int32_t)v;
}

static size_t pack_payload(const fp_msg_t *m, uint8_t *p0)
{
    uint8_t *p = p0;
    int k;
    switch (m->type) {
    case FP_HELLO:
        *p++ = m->u.hello.protocol_version;
        p = put32(p, m->u.hello.firmware_id);
        p = put32(p, m->u.hello.schema_hash);
        break;
    case FP_ACK:
        *p++ = m->u.ack.acked_type;
        p = put16(p, m->u.ack.acked_seq);
        *p++ = m->u.ack.status;
        break;
    case FP_PING: p = put64(p, m->u.ping.host_time_us); break;
    case FP_PONG:
        p = put64(p, m->u.pong.host_time_us);
        p = put32(p, m->u.pong.mcu_rx_us);
        p = put32(p, m->u.pong.mcu_tx_us);
        break;
    case FP_CONFIG:
        p = put16(p, m->u.config.watchdog_ms);
        p = put16(p, m->u.config.torque_limit_mnm);
        p = put16(p, m->u.config.telemetry_hz);
        break;
    case FP_ARM:
    case FP_DISARM: break;
    case FP_TORQUE_COMMAND:
        for (k = 0; k < 4; k++) p = put16(p, (uint16_t)m->u.torque_command.torque_mnm[k]);
        *p++ = (uint8_t)(m->u.torque_command.enable & 1u);
        break;
    case FP_TELEMETRY:
        p = put32(p, m->u.telemetry.mcu_time_us);
        for (k = 0; k < 4; k++) p = put32(p, (uint32_t)m->u.telemetry.encoder_counts[k]);
        for (k = 0; k < 3; k++) p = put16(p, (uint16_t)m->u.telemetry.gyro_raw[k]);
        for (k = 0; k < 3; k++) p = put16(p, (uint16_t)m->u.telemetry.accel_raw[k]);
        p = put16(p, m->u.telemetry.status);
        p = put16(p, m->u.telemetry.faults);
        p = put16(p, m->u.telemetry.last_cmd_seq);
        break;
    case FP_FAULT_REPORT:
        p = put16(p, m->u.fault_report.fault);
        p = put16(p, m->u.fault_report.faults);
        p = put32(p, m->u.fault_report.mcu_time_us);
        p = put32(p, m->u.fault_report.detail);
        break;
    case FP_MCU_STATS:
        p = put32(p, m->u.mcu_stats.rx_frames);
        p = put16(p, m->u.mcu_stats.crc_errors);
        p = put16(p, m->u.mcu_stats.framing_errors);
        p = put16(p, m->u.mcu_stats.length_errors);
        p = put16(p, m->u.mcu_stats.version_errors);
        p = put16(p, m->u.mcu_stats.unknown_type);
        p = put16(p, m->u.mcu_stats.seq_lost);
        p = put16(p, m->u.mcu_stats.tx_overflows);
        p = put16(p, m->u.mcu_stats.watchdog_trips);
        break;
    default: break;
    }
    return (size_t)(p - p0);
}

static void unpack_payload(fp_msg_t *m, const uint8_t *p)
{
    int k;
    switch (m->type) {
    case FP_HELLO:
        m->u.hello.protocol_version = p[0];
        m->u.hello.firmware_id = get32(p + 1);
        m->u.hello.schema_hash = get32(p + 5);
        break;
    case FP_ACK:
        m->u.ack.acked_type = p[0];
        m->u.ack.acked_seq = get16(p + 1);
        m->u.ack.status = p[3];
        break;
    case FP_PING: m->u.ping.host_time_us = get64(p); break;
    case FP_PONG:
        m->u.pong.host_time_us = get64(p);
        m->u.pong.mcu_rx_us = get32(p + 8);
        m->u.pong.mcu_tx_us = get32(p + 12);
        break;
    case FP_CONFIG:
        m->u.config.watchdog_ms = get16(p);
        m->u.config.torque_limit_mnm = get16(p + 2);
        m->u.config.telemetry_hz = get16(p + 4);
        break;
    case FP_TORQUE_COMMAND:
        for (k = 0; k < 4; k++) m->u.torque_command.torque_mnm[k] = s16(get16(p + 2 * k));
        m->u.torque_command.enable = (uint8_t)(p[8] & 1u);
        break;
    case FP_TELEMETRY:
        m->u.telemetry.mcu_time_us = get32(p);
        for (k = 0; k < 4; k++) m->u.telemetry.encoder_counts[k] = s32(get32(p + 4 + 4 * k));
        for (k = 0; k < 3; k++) m->u.telemetry.gyro_raw[k] = s16(get16(p + 20 + 2 * k));
        for (k = 0; k < 3; k++) m->u.telemetry.accel_raw[k] = s16(get16(p + 26 + 2 * k));
        m->u.telemetry.status = get16(p + 32);
        m->u.telemetry.faults = get16(p + 34);
        m->u.telemetry.last_cmd_seq = get16(p + 36);
        break;
    case FP_FAULT_REPORT:
        m->u.fault_report.fault = get16(p);
        m->u.fault_report.faults = get16(p + 2);
        m->u.fault_report.mcu_time_us = get32(p + 4);
        m->u.fault_report.detail = get32(p + 8);
        break;
    case FP_MCU_STATS:
        m->u.mcu_stats.rx_frames = get32(p);
        for (k = 0; k < 8; k++) {
            uint16_t v = get16(p + 4 + 2 * k);
            switch (k) {
            case 0: m->u.mcu_stats.crc_errors = v; break;
            case 1: m->u.mcu_stats.framing_errors = v; break;
            case 2: m->u.mcu_stats.length_errors = v; break;
            case 3: m->u.mcu_stats.version_errors = v; break;
            case 4: m->u.mcu_stats.unknown_type = v; break;
            case 5: m->u.mcu_stats.seq_lost = v; break;
            case 6: m->u.mcu_stats.tx_overflows = v; break;
            default: m->u.mcu_stats.watchdog_trips = v; break;
            }
        }
        break;
    default: break; /* FP_ARM, FP_DISARM: no payload */
    }
}

size_t fp_encode(const fp_msg_t *msg, uint8_t *out, size_t cap)
{
    uint8_t raw[FP_MAX_RAW];
    int plen = fp_payload_len(msg->type);
    size_t n, nc = check_len(msg->type);
    if (plen < 0 || cap < (size_t)plen + FP_HEADER_LEN + nc + 3u) return 0;
    raw[0] = (uint8_t)FP_PROTOCOL_VERSION;
    raw[1] = msg->type;
    raw[2] = (uint8_t)plen;
    put16(raw + 3, msg->seq);
    n = FP_HEADER_LEN + pack_payload(msg, raw + FP_HEADER_LEN);
    if (nc == FP_HELLO_CRC_LEN) {
        put16(raw + n, fp_crc16(0xFFFFu, raw, n));
    } else {
        put32(raw + n, fp_crc32c(0u, raw, n));
    }
    n += nc;
    out[0] = 0;
    n = 1u + fp_cobs_encode(raw, n, out + 1);
    out[n++] = 0;
    return n;
}

size_t fp_encoder_encode(fp_encoder_t *enc, fp_msg_t *msg, uint8_t *out, size_t cap)
{
    size_t n;
    msg->seq = enc->next_seq;
    n = fp_encode(msg, out, cap);
    if (n) enc->next_seq = (uint16_t)(enc->next_seq + 1u);
    return n;
}

void fp_decoder_init(fp_decoder_t *d)
{
    memset(d, 0, sizeof *d);
}

static void drop(fp_decoder_t *d)
{
    d->counters.bytes_dropped += d->chunk_len;
    d->counters.resyncs++;
}

static void restart_chunk(fp_decoder_t *d)
{
    d->n = 0;
    d->block_left = 0;
    d->pending_zero = 0;
    d->discarding = 0;
    d->chunk_len = 0;
}

void fp_decoder_reset(fp_decoder_t *d)
{
    if (d->chunk_len && !d->discarding) drop(d);
    restart_chunk(d);
    d->have_seq = 0;
}

/* A delimiter arrived after a non-empty, not overlong chunk: validate it. */
static int finish(fp_decoder_t *d, fp_msg_t *out)
{
    fp_counters_t *c = &d->counters;
    const uint8_t *r = d->buf;
    uint8_t n = d->n;
    int plen, check_ok;
    size_t nc;
    uint16_t seq;
    if (d->block_left != 0) { /* the last block is cut short: invalid COBS */
        c->framing_errors++;
        drop(d);
        return 0;
    }
    if (n < FP_HEADER_LEN + FP_HELLO_CRC_LEN) {
        c->length_errors++;
        drop(d);
        return 0;
    }
    nc = check_len(r[1]); /* the check is chosen by the type byte */
    if (n < FP_HEADER_LEN + nc) {
        c->length_errors++;
        drop(d);
        return 0;
    }
    if (nc == FP_HELLO_CRC_LEN) {
        check_ok = fp_crc16(0xFFFFu, r, (size_t)n - nc) == get16(r + n - nc);
    } else {
        check_ok = fp_crc32c(0u, r, (size_t)n - nc) == get32(r + n - nc);
    }
    if (!check_ok) {
        c->crc_errors++;
        drop(d);
        return 0;
    }
    if ((size_t)r[2] != (size_t)n - FP_HEADER_LEN - nc) {
        c->length_errors++;
        drop(d);
        return 0;
    }
    plen = fp_payload_len(r[1]);
    if (r[0] != FP_PROTOCOL_VERSION && r[1] != FP_HELLO) {
        c->version_errors++;
        drop(d);
        return 0;
    }
    if (plen < 0) {
        c->unknown_type++;
        drop(d);
        return 0;
    }
    if (r[2] != (uint8_t)plen) {
        c->length_errors++;
        drop(d);
        return 0;
    }
    seq = get16(r + 3);
    out->version = r[0];
    out->type = r[1];
    out->seq = seq;
    unpack_payload(out, r + FP_HEADER_LEN);
    if (d->have_seq) {
        uint16_t gap = (uint16_t)(seq - d->last_seq - 1u);
        if (gap < 0x8000u) c->seq_lost += gap;
    }
    d->have_seq = 1;
    d->last_seq = seq;
    c->frames++;
    return 1;
}

int fp_decoder_push(fp_decoder_t *d, uint8_t byte, fp_msg_t *out)
{
    int got = 0;
    d->counters.bytes_in++;
    if (byte == 0) {
        if (d->discarding) {
            /* already counted when the chunk overflowed */
        } else if (d->chunk_len) {
            got = finish(d, out);
        }
        restart_chunk(d);
        return got;
    }
    if (d->discarding) {
        d->counters.bytes_dropped++;
        return 0;
    }
    d->chunk_len++;
    if (d->chunk_len > FP_MAX_ENCODED) {
        d->counters.length_errors++;
        drop(d);
        d->discarding = 1;
        return 0;
    }
    if (d->block_left == 0) { /* a code byte */
        if (d->pending_zero) d->buf[d->n++] = 0;
        d->block_left = (uint8_t)(byte - 1u);
        d->pending_zero = (uint8_t)(byte != 0xFFu);
    } else {
        d->buf[d->n++] = byte;
        d->block_left--;
    }
    return 0;
}
