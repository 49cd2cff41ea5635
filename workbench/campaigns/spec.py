"""Reading a campaign spec (TOML, docs/campaigns.md) into a
:class:`~workbench.campaigns.model.CampaignSpec`: its controllers, experiments, seeds, image,
and plants (platform files with a grid or a seeded sample of parameters applied)."""

from __future__ import annotations

import copy
import itertools
import math
from collections.abc import Mapping
from dataclasses import fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from firmware_sim.platform.config import SCHEMA as PLATFORM_SCHEMA
from firmware_sim.platform.config import PlatformConfig, platform_from_mapping
from host.identification.options import IdentifyOptions
from host.params import REFERENCE_PARAMS, params_from_mapping
from protocol.image import parse_image
from protocol.tomlschema import (
    ConfigError,
    file_error,
    parse_toml_bytes,
    parse_toml_text,
    toml_text,
)
from workbench.campaigns.model import (
    PER_PLANT,
    REFERENCE,
    SCALE_PARAMETERS,
    SHARED,
    CampaignSpec,
    Case,
    ImageSpec,
    Plant,
)
from workbench.study import CONTROLLERS, EXPERIMENTS, ORACLE, Plan


def _table(doc: Mapping[str, Any], name: str, allowed: set[str]) -> Mapping[str, Any]:
    table = doc.get(name, {})
    if not isinstance(table, Mapping):
        raise ConfigError(f"[{name}] must be a table")
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise ConfigError(f"unknown key {name}.{unknown[0]} (known: {', '.join(sorted(allowed))})")
    return table


def _names(value: Any, where: str, known: tuple[str, ...]) -> tuple[str, ...]:
    if not isinstance(value, list) or not value or not all(isinstance(v, str) for v in value):
        raise ConfigError(f"{where}: a non-empty list of names ({', '.join(known)})")
    for name in value:
        if name not in known:
            raise ConfigError(f"{where}: unknown {name!r} (one of {', '.join(known)})")
    if len(set(value)) != len(value):
        raise ConfigError(f"{where}: a name is listed twice")
    return tuple(value)


def _seeds(value: Any) -> tuple[int, ...]:
    if isinstance(value, int) and not isinstance(value, bool) and 1 <= value < 0xFFFF:
        seeds = tuple(range(1, value + 1))
    elif isinstance(value, list) and value and all(
            isinstance(v, int) and not isinstance(v, bool) for v in value):
        seeds = tuple(value)
    else:
        raise ConfigError("campaign.seeds: a count (seeds 1..N) or a list of seeds")
    if len(set(seeds)) != len(seeds) or not all(0 <= s < 0xFFFF for s in seeds):
        raise ConfigError("campaign.seeds: distinct integers in 0..65534")
    return seeds


def _plan(table: Mapping[str, Any]) -> Plan:
    names = {f.name for f in fields(Plan)} - {"isolation_base_hz"}
    table = _table({"plan": table}, "plan", names)
    plan = Plan()
    for key, value in table.items():
        kind = type(getattr(plan, key))
        if isinstance(value, bool) or not isinstance(value, int | float) or (
                kind is int and not isinstance(value, int)) or not value > 0:
            raise ConfigError(f"plan.{key}: a positive {kind.__name__}, got {value!r}")
        plan = replace(plan, **{key: kind(value)})
    return plan


def _identification(table: Mapping[str, Any]) -> IdentifyOptions:
    options = IdentifyOptions()
    known = {f.name: f for f in fields(IdentifyOptions)}
    for key, value in table.items():
        if key not in known:
            raise ConfigError(f"unknown key image.identification.{key}")
        default = getattr(options, key)
        if isinstance(default, tuple) or key == "fallback_omega_s_rad_s":
            if not isinstance(value, list) or not all(
                    isinstance(v, int | float) and not isinstance(v, bool) for v in value):
                raise ConfigError(f"image.identification.{key}: a list of numbers")
            value = tuple(float(v) for v in value)
        elif isinstance(value, bool) or not isinstance(value, int | float) or (
                isinstance(default, int) and not isinstance(value, int)):
            raise ConfigError(f"image.identification.{key}: expected "
                              f"{type(default).__name__}, got {value!r}")
        options = replace(options, **{key: value})
    return options


def _read(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except OSError as exc:
        raise file_error(path, exc) from None


def _image(table: Mapping[str, Any], base: Path, platforms: int) -> ImageSpec:
    table = _table({"image": table}, "image", {"mode", "params", "file", "tune", "identify",
                                              "identify_seed", "identification", "platform"})
    mode = table.get("mode", SHARED)
    if mode not in (SHARED, PER_PLANT):
        raise ConfigError(f"image.mode: {SHARED!r} or {PER_PLANT!r}, got {mode!r}")
    for key in ("tune", "identify"):
        if not isinstance(table.get(key, False), bool):
            raise ConfigError(f"image.{key}: true or false")
    seed = table.get("identify_seed", 1)
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 0xFFFF:
        raise ConfigError("image.identify_seed: an integer in 0..65534")
    platform = table.get("platform", 0)
    if isinstance(platform, bool) or not isinstance(platform, int) or not (
            0 <= platform < platforms):
        raise ConfigError(f"image.platform: the index of a platform file (0..{platforms - 1})")
    if "file" in table:
        if mode != SHARED or any(k in table for k in ("params", "tune", "identify",
                                                       "identification")):
            raise ConfigError("image.file: a shared image as it is (without params, tune, "
                              "identify or identification)")
        path = base / str(table["file"])
        data = _read(path)
        parse_image(data)
        return ImageSpec(mode, image_bytes=data, tune=False, platform=platform,
                         params_origin=str(path))
    params_path = base / str(table["params"]) if "params" in table else REFERENCE_PARAMS
    text = toml_text(_read(params_path), str(params_path))
    params_from_mapping(parse_toml_text(text, str(params_path)))  # refused here, not per case
    return ImageSpec(mode, text, str(params_path), tune=table.get("tune", True),
                     identify=table.get("identify", False), identify_seed=seed,
                     identification=_identification(table.get("identification", {})),
                     platform=platform)


def _parameter_kind(name: str) -> type:
    """float, or int for an integer key of the platform schema; ConfigError if unknown."""
    if name in SCALE_PARAMETERS:
        return float
    section, _, key = name.rpartition(".")
    spec = PLATFORM_SCHEMA.get(section, {}).get(key)
    if spec is None or spec.kind not in (int, float) or section == "seed":
        raise ConfigError(f"unknown plant parameter {name!r}: a platform key such as "
                          f"gyro.delay_samples, or one of {', '.join(SCALE_PARAMETERS)}")
    return spec.kind


def _number(value: Any, kind: type, where: str) -> float | int:
    if isinstance(value, bool) or not isinstance(value, int | float) or (
            kind is int and not isinstance(value, int)) or not math.isfinite(value):
        raise ConfigError(f"{where}: expected {'an integer' if kind is int else 'a number'}, "
                          f"got {value!r}")
    return kind(value)


def _plant_points(plants: Mapping[str, Any], count_platforms: int
                  ) -> tuple[tuple[str, ...], list[tuple[int, dict[str, float | int]]]]:
    """(parameter names, [(platform index, parameters)]) of the grid or the sample."""
    if "grid" in plants and "sample" in plants:
        raise ConfigError("plants: a grid or a sample, not both")
    if "sample" in plants:
        sample = plants["sample"]
        if not isinstance(sample, Mapping):
            raise ConfigError("[plants.sample] must be a table")
        count, seed = sample.get("count"), sample.get("seed", 0)
        if isinstance(count, bool) or not isinstance(count, int) or count < 1:
            raise ConfigError("plants.sample.count: a positive integer")
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ConfigError("plants.sample.seed: a non-negative integer")
        ranges: dict[str, tuple[float | int, float | int]] = {}
        for name, bounds in sample.items():
            if name in ("count", "seed"):
                continue
            kind = _parameter_kind(name)
            if not isinstance(bounds, list) or len(bounds) != 2:
                raise ConfigError(f"plants.sample.{name}: [lowest, highest]")
            lo, hi = (_number(b, kind, f"plants.sample.{name}") for b in bounds)
            if hi < lo:
                raise ConfigError(f"plants.sample.{name}: highest below lowest")
            ranges[name] = (lo, hi)
        rng = np.random.default_rng(seed)
        points = []
        for _ in range(count):
            platform = int(rng.integers(count_platforms)) if count_platforms > 1 else 0
            values: dict[str, float | int] = {}
            for name, (lo, hi) in ranges.items():
                values[name] = (int(rng.integers(lo, hi + 1)) if _parameter_kind(name) is int
                                else float(rng.uniform(lo, hi)))
            points.append((platform, values))
        return tuple(ranges), points
    grid = plants.get("grid", {})
    if not isinstance(grid, Mapping):
        raise ConfigError("[plants.grid] must be a table")
    axes: dict[str, list[float | int]] = {}
    for name, values in grid.items():
        kind = _parameter_kind(name)
        if not isinstance(values, list) or not values:
            raise ConfigError(f"plants.grid.{name}: a non-empty list of values")
        axes[name] = [_number(v, kind, f"plants.grid.{name}") for v in values]
    points = [(platform, dict(zip(axes, combo, strict=True)))
              for platform in range(count_platforms)
              for combo in itertools.product(*axes.values())]
    return tuple(axes), points


def _put(doc: dict[str, Any], section: str, key: str, value: Any) -> None:
    table = doc
    for part in section.split("."):
        table = table.setdefault(part, {})
    table[key] = value


def plant_platform(doc: Mapping[str, Any], base_dir: Path | None,
                   parameters: Mapping[str, float | int]) -> PlatformConfig:
    """A platform file's document with ``parameters`` applied (keys set outright first, then
    the scales of :data:`SCALE_PARAMETERS` on the result), validated like a platform file."""
    doc = copy.deepcopy(dict(doc))
    for name, value in parameters.items():
        if name == "memory.slip_distance_rad":
            for direction in ("cw", "ccw"):
                _put(doc, "memory", f"slip_distance_{direction}_rad", value)
        elif name not in SCALE_PARAMETERS:
            section, _, key = name.rpartition(".")
            _put(doc, section, key, value)
    given = platform_from_mapping(doc, base_dir)
    for name, value in parameters.items():
        if name == "friction.scale":
            _put(doc, "friction", "drift", given.friction.drift * value)
        elif name in ("friction.scale_cw", "friction.scale_ccw"):
            direction = name.removeprefix("friction.scale_")
            friction = getattr(given.friction, direction)
            for key in ("f_max", "f_k", "m_v"):
                _put(doc, f"friction.{direction}", key, getattr(friction, key) * value)
        elif name == "axis.inertia_scale":
            _put(doc, "axis", "load_inertia_kg_m2", given.axis.load_inertia_kg_m2 * value)
            _put(doc, "axis", "motor_inertia_kg_m2", given.axis.motor_inertia_kg_m2 * value)
    return platform_from_mapping(doc, base_dir)


def _platform_file(name: Any, base: Path) -> tuple[str, dict[str, Any], Path | None]:
    if not isinstance(name, str):
        raise ConfigError("plants.platforms: a list of platform TOML files")
    if name == REFERENCE:
        return name, {}, None
    path = base / name
    doc = parse_toml_bytes(_read(path), str(path))
    try:
        platform_from_mapping(doc, path.resolve().parent)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    return name, doc, path.resolve().parent


def parse_spec(doc: Mapping[str, Any], origin: str, base: Path) -> CampaignSpec:
    """A campaign spec from its parsed TOML (``base``: the directory paths are relative to)."""
    top = set(doc) - {"campaign", "image", "plants", "plan"}
    if top:
        raise ConfigError(f"unknown table or key {sorted(top)[0]!r} (known: campaign, image, "
                          "plants, plan)")
    if "campaign" not in doc:  # or an empty file would run 30 default cases nobody asked for
        raise ConfigError(("an empty spec" if not doc else "no [campaign] table") +
                          ": a spec has at least a [campaign] table, what runs (controllers, "
                          "experiments, seeds); [image], [plants] and [plan] have defaults "
                          "(docs/campaigns.md)")
    campaign = _table(doc, "campaign", {"name", "controllers", "experiments", "seeds"})
    names = (*CONTROLLERS, ORACLE)
    controllers = _names(campaign.get("controllers", list(CONTROLLERS)),
                         "campaign.controllers", names)
    controllers = tuple(c for c in names if c in controllers)
    experiments = _names(campaign.get("experiments", ["square", "isolation"]),
                         "campaign.experiments", EXPERIMENTS)
    experiments = tuple(e for e in EXPERIMENTS if e in experiments)  # the order they run in
    seeds = _seeds(campaign.get("seeds", 10))
    plants_table = _table(doc, "plants", {"platforms", "grid", "sample"})
    platform_names = plants_table.get("platforms", [REFERENCE])
    if not isinstance(platform_names, list) or not platform_names:
        raise ConfigError("plants.platforms: a non-empty list of platform TOML files "
                          f"({REFERENCE!r}: the built-in reference)")
    platforms = [_platform_file(name, base) for name in platform_names]
    image = _image(doc.get("image", {}), base, len(platforms))
    parameter_names, points = _plant_points(plants_table, len(platforms))
    plants = []
    for index, (platform, values) in enumerate(points):
        name, pdoc, pdir = platforms[platform]
        try:
            config, error = plant_platform(pdoc, pdir, values), ""
        except ConfigError as exc:
            config, error = None, f"ConfigError: {exc}"
        plants.append(Plant(index, name, values, config, error))
    _, ndoc, ndir = platforms[image.platform]
    spec = CampaignSpec(str(campaign.get("name", Path(origin).stem)), origin, controllers,
                        experiments, seeds, _plan(doc.get("plan", {})), image,
                        tuple(platform_names), parameter_names, plants,
                        platform_from_mapping(ndoc, ndir))
    spec.cases = [Case(i, plant.index, controller, seed) for i, (plant, controller, seed)
                  in enumerate(itertools.product(plants, controllers, seeds))]
    return spec


def load_spec(path: str | Path) -> CampaignSpec:
    """Read and validate a campaign spec file (ConfigError naming the key if it is wrong)."""
    path = Path(path)
    doc = parse_toml_bytes(_read(path), str(path))
    try:
        return parse_spec(doc, str(path), path.resolve().parent)
    except ConfigError as exc:
        message = str(exc)
        raise ConfigError(message if message.startswith(str(path)) else f"{path}: {message}"
                          ) from None

