/* startup.c - vector table and reset handler for the Cortex-M3 (PM0056 §2.3.4; RM0008 §10.1.2). The reset
 * handler copies .data from flash, zeroes .bss and calls main. Handlers a board does not define fall into
 * default_handler, which stops (the IWDG, where there is one, then resets the MCU). */
#include <stdint.h>

extern uint32_t _sidata, _sdata, _edata, _sbss, _ebss, _estack;
int main(void);

void reset_handler(void);
void default_handler(void);
void nmi_handler(void) __attribute__((weak, alias("default_handler")));
void hardfault_handler(void) __attribute__((weak, alias("default_handler")));
void systick_handler(void) __attribute__((weak, alias("default_handler")));
void dma1_ch4_handler(void) __attribute__((weak, alias("default_handler")));
void dma1_ch5_handler(void) __attribute__((weak, alias("default_handler")));
void usart1_handler(void) __attribute__((weak, alias("default_handler")));
void usart2_handler(void) __attribute__((weak, alias("default_handler")));

#define N_IRQ 60 /* high-density STM32F103: 60 maskable interrupt channels */

__attribute__((section(".isr_vector"), used)) void (*const vector_table[16 + N_IRQ])(void) = {
    [0] = (void (*)(void))(&_estack),
    [1] = reset_handler,
    [2] = nmi_handler,
    [3] = hardfault_handler,
    [4] = default_handler, /* MemManage */
    [5] = default_handler, /* BusFault */
    [6] = default_handler, /* UsageFault */
    [11] = default_handler, /* SVCall */
    [14] = default_handler, /* PendSV */
    [15] = systick_handler,
    [16 + 14] = dma1_ch4_handler,
    [16 + 15] = dma1_ch5_handler,
    [16 + 37] = usart1_handler,
    [16 + 38] = usart2_handler,
};

void reset_handler(void)
{
    uint32_t *src = &_sidata, *dst = &_sdata;
    while (dst < &_edata) *dst++ = *src++;
    for (dst = &_sbss; dst < &_ebss;) *dst++ = 0;
    (void)main();
    for (;;) {
    }
}

void default_handler(void)
{
    for (;;) {
    }
}
