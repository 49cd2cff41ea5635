/* fcpid_image.c: the image parser and verifier, check for check as protocol/image.py.
 *
 * The order of the checks is the Python's, so a defective image gets the same refusal class
 * from both: a short buffer or a header that declares more bytes than present is TRUNCATED;
 * a flipped bit is caught by the header CRC or the image CRC (CRC); a well-formed image of
 * another format version is VERSION; declared lengths that disagree are LAYOUT; values the
 * tick cannot run with are VALUE. Every length is checked before the bytes it covers are read,
 * and no sum of lengths can wrap (comparisons are written as differences from what is left).
 * Layout, offsets and constants come from fcpid_format.h, generated from protocol/image.py.
 */
#include "fcpid.h"

/* CRC-32, reflected polynomial 0xEDB88320 (IEEE 802.3, zlib), four bits a step: a 64-byte
 * table instead of 1 KiB, which is fast enough for an image verified once at boot. */
static const uint32_t crc_nibble[16] = {
    0x00000000u, 0x1DB71064u, 0x3B6E20C8u, 0x26D930ACu, 0x76DC4190u, 0x6B6B51F4u,
    0x4DB26158u, 0x5005713Cu, 0xEDB88320u, 0xF00F9344u, 0xD6D6A3E8u, 0xCB61B38Cu,
    0x9B64C2B0u, 0x86D3D2D4u, 0xA00AE278u, 0xBDBDF21Cu,
};

uint32_t fcpid_crc32(const uint8_t *data, uint32_t length)
{
    uint32_t crc = 0xFFFFFFFFu, i;
    for (i = 0; i < length; i++) {
        crc ^= data[i];
        crc = (crc >> 4) ^ crc_nibble[crc & 0x0Fu];
        crc = (crc >> 4) ^ crc_nibble[crc & 0x0Fu];
    }
    return ~crc;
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

/* validate_coefficients of protocol/image.py: 1 when the tick can run with these values. */
static int direction_ok(const fcpid_direction_t *d)
{
    return 0 <= d->f_k_q15 && d->f_k_q15 <= d->f_max_q15 && d->m_v_q23 >= 0
        && d->lut_inv_step > 0 && d->lut_inv_shift <= 62u;
}

static int magnitudes_ok(const uint8_t *table, uint32_t points)
{
    uint32_t i;
    for (i = 0; i < points; i++) {
        if (fcpid_rd_i16(table + 2u * i) < 0) {
            return 0; /* tables are magnitudes; a sigmoid above 1.0 cannot be held in Q15 */
        }
    }
    return 1;
}

static int coefficients_ok(const fcpid_params_t *c, const fcpid_image_t *img)
{
    uint32_t n = c->lut_points;
    return (c->flags & ~FCPID_FLAGS_KNOWN) == 0u
        && c->torque_limit_q31 > 0 && c->speed_limit_q31 > 0
        && c->deriv_beta_q31 > 0 && c->gq_beta_q31 > 0
        && 0 <= c->lambda1_q31 && c->lambda1_q31 < c->lambda2_q31
        && (INT32_C(1) << 16) <= c->t_yh_min_q16 && c->t_yh_min_q16 <= c->t_yh_max_q16
        && c->kp_q23 >= 0 && c->ki_t_q23 >= 0 && c->kd_t_q23 >= 0 && c->tau_g_t_q23 >= 0
        && c->a_g_q31 >= 0 && c->omega_g_q31 >= 0 && c->kpos_t_q31 >= 0
        && c->lambda_j_q16 >= 0
        && direction_ok(&c->cw) && direction_ok(&c->ccw)
        && magnitudes_ok(img->stribeck_cw, n) && magnitudes_ok(img->stribeck_ccw, n)
        && magnitudes_ok(img->sigmoid, n);
}

int32_t fcpid_image_parse(const uint8_t *data, uint32_t length, fcpid_image_t *out)
{
    const uint8_t *payload[FCPID_SECTION_KIND_LAST + 1u] = {0};
    uint32_t payload_length[FCPID_SECTION_KIND_LAST + 1u] = {0};
    const uint32_t all_kinds = ((1u << FCPID_SECTION_KIND_LAST) - 1u) << 1;
    const uint8_t *body;
    uint32_t body_length, offset = 0, seen = 0, k, lut_bytes;
    int32_t status = fcpid_image_parse_header(data, length, &out->header);
    if (status != FCPID_IMAGE_OK) {
        return status;
    }
    if (out->header.image_length > length) {
        return FCPID_IMAGE_TRUNCATED;
    }
    if (out->header.image_length < length) {
        return FCPID_IMAGE_LAYOUT; /* bytes beyond the declared image length */
    }
    if (length < FCPID_HEADER_SIZE + FCPID_CRC_SIZE) {
        return FCPID_IMAGE_LAYOUT;
    }
    out->crc32 = fcpid_rd_u32(data + length - FCPID_CRC_SIZE);
    if (fcpid_crc32(data, length - FCPID_CRC_SIZE) != out->crc32) {
        return FCPID_IMAGE_CRC;
    }

    /* The section table: kind u16, length u32, payload; each kind exactly once. */
    body = data + FCPID_HEADER_SIZE;
    body_length = length - FCPID_HEADER_SIZE - FCPID_CRC_SIZE;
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
        || payload_length[FCPID_SECTION_DESIGN] != FCPID_DESIGN_SIZE) {
        return FCPID_IMAGE_LAYOUT;
    }
    fcpid_decode_params(payload[FCPID_SECTION_PARAMS], &out->params);
    if (out->params.lut_points < 2u || out->params.lut_points > FCPID_MAX_LUT_POINTS) {
        return FCPID_IMAGE_VALUE;
    }
    lut_bytes = 2u * out->params.lut_points;
    if (payload_length[FCPID_SECTION_LUT_STRIBECK_CW] != lut_bytes
        || payload_length[FCPID_SECTION_LUT_STRIBECK_CCW] != lut_bytes
        || payload_length[FCPID_SECTION_LUT_SIGMOID] != lut_bytes) {
        return FCPID_IMAGE_LAYOUT;
    }
    out->stribeck_cw = payload[FCPID_SECTION_LUT_STRIBECK_CW];
    out->stribeck_ccw = payload[FCPID_SECTION_LUT_STRIBECK_CCW];
    out->sigmoid = payload[FCPID_SECTION_LUT_SIGMOID];
    if (!coefficients_ok(&out->params, out)) {
        return FCPID_IMAGE_VALUE;
    }
    return FCPID_IMAGE_OK;
}
