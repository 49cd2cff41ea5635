/* fcpid_m4.c: a minimal Cortex-M4 program around the core, as a drive project would have it:
 * vector table, start-up code, one image and one controller in RAM, the image read from its
 * flash sector. The emulator (firmware/cortex_m4.py) calls fcpid_m4_boot once and then
 * fcpid_tick once per period with the controller fcpid_m4_axis, as a timer interrupt would. */
#include "fcpid.h"

extern uint32_t __stack_top, __data_start, __data_end, __data_load, __bss_start, __bss_end;
extern const uint8_t __image_slot[];

fcpid_image_t fcpid_m4_image;
fcpid_controller_t fcpid_m4_axis;

/* Copy .data from flash and clear .bss (what a C runtime's start-up does). */
void fcpid_m4_start(void)
{
    uint32_t *dst = &__data_start;
    const uint32_t *src = &__data_load;
    while (dst < &__data_end) {
        *dst++ = *src++;
    }
    for (dst = &__bss_start; dst < &__bss_end; dst++) {
        *dst = 0u;
    }
}

/* Verify the image of image_length bytes in its flash sector; on success bind the axis to
 * it. Returns FCPID_IMAGE_OK or the refusal class. */
int32_t fcpid_m4_boot(uint32_t image_length)
{
    int32_t status = fcpid_image_parse(__image_slot, image_length, &fcpid_m4_image);
    if (status == FCPID_IMAGE_OK) {
        fcpid_init(&fcpid_m4_axis, &fcpid_m4_image);
    }
    return status;
}

/* Where a called function returns to when the emulator runs it: emulation stops here. */
__attribute__((noreturn)) void fcpid_m4_halt(void)
{
    for (;;) {
        __asm__ volatile("bkpt #0");
    }
}

__attribute__((noreturn)) void Reset_Handler(void)
{
    fcpid_m4_start();
    for (;;) {
        __asm__ volatile("wfi"); /* a drive would start its control-period timer here */
    }
}

__attribute__((section(".isr_vector"), used)) void (*const fcpid_m4_vectors[])(void) = {
    (void (*)(void))&__stack_top, Reset_Handler, fcpid_m4_halt, fcpid_m4_halt,
};
