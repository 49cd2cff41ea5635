"""The deployment keys of a drive (``fcpid keys generate DIR``) and where the tools find them.

A key directory holds three files, each written 0600 (owner only) and never overwritten:

* ``signing.key``: the Ed25519 private key that signs images (PEM, PKCS#8). Only the one who
  signs needs it; no drive ever sees it.
* ``signing.pub``: its public half (PEM, SubjectPublicKeyInfo), provisioned into the drive.
* ``access.secret``: the drive's 32-byte security-access secret, 64 hex digits on one line,
  provisioned into the drive and needed by whoever flashes it.

Secrets never appear on a command line (where every process on the machine can read them):
the tools take a directory, ``--keys DIR`` or the ``FCPID_KEYS`` environment variable. Files
holding private material that others may read are refused, as ssh refuses such a key.
"""

from __future__ import annotations

import contextlib
import os
import stat
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey
from cryptography.hazmat.primitives.serialization import (
    Encoding,
    NoEncryption,
    PrivateFormat,
    PublicFormat,
    load_pem_private_key,
    load_pem_public_key,
)

from protocol.signing import fingerprint, key_hash, raw_public_key

SIGNING_KEY = "signing.key"
SIGNING_PUB = "signing.pub"
ACCESS_SECRET = "access.secret"
ACCESS_SECRET_BYTES = 32
KEYS_ENV = "FCPID_KEYS"
"""Environment variable naming a key directory (the alternative to ``--keys DIR``)."""

RandomBytes = Callable[[int], bytes]


class KeyFileError(ValueError):
    """A key file is missing, malformed, or readable by others."""


@dataclass(frozen=True)
class KeyMaterial:
    """A fresh set of deployment keys, in memory."""

    signing_key: Ed25519PrivateKey
    access_secret: bytes

    @classmethod
    def generate(cls, random_bytes: RandomBytes = os.urandom) -> KeyMaterial:
        """New keys from ``random_bytes`` (the OS's by default; a seeded source in tests)."""
        return cls(Ed25519PrivateKey.from_private_bytes(random_bytes(32)),
                   random_bytes(ACCESS_SECRET_BYTES))

    @property
    def public_key(self) -> bytes:
        """The raw 32-byte Ed25519 public key (what a drive is provisioned with)."""
        return raw_public_key(self.signing_key)

    @property
    def fingerprint(self) -> str:
        return fingerprint(key_hash(self.public_key))


def _refuse_existing(paths: list[Path]) -> KeyFileError:
    return KeyFileError(f"{', '.join(str(p) for p in paths)} exist(s): keys are never "
                        "overwritten (choose another directory, or remove the old keys "
                        "yourself)")


def write_keys(directory: Path, keys: KeyMaterial) -> dict[str, Path]:
    """Write ``signing.key``, ``signing.pub`` and ``access.secret`` (0600) into ``directory``
    (created 0700 if missing): all three or none. Nothing is written, and nothing replaced,
    if any of them exists already: overwriting keys would lock out every drive they serve.

    Each file is written in full under a fresh temporary name (created 0600 and exclusively,
    so never briefly readable by others), then linked to its name, which fails rather than
    replace a file that appeared meanwhile. Any failure removes what this call created."""
    directory = Path(directory)
    contents = {
        SIGNING_KEY: keys.signing_key.private_bytes(Encoding.PEM, PrivateFormat.PKCS8,
                                                    NoEncryption()),
        SIGNING_PUB: keys.signing_key.public_key().public_bytes(
            Encoding.PEM, PublicFormat.SubjectPublicKeyInfo),
        ACCESS_SECRET: keys.access_secret.hex().encode() + b"\n",
    }
    paths = {name: directory / name for name in contents}
    existing = [p for p in paths.values() if p.exists() or p.is_symlink()]
    if existing:
        raise _refuse_existing(existing)
    created_dirs = [parent for parent in (directory, *directory.parents) if not parent.exists()]
    directory.mkdir(mode=0o700, parents=True, exist_ok=True)
    temporary: list[str] = []
    linked: list[Path] = []

    def remove_temporary() -> None:
        for tmp in temporary:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)

    try:
        for name, data in contents.items():
            fd, tmp = tempfile.mkstemp(dir=directory, prefix=f".{name}.", suffix=".tmp")
            temporary.append(tmp)
            with os.fdopen(fd, "wb") as fh:
                fh.write(data)
                fh.flush()
                os.fsync(fh.fileno())
        for name, tmp in zip(contents, temporary, strict=True):
            try:
                os.link(tmp, paths[name])  # unlike a rename, never replaces what is there
            except FileExistsError:
                raise _refuse_existing([paths[name]]) from None
            linked.append(paths[name])
    except BaseException:  # an interrupt too: a partial key set is worse than none
        remove_temporary()
        for path in linked:
            path.unlink(missing_ok=True)
        for parent in created_dirs:  # the deepest first
            with contextlib.suppress(OSError):
                parent.rmdir()
        raise
    remove_temporary()
    return paths


def _read(path: Path, private: bool) -> bytes:
    try:
        mode = path.stat().st_mode
        data = path.read_bytes()
    except FileNotFoundError:
        raise KeyFileError(f"{path}: no such file (fcpid keys generate DIR makes the "
                           "keys)") from None
    except OSError as exc:
        raise KeyFileError(f"{path}: cannot read ({exc.strerror})") from None
    if private and mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise KeyFileError(f"{path}: readable by others (mode {stat.S_IMODE(mode):04o}); "
                           f"a secret must be private: chmod 600 {path}")
    return data


def load_signing_key(path: Path) -> Ed25519PrivateKey:
    """The Ed25519 private key in ``path`` (PEM, unencrypted)."""
    path = Path(path)
    try:
        key = load_pem_private_key(_read(path, private=True), password=None)
    except (ValueError, TypeError) as exc:
        raise KeyFileError(f"{path}: not an unencrypted PEM private key ({exc})") from None
    if not isinstance(key, Ed25519PrivateKey):
        raise KeyFileError(f"{path}: not an Ed25519 key")
    return key


def load_public_key(path: Path) -> bytes:
    """The raw 32-byte Ed25519 public key in ``path`` (PEM)."""
    path = Path(path)
    try:
        key = load_pem_public_key(_read(path, private=False))
    except (ValueError, TypeError) as exc:
        raise KeyFileError(f"{path}: not a PEM public key ({exc})") from None
    if not isinstance(key, Ed25519PublicKey):
        raise KeyFileError(f"{path}: not an Ed25519 public key")
    return raw_public_key(key)


def load_access_secret(path: Path) -> bytes:
    """The 32-byte access secret in ``path`` (64 hex digits)."""
    path = Path(path)
    text = _read(path, private=True).decode("ascii", errors="replace").strip()
    try:
        secret = bytes.fromhex(text)
    except ValueError:
        secret = b""
    if len(secret) != ACCESS_SECRET_BYTES:
        raise KeyFileError(f"{path}: expected {2 * ACCESS_SECRET_BYTES} hex digits "
                           f"({ACCESS_SECRET_BYTES} bytes)")
    return secret


def keys_directory(option: str | None, purpose: str) -> Path:
    """The key directory from ``--keys`` or else ``FCPID_KEYS``; a clear error without
    either (there is no default key: a default would be everyone's key)."""
    chosen = option or os.environ.get(KEYS_ENV)
    if not chosen:
        raise KeyFileError(f"{purpose} needs the drive's keys: give --keys DIR or set "
                           f"{KEYS_ENV}=DIR (fcpid keys generate DIR makes them)")
    directory = Path(chosen)
    if not directory.is_dir():
        raise KeyFileError(f"{directory}: no such key directory")
    return directory


def access_secret(option: str | None, purpose: str) -> bytes:
    """The access secret of the key directory named by ``--keys`` (``option``) or else
    ``FCPID_KEYS``; ``purpose`` names the command in the error when neither is given."""
    return load_access_secret(keys_directory(option, purpose) / ACCESS_SECRET)
