/* bridge_vectors.c - frames of the plant bridge (core/bridge.c) for fixed messages, as hex lines
 * "type seq hex"; then decodes hex frames from stdin ("ok TYPE SEQ PAYLOADHEX" or "bad").
 * tests/test_firmware_bridge.py checks them against hil_mock/bridge.py both ways. */
#include <stdio.h>
#include <string.h>

#include "bridge.h"

static void put(uint8_t type, uint16_t seq, const uint8_t *p, uint8_t len)
{
    uint8_t f[BR_MAX_FRAME];
    size_t n = br_encode(type, seq, p, len, f, sizeof f), k;
    printf("%u %u ", type, seq);
    for (k = 0; k < n; k++) printf("%02x", f[k]);
    printf("\n");
}

int main(int argc, char **argv)
{
    uint8_t p[32];
    size_t k;
    if (argc > 1 && strcmp(argv[1], "decode") == 0) {
        char line[512];
        br_decoder_t d;
        br_frame_t f;
        while (fgets(line, sizeof line, stdin)) {
            unsigned v, got = 0;
            char *s = line;
            br_decoder_init(&d);
            while (sscanf(s, "%2x", &v) == 1) {
                if (br_decoder_push(&d, (uint8_t)v, &f)) {
                    printf("ok %u %u ", f.type, f.seq);
                    for (k = 0; k < f.len; k++) printf("%02x", f.payload[k]);
                    printf("\n");
                    got = 1;
                }
                s += 2;
            }
            if (!got) printf("bad\n");
        }
        return 0;
    }
    for (k = 0; k < sizeof p; k++) p[k] = (uint8_t)(k * 37u + 1u);
    p[24] = 1; /* flags */
    put(BR_SENSORS, 0, p, BR_LEN_SENSORS);
    p[0] = 0; /* a zero byte inside the payload */
    p[8] = 1;
    put(BR_DRIVE, 0xFFFF, p, BR_LEN_DRIVE);
    put(BR_I2C_WRITE, 7, p, BR_LEN_I2C_WRITE);
    put(BR_BOOT, 256, p, BR_LEN_BOOT);
    put(BR_SAMPLE, 1, p, BR_LEN_SAMPLE);
    p[0] = 1;
    put(BR_ROUTE, 2, p, BR_LEN_ROUTE);
    return 0;
}
