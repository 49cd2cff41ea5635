"""Which implementation of the controller image's tick runs: the engines.

* ``python``: :class:`firmware_sim.tick_fast.FastFcpidController`, the reference
  :class:`firmware_sim.controller.FcpidController` with its primitives inlined;
* ``c``: the C99 port built as a shared library for this machine (``firmware.host``);
* ``cortex-m4``: the same C built for a Cortex-M4 and executed under an instruction-set
  emulator (``firmware.cortex_m4``): exact, but tens of microseconds a tick.

All three are bit-exact (tests/vectors); they differ in speed and in what they prove. The
plant follows the choice (:func:`new_plant`): ``c`` integrates the axis in C too
(``firmware.plant``, bit-exact with :class:`~firmware_sim.platform.plant.AxisPlant`, the
readable reference, which the other two engines run).
:class:`firmware_sim.cosim.CoSimulation` and the drive node take an ``engine`` argument; where
none is given, the process default applies: ``FCPID_ENGINE`` in the environment, else ``c``
where the ``c`` extra is installed and builds, else ``python``; changed for a block of code with
:func:`engine_selected` (``--engine`` of the CLI).
The C engines are imported only when chosen (they need the ``c`` / ``cortex-m4`` extras).
"""

from __future__ import annotations

import importlib
import importlib.util
import os
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from types import ModuleType
from typing import Any, Protocol

from firmware_sim.platform.config import PlatformConfig
from firmware_sim.platform.plant import AxisPlant
from firmware_sim.tick_fast import FastFcpidController
from protocol.image import ControllerImage

ENGINES = ("python", "c", "cortex-m4")
_EXTRAS = {"c": "c", "cortex-m4": "cortex-m4"}


class EngineUnavailableError(RuntimeError):
    """The chosen engine cannot run here (a package of its extra is missing)."""


class TickEngine(Protocol):
    """What the simulation uses of a controller: FcpidController's interface."""

    image: ControllerImage
    theta: int
    r_q31: int
    ff_q15: int
    obs_q31: int
    """The friction observer's estimate added to the command (Q31 torque; 0 without)."""
    u_pid_q31: int
    static_active: Any
    cmd_q15: int

    def tick(self, gyro_q31: int, mode: int, ref: int, pos_ref: int = 0,
             base_rate_q31: int = 0) -> int: ...

    def reset(self) -> None: ...

    def telemetry(self) -> dict[str, int]: ...

    def state(self) -> dict[str, int]: ...


def check_engine(name: str) -> str:
    """``name`` if it is an engine, else ValueError naming the choices."""
    if name not in ENGINES:
        raise ValueError(f"unknown engine {name!r}: choose one of {', '.join(ENGINES)}")
    return name


def c_extra_installed() -> bool:
    """Whether the ``c`` extra's packages (the compiler and cffi) are installed."""
    return all(importlib.util.find_spec(name) is not None for name in ("ziglang", "cffi"))


AUTOMATIC = "automatic"
"""The default where the ``c`` extra is installed and ``FCPID_ENGINE`` names none: ``c`` once
its libraries build and load (:func:`default_engine`), else ``python``."""


def _initial_default() -> str:
    """``FCPID_ENGINE`` if set, else :data:`AUTOMATIC` where the ``c`` extra is installed
    (bit-exact with ``python``, and the co-simulation runs every period in C), else
    ``python``."""
    named = os.environ.get("FCPID_ENGINE")
    if named:
        return check_engine(named)
    return AUTOMATIC if c_extra_installed() else "python"


_default = _initial_default()
_automatic_choice: str | None = None


def _resolved(name: str) -> str:
    """The engine ``name`` stands for: :data:`AUTOMATIC` is ``c`` if its two libraries (the
    tick's and the plant's) build and load here, else ``python``, with a warning that says
    why; decided once a process."""
    global _automatic_choice
    if name != AUTOMATIC:
        return name
    if _automatic_choice is None:
        try:
            importlib.import_module("firmware.host").library()
            importlib.import_module("firmware.plant").advance_function()
            _automatic_choice = "c"
        except (ImportError, OSError, RuntimeError) as exc:  # a failed build or load
            warnings.warn(f"the c engine is installed but does not build or load here "
                          f"({exc}); running on python (FCPID_ENGINE chooses)",
                          RuntimeWarning, stacklevel=3)
            _automatic_choice = "python"
    return _automatic_choice


def default_engine() -> str:
    """The engine used where none is named."""
    return _resolved(_default)


@contextmanager
def engine_selected(name: str | None) -> Iterator[None]:
    """Make ``name`` the process default inside the block (None: leave it). An automatic
    default is resolved only where an engine is needed, so a command that simulates nothing
    never builds or loads the C libraries."""
    global _default
    previous = _default
    if name is not None:
        _default = check_engine(name)
    try:
        yield
    finally:
        _default = previous


def engine_module(name: str) -> ModuleType:
    """The module of a C engine (``firmware.host`` for c, ``firmware.cortex_m4``), imported
    now; :class:`EngineUnavailableError` names the extra to install if a package is missing."""
    check_engine(name)
    if name == "python":
        raise ValueError("the python engine is firmware_sim.controller")
    try:
        return importlib.import_module("firmware.host" if name == "c" else "firmware.cortex_m4")
    except ImportError as exc:
        raise EngineUnavailableError(f"the {name} engine needs the package {exc.name}: "
                                     f"pip install -e '.[{_EXTRAS[name]}]'") from None


def new_controller(image: ControllerImage, engine: str | None = None,
                   **options: Any) -> TickEngine:
    """A fresh controller on ``image`` running on ``engine`` (None: the process default);
    ``options`` go to the engine's constructor (cortex-m4: ``count_instructions``)."""
    name = check_engine(engine or default_engine())
    if name == "python":
        return FastFcpidController(image, **options)
    module = engine_module(name)
    controller = module.HostController if name == "c" else module.CortexM4Controller
    return controller(image, **options)


def new_plant(cfg: PlatformConfig, period_s: float, engine: str | None = None) -> AxisPlant:
    """A fresh emulated axis for ``engine`` (None: the process default): its integration in
    C for ``c`` (``firmware.plant.CAxisPlant``), the Python plant for the others."""
    if check_engine(engine or default_engine()) != "c":
        return AxisPlant(cfg, period_s)
    try:
        module = importlib.import_module("firmware.plant")
    except ImportError as exc:
        raise EngineUnavailableError(f"the c engine needs the package {exc.name}: "
                                     f"pip install -e '.[c]'") from None
    plant: AxisPlant = module.CAxisPlant(cfg, period_s)
    return plant
