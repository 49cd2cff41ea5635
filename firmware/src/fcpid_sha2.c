/* fcpid_sha2.c: SHA-256 and SHA-512 (FIPS 180-4) and HMAC-SHA256 (RFC 2104), streamed,
 * byte order independent of the target's (every word is assembled from bytes). */
#include "fcpid_crypto.h"

static const uint32_t SHA256_K[64] = {
    0x428a2f98u, 0x71374491u, 0xb5c0fbcfu, 0xe9b5dba5u, 0x3956c25bu, 0x59f111f1u,
    0x923f82a4u, 0xab1c5ed5u, 0xd807aa98u, 0x12835b01u, 0x243185beu, 0x550c7dc3u,
    0x72be5d74u, 0x80deb1feu, 0x9bdc06a7u, 0xc19bf174u, 0xe49b69c1u, 0xefbe4786u,
    0x0fc19dc6u, 0x240ca1ccu, 0x2de92c6fu, 0x4a7484aau, 0x5cb0a9dcu, 0x76f988dau,
    0x983e5152u, 0xa831c66du, 0xb00327c8u, 0xbf597fc7u, 0xc6e00bf3u, 0xd5a79147u,
    0x06ca6351u, 0x14292967u, 0x27b70a85u, 0x2e1b2138u, 0x4d2c6dfcu, 0x53380d13u,
    0x650a7354u, 0x766a0abbu, 0x81c2c92eu, 0x92722c85u, 0xa2bfe8a1u, 0xa81a664bu,
    0xc24b8b70u, 0xc76c51a3u, 0xd192e819u, 0xd6990624u, 0xf40e3585u, 0x106aa070u,
    0x19a4c116u, 0x1e376c08u, 0x2748774cu, 0x34b0bcb5u, 0x391c0cb3u, 0x4ed8aa4au,
    0x5b9cca4fu, 0x682e6ff3u, 0x748f82eeu, 0x78a5636fu, 0x84c87814u, 0x8cc70208u,
    0x90befffau, 0xa4506cebu, 0xbef9a3f7u, 0xc67178f2u,
};
static const uint32_t SHA256_IV[8] = {
    0x6a09e667u, 0xbb67ae85u, 0x3c6ef372u, 0xa54ff53au,
    0x510e527fu, 0x9b05688cu, 0x1f83d9abu, 0x5be0cd19u,
};
static const uint64_t SHA512_K[80] = {
    0x428a2f98d728ae22ull, 0x7137449123ef65cdull, 0xb5c0fbcfec4d3b2full,
    0xe9b5dba58189dbbcull, 0x3956c25bf348b538ull, 0x59f111f1b605d019ull,
    0x923f82a4af194f9bull, 0xab1c5ed5da6d8118ull, 0xd807aa98a3030242ull,
    0x12835b0145706fbeull, 0x243185be4ee4b28cull, 0x550c7dc3d5ffb4e2ull,
    0x72be5d74f27b896full, 0x80deb1fe3b1696b1ull, 0x9bdc06a725c71235ull,
    0xc19bf174cf692694ull, 0xe49b69c19ef14ad2ull, 0xefbe4786384f25e3ull,
    0x0fc19dc68b8cd5b5ull, 0x240ca1cc77ac9c65ull, 0x2de92c6f592b0275ull,
    0x4a7484aa6ea6e483ull, 0x5cb0a9dcbd41fbd4ull, 0x76f988da831153b5ull,
    0x983e5152ee66dfabull, 0xa831c66d2db43210ull, 0xb00327c898fb213full,
    0xbf597fc7beef0ee4ull, 0xc6e00bf33da88fc2ull, 0xd5a79147930aa725ull,
    0x06ca6351e003826full, 0x142929670a0e6e70ull, 0x27b70a8546d22ffcull,
    0x2e1b21385c26c926ull, 0x4d2c6dfc5ac42aedull, 0x53380d139d95b3dfull,
    0x650a73548baf63deull, 0x766a0abb3c77b2a8ull, 0x81c2c92e47edaee6ull,
    0x92722c851482353bull, 0xa2bfe8a14cf10364ull, 0xa81a664bbc423001ull,
    0xc24b8b70d0f89791ull, 0xc76c51a30654be30ull, 0xd192e819d6ef5218ull,
    0xd69906245565a910ull, 0xf40e35855771202aull, 0x106aa07032bbd1b8ull,
    0x19a4c116b8d2d0c8ull, 0x1e376c085141ab53ull, 0x2748774cdf8eeb99ull,
    0x34b0bcb5e19b48a8ull, 0x391c0cb3c5c95a63ull, 0x4ed8aa4ae3418acbull,
    0x5b9cca4f7763e373ull, 0x682e6ff3d6b2b8a3ull, 0x748f82ee5defb2fcull,
    0x78a5636f43172f60ull, 0x84c87814a1f0ab72ull, 0x8cc702081a6439ecull,
    0x90befffa23631e28ull, 0xa4506cebde82bde9ull, 0xbef9a3f7b2c67915ull,
    0xc67178f2e372532bull, 0xca273eceea26619cull, 0xd186b8c721c0c207ull,
    0xeada7dd6cde0eb1eull, 0xf57d4f7fee6ed178ull, 0x06f067aa72176fbaull,
    0x0a637dc5a2c898a6ull, 0x113f9804bef90daeull, 0x1b710b35131c471bull,
    0x28db77f523047d84ull, 0x32caab7b40c72493ull, 0x3c9ebe0a15c9bebcull,
    0x431d67c49c100d4cull, 0x4cc5d4becb3e42b6ull, 0x597f299cfc657e2aull,
    0x5fcb6fab3ad6faecull, 0x6c44198c4a475817ull,
};
static const uint64_t SHA512_IV[8] = {
    0x6a09e667f3bcc908ull, 0xbb67ae8584caa73bull,
    0x3c6ef372fe94f82bull, 0xa54ff53a5f1d36f1ull,
    0x510e527fade682d1ull, 0x9b05688c2b3e6c1full,
    0x1f83d9abfb41bd6bull, 0x5be0cd19137e2179ull,
};

static uint32_t rotr32(uint32_t x, unsigned n) { return (x >> n) | (x << (32u - n)); }
static uint64_t rotr64(uint64_t x, unsigned n) { return (x >> n) | (x << (64u - n)); }

static uint32_t load_be32(const uint8_t *p)
{
    return ((uint32_t)p[0] << 24) | ((uint32_t)p[1] << 16) | ((uint32_t)p[2] << 8) | p[3];
}

static uint64_t load_be64(const uint8_t *p)
{
    return ((uint64_t)load_be32(p) << 32) | load_be32(p + 4);
}

static void store_be64(uint8_t *p, uint64_t v)
{
    for (unsigned i = 0; i < 8u; i++) {
        p[i] = (uint8_t)(v >> (56u - 8u * i));
    }
}

static void sha256_block(uint32_t state[8], const uint8_t block[FCPID_SHA256_BLOCK_BYTES])
{
    uint32_t w[64];
    for (unsigned t = 0; t < 16u; t++) {
        w[t] = load_be32(block + 4u * t);
    }
    for (unsigned t = 16; t < 64u; t++) {
        uint32_t s0 = rotr32(w[t - 15u], 7) ^ rotr32(w[t - 15u], 18) ^ (w[t - 15u] >> 3);
        uint32_t s1 = rotr32(w[t - 2u], 17) ^ rotr32(w[t - 2u], 19) ^ (w[t - 2u] >> 10);
        w[t] = w[t - 16u] + s0 + w[t - 7u] + s1;
    }
    uint32_t a = state[0], b = state[1], c = state[2], d = state[3];
    uint32_t e = state[4], f = state[5], g = state[6], h = state[7];
    for (unsigned t = 0; t < 64u; t++) {
        uint32_t t1 = h + (rotr32(e, 6) ^ rotr32(e, 11) ^ rotr32(e, 25)) + ((e & f) ^ (~e & g))
                      + SHA256_K[t] + w[t];
        uint32_t t2 = (rotr32(a, 2) ^ rotr32(a, 13) ^ rotr32(a, 22)) + ((a & b) ^ (a & c) ^ (b & c));
        h = g;
        g = f;
        f = e;
        e = d + t1;
        d = c;
        c = b;
        b = a;
        a = t1 + t2;
    }
    state[0] += a; state[1] += b; state[2] += c; state[3] += d;
    state[4] += e; state[5] += f; state[6] += g; state[7] += h;
}

static void sha512_block(uint64_t state[8], const uint8_t block[FCPID_SHA512_BLOCK_BYTES])
{
    uint64_t w[80];
    for (unsigned t = 0; t < 16u; t++) {
        w[t] = load_be64(block + 8u * t);
    }
    for (unsigned t = 16; t < 80u; t++) {
        uint64_t s0 = rotr64(w[t - 15u], 1) ^ rotr64(w[t - 15u], 8) ^ (w[t - 15u] >> 7);
        uint64_t s1 = rotr64(w[t - 2u], 19) ^ rotr64(w[t - 2u], 61) ^ (w[t - 2u] >> 6);
        w[t] = w[t - 16u] + s0 + w[t - 7u] + s1;
    }
    uint64_t a = state[0], b = state[1], c = state[2], d = state[3];
    uint64_t e = state[4], f = state[5], g = state[6], h = state[7];
    for (unsigned t = 0; t < 80u; t++) {
        uint64_t t1 = h + (rotr64(e, 14) ^ rotr64(e, 18) ^ rotr64(e, 41)) + ((e & f) ^ (~e & g))
                      + SHA512_K[t] + w[t];
        uint64_t t2 = (rotr64(a, 28) ^ rotr64(a, 34) ^ rotr64(a, 39)) + ((a & b) ^ (a & c) ^ (b & c));
        h = g;
        g = f;
        f = e;
        e = d + t1;
        d = c;
        c = b;
        b = a;
        a = t1 + t2;
    }
    state[0] += a; state[1] += b; state[2] += c; state[3] += d;
    state[4] += e; state[5] += f; state[6] += g; state[7] += h;
}

/* The streaming shared by both hashes: a block buffer compressed each time it fills, and
 * FIPS 180-4's padding (0x80, zeros, the length in bits big-endian at the block's end; the
 * length field is length_field bytes, of which only the last 8 are ever non-zero here). */
typedef void (*compress_t)(void *state, const uint8_t *block);

static void sha256_compress(void *state, const uint8_t *block)
{
    sha256_block((uint32_t *)state, block);
}

static void sha512_compress(void *state, const uint8_t *block)
{
    sha512_block((uint64_t *)state, block);
}

static void absorb(void *state, compress_t compress, uint8_t *block, uint32_t block_bytes,
                   uint32_t *fill, const uint8_t *data, size_t length)
{
    for (size_t i = 0; i < length; i++) {
        block[(*fill)++] = data[i];
        if (*fill == block_bytes) {
            compress(state, block);
            *fill = 0;
        }
    }
}

static void pad(void *state, compress_t compress, uint8_t *block, uint32_t block_bytes,
                uint32_t fill, uint32_t length_field, uint64_t length_bytes)
{
    block[fill++] = 0x80u;
    if (fill > block_bytes - length_field) {
        while (fill < block_bytes) {
            block[fill++] = 0;
        }
        compress(state, block);
        fill = 0;
    }
    while (fill < block_bytes - 8u) {
        block[fill++] = 0;
    }
    store_be64(block + block_bytes - 8u, length_bytes * 8u);
    compress(state, block);
}

void fcpid_sha256_init(fcpid_sha256_t *h)
{
    for (unsigned i = 0; i < 8u; i++) {
        h->state[i] = SHA256_IV[i];
    }
    h->length_bytes = 0;
    h->block_fill = 0;
}

void fcpid_sha256_update(fcpid_sha256_t *h, const uint8_t *data, size_t length)
{
    h->length_bytes += length;
    absorb(h->state, sha256_compress, h->block, FCPID_SHA256_BLOCK_BYTES, &h->block_fill,
           data, length);
}

void fcpid_sha256_final(fcpid_sha256_t *h, uint8_t digest[FCPID_SHA256_BYTES])
{
    pad(h->state, sha256_compress, h->block, FCPID_SHA256_BLOCK_BYTES, h->block_fill, 8u,
        h->length_bytes);
    for (unsigned i = 0; i < 8u; i++) {
        digest[4u * i] = (uint8_t)(h->state[i] >> 24);
        digest[4u * i + 1u] = (uint8_t)(h->state[i] >> 16);
        digest[4u * i + 2u] = (uint8_t)(h->state[i] >> 8);
        digest[4u * i + 3u] = (uint8_t)h->state[i];
    }
}

void fcpid_sha256(const uint8_t *data, size_t length, uint8_t digest[FCPID_SHA256_BYTES])
{
    fcpid_sha256_t h;
    fcpid_sha256_init(&h);
    fcpid_sha256_update(&h, data, length);
    fcpid_sha256_final(&h, digest);
}

void fcpid_sha512_init(fcpid_sha512_t *h)
{
    for (unsigned i = 0; i < 8u; i++) {
        h->state[i] = SHA512_IV[i];
    }
    h->length_bytes = 0;
    h->block_fill = 0;
}

void fcpid_sha512_update(fcpid_sha512_t *h, const uint8_t *data, size_t length)
{
    h->length_bytes += length;
    absorb(h->state, sha512_compress, h->block, FCPID_SHA512_BLOCK_BYTES, &h->block_fill,
           data, length);
}

void fcpid_sha512_final(fcpid_sha512_t *h, uint8_t digest[FCPID_SHA512_BYTES])
{
    pad(h->state, sha512_compress, h->block, FCPID_SHA512_BLOCK_BYTES, h->block_fill, 16u,
        h->length_bytes);
    for (unsigned i = 0; i < 8u; i++) {
        store_be64(digest + 8u * i, h->state[i]);
    }
}

void fcpid_sha512(const uint8_t *data, size_t length, uint8_t digest[FCPID_SHA512_BYTES])
{
    fcpid_sha512_t h;
    fcpid_sha512_init(&h);
    fcpid_sha512_update(&h, data, length);
    fcpid_sha512_final(&h, digest);
}

void fcpid_hmac_sha256(const uint8_t *key, size_t key_length, const uint8_t *message,
                       size_t message_length, uint8_t mac[FCPID_SHA256_BYTES])
{
    uint8_t pad[FCPID_SHA256_BLOCK_BYTES] = {0};
    uint8_t inner[FCPID_SHA256_BYTES];
    fcpid_sha256_t h;
    if (key_length > FCPID_SHA256_BLOCK_BYTES) {
        fcpid_sha256(key, key_length, pad);
    } else {
        for (size_t i = 0; i < key_length; i++) {
            pad[i] = key[i];
        }
    }
    for (unsigned i = 0; i < FCPID_SHA256_BLOCK_BYTES; i++) {
        pad[i] ^= 0x36u;
    }
    fcpid_sha256_init(&h);
    fcpid_sha256_update(&h, pad, sizeof pad);
    fcpid_sha256_update(&h, message, message_length);
    fcpid_sha256_final(&h, inner);
    for (unsigned i = 0; i < FCPID_SHA256_BLOCK_BYTES; i++) {
        pad[i] ^= 0x36u ^ 0x5cu; /* the inner pad becomes the outer one */
    }
    fcpid_sha256_init(&h);
    fcpid_sha256_update(&h, pad, sizeof pad);
    fcpid_sha256_update(&h, inner, sizeof inner);
    fcpid_sha256_final(&h, mac);
}

int32_t fcpid_equal_constant_time(const uint8_t *a, const uint8_t *b, size_t length)
{
    uint32_t difference = 0;
    for (size_t i = 0; i < length; i++) {
        difference |= (uint32_t)(a[i] ^ b[i]);
    }
    return (int32_t)(1u & ((difference - 1u) >> 8));
}
