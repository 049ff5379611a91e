/* fake_regs_f103rc.c - host harness for boards/f103rc/board.c built with FW_FAKE_REGS: the register blocks are
 * plain RAM. It sets the ready bits the clock start-up waits for, runs board_init (and optionally a few
 * board calls), then prints every register the tests check as "name value" lines (tests/test_firmware_drivers.py).
 * Usage: fake_regs_f103rc [init | outputs D0 D1 D2 D3 EN | i2c_read] */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "board.h"
#include "regs.h"

fw_fake_regs_t fw_fake_regs;

#define P(name, reg) printf("%s %lu\n", name, (unsigned long)(reg))

int main(int argc, char **argv)
{
    const char *what = argc > 1 ? argv[1] : "init";
    int rc;
    memset(&fw_fake_regs, 0, sizeof fw_fake_regs);
    /* what the hardware would report: HSE and PLL ready, PLL selected (SWS is read-only in hardware) */
    fw_fake_regs.rcc.CR = RCC_CR_HSERDY | RCC_CR_PLLRDY;
    fw_fake_regs.rcc.CFGR = RCC_CFGR_SWS_PLL;
    rc = board_init();
    P("init_rc", (unsigned)rc);
    if (strcmp(what, "outputs") == 0 && argc >= 7) {
        int16_t duty[4];
        int k;
        for (k = 0; k < 4; k++) duty[k] = (int16_t)atoi(argv[2 + k]);
        board_set_outputs(duty, atoi(argv[6]));
    } else if (strcmp(what, "i2c_read") == 0) {
        uint8_t buf[14];
        P("i2c_read_rc", (unsigned)board_imu_read(0x3B, buf, sizeof buf));
    } else if (strcmp(what, "hse_fails") == 0) {
        memset(&fw_fake_regs, 0, sizeof fw_fake_regs);
        P("hse_fail_rc", (unsigned)board_init());
    }
    P("RCC_CR", fw_fake_regs.rcc.CR);
    P("RCC_CFGR", fw_fake_regs.rcc.CFGR);
    P("RCC_AHBENR", fw_fake_regs.rcc.AHBENR);
    P("RCC_APB1ENR", fw_fake_regs.rcc.APB1ENR);
    P("RCC_APB2ENR", fw_fake_regs.rcc.APB2ENR);
    P("FLASH_ACR", fw_fake_regs.flash.ACR);
    P("AFIO_MAPR", fw_fake_regs.afio.MAPR);
    P("GPIOA_CRL", fw_fake_regs.gpioa.CRL);
    P("GPIOA_CRH", fw_fake_regs.gpioa.CRH);
    P("GPIOB_CRL", fw_fake_regs.gpiob.CRL);
    P("GPIOB_CRH", fw_fake_regs.gpiob.CRH);
    P("GPIOC_CRL", fw_fake_regs.gpioc.CRL);
    P("GPIOC_CRH", fw_fake_regs.gpioc.CRH);
    P("GPIOB_BSRR", fw_fake_regs.gpiob.BSRR);
    P("USART1_BRR", fw_fake_regs.usart1.BRR);
    P("USART1_CR1", fw_fake_regs.usart1.CR1);
    P("USART1_CR3", fw_fake_regs.usart1.CR3);
    P("DMA1_CH5_CCR", fw_fake_regs.dma1.CH[4].CCR);
    P("DMA1_CH5_CNDTR", fw_fake_regs.dma1.CH[4].CNDTR);
    P("DMA1_CH5_CPAR_IS_USART1_DR", fw_fake_regs.dma1.CH[4].CPAR == (uint32_t)(uintptr_t)&fw_fake_regs.usart1.DR);
    P("DMA1_CH4_CPAR_IS_USART1_DR", fw_fake_regs.dma1.CH[3].CPAR == (uint32_t)(uintptr_t)&fw_fake_regs.usart1.DR);
    {
        const char *names[4] = {"TIM5", "TIM2", "TIM3", "TIM4"};
        tim_t *t[4] = {&fw_fake_regs.tim5, &fw_fake_regs.tim2, &fw_fake_regs.tim3, &fw_fake_regs.tim4};
        int k;
        char key[32];
        for (k = 0; k < 4; k++) {
            snprintf(key, sizeof key, "%s_SMCR", names[k]); P(key, t[k]->SMCR);
            snprintf(key, sizeof key, "%s_CCMR1", names[k]); P(key, t[k]->CCMR1);
            snprintf(key, sizeof key, "%s_CCER", names[k]); P(key, t[k]->CCER);
            snprintf(key, sizeof key, "%s_ARR", names[k]); P(key, t[k]->ARR);
            snprintf(key, sizeof key, "%s_CR1", names[k]); P(key, t[k]->CR1);
        }
    }
    P("TIM8_PSC", fw_fake_regs.tim8.PSC);
    P("TIM8_ARR", fw_fake_regs.tim8.ARR);
    P("TIM8_CCMR1", fw_fake_regs.tim8.CCMR1);
    P("TIM8_CCMR2", fw_fake_regs.tim8.CCMR2);
    P("TIM8_CCER", fw_fake_regs.tim8.CCER);
    P("TIM8_BDTR", fw_fake_regs.tim8.BDTR);
    P("TIM8_CR1", fw_fake_regs.tim8.CR1);
    P("TIM8_CCR1", fw_fake_regs.tim8.CCR1);
    P("TIM8_CCR2", fw_fake_regs.tim8.CCR2);
    P("TIM8_CCR3", fw_fake_regs.tim8.CCR3);
    P("TIM8_CCR4", fw_fake_regs.tim8.CCR4);
    P("TIM6_PSC", fw_fake_regs.tim6.PSC);
    P("TIM6_CR1", fw_fake_regs.tim6.CR1);
    P("SYST_RVR", fw_fake_regs.systick.RVR);
    P("SYST_CSR", fw_fake_regs.systick.CSR);
    P("I2C1_CR1", fw_fake_regs.i2c1.CR1);
    P("I2C1_CR2", fw_fake_regs.i2c1.CR2);
    P("I2C1_CCR", fw_fake_regs.i2c1.CCR);
    P("I2C1_TRISE", fw_fake_regs.i2c1.TRISE);
    P("IWDG_KR", fw_fake_regs.iwdg.KR);
    P("IWDG_PR", fw_fake_regs.iwdg.PR);
    P("IWDG_RLR", fw_fake_regs.iwdg.RLR);
    P("ADC1_SQR3", fw_fake_regs.adc1.SQR3);
    P("ADC1_CR2", fw_fake_regs.adc1.CR2);
    P("NVIC_ISER0", fw_fake_regs.nvic.ISER[0]);
    P("NVIC_ISER1", fw_fake_regs.nvic.ISER[1]);
    return 0;
}
