/* fcpid_node.h: the drive as a CAN node, a port of firmware_sim/drive/node.py (the reference
 * model: for the same frames in, at the same times, the same frames out, at the same delays):
 * SYNC-driven ticks of the controller image, CiA 402 states from the setpoint's controlword,
 * the SYNC and sensor watchdogs, the sequencer, the telemetry schedule and the heartbeat, the
 * services behind the service request identifier, confirming a trial image, booting from the
 * board's flash. No heap; the board calls fcpid_node_on_frame for every received frame and
 * fcpid_node_poll on a timer, both with the time in ns, and sends what the node hands its
 * transmit callback (identifier, payload, delay: the compute slot for a tick's frames). */
#ifndef FCPID_NODE_H
#define FCPID_NODE_H

#include <stdint.h>

#include "fcpid.h"
#include "fcpid_sequencer.h"
#include "fcpid_uds.h"

#ifdef __cplusplus
extern "C" {
#endif

typedef void (*fcpid_node_transmit_t)(void *context, uint32_t identifier, const uint8_t *data,
                                      uint32_t length, int64_t delay_ns);

/* The drive's configuration (DriveConfig of firmware_sim/drive/config.py). */
typedef struct fcpid_node_config {
    uint8_t node_id;            /* 1..127 */
    uint16_t hardware_id;
    uint8_t axis_id;            /* an image must carry (hardware_id, axis_id) to boot */
    uint16_t watchdog_ticks;
    uint32_t heartbeat_ticks;
    uint16_t telemetry_divider;
    uint8_t telemetry_mask;
    int64_t compute_slot_ns;
    uint32_t confirm_ticks;     /* healthy periods before a trial image is confirmed */
    uint32_t encoder_counts_per_rev;
    const char *serial_number;
    const char *firmware_version;
} fcpid_node_config_t;

typedef struct fcpid_node {
    fcpid_node_config_t config;
    fcpid_node_transmit_t transmit;
    void *context;
    fcpid_uds_drive_t drive; /* state, counters, sequencer, image and settings */
    fcpid_uds_t services;
    fcpid_isotp_t isotp;
    fcpid_image_t image;
    fcpid_controller_t controller;
    fcpid_base_rate_t base_rate;
    uint8_t image_ram[FCPID_SLOT_SIZE];
    fcpid_boot_result_t boot;
    /* the frames' scalings (FrameScaling): Q24 multipliers of the image header */
    int64_t speed_fs_1e8, torque_fs_unm, k_speed_q24, k_torque_q24, k_angle_q24, period_ns;
    /* the manual reference from the setpoint frame */
    int32_t manual_mode, manual_ref;
    int64_t manual_pos_ref, position_origin;
    uint32_t last_controlword;
    uint8_t sync_seen, sensor_pending, trial;
    uint32_t sensor_misses, telemetry_phase, boot_tick;
    int64_t last_sync_ns, heartbeat_due_ns, now_ns;
} fcpid_node_t;

/* fcpid_node_init's refusal of an image whose scalings the node cannot compute exactly in 64
 * bits: a full-scale speed below 500 µrad/s, or one so small for its period that the angle
 * multiplier passes 2^56 (the Python node has unbounded integers there). */
#define FCPID_NODE_SCALINGS_OUT_OF_RANGE 16

/* Power on (switch-on disabled): booting from the board's flash, or, with image_bytes (a
 * drive without flash, as DriveNode without one), running that image with provisioning
 * (NULL: unprovisioned) and refusing the programming services. Returns FCPID_BOOT_OK, the
 * boot's refusal (node->boot.refusal says why), FCPID_BOOT_NO_IMAGE for image bytes that do
 * not parse, or FCPID_NODE_SCALINGS_OUT_OF_RANGE: then nothing runs. */
int32_t fcpid_node_init(fcpid_node_t *node, const fcpid_node_config_t *config,
                        fcpid_node_transmit_t transmit, void *context,
                        const uint8_t *image_bytes, uint32_t image_length,
                        const fcpid_provisioning_t *provisioning);

/* One frame from the bus; nothing is refused silently: everything is counted. */
void fcpid_node_on_frame(fcpid_node_t *node, uint32_t identifier, const uint8_t *data,
                         uint32_t length, int64_t now_ns);

/* The timer: SYNC watchdog, service timers, paced ISO-TP frames, confirmation, heartbeat. */
void fcpid_node_poll(fcpid_node_t *node, int64_t now_ns);

#ifdef __cplusplus
}
#endif

#endif /* FCPID_NODE_H */
