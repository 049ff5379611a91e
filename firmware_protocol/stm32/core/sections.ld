/* sections.ld - output sections shared by the boards' linker scripts (which define FLASH and RAM). */
ENTRY(reset_handler)
_estack = ORIGIN(RAM) + LENGTH(RAM);
_min_stack = 1024;

SECTIONS
{
    .isr_vector : { KEEP(*(.isr_vector)) } > FLASH
    .text : { *(.text*) *(.rodata*) . = ALIGN(4); } > FLASH
    .ARM.exidx : { *(.ARM.exidx*) } > FLASH
    _sidata = LOADADDR(.data);
    .data : { . = ALIGN(4); _sdata = .; *(.data*) . = ALIGN(4); _edata = .; } > RAM AT > FLASH
    .bss (NOLOAD) : { . = ALIGN(4); _sbss = .; *(.bss*) *(COMMON) . = ALIGN(4); _ebss = .; } > RAM
    ._stack (NOLOAD) : { . = ALIGN(8); . = . + _min_stack; } > RAM
    /DISCARD/ : { *(.ARM.attributes) }
}
