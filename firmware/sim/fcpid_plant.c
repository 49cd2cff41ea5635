/*
 * The emulated axis's integration in C: the hot loop of firmware_sim/platform/plant.py
 * (AxisPlant.advance and its friction element), the same double-precision operations in
 * the same order, so the results are the Python plant's bit for bit. Built without FMA
 * contraction or fast-math, and linked against the C library's libm, whose exp, expm1,
 * sin and cos CPython's math module calls too.
 *
 * Not drive firmware: the platform emulator's physics, for the co-simulation's fast engine.
 * Units are SI (rad, rad/s, N·m, s) throughout; see the Python module for the model.
 */
#include <math.h>

#include "fcpid_plant.h"

/* math.pi: the double nearest pi (M_PI is POSIX, not C99) */
static const double PI = 3.141592653589793;

/* bisect.bisect_right(times, t) - 1 */
static int32_t base_index(const fcpid_plant_t *p, double t) {
    int32_t lo = 0, hi = p->base_count;
    while (lo < hi) {
        int32_t mid = (lo + hi) / 2;
        if (t < p->base_times[mid]) {
            hi = mid;
        } else {
            lo = mid + 1;
        }
    }
    return lo - 1;
}

/* BaseMotion.angle (rad) */
double fcpid_plant_base_angle(const fcpid_plant_t *p, double t) {
    if (p->base_kind == FCPID_BASE_SINE) {
        return p->base_amplitude * sin(p->base_omega * t);
    }
    if (p->base_kind == FCPID_BASE_FILE) {
        int32_t i = base_index(p, t);
        if (i < 0) {
            return p->base_angles[0];
        }
        if (i >= p->base_count - 1) {
            return p->base_angles[p->base_count - 1];
        }
        {
            double t0 = p->base_times[i], t1 = p->base_times[i + 1];
            double a0 = p->base_angles[i], a1 = p->base_angles[i + 1];
            return a0 + (a1 - a0) * (t - t0) / (t1 - t0);
        }
    }
    return 0.0;
}

/* BaseMotion.rate (rad/s), the file's branch */
static double base_file_rate(const fcpid_plant_t *p, double t) {
    int32_t i = base_index(p, t);
    if (i < 0 || i >= p->base_count - 1) {
        return 0.0;
    }
    return (p->base_angles[i + 1] - p->base_angles[i]) / (p->base_times[i + 1] - p->base_times[i]);
}

/* BaseMotion.rate (rad/s) */
double fcpid_plant_base_rate(const fcpid_plant_t *p, double t) {
    if (p->base_kind == FCPID_BASE_SINE) {
        return p->base_amplitude * p->base_omega * cos(p->base_omega * t);
    }
    return p->base_kind == FCPID_BASE_FILE ? base_file_rate(p, t) : 0.0;
}

/* The elasto-plastic bristle over h at relative speed v != 0: the new deflection, and in
 * *damping the share of sigma_1 that acts (plant.py's _bristle_law). */
static double bristle(const fcpid_plant_t *p, double v, double z, double g, double h, double ex,
                      double *damping) {
    const double s0 = p->sigma0, elastic = p->elastic_fraction;
    double z_max = g / s0;
    double alpha;
    if (elastic <= 0.0) {
        alpha = 1.0;
    } else if ((z > 0.0) != (v > 0.0) || z == 0.0) {
        alpha = 0.0;
    } else {
        double z_abs = fabs(z);
        double z_ba = elastic * z_max;
        if (z_abs <= z_ba) {
            alpha = 0.0;
        } else if (z_abs >= z_max) {
            alpha = 1.0;
        } else {
            alpha = 0.5 * sin(PI * (z_abs - 0.5 * (z_max + z_ba)) / (z_max - z_ba)) + 0.5;
        }
    }
    *damping = 1.0 - alpha * (1.0 - ex);
    if (alpha >= 1.0) {
        double z_ss = v > 0.0 ? z_max : -z_max;
        double ah = s0 * fabs(v) * h / g;
        return ah > 40.0 ? z_ss : z_ss + (z - z_ss) * exp(-ah);
    }
    {
        double a = alpha * s0 * fabs(v) / g;
        double ah = a * h;
        double phi = ah < 1e-12 ? 1.0 : -expm1(-ah) / ah;
        double z_new = z + (v - a * z) * h * phi;
        if (v > 0.0 && z_new > z_max) {
            z_new = z_max > z ? z_max : z;
        } else if (v < 0.0 && z_new < -z_max) {
            z_new = -z_max < z ? -z_max : z;
        }
        return z_new;
    }
}

/* One sub-step of the friction element (plant.py's friction_step): updates *z and *age,
 * returns the friction torque (N·m). */
static double friction_step(const fcpid_plant_t *p, double v, double *z, double *age, double h,
                            double theta_m, double t) {
    const fcpid_plant_friction_t *f = v >= 0.0 ? &p->cw : &p->ccw;
    double x = v / f->w_s;
    double ex = exp(-x * x);
    double g;
    double z_new, damping;
    if (p->memory) {
        double speed = v < 0.0 ? -v : v;
        if (f->slip <= 0.0) {
            g = f->f_k + f->d_f * ex;
        } else {
            double decay = speed * h / f->slip;
            double m;
            if (decay < 1e-12) {
                *age += h;
            } else {
                double steady_age = f->slip / speed;
                *age = steady_age + (*age - steady_age) * exp(-decay);
            }
            if (*age > p->age_cap_s) {
                *age = p->age_cap_s;
            }
            m = *age > 0.0 ? f->slip / (*age * f->w_s) : INFINITY;
            g = f->f_k + f->d_f * exp(-m * m);
        }
    } else {
        g = f->f_k + f->d_f * ex;
    }
    if (p->ripple != 0.0) {
        g *= 1.0 + p->ripple * sin(p->ripple_n * (theta_m - fcpid_plant_base_angle(p, t)));
    }
    if (g <= 0.0) {
        *z = 0.0;
        return f->m_v * v;
    }
    if (v != 0.0) {
        z_new = bristle(p, v, *z, g, h, ex, &damping);
    } else {
        z_new = *z;
        damping = ex;
    }
    {
        double z_old = *z;
        *z = z_new;
        return p->sigma0 * z_new + p->sigma1 * damping * (z_new - z_old) / h + f->m_v * v;
    }
}

/* AxisPlant.advance's loop: n sub-steps of h seconds with the torque command held; motor_a
 * and gyro_a the motor's and the gyro's one-pole factors for h. */
void fcpid_plant_advance(fcpid_plant_t *p, int32_t n, double h, double motor_a, double gyro_a) {
    double t = p->t, z = p->z, age = p->age_s;
    double th_m = p->theta_m, w_m = p->w_m, th_l = p->theta_l, w_l = p->w_l;
    double tq = p->torque_nm, gy = p->gyro_state;
    const double tq_cmd = p->torque_cmd_nm;
    const double amp_w = p->base_amplitude * p->base_omega;
    double f_total = 0.0;
    double impulse = p->friction_impulse_nms;
    int32_t k;
    for (k = 0; k < n; k++) {
        double tm = t + 0.5 * h;
        double wb;
        if (p->base_kind == FCPID_BASE_NONE) {
            wb = 0.0;
        } else if (p->base_kind == FCPID_BASE_SINE) {
            wb = amp_w * cos(p->base_omega * tm);
        } else {
            wb = base_file_rate(p, tm);
        }
        f_total = friction_step(p, w_m - wb, &z, &age, h, th_m, tm);
        impulse += f_total * h;
        if (p->rigid) {
            w_m += h * (tq - f_total) / p->j_m;
            th_m += h * w_m;
            w_l = w_m;
            th_l = th_m;
        } else {
            double ts = p->k_s * (th_m - th_l) + p->c_s * (w_m - w_l);
            w_m += h * (tq - f_total - ts) / p->j_m;
            w_l += h * ts / p->j_l;
            th_m += h * w_m;
            th_l += h * w_l;
        }
        tq += (tq_cmd - tq) * motor_a;
        gy += (w_l - gy) * gyro_a;
        t += h;
    }
    p->t = t;
    p->z = z;
    p->age_s = age;
    p->theta_m = th_m;
    p->w_m = w_m;
    p->theta_l = th_l;
    p->w_l = w_l;
    p->torque_nm = tq;
    p->gyro_state = gy;
    p->friction_nm = f_total;
    p->friction_impulse_nms = impulse;
}
