/* fcpid_stm32g4_main.c: the drive's start-up on the STM32G474: vector table, C runtime
 * start-up, and the bootloader's entry. The emulator (firmware/stm32g4.py) runs
 * Reset_Handler's pieces as a reset would: fcpid_g4_start, then fcpid_g4_boot. */
#include "fcpid_boot.h"

extern uint32_t __stack_top, __data_start, __data_end, __data_load, __bss_start, __bss_end;

fcpid_image_t fcpid_g4_image;
fcpid_boot_result_t fcpid_g4_boot_result;

void fcpid_g4_start(void)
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

/* The boot decision for the drive of that identity, with the provisioning's rule on lower
 * security counters; the outcome in fcpid_g4_boot_result. */
int32_t fcpid_g4_boot(uint32_t hardware_id, uint32_t axis_id)
{
    fcpid_provisioning_t provisioning;
    int32_t allow_lower = fcpid_provisioning_read(&provisioning)
                          && provisioning.allow_lower_security_counter;
    fcpid_boot((uint16_t)hardware_id, (uint8_t)axis_id, allow_lower, &fcpid_g4_image,
               &fcpid_g4_boot_result);
    return fcpid_g4_boot_result.status;
}

__attribute__((noreturn)) void fcpid_g4_halt(void)
{
    for (;;) {
        __asm__ volatile("bkpt #0");
    }
}

__attribute__((noreturn)) void Reset_Handler(void)
{
    fcpid_g4_start();
    (void)fcpid_g4_boot(1u, 0u); /* the reference identity: the node's configuration, which
                                    names the drive's, is not in C yet */
    for (;;) {
        __asm__ volatile("wfi"); /* the drive's period timer and CAN interrupts run from here */
    }
}

__attribute__((section(".isr_vector"), used)) void (*const fcpid_g4_vectors[])(void) = {
    (void (*)(void))&__stack_top, Reset_Handler, fcpid_g4_halt, fcpid_g4_halt,
};
