/* test_fp.c - unit tests of the C codec and MCU logic; built and run by tests/test_c_codec.py. */
#include <stdio.h>
#include <string.h>

#include "fp_mcu.h"
#include "fp_protocol.h"

static int failures, checks;
#define CHECK(cond)                                                                   \
    do {                                                                              \
        checks++;                                                                     \
        if (!(cond)) {                                                                \
            failures++;                                                               \
            printf("FAIL %s:%d: %s\n", __FILE__, __LINE__, #cond);                    \
        }                                                                             \
    } while (0)

static fp_decoder_t dec;
static fp_msg_t torque(int16_t t, uint8_t enable, uint16_t seq);

static int feed(fp_decoder_t *d, const uint8_t *b, size_t n, fp_msg_t *last)
{
    size_t i;
    int got = 0;
    fp_msg_t m;
    for (i = 0; i < n; i++) {
        if (fp_decoder_push(d, b[i], &m)) {
            got++;
            if (last) *last = m;
        }
    }
    return got;
}

static uint32_t lcg_state = 12345u;
static uint32_t lcg(void)
{
    lcg_state = lcg_state * 1664525u + 1013904223u;
    return lcg_state >> 8;
}

static fp_msg_t sample_telemetry(void)
{
    fp_msg_t m;
    memset(&m, 0, sizeof m);
    m.type = FP_TELEMETRY;
    m.seq = 0xFFFF;
    m.u.telemetry.mcu_time_us = 0xFFFFFFF0ul;
    m.u.telemetry.encoder_counts[0] = 1320;
    m.u.telemetry.encoder_counts[1] = -1560;
    m.u.telemetry.encoder_counts[2] = 2147483647l;
    m.u.telemetry.encoder_counts[3] = -2147483647l - 1;
    m.u.telemetry.gyro_raw[0] = -32768;
    m.u.telemetry.gyro_raw[1] = 32767;
    m.u.telemetry.accel_raw[2] = 16384;
    m.u.telemetry.status = 7;
    m.u.telemetry.last_cmd_seq = 258;
    return m;
}

static int telemetry_equal(const fp_telemetry_t *a, const fp_telemetry_t *b)
{
    int k, eq = a->mcu_time_us == b->mcu_time_us && a->status == b->status && a->faults == b->faults &&
                a->last_cmd_seq == b->last_cmd_seq;
    for (k = 0; k < 4; k++) eq = eq && a->encoder_counts[k] == b->encoder_counts[k];
    for (k = 0; k < 3; k++) eq = eq && a->gyro_raw[k] == b->gyro_raw[k] && a->accel_raw[k] == b->accel_raw[k];
    return eq;
}

static void test_crc_cobs(void)
{
    const uint8_t check[] = "123456789";
    uint8_t out[8];
    const uint8_t in1[] = {0x11, 0x22, 0x00, 0x33};
    static const uint8_t zeros[32] = {0};
    uint8_t ones[32];
    memset(ones, 0xFF, sizeof ones);
    CHECK(fp_crc16(0xFFFFu, check, 9) == 0x29B1u);
    CHECK(fp_crc16(0xFFFFu, check, 0) == 0xFFFFu);
    CHECK(fp_crc32c(0u, check, 9) == 0xE3069283ul);
    CHECK(fp_crc32c(0u, check, 0) == 0u);
    CHECK(fp_crc32c(fp_crc32c(0u, check, 4), check + 4, 5) == 0xE3069283ul); /* continued */
    CHECK(fp_crc32c(0u, zeros, 32) == 0x8A9136AAul);                        /* RFC 3720 B.4 */
    CHECK(fp_crc32c(0u, ones, 32) == 0x62A8AB43ul);
    CHECK(fp_cobs_encode(in1, 4, out) == 5);
    CHECK(out[0] == 3 && out[1] == 0x11 && out[2] == 0x22 && out[3] == 2 && out[4] == 0x33);
    CHECK(fp_cobs_encode(in1, 0, out) == 1 && out[0] == 1);
}

static void test_round_trip(void)
{
    fp_msg_t m = sample_telemetry(), r;
    uint8_t f[FP_MAX_FRAME];
    size_t n = fp_encode(&m, f, sizeof f), i;
    CHECK(n == 50);
    CHECK(f[0] == 0 && f[n - 1] == 0);
    for (i = 1; i + 1 < n; i++) CHECK(f[i] != 0);
    fp_decoder_init(&dec);
    CHECK(feed(&dec, f, n, &r) == 1);
    CHECK(r.type == FP_TELEMETRY && r.seq == 0xFFFF && r.version == FP_PROTOCOL_VERSION);
    CHECK(telemetry_equal(&r.u.telemetry, &m.u.telemetry));
    CHECK(dec.counters.frames == 1 && dec.counters.bytes_dropped == 0 && dec.counters.bytes_in == n);
    CHECK(fp_encode(&m, f, 49) == 0); /* too small */
    m.type = 0x7F;
    CHECK(fp_encode(&m, f, sizeof f) == 0); /* unknown type */
    /* Hello keeps the CRC-16 of every protocol version: 9 + 5 + 2 raw bytes, 19 on the wire */
    memset(&m, 0, sizeof m);
    m.type = FP_HELLO;
    m.u.hello.protocol_version = 1;
    m.u.hello.schema_hash = 0x7917A379ul;
    n = fp_encode(&m, f, sizeof f);
    CHECK(n == 19);
    fp_decoder_init(&dec);
    CHECK(feed(&dec, f, n, &r) == 1 && r.type == FP_HELLO && r.u.hello.protocol_version == 1);
}

static void test_noise_then_frame(void)
{
    static const uint8_t bias[] = {0x00, 0x01, 0x01, 0x20, 0x10, 0x26, 0xFF};
    fp_msg_t m = sample_telemetry(), r;
    uint8_t f[FP_MAX_FRAME];
    size_t n = fp_encode(&m, f, sizeof f);
    long i;
    int round;
    for (round = 0; round < 200; round++) {
        fp_msg_t junk;
        fp_decoder_init(&dec);
        for (i = 0; i < 5000; i++) {
            uint32_t x = lcg();
            uint8_t b = (x & 1u) ? bias[(x >> 1) % sizeof bias] : (uint8_t)(x >> 4);
            (void)fp_decoder_push(&dec, b, &junk);
        }
        CHECK(feed(&dec, f, n, &r) == 1);
        CHECK(r.type == FP_TELEMETRY && telemetry_equal(&r.u.telemetry, &m.u.telemetry));
        CHECK(dec.counters.bytes_in == 5000u + n);
        CHECK(dec.counters.bytes_dropped <= 5000u);
    }
    /* a long run without delimiter: one length error, then the next frame decodes */
    fp_decoder_init(&dec);
    for (i = 0; i < 100000; i++) (void)fp_decoder_push(&dec, 0x01, &r);
    CHECK(dec.counters.length_errors == 1 && dec.counters.bytes_dropped == 100000u);
    CHECK(feed(&dec, f, n, &r) == 1);
}

/* every 1- and 2-bit error of the wire frame (delimiters included) is detected */
static int undetected_1_2_bit(const fp_msg_t *m)
{
    uint8_t f[FP_MAX_FRAME], g[FP_MAX_FRAME];
    size_t n = fp_encode(m, f, sizeof f), a, b;
    int undetected = 0;
    for (a = 0; a < n * 8; a++) {
        for (b = a; b < n * 8; b++) {
            memcpy(g, f, n);
            g[a / 8] ^= (uint8_t)(1u << (a % 8));
            if (b != a) g[b / 8] ^= (uint8_t)(1u << (b % 8));
            fp_decoder_init(&dec);
            undetected += feed(&dec, g, n, NULL);
        }
    }
    return undetected;
}

static void test_bit_errors(void)
{
    fp_msg_t m = sample_telemetry();
    int k;
    CHECK(undetected_1_2_bit(&m) == 0);
    m = torque(0, 1, 0x8000u); /* four torques of -32768: many zero bytes, many COBS code bytes */
    for (k = 0; k < 4; k++) m.u.torque_command.torque_mnm[k] = -32768;
    CHECK(undetected_1_2_bit(&m) == 0);
}

static void test_sequence(void)
{
    fp_encoder_t enc = {0xFFFE};
    fp_msg_t m, r;
    uint8_t f[FP_MAX_FRAME];
    int k;
    memset(&m, 0, sizeof m);
    m.type = FP_ARM;
    fp_decoder_init(&dec);
    for (k = 0; k < 4; k++) {
        size_t n = fp_encoder_encode(&enc, &m, f, sizeof f);
        CHECK(feed(&dec, f, n, &r) == 1);
        CHECK(r.seq == (uint16_t)(0xFFFEu + (unsigned)k));
    }
    CHECK(dec.counters.seq_lost == 0);
    enc.next_seq = 10;
    CHECK(feed(&dec, f, fp_encoder_encode(&enc, &m, f, sizeof f), &r) == 1);
    CHECK(dec.counters.seq_lost == 8); /* 2..9 missing */
}

static fp_msg_t msg_of(uint8_t type, uint16_t seq)
{
    fp_msg_t m;
    memset(&m, 0, sizeof m);
    m.type = type;
    m.seq = seq;
    return m;
}

static fp_msg_t torque(int16_t t, uint8_t enable, uint16_t seq)
{
    fp_msg_t m = msg_of(FP_TORQUE_COMMAND, seq);
    int k;
    for (k = 0; k < 4; k++) m.u.torque_command.torque_mnm[k] = (int16_t)(k % 2 ? -t : t);
    m.u.torque_command.enable = enable;
    return m;
}

static void run_mcu_scenario(uint32_t t0)
{
    fp_mcu_t mcu;
    fp_msg_t in, rep[FP_MCU_MAX_REPLIES], report;
    unsigned ev;
    uint32_t t = t0;
    fp_mcu_init(&mcu, 0x1234u, t);
    CHECK(fp_mcu_status(&mcu, t) & FP_STATUS_CMD_TIMEOUT);

    /* arm before hello: refused */
    in = msg_of(FP_ARM, 1);
    CHECK(fp_mcu_on_message(&mcu, &in, t, rep) == 1);
    CHECK(rep[0].type == FP_ACK && rep[0].u.ack.status == FP_ACK_REFUSED_NO_HELLO && rep[0].u.ack.acked_seq == 1);
    CHECK(!mcu.armed);

    /* hello with another schema: Hello reply + version fault, arm refused */
    in = msg_of(FP_HELLO, 2);
    in.u.hello.protocol_version = FP_PROTOCOL_VERSION;
    in.u.hello.schema_hash = FP_SCHEMA_HASH ^ 1u;
    CHECK(fp_mcu_on_message(&mcu, &in, t, rep) == 2);
    CHECK(rep[0].type == FP_HELLO && rep[0].u.hello.schema_hash == FP_SCHEMA_HASH && rep[0].u.hello.firmware_id == 0x1234u);
    CHECK(rep[1].type == FP_FAULT_REPORT && rep[1].u.fault_report.fault == FP_FAULT_VERSION);
    in = msg_of(FP_ARM, 3);
    (void)fp_mcu_on_message(&mcu, &in, t, rep);
    CHECK(rep[0].u.ack.status == FP_ACK_REFUSED_VERSION && !mcu.armed);

    /* good hello, config, arm */
    in = msg_of(FP_HELLO, 4);
    in.u.hello.protocol_version = FP_PROTOCOL_VERSION;
    in.u.hello.schema_hash = FP_SCHEMA_HASH;
    CHECK(fp_mcu_on_message(&mcu, &in, t, rep) == 1);
    CHECK(fp_mcu_status(&mcu, t) & FP_STATUS_HELLO_OK);
    in = msg_of(FP_CONFIG, 5);
    in.u.config.watchdog_ms = 5; /* below the minimum */
    in.u.config.torque_limit_mnm = 1500;
    in.u.config.telemetry_hz = 500;
    (void)fp_mcu_on_message(&mcu, &in, t, rep);
    CHECK(rep[0].u.ack.status == FP_ACK_OUT_OF_RANGE && mcu.watchdog_ms == FP_WATCHDOG_MS_DEFAULT);
    in.u.config.watchdog_ms = 50;
    (void)fp_mcu_on_message(&mcu, &in, t, rep);
    CHECK(rep[0].u.ack.status == FP_ACK_OK && mcu.watchdog_ms == 50 && mcu.telemetry_hz == 500);
    in = msg_of(FP_ARM, 6);
    (void)fp_mcu_on_message(&mcu, &in, t, rep);
    CHECK(rep[0].u.ack.status == FP_ACK_OK && mcu.armed && mcu.faults == 0);
    in = msg_of(FP_CONFIG, 7);
    in.u.config.watchdog_ms = 100;
    in.u.config.telemetry_hz = 100;
    (void)fp_mcu_on_message(&mcu, &in, t, rep);
    CHECK(rep[0].u.ack.status == FP_ACK_REFUSED_ARMED);

    /* commands: clipped to the limit; enable 0 gives zero torque */
    in = torque(2000, 1, 100);
    CHECK(fp_mcu_on_message(&mcu, &in, t, rep) == 0);
    CHECK(mcu.torque_mnm[0] == 1500 && mcu.torque_mnm[1] == -1500 && mcu.limited);
    CHECK((fp_mcu_status(&mcu, t) & (FP_STATUS_ENABLED | FP_STATUS_TORQUE_LIMITED)) ==
          (FP_STATUS_ENABLED | FP_STATUS_TORQUE_LIMITED));
    in = torque(1000, 0, 101);
    (void)fp_mcu_on_message(&mcu, &in, t, rep);
    CHECK(mcu.torque_mnm[0] == 0 && !mcu.enabled && mcu.armed && mcu.last_cmd_seq == 101);
    in = torque(1000, 1, 102);
    (void)fp_mcu_on_message(&mcu, &in, t, rep);
    CHECK(mcu.torque_mnm[0] == 1000 && !mcu.limited);

    /* watchdog 50 ms: nothing at exactly 50000 us, trip after */
    ev = fp_mcu_tick(&mcu, t + 50000u, &report);
    CHECK(!(ev & FP_EV_FAULT) && mcu.armed && mcu.torque_mnm[0] == 1000);
    ev = fp_mcu_tick(&mcu, t + 50001u, &report);
    CHECK((ev & FP_EV_FAULT) && report.type == FP_FAULT_REPORT && report.u.fault_report.fault == FP_FAULT_WATCHDOG);
    CHECK(report.u.fault_report.detail == 50001u && report.u.fault_report.mcu_time_us == t + 50001u);
    CHECK(!mcu.armed && mcu.torque_mnm[0] == 0 && (mcu.faults & FP_FAULT_WATCHDOG) && mcu.watchdog_trips == 1);
    ev = fp_mcu_tick(&mcu, t + 60000u, &report);
    CHECK(!(ev & FP_EV_FAULT));
    /* commands after the trip do nothing until re-armed; the fault stays latched */
    in = torque(1000, 1, 103);
    (void)fp_mcu_on_message(&mcu, &in, t + 60000u, rep);
    CHECK(mcu.torque_mnm[0] == 0 && (fp_mcu_status(&mcu, t + 60000u) & FP_STATUS_FAULT));
    in = msg_of(FP_ARM, 8);
    (void)fp_mcu_on_message(&mcu, &in, t + 60000u, rep);
    CHECK(rep[0].u.ack.status == FP_ACK_OK && mcu.armed && mcu.faults == 0);
    /* the watchdog runs from the Arm even without a command */
    ev = fp_mcu_tick(&mcu, t + 110001u, &report);
    CHECK((ev & FP_EV_FAULT) && !mcu.armed);

    /* an active hardware fault refuses arming; RX_OVERRUN does not disarm */
    mcu.active_faults = FP_FAULT_OVERCURRENT;
    in = msg_of(FP_ARM, 9);
    (void)fp_mcu_on_message(&mcu, &in, t + 120000u, rep);
    CHECK(rep[0].u.ack.status == FP_ACK_REFUSED_FAULT && !mcu.armed);
    mcu.active_faults = 0;
    (void)fp_mcu_on_message(&mcu, &in, t + 120000u, rep);
    CHECK(mcu.armed);
    CHECK(fp_mcu_raise_fault(&mcu, FP_FAULT_RX_OVERRUN, 0, t + 120000u, &report) == 1 && mcu.armed);
    CHECK(fp_mcu_raise_fault(&mcu, FP_FAULT_RX_OVERRUN, 0, t + 120000u, &report) == 0);
    CHECK(fp_mcu_raise_fault(&mcu, FP_FAULT_IMU, 3, t + 120000u, &report) == 1 && !mcu.armed);
    in = msg_of(FP_DISARM, 10);
    CHECK(fp_mcu_on_message(&mcu, &in, t, rep) == 1 && rep[0].u.ack.status == FP_ACK_OK);

    /* ping */
    in = msg_of(FP_PING, 11);
    in.u.ping.host_time_us = 0x0123456789ABCDEFull;
    CHECK(fp_mcu_on_message(&mcu, &in, t + 5u, rep) == 1);
    CHECK(rep[0].type == FP_PONG && rep[0].u.pong.host_time_us == 0x0123456789ABCDEFull &&
          rep[0].u.pong.mcu_rx_us == t + 5u);
}

static void test_schedule(void)
{
    fp_mcu_t mcu;
    fp_msg_t report, tm;
    int tel = 0, stats = 0;
    uint32_t t0 = 0xFFF00000ul, us; /* crosses the 32-bit wrap */
    fp_mcu_init(&mcu, 0, t0);
    for (us = 0; us < 2000000ul; us += 1000u) {
        unsigned ev = fp_mcu_tick(&mcu, t0 + us, &report);
        tel += (ev & FP_EV_TELEMETRY) != 0;
        stats += (ev & FP_EV_STATS) != 0;
    }
    CHECK(tel == 400); /* 200 Hz for 2 s */
    CHECK(stats == 1);
    fp_mcu_fill_telemetry(&mcu, 77u, &tm);
    CHECK(tm.type == FP_TELEMETRY && tm.u.telemetry.mcu_time_us == 77u);
    /* a long stall does not cause a burst */
    tel = 0;
    (void)fp_mcu_tick(&mcu, t0 + 5000000ul, &report);
    for (us = 5000000ul + 1000u; us < 5004000ul; us += 1000u)
        tel += (fp_mcu_tick(&mcu, t0 + us, &report) & FP_EV_TELEMETRY) != 0;
    CHECK(tel == 0);
}

int main(void)
{
    test_crc_cobs();
    test_round_trip();
    test_noise_then_frame();
    test_bit_errors();
    test_sequence();
    run_mcu_scenario(1000u);
    run_mcu_scenario(0xFFFFFFFFul - 30000ul); /* the watchdog across the 32-bit wrap */
    test_schedule();
    printf("%d checks, %d failures\n", checks, failures);
    return failures ? 1 : 0;
}
