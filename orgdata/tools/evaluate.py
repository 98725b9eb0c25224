"""``orgdata eval``: the paper's Table-4 metrics of predicted views against ground truth.

Predictions are a folder of shards in the row format; only the label channels ``ph_front``,
``ph_back``, ``latitude``, ``up_x``, ``up_y`` are read (``mask``, ``depth_*``, the RGB and the
camera columns are ignored: depth and points always come from the predicted pixel heights and
the camera recovered from the predicted fields, which is the paper's pipeline). Views are matched
on ``(object_id, view)``; ground-truth views without a prediction are counted, not scored.

Per view, over the ground-truth object mask ``M`` (conventions of :mod:`orgdata.geometry.metrics`):

- camera: ``recover_camera(latitude, up_x, up_y)`` (fast, whole field), yaw 0;
- ``AbsRel``, ``δ1``: front depth from :func:`~orgdata.geometry.reproject.reproject` against the
  stored ``depth_front``, after least-squares scale and shift, on ``M`` ∩ reprojection-valid;
- ``LSIV``: camera-frame front points (``d · K⁻¹(u, v, 1)``, each side with its own K), OASIS
  definition; the dataset value is Σ sse / Σ pixels over the views of a split;
- ``CD``: Chamfer (PyTorch3D convention) between front + back clouds, both in the scale-free
  ground frame (camera at (0, 0, 1), yaw 0; ground truth from its stored pixel heights and true
  camera, which reproduces the traced points), at most 20 000 regularly strided points each;
  units: camera heights squared;
- ``ph L1`` (px, front and back together), ``lat L1`` and ``up L1`` (degrees).

Per-view values are aggregated as mean and median over views, for all views and for the
small / medium / large pitch-diversity split (|pitch - mean ground-truth pitch|, 10° and 30°).

Baseline ``constant camera``: the same predicted pixel heights, but every view gets one fixed
camera (vfov and pitch = mean over the evaluated ground truth, roll 0) instead of the recovered
one: its fields and depths show what the predicted fields buy.
"""
from __future__ import annotations

import numpy as np

from ..dataset.format import ViewRow
from ..geometry import metrics as M
from ..geometry.camera import Camera, rotation_from_angles
from ..geometry.fields import perspective_fields
from ..geometry.recover import recover_camera
from ..geometry.reproject import reproject

__all__ = ["METRICS", "evaluate_view", "evaluate_rows", "evaluate_datasets", "format_table"]

#: column key → (table header, lower is better)
METRICS = {
    "abs_rel": ("AbsRel", True), "delta1": ("δ1", False), "lsiv": ("LSIV", True),
    "chamfer": ("CD", True), "ph_l1_px": ("ph L1 px", True),
    "latitude_l1_deg": ("lat L1°", True), "up_l1_deg": ("up L1°", True),
}
PRED_CHANNELS = ("ph_front", "ph_back", "latitude", "up_x", "up_y")
CD_MAX_POINTS = 20000


def _f64(a):
    return np.asarray(a, dtype=np.float64)


def _strided(p: np.ndarray, n: int) -> np.ndarray:
    return p if len(p) <= n else p[(np.arange(n) * (len(p) / n)).astype(np.int64)]


def _yaw0(cam: Camera) -> Camera:
    pitch, roll, _ = cam.angles
    return Camera(cam.width, cam.height, cam.K, rotation_from_angles(pitch, roll, 0.0))


def _cam_points(cam: Camera, depth, valid):
    return np.where(valid[..., None], depth[..., None] * cam.rays(world=False), np.nan)


def _gt_geometry(gt: ViewRow):
    """Ground-truth camera (yaw 0), mask, depth, camera-frame points and scale-free cloud."""
    from ..dataset.format import camera_of

    cam = _yaw0(camera_of(gt))
    lab = gt.labels
    m = gt.mask & np.isfinite(_f64(lab["depth_front"]))
    pts = _cam_points(cam, np.nan_to_num(_f64(lab["depth_front"])), m)
    cloud = [reproject(cam, _f64(lab[k]), gt.mask) for k in ("ph_front", "ph_back")]
    cloud = np.concatenate([r.points[r.valid] for r in cloud])
    return cam, m, pts, _strided(cloud, CD_MAX_POINTS)


def evaluate_view(pred: ViewRow, gt: ViewRow, camera: Camera | None = None, gt_geom=None) -> dict:
    """Per-view metrics. ``camera``: use this camera instead of recovering one from the
    predicted fields (the constant-camera baseline). Returns the :data:`METRICS` keys plus
    ``coverage`` (share of mask pixels whose front point reprojects) and camera errors."""
    lab = pred.labels
    for k in PRED_CHANNELS:
        if k not in lab:
            raise ValueError(f"prediction {pred.object_id}:{pred.view} lacks channel {k!r}")
        if lab[k].shape != (gt.height, gt.width):
            raise ValueError(f"prediction {pred.object_id}:{pred.view}: channel {k} is "
                             f"{lab[k].shape}, ground truth is {(gt.height, gt.width)}")
    gcam, m, gpts, gcloud = gt_geom or _gt_geometry(gt)
    if camera is None:
        fit = recover_camera(lab["latitude"], lab["up_x"], lab["up_y"])
        cam = fit.camera()
        lat, ux, uy = _f64(lab["latitude"]), _f64(lab["up_x"]), _f64(lab["up_y"])
    else:
        cam = camera
        pf = perspective_fields(cam)
        lat, ux, uy = pf.latitude, pf.up_x, pf.up_y
    front = reproject(cam, _f64(lab["ph_front"]), m)
    back = reproject(cam, _f64(lab["ph_back"]), gt.mask)
    v = m & front.valid
    gl = gt.labels
    out = {
        "abs_rel": M.abs_rel(front.depth, _f64(gl["depth_front"]), v),
        "delta1": M.delta1(front.depth, _f64(gl["depth_front"]), v),
        "chamfer": float("nan"),
        "ph_l1_px": M.ph_l1_px(np.stack([_f64(lab["ph_front"]), _f64(lab["ph_back"])], -1),
                               np.stack([_f64(gl["ph_front"]), _f64(gl["ph_back"])], -1), gt.mask),
        "latitude_l1_deg": M.latitude_l1_deg(lat, _f64(gl["latitude"]), gt.mask),
        "up_l1_deg": M.up_l1_deg(ux, uy, _f64(gl["up_x"]), _f64(gl["up_y"]), gt.mask),
        "coverage": float(v.sum() / max(m.sum(), 1)),
        "vfov_err_deg": cam.vfov_deg - gcam.vfov_deg,
        "pitch_err_deg": cam.pitch_deg - gcam.pitch_deg,
        "roll_err_deg": cam.roll_deg - gcam.roll_deg,
        "gt_pitch_deg": gcam.pitch_deg,
    }
    sse, n = M.lsiv_terms(_cam_points(cam, front.depth, v), gpts, v)
    out["lsiv_sse"], out["lsiv_n"] = sse, n
    out["lsiv"] = sse / n if n else float("nan")
    pcloud = np.concatenate([front.points[front.valid], back.points[back.valid]])
    if len(pcloud) and len(gcloud):
        out["chamfer"] = M.chamfer_distance(_strided(pcloud, CD_MAX_POINTS), gcloud)
    return out


def _summarise(per_view: list[dict]) -> dict:
    res = {"n": len(per_view)}
    for k in METRICS:
        vals = [r[k] for r in per_view]
        res[k] = M.aggregate(vals)
    n = sum(r["lsiv_n"] for r in per_view)
    # OASIS: squared errors summed over the dataset / pixel count
    res["lsiv"]["dataset"] = sum(r["lsiv_sse"] for r in per_view) / n if n else float("nan")
    res["coverage"] = M.aggregate([r["coverage"] for r in per_view])
    for k in ("vfov_err_deg", "pitch_err_deg", "roll_err_deg"):
        res[k.replace("_err", "_abs_err")] = M.aggregate([abs(r[k]) for r in per_view])
    return res


def evaluate_rows(pairs, const_vfov_deg: float | None = None, const_pitch_deg: float | None = None) -> dict:
    """Evaluate ``[(pred ViewRow, gt ViewRow), ...]``; returns the result dict (see :func:`format_table`)."""
    pairs = list(pairs)
    if not pairs:
        raise ValueError("no view of the ground truth has a prediction: nothing to evaluate")
    geoms = [_gt_geometry(g) for _, g in pairs]
    vf = float(np.mean([g[0].vfov_deg for g in geoms])) if const_vfov_deg is None else const_vfov_deg
    pt = float(np.mean([g[0].pitch_deg for g in geoms])) if const_pitch_deg is None else const_pitch_deg
    fields, const = [], []
    for (p, g), geo in zip(pairs, geoms):
        fields.append(evaluate_view(p, g, gt_geom=geo))
        cc = Camera.from_angles(g.width, g.height, vf, pt, 0.0, 0.0)
        const.append(evaluate_view(p, g, camera=cc, gt_geom=geo))
    split = M.pitch_split([r["gt_pitch_deg"] for r in fields])
    result = {"views": len(pairs), "constant_camera": {"vfov_deg": vf, "pitch_deg": pt, "roll_deg": 0.0},
              "mean_gt_pitch_deg": float(np.mean([r["gt_pitch_deg"] for r in fields])),
              "methods": {}}
    for name, rows in (("fields", fields), ("constant camera", const)):
        block = {"all": _summarise(rows)}
        for b in ("small", "medium", "large"):
            sel = [r for r, s in zip(rows, split) if s == b]
            if sel:
                block[b] = _summarise(sel)
        result["methods"][name] = block
    result["per_view"] = [{"object_id": p.object_id, "view": p.view, "split": str(s),
                           **{k: r[k] for k in list(METRICS) + ["coverage", "vfov_err_deg",
                                                                 "pitch_err_deg", "roll_err_deg"]}}
                          for (p, _), r, s in zip(pairs, fields, split)]
    return result


def evaluate_datasets(pred_dir, gt_dir, limit: int | None = None) -> dict:
    """Open both folders, match views on (object_id, view) and evaluate them."""
    from ..dataset.reader import Dataset

    pred_ds, gt_ds = Dataset(pred_dir), Dataset(gt_dir)
    pk = pred_ds.index()
    keys = [k for k in gt_ds.keys() if k in pk]
    if limit is not None:
        keys = keys[:limit]
    pairs = ((pred_ds.get(*k), gt_ds.get(*k)) for k in keys)
    res = evaluate_rows(pairs)
    res["unmatched_gt_views"] = len(gt_ds.keys()) - len([k for k in gt_ds.keys() if k in pk])
    res["predictions"], res["ground_truth"] = str(pred_dir), str(gt_dir)
    return res


def _fmt(x: float) -> str:
    if not np.isfinite(x):
        return "–"
    if x != 0 and abs(x) < 1e-3:
        return f"{x:.1e}"
    return f"{x:.4f}" if abs(x) < 10 else f"{x:.2f}"


def format_table(result: dict, stat: str = "mean") -> str:
    """Markdown table: one line per method and split, means over views (LSIV: dataset value),
    followed by the medians of the whole set."""
    heads = ["method", "split", "n"] + [METRICS[k][0] for k in METRICS]
    lines = ["| " + " | ".join(heads) + " |", "|" + "---|" * len(heads)]
    for name, block in result["methods"].items():
        for split, s in block.items():
            vals = [s[k]["dataset"] if k == "lsiv" else s[k][stat] for k in METRICS]
            lines.append("| " + " | ".join([name, split, str(s["n"])] + [_fmt(v) for v in vals]) + " |")
    lines.append("")
    lines.append("medians over views (all):")
    lines.append("| method | " + " | ".join(METRICS[k][0] for k in METRICS) + " |")
    lines.append("|" + "---|" * (len(METRICS) + 1))
    for name, block in result["methods"].items():
        s = block["all"]
        lines.append("| " + " | ".join([name] + [_fmt(s[k]["median"]) for k in METRICS]) + " |")
    cc = result["constant_camera"]
    lines.append("")
    lines.append(f"{result['views']} views; constant camera: vfov {cc['vfov_deg']:.1f}°, pitch "
                 f"{cc['pitch_deg']:.1f}°, roll 0; pitch split around {result['mean_gt_pitch_deg']:.1f}° "
                 "(small < 10°, medium 10–30°, large > 30°). δ1 higher is better, all else lower.")
    return "\n".join(lines)
