/*
 * board.h - what the application core (app.c) needs from a board layer. One implementation per target:
 * boards/f103rc (the robot's motor board) and boards/qemu (QEMU's stm32vldiscovery, the plant behind USART2).
 * Constants of the board (pin map, motor, encoder, IMU set-up) come from the board's board_config.h.
 */
#ifndef FW_BOARD_H
#define FW_BOARD_H

#include <stddef.h>
#include <stdint.h>

#include "board_config.h"

/* Clocks, SysTick at 1 kHz, the µs timer, the UART to the host, encoders, PWM, I2C, watchdog. */
int board_init(void); /* 0 on success; otherwise the clocks did not start: outputs stay off */
/* Free-running microsecond clock (wraps every 2^32 µs). */
uint32_t board_micros(void);
/* How many 1 ms ticks of the core to run now: f103rc 1 when a SysTick elapsed since the last call (a late loop
 * runs one tick, not a burst), else 0; qemu, once it sleeps between events: the ms elapsed since the last. */
int board_take_tick(void);
/* The board's own chores from the main loop (qemu: the plant bridge). */
void board_poll(void);
/* Sleep until the next interrupt; a board without a periodic tick (qemu) has one by wake_by_us (the core's
 * next event, app_next_event_us) or its own next chore, whichever comes first. */
void board_idle(uint32_t wake_by_us);

/* Host link. getc: 1 and *b when a received byte is waiting. write: queue all n bytes or none (0). */
int board_link_getc(uint8_t *b);
int board_link_write(const uint8_t *data, size_t n);
/* 1 if received bytes were lost (hardware overrun or a full receive ring) since the last call. */
int board_link_overrun(void);

/* Sensor sampling for a Telemetry frame: request at the sampling instant, then board_encoder_raw and
 * board_imu_read return that sample once board_sample_ready() says so (f103rc: at once, the reads are
 * synchronous; qemu: when the plant's answer has arrived). */
void board_sample_request(void);
int board_sample_ready(void);

/* The 16-bit counter of encoder k (0 fl, 1 rl, 2 fr, 3 rr), as wired (the core applies ENCODER_SIGN). */
uint16_t board_encoder_raw(int k);
/* When the counts board_encoder_raw returns now were latched, on the µs clock: now_us where the counters are
 * read live (f103rc's timers); the sampling instant where they arrive in frames (qemu: the Sample request of
 * the plant's last answer, up to 5 ms before the ticks that read them). The wheel speeds are counts over
 * these instants, so a held sample does not look like a slower or faster wheel. */
uint32_t board_encoder_us(uint32_t now_us);

/* MPU6050 on I2C: 0 on success, non-zero on a bus error, NACK or timeout (the bus is then recovered). */
int board_imu_write(uint8_t reg, uint8_t value);
int board_imu_read(uint8_t reg, uint8_t *buf, size_t n);

/* Motor supply, mV (0 if the board cannot measure it). */
uint32_t board_supply_mv(void);

/* H-bridge outputs: duty in 1/10000 of the period, the sign sets the direction pin; enable 0 puts the
 * drivers in standby (no current at all). */
void board_set_outputs(const int16_t duty[4], int enable);

/* Reload the independent watchdog (the core calls it only from a healthy main loop). */
void board_feed_watchdog(void);

#endif /* FW_BOARD_H */
