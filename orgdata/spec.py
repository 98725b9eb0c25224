"""Render specs: TOML files parsed into small typed dataclasses, every key checked.

Built-in specs (``paper``, ``preview``, ``test``) live in the top-level ``render_specs/*.toml``,
installed as ``orgdata/specs`` (pyproject.toml). A spec argument that is an existing file is that file;
a bare name is a built-in only (never a folder of the current directory).

Every key carries its constraint in its dataclass field's metadata (a numeric range or a set of
allowed values), so validation is one loop over the schema and an error always names the file,
the key, the value and what is allowed.

**Identity vs execution.** A dataset's identity is what changes its rows or their layout: image,
camera, lights, render quality, views, row groups and shard size (plus seed, renderer and object
set, kept in the plan). :data:`EXECUTION_KEYS` (device, per-object timeout, worker recycling
limits) only change how a run executes: they are excluded from :attr:`RenderSpec.hash`, may
differ between a run and its resume or between slices, and are recorded per object instead.
:data:`ADDED_KEYS` (identity keys added later, e.g. ``job.texture_max_side_px``) count only when
set away from their default, which is what orgdata did before them.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import tomllib
from dataclasses import dataclass, field, fields
from importlib import resources
from pathlib import Path
from typing import Any

__all__ = ["RenderSpec", "SpecError", "load_spec", "spec_from_dict", "BUILTIN_SPECS", "EXECUTION_KEYS",
           "ADDED_KEYS",
           "BLENDER_VIEW_TRANSFORMS", "spec_diff", "builtin_spec_text", "iter_schema", "constraint_text"]


class SpecError(ValueError):
    """A render spec is malformed; the message names the file and key."""


Range = tuple[float, float]

#: Blender 5.0.1's ``ColorManagedViewSettings.view_transform`` values (tests/test_spec.py checks
#: this list against bpy itself).
BLENDER_VIEW_TRANSFORMS = ("Standard", "ACES 1.3", "ACES 2.0", "Khronos PBR Neutral", "AgX", "Filmic",
                           "Filmic Log", "False Color", "Raw")


def _key(default, *, lo=None, hi=None, lo_open=False, choices=None, execution=False, factory=False,
         path=False, added=False):
    """A spec key: its default and its constraint (inclusive numeric range, allowed values, or
    ``path``: a folder path, ``""`` for none; relative paths are relative to the spec file).
    ``added``: an identity key whose default is what orgdata did before the key existed; it is
    left out of the identity while at that default (:data:`ADDED_KEYS`)."""
    meta = {"lo": lo, "hi": hi, "lo_open": lo_open, "choices": choices, "execution": execution,
            "path": path, "added": added}
    if factory:
        return field(default_factory=default, metadata=meta)
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class ImageSpec:
    width: int = _key(256, lo=8, hi=8192)
    height: int = _key(256, lo=8, hi=8192)


@dataclass(frozen=True)
class CameraSpec:
    vfov_deg: Range = _key((30.0, 70.0), lo=1.0, hi=170.0)
    #: Elevation of the camera above the object's bounding-sphere centre, seen from it; pitch = -elevation.
    elevation_deg: Range = _key((-5.0, 50.0), lo=-89.0, hi=89.0)
    roll_deg: Range = _key((-10.0, 10.0), lo=-90.0, hi=90.0)
    yaw_deg: Range = _key((0.0, 360.0), lo=-360.0, hi=720.0)
    #: Bounding-sphere diameter as a fraction of the shorter image side (≤ 1 keeps the object in frame).
    fill: Range = _key((0.6, 0.9), lo=0.0, hi=1.0, lo_open=True)
    max_attempts: int = _key(200, lo=1, hi=100_000)


@dataclass(frozen=True)
class LightSpec:
    count: tuple[int, int] = _key((1, 3), lo=0, hi=64)
    types: tuple[str, ...] = _key(("AREA", "POINT", "SUN"), choices=("AREA", "POINT", "SUN", "SPOT"))
    #: Watts for POINT/AREA lights at distance 1 of a unit object; scaled by distance².
    energy_w: Range = _key((20.0, 80.0), lo=0.0, hi=1e7)
    sun_strength: Range = _key((0.5, 2.0), lo=0.0, hi=1e7)
    #: Light distance in units of the object's bounding radius.
    distance: Range = _key((3.0, 6.0), lo=1.0, hi=1e4, lo_open=True)
    elevation_deg: Range = _key((15.0, 80.0), lo=-90.0, hi=90.0)
    world_strength: Range = _key((0.3, 1.0), lo=0.0, hi=1e7)
    #: ``uniform``: a white world of ``world_strength``; ``hdri``: an environment map per view
    #: (map, rotation about Z and strength drawn per view; the lights above are added to it).
    world: str = _key("uniform", choices=("uniform", "hdri"))
    #: Use the 8 CC0 maps shipped with Blender (orgdata.blender.world.BUILTIN_HDRIS).
    hdri_builtin: bool = _key(True)
    #: A folder of the user's own maps (*.exr, *.hdr), added to the built-in ones.
    hdri_dir: str = _key("", path=True)
    hdri_strength: Range = _key((0.6, 1.4), lo=0.0, hi=1e7)
    hdri_rotation_deg: Range = _key((0.0, 360.0), lo=-360.0, hi=720.0)


@dataclass(frozen=True)
class RenderSettings:
    # EEVEE is left out on purpose: without a GPU it falls back to software GL (~1 min a frame).
    engine: str = _key("CYCLES", choices=("CYCLES", "BLENDER_WORKBENCH"))
    samples: int = _key(16, lo=1, hi=1 << 24)
    denoise: bool = _key(False)
    device: str = _key("auto", choices=("auto", "cpu", "gpu"), execution=True)
    view_transform: str = _key("Standard", choices=BLENDER_VIEW_TRANSFORMS)
    max_bounces: int = _key(4, lo=0, hi=1024)
    #: OIDN guiding-pass prefilter: ACCURATE denoises albedo and normal first (3 OIDN passes).
    denoise_prefilter: str = _key("ACCURATE", choices=("NONE", "FAST", "ACCURATE"))
    denoise_quality: str = _key("HIGH", choices=("HIGH", "BALANCED", "FAST"))
    #: Cycles adaptive sampling noise threshold; 0 = off (every pixel gets ``samples``).
    adaptive_threshold: float = _key(0.0, lo=0.0, hi=1.0)
    light_tree: bool = _key(True)
    #: Cycles renders only the pixel rectangle that holds the object's projected vertices (a
    #: border render, 2 px margin; the rest of the frame is transparent, as without it): the
    #: empty background costs neither samples nor denoising. The whole frame when a vertex is
    #: behind the camera. Off: the whole frame always (the old behaviour).
    crop_to_object: bool = _key(False)
    #: Cycles only: on the object's rim, replace the render's alpha (a Monte-Carlo estimate of
    #: the coverage, noisy at few samples, untouched by the denoiser) by the exact coverage
    #: through Cycles' pixel filter, traced on the rendered triangles
    #: (orgdata.geometry.coverage.exact_rim_alpha), wherever the render's alpha agrees with it
    #: within its sampling noise and the surface there is opaque. Off: the render's alpha.
    exact_rim_alpha: bool = _key(False, added=True)
    #: Reflective and refractive caustics.
    caustics: bool = _key(True)
    #: Render the object's contact shadow on the ground (a Cycles shadow catcher at z = 0) into
    #: the row's ``shadow_alpha`` channel; the RGBA and the mask stay the object's own.
    contact_shadows: bool = _key(False)
    #: Samples and resolution (fraction of the image size) of the shadow-catcher render.
    shadow_samples: int = _key(16, lo=1, hi=1 << 24)
    shadow_scale: float = _key(0.5, lo=0.05, hi=1.0)
    #: OIDN on the shadow render's catcher pass (one pass, FAST prefilter; few samples speckle).
    shadow_denoise: bool = _key(True)
    #: How the contact shadow is made: ``cycles`` the shadow-catcher render above; ``traced``
    #: occlusion rays from the ground towards the view's lights and environment through the
    #: object's triangles (orgdata.geometry.ground_shadow), at ``shadow_scale``, no second render.
    shadow_method: str = _key("cycles", choices=("cycles", "traced"), added=True)
    #: ``traced``: environment sample directions per view (each point or area light gets a
    #: quarter of them, at least 4; a sun 4), shared by every ground pixel.
    shadow_rays: int = _key(64, lo=1, hi=1 << 16, added=True)
    #: Cycles: the largest value of one indirect-light sample (``sample_clamp_indirect``;
    #: brighter samples are scaled down: fewer fireflies, a little bias); 0 = no clamp. 10 is
    #: Blender's default, what every render got before the key existed.
    sample_clamp_indirect: float = _key(10.0, lo=0.0, hi=1e7, added=True)
    #: Cycles: the same for direct light (``sample_clamp_direct``; 0 = none, Blender's default).
    sample_clamp_direct: float = _key(0.0, lo=0.0, hi=1e7, added=True)
    #: Cycles: blur glossy closures after blurry bounces (``blur_glossy``, 0 = off; Blender's
    #: default 1, as before the key existed): fewer glossy-caustic fireflies, a little bias.
    blur_glossy: float = _key(1.0, lo=0.0, hi=10.0, added=True)
    #: Cycles path guiding (``use_guiding``, surface and volume; CPU only: OptiX, CUDA and the
    #: other GPU backends ignore it) trained on the first ``guiding_training_samples`` samples.
    path_guiding: bool = _key(False, added=True)
    guiding_training_samples: int = _key(128, lo=0, hi=1 << 24, added=True)
    #: With ``adaptive_threshold`` > 0: the samples every pixel gets before Cycles may stop it
    #: (0 = Cycles' automatic minimum, as before the key existed).
    adaptive_min_samples: int = _key(0, lo=0, hi=1 << 24, added=True)


@dataclass(frozen=True)
class JobSpec:
    views: int = _key(6, lo=1, hi=1000)
    timeout_s: float = _key(600.0, lo=0.0, hi=1e7, lo_open=True, execution=True)
    worker_max_objects: int = _key(50, lo=1, hi=10 ** 9, execution=True)
    #: Memory cap of a render worker, MB: its data limit (RLIMIT_DATA) while it works on an
    #: object, so an object that needs more fails as `input` ("needs more than N MB") instead of
    #: growing until the OOM killer ends other jobs; a worker whose resident memory after an
    #: object is above it is also replaced. An idle Blender worker holds ~0.5 GB of data, a
    #: 1.3M-triangle object ~1.2 GB: 8192 leaves room for the 5M-triangle budget. Set it to
    #: at most the node's memory divided by the workers on it (docs/render.md).
    worker_max_rss_mb: int = _key(8192, lo=100, hi=10 ** 7, execution=True)
    #: Rows per Parquet row group (the unit of random access; ≤ 64).
    row_group_rows: int = _key(16, lo=1, hi=64)
    #: Close a shard after about this many bytes.
    shard_max_bytes: int = _key(512 * 1024 * 1024, lo=1024, hi=1 << 40)
    #: Triangle budget per object: a mesh above it fails as `input` before it is rendered.
    max_triangles: int = _key(5_000_000, lo=1, hi=10 ** 10, execution=True)
    #: Pixel budget per texture (width × height as its header declares it): a texture above it
    #: fails its object as `input` before any importer decodes it. Like the triangle budget it
    #: decides only whether an object is rendered, never how a rendered row looks (execution).
    max_texture_px: int = _key(16384 * 16384, lo=1, hi=1 << 40, execution=True)
    #: Longest texture side, px, that is imported (0: off). A texture with a longer side is
    #: imported as a downscaled copy (Lanczos, alpha kept) with a `texture-downscaled` warning:
    #: an 8K map on a 512² view costs memory and load time and shows nothing an image a few
    #: times the render's side does not. It changes the RGB of textured objects (identity).
    texture_max_side_px: int = _key(0, lo=0, hi=1 << 20, added=True)
    #: OS containment of render workers (Landlock, orgdata.sandbox): ``auto`` confines each
    #: worker to the assets' folders, the Python/Blender installation and its scratch and
    #: dataset folders where the kernel allows it (else says once that containment rests on the
    #: sanitiser alone); ``required`` makes that a setup error; ``off`` never confines.
    sandbox: str = _key("auto", choices=("auto", "required", "off"), execution=True)


@dataclass(frozen=True)
class ExposureSpec:
    """The exposure rule (orgdata.geometry.exposure): ``median`` scales all light (lights and
    world together) per view so the median luminance of the object's pixels lands in
    ``median_luminance`` with at most ``max_clipped_fraction`` of them clipped; the factor is
    recorded per row (``exposure_scale``)."""

    mode: str = _key("off", choices=("off", "median"))
    #: Target range of the median object luminance, sRGB-encoded display values.
    median_luminance: Range = _key((0.25, 0.6), lo=0.0, hi=1.0, lo_open=True)
    #: Largest change, in stops (factor 2^±max_stops).
    max_stops: float = _key(4.0, lo=0.0, hi=16.0)
    #: Share of the object's pixels that may have a channel at the clip point (light is scaled
    #: down further when more would; this wins over the range's lower bound).
    max_clipped_fraction: float = _key(0.02, lo=0.0, hi=1.0)


_SECTIONS = {"image": ImageSpec, "camera": CameraSpec, "lights": LightSpec,
             "render": RenderSettings, "job": JobSpec, "exposure": ExposureSpec}

#: ``section.key`` names that only change how a run executes (not part of the dataset's identity).
EXECUTION_KEYS = frozenset(f"{sec}.{f.name}" for sec, cls in _SECTIONS.items() for f in fields(cls)
                           if f.metadata.get("execution"))

#: ``section.key`` -> default of identity keys added after datasets existed: left out of the
#: identity (and :attr:`RenderSpec.hash`) while at their default, so a spec that does not use
#: them keeps the hash, and its rows the ``spec_hash``, that it had before they were added.
ADDED_KEYS = {f"{sec}.{f.name}": f.default for sec, cls in _SECTIONS.items() for f in fields(cls)
              if f.metadata.get("added")}

BUILTIN_SPECS = ("paper", "preview", "test")


@dataclass(frozen=True)
class RenderSpec:
    name: str = "default"
    image: ImageSpec = field(default_factory=ImageSpec)
    camera: CameraSpec = field(default_factory=CameraSpec)
    lights: LightSpec = field(default_factory=LightSpec)
    render: RenderSettings = field(default_factory=RenderSettings)
    job: JobSpec = field(default_factory=JobSpec)
    exposure: ExposureSpec = field(default_factory=ExposureSpec)

    def to_dict(self) -> dict[str, Any]:
        return json.loads(json.dumps(dataclasses.asdict(self)))

    def identity(self) -> dict[str, Any]:
        """Every key that changes the rows or their layout (the name and :data:`EXECUTION_KEYS` left out)."""
        return _identity(self.to_dict())

    @property
    def hash(self) -> str:
        """sha256 over :meth:`identity`: equal hashes ⇔ the same rows from the same objects and seed."""
        return hashlib.sha256(json.dumps(self.identity(), sort_keys=True).encode()).hexdigest()

    def with_overrides(self, views: int | None = None, device: str | None = None) -> "RenderSpec":
        spec = self
        if views is not None:
            spec = dataclasses.replace(spec, job=dataclasses.replace(spec.job, views=int(views)))
        if device is not None:
            spec = dataclasses.replace(spec, render=dataclasses.replace(spec.render, device=device))
        _validate(spec, "<overrides>")
        return spec


def _identity(d: dict) -> dict:
    d = json.loads(json.dumps(d))
    d.pop("name", None)
    for k in EXECUTION_KEYS:
        sec, key = k.split(".")
        d.get(sec, {}).pop(key, None)
    for k, default in ADDED_KEYS.items():
        sec, key = k.split(".")
        if isinstance(d.get(sec), dict) and d[sec].get(key, default) == default:
            d[sec].pop(key, None)
    return d


def spec_diff(old: dict, new: dict) -> list[tuple[str, Any, Any]]:
    """``[(section.key, old value, new value)]`` for every identity key that differs between two
    spec dicts (``RenderSpec.to_dict()`` or a plan's ``spec``); keys present in one only count."""
    a, b = _identity(old), _identity(new)
    out = []
    for sec in sorted(set(a) | set(b)):
        sa, sb = a.get(sec, {}), b.get(sec, {})
        if not isinstance(sa, dict) or not isinstance(sb, dict):
            if sa != sb:
                out.append((sec, sa, sb))
            continue
        for key in sorted(set(sa) | set(sb)):
            va, vb = sa.get(key, "<absent>"), sb.get(key, "<absent>")
            if va != vb:
                out.append((f"{sec}.{key}", va, vb))
    return out


def iter_schema():
    """``(section, dataclass field)`` for every key of every table (tests walk it)."""
    for sec, cls in _SECTIONS.items():
        for f in fields(cls):
            yield sec, f


def constraint_text(f) -> str:
    """What a key allows, in words (used in every error about that key)."""
    m = f.metadata
    if m.get("choices"):
        return "one of " + ", ".join(repr(c) for c in m["choices"])
    if m.get("path"):
        return "a folder path ('' for none)"
    if m.get("lo") is not None:
        lb = "(" if m.get("lo_open") else "["
        return f"a value in {lb}{m['lo']}, {m['hi']}]"
    return "true or false"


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
                raise SpecError(f"{where}: '{key}' must be a non-empty list of strings, got {value!r}")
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


def _check_key(where: str, name: str, f, value) -> None:
    m = f.metadata
    items = value if isinstance(value, tuple) else (value,)
    if m.get("path"):
        if "\x00" in value or (value and not value.strip()):
            raise SpecError(f"{where}: '{name}' = {value!r} is not allowed; allowed: {constraint_text(f)}")
    elif m.get("choices"):
        bad = [x for x in items if x not in m["choices"]]
        if bad:
            what = "has unknown values " + ", ".join(repr(b) for b in bad) if isinstance(value, tuple) \
                else f"= {value!r} is not allowed"
            raise SpecError(f"{where}: '{name}' {what}; allowed: {constraint_text(f)}")
    elif m.get("lo") is not None:
        lo, hi = m["lo"], m["hi"]
        for x in items:
            if x < lo or x > hi or (m.get("lo_open") and x == lo):
                shown = list(value) if isinstance(value, tuple) else value
                raise SpecError(f"{where}: '{name}' = {shown} must lie in "
                                f"{'(' if m.get('lo_open') else '['}{lo}, {hi}]")


def _validate(spec: RenderSpec, where: str) -> None:
    for sec, f in iter_schema():
        _check_key(where, f"{sec}.{f.name}", f, getattr(getattr(spec, sec), f.name))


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


def builtin_spec_text(name: str) -> str:
    """The TOML text of a built-in spec (package data)."""
    if name not in BUILTIN_SPECS:
        raise SpecError(f"{name!r} is not a built-in spec (built-in names: {', '.join(BUILTIN_SPECS)})")
    return (builtin_specs_dir() / f"{name}.toml").read_text(encoding="utf-8")


def builtin_spec_description(name: str) -> str:
    """The comment paragraph that opens built-in spec ``name``, as one line (never cut)."""
    lines = []
    for line in builtin_spec_text(name).splitlines():
        if not line.startswith("#"):
            break
        lines.append(line.lstrip("#").strip())
    return " ".join(x for x in lines if x)


def builtin_specs_dir():
    """Where the built-in specs are: ``render_specs/`` beside the package in a source checkout
    (also what an editable install imports), else ``orgdata/specs`` of an installed wheel (the
    same files, packaged by pyproject.toml)."""
    checkout = Path(__file__).resolve().parent.parent / "render_specs"
    if (checkout / f"{BUILTIN_SPECS[0]}.toml").is_file():
        return checkout
    return resources.files("orgdata") / "specs"


def load_spec(path_or_name: str | Path) -> RenderSpec:
    """Load a spec from a TOML file, or a built-in name (``paper``, ``preview``, ``test``).

    An existing file wins; otherwise only a built-in name is accepted: a folder called ``preview``
    in the current directory is not a spec."""
    p = Path(path_or_name)
    if p.is_file():
        try:
            text = p.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as e:
            raise SpecError(f"{p}: cannot read spec file ({e})") from None
        where, stem = str(p), p.stem
    elif str(path_or_name) in BUILTIN_SPECS:
        text, where, stem = builtin_spec_text(str(path_or_name)), f"<built-in spec {path_or_name}>", str(path_or_name)
    elif p.is_dir():
        raise SpecError(f"{path_or_name}: is a directory, not a spec file "
                        f"(give a .toml file or a built-in name: {', '.join(BUILTIN_SPECS)})")
    else:
        raise SpecError(f"{path_or_name}: no such spec file (built-in names: {', '.join(BUILTIN_SPECS)})")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise SpecError(f"{where}: not valid TOML: {e}") from None
    if p.is_file():
        _resolve_paths(data, p.resolve().parent)
    return spec_from_dict(data, where=where, name=stem)


def _resolve_paths(data: dict, base: Path) -> None:
    """Make relative folder keys (``path=True``) absolute against the spec file's folder, so a
    spec means the same wherever the command runs (and the plan records the absolute path)."""
    for sec, f in iter_schema():
        tab = data.get(sec)
        if f.metadata.get("path") and isinstance(tab, dict) and isinstance(tab.get(f.name), str):
            v = tab[f.name]
            if v and "\x00" not in v and v.strip() and not Path(v).expanduser().is_absolute():
                tab[f.name] = str(base / v)
            elif v.startswith("~"):
                tab[f.name] = str(Path(v).expanduser())
