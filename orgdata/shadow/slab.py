"""The object's 3D slab: front and back surfaces from pixel height, closed into one mesh.

Both surfaces are reprojected with :func:`orgdata.geometry.reproject.reproject` (geometry.md §5),
so the slab sits on its ground plane ``z = 0`` by construction (points with pixel height 0 lie
on the ground). The mesh has a vertex at every valid pixel centre of each surface:

- front grid: two triangles per 2×2 block of valid pixels (one where only three are valid);
- back grid: the same triangles on the back points, reversed;
- side walls: a quad between front and back along every boundary edge of the front grid.

The result is a closed (watertight up to pixel-grid pinches) triangle soup ready for
:class:`~orgdata.geometry.tracer.Tracer`. Pixels with a front point but no back point use the
front point for both (a zero-thickness rim).

The slab only knows what the two maps describe: the first entry and last exit along each pixel
ray. Geometry hidden from the camera in between (a concave hollow, a handle behind the body) is
filled; geometry outside every pixel ray (a part fully hidden behind another part along the
rays) is filled too, while parts that no pixel ray reaches at all are missing.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry.camera import Camera
from ..geometry.reproject import reproject
from .casting import OccluderScene

__all__ = ["Slab", "build_slab", "grid_triangles", "depth_sheet", "boundary_edges", "grid_boundary_edges",
           "silhouette_offsets"]


@dataclass(frozen=True)
class Slab:
    """A closed mesh of an object seen in one image, in its ground frame (``z = 0`` ground).

    ``vertices`` ``(m, 3)`` and ``faces`` ``(n, 3)`` int32 (``triangles`` gives the soup
    ``(n, 3, 3)``); ``front`` / ``back`` ``(H, W, 3)`` points (0 where not ``valid``);
    ``valid`` ``(H, W)`` pixels that carry a vertex; ``camera``: the camera whose position is
    the frame's camera centre; ``ground_z``: height of the ground plane (0 for a slab, the
    lowest point for :func:`depth_sheet`)."""

    vertices: np.ndarray
    faces: np.ndarray
    front: np.ndarray
    back: np.ndarray
    valid: np.ndarray
    camera: Camera
    ground_z: float = 0.0

    @property
    def triangles(self) -> np.ndarray:
        return self.vertices[self.faces]

    @property
    def bounds(self) -> np.ndarray:
        """``(2, 3)`` min / max corner of the mesh."""
        p = self.vertices
        return np.stack([p.min(axis=0), p.max(axis=0)])

    def scene(self):
        """An :class:`~orgdata.shadow.casting.OccluderScene` (Embree) over the mesh."""
        return OccluderScene(self.vertices, self.faces)

    @property
    def base_center(self) -> np.ndarray:
        """Centre of the bounding box's bottom face (on the ground plane)."""
        lo, hi = self.bounds
        return np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, self.ground_z])


def grid_triangles(valid: np.ndarray) -> np.ndarray:
    """Vertex-index triangles ``(m, 3)`` (flat pixel indices ``i·W + j``) of the pixel grid over
    ``valid`` ``(H, W)``: 2 per 2×2 block with all corners valid, 1 where exactly three are."""
    valid = np.asarray(valid, dtype=bool)
    H, W = valid.shape
    if H < 2 or W < 2:
        return np.zeros((0, 3), dtype=np.int64)
    idx = np.arange(H * W, dtype=np.int64).reshape(H, W)
    a, b = idx[:-1, :-1], idx[:-1, 1:]
    c, d = idx[1:, :-1], idx[1:, 1:]
    va, vb = valid[:-1, :-1], valid[:-1, 1:]
    vc, vd = valid[1:, :-1], valid[1:, 1:]
    parts = []
    for tri, ok in (((a, c, b), va & vb & vc),
                    ((b, c, d), vb & vc & vd),
                    ((a, c, d), va & vc & vd & ~vb),
                    ((a, d, b), va & vb & vd & ~vc)):
        parts.append(np.stack([t[ok] for t in tri], axis=1))
    return np.concatenate(parts)


def boundary_edges(tris: np.ndarray) -> np.ndarray:
    """Edges ``(k, 2)`` used by exactly one triangle of ``tris`` ``(m, 3)`` (in that triangle's
    winding order)."""
    e = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])
    key = np.sort(e, axis=1)
    n = int(e.max()) + 1 if len(e) else 1
    flat = key[:, 0] * n + key[:, 1]
    _, inv, cnt = np.unique(flat, return_inverse=True, return_counts=True)
    return e[cnt[inv] == 1]


def grid_boundary_edges(valid: np.ndarray) -> np.ndarray:
    """Boundary edges ``(k, 2)`` (flat pixel indices) of :func:`grid_triangles` ``(valid)``,
    counted on the grid instead of by sorting all edges (same set as :func:`boundary_edges`).

    Cell (i, j) has corners a=(i,j), b=(i,j+1), c=(i+1,j), d=(i+1,j+1) and triangles
    T1 = acb, T2 = bcd, T3 = acd (only without b), T4 = adb (only without c). A horizontal or
    vertical edge is shared by the two cells beside it; the diagonal bc by T1 and T2; the
    diagonal ad belongs to T3 or T4 alone (they exclude each other)."""
    v = np.asarray(valid, dtype=bool)
    H, W = v.shape
    if H < 2 or W < 2:
        return np.zeros((0, 2), dtype=np.int64)
    va, vb, vc, vd = v[:-1, :-1], v[:-1, 1:], v[1:, :-1], v[1:, 1:]
    t1 = va & vb & vc
    t2 = vb & vc & vd
    t3 = va & vc & vd & ~vb
    t4 = va & vb & vd & ~vc
    idx = np.arange(H * W, dtype=np.int64).reshape(H, W)
    # horizontal edge (i, j)-(i, j+1): top of cell (i, j) [T1, T4], bottom of cell (i-1, j) [T2, T3]
    hcnt = np.zeros((H, W - 1), dtype=np.int8)
    hcnt[:-1] += t1 | t4
    hcnt[1:] += t2 | t3
    # vertical edge (i, j)-(i+1, j): left of cell (i, j) [T1, T3], right of cell (i, j-1) [T2, T4]
    vcnt = np.zeros((H - 1, W), dtype=np.int8)
    vcnt[:, :-1] += t1 | t3
    vcnt[:, 1:] += t2 | t4
    hb, vb_ = hcnt == 1, vcnt == 1
    anti = t1 ^ t2            # diagonal b–c used once
    main = t3 | t4            # diagonal a–d
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    return np.concatenate([
        np.stack([idx[:, :-1][hb], idx[:, 1:][hb]], axis=1),
        np.stack([idx[:-1, :][vb_], idx[1:, :][vb_]], axis=1),
        np.stack([b[anti], c[anti]], axis=1),
        np.stack([a[main], d[main]], axis=1)])


def _require_2d(name, a, shape):
    a = np.asarray(a, dtype=np.float64)
    if a.shape != shape:
        raise ValueError(f"build_slab: {name} has shape {a.shape}, the camera is {shape}")
    return a


def silhouette_offsets(valid: np.ndarray, extend_px: float = 0.5) -> np.ndarray:
    """``(H, W, 2)`` image offsets (du, dv) that move each boundary pixel of ``valid`` by
    ``extend_px`` toward each of its invalid 4-neighbours (a corner pixel moves diagonally),
    0 elsewhere: with ``extend_px = 0.5`` vertices at pixel centres then trace the pixel
    squares' outline instead of a contour half a pixel inside the silhouette."""
    valid = np.asarray(valid, dtype=bool)
    pad = np.pad(valid, 1, constant_values=False)
    off = np.zeros(valid.shape + (2,))
    off[..., 0] = (~pad[1:-1, 2:]).astype(float) - (~pad[1:-1, :-2])
    off[..., 1] = (~pad[2:, 1:-1]).astype(float) - (~pad[:-2, 1:-1])
    return np.where(valid[..., None], extend_px * off, 0.0)


def _extend(camera: Camera, P: np.ndarray, depth: np.ndarray, off: np.ndarray) -> np.ndarray:
    """Move points ``P = C + d·r(p)`` to ``C + d·r(p + off)`` (same camera z-depth):
    ``ΔP = d · Rᵀ (du/fx, dv/fy, 0)``."""
    K = camera.K
    dc = np.stack([off[..., 0] / K[0, 0], off[..., 1] / K[1, 1], np.zeros(off.shape[:2])], axis=-1)
    return P + depth[..., None] * (dc @ camera.R)


def _sub_camera(camera: Camera, x0: int, y0: int, w: int, h: int, stride: int) -> Camera:
    """The camera whose pixel (i, j) is pixel ``(y0 + stride·i, x0 + stride·j)`` of ``camera``:
    ``u' = (u - x0) / stride`` (pixel centres map to pixel centres), so ``f' = f / stride`` and
    ``c' = (c - (x0, y0)) / stride``; the crop of geometry.md §7 when ``stride == 1``."""
    if stride == 1:
        return camera.cropped(x0, y0, w, h)
    K = camera.K.copy()
    K[0, 2] -= x0
    K[1, 2] -= y0
    K[:2] /= stride
    return Camera(-(-w // stride), -(-h // stride), K, camera.R, camera.position)


def build_slab(camera: Camera, ph_front, ph_back=None, mask=None, *, up=None,
               extend_px: float = 0.5, stride: int = 1, min_pixels: int = 3) -> Slab:
    """Reproject front (and back) pixel heights in the frame of ``camera`` and close the mesh.

    ``camera.position`` fixes the frame (``reproject(..., use_position=True)``): a dataset row's
    camera gives world coordinates, a recovered camera placed at ``(0, 0, h)`` a frame with the
    ground at ``z = 0`` and the camera ``h`` above it (``h = 1``: scale-free). ``ph_front`` /
    ``ph_back`` ``(H, W)`` in pixels (NaN off the object; ``ph_back=None``: a front-only sheet
    closed to zero thickness). ``mask``: pixels to use (default finite ``ph_front``). ``up``:
    optional ``(up_x, up_y)`` fields used for the foot pixels instead of the camera's own.
    ``extend_px``: boundary vertices are pushed outward by this many pixels at their depth
    (:func:`silhouette_offsets`; 0 = vertices exactly at the pixel centres). ``stride``: use
    every ``stride``-th pixel in each direction (≈ stride² fewer triangles; the outline is then
    accurate to about ``stride / 2`` pixels and parts thinner than ``stride`` may vanish).
    """
    shape = (camera.height, camera.width)
    ph_f = _require_2d("ph_front", ph_front, shape)
    if mask is None:
        mask = np.isfinite(ph_f)
    mask = np.asarray(mask, dtype=bool)
    if mask.shape != shape:
        raise ValueError(f"build_slab: mask has shape {mask.shape}, the camera is {shape}")
    ph_b = None if ph_back is None else _require_2d("ph_back", ph_back, shape)
    if up is not None:
        up = tuple(_require_2d(n, a, shape) for n, a in zip(("up_x", "up_y"), up))
    # Work on the mask's bounding box only: the cropped camera (geometry.md §7) sees the same
    # rays, so the points are identical and the cost follows the object, not the image.
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    if len(rows) == 0:
        raise ValueError("build_slab: the mask is empty (no object pixel)")
    y0, y1, x0, x1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
    stride = int(stride)
    if stride < 1:
        raise ValueError(f"build_slab: stride must be ≥ 1, got {stride}")
    win = (slice(y0, y1, stride), slice(x0, x1, stride))
    crop = _sub_camera(camera, int(x0), int(y0), int(x1 - x0), int(y1 - y0), stride)
    up_c = None if up is None else (up[0][win], up[1][win])
    ph_f = ph_f / stride  # pixel heights in the sub-grid's pixels
    ph_b = None if ph_b is None else ph_b / stride
    rf = reproject(crop, ph_f[win], mask[win], use_position=True, up=up_c)
    valid = rf.valid
    front = rf.points
    if ph_b is None:
        back = front
        depth_b = rf.depth
    else:
        rb = reproject(crop, ph_b[win], mask[win], use_position=True, up=up_c)
        both = rb.valid & valid
        back = np.where(both[..., None], rb.points, front)
        depth_b = np.where(both, rb.depth, rf.depth)
    if extend_px:
        off = silhouette_offsets(valid, extend_px)
        front_x = _extend(crop, front, rf.depth, off)
        back = _extend(crop, back, depth_b, off)
        front = front_x
    if int(valid.sum()) < min_pixels:
        raise ValueError(f"build_slab: only {int(valid.sum())} pixels could be reprojected "
                         f"(need ≥ {min_pixels}): no object, or pixel heights above the horizon")
    verts, faces = _close(front, back, valid)

    def full(a, fill=0.0):
        out = np.full(shape + a.shape[2:], fill, dtype=a.dtype)
        out[win] = a
        return out

    return Slab(verts, faces, full(front), full(back), full(valid, False), camera, 0.0)


def _close(front: np.ndarray, back: np.ndarray, valid: np.ndarray):
    """Front grid + reversed back grid + walls along the front grid's boundary, indexed:
    ``(vertices (2m, 3), faces (n, 3) int32)`` with front vertices first, then back."""
    H, W = valid.shape
    flat = np.flatnonzero(valid.ravel())
    m = len(flat)
    vid = np.full(H * W, -1, dtype=np.int64)
    vid[flat] = np.arange(m)
    verts = np.concatenate([front.reshape(-1, 3)[flat], back.reshape(-1, 3)[flat]])
    tri = vid[grid_triangles(valid)]
    if len(tri):
        e = vid[grid_boundary_edges(valid)]
        a, b = e[:, 0], e[:, 1]
        walls = np.concatenate([np.stack([a, b + m, b], axis=1), np.stack([a, a + m, b + m], axis=1)])
        # Zero-thickness rims (front == back) make degenerate walls: drop them.
        t = verts[walls]
        n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
        walls = walls[np.einsum("ij,ij->i", n, n) > 0]
        faces = np.concatenate([tri, tri[:, ::-1] + m, walls])
    else:
        # Isolated pixels only: a sliver per pixel keeps something to hit.
        i = np.arange(m)
        verts = np.concatenate([verts, front.reshape(-1, 3)[flat] + [1e-6, 0, 0]])
        faces = np.stack([i, i + m, i + 2 * m], axis=1)
    return verts, faces.astype(np.int32)


def depth_sheet(camera: Camera, depth, mask=None, extend_px: float = 0.5) -> Slab:
    """Baseline "depth only, ground through the lowest point": the front depth map (camera
    z-depth, the frame of ``camera``) as the only surface, an open sheet, with the ground plane
    placed through its lowest point (``Slab.ground_z``)."""
    shape = (camera.height, camera.width)
    d = _require_2d("depth", depth, shape)
    valid = np.isfinite(d) & (d > 0)
    if mask is not None:
        valid &= np.asarray(mask, dtype=bool)
    if int(valid.sum()) < 3:
        raise ValueError("depth_sheet: fewer than 3 pixels with a positive depth")
    r = camera.rays(world=True)
    P = np.where(valid[..., None], camera.position + np.where(valid, d, 0.0)[..., None] * r, 0.0)
    ground_z = float(P[valid][:, 2].min())  # of the measured points, before the extension
    if extend_px:
        P = _extend(camera, P, np.where(valid, d, 0.0), silhouette_offsets(valid, extend_px))
    flat = np.flatnonzero(valid.ravel())
    vid = np.full(valid.size, -1, dtype=np.int64)
    vid[flat] = np.arange(len(flat))
    faces = vid[grid_triangles(valid)].astype(np.int32)
    return Slab(P.reshape(-1, 3)[flat], faces, P, P, valid, camera, ground_z)
