/* app.c - the application core; see app.h. C99, no malloc. */
#include "app.h"

#include <string.h>

#include "board.h"
#include "mpu6050.h"

#define TWO_PI_F 6.28318530718f

const motor_params_t app_motor = {MOTOR_KT_NM_PER_A, MOTOR_R_OHM, MOTOR_GEAR_RATIO, MOTOR_DUTY_MAX};
static const int8_t enc_sign[4] = ENCODER_SIGN;
static const int8_t motor_sign[4] = MOTOR_SIGN;

static void send(app_t *a, fp_msg_t *m)
{
    uint8_t frame[FP_MAX_FRAME];
    size_t n = fp_encoder_encode(&a->tx, m, frame, sizeof frame);
    if (n == 0u) return;
    if (!board_link_write(frame, n) && a->mcu.tx_overflows != 0xFFFFu) a->mcu.tx_overflows++;
}

static void apply_outputs(app_t *a)
{
    int k;
    float supply_v = (float)a->supply_mv * 0.001f;
    a->drive_enabled = a->mcu.armed && a->mcu.enabled;
    for (k = 0; k < 4; k++) {
        int16_t d = 0;
        if (a->drive_enabled)
            d = motor_duty(&app_motor, (float)a->mcu.torque_mnm[k] * 0.001f, a->wheel_radps[k], supply_v);
        a->duty[k] = (int16_t)(motor_sign[k] * d);
    }
    board_set_outputs(a->duty, a->drive_enabled);
}

void app_init(app_t *a, uint32_t now_us)
{
    int k;
    memset(a, 0, sizeof *a);
    fp_decoder_init(&a->rx);
    fp_mcu_init(&a->mcu, FIRMWARE_ID, now_us);
    for (k = 0; k < 4; k++) a->enc_raw[k] = board_encoder_raw(k);
    a->boot_us = now_us;
    a->last_tick_us = now_us;
    a->imu_next_setup_us = now_us + APP_IMU_STARTUP_MS * 1000u;
    apply_outputs(a);
}

void app_rx_byte(app_t *a, uint8_t b, uint32_t now_us)
{
    fp_msg_t in, out[FP_MCU_MAX_REPLIES];
    int n, k;
    if (!fp_decoder_push(&a->rx, b, &in)) return;
    n = fp_mcu_on_message(&a->mcu, &in, now_us, out);
    for (k = 0; k < n; k++) send(a, &out[k]);
    apply_outputs(a);
}

static int time_reached(uint32_t now, uint32_t when) { return (uint32_t)(now - when) < 0x80000000ul; }

static void update_counts(app_t *a)
{
    int k;
    for (k = 0; k < 4; k++) {
        uint16_t raw = board_encoder_raw(k);
        /* 32-bit extension: the tick reads each counter far more often than it can wrap (65536 edges) */
        a->enc_ext[k] += (uint32_t)(int32_t)(int16_t)(uint16_t)(raw - a->enc_raw[k]);
        a->enc_raw[k] = raw;
        a->counts[k] = (int32_t)(enc_sign[k] < 0 ? 0u - a->enc_ext[k] : a->enc_ext[k]);
    }
}

#define HIST_LEN (APP_SPEED_WINDOW_MS + 1u)

/* |delta| counts over span_us faster than the encoder can count, without overflow */
static int implausible(int32_t delta, uint32_t span_us)
{
    uint32_t mag = (uint32_t)(delta < 0 ? -delta : delta);
    return (uint64_t)mag * 1000000u > (uint64_t)ENCODER_MAX_COUNTS_PER_S * span_us;
}

static int32_t counts_since(const app_t *a, uint8_t old, int k)
{
    return (int32_t)((uint32_t)a->counts[k] - (uint32_t)a->hist[old][k]);
}

static void read_encoders(app_t *a, uint32_t now_us)
{
    int k, bad = 0;
    uint8_t old;
    uint32_t span_us;
    float speed[4];
    update_counts(a);
    /* edge rate and speed over their windows, divided by the time each really spans between the instants the
     * counts were latched (ticks can be late; a board that receives its counts holds them between samples) */
    a->hist_i = (uint8_t)((a->hist_i + 1u) % HIST_LEN);
    memcpy(a->hist[a->hist_i], a->counts, sizeof a->counts);
    a->hist_us[a->hist_i] = board_encoder_us(now_us);
    if (a->hist_n < HIST_LEN) a->hist_n++;
    if (a->hist_n <= APP_RATE_WINDOW_MS) return;
    old = (uint8_t)((a->hist_i + HIST_LEN - APP_RATE_WINDOW_MS) % HIST_LEN);
    span_us = a->hist_us[a->hist_i] - a->hist_us[old];
    if (span_us == 0u) return;
    for (k = 0; k < 4; k++) bad |= implausible(counts_since(a, old, k), span_us);
    /* One jump (a glitch, or a stalled clock as in an emulator starved of CPU) stays in the rate's window for
     * that window's length; a broken or noisy encoder keeps it up. The speeds keep their last plausible values
     * until the jump has left their own, longer window too. */
    if (bad) {
        if (a->encoder_bad_ticks < 0xFFFFu) a->encoder_bad_ticks++;
        a->speed_hold = (uint8_t)APP_SPEED_WINDOW_MS;
    } else {
        a->encoder_bad_ticks = 0;
    }
    a->encoder_bad = a->encoder_bad_ticks > APP_ENCODER_BAD_TICKS;
    if (a->speed_hold > 0u) {
        if (!bad) a->speed_hold--;
        return;
    }
    if (a->hist_n < HIST_LEN) return;
    old = (uint8_t)((a->hist_i + 1u) % HIST_LEN);
    span_us = a->hist_us[a->hist_i] - a->hist_us[old];
    if (span_us == 0u) return;
    for (k = 0; k < 4; k++) {
        int32_t delta = counts_since(a, old, k);
        if (implausible(delta, span_us)) return; /* keep the last plausible speeds */
        speed[k] = (float)delta * (TWO_PI_F * 1e6f / ((float)ENCODER_COUNTS_PER_REV * (float)span_us));
    }
    memcpy(a->wheel_radps, speed, sizeof speed);
}

static int imu_setup(void)
{
    uint8_t who = 0;
    if (board_imu_write(MPU6050_PWR_MGMT_1, 0x01u)) return 1; /* wake, clock from the X gyro's PLL */
    if (board_imu_read(MPU6050_WHO_AM_I, &who, 1u) || who != MPU6050_WHO_AM_I_VALUE) return 2;
    if (board_imu_write(MPU6050_SMPLRT_DIV, MPU6050_SMPLRT_DIV_VALUE)) return 3;
    if (board_imu_write(MPU6050_CONFIG, MPU6050_DLPF_CFG)) return 4;
    if (board_imu_write(MPU6050_GYRO_CONFIG, (uint8_t)(MPU6050_FS_SEL << 3))) return 5;
    if (board_imu_write(MPU6050_ACCEL_CONFIG, (uint8_t)(MPU6050_AFS_SEL << 3))) return 6;
    return 0;
}

static int16_t be16(const uint8_t *p) { return (int16_t)(uint16_t)(((uint16_t)p[0] << 8) | p[1]); }

static void sample_imu(app_t *a)
{
    uint8_t r[MPU6050_BURST_LEN];
    int k;
    if (!a->imu_ready) return;
    if (board_imu_read(MPU6050_ACCEL_XOUT_H, r, sizeof r)) {
        if (a->imu_fail_streak < 255u) a->imu_fail_streak++;
        if (a->imu_fail_streak >= APP_IMU_FAIL_LIMIT) {
            a->imu_bad = 1;
            a->imu_ready = 0; /* set it up again once it answers (it may have been power-cycled) */
        }
        return;
    }
    a->imu_fail_streak = 0;
    for (k = 0; k < 3; k++) {
        a->accel_raw[k] = be16(&r[2 * k]);
        a->gyro_raw[k] = be16(&r[8 + 2 * k]);
    }
}

static void check_supply(app_t *a)
{
    a->supply_mv = board_supply_mv();
    if (a->supply_mv < SUPPLY_UNDERVOLTAGE_MV) {
        if (a->undervolt_ms < 0xFFFFu) a->undervolt_ms++;
        if (a->undervolt_ms >= APP_UNDERVOLTAGE_MS) a->undervolt = 1;
    } else {
        a->undervolt_ms = 0;
        if (a->supply_mv >= SUPPLY_UNDERVOLTAGE_CLEAR_MV) a->undervolt = 0;
    }
}

static void send_telemetry(app_t *a, uint32_t now_us)
{
    fp_msg_t m;
    int k;
    a->tlm_pending = 0;
    update_counts(a);
    sample_imu(a);
    fp_mcu_fill_telemetry(&a->mcu, now_us, &m);
    m.u.telemetry.mcu_time_us = a->tlm_sample_us; /* when the sensors were sampled */
    for (k = 0; k < 4; k++) m.u.telemetry.encoder_counts[k] = a->counts[k];
    for (k = 0; k < 3; k++) {
        m.u.telemetry.gyro_raw[k] = a->gyro_raw[k];
        m.u.telemetry.accel_raw[k] = a->accel_raw[k];
    }
    send(a, &m);
}

static void raise_fault(app_t *a, uint16_t fault, uint32_t detail, uint32_t now_us)
{
    fp_msg_t m;
    if (fp_mcu_raise_fault(&a->mcu, fault, detail, now_us, &m)) send(a, &m);
}

void app_tick(app_t *a, uint32_t now_us)
{
    fp_msg_t m;
    unsigned ev;
    uint16_t active = 0;
    int settled = time_reached(now_us, a->boot_us + APP_IMU_STARTUP_MS * 1000u);

    a->ticks++;
    a->last_tick_us = now_us;
    read_encoders(a, now_us);
    check_supply(a);
    if (!a->imu_ready && time_reached(now_us, a->imu_next_setup_us)) {
        uint32_t err = (uint32_t)imu_setup();
        a->imu_next_setup_us = now_us + APP_IMU_RETRY_MS * 1000u;
        if (err == 0u) {
            a->imu_ready = 1;
            a->imu_bad = 0;
            a->imu_fail_streak = 0;
        } else {
            a->imu_bad = 1;
        }
    }
    /* conditions still present: latched as faults, and Arm is refused while they last */
    if (a->imu_bad) active |= FP_FAULT_IMU;
    if (settled && a->undervolt) active |= FP_FAULT_UNDERVOLTAGE;
    if (a->encoder_bad) active |= FP_FAULT_ENCODER;
    a->mcu.active_faults = active;
    if (active & FP_FAULT_IMU) raise_fault(a, FP_FAULT_IMU, a->imu_fail_streak, now_us);
    if (active & FP_FAULT_UNDERVOLTAGE) raise_fault(a, FP_FAULT_UNDERVOLTAGE, a->supply_mv, now_us);
    if (active & FP_FAULT_ENCODER) raise_fault(a, FP_FAULT_ENCODER, 0, now_us);
    if (board_link_overrun()) raise_fault(a, FP_FAULT_RX_OVERRUN, a->rx.counters.bytes_in, now_us);

    ev = fp_mcu_tick(&a->mcu, now_us, &m);
    if (ev & FP_EV_FAULT) send(a, &m);
    if (ev & FP_EV_TELEMETRY) {
        /* the sampling schedule: one encoder and IMU sample per Telemetry frame, at its instant */
        if (a->tlm_pending) send_telemetry(a, now_us); /* the previous sample never came: no burst, no loss */
        a->tlm_pending = 1;
        a->tlm_sample_us = now_us;
        board_sample_request();
    }
    if (ev & FP_EV_STATS) {
        fp_mcu_fill_stats(&a->mcu, &a->rx.counters, &m);
        send(a, &m);
    }
    app_poll(a, now_us);
    apply_outputs(a);
}

void app_poll(app_t *a, uint32_t now_us)
{
    if (!a->tlm_pending) return;
    if (board_sample_ready() || (uint32_t)(now_us - a->tlm_sample_us) > APP_SAMPLE_TIMEOUT_US) send_telemetry(a, now_us);
}

/* The earliest of t and candidate, both taken as at most 2^31 µs from now (a time already past counts as now). */
static uint32_t earliest(uint32_t t, uint32_t candidate, uint32_t now_us)
{
    uint32_t dt = time_reached(now_us, t) ? 0u : t - now_us;
    uint32_t dc = time_reached(now_us, candidate) ? 0u : candidate - now_us;
    return now_us + (dc < dt ? dc : dt);
}

uint32_t app_next_event_us(const app_t *a, uint32_t now_us)
{
    uint32_t t = earliest(a->mcu.next_telemetry_us, a->mcu.next_stats_us, now_us);
    if (a->mcu.armed)
        t = earliest(t, a->mcu.have_cmd ? a->mcu.last_cmd_us + (uint32_t)a->mcu.watchdog_ms * 1000u + 1u : now_us, now_us);
    if (!a->imu_ready) t = earliest(t, a->imu_next_setup_us, now_us);
    if (!time_reached(now_us, a->boot_us + APP_IMU_STARTUP_MS * 1000u))
        t = earliest(t, a->boot_us + APP_IMU_STARTUP_MS * 1000u, now_us);
    if (a->tlm_pending) t = earliest(t, a->tlm_sample_us + APP_SAMPLE_TIMEOUT_US + 1u, now_us);
    if (!a->undervolt && a->supply_mv < SUPPLY_UNDERVOLTAGE_MV && a->undervolt_ms < APP_UNDERVOLTAGE_MS)
        t = earliest(t, now_us + (uint32_t)(APP_UNDERVOLTAGE_MS - a->undervolt_ms) * 1000u, now_us);
    if (!a->encoder_bad && a->encoder_bad_ticks > 0u && a->encoder_bad_ticks <= APP_ENCODER_BAD_TICKS)
        t = earliest(t, now_us + (uint32_t)(APP_ENCODER_BAD_TICKS + 1u - a->encoder_bad_ticks) * 1000u, now_us);
    return t;
}

int app_healthy(const app_t *a, uint32_t now_us) { return (uint32_t)(now_us - a->last_tick_us) <= APP_HEALTHY_US; }
