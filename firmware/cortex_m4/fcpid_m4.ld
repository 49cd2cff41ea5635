/* fcpid_m4.ld: a typical Cortex-M4 part with 1 MiB of flash and 192 KiB of RAM (an
 * STM32F405/407-class memory map with the RAM taken as one block). The last 128 KiB flash
 * sector holds the controller image, written by the bootloader apart from the program. */
MEMORY
{
    FLASH (rx)  : ORIGIN = 0x08000000, LENGTH = 896K
    IMAGE (r)   : ORIGIN = 0x080E0000, LENGTH = 128K
    RAM   (rwx) : ORIGIN = 0x20000000, LENGTH = 192K
}

ENTRY(Reset_Handler)

/* Read by the emulator (firmware/cortex_m4.py) to map the same memory. */
__flash_start = ORIGIN(FLASH);
__flash_size = LENGTH(FLASH) + LENGTH(IMAGE);
__ram_start = ORIGIN(RAM);
__ram_size = LENGTH(RAM);
__stack_top = ORIGIN(RAM) + LENGTH(RAM);
__image_slot = ORIGIN(IMAGE);
__image_slot_size = LENGTH(IMAGE);

SECTIONS
{
    .isr_vector : { KEEP(*(.isr_vector)) } > FLASH
    .text : { *(.text .text.*) } > FLASH
    .rodata : { *(.rodata .rodata.*) } > FLASH
    .data : {
        __data_start = .;
        *(.data .data.*)
        __data_end = .;
    } > RAM AT > FLASH
    __data_load = LOADADDR(.data);
    .bss (NOLOAD) : {
        __bss_start = .;
        *(.bss .bss.* COMMON)
        __bss_end = .;
    } > RAM
    /DISCARD/ : { *(.ARM.exidx* .ARM.extab*) }
}
