"""Replace a generated section of a Markdown file (README.md by default) between its
begin/end markers."""

from __future__ import annotations

from pathlib import Path

README = Path(__file__).resolve().parent.parent / "README.md"


def generated_section(text: str, name: str) -> tuple[int, int]:
    """(start, end) offsets of the body between ``<!-- NAME:begin ...-->`` and its end marker."""
    begin = text.index(f"<!-- {name}:begin")
    start = text.index("\n", begin) + 1
    return start, text.index(f"<!-- {name}:end -->")


def write_section(name: str, body: str, path: Path = README) -> None:
    """Rewrite the README section ``name`` with ``body``."""
    text = path.read_text(encoding="utf-8")
    start, end = generated_section(text, name)
    path.write_text(text[:start] + body.strip() + "\n" + text[end:], encoding="utf-8")


def read_section(name: str, path: Path = README) -> str:
    """The current body of the README section ``name``."""
    text = path.read_text(encoding="utf-8")
    start, end = generated_section(text, name)
    return text[start:end].strip()
