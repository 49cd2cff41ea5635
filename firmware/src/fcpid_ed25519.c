/* fcpid_ed25519.c: Ed25519 signature verification (RFC 8032 section 5.1.7), as
 * fcpid_crypto.h states it. Field elements mod p = 2^255 - 19 are 16 signed limbs of 16 bits
 * (int64_t, so sums and differences need no carry before a multiplication); points are
 * extended twisted Edwards coordinates (X:Y:Z:T) added with the complete formula of Hisil,
 * Wong, Carter and Dawson (a = -1), which also doubles and takes small-order points. */
#include "fcpid_crypto.h"

/* The carries floor on a right shift of a negative limb, which C99 leaves
 * implementation-defined: refuse to build where the shift is not arithmetic. */
typedef char fcpid_ed25519_requires_arithmetic_right_shift[
    (INT64_C(-1) >> 1) == INT64_C(-1) ? 1 : -1];

typedef int64_t fe[16];

typedef struct point {
    fe x, y, z, t;
} point_t;

static const fe CURVE_2D = {0xf159, 0x26b2, 0x9b94, 0xebd6, 0xb156, 0x8283, 0x149a, 0x00e0,
                            0xd130, 0xeef3, 0x80f2, 0x198e, 0xfce7, 0x56df, 0xd9dc, 0x2406};
static const fe CURVE_D = {0x78a3, 0x1359, 0x4dca, 0x75eb, 0xd8ab, 0x4141, 0x0a4d, 0x0070,
                           0xe898, 0x7779, 0x4079, 0x8cc7, 0xfe73, 0x2b6f, 0x6cee, 0x5203};
static const fe SQRT_MINUS_1 = {0xa0b0, 0x4a0e, 0x1b27, 0xc4ee, 0xe478, 0xad2f, 0x1806,
                                0x2f43, 0xd7a7, 0x3dfb, 0x0099, 0x2b4d, 0xdf0b, 0x4fc1,
                                0x2480, 0x2b83};
static const point_t BASE = {
    {0xd51a, 0x8f25, 0x2d60, 0xc956, 0xa7b2, 0x9525, 0xc760, 0x692c, 0xdc5c, 0xfdd6, 0xe231,
     0xc0a4, 0x53fe, 0xcd6e, 0x36d3, 0x2169},
    {0x6658, 0x6666, 0x6666, 0x6666, 0x6666, 0x6666, 0x6666, 0x6666, 0x6666, 0x6666, 0x6666,
     0x6666, 0x6666, 0x6666, 0x6666, 0x6666},
    {1},
    {0xdda3, 0xa5b7, 0x8ab3, 0x6dde, 0x52f5, 0x7751, 0x9f80, 0x20f0, 0xe37d, 0x64ab, 0x4e8e,
     0x66ea, 0x7665, 0xd78b, 0x5f0f, 0x6787},
};
/* L = 2^252 + 27742317777372353535851937790883648493, the base point's order, as 32-bit
 * words, least significant first. */
static const uint32_t GROUP_ORDER[8] = {0x5cf5d3edu, 0x5812631au, 0xa2f79cd6u, 0x14def9deu,
                                        0u, 0u, 0u, 0x10000000u};

static void fe_copy(fe out, const fe a)
{
    for (unsigned i = 0; i < 16u; i++) {
        out[i] = a[i];
    }
}

static void fe_add(fe out, const fe a, const fe b)
{
    for (unsigned i = 0; i < 16u; i++) {
        out[i] = a[i] + b[i];
    }
}

static void fe_sub(fe out, const fe a, const fe b)
{
    for (unsigned i = 0; i < 16u; i++) {
        out[i] = a[i] - b[i];
    }
}

/* Limbs back to [0, 2^16) but limb 0, which takes the top carry times 38 (2^256 = 38 mod p). */
static void fe_carry(fe a)
{
    for (unsigned i = 0; i < 16u; i++) {
        int64_t carry = a[i] >> 16;
        a[i] -= carry * 65536;
        if (i < 15u) {
            a[i + 1u] += carry;
        } else {
            a[0] += 38 * carry;
        }
    }
}

static void fe_mul(fe out, const fe a, const fe b)
{
    int64_t product[31] = {0};
    for (unsigned i = 0; i < 16u; i++) {
        for (unsigned j = 0; j < 16u; j++) {
            product[i + j] += a[i] * b[j];
        }
    }
    for (unsigned i = 0; i < 15u; i++) {
        product[i] += 38 * product[i + 16u];
    }
    for (unsigned i = 0; i < 16u; i++) {
        out[i] = product[i];
    }
    fe_carry(out);
    fe_carry(out);
}

static void fe_square(fe out, const fe a) { fe_mul(out, a, a); }

/* a^(2^255 - 21) = 1/a (Fermat); 0 stays 0. */
static void fe_invert(fe out, const fe a)
{
    fe c;
    fe_copy(c, a);
    for (int bit = 253; bit >= 0; bit--) {
        fe_square(c, c);
        if (bit != 2 && bit != 4) {
            fe_mul(c, c, a);
        }
    }
    fe_copy(out, c);
}

/* a^((p - 5) / 8) = a^(2^252 - 3), the square root's exponent. */
static void fe_pow_p58(fe out, const fe a)
{
    fe c;
    fe_copy(c, a);
    for (int bit = 250; bit >= 0; bit--) {
        fe_square(c, c);
        if (bit != 1) {
            fe_mul(c, c, a);
        }
    }
    fe_copy(out, c);
}

/* The canonical 32-byte encoding (value fully reduced below p, little-endian). */
static void fe_encode(uint8_t out[32], const fe a)
{
    fe t, m;
    fe_copy(t, a);
    fe_carry(t);
    fe_carry(t);
    fe_carry(t); /* every limb in [0, 2^16) now: the value is below 2^256 < 3p */
    for (unsigned round = 0; round < 2u; round++) {
        m[0] = t[0] - 0xffed;
        for (unsigned i = 1; i < 15u; i++) {
            m[i] = t[i] - 0xffff - ((m[i - 1u] >> 16) & 1);
            m[i - 1u] &= 0xffff;
        }
        m[15] = t[15] - 0x7fff - ((m[14] >> 16) & 1);
        m[14] &= 0xffff;
        if (((m[15] >> 16) & 1) == 0) { /* no borrow: t >= p, keep t - p */
            fe_copy(t, m);
        }
    }
    for (unsigned i = 0; i < 16u; i++) {
        out[2u * i] = (uint8_t)(t[i] & 0xff);
        out[2u * i + 1u] = (uint8_t)((t[i] >> 8) & 0xff);
    }
}

/* 255 bits of a little-endian encoding (the top bit, x's sign, dropped; y >= p wraps). */
static void fe_decode(fe out, const uint8_t in[32])
{
    for (unsigned i = 0; i < 16u; i++) {
        out[i] = (int64_t)in[2u * i] + 256 * (int64_t)in[2u * i + 1u];
    }
    out[15] &= 0x7fff;
}

static int32_t fe_equal(const fe a, const fe b)
{
    uint8_t ea[32], eb[32];
    fe_encode(ea, a);
    fe_encode(eb, b);
    for (unsigned i = 0; i < 32u; i++) {
        if (ea[i] != eb[i]) {
            return 0;
        }
    }
    return 1;
}

static int32_t fe_is_odd(const fe a)
{
    uint8_t e[32];
    fe_encode(e, a);
    return e[0] & 1;
}

/* p += q (also for p == q). */
static void point_add(point_t *p, const point_t *q)
{
    fe a, b, c, d, e, f, g, h, u, v;
    fe_sub(u, p->y, p->x);
    fe_sub(v, q->y, q->x);
    fe_mul(a, u, v);
    fe_add(u, p->x, p->y);
    fe_add(v, q->x, q->y);
    fe_mul(b, u, v);
    fe_mul(c, p->t, q->t);
    fe_mul(c, c, CURVE_2D);
    fe_mul(d, p->z, q->z);
    fe_add(d, d, d);
    fe_sub(e, b, a);
    fe_sub(f, d, c);
    fe_add(g, d, c);
    fe_add(h, b, a);
    fe_mul(p->x, e, f);
    fe_mul(p->y, h, g);
    fe_mul(p->z, g, f);
    fe_mul(p->t, e, h);
}

static void point_encode(uint8_t out[32], const point_t *p)
{
    fe z_inverse, x, y;
    fe_invert(z_inverse, p->z);
    fe_mul(x, p->x, z_inverse);
    fe_mul(y, p->y, z_inverse);
    fe_encode(out, y);
    out[31] = (uint8_t)(out[31] ^ (fe_is_odd(x) << 7));
}

/* -A from A's encoding; 0 when no curve point has that y. x = sqrt((y^2 - 1)/(d y^2 + 1)),
 * computed as u v^3 (u v^7)^((p-5)/8) with u = y^2 - 1, v = d y^2 + 1 (RFC 8032 5.1.3). */
static int32_t point_decode_negated(point_t *p, const uint8_t in[32])
{
    static const fe one = {1};
    fe u, v, v3, check;
    fe_decode(p->y, in);
    fe_copy(p->z, one);
    fe_square(u, p->y);
    fe_mul(v, u, CURVE_D);
    fe_sub(u, u, p->z);
    fe_add(v, v, p->z);
    fe_square(v3, v);
    fe_mul(v3, v3, v);           /* v^3 */
    fe_square(p->x, v3);
    fe_mul(p->x, p->x, v);       /* v^7 */
    fe_mul(p->x, p->x, u);       /* u v^7 */
    fe_pow_p58(p->x, p->x);
    fe_mul(p->x, p->x, v3);
    fe_mul(p->x, p->x, u);       /* u v^3 (u v^7)^((p-5)/8) */
    fe_square(check, p->x);
    fe_mul(check, check, v);
    if (!fe_equal(check, u)) {
        fe_mul(p->x, p->x, SQRT_MINUS_1);
        fe_square(check, p->x);
        fe_mul(check, check, v);
        if (!fe_equal(check, u)) {
            return 0;
        }
    }
    if (fe_is_odd(p->x) == (in[31] >> 7)) { /* the encoded sign is A's: take the other root */
        static const fe zero = {0};
        fe_sub(p->x, zero, p->x);
    }
    fe_mul(p->t, p->x, p->y);
    return 1;
}

/* out = the 512-bit little-endian number in mod L, one bit at a time (shift, subtract). */
static void reduce_mod_order(uint8_t out[32], const uint8_t in[64])
{
    uint32_t r[8] = {0};
    for (int bit = 511; bit >= 0; bit--) {
        uint32_t carry = (uint32_t)(in[bit >> 3] >> (bit & 7)) & 1u;
        for (unsigned i = 0; i < 8u; i++) { /* r = 2r + bit: below 2L < 2^254, no overflow */
            uint32_t next = r[i] >> 31;
            r[i] = (r[i] << 1) | carry;
            carry = next;
        }
        int32_t below = 0;
        for (int i = 7; i >= 0; i--) {
            if (r[i] != GROUP_ORDER[i]) {
                below = r[i] < GROUP_ORDER[i];
                break;
            }
        }
        if (!below) {
            uint32_t borrow = 0;
            for (unsigned i = 0; i < 8u; i++) {
                uint64_t difference = (uint64_t)r[i] - GROUP_ORDER[i] - borrow;
                r[i] = (uint32_t)difference;
                borrow = (uint32_t)(difference >> 63);
            }
        }
    }
    for (unsigned i = 0; i < 32u; i++) {
        out[i] = (uint8_t)(r[i / 4u] >> (8u * (i % 4u)));
    }
}

static int32_t scalar_below_order(const uint8_t s[32])
{
    for (int i = 7; i >= 0; i--) {
        uint32_t word = (uint32_t)s[4 * i] | ((uint32_t)s[4 * i + 1] << 8)
                        | ((uint32_t)s[4 * i + 2] << 16) | ((uint32_t)s[4 * i + 3] << 24);
        if (word != GROUP_ORDER[i]) {
            return word < GROUP_ORDER[i];
        }
    }
    return 0; /* S == L */
}

static uint32_t scalar_bit(const uint8_t s[32], unsigned bit)
{
    return (uint32_t)(s[bit >> 3] >> (bit & 7u)) & 1u;
}

int32_t fcpid_ed25519_verify(const uint8_t signature[FCPID_ED25519_SIGNATURE_BYTES],
                             const uint8_t *message, size_t message_length,
                             const uint8_t public_key[FCPID_ED25519_PUBLIC_KEY_BYTES])
{
    const uint8_t *r_encoded = signature, *s = signature + 32;
    point_t minus_a, base_minus_a, sum = {{0}, {1}, {1}, {0}};
    uint8_t digest[FCPID_SHA512_BYTES], k[32], encoded[32];
    fcpid_sha512_t h;

    if (!scalar_below_order(s) || !point_decode_negated(&minus_a, public_key)) {
        return 0;
    }
    fcpid_sha512_init(&h);
    fcpid_sha512_update(&h, r_encoded, 32);
    fcpid_sha512_update(&h, public_key, FCPID_ED25519_PUBLIC_KEY_BYTES);
    fcpid_sha512_update(&h, message, message_length);
    fcpid_sha512_final(&h, digest);
    reduce_mod_order(k, digest);

    base_minus_a = BASE;
    point_add(&base_minus_a, &minus_a);
    for (int bit = 255; bit >= 0; bit--) { /* [S]B + [k](-A), both scalars at once */
        point_add(&sum, &sum);
        uint32_t which = scalar_bit(s, (unsigned)bit) | (scalar_bit(k, (unsigned)bit) << 1);
        if (which == 1u) {
            point_add(&sum, &BASE);
        } else if (which == 2u) {
            point_add(&sum, &minus_a);
        } else if (which == 3u) {
            point_add(&sum, &base_minus_a);
        }
    }
    point_encode(encoded, &sum);
    return fcpid_equal_constant_time(encoded, r_encoded, 32);
}
