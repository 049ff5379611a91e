/* STM32F100RB as QEMU's stm32vldiscovery models it: 128 KB flash, 8 KB RAM. The budget of the emulated build
 * is flash <= 64 KB (checked by tests/test_firmware_build.py), RAM <= 8 KB (the linker enforces it). */
MEMORY
{
    FLASH (rx) : ORIGIN = 0x08000000, LENGTH = 128K
    RAM (rwx)  : ORIGIN = 0x20000000, LENGTH = 8K
}
INCLUDE sections.ld
