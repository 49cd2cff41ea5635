"""Build the C port with the ``ziglang`` package's C compiler, at first use, into a cache.

Six builds, each cached under a key made of its compiler flags, the text of every source and
header, and the Zig version, so a build runs once per change of any of them, whatever process
asks first (a file lock serialises concurrent first uses):

* ``host``: the core as a shared library for this machine (the drop-in engine);
* ``host-ubsan``: the same with UndefinedBehaviorSanitizer, aborting on the first finding (the
  parser fuzz and extreme-tick test run it in a child process). Zig ships no AddressSanitizer
  runtime, so out-of-bounds reads are caught by guard pages instead (see ``firmware.fuzz``);
* ``stm32g4``: the drive for an STM32G474 (``boards/stm32g4/``, its linker script), the ELF
  that goes on the part and that ``firmware.stm32g4`` runs on the emulated board;
* ``drive-host``: the drive's C (``src/fcpid_boot.c``, ``fcpid_isotp.c``, ``fcpid_uds.c``) on
  the host test board (``boards/host/``), as a shared library (``firmware.boot``,
  ``firmware.isotp``, ``firmware.uds``);
* ``plant``: the emulated axis's integration (``sim/fcpid_plant.c``) as a shared library, the
  co-simulation's fast plant (``firmware.plant``);
* ``cortex-m4``: an ELF for a Cortex-M4 (``thumb-freestanding-eabihf``, ``-mcpu=cortex_m4``)
  linked with ``cortex_m4/fcpid_m4.ld``, run by ``firmware.cortex_m4`` under unicorn.

The cache is ``$FCPID_BUILD_CACHE`` if set, else ``$XDG_CACHE_HOME/fcpid`` or ``~/.cache/fcpid``.
No system compiler is needed: ``pip install -e '.[c]'`` (or ``.[test]``) brings the compiler.
"""

from __future__ import annotations

import fcntl
import hashlib
import importlib.util
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

FIRMWARE_DIR = Path(__file__).resolve().parent
INCLUDE_DIR = FIRMWARE_DIR / "include"
M4_DIR = FIRMWARE_DIR / "cortex_m4"

CORE_SOURCES = ("src/fcpid_tick.c", "src/fcpid_image.c")
"""What a drive project compiles for the controller (with include/fcpid.h and
include/fcpid_format.h)."""
CRYPTO_SOURCES = ("src/fcpid_sha2.c", "src/fcpid_ed25519.c")
"""What a drive's bootloader and security access compile (include/fcpid_crypto.h)."""
DRIVE_SOURCES = ("src/fcpid_boot.c", "src/fcpid_isotp.c", "src/fcpid_uds.c",
                 "src/fcpid_sequencer.c", "src/fcpid_node.c")
"""The drive firmware ported so far: the bootloader's decision and boot-record updates
(include/fcpid_boot.h, on a board's flash: include/fcpid_board.h), the ISO-TP link
(include/fcpid_isotp.h), the UDS server's sessions, security access and programming
services (include/fcpid_uds.h), the sequencer and base-rate estimate
(include/fcpid_sequencer.h, which the co-simulation's C period runs too), and the node
(include/fcpid_node.h)."""
HOST_SOURCES = (*CORE_SOURCES, *CRYPTO_SOURCES, "src/fcpid_host.c")
DRIVE_HOST_SOURCES = (*CORE_SOURCES, *CRYPTO_SOURCES, *DRIVE_SOURCES,
                      "boards/host/fcpid_board_host.c", "boards/host/fcpid_host_uds.c",
                      "boards/host/fcpid_host_node.c")
"""The drive's C on the host test board (an array for flash, power cuts on demand)."""
M4_SOURCES = (*HOST_SOURCES, "cortex_m4/fcpid_m4.c")
G4_DIR = FIRMWARE_DIR / "boards" / "stm32g4"
G4_SOURCES = (*CORE_SOURCES, *CRYPTO_SOURCES, *DRIVE_SOURCES,
              "boards/stm32g4/fcpid_board_stm32g4.c", "boards/stm32g4/fcpid_stm32g4_main.c")
"""The drive for the STM32G474: what goes on the part, and what the emulated board runs."""
G4_KEPT_SYMBOLS = ("fcpid_g4_start", "fcpid_g4_boot", "fcpid_g4_boot_result", "fcpid_g4_image",
                   "fcpid_g4_services_start", "fcpid_g4_request", "fcpid_g4_response",
                   "fcpid_g4_services", "fcpid_g4_service_frame", "fcpid_g4_service_poll",
                   "fcpid_g4_tx_data", "fcpid_g4_tx_length", "fcpid_g4_tx_count",
                   "fcpid_g4_tx_dropped", "fcpid_g4_tx_id", "fcpid_g4_reset_requested",
                   "fcpid_g4_node_start", "fcpid_g4_node_frame", "fcpid_g4_node_poll",
                   "fcpid_g4_node", "fcpid_sha256", "fcpid_hmac_sha256",
                   "fcpid_ed25519_verify")
"""The drive's entry points the emulated board calls: the boot, the service path, and the
node's, as the part's CAN receive and timer interrupts will once their drivers exist; the
crypto, which tests call by symbol."""
PLANT_SOURCES = ("sim/fcpid_plant.c", "sim/fcpid_cosim.c", "src/fcpid_sequencer.c")
"""The emulated axis's integration and the co-simulation's period around the tick (not drive
firmware: the fast engine's emulator side)."""
PLANT_FLOAT = ("-ffp-contract=off", "-fno-fast-math", "-fno-builtin", "-lm")
"""The plant computes what the Python plant does, bit for bit: no fused multiply-add, no
reassociation, and exp/expm1/sin/cos from the C library's libm (CPython's math calls the
same), never a compiler's inlined or folded copy."""

WARNINGS = ("-std=c99", "-pedantic", "-Wall", "-Wextra", "-Wconversion", "-Wsign-conversion",
            "-Wshadow", "-Werror")
M4_KEPT_SYMBOLS = ("fcpid_m4_start", "fcpid_m4_boot", "fcpid_m4_axis", "fcpid_m4_image",
                   "fcpid_tick", "fcpid_reset", "fcpid_feedforward_q15",
                   "fcpid_controller_fields", "fcpid_controller_field_count",
                   "fcpid_controller_size")
"""Entry points and data the emulator reaches by symbol; kept by the section garbage
collection that drops whatever else the program does not use."""


class BuildError(RuntimeError):
    """The C port could not be built (no compiler package, or the compiler failed)."""


@dataclass(frozen=True)
class Build:
    name: str
    sources: tuple[str, ...]
    flags: tuple[str, ...]
    suffix: str


def _shared_suffix() -> str:
    return {"darwin": ".dylib", "win32": ".dll"}.get(sys.platform, ".so")


BUILDS = {
    "host": Build("host", HOST_SOURCES, (*WARNINGS, "-O2", "-shared", "-fPIC"),
                  _shared_suffix()),
    "host-ubsan": Build("host-ubsan", HOST_SOURCES,
                        (*WARNINGS, "-O1", "-g", "-shared", "-fPIC", "-fsanitize=undefined",
                         "-fno-sanitize-recover=undefined"), _shared_suffix()),
    "stm32g4": Build("stm32g4", G4_SOURCES, (
        "-target", "thumb-freestanding-eabihf", "-mcpu=cortex_m4", *WARNINGS, "-O2",
        "-ffreestanding", "-fno-unwind-tables", "-fno-asynchronous-unwind-tables",
        "-ffunction-sections", "-fdata-sections", "-g0",
        "-T", str(G4_DIR / "fcpid_stm32g4.ld"), "-Wl,-e,Reset_Handler", "-Wl,--gc-sections",
        *(f"-Wl,-u,{s}" for s in G4_KEPT_SYMBOLS)), ".elf"),
    "drive-host": Build("drive-host", DRIVE_HOST_SOURCES,
                        (*WARNINGS, "-O2", "-shared", "-fPIC"), _shared_suffix()),
    "plant": Build("plant", PLANT_SOURCES, (*WARNINGS, "-O2", "-shared", "-fPIC", *PLANT_FLOAT),
                   _shared_suffix()),
    "cortex-m4": Build("cortex-m4", M4_SOURCES, (
        "-target", "thumb-freestanding-eabihf", "-mcpu=cortex_m4", *WARNINGS, "-O2",
        "-ffreestanding", "-fno-unwind-tables", "-fno-asynchronous-unwind-tables",
        "-ffunction-sections", "-fdata-sections", "-g0",
        "-T", str(M4_DIR / "fcpid_m4.ld"), "-Wl,-e,Reset_Handler", "-Wl,--gc-sections",
        *(f"-Wl,-u,{s}" for s in M4_KEPT_SYMBOLS)), ".elf"),
}


def cache_dir() -> Path:
    """Where built artefacts go (created on demand)."""
    explicit = os.environ.get("FCPID_BUILD_CACHE")
    if explicit:
        return Path(explicit)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "fcpid"


def compiler_available() -> bool:
    """True when the ``ziglang`` package (the C compiler) is installed."""
    return importlib.util.find_spec("ziglang") is not None


def _zig(*args: str) -> subprocess.CompletedProcess[str]:
    if not compiler_available():
        raise BuildError("the C engine needs the ziglang package (a C compiler from PyPI): "
                         "pip install -e '.[c]'")
    return subprocess.run([sys.executable, "-m", "ziglang", *args], capture_output=True,
                          text=True, check=False)


_zig_version: str | None = None


def zig_version() -> str:
    global _zig_version
    if _zig_version is None:
        result = _zig("version")
        if result.returncode != 0:
            raise BuildError(f"zig does not run: {result.stderr.strip()}")
        _zig_version = result.stdout.strip()
    return _zig_version


def _inputs(build: Build) -> list[Path]:
    files = [FIRMWARE_DIR / s for s in build.sources]
    files += sorted(INCLUDE_DIR.glob("*.h"))
    if build.name == "plant":
        files += sorted((FIRMWARE_DIR / "sim").glob("*.h"))
    if build.name == "cortex-m4":
        files.append(M4_DIR / "fcpid_m4.ld")
    if build.name == "stm32g4":
        files.append(G4_DIR / "fcpid_stm32g4.ld")
    return files


def build_key(build: Build) -> str:
    """Hash of everything the artefact depends on."""
    h = hashlib.sha256()
    h.update(zig_version().encode())
    h.update("\0".join(build.flags).encode())
    for path in _inputs(build):
        h.update(path.relative_to(FIRMWARE_DIR).as_posix().encode())
        h.update(path.read_bytes())
    return h.hexdigest()[:16]


_built: dict[str, Path] = {}


def artefact(name: str) -> Path:
    """The path of build ``name`` ("host", "host-ubsan", "plant", "cortex-m4"), built if
    needed."""
    if name in _built and _built[name].exists():
        return _built[name]
    build = BUILDS[name]
    out_dir = cache_dir()
    out_dir.mkdir(parents=True, exist_ok=True)
    target = out_dir / f"fcpid-{name}-{build_key(build)}{build.suffix}"
    if not target.exists():
        with open(out_dir / ".lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)  # another process may be building the same
            if not target.exists():
                _compile(build, target)
    _built[name] = target
    return target


def _compile(build: Build, target: Path) -> None:
    tmp = target.with_name(f"{target.name}.{os.getpid()}.tmp")
    args = ["cc", *build.flags, f"-I{INCLUDE_DIR}", "-o", str(tmp),
            *(str(FIRMWARE_DIR / s) for s in build.sources)]
    result = _zig(*args)
    if result.returncode != 0:
        tmp.unlink(missing_ok=True)
        raise BuildError(f"building the {build.name} C engine failed:\n{result.stderr.strip()}")
    tmp.replace(target)
