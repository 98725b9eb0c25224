"""Tracer against analytic ray–surface intersections of a box and a cylinder resting on z = 0.

The analytic answers use only the known surfaces (slab method for the box, the quadric plus caps
for the cylinder) and Camera.project for the feet; the traced labels must match them to 1e-4 px
(pixel heights) and 1e-6 relative (depths) on every pixel off a silhouette edge.
"""
import numpy as np
import pytest
import trimesh

from orgdata.geometry.camera import Camera
from orgdata.geometry.sampler import sample_view
from orgdata.geometry.tracer import Tracer
from orgdata.spec import load_spec

PH_TOL_PX = 1e-4
DEPTH_RTOL = 1e-6
SIZE = 96

BOX_LO = np.array([-0.3, -0.4, 0.0])
BOX_HI = np.array([0.3, 0.4, 1.0])
CYL_R, CYL_H, CYL_XY = 0.35, 0.9, np.array([0.1, -0.05])


# analytic scenes ---------------------------------------------------------------------------
def box_mesh():
    m = trimesh.creation.box(extents=BOX_HI - BOX_LO)
    m.apply_translation((BOX_LO + BOX_HI) / 2)
    return m


def cylinder_mesh(sections=4096):
    # The faceted mesh is inscribed in the circle; with 4096 sections the sagitta is ~1e-7.
    m = trimesh.creation.cylinder(radius=CYL_R, height=CYL_H, sections=sections)
    m.apply_translation([CYL_XY[0], CYL_XY[1], CYL_H / 2])
    return m


def ray_box(C, d, lo=BOX_LO, hi=BOX_HI):
    """Slab method: (t_enter, t_exit, hit) per ray, t in units of d."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (lo - C) / d
        t2 = (hi - C) / d
    tmin = np.nanmax(np.minimum(t1, t2), axis=-1)
    tmax = np.nanmin(np.maximum(t1, t2), axis=-1)
    hit = (tmax >= tmin) & (tmax > 0)
    return np.where(hit, tmin, np.nan), np.where(hit, tmax, np.nan), hit


def ray_cylinder(C, d, r=CYL_R, h=CYL_H, xy=CYL_XY):
    """Quadric side + two caps: (t_enter, t_exit, hit)."""
    ox, oy = C[0] - xy[0], C[1] - xy[1]
    dx, dy, dz = d[..., 0], d[..., 1], d[..., 2]
    a = dx * dx + dy * dy
    b = 2 * (ox * dx + oy * dy)
    c = ox * ox + oy * oy - r * r
    disc = b * b - 4 * a * c
    sq = np.sqrt(np.maximum(disc, 0))
    cands = []
    for s in (-1, 1):
        t = (-b + s * sq) / (2 * a)
        z = C[2] + t * dz
        cands.append(np.where((disc >= 0) & (z >= 0) & (z <= h), t, np.nan))
    for zc in (0.0, h):
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (zc - C[2]) / dz
        px, py = ox + t * dx, oy + t * dy
        cands.append(np.where(px * px + py * py <= r * r, t, np.nan))
    T = np.stack(cands, axis=-1)
    T = np.where(T > 0, T, np.nan)
    hit = np.isfinite(T).any(axis=-1)
    with np.errstate(all="ignore"):
        return np.nanmin(np.where(hit[..., None], T, 0), -1), np.nanmax(np.where(hit[..., None], T, 0), -1), hit


def ray_open_box(C, d, lo=BOX_LO, hi=BOX_HI):
    """Box without its top face: all crossings with the 5 face rectangles, first and last."""
    cands = []
    for axis in range(3):
        for side, val in ((0, lo[axis]), (1, hi[axis])):
            if axis == 2 and side == 1:
                continue  # open top
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (val - C[axis]) / d[..., axis]
            P = C + t[..., None] * d
            o = [k for k in range(3) if k != axis]
            inside = np.ones(t.shape, bool)
            for k in o:
                inside &= (P[..., k] >= lo[k]) & (P[..., k] <= hi[k])
            cands.append(np.where(inside & (t > 0), t, np.nan))
    T = np.stack(cands, -1)
    hit = np.isfinite(T).any(-1)
    with np.errstate(all="ignore"):
        return np.nanmin(np.where(hit[..., None], T, 0), -1), np.nanmax(np.where(hit[..., None], T, 0), -1), hit


def analytic_labels(cam, ray_fn):
    d = cam.rays()
    tf, tb, hit = ray_fn(cam.position, d)
    u, v = cam.pixel_grid()
    uv = np.stack([u, v], -1)
    out = {"mask": hit, "depth_front": tf, "depth_back": tb}
    for key, t in (("ph_front", tf), ("ph_back", tb)):
        P = cam.position + t[..., None] * d
        F = P * [1, 1, 0]
        fuv, _ = cam.project(F)
        out[key] = np.linalg.norm(uv - fuv, axis=-1)
    return out


def interior(mask):
    """Pixels whose whole 3x3 neighbourhood agrees (not on a silhouette edge)."""
    p = np.pad(mask, 1, mode="edge")
    H, W = mask.shape
    stack = np.stack([p[i:i + H, j:j + W] for i in range(3) for j in range(3)])
    return stack.all(0) | (~stack).all(0)


def compare(res, ref):
    ok = interior(ref["mask"])
    assert ok.sum() > 0.8 * ok.size
    np.testing.assert_array_equal(res.mask[ok], ref["mask"][ok])
    m = ok & ref["mask"]
    assert m.sum() > 100
    np.testing.assert_allclose(res.depth_front[m], ref["depth_front"][m], rtol=DEPTH_RTOL, atol=0)
    np.testing.assert_allclose(res.depth_back[m], ref["depth_back"][m], rtol=DEPTH_RTOL, atol=0)
    np.testing.assert_allclose(res.ph_front_px[m], ref["ph_front"][m], rtol=0, atol=PH_TOL_PX)
    np.testing.assert_allclose(res.ph_back_px[m], ref["ph_back"][m], rtol=0, atol=PH_TOL_PX)
    # Background carries no value.
    bg = ~res.mask
    assert np.isnan(res.ph_front_px[bg]).all() and np.isnan(res.depth_back[bg]).all()
    assert res.invalid_feet == 0
    return m


def _cameras(center, radius):
    spec = load_spec("test")
    cams = [sample_view(spec.camera, SIZE, SIZE, 7, f"obj{k}", k, center, radius).camera
            for k in range(4)]
    # Hand-made: steep top view, low view looking slightly up, strong roll, off-centre framing.
    cams.append(Camera.look_at(SIZE, SIZE, 40.0, center + [0.3, -0.5, 3.5], center, 0.0))
    cams.append(Camera.look_at(SIZE, SIZE, 60.0, [2.2, -2.6, 0.15], center + [0, 0, 0.2], -15.0))
    cams.append(Camera.look_at(SIZE, SIZE, 50.0, [-2.5, 1.5, 1.8], center, 35.0))
    cams.append(Camera.look_at(SIZE, SIZE, 45.0, [1.0, -3.5, 1.2], center + [0.4, 0, 0.1], 5.0))
    return cams


BOX_TRACER = Tracer(box_mesh().triangles)
CYL_TRACER = Tracer(cylinder_mesh().triangles)
BOX_SPHERE = ((BOX_LO + BOX_HI) / 2, float(np.linalg.norm(BOX_HI - BOX_LO) / 2))
CYL_SPHERE = (np.array([*CYL_XY, CYL_H / 2]), float(np.hypot(CYL_R, CYL_H / 2)))


@pytest.mark.parametrize("k", range(8))
def test_box_matches_slab_method(k):
    cam = _cameras(*BOX_SPHERE)[k]
    res = BOX_TRACER.trace(cam)
    ref = analytic_labels(cam, ray_box)
    m = compare(res, ref)
    # Points lie on the pixel rays at their depths; back is the exit face (strictly farther).
    d = cam.rays()
    np.testing.assert_allclose(res.point_front[m], cam.position + res.depth_front[m][:, None] * d[m],
                               atol=1e-12)
    assert (res.depth_back[m] > res.depth_front[m] + 1e-3).all()
    Pb = res.point_back[m]
    on_face = (np.isclose(Pb, BOX_LO, atol=1e-9) | np.isclose(Pb, BOX_HI, atol=1e-9)).any(-1)
    assert on_face.all()
    # Front pixel height: the projected foot of the front point.
    fuv, _ = cam.project(res.point_front[m] * [1, 1, 0])
    np.testing.assert_allclose(res.foot_front_uv[m], fuv, atol=1e-9)


@pytest.mark.parametrize("k", range(8))
def test_cylinder_matches_quadric(k):
    cam = _cameras(*CYL_SPHERE)[k]
    res = CYL_TRACER.trace(cam)
    compare(res, analytic_labels(cam, ray_cylinder))


def test_box_pixel_heights_known_values():
    # Upright camera at height 0.5 looking along +Y at the box's front face (y = -0.4), 3 m away:
    # a face point at height z has ph = f * z / 3.4 exactly (feet at the same depth).
    cam = Camera.from_angles(SIZE, SIZE, 40.0, 0.0, 0.0, 0.0, position=(0.0, -3.4, 0.5))
    res = BOX_TRACER.trace(cam)
    i, j = 40, 48  # a row above the centre, centre column (exits through the far face)
    assert res.mask[i, j]
    z = 0.5 - (i - cam.principal_point[1]) / cam.f * 3.0
    assert abs(res.depth_front[i, j] - 3.0) < 1e-12
    assert abs(res.ph_front_px[i, j] - cam.f * z / 3.0) < 1e-9
    # Back point: the far face y = 0.4, depth 3.8, foot at depth 3.8.
    zb = 0.5 - (i - cam.principal_point[1]) / cam.f * 3.8
    assert abs(res.depth_back[i, j] - 3.8) < 1e-12
    assert abs(res.ph_back_px[i, j] - cam.f * zb / 3.8) < 1e-9


def test_only_bbox_pixels_traced():
    cam = Camera.look_at(256, 256, 50.0, [4.0, -6.0, 3.0], [0, 0, 0.5])
    res = BOX_TRACER.trace(cam)
    u0, v0, u1, v1 = res.bbox
    # only pixels inside the bbox that some projected triangle's box covers are traced
    # (12 triangles: far fewer than bbox pixels, so the coverage pass runs)
    cov = BOX_TRACER.coverage(cam)
    assert res.rays_traced == int(cov[v0:v1, u0:u1].sum()) <= (u1 - u0) * (v1 - v0)
    assert res.rays_traced < 0.25 * 256 * 256
    ref = analytic_labels(cam, ray_box)["mask"]
    inside = np.zeros_like(ref)
    inside[v0:v1, u0:u1] = True
    assert ref.sum() > 500 and not ref[~inside].any()
    assert not res.mask[~inside].any()


def test_open_box_first_entry_last_exit():
    m = box_mesh()
    keep = m.face_normals[:, 2] < 0.5  # drop the two top triangles
    assert (~keep).sum() == 2
    tracer = Tracer(m.triangles[keep])
    center, radius = BOX_SPHERE
    for cam in (Camera.look_at(SIZE, SIZE, 45.0, [0.6, -0.9, 3.2], center),   # into the opening
                Camera.look_at(SIZE, SIZE, 45.0, [2.0, -2.5, 1.4], center),
                Camera.look_at(SIZE, SIZE, 50.0, [-2.5, 1.0, 0.3], center, 10.0)):
        res = tracer.trace(cam)
        ref = analytic_labels(cam, ray_open_box)
        # Inner edges of the opening are silhouettes too: use the both-sides mask of front hits.
        sil = interior(ref["mask"])
        single = np.isclose(ref["depth_front"], ref["depth_back"]) & ref["mask"]
        ok = sil & interior(single) & interior(ref["mask"] & ~single)
        r = {k: v for k, v in ref.items()}
        m_ok = ok & ref["mask"]
        assert m_ok.sum() > 100
        np.testing.assert_array_equal(res.mask[ok], ref["mask"][ok])
        np.testing.assert_allclose(res.depth_front[m_ok], r["depth_front"][m_ok], rtol=DEPTH_RTOL)
        np.testing.assert_allclose(res.depth_back[m_ok], r["depth_back"][m_ok], rtol=DEPTH_RTOL)
        np.testing.assert_allclose(res.ph_front_px[m_ok], r["ph_front"][m_ok], atol=PH_TOL_PX)
        np.testing.assert_allclose(res.ph_back_px[m_ok], r["ph_back"][m_ok], atol=PH_TOL_PX)
    # Looking into the opening some rays cross only the bottom (front = back), others two walls.
    cam = Camera.look_at(SIZE, SIZE, 45.0, [0.0, 0.0, 4.0], center + [0, 1e-3, 0])
    res = tracer.trace(cam)
    c = SIZE // 2
    assert abs(res.depth_front[c, c] - res.depth_back[c, c]) < 1e-9
    assert abs(res.point_front[c, c, 2]) < 1e-9  # the inner bottom, no top face


def test_flip_keeps_pixel_heights():
    center, radius = BOX_SPHERE
    cam = Camera.look_at(SIZE, SIZE, 45.0, [1.7, -2.9, 1.6], center + [0.1, 0, 0], 9.0)
    res = BOX_TRACER.trace(cam)
    mirrored = box_mesh().triangles * [-1, 1, 1]
    resf = Tracer(mirrored).trace(cam.flipped())
    np.testing.assert_array_equal(resf.mask, res.mask[:, ::-1])
    m = res.mask[:, ::-1]
    np.testing.assert_allclose(resf.ph_front_px[m], res.ph_front_px[:, ::-1][m], atol=1e-9)
    np.testing.assert_allclose(resf.ph_back_px[m], res.ph_back_px[:, ::-1][m], atol=1e-9)
    np.testing.assert_allclose(resf.depth_front[m], res.depth_front[:, ::-1][m], rtol=1e-12)


def test_bad_triangles_raise():
    with pytest.raises(ValueError, match="empty"):
        Tracer(np.zeros((0, 3, 3)))
    bad = box_mesh().triangles.copy()
    bad[3, 1, 2] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        Tracer(bad)
    with pytest.raises(ValueError, match=r"\(n, 3, 3\)"):
        Tracer(np.zeros((4, 3)))


def test_foot_behind_camera_is_counted_and_nan():
    # Close to a tall box, looking steeply up: feet of visible points fall behind the camera.
    cam = Camera.from_angles(SIZE, SIZE, 60.0, 75.0, 0.0, 0.0, position=(0.0, -1.0, 0.3))
    res = BOX_TRACER.trace(cam)
    assert res.mask.sum() > 100
    assert 0 < res.invalid_feet <= res.mask.sum()
    bad = res.mask & np.isnan(res.ph_front_px)
    assert bad.sum() > 0
    _, z = cam.project(res.point_front[bad] * [1, 1, 0])
    assert (z <= 0).all()
    assert np.isfinite(res.depth_front[res.mask]).all()


def test_view_labels_channels():
    from orgdata.dataset.format import LABEL_CHANNELS
    from orgdata.geometry.fields import perspective_fields
    from orgdata.geometry.labels import view_labels
    cam = _cameras(*BOX_SPHERE)[0]
    res = BOX_TRACER.trace(cam)
    lab = view_labels(res, cam)
    assert set(lab) == set(LABEL_CHANNELS)
    pf = perspective_fields(cam)
    np.testing.assert_array_equal(lab["latitude"], pf.latitude)
    np.testing.assert_array_equal(lab["up_x"], pf.up_x)
    np.testing.assert_array_equal(lab["mask"], res.mask.astype(float))
    np.testing.assert_array_equal(lab["ph_back"], res.ph_back_px)
    assert all(v.shape == (SIZE, SIZE) for v in lab.values())
