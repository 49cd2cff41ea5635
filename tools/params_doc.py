"""Print the params TOML reference (keys, defaults, rules, rationale) as a Markdown table.

    python tools/params_doc.py              # print it
    python tools/readme_sections.py         # rewrite docs/controller.md's table with it
"""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from host.params import SCHEMA  # noqa: E402
from protocol.tomlschema import schema_table  # noqa: E402


def params_table() -> str:
    """The reference table of every params TOML key."""
    return schema_table(SCHEMA)


if __name__ == "__main__":
    print(params_table())
