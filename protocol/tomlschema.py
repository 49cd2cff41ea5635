"""Schema machinery for the project's TOML files (controller params, platform), pure.

A schema maps ``section`` (dotted for nested tables, e.g. ``friction.cw``) to keys, each with
a default (or :data:`REQUIRED`), a validity check, the rule in words and its meaning/rationale.
:func:`resolve` validates a parsed document against it: unknown sections and keys, missing
required keys, wrong types and out-of-range values are errors naming ``section.key``.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

REQUIRED = object()
"""Marker: the key has no default."""
TOML_INT_RANGE = (-(1 << 63), (1 << 63) - 1)
"""The integers TOML defines (64-bit signed); Python's tomllib reads any size, and a larger
one overflows the float or the fixed-point field it becomes."""

Check = Callable[[Any], bool]


class ConfigError(ValueError):
    """A TOML file is unreadable, incomplete or inconsistent; the message names the key."""


def positive(x: float) -> bool:
    return x > 0.0


def non_negative(x: float) -> bool:
    return x >= 0.0


def anything(_: object) -> bool:
    return True


@dataclass(frozen=True)
class Key:
    """One TOML key: default (or REQUIRED), validity check, the rule in words, and why."""

    default: Any
    check: Check
    rule: str
    doc: str
    kind: type = float


Schema = dict[str, dict[str, Key]]

FRICTION_KEYS: dict[str, Key] = {
    "f_max": Key(REQUIRED, positive, "> 0", "N·m, maximum static (breakaway) friction"),
    "f_k": Key(REQUIRED, non_negative, ">= 0", "N·m, Coulomb friction"),
    "omega_s": Key(REQUIRED, positive, "> 0", "rad/s, Stribeck speed"),
    "m_v": Key(REQUIRED, non_negative, ">= 0", "N·m·s/rad, viscous friction coefficient"),
}
"""Friction per direction, shared by the params TOML and the platform TOML (magnitudes, SI)."""


def _flatten(doc: Mapping[str, Any], schema: Schema, prefix: str = "") -> dict[str, dict]:
    """Nested TOML tables -> {"a.b": {...}}; rejects sections the schema does not have."""
    out: dict[str, dict[str, Any]] = {}
    own: dict[str, Any] = {}
    for name, value in doc.items():
        section = f"{prefix}{name}"
        if isinstance(value, Mapping):
            if section not in schema and not any(s.startswith(section + ".") for s in schema):
                raise ConfigError(f"unknown section [{section}]")
            out.update(_flatten(value, schema, section + "."))
        elif prefix:
            own[name] = value
        else:
            raise ConfigError(f"unknown key at top level: {name!r}")
    if prefix:
        section = prefix[:-1]
        if own and section not in schema:
            raise ConfigError(f"unknown key {section}.{next(iter(own))}")
        if section in schema:
            out[section] = {**out.get(section, {}), **own}
    return out


def _check_integer(where: str, value: int) -> None:
    if not TOML_INT_RANGE[0] <= value <= TOML_INT_RANGE[1]:
        digits = len(str(abs(value)))
        shown = str(value) if digits <= 24 else f"an integer of {digits} digits"
        raise ConfigError(f"{where}: {shown} is outside TOML's 64-bit integers")


def _check_integers(value: Any, where: str) -> None:
    """Every integer of a parsed document within :data:`TOML_INT_RANGE` (``where``: its key)."""
    if isinstance(value, bool):
        return
    if isinstance(value, int):
        _check_integer(where, value)
    elif isinstance(value, Mapping):
        for key, item in value.items():
            _check_integers(item, f"{where}.{key}" if where else str(key))
    elif isinstance(value, list):
        for index, item in enumerate(value):
            _check_integers(item, f"{where}[{index}]")


def _value(where: str, spec: Key, raw: Any) -> Any:
    if spec.kind is bool:
        if not isinstance(raw, bool):
            raise ConfigError(f"{where}: expected true or false, got {raw!r}")
        return raw
    if spec.kind is str:
        if not isinstance(raw, str):
            raise ConfigError(f"{where}: expected a string, got {raw!r}")
        if not spec.check(raw):
            raise ConfigError(f"{where}: {raw!r} violates {spec.rule}")
        return raw
    if isinstance(raw, bool) or not isinstance(raw, int | float):
        raise ConfigError(f"{where}: expected a number, got {raw!r}")
    if spec.kind is int and not isinstance(raw, int):
        raise ConfigError(f"{where}: expected an integer, got {raw!r}")
    if isinstance(raw, int):
        _check_integer(where, raw)
    value = spec.kind(raw)
    if isinstance(value, float) and not math.isfinite(value):
        raise ConfigError(f"{where}: {raw!r} is not finite")
    if not spec.check(value):
        raise ConfigError(f"{where}: {raw!r} violates {spec.rule}")
    return value


def resolve(doc: Mapping[str, Any], schema: Schema) -> dict[str, dict[str, Any]]:
    """Validate ``doc`` against ``schema`` and fill in defaults: {section: {key: value}}."""
    given = _flatten(doc, schema)
    resolved: dict[str, dict[str, Any]] = {}
    for section, keys in schema.items():
        table = given.get(section, {})
        for key in table:
            if key not in keys:
                raise ConfigError(f"unknown key {section}.{key}")
        resolved[section] = {}
        for key, spec in keys.items():
            if key in table:
                resolved[section][key] = _value(f"{section}.{key}", spec, table[key])
            elif spec.default is REQUIRED:
                raise ConfigError(f"missing required key {section}.{key}")
            else:
                resolved[section][key] = spec.default
    return resolved


def toml_text(data: bytes, origin: str) -> str:
    """The text of a TOML file's bytes (TOML is UTF-8); ConfigError naming ``origin``."""
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{origin}: not valid TOML (not UTF-8: byte 0x{data[exc.start]:02x} "
                          f"at offset {exc.start})") from None


def parse_toml_bytes(data: bytes, origin: str) -> dict[str, Any]:
    """Decode and parse a TOML file's bytes; ConfigError naming ``origin`` for either."""
    return parse_toml_text(toml_text(data, origin), origin)


def parse_toml_text(text: str, origin: str) -> dict[str, Any]:
    """Parse TOML text; syntax errors, and integers beyond TOML's 64 bits (which tomllib
    reads, of any size), become ConfigError naming ``origin``."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{origin}: not valid TOML ({exc})") from None
    try:
        _check_integers(doc, "")
    except ConfigError as exc:
        raise ConfigError(f"{origin}: {exc}") from None
    return doc


def file_error(path: str | Path, exc: OSError) -> ConfigError:
    """The ConfigError for a file that could not be read (callers do the reading: this package
    performs no I/O)."""
    if isinstance(exc, FileNotFoundError):
        return ConfigError(f"{path}: no such file")
    return ConfigError(f"{path}: cannot read ({exc.strerror})")


def schema_table(schema: Schema) -> str:
    """A Markdown reference table of every key: default, rule, meaning and rationale."""
    lines = ["| key | default | rule | meaning and rationale |", "|---|---|---|---|"]
    for section, keys in schema.items():
        for key, spec in keys.items():
            if spec.default is REQUIRED:
                default = "**required**"
            elif isinstance(spec.default, bool):
                default = str(spec.default).lower()
            elif isinstance(spec.default, str):
                default = f'"{spec.default}"'
            else:
                default = str(spec.default)
            rule, doc = (text.replace("|", "\\|") for text in (spec.rule, spec.doc))
            lines.append(f"| `{section}.{key}` | {default} | {rule} | {doc} |")
    return "\n".join(lines)
