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
- ``light_level``: how much light reached the object, whatever its colours: the sRGB-encoded
  median, over the object pixels, of the light a white surface there would send to the
  camera (the renderer's albedo-free light estimate: Cycles' diffuse light passes, or its
  glossy ones on pixels without a diffuse part, times the exposure scale; the Embree
  renderer's shading term). A black car under working lights has a dark image and a normal
  light level; a render whose lights failed has a light level near 0. NaN where no object
  pixel has a diffuse or glossy part (an all-black absorber) and on rows rendered before the
  column (``orgdata qc`` then falls back to ``dark_fraction``). Recorded at render time: the
  stored 8-bit image cannot separate light from albedo.
- ``bodies`` (per object): separate bodies of the mesh in 3D: connected components of its
  surface voxelised on a grid of ``BODY_GRID`` cells along its longest side (gaps up to about
  two cells closed, parts enclosed by another merged into it) holding at least
  ``BODY_MIN_SHARE`` of its surface area. A chair whose thin legs break up in an image is one
  body; two objects side by side are two. Null on rows rendered before the column (``qc``
  falls back to ``mask_components``).
- ``ground_contact_fraction`` (per object): share of the object's footprint (its projection on
  the ground) where the surface seen from straight above lies within 1 % of the object's
  height of ``z = 0``: a baked-in floor, a thin slab or plinth under the object. A box standing
  on the ground has 0 (its top is seen from above), a ground plane ≈ 1.
"""
from __future__ import annotations

import numpy as np

from ..geometry.exposure import REC709, luminance, srgb_encode

__all__ = ["view_measures", "ground_contact_fraction", "object_bodies", "light_level", "VIEW_MEASURES",
           "DARK_LUMA", "COMPONENT_MIN_SHARE", "CONTACT_HEIGHT_SHARE", "BODY_GRID", "BODY_MIN_SHARE",
           "LIT_ALBEDO_MIN", "grid_components", "dilate_cube", "fill_holes"]

DARK_LUMA = 0.04
COMPONENT_MIN_SHARE = 0.005
CONTACT_HEIGHT_SHARE = 0.01
#: Voxels along the object's longest side for :func:`object_bodies` (gaps ≲ 2/64 of it close).
BODY_GRID = 64
#: Share of the surface area a 3D component needs to count as a body.
BODY_MIN_SHARE = 0.01
#: Albedo luminance (linear) above which a pixel's light estimate is used by :func:`light_level`.
LIT_ALBEDO_MIN = 1e-4
#: Column name → Arrow type name of the per-view measures.
VIEW_MEASURES = {"alpha_iou": "float32", "clipped_fraction": "float32", "dark_fraction": "float32",
                 "luminance_std": "float32", "luminance_median": "float32", "mask_components": "int32"}


def view_measures(rgba: np.ndarray, mask: np.ndarray) -> dict:
    """The per-view measures (module docstring) of ``rgba`` ``(H, W, 4)`` uint8 and the traced
    ``mask`` ``(H, W)`` bool."""
    rgba = np.asarray(rgba)
    m = np.asarray(mask, dtype=bool)
    alpha = rgba[..., 3] > 127
    rim = _cross_dilation(m) & ~_cross_erosion(m)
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
        lab, k = grid_components(m[None], diagonal=True)  # one layer: 8-connected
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


def light_level(light: np.ndarray, valid: np.ndarray, scale: float = 1.0) -> float:
    """``light_level`` (module docstring): ``light`` ``(N, 3)`` or ``(H, W, 3)`` linear RGB
    light a white surface would return at each pixel (albedo divided out), ``valid`` the
    matching bool mask of object pixels where that estimate exists, ``scale`` the exposure
    scale the image was developed with. NaN when no pixel is valid."""
    v = np.asarray(valid, dtype=bool)
    if not v.any():
        return float("nan")
    y = float(np.median(luminance(np.asarray(light)[v][:, :3]))) * float(scale)
    return float(srgb_encode(max(y, 0.0)))


def object_bodies(triangles: np.ndarray, grid: int = BODY_GRID, min_share: float = BODY_MIN_SHARE) -> int:
    """``bodies`` (module docstring) of ``triangles`` ``(n, 3, 3)`` (any frame, any unit).

    The surface is sampled at half-cell spacing (a triangle larger than a cell gets a
    barycentric lattice), the occupied cells dilated by one cell, enclosed cells filled, and the
    26-connected components weighted by the area of the triangles whose centroid they hold."""
    t = np.asarray(triangles, dtype=np.float64).reshape(-1, 3, 3)
    t = t[np.isfinite(t).all(axis=(1, 2))]
    if not len(t):
        return 0
    lo, hi = t.min(axis=(0, 1)), t.max(axis=(0, 1))
    ext = float((hi - lo).max())
    if not ext > 0:
        return 1
    h = ext / grid
    lo = lo - 2 * h  # room for the dilation
    dims = np.ceil((hi - lo) / h).astype(np.int64) + 3
    occ = np.zeros(tuple(dims), dtype=bool)

    def cells(p):
        return tuple(np.clip(np.floor((p - lo) / h).astype(np.int64), 0, dims - 1).T)

    a, e1, e2 = t[:, 0], t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
    edge = np.max(np.linalg.norm(np.stack([e1, e2, t[:, 2] - t[:, 1]], 1), axis=2), axis=1)
    k = np.clip(np.ceil(edge / (0.5 * h)), 1, 4 * grid).astype(np.int64)
    for kk in np.unique(k):
        idx = np.flatnonzero(k == kk)
        i, j = np.meshgrid(np.arange(kk + 1), np.arange(kk + 1), indexing="ij")
        keep = i + j <= kk
        uv = np.column_stack([i[keep], j[keep]]).astype(np.float64) / kk  # (m, 2)
        step = max(1, 2_000_000 // len(uv))
        for s0 in range(0, len(idx), step):
            sl = idx[s0:s0 + step]
            p = a[sl, None] + uv[None, :, :1] * e1[sl, None] + uv[None, :, 1:] * e2[sl, None]
            occ[cells(p.reshape(-1, 3))] = True
    lab, n = grid_components(fill_holes(dilate_cube(occ)), diagonal=True)
    if n <= 1:
        return int(n)
    area = 0.5 * np.linalg.norm(np.cross(e1, e2), axis=1)
    comp = lab[cells(a + (e1 + e2) / 3.0)]
    per = np.bincount(comp, weights=area, minlength=n + 1)[1:]
    total = float(per.sum())
    if not total > 0:
        return 1
    return int(np.count_nonzero(per >= min_share * total))


# --- grid morphology for view_measures and object_bodies, in numpy -------------------------------
# scipy.ndimage does the same (tests/test_qc.py compares them), but importing it costs ~0.3 CPU-s
# in every render worker process, for milliseconds of work per view and per object.


def _cross_dilation(m: np.ndarray) -> np.ndarray:
    """2D ``m`` grown by its four face neighbours (``scipy.ndimage.binary_dilation``'s default)."""
    out = m.copy()
    out[1:] |= m[:-1]
    out[:-1] |= m[1:]
    out[:, 1:] |= m[:, :-1]
    out[:, :-1] |= m[:, 1:]
    return out


def _cross_erosion(m: np.ndarray) -> np.ndarray:
    """2D ``m`` kept where its four face neighbours are set too, outside the image counting as
    unset (``scipy.ndimage.binary_erosion``'s default)."""
    out = ~_cross_dilation(~m)  # every neighbour inside the image set ...
    out[[0, -1]] = False  # ... and the border's neighbours outside it count as unset
    out[:, [0, -1]] = False
    return out


#: Neighbour rows ``(d0, d1)`` of a row of a 3D grid (forward half: each pair once) and the
#: slack along the row: faces only (6-connectivity), or faces, edges and corners (26).
_ROWS_6 = ((0, 1, 0), (1, 0, 0))
_ROWS_26 = ((0, 1, 1), (1, -1, 1), (1, 0, 1), (1, 1, 1))


def _ramps(counts: np.ndarray) -> np.ndarray:
    """``0..c-1`` for each ``c`` of ``counts``, concatenated."""
    return np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)


def grid_components(mask: np.ndarray, diagonal: bool) -> tuple[np.ndarray, int]:
    """Connected components of a 3D bool grid: ``(labels, n)``, ``labels`` int32 of ``mask``'s
    shape (0 outside the mask, components 1..n), as ``scipy.ndimage.label`` with a full 3×3×3
    structure (``diagonal``: 26-connected) or the default cross (6-connected).

    The mask is cut into runs along its last axis; runs of neighbouring rows that touch are
    joined (union-find with hooking to the smaller root and pointer jumping), so the work
    grows with the number of runs, not of cells."""
    m = np.asarray(mask, dtype=bool)
    if m.ndim != 3:
        raise ValueError(f"expected a 3D grid, got shape {m.shape}")
    X, Y, Z = m.shape
    if not m.any():
        return np.zeros(m.shape, np.int32), 0
    edges = np.diff(np.pad(m.reshape(-1, Z), ((0, 0), (1, 1))).astype(np.int8), axis=1)
    row, start = np.nonzero(edges == 1)  # runs [start, end) in raster order
    end = np.nonzero(edges == -1)[1]
    W = Z + 2  # keys row·W + position never reach a neighbouring row's
    skey, ekey = row * W + start, row * W + end
    ri, rj = np.divmod(row, Y)
    pa, pb = [np.zeros(0, np.int64)], [np.zeros(0, np.int64)]
    for di, dj, slack in _ROWS_26 if diagonal else _ROWS_6:
        ni, nj = ri + di, rj + dj
        a = np.flatnonzero((ni < X) & (nj >= 0) & (nj < Y))
        base = (ni[a] * Y + nj[a]) * W
        lo = np.searchsorted(ekey, base + start[a] - slack, side="right")
        cnt = np.maximum(np.searchsorted(skey, base + end[a] + slack, side="left") - lo, 0)
        pa.append(np.repeat(a, cnt))
        pb.append(np.repeat(lo, cnt) + _ramps(cnt))
    a, b = np.concatenate(pa), np.concatenate(pb)
    root = np.arange(len(start))
    while True:
        ra, rb = root[a], root[b]
        apart = ra != rb
        if not apart.any():
            break
        ra, rb = ra[apart], rb[apart]
        np.minimum.at(root, np.maximum(ra, rb), np.minimum(ra, rb))
        while True:
            nxt = root[root]
            if np.array_equal(nxt, root):
                break
            root = nxt
    roots, comp = np.unique(root, return_inverse=True)
    out = np.zeros(m.size, np.int32)
    length = end - start
    out[np.repeat(row * Z + start, length) + _ramps(length)] = np.repeat(comp.astype(np.int32) + 1, length)
    return out.reshape(m.shape), len(roots)


def dilate_cube(mask: np.ndarray) -> np.ndarray:
    """``mask`` dilated by one cell in every direction (the 3×3×3 cube; outside is empty), as
    ``scipy.ndimage.binary_dilation`` with a full structure: the cube is separable, one axis at a time."""
    m = np.asarray(mask, dtype=bool)
    for ax in range(m.ndim):
        grown = m.copy()
        lo = [slice(None)] * m.ndim
        hi = [slice(None)] * m.ndim
        lo[ax], hi[ax] = slice(None, -1), slice(1, None)
        grown[tuple(hi)] |= m[tuple(lo)]
        grown[tuple(lo)] |= m[tuple(hi)]
        m = grown
    return m


def fill_holes(mask: np.ndarray) -> np.ndarray:
    """``mask`` with every empty cell that cannot reach the grid's border through empty cells
    (face neighbours) filled, as ``scipy.ndimage.binary_fill_holes``."""
    m = np.asarray(mask, dtype=bool)
    empty, n = grid_components(~m, diagonal=False)
    outside = np.zeros(n + 1, dtype=bool)
    for face in (empty[0], empty[-1], empty[:, 0], empty[:, -1], empty[:, :, 0], empty[:, :, -1]):
        outside[face] = True
    outside[0] = True  # the mask's own cells
    return m | ~outside[empty]
