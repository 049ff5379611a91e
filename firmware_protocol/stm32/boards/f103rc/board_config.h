/*
 * board_config.h (f103rc) - the robot's motor board: STM32F103RCT6 (LQFP64, 256 KB flash, 48 KB RAM), 8 MHz
 * crystal, four brushed DC gear motors with quadrature encoders on PWM + direction H-bridges, an MPU6050 on
 * I2C1, the Jetson on USART1 through a USB-UART bridge. docs/firmware.md has this as a wiring table.
 *
 * Pin map (RM0008 §9.3 alternate function remapping; datasheet DS5792 Table 5 pin definitions):
 *
 *   function            pin        peripheral
 *   host link TX / RX   PA9 / PA10 USART1 (1 Mbaud 8N1, DMA1 ch4 TX, ch5 RX)
 *   encoder FL A / B    PA0 / PA1  TIM5 CH1 / CH2
 *   encoder RL A / B    PA15 / PB3 TIM2 CH1 / CH2 (partial remap 1; JTAG off, SWD stays)
 *   encoder FR A / B    PA6 / PA7  TIM3 CH1 / CH2
 *   encoder RR A / B    PB6 / PB7  TIM4 CH1 / CH2
 *   PWM FL, RL, FR, RR  PC6..PC9   TIM8 CH1..CH4 (20 kHz)
 *   DIR FL, RL, FR, RR  PB12..PB15 GPIO push-pull (1 = forward before MOTOR_SIGN)
 *   drivers enable      PB5        GPIO push-pull, 1 = enabled (pull it down on the board: off in reset)
 *   MPU6050 SCL / SDA   PB8 / PB9  I2C1 (remapped), 400 kHz, 4.7 kOhm pull-ups to 3.3 V
 *   supply sense        PC0        ADC1 IN10, divider 39 kOhm / 10 kOhm from the motor supply
 *   SWDIO / SWCLK       PA13/PA14  ST-Link
 *   BOOT0               pin 60     high at reset: system bootloader on USART1 (stm32flash)
 */
#ifndef FW_BOARD_CONFIG_H
#define FW_BOARD_CONFIG_H

#define BOARD_NAME "f103rc"

/* Clocks */
#define BOARD_HSE_HZ 8000000u
#define BOARD_SYSCLK_HZ 72000000u /* HSE x 9 */
#define BOARD_PCLK1_HZ 36000000u  /* APB1 = SYSCLK / 2 */
#define BOARD_PCLK2_HZ 72000000u  /* APB2 = SYSCLK */
#define BOARD_TIMCLK_HZ 72000000u /* timers on APB1 run at 2 x PCLK1 when its prescaler is not 1 (RM0008 §7.2) */
#define BOARD_LINK_BAUD 1000000u
#define BOARD_PWM_HZ 20000u
#define BOARD_I2C_HZ 400000u

/* Motors: nominal values of a 12 V brushed gear motor of the JGB37-520 class, 30:1 (stall torque at the
 * wheel 2.5 N*m, no-load speed 32 rad/s). Measure your motors (docs/firmware.md) and put the values here. */
#define MOTOR_KT_NM_PER_A 0.0125f  /* torque constant = back-EMF constant (V s/rad), motor side */
#define MOTOR_R_OHM 1.8f           /* winding resistance, terminal to terminal */
#define MOTOR_GEAR_RATIO 30.0f     /* motor turns per wheel turn */
#define MOTOR_DUTY_MAX 9800        /* of 10000: the H-bridges' bootstrap needs a short off time */
#define MOTOR_SIGN {1, 1, -1, -1}  /* +1: DIR high drives the wheel forward (right side mounted mirrored) */

/* Encoders: 11 pulses per motor turn x 4 edges x gear 30 = 1320; the robots' encoders give 1440 */
#define ENCODER_COUNTS_PER_REV 1440u
#define ENCODER_SIGN {1, 1, -1, -1}           /* +1: the counter counts up when the wheel turns forward */
#define ENCODER_MAX_COUNTS_PER_S 25000u       /* 3x the no-load speed: faster is a broken encoder or noise */

/* Motor supply (3S Li-ion or a 12 V pack) */
#define SUPPLY_DIVIDER_NUM 49u /* (39 k + 10 k) / 10 k */
#define SUPPLY_DIVIDER_DEN 10u
#define SUPPLY_UNDERVOLTAGE_MV 9900u       /* 3.3 V per cell */
#define SUPPLY_UNDERVOLTAGE_CLEAR_MV 10500u

/* MPU6050 set-up: must match the fleet file's sensors section (gyro +-250 deg/s, accel +-2 g, DLPF 3,
 * 1 kHz internal sample rate) */
#define MPU6050_DLPF_CFG 3u
#define MPU6050_FS_SEL 0u  /* +-250 deg/s */
#define MPU6050_AFS_SEL 0u /* +-2 g */
#define MPU6050_SMPLRT_DIV_VALUE 0u

/* Independent watchdog: LSI 40 kHz (30-60 kHz) / 8, reload 500: 100 ms (67-133 ms) */
#define IWDG_PRESCALER_CODE 1u /* /8 */
#define IWDG_RELOAD 500u

#ifndef FIRMWARE_ID
#define FIRMWARE_ID 0u
#endif

#endif /* FW_BOARD_CONFIG_H */
