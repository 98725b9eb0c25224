"""Quality measures of a rendered view, stored as columns so ``orgdata qc`` never decodes a payload.

:func:`view_measures` works on exactly what a row stores (the 8-bit RGBA PNG and the traced
mask), so ``orgdata validate`` recomputes it and must find the same numbers.
:func:`ground_contact_fraction` needs the mesh and is computed once per object at render time.

Definitions (object pixels = traced mask ∩ alpha > 0.5; luma = Rec. 709 weights on the
sRGB-encoded 8-bit values / 255):

- ``alpha_iou``: IoU of Blender's alpha (> 0.5) and the traced mask over the pixels *off* the
  1-px rim of the mask (anti-aliased edges differ by construction); NaN when no pixel is off the
  rim (an object a few pixels large). A label that is shifted or scaled against the image has
  a low IoU; a correct one ≥ 0.98 (tests/test_blender.py).
- ``clipped_fraction``: share of object pixels with some channel at 255 (over-exposed).
- ``dark_fraction``: share of object pixels with luma < 0.04 (≈ 10/255).
- ``luminance_std``, ``luminance_median``: of the object pixels' luma (flat or blank renders
  have a tiny std).
- ``mask_components``: 8-connected components of the mask larger than 0.5 % of the mask's area
  (two separate objects or a scene give > 1).
- ``ground_contact_fraction`` (per object): share of the object's footprint (its projection on
  the ground) where the surface seen from straight above lies within 1 % of the object's
  height of ``z = 0``: a baked-in floor, a thin slab or plinth under the object. A box standing
  on the ground has 0 (its top is seen from above), a ground plane ≈ 1.
"""
from __future__ import annotations

import numpy as np

from ..geometry.exposure import REC709

__all__ = ["view_measures", "ground_contact_fraction", "VIEW_MEASURES", "DARK_LUMA",
           "COMPONENT_MIN_SHARE", "CONTACT_HEIGHT_SHARE"]

DARK_LUMA = 0.04
COMPONENT_MIN_SHARE = 0.005
CONTACT_HEIGHT_SHARE = 0.01
#: Column name → Arrow type name of the per-view measures.
VIEW_MEASURES = {"alpha_iou": "float32", "clipped_fraction": "float32", "dark_fraction": "float32",
                 "luminance_std": "float32", "luminance_median": "float32", "mask_components": "int32"}


def view_measures(rgba: np.ndarray, mask: np.ndarray) -> dict:
    """The per-view measures (module docstring) of ``rgba`` ``(H, W, 4)`` uint8 and the traced
    ``mask`` ``(H, W)`` bool."""
    from scipy import ndimage

    rgba = np.asarray(rgba)
    m = np.asarray(mask, dtype=bool)
    alpha = rgba[..., 3] > 127
    rim = ndimage.binary_dilation(m) & ~ndimage.binary_erosion(m)
    off = ~rim
    union = int(np.count_nonzero((alpha | m) & off))
    iou = float(np.count_nonzero(alpha & m & off)) / union if union else float("nan")
    obj = m & alpha
    n = int(np.count_nonzero(obj))
    if n:
        rgb = rgba[obj][:, :3]
        luma = (rgb.astype(np.float64) / 255.0) @ REC709
        clipped = float(np.count_nonzero((rgb == 255).any(axis=1))) / n
        dark = float(np.count_nonzero(luma < DARK_LUMA)) / n
        std, med = float(luma.std()), float(np.median(luma))
    else:
        clipped = dark = std = med = float("nan")
    comps = 0
    area = int(np.count_nonzero(m))
    if area:
        lab, k = ndimage.label(m, structure=np.ones((3, 3), dtype=bool))
        sizes = np.bincount(lab.ravel())[1:]
        comps = int(np.count_nonzero(sizes > COMPONENT_MIN_SHARE * area))
    return {"alpha_iou": iou, "clipped_fraction": clipped, "dark_fraction": dark,
            "luminance_std": std, "luminance_median": med, "mask_components": comps}


def ground_contact_fraction(tracer, grid: int = 128) -> float:
    """Share of the footprint of the object in ``tracer`` (a :class:`~orgdata.geometry.tracer.Tracer`
    of the normalised mesh, resting on z = 0) whose surface seen from straight above lies within
    ``CONTACT_HEIGHT_SHARE`` of its height of the ground. ``grid`` × ``grid`` vertical rays over
    the object's x/y box."""
    lo, hi = tracer.bounds
    height = float(hi[2] - lo[2])
    if not height > 0:
        return 1.0  # a flat object is all ground
    ext = hi[:2] - lo[:2]
    # pixel centres of a grid over the x/y box (the box's edges are never sampled exactly)
    xs = lo[0] + (np.arange(grid) + 0.5) / grid * ext[0]
    ys = lo[1] + (np.arange(grid) + 0.5) / grid * ext[1]
    X, Y = np.meshgrid(xs, ys)
    z0 = hi[2] + 0.05 * max(height, float(ext.max()))
    origins = np.column_stack([X.ravel(), Y.ravel(), np.full(X.size, z0)])
    dirs = np.broadcast_to(np.array([0.0, 0.0, -1.0]), origins.shape)
    t, prim = tracer.first_hits(origins, dirs)
    hit = prim >= 0
    if not hit.any():
        return 0.0
    z = z0 - t[hit]
    return float(np.count_nonzero(z <= lo[2] + CONTACT_HEIGHT_SHARE * height)) / float(np.count_nonzero(hit))
