"""A campaign's spec as data: its image, plants and cases, and the table's columns."""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field
from typing import Any

from firmware_sim.platform.config import PlatformConfig
from host.identification.options import IdentifyOptions
from host.params import REFERENCE_PARAMS
from workbench.study import Plan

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
        return {"mode": self.mode, "params_sha256": sha256_hex(self.params_text.encode()),
                "image_sha256": sha256_hex(self.image_bytes), "tune": self.tune,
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
        return sha256_hex(json.dumps(doc, sort_keys=True, default=repr).encode())


def sha256_hex(data: bytes) -> str:
    """The SHA-256 of ``data``, as hex."""
    return hashlib.sha256(data).hexdigest()

