"""``fcpid campaign``: robustness over many plants, seeds and controllers, on Dask.

A campaign spec (TOML, see docs/campaigns.md) names the controllers, the experiments, the
noise seeds and the plants: platform files, and a grid or a seeded random sample over platform
parameters (:data:`SCALE_PARAMETERS`, or any key of the platform schema set outright). Every
case (plant, controller, seed) is one independent co-simulation (:mod:`workbench.cosim_runner`)
running the experiments in order from a restarted axis, so a case is a pure function of its
spec: the same spec gives the same table whatever the number of workers or the order they
finish in.

The image is **shared** (one image built on the nominal plant runs on every plant: the drift
case, a stale image on a changed plant) or built **per plant** (tuned by critical
proportioning, its friction identified by ``fcpid identify``'s own tests on that plant, then
built: the realistic case, identification error included). Controllers switch the image's
``flags`` as the drive does; ``oracle`` is the PID baseline plus the plant's own friction of
the previous period (the bound, emulator only).

Results stream into ``OUT/cases.csv`` as cases finish (CSV: appendable one row at a time with
the standard library, readable anywhere; Parquet would need pyarrow and cannot be appended
row by row). A rerun with the same ``--out`` reads it and runs only the cases it lacks; a case
that fails is recorded with its error and the rest go on. When every case is in, the table is
rewritten in case order and the report is written (:mod:`workbench.campaign_report`).
"""

from __future__ import annotations

import copy
import csv
import hashlib
import io
import itertools
import json
import math
import os
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import AbstractContextManager, contextmanager
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from firmware_sim.platform.config import SCHEMA as PLATFORM_SCHEMA
from firmware_sim.platform.config import PlatformConfig, platform_from_mapping
from host.identification.options import IdentifyOptions
from host.image_builder import build_controller_image, quantized_header
from host.jsonio import write_atomically, write_json
from host.observer_design import with_observer_tuning
from host.params import REFERENCE_PARAMS, params_from_mapping
from protocol.image import FeatureFlag, parse_image
from protocol.tomlschema import (
    ConfigError,
    file_error,
    parse_toml_bytes,
    parse_toml_text,
    toml_text,
)
from workbench.cosim_runner import CosimSequenceRunner, identify_on_cosim
from workbench.cosim_tuning import ziegler_nichols
from workbench.identify_report import friction_truth, params_toml
from workbench.study import CONTROLLERS, EXPERIMENTS, ORACLE, Plan, controller_setup, run_experiment

FORMAT_VERSION = 1
"""Bumped when a case's figures or the table's layout change meaning: a rerun into an
``--out`` of another version starts nothing and says so."""
REFERENCE = "reference"
"""The built-in reference platform, as a platform file name in a spec."""
SHARED, PER_PLANT = "shared", "per-plant"

SCALE_PARAMETERS: dict[str, str] = {
    "friction.scale": "f_max, f_k and m_v of both directions times this (friction.drift)",
    "friction.scale_cw": "f_max, f_k and m_v moving cw times this",
    "friction.scale_ccw": "f_max, f_k and m_v moving ccw times this",
    "axis.inertia_scale": "load and motor inertia times this",
    "memory.slip_distance_rad": "the frictional memory's slip distance both ways (rad)",
}
"""Plant parameters beyond the platform file's own keys (which a spec may also set outright,
e.g. ``gyro.delay_samples``). Scales multiply the platform's value after the keys set
outright."""

FIGURE_COLUMNS: dict[str, tuple[str, ...]] = {
    "square": ("steady_state_error_deg_s", "response_time_ms", "overshoot_pct",
               "response_time_reason"),
    "ramp": ("lowest_smooth_speed_deg_s", "lowest_smooth_speed_at_most_deg_s",
             "lowest_smooth_speed_reason"),
    "isolation": ("max_error_deg", "isolation_db", "base_amplitude_deg"),
}
"""The figures of each experiment (workbench.study) that the table keeps, as ``experiment.key``."""


class CampaignError(ValueError):
    """A spec or an output directory that cannot be used; the message says why."""


@dataclass(frozen=True)
class ImageSpec:
    """How the controller image of the cases is made."""

    mode: str = SHARED
    params_text: str = ""
    """The params TOML (gains, limits, scalings; friction unless identified)."""
    params_origin: str = str(REFERENCE_PARAMS)
    image_bytes: bytes = b""
    """Shared mode: run this image (its flags switched per controller) instead of building."""
    tune: bool = True
    identify: bool = False
    identify_seed: int = 1
    identification: IdentifyOptions = field(default_factory=IdentifyOptions)
    platform: int = 0
    """Shared mode: the index of the platform file the image is built on (no parameters)."""

    def identity(self) -> dict[str, Any]:
        return {"mode": self.mode, "params_sha256": _sha(self.params_text.encode()),
                "image_sha256": _sha(self.image_bytes), "tune": self.tune,
                "identify": self.identify, "identify_seed": self.identify_seed,
                "identification": asdict(self.identification), "platform": self.platform}


@dataclass(frozen=True)
class Plant:
    """One plant: a platform file with parameters applied (``error`` if they do not make a
    valid platform: its cases are recorded with it)."""

    index: int
    platform_name: str
    parameters: dict[str, float | int]
    config: PlatformConfig | None
    error: str = ""


@dataclass(frozen=True)
class Case:
    """One co-simulation: plant (an index into the spec's plants), controller, noise seed."""

    index: int
    plant: int
    controller: str
    seed: int


@dataclass
class CampaignSpec:
    """A validated spec and its cases, in table order (plant, then controller, then seed)."""

    name: str
    origin: str
    controllers: tuple[str, ...]
    experiments: tuple[str, ...]
    seeds: tuple[int, ...]
    plan: Plan
    image: ImageSpec
    platform_names: tuple[str, ...]
    parameter_names: tuple[str, ...]
    plants: list[Plant]
    nominal: PlatformConfig
    """The platform the shared image is built on: ``image.platform``'s file as it is."""
    cases: list[Case] = field(default_factory=list)

    @property
    def figure_columns(self) -> list[str]:
        """``experiment.key`` of every figure the table keeps."""
        return [f"{e}.{k}" for e in self.experiments for k in FIGURE_COLUMNS[e]]

    @property
    def header(self) -> list[str]:
        """The table's columns."""
        return ["case", "plant", "platform", *self.parameter_names, "controller", "seed",
                *self.figure_columns, "sim_time_s", "error"]

    def fingerprint(self) -> str:
        """What the cases' results depend on, hashed: the output directory of another spec
        is refused."""
        doc = {"version": FORMAT_VERSION, "controllers": self.controllers,
               "experiments": self.experiments, "seeds": self.seeds, "plan": asdict(self.plan),
               "image": self.image.identity(), "nominal": asdict(self.nominal),
               "plants": [{"platform": p.platform_name, "parameters": p.parameters,
                           "config": asdict(p.config) if p.config else p.error}
                          for p in self.plants]}
        return _sha(json.dumps(doc, sort_keys=True, default=repr).encode())


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


# -- the spec ------------------------------------------------------------------------------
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


# -- what runs on the workers (pure functions of their arguments) -------------------------
def prepare_image(image: ImageSpec, platform: PlatformConfig) -> dict[str, Any]:
    """The image the cases of ``platform`` run: {"image": bytes, "info": {...}} or
    {"error": text}. Never raises: a failure is the cases' result."""
    start = time.monotonic()
    try:
        if image.image_bytes:
            return {"image": image.image_bytes, "info": {"source": image.params_origin}}
        params = params_from_mapping(parse_toml_text(image.params_text, image.params_origin))
        info: dict[str, Any] = {"source": image.params_origin}
        if image.tune:
            params = ziegler_nichols(params, platform).params
            info["tuned"] = {"kp": params.kp, "ki": params.ki, "kd": params.kd,
                             "kpos": params.kpos, "loop_bandwidth_hz": params.loop_bandwidth_hz}
            if not image.identify:  # identification chooses it with the axis's own figures
                params, info["observer"] = with_observer_tuning(
                    params, quantized_header(params).scalings)
        if image.identify:
            factory = build_controller_image(params.with_features(FeatureFlag.pid_baseline()))
            report = identify_on_cosim(factory, platform, image.identification,
                                       image.identify_seed)
            if "error" in report:
                raise RuntimeError(f"identification: {report['error']}")
            params = params_from_mapping(parse_toml_text(params_toml(report, params),
                                                         "identified params"))
            truth = friction_truth(platform)
            info["identified"] = {d: {k: report[d][k] for k in ("f_max", "f_k", "omega_s",
                                                                 "m_v")} for d in truth}
            info["truth"] = truth
            info["identification_sim_time_s"] = report["sim_time_s"]
        data = build_controller_image(params).to_bytes()
        info["elapsed_s"] = time.monotonic() - start
        return {"image": data, "info": info}
    except Exception as exc:  # any failure is this plant's result, recorded, never fatal
        return {"error": f"image: {type(exc).__name__}: {exc}"}


def run_case(case: Case, platform: PlatformConfig, prepared: dict[str, Any],
             experiments: tuple[str, ...], plan: Plan) -> dict[str, Any]:
    """One case: the experiments in order on a co-simulation of ``platform`` running the
    prepared image with ``case.controller``'s flags, seeded from ``case.seed``. Returns
    {"figures": {column: value}, "sim_time_s"} or {"error": text}; never raises."""
    if "error" in prepared:
        return {"error": prepared["error"]}
    try:
        features, oracle = controller_setup(case.controller)
        image = parse_image(prepared["image"])
        image = replace(image, coefficients=replace(image.coefficients, flags=int(features)),
                        _encoded=b"")
        runner = CosimSequenceRunner(image, platform, seed=case.seed, oracle=oracle)
        plan = replace(plan, isolation_base_hz=platform.base.frequency_hz)
        scalings = image.header.scalings
        figures: dict[str, Any] = {}
        for experiment in experiments:
            doc, _ = run_experiment(experiment, runner, scalings, plan)
            for key in FIGURE_COLUMNS[experiment]:
                figures[f"{experiment}.{key}"] = doc.get(key)
        return {"figures": figures, "sim_time_s": runner.sim_ticks * runner.period_s}
    except Exception as exc:  # a failing case is recorded with its error, never fatal
        return {"error": f"{type(exc).__name__}: {exc}"}


# -- the table -----------------------------------------------------------------------------
def cell(value: Any) -> str:
    """A table cell: floats exactly (shortest round-trip repr), None as empty."""
    if value is None:
        return ""
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float):
        return repr(value)
    return str(value)


def case_row(spec: CampaignSpec, case: Case, result: Mapping[str, Any]) -> dict[str, str]:
    """The table row of a finished case."""
    plant = spec.plants[case.plant]
    row = {"case": str(case.index), "plant": str(plant.index), "platform": plant.platform_name,
           **{name: cell(plant.parameters[name]) for name in spec.parameter_names},
           "controller": case.controller, "seed": str(case.seed)}
    figures = result.get("figures", {})
    row.update({column: cell(figures.get(column)) for column in spec.figure_columns})
    row["sim_time_s"] = cell(result.get("sim_time_s"))
    row["error"] = result.get("error", "")
    return row


class CaseTable:
    """``cases.csv``: one row per finished case, appended as it finishes (completion order),
    rewritten in case order when the campaign is complete."""

    def __init__(self, path: Path, header: list[str]) -> None:
        self.path = path
        self.header = header

    def load(self) -> dict[int, dict[str, str]]:
        """The rows already recorded, by case (the last row of a case wins: a retried case).
        A row cut short by a kill is dropped, and the file truncated to its last whole row."""
        if not self.path.exists():
            return {}
        data = self.path.read_bytes()
        whole = data[:data.rfind(b"\n") + 1]
        if len(whole) != len(data):
            with self.path.open("r+b") as fh:
                fh.truncate(len(whole))
        reader = csv.reader(io.StringIO(whole.decode("utf-8"), newline=""))
        header = next(reader, None)
        if header is None:
            return {}
        if header != self.header:
            raise CampaignError(f"{self.path}: its columns are not this campaign's")
        rows = {}
        for values in reader:
            if len(values) == len(header) and values[0].isdigit():
                rows[int(values[0])] = dict(zip(header, values, strict=True))
        return rows

    def append(self, row: Mapping[str, str]) -> None:
        new = not self.path.exists() or self.path.stat().st_size == 0
        buffer = io.StringIO(newline="")
        writer = csv.writer(buffer, lineterminator="\n")
        if new:
            writer.writerow(self.header)
        writer.writerow([row[c] for c in self.header])
        with self.path.open("a", encoding="utf-8", newline="") as fh:
            fh.write(buffer.getvalue())  # one write per row: a kill leaves whole rows
            fh.flush()

    def rewrite(self, rows: Mapping[int, Mapping[str, str]]) -> None:
        """The finished table: every row in case order (atomically replaced)."""
        buffer = io.StringIO(newline="")
        writer = csv.writer(buffer, lineterminator="\n")
        writer.writerow(self.header)
        for index in sorted(rows):
            writer.writerow([rows[index][c] for c in self.header])
        write_atomically(self.path, buffer.getvalue())


# -- running it on Dask --------------------------------------------------------------------
def default_workers() -> int:
    """One worker process per core this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (
        os.cpu_count() or 1)


def local_workers(workers: int | None) -> str:
    """How many local workers run, in words."""
    count = workers or default_workers()
    return f"{count} local worker process{'es' if count != 1 else ''}"


def dask_available() -> bool:
    try:
        import distributed  # noqa: F401
    except ImportError:
        return False
    return True


@contextmanager
def dask_client(workers: int | None = None, scheduler: str | None = None) -> Iterator[Any]:
    """A Dask client: of ``scheduler`` (an existing cluster, e.g. tcp://127.0.0.1:8786), or
    of a LocalCluster with ``workers`` single-threaded processes (default one per core),
    listening on 127.0.0.1 only and without a dashboard."""
    if not dask_available():
        raise CampaignError("fcpid campaign runs on Dask: pip install -e '.[campaign]' "
                            "(dask.distributed)")
    import logging

    from distributed import Client, LocalCluster

    if scheduler is not None:
        client = Client(scheduler, timeout="20s")
        try:
            yield client
        finally:
            client.close()
        return
    cluster = LocalCluster(n_workers=workers or default_workers(), threads_per_worker=1,
                           processes=True, host="127.0.0.1", dashboard_address=None,
                           silence_logs=logging.ERROR)
    client = Client(cluster)
    try:
        yield client
    finally:
        client.close()
        cluster.close()


Progress = Callable[[int, int, int], None]
"""(cases done, of them failed, total cases)."""


@dataclass
class Outcome:
    """What :func:`run_campaign` did: the finished table's rows and the counts."""

    rows: dict[int, dict[str, str]]
    ran: int
    reused: int
    prepared: dict[str, dict[str, Any]]
    elapsed_s: float


def _image_key(spec: CampaignSpec, plant: Plant) -> str:
    return "shared" if spec.image.mode == SHARED else f"plant-{plant.index}"


def _image_platform(spec: CampaignSpec, plant: Plant) -> PlatformConfig | None:
    return spec.nominal if spec.image.mode == SHARED else plant.config


def open_output(spec: CampaignSpec, out_dir: Path) -> CaseTable:
    """The output directory's table, after checking the directory holds this campaign's
    results or none (``spec.json`` records its fingerprint)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    marker = out_dir / "spec.json"
    fingerprint = spec.fingerprint()
    if marker.exists():
        try:
            recorded = json.loads(marker.read_text(encoding="utf-8")).get("fingerprint")
        except (OSError, ValueError):
            recorded = None
        if recorded != fingerprint:
            raise CampaignError(f"{out_dir} holds the results of another campaign spec (or "
                                "another version of this one): use another --out, or remove it")
    else:
        write_atomically(marker, json.dumps({"fingerprint": fingerprint, "spec": spec.origin,
                                             "format": FORMAT_VERSION}, indent=2) + "\n")
    return CaseTable(out_dir / "cases.csv", spec.header)


def _load_prepared(directory: Path, key: str) -> dict[str, Any] | None:
    image, info = directory / f"{key}.fcpimg", directory / f"{key}.json"
    if image.exists() and info.exists():
        return {"image": image.read_bytes(), "info": json.loads(info.read_text("utf-8"))}
    return None


def _save_prepared(directory: Path, key: str, prepared: Mapping[str, Any]) -> None:
    write_atomically(directory / f"{key}.fcpimg", prepared["image"])
    write_json(str(directory / f"{key}.json"), dict(prepared["info"]))


def run_campaign(spec: CampaignSpec, out_dir: Path,
                 connect: Callable[[], AbstractContextManager[Any]],
                 progress: Progress | None = None, retry_failed: bool = False) -> Outcome:
    """Run every case of ``spec`` not yet in ``out_dir``'s table on the Dask client that
    ``connect()`` opens (only if a case is missing; e.g. ``lambda: dask_client(2)``),
    recording each as it finishes; returns the complete table (rewritten in case order)."""
    start = time.monotonic()
    table = open_output(spec, out_dir)
    rows = table.load()
    if retry_failed:
        rows = {i: r for i, r in rows.items() if not r["error"]}
    pending = [c for c in spec.cases if c.index not in rows]
    reused = len(spec.cases) - len(pending)
    failed = sum(1 for r in rows.values() if r["error"])
    say = progress or (lambda done, failed, total: None)
    say(reused, failed, len(spec.cases))
    images_dir = out_dir / "images"
    prepared: dict[str, dict[str, Any]] = {}
    for plant in spec.plants:
        key = _image_key(spec, plant)
        if key not in prepared and (found := _load_prepared(images_dir, key)) is not None:
            prepared[key] = found
    for case in pending:
        plant = spec.plants[case.plant]
        if plant.config is None:  # not a valid platform: recorded without a worker
            rows[case.index] = case_row(spec, case, {"error": plant.error})
            table.append(rows[case.index])
            failed += 1
    pending = [c for c in pending if spec.plants[c.plant].config is not None]
    say(len(rows), failed, len(spec.cases))
    if pending:
        with connect() as client:
            failed = _run_on(client, spec, pending, table, rows, prepared, images_dir,
                             failed, say)
    table.rewrite(rows)
    return Outcome(rows, len(spec.cases) - reused, reused,
                   {k: v["info"] for k, v in prepared.items()},
                   time.monotonic() - start)


def _run_on(client: Any, spec: CampaignSpec, pending: list[Case], table: CaseTable,
            rows: dict[int, dict[str, str]], prepared: dict[str, dict[str, Any]],
            images_dir: Path, failed: int, say: Progress) -> int:
    """Submit the images still to make and the pending cases; record each case as it
    finishes (``rows``, ``table``). Returns the count of failed cases."""
    from distributed import as_completed

    futures: dict[Any, tuple[str, Any]] = {}
    images: dict[str, Any] = {}
    for case in pending:
        plant = spec.plants[case.plant]
        key = _image_key(spec, plant)
        if key not in images:
            if key in prepared:
                [images[key]] = client.scatter([prepared[key]], hash=False)
            else:
                images[key] = client.submit(prepare_image, spec.image,
                                            _image_platform(spec, plant), pure=False,
                                            key=f"prepare-{key}-{_nonce()}")
                futures[images[key]] = ("image", key)
        future = client.submit(run_case, case, plant.config, images[key], spec.experiments,
                               spec.plan, pure=False, key=f"case-{case.index}-{_nonce()}")
        futures[future] = ("case", case)
    for future in as_completed(list(futures)):
        kind, what = futures.pop(future)
        try:
            result = future.result()
        except Exception as exc:  # the worker died or the cluster went away: recorded
            result = {"error": f"{type(exc).__name__}: {exc}"}
        if kind == "image":
            if "image" in result:
                _save_prepared(images_dir, what, result)
                prepared[what] = result
            continue
        rows[what.index] = case_row(spec, what, result)
        table.append(rows[what.index])
        failed += bool(rows[what.index]["error"])
        say(len(rows), failed, len(spec.cases))
    return failed


def _nonce() -> str:
    """Unique task keys per invocation: a cluster that saw an earlier run of the same case
    (a rerun after a kill) must run it again, not hand back a stale or lost result."""
    return os.urandom(6).hex()


def summarize(spec: CampaignSpec, outcome: Outcome, where: str) -> dict[str, Any]:
    """The campaign's JSON document: what ran, where, and the robustness statistics."""
    from workbench.campaign_report import statistics

    rows = [outcome.rows[i] for i in sorted(outcome.rows)]
    image = (f"{spec.image.mode}: " + (spec.image.params_origin if spec.image.image_bytes else
             f"{Path(spec.image.params_origin).name}"
             + (", tuned" if spec.image.tune else "")
             + (", friction identified" if spec.image.identify else ", friction as given")))
    return {
        "name": spec.name, "spec": spec.origin, "fingerprint": spec.fingerprint(),
        "controllers": list(spec.controllers), "experiments": list(spec.experiments),
        "seeds": len(spec.seeds), "plants": len(spec.plants),
        "parameters": list(spec.parameter_names), "image": image,
        "cases": len(rows), "failed": sum(1 for r in rows if r["error"]),
        "ran": outcome.ran, "reused": outcome.reused, "workers": where,
        "sim_time_s": sum(float(r["sim_time_s"]) for r in rows if r["sim_time_s"]),
        "elapsed_s": outcome.elapsed_s, "images": outcome.prepared,
        "statistics": statistics(rows, spec.controllers, spec.experiments),
    }


def write_results(spec: CampaignSpec, outcome: Outcome, out_dir: Path, where: str
                  ) -> dict[str, Any]:
    """campaign.json, report.md, report.html and the plots; returns the JSON document."""
    from workbench.campaign_report import write_report

    summary = summarize(spec, outcome, where)
    rows = [outcome.rows[i] for i in sorted(outcome.rows)]
    write_report(summary, rows, spec.parameter_names, out_dir)
    write_json(str(out_dir / "campaign.json"), summary)
    return summary
