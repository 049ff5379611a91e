/*
 * board.c (f103rc) - the robot's motor board at register level (RM0008). See board_config.h for the pin map.
 *
 *   clocks   HSE 8 MHz -> PLL x9 -> SYSCLK 72 MHz; APB1 36 MHz, APB2 72 MHz; flash 2 wait states
 *   time     SysTick 1 kHz; TIM6 free-running at 1 MHz, extended to 32 bits (board_micros)
 *   link     USART1 1 Mbaud, DMA1 ch5 circular RX + idle-line interrupt, TX from a ring by DMA1 ch4
 *   encoders TIM5, TIM2, TIM3, TIM4 in encoder mode 3 (x4), 16-bit, extended by the core
 *   PWM      TIM8 CH1-4 at 20 kHz, direction pins PB12-15, drivers' enable PB5
 *   IMU      I2C1 400 kHz fast mode (PB8/PB9), polled with timeouts, stuck-bus recovery
 *   supply   ADC1 IN10 continuous conversion
 *   IWDG     ~100 ms, reloaded by main.c only while the tick runs
 */
#include <string.h>

#include "board.h"
#include "mpu6050.h"
#include "regs.h"

#define LINK_RX_RING 256u
#define LINK_TX_RING 512u
#define SPIN_MAX 200000u       /* bound on every wait for a hardware flag (~10 ms at 72 MHz) */
#define I2C_TIMEOUT_US 2000u   /* one I2C step; a 14-byte read takes ~0.4 ms at 400 kHz */
#define PWM_ARR (BOARD_TIMCLK_HZ / BOARD_PWM_HZ - 1u)

static uint8_t rx_ring[LINK_RX_RING];
static uint16_t rx_tail;
static uint8_t tx_ring[LINK_TX_RING];
static volatile uint16_t tx_head, tx_tail, tx_inflight;
static volatile uint8_t rx_overrun;
static volatile uint32_t ticks_pending;
static volatile uint32_t us_hi;
static volatile uint16_t us_last;

/* -- helpers -------------------------------------------------------------------------------------------- */

static int wait_set(volatile uint32_t *reg, uint32_t mask, uint32_t value)
{
    uint32_t n;
    for (n = 0; n < SPIN_MAX; n++)
        if ((*reg & mask) == value) return 0;
    return 1;
}

/* 4-bit CNF/MODE field of one pin (RM0008 §9.2.1-9.2.2) */
static void gpio_mode(gpio_t *port, unsigned pin, uint32_t mode)
{
    volatile uint32_t *cr = pin < 8u ? &port->CRL : &port->CRH;
    unsigned shift = (pin & 7u) * 4u;
    *cr = (*cr & ~(0xFu << shift)) | (mode << shift);
}

/* -- clocks (RM0008 §7.2, §7.3.1-7.3.2) ----------------------------------------------------------------- */

static int clocks_init(void)
{
    RCC->CR |= RCC_CR_HSEON;
    if (wait_set(&RCC->CR, RCC_CR_HSERDY, RCC_CR_HSERDY)) return 1;
    FLASH->ACR = FLASH_ACR_PRFTBE | FLASH_ACR_LATENCY_2WS; /* before raising SYSCLK above 48 MHz */
    /* HPRE /1, PPRE1 /2, PPRE2 /1, ADCPRE /6, PLLSRC HSE, PLLXTPRE /1, PLLMUL x9 (fields in bits 4..21) */
    RCC->CFGR = (RCC->CFGR & ~0x003FFFF0u) | RCC_CFGR_PPRE1_DIV2 | RCC_CFGR_PPRE2_DIV1 | RCC_CFGR_ADCPRE_DIV6 |
                RCC_CFGR_PLLSRC_HSE | RCC_CFGR_PLLMUL9;
    RCC->CR |= RCC_CR_PLLON;
    if (wait_set(&RCC->CR, RCC_CR_PLLRDY, RCC_CR_PLLRDY)) return 2;
    RCC->CFGR = (RCC->CFGR & ~3u) | RCC_CFGR_SW_PLL;
    if (wait_set(&RCC->CFGR, RCC_CFGR_SWS_MASK, RCC_CFGR_SWS_PLL)) return 3;
    RCC->AHBENR |= RCC_AHBENR_DMA1EN;
    RCC->APB2ENR |= RCC_APB2ENR_AFIOEN | RCC_APB2ENR_IOPAEN | RCC_APB2ENR_IOPBEN | RCC_APB2ENR_IOPCEN |
                    RCC_APB2ENR_ADC1EN | RCC_APB2ENR_TIM8EN | RCC_APB2ENR_USART1EN;
    RCC->APB1ENR |= RCC_APB1ENR_TIM2EN | RCC_APB1ENR_TIM3EN | RCC_APB1ENR_TIM4EN | RCC_APB1ENR_TIM5EN |
                    RCC_APB1ENR_TIM6EN | RCC_APB1ENR_I2C1EN;
    return 0;
}

/* -- time: SysTick (PM0056 §4.5) and TIM6 (RM0008 §17.3) ----------------------------------------------- */

static void time_init(void)
{
    TIM6->PSC = BOARD_TIMCLK_HZ / 1000000u - 1u; /* 1 MHz */
    TIM6->ARR = 0xFFFFu;
    TIM6->EGR = TIM_EGR_UG; /* load the prescaler */
    TIM6->CR1 = TIM_CR1_CEN;
    us_last = (uint16_t)TIM6->CNT;
    SYSTICK->RVR = BOARD_SYSCLK_HZ / 1000u - 1u;
    SYSTICK->CVR = 0;
    SYSTICK->CSR = SYST_CSR_CLKSOURCE_CPU | SYST_CSR_TICKINT | SYST_CSR_ENABLE;
}

uint32_t board_micros(void)
{
    uint32_t r;
    uint16_t c;
    cpu_irq_disable();
    c = (uint16_t)TIM6->CNT;
    us_hi += (uint16_t)(c - us_last); /* called at least every ms (SysTick): never 65 ms apart */
    us_last = c;
    r = us_hi;
    cpu_irq_enable();
    return r;
}

void systick_handler(void)
{
    ticks_pending++;
    (void)board_micros();
}

int board_take_tick(void)
{
    if (ticks_pending == 0u) return 0;
    cpu_irq_disable();
    ticks_pending = 0; /* a late loop runs one tick, not a burst (fp_mcu skips, never bursts) */
    cpu_irq_enable();
    return 1;
}

void board_idle(uint32_t wake_by_us)
{
    (void)wake_by_us; /* SysTick wakes the CPU every millisecond */
    cpu_wfi();
}
void board_poll(void) {}

/* -- USART1 + DMA (RM0008 §27.3.4 baud rate, §27.3.13 DMA, §13.3.7 channel table: ch4 TX, ch5 RX) ------- */

static void link_init(void)
{
    gpio_mode(GPIOA, 9u, GPIO_AF_PP_50MHZ);
    gpio_mode(GPIOA, 10u, GPIO_IN_PULL);
    GPIOA->BSRR = 1u << 10; /* pull-up on RX: an unplugged bridge reads idle */
    /* USARTDIV = PCLK2 / (16 x baud) = 72e6 / 16e6 = 4.5: mantissa 4, fraction 0.5 x 16 = 8 -> 0x48 */
    USART1->BRR = (BOARD_PCLK2_HZ + BOARD_LINK_BAUD / 2u) / BOARD_LINK_BAUD;
    USART1->CR3 = USART_CR3_DMAR | USART_CR3_DMAT;
    DMA1->CH[4].CCR = 0; /* channel 5: USART1_RX */
    DMA1->CH[4].CPAR = (uint32_t)(uintptr_t)&USART1->DR;
    DMA1->CH[4].CMAR = (uint32_t)(uintptr_t)rx_ring;
    DMA1->CH[4].CNDTR = LINK_RX_RING;
    DMA1->CH[4].CCR = DMA_CCR_MINC | DMA_CCR_CIRC | DMA_CCR_PL_HIGH | DMA_CCR_EN;
    DMA1->CH[3].CCR = 0; /* channel 4: USART1_TX, started per chunk */
    DMA1->CH[3].CPAR = (uint32_t)(uintptr_t)&USART1->DR;
    USART1->CR1 = USART_CR1_UE | USART_CR1_TE | USART_CR1_RE | USART_CR1_IDLEIE;
    nvic_enable(IRQ_USART1);
    nvic_enable(IRQ_DMA1_CH4);
}

void usart1_handler(void)
{
    uint32_t sr = USART1->SR;
    if (sr & (USART_SR_IDLE | USART_SR_ORE)) {
        (void)USART1->DR; /* SR then DR clears IDLE and ORE (§27.6.1); wakes the main loop to drain */
        if (sr & USART_SR_ORE) rx_overrun = 1;
    }
}

int board_link_getc(uint8_t *b)
{
    uint16_t head = (uint16_t)(LINK_RX_RING - DMA1->CH[4].CNDTR);
    if (head >= LINK_RX_RING) head = 0;
    if (head == rx_tail) return 0;
    *b = rx_ring[rx_tail];
    rx_tail = (uint16_t)((rx_tail + 1u) % LINK_RX_RING);
    return 1;
}

int board_link_overrun(void)
{
    int r = rx_overrun;
    rx_overrun = 0;
    return r;
}

static void tx_kick(void)
{
    uint16_t n;
    if (tx_inflight != 0u || tx_head == tx_tail) return;
    n = (uint16_t)(tx_head > tx_tail ? (unsigned)tx_head - tx_tail : LINK_TX_RING - tx_tail);
    tx_inflight = n;
    DMA1->CH[3].CCR = 0;
    DMA1->CH[3].CMAR = (uint32_t)(uintptr_t)&tx_ring[tx_tail];
    DMA1->CH[3].CNDTR = n;
    DMA1->CH[3].CCR = DMA_CCR_MINC | DMA_CCR_DIR_M2P | DMA_CCR_TCIE | DMA_CCR_EN;
}

void dma1_ch4_handler(void)
{
    DMA1->IFCR = DMA_IFCR_CGIF(4u);
    DMA1->CH[3].CCR = 0;
    tx_tail = (uint16_t)((tx_tail + tx_inflight) % LINK_TX_RING);
    tx_inflight = 0;
    tx_kick();
}

int board_link_write(const uint8_t *data, size_t n)
{
    size_t used, k;
    cpu_irq_disable();
    used = (size_t)((tx_head + LINK_TX_RING - tx_tail) % LINK_TX_RING);
    if (n > LINK_TX_RING - 1u - used) {
        cpu_irq_enable();
        return 0;
    }
    for (k = 0; k < n; k++) {
        tx_ring[tx_head] = data[k];
        tx_head = (uint16_t)((tx_head + 1u) % LINK_TX_RING);
    }
    tx_kick();
    cpu_irq_enable();
    return 1;
}

/* -- encoders: TIMx in encoder mode (RM0008 §15.3.12) --------------------------------------------------- */

static tim_t *const enc_tim[4] = {TIM5, TIM2, TIM3, TIM4}; /* FL, RL, FR, RR */

static void encoder_init(tim_t *t)
{
    t->CR1 = 0;
    t->PSC = 0;
    t->ARR = 0xFFFFu;
    /* CC1S = 01 (IC1 on TI1), CC2S = 01 (IC2 on TI2), input filter 0110: fDTS/4, N = 6 (0.33 us) */
    t->CCMR1 = TIM_CCMR1_CC1S_TI1 | TIM_CCMR1_CC2S_TI2 | TIM_CCMR1_IC1F(6u) | TIM_CCMR1_IC2F(6u);
    t->CCER = 0;               /* both inputs non-inverted (the core applies ENCODER_SIGN) */
    t->SMCR = TIM_SMCR_SMS_ENC3; /* count on both edges of TI1 and TI2: x4 */
    t->CNT = 0;
    t->CR1 = TIM_CR1_CEN;
}

static void encoders_init(void)
{
    int k;
    AFIO->MAPR = (AFIO->MAPR & ~((7u << 24) | (3u << 8))) | AFIO_MAPR_SWJ_NOJTAG | AFIO_MAPR_TIM2_REMAP_PARTIAL1 |
                 AFIO_MAPR_I2C1_REMAP;
    gpio_mode(GPIOA, 0u, GPIO_IN_FLOAT);
    gpio_mode(GPIOA, 1u, GPIO_IN_FLOAT);
    gpio_mode(GPIOA, 15u, GPIO_IN_FLOAT);
    gpio_mode(GPIOB, 3u, GPIO_IN_FLOAT);
    gpio_mode(GPIOA, 6u, GPIO_IN_FLOAT);
    gpio_mode(GPIOA, 7u, GPIO_IN_FLOAT);
    gpio_mode(GPIOB, 6u, GPIO_IN_FLOAT);
    gpio_mode(GPIOB, 7u, GPIO_IN_FLOAT);
    for (k = 0; k < 4; k++) encoder_init(enc_tim[k]);
}

uint16_t board_encoder_raw(int k) { return (uint16_t)enc_tim[k & 3]->CNT; }
uint32_t board_encoder_us(uint32_t now_us) { return now_us; } /* the counters are read at the tick */
void board_sample_request(void) {}
int board_sample_ready(void) { return 1; } /* the counters and the I2C read are synchronous */

/* -- PWM: TIM8 (RM0008 §14.3.10 PWM mode, §14.4.18 BDTR.MOE) and direction pins ----------------------- */

static void pwm_init(void)
{
    unsigned pin;
    GPIOB->BRR = 1u << 5; /* drivers disabled first */
    gpio_mode(GPIOB, 5u, GPIO_OUT_PP_2MHZ);
    for (pin = 12u; pin <= 15u; pin++) gpio_mode(GPIOB, pin, GPIO_OUT_PP_2MHZ);
    for (pin = 6u; pin <= 9u; pin++) gpio_mode(GPIOC, pin, GPIO_AF_PP_50MHZ);
    TIM8->CR1 = 0;
    TIM8->PSC = 0;
    TIM8->ARR = PWM_ARR; /* 72 MHz / 3600 = 20 kHz, edge-aligned */
    TIM8->CCR1 = TIM8->CCR2 = TIM8->CCR3 = TIM8->CCR4 = 0;
    TIM8->CCMR1 = TIM_CCMR_OC1M_PWM1 | TIM_CCMR_OC1PE | TIM_CCMR_OC2M_PWM1 | TIM_CCMR_OC2PE;
    TIM8->CCMR2 = TIM_CCMR_OC1M_PWM1 | TIM_CCMR_OC1PE | TIM_CCMR_OC2M_PWM1 | TIM_CCMR_OC2PE;
    TIM8->CCER = TIM_CCER_CC1E | TIM_CCER_CC2E | TIM_CCER_CC3E | TIM_CCER_CC4E;
    TIM8->BDTR = TIM_BDTR_MOE; /* advanced timer: outputs stay off without the main output enable */
    TIM8->CR1 = TIM_CR1_ARPE;
    TIM8->EGR = TIM_EGR_UG;
    TIM8->CR1 = TIM_CR1_ARPE | TIM_CR1_CEN;
}

void board_set_outputs(const int16_t duty[4], int enable)
{
    volatile uint32_t *ccr[4] = {&TIM8->CCR1, &TIM8->CCR2, &TIM8->CCR3, &TIM8->CCR4};
    int k;
    for (k = 0; k < 4; k++) {
        int32_t d = enable ? duty[k] : 0;
        uint32_t mag = (uint32_t)(d < 0 ? -d : d);
        if (mag > 10000u) mag = 10000u;
        GPIOB->BSRR = d < 0 ? (1u << (16u + 12u + (unsigned)k)) : (1u << (12u + (unsigned)k));
        *ccr[k] = mag * (PWM_ARR + 1u) / 10000u;
    }
    GPIOB->BSRR = enable ? (1u << 5) : (1u << (16u + 5u));
}

/* -- I2C1 and the MPU6050 (RM0008 §26.3.3 master mode, §26.6.8 CCR, §26.6.9 TRISE) -------------------- */

static void i2c_timing(void)
{
    I2C1->CR1 = 0;
    I2C1->CR2 = BOARD_PCLK1_HZ / 1000000u; /* FREQ = 36 (MHz) */
    /* fast mode, DUTY 0: Thigh = CCR x Tpclk1, Tlow = 2 x CCR x Tpclk1 -> CCR = 36 MHz / (3 x 400 kHz) = 30 */
    I2C1->CCR = I2C_CCR_FS | (BOARD_PCLK1_HZ / (3u * BOARD_I2C_HZ));
    /* fast mode: maximum rise time 300 ns -> TRISE = 300 ns x 36 MHz + 1 = 11 */
    I2C1->TRISE = (BOARD_PCLK1_HZ / 1000000u) * 300u / 1000u + 1u;
    I2C1->CR1 = I2C_CR1_PE;
}

static void delay_us(uint32_t us)
{
    uint32_t t0 = board_micros(), n;
    for (n = 0; n < SPIN_MAX && (uint32_t)(board_micros() - t0) < us; n++) {
    }
}

/* A slave stuck in the middle of a byte holds SDA low: clock SCL by hand until it lets go, then a STOP
 * (NXP UM10204 §3.1.16 bus clear). */
static void i2c_recover(void)
{
    int k;
    I2C1->CR1 = I2C_CR1_SWRST;
    I2C1->CR1 = 0;
    GPIOB->BSRR = (1u << 8) | (1u << 9);
    gpio_mode(GPIOB, 8u, GPIO_OUT_OD_50MHZ);
    gpio_mode(GPIOB, 9u, GPIO_OUT_OD_50MHZ);
    for (k = 0; k < 9 && !(GPIOB->IDR & (1u << 9)); k++) {
        GPIOB->BRR = 1u << 8;
        delay_us(5u);
        GPIOB->BSRR = 1u << 8;
        delay_us(5u);
    }
    GPIOB->BRR = 1u << 9; /* STOP: SDA rises while SCL is high */
    delay_us(5u);
    GPIOB->BSRR = 1u << 9;
    delay_us(5u);
    gpio_mode(GPIOB, 8u, GPIO_AF_OD_50MHZ);
    gpio_mode(GPIOB, 9u, GPIO_AF_OD_50MHZ);
    i2c_timing();
}

static void i2c_init(void)
{
    gpio_mode(GPIOB, 8u, GPIO_AF_OD_50MHZ);
    gpio_mode(GPIOB, 9u, GPIO_AF_OD_50MHZ);
    i2c_timing();
    if (I2C1->SR2 & I2C_SR2_BUSY) i2c_recover();
}

static int i2c_wait(uint32_t flag)
{
    uint32_t t0 = board_micros(), n;
    for (n = 0; n < SPIN_MAX; n++) {
        uint32_t sr = I2C1->SR1;
        if (sr & flag) return 0;
        if (sr & (I2C_SR1_AF | I2C_SR1_BERR | I2C_SR1_ARLO)) return 1;
        if ((uint32_t)(board_micros() - t0) > I2C_TIMEOUT_US) return 2;
    }
    return 3;
}

static int i2c_fail(int err)
{
    I2C1->SR1 = 0;
    I2C1->CR1 |= I2C_CR1_STOP;
    i2c_recover();
    return err;
}

static int i2c_start(uint8_t addr_rw)
{
    I2C1->CR1 |= I2C_CR1_START;
    if (i2c_wait(I2C_SR1_SB)) return 1;
    I2C1->DR = addr_rw;
    if (i2c_wait(I2C_SR1_ADDR)) return 2;
    return 0;
}

int board_imu_write(uint8_t reg, uint8_t value)
{
    int e;
    if ((e = i2c_start((uint8_t)(MPU6050_I2C_ADDR << 1))) != 0) return i2c_fail(e);
    (void)I2C1->SR2; /* SR1 then SR2 clears ADDR */
    I2C1->DR = reg;
    if (i2c_wait(I2C_SR1_TXE)) return i2c_fail(3);
    I2C1->DR = value;
    if (i2c_wait(I2C_SR1_BTF)) return i2c_fail(4);
    I2C1->CR1 |= I2C_CR1_STOP;
    return 0;
}

/* Master receiver (RM0008 §26.3.3): N = 1 with ACK cleared before ADDR is cleared; N > 2 by the BTF method
 * for the last three bytes. N = 2 is not needed here. */
int board_imu_read(uint8_t reg, uint8_t *buf, size_t n)
{
    int e;
    size_t i = 0;
    if (n == 0u || n == 2u) return 9;
    if ((e = i2c_start((uint8_t)(MPU6050_I2C_ADDR << 1))) != 0) return i2c_fail(e);
    (void)I2C1->SR2;
    I2C1->DR = reg;
    if (i2c_wait(I2C_SR1_BTF)) return i2c_fail(3);
    if (n == 1u) {
        I2C1->CR1 &= ~I2C_CR1_ACK;
        if ((e = i2c_start((uint8_t)((MPU6050_I2C_ADDR << 1) | 1u))) != 0) return i2c_fail(e + 4);
        cpu_irq_disable();
        (void)I2C1->SR2;
        I2C1->CR1 |= I2C_CR1_STOP;
        cpu_irq_enable();
        if (i2c_wait(I2C_SR1_RXNE)) return i2c_fail(7);
        buf[0] = (uint8_t)I2C1->DR;
        return 0;
    }
    I2C1->CR1 |= I2C_CR1_ACK;
    if ((e = i2c_start((uint8_t)((MPU6050_I2C_ADDR << 1) | 1u))) != 0) return i2c_fail(e + 4);
    (void)I2C1->SR2;
    while (n - i > 3u) {
        if (i2c_wait(I2C_SR1_RXNE)) return i2c_fail(7);
        buf[i++] = (uint8_t)I2C1->DR;
    }
    if (i2c_wait(I2C_SR1_BTF)) return i2c_fail(8); /* N-2 in DR, N-1 in the shift register */
    I2C1->CR1 &= ~I2C_CR1_ACK;
    buf[i++] = (uint8_t)I2C1->DR;
    if (i2c_wait(I2C_SR1_BTF)) return i2c_fail(8);
    cpu_irq_disable();
    I2C1->CR1 |= I2C_CR1_STOP;
    buf[i++] = (uint8_t)I2C1->DR;
    cpu_irq_enable();
    if (i2c_wait(I2C_SR1_RXNE)) return i2c_fail(7);
    buf[i++] = (uint8_t)I2C1->DR;
    return 0;
}

/* -- supply: ADC1 IN10 (RM0008 §11.3.1 power-on, §11.4 calibration, §11.12) ----------------------------- */

static void adc_init(void)
{
    gpio_mode(GPIOC, 0u, GPIO_IN_ANALOG);
    ADC1->SMPR1 = 7u;  /* channel 10: 239.5 cycles (20 us at 12 MHz): the divider's impedance is 8 kOhm */
    ADC1->SQR1 = 0;    /* one conversion */
    ADC1->SQR3 = 10u;  /* SQ1 = channel 10 */
    ADC1->CR2 = ADC_CR2_ADON;
    delay_us(2u); /* tSTAB */
    ADC1->CR2 |= ADC_CR2_RSTCAL;
    (void)wait_set(&ADC1->CR2, ADC_CR2_RSTCAL, 0);
    ADC1->CR2 |= ADC_CR2_CAL;
    (void)wait_set(&ADC1->CR2, ADC_CR2_CAL, 0);
    ADC1->CR2 = ADC_CR2_ADON | ADC_CR2_CONT | ADC_CR2_EXTTRIG | ADC_CR2_EXTSEL_SWSTART;
    ADC1->CR2 |= ADC_CR2_SWSTART;
}

uint32_t board_supply_mv(void)
{
    return (ADC1->DR & 0xFFFu) * 3300u * SUPPLY_DIVIDER_NUM / (4095u * SUPPLY_DIVIDER_DEN);
}

/* -- IWDG (RM0008 §19.3) ------------------------------------------------------------------------------- */

static void iwdg_init(void)
{
    IWDG->KR = IWDG_KEY_START; /* starts the LSI and the counter */
    IWDG->KR = IWDG_KEY_UNLOCK;
    IWDG->PR = IWDG_PRESCALER_CODE;
    IWDG->RLR = IWDG_RELOAD;
    (void)wait_set(&IWDG->SR, 3u, 0); /* PVU, RVU: the new values reached the LSI domain */
    IWDG->KR = IWDG_KEY_RELOAD;
}

void board_feed_watchdog(void) { IWDG->KR = IWDG_KEY_RELOAD; }

int board_init(void)
{
    if (clocks_init() != 0) return 1;
    time_init();
    pwm_init(); /* outputs off before anything else moves */
    encoders_init();
    link_init();
    i2c_init();
    adc_init();
    iwdg_init();
    return 0;
}
