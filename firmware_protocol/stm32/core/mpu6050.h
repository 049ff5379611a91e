/* mpu6050.h - the MPU6050 registers this firmware uses (InvenSense RM-MPU-6000A-00 rev 4.2, §3-§4). */
#ifndef FW_MPU6050_H
#define FW_MPU6050_H

#define MPU6050_I2C_ADDR 0x68u     /* AD0 low */
#define MPU6050_SMPLRT_DIV 0x19u   /* §4.2: sample rate = gyro output rate / (1 + div) */
#define MPU6050_CONFIG 0x1Au       /* §4.3: DLPF_CFG bits 2:0 */
#define MPU6050_GYRO_CONFIG 0x1Bu  /* §4.4: FS_SEL bits 4:3 */
#define MPU6050_ACCEL_CONFIG 0x1Cu /* §4.5: AFS_SEL bits 4:3 */
#define MPU6050_ACCEL_XOUT_H 0x3Bu /* §4.17-4.19: 14 bytes ACCEL x,y,z, TEMP, GYRO x,y,z, big-endian */
#define MPU6050_PWR_MGMT_1 0x6Bu   /* §4.28: CLKSEL 1 = PLL with the X gyro; SLEEP bit 6 */
#define MPU6050_WHO_AM_I 0x75u     /* §4.32: reads 0x68 */
#define MPU6050_WHO_AM_I_VALUE 0x68u
#define MPU6050_BURST_LEN 14u

#endif /* FW_MPU6050_H */
