"""Print the params TOML reference (keys, defaults, rules, rationale) as a Markdown table.

    python tools/params_doc.py

README.md embeds this output between the ``params-reference`` markers; a test keeps them equal.
"""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from host.params import REQUIRED, SCHEMA  # noqa: E402


def params_table() -> str:
    """The reference table of every params TOML key."""
    lines = ["| key | default | rule | meaning and rationale |", "|---|---|---|---|"]
    for section, keys in SCHEMA.items():
        for key, spec in keys.items():
            default = "**required**" if spec.default is REQUIRED else (
                str(spec.default).lower() if isinstance(spec.default, bool) else str(spec.default))
            lines.append(f"| `{section}.{key}` | {default} | {spec.rule} | {spec.doc} |")
    return "\n".join(lines)


if __name__ == "__main__":
    print(params_table())
