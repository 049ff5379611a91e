/*
 * app.h - the application core, the same object code on every board: the protocol session (fp_protocol.c,
 * fp_mcu.c of firmware_protocol/c), the 1 kHz tick, 32-bit extension of the 16-bit encoder counters, the
 * MPU6050 set-up and sampling schedule, Telemetry assembly, torque to PWM through the DC motor model, and
 * fault detection (IMU read failure, implausible encoder edge rate, supply undervoltage, RX overrun).
 *
 * All I/O goes through board.h; the core holds no global state (one app_t, owned by main.c or a test).
 */
#ifndef FW_APP_H
#define FW_APP_H

#include <stdint.h>

#include "fp_mcu.h"
#include "fp_protocol.h"
#include "motor.h"

#define APP_SPEED_WINDOW_MS 50u   /* wheel speed (back-EMF) over this window: one count of a 1440-count encoder
                                   * in it is 0.087 rad/s (0.218 over 20 ms: 17 mN·m of back-EMF torque at
                                   * the wheel with the nominal motors, beside commanded torques of ~10 mN·m) */
#define APP_RATE_WINDOW_MS 20u    /* the edge-rate check over this window (the newest part of the speed's) */
#define APP_IMU_STARTUP_MS 100u   /* MPU6050 start-up time before its registers are written (datasheet: 30-100 ms) */
#define APP_IMU_RETRY_MS 100u     /* a failed set-up is retried this often */
#define APP_IMU_FAIL_LIMIT 3u     /* consecutive failed sample reads that raise the IMU fault */
#define APP_UNDERVOLTAGE_MS 20u   /* supply below the threshold this long raises UNDERVOLTAGE */
#define APP_ENCODER_BAD_TICKS (2u * APP_RATE_WINDOW_MS) /* implausible over two whole windows: ENCODER */
#define APP_HEALTHY_US 5000u      /* the watchdog is fed only if the tick ran this recently */
#define APP_SAMPLE_TIMEOUT_US 2000u /* a sample not in by then: Telemetry goes with the last values */

typedef struct {
    fp_decoder_t rx;
    fp_encoder_t tx;
    fp_mcu_t mcu;
    /* encoders */
    uint16_t enc_raw[4];
    uint32_t enc_ext[4];                          /* 32-bit extension of the raw counters (wrapping) */
    int32_t counts[4];                            /* signed: forward motion counts up */
    int32_t hist[APP_SPEED_WINDOW_MS + 1u][4];    /* counts at the last ticks (ring) */
    uint32_t hist_us[APP_SPEED_WINDOW_MS + 1u];    /* when (a late tick must not look like a fast wheel) */
    uint8_t hist_i, hist_n;
    uint8_t speed_hold;     /* ticks the speeds keep their values: an implausible rate is still in the window */
    float wheel_radps[4];
    /* IMU */
    uint8_t imu_ready;      /* set-up done */
    uint8_t imu_fail_streak;
    uint8_t imu_bad;        /* condition: the IMU does not answer */
    uint32_t imu_next_setup_us;
    int16_t gyro_raw[3], accel_raw[3];
    /* supply */
    uint32_t supply_mv;
    uint16_t undervolt_ms;
    uint8_t undervolt;
    uint8_t encoder_bad;
    uint16_t encoder_bad_ticks; /* consecutive ticks with an implausible edge rate */
    /* Telemetry waiting for its sensor sample */
    uint8_t tlm_pending;
    uint32_t tlm_sample_us;
    /* outputs */
    int16_t duty[4];
    uint8_t drive_enabled;
    /* loop health */
    uint32_t ticks;
    uint32_t last_tick_us;
    uint32_t boot_us;
} app_t;

extern const motor_params_t app_motor;

void app_init(app_t *a, uint32_t now_us);
/* One byte from the host link (main loop). */
void app_rx_byte(app_t *a, uint8_t b, uint32_t now_us);
/* The 1 kHz tick (main loop, after the SysTick). */
void app_tick(app_t *a, uint32_t now_us);
/* From the main loop: sends a Telemetry frame whose sample has come in. */
void app_poll(app_t *a, uint32_t now_us);
/* The next instant at which the tick has something to do by time: Telemetry or McuStats due, the command
 * watchdog's expiry, the IMU's set-up, a Telemetry sample's timeout, the end of an undervoltage or implausible
 * encoder count (counted in ticks). A board that sleeps between events (qemu) wakes by then; one with a 1 kHz
 * tick (f103rc) does not need it. */
uint32_t app_next_event_us(const app_t *a, uint32_t now_us);
/* 1 while the tick keeps running (feeds the IWDG). */
int app_healthy(const app_t *a, uint32_t now_us);

#endif /* FW_APP_H */
