/* fcpid_host_uds.c: one UDS server on the host test board, for tests: the drive facts the
 * services read are set from Python, the provisioning read from the board's flash (as the
 * node reads it at boot), seeds come from a callback the test supplies. */
#include "fcpid_uds.h"

typedef void (*random_callback_t)(uint8_t *out, uint32_t length);

static fcpid_uds_drive_t drive;
static fcpid_uds_t server;
static fcpid_image_t image;
static uint8_t image_ram[FCPID_SLOT_SIZE];
static int64_t theta;
static uint32_t image_changes;
static random_callback_t random_source;
static uint32_t announcements;

static int32_t host_random(void *context, uint8_t *out, uint32_t length)
{
    (void)context;
    random_source(out, length);
    return 0;
}

static void host_announce(void *context)
{
    (void)context;
    announcements++;
}

static void host_image_changed(void *context)
{
    (void)context;
    image_changes++;
}

void fcpid_host_uds_setup(uint32_t state, uint32_t boot_slot, uint32_t trial, uint32_t has_flash,
                          uint32_t hardware_id, uint32_t axis_id,
                          uint32_t running_security_counter, random_callback_t source)
{
    drive.state = (uint8_t)state;
    drive.boot_slot = (uint8_t)boot_slot;
    drive.trial = (uint8_t)trial;
    drive.has_flash = (uint8_t)has_flash;
    drive.hardware_id = (uint16_t)hardware_id;
    drive.axis_id = (uint8_t)axis_id;
    drive.running_security_counter = running_security_counter;
    drive.provisioned = (uint8_t)fcpid_provisioning_read(&drive.provisioning);
    drive.counters = (fcpid_counters_t){0};
    {
        uint32_t length;
        const uint8_t *stored = fcpid_slot_bytes((uint8_t)boot_slot, &length);
        (void)fcpid_image_parse(stored, length, &image); /* the test boots it first */
        drive.image = &image;
        drive.image_bytes = stored;
    }
    drive.image_ram = image_ram;
    drive.isotp = 0;
    drive.sequencer = (fcpid_sequencer_t){0};
    drive.theta = &theta;
    drive.sync_tick = 0;
    drive.image_changed = host_image_changed;
    drive.telemetry_changed = host_announce; /* the node announces a new schedule */
    image_changes = 0;
    drive.random_bytes = host_random;
    drive.announce = host_announce;
    drive.context = 0;
    random_source = source;
    announcements = 0;
    fcpid_uds_init(&server, &drive);
}

uint32_t fcpid_host_uds_handle(const uint8_t *request, uint32_t length, int64_t now_ns,
                               uint8_t *response)
{
    return fcpid_uds_handle(&server, request, length, now_ns, response);
}

void fcpid_host_uds_poll(int64_t now_ns) { fcpid_uds_poll(&server, now_ns); }

/* The node's facts the data identifiers read (the strings must outlive the server). */
void fcpid_host_uds_settings(const char *serial_number, const char *firmware_version,
                             uint32_t node_id, uint32_t encoder_counts_per_rev,
                             uint32_t watchdog_ticks, uint32_t telemetry_divider,
                             uint32_t telemetry_mask, int32_t motion_threshold_q31)
{
    drive.serial_number = serial_number;
    drive.firmware_version = firmware_version;
    drive.node_id = (uint8_t)node_id;
    drive.encoder_counts_per_rev = encoder_counts_per_rev;
    drive.watchdog_ticks = (uint16_t)watchdog_ticks;
    drive.telemetry_divider = (uint16_t)telemetry_divider;
    drive.telemetry_mask = (uint8_t)telemetry_mask;
    drive.motion_threshold_q31 = motion_threshold_q31;
}

/* The node's counts and fault log as a test sets them (rejected_service stays the server's). */
void fcpid_host_uds_counters(const uint32_t counts[6], uint32_t faults,
                             const uint32_t *codes, const uint32_t *ticks)
{
    drive.counters.received = counts[0];
    drive.counters.rejected_length = counts[1];
    drive.counters.rejected_id = counts[2];
    drive.counters.ticks = counts[3];
    drive.counters.missed_sensor = counts[4];
    drive.counters.missed_sync = counts[5];
    drive.counters.fault_count = faults < FCPID_FAULT_LOG_SIZE ? faults : FCPID_FAULT_LOG_SIZE;
    for (uint32_t i = 0; i < drive.counters.fault_count; i++) {
        drive.counters.fault_codes[i] = codes[i];
        drive.counters.fault_ticks[i] = ticks[i];
    }
}

/* The node's state the sequencer's routines read: drive state, angle, tick, last SYNC. */
void fcpid_host_uds_motion(uint32_t state, int64_t angle, uint32_t ticks, uint32_t sync_tick)
{
    drive.state = (uint8_t)state;
    theta = angle;
    drive.counters.ticks = ticks;
    drive.sync_tick = sync_tick;
}

/* The sequencer's state after the requests: state, index, k, ticks run, step count, first
 * tick, armed SYNC tick, position target; and the image changes and the settings. */
void fcpid_host_uds_sequencer(int64_t out[12])
{
    const fcpid_sequencer_t *q = &drive.sequencer;
    out[0] = q->state;
    out[1] = q->index;
    out[2] = q->k;
    out[3] = q->ticks_run;
    out[4] = q->step_count;
    out[5] = q->first_tick;
    out[6] = q->armed_sync_tick;
    out[7] = q->pos_ref;
    out[8] = image_changes;
    out[9] = drive.watchdog_ticks;
    out[10] = drive.telemetry_divider | ((int64_t)drive.telemetry_mask << 16);
    out[11] = drive.motion_threshold_q31;
}

/* What a test compares with the Python server: rejected requests, heartbeats asked for, a
 * pending reset, the session and whether security access is unlocked. */
void fcpid_host_uds_status(uint32_t out[5])
{
    out[0] = drive.counters.rejected_service;
    out[1] = announcements;
    out[2] = server.pending_reset;
    out[3] = server.session;
    out[4] = server.unlocked;
}
