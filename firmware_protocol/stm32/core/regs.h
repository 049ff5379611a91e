/*
 * regs.h - the few STM32F103 register blocks this firmware touches, written from the reference manual
 * RM0008 (Rev 21) and the Cortex-M3 programming manual PM0056. No vendor header: each block cites its section.
 *
 * Host tests build with FW_FAKE_REGS: every block is then a plain struct in RAM (fw_fake_regs), so the board
 * layer can be run on the host and its register writes checked against the manual.
 */
#ifndef FW_REGS_H
#define FW_REGS_H

#include <stdint.h>

#define REG volatile uint32_t

/* RM0008 §7.3.11: RCC register map (base 0x4002 1000, §3.3 memory map) */
typedef struct {
    REG CR;       /* 0x00 §7.3.1 */
    REG CFGR;     /* 0x04 §7.3.2 */
    REG CIR;      /* 0x08 */
    REG APB2RSTR; /* 0x0C */
    REG APB1RSTR; /* 0x10 */
    REG AHBENR;   /* 0x14 §7.3.6 */
    REG APB2ENR;  /* 0x18 §7.3.7 */
    REG APB1ENR;  /* 0x1C §7.3.8 */
    REG BDCR;     /* 0x20 */
    REG CSR;      /* 0x24 §7.3.10 */
} rcc_t;
#define RCC_CR_HSION (1u << 0)
#define RCC_CR_HSEON (1u << 16)
#define RCC_CR_HSERDY (1u << 17)
#define RCC_CR_PLLON (1u << 24)
#define RCC_CR_PLLRDY (1u << 25)
#define RCC_CFGR_SW_PLL (2u << 0)
#define RCC_CFGR_SWS_MASK (3u << 2)
#define RCC_CFGR_SWS_PLL (2u << 2)
#define RCC_CFGR_PPRE1_DIV2 (4u << 8)  /* APB1 = HCLK / 2 (36 MHz max) */
#define RCC_CFGR_PPRE2_DIV1 (0u << 11) /* APB2 = HCLK */
#define RCC_CFGR_ADCPRE_DIV6 (2u << 14) /* ADCCLK = 72 / 6 = 12 MHz (14 MHz max) */
#define RCC_CFGR_PLLSRC_HSE (1u << 16)
#define RCC_CFGR_PLLMUL9 (7u << 18)     /* PLLMUL = 0111: x9 */
#define RCC_AHBENR_DMA1EN (1u << 0)
#define RCC_APB2ENR_AFIOEN (1u << 0)
#define RCC_APB2ENR_IOPAEN (1u << 2)
#define RCC_APB2ENR_IOPBEN (1u << 3)
#define RCC_APB2ENR_IOPCEN (1u << 4)
#define RCC_APB2ENR_ADC1EN (1u << 9)
#define RCC_APB2ENR_TIM8EN (1u << 13)
#define RCC_APB2ENR_USART1EN (1u << 14)
#define RCC_APB1ENR_TIM2EN (1u << 0)
#define RCC_APB1ENR_TIM3EN (1u << 1)
#define RCC_APB1ENR_TIM4EN (1u << 2)
#define RCC_APB1ENR_TIM5EN (1u << 3)
#define RCC_APB1ENR_TIM6EN (1u << 4)
#define RCC_APB1ENR_USART2EN (1u << 17)
#define RCC_APB1ENR_I2C1EN (1u << 21)
#define RCC_CSR_IWDGRSTF (1u << 29)

/* RM0008 §3.3.3 and PM0075 §3.1: FLASH_ACR (base 0x4002 2000) */
typedef struct {
    REG ACR;
} flash_t;
#define FLASH_ACR_LATENCY_2WS 2u /* 48 MHz < SYSCLK <= 72 MHz */
#define FLASH_ACR_PRFTBE (1u << 4)

/* RM0008 §9.2: GPIO ports; CRL/CRH hold 4 bits per pin: CNF[1:0] MODE[1:0] (§9.2.1, §9.2.2) */
typedef struct {
    REG CRL;  /* 0x00 pins 0-7 */
    REG CRH;  /* 0x04 pins 8-15 */
    REG IDR;  /* 0x08 */
    REG ODR;  /* 0x0C */
    REG BSRR; /* 0x10 */
    REG BRR;  /* 0x14 */
    REG LCKR; /* 0x18 */
} gpio_t;
#define GPIO_IN_ANALOG 0x0u
#define GPIO_IN_FLOAT 0x4u
#define GPIO_IN_PULL 0x8u       /* pull-up/down chosen by ODR */
#define GPIO_OUT_PP_2MHZ 0x2u   /* general-purpose push-pull, 2 MHz */
#define GPIO_OUT_OD_50MHZ 0x7u  /* general-purpose open-drain, 50 MHz */
#define GPIO_AF_PP_50MHZ 0xBu   /* alternate function push-pull, 50 MHz */
#define GPIO_AF_OD_50MHZ 0xFu   /* alternate function open-drain, 50 MHz */

/* RM0008 §9.4: AFIO (base 0x4001 0000); MAPR §9.4.2 */
typedef struct {
    REG EVCR;
    REG MAPR;
} afio_t;
#define AFIO_MAPR_I2C1_REMAP (1u << 1)      /* I2C1 on PB8 (SCL) / PB9 (SDA) */
#define AFIO_MAPR_TIM2_REMAP_PARTIAL1 (1u << 8) /* TIM2_REMAP = 01: CH1 PA15, CH2 PB3 */
#define AFIO_MAPR_SWJ_NOJTAG (2u << 24)     /* SWJ_CFG = 010: JTAG off, SW-DP on (frees PA15, PB3) */

/* RM0008 §13.4: DMA1 (base 0x4002 0000); one block of 5 registers per channel */
typedef struct {
    REG CCR;
    REG CNDTR;
    REG CPAR;
    REG CMAR;
    REG reserved;
} dma_channel_t;
typedef struct {
    REG ISR;
    REG IFCR;
    dma_channel_t CH[7]; /* CH[0] = channel 1 */
} dma_t;
#define DMA_CCR_EN (1u << 0)
#define DMA_CCR_TCIE (1u << 1)
#define DMA_CCR_DIR_M2P (1u << 4)
#define DMA_CCR_CIRC (1u << 5)
#define DMA_CCR_MINC (1u << 7)
#define DMA_CCR_PL_HIGH (2u << 12)
#define DMA_ISR_TCIF(ch) (1u << (4u * ((ch) - 1u) + 1u))
#define DMA_IFCR_CGIF(ch) (1u << (4u * ((ch) - 1u)))

/* RM0008 §27.6: USART (USART1 0x4001 3800 on APB2, USART2 0x4000 4400 on APB1) */
typedef struct {
    REG SR;   /* 0x00 §27.6.1 */
    REG DR;   /* 0x04 */
    REG BRR;  /* 0x08 §27.6.3 */
    REG CR1;  /* 0x0C §27.6.4 */
    REG CR2;  /* 0x10 */
    REG CR3;  /* 0x14 §27.6.6 */
    REG GTPR; /* 0x18 */
} usart_t;
#define USART_SR_ORE (1u << 3)
#define USART_SR_IDLE (1u << 4)
#define USART_SR_RXNE (1u << 5)
#define USART_SR_TC (1u << 6)
#define USART_SR_TXE (1u << 7)
#define USART_CR1_RE (1u << 2)
#define USART_CR1_TE (1u << 3)
#define USART_CR1_IDLEIE (1u << 4)
#define USART_CR1_RXNEIE (1u << 5)
#define USART_CR1_TXEIE (1u << 7)
#define USART_CR1_UE (1u << 13)
#define USART_CR3_DMAR (1u << 6)
#define USART_CR3_DMAT (1u << 7)

/* RM0008 §14.4 (advanced-control TIM1/TIM8), §15.4 (general-purpose TIM2-5), §17.4 (basic TIM6/7):
 * one layout, the basic timers simply lack the upper registers. */
typedef struct {
    REG CR1;   /* 0x00 */
    REG CR2;   /* 0x04 */
    REG SMCR;  /* 0x08 §15.4.3: SMS */
    REG DIER;  /* 0x0C */
    REG SR;    /* 0x10 */
    REG EGR;   /* 0x14 */
    REG CCMR1; /* 0x18 §15.4.7 */
    REG CCMR2; /* 0x1C */
    REG CCER;  /* 0x20 §15.4.9 */
    REG CNT;   /* 0x24 */
    REG PSC;   /* 0x28 */
    REG ARR;   /* 0x2C */
    REG RCR;   /* 0x30 (TIM1/8) */
    REG CCR1;  /* 0x34 */
    REG CCR2;  /* 0x38 */
    REG CCR3;  /* 0x3C */
    REG CCR4;  /* 0x40 */
    REG BDTR;  /* 0x44 §14.4.18 (TIM1/8) */
} tim_t;
#define TIM_CR1_CEN (1u << 0)
#define TIM_CR1_ARPE (1u << 7)
#define TIM_EGR_UG (1u << 0)
#define TIM_SMCR_SMS_ENC3 3u     /* encoder mode 3: count on TI1 and TI2 edges (x4) */
#define TIM_CCMR1_CC1S_TI1 (1u << 0)
#define TIM_CCMR1_CC2S_TI2 (1u << 8)
#define TIM_CCMR1_IC1F(f) ((uint32_t)(f) << 4)
#define TIM_CCMR1_IC2F(f) ((uint32_t)(f) << 12)
#define TIM_CCMR_OC1M_PWM1 (6u << 4) /* OCxM = 110 for channel 1 (3); << 8 more for 2 (4) */
#define TIM_CCMR_OC1PE (1u << 3)
#define TIM_CCMR_OC2M_PWM1 (6u << 12)
#define TIM_CCMR_OC2PE (1u << 11)
#define TIM_CCER_CC1E (1u << 0)
#define TIM_CCER_CC1P (1u << 1)
#define TIM_CCER_CC2E (1u << 4)
#define TIM_CCER_CC2P (1u << 5)
#define TIM_CCER_CC3E (1u << 8)
#define TIM_CCER_CC4E (1u << 12)
#define TIM_BDTR_MOE (1u << 15)

/* RM0008 §26.6: I2C (I2C1 base 0x4000 5400) */
typedef struct {
    REG CR1;   /* 0x00 §26.6.1 */
    REG CR2;   /* 0x04 §26.6.2: FREQ */
    REG OAR1;  /* 0x08 */
    REG OAR2;  /* 0x0C */
    REG DR;    /* 0x10 */
    REG SR1;   /* 0x14 §26.6.6 */
    REG SR2;   /* 0x18 */
    REG CCR;   /* 0x1C §26.6.8 */
    REG TRISE; /* 0x20 §26.6.9 */
} i2c_t;
#define I2C_CR1_PE (1u << 0)
#define I2C_CR1_START (1u << 8)
#define I2C_CR1_STOP (1u << 9)
#define I2C_CR1_ACK (1u << 10)
#define I2C_CR1_SWRST (1u << 15)
#define I2C_SR1_SB (1u << 0)
#define I2C_SR1_ADDR (1u << 1)
#define I2C_SR1_BTF (1u << 2)
#define I2C_SR1_RXNE (1u << 6)
#define I2C_SR1_TXE (1u << 7)
#define I2C_SR1_BERR (1u << 8)
#define I2C_SR1_ARLO (1u << 9)
#define I2C_SR1_AF (1u << 10)
#define I2C_SR2_BUSY (1u << 1)
#define I2C_CCR_FS (1u << 15)

/* RM0008 §19.4: IWDG (base 0x4000 3000) */
typedef struct {
    REG KR;  /* 0x00 */
    REG PR;  /* 0x04 */
    REG RLR; /* 0x08 */
    REG SR;  /* 0x0C */
} iwdg_t;
#define IWDG_KEY_UNLOCK 0x5555u
#define IWDG_KEY_RELOAD 0xAAAAu
#define IWDG_KEY_START 0xCCCCu

/* RM0008 §11.12: ADC1 (base 0x4001 2400) */
typedef struct {
    REG SR;    /* 0x00 */
    REG CR1;   /* 0x04 */
    REG CR2;   /* 0x08 §11.12.3 */
    REG SMPR1; /* 0x0C */
    REG SMPR2; /* 0x10 */
    REG JOFR[4];
    REG HTR;
    REG LTR;
    REG SQR1; /* 0x2C */
    REG SQR2; /* 0x30 */
    REG SQR3; /* 0x34 */
    REG JSQR;
    REG JDR[4];
    REG DR; /* 0x4C */
} adc_t;
#define ADC_CR2_ADON (1u << 0)
#define ADC_CR2_CONT (1u << 1)
#define ADC_CR2_CAL (1u << 2)
#define ADC_CR2_RSTCAL (1u << 3)
#define ADC_CR2_EXTTRIG (1u << 20)
#define ADC_CR2_EXTSEL_SWSTART (7u << 17)
#define ADC_CR2_SWSTART (1u << 22)

/* PM0056 §4.5: SysTick (0xE000 E010) */
typedef struct {
    REG CSR;
    REG RVR;
    REG CVR;
    REG CALIB;
} systick_t;
#define SYST_CSR_ENABLE (1u << 0)
#define SYST_CSR_TICKINT (1u << 1)
#define SYST_CSR_CLKSOURCE_CPU (1u << 2)

/* PM0056 §4.2: NVIC interrupt set-enable registers (0xE000 E100) */
typedef struct {
    REG ISER[8];
} nvic_t;

#ifdef FW_FAKE_REGS
typedef struct {
    rcc_t rcc;
    flash_t flash;
    gpio_t gpioa, gpiob, gpioc;
    afio_t afio;
    dma_t dma1;
    usart_t usart1, usart2;
    tim_t tim2, tim3, tim4, tim5, tim6, tim8;
    i2c_t i2c1;
    iwdg_t iwdg;
    adc_t adc1;
    systick_t systick;
    nvic_t nvic;
} fw_fake_regs_t;
extern fw_fake_regs_t fw_fake_regs;
#define FW_P(name, addr) (&fw_fake_regs.name)
#else
#define FW_P(name, addr) ((void *)(uintptr_t)(addr))
#endif

/* Base addresses: RM0008 §3.3, Table 3 (register boundary addresses); PM0056 §4.1 */
#define RCC ((rcc_t *)FW_P(rcc, 0x40021000u))
#define FLASH ((flash_t *)FW_P(flash, 0x40022000u))
#define GPIOA ((gpio_t *)FW_P(gpioa, 0x40010800u))
#define GPIOB ((gpio_t *)FW_P(gpiob, 0x40010C00u))
#define GPIOC ((gpio_t *)FW_P(gpioc, 0x40011000u))
#define AFIO ((afio_t *)FW_P(afio, 0x40010000u))
#define DMA1 ((dma_t *)FW_P(dma1, 0x40020000u))
#define USART1 ((usart_t *)FW_P(usart1, 0x40013800u))
#define USART2 ((usart_t *)FW_P(usart2, 0x40004400u))
#define TIM2 ((tim_t *)FW_P(tim2, 0x40000000u))
#define TIM3 ((tim_t *)FW_P(tim3, 0x40000400u))
#define TIM4 ((tim_t *)FW_P(tim4, 0x40000800u))
#define TIM5 ((tim_t *)FW_P(tim5, 0x40000C00u))
#define TIM6 ((tim_t *)FW_P(tim6, 0x40001000u))
#define TIM8 ((tim_t *)FW_P(tim8, 0x40013400u))
#define I2C1 ((i2c_t *)FW_P(i2c1, 0x40005400u))
#define IWDG ((iwdg_t *)FW_P(iwdg, 0x40003000u))
#define ADC1 ((adc_t *)FW_P(adc1, 0x40012400u))
#define SYSTICK ((systick_t *)FW_P(systick, 0xE000E010u))
#define NVIC ((nvic_t *)FW_P(nvic, 0xE000E100u))

/* Interrupt positions: RM0008 §10.1.2, vector table of the high-density devices */
#define IRQ_DMA1_CH4 14
#define IRQ_DMA1_CH5 15
#define IRQ_USART1 37
#define IRQ_USART2 38

static inline void nvic_enable(unsigned irq) { NVIC->ISER[irq >> 5] = 1u << (irq & 31u); }

#if defined(FW_FAKE_REGS) || !defined(__arm__)
static inline void cpu_wfi(void) {}
static inline void cpu_irq_disable(void) {}
static inline void cpu_irq_enable(void) {}
#else
static inline void cpu_wfi(void) { __asm volatile("wfi" ::: "memory"); }
static inline void cpu_irq_disable(void) { __asm volatile("cpsid i" ::: "memory"); }
static inline void cpu_irq_enable(void) { __asm volatile("cpsie i" ::: "memory"); }
#endif

#endif /* FW_REGS_H */
