"""Camera recovery from perspective fields (geometry.md §6): accuracy targets of issue 6."""
import numpy as np
import pytest

from orgdata.geometry import recover as rc
from orgdata.geometry.camera import Camera
from orgdata.geometry.fields import perspective_fields
from orgdata.geometry.recover import field_residual, recover_camera


def _cameras(n, seed, size):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        yield Camera.from_angles(size, size, rng.uniform(25, 100), rng.uniform(-80, 60),
                                 rng.uniform(-40, 40), rng.uniform(0, 360)), rng


def _noisy(pf, rng, lat_deg=1.0, up_deg=3.0):
    lat = pf.latitude + np.radians(lat_deg) * rng.standard_normal(pf.latitude.shape)
    ang = pf.up_angle + np.radians(up_deg) * rng.standard_normal(pf.latitude.shape)
    return lat, np.cos(ang), np.sin(ang)


def _err(fit, cam):
    d_roll = (fit.roll_deg - cam.roll_deg + 180) % 360 - 180
    return np.abs([fit.vfov_deg - cam.vfov_deg, fit.pitch_deg - cam.pitch_deg, d_roll])


def _disc(size, rng, r_frac=(1 / 8, 1 / 4)):
    yy, xx = np.mgrid[:size, :size]
    cy, cx = rng.integers(size // 5, size - size // 5, 2)
    r = rng.integers(int(size * r_frac[0]), int(size * r_frac[1]))
    return (yy - cy) ** 2 + (xx - cx) ** 2 < r ** 2


def test_fast_exact_fields_many_cameras():
    worst = 0.0
    for cam, _ in _cameras(25, 0, 256):
        pf = perspective_fields(cam)
        fit = recover_camera(pf.latitude, pf.up_x, pf.up_y)
        worst = max(worst, _err(fit, cam).max())
        assert fit.residual_deg < 0.05
    assert worst <= 0.05


def test_fast_noisy_fields_with_masks():
    worst_full = worst_mask = 0.0
    for cam, rng in _cameras(20, 1, 256):
        pf = perspective_fields(cam)
        lat, ux, uy = _noisy(pf, rng)
        worst_full = max(worst_full, _err(recover_camera(lat, ux, uy), cam).max())
        # object-sized masks, as rendered (spec fill 0.6-0.9 of the image side)
        m = _disc(256, rng, (0.3, 0.45))
        worst_mask = max(worst_mask, _err(recover_camera(lat, ux, uy, mask=m), cam).max())
        m = _disc(256, rng)  # small masks: 3-20 % of the image
        # the exact field restricted to the mask is recovered as precisely as the full one
        assert _err(recover_camera(pf.latitude, pf.up_x, pf.up_y, mask=m), cam).max() <= 0.05
    assert worst_full <= 0.3
    assert worst_mask <= 0.3


def test_fast_at_512_with_principal_point_and_vanishing_point_in_view():
    # Off-centre principal point (a crop) and a steep look-down: the nadir is in the image.
    cam = Camera.from_angles(512, 512, 70.0, -75.0, 12.0, 0.0, principal_point=(300.0, 230.0))
    pf = perspective_fields(cam)
    assert pf.singular.any()
    fit = recover_camera(pf.latitude, pf.up_x, pf.up_y, principal_point=(300.0, 230.0))
    assert _err(fit, cam).max() <= 0.05
    rng = np.random.default_rng(5)
    lat, ux, uy = _noisy(pf, rng)
    fit = recover_camera(lat, ux, uy, principal_point=(300.0, 230.0))
    assert _err(fit, cam).max() <= 0.3
    # K and R of the fit reproduce the camera's fields (R up to yaw)
    assert np.allclose(fit.K, cam.K, atol=0.5)
    assert np.allclose(fit.R[:, 2], cam.R[:, 2], atol=1e-3)
    lat_l1, up_l1 = field_residual(pf.latitude, pf.up_x, pf.up_y, fit.camera(yaw_deg=77.0))
    assert lat_l1 < 0.01 and up_l1 < 0.05


@pytest.mark.parametrize("pitch", [-40.0, 0.0, 30.0])
def test_grid_reference_matches(pitch):
    cam = Camera.from_angles(64, 64, 50.0, pitch, -9.0, 0.0)
    pf = perspective_fields(cam)
    rng = np.random.default_rng(2)
    m = _disc(64, rng) | (np.arange(64)[:, None] > 40)
    g = recover_camera(pf.latitude, pf.up_x, pf.up_y, mask=m, method="grid")
    assert _err(g, cam).max() <= 0.05
    f = recover_camera(pf.latitude, pf.up_x, pf.up_y, mask=m, method="fast")
    assert np.abs(np.array([g.vfov_deg, g.pitch_deg, g.roll_deg])
                  - [f.vfov_deg, f.pitch_deg, f.roll_deg]).max() <= 0.05


def test_batched_objective_matches_closed_form_fields():
    cam = Camera.from_angles(40, 30, 60.0, -20.0, 5.0, 0.0)
    pf = perspective_fields(cam)
    lat, ux, uy, idx = rc._prepare(pf.latitude, pf.up_x, pf.up_y, None)
    s = rc._take(lat, ux, uy, idx)
    pp = (19.5, 14.5)
    for cand in [(55.0, -18.0, 3.0), (60.0, -20.0, 5.0), (80.0, 10.0, -30.0)]:
        one = rc._objective(s, 40, 30, cand, pp)
        many = rc._batch_objective(s, 40, 30, pp, cand[0], np.array([cand[1]]), np.array([cand[2]]))
        assert abs(one - many[0]) < 1e-12


def test_bad_inputs():
    z = np.zeros((8, 8))
    with pytest.raises(ValueError, match="must be equal"):
        recover_camera(z, z[:4], z)
    with pytest.raises(ValueError, match="valid pixels"):
        recover_camera(np.full((8, 8), np.nan), z, z)
    with pytest.raises(ValueError, match="method"):
        recover_camera(z, z, -np.ones((8, 8)), method="magic")


def test_fields_after_stored_format_round_trip():
    from orgdata.dataset.format import LABEL_CHANNELS, decode_labels, encode_labels

    for cam, _ in _cameras(4, 7, 256):
        pf = perspective_fields(cam)
        labels = {k: np.zeros((256, 256)) for k in LABEL_CHANNELS}
        labels.update(latitude=pf.latitude, up_x=pf.up_x, up_y=pf.up_y)
        back = decode_labels(encode_labels(labels, full=True))  # the full layout (prediction files)
        fit = recover_camera(back["latitude"], back["up_x"], back["up_y"])
        assert _err(fit, cam).max() <= 0.05
