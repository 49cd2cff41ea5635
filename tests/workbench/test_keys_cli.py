"""fcpid keys generate, fcpid image sign and what fcpid image inspect says about signatures."""

from __future__ import annotations

import errno
import json
import os
import stat
from pathlib import Path

import pytest

from host.keys import (
    KeyFileError,
    KeyMaterial,
    keys_directory,
    load_access_secret,
    load_public_key,
    load_signing_key,
    write_keys,
)
from host.params import REFERENCE_PARAMS
from protocol.image import image_trailer, parse_image
from protocol.signing import (
    SignatureCheck,
    check_signature,
    fingerprint,
    key_hash,
    signature_defect,
)
from tests.keys import seeded_random
from workbench.cli import EXIT_IMAGE_REFUSED, EXIT_USAGE, main


@pytest.fixture()
def keys(tmp_path: Path) -> Path:
    directory = tmp_path / "keys"
    assert main(["keys", "generate", str(directory)]) == 0
    return directory


@pytest.fixture()
def unsigned(tmp_path: Path) -> Path:
    out = tmp_path / "table1.fcpimg"
    assert main(["image", "build", "--params", str(REFERENCE_PARAMS), "-o", str(out)]) == 0
    return out


def test_generate_writes_three_private_files_and_never_overwrites(tmp_path: Path,
                                                                   capsys) -> None:
    keys = tmp_path / "new" / "keys"
    assert main(["keys", "generate", str(keys)]) == 0
    assert stat.S_IMODE(keys.stat().st_mode) == 0o700
    for name in ("signing.key", "signing.pub", "access.secret"):
        assert stat.S_IMODE((keys / name).stat().st_mode) == 0o600, name
    assert len(load_access_secret(keys / "access.secret")) == 32
    public = load_public_key(keys / "signing.pub")
    assert public == KeyMaterial(load_signing_key(keys / "signing.key"), b"").public_key
    printed = capsys.readouterr().out
    assert fingerprint(key_hash(public)) in printed
    before = {p.name: p.read_bytes() for p in keys.iterdir()}
    assert main(["keys", "generate", str(keys)]) == EXIT_USAGE
    assert "never overwritten" in capsys.readouterr().err
    assert {p.name: p.read_bytes() for p in keys.iterdir()} == before


def _disk_full_at(name: str, monkeypatch) -> None:
    """Every file created whose name holds ``name`` fails as on a full disk."""
    real_open = os.open

    def full(path, flags, *rest):
        if name in os.fspath(path) and flags & os.O_CREAT:
            raise OSError(errno.ENOSPC, "No space left on device", os.fspath(path))
        return real_open(path, flags, *rest)

    monkeypatch.setattr(os, "open", full)


@pytest.mark.parametrize("existing", [False, True])
def test_generate_writes_all_three_keys_or_none(tmp_path: Path, monkeypatch, capsys,
                                                existing: bool) -> None:
    """The disk fills up at the third file: the first two are gone too (a set without its
    access secret serves nothing, and blocks the next attempt as "never overwritten")."""
    keys = tmp_path / "keys"
    if existing:
        keys.mkdir()
    _disk_full_at("access.secret", monkeypatch)
    assert main(["keys", "generate", str(keys)]) == EXIT_USAGE
    assert "No space left on device" in capsys.readouterr().err
    assert keys.exists() is existing and (not existing or list(keys.iterdir()) == [])
    monkeypatch.undo()
    assert main(["keys", "generate", str(keys)]) == 0  # nothing left in the way
    assert sorted(p.name for p in keys.iterdir()) == ["access.secret", "signing.key",
                                                      "signing.pub"]


def test_generate_never_replaces_a_key_that_appears_meanwhile(tmp_path: Path,
                                                              monkeypatch) -> None:
    keys = tmp_path / "keys"
    real_link = os.link

    def raced(source, target):
        if os.fspath(target).endswith("access.secret"):  # another generate got there first
            Path(target).write_text("theirs\n")
        return real_link(source, target)

    monkeypatch.setattr(os, "link", raced)
    with pytest.raises(KeyFileError, match="never overwritten"):
        write_keys(keys, KeyMaterial.generate(seeded_random(1)))
    assert [(p.name, p.read_text()) for p in keys.iterdir()] == [("access.secret", "theirs\n")]


def test_an_interrupted_generate_leaves_nothing(tmp_path: Path, monkeypatch) -> None:
    keys = tmp_path / "deeper" / "keys"
    real_link = os.link
    calls = []

    def interrupted(source, target):
        calls.append(target)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real_link(source, target)

    monkeypatch.setattr(os, "link", interrupted)
    with pytest.raises(KeyboardInterrupt):
        write_keys(keys, KeyMaterial.generate(seeded_random(2)))
    assert list(tmp_path.iterdir()) == []


def test_fresh_keys_differ_and_seeded_ones_repeat() -> None:
    assert KeyMaterial.generate().access_secret != KeyMaterial.generate().access_secret
    a, b = KeyMaterial.generate(seeded_random(4)), KeyMaterial.generate(seeded_random(4))
    assert (a.public_key, a.access_secret) == (b.public_key, b.access_secret)


def test_sign_then_inspect_shows_the_key(keys: Path, unsigned: Path, tmp_path: Path,
                                         capsys) -> None:
    signed = tmp_path / "signed.fcpimg"
    assert main(["image", "sign", str(unsigned), "--key", str(keys / "signing.key"),
                 "-o", str(signed), "--security-counter", "7"]) == 0
    data = signed.read_bytes()
    public = load_public_key(keys / "signing.pub")
    assert check_signature(data, public) is SignatureCheck.VALID
    assert parse_image(data).header.security_counter == 7
    assert image_trailer(data).key_hash == key_hash(public)
    report = tmp_path / "inspect.json"
    capsys.readouterr()
    assert main(["image", "inspect", str(signed), "--verify", str(keys / "signing.pub"),
                 "--json", str(report)]) == 0
    shown = capsys.readouterr().out
    r = json.loads(report.read_text())
    assert r["signature"]["signed"] and r["signature"]["check"] == "valid"
    assert r["signature"]["key_fingerprint"] == fingerprint(key_hash(public))
    assert r["signature"]["key_fingerprint"] in shown and r["security_counter"] == 7
    # the image proper is unchanged by signing (the counter left as it was)
    again = tmp_path / "again.fcpimg"
    assert main(["image", "sign", str(unsigned), "--key", str(keys / "signing.key"),
                 "-o", str(again)]) == 0
    assert again.read_bytes()[:unsigned.stat().st_size] == unsigned.read_bytes()


@pytest.mark.parametrize("damage,says", [
    (lambda sig: sig[:32] + bytes(31) + b"\xf0", "S half is not below the group order"),
    (lambda sig: b"\xff" * 31 + b"\x7f" + sig[32:], "R half is not a canonical point"),
    (lambda sig: (2).to_bytes(32, "little") + sig[32:], "R half is not a point of the curve"),
])
def test_inspect_without_a_key_shows_a_damaged_signature_as_damaged(
        keys: Path, unsigned: Path, tmp_path: Path, capsys, damage, says: str) -> None:
    """Without --verify, a signature no key can verify was shown as "Ed25519, key ..." as
    if it were fine; what can be told without the key is said, and that it was not
    verified."""
    signed = tmp_path / "signed.fcpimg"
    assert main(["image", "sign", str(unsigned), "--key", str(keys / "signing.key"),
                 "-o", str(signed)]) == 0
    data = signed.read_bytes()
    trailer = image_trailer(data)
    damaged = tmp_path / "damaged.fcpimg"
    damaged.write_bytes(data[:-64] + damage(trailer.signature))
    public = load_public_key(keys / "signing.pub")
    assert check_signature(damaged.read_bytes(), public) is SignatureCheck.INVALID  # the truth
    capsys.readouterr()
    report = tmp_path / "inspect.json"
    assert main(["image", "inspect", str(damaged), "--json", str(report)]) == 0
    shown = capsys.readouterr().out
    assert "damaged" in shown and says in shown and "every drive refuses it" in shown
    assert says in json.loads(report.read_text())["signature"]["defect"]
    assert main(["image", "inspect", str(signed), "--json", str(report)]) == 0
    shown = capsys.readouterr().out
    assert "not verified" in shown and "--verify" in shown and "damaged" not in shown
    assert json.loads(report.read_text())["signature"]["defect"] is None


def test_the_form_check_passes_every_genuine_signature() -> None:
    from tests.keys import SIGNING_KEY

    for n in range(64):
        assert signature_defect(SIGNING_KEY.sign(bytes([n]) * n)) is None, n


def test_inspect_verify_refuses_other_keys_and_unsigned_images(keys: Path, unsigned: Path,
                                                               tmp_path: Path, capsys) -> None:
    other = tmp_path / "other"
    assert main(["keys", "generate", str(other)]) == 0
    signed = tmp_path / "signed.fcpimg"
    assert main(["image", "sign", str(unsigned), "--key", str(other / "signing.key"),
                 "-o", str(signed)]) == 0
    capsys.readouterr()
    assert main(["image", "inspect", str(signed), "--verify",
                 str(keys / "signing.pub")]) == EXIT_IMAGE_REFUSED
    assert "signature other key" in capsys.readouterr().err
    assert main(["image", "inspect", str(unsigned), "--verify",
                 str(keys / "signing.pub")]) == EXIT_IMAGE_REFUSED
    assert main(["image", "inspect", str(unsigned)]) == 0
    assert "unsigned" in capsys.readouterr().out


@pytest.mark.parametrize("problem", ["missing", "world-readable", "garbage", "public as key"])
def test_bad_key_files_get_one_line_errors(keys: Path, unsigned: Path, tmp_path: Path,
                                           capsys, problem: str) -> None:
    key = keys / "signing.key"
    if problem == "missing":
        key.unlink()
    elif problem == "world-readable":
        os.chmod(key, 0o644)
    elif problem == "garbage":
        key.write_bytes(b"not a key")
    else:
        key = keys / "signing.pub"
    assert main(["image", "sign", str(unsigned), "--key", str(key),
                 "-o", str(tmp_path / "out.fcpimg")]) == EXIT_USAGE
    message = capsys.readouterr().err.strip()
    assert message.startswith("error:") and "Traceback" not in message
    assert {"missing": "no such file", "world-readable": "chmod 600",
            "garbage": "not an unencrypted PEM", "public as key": "PEM"}[problem] in message
    assert not (tmp_path / "out.fcpimg").exists()


def test_sign_refuses_bad_counters_and_damaged_images(keys: Path, unsigned: Path,
                                                      tmp_path: Path) -> None:
    key = str(keys / "signing.key")
    out = str(tmp_path / "o.fcpimg")
    assert main(["image", "sign", str(unsigned), "--key", key, "-o", out,
                 "--security-counter", "70000"]) == EXIT_USAGE
    damaged = tmp_path / "damaged.fcpimg"
    data = bytearray(unsigned.read_bytes())
    data[300] ^= 1
    damaged.write_bytes(bytes(data))
    assert main(["image", "sign", str(damaged), "--key", key, "-o", out]) == EXIT_IMAGE_REFUSED
    assert not Path(out).exists()


def test_the_key_directory_comes_from_the_option_or_the_environment(
        keys: Path, tmp_path: Path, monkeypatch) -> None:
    monkeypatch.delenv("FCPID_KEYS", raising=False)
    with pytest.raises(KeyFileError, match="--keys DIR or set FCPID_KEYS"):
        keys_directory(None, "fcpid flash")
    assert keys_directory(str(keys), "fcpid flash") == keys
    monkeypatch.setenv("FCPID_KEYS", str(keys))
    assert keys_directory(None, "fcpid flash") == keys
    with pytest.raises(KeyFileError, match="no such key directory"):
        keys_directory(str(tmp_path / "nowhere"), "fcpid flash")


def test_no_secret_on_the_command_line(capsys) -> None:
    for argv in (["flash", "x.fcpimg", "--secret", "s", "-i", "virtual"],
                 ["experiment", "square", "--secret", "s"]):
        assert main(argv) == EXIT_USAGE
    assert "unrecognized arguments: --secret" in capsys.readouterr().err


def test_the_embedded_emulator_provisions_itself_with_fresh_keys(fcpid_image) -> None:
    """Its own client unlocks it; the keys of another run (another emulator) do not."""
    from firmware_sim.platform.config import reference_platform
    from host.client import DriveClient, DriveError
    from protocol.uds import Nrc
    from workbench.embedded import EmbeddedEmulator

    platform = reference_platform().with_base("none")
    with EmbeddedEmulator(platform, {1: fcpid_image}) as first, \
            EmbeddedEmulator(platform, {1: fcpid_image}) as second:
        foreign = second._access_secrets[1]
        with DriveClient(first.bus, 1, access_secret=foreign, timeout_s=10.0) as client, \
                pytest.raises(DriveError) as refused:
            client.extended_session(unlock=True)
        assert refused.value.nrc == Nrc.INVALID_KEY
        with DriveClient(first.bus, 1, timeout_s=10.0) as client, \
                pytest.raises(DriveError, match="needs security access"):
            client.extended_session(unlock=True)
        with first.client(1) as client:
            client.extended_session(unlock=True)
            client.write_parameter("kp_q23", client.read_parameter("kp_q23"))  # unlocked
