/*
 * The emulated axis's constants and state, and the plant's entry points
 * (firmware/sim/fcpid_plant.c). firmware/plant.py gives these declarations to cffi as they
 * are, so the struct is declared once.
 */
#ifndef FCPID_PLANT_H
#define FCPID_PLANT_H

#include <stdint.h>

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

/* AxisPlant.advance's loop: n sub-steps of h seconds with the torque command held; motor_a
 * and gyro_a the motor's and the gyro's one-pole factors for h. */
void fcpid_plant_advance(fcpid_plant_t *p, int32_t n, double h, double motor_a, double gyro_a);
/* BaseMotion.angle (rad) at t (s) */
double fcpid_plant_base_angle(const fcpid_plant_t *p, double t);

#endif
