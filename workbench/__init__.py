"""The workbench: the `fcpid` CLI and whatever runs the emulator, the plant or the tick in
this process (docs/architecture.md §2). It may import every other package; `host` imports
none of it."""
