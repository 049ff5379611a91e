/* STM32F103RCT6: 256 KB flash, 48 KB RAM (RM0008 §3.3, high-density). */
MEMORY
{
    FLASH (rx) : ORIGIN = 0x08000000, LENGTH = 256K
    RAM (rwx)  : ORIGIN = 0x20000000, LENGTH = 48K
}
INCLUDE sections.ld
