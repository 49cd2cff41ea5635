/* fcpid.h: the FCPID controller image in C99, the one header a drive project includes.
 *
 * A bit-exact port of firmware_sim/controller.py (the tick) and protocol/image/ (the image
 * parser and verifier, format version FCPID_FORMAT_VERSION); tests/vectors/ is the contract.
 * Integers only (stdint.h), no heap, no floats, no library calls: it builds freestanding
 * (Cortex-M4: thumb-freestanding-eabihf).
 *
 * Use (one axis):
 *
 *     static fcpid_image_t image;          // decoded parameters; LUTs stay in the image bytes
 *     static fcpid_controller_t axis;      // loop state and this period's telemetry
 *
 *     length = fcpid_image_slot_length(slot, SLOT_SIZE);   // image + its signature trailer
 *     if (fcpid_image_parse(slot, length, &image) != FCPID_IMAGE_OK) { refuse; }
 *     fcpid_init(&axis, &image);
 *     ...
 *     every period:  cmd_q15 = fcpid_tick(&axis, gyro_q31, mode, ref, pos_ref, base_rate_q31);
 *
 * The image bytes (in flash) must stay in place while the image is in use: the decoded image
 * points into them for the LUTs. Formats: speeds Q31 of the image's full-scale speed, torque
 * terms Q31 and the command Q15 of full-scale torque, the integrated angle int64 in units of
 * one speed LSB times one period (protocol/scaling.py).
 */
#ifndef FCPID_H
#define FCPID_H

#include <stdint.h>

#include "fcpid_format.h"

#ifdef __cplusplus
extern "C" {
#endif

/* The Python reference floors on every right shift (round half up = add half, then shift).
 * C99 leaves the right shift of a negative value implementation-defined; every compiler for
 * the targets we support (Clang, GCC, IAR, Arm Compiler) shifts arithmetically. Refuse to
 * build where it does not. */
typedef char fcpid_requires_arithmetic_right_shift[
    ((-1 >> 1) == -1 && (INT64_C(-1) >> 1) == INT64_C(-1)) ? 1 : -1];

/* ---- the image --------------------------------------------------------------------------- */

/* A verified image, decoded. The LUT pointers address little-endian int16 entries inside the
 * image bytes given to fcpid_image_parse (lut_points entries each; Q15 magnitudes), the
 * trailer pointers the values of its entries there.
 *
 * The signature trailer (MCUboot-style TLV area after the image CRC) is checked for its form
 * only, as protocol/image/'s parse_image does: the Ed25519 signature itself is verified by
 * the bootloader before it hands the slot over (protocol/signing.py on the emulated drive),
 * over SHA-256 of image bytes 0 .. header.image_length - 1. The core has no SHA-256 nor
 * Ed25519: a drive has them in its bootloader or crypto block. */
typedef struct fcpid_image {
    fcpid_header_t header;      /* identity and physical scalings, security counter */
    fcpid_params_t params;      /* the parameter block: gains, limits, friction coefficients */
    const uint8_t *stribeck_cw; /* eq 7 magnitude over |w|, clockwise (Q15) */
    const uint8_t *stribeck_ccw;
    const uint8_t *sigmoid;     /* eq 2 normalised: M_sta/f_max over t/t_yh in [0, 1] (Q15) */
    const uint8_t *presliding_shape; /* PRESLIDING's Dahl shape h(v) = v**i, v in [0, 1] (Q15) */
    fcpid_observer_t observer;  /* the OBSERVER section, decoded: the tick reads its model and
                                   gain every period, so they are copied out of the image
                                   (252 bytes) rather than read byte by byte from flash */
    const uint8_t *key_hash;    /* trailer KEYHASH: SHA-256 of the signer's public key
                                   (FCPID_TLV_KEYHASH_SIZE bytes), or NULL when absent */
    const uint8_t *signature;   /* trailer ED25519 signature (FCPID_TLV_ED25519_SIZE bytes),
                                   or NULL: an unsigned image */
    uint32_t trailer_size;      /* bytes of the trailer after the image CRC (0: none) */
    uint32_t crc32;             /* the image CRC-32 (the image proper's last four bytes) */
} fcpid_image_t;

/* Verify and decode the header only (a compatibility check before a transfer). Returns
 * FCPID_IMAGE_OK or the refusal class of protocol/image/'s parse_header. */
int32_t fcpid_image_parse_header(const uint8_t *data, uint32_t length, fcpid_header_t *out);

/* Verify and decode a complete image of length bytes, its signature trailer included if it
 * has one: header CRC, version, the declared image length, image CRC, the trailer's form,
 * layout, values, in the order protocol/image/ checks them, so each defect gets the same
 * refusal class (FCPID_IMAGE_TRUNCATED, _CRC, _MAGIC, _VERSION, _LAYOUT, _VALUE). *out is
 * valid only when FCPID_IMAGE_OK is returned. */
int32_t fcpid_image_parse(const uint8_t *data, uint32_t length, fcpid_image_t *out);

/* How many bytes of a flash slot of slot_size bytes to give fcpid_image_parse: the header's
 * image_length, plus the trailer's total when a trailer's magic follows and its total fits;
 * slot_size when the image length cannot be read or does not fit (the parser then refuses).
 * Reads only the two length fields, as firmware_sim/flash.py's slot_bytes: what they
 * delimit is checked by fcpid_image_parse. */
uint32_t fcpid_image_slot_length(const uint8_t *slot, uint32_t slot_size);

/* "ok", "truncated", "crc", ...: ImageError.code of the class; "?" for anything else. */
const char *fcpid_image_status_name(int32_t status);

/* CRC-32 (IEEE 802.3, as zlib.crc32) of length bytes. */
uint32_t fcpid_crc32(const uint8_t *data, uint32_t length);

/* The CRC-32 continued over more bytes: zlib.crc32(data, crc). */
uint32_t fcpid_crc32_continue(uint32_t crc, const uint8_t *data, uint32_t length);

/* The image CRC of an image's first length bytes (all but its last four): CRC-32 of header
 * bytes 0..31, continued over every byte from offset 36 (protocol/image/'s image_crc32). */
uint32_t fcpid_image_crc32(const uint8_t *data, uint32_t length);

/* ---- the controller ---------------------------------------------------------------------- */

/* Loop state and this tick's telemetry, by the names of FcpidController.TELEMETRY_FIELDS and
 * STATE_FIELDS. Listed once here so that the struct and the field table hosts read it by
 * (fcpid_introspect.c) cannot disagree: X(type, name). */
#define FCPID_CONTROLLER_VARS(X)                                                            \
    X(int64_t, theta)          /* state: integrated angle (int64 speed-LSB x period units) */ \
    X(int64_t, integ_q47)      /* state: integrator, Q16.47 */                                \
    X(int32_t, obs_u_prev_q31) /* state: observer input cmd - ff, Q31 torque (saturated) */  \
    X(int32_t, r_q31)          /* speed reference after position loop and speed limit */     \
    X(int32_t, r_est_q31)      /* state: closed-loop speed estimate G_q r (Fig. 1b) */        \
    X(int32_t, e_q31)          /* speed error r - w, saturated */                             \
    X(int32_t, u_p_q31)        /* proportional term, Q31 of full-scale torque */              \
    X(int32_t, u_i_q31)        /* integral term: integrator rounded to Q31 */                 \
    X(int32_t, u_d_q31)        /* state: derivative term after the eq 16 filter */            \
    X(int32_t, u_g_q31)        /* acceleration feedback u_g (eq 17), subtracted */            \
    X(int32_t, u_pid_q31)      /* p + i + d - g after the torque limit */                     \
    X(int32_t, t_yh_q16)       /* state: transition time of this start-up (eq 12), Q16.16 */  \
    X(int32_t, e_prev_q31)     /* state: error kept for the next derivative */                \
    X(int32_t, w_prev_q31)     /* state: speed kept for the next acceleration */              \
    X(int32_t, ps_q31)         /* state: pre-sliding friction, signed Q31 (PRESLIDING) */     \
    X(int32_t, obs_q31)        /* the observer's friction estimate in the command, Q31 */     \
    X(uint32_t, static_ticks)  /* state: ticks elapsed in the current static zone */          \
    X(uint16_t, alpha_q15)     /* variable-integral coefficient (eq 14), 32768 = 1.0 */       \
    X(int16_t, ff_q15)         /* friction feed-forward, signed Q15 */                        \
    X(int16_t, cmd_q15)        /* torque command, Q15 of full-scale torque */                 \
    X(int8_t, ref_sign)        /* state: direction of the estimated motion (-1, 0, 1) */      \
    X(uint8_t, static_active)  /* state: 1 while in the static zone (0 <= t <= t_yh) */       \
    X(uint8_t, primed)         /* state: 1 once a closed-loop tick ran since reset */

#define FCPID_DECLARE_VAR(type, name) type name;
typedef struct fcpid_controller {
    const fcpid_image_t *image;
    int64_t integ_limit_q47;   /* derived at init: integrator clamp (Q16.47) */
    int32_t ki_t_q23;          /* derived at init: the integral gain; 0 with the observer, whose
                                  estimate is the loop's integral action */
    int32_t kd_t_q23;          /* derived at init: the derivative gain k_d/T (Q8.23); with the
                                  observer, its section's share of the coefficients' */
    int16_t torque_limit_q15;  /* derived at init: torque-mode clamp (Q15, truncated) */
    uint8_t obs_states;        /* derived at init: the observer's states the tick runs (0:
                                  no observer, the OBSERVER flag off) */
    FCPID_CONTROLLER_VARS(FCPID_DECLARE_VAR)
    /* state: the observer's states (FCPID_FLAG_OBSERVER), signed Q31 of their units (speeds
     * of full-scale speed, torques of full-scale torque); the first obs_states are used, the
     * rest stay 0. FcpidController's obs_x, state() names them obs_x0, obs_x1, ...; the host
     * field table lists them so (fcpid_host.c). */
    int32_t obs_x[FCPID_OBSERVER_MAX_STATES];
} fcpid_controller_t;
#undef FCPID_DECLARE_VAR

/* Bind a controller to a verified image: integrated angle zero, loop state reset. */
void fcpid_init(fcpid_controller_t *c, const fcpid_image_t *image);

/* Clear the loop state, not the integrated angle: what entering closed loop does. */
void fcpid_reset(fcpid_controller_t *c);

/* One control period; returns the torque command (Q15 of full-scale torque).
 *   gyro_q31       measured inertial speed (Q31)
 *   mode           FCPID_MODE_*: SPEED, POSITION, TORQUE; anything else is DISABLED
 *   ref            SPEED: speed reference (Q31); POSITION: the trajectory's speed (Q31), added
 *                  to the position loop's output and driving the feed-forward; TORQUE: torque
 *                  command (Q15); DISABLED: ignored
 *   pos_ref        POSITION only: target integrated angle (int64 angle units)
 *   base_rate_q31  the base's inertial rate as the drive estimates it (Q31), used by the
 *                  feed-forward when FCPID_FLAG_BASE_RELATIVE is set (before G_q, or after
 *                  it with FCPID_FLAG_BASE_DIRECT); else ignored
 * After the call, the fields of *c hold this tick's telemetry and the carried state. */
int16_t fcpid_tick(fcpid_controller_t *c, int32_t gyro_q31, int32_t mode, int32_t ref,
                   int64_t pos_ref, int32_t base_rate_q31);

/* The friction feed-forward (signed Q15) for direction sign (+1 cw, -1 ccw) at estimated
 * speed speed_est_q31: in the static zone static_ticks after start-up when static_ticks >= 0
 * (t_yh_q16 > 0 then), else the dynamic zone. The tick's own path; FcpidController's
 * feedforward_q15 (used by fcpid image inspect). */
int16_t fcpid_feedforward_q15(const fcpid_controller_t *c, int32_t sign, int32_t speed_est_q31,
                              int32_t static_ticks, int32_t t_yh_q16);

/* One tick of the pre-sliding state (Dahl's law), the tick's own step; returns the new state
 * (signed Q31 torque). dx_q31: this tick's travel (the estimated speed, Q31; one tick of it is
 * the travel); bound_q31 > 0: eq 7 at that speed in the direction of travel; k_q23 >= 0 that
 * direction's gain (Q8.23); shape: the Q15 table h(v) = v**i of points entries in [0, 32767].
 * On that domain every intermediate fits int64 and the result lies in [-bound, bound].
 * firmware_sim/controller.py's presliding_step_q31. */
int32_t fcpid_presliding_step_q31(int32_t state_q31, int32_t dx_q31, int32_t bound_q31,
                                  int32_t k_q23, const uint8_t *shape, uint32_t points);

#ifdef __cplusplus
}
#endif

#endif /* FCPID_H */
