/* fcpid_boot.c: the boot decision and boot-record updates (fcpid_boot.h), on the board's
 * flash (fcpid_board.h). Each function does what its namesake in firmware_sim/drive/boot.py
 * does, in the same order, so a power cut at any byte leaves the same flash behind. */
#include "fcpid_boot.h"

#include "fcpid_board.h"

static const uint32_t SLOT_BASE[2] = {FCPID_SLOT_A_BASE, FCPID_SLOT_B_BASE};
static const uint8_t NO_DIGEST[FCPID_SHA256_BYTES] = {0};

static void copy_bytes(uint8_t *out, const uint8_t *in, uint32_t length)
{
    for (uint32_t i = 0; i < length; i++) {
        out[i] = in[i];
    }
}

static int32_t same_bytes(const uint8_t *a, const uint8_t *b, uint32_t length)
{
    for (uint32_t i = 0; i < length; i++) {
        if (a[i] != b[i]) {
            return 0;
        }
    }
    return 1;
}

static int32_t record_decode(const uint8_t *raw, fcpid_boot_record_t *out)
{
    uint8_t slot = raw[FCPID_BOOT_RECORD_OFF_ACTIVE_SLOT];
    uint8_t state = raw[FCPID_BOOT_RECORD_OFF_STATE];
    uint8_t previous = raw[FCPID_BOOT_RECORD_OFF_PREVIOUS_SLOT];
    if (fcpid_rd_u32(raw + FCPID_BOOT_RECORD_OFF_MAGIC) != FCPID_BOOT_MAGIC
        || fcpid_crc32(raw, FCPID_BOOT_RECORD_OFF_CRC32)
               != fcpid_rd_u32(raw + FCPID_BOOT_RECORD_OFF_CRC32)
        || slot > 1u || (state != FCPID_BOOT_CONFIRMED && state != FCPID_BOOT_TRIAL)
        || previous > 1u) {
        return 0;
    }
    out->sequence = fcpid_rd_u32(raw + FCPID_BOOT_RECORD_OFF_SEQUENCE);
    out->active_slot = slot;
    out->state = state;
    out->trial_boots = raw[FCPID_BOOT_RECORD_OFF_TRIAL_BOOTS];
    out->previous_slot = previous;
    out->security_floor = fcpid_rd_u32(raw + FCPID_BOOT_RECORD_OFF_SECURITY_FLOOR);
    copy_bytes(out->digests[0], raw + FCPID_BOOT_RECORD_OFF_DIGEST_A, FCPID_SHA256_BYTES);
    copy_bytes(out->digests[1], raw + FCPID_BOOT_RECORD_OFF_DIGEST_B, FCPID_SHA256_BYTES);
    return 1;
}

static void record_encode(const fcpid_boot_record_t *record,
                          uint8_t out[FCPID_BOOT_RECORD_SIZE])
{
    fcpid_wr_u32(out + FCPID_BOOT_RECORD_OFF_MAGIC, FCPID_BOOT_MAGIC);
    fcpid_wr_u32(out + FCPID_BOOT_RECORD_OFF_SEQUENCE, record->sequence);
    out[FCPID_BOOT_RECORD_OFF_ACTIVE_SLOT] = record->active_slot;
    out[FCPID_BOOT_RECORD_OFF_STATE] = record->state;
    out[FCPID_BOOT_RECORD_OFF_TRIAL_BOOTS] = record->trial_boots;
    out[FCPID_BOOT_RECORD_OFF_PREVIOUS_SLOT] = record->previous_slot;
    fcpid_wr_u32(out + FCPID_BOOT_RECORD_OFF_SECURITY_FLOOR, record->security_floor);
    copy_bytes(out + FCPID_BOOT_RECORD_OFF_DIGEST_A, record->digests[0], FCPID_SHA256_BYTES);
    copy_bytes(out + FCPID_BOOT_RECORD_OFF_DIGEST_B, record->digests[1], FCPID_SHA256_BYTES);
    fcpid_wr_u32(out + FCPID_BOOT_RECORD_OFF_CRC32, fcpid_crc32(out, FCPID_BOOT_RECORD_OFF_CRC32));
}

int32_t fcpid_boot_record_read(fcpid_boot_record_t *out)
{
    static const uint32_t sectors[2] = {FCPID_BOOT_SECTOR_0, FCPID_BOOT_SECTOR_1};
    const uint8_t *flash = fcpid_board_flash();
    fcpid_boot_record_t candidate;
    int32_t where = -1;
    for (uint32_t i = 0; i < 2u; i++) {
        if (record_decode(flash + sectors[i] * FCPID_FLASH_SECTOR_SIZE, &candidate)
            && (where < 0 || candidate.sequence > out->sequence)) {
            *out = candidate;
            where = (int32_t)sectors[i];
        }
    }
    return where;
}

int32_t fcpid_boot_record_write(const fcpid_boot_record_t *record)
{
    fcpid_boot_record_t current;
    uint8_t encoded[FCPID_BOOT_RECORD_SIZE];
    int32_t where = fcpid_boot_record_read(&current);
    uint32_t target = where == (int32_t)FCPID_BOOT_SECTOR_0 ? FCPID_BOOT_SECTOR_1
                                                            : FCPID_BOOT_SECTOR_0;
    if (where >= 0 && current.sequence == UINT32_MAX) {
        return FCPID_BOOT_SEQUENCE_EXHAUSTED; /* no newer record could win: erase nothing */
    }
    record_encode(record, encoded);
    if (fcpid_board_flash_erase(target) != FCPID_BOARD_OK
        || fcpid_board_flash_program(target * FCPID_FLASH_SECTOR_SIZE, encoded,
                                     FCPID_BOOT_RECORD_SIZE) != FCPID_BOARD_OK) {
        return FCPID_BOOT_FLASH_FAILED;
    }
    return FCPID_BOOT_OK;
}

/* The next record: the same but for its sequence (at UINT32_MAX the write refuses it). */
static fcpid_boot_record_t successor(const fcpid_boot_record_t *record)
{
    fcpid_boot_record_t next = *record;
    next.sequence = record->sequence + 1u;
    return next;
}

const uint8_t *fcpid_slot_bytes(uint8_t slot, uint32_t *length)
{
    const uint8_t *bytes = fcpid_board_flash() + SLOT_BASE[slot & 1u];
    *length = fcpid_image_slot_length(bytes, FCPID_SLOT_SIZE);
    return bytes;
}

static int32_t slot_passes(uint8_t slot, const fcpid_boot_record_t *record,
                           uint16_t hardware_id, uint8_t axis_id, int32_t allow_lower_counter,
                           fcpid_image_t *image)
{
    uint8_t digest[FCPID_SHA256_BYTES];
    uint32_t length;
    const uint8_t *bytes = fcpid_slot_bytes(slot, &length);
    int32_t status;
    fcpid_sha256(bytes, length, digest);
    if (same_bytes(record->digests[slot], NO_DIGEST, FCPID_SHA256_BYTES)
        || !same_bytes(digest, record->digests[slot], FCPID_SHA256_BYTES)) {
        return FCPID_SLOT_NOT_VERIFIED;
    }
    status = fcpid_image_parse(bytes, length, image);
    if (status != FCPID_IMAGE_OK) {
        return status;
    }
    if (image->header.hardware_id != hardware_id || image->header.axis_id != axis_id) {
        return FCPID_SLOT_WRONG_TARGET;
    }
    if (image->header.security_counter < record->security_floor && !allow_lower_counter) {
        return FCPID_SLOT_BELOW_FLOOR;
    }
    return FCPID_SLOT_PASSES;
}

static int32_t legacy_record(void)
{
    const uint8_t *flash = fcpid_board_flash();
    return fcpid_rd_u32(flash + FCPID_BOOT_SECTOR_0 * FCPID_FLASH_SECTOR_SIZE)
               == FCPID_LEGACY_BOOT_MAGIC
           || fcpid_rd_u32(flash + FCPID_BOOT_SECTOR_1 * FCPID_FLASH_SECTOR_SIZE)
                  == FCPID_LEGACY_BOOT_MAGIC;
}

/* A trial boot: count it, or roll back when its boots are used up. Returns the slot to run. */
static int32_t count_trial_boot(fcpid_boot_record_t *record, uint8_t *slot, uint8_t *trial)
{
    fcpid_boot_record_t next = successor(record);
    if (record->trial_boots >= FCPID_MAX_TRIAL_BOOTS) {
        copy_bytes(next.digests[*slot], NO_DIGEST, FCPID_SHA256_BYTES);
        *slot = record->previous_slot;
        *trial = 0;
        next.active_slot = *slot;
        next.state = FCPID_BOOT_CONFIRMED;
        next.trial_boots = 0;
        next.previous_slot = *slot;
    } else {
        next.trial_boots = (uint8_t)(record->trial_boots + 1u);
    }
    *record = next;
    return fcpid_boot_record_write(record);
}

void fcpid_boot(uint16_t hardware_id, uint8_t axis_id, int32_t allow_lower_counter,
                fcpid_image_t *image, fcpid_boot_result_t *result)
{
    fcpid_boot_record_t record;
    uint8_t slot, trial;
    result->refusal[0] = result->refusal[1] = FCPID_SLOT_NOT_EXAMINED;
    result->slot = result->trial = 0;
    if (fcpid_boot_record_read(&record) < 0) {
        result->status = legacy_record() ? FCPID_BOOT_LEGACY_RECORD : FCPID_BOOT_NO_RECORD;
        return;
    }
    slot = record.active_slot;
    trial = record.state == FCPID_BOOT_TRIAL;
    if (trial) {
        int32_t written = count_trial_boot(&record, &slot, &trial);
        if (written != FCPID_BOOT_OK) {
            result->status = written;
            return;
        }
    }
    result->refusal[slot] = slot_passes(slot, &record, hardware_id, axis_id,
                                        allow_lower_counter, image);
    if (result->refusal[slot] != FCPID_SLOT_PASSES) {
        uint8_t other = (uint8_t)(1u - slot);
        fcpid_boot_record_t next = successor(&record);
        result->refusal[other] = slot_passes(other, &record, hardware_id, axis_id,
                                             allow_lower_counter, image);
        if (result->refusal[other] != FCPID_SLOT_PASSES) {
            result->status = FCPID_BOOT_NO_IMAGE;
            return;
        }
        next.active_slot = other;
        next.state = FCPID_BOOT_CONFIRMED;
        next.trial_boots = 0;
        next.previous_slot = other;
        copy_bytes(next.digests[slot], NO_DIGEST, FCPID_SHA256_BYTES);
        slot = other;
        trial = 0;
        result->status = fcpid_boot_record_write(&next);
        if (result->status != FCPID_BOOT_OK) {
            return;
        }
    }
    result->status = FCPID_BOOT_OK;
    result->slot = slot;
    result->trial = trial;
}

int32_t fcpid_boot_confirm(uint32_t security_counter, int32_t allow_lower_counter)
{
    fcpid_boot_record_t record, next;
    if (fcpid_boot_record_read(&record) < 0 || record.state != FCPID_BOOT_TRIAL) {
        return FCPID_BOOT_OK;
    }
    next = successor(&record);
    next.state = FCPID_BOOT_CONFIRMED;
    next.trial_boots = 0;
    next.previous_slot = record.active_slot;
    next.security_floor = allow_lower_counter || security_counter > record.security_floor
                              ? security_counter : record.security_floor;
    return fcpid_boot_record_write(&next);
}

int32_t fcpid_boot_arm_trial(uint8_t new_slot, uint8_t running_slot,
                             const uint8_t digest[FCPID_SHA256_BYTES])
{
    fcpid_boot_record_t record, next;
    if (fcpid_boot_record_read(&record) < 0) {
        return FCPID_BOOT_NO_RECORD;
    }
    next = successor(&record);
    next.active_slot = new_slot & 1u;
    next.state = FCPID_BOOT_TRIAL;
    next.trial_boots = 0;
    next.previous_slot = running_slot & 1u;
    copy_bytes(next.digests[new_slot & 1u], digest, FCPID_SHA256_BYTES);
    return fcpid_boot_record_write(&next);
}

int32_t fcpid_boot_forget_slot(uint8_t slot, uint8_t running_slot)
{
    fcpid_boot_record_t record, next;
    int32_t armed;
    slot &= 1u;
    if (fcpid_boot_record_read(&record) < 0) {
        return FCPID_BOOT_OK;
    }
    armed = record.state == FCPID_BOOT_TRIAL && record.active_slot == slot;
    if (!armed && same_bytes(record.digests[slot], NO_DIGEST, FCPID_SHA256_BYTES)) {
        return FCPID_BOOT_OK;
    }
    next = successor(&record);
    if (armed) {
        next.active_slot = running_slot & 1u;
        next.state = FCPID_BOOT_CONFIRMED;
        next.trial_boots = 0;
        next.previous_slot = running_slot & 1u;
    }
    copy_bytes(next.digests[slot], NO_DIGEST, FCPID_SHA256_BYTES);
    return fcpid_boot_record_write(&next);
}

int32_t fcpid_boot_erase_slot(uint8_t slot, uint8_t running_slot)
{
    uint32_t first = SLOT_BASE[slot & 1u] / FCPID_FLASH_SECTOR_SIZE;
    int32_t forgotten = fcpid_boot_forget_slot(slot, running_slot);
    if (forgotten != FCPID_BOOT_OK) {
        return forgotten;
    }
    for (uint32_t sector = first; sector < first + FCPID_SLOT_SECTORS; sector++) {
        if (fcpid_board_flash_erase(sector) != FCPID_BOARD_OK) {
            return FCPID_BOOT_FLASH_FAILED;
        }
    }
    return FCPID_BOOT_OK;
}

int32_t fcpid_provisioning_read(fcpid_provisioning_t *out)
{
    const uint8_t *raw = fcpid_board_flash() + FCPID_PROVISIONING_SECTOR * FCPID_FLASH_SECTOR_SIZE;
    if (fcpid_rd_u32(raw + FCPID_PROVISIONING_OFF_MAGIC) != FCPID_PROVISIONING_MAGIC
        || fcpid_rd_u16(raw + FCPID_PROVISIONING_OFF_VERSION) != FCPID_PROVISIONING_VERSION
        || fcpid_crc32(raw, FCPID_PROVISIONING_OFF_CRC32)
               != fcpid_rd_u32(raw + FCPID_PROVISIONING_OFF_CRC32)) {
        return 0;
    }
    copy_bytes(out->signing_public_key, raw + FCPID_PROVISIONING_OFF_PUBLIC_KEY,
               FCPID_ED25519_PUBLIC_KEY_BYTES);
    copy_bytes(out->access_secret, raw + FCPID_PROVISIONING_OFF_ACCESS_SECRET, 32u);
    out->allow_lower_security_counter =
        (fcpid_rd_u16(raw + FCPID_PROVISIONING_OFF_FLAGS) & FCPID_ALLOW_LOWER_SECURITY_COUNTER)
        != 0u;
    return 1;
}
