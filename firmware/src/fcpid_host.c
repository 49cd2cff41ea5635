/* fcpid_host.c: what a host needs beside the core to drive it (not needed on a drive).
 *
 * A field table of fcpid_controller_t and of fcpid_tick_input_t (name, offset, size,
 * signedness) generated from FCPID_CONTROLLER_VARS, so a host reading the struct out of a
 * shared library or out of an emulated target's memory takes the layout from the compiler
 * that built it; one of what fcpid_image_parse found beyond the parameters (identity,
 * lengths, where the trailer's entries are); and fcpid_run, many ticks in one call, for
 * replaying a file.
 */
#include <stddef.h>

#include "fcpid_host.h"

#define FCPID_FIELD(type, name) \
    {#name, (uint16_t)offsetof(fcpid_controller_t, name), (uint8_t)sizeof(type), \
     (uint8_t)((type)-1 < 0)},
/* The observer's states are an array in the struct and one field each here, named as
 * FcpidController.state() names them: obs_x0 .. obs_x5. */
#define FCPID_OBS_X_FIELD(i) \
    {"obs_x" #i, (uint16_t)(offsetof(fcpid_controller_t, obs_x) + (i) * sizeof(int32_t)), \
     (uint8_t)sizeof(int32_t), 1u},
typedef char fcpid_obs_x_fields_list_every_state[FCPID_OBSERVER_MAX_STATES == 6u ? 1 : -1];
const fcpid_field_t fcpid_controller_fields[] = {
    FCPID_CONTROLLER_VARS(FCPID_FIELD)
    FCPID_OBS_X_FIELD(0) FCPID_OBS_X_FIELD(1) FCPID_OBS_X_FIELD(2)
    FCPID_OBS_X_FIELD(3) FCPID_OBS_X_FIELD(4) FCPID_OBS_X_FIELD(5)
};
#undef FCPID_OBS_X_FIELD
#undef FCPID_FIELD
const uint32_t fcpid_controller_field_count =
    sizeof fcpid_controller_fields / sizeof fcpid_controller_fields[0];

#define FCPID_FIELD(type, name) \
    {#name, (uint16_t)offsetof(fcpid_tick_input_t, name), (uint8_t)sizeof(type), \
     (uint8_t)((type)-1 < 0)},
const fcpid_field_t fcpid_tick_input_fields[] = {FCPID_TICK_INPUT_FIELDS(FCPID_FIELD)};
#undef FCPID_FIELD
const uint32_t fcpid_tick_input_field_count =
    sizeof fcpid_tick_input_fields / sizeof fcpid_tick_input_fields[0];

/* member: a member designator of fcpid_image_t (nested ones included). Pointers are listed
 * as unsigned integers of their size (the address). */
#define FCPID_IMAGE_FIELD(name, member, is_signed) \
    {name, (uint16_t)offsetof(fcpid_image_t, member), \
     (uint8_t)sizeof(((const fcpid_image_t *)0)->member), is_signed},
const fcpid_field_t fcpid_image_fields[] = {
    FCPID_IMAGE_FIELD("image_length", header.image_length, 0)
    FCPID_IMAGE_FIELD("security_counter", header.security_counter, 0)
    FCPID_IMAGE_FIELD("flags", params.flags, 0)
    FCPID_IMAGE_FIELD("crc32", crc32, 0)
    FCPID_IMAGE_FIELD("trailer_size", trailer_size, 0)
    FCPID_IMAGE_FIELD("key_hash", key_hash, 0)
    FCPID_IMAGE_FIELD("signature", signature, 0)
    FCPID_IMAGE_FIELD("presliding_shape", presliding_shape, 0)
};
#undef FCPID_IMAGE_FIELD
const uint32_t fcpid_image_field_count = sizeof fcpid_image_fields / sizeof fcpid_image_fields[0];

const uint32_t fcpid_controller_size = sizeof(fcpid_controller_t);
const uint32_t fcpid_image_size = sizeof(fcpid_image_t);
const uint32_t fcpid_tick_input_size = sizeof(fcpid_tick_input_t);

void fcpid_run(fcpid_controller_t *c, const fcpid_tick_input_t *inputs, uint32_t count,
               fcpid_controller_t *after)
{
    uint32_t n;
    for (n = 0; n < count; n++) {
        const fcpid_tick_input_t *in = &inputs[n];
        fcpid_tick(c, in->gyro_q31, in->mode, in->ref, in->pos_ref, in->base_rate_q31);
        if (after != NULL) {
            after[n] = *c;
        }
    }
}
