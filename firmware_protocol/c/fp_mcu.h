/*
 * fp_mcu.h - the MCU side's session logic (SPEC.md section 7): version handshake, arming, the command
 * watchdog, torque limiting, telemetry and stats scheduling. Pure logic: no I/O, no interrupts, no float.
 *
 * Use from the firmware:
 *   static fp_mcu_t mcu;            fp_mcu_init(&mcu, FIRMWARE_ID, micros());
 *   on each decoded frame:          n = fp_mcu_on_message(&mcu, &msg, micros(), replies);  send replies[0..n)
 *   every tick (>= 1 kHz):          ev = fp_mcu_tick(&mcu, micros(), &report);
 *                                   if (ev & FP_EV_FAULT) send report;
 *                                   if (ev & FP_EV_TELEMETRY) { fp_mcu_fill_telemetry(&mcu, now, &t); fill sensors; send }
 *                                   if (ev & FP_EV_STATS) { fp_mcu_fill_stats(&mcu, &decoder.counters, &s); send }
 *   apply mcu.torque_mnm[0..3] to the motor drivers after every call (zero unless armed and enabled).
 *   hardware faults:                n = fp_mcu_raise_fault(&mcu, FP_FAULT_OVERCURRENT, detail, now, &report);
 *   condition still present:        mcu.active_faults (bits): Arm is refused while any is set.
 *
 * Times are the MCU's free-running microsecond counter (uint32, wraps every 71.6 min); every comparison is
 * done on unsigned differences, so the wrap is harmless as long as the module is ticked at least every 35 min.
 */
#ifndef FP_MCU_H
#define FP_MCU_H

#include "fp_protocol.h"

#ifdef __cplusplus
extern "C" {
#endif

#define FP_EV_TELEMETRY 1u /* a Telemetry frame is due */
#define FP_EV_STATS 2u     /* an McuStats frame is due */
#define FP_EV_FAULT 4u     /* *report holds a FaultReport to send (the watchdog tripped) */

#define FP_MCU_MAX_REPLIES 2

typedef struct {
    uint32_t firmware_id;
    /* session */
    uint8_t armed;
    uint8_t hello_ok;    /* a Hello with our version and schema hash arrived */
    uint8_t version_bad; /* the last Hello had another version or schema hash */
    uint8_t enabled;     /* armed and the last command had enable set */
    uint8_t limited;     /* the last command was clipped to the torque limit */
    uint16_t faults;         /* latched fault bits */
    uint16_t active_faults;  /* set by the firmware: conditions still present (refuse Arm) */
    /* configuration */
    uint16_t watchdog_ms;
    uint16_t torque_limit_mnm;
    uint16_t telemetry_hz;
    /* command watchdog */
    uint8_t have_cmd; /* a TorqueCommand (or Arm) restarted the watchdog at last_cmd_us */
    uint32_t last_cmd_us;
    uint16_t last_cmd_seq;
    /* output */
    int16_t torque_mnm[4];
    /* scheduling */
    uint32_t next_telemetry_us;
    uint32_t next_stats_us;
    /* counters */
    uint16_t watchdog_trips;
    uint16_t tx_overflows; /* the firmware increments it when its UART TX buffer was full */
} fp_mcu_t;

void fp_mcu_init(fp_mcu_t *m, uint32_t firmware_id, uint32_t now_us);

/* Handle one decoded message. Writes up to FP_MCU_MAX_REPLIES messages to send into replies (seq left 0 for
 * the caller's fp_encoder_t) and returns how many. */
int fp_mcu_on_message(fp_mcu_t *m, const fp_msg_t *in, uint32_t now_us, fp_msg_t *replies);

/* Call from the periodic tick. Returns FP_EV_* bits; on FP_EV_FAULT, *report holds the FaultReport. */
unsigned fp_mcu_tick(fp_mcu_t *m, uint32_t now_us, fp_msg_t *report);

/* Latch a fault raised by the firmware (disarms unless it is FP_FAULT_RX_OVERRUN). Returns 1 and fills
 * *report if the bit was not latched yet (send the report), else 0. */
int fp_mcu_raise_fault(fp_mcu_t *m, uint16_t fault, uint32_t detail, uint32_t now_us, fp_msg_t *report);

/* Telemetry.status bits now. */
uint16_t fp_mcu_status(const fp_mcu_t *m, uint32_t now_us);

/* Fill type, mcu_time_us, status, faults, last_cmd_seq of a Telemetry; zero the sensor fields. */
void fp_mcu_fill_telemetry(const fp_mcu_t *m, uint32_t now_us, fp_msg_t *t);

/* Fill an McuStats from the decoder's counters (saturating to 16 bits). */
void fp_mcu_fill_stats(const fp_mcu_t *m, const fp_counters_t *rx, fp_msg_t *s);

#ifdef __cplusplus
}
#endif
#endif /* FP_MCU_H */
