"""The C drive node (``src/fcpid_node.c``) on the host test board, with the interface of
``firmware_sim.drive.node.DriveNode`` (its reference model): ``on_frame(id, data, now_ns)``,
``poll(now_ns)``, frames out through ``transmit(id, data, delay_ns)``, booting from a
``firmware_sim.flash.Flash`` that it keeps in step (a flash file stays what the drive wrote).
One per process: the host board's flash and node are the library's."""

from __future__ import annotations

import ctypes
from collections.abc import Callable

from firmware.boot import library
from firmware_sim.drive.boot import NoBootableImage, install
from firmware_sim.drive.config import DriveConfig
from firmware_sim.flash import (
    FLASH_SIZE,
    Flash,
    read_boot_record,
    read_provisioning,
    write_provisioning,
)
from protocol.image import ControllerImage

Transmit = Callable[[int, bytes, int], None]
_TRANSMIT = ctypes.CFUNCTYPE(None, ctypes.c_uint32, ctypes.POINTER(ctypes.c_uint8),
                             ctypes.c_uint32, ctypes.c_int64)
_RANDOM = ctypes.CFUNCTYPE(None, ctypes.POINTER(ctypes.c_uint8), ctypes.c_uint32)
BOOT_REFUSALS = {1: "no boot record: the flash holds no verified image",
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


class CDriveNode:
    """One axis drive on the bus, the C node."""

    def __init__(self, image: ControllerImage | None, config: DriveConfig,
                 transmit: Transmit, flash: Flash) -> None:
        """As DriveNode with a flash: the factory's steps first (the provisioning written
        when it differs, ``image`` installed into a flash without a boot record), then the
        C node boots from it. NoBootableImage when nothing may boot."""
        self.config, self.flash, self.transmit = config, flash, transmit
        self.node_id = config.node_id
        if config.provisioning is not None and read_provisioning(flash) != config.provisioning:
            write_provisioning(flash, config.provisioning)
        if image is not None and read_boot_record(flash)[0] is None:
            install(flash, image.to_bytes())
        lib = self._lib = library()
        if ctypes.sizeof(NodeConfig) != ctypes.c_uint32.in_dll(lib, "fcpid_node_config_size").value:
            raise RuntimeError("NodeConfig does not match the C fcpid_node_config_t")
        ctypes.memmove(lib.fcpid_host_board_flash(), bytes(flash.data), FLASH_SIZE)
        lib.fcpid_host_board_power_cut_after(-1)
        self._transmit = _TRANSMIT(lambda i, d, n, delay: transmit(i, bytes(d[:n]), delay))
        self._random = _RANDOM(lambda out, n: ctypes.memmove(out, config.random_bytes(n), n))
        lib.fcpid_host_board_set_random.argtypes = [_RANDOM]
        lib.fcpid_host_board_set_random(self._random)
        axis = config.axis_id if config.axis_id is not None else config.node_id
        self._strings = (config.serial_number.encode(), config.firmware_version.encode())
        c = NodeConfig(config.node_id, config.hardware_id, axis, config.watchdog_ticks,
                       config.heartbeat_ticks, config.telemetry_divider, config.telemetry_mask,
                       config.compute_slot_ns, config.confirm_ticks,
                       config.encoder_counts_per_rev, *self._strings)
        lib.fcpid_host_node_start.argtypes = [ctypes.POINTER(NodeConfig), _TRANSMIT]
        lib.fcpid_host_node_frame.argtypes = [ctypes.c_uint32, ctypes.c_char_p,
                                              ctypes.c_uint32, ctypes.c_int64]
        lib.fcpid_host_node_frame.restype = None
        lib.fcpid_host_node_poll.argtypes = [ctypes.c_int64]
        lib.fcpid_host_node_poll.restype = None
        status = lib.fcpid_host_node_start(ctypes.byref(c), self._transmit)
        self._sync_flash()
        if status != 0:
            raise NoBootableImage(BOOT_REFUSALS.get(status, f"boot status {status}"))

    def _sync_flash(self) -> None:
        """What the C node erased or programmed, into the Python flash (and its file)."""
        if self._lib.fcpid_host_board_take_changed():
            data = bytes(self._lib.fcpid_host_board_flash().contents)
            self.flash.data[:] = data
            self.flash._flush(0, FLASH_SIZE)

    def on_frame(self, arbitration_id: int, data: bytes, now_ns: int) -> None:
        self._lib.fcpid_host_node_frame(arbitration_id, bytes(data), len(data), now_ns)
        self._sync_flash()

    def poll(self, now_ns: int) -> None:
        self._lib.fcpid_host_node_poll(now_ns)
        self._sync_flash()
