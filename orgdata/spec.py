"""Render specs: TOML files in ``render_specs/`` parsed into small typed dataclasses.

Unknown keys, wrong types and bad ranges raise :class:`SpecError` naming the file and the key.
The spec hash (sha256 of the canonical JSON of the parsed spec) identifies a dataset's settings:
a rerun into the same directory with another spec is refused.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

__all__ = ["RenderSpec", "SpecError", "load_spec", "spec_from_dict", "BUILTIN_SPECS"]


class SpecError(ValueError):
    """A render spec is malformed; the message names the file and key."""


Range = tuple[float, float]


@dataclass(frozen=True)
class ImageSpec:
    width: int = 256
    height: int = 256


@dataclass(frozen=True)
class CameraSpec:
    vfov_deg: Range = (30.0, 70.0)
    #: Elevation of the camera above the object's bounding-sphere centre, seen from it; pitch = -elevation.
    elevation_deg: Range = (-5.0, 50.0)
    roll_deg: Range = (-10.0, 10.0)
    yaw_deg: Range = (0.0, 360.0)
    #: Bounding-sphere diameter as a fraction of the shorter image side (≤ 1 keeps the object in frame).
    fill: Range = (0.6, 0.9)
    max_attempts: int = 200


@dataclass(frozen=True)
class LightSpec:
    count: tuple[int, int] = (1, 3)
    types: tuple[str, ...] = ("AREA", "POINT", "SUN")
    #: Watts for POINT/AREA lights at distance 1 of a unit object; scaled by distance².
    energy_w: Range = (20.0, 80.0)
    sun_strength: Range = (0.5, 2.0)
    #: Light distance in units of the object's bounding radius.
    distance: Range = (3.0, 6.0)
    elevation_deg: Range = (15.0, 80.0)
    world_strength: Range = (0.3, 1.0)


@dataclass(frozen=True)
class RenderSettings:
    engine: str = "CYCLES"
    samples: int = 16
    denoise: bool = False
    device: str = "auto"
    view_transform: str = "Standard"
    max_bounces: int = 4


@dataclass(frozen=True)
class JobSpec:
    views: int = 6
    timeout_s: float = 600.0
    worker_max_objects: int = 50
    worker_max_rss_mb: int = 4000
    #: Rows per Parquet row group (the unit of random access; ≤ 64).
    row_group_rows: int = 16
    #: Close a shard after about this many bytes.
    shard_max_bytes: int = 512 * 1024 * 1024


@dataclass(frozen=True)
class RenderSpec:
    name: str = "default"
    image: ImageSpec = field(default_factory=ImageSpec)
    camera: CameraSpec = field(default_factory=CameraSpec)
    lights: LightSpec = field(default_factory=LightSpec)
    render: RenderSettings = field(default_factory=RenderSettings)
    job: JobSpec = field(default_factory=JobSpec)

    def to_dict(self) -> dict[str, Any]:
        return json.loads(json.dumps(dataclasses.asdict(self)))

    @property
    def hash(self) -> str:
        """sha256 over everything that changes the labels or pixels (``name`` and job limits excluded)."""
        d = self.to_dict()
        d.pop("name")
        job = d.pop("job")
        d["views"] = job["views"]
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()

    def with_overrides(self, views: int | None = None, device: str | None = None) -> "RenderSpec":
        spec = self
        if views is not None:
            spec = dataclasses.replace(spec, job=dataclasses.replace(spec.job, views=int(views)))
        if device is not None:
            spec = dataclasses.replace(spec, render=dataclasses.replace(spec.render, device=device))
        _validate(spec, "<overrides>")
        return spec


_SECTIONS = {"image": ImageSpec, "camera": CameraSpec, "lights": LightSpec,
             "render": RenderSettings, "job": JobSpec}

BUILTIN_SPECS = ("paper", "preview", "test")


def _coerce(where: str, key: str, value, default):
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise SpecError(f"{where}: '{key}' must be true or false, got {value!r}")
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise SpecError(f"{where}: '{key}' must be an integer, got {value!r}")
        return value
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise SpecError(f"{where}: '{key}' must be a number, got {value!r}")
        return float(value)
    if isinstance(default, str):
        if not isinstance(value, str):
            raise SpecError(f"{where}: '{key}' must be a string, got {value!r}")
        return value
    if isinstance(default, tuple):
        if not isinstance(value, list):
            raise SpecError(f"{where}: '{key}' must be a list, got {value!r}")
        if default and isinstance(default[0], str):
            if not value or not all(isinstance(x, str) for x in value):
                raise SpecError(f"{where}: '{key}' must be a non-empty list of strings")
            return tuple(value)
        if len(value) != 2:
            raise SpecError(f"{where}: '{key}' must be [low, high], got {value!r}")
        kind = int if isinstance(default[0], int) and not isinstance(default[0], bool) else float
        out = []
        for x in value:
            if isinstance(x, bool) or not isinstance(x, (int, float)) or (kind is int and not isinstance(x, int)):
                raise SpecError(f"{where}: '{key}' entries must be {kind.__name__}s, got {value!r}")
            out.append(kind(x))
        if out[0] > out[1]:
            raise SpecError(f"{where}: '{key}' low {out[0]} is above high {out[1]}")
        return tuple(out)
    raise SpecError(f"{where}: unsupported key '{key}'")


def _check_range(where, key, rng, lo, hi, lo_open=False, hi_open=False):
    a, b = rng
    bad = (a < lo or (lo_open and a == lo)) or (b > hi or (hi_open and b == hi))
    if bad:
        lb = "(" if lo_open else "["
        rb = ")" if hi_open else "]"
        raise SpecError(f"{where}: '{key}' = {list(rng)} must lie in {lb}{lo}, {hi}{rb}")


def _validate(spec: RenderSpec, where: str) -> None:
    im, cam, li, r, job = spec.image, spec.camera, spec.lights, spec.render, spec.job
    for k in ("width", "height"):
        if not 8 <= getattr(im, k) <= 8192:
            raise SpecError(f"{where}: 'image.{k}' must be in [8, 8192]")
    _check_range(where, "camera.vfov_deg", cam.vfov_deg, 1.0, 170.0)
    _check_range(where, "camera.elevation_deg", cam.elevation_deg, -89.0, 89.0)
    _check_range(where, "camera.roll_deg", cam.roll_deg, -90.0, 90.0)
    _check_range(where, "camera.yaw_deg", cam.yaw_deg, -360.0, 720.0)
    _check_range(where, "camera.fill", cam.fill, 0.0, 1.0, lo_open=True)
    if cam.max_attempts < 1:
        raise SpecError(f"{where}: 'camera.max_attempts' must be ≥ 1")
    if li.count[0] < 0:
        raise SpecError(f"{where}: 'lights.count' must be ≥ 0")
    unknown = set(li.types) - {"AREA", "POINT", "SUN", "SPOT"}
    if unknown:
        raise SpecError(f"{where}: 'lights.types' has unknown light types {sorted(unknown)}")
    for k in ("energy_w", "sun_strength", "world_strength"):
        _check_range(where, f"lights.{k}", getattr(li, k), 0.0, 1e7)
    _check_range(where, "lights.distance", li.distance, 1.0, 1e4, lo_open=True)
    _check_range(where, "lights.elevation_deg", li.elevation_deg, -90.0, 90.0)
    if r.engine not in ("CYCLES", "BLENDER_WORKBENCH"):
        raise SpecError(f"{where}: 'render.engine' must be CYCLES or BLENDER_WORKBENCH, got {r.engine!r}")
    if r.samples < 1:
        raise SpecError(f"{where}: 'render.samples' must be ≥ 1")
    if r.device not in ("auto", "cpu", "gpu"):
        raise SpecError(f"{where}: 'render.device' must be auto, cpu or gpu, got {r.device!r}")
    if job.views < 1:
        raise SpecError(f"{where}: 'job.views' must be ≥ 1")
    if not 1 <= job.row_group_rows <= 64:
        raise SpecError(f"{where}: 'job.row_group_rows' must be in [1, 64]")
    if job.timeout_s <= 0:
        raise SpecError(f"{where}: 'job.timeout_s' must be > 0")


def spec_from_dict(data: dict, where: str = "<dict>", name: str | None = None) -> RenderSpec:
    """Build and validate a spec from a parsed TOML/JSON mapping."""
    data = dict(data)
    name = data.pop("name", name or "custom")
    if not isinstance(name, str):
        raise SpecError(f"{where}: 'name' must be a string")
    kwargs: dict[str, Any] = {"name": name}
    for sec, value in data.items():
        if sec not in _SECTIONS:
            raise SpecError(f"{where}: unknown section [{sec}] (known: {', '.join(_SECTIONS)})")
        if not isinstance(value, dict):
            raise SpecError(f"{where}: [{sec}] must be a table")
        cls = _SECTIONS[sec]
        defaults = cls()
        known = {f.name for f in fields(cls)}
        sub = {}
        for key, v in value.items():
            if key not in known:
                raise SpecError(f"{where}: unknown key '{sec}.{key}' (known: {', '.join(sorted(known))})")
            sub[key] = _coerce(where, f"{sec}.{key}", v, getattr(defaults, key))
        kwargs[sec] = cls(**sub)
    spec = RenderSpec(**kwargs)
    _validate(spec, where)
    return spec


def _builtin_dir() -> Path:
    # The specs live at the repository top level (render_specs/) next to the package.
    return Path(__file__).resolve().parent.parent / "render_specs"


def load_spec(path_or_name: str | Path) -> RenderSpec:
    """Load a spec from a TOML path, or a built-in name (``paper``, ``preview``, ``test``)."""
    p = Path(path_or_name)
    if not p.exists() and str(path_or_name) in BUILTIN_SPECS:
        p = _builtin_dir() / f"{path_or_name}.toml"
    if not p.exists():
        raise SpecError(f"{path_or_name}: no such spec file (built-in names: {', '.join(BUILTIN_SPECS)})")
    try:
        data = tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as e:
        raise SpecError(f"{p}: not valid TOML: {e}") from None
    return spec_from_dict(data, where=str(p), name=p.stem)
