/* fcpid_image.c: the image parser and verifier, check for check as protocol/image/.
 *
 * The order of the checks is the Python's, so a defective image gets the same refusal class
 * from both: a short buffer, a header that declares more bytes than present or a signature
 * trailer cut short is TRUNCATED; a flipped bit in the image proper is caught by the header
 * CRC or the image CRC (CRC); a well-formed image of another format version is VERSION;
 * declared lengths that disagree and a malformed trailer are LAYOUT; values the tick cannot
 * run with are VALUE. The trailer lies outside both CRCs: its form is checked here, its
 * signature by the bootloader (see fcpid.h). Every length is checked before the bytes it covers are read,
 * and no sum of lengths can wrap (comparisons are written as differences from what is left).
 * Layout, offsets and constants come from fcpid_format.h, generated from protocol/image/.
 */
#include "fcpid.h"

/* CRC-32, reflected polynomial 0xEDB88320 (IEEE 802.3, zlib), four bits a step: a 64-byte
 * table instead of 1 KiB, which is fast enough for an image verified once at boot. */
static const uint32_t crc_nibble[16] = {
    0x00000000u, 0x1DB71064u, 0x3B6E20C8u, 0x26D930ACu, 0x76DC4190u, 0x6B6B51F4u,
    0x4DB26158u, 0x5005713Cu, 0xEDB88320u, 0xF00F9344u, 0xD6D6A3E8u, 0xCB61B38Cu,
    0x9B64C2B0u, 0x86D3D2D4u, 0xA00AE278u, 0xBDBDF21Cu,
};

uint32_t fcpid_crc32_continue(uint32_t crc, const uint8_t *data, uint32_t length)
{
    uint32_t i;
    crc = ~crc;
    for (i = 0; i < length; i++) {
        crc ^= data[i];
        crc = (crc >> 4) ^ crc_nibble[crc & 0x0Fu];
        crc = (crc >> 4) ^ crc_nibble[crc & 0x0Fu];
    }
    return ~crc;
}

uint32_t fcpid_crc32(const uint8_t *data, uint32_t length)
{
    return fcpid_crc32_continue(0u, data, length);
}

uint32_t fcpid_image_crc32(const uint8_t *data, uint32_t length)
{
    /* The header CRC field stays out: a CRC over a block followed by that block's own CRC is
     * one constant for every block, so it would not see a single header field. */
    uint32_t crc = fcpid_crc32(data, length < FCPID_HEADER_OFF_HEADER_CRC32
                                         ? length : FCPID_HEADER_OFF_HEADER_CRC32);
    if (length > FCPID_HEADER_SIZE) {
        crc = fcpid_crc32_continue(crc, data + FCPID_HEADER_SIZE, length - FCPID_HEADER_SIZE);
    }
    return crc;
}

const char *fcpid_image_status_name(int32_t status)
{
    static const char *const names[] = FCPID_IMAGE_STATUS_NAMES;
    if (status < 0 || (uint32_t)status >= sizeof names / sizeof names[0]) {
        return "?";
    }
    return names[status];
}

int32_t fcpid_image_parse_header(const uint8_t *data, uint32_t length, fcpid_header_t *h)
{
    if (length < FCPID_HEADER_SIZE) {
        return FCPID_IMAGE_TRUNCATED;
    }
    fcpid_decode_header(data, h);
    if (fcpid_crc32(data, FCPID_HEADER_OFF_HEADER_CRC32) != h->header_crc32) {
        return FCPID_IMAGE_CRC;
    }
    if (h->magic[0] != FCPID_MAGIC_0 || h->magic[1] != FCPID_MAGIC_1
        || h->magic[2] != FCPID_MAGIC_2 || h->magic[3] != FCPID_MAGIC_3) {
        return FCPID_IMAGE_MAGIC;
    }
    if (h->format_version != FCPID_FORMAT_VERSION) {
        return FCPID_IMAGE_VERSION;
    }
    if (h->header_size != FCPID_HEADER_SIZE) {
        return FCPID_IMAGE_LAYOUT;
    }
    if (h->period_ns == 0 || h->speed_fs_urad_s == 0 || h->torque_fs_unm == 0) {
        return FCPID_IMAGE_VALUE;
    }
    return FCPID_IMAGE_OK;
}

/* validate_coefficients of protocol/image/: 1 when the tick can run with these values. */
static int direction_ok(const fcpid_direction_t *d)
{
    return 0 <= d->f_k_q15 && d->f_k_q15 <= d->f_max_q15 && d->m_v_q23 >= 0
        && d->lut_inv_step > 0 && d->lut_inv_shift <= 62u && d->presliding_k_q23 >= 0;
}

static int magnitudes_ok(const uint8_t *table, uint32_t points)
{
    uint32_t i;
    for (i = 0; i < points; i++) {
        if (fcpid_rd_i16(table + 2u * i) < 0) {
            return 0; /* tables are magnitudes; a fraction above 1.0 cannot be held in Q15 */
        }
    }
    return 1;
}

/* One "&& c->field >= 0" per coefficient whose rule is non-negative (fcpid_format.h). */
#define NON_NEGATIVE_OK(name) && c->name >= 0

static int coefficients_ok(const fcpid_params_t *c, const fcpid_image_t *img)
{
    uint32_t n = c->lut_points;
    return (c->flags & ~FCPID_FLAGS_KNOWN) == 0u
        && c->torque_limit_q31 > 0 && c->speed_limit_q31 > 0
        && c->deriv_beta_q31 > 0 && c->gq_beta_q31 > 0
        && 0 <= c->lambda1_q31 && c->lambda1_q31 < c->lambda2_q31
        && (INT32_C(1) << 16) <= c->t_yh_min_q16 && c->t_yh_min_q16 <= c->t_yh_max_q16
        FCPID_PARAMS_NON_NEGATIVE(NON_NEGATIVE_OK)
        && direction_ok(&c->cw) && direction_ok(&c->ccw)
        && magnitudes_ok(img->stribeck_cw, n) && magnitudes_ok(img->stribeck_ccw, n)
        && magnitudes_ok(img->sigmoid, n) && magnitudes_ok(img->presliding_shape, n);
}

#undef NON_NEGATIVE_OK

/* validate_observer of protocol/image/: 1 when the tick can run this observer section.
 * Its layout must name states it has (at most FCPID_OBSERVER_MAX_STATES; every entry past
 * them zero, so the tick's loops over the first states see the whole model); with the
 * OBSERVER flag it needs two states or more and a bound in (0, 1]; its share of the derivative
 * gain is in [0, 1]. */
static int observer_ok(const fcpid_observer_t *o, uint32_t flags)
{
    const uint32_t m = FCPID_OBSERVER_MAX_STATES;
    const uint32_t n = o->states;
    uint32_t i, j;
    if (n > m) {
        return 0;
    }
    for (i = 0; i < m; i++) {
        for (j = 0; j < m; j++) {
            if ((i >= n || j >= n) && o->phi_q23[i * m + j] != 0) {
                return 0;
            }
        }
        if (i >= n && (o->gamma_prev_q23[i] != 0 || o->gamma_new_q23[i] != 0
                       || o->gain_q23[i] != 0 || o->rest_gain_q23[i] != 0)) {
            return 0;
        }
    }
    /* n <= 6 here, so the shift of the 8-bit mask is defined */
    if (((uint32_t)o->start_mask >> n) != 0u) {
        return 0; /* a state that starts at the gyro's reading but does not exist */
    }
    if (n != 0u && !(o->measured < n && o->disturbance < n && o->measured != o->disturbance)) {
        return 0;
    }
    if (o->bound_q31 < 0 || o->kd_share_q15 < 0 || o->kd_share_q15 > (1 << 15)) {
        return 0;
    }
    if ((flags & FCPID_FLAG_OBSERVER) && (n < 2u || o->bound_q31 == 0)) {
        return 0;
    }
    return 1;
}

/* The trailer's entry kinds, by position in FCPID_TLV_KINDS. */
#define FCPID_TLV_POSITION(name, type, size) TLV_AT_##name,
enum { FCPID_TLV_KINDS(FCPID_TLV_POSITION) TLV_KIND_COUNT };
#undef FCPID_TLV_POSITION

/* parse_trailer of protocol/image/, for its form only (the signature is verified by the
 * bootloader or protocol/signing.py, not here): the n bytes after the image CRC. A trailer
 * cut short is TRUNCATED; anything else malformed is LAYOUT. */
static int32_t parse_trailer(const uint8_t *t, uint32_t n, fcpid_image_t *out)
{
#define FCPID_TLV_TYPE(name, type, size) type,
#define FCPID_TLV_SIZE(name, type, size) size,
    static const uint16_t types[TLV_KIND_COUNT] = {FCPID_TLV_KINDS(FCPID_TLV_TYPE)};
    static const uint16_t sizes[TLV_KIND_COUNT] = {FCPID_TLV_KINDS(FCPID_TLV_SIZE)};
#undef FCPID_TLV_TYPE
#undef FCPID_TLV_SIZE
    const uint8_t *values[TLV_KIND_COUNT] = {0};
    uint32_t total, offset, k;
    out->trailer_size = 0;
    out->key_hash = 0;
    out->signature = 0;
    if (n == 0) {
        return FCPID_IMAGE_OK; /* unsigned */
    }
    if (n < FCPID_TRAILER_INFO_SIZE) {
        /* the start of a trailer's magic, cut short, or not a trailer at all */
        if (t[0] == (FCPID_TRAILER_MAGIC & 0xFFu)
            && (n < 2u || t[1] == (FCPID_TRAILER_MAGIC >> 8))) {
            return FCPID_IMAGE_TRUNCATED;
        }
        return FCPID_IMAGE_LAYOUT;
    }
    if (fcpid_rd_u16(t) != FCPID_TRAILER_MAGIC) {
        return FCPID_IMAGE_LAYOUT; /* bytes beyond the declared image length, not a trailer */
    }
    total = fcpid_rd_u16(t + 2);
    if (total < FCPID_TRAILER_INFO_SIZE) {
        return FCPID_IMAGE_LAYOUT;
    }
    if (total > n) {
        return FCPID_IMAGE_TRUNCATED;
    }
    if (total < n) {
        return FCPID_IMAGE_LAYOUT; /* bytes after the trailer */
    }
    offset = FCPID_TRAILER_INFO_SIZE;
    while (offset < total) {
        uint32_t type, size;
        if (total - offset < FCPID_TLV_HEADER_SIZE) {
            return FCPID_IMAGE_LAYOUT; /* an entry header runs past the trailer */
        }
        type = fcpid_rd_u16(t + offset);
        size = fcpid_rd_u16(t + offset + 2u);
        offset += FCPID_TLV_HEADER_SIZE;
        for (k = 0; k < TLV_KIND_COUNT; k++) {
            if (types[k] == type) {
                break;
            }
        }
        if (k == TLV_KIND_COUNT || values[k] != 0 || size != sizes[k]
            || size > total - offset) {
            return FCPID_IMAGE_LAYOUT; /* unknown, twice, wrong length, past the trailer */
        }
        values[k] = t + offset;
        offset += size;
    }
    if (values[TLV_AT_ED25519] != 0 && values[TLV_AT_KEYHASH] == 0) {
        return FCPID_IMAGE_LAYOUT; /* a signature without the key hash that names its key */
    }
    out->trailer_size = total;
    out->key_hash = values[TLV_AT_KEYHASH];
    out->signature = values[TLV_AT_ED25519];
    return FCPID_IMAGE_OK;
}

uint32_t fcpid_image_slot_length(const uint8_t *slot, uint32_t slot_size)
{
    uint32_t length;
    if (slot_size < FCPID_HEADER_OFF_IMAGE_LENGTH + 4u) {
        return slot_size;
    }
    length = fcpid_rd_u32(slot + FCPID_HEADER_OFF_IMAGE_LENGTH);
    if (length == 0u || length > slot_size) {
        return slot_size;
    }
    if (slot_size - length >= FCPID_TRAILER_INFO_SIZE
        && fcpid_rd_u16(slot + length) == FCPID_TRAILER_MAGIC
        && fcpid_rd_u16(slot + length + 2u) <= slot_size - length) {
        return length + fcpid_rd_u16(slot + length + 2u);
    }
    return length;
}

int32_t fcpid_image_parse(const uint8_t *data, uint32_t length, fcpid_image_t *out)
{
    const uint8_t *payload[FCPID_SECTION_KIND_LAST + 1u] = {0};
    uint32_t payload_length[FCPID_SECTION_KIND_LAST + 1u] = {0};
    const uint32_t all_kinds = ((1u << FCPID_SECTION_KIND_LAST) - 1u) << 1;
    const uint8_t *body;
    uint32_t image_length, body_length, offset = 0, seen = 0, k, lut_bytes;
    int32_t status = fcpid_image_parse_header(data, length, &out->header);
    if (status != FCPID_IMAGE_OK) {
        return status;
    }
    /* split_image: the image proper ends where the header says; a trailer may follow. */
    image_length = out->header.image_length;
    if (image_length > length) {
        return FCPID_IMAGE_TRUNCATED;
    }
    if (image_length < FCPID_HEADER_SIZE + FCPID_CRC_SIZE) {
        return FCPID_IMAGE_LAYOUT;
    }
    out->crc32 = fcpid_rd_u32(data + image_length - FCPID_CRC_SIZE);
    if (fcpid_image_crc32(data, image_length - FCPID_CRC_SIZE) != out->crc32) {
        return FCPID_IMAGE_CRC;
    }
    status = parse_trailer(data + image_length, length - image_length, out);
    if (status != FCPID_IMAGE_OK) {
        return status;
    }

    /* The section table: kind u16, length u32, payload; each kind exactly once. */
    body = data + FCPID_HEADER_SIZE;
    body_length = image_length - FCPID_HEADER_SIZE - FCPID_CRC_SIZE;
    for (k = 0; k < out->header.section_count; k++) {
        fcpid_section_header_t sh;
        if (body_length - offset < FCPID_SECTION_HEADER_SIZE) {
            return FCPID_IMAGE_LAYOUT; /* the section table runs past the end */
        }
        fcpid_decode_section_header(body + offset, &sh);
        offset += FCPID_SECTION_HEADER_SIZE;
        if (sh.length > body_length - offset) {
            return FCPID_IMAGE_LAYOUT; /* the section runs past the end */
        }
        if (sh.kind < 1u || sh.kind > FCPID_SECTION_KIND_LAST) {
            return FCPID_IMAGE_LAYOUT; /* unknown section kind */
        }
        if (seen & (1u << sh.kind)) {
            return FCPID_IMAGE_LAYOUT; /* a section appears twice */
        }
        seen |= 1u << sh.kind;
        payload[sh.kind] = body + offset;
        payload_length[sh.kind] = sh.length;
        offset += sh.length;
    }
    if (offset != body_length || seen != all_kinds) {
        return FCPID_IMAGE_LAYOUT; /* bytes after the last section, or missing sections */
    }
    if (payload_length[FCPID_SECTION_PARAMS] != FCPID_PARAMS_SIZE
        || payload_length[FCPID_SECTION_DESIGN] != FCPID_DESIGN_SIZE
        || payload_length[FCPID_SECTION_OBSERVER] != FCPID_OBSERVER_SIZE) {
        return FCPID_IMAGE_LAYOUT;
    }
    fcpid_decode_params(payload[FCPID_SECTION_PARAMS], &out->params);
    if (out->params.lut_points < 2u || out->params.lut_points > FCPID_MAX_LUT_POINTS) {
        return FCPID_IMAGE_VALUE;
    }
    lut_bytes = 2u * out->params.lut_points;
    if (payload_length[FCPID_SECTION_LUT_STRIBECK_CW] != lut_bytes
        || payload_length[FCPID_SECTION_LUT_STRIBECK_CCW] != lut_bytes
        || payload_length[FCPID_SECTION_LUT_SIGMOID] != lut_bytes
        || payload_length[FCPID_SECTION_LUT_PRESLIDING] != lut_bytes) {
        return FCPID_IMAGE_LAYOUT;
    }
    out->stribeck_cw = payload[FCPID_SECTION_LUT_STRIBECK_CW];
    out->stribeck_ccw = payload[FCPID_SECTION_LUT_STRIBECK_CCW];
    out->sigmoid = payload[FCPID_SECTION_LUT_SIGMOID];
    out->presliding_shape = payload[FCPID_SECTION_LUT_PRESLIDING];
    if (!coefficients_ok(&out->params, out)) {
        return FCPID_IMAGE_VALUE;
    }
    /* The observer section is checked after the coefficients, as parse_image does; both
     * refusals are VALUE, so the order only matters against the layout checks above. */
    fcpid_decode_observer(payload[FCPID_SECTION_OBSERVER], &out->observer);
    if (!observer_ok(&out->observer, out->params.flags)) {
        return FCPID_IMAGE_VALUE;
    }
    return FCPID_IMAGE_OK;
}
