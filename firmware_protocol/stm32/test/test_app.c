/* test_app.c - the application core (core/app.c) on the host against a fake board: scripted encoder counters,
 * IMU, supply and link. Each test prints "ok NAME" or "FAIL NAME: why"; tests/test_firmware_app.py runs them.
 * Usage: test_app [NAME] */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "app.h"
#include "board.h"
#include "motor.h"
#include "mpu6050.h"

/* ---- the fake board ---- */
static uint16_t enc_raw[4];
static int imu_fail;
static uint8_t imu_regs[128];
static uint32_t supply_mv = 12000;
static int16_t out_duty[4];
static int out_enable;
static int overrun;
static uint8_t tx_buf[65536];
static size_t tx_len;

int board_init(void) { return 0; }
uint32_t board_micros(void) { return 0; }
int board_take_tick(void) { return 0; }
void board_poll(void) {}
void board_idle(uint32_t wake_by_us) { (void)wake_by_us; }
int board_link_getc(uint8_t *b) { (void)b; return 0; }
int board_link_write(const uint8_t *d, size_t n)
{
    if (tx_len + n > sizeof tx_buf) return 0;
    memcpy(tx_buf + tx_len, d, n);
    tx_len += n;
    return 1;
}
int board_link_overrun(void) { int r = overrun; overrun = 0; return r; }
void board_sample_request(void) {}
int board_sample_ready(void) { return 1; }
uint16_t board_encoder_raw(int k) { return enc_raw[k]; }
static int enc_held;          /* the counts arrive in samples (qemu): enc_latch_us is their instant */
static uint32_t enc_latch_us;
uint32_t board_encoder_us(uint32_t now_us) { return enc_held ? enc_latch_us : now_us; }
int board_imu_write(uint8_t reg, uint8_t value) { if (imu_fail) return 1; imu_regs[reg & 127] = value; return 0; }
int board_imu_read(uint8_t reg, uint8_t *buf, size_t n)
{
    size_t i;
    if (imu_fail) return 1;
    if (reg == MPU6050_WHO_AM_I) { buf[0] = MPU6050_WHO_AM_I_VALUE; return 0; }
    for (i = 0; i < n; i++) buf[i] = (uint8_t)(reg + i);
    return 0;
}
uint32_t board_supply_mv(void) { return supply_mv; }
void board_set_outputs(const int16_t duty[4], int enable) { memcpy(out_duty, duty, sizeof out_duty); out_enable = enable; }
void board_feed_watchdog(void) {}

/* ---- helpers ---- */
static app_t app;
static uint32_t now;
static fp_encoder_t host_enc;
static fp_decoder_t host_dec;
static int failed;

#define CHECK(name, cond, ...)                                     \
    do {                                                           \
        if (!(cond)) {                                             \
            printf("FAIL %s: ", name);                             \
            printf(__VA_ARGS__);                                   \
            printf("\n");                                          \
            failed = 1;                                            \
            return;                                                \
        }                                                          \
    } while (0)

static void reset(void)
{
    memset(enc_raw, 0, sizeof enc_raw);
    imu_fail = 0;
    supply_mv = 12000;
    tx_len = 0;
    overrun = 0;
    enc_held = 0;
    now = 1000;
    memset(&host_enc, 0, sizeof host_enc);
    fp_decoder_init(&host_dec);
    app_init(&app, now);
}

static void host_send(fp_msg_t *m)
{
    uint8_t f[FP_MAX_FRAME];
    size_t n = fp_encoder_encode(&host_enc, m, f, sizeof f), k;
    for (k = 0; k < n; k++) app_rx_byte(&app, f[k], now);
}

static void tick(int n)
{
    while (n-- > 0) {
        now += 1000;
        app_tick(&app, now);
    }
}

/* the MCU's frames since the last call; returns how many of type (and the last one in *last) */
static int take(uint8_t type, fp_msg_t *last)
{
    size_t k;
    int count = 0;
    fp_msg_t m;
    for (k = 0; k < tx_len; k++)
        if (fp_decoder_push(&host_dec, tx_buf[k], &m) && m.type == type) {
            count++;
            if (last) *last = m;
        }
    tx_len = 0;
    return count;
}

static void hello(void)
{
    fp_msg_t m;
    memset(&m, 0, sizeof m);
    m.type = FP_HELLO;
    m.u.hello.protocol_version = FP_PROTOCOL_VERSION;
    m.u.hello.schema_hash = FP_SCHEMA_HASH;
    host_send(&m);
}

static void simple(uint8_t type)
{
    fp_msg_t m;
    memset(&m, 0, sizeof m);
    m.type = type;
    host_send(&m);
}

static void torque(int16_t t, int enable)
{
    fp_msg_t m;
    int k;
    memset(&m, 0, sizeof m);
    m.type = FP_TORQUE_COMMAND;
    for (k = 0; k < 4; k++) m.u.torque_command.torque_mnm[k] = t;
    m.u.torque_command.enable = (uint8_t)(enable ? 1 : 0);
    host_send(&m);
}

static int any_duty(void) { return out_duty[0] || out_duty[1] || out_duty[2] || out_duty[3]; }

/* ---- tests ---- */
static void t_encoder_wrap(void)
{
    fp_msg_t tl;
    int i, k;
    const int8_t sign[4] = ENCODER_SIGN;
    reset();
    for (i = 0; i < 7000; i++) { /* 7 s at 20 counts per ms: 140000 counts, past two wraps of 65536 */
        for (k = 0; k < 4; k++) enc_raw[k] = (uint16_t)(enc_raw[k] + (sign[k] > 0 ? 20 : -20));
        tick(1);
    }
    for (k = 0; k < 4; k++) CHECK("encoder_wrap", app.counts[k] == 140000, "wheel %d: %ld", k, (long)app.counts[k]);
    take(FP_TELEMETRY, NULL);
    tick(5);
    CHECK("encoder_wrap", take(FP_TELEMETRY, &tl) > 0, "no telemetry");
    for (k = 0; k < 4; k++)
        CHECK("encoder_wrap", tl.u.telemetry.encoder_counts[k] == 140000, "telemetry wheel %d: %ld", k,
              (long)tl.u.telemetry.encoder_counts[k]);
    /* backwards through zero: the 32-bit count goes negative */
    for (i = 0; i < 10500; i++) {
        for (k = 0; k < 4; k++) enc_raw[k] = (uint16_t)(enc_raw[k] - (sign[k] > 0 ? 20 : -20));
        tick(1);
    }
    CHECK("encoder_wrap", app.counts[0] == -70000, "backwards: %ld", (long)app.counts[0]);
    CHECK("encoder_wrap", !(app.mcu.faults & FP_FAULT_ENCODER), "20 counts/ms is plausible, faults %u",
          app.mcu.faults);
    printf("ok encoder_wrap\n");
}

static void t_imu_setup(void)
{
    reset();
    tick(150);
    CHECK("imu_setup", app.imu_ready, "IMU not set up 150 ms after power-on");
    CHECK("imu_setup", imu_regs[MPU6050_CONFIG] == MPU6050_DLPF_CFG, "DLPF %u", imu_regs[MPU6050_CONFIG]);
    CHECK("imu_setup", imu_regs[MPU6050_GYRO_CONFIG] == (MPU6050_FS_SEL << 3), "FS_SEL");
    CHECK("imu_setup", imu_regs[MPU6050_ACCEL_CONFIG] == (MPU6050_AFS_SEL << 3), "AFS_SEL");
    CHECK("imu_setup", imu_regs[MPU6050_SMPLRT_DIV] == MPU6050_SMPLRT_DIV_VALUE, "SMPLRT_DIV");
    CHECK("imu_setup", imu_regs[MPU6050_PWR_MGMT_1] == 1, "PWR_MGMT_1 %u", imu_regs[MPU6050_PWR_MGMT_1]);
    /* the burst is big-endian: ACCEL_XOUT_H = 0x3B, 0x3C -> 0x3B3C */
    CHECK("imu_setup", app.accel_raw[0] == 0x3B3C && app.gyro_raw[2] == (int16_t)0x4748, "parse %x %x",
          (unsigned)(uint16_t)app.accel_raw[0], (unsigned)(uint16_t)app.gyro_raw[2]);
    printf("ok imu_setup\n");
}

static void t_imu_failure(void)
{
    fp_msg_t m;
    reset();
    hello();
    tick(150);
    simple(FP_ARM);
    torque(500, 1);
    take(FP_ACK, &m);
    CHECK("imu_failure", app.mcu.armed, "not armed");
    imu_fail = 1;
    tick(30); /* three failed reads at 200 Hz take 15 ms */
    CHECK("imu_failure", app.mcu.faults & FP_FAULT_IMU, "no IMU fault, faults %u", app.mcu.faults);
    CHECK("imu_failure", !app.mcu.armed && !any_duty() && !out_enable, "still driving");
    CHECK("imu_failure", take(FP_FAULT_REPORT, &m) == 1 && m.u.fault_report.fault == FP_FAULT_IMU, "report");
    simple(FP_ARM);
    CHECK("imu_failure", take(FP_ACK, &m) == 1 && m.u.ack.status == FP_ACK_REFUSED_FAULT, "Arm not refused");
    imu_fail = 0;
    tick(250); /* set up again, then Arm clears the latch */
    simple(FP_ARM);
    CHECK("imu_failure", take(FP_ACK, &m) == 1 && m.u.ack.status == FP_ACK_OK, "Arm refused after recovery");
    CHECK("imu_failure", !(app.mcu.faults & FP_FAULT_IMU), "latch not cleared");
    printf("ok imu_failure\n");
}

static void t_watchdog(void)
{
    fp_msg_t m;
    uint32_t last_cmd;
    int ms;
    reset();
    hello();
    tick(150);
    simple(FP_ARM);
    torque(800, 1);
    tick(1);
    CHECK("watchdog", any_duty() && out_enable, "no duty while armed and enabled");
    last_cmd = now;
    for (ms = 0; ms < 500 && any_duty(); ms++) tick(1);
    CHECK("watchdog", !any_duty() && !out_enable, "duty never zeroed");
    CHECK("watchdog", now - last_cmd <= (uint32_t)(app.mcu.watchdog_ms + 1u) * 1000u,
          "zeroed %lu us after the last command (watchdog %u ms)", (unsigned long)(now - last_cmd),
          app.mcu.watchdog_ms);
    CHECK("watchdog", app.mcu.faults & FP_FAULT_WATCHDOG, "no WATCHDOG fault");
    take(FP_FAULT_REPORT, NULL);
    torque(800, 1);
    tick(5);
    CHECK("watchdog", !any_duty() && !app.mcu.armed, "a command after the trip moved the motors");
    simple(FP_ARM);
    CHECK("watchdog", take(FP_ACK, &m) && m.u.ack.status == FP_ACK_OK, "re-arm refused");
    torque(800, 1);
    tick(1);
    CHECK("watchdog", any_duty(), "no duty after re-arm");
    printf("ok watchdog\n");
}

static void t_no_torque_before_arm(void)
{
    int i;
    reset();
    tick(150);
    for (i = 0; i < 50; i++) {
        torque(1500, 1);
        tick(1);
        CHECK("no_torque_before_arm", !any_duty() && !out_enable, "duty without hello/arm");
    }
    hello();
    for (i = 0; i < 50; i++) {
        torque(1500, 1);
        tick(1);
        CHECK("no_torque_before_arm", !any_duty() && !out_enable, "duty after hello, before arm");
    }
    simple(FP_ARM);
    tick(1);
    CHECK("no_torque_before_arm", !any_duty(), "duty between Arm and the first command");
    torque(1500, 1);
    CHECK("no_torque_before_arm", any_duty() && out_enable, "no duty after Arm + command");
    torque(1500, 0);
    CHECK("no_torque_before_arm", !any_duty() && !out_enable, "duty with enable = 0");
    printf("ok no_torque_before_arm\n");
}

static void t_motor_model(void)
{
    /* 1 N*m at standstill: i = 1 / (30 * 0.0125) = 2.667 A, u = 4.8 V, d = 0.4 of 12 V */
    int16_t d = motor_duty(&app_motor, 1.0f, 0.0f, 12.0f);
    CHECK("motor_model", d >= 3999 && d <= 4001, "duty %d", d);
    /* at 10 rad/s the back-EMF adds 0.0125 * 30 * 10 = 3.75 V */
    d = motor_duty(&app_motor, 1.0f, 10.0f, 12.0f);
    CHECK("motor_model", d >= 7124 && d <= 7126, "duty with back-EMF %d", d);
    d = motor_duty(&app_motor, -30.0f, 0.0f, 12.0f);
    CHECK("motor_model", d == -MOTOR_DUTY_MAX, "not clipped: %d", d);
    CHECK("motor_model", motor_duty(&app_motor, 1.0f, 0.0f, 0.0f) == 0, "duty without supply");
    printf("ok motor_model\n");
}

static void t_undervoltage(void)
{
    reset();
    tick(150);
    supply_mv = 9000;
    tick(10);
    CHECK("undervoltage", !(app.mcu.faults & FP_FAULT_UNDERVOLTAGE), "raised after 10 ms");
    tick(15);
    CHECK("undervoltage", app.mcu.faults & FP_FAULT_UNDERVOLTAGE, "not raised after 25 ms");
    CHECK("undervoltage", app.mcu.active_faults & FP_FAULT_UNDERVOLTAGE, "not active");
    supply_mv = 12000;
    tick(2);
    CHECK("undervoltage", !(app.mcu.active_faults & FP_FAULT_UNDERVOLTAGE), "still active at 12 V");
    printf("ok undervoltage\n");
}

static void t_encoder_rate(void)
{
    int i;
    reset();
    tick(50);
    enc_raw[0] = 5000; /* one jump of 5000 edges in one ms: a glitch, forgiven */
    tick(100);
    CHECK("encoder_rate", !(app.mcu.faults & FP_FAULT_ENCODER), "ENCODER fault from a single jump");
    /* a jump implausible over the rate's 20 ms but not over the speed's 50 ms feeds no speed either */
    enc_raw[0] = (uint16_t)(enc_raw[0] + 600u);
    tick(30);
    CHECK("encoder_rate", app.wheel_radps[0] < 1.0f, "a jump fed the back-EMF: %f", (double)app.wheel_radps[0]);
    tick(100);
    CHECK("encoder_rate", !(app.mcu.faults & FP_FAULT_ENCODER), "ENCODER fault from a second single jump");
    for (i = 0; i < 60; i++) { /* 1000 edges every ms, on and on: 1 million per second */
        enc_raw[0] = (uint16_t)(enc_raw[0] + 1000);
        tick(1);
    }
    CHECK("encoder_rate", app.mcu.faults & FP_FAULT_ENCODER, "no ENCODER fault");
    CHECK("encoder_rate", app.wheel_radps[0] < 1.0f, "an implausible speed fed the back-EMF: %f",
          (double)app.wheel_radps[0]);
    printf("ok encoder_rate\n");
}

/* Counts that arrive in samples every 3 ms (the qemu board's Sensors) and are held between them, from a
 * wheel turning at 1 edge/ms: the speed over the latch instants is the true one at every tick; over the
 * ticks' instants it would be off by up to 2 edges either way (±10 % over 20 ms, ±4 % over 50). */
static void t_held_counts(void)
{
    const float true_radps = 1000.0f * 6.2831853f / (float)ENCODER_COUNTS_PER_REV;
    int i;
    float worst = 0.0f;
    reset();
    enc_held = 1;
    for (i = 0; i < 200; i++) {
        if (i % 3 == 0) { /* the sample: the counter at this instant */
            enc_latch_us = now + 1000u;
            enc_raw[0] = (uint16_t)((enc_latch_us - 1000u) / 1000u);
        }
        tick(1);
        if (i > (int)APP_SPEED_WINDOW_MS + 10) {
            float err = app.wheel_radps[0] - true_radps;
            if (err < 0.0f) err = -err;
            if (err > worst) worst = err;
        }
    }
    CHECK("held_counts", worst < 1e-3f * true_radps, "speed off by %f rad/s of %f", (double)worst,
          (double)true_radps);
    printf("ok held_counts\n");
}

static void t_rx_overrun(void)
{
    fp_msg_t m;
    reset();
    hello();
    tick(150);
    simple(FP_ARM);
    torque(500, 1);
    overrun = 1;
    tick(1);
    CHECK("rx_overrun", app.mcu.faults & FP_FAULT_RX_OVERRUN, "no RX_OVERRUN fault");
    CHECK("rx_overrun", app.mcu.armed && any_duty(), "RX_OVERRUN disarmed (it is reported only)");
    CHECK("rx_overrun", take(FP_FAULT_REPORT, &m) == 1 && m.u.fault_report.fault == FP_FAULT_RX_OVERRUN, "report");
    printf("ok rx_overrun\n");
}

static void t_telemetry_rate(void)
{
    int n;
    reset();
    tick(1000);
    n = take(FP_TELEMETRY, NULL);
    CHECK("telemetry_rate", n >= 199 && n <= 201, "%d Telemetry frames in 1 s at 200 Hz", n);
    printf("ok telemetry_rate\n");
}

/* A board that sleeps between events (qemu, tickless): it wakes at app_next_event_us (or sooner, at
 * max_sleep_ms), on the core's millisecond grid, and runs one tick per millisecond elapsed, all with the
 * wake-up's time. Returns the wake-ups until `until`. */
static int sleep_between_events(uint32_t until, uint32_t max_sleep_ms)
{
    int wakes = 0;
    while ((int32_t)(until - now) > 0) {
        uint32_t t = app_next_event_us(&app, now), n;
        if ((int32_t)(t - now) < 1000) t = now + 1000u;
        if (t - now > max_sleep_ms * 1000u) t = now + max_sleep_ms * 1000u;
        n = (t - now + 999u) / 1000u; /* the grid point at or after t */
        now += n * 1000u;
        while (n-- > 0) app_tick(&app, now);
        wakes++;
    }
    return wakes;
}

static void t_tickless(void)
{
    uint32_t last_cmd, cut_at;
    int wakes, n;
    fp_msg_t m;
    reset();
    hello();
    tick(150);
    take(FP_TELEMETRY, NULL);
    wakes = sleep_between_events(now + 1000000u, 20u);
    n = take(FP_TELEMETRY, NULL);
    CHECK("tickless", n >= 199 && n <= 201, "%d Telemetry frames in 1 s at 200 Hz", n);
    CHECK("tickless", wakes <= 300, "%d wake-ups in 1 s", wakes);
    simple(FP_ARM);
    CHECK("tickless", take(FP_ACK, &m) && m.u.ack.status == FP_ACK_OK, "Arm refused");
    torque(800, 1);
    tick(1);
    CHECK("tickless", any_duty() && out_enable, "no duty while armed and enabled");
    last_cmd = now;
    take(FP_FAULT_REPORT, NULL);
    sleep_between_events(now + 500000u, 20u);
    CHECK("tickless", !any_duty() && !out_enable && (app.mcu.faults & FP_FAULT_WATCHDOG), "the watchdog never tripped");
    CHECK("tickless", take(FP_FAULT_REPORT, &m) == 1 && m.u.fault_report.fault == FP_FAULT_WATCHDOG, "no report");
    CHECK("tickless", m.u.fault_report.mcu_time_us - last_cmd <= (uint32_t)(app.mcu.watchdog_ms + 1u) * 1000u,
          "tripped %lu us after the last command (watchdog %u ms)",
          (unsigned long)(m.u.fault_report.mcu_time_us - last_cmd), app.mcu.watchdog_ms);
    supply_mv = 9000; /* counted in ticks: raised after 20 ms as with a 1 kHz tick */
    cut_at = now;
    while (!(app.mcu.faults & FP_FAULT_UNDERVOLTAGE) && now - cut_at < 100000u) sleep_between_events(now + 1u, 20u);
    CHECK("tickless", now - cut_at >= APP_UNDERVOLTAGE_MS * 1000u && now - cut_at <= (APP_UNDERVOLTAGE_MS + 1u) * 1000u,
          "undervoltage raised %lu us after the supply dropped", (unsigned long)(now - cut_at));
    printf("ok tickless\n");
}

int main(int argc, char **argv)
{
    struct { const char *name; void (*fn)(void); } tests[] = {
        {"encoder_wrap", t_encoder_wrap}, {"imu_setup", t_imu_setup}, {"imu_failure", t_imu_failure},
        {"watchdog", t_watchdog}, {"no_torque_before_arm", t_no_torque_before_arm},
        {"motor_model", t_motor_model}, {"undervoltage", t_undervoltage}, {"encoder_rate", t_encoder_rate},
        {"rx_overrun", t_rx_overrun}, {"telemetry_rate", t_telemetry_rate}, {"tickless", t_tickless},
        {"held_counts", t_held_counts},
    };
    size_t k;
    for (k = 0; k < sizeof tests / sizeof tests[0]; k++)
        if (argc < 2 || strcmp(argv[1], tests[k].name) == 0) tests[k].fn();
    return failed;
}
