/* fcpid_stm32g4.ld: an STM32G474 (512 KiB flash in single-bank mode, option bit DBANK = 0:
 * 128 pages of 4 KiB; SRAM1 and SRAM2 as one 96 KiB block). The last 11 pages (44 KiB) are
 * the drive's flash region of fcpid_flash_layout.h: boot records, slots A and B,
 * provisioning. The emulator (firmware/stm32g4.py) maps the same memory. */
MEMORY
{
    FLASH (rx)  : ORIGIN = 0x08000000, LENGTH = 468K
    DRIVE (r)   : ORIGIN = 0x08075000, LENGTH = 44K
    RAM   (rwx) : ORIGIN = 0x20000000, LENGTH = 96K
}

ENTRY(Reset_Handler)

__flash_start = ORIGIN(FLASH);
__flash_size = LENGTH(FLASH);
__drive_flash = ORIGIN(DRIVE);
__drive_flash_size = LENGTH(DRIVE);
__ram_start = ORIGIN(RAM);
__ram_size = LENGTH(RAM);
__stack_top = ORIGIN(RAM) + LENGTH(RAM);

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
