"""The security review's two attacks on the bus, against ``fcpid sim --realtime --flash
--provision`` in its own process, with a second host attached throughout (it listens to every
frame, as a monitor does, and probes the drive between the steps): a refused unsigned image
never boots, and no unlock outlives the tester that made it."""

from __future__ import annotations

import struct
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path

import can
import pytest
from udsoncan import MemoryLocation

from host.client import DriveClient, DriveError
from host.image_builder import build_controller_image
from host.keys import load_access_secret
from host.params import ControllerParams
from protocol.uds import Did, Nrc, Routine, Session
from tests.workbench import simproc
from workbench.cli import EXIT_FAILED, EXIT_IMAGE_REFUSED, main

pytestmark = pytest.mark.both_drives  # every test here on the Python and the C drive


@contextmanager
def bus_client(port: int, secret: bytes | None = None) -> Iterator[DriveClient]:
    bus = can.Bus(interface="socketcand", host="127.0.0.1", port=port, channel="can0")
    try:
        with DriveClient(bus, 1, access_secret=secret, timeout_s=5.0) as client:
            yield client
    finally:
        bus.shutdown()


@contextmanager
def listening_host(port: int) -> Iterator[list[int]]:
    """A second host on the bus that reads every frame (as ``fcpid monitor`` does); yields
    the count of frames it received so far, in a one-element list."""
    received = [0]
    stop = threading.Event()
    bus = can.Bus(interface="socketcand", host="127.0.0.1", port=port, channel="can0")

    def listen() -> None:
        while not stop.is_set():
            if bus.recv(0.1) is not None:
                received[0] += 1

    thread = threading.Thread(target=listen, daemon=True)
    thread.start()
    try:
        yield received
    finally:
        stop.set()
        thread.join(5)
        bus.shutdown()


def session(client: DriveClient, which: Session) -> None:
    client._call(client.uds.change_session, which)


def download(client: DriveClient, data: bytes) -> None:
    """What a tester with the access secret sends, step by step, from SPEC.md: the
    programming session, seed and key, erase, download, check (a refusal raises)."""
    session(client, Session.PROGRAMMING)
    client._call(client.uds.unlock_security_access, 1)
    erased = client._call(client.uds.start_routine, Routine.ERASE_SLOT)
    _slot, address, _size = struct.unpack(">BII", erased.service_data.routine_status_record)
    client._call(client.uds.request_download, MemoryLocation(address, len(data), 32, 32))
    for counter, start in enumerate(range(0, len(data), 1024), start=1):
        client._call(client.uds.transfer_data, counter, data[start:start + 1024])
    client._call(client.uds.request_transfer_exit)
    client._call(client.uds.start_routine, Routine.CHECK_SLOT)


def reset(client: DriveClient) -> None:
    client._call(client.uds.ecu_reset, 1)


def running_crc(client: DriveClient) -> int:
    return struct.unpack(">I", client.read(Did.ACTIVE_IMAGE_CRC))[0]


def keyless_erase_refused(port: int) -> None:
    """Another tester, without the key: the same session, then a session change, then a seed
    request; the erase is refused every time and the seed is never the all-zero one."""
    with bus_client(port) as intruder:
        for step in ("as it is", "session change", "seed request"):
            if step == "session change":
                session(intruder, Session.PROGRAMMING)
            elif step == "seed request":
                seed = intruder._call(intruder.uds.request_seed, 1).service_data.seed
                assert seed != bytes(len(seed))
            with pytest.raises(DriveError) as refused:
                intruder._call(intruder.uds.start_routine, Routine.ERASE_SLOT)
            assert refused.value.nrc in (Nrc.SECURITY_ACCESS_DENIED,
                                         Nrc.SERVICE_NOT_SUPPORTED_IN_SESSION), step


@pytest.fixture()
def deployment(tmp_path: Path, reference_params: ControllerParams, monkeypatch) -> dict:
    monkeypatch.delenv("FCPID_KEYS", raising=False)
    keys, other = tmp_path / "keys", tmp_path / "other"
    assert main(["keys", "generate", str(keys)]) == 0
    assert main(["keys", "generate", str(other)]) == 0
    files = {}
    for name, kp, key_dir in (("signed", 6.25, keys), ("unsigned", 6.5, None),
                              ("other key", 6.75, other)):
        plain = tmp_path / f"{name}-plain.fcpimg"
        plain.write_bytes(build_controller_image(replace(reference_params, kp=kp)).to_bytes())
        files[name] = plain
        if key_dir is not None:
            files[name] = tmp_path / f"{name}.fcpimg"
            assert main(["image", "sign", str(plain), "--key", str(key_dir / "signing.key"),
                         "-o", str(files[name]), "--security-counter", "2"]) == 0
    sim = ["--realtime", "--flash", str(tmp_path / "drive.flash"), "--provision", str(keys)]
    return {"keys": keys, "other": other, "files": files, "sim": sim,
            "secret": load_access_secret(keys / "access.secret")}


def test_a_refused_unsigned_image_never_boots_on_the_bus(tmp_path: Path, deployment) -> None:
    files = deployment["files"]
    with simproc.sim_process(tmp_path, *deployment["sim"], name="first") as (port, *_), \
            listening_host(port) as heard:
        with bus_client(port, deployment["secret"]) as tester:
            factory = running_crc(tester)
            download(tester, files["signed"].read_bytes())  # armed for a trial
            with pytest.raises(DriveError) as refused:
                download(tester, files["unsigned"].read_bytes())
            assert refused.value.nrc == Nrc.IMAGE_NOT_SIGNED
            reset(tester)
            reset(tester)
        keyless_erase_refused(port)
        with bus_client(port) as observer:
            assert running_crc(observer) == factory
            threading.Event().wait(1.5)  # past the 1000 periods that confirmed it before
            assert running_crc(observer) == factory
            reset(observer)
        with bus_client(port) as observer:
            assert running_crc(observer) == factory
        assert heard[0] > 1000  # the second host heard the drive all along
    with simproc.sim_process(tmp_path, *deployment["sim"], name="restarted") as (port, *_), \
            bus_client(port) as observer:
        assert running_crc(observer) == factory  # and after a power cycle


def test_no_unlock_outlives_a_refused_flash_on_the_bus(tmp_path: Path, deployment,
                                                       capsys) -> None:
    files, keys, other = deployment["files"], deployment["keys"], deployment["other"]
    with simproc.sim_process(tmp_path, *deployment["sim"], name="sim") as (port, *_), \
            listening_host(port):
        bus = simproc.bus_args(port)
        with bus_client(port) as observer:
            factory = running_crc(observer)
        assert main(["flash", str(files["other key"]), "--keys", str(keys), *bus]) == \
            EXIT_IMAGE_REFUSED
        # at once, a tester with the wrong keys: refused, nothing flashed
        assert main(["flash", str(files["signed"]), "--keys", str(other), *bus]) == EXIT_FAILED
        assert "not this drive's keys" in capsys.readouterr().err
        keyless_erase_refused(port)
        with bus_client(port) as observer:
            assert running_crc(observer) == factory
        # a tool that unlocked to write parameters takes the drive back to the default
        # session when it closes: the next tester finds it locked
        with bus_client(port, deployment["secret"]) as tuner:
            tuner.extended_session(unlock=True)
            kp = tuner.read_parameter("kp_q23")
            tuner.write_parameter("kp_q23", kp)
        with bus_client(port) as intruder:
            with pytest.raises(DriveError) as refused:  # as the tuner left it
                intruder.write_parameter("kp_q23", kp + 1)
            assert refused.value.nrc == Nrc.SERVICE_NOT_SUPPORTED_IN_SESSION
            session(intruder, Session.EXTENDED)
            with pytest.raises(DriveError) as refused:
                intruder.write_parameter("kp_q23", kp + 1)
            assert refused.value.nrc == Nrc.SECURITY_ACCESS_DENIED
        # a tester that dies after its unlock: the drive locks itself at S3 at the latest
        with bus_client(port, deployment["secret"]) as tester:
            session(tester, Session.PROGRAMMING)
            tester._call(tester.uds.unlock_security_access, 1)
            tester.session = Session.DEFAULT  # leaves without a word, as a killed tool does
        threading.Event().wait(5.5)
        keyless_erase_refused(port)
        # the right keys still work
        assert main(["flash", str(files["signed"]), "--keys", str(keys), *bus]) == 0
