"""The drive's C cryptography (``include/fcpid_crypto.h``) called from Python, on the host
build (:func:`sha256`, :func:`hmac_sha256`, :func:`ed25519_verify`) and in the STM32G474
drive build on the emulated board (:class:`CortexM4Crypto`), so that tests hold both to
``hashlib``, ``hmac`` and ``cryptography``, and the emulator counts what a verification costs
the drive."""

from __future__ import annotations

import ctypes

from firmware.host import library

SHA256_BYTES = 32
SIGNATURE_BYTES = 64
PUBLIC_KEY_BYTES = 32
VERIFY_MAX_INSTRUCTIONS = 50_000_000
"""A verification that has not returned after this many instructions is a hang."""


def _sized(name: str, data: bytes, size: int) -> bytes:
    if len(data) != size:
        raise ValueError(f"{name} is {size} bytes, not {len(data)}")
    return data


def sha256(data: bytes) -> bytes:
    """SHA-256 of ``data`` by the host build's ``fcpid_sha256``."""
    out = ctypes.create_string_buffer(SHA256_BYTES)
    library().fcpid_sha256(data, ctypes.c_size_t(len(data)), out)
    return out.raw


def sha512(data: bytes) -> bytes:
    """SHA-512 of ``data`` by the host build's ``fcpid_sha512`` (Ed25519's hash)."""
    out = ctypes.create_string_buffer(2 * SHA256_BYTES)
    library().fcpid_sha512(data, ctypes.c_size_t(len(data)), out)
    return out.raw


def hmac_sha256(key: bytes, message: bytes) -> bytes:
    """HMAC-SHA256 by the host build's ``fcpid_hmac_sha256``."""
    out = ctypes.create_string_buffer(SHA256_BYTES)
    library().fcpid_hmac_sha256(key, ctypes.c_size_t(len(key)), message,
                                ctypes.c_size_t(len(message)), out)
    return out.raw


def ed25519_verify(signature: bytes, message: bytes, public_key: bytes) -> bool:
    """Whether ``signature`` is ``public_key``'s Ed25519 signature of ``message``, by the host
    build's ``fcpid_ed25519_verify``."""
    status = library().fcpid_ed25519_verify(
        _sized("a signature", signature, SIGNATURE_BYTES), message,
        ctypes.c_size_t(len(message)), _sized("a public key", public_key, PUBLIC_KEY_BYTES))
    return status == 1


class CortexM4Crypto:
    """The same functions run by the drive build's Cortex-M4 code on the emulated board
    (a blank flash behind it); after each call ``instructions`` and ``stack_bytes`` are what
    that call took."""

    def __init__(self) -> None:
        from firmware import stm32g4  # needs the cortex-m4 extra (unicorn)
        from firmware_sim.flash import Flash

        self.cpu = stm32g4.EmulatedG4Board(Flash(None))
        # arguments go to the board's scratch region, apart from the program's RAM, so that
        # the stack figure stays the call's own
        self.scratch, self.scratch_bytes = stm32g4.SCRATCH_ADDRESS, stm32g4.SCRATCH_BYTES
        self.instructions = 0
        self.stack_bytes = 0

    def sha256(self, data: bytes) -> bytes:
        out = self.scratch + ((len(data) + 7) & ~7)
        self._run("fcpid_sha256", [(self.scratch, data)], self.scratch, len(data), out)
        return bytes(self.cpu.uc.mem_read(out, SHA256_BYTES))

    def hmac_sha256(self, key: bytes, message: bytes) -> bytes:
        key_at = self.scratch
        message_at = key_at + ((len(key) + 7) & ~7)
        out = message_at + ((len(message) + 7) & ~7)
        self._run("fcpid_hmac_sha256", [(key_at, key), (message_at, message)], key_at, len(key),
                  message_at, len(message), stack=out.to_bytes(4, "little"))
        return bytes(self.cpu.uc.mem_read(out, SHA256_BYTES))

    def ed25519_verify(self, signature: bytes, message: bytes, public_key: bytes) -> bool:
        signature_at = self.scratch
        key_at = signature_at + SIGNATURE_BYTES
        message_at = key_at + PUBLIC_KEY_BYTES
        status = self._run("fcpid_ed25519_verify",
                           [(signature_at, _sized("a signature", signature, SIGNATURE_BYTES)),
                            (key_at, _sized("a public key", public_key, PUBLIC_KEY_BYTES)),
                            (message_at, message)],
                           signature_at, message_at, len(message), key_at)
        return status == 1

    def _run(self, function: str, inputs: list[tuple[int, bytes]], *args: int,
             stack: bytes = b"") -> int:
        end = max(at + len(data) for at, data in inputs)
        if end + SHA256_BYTES > self.scratch + self.scratch_bytes:
            raise ValueError("arguments larger than the emulator's scratch region")
        for at, data in inputs:
            self.cpu.uc.mem_write(at, data)
        self.cpu.paint_stack()
        before = self.cpu.instructions
        status = self.cpu.call(function, *args, stack=stack,
                               max_instructions=VERIFY_MAX_INSTRUCTIONS)
        if status is None:
            raise RuntimeError(f"{function} stopped: the emulated board lost power")
        self.instructions = self.cpu.instructions - before
        self.stack_bytes = self.cpu.stack_bytes()
        return status
