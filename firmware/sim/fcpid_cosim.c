/*
 * One control period of the co-simulation in C (firmware_sim/cosim.py's run on a sequence):
 * the same steps as the Python loop, in its order, with the same double-precision operations
 * and the same integer semantics (CPython's random.Random for the gyro's noise, Python's
 * floor division and arithmetic shifts), so the trace is the Python engine's bit for bit.
 * Not drive firmware: the emulator's side of the period, for the fast engine.
 */
#include <math.h>
#include <stddef.h>

#include "fcpid.h"
#include "fcpid_plant.h"
#include "fcpid_uds_protocol.h"

static const double TWO_PI = 6.283185307179586; /* 2.0 * math.pi */

/* -- CPython's random.Random (Modules/_randommodule.c) ---------------------------------- */
#define MT_N 624
#define MT_M 397

static uint32_t genrand_uint32(fcpid_rng_t *r) {
    static const uint32_t mag01[2] = {0x0U, 0x9908b0dfU};
    uint32_t y;
    uint32_t *mt = r->mt;
    if (r->index >= MT_N) {
        int kk;
        for (kk = 0; kk < MT_N - MT_M; kk++) {
            y = (mt[kk] & 0x80000000U) | (mt[kk + 1] & 0x7fffffffU);
            mt[kk] = mt[kk + MT_M] ^ (y >> 1) ^ mag01[y & 0x1U];
        }
        for (; kk < MT_N - 1; kk++) {
            y = (mt[kk] & 0x80000000U) | (mt[kk + 1] & 0x7fffffffU);
            mt[kk] = mt[kk + (MT_M - MT_N)] ^ (y >> 1) ^ mag01[y & 0x1U];
        }
        y = (mt[MT_N - 1] & 0x80000000U) | (mt[0] & 0x7fffffffU);
        mt[MT_N - 1] = mt[MT_M - 1] ^ (y >> 1) ^ mag01[y & 0x1U];
        r->index = 0;
    }
    y = mt[r->index++];
    y ^= (y >> 11);
    y ^= (y << 7) & 0x9d2c5680U;
    y ^= (y << 15) & 0xefc60000U;
    y ^= (y >> 18);
    return y;
}

/* random.random(): 53 bits in [0, 1) */
static double rng_random(fcpid_rng_t *r) {
    uint32_t a = genrand_uint32(r) >> 5, b = genrand_uint32(r) >> 6;
    return ((double)a * 67108864.0 + (double)b) * (1.0 / 9007199254740992.0);
}

/* random.gauss(0.0, sigma) */
static double rng_gauss(fcpid_rng_t *r, double sigma) {
    double z;
    if (r->has_gauss_next) {
        z = r->gauss_next;
        r->has_gauss_next = 0;
    } else {
        double x2pi = rng_random(r) * TWO_PI;
        double g2rad = sqrt(-2.0 * log(1.0 - rng_random(r)));
        z = cos(x2pi) * g2rad;
        r->gauss_next = sin(x2pi) * g2rad;
        r->has_gauss_next = 1;
    }
    return 0.0 + z * sigma;
}

/* -- the plant's per-period code (firmware_sim/platform/plant.py) ------------------------ */
/* s->failed as CPython's math.floor() and int() refuse a value: 1 NaN (ValueError), 2 an
 * infinity (OverflowError); 0 for a finite value */
static int32_t not_finite(double x) {
    return x != x ? FCPID_COSIM_NAN : (x == HUGE_VAL || x == -HUGE_VAL) ? FCPID_COSIM_INFINITY : 0;
}

static double sample_gyro(fcpid_cosim_t *s, const fcpid_plant_t *p) {
    double value = p->gyro_state + s->gyro_bias;
    if (s->gyro_noise != 0.0) {
        value += rng_gauss(&s->rng, s->gyro_noise);
    }
    if (s->gyro_lsb != 0.0) {
        double scaled = value / s->gyro_lsb + 0.5;
        s->failed = not_finite(scaled);
        if (s->failed) {
            return 0.0;
        }
        value = floor(scaled) * s->gyro_lsb;
    }
    if (s->fifo_length > 0) {
        double out = s->fifo[s->fifo_head];
        s->fifo[s->fifo_head] = value;
        s->fifo_head = (s->fifo_head + 1) % s->fifo_length;
        value = out;
    }
    return value;
}

static void end_period(fcpid_cosim_t *s, const fcpid_plant_t *p) {
    if (p->t > s->mark_t) {
        s->period_friction_nm = (p->friction_impulse_nms - s->mark_impulse) / (p->t - s->mark_t);
    }
    s->mark_t = p->t;
    s->mark_impulse = p->friction_impulse_nms;
}

static void set_torque_command(fcpid_cosim_t *s, fcpid_plant_t *p, double torque_nm) {
    double limited;
    if (s->oracle) {
        torque_nm += s->period_friction_nm;
    }
    if (s->torque_lsb > 0.0) {
        double scaled = torque_nm / s->torque_lsb + 0.5;
        s->failed = not_finite(scaled);
        if (s->failed) {
            return;
        }
        torque_nm = floor(scaled) * s->torque_lsb;
    }
    limited = -s->peak_torque_nm > torque_nm ? -s->peak_torque_nm : torque_nm;
    p->torque_cmd_nm = s->peak_torque_nm < limited ? s->peak_torque_nm : limited;
}

static int64_t encoder_counts(fcpid_cosim_t *s, const fcpid_plant_t *p) {
    double relative = p->theta_m - fcpid_plant_base_angle(p, p->t);
    double counts = floor(relative / TWO_PI * (double)s->counts_per_rev);
    s->failed = not_finite(counts);
    if (!s->failed && !(counts >= -9223372036854775808.0 && counts < 9223372036854775808.0)) {
        s->failed = FCPID_COSIM_BEYOND_INT64; /* Python's int has no bound; int64_t has */
    }
    return s->failed ? 0 : (int64_t)counts;
}

/* The gyro's Q31 as the Python loop rounds it: half away from zero, then saturated; 0 and
 * s->failed for a value that is not a finite number */
static int32_t gyro_to_q31(fcpid_cosim_t *s, double gyro) {
    double q = gyro * s->gyro_to_q31;
    s->failed = not_finite(q);
    if (s->failed) {
        return 0;
    }
    if (q >= 0) {
        double up = q + 0.5;
        return up >= 2147483648.0 ? INT32_MAX : (int32_t)up;
    }
    {
        double down = 0.5 - q;
        return down >= 2147483648.0 ? INT32_MIN : -(int32_t)down;
    }
}

int32_t fcpid_cosim_run(fcpid_cosim_t *s, fcpid_plant_t *p, void *controller, fcpid_tick_fn tick,
                        int32_t ticks, double *rows) {
    const fcpid_controller_t *c = (const fcpid_controller_t *)controller;
    int32_t n;
    for (n = 0; n < ticks; n++) {
        double gyro = sample_gyro(s, p);
        int32_t q, w_b, mode, ref;
        int64_t counts;
        int16_t cmd;
        if (s->failed) {
            return n;
        }
        end_period(s, p);
        q = gyro_to_q31(s, gyro);
        if (s->failed) {
            return n;
        }
        counts = encoder_counts(s, p);
        if (s->failed) {
            return n;
        }
        w_b = fcpid_base_rate_update(&s->base_rate, q, (int32_t)(counts & 0xFFFF));
        s->gyro_q31 = q;
        if (s->sequencer.state != (int32_t)FCPID_SEQUENCER_RUNNING) {
            return n;
        }
        fcpid_sequencer_next(&s->sequencer, q, s->motion_threshold_q31, &mode, &ref);
        cmd = tick(controller, q, mode, ref, s->sequencer.pos_ref, w_b);
        if (s->delay_n > 0) {
            fcpid_plant_advance(p, s->delay_n, s->delay_h, s->delay_motor_a, s->delay_gyro_a);
        }
        set_torque_command(s, p, cmd * s->q15_to_nm);
        if (s->failed) {
            return n;
        }
        if (rows != NULL) {
            double *row = rows + (int64_t)n * FCPID_COSIM_COLUMNS;
            double t = p->t;
            row[0] = t - s->delay_s;
            row[1] = mode;
            row[2] = ref;
            row[3] = gyro;
            row[4] = p->w_l;
            row[5] = p->w_m - fcpid_plant_base_rate(p, t);
            row[6] = p->theta_l;
            row[7] = p->theta_m - fcpid_plant_base_angle(p, t);
            row[8] = fcpid_plant_base_angle(p, t - s->delay_s);
            row[9] = c->r_q31 * s->q31_to_rad_s;
            row[10] = cmd * s->q15_to_nm;
            row[11] = c->ff_q15 * s->q15_to_nm;
            row[12] = c->u_pid_q31 * s->q31_to_nm;
            row[13] = p->torque_nm;
            row[14] = p->friction_nm;
            row[15] = c->static_active;
            row[16] = (double)counts;
            row[17] = c->obs_q31 * s->q31_to_nm;
        }
        if (s->rest_n > 0) {
            fcpid_plant_advance(p, s->rest_n, s->rest_h, s->rest_motor_a, s->rest_gyro_a);
        }
    }
    return n;
}
