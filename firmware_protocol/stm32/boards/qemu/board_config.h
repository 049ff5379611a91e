/*
 * board_config.h (qemu) - QEMU 7.2's stm32vldiscovery machine (STM32F100RB: Cortex-M3 at 24 MHz, 128 KB
 * flash, 8 KB RAM) standing in for the robot's board in processor-in-the-loop runs. It emulates the same
 * robot: motor, encoder, IMU and supply constants are those of boards/f103rc/board_config.h; only the
 * clocks and the I/O differ (USART1 = host link, USART2 = plant bridge, see board.c).
 */
#ifndef FW_BOARD_CONFIG_QEMU_H
#define FW_BOARD_CONFIG_QEMU_H

#include "../f103rc/board_config.h"

#undef BOARD_NAME
#define BOARD_NAME "qemu"
#undef BOARD_SYSCLK_HZ
#define BOARD_SYSCLK_HZ 24000000u /* the machine's fixed SYSCLK; QEMU has no RCC model */
#undef MOTOR_DUTY_MAX
#define MOTOR_DUTY_MAX 9800

#define BRIDGE_TIMEOUT_US 50000u  /* no Sensors frame this long: the plant (and so the IMU) is gone */
#define BRIDGE_DRIVE_PERIOD_US 10000u /* Drive is sent on every change and at least this often */
#define BRIDGE_BOOT_PERIOD_US 1000000u
#define BRIDGE_STALL_US 20000u /* the clock does not count a host stall of QEMU beyond this (see board_micros) */
/* A Sample at every Telemetry instant, and at least every BRIDGE_SAMPLE_PERIOD_US for the back-EMF estimate
 * (the wheel speed over the latch instants, board_encoder_us): with Telemetry at 200 Hz the Telemetry's samples
 * are all there is; at 100 Hz (the four-board PIL test) 100 Samples a second instead of 200. */
#ifndef BRIDGE_SAMPLE_PERIOD_US
#define BRIDGE_SAMPLE_PERIOD_US 10000u
#endif
#define BRIDGE_MAX_SLEEP_US 5000u /* tickless: the clock is read at least this often (a gap over BRIDGE_STALL_US
                                   * is a host stall) */
#define BRIDGE_MIN_SLEEP_US 50u /* tickless: the shortest SysTick programmed (a deadline already due: soon) */
#define BRIDGE_TICKS_MAX 25u /* tickless: at most this many ticks at one wake-up (gaps over BRIDGE_STALL_US do not
                              * count on the clock anyway) */

#endif /* FW_BOARD_CONFIG_QEMU_H */
