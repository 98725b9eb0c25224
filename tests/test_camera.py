"""Camera: angles <-> rotation, look-at, rays <-> projection, intrinsics and the §7 transforms."""
import numpy as np
import pytest

from orgdata.geometry.camera import (Camera, angles_from_rotation, focal_from_vfov, intrinsics,
                                     rotation_from_angles, vfov_from_focal, world_up_in_camera)
from orgdata.geometry.fields import perspective_fields

RNG = np.random.default_rng(1234)


def _random_angles(n):
    pitch = RNG.uniform(-np.pi / 2 + 0.01, np.pi / 2 - 0.01, n)
    roll = RNG.uniform(-np.pi + 0.01, np.pi - 0.01, n)
    yaw = RNG.uniform(-np.pi + 0.01, np.pi - 0.01, n)
    return pitch, roll, yaw


def test_angles_round_trip_and_orthonormal():
    for p, r, y in zip(*_random_angles(300)):
        R = rotation_from_angles(p, r, y)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert abs(np.linalg.det(R) - 1.0) < 1e-12
        p2, r2, y2 = angles_from_rotation(R)
        assert abs(p2 - p) < 1e-9
        assert abs(np.angle(np.exp(1j * (r2 - r)))) < 1e-9
        assert abs(np.angle(np.exp(1j * (y2 - y)))) < 1e-9
        # World up in camera coordinates, closed form of geometry.md §1.
        a = world_up_in_camera(R)
        np.testing.assert_allclose(
            a, [-np.sin(r) * np.cos(p), -np.cos(r) * np.cos(p), np.sin(p)], atol=1e-12)


def test_angle_semantics():
    # yaw 0 looks along +Y, yaw +90° along +X; pitch +30° looks up.
    np.testing.assert_allclose(rotation_from_angles(0, 0, 0)[2], [0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(rotation_from_angles(0, 0, np.pi / 2)[2], [1, 0, 0], atol=1e-15)
    np.testing.assert_allclose(rotation_from_angles(np.radians(30), 0, 0)[2],
                               [0, np.cos(np.radians(30)), 0.5], atol=1e-15)
    # Upright camera: image y (down) is world -Z, image x is world +X when looking along +Y.
    R = rotation_from_angles(0, 0, 0)
    np.testing.assert_allclose(R, [[1, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-15)
    # Positive roll: the right side dips, so camera x gets a negative world Z component.
    R = rotation_from_angles(0, np.radians(10), 0)
    assert R[0, 2] < 0 and abs(R[0, 2] + np.sin(np.radians(10))) < 1e-15


def test_from_angles_properties():
    cam = Camera.from_angles(320, 240, 55.0, -20.0, 7.0, 130.0, position=(1, 2, 3))
    assert abs(cam.vfov_deg - 55.0) < 1e-12
    assert abs(cam.pitch_deg + 20.0) < 1e-12
    assert abs(cam.roll_deg - 7.0) < 1e-12
    assert abs(cam.yaw_deg - 130.0) < 1e-12
    np.testing.assert_allclose(cam.principal_point, [159.5, 119.5])
    np.testing.assert_allclose(cam.t, -cam.R @ np.array([1.0, 2, 3]))
    cam2 = Camera.from_dict(cam.to_dict())
    np.testing.assert_array_equal(cam2.K, cam.K)
    np.testing.assert_array_equal(cam2.R, cam.R)
    np.testing.assert_array_equal(cam2.position, cam.position)


def test_look_at_centres_target():
    for _ in range(100):
        pos = RNG.uniform(-5, 5, 3)
        target = RNG.uniform(-5, 5, 3)
        roll = RNG.uniform(-60, 60)
        cam = Camera.look_at(200, 150, 45.0, pos, target, roll_deg=roll)
        uv, z = cam.project(target)
        np.testing.assert_allclose(uv, cam.principal_point, atol=1e-9)
        assert abs(z - np.linalg.norm(target - pos)) < 1e-9
        assert abs(cam.roll_deg - roll) < 1e-9
    with pytest.raises(ValueError):
        Camera.look_at(10, 10, 45.0, (1, 1, 1), (1, 1, 1))


@pytest.mark.parametrize("vfov", [10.0, 45.0, 90.0, 150.0])
def test_intrinsics_vs_vfov(vfov):
    H = 240
    f = focal_from_vfov(H, np.radians(vfov))
    assert abs(f - H / (2 * np.tan(np.radians(vfov) / 2))) < 1e-9
    assert abs(np.degrees(vfov_from_focal(H, f)) - vfov) < 1e-12
    K = intrinsics(320, H, np.radians(vfov))
    np.testing.assert_allclose(K, [[f, 0, 159.5], [0, f, 119.5], [0, 0, 1]])
    # The top and bottom pixel *edges* (v = -1/2 and H - 1/2) subtend exactly vfov.
    cam = Camera(320, H, K, rotation_from_angles(0, 0, 0))
    r = cam.rays(np.array([159.5, 159.5]), np.array([-0.5, H - 0.5]), world=False)
    cosang = r[0] @ r[1] / np.linalg.norm(r[0]) / np.linalg.norm(r[1])
    assert abs(np.degrees(np.arccos(cosang)) - vfov) < 1e-9


def test_rays_depth_and_projection():
    cam = Camera.from_angles(64, 48, 50.0, -25.0, 8.0, 33.0, position=(0.3, -4.0, 2.0))
    u, v = cam.pixel_grid()
    assert u.shape == (48, 64) and u[0, 5] == 5 and v[7, 0] == 7
    r = cam.rays()
    rc = cam.rays(world=False)
    np.testing.assert_allclose(rc[..., 2], 1.0, atol=1e-15)
    d = RNG.uniform(0.5, 20.0, size=(48, 64))
    P = cam.position + d[..., None] * r
    uv, z = cam.project(P)
    np.testing.assert_allclose(z, d, rtol=1e-12)
    np.testing.assert_allclose(uv[..., 0], u, atol=1e-9)
    np.testing.assert_allclose(uv[..., 1], v, atol=1e-9)
    # Behind the camera: no image.
    uv_b, z_b = cam.project(cam.position - r[0, 0])
    assert z_b < 0 and np.isnan(uv_b).all()


def _scene_points(n=200):
    return np.c_[RNG.uniform(-1, 1, n), RNG.uniform(-1, 1, n), RNG.uniform(0, 1.5, n)]


def test_crop_shifts_pixels():
    cam = Camera.from_angles(128, 96, 50.0, -30.0, 5.0, 20.0, position=(0.5, -3.5, 2.2))
    x0, y0 = 17, 9
    cc = cam.cropped(x0, y0, 64, 50)
    assert (cc.width, cc.height) == (64, 50)
    np.testing.assert_allclose(cc.principal_point, cam.principal_point - [x0, y0])
    X = _scene_points()
    uv, z = cam.project(X)
    uvc, zc = cc.project(X)
    np.testing.assert_allclose(uvc, uv - [x0, y0], atol=1e-9)
    np.testing.assert_allclose(zc, z, rtol=1e-14)
    # Fields of the cropped camera = crop of the fields.
    pf, pfc = perspective_fields(cam), perspective_fields(cc)
    sl = np.s_[y0:y0 + 50, x0:x0 + 64]
    np.testing.assert_allclose(pfc.latitude, pf.latitude[sl], atol=1e-12)
    np.testing.assert_allclose(pfc.up_x, pf.up_x[sl], atol=1e-12)
    np.testing.assert_allclose(pfc.up_y, pf.up_y[sl], atol=1e-12)


@pytest.mark.parametrize("s", [0.5, 2.0, 0.25])
def test_resize_maps_pixels(s):
    cam = Camera.from_angles(128, 96, 50.0, -30.0, 5.0, 20.0, position=(0.5, -3.5, 2.2))
    cr = cam.resized(s)
    assert (cr.width, cr.height) == (round(128 * s), round(96 * s))
    assert abs(cr.f - s * cam.f) < 1e-9
    assert abs(cr.vfov_deg - cam.vfov_deg) < 1e-9
    X = _scene_points()
    uv, _ = cam.project(X)
    uvr, _ = cr.project(X)
    np.testing.assert_allclose(uvr, (uv + 0.5) * s - 0.5, atol=1e-9)
    # Latitude and U unchanged at corresponding rays.
    from orgdata.geometry.fields import latitude_at, up_at
    u, v = cam.pixel_grid()
    ur, vr = (u + 0.5) * s - 0.5, (v + 0.5) * s - 0.5
    np.testing.assert_allclose(latitude_at(cr.K, cr.R, ur, vr), latitude_at(cam.K, cam.R, u, v),
                               atol=1e-12)
    ux, uy, _ = up_at(cam.K, cam.R, u, v)
    uxr, uyr, _ = up_at(cr.K, cr.R, ur, vr)
    np.testing.assert_allclose(uxr, ux, atol=1e-12)
    np.testing.assert_allclose(uyr, uy, atol=1e-12)


def test_flip_mirrors():
    cam = Camera.from_angles(128, 96, 50.0, -30.0, 12.0, 40.0, position=(0.5, -3.5, 2.2))
    fl = cam.flipped()
    assert abs(np.linalg.det(fl.R) - 1.0) < 1e-12
    np.testing.assert_allclose(fl.R @ fl.R.T, np.eye(3), atol=1e-12)
    assert abs(fl.roll_deg + 12.0) < 1e-9
    assert abs(fl.yaw_deg + 40.0) < 1e-9
    assert abs(fl.pitch_deg + 30.0) < 1e-9
    assert abs(fl.vfov_deg - cam.vfov_deg) < 1e-12
    # The mirrored world (x -> -x) seen by the flipped camera is the mirrored image.
    X = _scene_points()
    uv, z = cam.project(X)
    uvf, zf = fl.project(X * [-1, 1, 1])
    np.testing.assert_allclose(uvf[:, 0], cam.width - 1 - uv[:, 0], atol=1e-9)
    np.testing.assert_allclose(uvf[:, 1], uv[:, 1], atol=1e-9)
    np.testing.assert_allclose(zf, z, rtol=1e-12)
    # Fields mirror, with U_x negated.
    pf, pff = perspective_fields(cam), perspective_fields(fl)
    np.testing.assert_allclose(pff.latitude, pf.latitude[:, ::-1], atol=1e-12)
    np.testing.assert_allclose(pff.up_x, -pf.up_x[:, ::-1], atol=1e-12)
    np.testing.assert_allclose(pff.up_y, pf.up_y[:, ::-1], atol=1e-12)
    # Off-centre principal point mirrors to W-1-cx.
    cc = cam.cropped(3, 0, 100, 96).flipped()
    assert abs(cc.principal_point[0] - (100 - 1 - (cam.principal_point[0] - 3))) < 1e-12


def test_image_bbox_px_holds_every_projected_point():
    """``image_bbox_px``: the pixel rectangle of a point set's image (2 px margin, clipped),
    None when a point is behind the camera."""
    from orgdata.geometry.camera import image_bbox_px

    cam = Camera.look_at(120, 90, 50.0, position=(0.0, -4.0, 1.0), target=(0.0, 0.0, 0.5))
    rng = np.random.default_rng(0)
    P = rng.uniform(-0.3, 0.3, (500, 3)) + [0.0, 0.0, 0.5]
    uv, _ = cam.project(P)
    x0, y0, x1, y1 = image_bbox_px(cam, P, margin_px=0)
    px = np.floor(uv + 0.5).astype(int)  # the pixel whose square holds each image point
    assert (px[:, 0] >= x0).all() and (px[:, 0] < x1).all() and (px[:, 1] >= y0).all() and (px[:, 1] < y1).all()
    assert px[:, 0].min() == x0 and px[:, 0].max() == x1 - 1 and px[:, 1].min() == y0 and px[:, 1].max() == y1 - 1
    assert image_bbox_px(cam, P, margin_px=2) == (x0 - 2, y0 - 2, x1 + 2, y1 + 2)
    behind = np.vstack([P, [[0.0, -6.0, 1.0]]])  # one point behind the camera
    assert image_bbox_px(cam, behind) is None
    huge = np.array([[-50.0, 10.0, -50.0], [50.0, 10.0, 50.0]])  # in front, far outside the frame
    assert image_bbox_px(cam, huge) == (0, 0, 120, 90)
