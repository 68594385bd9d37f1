/* STM32F405 (Crazyflie 2.x): 1 MB flash at 0x08000000, the 128 KB SRAM at 0x20000000 (the
 * 64 KB CCM at 0x10000000 is left out). Used by tests/test_embedded.py under QEMU's
 * netduinoplus2 (an STM32F405RG). The stack starts at the top of RAM and grows down; the
 * heap (newlib's stdio buffers) grows up from `end`. */
ENTRY(Reset_Handler)

MEMORY
{
    FLASH (rx)  : ORIGIN = 0x08000000, LENGTH = 1024K
    RAM   (rwx) : ORIGIN = 0x20000000, LENGTH = 128K
}

_estack = ORIGIN(RAM) + LENGTH(RAM);
_min_stack = 16K;   /* the link fails when .data + .bss leave less than this for stack and heap */

SECTIONS
{
    .isr_vector : { KEEP(*(.isr_vector)) } > FLASH

    .text :
    {
        *(.text .text.*)
        KEEP(*(.init)) KEEP(*(.fini))
        *(.glue_7) *(.glue_7t) *(.eh_frame)
    } > FLASH

    .rodata : { *(.rodata .rodata.*) } > FLASH

    .ARM.extab : { *(.ARM.extab* .gnu.linkonce.armextab.*) } > FLASH
    .ARM.exidx :
    {
        __exidx_start = .;
        *(.ARM.exidx* .gnu.linkonce.armexidx.*)
        __exidx_end = .;
    } > FLASH

    .preinit_array : { PROVIDE_HIDDEN(__preinit_array_start = .); KEEP(*(.preinit_array*)); PROVIDE_HIDDEN(__preinit_array_end = .); } > FLASH
    .init_array : { PROVIDE_HIDDEN(__init_array_start = .); KEEP(*(SORT(.init_array.*))) KEEP(*(.init_array*)); PROVIDE_HIDDEN(__init_array_end = .); } > FLASH
    .fini_array : { PROVIDE_HIDDEN(__fini_array_start = .); KEEP(*(SORT(.fini_array.*))) KEEP(*(.fini_array*)); PROVIDE_HIDDEN(__fini_array_end = .); } > FLASH

    _sidata = LOADADDR(.data);
    .data : ALIGN(4)
    {
        _sdata = .;
        *(.data .data.*)
        . = ALIGN(4);
        _edata = .;
    } > RAM AT > FLASH

    .bss (NOLOAD) : ALIGN(4)
    {
        _sbss = .;
        __bss_start__ = .;
        *(.bss .bss.*)
        *(COMMON)
        . = ALIGN(8);
        _ebss = .;
        __bss_end__ = .;
    } > RAM

    end = .;
    PROVIDE(_end = .);
    PROVIDE(__end__ = .);
    ASSERT(_estack - end >= _min_stack, "stm32f405.ld: .data + .bss leave less than 16 KB for stack and heap")
}
