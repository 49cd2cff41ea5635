/* fcpid_stm32g4_main.c: the drive's start-up on the STM32G474: vector table, C runtime
 * start-up, and the bootloader's entry. The emulator (firmware/stm32g4.py) runs
 * Reset_Handler's pieces as a reset would: fcpid_g4_start, then fcpid_g4_boot. */
#include "fcpid_board.h"
#include "fcpid_boot.h"
#include "fcpid_node.h"
#include "fcpid_uds.h"

extern uint32_t __stack_top, __data_start, __data_end, __data_load, __bss_start, __bss_end;

fcpid_image_t fcpid_g4_image;
fcpid_boot_result_t fcpid_g4_boot_result;
fcpid_uds_drive_t fcpid_g4_drive;
fcpid_uds_t fcpid_g4_services;
fcpid_isotp_t fcpid_g4_link;
uint8_t fcpid_g4_image_ram[FCPID_SLOT_SIZE]; /* a parameter write's image */
uint8_t fcpid_g4_response[FCPID_ISOTP_MAX_PAYLOAD];

/* The frames the service link sent since the emulator last took them (the CAN controller's
 * transmit mailboxes will take them here); a frame beyond the queue is counted, not sent. */
#define FCPID_G4_TX_FRAMES 64u
uint8_t fcpid_g4_tx_data[FCPID_G4_TX_FRAMES][8];
uint8_t fcpid_g4_tx_length[FCPID_G4_TX_FRAMES];
uint32_t fcpid_g4_tx_count;
uint32_t fcpid_g4_tx_dropped;
uint32_t fcpid_g4_tx_id[FCPID_G4_TX_FRAMES];
uint32_t fcpid_g4_reset_requested;

/* The node as the part's CAN and timer interrupts will run it (their drivers are not written
 * yet: the emulator calls these as the interrupts would). */
fcpid_node_t fcpid_g4_node;
static const fcpid_node_config_t G4_NODE_CONFIG = {
    .node_id = 1u, .hardware_id = 1u, .axis_id = 1u, .watchdog_ticks = 10u,
    .heartbeat_ticks = 100u, .telemetry_divider = FCPID_TELEMETRY_DIVIDER_DEFAULT,
    .telemetry_mask = FCPID_TELEMETRY_MASK_DEFAULT, .compute_slot_ns = 100000,
    .confirm_ticks = 1000u, .encoder_counts_per_rev = 1u << 20,
    .serial_number = "G4-0001", .firmware_version = "fcpid-drive-c 0.1.0"};

static void queue_frame(void *context, const uint8_t *data, uint32_t length)
{
    (void)context;
    if (fcpid_g4_tx_count < FCPID_G4_TX_FRAMES) {
        fcpid_g4_tx_id[fcpid_g4_tx_count] = 0u; /* the service link's: its response id */
    }
    if (fcpid_g4_tx_count >= FCPID_G4_TX_FRAMES) {
        fcpid_g4_tx_dropped++;
        return;
    }
    for (uint32_t i = 0; i < length && i < 8u; i++) {
        fcpid_g4_tx_data[fcpid_g4_tx_count][i] = data[i];
    }
    fcpid_g4_tx_length[fcpid_g4_tx_count] = (uint8_t)(length < 8u ? length : 8u);
    fcpid_g4_tx_count++;
}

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

static int32_t board_random(void *context, uint8_t *out, uint32_t length)
{
    (void)context;
    return fcpid_board_random(out, length);
}

/* The services after a boot that ran (FCPID_BOOT_OK): the drive's facts from the boot and
 * its provisioning, in switch-on disabled. */
void fcpid_g4_services_start(uint32_t hardware_id, uint32_t axis_id)
{
    fcpid_uds_drive_t *drive = &fcpid_g4_drive;
    drive->state = FCPID_STATE_SWITCH_ON_DISABLED;
    drive->boot_slot = fcpid_g4_boot_result.slot;
    drive->trial = fcpid_g4_boot_result.trial;
    drive->has_flash = 1;
    drive->hardware_id = (uint16_t)hardware_id;
    drive->axis_id = (uint8_t)axis_id;
    drive->provisioned = (uint8_t)fcpid_provisioning_read(&drive->provisioning);
    drive->running_security_counter = fcpid_g4_image.header.security_counter;
    drive->image = &fcpid_g4_image;
    drive->image_bytes = fcpid_slot_bytes(fcpid_g4_boot_result.slot, &(uint32_t){0});
    drive->image_ram = fcpid_g4_image_ram;
    drive->serial_number = "G4-0001";
    drive->firmware_version = "fcpid-drive-c 0.1.0";
    drive->node_id = (uint8_t)axis_id;
    drive->random_bytes = board_random;
    drive->announce = 0;
    drive->context = 0;
    fcpid_isotp_init(&fcpid_g4_link, queue_frame, 0, FCPID_ISOTP_MAX_PAYLOAD);
    drive->isotp = &fcpid_g4_link;
    fcpid_uds_init(&fcpid_g4_services, drive);
}

/* One frame on the service request identifier (the node's dispatch for that id): ISO-TP,
 * and a request it completes answered through it. An ECUReset's answer goes out first; the
 * reset itself is the node's (flagged in fcpid_g4_reset_requested). */
void fcpid_g4_service_frame(const uint8_t *data, uint32_t length, int64_t now_ns)
{
    uint32_t request = fcpid_isotp_on_frame(&fcpid_g4_link, data, length, now_ns);
    if (request != 0u) {
        uint32_t response = fcpid_uds_handle(&fcpid_g4_services, fcpid_isotp_message(&fcpid_g4_link),
                                             request, now_ns, fcpid_g4_response);
        if (response != 0u) {
            fcpid_isotp_send(&fcpid_g4_link, fcpid_g4_response, response, now_ns);
        }
        if (fcpid_g4_services.pending_reset) {
            fcpid_g4_reset_requested = 1;
        }
    }
}

/* The service timers (the node's poll): ISO-TP's timeouts and paced frames, the S3 timeout. */
void fcpid_g4_service_poll(int64_t now_ns)
{
    fcpid_isotp_poll(&fcpid_g4_link, now_ns);
    fcpid_uds_poll(&fcpid_g4_services, now_ns);
}

/* One service request (as ISO-TP delivers it) at now_ns; the response in fcpid_g4_response,
 * its length returned. */
uint32_t fcpid_g4_request(const uint8_t *request, uint32_t length, int64_t now_ns)
{
    return fcpid_uds_handle(&fcpid_g4_services, request, length, now_ns, fcpid_g4_response);
}

static void node_transmit(void *context, uint32_t identifier, const uint8_t *data,
                          uint32_t length, int64_t delay_ns)
{
    (void)delay_ns; /* the CAN controller sends at once; the slot is the emulator's matter */
    if (fcpid_g4_tx_count < FCPID_G4_TX_FRAMES) {
        uint32_t at = fcpid_g4_tx_count;
        queue_frame(context, data, length);
        fcpid_g4_tx_id[at] = identifier;
    } else {
        fcpid_g4_tx_dropped++;
    }
}

/* Power on the node (after the boot); its status as fcpid_node_init's. */
int32_t fcpid_g4_node_start(void)
{
    return fcpid_node_init(&fcpid_g4_node, &G4_NODE_CONFIG, node_transmit, 0, 0, 0, 0);
}

/* A received frame (the CAN receive interrupt). */
void fcpid_g4_node_frame(uint32_t identifier, const uint8_t *data, uint32_t length,
                         int64_t now_ns)
{
    fcpid_node_on_frame(&fcpid_g4_node, identifier, data, length, now_ns);
}

/* The timer interrupt. */
void fcpid_g4_node_poll(int64_t now_ns) { fcpid_node_poll(&fcpid_g4_node, now_ns); }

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
