/* fcpid_host_node.c: one C drive node on the host test board, for the host's Python side
 * (firmware.node): its frames go to a callback, its flash is the board's. */
#include "fcpid_node.h"

typedef void (*host_transmit_t)(uint32_t identifier, const uint8_t *data, uint32_t length,
                                int64_t delay_ns);

#define HOST_NODES 16u /* one per host board (fcpid_board_host.c) */

static fcpid_node_t nodes[HOST_NODES];
static host_transmit_t host_transmit[HOST_NODES];

static void transmit(void *context, uint32_t identifier, const uint8_t *data, uint32_t length,
                     int64_t delay_ns)
{
    host_transmit[(fcpid_node_t *)context - nodes](identifier, data, length, delay_ns);
}

/* Node index on host board index (selected by the caller, fcpid_host_board_select); with
 * image_bytes a drive without flash (provisioning NULL: unprovisioned). */
int32_t fcpid_host_node_start(uint32_t index, const fcpid_node_config_t *config,
                              host_transmit_t callback, const uint8_t *image_bytes,
                              uint32_t image_length, const fcpid_provisioning_t *provisioning)
{
    host_transmit[index % HOST_NODES] = callback;
    return fcpid_node_init(&nodes[index % HOST_NODES], config, transmit,
                           &nodes[index % HOST_NODES], image_bytes, image_length, provisioning);
}

void fcpid_host_node_frame(uint32_t index, uint32_t identifier, const uint8_t *data,
                           uint32_t length, int64_t now_ns)
{
    fcpid_node_on_frame(&nodes[index % HOST_NODES], identifier, data, length, now_ns);
}

void fcpid_host_node_poll(uint32_t index, int64_t now_ns)
{
    fcpid_node_poll(&nodes[index % HOST_NODES], now_ns);
}

/* What the host reads of a node: state, trial, boot slot, session, then the counters
 * (received, rejected length, id, service, ticks, missed sensor, missed SYNC, faults), then
 * each logged fault's code and tick. */
void fcpid_host_node_status(uint32_t index, uint32_t out[12 + 2 * FCPID_FAULT_LOG_SIZE])
{
    const fcpid_node_t *n = &nodes[index % HOST_NODES];
    const fcpid_counters_t *c = &n->drive.counters;
    out[0] = n->drive.state;
    out[1] = n->drive.trial;
    out[2] = n->drive.boot_slot;
    out[3] = n->services.session;
    out[4] = c->received;
    out[5] = c->rejected_length;
    out[6] = c->rejected_id;
    out[7] = c->rejected_service;
    out[8] = c->ticks;
    out[9] = c->missed_sensor;
    out[10] = c->missed_sync;
    out[11] = c->fault_count;
    for (uint32_t i = 0; i < FCPID_FAULT_LOG_SIZE; i++) {
        out[12u + 2u * i] = c->fault_codes[i];
        out[13u + 2u * i] = c->fault_ticks[i];
    }
}

const uint32_t fcpid_node_config_size = (uint32_t)sizeof(fcpid_node_config_t);
const uint32_t fcpid_provisioning_size = (uint32_t)sizeof(fcpid_provisioning_t);
