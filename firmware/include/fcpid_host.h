/* fcpid_host.h: host-side helpers (fcpid_host.c), not part of what a drive needs. */
#ifndef FCPID_HOST_H
#define FCPID_HOST_H

#include "fcpid.h"

#ifdef __cplusplus
extern "C" {
#endif

/* One field of a struct as the compiler laid it out. */
typedef struct fcpid_field {
    const char *name;
    uint16_t offset;   /* bytes from the start of the struct */
    uint8_t size;      /* bytes */
    uint8_t is_signed; /* two's complement when 1 */
} fcpid_field_t;

/* One tick's inputs, the arguments of fcpid_tick (the input columns of tests/vectors). */
#define FCPID_TICK_INPUT_FIELDS(X) \
    X(int64_t, pos_ref)            \
    X(int32_t, gyro_q31)           \
    X(int32_t, mode)               \
    X(int32_t, ref)                \
    X(int32_t, base_rate_q31)

#define FCPID_DECLARE_INPUT(type, name) type name;
typedef struct fcpid_tick_input {
    FCPID_TICK_INPUT_FIELDS(FCPID_DECLARE_INPUT)
} fcpid_tick_input_t;
#undef FCPID_DECLARE_INPUT

extern const fcpid_field_t fcpid_controller_fields[];
extern const uint32_t fcpid_controller_field_count;
extern const fcpid_field_t fcpid_tick_input_fields[];
extern const uint32_t fcpid_tick_input_field_count;
extern const fcpid_field_t fcpid_image_fields[]; /* identity, lengths, trailer entries */
extern const uint32_t fcpid_image_field_count;
extern const uint32_t fcpid_controller_size;
extern const uint32_t fcpid_image_size;
extern const uint32_t fcpid_tick_input_size;

/* count ticks of inputs; after each, a copy of the controller into after[n] (if not NULL). */
void fcpid_run(fcpid_controller_t *c, const fcpid_tick_input_t *inputs, uint32_t count,
               fcpid_controller_t *after);

#ifdef __cplusplus
}
#endif

#endif /* FCPID_HOST_H */
