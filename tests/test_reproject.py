"""Reprojection (geometry.md §5) against ray-traced labels of procedural meshes on z = 0."""
import numpy as np
import pytest
import trimesh

from orgdata.dataset.format import encode_labels, labels_of
from orgdata.geometry.camera import Camera
from orgdata.geometry.labels import view_labels
from orgdata.geometry.reproject import foot_pixels, reproject
from orgdata.geometry.tracer import Tracer


def _on_ground(mesh: trimesh.Trimesh) -> np.ndarray:
    tris = np.asarray(mesh.triangles, dtype=np.float64).copy()
    tris[..., 2] -= tris[..., 2].min()
    return tris


MESHES = {
    "box": lambda: trimesh.creation.box(extents=(1.0, 0.6, 0.8)),
    "cylinder": lambda: trimesh.creation.cylinder(radius=0.4, height=1.2, sections=48),
    "sphere": lambda: trimesh.creation.icosphere(subdivisions=3, radius=0.5),
}

# (vfov, position, target, roll): views from above, level, with roll and yaw.
CAMERAS = [
    (50.0, (2.2, -2.5, 1.6), (0.0, 0.0, 0.4), 0.0),
    (35.0, (-3.0, -1.0, 0.9), (0.0, 0.1, 0.5), 8.0),
    (65.0, (0.3, 2.0, 2.4), (0.0, 0.0, 0.3), -12.0),
    (45.0, (0.0, -3.0, 0.5), (0.0, 0.0, 0.5), 0.0),   # pitch 0: up vectors all vertical
]


def _traced(name, cam_args, size=64):
    vfov, pos, tgt, roll = cam_args
    cam = Camera.look_at(size, size, vfov, pos, tgt, roll_deg=roll)
    tr = Tracer(_on_ground(MESHES[name]()))
    return cam, tr.trace(cam)


def _rel(a, b):
    return np.abs(a - b) / np.abs(b)


@pytest.mark.parametrize("name", sorted(MESHES))
@pytest.mark.parametrize("cam_i", range(len(CAMERAS)))
def test_reproject_reproduces_traced_points(name, cam_i):
    cam, t = _traced(name, CAMERAS[cam_i])
    assert t.invalid_feet == 0 and t.mask.sum() > 100
    for ph, depth, pts in ((t.ph_front_px, t.depth_front, t.point_front),
                           (t.ph_back_px, t.depth_back, t.point_back)):
        rp = reproject(cam, ph, t.mask, use_position=True)
        m = t.mask
        # every object pixel reconstructs (no foot on the horizon in these views)
        assert rp.valid[m].mean() > 0.999
        v = rp.valid & m
        assert _rel(rp.depth[v], depth[v]).max() < 1e-6
        err = np.linalg.norm(rp.points[v] - pts[v], axis=-1) / np.linalg.norm(pts[v] - cam.position, axis=-1)
        assert err.max() < 1e-6
        # scale-free frame: camera at (0, 0, 1) and everything divided by the camera height
        sf = reproject(cam, ph, t.mask)
        h = cam.position[2]
        assert np.abs(sf.depth[v] * h - depth[v]).max() / depth[v].max() < 1e-6
        expect = (pts[v] - cam.position * [1, 1, 0]) / h
        assert np.abs(sf.points[v] - expect).max() < 1e-6 * np.abs(expect).max()
        # metric: camera_height = h gives the world up to the horizontal camera offset
        mt = reproject(cam, ph, t.mask, camera_height=h)
        assert np.abs(mt.depth[v] - depth[v]).max() / depth[v].max() < 1e-6
        assert np.isfinite(rp.points).all() and np.isfinite(rp.depth).all()


@pytest.mark.parametrize("cam_i", [0, 1, 2])
def test_reproject_after_stored_format_round_trip(cam_i):
    cam, t = _traced("cylinder", CAMERAS[cam_i])
    labels = view_labels(t, cam)
    # a format-5 row: depths stored, pixel heights and fields derived by the reader
    rec = {"labels_exr": encode_labels(labels, camera=cam), "width": cam.width, "height": cam.height,
           "K": cam.K, "R": cam.R, "camera_position": cam.position}
    back = labels_of(rec)
    m = back["mask"] > 0.5
    assert (m == t.mask).all()
    for key, depth in (("ph_front", t.depth_front), ("ph_back", t.depth_back)):
        rp = reproject(cam, back[key].astype(np.float64), m, use_position=True)
        v = rp.valid & m
        assert v.sum() >= 0.999 * m.sum()
        # format 5 keeps ≥ 12 mantissa bits of depth (≤ 2⁻¹³ ≈ 1.2e-4 relative; docs/format.md §3)
        assert _rel(rp.depth[v], depth[v]).max() < 2.5e-4
        # using the reader's up field instead of the closed form stays within 1e-2
        rp2 = reproject(cam, back[key].astype(np.float64), m, use_position=True,
                        up=(back["up_x"], back["up_y"]))
        v2 = rp2.valid & m
        assert np.median(_rel(rp2.depth[v2], depth[v2])) < 1e-3


def test_singular_pixels_are_masked_not_nan():
    # Looking steeply down: the vertical vanishing point (nadir) is inside the image.
    cam = Camera.from_angles(65, 65, 60.0, -80.0, 0.0, 0.0, position=(0, 0, 3))
    ph = np.full((65, 65), 5.0)
    ph[0, 0] = np.nan
    ph[0, 1] = -1.0
    rp = reproject(cam, ph, use_position=True)
    assert not rp.valid[0, 0] and not rp.valid[0, 1]
    # the nadir pixel: vertical ray, no up vector
    u, v = cam.pixel_grid()
    uv_vp = cam.project(np.array([0.0, 0.0, 0.0]))[0]
    i, j = int(round(uv_vp[1])), int(round(uv_vp[0]))
    assert not rp.valid[i, j]
    for a in (rp.depth, rp.points, rp.foot_uv):
        assert np.isfinite(a).all()
    assert (rp.depth[~rp.valid] == 0).all()


def test_feet_above_horizon_masked():
    # Level camera: a pixel above the horizon with a small ph has its foot above the horizon.
    cam = Camera.from_angles(33, 33, 40.0, 0.0, 0.0, 0.0, position=(0, 0, 1))
    ph = np.full((33, 33), 3.0)
    rp = reproject(cam, ph, use_position=True)
    # horizon is row 16: rows 0..13 have their foot on or above it, rows 14.. below it
    assert not rp.valid[:14].any()
    assert rp.valid[14:].all()
    # a point 2 rows above the horizon with its foot below is above the camera: height > 1
    assert (rp.height[14] > 1).all() and np.allclose(rp.height[16], 1.0)
    # foot pixel is p - ph U with U = (0, -1): 3 px straight down
    foot, ok = foot_pixels(cam, ph)
    assert ok.all() and np.allclose(foot[..., 1], cam.pixel_grid()[1] + 3.0)


def test_bad_inputs():
    cam = Camera.from_angles(8, 8, 40.0, -10.0, 0.0, 0.0, position=(0, 0, 1))
    with pytest.raises(ValueError, match="shape"):
        reproject(cam, np.zeros((4, 4)))
    with pytest.raises(ValueError, match="camera_height"):
        reproject(cam, np.zeros((8, 8)), camera_height=-1)
    with pytest.raises(ValueError, match="above the ground"):
        reproject(Camera.from_angles(8, 8, 40.0, -10.0, 0.0, 0.0), np.zeros((8, 8)), use_position=True)
