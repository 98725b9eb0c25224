"""The traced contact-shadow matte (orgdata.geometry.ground_shadow) against shadows whose shape
and mass follow from geometry: a horizontal disk above the ground under a uniform sky, a sun, a
small point light and a map with one bright pixel."""
from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("embreex")

from orgdata.geometry.camera import Camera  # noqa: E402
from orgdata.geometry.ground_shadow import EnvironmentLight, contact_shadow  # noqa: E402
from orgdata.geometry.sampler import LightSample  # noqa: E402
from orgdata.geometry.tracer import Tracer  # noqa: E402

R, Z0 = 0.5, 1.0  # the disk's radius and height
N = 128
CAM_Z, VFOV = 20.0, 12.0  # nearly straight down from high up: a pixel is a square of the ground
DARK = EnvironmentLight(None, 0.0)


def _disk(radius=R, z0=Z0, centre=(0.0, 0.0), n=96):
    a = np.linspace(0, 2 * np.pi, n + 1)[:-1]
    rim = np.stack([centre[0] + radius * np.cos(a), centre[1] + radius * np.sin(a), np.full(n, z0)], 1)
    c = np.array([centre[0], centre[1], z0])
    return np.stack([np.broadcast_to(c, (n, 3)), rim, np.roll(rim, -1, 0)], 1)


@pytest.fixture(scope="module")
def disk():
    return Tracer(_disk())


def _camera(n=N):
    return Camera.look_at(n, n, VFOV, (0.0, -1e-3, CAM_Z), (0.0, 0.0, 0.0))


def _ground(cam):
    """(H, W, 2) ground x/y of each pixel centre and the ground area of a pixel (m²)."""
    u, v = cam.pixel_grid()
    d = cam.rays(u, v)
    t = -cam.position[2] / d[..., 2]
    g = cam.position + t[..., None] * d
    px = 2 * CAM_Z * np.tan(np.radians(VFOV) / 2) / cam.height
    return g[..., :2], px * px


def _sun(to_light, strength=2.0):
    L = np.asarray(to_light, dtype=np.float64) / np.linalg.norm(to_light)
    return LightSample("SUN", tuple(5 * L), tuple(-L), strength, 0.0)


def test_uniform_sky_under_a_disk_is_its_view_factor(disk):
    """Under a uniform sky the point below the disk's centre loses the disk's view factor
    R² / (R² + z0²) of its irradiance; far from the disk nothing is lost."""
    cam = _camera()
    s = contact_shadow(disk, cam, [], EnvironmentLight(None, 0.8), scale=1.0, rays=1024)
    g, _ = _ground(cam)
    rho = np.hypot(g[..., 0], g[..., 1])
    centre = s[rho < 0.03]
    expected = R * R / (R * R + Z0 * Z0)
    assert abs(centre.mean() - expected) < 0.02, (centre.mean(), expected)
    # half a radius out, the view factor of the disk is still known in closed form
    r1 = 0.25
    vf = 0.5 * (1 - (Z0 * Z0 + r1 * r1 - R * R) / np.sqrt((Z0 * Z0 + r1 * r1 + R * R) ** 2 - 4 * r1 * r1 * R * R))
    ring = s[np.abs(rho - r1) < 0.015]
    assert abs(ring.mean() - vf) < 0.03, (ring.mean(), vf)


def test_sun_shadow_is_the_disk_cast_along_the_sun(disk):
    """A sun at 50° elevation: the shadow is the disk moved by z0 / tan(elevation) away from
    the sun, of the disk's own area (its mass), hard-edged."""
    cam = _camera()
    az, el = np.radians(30.0), np.radians(50.0)
    to = np.array([np.cos(el) * np.sin(az), np.cos(el) * np.cos(az), np.sin(el)])
    s = contact_shadow(disk, cam, [_sun(to)], DARK, scale=1.0)
    g, area = _ground(cam)
    centre = -to[:2] * Z0 / to[2]
    inside = np.hypot(*(g - centre).transpose(2, 0, 1)) < R - 0.04
    outside = np.hypot(*(g - centre).transpose(2, 0, 1)) > R + 0.04
    assert s[inside].min() > 0.99 and s[outside].max() < 0.01
    assert abs(s.sum() * area / (np.pi * R * R) - 1) < 0.03


def test_point_light_umbra_and_penumbra_follow_similar_triangles(disk):
    """A spherical light of radius r straight above at height zL: full shadow inside
    (R zL − r z0) / (zL − z0), none beyond (R zL + r z0) / (zL − z0), half at R zL / (zL − z0);
    the shadow mass is the area of the disk's central projection, π (R zL / (zL − z0))²."""
    zl, r = 3.0, 0.3
    cam = _camera()
    light = LightSample("POINT", (0.0, 0.0, zl), (0.0, 0.0, -1.0), 500.0, r)
    s = contact_shadow(disk, cam, [light], DARK, scale=1.0, light_rays=256)
    g, area = _ground(cam)
    rho = np.hypot(g[..., 0], g[..., 1])
    umbra, mid, outer = ((R * zl - r * Z0) / (zl - Z0), R * zl / (zl - Z0), (R * zl + r * Z0) / (zl - Z0))
    assert s[rho < umbra - 0.03].min() > 0.97
    assert s[rho > outer + 0.03].max() < 0.03
    assert abs(s[np.abs(rho - mid) < 0.02].mean() - 0.5) < 0.1
    assert abs(s.sum() * area / (np.pi * mid * mid) - 1) < 0.05


def test_map_light_comes_from_its_direction_turned_by_the_rotation():
    """A map black but for one bright pixel: the shadow of a small disk falls opposite that
    pixel's direction (Cycles' equirectangular u = ½ − φ/2π, v up from the nadir), turned by
    the map's rotation about Z."""
    tr = Tracer(_disk(radius=0.15, z0=0.6))
    h, w = 64, 128
    img = np.zeros((h, w, 3), np.float32)
    i, j = 16, 40  # row from the top (polar angle), column (u)
    img[i, j] = 1000.0
    polar = np.pi * (i + 0.5) / h
    phi = np.pi * (1 - 2 * (j + 0.5) / w)
    cam = _camera()
    g, _ = _ground(cam)
    for rot in (0.0, 70.0):
        a = -np.radians(rot)
        phw = phi + a  # world direction = R_z(−rotation) · map direction
        to = np.array([np.sin(polar) * np.cos(phw), np.sin(polar) * np.sin(phw), np.cos(polar)])
        s = contact_shadow(tr, cam, [], EnvironmentLight(img, 1.0, rot), scale=1.0, rays=64)
        centre = -to[:2] * 0.6 / to[2]
        got = (g * s[..., None]).sum((0, 1)) / s.sum()
        assert np.linalg.norm(got - centre) < 0.03, (rot, got, centre)
        assert s.max() > 0.95


def test_nothing_occludes_nothing_is_shadowed(disk):
    """No light, a light under the disk's height pointing away, the sky's pixels, ground far
    from the object: zero shadow everywhere it cannot be."""
    cam = _camera()
    assert not contact_shadow(disk, cam, [], DARK).any()
    far = Tracer(_disk(centre=(60.0, 0.0)))  # the disk 60 m away: out of view
    assert not contact_shadow(far, cam, [_sun((0, 0, 1))], EnvironmentLight(None, 1.0)).any()
    sky = Camera.look_at(64, 64, 40.0, (0.0, -6.0, 1.0), (0.0, 0.0, 4.0))  # looks up: half the rays miss the ground
    s = contact_shadow(disk, sky, [_sun((0.2, 0.1, 1))], EnvironmentLight(None, 1.0), scale=1.0)
    d = sky.rays()
    assert not s[d[..., 2] >= 0].any()


def test_covered_pixels_and_determinism(disk):
    """Pixels the object covers entirely (and their neighbours) are left at 0 with ``alpha``;
    every other pixel is unchanged. The same view gives the same matte, bit for bit; another
    seed a different but close one."""
    cam = _camera(64)
    env = EnvironmentLight(None, 1.0)
    lights = [_sun((0.3, 0.2, 1.0)), LightSample("AREA", (1.0, -1.0, 3.0), (-1.0, 1.0, -3.0), 300.0, 0.5)]
    a = contact_shadow(disk, cam, lights, env, scale=0.5)
    b = contact_shadow(disk, cam, lights, env, scale=0.5)
    assert np.array_equal(a, b)
    c = contact_shadow(disk, cam, lights, env, scale=0.5, seed=123)
    assert not np.array_equal(a, c) and np.abs(a - c).mean() < 0.01
    alpha = np.zeros((64, 64), np.float32)
    alpha[16:48, 16:48] = 1.0
    m = contact_shadow(disk, cam, lights, env, scale=0.5, alpha=alpha)
    assert np.array_equal(m * (1 - alpha), a * (1 - alpha))
    assert not m[20:44, 20:44].any() and a[20:44, 20:44].any()
