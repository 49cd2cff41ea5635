/* fcpid_host_node.c: one C drive node on the host test board, for the host's Python side
 * (firmware.node): its frames go to a callback, its flash is the board's. */
#include "fcpid_node.h"

typedef void (*host_transmit_t)(uint32_t identifier, const uint8_t *data, uint32_t length,
                                int64_t delay_ns);

static fcpid_node_t node;
static host_transmit_t host_transmit;

static void transmit(void *context, uint32_t identifier, const uint8_t *data, uint32_t length,
                     int64_t delay_ns)
{
    (void)context;
    host_transmit(identifier, data, length, delay_ns);
}

int32_t fcpid_host_node_start(const fcpid_node_config_t *config, host_transmit_t callback)
{
    host_transmit = callback;
    return fcpid_node_init(&node, config, transmit, 0);
}

void fcpid_host_node_frame(uint32_t identifier, const uint8_t *data, uint32_t length,
                           int64_t now_ns)
{
    fcpid_node_on_frame(&node, identifier, data, length, now_ns);
}

void fcpid_host_node_poll(int64_t now_ns) { fcpid_node_poll(&node, now_ns); }

fcpid_node_t *fcpid_host_node(void) { return &node; }

const uint32_t fcpid_node_config_size = (uint32_t)sizeof(fcpid_node_config_t);
