/* fcpid_isotp.c: the drive's ISO-TP link (fcpid_isotp.h), step for step protocol/isotp.py. */
#include "fcpid_isotp.h"

#define KIND_SINGLE 0u
#define KIND_FIRST 1u
#define KIND_CONSECUTIVE 2u
#define KIND_FLOW 3u
#define FC_CONTINUE 0u
#define FC_WAIT 1u
#define FC_OVERFLOW 2u
#define CAN_BYTES 8u

const uint32_t fcpid_isotp_size = (uint32_t)sizeof(fcpid_isotp_t);

uint32_t fcpid_isotp_errors(const fcpid_isotp_t *link) { return link->errors; }

const uint8_t *fcpid_isotp_message(const fcpid_isotp_t *link) { return link->rx; }

void fcpid_isotp_init(fcpid_isotp_t *link, fcpid_isotp_transmit_t transmit, void *context,
                      uint32_t max_payload)
{
    link->transmit = transmit;
    link->context = context;
    link->max_payload = max_payload < FCPID_ISOTP_MAX_PAYLOAD ? max_payload
                                                             : FCPID_ISOTP_MAX_PAYLOAD;
    link->errors = 0;
    link->rx_filled = link->rx_expected = 0;
    link->rx_sn = 0;
    link->rx_deadline_ns = 0;
    link->tx_length = link->tx_offset = 0;
    link->tx_sn = 0;
    link->tx_waiting_fc = link->tx_block_size = link->tx_block_left = 0;
    link->tx_fc_deadline_ns = link->tx_stmin_ns = link->tx_next_ns = 0;
}

int64_t fcpid_isotp_stmin_ns(uint8_t code)
{
    if (code <= 0x7Fu) {
        return (int64_t)code * 1000000;
    }
    if (code >= 0xF1u && code <= 0xF9u) {
        return (int64_t)(code - 0xF0u) * 100000;
    }
    return INT64_C(127) * 1000000; /* reserved values: the longest defined time */
}

static void send_flow_control(fcpid_isotp_t *link, uint8_t status)
{
    const uint8_t frame[3] = {(uint8_t)(0x30u | status), 0u, 0u};
    link->transmit(link->context, frame, 3u);
}

static void abort_send(fcpid_isotp_t *link)
{
    link->tx_offset = link->tx_length;
    link->tx_waiting_fc = 0;
}

static int32_t sending(const fcpid_isotp_t *link) { return link->tx_offset < link->tx_length; }

int32_t fcpid_isotp_busy(const fcpid_isotp_t *link)
{
    return sending(link) || link->tx_waiting_fc;
}

static uint32_t on_first(fcpid_isotp_t *link, const uint8_t *data, uint32_t length,
                         int64_t now_ns)
{
    uint32_t total;
    if (length < CAN_BYTES) {
        link->errors++;
        return 0;
    }
    total = ((uint32_t)(data[0] & 0x0Fu) << 8) | data[1];
    if (total < 8u) {
        link->errors++;
        return 0;
    }
    if (total > link->max_payload) {
        link->errors++;
        send_flow_control(link, FC_OVERFLOW);
        return 0;
    }
    for (uint32_t i = 0; i < 6u; i++) {
        link->rx[i] = data[2u + i];
    }
    link->rx_filled = 6u;
    link->rx_expected = total;
    link->rx_sn = 1u;
    link->rx_deadline_ns = now_ns + FCPID_ISOTP_N_CR_NS;
    send_flow_control(link, FC_CONTINUE); /* any block size, no separation */
    return 0;
}

static uint32_t on_consecutive(fcpid_isotp_t *link, const uint8_t *data, uint32_t length,
                               int64_t now_ns)
{
    if (link->rx_expected == 0u) {
        link->errors++; /* unexpected consecutive frame: ignored */
        return 0;
    }
    if ((data[0] & 0x0Fu) != link->rx_sn) {
        link->errors++;
        link->rx_expected = 0;
        return 0;
    }
    link->rx_sn = (uint8_t)((link->rx_sn + 1u) & 0x0Fu);
    for (uint32_t i = 1; i < length && link->rx_filled < link->rx_expected; i++) {
        link->rx[link->rx_filled++] = data[i];
    }
    link->rx_deadline_ns = now_ns + FCPID_ISOTP_N_CR_NS;
    if (link->rx_filled >= link->rx_expected) {
        uint32_t message = link->rx_expected;
        link->rx_expected = 0;
        return message;
    }
    return 0;
}

static void on_flow_control(fcpid_isotp_t *link, const uint8_t *data, uint32_t length,
                            int64_t now_ns)
{
    uint8_t status;
    if (!link->tx_waiting_fc || length < 3u) {
        link->errors++;
        return;
    }
    status = data[0] & 0x0Fu;
    if (status == FC_WAIT) {
        link->tx_fc_deadline_ns = now_ns + FCPID_ISOTP_N_BS_NS;
        return;
    }
    if (status != FC_CONTINUE) {
        link->errors++; /* overflow or invalid: abort the transfer */
        abort_send(link);
        return;
    }
    link->tx_waiting_fc = 0;
    link->tx_block_size = data[1];
    link->tx_block_left = data[1];
    link->tx_stmin_ns = fcpid_isotp_stmin_ns(data[2]);
    link->tx_next_ns = now_ns;
    fcpid_isotp_poll(link, now_ns);
}

uint32_t fcpid_isotp_on_frame(fcpid_isotp_t *link, const uint8_t *data, uint32_t length,
                              int64_t now_ns)
{
    uint32_t kind;
    if (length > CAN_BYTES) {
        length = CAN_BYTES;
    }
    if (length == 0u) {
        link->errors++;
        return 0;
    }
    kind = (uint32_t)data[0] >> 4;
    if (kind == KIND_SINGLE) {
        uint32_t size = data[0] & 0x0Fu;
        if (size < 1u || size > 7u || length < 1u + size) {
            link->errors++;
            return 0;
        }
        link->rx_expected = 0;
        for (uint32_t i = 0; i < size; i++) {
            link->rx[i] = data[1u + i];
        }
        return size;
    }
    if (kind == KIND_FIRST) {
        return on_first(link, data, length, now_ns);
    }
    if (kind == KIND_CONSECUTIVE) {
        return on_consecutive(link, data, length, now_ns);
    }
    if (kind == KIND_FLOW) {
        on_flow_control(link, data, length, now_ns);
        return 0;
    }
    link->errors++;
    return 0;
}

void fcpid_isotp_send(fcpid_isotp_t *link, const uint8_t *payload, uint32_t length,
                      int64_t now_ns)
{
    uint8_t frame[CAN_BYTES];
    if (length == 0u || length > link->max_payload) {
        link->errors++;
        return;
    }
    abort_send(link);
    if (length <= 7u) {
        frame[0] = (uint8_t)length;
        for (uint32_t i = 0; i < length; i++) {
            frame[1u + i] = payload[i];
        }
        link->transmit(link->context, frame, 1u + length);
        return;
    }
    for (uint32_t i = 0; i < length; i++) {
        link->tx[i] = payload[i];
    }
    frame[0] = (uint8_t)(0x10u | (length >> 8));
    frame[1] = (uint8_t)(length & 0xFFu);
    for (uint32_t i = 0; i < 6u; i++) {
        frame[2u + i] = payload[i];
    }
    link->transmit(link->context, frame, CAN_BYTES);
    link->tx_length = length;
    link->tx_offset = 6u;
    link->tx_sn = 1u;
    link->tx_waiting_fc = 1u;
    link->tx_fc_deadline_ns = now_ns + FCPID_ISOTP_N_BS_NS;
}

static void send_consecutive(fcpid_isotp_t *link)
{
    uint8_t frame[CAN_BYTES];
    uint32_t size = link->tx_length - link->tx_offset;
    if (size > 7u) {
        size = 7u;
    }
    frame[0] = (uint8_t)(0x20u | link->tx_sn);
    for (uint32_t i = 0; i < size; i++) {
        frame[1u + i] = link->tx[link->tx_offset + i];
    }
    link->tx_offset += size;
    link->tx_sn = (uint8_t)((link->tx_sn + 1u) & 0x0Fu);
    link->transmit(link->context, frame, 1u + size);
}

void fcpid_isotp_poll(fcpid_isotp_t *link, int64_t now_ns)
{
    if (link->rx_expected != 0u && now_ns > link->rx_deadline_ns) {
        link->errors++;
        link->rx_expected = 0;
    }
    if (link->tx_waiting_fc) {
        if (now_ns > link->tx_fc_deadline_ns) {
            link->errors++;
            abort_send(link);
        }
        return;
    }
    while (sending(link) && now_ns >= link->tx_next_ns) {
        send_consecutive(link);
        if (link->tx_block_size != 0u) {
            link->tx_block_left--;
            if (link->tx_block_left == 0u && sending(link)) {
                link->tx_waiting_fc = 1u;
                link->tx_fc_deadline_ns = now_ns + FCPID_ISOTP_N_BS_NS;
                return;
            }
        }
        if (link->tx_stmin_ns != 0) {
            link->tx_next_ns = now_ns + link->tx_stmin_ns;
            return;
        }
    }
}
