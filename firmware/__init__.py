"""The C99 port of the controller image (``include/``, ``src/``) and what builds and runs it
from Python: :mod:`firmware.build` (the ``ziglang`` compiler, cached builds),
:mod:`firmware.host` (the shared library as a drop-in engine) and :mod:`firmware.cortex_m4`
(the Cortex-M4 ELF under the ``unicorn`` emulator)."""
