"""``orgdata reconstruct``: camera, depth and a ground-standing point cloud of one view.

With ``source="gt"`` the stored camera and pixel heights are used and the cloud is in world
coordinates (camera at its true position). With a predictions dataset the camera is recovered
from the predicted fields (:func:`~orgdata.geometry.recover.recover_camera`, yaw 0) and the cloud
is scale-free (camera height 1, camera at ``(0, 0, 1)``). Outputs (in ``out_dir``):

- ``camera.json``: K, R, angles, position, and for predictions the fit residual;
- ``depth.exr``: float32 channels ``depth_front``, ``depth_back`` (camera z-depth, 0 where not
  valid) and ``valid_front``, ``valid_back`` (1/0); ``depth.png``: front depth coloured (turbo,
  near = warm), transparent where not valid;
- ``cloud.ply``: binary PLY of front + back points coloured from the RGB, plus a grey
  ground-plane patch of points at ``z = 0`` under the object;
- ``view.png``: the cloud seen from a new viewpoint (60° around, 25° above), ground in grey.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..dataset.format import ViewRow, camera_of
from ..geometry.camera import Camera
from ..geometry.reproject import Reprojection, reproject

__all__ = ["Reconstruction", "reconstruct_row", "write_outputs", "run"]


@dataclass
class Reconstruction:
    camera: Camera
    front: Reprojection
    back: Reprojection
    rgb: np.ndarray           # (H, W, 3) uint8
    fit: dict | None          # recovered-camera summary (predictions only)
    frame: str                # "world" or "scale-free"


def reconstruct_row(row: ViewRow, pred: ViewRow | None = None) -> Reconstruction:
    """Reconstruct ``row`` from its own labels, or from the predictions ``pred`` of that view."""
    from ..geometry.recover import recover_camera

    rgb = np.asarray(row.rgba)[..., :3]
    if pred is None:
        cam = camera_of(row)
        lab, mask = row.labels, row.mask
        kw = {"use_position": True} if cam.position[2] > 0 else {}
        frame, fit = ("world" if kw else "scale-free"), None
    else:
        lab = pred.labels
        for k in ("ph_front", "ph_back", "latitude", "up_x", "up_y"):
            if k not in lab:
                raise ValueError(f"predictions for {row.object_id}:{row.view} lack channel {k!r}")
        mask = (lab["mask"] > 0.5) if "mask" in lab else row.mask
        f = recover_camera(lab["latitude"], lab["up_x"], lab["up_y"])
        cam, fit, kw, frame = f.camera(), f.to_dict(), {}, "scale-free"
    front = reproject(cam, np.asarray(lab["ph_front"], np.float64), mask, **kw)
    back = reproject(cam, np.asarray(lab["ph_back"], np.float64), mask, **kw)
    return Reconstruction(cam, front, back, rgb, fit, frame)


def _ground_patch(points: np.ndarray, n: int = 60) -> np.ndarray:
    lo, hi = points[:, :2].min(0), points[:, :2].max(0)
    c, half = (lo + hi) / 2, 0.75 * max(float((hi - lo).max()), 1e-6)
    g = np.linspace(-half, half, n)
    gx, gy = np.meshgrid(c[0] + g, c[1] + g)
    return np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)


def _cloud(rec: Reconstruction):
    pts, cols = [], []
    for r in (rec.front, rec.back):
        pts.append(r.points[r.valid])
        cols.append(rec.rgb[r.valid])
    pts, cols = np.concatenate(pts), np.concatenate(cols)
    if not len(pts):
        raise ValueError("no pixel could be reconstructed (empty mask or no valid pixel height)")
    ground = _ground_patch(pts)
    return pts, cols, ground


def _write_exr(path: Path, chans: dict[str, np.ndarray]):
    import OpenEXR

    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    OpenEXR.File(header, {k: np.ascontiguousarray(v, np.float32) for k, v in chans.items()}).write(str(path))


def _depth_png(path: Path, depth: np.ndarray, valid: np.ndarray):
    from matplotlib import colormaps
    from PIL import Image

    rgba = np.zeros(depth.shape + (4,), np.uint8)
    if valid.any():
        d = depth[valid]
        lo, hi = float(d.min()), float(d.max())
        t = (depth - lo) / max(hi - lo, 1e-12)
        col = (colormaps["turbo"](1.0 - np.clip(t, 0, 1))[..., :3] * 255).astype(np.uint8)
        rgba[..., :3] = np.where(valid[..., None], col, 0)
        rgba[..., 3] = np.where(valid, 255, 0)
    Image.fromarray(rgba, "RGBA").save(path)


def _render(path: Path, pts, cols, ground, cam_pos, yaw_deg: float, max_points: int = 20000):
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    step = max(1, len(pts) // max_points)
    p, c = pts[::step], cols[::step] / 255.0
    fig = plt.figure(figsize=(6, 6), dpi=100)
    ax = fig.add_subplot(projection="3d")
    ax.scatter(ground[:, 0], ground[:, 1], ground[:, 2], s=1, c="0.6", alpha=0.35, depthshade=False)
    ax.scatter(p[:, 0], p[:, 1], p[:, 2], s=2, c=c, depthshade=False)
    allp = np.vstack([p, ground])
    lo, hi = allp.min(0), allp.max(0)
    mid, half = (lo + hi) / 2, (hi - lo).max() / 2
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_zlim(0, 2 * half)
    # matplotlib azimuth 0 looks from +x; our yaw 0 looks along +Y (from -Y): azim = -90 - yaw
    ax.view_init(elev=25, azim=-90 - yaw_deg + 60)
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_zlabel("z (up)")
    ax.set_title("reconstruction from a new viewpoint (grey: ground z = 0)")
    fig.savefig(path)
    plt.close(fig)


def write_outputs(rec: Reconstruction, out_dir, source: str = "gt") -> dict:
    """Write the files listed in the module docstring; returns a small summary."""
    import trimesh

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cam = rec.camera
    camd = cam.to_dict()
    camd.update({"source": source, "frame": rec.frame, "camera_height": rec.front.camera_height,
                 "cloud_camera_position": rec.front.camera_position.tolist()})
    if rec.fit is not None:
        camd["fit"] = rec.fit
    (out / "camera.json").write_text(json.dumps(camd, indent=2))
    _write_exr(out / "depth.exr", {
        "depth_front": rec.front.depth, "depth_back": rec.back.depth,
        "valid_front": rec.front.valid.astype(np.float32),
        "valid_back": rec.back.valid.astype(np.float32)})
    _depth_png(out / "depth.png", rec.front.depth, rec.front.valid)
    pts, cols, ground = _cloud(rec)
    allp = np.vstack([pts, ground])
    allc = np.vstack([np.hstack([cols, np.full((len(cols), 1), 255)]),
                      np.tile([150, 150, 150, 255], (len(ground), 1))]).astype(np.uint8)
    data = trimesh.PointCloud(allp, colors=allc).export(file_type="ply", encoding="binary")
    (out / "cloud.ply").write_bytes(data if isinstance(data, bytes) else data.encode())
    _render(out / "view.png", pts, cols, ground, rec.front.camera_position, cam.yaw_deg)
    return {"out": str(out), "points": int(len(pts)), "ground_points": int(len(ground)),
            "valid_front": int(rec.front.valid.sum()), "valid_back": int(rec.back.valid.sum()),
            "frame": rec.frame, "min_height": float(pts[:, 2].min()),
            "files": sorted(p.name for p in out.iterdir())}


def run(dataset_dir, object_id: str, view: int, out_dir, source: str = "gt") -> dict:
    """Open the dataset (and predictions unless ``source == "gt"``) and write the outputs."""
    from ..dataset.reader import Dataset

    row = Dataset(dataset_dir).get(object_id, view)
    pred = None if source == "gt" else Dataset(source).get(object_id, view)
    return write_outputs(reconstruct_row(row, pred), out_dir, source)
