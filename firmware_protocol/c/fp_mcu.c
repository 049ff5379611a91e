/* fp_mcu.c - arming, command watchdog, scheduling (firmware_protocol/SPEC.md section 7). C99, no float. */
#include "fp_mcu.h"

#include <string.h>

#define US_PER_S 1000000ul

/* a >= b on the wrapping microsecond clock */
static int time_reached(uint32_t now, uint32_t when) { return (uint32_t)(now - when) < 0x80000000ul; }

static void zero_output(fp_mcu_t *m)
{
    int k;
    for (k = 0; k < 4; k++) m->torque_mnm[k] = 0;
    m->enabled = 0;
    m->limited = 0;
}

static void disarm(fp_mcu_t *m)
{
    m->armed = 0;
    zero_output(m);
}

void fp_mcu_init(fp_mcu_t *m, uint32_t firmware_id, uint32_t now_us)
{
    memset(m, 0, sizeof *m);
    m->firmware_id = firmware_id;
    m->watchdog_ms = FP_WATCHDOG_MS_DEFAULT;
    m->torque_limit_mnm = FP_TORQUE_LIMIT_MNM_DEFAULT;
    m->telemetry_hz = FP_TELEMETRY_HZ_DEFAULT;
    m->next_telemetry_us = now_us;
    m->next_stats_us = now_us + FP_STATS_PERIOD_MS * 1000ul;
}

static uint32_t since_cmd(const fp_mcu_t *m, uint32_t now_us) { return (uint32_t)(now_us - m->last_cmd_us); }

static int timed_out(const fp_mcu_t *m, uint32_t now_us)
{
    return !m->have_cmd || since_cmd(m, now_us) > (uint32_t)m->watchdog_ms * 1000ul;
}

int fp_mcu_raise_fault(fp_mcu_t *m, uint16_t fault, uint32_t detail, uint32_t now_us, fp_msg_t *report)
{
    int newly = (m->faults & fault) != fault;
    m->faults = (uint16_t)(m->faults | fault);
    if (fault & FP_FAULTS_DISARMING) disarm(m);
    if (!newly) return 0;
    memset(report, 0, sizeof *report);
    report->type = FP_FAULT_REPORT;
    report->u.fault_report.fault = fault;
    report->u.fault_report.faults = m->faults;
    report->u.fault_report.mcu_time_us = now_us;
    report->u.fault_report.detail = detail;
    return 1;
}

static void ack(fp_msg_t *r, const fp_msg_t *in, uint8_t status)
{
    memset(r, 0, sizeof *r);
    r->type = FP_ACK;
    r->u.ack.acked_type = in->type;
    r->u.ack.acked_seq = in->seq;
    r->u.ack.status = status;
}

static int16_t clip(int16_t v, uint16_t limit, uint8_t *limited)
{
    int32_t lim = (int32_t)limit;
    if ((int32_t)v > lim) {
        *limited = 1;
        return (int16_t)lim;
    }
    if ((int32_t)v < -lim) {
        *limited = 1;
        return (int16_t)(-lim);
    }
    return v;
}

int fp_mcu_on_message(fp_mcu_t *m, const fp_msg_t *in, uint32_t now_us, fp_msg_t *replies)
{
    int k;
    uint8_t status;
    switch (in->type) {
    case FP_HELLO:
        memset(&replies[0], 0, sizeof replies[0]);
        replies[0].type = FP_HELLO;
        replies[0].u.hello.protocol_version = (uint8_t)FP_PROTOCOL_VERSION;
        replies[0].u.hello.firmware_id = m->firmware_id;
        replies[0].u.hello.schema_hash = FP_SCHEMA_HASH;
        if (in->u.hello.protocol_version == FP_PROTOCOL_VERSION && in->u.hello.schema_hash == FP_SCHEMA_HASH) {
            m->hello_ok = 1;
            m->version_bad = 0;
            return 1;
        }
        m->hello_ok = 0;
        m->version_bad = 1;
        return 1 + fp_mcu_raise_fault(m, FP_FAULT_VERSION, in->u.hello.schema_hash, now_us, &replies[1]);
    case FP_ARM:
        if (!m->hello_ok) {
            status = m->version_bad ? FP_ACK_REFUSED_VERSION : FP_ACK_REFUSED_NO_HELLO;
        } else if (m->active_faults & FP_FAULTS_DISARMING) {
            status = FP_ACK_REFUSED_FAULT;
        } else {
            status = FP_ACK_OK;
            m->armed = 1;
            m->faults = m->active_faults; /* clear latched faults whose condition is gone */
            m->have_cmd = 1;              /* the watchdog runs from the Arm */
            m->last_cmd_us = now_us;
            zero_output(m);
        }
        ack(&replies[0], in, status);
        return 1;
    case FP_DISARM:
        disarm(m);
        ack(&replies[0], in, FP_ACK_OK);
        return 1;
    case FP_CONFIG:
        if (m->armed) {
            status = FP_ACK_REFUSED_ARMED;
        } else if (in->u.config.watchdog_ms < FP_WATCHDOG_MS_MIN || in->u.config.watchdog_ms > FP_WATCHDOG_MS_MAX ||
                   in->u.config.torque_limit_mnm > FP_TORQUE_LIMIT_MNM_MAX ||
                   in->u.config.telemetry_hz < FP_TELEMETRY_HZ_MIN ||
                   in->u.config.telemetry_hz > FP_TELEMETRY_HZ_MAX) {
            status = FP_ACK_OUT_OF_RANGE;
        } else {
            status = FP_ACK_OK;
            m->watchdog_ms = in->u.config.watchdog_ms;
            m->torque_limit_mnm = in->u.config.torque_limit_mnm;
            m->telemetry_hz = in->u.config.telemetry_hz;
            m->next_telemetry_us = now_us;
        }
        ack(&replies[0], in, status);
        return 1;
    case FP_PING:
        memset(&replies[0], 0, sizeof replies[0]);
        replies[0].type = FP_PONG;
        replies[0].u.pong.host_time_us = in->u.ping.host_time_us;
        replies[0].u.pong.mcu_rx_us = now_us;
        replies[0].u.pong.mcu_tx_us = now_us;
        return 1;
    case FP_TORQUE_COMMAND:
        m->last_cmd_seq = in->seq;
        m->have_cmd = 1;
        m->last_cmd_us = now_us;
        zero_output(m);
        if (m->armed && (in->u.torque_command.enable & 1u)) {
            m->enabled = 1;
            for (k = 0; k < 4; k++)
                m->torque_mnm[k] = clip(in->u.torque_command.torque_mnm[k], m->torque_limit_mnm, &m->limited);
        }
        return 0;
    default:
        return 0; /* host-bound types: ignored */
    }
}

static int due(uint32_t *next, uint32_t period, uint32_t now_us)
{
    if (!time_reached(now_us, *next)) return 0;
    *next += period;
    if (time_reached(now_us, *next)) *next = now_us + period; /* fell behind: skip, do not burst */
    return 1;
}

unsigned fp_mcu_tick(fp_mcu_t *m, uint32_t now_us, fp_msg_t *report)
{
    unsigned ev = 0;
    if (m->armed && timed_out(m, now_us)) {
        uint32_t elapsed = since_cmd(m, now_us);
        if (m->watchdog_trips != 0xFFFFu) m->watchdog_trips++;
        if (fp_mcu_raise_fault(m, FP_FAULT_WATCHDOG, elapsed, now_us, report)) ev |= FP_EV_FAULT;
    }
    if (due(&m->next_telemetry_us, US_PER_S / m->telemetry_hz, now_us)) ev |= FP_EV_TELEMETRY;
    if (due(&m->next_stats_us, FP_STATS_PERIOD_MS * 1000ul, now_us)) ev |= FP_EV_STATS;
    return ev;
}

uint16_t fp_mcu_status(const fp_mcu_t *m, uint32_t now_us)
{
    uint16_t s = 0;
    if (m->armed) s |= FP_STATUS_ARMED;
    if (m->enabled) s |= FP_STATUS_ENABLED;
    if (m->hello_ok) s |= FP_STATUS_HELLO_OK;
    if (m->faults) s |= FP_STATUS_FAULT;
    if (timed_out(m, now_us)) s |= FP_STATUS_CMD_TIMEOUT;
    if (m->limited) s |= FP_STATUS_TORQUE_LIMITED;
    return s;
}

void fp_mcu_fill_telemetry(const fp_mcu_t *m, uint32_t now_us, fp_msg_t *t)
{
    memset(t, 0, sizeof *t);
    t->type = FP_TELEMETRY;
    t->u.telemetry.mcu_time_us = now_us;
    t->u.telemetry.status = fp_mcu_status(m, now_us);
    t->u.telemetry.faults = m->faults;
    t->u.telemetry.last_cmd_seq = m->last_cmd_seq;
}

static uint16_t sat16(uint32_t v) { return v > 0xFFFFu ? (uint16_t)0xFFFFu : (uint16_t)v; }

void fp_mcu_fill_stats(const fp_mcu_t *m, const fp_counters_t *rx, fp_msg_t *s)
{
    memset(s, 0, sizeof *s);
    s->type = FP_MCU_STATS;
    s->u.mcu_stats.rx_frames = rx->frames;
    s->u.mcu_stats.crc_errors = sat16(rx->crc_errors);
    s->u.mcu_stats.framing_errors = sat16(rx->framing_errors);
    s->u.mcu_stats.length_errors = sat16(rx->length_errors);
    s->u.mcu_stats.version_errors = sat16(rx->version_errors);
    s->u.mcu_stats.unknown_type = sat16(rx->unknown_type);
    s->u.mcu_stats.seq_lost = sat16(rx->seq_lost);
    s->u.mcu_stats.tx_overflows = m->tx_overflows;
    s->u.mcu_stats.watchdog_trips = m->watchdog_trips;
}
