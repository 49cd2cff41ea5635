/* fcpid_crypto.h: what the drive's bootloader and security access need, in C99 with no heap
 * and no library calls: SHA-256 and HMAC-SHA256 (FIPS 180-4, RFC 2104), SHA-512 (for
 * Ed25519's own hash) and Ed25519 signature verification (RFC 8032 section 5.1.7).
 *
 * Verification is the one protocol/signing.py relies on (the `cryptography` package's):
 * S must be below the group order L, the public key must decode to a curve point (its y taken
 * modulo p), and the check is the cofactorless one, encode([S]B - [k]A) == R byte for byte,
 * with k = SHA-512(R || A || M) mod L. Verification handles public data only, so it runs in
 * variable time.
 */
#ifndef FCPID_CRYPTO_H
#define FCPID_CRYPTO_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define FCPID_SHA256_BYTES 32u
#define FCPID_SHA256_BLOCK_BYTES 64u
#define FCPID_SHA512_BYTES 64u
#define FCPID_SHA512_BLOCK_BYTES 128u
#define FCPID_ED25519_PUBLIC_KEY_BYTES 32u
#define FCPID_ED25519_SIGNATURE_BYTES 64u

typedef struct fcpid_sha256 {
    uint32_t state[8];
    uint64_t length_bytes; /* message bytes hashed so far */
    uint8_t block[FCPID_SHA256_BLOCK_BYTES];
    uint32_t block_fill; /* bytes of block[] waiting for a whole block */
} fcpid_sha256_t;

typedef struct fcpid_sha512 {
    uint64_t state[8];
    uint64_t length_bytes; /* message bytes hashed so far (a drive never hashes 2^64) */
    uint8_t block[FCPID_SHA512_BLOCK_BYTES];
    uint32_t block_fill;
} fcpid_sha512_t;

/* SHA-256, streamed: init, update with any number of pieces, final. */
void fcpid_sha256_init(fcpid_sha256_t *h);
void fcpid_sha256_update(fcpid_sha256_t *h, const uint8_t *data, size_t length);
void fcpid_sha256_final(fcpid_sha256_t *h, uint8_t digest[FCPID_SHA256_BYTES]);
/* SHA-256 of one buffer. */
void fcpid_sha256(const uint8_t *data, size_t length, uint8_t digest[FCPID_SHA256_BYTES]);

void fcpid_sha512_init(fcpid_sha512_t *h);
void fcpid_sha512_update(fcpid_sha512_t *h, const uint8_t *data, size_t length);
void fcpid_sha512_final(fcpid_sha512_t *h, uint8_t digest[FCPID_SHA512_BYTES]);
/* SHA-512 of one buffer. */
void fcpid_sha512(const uint8_t *data, size_t length, uint8_t digest[FCPID_SHA512_BYTES]);

/* HMAC-SHA256 of message under key (any key length; longer than a block is hashed first). */
void fcpid_hmac_sha256(const uint8_t *key, size_t key_length, const uint8_t *message,
                       size_t message_length, uint8_t mac[FCPID_SHA256_BYTES]);

/* 1 when both buffers hold the same bytes; its time does not depend on where they differ. */
int32_t fcpid_equal_constant_time(const uint8_t *a, const uint8_t *b, size_t length);

/* 1 when signature (R || S, 64 bytes) is public_key's Ed25519 signature of message, else 0. */
int32_t fcpid_ed25519_verify(const uint8_t signature[FCPID_ED25519_SIGNATURE_BYTES],
                             const uint8_t *message, size_t message_length,
                             const uint8_t public_key[FCPID_ED25519_PUBLIC_KEY_BYTES]);

#ifdef __cplusplus
}
#endif

#endif /* FCPID_CRYPTO_H */
