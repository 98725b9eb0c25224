"""Re-render the placed slab from the background camera, textured from the object's image.

Embree traces the background camera's rays against the placed slab (``ss × ss`` stratified
sub-pixel rays per pixel, so the mask has soft, antialiased edges). Every hit ``X_b`` is taken back
into the object's frame (``X_o``, :meth:`~.placement.Placement.inverse`) and textured from the
object's image through the object's camera:

- **seen** texels: the segment from the object's camera centre to ``X_o`` reaches ``X_o``
  unoccluded (an Embree occlusion query on the unplaced slab, stopped short by
  :data:`VISIBLE_REL` of its length), and the image has object alpha there: the colour is the
  bilinear, premultiplied look-up at ``X_o``'s projection;
- **unseen** texels (the slab's back surface, its side walls, anything the object's camera did not
  see): the colour of the nearest seen texel in 3D, i.e. the front point (``Slab.front``) of the
  object pixel nearest to ``X_o``.

On the composite's outline (pixels whose sub-rays do not all hit), a seen texel is as opaque as
the object's matte (its image alpha, bilinear) at it, which rounds the pixel-square corners of
the slab's outline and keeps an antialiased photo's sub-pixel edge; elsewhere, and for unseen
surface, the slab is opaque. The pixel's alpha is the mean opacity of its sub-rays; its colour and
its ``seen`` value (the share textured from seen texels) are opacity-weighted means. The
render's ``coverage`` is the alpha-weighted mean of ``seen`` over the object's pixels (1 = every
texel of the composite was seen by the object's camera).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry.camera import Camera
from ..shadow.casting import OccluderScene, box_corners, image_window, premultiplied, sample_premultiplied
from ..shadow.slab import Slab
from .placement import Placement

__all__ = ["SlabRender", "render_slab", "VISIBLE_REL", "SEEN_ALPHA"]

#: A hit is seen by the object's camera when the segment from the camera to it, shortened by this
#: share of its length (~0.3 px of depth at a 300 px focal length), meets nothing.
VISIBLE_REL = 1e-3
#: ... and the object's image has at least this alpha at its projection (else the texel is off the
#: object: the slab's half-pixel rim beyond a thin alpha edge).
SEEN_ALPHA = 0.05
#: Rays per Embree batch (bounds the memory of one pass).
CHUNK_RAYS = 1 << 19


@dataclass
class SlabRender:
    """``rgb`` ``(H, W, 3)`` float32 straight colour in [0, 1] (0 where nothing was hit);
    ``alpha`` ``(H, W)`` float32 mean opacity of the sub-rays (0 for a miss); ``seen`` ``(H, W)``
    opacity-weighted share of them textured from texels the object's camera saw; ``coverage``: alpha-weighted mean of
    ``seen`` (NaN when nothing was hit); ``window``: the traced pixel box ``(y0, y1, x0, x1)``;
    ``rays``: sub-rays traced."""

    rgb: np.ndarray
    alpha: np.ndarray
    seen: np.ndarray
    coverage: float
    window: tuple[int, int, int, int]
    rays: int


#: Every sub-ray is moved by this many pixels: the slab's vertices lie on the object image's pixel
#: centres, and when the background camera equals the object's, Embree (float32) can miss all six
#: triangles around a vertex that a ray passes exactly through and report the back surface.
RAY_NUDGE_PX = (1.3e-3, 0.7e-3)


def _subpixel_offsets(ss: int) -> np.ndarray:
    """``(ss², 2)`` offsets of a regular ``ss × ss`` grid inside the pixel square around its centre
    (plus :data:`RAY_NUDGE_PX`)."""
    g = (np.arange(ss) + 0.5) / ss - 0.5
    du, dv = np.meshgrid(g, g)
    return np.stack([du.ravel(), dv.ravel()], axis=1) + np.asarray(RAY_NUDGE_PX)


class _Texture:
    """Colour look-up of object-frame points (module docstring)."""

    def __init__(self, slab: Slab, rgba: np.ndarray):
        from scipy.spatial import cKDTree  # lazy: scipy costs ~0.5 s to import

        self.camera = slab.camera
        self.rgba = np.asarray(rgba)
        self.pre = premultiplied(self.rgba)  # once, not per ray chunk
        self.scene = slab.scene()  # the unplaced slab, in the object's frame
        valid = slab.valid
        self.tree = cKDTree(slab.front[valid])
        self.texel_rgb = self.rgba[valid][:, :3].astype(np.float64) / 255.0

    def __call__(self, Xo: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(rgb (n, 3), seen (n,) bool, opacity (n,))`` for object-frame points ``Xo``."""
        C = self.camera.position
        d = Xo - C
        occluded = self.scene.occluded(np.broadcast_to(C, d.shape), d,
                                       np.full(len(d), 1.0 - VISIBLE_REL))
        rgb, a = sample_premultiplied(self.camera, self.pre, Xo)
        seen = ~occluded & (a >= SEEN_ALPHA)
        if (~seen).any():
            _, k = self.tree.query(Xo[~seen])
            rgb[~seen] = self.texel_rgb[k]
        # A seen texel is as opaque as the object's matte there: the slab's outline follows the
        # pixel squares, the interpolated matte rounds their corners (and keeps an antialiased
        # photo's sub-pixel edge). Surface the camera never saw (walls, back) is opaque. Used on
        # the composite's outline pixels only (render_slab).
        return rgb, seen, np.where(seen, np.clip(a, 0.0, 1.0), 1.0)


def render_slab(slab: Slab, rgba, placement: Placement, camera: Camera,
                supersample: int = 3, scene: OccluderScene | None = None) -> SlabRender:
    """Render ``slab`` (object frame, textured by ``rgba`` ``(H_o, W_o, 4)`` uint8 through
    ``slab.camera``) placed by ``placement``, from the background ``camera``. ``scene``: the
    placed slab's Embree scene if already built (``OccluderScene(placement.apply(slab.vertices),
    slab.faces)``)."""
    ss = int(supersample)
    if ss < 1:
        raise ValueError(f"supersample must be ≥ 1, got {supersample}")
    rgba = np.asarray(rgba)
    if rgba.shape[:2] != (slab.camera.height, slab.camera.width) or rgba.shape[2:] != (4,):
        raise ValueError(f"render_slab: rgba has shape {rgba.shape}, the object's camera is "
                         f"{slab.camera.width}x{slab.camera.height} (RGBA expected)")
    H, W = camera.height, camera.width
    scene_b = scene if scene is not None else OccluderScene(placement.apply(slab.vertices), slab.faces)
    win = image_window(camera, box_corners(scene_b.bounds), pad=1) or (0, H, 0, W)
    y0, y1, x0, x1 = win
    rgb = np.zeros((H, W, 3), np.float32)
    alpha = np.zeros((H, W), np.float32)
    seen = np.zeros((H, W), np.float32)
    if y1 <= y0 or x1 <= x0:
        return SlabRender(rgb, alpha, seen, float("nan"), win, 0)
    tex = _Texture(slab, rgba)
    offs = _subpixel_offsets(ss)
    n_sub = len(offs)
    rows_per_chunk = max(1, CHUNK_RAYS // max(1, (x1 - x0) * n_sub))
    C = camera.position
    rays = 0
    for r0 in range(y0, y1, rows_per_chunk):
        r1 = min(y1, r0 + rows_per_chunk)
        vv, uu = np.mgrid[r0:r1, x0:x1].astype(np.float64)
        u = (uu[..., None] + offs[:, 0]).ravel()
        v = (vv[..., None] + offs[:, 1]).ravel()
        d = camera.rays(u, v, world=True)
        t, prim = scene_b.first_hits(np.broadcast_to(C, d.shape), d)
        rays += len(d)
        hit = prim >= 0
        col = np.zeros((len(d), 3))
        vis = np.zeros(len(d))
        op = np.zeros(len(d))
        if hit.any():
            Xb = C + t[hit, None] * d[hit]
            col[hit], vis[hit], op[hit] = tex(placement.inverse(Xb))
        # per pixel: alpha = mean opacity of the sub-rays; colour and seen are opacity-weighted
        shape = (r1 - r0, x1 - x0, n_sub)
        op = op.reshape(shape)
        # The matte only softens the composite's outline: a pixel whose sub-rays all hit is inside
        # it (e.g. a top the object's camera saw at a grazing angle, near its own outline).
        op[hit.reshape(shape).all(axis=-1)] = 1.0
        w = op.sum(axis=-1)
        inv = np.where(w > 0, 1.0 / np.maximum(w, 1e-12), 0.0)
        rgb[r0:r1, x0:x1] = (col.reshape(shape + (3,)) * op[..., None]).sum(axis=2) * inv[..., None]
        alpha[r0:r1, x0:x1] = w / n_sub
        seen[r0:r1, x0:x1] = (vis.reshape(shape) * op).sum(axis=-1) * inv
    total = float(alpha.sum())
    coverage = float((alpha * seen).sum() / total) if total > 0 else float("nan")
    return SlabRender(rgb, alpha, seen, coverage, win, rays)
