"""The C drive node (``src/fcpid_node.c``) on a host board, with the interface of
``firmware_sim.drive.node.DriveNode`` (its reference model): ``on_frame(id, data, now_ns)``,
``poll(now_ns)``, frames out through ``transmit(id, data, delay_ns)``, booting from a
``firmware_sim.flash.Flash`` that it keeps in step (a flash file stays what the drive wrote),
and the attributes the simulation reads of a drive (``state``, ``counters``, ``trial``,
``boot_slot``, ``provisioning``). Each node has a host board of its own, up to the library's
number of boards in a process."""

from __future__ import annotations

import ctypes
import weakref
from collections.abc import Callable

from firmware.boot import BOARD_LOCK, library
from firmware_sim.drive.boot import NoBootableImage, install
from firmware_sim.drive.config import Counters, DriveConfig
from firmware_sim.flash import (
    FLASH_SIZE,
    Flash,
    Provisioning,
    read_boot_record,
    read_provisioning,
    write_provisioning,
)
from protocol.frames import DriveState
from protocol.image import ControllerImage
from protocol.uds import Session

Transmit = Callable[[int, bytes, int], None]
_TRANSMIT = ctypes.CFUNCTYPE(None, ctypes.c_uint32, ctypes.POINTER(ctypes.c_uint8),
                             ctypes.c_uint32, ctypes.c_int64)
_RANDOM = ctypes.CFUNCTYPE(None, ctypes.POINTER(ctypes.c_uint8), ctypes.c_uint32)
BOOT_REFUSALS = {16: "the image's scalings are beyond what the C drive computes exactly in "
                     "64 bits (a full-scale speed below 500 urad/s, or far below its period)",
                 1: "no boot record: the flash holds no verified image",
                 2: "the flash holds an older fcpid's boot record, without verified digests: "
                    "nothing in it may boot",
                 3: "neither slot holds a verified, valid image for this drive",
                 4: "the flash refused a boot record write",
                 5: "the boot record's sequence is exhausted"}


class NodeConfig(ctypes.Structure):
    """fcpid_node_config_t (its size is checked against the library's)."""

    _fields_ = [("node_id", ctypes.c_uint8), ("hardware_id", ctypes.c_uint16),
                ("axis_id", ctypes.c_uint8), ("watchdog_ticks", ctypes.c_uint16),
                ("heartbeat_ticks", ctypes.c_uint32), ("telemetry_divider", ctypes.c_uint16),
                ("telemetry_mask", ctypes.c_uint8), ("compute_slot_ns", ctypes.c_int64),
                ("confirm_ticks", ctypes.c_uint32), ("encoder_counts_per_rev", ctypes.c_uint32),
                ("serial_number", ctypes.c_char_p), ("firmware_version", ctypes.c_char_p)]


def _bind(lib: ctypes.CDLL) -> None:
    lib.fcpid_host_board_set_random.argtypes = [_RANDOM]
    lib.fcpid_host_node_status.argtypes = [ctypes.c_uint32, ctypes.c_void_p]
    lib.fcpid_host_node_status.restype = None
    lib.fcpid_host_node_start.argtypes = [ctypes.c_uint32, ctypes.POINTER(NodeConfig), _TRANSMIT,
                                          ctypes.c_char_p, ctypes.c_uint32,
                                          ctypes.POINTER(CProvisioning)]
    lib.fcpid_host_node_frame.argtypes = [ctypes.c_uint32, ctypes.c_uint32, ctypes.c_char_p,
                                          ctypes.c_uint32, ctypes.c_int64]
    lib.fcpid_host_node_frame.restype = None
    lib.fcpid_host_node_poll.argtypes = [ctypes.c_uint32, ctypes.c_int64]
    lib.fcpid_host_node_poll.restype = None


_boards_in_use: set[int] = set()
FAULT_LOG_SIZE = 16


def _take_board(lib: ctypes.CDLL) -> int:
    """A free host board (board 0 stays the tests' harnesses': firmware.boot, firmware.uds)."""
    count = ctypes.c_uint32.in_dll(lib, "fcpid_host_boards").value
    for index in range(1, count):
        if index not in _boards_in_use:
            _boards_in_use.add(index)
            return index
    raise RuntimeError(f"at most {count - 1} C drives run in one process")


class CProvisioning(ctypes.Structure):
    """fcpid_provisioning_t."""

    _fields_ = [("signing_public_key", ctypes.c_uint8 * 32), ("access_secret", ctypes.c_uint8 * 32),
                ("allow_lower_security_counter", ctypes.c_uint8)]


class CDriveNode:
    """One axis drive on the bus, the C node."""

    def __init__(self, image: ControllerImage | None, config: DriveConfig,
                 transmit: Transmit, flash: Flash | None = None) -> None:
        """As DriveNode: with a flash the factory's steps first (the provisioning written when
        it differs, ``image`` installed into a flash without a boot record), then the C node
        boots from it; without one it runs ``image`` and refuses the programming services.
        NoBootableImage when nothing may run."""
        if flash is None and image is None:
            raise ValueError("a drive without flash needs an image")
        self.config, self.flash, self.transmit = config, flash, transmit
        self.node_id = config.node_id
        if flash is not None:
            if config.provisioning is not None \
                    and read_provisioning(flash) != config.provisioning:
                write_provisioning(flash, config.provisioning)
            if image is not None and read_boot_record(flash)[0] is None:
                install(flash, image.to_bytes())
        lib = self._lib = library()
        for struct, symbol in ((NodeConfig, "fcpid_node_config_size"),
                               (CProvisioning, "fcpid_provisioning_size")):
            if ctypes.sizeof(struct) != ctypes.c_uint32.in_dll(lib, symbol).value:
                raise RuntimeError(f"{struct.__name__} does not match its C struct")
        self.board = _take_board(lib)
        self._release = weakref.finalize(self, _boards_in_use.discard, self.board)
        self._transmit = _TRANSMIT(lambda i, d, n, delay: transmit(i, bytes(d[:n]), delay))
        self._random = _RANDOM(lambda out, n: self._fill(out, n))
        axis = config.axis_id if config.axis_id is not None else config.node_id
        self._strings = (config.serial_number.encode(), config.firmware_version.encode())
        self._config = NodeConfig(config.node_id, config.hardware_id, axis,
                                  config.watchdog_ticks, config.heartbeat_ticks,
                                  config.telemetry_divider, config.telemetry_mask,
                                  config.compute_slot_ns, config.confirm_ticks,
                                  config.encoder_counts_per_rev, *self._strings)
        _bind(lib)
        image_bytes = None if flash is not None else image.to_bytes()
        keys = None
        if flash is None and config.provisioning is not None:
            p = config.provisioning
            keys = CProvisioning((ctypes.c_uint8 * 32)(*p.signing_public_key),
                                 (ctypes.c_uint8 * 32)(*p.access_secret),
                                 int(p.allow_lower_security_counter))
        with BOARD_LOCK:
            lib.fcpid_host_board_select(self.board)
            if flash is not None:
                ctypes.memmove(lib.fcpid_host_board_flash(), bytes(flash.data), FLASH_SIZE)
            lib.fcpid_host_board_power_cut_after(-1)
            lib.fcpid_host_board_set_random(self._random)
            status = lib.fcpid_host_node_start(
                self.board, ctypes.byref(self._config), self._transmit, image_bytes,
                len(image_bytes or b""), ctypes.byref(keys) if keys is not None else None)
            self._sync_flash()
        if status != 0:
            self._release()
            raise NoBootableImage(BOOT_REFUSALS.get(status, f"boot status {status}"))
        self._status = (ctypes.c_uint32 * (12 + 2 * FAULT_LOG_SIZE))()

    def _fill(self, out: ctypes.Array, n: int) -> None:
        """The seeds' bytes from the configured random source (n of them, or what it gave)."""
        data = self.config.random_bytes(n)
        ctypes.memmove(out, data, min(len(data), n))

    def close(self) -> None:
        """Give the node's host board back (the node is not used after)."""
        self._release()

    def _sync_flash(self) -> None:
        """What the C node erased or programmed, into the Python flash (and its file); the
        caller holds BOARD_LOCK with the node's board selected."""
        if self.flash is not None and self._lib.fcpid_host_board_take_changed():
            data = bytes(self._lib.fcpid_host_board_flash().contents)
            self.flash.data[:] = data
            self.flash._flush(0, FLASH_SIZE)

    def on_frame(self, arbitration_id: int, data: bytes, now_ns: int) -> None:
        lib = self._lib
        with BOARD_LOCK:
            lib.fcpid_host_board_select(self.board)
            lib.fcpid_host_node_frame(self.board, arbitration_id, bytes(data), len(data), now_ns)
            self._sync_flash()

    def poll(self, now_ns: int) -> None:
        lib = self._lib
        with BOARD_LOCK:
            lib.fcpid_host_board_select(self.board)
            lib.fcpid_host_node_poll(self.board, now_ns)
            self._sync_flash()

    def _read(self) -> ctypes.Array:
        self._lib.fcpid_host_node_status(self.board, self._status)
        return self._status

    @property
    def state(self) -> DriveState:
        return DriveState(self._read()[0])

    @property
    def trial(self) -> bool:
        return bool(self._read()[1])

    @property
    def boot_slot(self) -> int:
        return self._read()[2]

    @property
    def session(self) -> Session:
        return Session(self._read()[3])

    @property
    def counters(self) -> Counters:
        s = self._read()
        faults = [(s[12 + 2 * i], s[13 + 2 * i]) for i in range(s[11])]
        return Counters(*s[4:11], faults=faults)

    @property
    def provisioning(self) -> Provisioning | None:
        if self.flash is None:
            return self.config.provisioning
        return read_provisioning(self.flash)
