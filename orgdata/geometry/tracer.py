"""First-entry / last-exit ray tracer (Embree through ``embreex``) and ORG pixel-height labels.

geometry.md §4. For each pixel-centre ray the first hit ``P_f`` and the last exit ``P_b`` on the
object are found with two single-hit queries: the forward ray, and the reversed ray shot from
beyond the object's bounding sphere back toward the camera (its first hit is the original ray's
last exit). Intermediate crossings are ignored on purpose.

Embree works in float32; every hit is then re-intersected in float64 with the plane of the
triangle Embree reported, so labels carry ~1e-12 relative error instead of ~1e-7.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .camera import Camera

__all__ = ["Tracer", "TraceResult", "pixel_heights"]


@dataclass
class TraceResult:
    """Labels of one view, each ``(H, W)`` unless noted; NaN where there is no value.

    ``mask``: the pixel ray hits the object. ``point_front`` / ``point_back`` ``(H, W, 3)``: first
    entry and last exit in world coordinates. ``depth_front`` / ``depth_back``: camera z-depth.
    ``ph_front_px`` / ``ph_back_px``: image distance between the pixel centre and the projection
    of the point's foot ``(x, y, 0)``. ``foot_front_uv`` / ``foot_back_uv`` ``(H, W, 2)``: those
    projected feet. ``bbox``: traced pixel box ``(u0, v0, u1, v1)`` (end exclusive).
    ``invalid_feet``: number of hit pixels whose foot is not in front of the camera (their pixel
    height is NaN; a valid label set has 0). ``prim_front``: index of the first-hit triangle
    (-1 on background)."""

    mask: np.ndarray
    point_front: np.ndarray
    point_back: np.ndarray
    depth_front: np.ndarray
    depth_back: np.ndarray
    ph_front_px: np.ndarray
    ph_back_px: np.ndarray
    foot_front_uv: np.ndarray
    foot_back_uv: np.ndarray
    bbox: tuple[int, int, int, int]
    rays_traced: int
    invalid_feet: int
    prim_front: np.ndarray | None = None


def pixel_heights(camera: Camera, uv: np.ndarray, points: np.ndarray):
    """Pixel heights of world ``points`` (..., 3) seen at image positions ``uv`` (..., 2).

    Returns ``(ph_px, foot_uv, foot_ok)``: ``‖uv - π(x, y, 0)‖``, the projected feet, and whether
    each foot lies in front of the camera (where not, ``ph_px`` is NaN)."""
    feet = np.array(points, dtype=np.float64, copy=True)
    feet[..., 2] = 0.0
    foot_uv, z = camera.project(feet)
    ok = z > 0
    ph = np.linalg.norm(np.asarray(uv, dtype=np.float64) - foot_uv, axis=-1)
    ph = np.where(ok, ph, np.nan)
    return ph, foot_uv, ok


class Tracer:
    """Embree scene over a triangle soup ``(n, 3, 3)`` in world coordinates (float64 kept for
    the exact re-intersection).

    >>> tracer = Tracer(triangles)          # doctest: +SKIP
    >>> labels = tracer.trace(camera)       # doctest: +SKIP
    """

    def __init__(self, triangles: np.ndarray):
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        tris = np.asarray(triangles, dtype=np.float64)
        if tris.ndim != 3 or tris.shape[1:] != (3, 3):
            raise ValueError(f"triangles must be (n, 3, 3), got {tris.shape}")
        if len(tris) == 0:
            raise ValueError("triangles is empty: nothing to trace")
        if not np.isfinite(tris).all():
            raise ValueError("triangles contain NaN or inf coordinates")
        self.triangles = tris
        lo = tris.reshape(-1, 3).min(axis=0)
        hi = tris.reshape(-1, 3).max(axis=0)
        self.bounds = np.stack([lo, hi])
        # Embree is float32: work relative to the box centre to keep its precision.
        self.origin = (lo + hi) / 2.0
        self.radius = float(np.linalg.norm(tris.reshape(-1, 3) - self.origin, axis=1).max())
        self._v0 = tris[:, 0]
        e1 = tris[:, 1] - tris[:, 0]
        e2 = tris[:, 2] - tris[:, 0]
        self._normal = np.cross(e1, e2)
        self._scene = rtcore_scene.EmbreeScene()
        local = (tris - self.origin).reshape(-1, 3).astype(np.float32)
        faces = np.arange(len(local), dtype=np.int32).reshape(-1, 3)
        TriangleMesh(scene=self._scene, vertices=local, indices=faces)

    # low level ------------------------------------------------------------------------------
    def first_hits(self, origins: np.ndarray, directions: np.ndarray):
        """Nearest hit per ray. Returns ``(t, prim)``: distance along ``directions`` (in their
        units, float64, NaN on a miss) and the triangle index (-1 on a miss)."""
        origins = np.asarray(origins, dtype=np.float64)
        directions = np.asarray(directions, dtype=np.float64)
        res = self._scene.run((origins - self.origin).astype(np.float32),
                              directions.astype(np.float32), output=1)
        prim = np.asarray(res["primID"], dtype=np.int64)
        hit = prim >= 0
        t = np.full(len(origins), np.nan)
        if hit.any():
            n = self._normal[prim[hit]]
            denom = np.einsum("ij,ij->i", n, directions[hit])
            num = np.einsum("ij,ij->i", n, self._v0[prim[hit]] - origins[hit])
            tf = np.asarray(res["tfar"], dtype=np.float64)[hit]
            with np.errstate(divide="ignore", invalid="ignore"):
                exact = num / denom
            # Degenerate or grazing triangles: keep Embree's own distance.
            good = np.isfinite(exact) & (np.abs(exact - tf) <= 1e-3 * (np.abs(tf) + 1e-9) + 1e-6)
            t[hit] = np.where(good, exact, tf)
        return t, prim

    def projected_bbox(self, camera: Camera, pad: int = 1) -> tuple[int, int, int, int]:
        """Pixel box ``(u0, v0, u1, v1)`` (end exclusive) covering the object's bounding box;
        the whole image if any corner is behind the camera."""
        lo, hi = self.bounds
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                            for z in (lo[2], hi[2])])
        uv, z = camera.project(corners)
        W, H = camera.width, camera.height
        if not (z > 0).all():
            return 0, 0, W, H
        u0 = int(np.clip(np.floor(uv[:, 0].min()) - pad, 0, W))
        u1 = int(np.clip(np.ceil(uv[:, 0].max()) + pad + 1, 0, W))
        v0 = int(np.clip(np.floor(uv[:, 1].min()) - pad, 0, H))
        v1 = int(np.clip(np.ceil(uv[:, 1].max()) + pad + 1, 0, H))
        return u0, v0, u1, v1

    # labels ---------------------------------------------------------------------------------
    def trace(self, camera: Camera) -> TraceResult:
        """Trace every pixel centre inside the object's projected bounding box."""
        H, W = camera.height, camera.width
        u0, v0, u1, v1 = self.projected_bbox(camera)
        vv, uu = np.mgrid[v0:v1, u0:u1].astype(np.float64)
        u = uu.ravel()
        v = vv.ravel()
        d = camera.rays(u, v, world=True)  # z-depth 1 per unit of t
        C = camera.position
        org = np.broadcast_to(C, d.shape)
        t_f, prim_f = self.first_hits(org, d)
        hit = prim_f >= 0

        # Reversed rays from beyond the bounding sphere: first hit = last exit.
        dh = d[hit]
        oc = C - self.origin
        b = dh @ oc
        a2 = np.einsum("ij,ij->i", dh, dh)
        c = oc @ oc - self.radius ** 2
        disc = np.maximum(b * b - a2 * c, 0.0)
        t_out = (-b + np.sqrt(disc)) / a2 + 0.05 * self.radius / np.sqrt(a2)
        back_org = C + t_out[:, None] * dh
        t_b_rev, prim_b = self.first_hits(back_org, -dh)
        t_b = t_out - t_b_rev

        n = len(u)
        depth_f = np.full(n, np.nan)
        depth_b = np.full(n, np.nan)
        depth_f[hit] = t_f[hit]
        # A reversed ray always hits when the forward ray did; guard against grazing misses.
        depth_b[hit] = np.where(prim_b >= 0, t_b, t_f[hit])
        P_f = C + depth_f[:, None] * d
        P_b = C + depth_b[:, None] * d
        uv = np.stack([u, v], axis=-1)
        ph_f, foot_f, ok_f = pixel_heights(camera, uv, P_f)
        ph_b, foot_b, ok_b = pixel_heights(camera, uv, P_b)
        invalid = int(np.count_nonzero(hit & ~(ok_f & ok_b)))

        def full(x, ch=None):
            shape = (H, W) if ch is None else (H, W, ch)
            out = np.full(shape, np.nan)
            out[v0:v1, u0:u1] = x.reshape((v1 - v0, u1 - u0) + (() if ch is None else (ch,)))
            return out

        prim = np.full((H, W), -1, dtype=np.int64)
        prim[v0:v1, u0:u1] = prim_f.reshape(v1 - v0, u1 - u0)
        mask = np.zeros((H, W), dtype=bool)
        mask[v0:v1, u0:u1] = hit.reshape(v1 - v0, u1 - u0)
        return TraceResult(
            mask=mask,
            point_front=full(P_f, 3), point_back=full(P_b, 3),
            depth_front=full(depth_f), depth_back=full(depth_b),
            ph_front_px=full(np.where(hit, ph_f, np.nan)),
            ph_back_px=full(np.where(hit, ph_b, np.nan)),
            foot_front_uv=full(np.where(hit[:, None], foot_f, np.nan), 2),
            foot_back_uv=full(np.where(hit[:, None], foot_b, np.nan), 2),
            bbox=(u0, v0, u1, v1), rays_traced=n, invalid_feet=invalid, prim_front=prim,
        )
