"""Exact augmentations (geometry.md §7) checked against labels re-traced under the transformed camera."""
import subprocess
import sys

import numpy as np
import pytest

from orgdata.geometry.camera import Camera
from orgdata.geometry.fields import perspective_fields
from orgdata.geometry.tracer import Tracer
from orgdata.model._testdata import procedural_mesh
from orgdata.model.augment import (AugmentConfig, View, augment, color_jitter, crop, flip, inscribed_square,
                                   resize, rotate)
from orgdata.model.targets import decode_outputs, encode_targets

N = 96


def _view(tracer, cam):
    tr = tracer.trace(cam)
    pf = perspective_fields(cam)
    rgba = np.zeros((cam.height, cam.width, 4), np.uint8)
    rgba[..., 3] = tr.mask * 255
    rgba[..., 0] = np.arange(cam.width)[None] % 256  # a ramp, to see flips
    return View(rgba, tr.ph_front_px, tr.ph_back_px, tr.mask, cam, pf.latitude, pf.up_x, pf.up_y)


@pytest.fixture(scope="module")
def scene():
    mesh = procedural_mesh("augment-obj-3")
    cam = Camera.look_at(N, N, 50.0, (0.9, -1.1, 0.8), (0.02, 0.0, 0.22), roll_deg=7.0)
    tracer = Tracer(mesh.triangles)
    return mesh, tracer, cam, _view(tracer, cam)


def _agree(a: View, b: View, mask_tol=0.0):
    """Mask agreement share and max |ph| difference on the common object pixels."""
    disagree = np.mean(a.mask != b.mask)
    assert disagree <= mask_tol, disagree
    both = a.mask & b.mask
    assert both.sum() > 200
    for k in ("ph_front_px", "ph_back_px"):
        d = np.abs(getattr(a, k)[both] - getattr(b, k)[both])
        assert d.max() < 1e-6 * N, (k, d.max())
    assert np.isnan(a.ph_front_px[~a.mask]).all()


def test_flip_matches_mirrored_scene(scene):
    mesh, tracer, cam, v = scene
    f = flip(v)
    # Camera.flipped() sees the world mirrored in x: trace the mirrored mesh.
    tris = mesh.triangles.copy()
    tris[..., 0] *= -1
    ref = _view(Tracer(tris), cam.flipped())
    _agree(f, ref, mask_tol=2e-3)
    assert np.array_equal(f.rgba[:, :, 0], v.rgba[:, ::-1, 0])
    # Map rule (mirror, negate up_x) == closed form of the flipped camera.
    lat, ux, uy = f.fields(recompute=False)
    pf = perspective_fields(cam.flipped())
    np.testing.assert_allclose(lat, pf.latitude, atol=1e-12)
    np.testing.assert_allclose(ux, pf.up_x, atol=1e-12)
    np.testing.assert_allclose(uy, pf.up_y, atol=1e-12)
    assert abs(cam.flipped().roll_deg + cam.roll_deg) < 1e-9


def test_crop_carries_principal_point(scene):
    _, tracer, cam, v = scene
    c = crop(v, 11, 7, 60, 70)
    assert c.mask.shape == (70, 60)
    np.testing.assert_allclose(c.camera.principal_point, cam.principal_point - [11, 7])
    _agree(c, _view(tracer, c.camera), mask_tol=0.0)
    lat, ux, uy = c.fields(recompute=True)
    np.testing.assert_allclose(lat, v.latitude[7:77, 11:71], atol=1e-12)
    np.testing.assert_allclose(ux, v.up_x[7:77, 11:71], atol=1e-12)
    with pytest.raises(ValueError, match="outside"):
        crop(v, 50, 0, 60, 10)


def test_resize_by_one_third_is_exact(scene):
    # s = 1/3: output centre u' maps to u = 3u' + 1, an input pixel centre.
    _, tracer, cam, v = scene
    r = resize(v, 1 / 3)
    assert r.mask.shape == (32, 32) and r.camera.width == 32
    ref = _view(tracer, r.camera)
    _agree(r, ref, mask_tol=0.0)
    np.testing.assert_allclose(r.ph_front_px[r.mask], v.ph_front_px[1::3, 1::3][r.mask] / 3, rtol=1e-6)
    lat, ux, uy = r.fields()
    np.testing.assert_allclose(lat, v.latitude[1::3, 1::3], atol=1e-12)
    np.testing.assert_allclose(uy, v.up_y[1::3, 1::3], atol=1e-12)


def test_resize_general_scale_close(scene):
    _, tracer, cam, v = scene
    r = resize(v, 64 / 96)
    ref = _view(tracer, r.camera)
    assert np.mean(r.mask != ref.mask) < 0.03
    inner = r.mask & ref.mask
    rel = np.abs(r.ph_front_px - ref.ph_front_px)[inner] / 64
    assert np.median(rel) < 5e-3 and np.percentile(rel, 90) < 2e-2


def test_random_pipeline_against_retrace(scene):
    _, tracer, cam, v = scene
    rng = np.random.default_rng(5)
    for _ in range(4):
        a, rgb = augment(v, 48, rng, AugmentConfig(flip_p=0.0, crop_scale=(0.6, 0.9)))
        assert a.mask.shape == (48, 48) and rgb.shape == (4, 48, 48)
        ref = _view(tracer, a.camera)
        assert np.mean(a.mask != ref.mask) < 0.04
        inner = a.mask & ref.mask
        rel = np.abs(a.ph_front_px - ref.ph_front_px)[inner] / 48
        assert np.median(rel) < 1e-2
        # Fields at the output pixels against the geometry of the *source* camera: the
        # augmented pixel's ray hits the world point P (re-traced); its latitude is the
        # elevation of P seen from the (unchanged) camera centre, and its up vector the image
        # direction of the world vertical at P in the source image (crop + resize is a
        # translation and an isotropic scale, which keep directions).
        tr = tracer.trace(a.camera)
        P = tr.point_front[tr.mask]
        d = P - cam.position
        lat_true = np.arcsin(d[:, 2] / np.linalg.norm(d, axis=1))
        Xc = d @ cam.R.T
        dz = cam.R @ np.array([0.0, 0.0, 1.0])  # d(X_cam)/d(world z)
        f = cam.K[0, 0]
        du = f * (dz[0] * Xc[:, 2] - Xc[:, 0] * dz[2]) / Xc[:, 2] ** 2
        dv = f * (dz[1] * Xc[:, 2] - Xc[:, 1] * dz[2]) / Xc[:, 2] ** 2
        n = np.hypot(du, dv)
        lat, ux, uy = a.fields()
        np.testing.assert_allclose(lat[tr.mask], lat_true, atol=1e-9)
        np.testing.assert_allclose(ux[tr.mask], du / n, atol=1e-9)
        np.testing.assert_allclose(uy[tr.mask], dv / n, atol=1e-9)


def test_rotated_camera_is_a_roll_about_the_principal_point():
    # centred principal point: turning the picture by a is the camera rolled by a
    c = Camera.from_angles(64, 48, 55.0, -25.0, 6.0, 30.0)
    r = c.rotated(13.0)
    ref = Camera.from_angles(64, 48, 55.0, -25.0, 19.0, 30.0)
    np.testing.assert_allclose(r.R, ref.R, atol=1e-12)
    np.testing.assert_allclose(r.K, ref.K, atol=1e-12)
    # any principal point and centre: every world point's image turns about the centre
    c = Camera.look_at(64, 48, 50.0, (1.0, -2.0, 1.2), (0.1, 0.0, 0.3), roll_deg=4.0).cropped(5, 3, 50, 40)
    o = np.array([20.0, 17.0])
    r = c.rotated(-31.0, centre=o)
    X = np.random.default_rng(1).uniform(-0.4, 0.4, (50, 3)) + [0.1, 0.0, 0.3]
    a = np.radians(-31.0)
    Q = np.array([[np.cos(a), np.sin(a)], [-np.sin(a), np.cos(a)]])
    (u, z), (u2, z2) = c.project(X), r.project(X)
    assert np.isfinite(u).all()
    np.testing.assert_allclose(u2, (u - o) @ Q.T + o, atol=1e-9)
    np.testing.assert_allclose(z2, z, atol=1e-12)
    assert r.vfov_deg == pytest.approx(c.vfov_deg)


@pytest.mark.parametrize("k", [1, -1, 2])
def test_rotate_by_quarter_turns_matches_retrace(scene, k):
    # a quarter turn maps pixel centres onto pixel centres: nearest sampling is exact
    _, tracer, cam, v = scene
    opaque = View(np.concatenate([v.rgba[..., :3], np.full_like(v.rgba[..., :1], 255)], -1), v.ph_front_px,
                  v.ph_back_px, v.mask, cam, v.latitude, v.up_x, v.up_y)
    r = rotate(opaque, 90.0 * k)
    assert np.array_equal(r.rgba, np.rot90(opaque.rgba, k))
    assert np.array_equal(r.mask, np.rot90(v.mask, k))
    ref = _view(tracer, r.camera)
    _agree(r, ref, mask_tol=2e-3)
    # stored fields turned with the picture == closed form of the rotated camera
    lat, ux, uy = r.fields(recompute=False)
    pf = perspective_fields(r.camera)
    np.testing.assert_allclose(lat, pf.latitude, atol=1e-12)
    np.testing.assert_allclose(ux, pf.up_x, atol=1e-12)
    np.testing.assert_allclose(uy, pf.up_y, atol=1e-12)
    assert r.camera.roll_deg == pytest.approx(((cam.roll_deg + 90.0 * k + 180) % 360) - 180)


def test_rotate_general_angle_against_retrace(scene):
    _, tracer, cam, v = scene
    r = rotate(v, 17.0)
    ref = _view(tracer, r.camera)
    assert np.mean(r.mask != ref.mask) < 0.03
    inner = r.mask & ref.mask
    rel = np.abs(r.ph_front_px - ref.ph_front_px)[inner] / N
    assert np.median(rel) < 5e-3 and np.percentile(rel, 90) < 2e-2
    # pixels from outside the source are empty
    assert r.rgba[0, 0, 3] == 0 and not r.mask[0, 0] and np.isnan(r.ph_front_px[0, 0])


def test_rotated_augment_crops_inside_the_picture(scene):
    _, tracer, cam, v = scene
    full = View(np.full_like(v.rgba, 255), v.ph_front_px, v.ph_back_px, v.mask, cam)
    rng = np.random.default_rng(3)
    rolls = []
    for _ in range(12):
        a, planes = augment(full, 40, rng, AugmentConfig(crop_scale=(1.0, 1.0), rotate_deg=30.0))
        assert (planes[3] > 0.99).all()  # no empty wedge from outside the source
        ref = _view(tracer, a.camera)
        assert np.mean(a.mask != ref.mask) < 0.05
        rolls.append(a.camera.roll_deg)
    assert np.ptp(rolls) > 20.0  # the rotation is drawn, not fixed
    assert inscribed_square(100, 60, 0.0) == 60
    assert inscribed_square(64, 64, 45.0) == int(64 / np.sqrt(2))


def test_color_jitter_changes_only_colour():
    rng = np.random.default_rng(0)
    rgb = rng.uniform(0.2, 0.8, (3, 16, 16)).astype(np.float32)
    out = color_jitter(rgb, rng, 0.3, 0.3, 0.3)
    assert out.shape == rgb.shape and out.min() >= 0 and out.max() <= 1
    assert np.abs(out - rgb).mean() > 1e-3
    np.testing.assert_allclose(color_jitter(rgb, rng, 0, 0, 0), rgb, atol=1e-6)


def test_target_encodings_numbers():
    lat = np.array([[0.0, np.pi / 2, -np.pi / 4]])
    ux = np.array([[0.0, 1.0, np.nan]])
    uy = np.array([[-1.0, 0.0, np.nan]])
    ph = np.array([[32.0, np.nan, 8.0]])
    mask = np.array([[1.0, 0.0, 1.0]])
    t, valid = encode_targets(ph, ph, lat, ux, uy, mask, height=64)
    np.testing.assert_allclose(t[:, 0, 0], [0.5, 0.5, 0.5, -1.0, 0.0], atol=1e-7)  # upright: θ=-π/2
    np.testing.assert_allclose(t[2, 0], [0.5, 1.0, 0.25])
    assert valid[:, 0, 1].tolist() == [False, False, True, True, True]
    assert valid[:, 0, 2].tolist() == [True, True, True, False, False]
    dec = decode_outputs(t * 2, height=64)  # (sin, cos) renormalised
    np.testing.assert_allclose(dec["up_y"][0, 0], -1.0)
    np.testing.assert_allclose(dec["ph_front"][0, 0], 64.0)


def test_orgdata_imports_without_torch():
    code = ("import sys, orgdata, orgdata.cli, orgdata.cli.train, orgdata.cli.predict, "
            "orgdata.model.targets, orgdata.model.augment; "
            "assert 'torch' not in sys.modules, 'torch imported'")
    subprocess.run([sys.executable, "-c", code], check=True)
