"""orgdata.geometry.coverage: the exact filtered coverage of the object's rim, against analytic
answers, and the guard that keeps a renderer's alpha where the surface is not opaque."""
from __future__ import annotations

import numpy as np
import pytest

from orgdata.geometry.camera import Camera
from orgdata.geometry.coverage import (blackman_harris, exact_rim_alpha, filter_kernel, filtered_coverage,
                                       rim_pixels)

W, H = 64, 48


def _camera() -> Camera:
    # looks along +y from y = -5: the plane y = 0 is parallel to the image, world x → image u
    return Camera.look_at(W, H, 50.0, [0.0, -5.0, 1.0], [0.0, 0.0, 1.0])


def _uv(cam: Camera, d: np.ndarray):
    x = (d @ cam.R.T) @ cam.K.T
    return x[:, 0] / x[:, 2], x[:, 1] / x[:, 2]


def _bh_cdf_right(t):
    """∫ₜ^1.5 of the Blackman–Harris window (width 1.5) / its total, by a fine numeric integral
    (independent of the module's closed form)."""
    x = np.linspace(-1.5, 1.5, 300001)
    w = blackman_harris(x)
    c = np.concatenate([[0.0], np.cumsum((w[1:] + w[:-1]) / 2 * np.diff(x))])
    return 1.0 - np.interp(t, x, c) / c[-1]


def test_blackman_harris_is_cycles_window():
    """Cycles' window: 1 at the centre (0.35875 + 0.48829 + 0.14128 + 0.01168), ~0 at ±width,
    0 beyond, symmetric."""
    assert blackman_harris(0.0) == pytest.approx(1.0)
    assert blackman_harris(1.5) == pytest.approx(6e-5, abs=1e-4)
    assert blackman_harris(1.6) == 0.0
    x = np.linspace(0, 1.5, 7)
    np.testing.assert_allclose(blackman_harris(x), blackman_harris(-x))


def test_kernel_is_normalised_and_separable():
    offsets, w, r = filter_kernel(8, 1.5)
    assert r == 1 and w.shape == (3, 3, 8, 8) and offsets.shape == (8, 8, 2)
    assert w.sum() == pytest.approx(1.0)
    # n-rooks: 64 distinct x and 64 distinct y positions in one pixel
    assert len(np.unique(offsets[..., 0])) == 64 and len(np.unique(offsets[..., 1])) == 64
    # each neighbour column of pixels carries the window's mass over it (up to the 1/16-px
    # strips of the rays at a pixel's border, which reach into the next pixel)
    mass = [_bh_cdf_right(lo) - _bh_cdf_right(lo + 1) for lo in (-1.5, -0.5, 0.5)]
    np.testing.assert_allclose(w.sum(axis=(0, 2, 3)), mass, atol=2e-3)
    np.testing.assert_allclose(w.sum(axis=(1, 2, 3)), mass, atol=2e-3)
    np.testing.assert_allclose(w, w[::-1, ::-1, ::-1, ::-1], atol=1e-12)  # point-symmetric


@pytest.mark.parametrize("edge_u", [20.0, 20.3, 20.5, 20.77])
def test_half_plane_edge_matches_the_analytic_coverage(edge_u):
    """An edge parallel to the image's columns at u = edge_u: the coverage of pixel u is the
    window's mass right of edge_u − u, whatever the row (the filter is separable)."""
    cam = _camera()

    def hit(o, d):
        return _uv(cam, d)[0] >= edge_u

    px = np.zeros((H, W), bool)
    px[10, 17:25] = True
    px[30, 17:25] = True
    cov = filtered_coverage(hit, cam, px, subsamples=8)
    u = np.nonzero(px)[1]
    np.testing.assert_allclose(cov, _bh_cdf_right(edge_u - u), atol=1.0 / 255)


def test_slanted_edge_and_full_footprint():
    """A slanted edge against a fine 2-D numeric integral of the separable window; a pixel
    whose footprint is all object has coverage exactly 1, one with none exactly 0."""
    cam = _camera()

    def hit(o, d):
        u, v = _uv(cam, d)
        return v >= 0.37 * u + 5.2

    px = np.zeros((H, W), bool)
    px[10:16, 10:20] = True
    px[40, 5] = True  # far inside (v ≥ 0.37·5 + 5.2 = 7.05)
    px[2, 60] = True  # far outside
    cov = filtered_coverage(hit, cam, px, subsamples=8)
    rows, cols = np.nonzero(px)
    g = np.linspace(-1.5, 1.5, 901)
    w = blackman_harris(g)
    w2 = np.outer(w, w) / np.outer(w, w).sum()
    exact = np.array([(w2 * ((r + g[:, None]) >= 0.37 * (c + g[None, :]) + 5.2)).sum() for r, c in zip(rows, cols)])
    np.testing.assert_allclose(cov, exact, atol=3.0 / 255)
    assert cov[(rows == 40) & (cols == 5)][0] == pytest.approx(1.0, abs=1e-12)
    assert cov[(rows == 2) & (cols == 60)][0] == 0.0


def test_embree_half_plane_matches_the_analytic_coverage():
    """Through the real tracer: a large quad in the plane y = 0 whose left edge projects to
    u = 31.5 + f·x_e / 5."""
    from orgdata.geometry.tracer import Tracer

    cam = _camera()
    f = cam.K[0, 0]
    x_e = 0.237
    quad = np.array([[[x_e, 0, -50], [60, 0, -50], [60, 0, 50]], [[x_e, 0, -50], [60, 0, 50], [x_e, 0, 50]]], float)
    tr = Tracer(quad)
    edge_u = cam.K[0, 2] + f * x_e / 5.0
    px = np.zeros((H, W), bool)
    px[20, int(edge_u) - 3:int(edge_u) + 4] = True
    cov = filtered_coverage(tr.any_hits, cam, px, subsamples=8)
    u = np.nonzero(px)[1]
    np.testing.assert_allclose(cov, _bh_cdf_right(edge_u - u), atol=1.0 / 255)


def _disc_scene(radius_px=9.0, centre=(30.3, 22.6)):
    cam = _camera()

    def hit(o, d):
        u, v = _uv(cam, d)
        return (u - centre[0]) ** 2 + (v - centre[1]) ** 2 <= radius_px ** 2

    v, u = np.mgrid[0:H, 0:W].astype(float)
    centre_hit = (u - centre[0]) ** 2 + (v - centre[1]) ** 2 <= radius_px ** 2
    exact = np.zeros((H, W))
    exact[centre_hit] = 1.0
    rim = rim_pixels(centre_hit, exact, 1)
    exact[rim] = filtered_coverage(hit, cam, rim)
    return cam, hit, centre_hit, exact


def test_disc_total_coverage_is_its_area():
    """Summed over the image, the filtered coverage of a disc is its area (a normalised filter
    moves coverage between pixels, never adds or removes it)."""
    _, _, _, exact = _disc_scene()
    assert exact.sum() == pytest.approx(np.pi * 9.0 ** 2, rel=2e-3)


def test_guard_takes_exact_coverage_of_an_opaque_rim():
    """A render of an opaque disc (alpha = hits / n per pixel) gets the exact coverage on its
    rim; nothing else changes."""
    cam, hit, centre_hit, exact = _disc_scene()
    n = 32
    rng = np.random.default_rng(0)
    noisy = rng.binomial(n, exact) / n
    res = exact_rim_alpha(noisy, centre_hit, hit, cam, samples=n)
    frac = (exact > 1e-6) & (exact < 1 - 1e-6) & (noisy > 0)  # the module's "fractional"
    assert res.replaced == frac.sum() > 50 and res.kept_noise == 0 and res.kept_translucent == 0
    np.testing.assert_allclose(res.alpha[frac], exact[frac], atol=1e-9)
    np.testing.assert_array_equal(res.alpha[~frac], noisy[~frac])
    assert np.abs(res.alpha - exact).mean() < 0.2 * np.abs(noisy - exact).mean()


def test_guard_keeps_a_semi_transparent_material():
    """A disc of opacity 0.5 (a glass-like or alpha-0.5 material): the render's alpha is half
    the coverage everywhere. Its rim keeps the render's alpha: it is never made opaque."""
    cam, hit, centre_hit, exact = _disc_scene()
    n = 32
    alpha = np.round(0.5 * exact * 255) / 255
    res = exact_rim_alpha(alpha, centre_hit, hit, cam, samples=n)
    assert res.replaced == 0 and res.rim > 50
    np.testing.assert_array_equal(res.alpha, alpha)


def test_guard_keeps_an_alpha_cutout():
    """An opaque disc with an alpha-cutout hole (texture alpha 0 inside radius 3, the geometry
    whole): the hole's pixels and their edge keep the render's alpha."""
    cam, hit, centre_hit, exact = _disc_scene()
    v, u = np.mgrid[0:H, 0:W].astype(float)
    hole = (u - 30.3) ** 2 + (v - 22.6) ** 2 <= 3.0 ** 2
    alpha = exact.copy()
    alpha[hole] = 0.0
    edge = (np.hypot(u - 30.3, v - 22.6) > 2.0) & (np.hypot(u - 30.3, v - 22.6) < 4.5)
    alpha[edge & ~hole] = 0.6  # the cut-out's own soft edge
    res = exact_rim_alpha(alpha, centre_hit, hit, cam, samples=32)
    inner = np.hypot(u - 30.3, v - 22.6) < 5.0
    np.testing.assert_array_equal(res.alpha[inner], alpha[inner])


def test_no_ray_no_alpha():
    """A rim pixel the render left at alpha 0 (no sample hit: it holds no colour) keeps 0."""
    cam, hit, centre_hit, exact = _disc_scene()
    alpha = exact.copy()
    alpha[(exact > 0) & (exact < 0.1)] = 0.0
    res = exact_rim_alpha(alpha, centre_hit, hit, cam, samples=32)
    assert (res.alpha[alpha == 0] == 0).all()
