/*
 * board.c (qemu) - the board layer for QEMU's stm32vldiscovery machine.
 *
 * QEMU models the USARTs (at the F1 addresses; no baud rate: BRR is ignored) and SysTick, but no RCC, GPIO,
 * I2C, DMA, timers or IWDG: nothing here waits for a ready bit or touches those blocks. The host link is
 * USART1, interrupt driven on receive (RXNE into a ring), transmitting from a ring (see usart_isr); the
 * plant bridge (bridge.h) is USART2, the same way. Encoder counters, the MPU6050's registers and the supply
 * voltage arrive in Sensors frames from hil_mock, each the answer to a Sample request sent at the sampling
 * instant; the PWM duties leave in Drive frames. Once the plant routes so (Route), the Sensors frames and the
 * host's bytes come from files by semihosting instead (QEMU's USART takes one byte per main-loop iteration of
 * its own; see docs/firmware.md). Between interrupts the CPU sleeps (WFI).
 */
#include <string.h>

#include "board.h"
#include "bridge.h"
#include "motor.h"
#include "mpu6050.h"
#include "regs.h"

#define LINK_RX_RING 256u
#define LINK_TX_RING 512u
#define BR_RX_RING 128u
#define BR_TX_RING 256u

typedef struct {
    uint8_t *buf;
    uint16_t size;
    volatile uint16_t head, tail;
} ring_t;

static uint8_t link_rx_buf[LINK_RX_RING], link_tx_buf[LINK_TX_RING], br_rx_buf[BR_RX_RING], br_tx_buf[BR_TX_RING];
static ring_t link_rx = {link_rx_buf, LINK_RX_RING, 0, 0}, link_tx = {link_tx_buf, LINK_TX_RING, 0, 0};
static ring_t br_rx = {br_rx_buf, BR_RX_RING, 0, 0}, br_tx = {br_tx_buf, BR_TX_RING, 0, 0};
static volatile uint8_t rx_overrun;
static volatile uint32_t ms_count, ticks_pending;

static br_decoder_t br_dec;
static uint16_t br_seq;
static uint16_t enc_cnt[4];
static uint8_t mpu[MPU6050_BURST_LEN];
static uint32_t supply_mv;
static uint8_t imu_ok, have_sensors;
static uint32_t sensors_us, drive_us, boot_us, request_us;
static uint32_t counts_us; /* the Sample request whose answer holds enc_cnt (board_encoder_us) */
static volatile uint8_t sample_pending;
static uint16_t sample_seq;
static int sensors_file = -1; /* semihosting handle of the plant's sensors.bin, once the plant routes so */
static int link_file = -1;    /* semihosting handle of link.bin (the host's bytes), once the plant routes so */
static uint32_t link_off;     /* bytes of link.bin taken so far */
static int link_tx_fifo = -1, br_tx_fifo = -1; /* semihosting handles of the plant's FIFOs for our bytes */
static br_decoder_t file_dec;
static int16_t last_duty[4];
static uint8_t last_enable = 0xFFu;

static void sample_for_back_emf(void);

static uint16_t ring_used(const ring_t *r) { return (uint16_t)((r->head + r->size - r->tail) % r->size); }

static int ring_put_all(ring_t *r, const uint8_t *data, size_t n)
{
    size_t k;
    if (n > (size_t)(r->size - 1u - ring_used(r))) return 0;
    for (k = 0; k < n; k++) {
        r->buf[r->head] = data[k];
        r->head = (uint16_t)((r->head + 1u) % r->size);
    }
    return 1;
}

static int ring_get(ring_t *r, uint8_t *b)
{
    if (r->head == r->tail) return 0;
    *b = r->buf[r->tail];
    r->tail = (uint16_t)((r->tail + 1u) % r->size);
    return 1;
}

/* ARM semihosting (ARM DUI 0471, "Semihosting operations"): QEMU runs it with -semihosting-config
 * enable=on,target=native. Used only after the plant asked for it (Route): a BKPT 0xAB without semihosting
 * would be a HardFault. */
static int semihost(int op, void *arg)
{
    register int r0 __asm("r0") = op;
    register void *r1 __asm("r1") = arg;
    __asm volatile("bkpt 0xAB" : "+r"(r0) : "r"(r1) : "memory");
    return r0;
}

/* -- time: SysTick on the 24 MHz core clock (PM0056 §4.5) ---------------------------------------------- */

/* Tickless, once the µs clock is SYS_ELAPSED (below): SysTick no longer beats every millisecond but is
 * programmed before each sleep for the core's next event (app_next_event_us) or the board's own next chore,
 * and board_take_tick hands the core one tick per millisecond elapsed on that clock since the last: the core
 * counts the same ticks at the same rate, it runs them at the next wake-up (an interrupt from the plant or
 * the host, or that programmed one). QEMU's vCPU then wakes a few hundred times a second instead of 1000. */
static uint8_t tickless;
static uint32_t next_tick_us;  /* the core's next 1 ms tick, on the µs clock */
static uint32_t wake_at_us;    /* what SysTick is programmed for, while wake_armed */
static volatile uint8_t wake_armed;

void systick_handler(void)
{
    ms_count++;
    if (tickless) wake_armed = 0;
    else ticks_pending++;
}

static uint32_t systick_micros(void)
{
    uint32_t m1, m2, val;
    do {
        m1 = ms_count;
        val = SYSTICK->CVR;
        m2 = ms_count;
    } while (m1 != m2);
    return m1 * 1000u + (SYSTICK->RVR - val) / (BOARD_SYSCLK_HZ / 1000000u);
}

/* The µs clock. Counting SysTicks loses time whenever the host runs QEMU late (a tick interrupt missed is a
 * millisecond gone), while the plant keeps real time: once the plant has asked for the file route (QEMU then
 * has semihosting), the clock is SYS_ELAPSED, QEMU's own clock since start-up (nanoseconds, SYS_TICKFREQ),
 * continued from the SysTick count without a jump. It stands in for the robot's TIM6, which QEMU lacks.
 * The CPU reads it at least every BRIDGE_MAX_SLEEP_US (SysTick wakes it by then); a gap of more than
 * BRIDGE_STALL_US means QEMU itself was not run by the host, and the MCU's clock then stands still like a core halted by a debugger (beyond
 * BRIDGE_STALL_US): the watchdog measures the firmware's time, not the emulator's starvation. */
static uint32_t elapsed_div; /* SYS_ELAPSED ticks per µs; 0: count SysTicks */
static uint32_t elapsed_offset_us, elapsed_last_us, stalled_us;

static uint32_t elapsed_us(void)
{
    uint32_t blk[2] = {0, 0};
    if (semihost(0x30, blk) != 0) return 0; /* SYS_ELAPSED */
    return (uint32_t)((((uint64_t)blk[1] << 32) | blk[0]) / elapsed_div);
}

static void use_elapsed_clock(void)
{
    int freq = semihost(0x31, NULL); /* SYS_TICKFREQ */
    uint32_t now;
    if (freq < 1000000 || elapsed_div != 0u) return;
    now = systick_micros();
    elapsed_div = (uint32_t)freq / 1000000u;
    elapsed_last_us = elapsed_us();
    elapsed_offset_us = now - elapsed_last_us;
    next_tick_us = now + 1000u;
    cpu_irq_disable();
    ticks_pending = 0;
#ifndef BRIDGE_TICK_EVERY_MS /* the 1 kHz SysTick kept (bench/bench_pil.py's baseline) */
    tickless = 1;
#endif
    cpu_irq_enable();
}

static uint32_t elapsed_micros(void)
{
    uint32_t e, gap;
    cpu_irq_disable();
    e = elapsed_us();
    gap = e - elapsed_last_us;
    if (gap < 0x80000000u) {
        if (gap > BRIDGE_STALL_US) stalled_us += gap - BRIDGE_STALL_US;
        elapsed_last_us = e;
    }
    cpu_irq_enable();
    return elapsed_last_us + elapsed_offset_us - stalled_us;
}

uint32_t board_micros(void) { return elapsed_div ? elapsed_micros() : systick_micros(); }

static int reached(uint32_t now, uint32_t when) { return (uint32_t)(now - when) < 0x80000000u; }

int board_take_tick(void)
{
    uint32_t n;
    if (tickless) {
        uint32_t now = board_micros();
        if (!reached(now, next_tick_us)) return 0;
        n = (now - next_tick_us) / 1000u + 1u;
        next_tick_us += n * 1000u;
        return n > BRIDGE_TICKS_MAX ? (int)BRIDGE_TICKS_MAX : (int)n;
    }
    if (ticks_pending == 0u) return 0;
    cpu_irq_disable();
    ticks_pending = 0;
    cpu_irq_enable();
    return 1;
}

/* Of two instants within 2^31 µs of now, the earlier (one already past counts as now). */
static uint32_t sooner(uint32_t a, uint32_t b, uint32_t now)
{
    uint32_t da = reached(now, a) ? 0u : a - now, db = reached(now, b) ? 0u : b - now;
    return now + (da < db ? da : db);
}

static void wake_by(uint32_t wake_by_us)
{
    uint32_t now = board_micros(), t, d;
    /* what the core needs runs in a tick, and ticks fall on its millisecond grid */
    t = sooner(wake_by_us, drive_us + BRIDGE_DRIVE_PERIOD_US, now); /* board_set_outputs' refresh is a tick's */
    if (!reached(t, next_tick_us)) t = next_tick_us;
    t = sooner(t, request_us + BRIDGE_SAMPLE_PERIOD_US, now); /* board_poll's chores: no tick needed */
    t = sooner(t, boot_us + BRIDGE_BOOT_PERIOD_US, now);
    d = reached(now, t) ? 0u : t - now;
    if (d < BRIDGE_MIN_SLEEP_US) d = BRIDGE_MIN_SLEEP_US;
    if (d > BRIDGE_MAX_SLEEP_US) d = BRIDGE_MAX_SLEEP_US; /* never near BRIDGE_STALL_US */
    t = now + d;
    if (wake_armed && reached(t, wake_at_us) && t - wake_at_us < BRIDGE_MIN_SLEEP_US) return; /* as programmed */
    SYSTICK->CSR = 0;
    SYSTICK->RVR = d * (BOARD_SYSCLK_HZ / 1000000u) - 1u;
    SYSTICK->CVR = 0;
    wake_at_us = t;
    wake_armed = 1;
    SYSTICK->CSR = SYST_CSR_CLKSOURCE_CPU | SYST_CSR_TICKINT | SYST_CSR_ENABLE;
}

void board_idle(uint32_t wake_by_us)
{
    /* a sample awaited from the file is read at the next interrupt: the plant's doorbell (a 0x00 on USART2)
     * once it wrote the file, or the 1 ms SysTick at the latest before the tickless clock */
#ifndef BRIDGE_SAMPLE_BEFORE_TICKS
    sample_for_back_emf();
#endif
    if (link_rx.head != link_rx.tail || br_rx.head != br_rx.tail || ticks_pending != 0u) return;
    if (tickless) wake_by(wake_by_us);
    cpu_wfi();
}

/* -- USARTs (RM0008 §27.6; QEMU: TXE is always set, one received byte at a time) ------------------------ */

/* RX is interrupt driven: each received byte raises RXNE (a new edge: reading DR lowers the line). TX is not:
 * QEMU completes every DR write at once and keeps TXE set, so a TXE interrupt would hold the level-sensitive
 * line high and the NVIC model takes it only once (measured: the link stalled after a few bytes). The ring
 * is drained while TXE is set, right after each write and from the main loop. */
static void usart_isr(usart_t *u, ring_t *rx, int is_link)
{
    uint8_t byte = (uint8_t)u->DR; /* RXNE is the only enabled source; each SR or DR read costs QEMU a re-poll */
    if (!ring_put_all(rx, &byte, 1u) && is_link) rx_overrun = 1;
}

void usart1_handler(void) { usart_isr(USART1, &link_rx, 1); }
void usart2_handler(void) { usart_isr(USART2, &br_rx, 0); }

static void usart_drain(usart_t *u, ring_t *tx)
{
    uint8_t b;
    (void)u;
    while (ring_get(tx, &b)) u->DR = b; /* QEMU: TXE is always set (no SR read: it would cost a re-poll) */
}

/* Once routed so, a whole frame leaves in one SYS_WRITE to the plant's FIFO instead of one DR write (and one
 * QEMU chardev write) per byte; the ring is empty then (usart_write drains it at once), so no byte overtakes
 * another, and the plant reads what USART had sent before what the FIFO brings. */
static int usart_write(usart_t *u, ring_t *tx, const uint8_t *data, size_t n)
{
    int fifo = u == USART1 ? link_tx_fifo : br_tx_fifo, ok;
    if (fifo >= 0) {
        uint32_t args[3];
        args[0] = (uint32_t)fifo;
        args[1] = (uint32_t)(uintptr_t)data;
        args[2] = (uint32_t)n;
        return semihost(0x05, args) == 0; /* SYS_WRITE: returns the bytes not written */
    }
    ok = ring_put_all(tx, data, n);
    usart_drain(u, tx);
    return ok;
}

static void usart_init(usart_t *u)
{
    u->BRR = (BOARD_SYSCLK_HZ + BOARD_LINK_BAUD / 2u) / BOARD_LINK_BAUD; /* ignored by QEMU */
    u->CR1 = USART_CR1_UE | USART_CR1_TE | USART_CR1_RE | USART_CR1_RXNEIE;
}

int board_link_getc(uint8_t *b) { return ring_get(&link_rx, b); }
int board_link_write(const uint8_t *data, size_t n) { return usart_write(USART1, &link_tx, data, n); }
int board_link_overrun(void)
{
    int r = rx_overrun;
    rx_overrun = 0;
    return r;
}

/* -- the plant bridge ------------------------------------------------------------------------------------ */

static void bridge_send(uint8_t type, const uint8_t *payload, uint8_t len)
{
    uint8_t frame[BR_MAX_FRAME];
    size_t n = br_encode(type, br_seq, payload, len, frame, sizeof frame);
    if (n != 0u && usart_write(USART2, &br_tx, frame, n)) br_seq++;
}

static const int8_t motor_sign[4] = MOTOR_SIGN, enc_sign[4] = ENCODER_SIGN;

static void send_boot(void)
{
    uint8_t p[BR_LEN_BOOT];
    int k;
    br_put32(&p[0], FIRMWARE_ID);
    br_put32(&p[4], (uint32_t)(MOTOR_KT_NM_PER_A * 1e6f + 0.5f));
    br_put32(&p[8], (uint32_t)(MOTOR_R_OHM * 1e3f + 0.5f));
    br_put16(&p[12], (uint16_t)(MOTOR_GEAR_RATIO * 100.0f + 0.5f));
    br_put16(&p[14], (uint16_t)ENCODER_COUNTS_PER_REV);
    br_put16(&p[16], (uint16_t)MOTOR_DUTY_MAX);
    p[18] = p[19] = 0;
    for (k = 0; k < 4; k++) {
        if (motor_sign[k] < 0) p[18] |= (uint8_t)(1u << k);
        if (enc_sign[k] < 0) p[19] |= (uint8_t)(1u << k);
    }
    bridge_send(BR_BOOT, p, BR_LEN_BOOT);
    boot_us = board_micros();
}

static void send_drive(const int16_t duty[4], int enable)
{
    uint8_t p[BR_LEN_DRIVE];
    int k;
    for (k = 0; k < 4; k++) br_put16(&p[2 * k], (uint16_t)duty[k]);
    p[8] = enable ? 1u : 0u;
    bridge_send(BR_DRIVE, p, BR_LEN_DRIVE);
    drive_us = board_micros();
}

static int open_file(const char *name, size_t len, uint32_t mode)
{
    uint32_t args[3];
    args[0] = (uint32_t)(uintptr_t)name;
    args[1] = mode; /* 0 "r", 4 "w" */
    args[2] = (uint32_t)len;
    return semihost(0x01, args); /* SYS_OPEN */
}

static void open_sensors_file(void)
{
    static const char name[] = "sensors.bin";
    sensors_file = open_file(name, sizeof name - 1u, 0u);
}

static void open_link_file(void)
{
    static const char name[] = "link.bin";
    link_file = open_file(name, sizeof name - 1u, 0u);
    link_off = 0;
}

static void open_tx_fifos(void)
{
    static const char link_name[] = "link_tx.fifo", br_name[] = "bridge_tx.fifo";
    link_tx_fifo = open_file(link_name, sizeof link_name - 1u, 4u);
    br_tx_fifo = open_file(br_name, sizeof br_name - 1u, 4u);
}

/* The Route in effect, back to the plant: it moves the host's bytes to link.bin only once this says so. */
static void send_route(void)
{
    uint8_t flags = (uint8_t)((sensors_file >= 0 ? 1u : 0u) | (link_file >= 0 ? 2u : 0u) |
                              (link_tx_fifo >= 0 && br_tx_fifo >= 0 ? 4u : 0u));
    bridge_send(BR_ROUTE, &flags, BR_LEN_ROUTE);
}

static void take_sensors(const br_frame_t *f)
{
    uint8_t k;
    for (k = 0; k < 4u; k++) enc_cnt[k] = br_get16(&f->payload[2u * k]);
    memcpy(mpu, &f->payload[8], MPU6050_BURST_LEN);
    supply_mv = br_get16(&f->payload[22]);
    imu_ok = f->payload[24] & 1u;
    have_sensors = 1;
    sensors_us = board_micros();
    /* the plant samples its state when it reads the request: the answer to the last one holds its instant,
     * an older answer (a late one) at least the instant it arrived */
    counts_us = f->seq == sample_seq ? request_us : sensors_us;
    if (f->seq == sample_seq) sample_pending = 0;
}

/* The host's bytes the plant appended to link.bin since the last pass, into the receive ring as the USART1
 * interrupt would put them (at most what the ring has room for: the rest is read at the next pass, so the
 * file route never overruns). One SYS_FLEN per pass when nothing arrived. */
static void poll_link_file(void)
{
    uint8_t buf[64];
    uint32_t args[3], room, n;
    int len = semihost(0x0C, &link_file); /* SYS_FLEN */
    if (len < 0 || (uint32_t)len <= link_off) return;
    room = (uint32_t)(link_rx.size - 1u - ring_used(&link_rx));
    n = (uint32_t)len - link_off;
    if (n > room) n = room;
    if (n > sizeof buf) n = sizeof buf;
    if (n == 0u) return;
    args[0] = (uint32_t)link_file;
    args[1] = link_off;
    if (semihost(0x0A, args) != 0) return; /* SYS_SEEK */
    args[1] = (uint32_t)(uintptr_t)buf;
    args[2] = n;
    n -= (uint32_t)semihost(0x06, args); /* SYS_READ: returns the bytes not read */
    cpu_irq_disable(); /* the USART1 interrupt puts into the same ring */
    (void)ring_put_all(&link_rx, buf, n);
    cpu_irq_enable();
    link_off += n;
}

/* One read of the whole frame the plant last wrote (fixed length; a torn read fails its CRC: next pass). */
static void poll_sensors_file(void)
{
    uint8_t buf[BR_SENSORS_FRAME_LEN];
    uint32_t args[3];
    br_frame_t f;
    size_t k;
    args[0] = (uint32_t)sensors_file;
    args[1] = 0;
    if (semihost(0x0A, args) != 0) return; /* SYS_SEEK to 0 */
    args[1] = (uint32_t)(uintptr_t)buf;
    args[2] = sizeof buf;
    if (semihost(0x06, args) != 0) return; /* SYS_READ: returns the bytes not read */
    br_decoder_init(&file_dec);
    for (k = 0; k < sizeof buf; k++)
        if (br_decoder_push(&file_dec, buf[k], &f) && f.type == BR_SENSORS) take_sensors(&f);
}

void board_poll(void)
{
    uint8_t b;
    br_frame_t f;
    usart_drain(USART1, &link_tx);
    usart_drain(USART2, &br_tx);
    while (ring_get(&br_rx, &b)) {
        if (!br_decoder_push(&br_dec, b, &f)) continue;
        if (f.type == BR_SENSORS) take_sensors(&f);
        else if (f.type == BR_ROUTE) {
            if ((f.payload[0] & 1u) && sensors_file < 0) {
                open_sensors_file();
                use_elapsed_clock();
            }
            if ((f.payload[0] & 2u) && link_file < 0) open_link_file();
            if ((f.payload[0] & 4u) && link_tx_fifo < 0 && br_tx_fifo < 0) open_tx_fifos();
            send_route();
        }
    }
    if (link_file >= 0) poll_link_file();
    if (sample_pending && sensors_file >= 0) poll_sensors_file();
    if ((uint32_t)(board_micros() - boot_us) >= BRIDGE_BOOT_PERIOD_US) send_boot();
#ifdef BRIDGE_SAMPLE_BEFORE_TICKS /* the old order, for bench/bench_pil.py's baseline */
    sample_for_back_emf();
#endif
}

/* The encoders feed the back-EMF estimate: a sample at least every BRIDGE_SAMPLE_PERIOD_US. Checked after the
 * ticks (from board_idle), so that a Telemetry instant's own request, due at the same wake-up, counts: checked
 * before them, one sample in three was a second request at the same instant. */
static void sample_for_back_emf(void)
{
    if ((uint32_t)(board_micros() - request_us) >= BRIDGE_SAMPLE_PERIOD_US) board_sample_request();
}

void board_sample_request(void)
{
    sample_pending = 1;
    sample_seq = br_seq;
    request_us = board_micros();
    bridge_send(BR_SAMPLE, NULL, 0);
}

int board_sample_ready(void) { return !sample_pending; }

static int plant_alive(void) { return have_sensors && (uint32_t)(board_micros() - sensors_us) <= BRIDGE_TIMEOUT_US; }

uint16_t board_encoder_raw(int k) { return enc_cnt[k & 3]; }
uint32_t board_encoder_us(uint32_t now_us) { return have_sensors ? counts_us : now_us; }
uint32_t board_supply_mv(void) { return plant_alive() ? supply_mv : 0u; }

int board_imu_write(uint8_t reg, uint8_t value)
{
    uint8_t p[BR_LEN_I2C_WRITE];
    if (!plant_alive() || !imu_ok) return 1;
    p[0] = MPU6050_I2C_ADDR;
    p[1] = reg;
    p[2] = value;
    bridge_send(BR_I2C_WRITE, p, BR_LEN_I2C_WRITE);
    return 0;
}

int board_imu_read(uint8_t reg, uint8_t *buf, size_t n)
{
    if (!plant_alive() || !imu_ok) return 1;
    if (reg == MPU6050_WHO_AM_I && n == 1u) {
        buf[0] = MPU6050_WHO_AM_I_VALUE;
        return 0;
    }
    if (reg == MPU6050_ACCEL_XOUT_H && n == MPU6050_BURST_LEN) {
        memcpy(buf, mpu, n);
        return 0;
    }
    return 2;
}

void board_set_outputs(const int16_t duty[4], int enable)
{
    int16_t d[4] = {0, 0, 0, 0};
    int k, changed = (last_enable != (enable ? 1u : 0u));
    if (enable) memcpy(d, duty, sizeof d);
    for (k = 0; k < 4; k++) changed |= d[k] != last_duty[k];
    if (!changed && (uint32_t)(board_micros() - drive_us) < BRIDGE_DRIVE_PERIOD_US) return;
    memcpy(last_duty, d, sizeof d);
    last_enable = enable ? 1u : 0u;
    send_drive(d, enable);
}

void board_feed_watchdog(void) {} /* no IWDG model in QEMU */

int board_init(void)
{
    br_decoder_init(&br_dec);
    SYSTICK->RVR = BOARD_SYSCLK_HZ / 1000u - 1u;
    SYSTICK->CVR = 0;
    SYSTICK->CSR = SYST_CSR_CLKSOURCE_CPU | SYST_CSR_TICKINT | SYST_CSR_ENABLE;
    usart_init(USART1);
    usart_init(USART2);
    nvic_enable(IRQ_USART1);
    nvic_enable(IRQ_USART2);
    send_boot();
    return 0;
}
