"""``orgdata reconstruct``: camera, depth and a ground-standing point cloud of one view.

With ``source="gt"`` the stored camera and pixel heights are used and the cloud is in world
coordinates (camera at its true position). With a predictions folder (``orgdata predict``'s
output or any shard set of predicted labels) the camera is recovered from the predicted fields
and the pixel heights reprojected through :func:`orgdata.geometry.from_fields.geometry_from_labels`
(the function ``predict``, ``eval`` and ``shadow`` use too): yaw 0, scale-free (camera height 1,
camera at ``(0, 0, 1)``). Outputs (in ``out_dir``, each written atomically):

- ``camera.json``: K, R, angles, position, frame, and for predictions the fit residual;
- ``depth.exr``: float32 channels ``depth_front``, ``depth_back`` (camera z-depth, 0 where not
  valid) and ``valid_front``, ``valid_back`` (1/0); ``depth.png``: a picture of the front depth
  (turbo, near = warm, blank where not valid) with a colour bar in the frame's units;
- ``cloud.ply``: binary PLY of front + back points coloured from the RGB, plus a grey
  ground-plane patch of points at ``z = 0`` under the object;
- ``view.png``: the cloud seen from a new viewpoint (60° around, 25° above), ground in grey.

:func:`write_geometry_files` (camera.json, depth.exr, cloud.ply) is shared with ``orgdata predict``.
"""
from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..dataset.format import ViewRow, camera_of
from ..dataset.reader import Dataset
from ..fileio import atomic_write_bytes, atomic_write_json
from ..dataset.viewfiles import exr_bytes, point_cloud_ply  # exr_bytes: re-exported
from ..geometry.camera import Camera
from ..geometry.from_fields import FieldGeometry, geometry_from_labels
from ..geometry.reproject import Reprojection, reproject

__all__ = ["Reconstruction", "reconstruct_row", "from_geometry", "camera_record", "write_geometry_files",
           "write_outputs", "run", "exr_bytes", "GROUND_GREY"]

#: Colour (RGB) of the ground-plane points in cloud.ply.
GROUND_GREY = (150, 150, 150)


@dataclass
class Reconstruction:
    camera: Camera
    front: Reprojection
    back: Reprojection
    rgb: np.ndarray           # (H, W, 3) uint8
    fit: dict | None          # recovered-camera summary (predictions only)
    frame: str                # "world" or "scale-free"


def from_geometry(geo: FieldGeometry, rgb) -> Reconstruction:
    """A :class:`Reconstruction` of the shared recover-then-reproject result (scale-free frame)."""
    back = geo.back if geo.back is not None else geo.front
    return Reconstruction(geo.camera, geo.front, back, np.asarray(rgb)[..., :3],
                          None if geo.fit is None else geo.fit.to_dict(), "scale-free")


def reconstruct_row(row: ViewRow, pred: ViewRow | None = None) -> Reconstruction:
    """Reconstruct ``row`` from its own labels, or from the predictions ``pred`` of that view."""
    rgb = np.asarray(row.rgba)[..., :3]
    if pred is None:
        cam = camera_of(row)
        lab, mask = row.labels, row.mask
        kw = {"use_position": True} if cam.position[2] > 0 else {}
        front = reproject(cam, np.asarray(lab["ph_front"], np.float64), mask, **kw)
        back = reproject(cam, np.asarray(lab["ph_back"], np.float64), mask, **kw)
        return Reconstruction(cam, front, back, rgb, None, "world" if kw else "scale-free")
    where = f"predictions for {row.object_id}:{row.view}"
    lab = pred.labels
    shape = (row.height, row.width)
    for k, a in lab.items():
        if np.shape(a) != shape:
            raise ValueError(f"{where}: channel {k} is {np.shape(a)[::-1]}, the view is {shape[::-1]}")
    try:
        geo = geometry_from_labels(lab, mask=None if "mask" in lab else row.mask)
    except ValueError as e:
        raise ValueError(f"{where}: {e}") from None
    if geo.back is None:
        raise ValueError(f"{where}: no ph_back channel")
    return from_geometry(geo, rgb)


def _ground_patch(points: np.ndarray, n: int = 60) -> np.ndarray:
    lo, hi = points[:, :2].min(0), points[:, :2].max(0)
    c, half = (lo + hi) / 2, 0.75 * max(float((hi - lo).max()), 1e-6)
    g = np.linspace(-half, half, n)
    gx, gy = np.meshgrid(c[0] + g, c[1] + g)
    return np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)


def _cloud(rec: Reconstruction):
    pts, cols = [], []
    surfaces = (rec.front,) if rec.back is rec.front else (rec.front, rec.back)
    for r in surfaces:
        pts.append(r.points[r.valid])
        cols.append(rec.rgb[r.valid])
    pts, cols = np.concatenate(pts), np.concatenate(cols)
    if not len(pts):
        raise ValueError("no pixel could be reconstructed (empty mask, no valid pixel height, or "
                         "every foot on or above the horizon)")
    return pts, cols, _ground_patch(pts)


def _pyplot():
    import matplotlib  # lazy: ~1 s with pyplot, and the Agg backend is chosen first

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt  # lazy: matplotlib, start-up time

    return plt


def _png(fig, **kw) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", **kw)
    _pyplot().close(fig)
    return buf.getvalue()


def depth_figure(depth: np.ndarray, valid: np.ndarray, frame: str = "world"):
    """Front depth ``(H, W)`` as a matplotlib figure with a labelled colour bar (``depth.png``;
    the values themselves are in depth.exr)."""
    plt = _pyplot()

    H, W = depth.shape
    show = np.where(valid, depth, np.nan)
    fig, ax = plt.subplots(figsize=(min(8.0, 2 + 5.0 * W / max(H, W)), 5.0 * H / max(H, W) + 0.6), dpi=100)
    d = depth[valid]
    lo, hi = (float(d.min()), float(d.max())) if d.size else (0.0, 1.0)
    im = ax.imshow(show, cmap="turbo_r", vmin=lo, vmax=max(hi, lo + 1e-12), interpolation="nearest")
    ax.set_axis_off()
    unit = "world units" if frame == "world" else "camera heights (scale-free)"
    ax.set_title("front depth (camera z)", fontsize=10)
    fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04).set_label(f"depth, {unit}")
    return fig


def view_figure(pts, cols, ground, yaw_deg: float, max_points: int = 20000):
    """The cloud (``pts`` ``(N, 3)``, ``cols`` ``(N, 3)`` uint8) and ``ground`` points seen from
    60° around and 25° above the camera of yaw ``yaw_deg``: ``view.png``'s figure."""
    plt = _pyplot()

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
    ax.zaxis.set_rotate_label(False)  # matplotlib turns it to read top-down ("(dn) z")
    ax.set_zlabel("z (up)", rotation=90)
    ax.set_title("reconstruction from a new viewpoint (grey: ground z = 0)")
    return fig


def camera_record(rec: Reconstruction, source: str) -> dict:
    """The ``camera.json`` content: K, R, position, angles (degrees), frame, camera height, and
    for a recovered camera ``fit`` (its angles, residual in degrees, pixels used)."""
    camd = rec.camera.to_dict()
    camd.update({"source": source, "frame": rec.frame, "camera_height": rec.front.camera_height,
                 "cloud_camera_position": rec.front.camera_position.tolist(),
                 "principal_point": rec.camera.principal_point.tolist(),
                 "conventions": "K in pixels (u right, v down, pixel centres at integers); R "
                                "world->camera OpenCV (x right, y down, z forward); world Z up, "
                                "ground z = 0; angles in degrees, pitch > 0 looks up, roll > 0 = "
                                "camera turned clockwise; see docs/geometry.md"})
    if rec.fit is not None:
        camd["fit"] = rec.fit
        camd["residual_deg"] = rec.fit["residual_deg"]
    return camd


def write_geometry_files(rec: Reconstruction, out_dir, source: str, extra: dict | None = None) -> dict:
    """``camera.json`` (with ``extra`` keys), ``depth.exr`` and ``cloud.ply`` of ``rec`` into
    ``out_dir``, each atomically. Raises ``ValueError`` (before writing anything) when no pixel
    could be reconstructed. Returns counts and the cloud's lowest object point."""
    out = Path(out_dir)
    pts, cols, ground = _cloud(rec)
    allp = np.vstack([pts, ground])
    allc = np.vstack([np.hstack([cols, np.full((len(cols), 1), 255)]),
                      np.tile([*GROUND_GREY, 255], (len(ground), 1))]).astype(np.uint8)
    ply = point_cloud_ply(allp, allc)
    depth = exr_bytes({"depth_front": rec.front.depth, "depth_back": rec.back.depth,
                       "valid_front": rec.front.valid.astype(np.float32),
                       "valid_back": rec.back.valid.astype(np.float32)})
    atomic_write_json(out / "camera.json", {**camera_record(rec, source), **(extra or {})})
    atomic_write_bytes(out / "depth.exr", depth)
    atomic_write_bytes(out / "cloud.ply", ply if isinstance(ply, bytes) else ply.encode())
    return {"points": int(len(pts)), "ground_points": int(len(ground)),
            "valid_front": int(rec.front.valid.sum()), "valid_back": int(rec.back.valid.sum()),
            "min_height": float(pts[:, 2].min()), "cloud": (pts, cols, ground)}


def write_outputs(rec: Reconstruction, out_dir, source: str = "gt") -> dict:
    """Write the files listed in the module docstring; returns a small summary."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    info = write_geometry_files(rec, out, source)
    pts, cols, ground = info.pop("cloud")
    atomic_write_bytes(out / "depth.png", _png(depth_figure(rec.front.depth, rec.front.valid, rec.frame),
                                               bbox_inches="tight"))
    atomic_write_bytes(out / "view.png", _png(view_figure(pts, cols, ground, rec.camera.yaw_deg)))
    return {"out": str(out), **info, "frame": rec.frame,
            "files": ["camera.json", "cloud.ply", "depth.exr", "depth.png", "view.png"]}


def run(dataset_dir, object_id: str, view: int, out_dir, source: str = "gt") -> dict:
    """Open the dataset (and predictions unless ``source == "gt"``) and write the outputs."""
    row = Dataset(dataset_dir).get(object_id, view)
    pred = None if source == "gt" else Dataset(source).get(object_id, view)
    return write_outputs(reconstruct_row(row, pred), out_dir, source)
