/* fcpid_isotp.h: ISO-TP (ISO 15765-2) for classical CAN, normal addressing, the drive's side:
 * a port of protocol/isotp.py's IsoTpEndpoint (the reference model: the same frames out, the
 * same messages delivered and the same error count for the same frames in and the same clock).
 *
 * Driven by the caller's clock (int64 ns): frames in with fcpid_isotp_on_frame, timers and
 * paced consecutive frames with fcpid_isotp_poll; frames out through the transmit callback.
 * No heap: both directions' buffers are inside the struct (FCPID_ISOTP_MAX_PAYLOAD each).
 * Protocol errors are counted in errors, never returned. */
#ifndef FCPID_ISOTP_H
#define FCPID_ISOTP_H

#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define FCPID_ISOTP_MAX_PAYLOAD 4095u
#define FCPID_ISOTP_N_CR_NS INT64_C(1000000000) /* receiver: longest wait for a consecutive frame */
#define FCPID_ISOTP_N_BS_NS INT64_C(1000000000) /* sender: longest wait for a flow control */

/* Sends one CAN frame of length bytes (at most 8) with the link's response identifier. */
typedef void (*fcpid_isotp_transmit_t)(void *context, const uint8_t *data, uint32_t length);

typedef struct fcpid_isotp {
    fcpid_isotp_transmit_t transmit;
    void *context;
    uint32_t max_payload; /* at most FCPID_ISOTP_MAX_PAYLOAD */
    uint32_t errors;
    /* receiving */
    uint8_t rx[FCPID_ISOTP_MAX_PAYLOAD];
    uint32_t rx_filled;   /* bytes of rx[] received */
    uint32_t rx_expected; /* the message's length; 0: no reception in progress */
    uint8_t rx_sn;        /* the next consecutive frame's sequence number */
    int64_t rx_deadline_ns;
    /* sending */
    uint8_t tx[FCPID_ISOTP_MAX_PAYLOAD];
    uint32_t tx_length;  /* the message being sent */
    uint32_t tx_offset;  /* bytes of tx[] already in frames */
    uint8_t tx_sn;
    uint8_t tx_waiting_fc;
    uint8_t tx_block_size;
    uint8_t tx_block_left;
    int64_t tx_fc_deadline_ns;
    int64_t tx_stmin_ns;
    int64_t tx_next_ns;
} fcpid_isotp_t;

/* A link with max_payload bytes per message (clamped to FCPID_ISOTP_MAX_PAYLOAD). */
void fcpid_isotp_init(fcpid_isotp_t *link, fcpid_isotp_transmit_t transmit, void *context,
                      uint32_t max_payload);

/* One frame from the peer (length bytes, at most 8 are read). Returns the length of the
 * message it completes, left in link->rx, or 0. */
uint32_t fcpid_isotp_on_frame(fcpid_isotp_t *link, const uint8_t *data, uint32_t length,
                              int64_t now_ns);

/* Start sending payload (a new message replaces one still in progress). */
void fcpid_isotp_send(fcpid_isotp_t *link, const uint8_t *payload, uint32_t length,
                      int64_t now_ns);

/* Timers: the receive timeout, the flow-control timeout, paced consecutive frames. */
void fcpid_isotp_poll(fcpid_isotp_t *link, int64_t now_ns);

/* The message fcpid_isotp_on_frame completed (valid until the next frame). */
const uint8_t *fcpid_isotp_message(const fcpid_isotp_t *link);

/* Protocol errors counted since init (the node reports them). */
uint32_t fcpid_isotp_errors(const fcpid_isotp_t *link);

/* sizeof(fcpid_isotp_t), for hosts that allocate a link without the header. */
extern const uint32_t fcpid_isotp_size;

/* 1 while a response is still being sent. */
int32_t fcpid_isotp_busy(const fcpid_isotp_t *link);

/* The separation time of a flow-control STmin byte, ns (ISO 15765-2's table). */
int64_t fcpid_isotp_stmin_ns(uint8_t code);

#ifdef __cplusplus
}
#endif

#endif /* FCPID_ISOTP_H */
