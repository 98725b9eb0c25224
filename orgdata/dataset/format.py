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

from ..errors import WARNING_KINDS, warning_kind  # noqa: F401 - part of the row format's API
from .hf import IMAGE_TYPE, with_features

__all__ = [
    "FORMAT_VERSION", "RGB_STRUCT_VERSION", "RGB_TYPE", "SCHEMA", "REQUIRED_COLUMNS", "LABEL_CHANNELS", "OPTIONAL_CHANNELS", "QUANTIZED_CHANNELS", "ViewRow",
    "encode_labels", "decode_labels", "labels_of", "rgb_png_of", "encode_png", "decode_png", "row_to_record",
    "record_to_row", "conform", "rgb_value", "camera_of", "as_stored", "WARNING_KINDS", "warning_kind", "warning_counts",
]

#: 4: per-row ``warnings``. 5: ``rgb_png`` is the Hugging Face image struct (``{bytes, path}``,
#: :data:`RGB_TYPE`) and the schema carries ``datasets`` feature metadata. Rows of older versions
#: stay readable (a missing column reads as none, a binary ``rgb_png`` as the PNG bytes).
FORMAT_VERSION = 5
#: The first format version whose ``rgb_png`` is :data:`RGB_TYPE` (``binary`` before).
RGB_STRUCT_VERSION = 5
#: ``rgb_png``'s type: the RGBA PNG bytes in ``datasets.Image()``'s struct (path null).
RGB_TYPE = IMAGE_TYPE


#: EXR channel → pixel type. The file uses PXR24 compression: lossless for HALF channels,
#: 24-bit floats for FLOAT channels (relative error ≤ 1.6e-5, i.e. ≤ 0.01 px of pixel height
#: at 512²), ~6× smaller than ZIP on full float32.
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


def encode_labels(labels: dict[str, np.ndarray]) -> bytes:
    """Encode the label maps (``(H, W)`` each, NaN = no value) as one PXR24 EXR: every
    :data:`LABEL_CHANNELS` entry, plus the :data:`OPTIONAL_CHANNELS` present in ``labels``."""
    import OpenEXR

    missing = set(LABEL_CHANNELS) - set(labels)
    if missing:
        raise ValueError(f"labels missing channels {sorted(missing)}")
    chans = {}
    for name, kind in {**LABEL_CHANNELS, **OPTIONAL_CHANNELS}.items():
        if name not in labels:
            continue
        a = np.asarray(labels[name])
        if name in QUANTIZED_CHANNELS:
            step = QUANTIZED_CHANNELS[name]
            a = np.round(np.asarray(a, np.float64) / step) * step
        chans[name] = np.ascontiguousarray(a, dtype=np.float16 if kind == "HALF" else np.float32)
    header = {"compression": OpenEXR.PXR24_COMPRESSION, "type": OpenEXR.scanlineimage}
    buf = io.BytesIO()
    OpenEXR.File(header, chans).write(buf)
    return buf.getvalue()


def decode_labels(data: bytes, channels=None) -> dict[str, np.ndarray]:
    """Decode an EXR payload into ``{channel: (H, W) array}`` in the stored pixel type."""
    import OpenEXR

    f = OpenEXR.File(io.BytesIO(data), separate_channels=True)
    out = {}
    for name, ch in f.channels().items():
        if channels is None or name in channels:
            out[name] = ch.pixels
    return out


def labels_of(rec: dict, channels=None) -> dict[str, np.ndarray]:
    """The label maps of a row (a record dict with ``labels_exr`` and the camera columns), as
    ``{channel: (H, W) array}``; ``channels`` limits which. The one reader every consumer goes
    through: what a format version stores and what it derives from the row's camera is decided
    here."""
    return decode_labels(rec["labels_exr"], channels)


def rgb_png_of(rec: dict) -> bytes:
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
    rounded exactly as a row stores them (HALF channels to float16, FLOAT channels to PXR24's
    24-bit floats), as float32: a round trip through :func:`encode_labels`. Code that computes
    from labels it is about to store (``orgdata predict``) computes from these, so every later
    reader of the row starts from the same numbers."""
    shape = np.shape(labels["ph_front"])
    full = {k: labels.get(k, np.full(shape, np.nan)) for k in LABEL_CHANNELS}
    dec = decode_labels(encode_labels(full))
    return {k: np.asarray(dec[k], np.float32) if k in LABEL_CHANNELS else np.asarray(v)
            for k, v in labels.items()}


def encode_png(rgba: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(rgba, dtype=np.uint8), mode="RGBA").save(buf, format="PNG", compress_level=6)
    return buf.getvalue()


def decode_png(data: bytes) -> np.ndarray:
    from PIL import Image

    with Image.open(io.BytesIO(data)) as im:
        return np.asarray(im.convert("RGBA"))


def row_to_record(row: ViewRow, labels_exr: bytes | None = None) -> dict:
    """A ``ViewRow`` as a dict matching :data:`SCHEMA` (payloads encoded; pass ``labels_exr``
    when the labels are already encoded). The per-view quality measures are computed here from
    ``rgba`` and the mask (:func:`orgdata.dataset.quality.view_measures`)."""
    from .quality import view_measures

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
        "labels_exr": encode_labels(row.labels) if labels_exr is None else labels_exr,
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


def record_to_row(rec: dict, decode: bool = True) -> ViewRow:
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
    from collections import Counter

    c: Counter = Counter()
    for ws in warnings_per_row:
        c.update({warning_kind(w) for w in ws or ()})
    return dict(c.most_common())


def _num(v, default: float = float("nan")) -> float:
    return default if v is None else float(v)


def camera_of(row) -> "Camera":
    """The :class:`~orgdata.geometry.camera.Camera` of a row (``ViewRow`` or record dict)."""
    from ..geometry.camera import Camera

    get = (lambda k: getattr(row, k)) if isinstance(row, ViewRow) else row.__getitem__
    return Camera(get("width"), get("height"), np.asarray(get("K")).reshape(3, 3),
                  np.asarray(get("R")).reshape(3, 3), np.asarray(get("camera_position")))
