/* fcpid_uds.c: the drive's UDS server (fcpid_uds.h), handler for handler services.py and
 * programming.py. A handler returns the response's length, or the negative of the NRC that
 * refuses the request (services.py's ServiceError). */
#include "fcpid_uds.h"

#include "fcpid_board.h"

#define REFUSE(nrc) (-(int32_t)(nrc))

static const uint32_t SLOT_BASE[2] = {FCPID_SLOT_A_BASE, FCPID_SLOT_B_BASE};

static int32_t sequencer_routine(fcpid_uds_t *server, uint32_t routine, uint8_t control,
                                 const uint8_t *record, uint32_t length, uint8_t *response);
static int32_t clear_fault_log(fcpid_uds_t *server, uint8_t control, uint32_t length,
                               uint8_t *response);

static void wr_be16(uint8_t *p, uint32_t v)
{
    p[0] = (uint8_t)(v >> 8);
    p[1] = (uint8_t)v;
}

static void wr_be32(uint8_t *p, uint32_t v)
{
    wr_be16(p, v >> 16);
    wr_be16(p + 2, v);
}

static uint32_t rd_be32(const uint8_t *p)
{
    return ((uint32_t)p[0] << 24) | ((uint32_t)p[1] << 16) | ((uint32_t)p[2] << 8) | p[3];
}

/* End what an unlock allowed: security access, the seed on offer, an erased slot waiting
 * for its download, a transfer under way and a finished one not yet checked. */
static void relock(fcpid_uds_t *server)
{
    server->unlocked = 0;
    server->has_seed = 0;
    server->erased_slot = -1;
    server->downloading = 0;
    server->downloaded_slot = -1;
}

static void enter(fcpid_uds_t *server, uint8_t session)
{
    int32_t was = server->session == FCPID_SESSION_PROGRAMMING;
    int32_t is = session == FCPID_SESSION_PROGRAMMING;
    server->session = session;
    if (was != is && server->drive->announce != 0) {
        server->drive->announce(server->drive->context);
    }
}

void fcpid_uds_reset(fcpid_uds_t *server)
{
    server->session = FCPID_SESSION_DEFAULT;
    server->last_request_ns = 0;
    server->pending_reset = 0;
    relock(server);
}

void fcpid_uds_init(fcpid_uds_t *server, fcpid_uds_drive_t *drive)
{
    server->drive = drive;
    server->attempts = 0;
    server->locked_until_ns = 0;
    fcpid_uds_reset(server);
}

void fcpid_uds_poll(fcpid_uds_t *server, int64_t now_ns)
{
    if (server->session != FCPID_SESSION_DEFAULT
        && now_ns - server->last_request_ns > FCPID_UDS_S3_SERVER_NS) {
        enter(server, FCPID_SESSION_DEFAULT);
        relock(server);
    }
}

static int32_t is_session(uint32_t sub)
{
    return sub == FCPID_SESSION_DEFAULT || sub == FCPID_SESSION_PROGRAMMING
           || sub == FCPID_SESSION_EXTENDED;
}

static int32_t session_control(fcpid_uds_t *server, const uint8_t *request, uint32_t length,
                               uint8_t *response)
{
    uint8_t sub;
    if (length != 2u) {
        return REFUSE(FCPID_NRC_INCORRECT_LENGTH);
    }
    sub = request[1] & 0x7Fu;
    if (!is_session(sub)) {
        return REFUSE(FCPID_NRC_SUB_FUNCTION_NOT_SUPPORTED);
    }
    if (sub == FCPID_SESSION_PROGRAMMING && (server->drive->state == FCPID_STATE_SWITCHED_ON
                                             || server->drive->state
                                                    == FCPID_STATE_OPERATION_ENABLED)) {
        return REFUSE(FCPID_NRC_CONDITIONS_NOT_CORRECT); /* only disabled at zero torque */
    }
    relock(server); /* ISO 14229-1: every session transition locks security access */
    enter(server, sub);
    if (request[1] & 0x80u) {
        return 0;
    }
    response[0] = 0x50u;
    response[1] = sub;
    wr_be16(response + 2, FCPID_UDS_P2_MS);
    wr_be16(response + 4, FCPID_UDS_P2_STAR_10MS);
    return 6;
}

static int32_t ecu_reset(fcpid_uds_t *server, const uint8_t *request, uint32_t length,
                         uint8_t *response)
{
    uint8_t sub;
    if (length != 2u) {
        return REFUSE(FCPID_NRC_INCORRECT_LENGTH);
    }
    sub = request[1] & 0x7Fu;
    if (sub != FCPID_RESET_HARD && sub != FCPID_RESET_SOFT) {
        return REFUSE(FCPID_NRC_SUB_FUNCTION_NOT_SUPPORTED);
    }
    server->pending_reset = 1;
    if (request[1] & 0x80u) {
        return 0;
    }
    response[0] = 0x51u;
    response[1] = sub;
    return 2;
}

static int32_t tester_present(const uint8_t *request, uint32_t length, uint8_t *response)
{
    if (length != 2u) {
        return REFUSE(FCPID_NRC_INCORRECT_LENGTH);
    }
    if ((request[1] & 0x7Fu) != 0u) {
        return REFUSE(FCPID_NRC_SUB_FUNCTION_NOT_SUPPORTED);
    }
    if (request[1] & 0x80u) {
        return 0;
    }
    response[0] = 0x7Eu;
    response[1] = 0x00u;
    return 2;
}

static int32_t security_key(fcpid_uds_t *server, const uint8_t *request, uint32_t length,
                            int64_t now_ns, uint8_t *response)
{
    uint8_t mac[FCPID_SHA256_BYTES];
    if (length != 2u + FCPID_UDS_KEY_SIZE) {
        return REFUSE(FCPID_NRC_INCORRECT_LENGTH);
    }
    if (now_ns < server->locked_until_ns) {
        return REFUSE(FCPID_NRC_REQUIRED_TIME_DELAY_NOT_EXPIRED);
    }
    if (!server->has_seed || !server->drive->provisioned) {
        return REFUSE(FCPID_NRC_REQUEST_SEQUENCE_ERROR);
    }
    server->has_seed = 0; /* one key per seed: a replayed key finds none */
    fcpid_hmac_sha256(server->drive->provisioning.access_secret,
                      sizeof server->drive->provisioning.access_secret, server->seed,
                      FCPID_UDS_SEED_SIZE, mac);
    if (!fcpid_equal_constant_time(request + 2, mac, FCPID_UDS_KEY_SIZE)) {
        server->attempts++;
        if (server->attempts >= FCPID_UDS_MAX_KEY_ATTEMPTS) {
            server->attempts = 0;
            server->locked_until_ns = now_ns + FCPID_UDS_LOCKOUT_NS;
            return REFUSE(FCPID_NRC_EXCEEDED_NUMBER_OF_ATTEMPTS);
        }
        return REFUSE(FCPID_NRC_INVALID_KEY);
    }
    server->attempts = 0;
    server->unlocked = 1;
    response[0] = 0x67u;
    response[1] = 0x02u;
    return 2;
}

/* Seed and key with a MAC: a fresh random seed per request, answered by exactly one key,
 * HMAC-SHA256(access secret, seed) truncated (protocol/uds.py's security_key). */
static int32_t security_access(fcpid_uds_t *server, const uint8_t *request, uint32_t length,
                               int64_t now_ns, uint8_t *response)
{
    uint8_t sub;
    if (length < 2u) {
        return REFUSE(FCPID_NRC_INCORRECT_LENGTH);
    }
    sub = request[1] & 0x7Fu;
    if (server->session == FCPID_SESSION_DEFAULT) {
        return REFUSE(FCPID_NRC_SERVICE_NOT_SUPPORTED_IN_SESSION);
    }
    if (sub == 0x02u) {
        return security_key(server, request, length, now_ns, response);
    }
    if (sub != 0x01u) {
        return REFUSE(FCPID_NRC_SUB_FUNCTION_NOT_SUPPORTED);
    }
    if (length != 2u) {
        return REFUSE(FCPID_NRC_INCORRECT_LENGTH);
    }
    if (!server->drive->provisioned) {
        return REFUSE(FCPID_NRC_CONDITIONS_NOT_CORRECT); /* no secret: nothing unlocks */
    }
    if (now_ns < server->locked_until_ns) {
        return REFUSE(FCPID_NRC_REQUIRED_TIME_DELAY_NOT_EXPIRED);
    }
    /* A seed request starts a new unlock, whoever sends it: it locks what was unlocked. */
    relock(server);
    if (server->drive->random_bytes(server->drive->context, server->seed, FCPID_UDS_SEED_SIZE)
        != 0) {
        return REFUSE(FCPID_NRC_CONDITIONS_NOT_CORRECT); /* the board's random source failed */
    }
    server->has_seed = 1;
    response[0] = 0x67u;
    response[1] = 0x01u;
    for (uint32_t i = 0; i < FCPID_UDS_SEED_SIZE; i++) {
        response[2u + i] = server->seed[i];
    }
    return 2 + (int32_t)FCPID_UDS_SEED_SIZE;
}

static int32_t require_programming(const fcpid_uds_t *server)
{
    if (!server->drive->has_flash) {
        return REFUSE(FCPID_NRC_CONDITIONS_NOT_CORRECT);
    }
    if (server->session != FCPID_SESSION_PROGRAMMING) {
        return REFUSE(FCPID_NRC_SERVICE_NOT_SUPPORTED_IN_SESSION);
    }
    if (!server->unlocked) {
        return REFUSE(FCPID_NRC_SECURITY_ACCESS_DENIED);
    }
    return 0;
}

/* A record update refused by the flash: a hostile record (its sequence exhausted) or a
 * failed erase or program. */
static int32_t programming_failure(int32_t status)
{
    return status == FCPID_BOOT_OK ? 0 : REFUSE(FCPID_NRC_GENERAL_PROGRAMMING_FAILURE);
}

/* The signature and security counter of the parsed image in stored[0..length): what
 * protocol/signing.py's check_signature and programming.py's _authenticate conclude. */
static int32_t authenticate(const fcpid_uds_t *server, const uint8_t *stored,
                            const fcpid_image_t *image)
{
    const fcpid_provisioning_t *provisioning = &server->drive->provisioning;
    uint8_t digest[FCPID_SHA256_BYTES];
    fcpid_boot_record_t record;
    uint32_t floor = server->drive->running_security_counter;
    if (!server->drive->provisioned) {
        return REFUSE(FCPID_NRC_CONDITIONS_NOT_CORRECT);
    }
    if (image->signature == 0) {
        return REFUSE(FCPID_NRC_IMAGE_NOT_SIGNED);
    }
    fcpid_sha256(provisioning->signing_public_key, FCPID_ED25519_PUBLIC_KEY_BYTES, digest);
    if (image->key_hash == 0
        || !fcpid_equal_constant_time(image->key_hash, digest, FCPID_SHA256_BYTES)) {
        return REFUSE(FCPID_NRC_UNTRUSTED_KEY);
    }
    fcpid_sha256(stored, image->header.image_length, digest);
    if (!fcpid_ed25519_verify(image->signature, digest, FCPID_SHA256_BYTES,
                              provisioning->signing_public_key)) {
        return REFUSE(FCPID_NRC_INVALID_SIGNATURE);
    }
    if (fcpid_boot_record_read(&record) >= 0 && record.security_floor > floor) {
        floor = record.security_floor;
    }
    if (image->header.security_counter < floor && !provisioning->allow_lower_security_counter) {
        return REFUSE(FCPID_NRC_SECURITY_COUNTER_TOO_LOW);
    }
    return 0;
}

static uint8_t check_status(int32_t status)
{
    switch (status) {
    case FCPID_IMAGE_TRUNCATED: return FCPID_CHECK_TRUNCATED;
    case FCPID_IMAGE_CRC: return FCPID_CHECK_CRC;
    case FCPID_IMAGE_VERSION: return FCPID_CHECK_VERSION;
    default: return FCPID_CHECK_INVALID;
    }
}

/* Verify the downloaded slot and, only if it passes every check, arm it for a trial boot.
 * A CheckStatus for a broken or foreign image; a refusal for one that is not authentic. */
static int32_t check_and_arm(fcpid_uds_t *server, uint8_t target, uint8_t *status)
{
    fcpid_image_t image;
    uint32_t length;
    uint8_t digest[FCPID_SHA256_BYTES];
    const uint8_t *stored = fcpid_slot_bytes(target, &length);
    int32_t parsed = fcpid_image_parse(stored, length, &image), refused;
    if (parsed != FCPID_IMAGE_OK) {
        *status = check_status(parsed);
        return 0;
    }
    if (image.header.hardware_id != server->drive->hardware_id
        || image.header.axis_id != server->drive->axis_id) {
        *status = FCPID_CHECK_WRONG_TARGET;
        return 0;
    }
    if (length != server->downloaded_size) {
        *status = FCPID_CHECK_INVALID;
        return 0;
    }
    refused = authenticate(server, stored, &image);
    if (refused != 0) {
        return refused;
    }
    fcpid_sha256(stored, length, digest);
    refused = programming_failure(fcpid_boot_arm_trial(target, server->drive->boot_slot,
                                                       digest));
    *status = FCPID_CHECK_OK;
    return refused;
}

static int32_t programming_routine(fcpid_uds_t *server, uint32_t routine, uint8_t control,
                                   uint32_t record_length, uint8_t *response)
{
    uint8_t target = (uint8_t)(1u - server->drive->boot_slot); /* never the slot that runs */
    int32_t refused = require_programming(server);
    if (refused != 0) {
        return refused;
    }
    if (control != FCPID_ROUTINE_START || record_length != 0u) {
        return REFUSE(record_length == 0u ? FCPID_NRC_SUB_FUNCTION_NOT_SUPPORTED
                                          : FCPID_NRC_INCORRECT_LENGTH);
    }
    if (routine == FCPID_ROUTINE_ID_ERASE_SLOT) {
        if (server->drive->trial) {
            return REFUSE(FCPID_NRC_CONDITIONS_NOT_CORRECT); /* the other slot is the rollback */
        }
        server->downloading = 0;
        server->downloaded_slot = -1;
        refused = programming_failure(fcpid_boot_erase_slot(target, server->drive->boot_slot));
        if (refused != 0) {
            return refused;
        }
        server->erased_slot = (int8_t)target;
        response[4] = target;
        wr_be32(response + 5, SLOT_BASE[target]);
        wr_be32(response + 9, FCPID_SLOT_SIZE);
        return 13;
    }
    /* CHECK_SLOT: one verdict per unlock, whatever it is */
    if (server->downloaded_slot != (int8_t)target) {
        relock(server);
        response[4] = FCPID_CHECK_INCOMPLETE;
        return 5;
    }
    refused = check_and_arm(server, target, &response[4]);
    relock(server);
    return refused != 0 ? refused : 5;
}

static int32_t routine_control(fcpid_uds_t *server, const uint8_t *request, uint32_t length,
                               uint8_t *response)
{
    uint8_t control;
    uint32_t routine;
    if (length < 4u) {
        return REFUSE(FCPID_NRC_INCORRECT_LENGTH);
    }
    control = request[1] & 0x7Fu;
    routine = ((uint32_t)request[2] << 8) | request[3];
    if (control != FCPID_ROUTINE_START && control != FCPID_ROUTINE_STOP
        && control != FCPID_ROUTINE_RESULTS) {
        return REFUSE(FCPID_NRC_SUB_FUNCTION_NOT_SUPPORTED);
    }
    response[0] = 0x71u;
    response[1] = control;
    response[2] = request[2];
    response[3] = request[3];
    if (routine == FCPID_ROUTINE_ID_SEQUENCER || routine == FCPID_ROUTINE_ID_SEQUENCER_AT) {
        return sequencer_routine(server, routine, control, request + 4, length - 4u, response);
    }
    if (routine == FCPID_ROUTINE_ID_ERASE_SLOT || routine == FCPID_ROUTINE_ID_CHECK_SLOT) {
        return programming_routine(server, routine, control, length - 4u, response);
    }
    if (routine == FCPID_ROUTINE_ID_CLEAR_FAULT_LOG) {
        return clear_fault_log(server, control, length - 4u, response);
    }
    return REFUSE(FCPID_NRC_REQUEST_OUT_OF_RANGE);
}

static int32_t request_download(fcpid_uds_t *server, const uint8_t *request, uint32_t length,
                                uint8_t *response)
{
    uint32_t address, size;
    int32_t refused = require_programming(server);
    if (refused != 0) {
        return refused;
    }
    if (length != 11u || request[1] != 0x00u || request[2] != 0x44u) {
        return REFUSE(length != 11u ? FCPID_NRC_INCORRECT_LENGTH
                                    : FCPID_NRC_REQUEST_OUT_OF_RANGE);
    }
    address = rd_be32(request + 3);
    size = rd_be32(request + 7);
    if (server->erased_slot < 0 || address != SLOT_BASE[server->erased_slot]) {
        return REFUSE(FCPID_NRC_UPLOAD_DOWNLOAD_NOT_ACCEPTED);
    }
    if (size == 0u || size > FCPID_SLOT_SIZE) {
        return REFUSE(FCPID_NRC_REQUEST_OUT_OF_RANGE);
    }
    server->downloading = 1;
    server->download_slot = (uint8_t)server->erased_slot;
    server->download_address = address;
    server->download_size = size;
    server->download_received = 0;
    server->download_counter = 0;
    server->erased_slot = -1; /* one download per erase: flash cannot be rewritten in place */
    response[0] = 0x74u;
    response[1] = 0x20u;
    wr_be16(response + 2, FCPID_UDS_TRANSFER_BLOCK + 2u);
    return 4;
}

static int32_t transfer_data(fcpid_uds_t *server, const uint8_t *request, uint32_t length,
                             uint8_t *response)
{
    uint8_t counter;
    uint32_t size, received;
    int32_t refused = require_programming(server);
    if (refused != 0) {
        return refused;
    }
    if (!server->downloading) {
        return REFUSE(FCPID_NRC_REQUEST_SEQUENCE_ERROR);
    }
    if (length < 3u || length > FCPID_UDS_TRANSFER_BLOCK + 2u) {
        return REFUSE(FCPID_NRC_INCORRECT_LENGTH);
    }
    counter = request[1];
    size = length - 2u;
    received = server->download_received;
    response[0] = 0x76u;
    response[1] = counter;
    if (counter == server->download_counter && received != 0u) {
        return 2; /* a repeated block: already written */
    }
    if (counter != (uint8_t)(server->download_counter + 1u)) {
        return REFUSE(FCPID_NRC_WRONG_BLOCK_SEQUENCE_COUNTER);
    }
    if (size > server->download_size - received
        || (size < server->download_size - received && size != FCPID_UDS_TRANSFER_BLOCK)) {
        return REFUSE(FCPID_NRC_INCORRECT_LENGTH);
    }
    if (fcpid_board_flash_program(server->download_address + received, request + 2, size)
        != FCPID_BOARD_OK) {
        return REFUSE(FCPID_NRC_GENERAL_PROGRAMMING_FAILURE);
    }
    server->download_received = received + size;
    server->download_counter = counter;
    return 2;
}

static int32_t transfer_exit(fcpid_uds_t *server, uint32_t length, uint8_t *response)
{
    int32_t refused = require_programming(server);
    if (refused != 0) {
        return refused;
    }
    if (!server->downloading || server->download_received != server->download_size) {
        return REFUSE(FCPID_NRC_REQUEST_SEQUENCE_ERROR);
    }
    if (length != 1u) {
        return REFUSE(FCPID_NRC_INCORRECT_LENGTH);
    }
    server->downloaded_slot = (int8_t)server->download_slot;
    server->downloaded_size = server->download_size;
    server->downloading = 0;
    response[0] = 0x77u;
    return 1;
}

/* The value of one data identifier appended at out[at..] when it fits a response; the new
 * length either way (past FCPID_ISOTP_MAX_PAYLOAD: the response would not fit). */
static uint32_t append(uint8_t *out, uint32_t at, const uint8_t *value, uint32_t length)
{
    for (uint32_t i = 0; i < length && at + i < FCPID_ISOTP_MAX_PAYLOAD; i++) {
        out[at + i] = value[i];
    }
    return at + length;
}

static uint32_t string_length(const char *text)
{
    uint32_t n = 0;
    while (text[n] != '\0') {
        n++;
    }
    return n;
}

static int32_t parameter_value(const fcpid_params_t *params, uint32_t did, int32_t *value)
{
#define FCPID_PARAMETER_CASE(number, field, offset, bytes, is_signed) \
    case number: *value = (int32_t)params->field; return 1;
    switch (did) {
        FCPID_PARAMETER_DIDS(FCPID_PARAMETER_CASE)
    default: return 0;
    }
#undef FCPID_PARAMETER_CASE
}

static int32_t counters_value(const fcpid_uds_drive_t *drive, uint32_t did, uint8_t *value)
{
    const fcpid_counters_t *c = &drive->counters;
    if (did == FCPID_DID_FRAME_COUNTERS) {
        wr_be32(value, c->received);
        wr_be32(value + 4, c->rejected_length);
        wr_be32(value + 8, c->rejected_id);
        wr_be32(value + 12, c->rejected_service);
        wr_be32(value + 16, drive->isotp != 0 ? fcpid_isotp_errors(drive->isotp) : 0u);
        return 20;
    }
    if (did == FCPID_DID_TICK_COUNTERS) {
        wr_be32(value, c->ticks);
        wr_be32(value + 4, c->missed_sensor);
        wr_be32(value + 8, c->missed_sync);
        return 12;
    }
    for (uint32_t i = 0; i < c->fault_count && i < FCPID_FAULT_LOG_SIZE; i++) {
        wr_be32(value + 8u * i, c->fault_codes[i]);
        wr_be32(value + 8u * i + 4u, c->fault_ticks[i]);
    }
    return 8 * (int32_t)(c->fault_count < FCPID_FAULT_LOG_SIZE ? c->fault_count
                                                                : FCPID_FAULT_LOG_SIZE);
}

/* One data identifier's value into value[] (at most 8 * FCPID_FAULT_LOG_SIZE bytes but for
 * the strings and the header, which are pointed at); its length, or a refusal. */
static int32_t read_did(const fcpid_uds_drive_t *drive, uint32_t did, uint8_t *value,
                        const uint8_t **pointed)
{
    int32_t parameter;
    *pointed = 0;
    switch (did) {
    case FCPID_DID_PART_NUMBER: *pointed = (const uint8_t *)"FCPID-AXIS"; return 10;
    case FCPID_DID_SERIAL_NUMBER:
        *pointed = (const uint8_t *)drive->serial_number;
        return (int32_t)string_length(drive->serial_number);
    case FCPID_DID_FIRMWARE_VERSION:
        *pointed = (const uint8_t *)drive->firmware_version;
        return (int32_t)string_length(drive->firmware_version);
    case FCPID_DID_IMAGE_HEADER:
        *pointed = drive->image_bytes;
        return (int32_t)FCPID_HEADER_SIZE;
    case FCPID_DID_HARDWARE_ID: wr_be16(value, drive->image->header.hardware_id); return 2;
    case FCPID_DID_NODE_ID: value[0] = drive->node_id; return 1;
    case FCPID_DID_IMAGE_FORMAT_VERSION: wr_be16(value, FCPID_FORMAT_VERSION); return 2;
    case FCPID_DID_ACTIVE_IMAGE_CRC: wr_be32(value, drive->image->crc32); return 4;
    case FCPID_DID_BOOT_STATE: value[0] = drive->boot_slot; value[1] = drive->trial; return 2;
    case FCPID_DID_FAULT_LOG:
    case FCPID_DID_FRAME_COUNTERS:
    case FCPID_DID_TICK_COUNTERS: return counters_value(drive, did, value);
    case FCPID_DID_ENCODER_RESOLUTION: wr_be32(value, drive->encoder_counts_per_rev); return 4;
    case FCPID_DID_WATCHDOG_TICKS: wr_be16(value, drive->watchdog_ticks); return 2;
    case FCPID_DID_TELEMETRY_DIVIDER: wr_be16(value, drive->telemetry_divider); return 2;
    case FCPID_DID_MOTION_THRESHOLD:
        wr_be32(value, (uint32_t)drive->motion_threshold_q31);
        return 4;
    case FCPID_DID_TELEMETRY_FRAMES: value[0] = drive->telemetry_mask; return 1;
    case FCPID_DID_DRIVE_STATE: value[0] = drive->state; return 1;
    default:
        if (parameter_value(&drive->image->params, did, &parameter)) {
            wr_be32(value, (uint32_t)parameter);
            return 4;
        }
        return REFUSE(FCPID_NRC_REQUEST_OUT_OF_RANGE);
    }
}

/* Every identifier is read, so that an unknown one refuses the request even after the
 * response has grown past what it may hold (services.py checks the size last). */
static int32_t read_data(const fcpid_uds_t *server, const uint8_t *request, uint32_t length,
                         uint8_t *response)
{
    uint8_t value[8u * FCPID_FAULT_LOG_SIZE];
    uint32_t at = 1;
    if (length < 3u || (length - 1u) % 2u != 0u) {
        return REFUSE(FCPID_NRC_INCORRECT_LENGTH);
    }
    response[0] = 0x62u;
    for (uint32_t i = 1; i < length; i += 2u) {
        const uint8_t *pointed;
        int32_t size = read_did(server->drive, ((uint32_t)request[i] << 8) | request[i + 1u],
                                value, &pointed);
        if (size < 0) {
            return size;
        }
        at = append(response, at, request + i, 2u);
        at = append(response, at, pointed != 0 ? pointed : value, (uint32_t)size);
    }
    if (at > FCPID_ISOTP_MAX_PAYLOAD) {
        return REFUSE(FCPID_NRC_INCORRECT_LENGTH);
    }
    return (int32_t)at;
}


static uint32_t rd_be16(const uint8_t *p) { return ((uint32_t)p[0] << 8) | p[1]; }

/* What a write of the drive's settings needs: a non-default session, security access, and
 * the axis not enabled. */
static int32_t require_unlocked_at_rest(const fcpid_uds_t *server)
{
    if (server->session == FCPID_SESSION_DEFAULT) {
        return REFUSE(FCPID_NRC_SERVICE_NOT_SUPPORTED_IN_SESSION);
    }
    if (!server->unlocked) {
        return REFUSE(FCPID_NRC_SECURITY_ACCESS_DENIED);
    }
    if (server->drive->state == FCPID_STATE_OPERATION_ENABLED) {
        return REFUSE(FCPID_NRC_CONDITIONS_NOT_CORRECT);
    }
    return 0;
}

typedef struct parameter_wire {
    uint32_t offset, bytes;
    int32_t is_signed;
} parameter_wire_t;

static int32_t parameter_wire(uint32_t did, parameter_wire_t *wire)
{
#define FCPID_PARAMETER_WIRE(number, field, off, size, sign) \
    case number: wire->offset = off; wire->bytes = size; wire->is_signed = sign; return 1;
    switch (did) {
        FCPID_PARAMETER_DIDS(FCPID_PARAMETER_WIRE)
    default: return 0;
    }
#undef FCPID_PARAMETER_WIRE
}

/* Where the PARAMS section's payload starts in an image (0: not found; the image parsed). */
static uint32_t params_offset(const uint8_t *bytes, uint32_t length)
{
    uint32_t at = FCPID_HEADER_SIZE;
    while (at + FCPID_SECTION_HEADER_SIZE <= length) {
        uint32_t kind = fcpid_rd_u16(bytes + at + FCPID_SECTION_HEADER_OFF_KIND);
        uint32_t size = fcpid_rd_u32(bytes + at + FCPID_SECTION_HEADER_OFF_LENGTH);
        at += FCPID_SECTION_HEADER_SIZE;
        if (kind == FCPID_SECTION_PARAMS) {
            return at;
        }
        if (size > length - at) {
            return 0;
        }
        at += size;
    }
    return 0;
}

/* A parameter outside its field's wire type is out of range (the Python image's encoder
 * refuses it as a value, ImageValueError, as its rules refuse one inside). */
static int32_t out_of_wire(const parameter_wire_t *wire, int32_t value)
{
    int64_t low = wire->is_signed ? -((int64_t)1 << (8u * wire->bytes - 1u)) : 0;
    int64_t high = wire->is_signed ? ((int64_t)1 << (8u * wire->bytes - 1u)) - 1
                                   : ((int64_t)1 << (8u * wire->bytes)) - 1;
    return value >= low && value <= high ? 0 : REFUSE(FCPID_NRC_REQUEST_OUT_OF_RANGE);
}

/* The running image with one parameter changed, checked as a flashed image is: a new image
 * in RAM (its CRC recomputed) that runs from the next tick, or a refusal that changes
 * nothing. */
static int32_t set_parameter(fcpid_uds_t *server, uint32_t did, int32_t value)
{
    fcpid_uds_drive_t *drive = server->drive;
    parameter_wire_t wire;
    fcpid_image_t candidate;
    uint32_t length = drive->image->header.image_length, at;
    int32_t refused;
    if (!parameter_wire(did, &wire) || did == FCPID_DID_PARAMETER_BASE + 0x01u) {
        return REFUSE(FCPID_NRC_REQUEST_OUT_OF_RANGE); /* lut_points is layout, not tunable */
    }
    refused = out_of_wire(&wire, value);
    if (refused != 0) {
        return refused;
    }
    if (drive->image_ram == 0 || length > FCPID_SLOT_SIZE) {
        return REFUSE(FCPID_NRC_CONDITIONS_NOT_CORRECT);
    }
    if (drive->image_bytes != drive->image_ram) {
        for (uint32_t i = 0; i < length; i++) {
            drive->image_ram[i] = drive->image_bytes[i];
        }
    }
    at = params_offset(drive->image_ram, length);
    if (at == 0u || at + wire.offset + wire.bytes > length - FCPID_CRC_SIZE) {
        return REFUSE(FCPID_NRC_CONDITIONS_NOT_CORRECT);
    }
    {
        uint8_t saved[4 + FCPID_CRC_SIZE];
        uint8_t *field = drive->image_ram + at + wire.offset;
        uint8_t *crc = drive->image_ram + length - FCPID_CRC_SIZE;
        for (uint32_t i = 0; i < wire.bytes; i++) {
            saved[i] = field[i];
            field[i] = (uint8_t)((uint32_t)value >> (8u * i));
        }
        for (uint32_t i = 0; i < FCPID_CRC_SIZE; i++) {
            saved[4u + i] = crc[i];
        }
        {
            uint32_t sum = fcpid_image_crc32(drive->image_ram, length - FCPID_CRC_SIZE);
            for (uint32_t i = 0; i < FCPID_CRC_SIZE; i++) {
                crc[i] = (uint8_t)(sum >> (8u * i));
            }
        }
        if (fcpid_image_parse(drive->image_ram, length, &candidate) != FCPID_IMAGE_OK) {
            for (uint32_t i = 0; i < wire.bytes; i++) {
                field[i] = saved[i];
            }
            for (uint32_t i = 0; i < FCPID_CRC_SIZE; i++) {
                crc[i] = saved[4u + i];
            }
            return REFUSE(FCPID_NRC_REQUEST_OUT_OF_RANGE);
        }
    }
    *drive->image = candidate;
    drive->image_bytes = drive->image_ram;
    if (drive->image_changed != 0) {
        drive->image_changed(drive->context);
    }
    return 0;
}

static int32_t write_setting(fcpid_uds_t *server, uint32_t did, const uint8_t *data,
                             uint32_t size)
{
    fcpid_uds_drive_t *drive = server->drive;
    if (did == FCPID_DID_WATCHDOG_TICKS || did == FCPID_DID_TELEMETRY_DIVIDER) {
        uint32_t value;
        if (size != 2u) {
            return REFUSE(FCPID_NRC_INCORRECT_LENGTH);
        }
        value = rd_be16(data);
        if (did == FCPID_DID_WATCHDOG_TICKS) {
            /* how long the drive holds its torque without SYNC: as guarded as a parameter */
            int32_t refused = require_unlocked_at_rest(server);
            if (refused != 0) {
                return refused;
            }
            if (value < 1u || value > 10000u) {
                return REFUSE(FCPID_NRC_REQUEST_OUT_OF_RANGE);
            }
            drive->watchdog_ticks = (uint16_t)value;
            return 0;
        }
        drive->telemetry_divider = (uint16_t)value;
    } else if (did == FCPID_DID_TELEMETRY_FRAMES) {
        if (size != 1u) {
            return REFUSE(FCPID_NRC_INCORRECT_LENGTH);
        }
        if (data[0] > FCPID_TELEMETRY_ALL) {
            return REFUSE(FCPID_NRC_REQUEST_OUT_OF_RANGE);
        }
        drive->telemetry_mask = data[0];
    } else {
        int32_t value;
        if (size != 4u) {
            return REFUSE(FCPID_NRC_INCORRECT_LENGTH);
        }
        value = (int32_t)rd_be32(data);
        if (value <= 0) {
            return REFUSE(FCPID_NRC_REQUEST_OUT_OF_RANGE);
        }
        drive->motion_threshold_q31 = value;
        return 0;
    }
    if (drive->telemetry_changed != 0) {
        drive->telemetry_changed(drive->context);
    }
    return 0;
}

static int32_t write_data(fcpid_uds_t *server, const uint8_t *request, uint32_t length,
                          uint8_t *response)
{
    uint32_t did;
    int32_t refused, parameter;
    if (length < 4u) {
        return REFUSE(FCPID_NRC_INCORRECT_LENGTH);
    }
    did = rd_be16(request + 1);
    if (did == FCPID_DID_WATCHDOG_TICKS || did == FCPID_DID_TELEMETRY_DIVIDER
        || did == FCPID_DID_TELEMETRY_FRAMES || did == FCPID_DID_MOTION_THRESHOLD) {
        refused = write_setting(server, did, request + 3, length - 3u);
    } else if (!parameter_value(&server->drive->image->params, did, &parameter)) {
        refused = REFUSE(FCPID_NRC_REQUEST_OUT_OF_RANGE);
    } else if (length != 7u) {
        refused = REFUSE(FCPID_NRC_INCORRECT_LENGTH);
    } else {
        refused = require_unlocked_at_rest(server);
        if (refused == 0) {
            refused = set_parameter(server, did, (int32_t)rd_be32(request + 3));
        }
    }
    if (refused != 0) {
        return refused;
    }
    response[0] = 0x6Eu;
    response[1] = request[1];
    response[2] = request[2];
    return 3;
}

/* The count of the segments of a sequencer start, or a refusal; nothing is written: the
 * running or armed sequence keeps its steps until the start is accepted. */
static int32_t check_segments(const uint8_t *record, uint32_t length)
{
    uint32_t count;
    if (length == 0u || length % FCPID_UDS_SEGMENT_SIZE != 0u) {
        return REFUSE(FCPID_NRC_INCORRECT_LENGTH);
    }
    count = length / FCPID_UDS_SEGMENT_SIZE;
    if (count > FCPID_UDS_MAX_SEGMENTS) {
        return REFUSE(FCPID_NRC_REQUEST_OUT_OF_RANGE);
    }
    for (uint32_t i = 0; i < count; i++) {
        const uint8_t *segment = record + i * FCPID_UDS_SEGMENT_SIZE;
        uint32_t mode = segment[0], flags = segment[1], duration = rd_be32(segment + 2);
        if (mode > FCPID_MODE_TORQUE || duration < 1u || duration > FCPID_UDS_MAX_SEGMENT_TICKS
            || (flags & ~1u) != 0u) {
            return REFUSE(FCPID_NRC_REQUEST_OUT_OF_RANGE);
        }
    }
    return (int32_t)count;
}

/* An accepted start's segments into the drive's steps. */
static void store_segments(fcpid_uds_drive_t *drive, const uint8_t *record, uint32_t count)
{
    for (uint32_t i = 0; i < count; i++) {
        const uint8_t *segment = record + i * FCPID_UDS_SEGMENT_SIZE;
        drive->steps[i].mode = segment[0];
        drive->steps[i].duration_ticks = (int32_t)rd_be32(segment + 2);
        drive->steps[i].start = (int32_t)rd_be32(segment + 6);
        drive->steps[i].end = (int32_t)rd_be32(segment + 10);
        drive->steps[i].stop_on_motion = segment[1] & 1u;
    }
}

static int32_t sequencer_routine(fcpid_uds_t *server, uint32_t routine, uint8_t control,
                                 const uint8_t *record, uint32_t length, uint8_t *response)
{
    fcpid_uds_drive_t *drive = server->drive;
    fcpid_sequencer_t *seq = &drive->sequencer;
    if (control == FCPID_ROUTINE_START) {
        uint32_t at_tick = 0;
        int32_t count;
        if (routine == FCPID_ROUTINE_ID_SEQUENCER_AT) {
            if (length < 2u) {
                return REFUSE(FCPID_NRC_INCORRECT_LENGTH);
            }
            at_tick = rd_be16(record);
            record += 2;
            length -= 2u;
        }
        count = check_segments(record, length);
        if (count < 0) {
            return count;
        }
        if (drive->state != FCPID_STATE_OPERATION_ENABLED) {
            return REFUSE(FCPID_NRC_CONDITIONS_NOT_CORRECT);
        }
        if (routine == FCPID_ROUTINE_ID_SEQUENCER_AT) {
            uint32_t ahead = (at_tick - drive->sync_tick) & 0xFFFFu;
            if (ahead < 1u || ahead > FCPID_UDS_ARM_HORIZON_TICKS) {
                return REFUSE(FCPID_NRC_REQUEST_OUT_OF_RANGE); /* already past, or too far */
            }
        }
        store_segments(drive, record, (uint32_t)count);
        if (routine == FCPID_ROUTINE_ID_SEQUENCER) {
            fcpid_sequencer_start(seq, drive->steps, count, drive->theta != 0 ? *drive->theta : 0,
                                  drive->counters.ticks);
        } else {
            fcpid_sequencer_arm(seq, drive->steps, count, at_tick);
        }
        response[4] = (uint8_t)seq->state;
        return 5;
    }
    if (length != 0u) {
        return REFUSE(FCPID_NRC_INCORRECT_LENGTH);
    }
    if (control == FCPID_ROUTINE_STOP) {
        fcpid_sequencer_abort(seq);
        response[4] = (uint8_t)seq->state;
        return 5;
    }
    response[4] = (uint8_t)seq->state;
    response[5] = (uint8_t)seq->index;
    response[6] = (uint8_t)seq->step_count;
    wr_be32(response + 7, seq->ticks_run);
    wr_be32(response + 11, seq->first_tick);
    return 15;
}

static int32_t clear_fault_log(fcpid_uds_t *server, uint8_t control, uint32_t length,
                               uint8_t *response)
{
    if (control != FCPID_ROUTINE_START) {
        return REFUSE(FCPID_NRC_SUB_FUNCTION_NOT_SUPPORTED);
    }
    if (length != 0u) {
        return REFUSE(FCPID_NRC_INCORRECT_LENGTH);
    }
    if (server->session == FCPID_SESSION_DEFAULT) { /* the fault log is evidence: key-guarded */
        return REFUSE(FCPID_NRC_SERVICE_NOT_SUPPORTED_IN_SESSION);
    }
    if (!server->unlocked) {
        return REFUSE(FCPID_NRC_SECURITY_ACCESS_DENIED);
    }
    server->drive->counters.fault_count = 0;
    response[4] = 0x00u;
    return 5;
}

static int32_t is_programming_request(const uint8_t *request, uint32_t length)
{
    uint32_t routine;
    if (request[0] == FCPID_SID_REQUEST_DOWNLOAD || request[0] == FCPID_SID_TRANSFER_DATA
        || request[0] == FCPID_SID_REQUEST_TRANSFER_EXIT) {
        return 1;
    }
    if (request[0] != FCPID_SID_ROUTINE_CONTROL || length < 4u) {
        return 0;
    }
    routine = ((uint32_t)request[2] << 8) | request[3];
    return routine == FCPID_ROUTINE_ID_ERASE_SLOT || routine == FCPID_ROUTINE_ID_CHECK_SLOT;
}

static int32_t dispatch(fcpid_uds_t *server, const uint8_t *request, uint32_t length,
                        int64_t now_ns, uint8_t *response)
{
    switch (request[0]) {
    case FCPID_SID_DIAGNOSTIC_SESSION_CONTROL:
        return session_control(server, request, length, response);
    case FCPID_SID_ECU_RESET: return ecu_reset(server, request, length, response);
    case FCPID_SID_READ_DATA_BY_IDENTIFIER: return read_data(server, request, length, response);
    case FCPID_SID_WRITE_DATA_BY_IDENTIFIER:
        return write_data(server, request, length, response);
    case FCPID_SID_SECURITY_ACCESS:
        return security_access(server, request, length, now_ns, response);
    case FCPID_SID_ROUTINE_CONTROL: return routine_control(server, request, length, response);
    case FCPID_SID_TESTER_PRESENT: return tester_present(request, length, response);
    case FCPID_SID_REQUEST_DOWNLOAD: return request_download(server, request, length, response);
    case FCPID_SID_TRANSFER_DATA: return transfer_data(server, request, length, response);
    case FCPID_SID_REQUEST_TRANSFER_EXIT: return transfer_exit(server, length, response);
    default: return REFUSE(FCPID_NRC_SERVICE_NOT_SUPPORTED);
    }
}

uint32_t fcpid_uds_handle(fcpid_uds_t *server, const uint8_t *request, uint32_t length,
                          int64_t now_ns, uint8_t *response)
{
    int32_t result;
    server->last_request_ns = now_ns;
    if (length == 0u) {
        server->drive->counters.rejected_service++;
        return 0;
    }
    result = dispatch(server, request, length, now_ns, response);
    if (result >= 0) {
        return (uint32_t)result;
    }
    server->drive->counters.rejected_service++;
    if (is_programming_request(request, length)) {
        /* a refused step ends the deployment it belonged to: whoever goes on starts again
           from the seed */
        relock(server);
    }
    response[0] = FCPID_UDS_NEGATIVE_RESPONSE;
    response[1] = request[0];
    response[2] = (uint8_t)(-result);
    return 3;
}
