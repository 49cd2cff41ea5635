/* fcpid_tick.c: the controller image's tick, bit-exact with firmware_sim/controller.py.
 *
 * Same structure, same names, same order of operations as the Python; paper equations are
 * cited where they are implemented and the seed errata noted where the code departs from the
 * printed text (docs/architecture.md §10). Formats: speeds Q31, torque terms Q31, command and LUTs
 * Q15, gains Q8.23 (the observer's model and gain too), integrator Q16.47 in int64.
 *
 * Rounding: every right shift rounds half up (add 1 << (n-1), then shift arithmetically),
 * except the LUT positions, which truncate; divisions only see non-negative operands and
 * truncate (unsigned '/'). Products are 64-bit: the product of two int32 values is at most
 * 2**62 in magnitude, so adding a rounding constant never overflows. Where the Python's
 * unbounded integers could exceed int64 (the integrated angle, the position error), the C
 * saturates or rounds without an overflowing intermediate; every other intermediate is
 * bounded as the comment beside it says. Left shifts of values that may be negative are
 * written as multiplications (a negative left shift is undefined in C).
 */
#include "fcpid.h"

#define HALF_GAIN (INT64_C(1) << (FCPID_GAIN_FRAC_BITS - 1))
#define HALF_Q31 (INT64_C(1) << (FCPID_Q31_FRAC_BITS - 1))
#define INTEG_TO_Q31 (FCPID_INTEGRATOR_FRAC_BITS - FCPID_Q31_FRAC_BITS)                   /* 16 */
#define GAIN_TO_INTEG (FCPID_GAIN_FRAC_BITS + FCPID_Q31_FRAC_BITS - FCPID_INTEGRATOR_FRAC_BITS) /* 7 */
#define POS_GAIN_SHIFT (FCPID_Q31_FRAC_BITS - FCPID_POSITION_ERROR_SHIFT)                  /* 23 */
#define Q15_TO_Q31 (INT64_C(1) << (FCPID_Q31_FRAC_BITS - FCPID_Q15_FRAC_BITS))          /* x 65536 */

/* ---- fixed-point primitives (firmware_sim/fixedpoint.py) --------------------------------- */

/* Any int64 -> int32, saturating. */
static inline int32_t sat32(int64_t x)
{
    return x > INT32_MAX ? INT32_MAX : x < INT32_MIN ? INT32_MIN : (int32_t)x;
}

/* Any int64 -> int16, saturating. */
static inline int16_t sat16(int64_t x)
{
    return x > INT16_MAX ? INT16_MAX : x < INT16_MIN ? INT16_MIN : (int16_t)x;
}

/* Clamp x into [lo, hi] (lo <= hi). */
static inline int64_t clamp64(int64_t x, int64_t lo, int64_t hi)
{
    return x > hi ? hi : x < lo ? lo : x;
}

/* |int32| -> int32, saturating (|INT32_MIN| -> INT32_MAX, as CMSIS arm_abs_q31). */
static inline int32_t abs_sat32(int32_t x)
{
    return x == INT32_MIN ? INT32_MAX : x < 0 ? -x : x;
}

/* int64 + int32 -> int64, saturating (sat64 of the exact sum). */
static inline int64_t add_sat64(int64_t a, int32_t b)
{
    if (b > 0 && a > INT64_MAX - b) {
        return INT64_MAX;
    }
    if (b < 0 && a < INT64_MIN - b) {
        return INT64_MIN;
    }
    return a + b;
}

/* int64 - int64 -> int64, saturating (sat64 of the exact difference). */
static inline int64_t sub_sat64(int64_t a, int64_t b)
{
    if (b < 0 && a > INT64_MAX + b) {
        return INT64_MAX;
    }
    if (b > 0 && a < INT64_MIN + b) {
        return INT64_MIN;
    }
    return a - b;
}

/* Round half up of x / 2**n (1 <= n <= 62) with no overflowing intermediate: floor((x +
 * 2**(n-1)) / 2**n) is floor(x / 2**n) plus bit n-1 of x. */
static inline int64_t rshift_round64(int64_t x, unsigned n)
{
    return (x >> n) + ((x >> (n - 1)) & 1);
}

/* Q15 LUT entry i (little-endian int16 in the image bytes). */
static inline int32_t lut(const uint8_t *table, uint32_t i)
{
    return fcpid_rd_i16(table + 2u * i);
}

/* Linear interpolation of two Q15 points at unsigned Q16 fraction f in [0, 1): difference
 * times Q16 in 64 bits, round half up >> 16; the result lies between y0 and y1. */
static inline int32_t interp_q15(int32_t y0, int32_t y1, uint32_t frac_q16)
{
    return y0 + (int32_t)((((int64_t)(y1 - y0)) * frac_q16 + (1 << 15)) >> 16);
}

/* floor(sqrt(x)) for any uint64 x: exact bit-by-bit restoring square root (a float sqrt could
 * round differently from the Python's math.isqrt). */
static uint32_t isqrt_u64(uint64_t x)
{
    uint64_t rem = x, root = 0, bit = UINT64_C(1) << 62;
    while (bit > rem) {
        bit >>= 2;
    }
    while (bit != 0) {
        if (rem >= root + bit) {
            rem -= root + bit;
            root = (root >> 1) + bit;
        } else {
            root >>= 1;
        }
        bit >>= 2;
    }
    return (uint32_t)root;
}

/* ---- the friction model ------------------------------------------------------------------ */

/* Dynamic-zone friction magnitude (eq 7) at speed magnitude speed_q31 >= 0 -> Q15.
 * LUT position (speed * lut_inv_step) >> lut_inv_shift is Q16 (64-bit, truncating; both
 * factors below 2**31); inside the table, linear interpolation; past its last point the
 * analytic eq 9 f_k + m_v*|w| in a 64-bit Q31 accumulator, rounded half up to Q15, saturated. */
static int32_t stribeck_q15(const uint8_t *table, uint32_t points, const fcpid_direction_t *d,
                            int32_t speed_q31)
{
    uint64_t pos = ((uint64_t)speed_q31 * (uint32_t)d->lut_inv_step) >> d->lut_inv_shift;
    uint32_t last = points - 1u, i;
    if (pos >= ((uint64_t)last << 16)) {
        int64_t torque_q31 = (int64_t)d->f_k_q15 * Q15_TO_Q31
            + (((int64_t)d->m_v_q23 * speed_q31 + HALF_GAIN) >> FCPID_GAIN_FRAC_BITS);
        return sat16((torque_q31 + (1 << 15)) >> 16);
    }
    i = (uint32_t)(pos >> 16);
    return interp_q15(lut(table, i), lut(table, i + 1u), (uint32_t)(pos & 0xFFFFu));
}

/* Static-zone friction magnitude (eq 2 normalised) ticks after start-up -> Q15, or -1 once
 * ticks > t_yh (the segment switch of eq 11, compared exactly as ticks << 16 > t_yh_q16).
 * The sigmoid LUT position ticks*(N-1)*2**32 / t_yh_q16 is Q16 (ticks <= 2**15 here and
 * N <= 1025, so the numerator is below 2**58; truncating division of non-negative values).
 * The product with f_max is Q15*Q15 rounded half up to Q15. */
static int32_t static_zone_q15(const uint8_t *sigmoid, uint32_t points, int32_t f_max_q15,
                               uint32_t ticks, int32_t t_yh_q16)
{
    uint32_t last = points - 1u, i;
    uint64_t pos;
    int32_t s;
    if (((int64_t)ticks << 16) > t_yh_q16 || t_yh_q16 <= 0) {
        return -1; /* t_yh_q16 <= 0 (ticks == 0 there) only from fcpid_feedforward_q15 */
    }
    pos = (((uint64_t)ticks * last) << 32) / (uint32_t)t_yh_q16;
    i = (uint32_t)(pos >> 16);
    s = i >= last ? lut(sigmoid, last)
                  : interp_q15(lut(sigmoid, i), lut(sigmoid, i + 1u), (uint32_t)(pos & 0xFFFFu));
    return (f_max_q15 * s + (1 << 14)) >> 15;
}

/* Transition time t_yh = lambda_J / sqrt(u_in) (eq 12) in Q16.16 ticks, clamped.
 * u_abs_q31 is |controller output| at start-up; lambda_j_q16 is lambda_J / (T*sqrt(torque_fs))
 * in Q16.16 ticks. The square root is exact (isqrt(u << 31) is sqrt(u) in Q31); the division
 * truncates (numerator below 2**62). */
static int32_t transition_ticks_q16(int64_t u_abs_q31, int32_t lambda_j_q16, int32_t t_min_q16,
                                    int32_t t_max_q16)
{
    uint32_t root_q31;
    if (u_abs_q31 <= 0) {
        return t_max_q16;
    }
    root_q31 = isqrt_u64((uint64_t)u_abs_q31 << 31);
    if (root_q31 == 0) {
        return t_max_q16;
    }
    return (int32_t)clamp64((int64_t)(((uint64_t)lambda_j_q16 << 31) / root_q31), t_min_q16,
                            t_max_q16);
}

int32_t fcpid_presliding_step_q31(int32_t state_q31, int32_t dx_q31, int32_t bound_q31,
                                  int32_t k_q23, const uint8_t *shape, uint32_t points)
{
    /* With s = sign(dx), the state is first clamped on the side of travel only (s*state <=
     * bound): the trailing side keeps what the other direction's bound allowed, so a reversal
     * between directions of unequal friction is continuous. v = min(bound - s*state, 2*bound)
     * / (2*bound), in [0, 1], is Q16 (left << 15 over bound: at most 2**32 << 15 over a
     * positive int32, non-negative operands, truncating); the shape h(v) = v**i is the LUT,
     * interpolated at the Q16 position v*(N-1) (at most 2**16 * 1024); the step (k * |dx| >>
     * 23) * h >> 15, both rounded half up (k < 2**31, |dx| <= 2**31: the first product is
     * below 2**62, the step below 2**39 and the second product below 2**54), moves the state
     * in the direction of travel, and the result is clamped on that side again, so a step
     * longer than what is left ends on the bound: stable at any speed. */
    const int64_t bound = bound_q31;
    const uint32_t last = points - 1u;
    int64_t state = state_q31, travel, step;
    uint64_t left;
    uint32_t v_q16, pos, i;
    int32_t h;
    if (dx_q31 > 0) {
        if (state > bound) {
            state = bound;
        }
        left = (uint64_t)(bound - state);
        travel = dx_q31;
    } else {
        if (state < -bound) {
            state = -bound;
        }
        left = (uint64_t)(bound + state);
        travel = -(int64_t)dx_q31;
    }
    if (left > (uint64_t)(2 * bound)) {
        left = (uint64_t)(2 * bound);
    }
    v_q16 = (uint32_t)((left << 15) / (uint32_t)bound_q31);
    pos = v_q16 * last;
    i = pos >> 16;
    h = i >= last ? lut(shape, last)
                  : interp_q15(lut(shape, i), lut(shape, i + 1u), pos & 0xFFFFu);
    step = ((int64_t)k_q23 * travel + HALF_GAIN) >> FCPID_GAIN_FRAC_BITS;
    step = (step * h + (1 << 14)) >> 15;
    if (dx_q31 > 0) {
        state += step;
        return (int32_t)(state > bound ? bound : state);
    }
    state -= step;
    return (int32_t)(state < -bound ? -bound : state);
}

/* Variable-speed integral coefficient alpha_i (eq 14, erratum fixed: uses |e|), unsigned Q15
 * with 1.0 == 32768 exactly. The middle branch divides non-negative operands and rounds half
 * up, so the integral is not biased by a truncating division tick after tick. */
static uint32_t variable_integral_alpha(int32_t e_abs_q31, int32_t lambda1_q31,
                                        int32_t lambda2_q31)
{
    if (e_abs_q31 <= lambda1_q31) {
        return FCPID_ALPHA_ONE;
    }
    if (e_abs_q31 >= lambda2_q31) {
        return 0;
    }
    return (uint32_t)(((((uint64_t)(uint32_t)(lambda2_q31 - e_abs_q31)) << 16)
                       / (uint32_t)(lambda2_q31 - lambda1_q31) + 1u) >> 1);
}

int16_t fcpid_feedforward_q15(const fcpid_controller_t *c, int32_t sign, int32_t speed_est_q31,
                              int32_t static_ticks, int32_t t_yh_q16)
{
    /* The estimate is taken in the commanded direction and floored at zero: while it still
     * points the old way after a reversal the axis is near standstill, where eq 7 gives f_max. */
    const fcpid_image_t *img = c->image;
    const fcpid_direction_t *d = sign > 0 ? &img->params.cw : &img->params.ccw;
    int64_t w;
    int32_t mag;
    if (static_ticks >= 0) {
        mag = static_zone_q15(img->sigmoid, img->params.lut_points, d->f_max_q15,
                              (uint32_t)static_ticks, t_yh_q16);
        if (mag >= 0) {
            return (int16_t)(sign > 0 ? mag : -mag);
        }
    }
    w = sign > 0 ? (int64_t)speed_est_q31 : -(int64_t)speed_est_q31;
    w = clamp64(w, 0, INT32_MAX);
    mag = stribeck_q15(sign > 0 ? img->stribeck_cw : img->stribeck_ccw, img->params.lut_points,
                       d, (int32_t)w);
    return (int16_t)(sign > 0 ? mag : -mag);
}

/* ---- the friction observer (FCPID_FLAG_OBSERVER) ----------------------------------------- */

/* The observer's two steps stay out of line where the compiler can be told so (GCC, Clang):
 * inlined into fcpid_tick they raise its register pressure on every tick, observer or not (on
 * the Cortex-M4, about 17 instructions and 40 bytes of stack a tick more for the paper's
 * controllers), while the calls cost the observer's ticks about 10 instructions. */
#if defined(__GNUC__) || defined(__clang__)
#define FCPID_OUT_OF_LINE __attribute__((noinline))
#else
#define FCPID_OUT_OF_LINE
#endif

/* Q8.23 coefficient times a Q31 value -> Q31, rounded half up: (k*v + 2**22) >> 23, the shift
 * arithmetic, so a negative product rounds as the Python's floor does. Both factors are int32:
 * the product is at most 2**62 in magnitude and the rounding constant cannot overflow. */
static inline int64_t mul_q23(int32_t k_q23, int32_t v_q31)
{
    return ((int64_t)k_q23 * v_q31 + HALF_GAIN) >> FCPID_GAIN_FRAC_BITS;
}

/* The observer's correction with this tick's gyro sample (Q31 speed), _observer_correct of the
 * Python. On the loop's first tick (not primed) state i starts at the gyro's reading when bit
 * i of start_mask is set, else at zero, and the previous model input is zero. Then every state
 * moves by its gain (Q8.23: gain_q23, or rest_gain_q23 while the axis is held at rest) times
 * the innovation gyro - x[measured] (saturated to int32), the
 * product rounded half up to Q31 (mul_q23) and the sum saturated to int32: |x| <= 2**31 and
 * the step below 2**39, so the sum is exact in int64. Returns the friction estimate
 * x[disturbance] clamped to +-bound (Q31 of full-scale torque; 0 < bound <= INT32_MAX).
 * measured and disturbance are below n <= FCPID_OBSERVER_MAX_STATES (the parser checks). */
FCPID_OUT_OF_LINE static int32_t observer_correct(fcpid_controller_t *c,
                                                  const fcpid_observer_t *o, uint32_t n,
                                                  const int32_t *gain_q23, int32_t gyro_q31)
{
    const int32_t bound = o->bound_q31;
    int32_t innovation, f;
    uint32_t i;
    if (!c->primed) {
        for (i = 0; i < n; i++) {
            c->obs_x[i] = (((uint32_t)o->start_mask >> i) & 1u) ? gyro_q31 : 0;
        }
        c->obs_u_prev_q31 = 0;
    }
    innovation = sat32((int64_t)gyro_q31 - c->obs_x[o->measured]);
    for (i = 0; i < n; i++) {
        c->obs_x[i] = sat32(c->obs_x[i] + mul_q23(gain_q23[i], innovation));
    }
    f = c->obs_x[o->disturbance];
    return f > bound ? bound : f < -bound ? -bound : f;
}

/* The observer's prediction to the next tick, _observer_predict of the Python:
 * x <- phi x + gamma_prev u(n-1) + gamma_new u(n), u_model_q31 this tick's model input (Q31
 * torque, int32). Each product is rounded half up to Q31 on its own (mul_q23) and the row
 * summed in int64: at most n + 2 <= 8 terms below 2**39, far inside int64; the row is then
 * saturated to int32. The loops run over every entry of the
 * first n rows and columns, zeros included: a zero coefficient's term is (0 + 2**22) >> 23 =
 * 0, so the sums are the Python's, which skips them. The new states are formed from the old
 * ones only (next[]), then stored. */
FCPID_OUT_OF_LINE static void observer_predict(fcpid_controller_t *c,
                                               const fcpid_observer_t *o, uint32_t n,
                                               int32_t u_model_q31)
{
    int32_t next[FCPID_OBSERVER_MAX_STATES];
    uint32_t i, j;
    for (i = 0; i < n; i++) {
        const int32_t *phi_row = &o->phi_q23[i * FCPID_OBSERVER_MAX_STATES];
        int64_t sum = mul_q23(o->gamma_prev_q23[i], c->obs_u_prev_q31)
            + mul_q23(o->gamma_new_q23[i], u_model_q31);
        for (j = 0; j < n; j++) {
            sum += mul_q23(phi_row[j], c->obs_x[j]);
        }
        next[i] = sat32(sum);
    }
    for (i = 0; i < n; i++) {
        c->obs_x[i] = next[i];
    }
    c->obs_u_prev_q31 = u_model_q31;
}

/* ---- the tick ---------------------------------------------------------------------------- */

void fcpid_reset(fcpid_controller_t *c)
{
    uint32_t i;
    c->integ_q47 = 0;
    c->u_d_q31 = 0;
    c->e_prev_q31 = 0;
    c->w_prev_q31 = 0;
    c->primed = 0;
    c->r_est_q31 = 0;
    c->ref_sign = 0;
    c->static_active = 0;
    c->static_ticks = 0;
    c->t_yh_q16 = 0;
    c->ps_q31 = 0;
    for (i = 0; i < FCPID_OBSERVER_MAX_STATES; i++) {
        c->obs_x[i] = 0;
    }
    c->obs_u_prev_q31 = 0;
    c->obs_q31 = 0;
    c->r_q31 = 0;
    c->e_q31 = 0;
    c->alpha_q15 = FCPID_ALPHA_ONE;
    c->u_p_q31 = 0;
    c->u_i_q31 = 0;
    c->u_g_q31 = 0;
    c->u_pid_q31 = 0;
    c->ff_q15 = 0;
    c->cmd_q15 = 0;
}

void fcpid_init(fcpid_controller_t *c, const fcpid_image_t *image)
{
    const fcpid_params_t *p = &image->params;
    /* Without anti-windup the integrator still saturates (at the Q31 output range), never
     * wraps. */
    int64_t limit_q31 = (p->flags & FCPID_FLAG_ANTI_WINDUP) ? p->torque_limit_q31 : INT32_MAX;
    const int observer = (p->flags & FCPID_FLAG_OBSERVER) != 0u;
    c->image = image;
    c->integ_limit_q47 = limit_q31 * (INT64_C(1) << INTEG_TO_Q31);
    /* With the observer its friction estimate is the loop's integral action: the integral of
     * eq 13 would integrate the same residual a second time (FcpidController.__init__), so
     * its gain is 0 and the integrator stays at 0. */
    c->ki_t_q23 = observer ? 0 : p->ki_t_q23;
    /* The estimate raises the loop's gain beyond the gyro's bandwidth, where the full
     * derivative costs more phase than its lead gives: the observer's loop runs its share of
     * it (Q15, at most 1, of a gain the parser keeps >= 0: the product stays below 2^46). */
    c->kd_t_q23 = observer
        ? (int32_t)(((int64_t)p->kd_t_q23 * image->observer.kd_share_q15 + (1 << 14)) >> 15)
        : p->kd_t_q23;
    c->torque_limit_q15 = (int16_t)(p->torque_limit_q31 >> 16);
    /* fcpid_image_parse has checked that states <= FCPID_OBSERVER_MAX_STATES and that measured
     * and disturbance are below it: the observer's loops and indices stay inside obs_x[]. */
    c->obs_states = observer ? image->observer.states : (uint8_t)0;
    c->theta = 0;
    fcpid_reset(c);
}

int16_t fcpid_tick(fcpid_controller_t *c, int32_t gyro_q31, int32_t mode, int32_t ref,
                   int64_t pos_ref, int32_t base_rate_q31)
{
    const fcpid_image_t *img = c->image;
    const fcpid_params_t *p = &img->params;
    const int32_t w = gyro_q31;
    uint32_t flags, alpha;
    int64_t slim, tlim, r, ie, inc, ilim, integ_old, integ, u_pid, ff_ref, u_raw, u, cmd;
    int32_t e, u_p, u_i, de, v, u_d, u_g, obs, r_est, w_ff, sign;
    int16_t ff;
    int direct, moving;

    c->theta = add_sat64(c->theta, w);

    if (mode != FCPID_MODE_SPEED && mode != FCPID_MODE_POSITION) {
        int16_t out = 0;
        fcpid_reset(c);
        if (mode == FCPID_MODE_TORQUE) {
            int32_t lim = c->torque_limit_q15;
            out = (int16_t)(ref > lim ? lim : ref < -lim ? -lim : ref);
        }
        c->cmd_q15 = out;
        return out;
    }

    flags = p->flags;
    slim = p->speed_limit_q31;
    tlim = p->torque_limit_q31;
    if (mode == FCPID_MODE_POSITION) {
        /* Outer position loop: r = v_ff + kpos*T*(theta_ref - theta); eq-free, paper §5. */
        int64_t e_theta = sub_sat64(pos_ref, c->theta);
        int32_t e_pos = sat32(rshift_round64(e_theta, FCPID_POSITION_ERROR_SHIFT));
        r = (int64_t)ref
            + (((int64_t)p->kpos_t_q31 * e_pos + (INT64_C(1) << (POS_GAIN_SHIFT - 1)))
               >> POS_GAIN_SHIFT);
    } else {
        r = ref;
    }
    r = clamp64(r, -slim, slim);
    e = sat32(r - w);

    /* Proportional: Q8.23 * Q31 -> Q31. */
    u_p = sat32(((int64_t)p->kp_q23 * e + HALF_GAIN) >> FCPID_GAIN_FRAC_BITS);

    /* Integral, eqs 14-15. Erratum: eq 14 must use |e|. Eq 15 is read as the recursive
     * variable-speed integral S(n) = S(n-1) + alpha_i(n)*e(n): the printed sum gives every
     * past error full weight, which would undo eq 14 one tick later. */
    if (flags & FCPID_FLAG_VARIABLE_INTEGRAL) {
        alpha = variable_integral_alpha(abs_sat32(e), p->lambda1_q31, p->lambda2_q31);
        ie = ((int64_t)alpha * e + (1 << 14)) >> 15;
    } else {
        alpha = FCPID_ALPHA_ONE;
        ie = e;
    }
    /* Q8.23 * Q31 = Q54 -> Q47; |ie| <= 2**31 so the product stays below 2**62. */
    inc = ((int64_t)c->ki_t_q23 * ie + (1 << (GAIN_TO_INTEG - 1))) >> GAIN_TO_INTEG;
    ilim = c->integ_limit_q47;
    integ_old = c->integ_q47;
    integ = clamp64(integ_old + inc, -ilim, ilim); /* |integ_old| <= 2**47, |inc| < 2**55 */
    u_i = (int32_t)((integ + (1 << (INTEG_TO_Q31 - 1))) >> INTEG_TO_Q31);

    /* Derivative on the error; eq 16 as the recursive first-order filter
     * u_d(n) = u_d(n-1) + (1-alpha_d)(v(n) - u_d(n-1)), v = (k_d/T)*de (erratum: eq 16
     * indices). */
    de = sat32((int64_t)e - c->e_prev_q31);
    v = sat32(((int64_t)c->kd_t_q23 * de + HALF_GAIN) >> FCPID_GAIN_FRAC_BITS);
    if (flags & FCPID_FLAG_INCOMPLETE_DERIVATIVE) {
        /* beta_d < 1 and |v - u_d| < 2**32: the step is at most |v - u_d|, so u_d stays
         * between its old value and v (an int32). */
        u_d = c->u_d_q31;
        u_d = (int32_t)(u_d + (((int64_t)p->deriv_beta_q31 * ((int64_t)v - u_d) + HALF_Q31)
                               >> FCPID_Q31_FRAC_BITS));
    } else {
        u_d = v;
    }

    /* Nonlinear acceleration feedback, eq 17 (erratum: the speed condition is |w| <= w_g). */
    u_g = 0;
    if ((flags & FCPID_FLAG_ACCEL_FEEDBACK) && c->primed) {
        int32_t dw = sat32((int64_t)w - c->w_prev_q31);
        int32_t tg = sat32(((int64_t)p->tau_g_t_q23 * dw + HALF_GAIN) >> FCPID_GAIN_FRAC_BITS);
        int32_t a_g = p->a_g_q31;
        if (abs_sat32(w) <= p->omega_g_q31) {
            if (tg >= a_g) {
                u_g = tg - a_g;
            } else if (tg <= -a_g) {
                u_g = tg + a_g;
            }
        }
    }

    u_pid = clamp64((int64_t)u_p + u_i + u_d - u_g, -tlim, tlim);

    /* The friction observer's estimate from this tick's gyro sample (0 without it). Held at
     * rest (no speed commanded, no base motion estimated) it corrects with its slow gain: the
     * friction then changes only as a load does, and the gyro's noise would reach the command
     * through the full gain. */
    obs = 0;
    if (c->obs_states) {
        const int rest = (mode == FCPID_MODE_POSITION ? (int64_t)ref : r) == 0
            && base_rate_q31 == 0;
        obs = observer_correct(c, &img->observer, c->obs_states,
                               rest ? img->observer.rest_gain_q23 : img->observer.gain_q23, w);
    }

    /* Friction feed-forward from the reference through G_q (Fig. 1b), segment model eq 11.
     * Its input is the *reference* speed: in position mode the trajectory's own speed (ref),
     * never the position loop's output, which carries feedback and would turn the friction
     * model into the friction feedback of Fig. 1a. */
    ff_ref = mode == FCPID_MODE_POSITION ? (int64_t)ref : r;
    direct = (flags & FCPID_FLAG_BASE_DIRECT) && (flags & FCPID_FLAG_BASE_RELATIVE);
    if ((flags & FCPID_FLAG_BASE_RELATIVE) && !direct) {
        /* Friction acts on the speed relative to the base, r - w_b. It passes G_q with the
         * reference, which also smooths the encoder's per-tick quantisation. */
        ff_ref -= base_rate_q31;
    }
    ff_ref = clamp64(ff_ref, -slim, slim);
    /* A first-order lag with gq_beta < 1: r_est stays between its old value and ff_ref. */
    r_est = c->r_est_q31;
    r_est = (int32_t)(r_est + (((int64_t)p->gq_beta_q31 * (ff_ref - r_est) + HALF_Q31)
                               >> FCPID_Q31_FRAC_BITS));
    c->r_est_q31 = r_est;
    w_ff = r_est;
    if (direct) {
        /* BASE_DIRECT: the base rate is a measurement; only the reference passes G_q. */
        w_ff = (int32_t)clamp64((int64_t)r_est - base_rate_q31, -slim, slim);
        moving = ff_ref != 0 || base_rate_q31 != 0;
    } else {
        moving = ff_ref != 0;
    }
    /* The direction is that of the estimated motion: t_0 of a reversal is when the estimated
     * speed passes zero (paper §3.1), not the instant the reference jumps. */
    sign = moving ? (w_ff > 0) - (w_ff < 0) : 0;
    ff = 0;
    if ((flags & FCPID_FLAG_FEEDFORWARD) && (flags & FCPID_FLAG_PRESLIDING)) {
        /* Beyond the paper: the pre-sliding state follows the estimated travel (one tick of
         * w_ff), bounded by eq 7 at the estimated speed; it replaces the static zone. The
         * G_q lag's rounding stalls a few LSB from zero (beta*|r_est| <= 2**30); that is no
         * travel, or the state would creep towards the bound while the axis holds still.
         * |w_ff| <= speed_limit <= INT32_MAX, so its negation is an int32, and beta < 2**31
         * makes the product below 2**62. */
        const int32_t w_abs = w_ff > 0 ? w_ff : -w_ff;
        if ((int64_t)p->gq_beta_q31 * w_abs > HALF_Q31) {
            const int cw = w_ff > 0;
            const fcpid_direction_t *d = cw ? &p->cw : &p->ccw;
            /* eq 7 is a Q15 magnitude in [0, 32767]: in Q31 below 2**31 */
            int32_t bound = stribeck_q15(cw ? img->stribeck_cw : img->stribeck_ccw,
                                         p->lut_points, d, w_abs)
                            * (int32_t)Q15_TO_Q31;
            if (bound > 0) {
                c->ps_q31 = fcpid_presliding_step_q31(c->ps_q31, w_ff, bound,
                                                      d->presliding_k_q23,
                                                      img->presliding_shape, p->lut_points);
            }
        }
        ff = (int16_t)(((int64_t)c->ps_q31 + (1 << 15)) >> 16);
        c->static_active = 0;
    } else if (sign != 0 && (flags & FCPID_FLAG_FEEDFORWARD)) {
        if (sign != c->ref_sign && (flags & FCPID_FLAG_STATIC_ZONE)) {
            /* Start-up or reversal (t_0): restart the static zone, eq 12 from |u_pid| now. */
            c->static_active = 1;
            c->static_ticks = 0;
            c->t_yh_q16 = transition_ticks_q16(u_pid >= 0 ? u_pid : -u_pid, p->lambda_j_q16,
                                               p->t_yh_min_q16, p->t_yh_max_q16);
        }
        if (c->static_active) {
            const fcpid_direction_t *d = sign > 0 ? &p->cw : &p->ccw;
            int32_t mag = static_zone_q15(img->sigmoid, p->lut_points, d->f_max_q15,
                                          c->static_ticks, c->t_yh_q16);
            if (mag < 0) {
                c->static_active = 0; /* t > t_yh: switch to the dynamic zone (eq 11) */
            } else {
                c->static_ticks += 1u;
                ff = (int16_t)(sign > 0 ? mag : -mag);
            }
        }
        if (!c->static_active) {
            ff = fcpid_feedforward_q15(c, sign, w_ff, -1, 0);
        }
    } else {
        c->static_active = 0;
    }
    c->ref_sign = (int8_t)sign;

    u_raw = u_pid + (int64_t)ff * Q15_TO_Q31 + obs; /* three terms below 2**31 each */
    u = clamp64(u_raw, -tlim, tlim);
    if ((flags & FCPID_FLAG_ANTI_WINDUP)
        && ((u_raw > tlim && inc > 0) || (u_raw < -tlim && inc < 0))) {
        /* Conditional integration: the output saturates in the direction the integrator is
         * pushing, so this tick's increment is dropped and the output recomputed without it. */
        integ = integ_old;
        u_i = (int32_t)((integ + (1 << (INTEG_TO_Q31 - 1))) >> INTEG_TO_Q31);
        u_pid = clamp64((int64_t)u_p + u_i + u_d - u_g, -tlim, tlim);
        u_raw = u_pid + (int64_t)ff * Q15_TO_Q31 + obs;
        u = clamp64(u_raw, -tlim, tlim);
    }
    c->integ_q47 = integ;
    cmd = (u + (1 << 15)) >> 16;
    cmd = cmd > INT16_MAX ? INT16_MAX : cmd;
    if (c->obs_states) {
        /* The model's input is the torque commanded less the look-up feed-forward: the
         * observer estimates the friction the look-up leaves, never counts it twice. cmd and
         * ff are Q15 (|ff| <= 32767); their difference in Q31 can pass full scale, so it is
         * saturated to int32 as the Python does. */
        observer_predict(c, &img->observer, c->obs_states, sat32((cmd - ff) * Q15_TO_Q31));
    }

    c->u_d_q31 = u_d;
    c->e_prev_q31 = e;
    c->w_prev_q31 = w;
    c->primed = 1;
    c->r_q31 = (int32_t)r;
    c->e_q31 = e;
    c->alpha_q15 = (uint16_t)alpha;
    c->u_p_q31 = u_p;
    c->u_i_q31 = u_i;
    c->u_g_q31 = u_g;
    c->u_pid_q31 = (int32_t)u_pid;
    c->ff_q15 = ff;
    c->obs_q31 = obs;
    c->cmd_q15 = (int16_t)cmd;
    return (int16_t)cmd;
}
