"""The UDS server knows the drive only through DriveServicesHost: the interface lists exactly
what services.py and programming.py use of the node, and the node provides all of it."""

from __future__ import annotations

import ast
import inspect

from firmware_sim.drive import programming, services
from firmware_sim.drive.config import DriveConfig
from firmware_sim.drive.node import DriveNode
from firmware_sim.drive.services import DriveServicesHost
from protocol.image import ControllerImage


def _interface_members() -> set[str]:
    tree = ast.parse(inspect.getsource(DriveServicesHost))
    body = tree.body[0].body  # type: ignore[attr-defined]
    names = {n.target.id for n in body if isinstance(n, ast.AnnAssign)}
    return names | {n.name for n in body if isinstance(n, ast.FunctionDef)}


def _used_of_the_node() -> set[str]:
    """Attributes read or written on ``self.node`` or on a local ``node = self.node``, by the
    server and the programming services it is made of."""
    used = set()
    for n in (n for part in (services.UdsServer, programming.ProgrammingServices)
              for n in ast.walk(ast.parse(inspect.getsource(part)))):
        if not isinstance(n, ast.Attribute):
            continue
        owner = n.value
        if (isinstance(owner, ast.Attribute) and owner.attr == "node"
                and isinstance(owner.value, ast.Name) and owner.value.id == "self") \
                or (isinstance(owner, ast.Name) and owner.id == "node"):
            used.add(n.attr)
    return used


def test_the_interface_is_exactly_what_the_services_use() -> None:
    used = _used_of_the_node()
    assert {"load_image", "reboot", "sequencer", "flash", "state", "counters"} <= used
    assert _interface_members() == used


def test_the_drive_node_provides_the_whole_interface(fcpid_image: ControllerImage) -> None:
    node = DriveNode(fcpid_image, DriveConfig(node_id=3), lambda *frame: None)
    missing = [name for name in sorted(_interface_members()) if not hasattr(node, name)]
    assert missing == []
    assert node.services.node is node
    assert node.identity == (1, 3)
