/* fcpid_host_uds.c: one UDS server on the host test board, for tests: the drive facts the
 * services read are set from Python, the provisioning read from the board's flash (as the
 * node reads it at boot), seeds come from a callback the test supplies. */
#include "fcpid_uds.h"

typedef void (*random_callback_t)(uint8_t *out, uint32_t length);

static fcpid_uds_drive_t drive;
static fcpid_uds_t server;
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
    drive.rejected_service = 0;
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

/* What a test compares with the Python server: rejected requests, heartbeats asked for, a
 * pending reset, the session and whether security access is unlocked. */
void fcpid_host_uds_status(uint32_t out[5])
{
    out[0] = drive.rejected_service;
    out[1] = announcements;
    out[2] = server.pending_reset;
    out[3] = server.session;
    out[4] = server.unlocked;
}
