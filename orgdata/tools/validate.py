"""``orgdata validate``: prove that a dataset directory is what docs/format.md says it is.

Four layers of checks, each problem reported with its shard, row, object and reason:

- ``manifest``: manifest vs files (listed shards exist, sha256/bytes/rows match, nothing unlisted
  or temporary under ``shards/``, no duplicate ``(object_id, view)``, every planned object is done
  with all its views or a recorded failure);
- ``schema``: column names and Arrow types, EXR channels with their pixel types, compression and
  size, the PNG decodes at the row's width × height;
- ``values`` / ``camera``: NaN exactly off the mask, ranges, unit up vectors, K vs vfov and size,
  R a rotation that equals ``rotation_from_angles(pitch, roll, yaw)``, camera above the ground;
- ``physics``: latitude/up recomputed from K and R (:mod:`orgdata.geometry.fields`), pixel
  heights recomputed from the stored depth (:func:`orgdata.geometry.tracer.heights_from_depth`),
  no reconstructed point under the ground. A format-5 row stores neither (its reader derives
  them from exactly those): its schema check is that of its own layout, and the values checks
  run on the derived maps (finite, non-negative pixel heights exactly on the mask: every foot in
  front of the camera);
- ``deep`` (optional): re-import the source with the plan's renderer, re-trace every stored
  view and compare mask, depth and pixel heights.

Work is split into (shard, row group) units and run in parallel on loky's process pool; sha256 of each shard
is its own unit. Tolerances are derived from the stored precision (docs/format.md): FLOAT
channels are PXR24 (24-bit float, relative error ≤ 2⁻¹⁶; format-5 depths keep the mantissa
bits their header's ``orgdata_depth_bits`` says), HALF channels float16.
"""
from __future__ import annotations

import io
import json
import math
import time
from collections import Counter, defaultdict
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import OpenEXR
import tempfile
import pyarrow as pa
import os
from tqdm import tqdm

from ..dataset.records import (FailureClass, done_ids_json, ids_by_shard_json, read_json_tolerant,
                               shard_ids_json)
from ..errors import SetupError, in_words
from ..pools import reusable_executor
from ..dataset.format import (LABEL_CHANNELS, RowRecord, OPTIONAL_CHANNELS, PH_BUDGET_PX, REQUIRED_COLUMNS, SCHEMA,
                              STORED_CHANNELS, STORED_OPTIONAL, decode_png, exr_version, labels_of,
                              rgb_png_of, camera_of, exr_header, RGB_STRUCT_VERSION, RGB_TYPE,
                              warning_counts)
from ..geometry.camera import Camera, focal_from_vfov, rotation_from_angles
from ..geometry.fields import SINGULAR_COS_EPS, latitude_at, up_at
from ..geometry.tracer import heights_from_depth, Tracer
from ..dataset.quality import VIEW_MEASURES, view_measures
from ..fileio import sha256_file
from ..dataset.hf import HF_METADATA_KEY

__all__ = ["Problem", "ValidationReport", "validate_dataset", "check_record", "Tolerances",
           "CHECKS"]

CHECKS = ("manifest", "schema", "values", "camera", "physics", "deep")

#: Relative rounding error of a PXR24 (24-bit float, 15-bit mantissa) value.
PXR24_REL = 2.0 ** -16


@dataclass(frozen=True)
class Tolerances:
    """Agreement bounds, set a few times above the storage precision measured on clean data."""

    latitude_rad: float = 1e-3      # stored as HALF: |λ| ≤ π/2 rounds by ≤ 4.9e-4
    up: float = 2e-3                # float16 components round by ≤ 2.4e-4 (|u| ≤ 1)
    up_norm_sq: float = 3e-3        # |up_x² + up_y² - 1|, two float16 roundings
    ph_abs_px: float = 1e-3         # plus ph_rel_size · max(W, H): depth rounding moves the foot
    ph_rel_size: float = 1e-4
    ground_rel: float = 1e-4        # z ≥ -1e-4 · scale - depth rounding along the ray
    camera: float = 1e-9            # float64 camera columns are exact up to rounding
    deep_mask_frac: float = 2e-3    # share of pixels whose re-traced mask may differ (grazing rays)


@dataclass
class Problem:
    check: str
    message: str
    shard: str | None = None
    row: int | None = None  # row index within the shard
    object_id: str | None = None
    view: int | None = None

    def where(self) -> str:
        parts = []
        if self.shard:
            parts.append(self.shard)
        if self.row is not None:
            parts.append(f"row {self.row}")
        if self.object_id is not None:
            parts.append(f"({self.object_id}:{self.view})" if self.view is not None
                         else f"({self.object_id})")
        return " ".join(parts) or "dataset"

    def __str__(self) -> str:
        return f"[{self.check}] {self.where()}: {self.message}"


@dataclass
class ValidationReport:
    root: str
    problems: list[Problem] = field(default_factory=list)
    shards: int = 0
    rows: int = 0
    objects: int = 0
    failures: int = 0
    failures_by_class: dict = field(default_factory=dict)
    planned: int = 0
    deep_rows: int = 0
    notes: list[str] = field(default_factory=list)
    seconds: float = 0.0
    #: Views whose object imported with warnings (not problems: the view is valid), and
    #: ``{kind: views}`` (orgdata.errors.WARNING_KINDS).
    views_with_warnings: int = 0
    warnings_by_kind: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.problems

    def summary_table(self) -> str:
        by = defaultdict(list)
        for p in self.problems:
            by[p.check].append(p)
        head = (f"orgdata validate {self.root}: {'OK' if self.ok else 'FAILED'} - "
                f"{len(self.problems)} problem(s); {self.rows} views, {self.objects} objects done, "
                f"{self.failures} recorded failures"
                + (" (" + ", ".join(f"{k} {v}" for k, v in sorted(self.failures_by_class.items())) + ")"
                   if self.failures else "")
                + f", {self.shards} shard(s)"
                + (f", {self.deep_rows} views re-traced" if self.deep_rows else "")
                + f" ({self.seconds:.1f} s)")
        lines = [head, f"  {'check':<9} {'problems':>8} {'shards':>6} {'rows':>6} {'objects':>7}"]
        for c in CHECKS:
            ps = by.get(c, [])
            lines.append(f"  {c:<9} {len(ps):>8} {len({p.shard for p in ps if p.shard}):>6} "
                         f"{len({(p.shard, p.row) for p in ps if p.row is not None}):>6} "
                         f"{len({p.object_id for p in ps if p.object_id}):>7}")
        if self.views_with_warnings:
            lines.append(f"  {self.views_with_warnings} views with warnings (not problems: "
                         + ", ".join(f"{k} {v}" for k, v in self.warnings_by_kind.items()) + ")")
        return "\n".join(lines)

    def details(self, limit: int | None = 200, name_of=None) -> str:
        """The problems, one a line (the first ``limit``); ``name_of`` says the parameter the
        last line names (:func:`orgdata.errors.in_words`)."""
        ps = self.problems if limit is None else self.problems[:limit]
        lines = [f"  {p}" for p in ps]
        if limit is not None and len(self.problems) > limit:
            lines.append(in_words(f"  ... {len(self.problems) - limit} more ($max_details 0 for all)", name_of))
        return "\n".join(lines)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["ok"] = self.ok
        return d


# --- per-row checks ----------------------------------------------------------------------------

def _exr_channels(data: bytes):
    """``({name: array}, header)`` of an EXR payload."""
    f = OpenEXR.File(io.BytesIO(data), separate_channels=True)
    return {n: c.pixels for n, c in f.channels().items()}, f.header()


def _depth_rel(header: dict) -> float:
    """Relative rounding of a stored depth: format 5 keeps ``orgdata_depth_bits`` mantissa bits,
    the full layout PXR24's 15."""
    return 2.0 ** -(int(header.get("orgdata_depth_bits", 15)) + 1)


def _check_shadow_alpha(sa: np.ndarray, rgba: np.ndarray) -> list[tuple[str, str]]:
    """The contact-shadow channel: in [0, 1], zero where the object covers the pixel and never
    above ``1 - alpha`` (format.OPTIONAL_CHANNELS; half precision: 1e-3 slack)."""
    out = []
    a = rgba[..., 3].astype(np.float32) / 255.0
    rng_bad = ~((sa >= 0) & (sa <= 1))
    if _count(rng_bad):
        out.append(("values", f"shadow_alpha: {_count(rng_bad)} pixels outside [0, 1] or NaN"))
    over = sa > 1.0 - a + 1e-3
    if _count(over):
        out.append(("values", f"shadow_alpha: {_count(over)} pixels above 1 - alpha (the shadow is only "
                              "where the object does not cover the pixel)"))
    return out

def _count(a) -> int:
    return int(np.count_nonzero(a))


def check_record(rec: RowRecord, ctx: dict, tol: Tolerances = Tolerances()) -> list[tuple[str, str]]:
    """All schema/values/camera/physics checks of one row (a ``to_pylist()`` dict).

    ``ctx`` may carry ``width``, ``height``, ``seed``, ``spec_hash``, ``views`` and ``sources``
    (object_id → source) from the plan. Returns ``[(check, message), ...]``; empty when clean."""
    out: list[tuple[str, str]] = []
    W, H = rec.get("width"), rec.get("height")
    if not (isinstance(W, int) and isinstance(H, int) and W > 0 and H > 0):
        return [("schema", f"width/height {W}x{H} are not positive integers")]
    # plan consistency
    if ctx.get("width") is not None and (W, H) != (ctx["width"], ctx["height"]):
        out.append(("values", f"size {W}x{H} differs from the spec's {ctx['width']}x{ctx['height']}"))
    if ctx.get("seed") is not None and rec.get("seed") != ctx["seed"]:
        out.append(("values", f"seed {rec.get('seed')} differs from the plan's {ctx['seed']}"))
    if ctx.get("spec_hash") and rec.get("spec_hash") not in (None, ctx["spec_hash"]):
        out.append(("values", f"spec_hash {str(rec.get('spec_hash'))[:12]} differs from the plan's "
                              f"{ctx['spec_hash'][:12]}"))
    if ctx.get("views") is not None and not 0 <= int(rec["view"]) < ctx["views"]:
        out.append(("values", f"view {rec['view']} outside [0, {ctx['views']})"))
    src = (ctx.get("sources") or {}).get(rec["object_id"])
    if src is not None and rec.get("source") != src:
        out.append(("values", f"source {rec.get('source')!r} differs from the plan's {src!r}"))

    # --- camera columns
    K = np.asarray(rec["K"], dtype=np.float64).reshape(3, 3)
    R = np.asarray(rec["R"], dtype=np.float64).reshape(3, 3)
    C = np.asarray(rec["camera_position"], dtype=np.float64)
    M = np.asarray(rec["object_to_world"], dtype=np.float64).reshape(4, 4)
    angles = np.array([rec["vfov_deg"], rec["pitch_deg"], rec["roll_deg"], rec["yaw_deg"]], dtype=np.float64)
    cam_ok = True
    for name, a in (("K", K), ("R", R), ("camera_position", C), ("object_to_world", M),
                    ("vfov/pitch/roll/yaw", angles)):
        if not np.isfinite(a).all():
            out.append(("camera", f"{name} has non-finite values"))
            cam_ok = False
    if cam_ok:
        t = tol.camera
        f_exp = focal_from_vfov(H, math.radians(rec["vfov_deg"]))
        if not (0 < rec["vfov_deg"] < 180):
            out.append(("camera", f"vfov_deg {rec['vfov_deg']:.6g} outside (0, 180)"))
        elif abs(K[1, 1] - f_exp) > t * f_exp * 1e3 or abs(K[0, 0] - K[1, 1]) > t * f_exp * 1e3:
            out.append(("camera", f"K focal ({K[0, 0]:.6g}, {K[1, 1]:.6g}) px does not match vfov_deg "
                                  f"{rec['vfov_deg']:.6g} at height {H} (expected {f_exp:.6g})"))
        if abs(K[0, 2] - (W - 1) / 2) > 1e-6 or abs(K[1, 2] - (H - 1) / 2) > 1e-6:
            out.append(("camera", f"K principal point ({K[0, 2]:.6g}, {K[1, 2]:.6g}) is not the image "
                                  f"centre ({(W - 1) / 2}, {(H - 1) / 2}) of a {W}x{H} image"))
        if abs(K[0, 1]) > 1e-9 or abs(K[1, 0]) > 1e-9 or np.abs(K[2] - [0, 0, 1]).max() > 1e-12:
            out.append(("camera", "K is not of the form [[f,0,cx],[0,f,cy],[0,0,1]]"))
        orth = np.abs(R @ R.T - np.eye(3)).max()
        det = float(np.linalg.det(R))
        if orth > 1e-8 or abs(det - 1) > 1e-8:
            out.append(("camera", f"R is not a rotation (|R Rᵀ - I| = {orth:.2g}, det = {det:.6g})"))
        R_exp = rotation_from_angles(*np.radians(angles[1:]))
        dR = np.abs(R - R_exp).max()
        if dR > 1e-7:
            out.append(("camera", f"R differs from rotation_from_angles(pitch {angles[1]:.4g}°, "
                                  f"roll {angles[2]:.4g}°, yaw {angles[3]:.4g}°) by {dR:.3g}"))
        if not C[2] > 0:
            out.append(("camera", f"camera position z = {C[2]:.6g} is not above the ground"))
        if np.abs(M[3] - [0, 0, 0, 1]).max() > 1e-12:
            out.append(("camera", "object_to_world's last row is not (0, 0, 0, 1)"))

    # --- payloads (schema)
    rgba = None
    try:
        rgba = decode_png(rgb_png_of(rec))
        if rgba.shape[:2] != (H, W):
            out.append(("schema", f"rgb_png is {rgba.shape[1]}x{rgba.shape[0]}, row says {W}x{H}"))
            rgba = None
    except Exception as e:
        out.append(("schema", f"rgb_png does not decode as PNG: {type(e).__name__}: {e}"))
    try:
        chans, header = _exr_channels(rec["labels_exr"])
    except Exception as e:
        out.append(("schema", f"labels_exr does not decode as EXR: {type(e).__name__}: {e}"))
        return out
    comp = str(header.get("compression"))
    # the EXR says its layout (format.exr_version): 5 stores depths, mask and matte only
    version = exr_version(header, chans)
    layout, optional = (STORED_CHANNELS, {k: "HALF" for k in STORED_OPTIONAL}) if version >= 5 \
        else (LABEL_CHANNELS, OPTIONAL_CHANNELS)
    bad = False
    missing = sorted(set(layout) - set(chans))
    if missing:
        out.append(("schema", f"labels_exr (format {min(version, 5)} layout) lacks channels {missing}"))
        bad = True
    extra = sorted(set(chans) - set(layout) - set(optional))
    if extra:
        out.append(("schema", f"labels_exr (format {min(version, 5)} layout) has undocumented channels {extra}"))
    for name, kind in layout.items():
        if name not in chans:
            continue
        a = chans[name]
        want = np.float16 if kind == "HALF" else np.float32
        if a.dtype != want:
            out.append(("schema", f"EXR channel {name} is {a.dtype}, documented {kind}"))
            bad = True
        if a.shape != (H, W):
            out.append(("schema", f"EXR channel {name} is {a.shape[1]}x{a.shape[0]}, row says {W}x{H}"))
            bad = True
    for name, kind in optional.items():
        a = chans.get(name)
        if a is None:
            continue
        if a.dtype != (np.float16 if kind == "HALF" else np.float32) or a.shape != (H, W):
            out.append(("schema", f"EXR channel {name} is {a.dtype} {a.shape[1]}x{a.shape[0]}, "
                                  f"documented {kind} {W}x{H}"))
            bad = True
    if "PXR24" not in comp:
        out.append(("schema", f"labels_exr compression is {comp}, documented PXR24"))
    if bad:
        return out
    if version >= 5 and "shadow_alpha_255" in chans:
        k = chans["shadow_alpha_255"].astype(np.float32)
        nonint = ~((k >= 0) & (k <= 255) & (k == np.round(k)))
        if _count(nonint):
            out.append(("values", f"shadow_alpha_255: {_count(nonint)} pixels are not integers 0–255"))
    # every label map, derived ones of a format-5 row included (the one reader), as float32
    L = {k: np.asarray(a, np.float32) for k, a in labels_of(rec).items()}
    if "shadow_alpha" in L and rgba is not None:
        out += _check_shadow_alpha(L["shadow_alpha"], rgba)

    # --- values
    mraw = L["mask"]
    if _count((mraw != 0) & (mraw != 1)):
        out.append(("values", f"mask has {_count((mraw != 0) & (mraw != 1))} pixels that are neither 0 nor 1"))
    m = mraw > 0.5
    nm = _count(m)
    if nm == 0:
        out.append(("values", "mask is empty: the object is not in the view"))
    for name in ("ph_front", "ph_back", "depth_front", "depth_back"):
        a = L[name]
        lo_ok = a >= 0 if name.startswith("ph") else a > 0
        badm = m & ~(np.isfinite(a) & lo_ok)
        if _count(badm):
            out.append(("values", f"{name}: {_count(badm)} mask pixels are not finite and "
                                  f"{'≥ 0' if name.startswith('ph') else '> 0'}"))
        offm = ~m & ~np.isnan(a)
        if _count(offm):
            out.append(("values", f"{name}: {_count(offm)} pixels off the mask have a value (must be NaN)"))
    with np.errstate(invalid="ignore"):
        behind = m & (L["depth_back"] < L["depth_front"] * (1 - 4 * _depth_rel(header)))
    if _count(behind):
        out.append(("values", f"depth_back < depth_front on {_count(behind)} pixels"))
    lat = L["latitude"]
    lat_bad = ~(np.abs(lat) <= math.pi / 2 + 1e-6)
    if _count(lat_bad):
        out.append(("values", f"latitude: {_count(lat_bad)} pixels outside [-π/2, π/2] or NaN"))
    n2 = L["up_x"] ** 2 + L["up_y"] ** 2
    with np.errstate(invalid="ignore"):
        nbad = np.isfinite(n2) & (np.abs(n2 - 1) > tol.up_norm_sq)
    if _count(nbad):
        out.append(("values", f"up: {_count(nbad)} pixels with |up_x² + up_y² - 1| > {tol.up_norm_sq} "
                              f"(worst {np.nanmax(np.abs(n2 - 1)):.3g})"))
    if np.isnan(L["up_x"]).any() != np.isnan(L["up_y"]).any() or _count(np.isnan(L["up_x"]) != np.isnan(L["up_y"])):
        out.append(("values", "up_x and up_y are NaN on different pixels"))
    mf, phm = rec.get("mask_fraction"), rec.get("ph_max_px")
    if mf is not None and abs(mf - nm / (W * H)) > 1e-6:
        out.append(("values", f"mask_fraction column {mf:.6g} differs from the mask's {nm / (W * H):.6g}"))
    if phm is not None and nm:
        with np.errstate(invalid="ignore"):
            real = float(np.nanmax(np.where(m, np.fmax(L["ph_front"], L["ph_back"]), np.nan)))
        # the column holds the traced maximum; a format-5 row's maps are derived within PH_BUDGET_PX of it
        if abs(phm - real) > 1e-3 * max(1.0, real) + (PH_BUDGET_PX if version >= 5 else 0.0):
            out.append(("values", f"ph_max_px column {phm:.6g} differs from the maps' {real:.6g}"))
    out += _quality_problems(rec, rgba, m)
    if not cam_ok:
        return out

    cam = Camera(W, H, K, R, C)
    u, v = cam.pixel_grid()
    if version >= 5:  # derived by the reader from K and R: the checks below would compare it with itself
        return out + _ground_problems(cam, u, v, m, L, _depth_rel(header), tol)

    # --- physics: closed-form fields
    lat_exp = latitude_at(K, R, u, v)
    dl = np.abs(lat - lat_exp)
    if not (np.nanmax(dl) <= tol.latitude_rad):
        out.append(("physics", f"latitude differs from latitude_at(K, R) on {_count(~(dl <= tol.latitude_rad))} "
                               f"pixels, by up to {np.nanmax(dl):.3g} rad (tolerance {tol.latitude_rad})"))
    ux, uy, _ = up_at(K, R, u, v)
    singular = np.cos(lat_exp) < SINGULAR_COS_EPS
    # the singular disc boundary may flip by rounding: only judge pixels clear of it
    clear = np.abs(np.cos(lat_exp) - SINGULAR_COS_EPS) > 1e-4
    nan_wrong = clear & (np.isnan(L["up_x"]) != singular)
    if _count(nan_wrong):
        out.append(("physics", f"up: {_count(nan_wrong)} pixels are NaN where the field is defined "
                               f"or defined at the vertical vanishing point"))
    du = np.fmax(np.abs(L["up_x"] - ux), np.abs(L["up_y"] - uy))
    with np.errstate(invalid="ignore"):
        ubad = du > tol.up
    if _count(ubad):
        out.append(("physics", f"up differs from up_at(K, R) on {_count(ubad)} pixels, by up to "
                               f"{np.nanmax(du):.3g} (tolerance {tol.up})"))
    if nm == 0:
        return out

    # --- physics: pixel heights from the stored depth, ground
    ph_tol = tol.ph_abs_px + tol.ph_rel_size * max(W, H)
    for side in ("front", "back"):
        ph, _, ok = heights_from_depth(cam, u[m], v[m], L[f"depth_{side}"][m], feet=True)
        err = np.abs(ph - L[f"ph_{side}"][m])
        with np.errstate(invalid="ignore"):
            ebad = ~(err <= ph_tol)
        if _count(ebad):
            out.append(("physics", f"ph_{side}: {_count(ebad)} of {nm} mask pixels differ from the pixel "
                                   f"height recomputed from depth_{side} and the camera by up to "
                                   f"{np.nanmax(err):.4g} px (tolerance {ph_tol:.3g} px)"
                                   + (f"; {_count(~ok)} feet behind the camera" if _count(~ok) else "")))
    return out + _ground_problems(cam, u, v, m, L, PXR24_REL, tol)


def _ground_problems(cam, u, v, m, L, depth_rel: float, tol: Tolerances) -> list[tuple[str, str]]:
    """No point reconstructed from a stored depth lies below the ground (``z = 0``), beyond the
    depth's own rounding (``depth_rel``, relative) along its ray."""
    out: list[tuple[str, str]] = []
    if not m.any():
        return out
    rays = cam.rays(u[m], v[m], world=True)
    C = cam.position
    pts = []
    for side in ("front", "back"):
        d = L[f"depth_{side}"][m]
        pts.append((side, d, C + d[:, None] * rays))
    allP = np.concatenate([p for _, _, p in pts])
    scale = max(float(np.ptp(allP, axis=0).max()), 1e-9) if len(allP) else 1.0
    for side, d, P in pts:
        # a z-depth stored to depth_rel relative moves the point by that much along the ray
        slack = tol.ground_rel * scale + 2 * depth_rel * d * np.abs(rays[:, 2])
        with np.errstate(invalid="ignore"):
            under = P[:, 2] < -slack
        if _count(under):
            out.append(("physics", f"{_count(under)} reconstructed {side} points lie below the ground "
                                   f"(lowest z = {np.nanmin(P[:, 2]):.4g}, object scale {scale:.3g})"))
    return out


def _quality_problems(rec: RowRecord, rgba, mask) -> list[tuple[str, str]]:
    """The provenance and quality columns (format 3): the per-view measures are recomputed from
    the stored PNG and mask (orgdata.dataset.quality) and must agree; the rest must be in range."""

    out: list[tuple[str, str]] = []
    if "meta_json" in rec and rec["meta_json"] is not None:
        try:
            ok = isinstance(json.loads(rec["meta_json"]), dict)
        except ValueError:
            ok = False
        if not ok:
            out.append(("values", "meta_json is not a JSON object"))
    if "license" in rec and not rec["license"]:
        out.append(("values", "license is empty (folders and unlicensed rows say 'unknown')"))
    if "up_axis" in rec and rec["up_axis"] not in ("y", "z"):
        out.append(("values", f"up_axis {rec['up_axis']!r} is not y or z"))
    mpu = rec.get("meters_per_unit")
    if mpu is not None and not np.isnan(mpu) and not (0.0 < mpu < float("inf")):
        out.append(("values", f"meters_per_unit {mpu} is not a positive length (NaN: unknown)"))
    g = rec.get("ground_contact_fraction")
    if g is not None and not (0.0 <= g <= 1.0):
        out.append(("values", f"ground_contact_fraction {g} outside [0, 1]"))
    if rec.get("triangles") is not None and "triangles" in rec and rec["triangles"] < 1:
        out.append(("values", f"triangles {rec['triangles']} is not positive"))
    ws = rec.get("warnings")
    if ws is not None and not all(isinstance(w, str) and w.strip() and "\n" not in w for w in ws):
        out.append(("values", "warnings holds an empty or multi-line entry (one line each, 'kind: detail')"))
    lv = rec.get("light_level")
    if lv is not None and not (math.isnan(lv) or 0.0 <= lv <= 1.0):
        out.append(("values", f"light_level {lv} outside [0, 1] (NaN: no estimate)"))
    b = rec.get("bodies")
    if b is not None and b < 0:
        out.append(("values", f"bodies {b} is negative"))
    e = rec.get("exposure_scale")
    if e is not None and not (e > 0 and math.isfinite(e)):
        out.append(("values", f"exposure_scale {e} is not a positive number"))
    if rgba is None or "alpha_iou" not in rec or rgba.shape[:2] != mask.shape:
        return out
    got = view_measures(rgba, mask)
    for name in VIEW_MEASURES:
        a, b = rec.get(name), got[name]
        if a is None:
            out.append(("values", f"{name} is null"))
        elif name == "mask_components":
            if int(a) != int(b):
                out.append(("values", f"mask_components column {a} differs from the mask's {b}"))
        elif not ((math.isnan(a) and math.isnan(b)) or abs(a - b) <= 1e-6 * max(1.0, abs(b))):
            out.append(("values", f"{name} column {a:.6g} differs from {b:.6g} recomputed from the PNG and mask"))
    return out


# --- deep re-trace -----------------------------------------------------------------------------

_LOADED: dict = {}
_SESSIONS: dict = {}


def _deep_renderer(name: str):
    """This worker's :class:`~orgdata.pipeline.renderer.Renderer` of ``name`` on the CPU,
    created once and reused; a string saying why when it cannot be made here (an unknown name,
    a missing bpy)."""
    from ..pipeline.renderers import RENDERERS, get_renderer  # lazy: --deep only; loads the mesh stack

    if name not in RENDERERS:
        return f"unknown renderer {name!r} in plan.json"
    if name not in _SESSIONS:
        try:
            _SESSIONS[name] = get_renderer(name, "cpu")
        except (SetupError, ImportError) as e:
            _SESSIONS[name] = f"the {name} renderer is not available here ({type(e).__name__}: {e})"
    return _SESSIONS[name]


def _deep_check(rec: RowRecord, renderer: str, tol: Tolerances) -> tuple[list[tuple[str, str]], str | None]:
    """Re-import ``rec['source']`` (cached per worker) and re-trace the row's camera.
    Returns (problems, note) where a note explains a skip."""
    src = rec["source"]
    if not Path(src).is_file():
        return [], f"deep check skipped for {rec['object_id']}: source {src} is not reachable"
    key = (renderer, src)
    if key not in _LOADED:
        _LOADED.clear()
        try:
            r = _deep_renderer(renderer)
            if isinstance(r, str):
                _LOADED[key] = ("skip", f"deep check skipped for {rec['object_id']}: {r}")
                return [], _LOADED[key][1]
            log = Path(tempfile.gettempdir()) / f"orgdata-validate-deep-{renderer}.log"
            mesh = r.load(src, log_path=str(log), up_axis=rec.get("up_axis") or "y")
            r.end_object()
            tris, M = np.asarray(mesh.triangles), np.asarray(mesh.object_to_world)
            _LOADED[key] = ("ok", Tracer(tris), np.asarray(M, dtype=np.float64))
        except Exception as e:
            _LOADED[key] = ("err", f"re-import of {src} failed: {type(e).__name__}: {e}")
    entry = _LOADED[key]
    if entry[0] == "skip":
        return [], entry[1]
    if entry[0] == "err":
        return [("deep", entry[1])], None
    _, tracer, M = entry
    out = []
    dM = np.abs(np.asarray(rec["object_to_world"]).reshape(4, 4) - M).max()
    if dM > 1e-6:
        out.append(("deep", f"object_to_world differs from the re-imported normalisation by {dM:.3g}"))
    cam = camera_of(rec)
    tr = tracer.trace(cam)
    L = {k: v.astype(np.float64) for k, v in labels_of(rec).items()}
    m = L["mask"] > 0.5
    diff = _count(m != tr.mask)
    if diff > tol.deep_mask_frac * m.size:
        out.append(("deep", f"mask differs from the re-traced hit mask on {diff} pixels"))
    both = m & tr.mask
    h = exr_header(rec["labels_exr"])
    v5 = exr_version(h, [c.name for c in h["channels"]]) >= 5
    # a format-5 row's pixel heights come from its depths, stored to within PH_BUDGET_PX of them
    ph_tol = tol.ph_abs_px + tol.ph_rel_size * max(cam.width, cam.height) + (PH_BUDGET_PX if v5 else 0.0)
    drel = _depth_rel(h)
    for name, ref, t_abs in (("ph_front", tr.ph_front_px, ph_tol), ("ph_back", tr.ph_back_px, ph_tol),
                             ("depth_front", tr.depth_front, None), ("depth_back", tr.depth_back, None)):
        e = np.abs(L[name][both] - ref[both])
        t = t_abs if t_abs is not None else 4 * drel * np.abs(ref[both]) + 1e-9
        bad = ~(e <= t)
        # a few grazing rays may pick another triangle; a systematic change may not
        if _count(bad) > tol.deep_mask_frac * m.size:
            out.append(("deep", f"{name} differs from the re-trace on {_count(bad)} pixels, by up to "
                                f"{np.nanmax(e):.4g}"))
    return out, None


# --- units of work ---------------------------------------------------------------------------

def _sha_unit(path: str) -> tuple[str, str | None, str | None]:
    try:
        return path, sha256_file(Path(path)), None
    except OSError as e:
        return path, None, f"{type(e).__name__}: {e}"


def _group_unit(path: str, shard: str, group: int, row0: int, ctx: dict, deep: bool,
                tol: Tolerances) -> dict:
    """Check one row group of one shard; returns problems, keys and notes."""
    problems: list[Problem] = []
    keys: list[tuple[str, int, int]] = []
    notes: set[str] = set()
    deep_rows = 0
    warned: list = []
    try:
        pf = pq.ParquetFile(path, page_checksum_verification=True)
        recs = pf.read_row_group(group).to_pylist()
    except Exception as e:
        problems.append(Problem("schema", f"row group {group} cannot be read: {type(e).__name__}: "
                                          f"{str(e).splitlines()[0] if str(e) else ''}", shard))
        return {"problems": problems, "keys": keys, "notes": notes, "deep_rows": 0, "warnings": []}
    for i, rec in enumerate(recs):
        r = row0 + i
        oid, view = rec.get("object_id"), rec.get("view")
        keys.append((oid, view, r))
        if rec.get("warnings"):
            warned.append(rec["warnings"])
        try:
            found = check_record(rec, ctx, tol)
        except Exception as e:  # a check that crashes is itself a finding
            found = [("schema", f"row could not be checked: {type(e).__name__}: {e}")]
        if deep:
            try:
                dp, note = _deep_check(rec, ctx.get("renderer") or "blender", tol)
                found += dp
                if note:
                    notes.add(note)
                else:
                    deep_rows += 1
            except Exception as e:
                found.append(("deep", f"re-trace failed: {type(e).__name__}: {e}"))
        problems += [Problem(c, msg, shard, r, oid, view) for c, msg in found]
    return {"problems": problems, "keys": keys, "notes": notes, "deep_rows": deep_rows, "warnings": warned}


# --- the dataset-level driver ------------------------------------------------------------------

def _schema_problems(pf: pq.ParquetFile, shard: str) -> list[Problem]:
    out = []
    schema = pf.schema_arrow
    have = {f.name: f.type for f in schema}
    meta = schema.metadata or {}
    try:
        version = int(meta.get(b"orgdata_format", b"0"))
    except ValueError:
        version = 0
    for f in SCHEMA:
        want = f.type
        if f.type == RGB_TYPE and version < RGB_STRUCT_VERSION:
            want = pa.binary()  # the PNG bytes themselves, before the image struct
        if f.name not in have:
            if f.name in REQUIRED_COLUMNS:
                out.append(Problem("schema", f"required column {f.name!r} is missing", shard))
        elif have[f.name] != want:
            out.append(Problem("schema", f"column {f.name!r} has type {have[f.name]}, documented {want}"
                               + (f" for format version {version}" if want != f.type else ""), shard))
    if version >= RGB_STRUCT_VERSION:
        try:
            feats = json.loads(meta[HF_METADATA_KEY.encode()])["info"]["features"]
            ok = feats.get("rgb_png") == {"_type": "Image"}
        except (KeyError, ValueError, TypeError, AttributeError):
            ok = False
        if not ok:
            out.append(Problem("schema", f"the schema metadata {HF_METADATA_KEY!r} lacks the datasets "
                               "features (rgb_png as Image) of format version "
                               f"{RGB_STRUCT_VERSION}: `datasets` would load rgb_png as a struct, "
                               "not as images", shard))
    return out


def _run_units(calls, jobs: int, bar=None, weights=None) -> list:
    """Run ``[(fn, args), ...]`` in order of submission, in-process for ``jobs == 1``; ``bar``
    (a tqdm) advances by ``weights[i]`` as unit ``i`` finishes.

    Uses loky's reusable executor, the one the render driver uses too."""
    weights = weights or [1] * len(calls)
    if jobs == 1 or len(calls) <= 1:
        out = []
        for (fn, args), w in zip(calls, weights):
            out.append(fn(*args))
            if bar is not None:
                bar.update(w)
        return out

    n = (os.cpu_count() or 1) if jobs < 0 else jobs
    ex = reusable_executor(max(1, min(n, len(calls))), timeout=60)
    futs = [ex.submit(fn, *args) for fn, args in calls]
    out = []
    for f, w in zip(futs, weights):
        out.append(f.result())
        if bar is not None:
            bar.update(w)
    return out


def validate_dataset(root: str | Path, deep: bool = False, jobs: int = 1,
                     tol: Tolerances = Tolerances(), max_failed_fraction: float | None = None,
                     progress: bool = False) -> ValidationReport:
    """Run every check on dataset directory ``root``; never raises for a broken dataset.
    ``progress``: a bar with ETA over the rows checked (on a terminal's stderr only).

    A dataset with no rows is a problem (a run whose every object failed is not a dataset).
    ``max_failed_fraction``: also a problem when more than this share of the planned objects
    are recorded failures (of any class)."""
    t0 = time.perf_counter()
    root = Path(root)
    rep = ValidationReport(str(root))
    P = rep.problems
    if not root.is_dir():
        P.append(Problem("manifest", f"{root} is not a directory"))
        return rep

    def load_json(name):
        p = root / name
        if not p.exists():
            fix = (f" (rebuild it from the shards: orgdata repair {root})"
                   if name == "manifest.json" and (root / "plan.json").exists() else "")
            P.append(Problem("manifest", f"{name} is missing{fix}"))
            return None
        try:
            return read_json_tolerant(p)
        except (ValueError, OSError) as e:
            fix = f" (rebuild it from the shards: orgdata repair {root})" if name == "manifest.json" else ""
            P.append(Problem("manifest", f"{name} is not valid JSON: {e}{fix}"))
            return None

    plan = load_json("plan.json") or {}
    manifest = load_json("manifest.json")
    manifest_lost = manifest is None
    manifest = manifest or {}
    listed = manifest.get("shards", [])
    rep.shards = len(listed)
    rep.failures = len(manifest.get("failures", []))
    for x in manifest.get("failures", []):
        c = FailureClass.of(x.get("class")).value
        rep.failures_by_class[c] = rep.failures_by_class.get(c, 0) + 1
    spec_img = (plan.get("spec") or manifest.get("spec") or {}).get("image", {})
    ctx = {"width": spec_img.get("width"), "height": spec_img.get("height"),
           "seed": plan.get("seed", manifest.get("seed")),
           "spec_hash": plan.get("spec_hash", manifest.get("spec_hash")),
           "views": plan.get("views", manifest.get("views")),
           "renderer": plan.get("renderer", manifest.get("renderer")),
           "sources": {o[0]: o[1] for o in plan.get("objects", [])}}
    if plan and manifest:
        for k in ("spec_hash", "seed", "views", "renderer"):
            if k in plan and k in manifest and plan[k] != manifest[k]:
                P.append(Problem("manifest", f"manifest {k} {manifest[k]!r} differs from plan.json's {plan[k]!r}"))

    # files under shards/
    shards_dir = root / "shards"
    on_disk = sorted(p.relative_to(root).as_posix() for p in shards_dir.rglob("*") if p.is_file()) \
        if shards_dir.is_dir() else []
    listed_files = [s.get("file") for s in listed]
    for f, n in Counter(listed_files).items():
        if n > 1:
            P.append(Problem("manifest", f"shard listed {n} times in manifest.json", f))
    for f in on_disk:
        if f not in listed_files:
            kind = "temporary" if (Path(f).name.startswith(".") or not f.endswith(".parquet")) else "unlisted"
            P.append(Problem("manifest", f"{kind} file under shards/ is not in manifest.json", f))

    # open listed shards, plan the units
    units, sha_units, meta, group_rows = [], [], {}, []
    for s in listed:
        f = s.get("file")
        path = root / f if f else None
        if path is None or not path.is_file():
            P.append(Problem("manifest", "listed in manifest.json but the file does not exist (rerun the "
                                         "orgdata render command: it renders the shard again)", f))
            continue
        size = path.stat().st_size
        if s.get("bytes") is not None and size != s["bytes"]:
            P.append(Problem("manifest", f"file is {size} bytes, manifest says {s['bytes']} "
                                         f"(truncated or rewritten)", f))
        sha_units.append((str(path), f, s.get("sha256")))
        try:
            pf = pq.ParquetFile(path)
        except Exception as e:
            P.append(Problem("manifest", f"not a readable Parquet file: {type(e).__name__}: "
                                         f"{str(e).splitlines()[0] if str(e) else ''}", f))
            continue
        n = pf.metadata.num_rows
        if s.get("rows") is not None and n != s["rows"]:
            P.append(Problem("manifest", f"holds {n} rows, manifest says {s['rows']} "
                                         f"(a row group deleted or added?)", f))
        P.extend(_schema_problems(pf, f))
        meta[f] = n
        row0 = 0
        for g in range(pf.num_row_groups):
            units.append(("group", str(path), f, g, row0))
            group_rows.append(pf.metadata.row_group(g).num_rows)
            row0 += group_rows[-1]
        rep.rows += n

    calls = [(_sha_unit, (p,)) for p, _, _ in sha_units]
    calls += [(_group_unit, (p, f, g, r0, ctx, deep, tol)) for _, p, f, g, r0 in units]

    with tqdm(total=sum(group_rows), unit="row", desc="validate (deep)" if deep else "validate",
              disable=None if progress else True, leave=False) as bar:
        results = _run_units(calls, jobs, bar, [0] * len(sha_units) + group_rows)
    for (p, f, want), (_, got, err) in zip(sha_units, results[:len(sha_units)]):
        if err:
            P.append(Problem("manifest", f"cannot read for sha256: {err}", f))
        elif want and got != want:
            P.append(Problem("manifest", f"sha256 {got[:16]}… differs from the manifest's {want[:16]}… "
                                         f"(bytes changed since it was written)", f))

    warned = [ws for res in results[len(sha_units):] for ws in res["warnings"]]
    rep.views_with_warnings, rep.warnings_by_kind = len(warned), warning_counts(warned)
    seen: dict[tuple[str, int], str] = {}
    views_of = defaultdict(set)
    objects_in = defaultdict(set)
    for (_, _, f, _, _), res in zip(units, results[len(sha_units):]):
        objects_in[f].update(oid for oid, _, _ in res["keys"])
        P.extend(res["problems"])
        rep.notes.extend(sorted(res["notes"] - set(rep.notes)))
        rep.deep_rows += res["deep_rows"]
        for oid, view, r in res["keys"]:
            k = (oid, view)
            if k in seen:
                P.append(Problem("manifest", f"duplicate row {oid}:{view} (also in {seen[k]})", f, r, oid, view))
            else:
                seen[k] = f"{f} row {r}"
            views_of[oid].add(view)

    by_shard = ids_by_shard_json(manifest, plan)  # one pass over the plan for every shard
    for s in listed:
        f = s.get("file")
        want = shard_ids_json(s, manifest, plan, by_shard) if f in meta else None
        if want is not None and want != objects_in[f]:
            extra = sorted(objects_in[f] - want)
            lack = sorted(want - objects_in[f])
            P.append(Problem("manifest", "objects in the file differ from the manifest's list"
                             + (f"; not listed: {extra[:5]}" if extra else "")
                             + (f"; listed but no rows: {lack[:5]}" if lack else ""), f))

    # objects: planned vs done vs failed vs rows present
    done = done_ids_json(manifest, plan)
    failed = {x.get("object_id") for x in manifest.get("failures", [])}
    rep.objects = len(done)
    for oid in sorted(done & failed):
        P.append(Problem("manifest", "object is both done and a recorded failure", object_id=oid))
    planned = [o[0] for o in plan.get("objects", [])]
    rep.planned = len(planned)
    retrying = set(manifest.get("retrying", {}))
    complete = manifest.get("complete", False)
    committed = {int(s["index"]) for s in listed if "index" in s} | set(manifest.get("empty_shards", []))
    shard_of = {o[0]: int(o[2]) for o in plan.get("objects", [])}
    for oid in planned:
        if oid in done or oid in failed:
            continue
        if complete or (shard_of.get(oid) in committed and oid not in retrying):
            P.append(Problem("manifest", "planned object is neither done nor a recorded failure",
                             object_id=oid))
    if plan and not complete and not manifest_lost:  # (a lost manifest: repair, said above)
        missing = len([o for o in planned if o not in done and o not in failed])
        P.append(Problem("manifest", f"dataset is not complete: {missing} planned objects not "
                                     f"rendered yet (rerun orgdata render to resume)"))
    if planned:
        for oid in sorted(set(views_of) - set(planned)):
            P.append(Problem("manifest", "rows of an object that is not in plan.json", object_id=oid))
    nviews = ctx["views"]
    for oid in sorted(done):
        have = views_of.get(oid, set())
        if nviews is not None:
            lost = sorted(set(range(nviews)) - have)
            if lost:
                P.append(Problem("manifest", f"done object lacks view(s) {lost} in the shards",
                                 object_id=oid))
    for oid in sorted(failed & set(views_of)):
        P.append(Problem("manifest", "recorded failure but the shards hold rows of it", object_id=oid))
    if rep.rows == 0 and (plan or manifest):
        P.append(Problem("manifest", f"the dataset has no rows ({rep.failures} of {len(planned)} planned "
                                     "objects failed; see the failures in manifest.json)"))
    if max_failed_fraction is not None and planned:
        frac = len(failed & set(planned)) / len(planned)
        if frac > max_failed_fraction:
            P.append(Problem("manifest", f"{100 * frac:.1f}% of the planned objects failed, above "
                                         f"the maximum failed fraction {max_failed_fraction:g} "
                                         f"({', '.join(f'{k} {v}' for k, v in sorted(rep.failures_by_class.items()))})"))
    P.sort(key=lambda p: (CHECKS.index(p.check) if p.check in CHECKS else 99, p.shard or "",
                          -1 if p.row is None else p.row, p.object_id or ""))
    rep.seconds = time.perf_counter() - t0
    return rep
