/*
 * fp_tool.c - host-side harness for the C codec, used by the test suite's Python-C cross-check.
 *   fp_tool decode    stdin: raw bytes  -> one JSON line per message (as Python's to_json), then {"summary":...}
 *   fp_tool reencode  stdin: raw bytes  -> the hex of each decoded message re-encoded by the C encoder
 *   fp_tool mcu       stdin: lines "<now_us> <hex bytes or ->": feed the bytes to the decoder and fp_mcu, tick,
 *                     print "<now_us> tx <hex>" per frame sent and "<now_us> out <armed> <t0> <t1> <t2> <t3>"
 *   fp_tool schema    the compiled-in FP_PROTOCOL_VERSION and FP_SCHEMA_HASH
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fp_mcu.h"
#include "fp_protocol.h"

static const char *type_name(uint8_t t)
{
    switch (t) {
    case FP_HELLO: return "Hello";
    case FP_ACK: return "Ack";
    case FP_PING: return "Ping";
    case FP_PONG: return "Pong";
    case FP_CONFIG: return "Config";
    case FP_ARM: return "Arm";
    case FP_DISARM: return "Disarm";
    case FP_TORQUE_COMMAND: return "TorqueCommand";
    case FP_TELEMETRY: return "Telemetry";
    case FP_FAULT_REPORT: return "FaultReport";
    case FP_MCU_STATS: return "McuStats";
    default: return "?";
    }
}

static void print_json(const fp_msg_t *m)
{
    printf("{\"type\":\"%s\",\"seq\":%u", type_name(m->type), (unsigned)m->seq);
    switch (m->type) {
    case FP_HELLO:
        printf(",\"protocol_version\":%u,\"firmware_id\":%lu,\"schema_hash\":%lu", (unsigned)m->u.hello.protocol_version,
               (unsigned long)m->u.hello.firmware_id, (unsigned long)m->u.hello.schema_hash);
        break;
    case FP_ACK:
        printf(",\"acked_type\":%u,\"acked_seq\":%u,\"status\":%u", (unsigned)m->u.ack.acked_type,
               (unsigned)m->u.ack.acked_seq, (unsigned)m->u.ack.status);
        break;
    case FP_PING: printf(",\"host_time_us\":%llu", (unsigned long long)m->u.ping.host_time_us); break;
    case FP_PONG:
        printf(",\"host_time_us\":%llu,\"mcu_rx_us\":%lu,\"mcu_tx_us\":%lu", (unsigned long long)m->u.pong.host_time_us,
               (unsigned long)m->u.pong.mcu_rx_us, (unsigned long)m->u.pong.mcu_tx_us);
        break;
    case FP_CONFIG:
        printf(",\"watchdog_ms\":%u,\"torque_limit_mnm\":%u,\"telemetry_hz\":%u", (unsigned)m->u.config.watchdog_ms,
               (unsigned)m->u.config.torque_limit_mnm, (unsigned)m->u.config.telemetry_hz);
        break;
    case FP_TORQUE_COMMAND: {
        const fp_torque_command_t *c = &m->u.torque_command;
        printf(",\"torque_mnm\":[%d,%d,%d,%d],\"enable\":%s", c->torque_mnm[0], c->torque_mnm[1], c->torque_mnm[2],
               c->torque_mnm[3], c->enable ? "true" : "false");
        break;
    }
    case FP_TELEMETRY: {
        const fp_telemetry_t *t = &m->u.telemetry;
        printf(",\"mcu_time_us\":%lu,\"encoder_counts\":[%ld,%ld,%ld,%ld]", (unsigned long)t->mcu_time_us,
               (long)t->encoder_counts[0], (long)t->encoder_counts[1], (long)t->encoder_counts[2],
               (long)t->encoder_counts[3]);
        printf(",\"gyro_raw\":[%d,%d,%d],\"accel_raw\":[%d,%d,%d]", t->gyro_raw[0], t->gyro_raw[1], t->gyro_raw[2],
               t->accel_raw[0], t->accel_raw[1], t->accel_raw[2]);
        printf(",\"status\":%u,\"faults\":%u,\"last_cmd_seq\":%u", (unsigned)t->status, (unsigned)t->faults,
               (unsigned)t->last_cmd_seq);
        break;
    }
    case FP_FAULT_REPORT:
        printf(",\"fault\":%u,\"faults\":%u,\"mcu_time_us\":%lu,\"detail\":%lu", (unsigned)m->u.fault_report.fault,
               (unsigned)m->u.fault_report.faults, (unsigned long)m->u.fault_report.mcu_time_us,
               (unsigned long)m->u.fault_report.detail);
        break;
    case FP_MCU_STATS: {
        const fp_mcu_stats_t *s = &m->u.mcu_stats;
        printf(",\"rx_frames\":%lu,\"crc_errors\":%u,\"framing_errors\":%u,\"length_errors\":%u", (unsigned long)s->rx_frames,
               (unsigned)s->crc_errors, (unsigned)s->framing_errors, (unsigned)s->length_errors);
        printf(",\"version_errors\":%u,\"unknown_type\":%u,\"seq_lost\":%u,\"tx_overflows\":%u,\"watchdog_trips\":%u",
               (unsigned)s->version_errors, (unsigned)s->unknown_type, (unsigned)s->seq_lost, (unsigned)s->tx_overflows,
               (unsigned)s->watchdog_trips);
        break;
    }
    default: break;
    }
    printf("}\n");
}

static void print_counters(const fp_counters_t *c)
{
    printf("{\"summary\":{\"bytes_in\":%lu,\"frames\":%lu,\"crc_errors\":%lu,\"framing_errors\":%lu,"
           "\"length_errors\":%lu,\"version_errors\":%lu,\"unknown_type\":%lu,\"bytes_dropped\":%lu,"
           "\"resyncs\":%lu,\"seq_lost\":%lu}}\n",
           (unsigned long)c->bytes_in, (unsigned long)c->frames, (unsigned long)c->crc_errors,
           (unsigned long)c->framing_errors, (unsigned long)c->length_errors, (unsigned long)c->version_errors,
           (unsigned long)c->unknown_type, (unsigned long)c->bytes_dropped, (unsigned long)c->resyncs,
           (unsigned long)c->seq_lost);
}

static void print_hex(const uint8_t *b, size_t n)
{
    size_t i;
    for (i = 0; i < n; i++) printf("%02x", b[i]);
}

static fp_decoder_t dec; /* static, as on the MCU */

static int run_decode(int reencode)
{
    int ch;
    fp_msg_t m;
    uint8_t frame[FP_MAX_FRAME];
    fp_decoder_init(&dec);
    while ((ch = getchar()) != EOF) {
        if (fp_decoder_push(&dec, (uint8_t)ch, &m)) {
            if (reencode) {
                size_t n = fp_encode(&m, frame, sizeof frame);
                print_hex(frame, n);
                printf("\n");
            } else {
                print_json(&m);
            }
        }
    }
    if (!reencode) print_counters(&dec.counters);
    return 0;
}

static fp_mcu_t mcu;
static fp_encoder_t enc;

static void send(unsigned long now, fp_msg_t *m)
{
    uint8_t frame[FP_MAX_FRAME];
    size_t n = fp_encoder_encode(&enc, m, frame, sizeof frame);
    printf("%lu tx ", now);
    print_hex(frame, n);
    printf("\n");
}

static int hexval(int c)
{
    if (c >= '0' && c <= '9') return c - '0';
    if (c >= 'a' && c <= 'f') return c - 'a' + 10;
    if (c >= 'A' && c <= 'F') return c - 'A' + 10;
    return -1;
}

static int run_mcu(void)
{
    char line[4096];
    fp_decoder_init(&dec);
    fp_mcu_init(&mcu, 0xC0FFEEu, 0);
    while (fgets(line, sizeof line, stdin)) {
        char *p = line, *end;
        unsigned long now = strtoul(p, &end, 10);
        fp_msg_t in, replies[FP_MCU_MAX_REPLIES], ev_msg;
        unsigned ev;
        int k;
        if (end == p) continue;
        p = end;
        while (*p == ' ') p++;
        while (hexval(p[0]) >= 0 && hexval(p[1]) >= 0) {
            uint8_t b = (uint8_t)(hexval(p[0]) * 16 + hexval(p[1]));
            p += 2;
            if (fp_decoder_push(&dec, b, &in)) {
                int n = fp_mcu_on_message(&mcu, &in, (uint32_t)now, replies);
                for (k = 0; k < n; k++) send(now, &replies[k]);
            }
        }
        ev = fp_mcu_tick(&mcu, (uint32_t)now, &ev_msg);
        if (ev & FP_EV_FAULT) send(now, &ev_msg);
        if (ev & FP_EV_TELEMETRY) {
            fp_mcu_fill_telemetry(&mcu, (uint32_t)now, &ev_msg);
            send(now, &ev_msg);
        }
        if (ev & FP_EV_STATS) {
            fp_mcu_fill_stats(&mcu, &dec.counters, &ev_msg);
            send(now, &ev_msg);
        }
        printf("%lu out %u %d %d %d %d\n", now, (unsigned)mcu.armed, mcu.torque_mnm[0], mcu.torque_mnm[1],
               mcu.torque_mnm[2], mcu.torque_mnm[3]);
    }
    return 0;
}

int main(int argc, char **argv)
{
    if (argc == 2 && strcmp(argv[1], "decode") == 0) return run_decode(0);
    if (argc == 2 && strcmp(argv[1], "reencode") == 0) return run_decode(1);
    if (argc == 2 && strcmp(argv[1], "mcu") == 0) return run_mcu();
    if (argc == 2 && strcmp(argv[1], "schema") == 0) {
        printf("%u 0x%08lx\n", (unsigned)FP_PROTOCOL_VERSION, (unsigned long)FP_SCHEMA_HASH);
        return 0;
    }
    fprintf(stderr, "usage: fp_tool decode|reencode|mcu|schema\n");
    return 2;
}
