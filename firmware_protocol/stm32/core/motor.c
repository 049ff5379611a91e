/* motor.c - see motor.h. */
#include "motor.h"

int16_t motor_duty(const motor_params_t *p, float torque_nm, float wheel_radps, float supply_v)
{
    float current_a, volts, d, lim;
    if (!(supply_v >= 1.0f)) return 0;
    current_a = torque_nm / (p->gear_ratio * p->kt_nm_per_a);
    volts = current_a * p->r_ohm + p->kt_nm_per_a * p->gear_ratio * wheel_radps;
    d = volts / supply_v * (float)MOTOR_DUTY_FULL;
    lim = (float)p->duty_max;
    if (d > lim) d = lim;
    if (d < -lim) d = -lim;
    return (int16_t)(d >= 0.0f ? d + 0.5f : d - 0.5f);
}
