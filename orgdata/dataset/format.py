"""The orgdata row format: one Parquet row per view, float maps in one multi-channel EXR.

See docs/format.md for the user-facing description. This module is the single place that
encodes and decodes rows: the renderer, ``validate``, ``preview``, the torch loader and
``eval`` all go through it.
"""
from __future__ import annotations

import io
import json
from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa
import OpenEXR
from PIL import Image
from collections import Counter

from ..errors import WARNING_KINDS, warning_kind  # noqa: F401 - part of the row format's API
from .hf import IMAGE_TYPE, with_features
from ..geometry.tracer import heights_from_depth
from ..geometry.fields import perspective_fields
from .quality import view_measures
from ..geometry.camera import Camera

__all__ = [
    "RowRecord",
    "FORMAT_VERSION", "RGB_STRUCT_VERSION", "RGB_TYPE", "SCHEMA", "REQUIRED_COLUMNS", "LABEL_CHANNELS", "OPTIONAL_CHANNELS", "QUANTIZED_CHANNELS", "ViewRow",
    "STORED_CHANNELS", "STORED_OPTIONAL", "DERIVED_CHANNELS", "PH_BUDGET_PX", "labels_version",
    "exr_version", "exr_header",
    "encode_labels", "decode_labels", "labels_of", "rgb_png_of", "encode_png", "decode_png", "row_to_record",
    "record_to_row", "conform", "rgb_value", "camera_of", "as_stored", "WARNING_KINDS", "warning_kind", "warning_counts",
]

#: 4: per-row ``warnings``. 5: the label EXR stores only what cannot be derived (depths, mask,
#: the 8-bit shadow matte); latitude, up and pixel heights are derived on read (:func:`labels_of`);
#: ``rgb_png`` is the Hugging Face image struct (``{bytes, path}``, :data:`RGB_TYPE`) and the
#: schema carries ``datasets`` feature metadata. Rows of older versions stay readable: a row's EXR
#: says which layout it has (:func:`exr_version`), a binary ``rgb_png`` reads as the PNG bytes, a
#: missing column as none.
FORMAT_VERSION = 5
#: The first format version whose ``rgb_png`` is :data:`RGB_TYPE` (``binary`` before).
RGB_STRUCT_VERSION = 5
#: ``rgb_png``'s type: the RGBA PNG bytes in ``datasets.Image()``'s struct (path null).
RGB_TYPE = IMAGE_TYPE

#: Every label channel a reader gets (:func:`labels_of`), with its pixel type in the *full*
#: layout (format versions 3 and 4, and prediction files, which store every channel). The file
#: uses PXR24 compression: lossless for HALF channels, 24-bit floats for FLOAT channels (relative
#: error ≤ 1.6e-5, i.e. ≤ 0.01 px of pixel height at 512²), ~6× smaller than ZIP on full float32.
LABEL_CHANNELS: dict[str, str] = {
    "ph_front": "FLOAT",     # pixels
    "ph_back": "FLOAT",      # pixels
    "depth_front": "FLOAT",  # camera z-depth, world units
    "depth_back": "FLOAT",
    "latitude": "HALF",      # radians (closed form from K, R; half rounds by ≤ 4.9e-4 rad = 0.03°)
    "up_x": "HALF",          # unit vector, image axes (y down)
    "up_y": "HALF",
    "mask": "HALF",          # 1 object / 0 background
}

#: Channels a row may carry in addition (rows without them stay valid).
#: ``shadow_alpha``: the object's contact shadow on the ground (``[render] contact_shadows``),
#: the fraction of the pixel covered by shadow where the object does not cover it, so
#: ``0 ≤ shadow_alpha ≤ 1 − alpha``; composite ``rgb·α + background·(1 − α − shadow_alpha)``.
OPTIONAL_CHANNELS: dict[str, str] = {
    "shadow_alpha": "HALF",
}
#: Channels stored rounded to a multiple of a step. ``shadow_alpha`` is a compositing matte for
#: 8-bit images: its render noise below 1/255 only cost bytes (72 KB of a 153 KB 256² label EXR
#: before, 13 KB after), and rounding keeps ``shadow_alpha ≤ 1 − alpha`` (alpha is k/255).
QUANTIZED_CHANNELS: dict[str, float] = {"shadow_alpha": 1.0 / 255.0}

#: Format 5: the EXR channels of a row (PXR24, header attribute ``orgdata_format = 5``). The
#: depths are FLOAT with their float32 mantissa rounded to the fewest bits (12 … 15, PXR24 keeps
#: 15) that keep every pixel height derived from them within :data:`PH_BUDGET_PX` of the traced
#: value; mask 0/1 and ``shadow_alpha_255`` (the matte × 255, integers 0–255, exact in HALF) are
#: HALF: measured the cheapest lossless pair under PXR24 (docs/format.md §3).
STORED_CHANNELS: dict[str, str] = {
    "depth_front": "FLOAT",
    "depth_back": "FLOAT",
    "mask": "HALF",
}
#: Format 5's optional stored channels and the reader channel each one gives.
STORED_OPTIONAL: dict[str, str] = {"shadow_alpha_255": "shadow_alpha"}
#: Format 5: channels computed on read from the row's ``K``, ``R``, ``camera_position`` (and the
#: depths): latitude/up closed form (geometry.md §3), pixel heights from the depths (§4).
DERIVED_CHANNELS: tuple[str, ...] = ("latitude", "up_x", "up_y", "ph_front", "ph_back")
#: What each derived channel is computed from (stored channels).
_DERIVED_FROM = {"latitude": (), "up_x": (), "up_y": (), "ph_front": ("depth_front",),
                 "ph_back": ("depth_back",)}
#: Format 5: largest |pixel height from the stored depth − traced pixel height| a writer allows,
#: pixels (with PXR24 rounding of the version-4 maps, ≤ 0.05 px of their stored values at 512²).
PH_BUDGET_PX = 0.04
#: Fewest float32 mantissa bits a format-5 depth is rounded to (PXR24 keeps 15).
_DEPTH_BITS = (12, 13, 14, 15)

_f64 = pa.float64()
SCHEMA = pa.schema([
    ("object_id", pa.string()),
    ("view", pa.int32()),
    ("source", pa.string()),
    ("seed", pa.int64()),
    ("width", pa.int32()),
    ("height", pa.int32()),
    ("vfov_deg", _f64),
    ("pitch_deg", _f64),
    ("roll_deg", _f64),
    ("yaw_deg", _f64),
    ("K", pa.list_(_f64, 9)),
    ("R", pa.list_(_f64, 9)),
    ("camera_position", pa.list_(_f64, 3)),
    ("object_to_world", pa.list_(_f64, 16)),
    ("rgb_png", RGB_TYPE),
    ("labels_exr", pa.binary()),
    # extras: useful for filtering without decoding
    ("elevation_deg", _f64),
    ("fill", _f64),
    ("attempts", pa.int32()),
    ("mask_fraction", pa.float32()),
    ("ph_max_px", pa.float32()),
    ("lights_json", pa.string()),
    ("spec_hash", pa.string()),
    # execution: what made the row (not part of the dataset's identity)
    ("render_device", pa.string()),
    ("blender_version", pa.string()),
    ("orgdata_version", pa.string()),
    # provenance (from an object table; not part of the dataset's identity)
    ("license", pa.string()),
    ("attribution", pa.string()),
    ("source_url", pa.string()),
    ("meta_json", pa.string()),
    ("up_axis", pa.string()),
    # metres per file unit where the file states it (FBX, USD, Collada); NaN unknown
    ("meters_per_unit", _f64),
    # quality measures (orgdata.dataset.quality), what `orgdata qc` filters on
    ("alpha_iou", pa.float32()),
    ("clipped_fraction", pa.float32()),
    ("dark_fraction", pa.float32()),
    ("luminance_std", pa.float32()),
    ("luminance_median", pa.float32()),
    ("mask_components", pa.int32()),
    ("ground_contact_fraction", pa.float32()),
    ("untextured", pa.bool_()),
    ("triangles", pa.int64()),
    ("exposure_scale", pa.float32()),
    # optional: light that reached the object, separate bodies in 3D (rows of older
    # versions have neither; ``orgdata qc`` falls back to dark_fraction / mask_components)
    ("light_level", pa.float32()),
    ("bodies", pa.int32()),
    # import warnings of the object, ``kind: detail`` (WARNING_KINDS; format 4)
    ("warnings", pa.list_(pa.string())),
], metadata={"orgdata_format": str(FORMAT_VERSION)})
SCHEMA = with_features(SCHEMA, images=("rgb_png",))

REQUIRED_COLUMNS = [f.name for f in SCHEMA][:16]


#: A stored row as pyarrow hands it over (``to_pylist()``: column name → value, payloads still
#: encoded). :class:`ViewRow` is the typed row (:func:`record_to_row`, :func:`row_to_record`); the
#: per-row read paths (training loader, ``validate``, the viewer, ``migrate``) keep the mapping
#: because building a ViewRow decodes every PNG/EXR payload of the row, which they read lazily.
RowRecord = dict


@dataclass
class ViewRow:
    """One rendered view with its labels (arrays decoded)."""

    object_id: str
    view: int
    source: str
    seed: int
    width: int
    height: int
    vfov_deg: float
    pitch_deg: float
    roll_deg: float
    yaw_deg: float
    K: np.ndarray
    R: np.ndarray
    camera_position: np.ndarray
    object_to_world: np.ndarray
    rgba: np.ndarray  # (H, W, 4) uint8
    labels: dict[str, np.ndarray]  # LABEL_CHANNELS → (H, W) float32
    elevation_deg: float = float("nan")
    fill: float = float("nan")
    attempts: int = 1
    lights: list = field(default_factory=list)
    spec_hash: str = ""
    render_device: str = ""  # "cpu", "optix:NVIDIA H100", ...
    blender_version: str = ""  # "" for the Blender-free renderer
    orgdata_version: str = ""
    license: str = "unknown"  # normalised id (orgdata.dataset.licenses)
    attribution: str = ""
    source_url: str = ""
    meta_json: str = "{}"
    up_axis: str = "y"  # up axis of the file's coordinates used at import
    meters_per_unit: float = float("nan")  # the file's own unit (NaN: it states none)
    # per-object quality facts (the per-view measures are computed from rgba and the mask)
    ground_contact_fraction: float = float("nan")
    untextured: bool = False  # no image texture on any material and no vertex colours
    triangles: int = 0
    exposure_scale: float = 1.0  # factor applied to every light and the world (spec [exposure])
    light_level: float = float("nan")  # the renderer's albedo-free light estimate (dataset/quality.py)
    bodies: int | None = None  # separate bodies of the mesh in 3D (dataset/quality.py); None: not measured
    warnings: list[str] = field(default_factory=list)  # the object's import warnings (WARNING_KINDS)

    @property
    def mask(self) -> np.ndarray:
        return self.labels["mask"] > 0.5


def encode_labels(labels: dict[str, np.ndarray], full: bool = False, camera=None) -> bytes:
    """Encode the label maps of one view (``(H, W)`` each, NaN = no value) as one PXR24 EXR.

    Default: the format-5 row layout (:data:`STORED_CHANNELS`; ``shadow_alpha`` when present as
    ``shadow_alpha_255``). ``labels`` needs ``depth_front``, ``depth_back`` and ``mask``; when it
    has ``ph_front``/``ph_back`` (the traced values) the depths keep just enough mantissa bits for
    the pixel heights derived from them to stay within :data:`PH_BUDGET_PX` of those, which needs
    the view's ``camera`` (a :class:`~orgdata.geometry.camera.Camera`); without both, the depths
    keep PXR24's 15 bits. Labels that are not derivable from that camera and their depths (a
    network's, edited ones: no precision gives their pixel heights back, or their fields are not
    the camera's) are stored in the full layout instead, never silently replaced.

    ``full=True``: every :data:`LABEL_CHANNELS` entry stored (the format 3/4 layout, which
    prediction files use: a network's fields are not those of a camera), plus the
    :data:`OPTIONAL_CHANNELS` present."""
    if full:
        missing = set(LABEL_CHANNELS) - set(labels)
        if missing:
            raise ValueError(f"labels missing channels {sorted(missing)}")
        chans = {}
        for name, kind in {**LABEL_CHANNELS, **OPTIONAL_CHANNELS}.items():
            if name not in labels:
                continue
            a = np.asarray(labels[name])
            if name in QUANTIZED_CHANNELS:
                a = _quantized(name, a)
            chans[name] = np.ascontiguousarray(a, dtype=np.float16 if kind == "HALF" else np.float32)
        header = {"compression": OpenEXR.PXR24_COMPRESSION, "type": OpenEXR.scanlineimage}
    else:
        missing = set(STORED_CHANNELS) - set(labels)
        if missing:
            raise ValueError(f"labels missing channels {sorted(missing)}")
        bits = _depth_bits(labels, camera)
        if bits is None:  # not derivable from the camera and depths: keep every channel
            if set(LABEL_CHANNELS) - set(labels):
                raise ValueError("labels: the pixel heights or fields are not those of the camera and depths, "
                                 "and not every channel is given to store them all")
            return encode_labels(labels, full=True)
        chans = {name: _round_mantissa(labels[name], bits) for name in ("depth_front", "depth_back")}
        chans["mask"] = np.ascontiguousarray(np.asarray(labels["mask"]) > 0.5, dtype=np.float16)
        if "shadow_alpha" in labels:
            k = _quantized("shadow_alpha", labels["shadow_alpha"]) * 255.0
            chans["shadow_alpha_255"] = np.ascontiguousarray(np.round(k), dtype=np.float16)
        header = {"compression": OpenEXR.PXR24_COMPRESSION, "type": OpenEXR.scanlineimage,
                  "orgdata_format": 5, "orgdata_depth_bits": int(bits)}
    buf = io.BytesIO()
    OpenEXR.File(header, chans).write(buf)
    return buf.getvalue()


def _quantized(name: str, a) -> np.ndarray:
    step = QUANTIZED_CHANNELS[name]
    return np.round(np.asarray(a, np.float64) / step) * step


def _round_mantissa(a, bits: int) -> np.ndarray:
    """float32 ``a`` rounded (to nearest) to ``bits`` mantissa bits; PXR24 stores such a value
    exactly (it keeps 15), so what a reader decodes is this array. NaN stays NaN."""
    a = np.array(a, dtype=np.float32)  # a copy
    drop = 23 - int(bits)
    if drop <= 8:  # PXR24 rounds to 15 bits itself
        return a
    i = a.view(np.uint32)
    fin = np.isfinite(a)
    r = (i + np.uint32(1 << (drop - 1))) & ~np.uint32((1 << drop) - 1)
    i[fin] = r[fin]
    return a


def _depth_bits(labels: dict, cam) -> int | None:
    """The fewest mantissa bits (:data:`_DEPTH_BITS`) with every derived pixel height within
    :data:`PH_BUDGET_PX` of ``labels``' own (measured here, per view, not assumed); None when no
    precision gives them back, or the given fields are not the camera's (the labels are not
    derivable: a network's, edited ones), so that the caller stores every channel instead."""
    if cam is None or "ph_front" not in labels or "ph_back" not in labels:
        return _DEPTH_BITS[-1]

    if "latitude" in labels and not _fields_are_the_cameras(labels, cam):
        return None
    sides = []
    for side in ("front", "back"):
        d = np.asarray(labels[f"depth_{side}"])
        ref = np.asarray(labels[f"ph_{side}"], np.float64)
        if not np.array_equal(np.isfinite(d), np.isfinite(ref)):
            return None
        vi, ui = np.nonzero(np.isfinite(d))
        sides.append((d[vi, ui], ref[vi, ui], ui, vi))
    for bits in _DEPTH_BITS:
        if all(np.all(np.abs(heights_from_depth(cam, ui, vi, _round_mantissa(d, bits)) - ref) <= PH_BUDGET_PX)
               for d, ref, ui, vi in sides):  # NaN (a foot lost) fails too
            return bits
    return None


def _fields_are_the_cameras(labels: dict, cam) -> bool:
    """``labels``' latitude/up equal the closed form of ``cam`` within a stored HALF's rounding
    (format 4 kept them so; a migrated row must stay derivable)."""
    if not (np.isfinite(cam.K).all() and np.isfinite(cam.R).all() and np.isfinite(cam.position).all()):
        return False
    pf = perspective_fields(cam)
    for name, tol in (("latitude", 1e-3), ("up_x", 2e-3), ("up_y", 2e-3)):
        if name not in labels:
            continue
        a, b = np.asarray(labels[name], np.float64), getattr(pf, name)
        both = np.isfinite(a) & np.isfinite(b)
        if np.count_nonzero(np.isfinite(a) != np.isfinite(b)) > 1e-3 * a.size:  # beyond the singular rim
            return False
        if both.any() and np.abs(a[both] - b[both]).max() > tol:
            return False
    return True


def decode_labels(data: bytes, channels=None) -> dict[str, np.ndarray]:
    """The channels *stored* in an EXR payload, ``{channel: (H, W) array}`` in their stored pixel
    type (what a format-5 row stores is not every label: read labels with :func:`labels_of`)."""
    return _open_exr(data, channels)[0]


def _open_exr(data: bytes, channels=None) -> tuple[dict[str, np.ndarray], dict]:
    f = OpenEXR.File(io.BytesIO(data), separate_channels=True)
    out = {}
    for name, ch in f.channels().items():
        if channels is None or name in channels:
            out[name] = ch.pixels
    return out, f.header()


def exr_version(header: dict, names) -> int:
    """Layout of a label EXR from its header and channel names: 5 (stores what cannot be
    derived; says so in its ``orgdata_format`` attribute) or 4 (the full layout of versions 3
    and 4 and of prediction files: every channel stored)."""
    v = header.get("orgdata_format")
    if v is not None:
        return int(v)
    return 4 if "latitude" in names else 5


def exr_header(data: bytes) -> dict:
    """The header of an EXR payload (attributes only; no pixel is decoded)."""
    return OpenEXR.File(io.BytesIO(data), header_only=True).header()


def labels_version(rec: RowRecord) -> int:
    """:func:`exr_version` of a row's ``labels_exr``."""
    h = exr_header(rec["labels_exr"])
    return exr_version(h, [c.name for c in h["channels"]])


def labels_of(rec: RowRecord, channels=None) -> dict[str, np.ndarray]:
    """The label maps of a row (a record dict with ``labels_exr`` and the camera columns ``width``,
    ``height``, ``K``, ``R``, ``camera_position``), ``{channel: (H, W) array}`` with every
    :data:`LABEL_CHANNELS` entry (and the :data:`OPTIONAL_CHANNELS` the row has); ``channels``
    limits which (and the work: asking for the mask derives nothing).

    The one reader every consumer goes through. A channel stored in the row's EXR is returned
    as stored (format 3/4: every channel, float16 for HALF ones); a format-5 row's latitude and
    up are computed from ``K``, ``R`` (geometry.md §3, float64 then float32) and its pixel heights
    from the stored depths and the camera (§4), float32, NaN where the depth is NaN (no surface);
    its mask and ``shadow_alpha`` (``k / 255``) come back as float32."""
    want = None if channels is None else set(channels)
    need = None
    if want is not None:
        need = set(want) | {"shadow_alpha_255"} if "shadow_alpha" in want else set(want)
        need |= {src for c in want for src in _DERIVED_FROM.get(c, ())}
    stored, header = _open_exr(rec["labels_exr"], need)
    if exr_version(header, [c.name for c in header["channels"]]) < 5:
        return stored if want is None else {k: v for k, v in stored.items() if k in want}
    out = {k: np.asarray(v, np.float32) for k, v in stored.items()
           if k in STORED_CHANNELS and (want is None or k in want)}
    if "shadow_alpha_255" in stored and (want is None or "shadow_alpha" in want):
        out["shadow_alpha"] = stored["shadow_alpha_255"].astype(np.float32) / np.float32(255.0)
    todo = [c for c in DERIVED_CHANNELS if (want is None or c in want) and c not in stored]
    if todo:
        cam = camera_of(rec)
        if any(c in todo for c in ("latitude", "up_x", "up_y")):
            pf = perspective_fields(cam)
            for c in ("latitude", "up_x", "up_y"):
                if c in todo:
                    out[c] = getattr(pf, c).astype(np.float32)
        sides = [s for s in ("front", "back") if f"ph_{s}" in todo]
        if sides:
            u = np.arange(cam.width, dtype=np.float32)[None, :]
            v = np.arange(cam.height, dtype=np.float32)[:, None]
            # both sides in one call: the per-pixel ray terms are computed once
            d = stored[f"depth_{sides[0]}"] if len(sides) == 1 else np.stack([stored["depth_front"], stored["depth_back"]])
            ph = heights_from_depth(cam, u, v, d, dtype=np.float32)
            for i, s in enumerate(sides):
                out[f"ph_{s}"] = ph if len(sides) == 1 else ph[i]
    return out


def rgb_png_of(rec: RowRecord) -> bytes:
    """The PNG bytes of a row's RGBA image, whatever the column's type in the row's version."""
    v = rec["rgb_png"]
    return v["bytes"] if isinstance(v, dict) else v


def rgb_value(png: bytes) -> dict:
    """The ``rgb_png`` value of a row holding PNG bytes ``png`` (:data:`RGB_TYPE`)."""
    return {"bytes": png, "path": None}


def conform(table: pa.Table, schema: pa.Schema = SCHEMA, where: str = "") -> pa.Table:
    """``table`` (rows of any format version) with ``schema``'s columns, types and metadata: a
    binary ``rgb_png`` of versions before :data:`RGB_STRUCT_VERSION` becomes :data:`RGB_TYPE`
    (the same bytes), a column it lacks is null, others are cast. Raises ``ValueError`` naming
    ``where`` (a file) and the column when a column cannot be converted."""
    cols = []
    for f in schema:
        if f.name not in table.column_names:
            cols.append(pa.nulls(table.num_rows, f.type))
            continue
        c = table.column(f.name)
        try:
            if f.type == RGB_TYPE and (pa.types.is_binary(c.type) or pa.types.is_large_binary(c.type)):
                c = pa.chunked_array(
                    [pa.StructArray.from_arrays([ch.cast(pa.binary()), pa.nulls(len(ch), pa.string())],
                                                fields=list(RGB_TYPE), mask=ch.is_null())
                     for ch in c.chunks], RGB_TYPE)
            elif c.type != f.type:
                c = c.cast(f.type)
        except (pa.ArrowInvalid, pa.ArrowNotImplementedError, TypeError) as e:
            raise ValueError(f"{where or 'table'}: column {f.name!r} has type {c.type}, which does not "
                             f"convert to {f.type} ({e})") from None
        cols.append(c)
    return pa.Table.from_arrays(cols, schema=schema)


def as_stored(labels: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """``labels`` (any subset of :data:`LABEL_CHANNELS`, ``(H, W)`` each, with ``ph_front``)
    rounded exactly as a prediction file stores them (the full layout: HALF channels to float16,
    FLOAT channels to PXR24's 24-bit floats), as float32: a round trip through
    ``encode_labels(full=True)``. Code that computes
    from labels it is about to store (``orgdata predict``) computes from these, so every later
    reader of the row starts from the same numbers."""
    shape = np.shape(labels["ph_front"])
    full = {k: labels.get(k, np.full(shape, np.nan)) for k in LABEL_CHANNELS}
    dec = decode_labels(encode_labels(full, full=True))
    return {k: np.asarray(dec[k], np.float32) if k in LABEL_CHANNELS else np.asarray(v)
            for k, v in labels.items()}


def encode_png(rgba: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(rgba, dtype=np.uint8), mode="RGBA").save(buf, format="PNG", compress_level=6)
    return buf.getvalue()


def decode_png(data: bytes) -> np.ndarray:
    with Image.open(io.BytesIO(data)) as im:
        return np.asarray(im.convert("RGBA"))


def row_to_record(row: ViewRow, labels_exr: bytes | None = None) -> dict:
    """A ``ViewRow`` as a dict matching :data:`SCHEMA` (payloads encoded; pass ``labels_exr``
    when the labels are already encoded). The per-view quality measures are computed here from
    ``rgba`` and the mask (:func:`orgdata.dataset.quality.view_measures`)."""
    m = row.labels["mask"] > 0.5
    ph = row.labels["ph_front"]
    ph_max = float(np.nanmax(np.where(m, np.fmax(ph, row.labels["ph_back"]), np.nan))) if m.any() else 0.0
    return {
        "object_id": row.object_id, "view": int(row.view), "source": row.source,
        "seed": int(row.seed), "width": int(row.width), "height": int(row.height),
        "vfov_deg": float(row.vfov_deg), "pitch_deg": float(row.pitch_deg),
        "roll_deg": float(row.roll_deg), "yaw_deg": float(row.yaw_deg),
        "K": np.asarray(row.K, dtype=np.float64).ravel().tolist(),
        "R": np.asarray(row.R, dtype=np.float64).ravel().tolist(),
        "camera_position": np.asarray(row.camera_position, dtype=np.float64).ravel().tolist(),
        "object_to_world": np.asarray(row.object_to_world, dtype=np.float64).ravel().tolist(),
        "rgb_png": rgb_value(encode_png(row.rgba)),
        "labels_exr": encode_labels(row.labels, camera=camera_of(row)) if labels_exr is None else labels_exr,
        "elevation_deg": float(row.elevation_deg), "fill": float(row.fill),
        "attempts": int(row.attempts), "mask_fraction": float(m.mean()),
        "ph_max_px": ph_max, "lights_json": json.dumps(row.lights),
        "spec_hash": row.spec_hash, "render_device": row.render_device,
        "blender_version": row.blender_version, "orgdata_version": row.orgdata_version,
        "license": row.license, "attribution": row.attribution, "source_url": row.source_url,
        "meta_json": row.meta_json, "up_axis": row.up_axis, "meters_per_unit": float(row.meters_per_unit),
        **view_measures(row.rgba, m),
        "ground_contact_fraction": float(row.ground_contact_fraction), "untextured": bool(row.untextured),
        "triangles": int(row.triangles), "exposure_scale": float(row.exposure_scale),
        "light_level": float(row.light_level), "bodies": None if row.bodies is None else int(row.bodies),
        "warnings": [str(w) for w in row.warnings],
    }


def record_to_row(rec: RowRecord, decode: bool = True) -> ViewRow:
    """Inverse of :func:`row_to_record` (a dict from ``pyarrow.Table.to_pylist()``)."""
    return ViewRow(
        object_id=rec["object_id"], view=int(rec["view"]), source=rec["source"],
        seed=int(rec["seed"]), width=int(rec["width"]), height=int(rec["height"]),
        vfov_deg=rec["vfov_deg"], pitch_deg=rec["pitch_deg"], roll_deg=rec["roll_deg"],
        yaw_deg=rec["yaw_deg"], K=np.asarray(rec["K"], dtype=np.float64).reshape(3, 3),
        R=np.asarray(rec["R"], dtype=np.float64).reshape(3, 3),
        camera_position=np.asarray(rec["camera_position"], dtype=np.float64),
        object_to_world=np.asarray(rec["object_to_world"], dtype=np.float64).reshape(4, 4),
        rgba=decode_png(rgb_png_of(rec)) if decode else None,
        labels=labels_of(rec) if decode else {},
        elevation_deg=rec.get("elevation_deg", float("nan")), fill=rec.get("fill", float("nan")),
        attempts=int(rec.get("attempts", 1) or 1),
        lights=json.loads(rec.get("lights_json") or "[]"), spec_hash=rec.get("spec_hash") or "",
        render_device=rec.get("render_device") or "", blender_version=rec.get("blender_version") or "",
        orgdata_version=rec.get("orgdata_version") or "",
        license=rec.get("license") or "unknown", attribution=rec.get("attribution") or "",
        source_url=rec.get("source_url") or "", meta_json=rec.get("meta_json") or "{}",
        up_axis=rec.get("up_axis") or "y", meters_per_unit=_num(rec.get("meters_per_unit")),
        ground_contact_fraction=_num(rec.get("ground_contact_fraction")),
        untextured=bool(rec.get("untextured") or False), triangles=int(rec.get("triangles") or 0),
        exposure_scale=_num(rec.get("exposure_scale"), 1.0), light_level=_num(rec.get("light_level")),
        bodies=None if rec.get("bodies") is None else int(rec["bodies"]), warnings=list(rec.get("warnings") or []),
    )


def warning_counts(warnings_per_row) -> dict[str, int]:
    """``{kind: rows}``: how many of the rows (each an iterable of warning strings, or None)
    carry at least one warning of each kind, most first."""
    c: Counter = Counter()
    for ws in warnings_per_row:
        c.update({warning_kind(w) for w in ws or ()})
    return dict(c.most_common())


def _num(v, default: float = float("nan")) -> float:
    return default if v is None else float(v)


def camera_of(row) -> "Camera":
    """The :class:`~orgdata.geometry.camera.Camera` of a row (``ViewRow`` or record dict)."""
    get = (lambda k: getattr(row, k)) if isinstance(row, ViewRow) else row.__getitem__
    return Camera(get("width"), get("height"), np.asarray(get("K")).reshape(3, 3),
                  np.asarray(get("R")).reshape(3, 3), np.asarray(get("camera_position")))
