"""Print the params TOML reference (keys, defaults, rules, rationale) as a Markdown table.

    python tools/params_doc.py

Rewrites the docs/controller.md section between the ``params-reference`` markers; a test
keeps them equal.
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
    from tools import readme_sections

    readme_sections.write_section("params-reference", params_table(),
                                  readme_sections.section("params-reference").path)
