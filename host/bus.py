"""The python-can bus from the command line's options: ``-i/--interface``, ``-c/--channel``,
``-b/--bitrate``, ``--bus-kwargs KEY=VALUE ...`` (named as python-can's own tools name them;
the CLI adds them with :func:`workbench.cli.common.add_bus_options`), and otherwise
python-can's configuration file and ``CAN_INTERFACE``/``CAN_CHANNEL``/``CAN_BITRATE``;
``-i socketcand`` runs fcpid's own client (:mod:`host.socketcand`)."""

from __future__ import annotations

import argparse
import ast

import can

from host.socketcand import SocketcandBus


def parse_bus_kwargs(items: list[str]) -> dict[str, object]:
    """``KEY=VALUE`` strings -> keyword arguments (Python literals where they parse)."""
    out: dict[str, object] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--bus-kwargs: expected KEY=VALUE, got {item!r}")
        try:
            out[key] = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            out[key] = value
    return out


def bus_configured(args: argparse.Namespace) -> bool:
    """True when the options or python-can's configuration name an interface."""
    if args.interface:
        return True
    try:
        return bool(can.util.load_config().get("interface"))
    except can.CanInterfaceNotImplementedError:
        return False


def open_bus(args: argparse.Namespace) -> can.BusABC:
    """A python-can bus from the options (python-can's config and environment fill the gaps)."""
    kwargs = parse_bus_kwargs(args.bus_kwargs)
    if args.interface:
        kwargs["interface"] = args.interface
    if args.channel:
        kwargs["channel"] = args.channel
    if args.bitrate:
        kwargs["bitrate"] = args.bitrate
    described = ", ".join(f"{key}={value}" for key, value in kwargs.items()) or "defaults"
    try:
        config = can.util.load_config(config=kwargs)
        if config.get("interface") == "socketcand":
            # fcpid's client in place of python-can's, whose closed connection spins unseen
            config = {key: value for key, value in config.items() if key != "interface"}
            return SocketcandBus(**config)
        bus = can.Bus(**kwargs)
    except (can.CanError, OSError) as exc:  # no such interface, server, device or channel
        raise RuntimeError(f"cannot open the CAN bus ({described}): {exc}") from exc
    except (TypeError, ValueError) as exc:  # a misspelt or missing --bus-kwargs key, a bad value
        raise ValueError(f"cannot open the CAN bus ({described}): {exc} (check -i/-c/-b and "
                         "--bus-kwargs)") from None
    return bus


