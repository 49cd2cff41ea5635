/* fcpid_uds.h: the drive's UDS server, the part ported so far from
 * firmware_sim/drive/services.py and programming.py (the reference model: the same response,
 * byte for byte, and the same flash writes for the same requests, clock and seeds):
 * DiagnosticSessionControl with the S3 timeout, ECUReset, TesterPresent, SecurityAccess (seed
 * and HMAC key, the attempt counter and the lock-out), and the programming services: the
 * erase and check routines, RequestDownload, TransferData and RequestTransferExit, each image
 * parsed, its signature verified with the provisioned key and its security counter checked
 * before it is armed for a trial boot; ReadDataByIdentifier and WriteDataByIdentifier (the
 * settings and the parameters: a written parameter makes a new image in RAM, checked as a
 * flashed one is); the sequencer's routines and the fault log's.
 *
 * Every request gets a positive response, a suppressed one (length 0) or a negative one; a
 * refused programming step relocks security access, as the Python drive does. */
#ifndef FCPID_UDS_H
#define FCPID_UDS_H

#include <stdint.h>

#include "fcpid_boot.h"
#include "fcpid_isotp.h"
#include "fcpid_sequencer.h"
#include "fcpid_uds_protocol.h"

#ifdef __cplusplus
extern "C" {
#endif

#define FCPID_FAULT_LOG_SIZE 16u /* the node keeps the last 16 faults */

/* What the node has counted (Counters of firmware_sim/drive/config.py). */
typedef struct fcpid_counters {
    uint32_t received, rejected_length, rejected_id, rejected_service;
    uint32_t ticks, missed_sensor, missed_sync;
    uint32_t fault_count;                       /* entries in the log, oldest first */
    uint32_t fault_codes[FCPID_FAULT_LOG_SIZE];
    uint32_t fault_ticks[FCPID_FAULT_LOG_SIZE];
} fcpid_counters_t;

/* What the services read and change of the drive (DriveServicesHost of services.py). */
typedef struct fcpid_uds_drive {
    uint8_t state;       /* FCPID_STATE_*: programming is refused while switched on */
    uint8_t boot_slot;   /* the slot that runs */
    uint8_t trial;       /* 1: it runs on trial */
    uint8_t has_flash;   /* 0: a drive without flash refuses the programming services */
    uint16_t hardware_id;
    uint8_t axis_id;
    uint8_t provisioned; /* 0: no secret, nothing unlocks */
    fcpid_provisioning_t provisioning;
    uint32_t running_security_counter; /* the running image's header */
    fcpid_counters_t counters;         /* rejected requests are counted here */
    /* read by the data identifiers */
    const char *serial_number;         /* NUL-terminated */
    const char *firmware_version;      /* NUL-terminated */
    uint8_t node_id;
    fcpid_image_t *image;              /* the running image, decoded (a write replaces it) */
    const uint8_t *image_bytes;        /* its bytes (image proper, header first) */
    uint8_t *image_ram;                /* FCPID_SLOT_SIZE bytes where a written image goes */
    const fcpid_isotp_t *isotp;        /* its error count */
    uint32_t encoder_counts_per_rev;
    uint16_t watchdog_ticks;
    uint16_t telemetry_divider;
    uint8_t telemetry_mask;
    int32_t motion_threshold_q31;
    /* the sequencer's routines */
    fcpid_sequencer_t sequencer;
    fcpid_step_t steps[FCPID_UDS_MAX_SEGMENTS];
    const int64_t *theta;              /* the controller's integrated angle */
    uint32_t sync_tick;                /* the last SYNC's counter */
    /* the node does what follows a change: a new image runs from the next tick with a fresh
     * loop state and the same integrated angle; a new telemetry schedule is announced */
    void (*image_changed)(void *context);
    void (*telemetry_changed)(void *context);
    /* seed bytes for SecurityAccess (the board's random source): 0 when done; anything else
     * refuses the seed request (conditionsNotCorrect), never offering a predictable seed */
    int32_t (*random_bytes)(void *context, uint8_t *out, uint32_t length);
    /* a heartbeat now: entering or leaving programming pauses or resumes telemetry */
    void (*announce)(void *context);
    void *context;
} fcpid_uds_drive_t;

typedef struct fcpid_uds {
    fcpid_uds_drive_t *drive;
    uint8_t session;  /* FCPID_SESSION_* */
    uint8_t unlocked;
    uint8_t has_seed; /* a seed is on offer, answered by one key */
    uint8_t seed[FCPID_UDS_SEED_SIZE];
    uint32_t attempts;
    int64_t locked_until_ns;
    int64_t last_request_ns;
    uint8_t pending_reset; /* ECUReset answered: the node reboots after sending it */
    int8_t erased_slot;    /* the slot erased for a download, -1: none */
    uint8_t downloading;   /* a transfer under way */
    uint8_t download_slot;
    uint8_t download_counter;
    uint32_t download_address, download_size, download_received;
    int8_t downloaded_slot; /* a finished transfer not yet checked, -1: none */
    uint32_t downloaded_size;
} fcpid_uds_t;

/* A server in the default session, locked, nothing under way (the attempt counter and the
 * lock-out survive fcpid_uds_reset, as they survive a session change). */
void fcpid_uds_init(fcpid_uds_t *server, fcpid_uds_drive_t *drive);

/* Back to the default session, locked (a reboot of the node). */
void fcpid_uds_reset(fcpid_uds_t *server);

/* One request -> its response in response[] (at most FCPID_ISOTP_MAX_PAYLOAD bytes);
 * returns its length, 0 when the positive response is suppressed or the request empty. */
uint32_t fcpid_uds_handle(fcpid_uds_t *server, const uint8_t *request, uint32_t length,
                          int64_t now_ns, uint8_t *response);

/* The S3 timeout: a non-default session falls back to default, locked. */
void fcpid_uds_poll(fcpid_uds_t *server, int64_t now_ns);

#ifdef __cplusplus
}
#endif

#endif /* FCPID_UDS_H */
