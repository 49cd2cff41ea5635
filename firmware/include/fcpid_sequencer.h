/* fcpid_sequencer.h: the drive's loop around the tick that is not the controller: the
 * sequencer (firmware_sim/drive/sequencer.py: uploaded timed segments, run tick-exactly) and
 * the base-rate estimate (firmware_sim/sensing.py: the base's rate from the gyro and the
 * encoder). Integers only; the drive and the co-simulation's C period
 * (firmware/sim/fcpid_cosim.c) both run this code. firmware/plant.py gives these
 * declarations to cffi as they are. */
#ifndef FCPID_SEQUENCER_H
#define FCPID_SEQUENCER_H

#include <stdint.h>

/* One segment (Step): ref ramps from start to end over duration_ticks (> 0). */
typedef struct {
    int32_t mode, duration_ticks, start, end, stop_on_motion;
} fcpid_step_t;

/* One uploaded sequence's progress (Sequencer); state is a SequencerState. */
typedef struct {
    const fcpid_step_t *steps;
    int32_t step_count, index, k, state;
    uint32_t ticks_run; /* wraps at 2^32, as the results report it */
    int64_t pos_ref; /* the position target, integrated-angle units */
    uint32_t first_tick;      /* the tick it started on (low 32 bits) */
    int32_t armed_sync_tick;  /* the SYNC counter (low 16 bits) an armed sequence starts on */
} fcpid_sequencer_t;

/* BaseRateEstimator's state and constants: k_q24 is Q31 speed per encoder count (Q24),
 * deadband_q31 the rate below which it reports 0, low_pass 1 for its 1/4 smoothing. */
typedef struct {
    int32_t has_last_count, last_count, filtered_q31, low_pass;
    int64_t deadband_q31; /* may pass the Q31 range: then the estimate is always 0 */
    int64_t k_q24;
} fcpid_base_rate_t;

/* Start steps[0..count) now (Sequencer.start): from the integrated angle theta, on tick. */
void fcpid_sequencer_start(fcpid_sequencer_t *s, const fcpid_step_t *steps, int32_t count,
                           int64_t theta, uint32_t tick);

/* Hold steps[0..count) until the period of SYNC counter sync_tick (Sequencer.arm). */
void fcpid_sequencer_arm(fcpid_sequencer_t *s, const fcpid_step_t *steps, int32_t count,
                         uint32_t sync_tick);

/* Stop a running or armed sequence (Sequencer.abort). */
void fcpid_sequencer_abort(fcpid_sequencer_t *s);

/* start + (end - start)·k/duration, the division truncating toward zero (ramp_value). */
int32_t fcpid_ramp_value(int32_t start, int32_t end, int32_t k, int32_t duration);

/* This tick's reference (mode, ref Q31 or Q15 by mode; pos_ref in the struct) of a running
 * sequence; moves it to DONE after its last tick, or when a stop-on-motion segment sees
 * |speed_q31| above motion_threshold_q31 (Sequencer.next_reference). */
void fcpid_sequencer_next(fcpid_sequencer_t *s, int32_t speed_q31, int32_t motion_threshold_q31,
                          int32_t *mode, int32_t *ref);

/* The base's rate, speed Q31, from this period's gyro (Q31) and the encoder's low 16 bits
 * (BaseRateEstimator.update: 0 on the first period and inside the deadband). */
int32_t fcpid_base_rate_update(fcpid_base_rate_t *e, int32_t gyro_q31, int32_t encoder_low16);

#endif /* FCPID_SEQUENCER_H */
