/*
 * The emulated axis's constants and state, and the plant's entry points
 * (firmware/sim/fcpid_plant.c). firmware/plant.py gives these declarations to cffi as they
 * are (after fcpid_sequencer.h's, the drive's sequencer and base-rate estimate, which the
 * period runs), so the struct is declared once.
 */
#ifndef FCPID_PLANT_H
#define FCPID_PLANT_H

#include <stdint.h>

#include "fcpid_sequencer.h"

/* base_kind: the base motion (firmware_sim/platform/plant.py's BaseMotion.kind) */
#define FCPID_BASE_NONE 0
#define FCPID_BASE_SINE 1
#define FCPID_BASE_FILE 2

/* One direction's friction: f_k, f_max - f_k (N·m), omega_s (rad/s), m_v (N·m·s/rad), the
 * memory's slip distance (rad; <= 0: none this way). */
typedef struct {
    double f_k, d_f, w_s, m_v, slip;
} fcpid_plant_friction_t;

/* The constants (set once from the platform file) and the state of one axis. */
typedef struct {
    int32_t rigid, memory, base_kind, base_count;
    double j_m, j_l, k_s, c_s;
    double sigma0, sigma1, elastic_fraction;
    fcpid_plant_friction_t cw, ccw;
    double age_cap_s, ripple, ripple_n;
    double base_amplitude, base_omega;
    const double *base_times, *base_angles;
    /* state */
    double t, z, age_s, theta_m, w_m, theta_l, w_l, torque_nm, torque_cmd_nm, gyro_state;
    double friction_nm, friction_impulse_nms;
} fcpid_plant_t;

/* CPython's random.Random: the MT19937 state as getstate() gives it, and gauss()'s cache */
typedef struct {
    uint32_t mt[624];
    int32_t index, has_gauss_next;
    double gauss_next;
} fcpid_rng_t;

/* Everything one control period of the co-simulation needs besides the plant and the tick
 * (firmware_sim/cosim.py's run on a sequence): the sequencer, the gyro's per-period path,
 * the oracle's period mark, the motor command's quantum and limit, the encoder, the
 * base-rate estimator, the scalings and the period's two advances. */
typedef struct {
    fcpid_sequencer_t sequencer;
    int32_t motion_threshold_q31;
    double gyro_bias, gyro_noise, gyro_lsb;
    double *fifo;
    int32_t fifo_length, fifo_head;
    fcpid_rng_t rng;
    int32_t oracle;
    double mark_t, mark_impulse, period_friction_nm;
    double torque_lsb, peak_torque_nm;
    int64_t counts_per_rev;
    fcpid_base_rate_t base_rate;
    double gyro_to_q31, q15_to_nm, q31_to_nm, q31_to_rad_s, delay_s;
    int32_t delay_n, rest_n;
    double delay_h, delay_motor_a, delay_gyro_a, rest_h, rest_motor_a, rest_gyro_a;
    int32_t gyro_q31, failed;
} fcpid_cosim_t;

/* fcpid_tick's signature (the tick's library gives the address) */
typedef int16_t (*fcpid_tick_fn)(void *controller, int32_t gyro_q31, int32_t mode, int32_t ref,
                                 int64_t pos_ref, int32_t base_rate_q31);

#define FCPID_COSIM_COLUMNS 18
/* fcpid_cosim_t.failed: why a period stopped where the Python loop raises */
#define FCPID_COSIM_NAN 1
#define FCPID_COSIM_INFINITY 2
#define FCPID_COSIM_BEYOND_INT64 3

/* AxisPlant.advance's loop: n sub-steps of h seconds with the torque command held; motor_a
 * and gyro_a the motor's and the gyro's one-pole factors for h. */
void fcpid_plant_advance(fcpid_plant_t *p, int32_t n, double h, double motor_a, double gyro_a);
/* BaseMotion.angle (rad) at t (s) */
double fcpid_plant_base_angle(const fcpid_plant_t *p, double t);
/* BaseMotion.rate (rad/s) at t (s) */
double fcpid_plant_base_rate(const fcpid_plant_t *p, double t);
/* Up to `ticks` control periods of the co-simulation on a sequence, or until it ends: per
 * period the gyro's sample, the period mark, the encoder and base-rate estimate, the
 * sequencer's reference, `tick` on `controller` (an fcpid_controller_t), the actuation delay,
 * the command and the rest of the period; a row of FCPID_COSIM_COLUMNS doubles per period
 * into `rows` (NULL: none). Returns the periods run; s->failed (FCPID_COSIM_*) says why a
 * period stopped: a value CPython's math.floor() or int() refuses, or an encoder count
 * beyond int64_t. Steps must have durations >= 1 (the caller checks). */
int32_t fcpid_cosim_run(fcpid_cosim_t *s, fcpid_plant_t *p, void *controller, fcpid_tick_fn tick,
                        int32_t ticks, double *rows);

#endif
