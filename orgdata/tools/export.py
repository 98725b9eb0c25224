"""``orgdata export``: one view as plain files any viewer opens, or the images of many views
for an external estimator.

One view (``--row``): ``rgb.png`` (the stored RGBA PNG bytes as they are), ``labels.exr`` (every
label channel in one multi-channel EXR, the derived ones of a format-5 row included; an older
row's stored EXR as it is: ``exrheader labels.exr`` lists its channels), one
colour-mapped PNG per label channel for eyeballing (``<channel>.png``; not data: read values from
the EXR) and ``camera.json`` (K, R, position, angles, object_to_world, and the row's ids).

Images (``--images DIR``, :func:`export_images`): one PNG per view named
``orgdata.dataset.viewfiles.view_stem(object_id, view) + ".png"``, the stored RGBA as it is (or
RGB over black, what the ORG network sees, with ``rgb=True``), for the views of a split. Run
MiDaS, LeReS, Depth Anything ... on them, save one map per view under the same stem (``.npy``,
``.exr`` or 16-bit ``.png``) and score them with ``orgdata eval GROUND_TRUTH --depth DIR``.
"""
from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
from PIL import Image
from tqdm import tqdm

from ..dataset.format import camera_of, decode_png, encode_labels, labels_of, labels_version, rgb_png_of
from ..fileio import atomic_write_bytes
from ..dataset.viewfiles import view_stem

__all__ = ["export_view", "channel_image", "export_images"]

#: channel → (colour map, fixed range or None for the data range)
_VIS = {
    "ph_front": ("viridis", None), "ph_back": ("viridis", None),
    "depth_front": ("magma_r", None), "depth_back": ("magma_r", None),
    "latitude": ("coolwarm", (-np.pi / 2, np.pi / 2)),
    "up_x": ("RdBu_r", (-1.0, 1.0)), "up_y": ("RdBu_r", (-1.0, 1.0)),
    "mask": ("gray", (0.0, 1.0)),
}


def channel_image(a: np.ndarray, name: str) -> np.ndarray:
    """RGBA uint8 visualisation of one channel; NaN pixels are transparent."""
    from matplotlib import colormaps  # lazy: matplotlib costs ~0.4 s to import; only --pictures need it

    a = np.asarray(a, dtype=np.float64)
    cmap, rng = _VIS.get(name, ("viridis", None))
    finite = np.isfinite(a)
    if rng is None:
        rng = (float(a[finite].min()), float(a[finite].max())) if finite.any() else (0.0, 1.0)
    lo, hi = rng
    x = np.clip((np.where(finite, a, lo) - lo) / (hi - lo if hi > lo else 1.0), 0, 1)
    rgba = (colormaps[cmap](x) * 255).round().astype(np.uint8)
    rgba[~finite, 3] = 0
    return rgba


def export_view(record: dict, out_dir: str | Path) -> list[Path]:
    """Write one row (a ``to_pylist()`` record) into ``out_dir``; returns the paths written."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    p = out / "rgb.png"
    p.write_bytes(rgb_png_of(record))
    paths.append(p)
    labels = labels_of(record)
    p = out / "labels.exr"
    # every channel, derived ones included (a format-5 row stores only depths, mask, matte), so
    # that EXR tools and `orgdata shadow/compose --fields` read it; older rows store them all
    p.write_bytes(record["labels_exr"] if labels_version(record) < 5 else encode_labels(labels, full=True))
    paths.append(p)
    for name, a in labels.items():
        p = out / f"{name}.png"
        Image.fromarray(channel_image(a, name), mode="RGBA").save(p)
        paths.append(p)
    cam = camera_of(record)
    info = {
        "object_id": record["object_id"], "view": record["view"], "source": record["source"],
        "seed": record["seed"], "width": record["width"], "height": record["height"],
        "vfov_deg": record["vfov_deg"], "pitch_deg": record["pitch_deg"],
        "roll_deg": record["roll_deg"], "yaw_deg": record["yaw_deg"],
        "K": cam.K.tolist(), "R": cam.R.tolist(), "camera_position": cam.position.tolist(),
        "object_to_world": np.asarray(record["object_to_world"]).reshape(4, 4).tolist(),
        "conventions": "K row-major pixels (u right, v down, pixel centres at integers); "
                       "R world->camera OpenCV (x right, y down, z forward), X_cam = R (X - C); "
                       "world Z up, ground z = 0; see docs/format.md",
    }
    p = out / "camera.json"
    p.write_text(json.dumps(info, indent=1) + "\n")
    paths.append(p)
    return paths


def export_images(ds, out_dir: str | Path, keys, rgb: bool = False, progress: bool = False) -> list[Path]:
    """Write ``<view stem>.png`` for each ``(object_id, view)`` of ``keys`` from the dataset
    ``ds`` (a :class:`~orgdata.dataset.reader.Dataset`) into ``out_dir``, each atomically; an
    existing file of the same name is replaced (the names are the views'). Returns the paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for oid, view in tqdm(list(keys), disable=not progress, desc="export", unit="view"):
        rec = ds.get_record(oid, view)
        data = rgb_png_of(rec)
        if rgb:
            rgba = decode_png(data).astype(np.float64)
            flat = np.round(rgba[..., :3] * rgba[..., 3:4] / 255.0).astype(np.uint8)
            buf = io.BytesIO()
            Image.fromarray(flat, "RGB").save(buf, format="PNG")
            data = buf.getvalue()
        p = out / f"{view_stem(oid, view)}.png"
        atomic_write_bytes(p, data)
        paths.append(p)
    return paths
