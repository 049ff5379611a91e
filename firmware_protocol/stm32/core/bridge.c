/* bridge.c - codec of the plant bridge; see bridge.h. */
#include "bridge.h"

#include <string.h>

int br_payload_len(uint8_t type)
{
    switch (type) {
    case BR_SENSORS: return (int)BR_LEN_SENSORS;
    case BR_DRIVE: return (int)BR_LEN_DRIVE;
    case BR_I2C_WRITE: return (int)BR_LEN_I2C_WRITE;
    case BR_BOOT: return (int)BR_LEN_BOOT;
    case BR_SAMPLE: return (int)BR_LEN_SAMPLE;
    case BR_ROUTE: return (int)BR_LEN_ROUTE;
    default: return -1;
    }
}

size_t br_encode(uint8_t type, uint16_t seq, const uint8_t *payload, uint8_t len, uint8_t *out, size_t cap)
{
    uint8_t raw[BR_MAX_RAW];
    uint16_t crc;
    size_t n, rawlen = FP_HEADER_LEN + (size_t)len + BR_CHECK_LEN;
    if (br_payload_len(type) != (int)len || cap < rawlen + 3u) return 0;
    raw[0] = (uint8_t)FP_PROTOCOL_VERSION;
    raw[1] = type;
    raw[2] = len;
    br_put16(&raw[3], seq);
    if (len != 0u) memcpy(&raw[FP_HEADER_LEN], payload, len);
    crc = fp_crc16(0xFFFFu, raw, FP_HEADER_LEN + (size_t)len);
    br_put16(&raw[FP_HEADER_LEN + len], crc);
    out[0] = 0;
    n = fp_cobs_encode(raw, rawlen, &out[1]);
    out[1 + n] = 0;
    return n + 2u;
}

void br_decoder_init(br_decoder_t *d) { memset(d, 0, sizeof *d); }

static int decode_chunk(const uint8_t *enc, size_t n, br_frame_t *out)
{
    uint8_t raw[BR_MAX_RAW];
    size_t i = 0, r = 0;
    int len;
    while (i < n) {
        uint8_t code = enc[i++];
        size_t k;
        if (code == 0u || i + code - 1u > n) return 0;
        for (k = 1; k < code; k++) {
            if (r >= sizeof raw) return 0;
            raw[r++] = enc[i++];
        }
        if (code != 0xFFu && i < n) {
            if (r >= sizeof raw) return 0;
            raw[r++] = 0;
        }
    }
    if (r < FP_HEADER_LEN + BR_CHECK_LEN) return 0;
    len = br_payload_len(raw[1]);
    if (len < 0 || raw[2] != (uint8_t)len || r != FP_HEADER_LEN + (size_t)len + BR_CHECK_LEN) return 0;
    if (fp_crc16(0xFFFFu, raw, FP_HEADER_LEN + (size_t)len) != br_get16(&raw[FP_HEADER_LEN + len])) return 0;
    out->type = raw[1];
    out->len = raw[2];
    out->seq = br_get16(&raw[3]);
    memcpy(out->payload, &raw[FP_HEADER_LEN], (size_t)len);
    return 1;
}

int br_decoder_push(br_decoder_t *d, uint8_t byte, br_frame_t *out)
{
    int ok = 0;
    if (byte != 0u) {
        if (d->n < sizeof d->enc) d->enc[d->n++] = byte;
        else d->overflow = 1;
        return 0;
    }
    if (d->n > 0u) {
        ok = !d->overflow && decode_chunk(d->enc, d->n, out);
        if (ok) d->frames++;
        else d->errors++;
    }
    d->n = 0;
    d->overflow = 0;
    return ok;
}
