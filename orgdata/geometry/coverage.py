"""Exact pixel coverage of an object through a renderer's pixel filter, at the object's rim.

A path tracer's alpha at a pixel is a Monte-Carlo estimate of the object's coverage weighted by
its pixel filter: with ``n`` samples, each ray through ``(u + dx, v + dy)`` with the offsets drawn
from the filter, alpha = hits / n. On the object's rim that estimate is the noisiest part of
the image (a binomial with standard deviation ``sqrt(a (1 - a) / n)``: 0.088 at a = 0.5, n = 32),
and a denoiser does not touch alpha. Where the surface is opaque the coverage is pure geometry,
which the tracer holds exactly: this module computes it with a deterministic quadrature.

Cycles' pixel filter (``scene.cycles.pixel_filter_type``, default ``BLACKMAN_HARRIS``;
``filter_width`` default 1.5 px): Cycles builds an inverted-CDF table of the 1-D Blackman–Harris
window spanning ``2 · filter_width`` (``scene/film.cpp``: ``width *= 2``, the window over
``[-filter_width, filter_width]``) and offsets each camera ray by two independent draws from it
(``kernel/camera/camera.h``: ``raster = (x + table(u), y + table(v))``): the pixel's weight of
an image point is separable, ``w(dx) · w(dy)``, with ``w`` the window.

Pixel coordinates follow geometry.md: pixel ``(row, col)`` has its centre at ``(u, v) = (col,
row)`` and covers ``[u - ½, u + ½] × [v - ½, v + ½]``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from .camera import Camera

__all__ = ["blackman_harris", "filter_kernel", "centre_hits", "rim_pixels", "filtered_coverage", "RimAlpha",
           "exact_rim_alpha"]

#: Blackman–Harris coefficients (Cycles' ``filter_func_blackman_harris``).
_BH = (0.35875, 0.48829, 0.14128, 0.01168)


def blackman_harris(x_px, width_px: float = 1.5) -> np.ndarray:
    """Cycles' 1-D Blackman–Harris pixel filter at offsets ``x_px`` (any shape, pixels from the
    pixel centre), unnormalised: ``0.35875 − 0.48829 cos θ + 0.14128 cos 2θ − 0.01168 cos 3θ``
    with ``θ = π (x / width_px + 1)``; 0 outside ``|x| ≤ width_px`` (``width_px`` =
    ``filter_width``, the half-support)."""
    x = np.asarray(x_px, dtype=np.float64)
    th = np.pi * (x / width_px + 1.0)
    a0, a1, a2, a3 = _BH
    w = a0 - a1 * np.cos(th) + a2 * np.cos(2 * th) - a3 * np.cos(3 * th)
    return np.where(np.abs(x) <= width_px, w, 0.0)


def _window_integral(a, b, width_px: float) -> np.ndarray:
    """∫ₐᵇ :func:`blackman_harris` dx, in closed form (a, b clipped to the support)."""
    a = np.clip(np.asarray(a, dtype=np.float64), -width_px, width_px)
    b = np.clip(np.asarray(b, dtype=np.float64), -width_px, width_px)
    k = np.pi / width_px
    a0, a1, a2, a3 = _BH

    def prim(x):
        th = k * x + np.pi
        return (a0 * x - a1 * np.sin(th) / k + a2 * np.sin(2 * th) / (2 * k) - a3 * np.sin(3 * th) / (3 * k))

    return prim(b) - prim(a)


def filter_kernel(subsamples: int = 8, width_px: float = 1.5) -> tuple[np.ndarray, np.ndarray, int]:
    """The quadrature of one pixel's filter over sub-pixel rays.

    Each pixel holds ``s × s`` rays (``s = subsamples``) on an n-rooks lattice: ray ``(j, i)``
    (row j, column i) sits at ``(dx, dy) = ((i + (j + ½)/s)/s − ½, (j + (i + ½)/s)/s − ½)`` from
    its pixel's centre, so the ``s²`` rays of a pixel have ``s²`` distinct x and y positions
    (an edge parallel to an axis is resolved to ``1/s²`` px, not ``1/s``). The filter of a
    pixel reaches ``r = ceil(width_px − ½)`` neighbours on each side.

    Returns ``(offsets, weights, r)``: ``offsets`` ``(s, s, 2)`` the (dx, dy) above;
    ``weights`` ``(2r+1, 2r+1, s, s)``: the weight of ray ``(j, i)`` of the pixel ``(a − r,
    b − r)`` rows/columns away, the separable window ``w(x)·w(y)`` integrated over the ray's
    ``1/s``-wide strip in x and in y (closed form) and normalised to sum 1, so a footprint that
    is all object gives exactly 1."""
    s = int(subsamples)
    if s < 1:
        raise ValueError(f"subsamples must be ≥ 1, got {subsamples}")
    r = max(0, int(np.ceil(width_px - 0.5)))
    j, i = np.mgrid[0:s, 0:s].astype(np.float64)
    dx = (i + (j + 0.5) / s) / s - 0.5
    dy = (j + (i + 0.5) / s) / s - 0.5
    half = 0.5 / s  # each ray stands for a strip 1/s wide around its own position
    n = 2 * r + 1
    w = np.empty((n, n, s, s))
    for a in range(n):
        for b in range(n):
            y = dy + (a - r)
            x = dx + (b - r)
            w[a, b] = _window_integral(x - half, x + half, width_px) * _window_integral(y - half, y + half, width_px)
    w /= w.sum()
    return np.stack([dx, dy], axis=-1), w, r


def _dilate(mask: np.ndarray, r: int) -> np.ndarray:
    """Binary dilation of ``mask`` (H, W) by a (2r+1)² square."""
    if r <= 0:
        return mask.copy()
    H, W = mask.shape
    p = np.pad(mask, r)
    out = np.zeros_like(mask)
    for a in range(2 * r + 1):
        for b in range(2 * r + 1):
            out |= p[a:a + H, b:b + W]
    return out


def centre_hits(any_hit: Callable[[np.ndarray, np.ndarray], np.ndarray], camera: Camera,
                box: tuple[int, int, int, int] | None = None) -> np.ndarray:
    """``(H, W)`` bool: the pixel centres whose camera ray hits the object (``any_hit`` as in
    :func:`filtered_coverage`), traced inside ``box`` = ``(x0, y0, x1, y1)`` (x1/y1 exclusive;
    None: the whole image) and False outside it."""
    H, W = camera.height, camera.width
    x0, y0, x1, y1 = box if box is not None else (0, 0, W, H)
    v, u = np.mgrid[y0:y1, x0:x1].astype(np.float64)
    d = camera.rays(u.ravel(), v.ravel())
    out = np.zeros((H, W), dtype=bool)
    out[y0:y1, x0:x1] = any_hit(np.broadcast_to(camera.position, d.shape), d).reshape(v.shape)
    return out


def rim_pixels(centre_hit: np.ndarray, alpha: np.ndarray, reach: int = 1) -> np.ndarray:
    """``(H, W)`` bool: the pixels whose filter footprint may hold both object and background,
    the only ones whose coverage is fractional. ``centre_hit`` (H, W) bool: the pixel centre's
    ray hits the object; ``alpha`` (H, W) in [0, 1]: the renderer's own coverage (its
    fractional pixels also mark parts thinner than a pixel, which no centre ray may hit);
    ``reach``: the filter's neighbours on each side (:func:`filter_kernel`'s ``r``). A pixel is
    on the rim if some centre within ``reach + 1`` pixels differs from another (one pixel
    beyond the filter's reach, for edges between centres), or if it is within ``reach`` of a
    fractional ``alpha``."""
    edge = _dilate(centre_hit, 1) & _dilate(~centre_hit, 1)
    frac = (alpha > 0) & (alpha < 1)
    return _dilate(edge, reach) | _dilate(frac, reach)


def filtered_coverage(any_hit: Callable[[np.ndarray, np.ndarray], np.ndarray], camera: Camera,
                      pixels: np.ndarray, subsamples: int = 8, width_px: float = 1.5) -> np.ndarray:
    """The object's coverage of each pixel of the boolean ``(H, W)`` mask ``pixels`` through the
    separable filter of :func:`filter_kernel`: ``(n,)`` float64 in [0, 1], in the row-major order
    of ``np.nonzero(pixels)``.

    ``any_hit(origins (m, 3), directions (m, 3)) -> (m,) bool`` traces rays from the camera
    centre (world frame; e.g. :meth:`orgdata.geometry.tracer.Tracer.any_hits`). The sub-pixel
    rays of every pixel within the filter's reach of ``pixels`` are traced once each and shared
    by the up to ``(2r + 1)²`` pixels whose footprint holds them: about ``s²`` rays per pixel of
    a rim band, not ``(2r + 1)² s²``."""
    H, W = camera.height, camera.width
    offsets, weights, r = filter_kernel(subsamples, width_px)
    s = offsets.shape[0]
    rows, cols = np.nonzero(pixels)
    if len(rows) == 0:
        return np.zeros(0)
    band = _dilate(pixels, r)
    br, bc = np.nonzero(band)
    # sub-pixel ray positions of every band pixel: (m, s, s)
    u = bc[:, None, None] + offsets[None, :, :, 0]
    v = br[:, None, None] + offsets[None, :, :, 1]
    d = camera.rays(u.ravel(), v.ravel())
    hits = any_hit(np.broadcast_to(camera.position, d.shape), d).reshape(len(br), s, s)
    # band pixel → its row of ``hits`` (pixels off the band and outside the image: the last,
    # all-miss row; Cycles traces nothing beyond the frame either)
    hits = np.concatenate([hits, np.zeros((1, s, s), dtype=bool)]).astype(np.float64)
    index = np.full((H + 2 * r, W + 2 * r), len(br), dtype=np.int64)
    index[br + r, bc + r] = np.arange(len(br))
    cov = np.zeros(len(rows))
    for a in range(2 * r + 1):
        for b in range(2 * r + 1):
            cov += np.einsum("nji,ji->n", hits[index[rows + a, cols + b]], weights[a, b])
    return np.clip(cov, 0.0, 1.0)


@dataclass(frozen=True)
class RimAlpha:
    """The result of :func:`exact_rim_alpha`: ``alpha`` (H, W) float64 in [0, 1], the
    renderer's alpha with the exact coverage put in where it passed the guard; ``rim`` the
    number of rim pixels with a fractional exact coverage; ``replaced`` how many took it;
    ``kept_noise`` how many kept the renderer's alpha because it differs from the exact
    coverage by more than its sampling noise; ``kept_translucent`` how many kept it because an
    inside pixel next to them is not opaque."""

    alpha: np.ndarray
    rim: int
    replaced: int
    kept_noise: int
    kept_translucent: int


def exact_rim_alpha(alpha: np.ndarray, centre_hit: np.ndarray,
                    any_hit: Callable[[np.ndarray, np.ndarray], np.ndarray], camera: Camera, samples: int,
                    subsamples: int = 8, width_px: float = 1.5, z: float = 4.0, level_tol: float = 1.5 / 255,
                    translucent_px: int = 5) -> RimAlpha:
    """Replace a path tracer's alpha on the object's rim by the exact filtered coverage where
    the surface there is opaque.

    ``alpha`` (H, W) in [0, 1]: the render's alpha (``samples`` camera rays per pixel, each
    drawn from the pixel filter of :func:`filter_kernel`); ``centre_hit`` (H, W) bool: the
    pixel centres' rays hit the object (the labels' mask); ``any_hit`` and the quadrature
    (``subsamples``, ``width_px``) as in :func:`filtered_coverage`.

    The guard keeps the render's alpha wherever it is not the coverage of an opaque surface:
    (1) at a rim pixel whose exact coverage ``c`` is fractional, the render's alpha must lie
    within ``z`` standard deviations of its sampling noise, ``z · sqrt(c' (1 − c') / samples) +
    level_tol`` with ``c'`` = ``c`` clipped to ``[1/samples, 1 − 1/samples]`` (a binomial's
    noise near 0 or 1 is one sample, not less; a cut-out texture, a transmissive or holdout
    material shows far less alpha than the coverage);
    (2) no pixel inside the object (centre hit, off the geometric rim) within ``translucent_px``
    pixels may have a render alpha below ``1 − level_tol`` (a semi-transparent material: its
    rim then keeps the render's alpha, even where (1) cannot tell; a translucent part too thin
    to have an inside is guarded by (1) alone); (3) a pixel the render left at
    alpha 0 keeps it (no ray hit it, so it holds no colour to scale). Elsewhere the alpha is
    the render's."""
    a = np.asarray(alpha, dtype=np.float64)
    hit = np.asarray(centre_hit, dtype=bool)
    _, _, r = filter_kernel(1, width_px)
    rim = rim_pixels(hit, a, r)
    cov = filtered_coverage(any_hit, camera, rim, subsamples, width_px)
    rows, cols = np.nonzero(rim)
    ac = a[rows, cols]
    frac = (cov > 1e-6) & (cov < 1 - 1e-6) & (ac > 0)
    n = max(int(samples), 1)
    c = np.clip(cov, 1.0 / n, 1.0 - 1.0 / n)  # a binomial of n draws is no finer than 1/n
    sigma = np.sqrt(c * (1 - c) / n)
    noise_ok = np.abs(ac - cov) <= z * sigma + level_tol
    # inside: centre hits off the geometric rim (a translucent surface makes the whole object
    # fractional, so the alpha's part of the rim cannot say what is inside)
    inside = hit & ~_dilate(_dilate(hit, 1) & _dilate(~hit, 1), r)
    see_through = _dilate(inside & (a < 1 - level_tol), translucent_px)[rows, cols]
    take = frac & noise_ok & ~see_through
    out = a.copy()
    out[rows[take], cols[take]] = cov[take]
    return RimAlpha(out, int(frac.sum()), int(take.sum()), int((frac & ~noise_ok).sum()),
                    int((frac & noise_ok & see_through).sum()))
