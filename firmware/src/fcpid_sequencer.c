/* fcpid_sequencer.c: the sequencer and the base-rate estimate (fcpid_sequencer.h), step for
 * step firmware_sim/drive/sequencer.py and firmware_sim/sensing.py. No 128-bit arithmetic,
 * so it builds for a Cortex-M4: each product is split where it could pass 64 bits. */
#include "fcpid_sequencer.h"

#include "fcpid_format.h"
#include "fcpid_uds_protocol.h"

int32_t fcpid_ramp_value(int32_t start, int32_t end, int32_t k, int32_t duration)
{
    int64_t delta = (int64_t)end - start;
    uint64_t magnitude = (uint64_t)(delta < 0 ? -delta : delta); /* below 2^32 */
    /* below 2^32 · 2^31: fits; k >= 0 and duration > 0 */
    int64_t q = (int64_t)(magnitude * (uint64_t)k / (uint64_t)duration);
    return (int32_t)(start + (delta >= 0 ? q : -q));
}

void fcpid_sequencer_start(fcpid_sequencer_t *s, const fcpid_step_t *steps, int32_t count,
                           int64_t theta, uint32_t tick)
{
    s->steps = steps;
    s->step_count = count;
    s->index = s->k = 0;
    s->ticks_run = 0;
    s->first_tick = tick;
    s->pos_ref = theta;
    s->state = (int32_t)FCPID_SEQUENCER_RUNNING;
}

void fcpid_sequencer_arm(fcpid_sequencer_t *s, const fcpid_step_t *steps, int32_t count,
                         uint32_t sync_tick)
{
    s->steps = steps;
    s->step_count = count;
    s->index = 0; /* k, pos_ref and first_tick: set when it starts */
    s->ticks_run = 0;
    s->armed_sync_tick = (int32_t)(sync_tick & 0xFFFFu);
    s->state = (int32_t)FCPID_SEQUENCER_ARMED;
}

void fcpid_sequencer_abort(fcpid_sequencer_t *s)
{
    if (s->state == (int32_t)FCPID_SEQUENCER_RUNNING || s->state == (int32_t)FCPID_SEQUENCER_ARMED) {
        s->state = (int32_t)FCPID_SEQUENCER_ABORTED;
    }
}

static void next_step(fcpid_sequencer_t *s)
{
    s->k = 0;
    s->index += 1;
    if (s->index >= s->step_count) {
        s->state = (int32_t)FCPID_SEQUENCER_DONE;
        s->index = s->step_count - 1;
    }
}

void fcpid_sequencer_next(fcpid_sequencer_t *s, int32_t speed_q31, int32_t motion_threshold_q31,
                          int32_t *mode, int32_t *ref)
{
    const fcpid_step_t *step = &s->steps[s->index];
    int64_t speed = speed_q31 < 0 ? -(int64_t)speed_q31 : speed_q31;
    if (step->stop_on_motion && speed > motion_threshold_q31 && s->k) {
        next_step(s);
        if (s->state == (int32_t)FCPID_SEQUENCER_DONE) {
            *mode = FCPID_MODE_DISABLED;
            *ref = 0;
            return;
        }
        step = &s->steps[s->index];
    }
    *ref = fcpid_ramp_value(step->start, step->end, s->k, step->duration_ticks);
    if (step->mode == FCPID_MODE_POSITION) { /* wraps, never overflows (50 days of ramp) */
        s->pos_ref = (int64_t)((uint64_t)s->pos_ref + (uint64_t)(int64_t)*ref);
    }
    s->k += 1;
    s->ticks_run += 1u;
    *mode = step->mode;
    if (s->k >= step->duration_ticks) {
        next_step(s);
    }
}

static int32_t sat32(int64_t x)
{
    return x > INT32_MAX ? INT32_MAX : x < INT32_MIN ? INT32_MIN : (int32_t)x;
}

/* round(delta · k / 2^24), half up (floor of + 2^23), exactly: k split into its high and low
 * 32 bits, so that no product passes 64 bits (|delta| < 2^15). */
static int64_t counts_to_q31(int32_t delta, int64_t k_q24)
{
    int64_t high = k_q24 >> 32;                       /* floor: k = high·2^32 + low */
    int64_t low = (int64_t)((uint64_t)k_q24 & 0xFFFFFFFFu);
    return delta * high * 256 + ((delta * low + (INT64_C(1) << 23)) >> 24);
}

int32_t fcpid_base_rate_update(fcpid_base_rate_t *e, int32_t gyro_q31, int32_t encoder_low16)
{
    int32_t last = e->last_count, had = e->has_last_count, delta;
    int64_t raw, y;
    e->last_count = encoder_low16;
    e->has_last_count = 1;
    if (!had) {
        return 0;
    }
    delta = (int32_t)(((((int64_t)encoder_low16 - last + 32768) % 65536 + 65536) % 65536)
                      - 32768);
    raw = sat32((int64_t)gyro_q31 - counts_to_q31(delta, e->k_q24));
    if (e->low_pass) {
        y = e->filtered_q31;
        y += (raw - y + 2) >> 2;
    } else {
        y = raw;
    }
    e->filtered_q31 = (int32_t)y;
    return (-e->deadband_q31 <= y && y <= e->deadband_q31) ? 0 : (int32_t)y;
}
