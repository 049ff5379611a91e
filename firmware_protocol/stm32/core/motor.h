/*
 * motor.h - wheel torque to PWM duty through the open-loop model of a brushed DC motor behind a gearbox:
 *
 *     current     i = tau_wheel / (N * k_t)                     (N gear ratio, k_t torque constant)
 *     voltage     u = i * R + k_e * N * omega_wheel             (back-EMF, k_e = k_t in SI units)
 *     duty        d = u / V_supply, clipped to +-duty_max
 *
 * Gearbox losses and the winding inductance (electrical time constant L/R, well below the 1 ms tick) are
 * neglected. The inverse, tau = N k_t (d V - k_e N omega) / R, is what the plant bridge applies to the wheels.
 */
#ifndef FW_MOTOR_H
#define FW_MOTOR_H

#include <stdint.h>

#define MOTOR_DUTY_FULL 10000 /* duty units per period */

typedef struct {
    float kt_nm_per_a;   /* motor side; also k_e in V s/rad */
    float r_ohm;         /* winding resistance */
    float gear_ratio;    /* motor turns per wheel turn */
    int16_t duty_max;    /* in 1/MOTOR_DUTY_FULL */
} motor_params_t;

/* Duty (signed, 1/MOTOR_DUTY_FULL) for a wheel torque at a wheel speed from a supply voltage. Zero when the
 * supply is below 1 V (unknown or absent). */
int16_t motor_duty(const motor_params_t *p, float torque_nm, float wheel_radps, float supply_v);

#endif /* FW_MOTOR_H */
