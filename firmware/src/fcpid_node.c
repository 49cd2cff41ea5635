/* fcpid_node.c: the drive as a CAN node (fcpid_node.h), method for method
 * firmware_sim/drive/node.py. Its integer conversions are the Python node's exactly: floor
 * shifts and divisions, products split where they could pass 64 bits. What node.py computes
 * in floating point once per image (the base-rate multiplier, the motion threshold) is
 * computed here in double precision with the same operations in the same order. */
#include "fcpid_node.h"

#include "fcpid_board.h"

#define FAULT_LOG FCPID_NODE_FAULT_LOG_SIZE

/* ---- integer helpers ------------------------------------------------------------------- */

static int64_t floor_div(int64_t a, int64_t b) /* b > 0 */
{
    int64_t q = a / b;
    return (a % b != 0 && a < 0) ? q - 1 : q;
}

static int64_t floor_mod(int64_t a, int64_t b) /* b > 0 */
{
    return a - floor_div(a, b) * b;
}

/* floor((a·k + 2^(shift-1)) / 2^shift), exactly: k (>= 0) split at bit shift so that no
 * product passes 64 bits for |a| < 2^32 and k < 2^(shift+31). */
static int64_t mul_round_shift(int64_t a, int64_t k, unsigned shift)
{
    int64_t high = k >> shift;
    int64_t low = k & ((INT64_C(1) << shift) - 1);
    return a * high + ((a * low + (INT64_C(1) << (shift - 1u))) >> shift);
}

static int32_t sat32(int64_t x)
{
    return x > INT32_MAX ? INT32_MAX : x < INT32_MIN ? INT32_MIN : (int32_t)x;
}

static int16_t sat16(int64_t x)
{
    return x > INT16_MAX ? INT16_MAX : x < INT16_MIN ? INT16_MIN : (int16_t)x;
}

/* ---- doubles, as Python's math does them ----------------------------------------------- */

static double floor_double(double x)
{
    double t = (double)(int64_t)x; /* |x| < 2^63 here */
    return t > x ? t - 1.0 : t;
}

/* round() of a float: half to even. */
static int64_t round_half_even(double x)
{
    double r = floor_double(x);
    double fraction = x - r;
    int64_t n = (int64_t)r;
    if (fraction > 0.5 || (fraction == 0.5 && (n & 1) != 0)) {
        n += 1;
    }
    return n;
}

/* ---- identifiers --------------------------------------------------------------------- */

static uint32_t id_of(const fcpid_node_t *node, uint32_t function)
{
    return function + node->config.node_id;
}

/* ---- the image's scalings (FrameScaling) and what depends on the image --------------- */

/* The scalings of FrameScaling; 0 when the node cannot compute them exactly in 64 bits.
 * mul_round_shift is exact for a multiplier below 2^56 (its high part below 2^32); the angle
 * multiplier, floor(floor(2^55 / fs) * 10^7 / period), is computed as
 * (A / p) * 10^7 + (A % p) * 10^7 / p, which never passes 64 bits when it is below 2^56. */
static int32_t set_scalings(fcpid_node_t *node)
{
    const fcpid_header_t *h = &node->image.header;
    uint64_t fs_urad = h->speed_fs_urad_s, period = h->period_ns;
    uint64_t a = (UINT64_C(1) << 55) / fs_urad;
    if (fs_urad < 500u || a / period > (UINT64_C(1) << 56) / UINT64_C(10000000)) {
        return 0; /* the motion threshold passes Q31, or the angle multiplier 2^56 */
    }
    node->speed_fs_1e8 = (int64_t)fs_urad * 100;
    node->torque_fs_unm = (int64_t)h->torque_fs_unm;
    node->k_speed_q24 = (int64_t)((UINT64_C(1) << 55) / (uint64_t)node->speed_fs_1e8);
    node->k_torque_q24 = (int64_t)((UINT64_C(1) << 39) / (uint64_t)node->torque_fs_unm);
    node->k_angle_q24 = (int64_t)(a / period * UINT64_C(10000000)
                                  + a % period * UINT64_C(10000000) / period);
    node->period_ns = (int64_t)period;
    return node->k_angle_q24 < (INT64_C(1) << 56);
}

static int32_t speed_to_q31(const fcpid_node_t *n, int32_t v)
{
    return sat32(mul_round_shift(v, n->k_speed_q24, 24));
}

static int16_t torque_to_q15(const fcpid_node_t *n, int32_t v)
{
    return sat16(mul_round_shift(v, n->k_torque_q24, 24));
}

static int32_t q31_to_speed(const fcpid_node_t *n, int32_t q)
{
    return sat32(mul_round_shift(q, n->speed_fs_1e8, 31));
}

static int64_t q15_to_unm(const fcpid_node_t *n, int32_t q)
{
    return (q * n->torque_fs_unm + (1 << 14)) >> 15;
}

static int16_t q31_to_term(const fcpid_node_t *n, int64_t q)
{
    return sat16(floor_div(mul_round_shift(q, n->torque_fs_unm, 31) + 50, 100));
}

static int16_t q15_to_term(const fcpid_node_t *n, int32_t q)
{
    return sat16(floor_div(q15_to_unm(n, q) + 50, 100));
}

/* BaseRateEstimator.for_image: the count-to-speed multiplier (floating point once, rounded
 * half to even as Python's round), its deadband, the low-pass unless BASE_DIRECT. */
static void set_base_rate(fcpid_node_t *node)
{
    const fcpid_header_t *h = &node->image.header;
    double per_count = 6.283185307179586 / (double)node->config.encoder_counts_per_rev
                       / ((double)h->period_ns * 1e-9);
    int64_t k = round_half_even(per_count / ((double)h->speed_fs_urad_s * 1e-6)
                                * 36028797018963968.0); /* 2^55 */
    node->base_rate.k_q24 = k;
    node->base_rate.deadband_q31 = round_half_even(FCPID_DEADBAND_COUNTS_PER_TICK * (double)k
                                                   / 16777216.0);
    node->base_rate.low_pass = (node->image.params.flags & FCPID_FLAG_BASE_DIRECT) == 0u;
    node->base_rate.has_last_count = 0;
    node->base_rate.filtered_q31 = 0;
}

static int32_t motion_threshold_q31(const fcpid_node_t *node)
{
    double v = FCPID_DEFAULT_MOTION_THRESHOLD_RAD_S
               / ((double)node->image.header.speed_fs_urad_s * 1e-6);
    double raw = floor_double(v * 2147483648.0 + 0.5);
    return raw >= 2147483647.0 ? INT32_MAX : (int32_t)raw;
}

static int32_t load_image(fcpid_node_t *node)
{
    const fcpid_header_t *h = &node->image.header;
    double per_count = 6.283185307179586 / (double)node->config.encoder_counts_per_rev
                       / ((double)h->period_ns * 1e-9) / ((double)h->speed_fs_urad_s * 1e-6);
    if (!set_scalings(node) || per_count > 128.0) { /* the base-rate multiplier passes 2^62 */
        return FCPID_NODE_SCALINGS_OUT_OF_RANGE;
    }
    fcpid_init(&node->controller, &node->image);
    set_base_rate(node);
    return FCPID_BOOT_OK;
}

/* ---- heartbeat, state, faults ---------------------------------------------------------- */

static int32_t reference_mode(const fcpid_node_t *node)
{
    const fcpid_sequencer_t *seq = &node->drive.sequencer;
    if (node->drive.state != FCPID_STATE_OPERATION_ENABLED) {
        return FCPID_MODE_DISABLED;
    }
    if (seq->state == (int32_t)FCPID_SEQUENCER_RUNNING) {
        return seq->steps[seq->index].mode;
    }
    return node->manual_mode;
}

static void heartbeat(fcpid_node_t *node, int64_t delay_ns)
{
    uint8_t frame[FCPID_FRAME_HEARTBEAT_LENGTH] = {0};
    uint32_t ticks = node->config.heartbeat_ticks;
    int64_t interval = (int64_t)ticks * node->period_ns;
    int64_t offset = (int64_t)((FCPID_TELEMETRY_DIVIDER_DEFAULT * (node->config.node_id - 1u)
                                + FCPID_TELEMETRY_DIVIDER_DEFAULT - 1u) % ticks)
                     * node->period_ns;
    uint32_t divider = node->services.session == FCPID_SESSION_PROGRAMMING
                           ? 0u : node->drive.telemetry_divider;
    frame[FCPID_FRAME_HEARTBEAT_OFF_STATE] = node->drive.state;
    frame[FCPID_FRAME_HEARTBEAT_OFF_MODE] = (uint8_t)reference_mode(node);
    frame[FCPID_FRAME_HEARTBEAT_OFF_SEQUENCER] = (uint8_t)node->drive.sequencer.state;
    frame[FCPID_FRAME_HEARTBEAT_OFF_ERROR_REGISTER] = node->drive.state == FCPID_STATE_FAULT;
    fcpid_wr_u16(frame + FCPID_FRAME_HEARTBEAT_OFF_TELEMETRY_DIVIDER, divider);
    frame[FCPID_FRAME_HEARTBEAT_OFF_TELEMETRY_FRAMES] = node->drive.telemetry_mask;
    node->transmit(node->context, id_of(node, FCPID_FUNCTION_HEARTBEAT), frame, sizeof frame,
                   delay_ns);
    node->heartbeat_due_ns = node->now_ns - floor_mod(node->now_ns - offset, interval)
                             + interval;
}

static void set_state(fcpid_node_t *node, uint8_t state)
{
    if (state != FCPID_STATE_OPERATION_ENABLED) {
        fcpid_sequencer_abort(&node->drive.sequencer);
    }
    if (state != node->drive.state) {
        node->drive.state = state;
        node->heartbeat_due_ns = node->now_ns; /* the next tick sends it after its frames */
    }
}

static void fault(fcpid_node_t *node, uint32_t code)
{
    fcpid_counters_t *c = &node->drive.counters;
    uint8_t emergency[FCPID_FRAME_EMERGENCY_LENGTH] = {0};
    uint8_t actuator[FCPID_FRAME_ACTUATOR_LENGTH] = {0};
    if (node->drive.state == FCPID_STATE_FAULT) {
        return;
    }
    fcpid_sequencer_abort(&node->drive.sequencer);
    node->drive.state = FCPID_STATE_FAULT;
    (void)fcpid_tick(&node->controller, 0, FCPID_MODE_DISABLED, 0, 0, 0);
    if (c->fault_count == FAULT_LOG) { /* keep the newest */
        for (uint32_t i = 1; i < FAULT_LOG; i++) {
            c->fault_codes[i - 1u] = c->fault_codes[i];
            c->fault_ticks[i - 1u] = c->fault_ticks[i];
        }
        c->fault_count--;
    }
    c->fault_codes[c->fault_count] = code;
    c->fault_ticks[c->fault_count] = c->ticks;
    c->fault_count++;
    fcpid_wr_u16(emergency + FCPID_FRAME_EMERGENCY_OFF_ERROR_CODE, code);
    emergency[FCPID_FRAME_EMERGENCY_OFF_ERROR_REGISTER] = 1u;
    fcpid_wr_u32(emergency + FCPID_FRAME_EMERGENCY_OFF_TICK, c->ticks);
    node->transmit(node->context, id_of(node, FCPID_FUNCTION_EMERGENCY), emergency,
                   sizeof emergency, 0);
    actuator[FCPID_FRAME_ACTUATOR_OFF_SYNC_TICK] = (uint8_t)node->drive.sync_tick;
    node->transmit(node->context, id_of(node, FCPID_FUNCTION_ACTUATOR), actuator,
                   sizeof actuator, 0);
    node->heartbeat_due_ns = 0;
}

/* ---- what the services call ----------------------------------------------------------- */

static void announce(void *context) { heartbeat((fcpid_node_t *)context, 0); }

static void telemetry_changed(void *context)
{
    fcpid_node_t *node = (fcpid_node_t *)context;
    uint32_t divider = node->drive.telemetry_divider;
    node->telemetry_phase = divider != 0u ? (node->config.node_id - 1u) % divider : 0u;
    heartbeat(node, 0);
}

/* A written parameter's image runs from the next tick, the integrated angle kept. */
static void image_changed(void *context)
{
    fcpid_node_t *node = (fcpid_node_t *)context;
    int64_t theta = node->controller.theta;
    (void)load_image(node); /* a parameter write leaves the header, so its scalings hold */
    node->controller.theta = theta;
}

static int32_t random_seed(void *context, uint8_t *out, uint32_t length)
{
    (void)context;
    return fcpid_board_random(out, length);
}

static void service_response(void *context, const uint8_t *data, uint32_t length);

/* ---- power on ------------------------------------------------------------------------ */

static void reset(fcpid_node_t *node)
{
    fcpid_uds_drive_t *d = &node->drive;
    d->state = FCPID_STATE_SWITCH_ON_DISABLED;
    fcpid_init(&node->controller, &node->image);
    node->base_rate.has_last_count = 0;
    node->base_rate.filtered_q31 = 0;
    d->sequencer = (fcpid_sequencer_t){0};
    node->manual_mode = FCPID_MODE_DISABLED;
    node->manual_ref = 0;
    node->manual_pos_ref = node->position_origin = 0;
    node->last_controlword = 0;
    node->sync_seen = node->sensor_pending = 0;
    node->last_sync_ns = 0;
    d->sync_tick = 0;
    node->sensor_misses = 0;
    d->telemetry_divider = node->config.telemetry_divider;
    d->telemetry_mask = node->config.telemetry_mask;
    node->telemetry_phase = d->telemetry_divider != 0u
                                ? (node->config.node_id - 1u) % d->telemetry_divider : 0u;
    d->watchdog_ticks = node->config.watchdog_ticks;
    d->motion_threshold_q31 = motion_threshold_q31(node);
    node->heartbeat_due_ns = 0;
    fcpid_uds_reset(&node->services);
}

/* Boot from flash into a decoded image of its own, taken only when the boot succeeds: a
 * failed one leaves the running image as it was. */
static int32_t boot(fcpid_node_t *node)
{
    fcpid_uds_drive_t *d = &node->drive;
    fcpid_image_t booted;
    uint32_t length;
    d->provisioned = (uint8_t)fcpid_provisioning_read(&d->provisioning);
    fcpid_boot(node->config.hardware_id, node->config.axis_id,
               d->provisioned && d->provisioning.allow_lower_security_counter, &booted,
               &node->boot);
    if (node->boot.status != FCPID_BOOT_OK) {
        return node->boot.status;
    }
    node->image = booted;
    d->image_bytes = fcpid_slot_bytes(node->boot.slot, &length);
    d->trial = node->boot.trial;
    d->boot_slot = node->boot.slot;
    d->running_security_counter = node->image.header.security_counter;
    node->boot_tick = d->counters.ticks;
    return load_image(node);
}

/* A drive without flash: the given image, from a copy in RAM. */
static int32_t run_without_flash(fcpid_node_t *node, const uint8_t *bytes, uint32_t length,
                                 const fcpid_provisioning_t *provisioning)
{
    fcpid_uds_drive_t *d = &node->drive;
    if (length > FCPID_SLOT_SIZE) {
        return FCPID_BOOT_NO_IMAGE;
    }
    for (uint32_t i = 0; i < length; i++) {
        node->image_ram[i] = bytes[i];
    }
    if (fcpid_image_parse(node->image_ram, length, &node->image) != FCPID_IMAGE_OK) {
        return FCPID_BOOT_NO_IMAGE;
    }
    d->has_flash = 0;
    d->provisioned = provisioning != 0;
    if (provisioning != 0) {
        d->provisioning = *provisioning;
    }
    d->image_bytes = node->image_ram;
    d->running_security_counter = node->image.header.security_counter;
    return load_image(node);
}

int32_t fcpid_node_init(fcpid_node_t *node, const fcpid_node_config_t *config,
                        fcpid_node_transmit_t transmit, void *context,
                        const uint8_t *image_bytes, uint32_t image_length,
                        const fcpid_provisioning_t *provisioning)
{
    fcpid_uds_drive_t *d = &node->drive;
    int32_t status;
    node->config = *config;
    node->transmit = transmit;
    node->context = context;
    *d = (fcpid_uds_drive_t){0};
    d->has_flash = 1;
    d->hardware_id = config->hardware_id;
    d->axis_id = config->axis_id;
    d->serial_number = config->serial_number;
    d->firmware_version = config->firmware_version;
    d->node_id = config->node_id;
    d->encoder_counts_per_rev = config->encoder_counts_per_rev;
    d->image = &node->image;
    d->image_ram = node->image_ram;
    d->isotp = &node->isotp;
    d->theta = &node->controller.theta;
    d->random_bytes = random_seed;
    d->announce = announce;
    d->image_changed = image_changed;
    d->telemetry_changed = telemetry_changed;
    d->context = node;
    fcpid_isotp_init(&node->isotp, service_response, node, FCPID_ISOTP_MAX_PAYLOAD);
    fcpid_uds_init(&node->services, d);
    node->now_ns = 0;
    status = image_bytes != 0 ? run_without_flash(node, image_bytes, image_length, provisioning)
                              : boot(node);
    if (status == FCPID_BOOT_OK) {
        reset(node);
    }
    return status;
}

/* ---- frames in ------------------------------------------------------------------------ */

static void on_sync(fcpid_node_t *node, uint32_t tick, int64_t now_ns)
{
    fcpid_counters_t *c = &node->drive.counters;
    if (node->sensor_pending) {
        c->missed_sensor++;
        node->sensor_misses++;
        if (node->sensor_misses >= node->drive.watchdog_ticks) {
            fault(node, FCPID_FAULT_SENSOR_TIMEOUT);
        }
    }
    if (node->sync_seen && now_ns - node->last_sync_ns > (3 * node->period_ns) / 2) {
        c->missed_sync += (uint32_t)((now_ns - node->last_sync_ns) / node->period_ns - 1);
    }
    node->sync_seen = 1;
    node->last_sync_ns = now_ns;
    node->drive.sync_tick = tick;
    node->sensor_pending = 1;
}

static void controlword(fcpid_node_t *node, uint32_t cw)
{
    uint32_t previous = node->last_controlword, command = cw & 0x000Fu;
    uint8_t s = node->drive.state;
    node->last_controlword = cw;
    if (node->services.session == FCPID_SESSION_PROGRAMMING
        && (command == FCPID_CONTROLWORD_SWITCH_ON
            || command == FCPID_CONTROLWORD_ENABLE_OPERATION)) {
        return; /* no power stage while the drive is being programmed */
    }
    if (s == FCPID_STATE_FAULT) {
        if ((cw & FCPID_CONTROLWORD_FAULT_RESET) && !(previous & FCPID_CONTROLWORD_FAULT_RESET)) {
            node->drive.state = FCPID_STATE_SWITCH_ON_DISABLED;
        }
        return;
    }
    if ((command & 0x0002u) == 0u) {
        set_state(node, FCPID_STATE_SWITCH_ON_DISABLED);
    } else if (command == FCPID_CONTROLWORD_SHUTDOWN) {
        if (s == FCPID_STATE_SWITCH_ON_DISABLED || s == FCPID_STATE_SWITCHED_ON
            || s == FCPID_STATE_OPERATION_ENABLED) {
            set_state(node, FCPID_STATE_READY_TO_SWITCH_ON);
        }
    } else if (command == FCPID_CONTROLWORD_SWITCH_ON) {
        if (s == FCPID_STATE_READY_TO_SWITCH_ON || s == FCPID_STATE_OPERATION_ENABLED) {
            set_state(node, FCPID_STATE_SWITCHED_ON);
        }
    } else if (command == FCPID_CONTROLWORD_ENABLE_OPERATION) {
        if (s == FCPID_STATE_SWITCHED_ON) {
            set_state(node, FCPID_STATE_OPERATION_ENABLED);
        }
    }
}

static void on_setpoint(fcpid_node_t *node, const uint8_t *data)
{
    uint32_t mode = data[FCPID_FRAME_SETPOINT_OFF_MODE];
    int32_t value = fcpid_rd_i32(data + FCPID_FRAME_SETPOINT_OFF_VALUE);
    controlword(node, fcpid_rd_u16(data + FCPID_FRAME_SETPOINT_OFF_CONTROLWORD));
    if (node->drive.sequencer.state == (int32_t)FCPID_SEQUENCER_RUNNING) {
        return;
    }
    if (mode == FCPID_MODE_SPEED) {
        node->manual_ref = speed_to_q31(node, value);
        node->manual_pos_ref = 0;
    } else if (mode == FCPID_MODE_TORQUE) {
        node->manual_ref = torque_to_q15(node, value);
        node->manual_pos_ref = 0;
    } else if (mode == FCPID_MODE_POSITION) {
        if (node->manual_mode != FCPID_MODE_POSITION) {
            node->position_origin = node->controller.theta;
        }
        node->manual_ref = 0;
        node->manual_pos_ref = node->position_origin + mul_round_shift(value, node->k_angle_q24,
                                                                       24);
    } else if (mode == FCPID_MODE_DISABLED) {
        node->manual_ref = 0;
        node->manual_pos_ref = 0;
    } else {
        node->drive.counters.rejected_length++; /* unknown mode: the frame is malformed */
        return;
    }
    node->manual_mode = (int32_t)mode;
}

static void send_telemetry(fcpid_node_t *node, uint32_t tick, int32_t gyro_q31, int16_t cmd,
                           int32_t mode, uint32_t encoder, int64_t slot)
{
    const fcpid_controller_t *ctl = &node->controller;
    uint32_t mask = node->drive.telemetry_mask, t16 = tick & 0xFFFFu;
    uint8_t f[8];
    if (mask & 0x01u) {
        fcpid_wr_u16(f, t16);
        fcpid_wr_u32(f + 2, (uint32_t)q31_to_speed(node, ctl->r_q31));
        fcpid_wr_u16(f + 6, (uint16_t)q31_to_term(node, (int64_t)ctl->ff_q15 * 65536 + ctl->obs_q31));
        node->transmit(node->context, id_of(node, FCPID_FUNCTION_TELEMETRY_A), f,
                       FCPID_FRAME_TELEMETRY_A_LENGTH, slot);
    }
    if (mask & 0x02u) {
        fcpid_wr_u16(f, t16);
        fcpid_wr_u32(f + 2, (uint32_t)q31_to_speed(node, gyro_q31));
        fcpid_wr_u16(f + 6, (uint16_t)q15_to_term(node, cmd));
        node->transmit(node->context, id_of(node, FCPID_FUNCTION_TELEMETRY_B), f,
                       FCPID_FRAME_TELEMETRY_B_LENGTH, slot);
    }
    if (mask & 0x04u) {
        fcpid_wr_u16(f, t16);
        fcpid_wr_u16(f + 2, (uint16_t)q31_to_term(node, ctl->u_p_q31));
        fcpid_wr_u16(f + 4, (uint16_t)q31_to_term(node, ctl->u_i_q31));
        fcpid_wr_u16(f + 6, (uint16_t)q31_to_term(node, ctl->u_d_q31));
        node->transmit(node->context, id_of(node, FCPID_FUNCTION_TELEMETRY_C), f,
                       FCPID_FRAME_TELEMETRY_C_LENGTH, slot);
    }
    if (mask & 0x08u) {
        int64_t pid = ctl->u_pid_q31 < 0 ? -(int64_t)ctl->u_pid_q31 : ctl->u_pid_q31;
        uint32_t flags = (uint32_t)ctl->static_active
                         | (uint32_t)(pid >= node->image.params.torque_limit_q31) << 1
                         | (uint32_t)(node->drive.sequencer.state
                                      == (int32_t)FCPID_SEQUENCER_RUNNING) << 2
                         | (uint32_t)mode << 4;
        fcpid_wr_u16(f, t16);
        fcpid_wr_u16(f + 2, (uint16_t)q31_to_term(node, ctl->u_g_q31));
        f[4] = node->drive.state;
        f[5] = (uint8_t)flags;
        fcpid_wr_u16(f + 6, encoder);
        node->transmit(node->context, id_of(node, FCPID_FUNCTION_TELEMETRY_D), f,
                       FCPID_FRAME_TELEMETRY_D_LENGTH, slot);
    }
}

/* One control period on the sensor frame of this SYNC. */
static void control_tick(fcpid_node_t *node, int32_t gyro_q31, uint32_t encoder,
                         uint32_t status, int64_t now_ns)
{
    fcpid_uds_drive_t *d = &node->drive;
    fcpid_sequencer_t *seq = &d->sequencer;
    int32_t seq_state = seq->state, mode, ref, base_rate;
    int64_t pos_ref, slot = node->config.compute_slot_ns;
    uint32_t tick = d->counters.ticks, divider = d->telemetry_divider;
    uint8_t actuator[FCPID_FRAME_ACTUATOR_LENGTH] = {0}, enabled;
    int16_t cmd;
    if (seq_state == (int32_t)FCPID_SEQUENCER_ARMED
        && (int32_t)(d->sync_tick & 0xFFFFu) == seq->armed_sync_tick) {
        /* from a cleared loop state (the angle and tick counter carry on) */
        fcpid_reset(&node->controller);
        node->base_rate.has_last_count = 0;
        node->base_rate.filtered_q31 = 0;
        fcpid_sequencer_start(seq, seq->steps, seq->step_count, node->controller.theta,
                              d->counters.ticks);
        node->heartbeat_due_ns = 0;
    }
    if (status & FCPID_STATUS_ENCODER_VALID) {
        base_rate = fcpid_base_rate_update(&node->base_rate, gyro_q31, (int32_t)encoder);
    } else {
        node->base_rate.has_last_count = 0;
        node->base_rate.filtered_q31 = 0;
        base_rate = 0;
    }
    if (d->state != FCPID_STATE_OPERATION_ENABLED) {
        mode = FCPID_MODE_DISABLED;
        ref = 0;
        pos_ref = 0;
    } else if (seq->state == (int32_t)FCPID_SEQUENCER_RUNNING) {
        fcpid_sequencer_next(seq, gyro_q31, d->motion_threshold_q31, &mode, &ref);
        pos_ref = seq->pos_ref;
    } else {
        mode = node->manual_mode;
        ref = node->manual_ref;
        pos_ref = node->manual_pos_ref;
    }
    cmd = fcpid_tick(&node->controller, gyro_q31, mode, ref, pos_ref, base_rate);
    enabled = d->state == FCPID_STATE_OPERATION_ENABLED;
    d->counters.ticks = tick + 1u;
    fcpid_wr_u32(actuator + FCPID_FRAME_ACTUATOR_OFF_TORQUE,
          enabled ? (uint32_t)(int32_t)q15_to_unm(node, cmd) : 0u);
    actuator[FCPID_FRAME_ACTUATOR_OFF_SYNC_TICK] = (uint8_t)d->sync_tick;
    actuator[FCPID_FRAME_ACTUATOR_OFF_ENABLED] = enabled;
    node->transmit(node->context, id_of(node, FCPID_FUNCTION_ACTUATOR), actuator,
                   sizeof actuator, slot);
    /* every divider-th SYNC at this node's phase; none in the programming session */
    if (divider != 0u
        && floor_mod((int64_t)d->sync_tick - node->telemetry_phase, divider) == 0
        && node->services.session != FCPID_SESSION_PROGRAMMING) {
        send_telemetry(node, tick, gyro_q31, cmd, mode, encoder, slot);
    }
    if (seq->state != seq_state) {
        node->heartbeat_due_ns = 0; /* a sequencer state change is reported at once */
    }
    if (now_ns >= node->heartbeat_due_ns) {
        heartbeat(node, slot);
    }
}

static void on_sensor(fcpid_node_t *node, const uint8_t *data, int64_t now_ns)
{
    uint32_t sync_tick = data[FCPID_FRAME_SENSOR_OFF_SYNC_TICK];
    if (!node->sensor_pending || sync_tick != (node->drive.sync_tick & 0xFFu)) {
        node->drive.counters.rejected_id++; /* stale or unsolicited sensor frame */
        return;
    }
    node->sensor_pending = 0;
    node->sensor_misses = 0;
    control_tick(node, speed_to_q31(node, fcpid_rd_i32(data + FCPID_FRAME_SENSOR_OFF_GYRO_RATE)),
                 fcpid_rd_u16(data + FCPID_FRAME_SENSOR_OFF_ENCODER),
                 data[FCPID_FRAME_SENSOR_OFF_STATUS], now_ns);
}

static void service_response(void *context, const uint8_t *data, uint32_t length)
{
    fcpid_node_t *node = (fcpid_node_t *)context;
    node->transmit(node->context, id_of(node, FCPID_FUNCTION_SERVICE_RESPONSE), data, length, 0);
}

/* ECUReset: boot again (a drive without flash keeps its image) into switch-on disabled. A
 * flash that no longer boots leaves the old image in FAULT, locked in the default session:
 * no torque, nothing unlocked (the Python node raises out of its frame handler there). */
static void reboot(fcpid_node_t *node)
{
    if (node->drive.has_flash && boot(node) != FCPID_BOOT_OK) {
        fault(node, FCPID_FAULT_IMAGE_INVALID);
        fcpid_uds_reset(&node->services);
        return;
    }
    reset(node);
}

static void on_service_frame(fcpid_node_t *node, const uint8_t *data, uint32_t length,
                             int64_t now_ns)
{
    uint8_t response[FCPID_ISOTP_MAX_PAYLOAD];
    uint32_t request = fcpid_isotp_on_frame(&node->isotp, data, length, now_ns);
    if (request != 0u) {
        uint32_t size = fcpid_uds_handle(&node->services, fcpid_isotp_message(&node->isotp),
                                         request, now_ns, response);
        if (size != 0u) {
            fcpid_isotp_send(&node->isotp, response, size, now_ns);
        }
        if (node->services.pending_reset) {
            reboot(node);
        }
    }
}

static int32_t own_outbound(const fcpid_node_t *node, uint32_t id)
{
    static const uint32_t functions[] = {
        FCPID_FUNCTION_ACTUATOR, FCPID_FUNCTION_TELEMETRY_A, FCPID_FUNCTION_TELEMETRY_B,
        FCPID_FUNCTION_TELEMETRY_C, FCPID_FUNCTION_TELEMETRY_D, FCPID_FUNCTION_HEARTBEAT,
        FCPID_FUNCTION_EMERGENCY, FCPID_FUNCTION_SERVICE_RESPONSE};
    for (uint32_t i = 0; i < sizeof functions / sizeof functions[0]; i++) {
        if (id == id_of(node, functions[i])) {
            return 1;
        }
    }
    return 0;
}

void fcpid_node_on_frame(fcpid_node_t *node, uint32_t identifier, const uint8_t *data,
                         uint32_t length, int64_t now_ns)
{
    fcpid_counters_t *c = &node->drive.counters;
    node->now_ns = now_ns;
    c->received++;
    if (identifier == FCPID_SYNC_ID) {
        if (length != FCPID_FRAME_SYNC_LENGTH) {
            c->rejected_length++;
            return;
        }
        on_sync(node, fcpid_rd_u16(data), now_ns);
    } else if (identifier == id_of(node, FCPID_FUNCTION_SENSOR)) {
        if (length != FCPID_FRAME_SENSOR_LENGTH) {
            c->rejected_length++;
            return;
        }
        on_sensor(node, data, now_ns);
    } else if (identifier == id_of(node, FCPID_FUNCTION_SETPOINT)) {
        if (length != FCPID_FRAME_SETPOINT_LENGTH) {
            c->rejected_length++;
            return;
        }
        on_setpoint(node, data);
    } else if (identifier == id_of(node, FCPID_FUNCTION_SERVICE_REQUEST)) {
        on_service_frame(node, data, length, now_ns);
    } else if (own_outbound(node, identifier)) {
        c->rejected_id++; /* another node claims our identifiers */
    }
}

void fcpid_node_poll(fcpid_node_t *node, int64_t now_ns)
{
    fcpid_uds_drive_t *d = &node->drive;
    int32_t ticking;
    node->now_ns = now_ns;
    if (node->sync_seen && d->state != FCPID_STATE_FAULT
        && now_ns - node->last_sync_ns > (int64_t)d->watchdog_ticks * node->period_ns) {
        fault(node, FCPID_FAULT_SYNC_TIMEOUT);
    }
    fcpid_isotp_poll(&node->isotp, now_ns);
    fcpid_uds_poll(&node->services, now_ns);
    if (d->trial && d->state != FCPID_STATE_FAULT
        && d->counters.ticks - node->boot_tick >= node->config.confirm_ticks) {
        (void)fcpid_boot_confirm(node->image.header.security_counter,
                                 d->provisioned && d->provisioning.allow_lower_security_counter);
        d->trial = 0;
    }
    ticking = node->sync_seen && now_ns - node->last_sync_ns <= node->period_ns;
    if (now_ns >= node->heartbeat_due_ns + (ticking ? node->period_ns : 0)) {
        heartbeat(node, 0);
    }
}
