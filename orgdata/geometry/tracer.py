"""First-entry / last-exit ray tracer (Embree through ``embreex``) and ORG pixel-height labels.

geometry.md §4. For each pixel-centre ray the first hit ``P_f`` and the last exit ``P_b`` on the
object are found with two single-hit queries: the forward ray, and the reversed ray shot from
beyond the object's bounding sphere back toward the camera (its first hit is the original ray's
last exit). Intermediate crossings are ignored on purpose.

Embree works in float32; every hit is then re-intersected in float64 with the plane of the
triangle Embree reported, so labels carry ~1e-12 relative error instead of ~1e-7.
"""
from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from .camera import Camera
from .fields import up_at

__all__ = ["Tracer", "TraceResult", "heights_from_depth", "bounding_sphere", "occlusion_query"]


def bounding_sphere(triangles: np.ndarray) -> tuple[np.ndarray, float]:
    """``(centre, radius)`` of the sphere the sampler frames: centred on the bounding box, through
    the farthest vertex. (What :class:`Tracer` exposes as ``origin``/``radius``, without building
    the Embree scene.)"""
    pts = np.asarray(triangles, dtype=np.float64).reshape(-1, 3)
    return _sphere(pts, pts.min(axis=0), pts.max(axis=0))


def _sphere(pts: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, float]:
    """:func:`bounding_sphere` of vertices ``pts`` (n, 3) whose box ``lo``/``hi`` is known."""
    origin = (lo + hi) / 2.0
    d = pts - origin
    # sqrt of the largest squared norm: the same float as the largest norm, at half the cost
    return origin, float(np.sqrt(np.add.reduce(d * d, axis=1).max()))


class TraceResult:
    """Labels of one view, each ``(H, W)`` unless noted; NaN where there is no value.

    ``mask``: the pixel ray hits the object. ``point_front`` / ``point_back`` ``(H, W, 3)``: first
    entry and last exit in world coordinates. ``depth_front`` / ``depth_back``: camera z-depth.
    ``ph_front_px`` / ``ph_back_px``: image distance between the pixel centre and the projection
    of the point's foot ``(x, y, 0)``. ``foot_front_uv`` / ``foot_back_uv`` ``(H, W, 2)``: those
    projected feet. ``prim_front``: index of the first-hit triangle (-1 on background).
    ``bbox``: traced pixel box ``(u0, v0, u1, v1)`` (end exclusive). ``rays_traced``: forward
    rays shot. ``invalid_feet``: number of hit pixels whose foot is not in front of the camera
    (their pixel height is NaN; a valid label set has 0).

    Values are kept per hit pixel (``rows``, ``cols``, ``values``) and spread into full images
    only when an attribute is first read: a 512² view holds ~30 MB of full float64 maps, and
    most callers need a few of them."""

    _FILL = {"prim_front": -1}

    def __init__(self, height: int, width: int, rows: np.ndarray, cols: np.ndarray,
                 values: dict[str, np.ndarray], bbox, rays_traced: int, invalid_feet: int):
        self.height, self.width = int(height), int(width)
        self.rows, self.cols, self.values = rows, cols, values
        self.bbox, self.rays_traced, self.invalid_feet = bbox, int(rays_traced), int(invalid_feet)
        self._full: dict[str, np.ndarray] = {}

    def _spread(self, name: str) -> np.ndarray:
        arr = self._full.get(name)
        if arr is None:
            x = self.values[name]
            fill = self._FILL.get(name, np.nan)
            arr = np.full((self.height, self.width) + x.shape[1:], fill, dtype=x.dtype)
            arr[self.rows, self.cols] = x
            self._full[name] = arr
        return arr

    @property
    def mask(self) -> np.ndarray:
        m = self._full.get("mask")
        if m is None:
            m = np.zeros((self.height, self.width), dtype=bool)
            m[self.rows, self.cols] = True
            self._full["mask"] = m
        return m

    point_front = property(lambda self: self._spread("point_front"))
    point_back = property(lambda self: self._spread("point_back"))
    depth_front = property(lambda self: self._spread("depth_front"))
    depth_back = property(lambda self: self._spread("depth_back"))
    ph_front_px = property(lambda self: self._spread("ph_front_px"))
    ph_back_px = property(lambda self: self._spread("ph_back_px"))
    foot_front_uv = property(lambda self: self._spread("foot_front_uv"))
    foot_back_uv = property(lambda self: self._spread("foot_back_uv"))
    prim_front = property(lambda self: self._spread("prim_front"))


def heights_from_depth(camera: Camera, u, v, depth, dtype=np.float64, feet: bool = False):
    """Pixel heights of the surface points at camera z-depth ``depth`` on the rays of the pixels
    ``(u, v)`` (geometry.md §4), closed form; the one implementation of "pixel height from depth"
    (the tracer's labels, format 5's reader, ``validate``).

    With ``a = R (0, 0, 1)``, ``r = K⁻¹ (u, v, 1)`` and ``X = depth · r`` the point's height is
    ``P_z = C_z + depth (a · r)``; its foot ``F = P - P_z e_z`` sits at ``X_F = X - P_z a`` in the
    camera frame, ``z_F = depth - P_z a_z``, and projects to ``p - (P_z / z_F) g`` with ``g`` the
    up-field vector of :func:`orgdata.geometry.fields.up_at`. Hence ``ph = |P_z| ‖g‖ / z_F``.

    ``u``, ``v``, ``depth`` broadcast (a row ``(1, W)``, a column ``(H, 1)`` and an ``(H, W)``
    depth map give the map; or three ``(n,)`` arrays). NaN where the depth is NaN (no surface)
    or the foot is not in front of the camera (``z_F ≤ 0``). ``dtype=np.float32``: ~1e-4 px at
    512², at a fraction of the cost (the training loader). Returns ``ph_px``, or with ``feet``
    ``(ph_px, foot_uv (..., 2), foot_ok)``."""
    K = np.asarray(camera.K, dtype=np.float64)
    a = camera.up
    t = dtype
    u = np.asarray(u, dtype=t)
    v = np.asarray(v, dtype=t)
    d = np.asarray(depth, dtype=t)
    # a · r: separable in u and v (a row and a column broadcast)
    s = (u - t(K[0, 2])) * t(a[0] / K[0, 0]) + ((v - t(K[1, 2])) * t(a[1] / K[1, 1]) + t(a[2]))
    gx, gy, n = up_at(K, camera.R, u, v, dtype=t, components=False)
    with np.errstate(invalid="ignore", divide="ignore"):
        pz = d * s  # in place from here: the loader calls this per item on 512² maps
        pz += t(camera.position[2])
        zf = pz * t(-a[2])
        zf += d
        k = np.divide(pz, zf, out=pz)
        behind = zf <= 0
        if behind.any():
            k[behind] = np.nan
        ph = np.abs(k, out=zf)
        ph *= n
    if not feet:
        return ph
    foot = np.stack(np.broadcast_arrays(u - k * gx, v - k * gy), axis=-1)
    return ph, foot, ~behind & np.isfinite(k)


def occlusion_query(scene, origin: np.ndarray, origins, directions, t_max=None, threads: int = 1) -> np.ndarray:
    """Embree's occlusion query (any hit, float32) on an ``embreex`` ``scene`` whose vertices
    are stored relative to ``origin``: ``(n,)`` bool, True where the ray from ``origins`` (n, 3)
    along ``directions`` (n, 3) hits within ``(0, t_max]`` (scalar or ``(n,)``; None:
    unbounded). Batches of ≥ 64k rays are split over ``threads`` threads."""
    o32 = (np.asarray(origins, dtype=np.float64) - origin).astype(np.float32)
    d32 = np.asarray(directions, dtype=np.float32)
    n = len(o32)
    if n == 0:
        return np.zeros(0, dtype=bool)
    far = None if t_max is None else np.broadcast_to(
        np.minimum(np.asarray(t_max, dtype=np.float64), 1e30).astype(np.float32), (n,))
    k = min(int(threads), max(1, n // 32768))
    cuts = np.linspace(0, n, k + 1).astype(int)

    def part(i):
        a, b = cuts[i], cuts[i + 1]
        return scene.run(o32[a:b], d32[a:b], dists=None if far is None else far[a:b].copy(), query="OCCLUDED")

    if k <= 1:
        res = part(0)
    else:
        with ThreadPoolExecutor(k) as ex:
            res = np.concatenate(list(ex.map(part, range(k))))
    return np.asarray(res) >= 0  # embreex: 0 occluded, -1 free


class Tracer:
    """Embree scene over a triangle soup ``(n, 3, 3)`` in world coordinates (float64 kept for
    the exact re-intersection).

    >>> tracer = Tracer(triangles)          # doctest: +SKIP
    >>> labels = tracer.trace(camera)       # doctest: +SKIP
    """

    def __init__(self, triangles: np.ndarray, threads: int | None = None):
        # lazy: embreex wheels exist for few platforms; heights_from_depth (the loader's) needs none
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
        #: Embree queries of ≥ 64k rays are split over this many threads (default: cores, ≤ 4).
        self.threads = int(threads) if threads else min(4, os.cpu_count() or 1)
        pts = tris.reshape(-1, 3)
        self.bounds = np.stack([pts.min(axis=0), pts.max(axis=0)])
        # Embree is float32: work relative to the box centre to keep its precision.
        self.origin, self.radius = _sphere(pts, *self.bounds)
        self._v0 = tris[:, 0]
        e1 = tris[:, 1] - tris[:, 0]
        e2 = tris[:, 2] - tris[:, 0]
        self._normal = np.cross(e1, e2)
        self._unique = None  # (unique vertices, faces into them): only :meth:`coverage` needs them
        self._scene = rtcore_scene.EmbreeScene()
        local = (tris - self.origin).reshape(-1, 3).astype(np.float32)
        faces = np.arange(len(local), dtype=np.int32).reshape(-1, 3)
        TriangleMesh(scene=self._scene, vertices=local, indices=faces)

    # low level ------------------------------------------------------------------------------
    def _run(self, origins32: np.ndarray, directions32: np.ndarray, output=None):
        """Embree query, split over threads for large batches (embreex releases the GIL)."""
        n = len(origins32)
        threads = min(self.threads, max(1, n // 32768))
        if threads <= 1:
            return self._scene.run(origins32, directions32, output=output)

        cuts = np.linspace(0, n, threads + 1).astype(int)
        with ThreadPoolExecutor(threads) as ex:
            parts = list(ex.map(lambda i: self._scene.run(origins32[cuts[i]:cuts[i + 1]],
                                                          directions32[cuts[i]:cuts[i + 1]],
                                                          output=output), range(threads)))
        if output is None:
            return np.concatenate(parts)
        return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}

    def any_hits(self, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """``(n,)`` bool: whether each ray ``origins + t · directions`` (``(n, 3)`` world, t > 0)
        hits any triangle (Embree's occlusion query: no nearest hit, no distance); :meth:`occluded`
        without a bound."""
        return self.occluded(origins, directions)

    def first_hits(self, origins: np.ndarray, directions: np.ndarray):
        """Nearest hit per ray. Returns ``(t, prim)``: distance along ``directions`` (in their
        units, float64, NaN on a miss) and the triangle index (-1 on a miss).

        Embree reports only the triangle; the distance is recomputed in float64 from that
        triangle's plane (Embree's own float32 distance is used for degenerate triangles)."""
        origins = np.asarray(origins, dtype=np.float64)
        directions = np.asarray(directions, dtype=np.float64)
        o32 = (origins - self.origin).astype(np.float32)
        d32 = directions.astype(np.float32)
        prim = np.asarray(self._run(o32, d32), dtype=np.int64)
        hit = np.flatnonzero(prim >= 0)
        t = np.full(len(origins), np.nan)
        if len(hit):
            ph = prim[hit]
            n = self._normal[ph]
            dh = directions[hit]
            denom = np.einsum("ij,ij->i", n, dh)
            num = np.einsum("ij,ij->i", n, self._v0[ph] - origins[hit])
            with np.errstate(divide="ignore", invalid="ignore"):
                exact = num / denom
            t[hit] = exact
            bad = hit[~(np.isfinite(exact) & (exact >= 0))]
            if len(bad):  # degenerate / grazing: keep Embree's float32 distance
                res = self._scene.run(o32[bad], d32[bad], output=1)
                t[bad] = np.where(np.asarray(res["primID"]) >= 0, res["tfar"], np.nan)
        return t, prim

    def occluded(self, origins: np.ndarray, directions: np.ndarray, t_max=None) -> np.ndarray:
        """Shadow rays: ``(n,)`` bool, True where the ray from ``origins`` (n, 3) along
        ``directions`` (n, 3) hits a triangle within ``(0, t_max]`` (in the directions' units;
        a scalar or ``(n,)``; None: unbounded). :func:`occlusion_query` on this scene."""
        return occlusion_query(self._scene, self.origin, origins, directions, t_max, self.threads)

    def coverage(self, camera: Camera, pad: int = 1) -> np.ndarray | None:
        """Conservative ``(H, W)`` mask of pixels whose centre can hit the object: the union of
        the projected triangles' pixel boxes (each grown by ``pad``), built with a 2D difference
        array in O(triangles + pixels). None if some vertex is not in front of the camera."""
        H, W = camera.height, camera.width
        if self._unique is None:  # an np.unique over 3 n vertices: seconds for a 1M-triangle mesh
            verts, inv = np.unique(self.triangles.reshape(-1, 3), axis=0, return_inverse=True)
            self._unique = (verts, inv.reshape(-1, 3))
        verts, faces = self._unique
        uv, z = camera.project(verts)  # unique vertices: far fewer than 3 per triangle
        if not (z > 0).all():
            return None
        uf = np.floor(uv[:, 0]).astype(np.int32)[faces]
        vf = np.floor(uv[:, 1]).astype(np.int32)[faces]
        u0 = np.clip(uf.min(1) - pad, 0, W)
        u1 = np.clip(uf.max(1) + pad + 2, 0, W)
        v0 = np.clip(vf.min(1) - pad, 0, H)
        v1 = np.clip(vf.max(1) + pad + 2, 0, H)
        keep = (u1 > u0) & (v1 > v0)
        u0, u1, v0, v1 = u0[keep], u1[keep], v0[keep], v1[keep]
        Wp = W + 1
        idx = np.concatenate([v0 * Wp + u0, v0 * Wp + u1, v1 * Wp + u0, v1 * Wp + u1])
        sign = np.repeat(np.array([1.0, -1.0, -1.0, 1.0]), len(u0))
        diff = np.bincount(idx, weights=sign, minlength=(H + 1) * Wp)  # far faster than np.add.at
        cov = diff.reshape(H + 1, Wp).cumsum(0).cumsum(1)[:H, :W]
        return cov > 0.5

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
        """Trace the pixel centres that can see the object: those inside the projected bounding
        box and, for meshes with few triangles per box pixel, covered by some projected
        triangle's pixel box (:meth:`coverage`)."""
        H, W = camera.height, camera.width
        u0, v0, u1, v1 = self.projected_bbox(camera)
        # Coverage costs ~0.2 µs per triangle, a miss ray ~0.05 µs: only worth it when the
        # mesh is coarse compared with the box (e.g. a box or a low-poly asset).
        cov = None
        if 8 * len(self.triangles) < (u1 - u0) * (v1 - v0):
            cov = self.coverage(camera)
        if cov is None:
            vi, ui = (g.ravel() for g in np.mgrid[v0:v1, u0:u1])
        else:
            vi, ui = np.nonzero(cov[v0:v1, u0:u1])
            vi, ui = vi + v0, ui + u0
        u = ui.astype(np.float64)
        v = vi.astype(np.float64)
        rc = camera.rays(u, v, world=False)  # camera frame, z = 1
        d = rc @ camera.R  # world directions; P = C + depth · d
        C = camera.position
        t_f, prim_f = self.first_hits(np.broadcast_to(C, d.shape), d)
        hit = prim_f >= 0

        # Reversed rays from beyond the bounding sphere: first hit = last exit.
        dh = d[hit]
        oc = C - self.origin
        b = dh @ oc
        a2 = np.einsum("ij,ij->i", dh, dh)
        c = oc @ oc - self.radius ** 2
        disc = np.maximum(b * b - a2 * c, 0.0)
        t_out = (-b + np.sqrt(disc)) / a2 + 0.05 * self.radius / np.sqrt(a2)
        t_b_rev, prim_b = self.first_hits(C + t_out[:, None] * dh, -dh)
        # A reversed ray always hits when the forward ray did; guard against grazing misses.
        depth_f = t_f[hit]
        depth_b = np.where(prim_b >= 0, t_out - t_b_rev, depth_f)

        out = {}
        for name, depth in (("front", depth_f), ("back", depth_b)):
            P = C + depth[:, None] * dh
            ph, foot, ok = heights_from_depth(camera, u[hit], v[hit], depth, feet=True)
            out[name] = (P, depth, ph, foot, ok)
        invalid = int(np.count_nonzero(~(out["front"][4] & out["back"][4])))

        (Pf, df, phf, ff, _), (Pb, db, phb, fb, _) = out["front"], out["back"]
        values = {"point_front": Pf, "point_back": Pb, "depth_front": df, "depth_back": db,
                  "ph_front_px": phf, "ph_back_px": phb, "foot_front_uv": ff,
                  "foot_back_uv": fb, "prim_front": prim_f[hit]}
        return TraceResult(H, W, vi[hit], ui[hit], values, (u0, v0, u1, v1), len(u), invalid)
