/* fcpid_boot.h: the drive's boot decision and boot-record updates, a port of
 * firmware_sim/drive/boot.py (the reference model: the same rule, the same records written
 * byte for byte, so the two drives share a flash file).
 *
 * The boot rule: a slot runs only if the boot record holds a digest for it and the SHA-256 of
 * the slot's stored bytes equals it, its image parses and is for this drive's hardware and
 * axis, and its security counter is not below the record's floor (unless the provisioning
 * allows lower counters). A trial image gets FCPID_MAX_TRIAL_BOOTS boots to be confirmed;
 * then it rolls back and its digest is forgotten. A slot that fails hands over to the other
 * if that one passes. The signature is verified once, before a digest is written
 * (fcpid_boot_arm_trial's caller), so booting needs only a hash. */
#ifndef FCPID_BOOT_H
#define FCPID_BOOT_H

#include <stdint.h>

#include "fcpid.h"
#include "fcpid_crypto.h"
#include "fcpid_flash_layout.h"

#ifdef __cplusplus
extern "C" {
#endif

typedef struct fcpid_boot_record {
    uint32_t sequence;
    uint8_t active_slot;   /* 0: A, 1: B */
    uint8_t state;         /* FCPID_BOOT_CONFIRMED or FCPID_BOOT_TRIAL */
    uint8_t trial_boots;
    uint8_t previous_slot; /* the rollback target */
    uint32_t security_floor;
    uint8_t digests[2][FCPID_SHA256_BYTES]; /* all zero: nothing in that slot may boot */
} fcpid_boot_record_t;

typedef struct fcpid_provisioning {
    uint8_t signing_public_key[FCPID_ED25519_PUBLIC_KEY_BYTES];
    uint8_t access_secret[32];
    uint8_t allow_lower_security_counter; /* 1: an image below the floor may boot */
} fcpid_provisioning_t;

/* fcpid_boot's outcome. */
#define FCPID_BOOT_OK 0
#define FCPID_BOOT_NO_RECORD 1     /* no valid boot record: nothing was ever verified */
#define FCPID_BOOT_LEGACY_RECORD 2 /* an older fcpid's record, without digests */
#define FCPID_BOOT_NO_IMAGE 3      /* neither slot passes the rule (refusal[] says why) */
#define FCPID_BOOT_FLASH_FAILED 4  /* the flash refused a record write */
#define FCPID_BOOT_SEQUENCE_EXHAUSTED 5 /* the current record's sequence is UINT32_MAX: a
                                           record update is refused before any erase */

/* Why a slot may not run: an image parser status (FCPID_IMAGE_TRUNCATED .. _VALUE) or one of
 * the boot rule's own (SlotRefusal.code of boot.py). */
#define FCPID_SLOT_PASSES 0
#define FCPID_SLOT_NOT_VERIFIED 16      /* "not verified" */
#define FCPID_SLOT_WRONG_TARGET 17      /* "wrong target" */
#define FCPID_SLOT_BELOW_FLOOR 18       /* "below security floor" */
#define FCPID_SLOT_NOT_EXAMINED (-1)

typedef struct fcpid_boot_result {
    int32_t status;     /* FCPID_BOOT_* */
    uint8_t slot;       /* the slot that runs (FCPID_BOOT_OK) */
    uint8_t trial;      /* 1: it runs on trial, to be confirmed */
    int32_t refusal[2]; /* per slot: FCPID_SLOT_* or an image status, or NOT_EXAMINED */
} fcpid_boot_result_t;

/* Decide and record what runs after this reset; on FCPID_BOOT_OK *image is the slot's image,
 * decoded (its LUTs point into the flash). */
void fcpid_boot(uint16_t hardware_id, uint8_t axis_id, int32_t allow_lower_counter,
                fcpid_image_t *image, fcpid_boot_result_t *result);

/* The newest valid boot record; returns the sector it is in, or -1 (*out untouched). */
int32_t fcpid_boot_record_read(fcpid_boot_record_t *out);

/* Write record into the boot sector not holding the current one (a cut leaves the old). */
int32_t fcpid_boot_record_write(const fcpid_boot_record_t *record);

/* The running trial image (security_counter its header's) proved healthy: confirm it and
 * raise the floor (with lower counters allowed the floor becomes its counter). */
int32_t fcpid_boot_confirm(uint32_t security_counter, int32_t allow_lower_counter);

/* After a verified download: new_slot, whose stored bytes hash to digest, runs on trial at
 * the next boot; running_slot is the rollback target. FCPID_BOOT_NO_RECORD without a record. */
int32_t fcpid_boot_arm_trial(uint8_t new_slot, uint8_t running_slot,
                             const uint8_t digest[FCPID_SHA256_BYTES]);

/* Before slot is erased or rewritten: remove its digest and disarm a trial armed in it. */
int32_t fcpid_boot_forget_slot(uint8_t slot, uint8_t running_slot);

/* Forget slot in the boot record, then erase its sectors. */
int32_t fcpid_boot_erase_slot(uint8_t slot, uint8_t running_slot);

/* The stored bytes of a slot (image and trailer) as fcpid_image_slot_length delimits them. */
const uint8_t *fcpid_slot_bytes(uint8_t slot, uint32_t *length);

/* The drive's provisioning; 0 when never provisioned or the record is damaged. */
int32_t fcpid_provisioning_read(fcpid_provisioning_t *out);

#ifdef __cplusplus
}
#endif

#endif /* FCPID_BOOT_H */
