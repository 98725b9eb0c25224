"""Shadows and reflections of a mesh on the ground plane, traced in 3D with Embree.

For every image pixel the camera ray meets the ground plane ``z = ground_z`` at ``G`` (pixels at
or above the horizon have no ground). From ``G``:

- **hard shadow**: one ray toward the light (a direction for a sun, the segment to the position
  for a point light); shadow = it hits the mesh;
- **soft shadow**: the light is a disc of angular diameter ``softness_deg`` seen from the object
  (a sun of that angle, or a spherical light of radius ``distance · tan(softness/2)``); stratified
  jittered samples over the disc, shadow = fraction occluded;
- **reflection**: the camera ray reflected at the ground (mirror), or at normals tilted by a
  Gaussian of ``glossiness_deg`` (glossy, averaged over samples); where the reflected ray hits
  the mesh the object's colour is looked up by projecting the hit into the image.

This is exact 3D ray casting for any camera pitch and roll; the 2D "xyh" shortcut of
pixel-height shadow papers (shadows drawn in image space) is only exact for pitch 0 and is not
used.

Light directions use the ground frame (Z up): azimuth 0 points along +Y and grows toward +X
(like the camera yaw), elevation is the angle above the ground. The direction returned by
:func:`light_direction` points from the scene **toward** the light.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry.camera import Camera
from ..geometry.tracer import Tracer, occlusion_query

__all__ = ["OccluderScene", "Light", "light_direction", "ground_points", "hard_shadow", "soft_shadow",
           "reflection", "disc_samples", "image_window", "box_corners", "sample_colour", "premultiplied",
           "sample_premultiplied"]


class OccluderScene:
    """Embree scene over an indexed mesh (``vertices (m, 3)``, ``faces (n, 3)``) for shadow and
    reflection rays: the slab shares every vertex among ~4 triangles, so this builds several
    times faster than :class:`~orgdata.geometry.tracer.Tracer`'s triangle soup. Hit distances
    are Embree's float32 (relative to the box centre), ample for masks and colour look-ups;
    labels need :class:`Tracer`'s float64 re-intersection instead. Same ``bounds`` /
    ``first_hits`` interface, plus :meth:`occluded`."""

    def __init__(self, vertices, faces):
        from embreex import rtcore_scene  # lazy: embreex wheels exist for few platforms
        from embreex.mesh_construction import TriangleMesh

        v = np.asarray(vertices, dtype=np.float64)
        f = np.asarray(faces)
        if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
            raise ValueError(f"OccluderScene: need vertices (m, 3) and faces (n>0, 3), got "
                             f"{v.shape} and {f.shape}")
        if not np.isfinite(v).all():
            raise ValueError("OccluderScene: vertices contain NaN or inf")
        lo, hi = v.min(axis=0), v.max(axis=0)
        self.bounds = np.stack([lo, hi])
        self.origin = (lo + hi) / 2.0
        self._scene = rtcore_scene.EmbreeScene()
        TriangleMesh(scene=self._scene, vertices=(v - self.origin).astype(np.float32),
                     indices=np.ascontiguousarray(f, dtype=np.int32))

    def first_hits(self, origins, directions):
        """``(t, prim)``: distance along ``directions`` (NaN on a miss) and triangle (-1)."""
        o = (np.asarray(origins, dtype=np.float64) - self.origin).astype(np.float32)
        res = self._scene.run(o, np.asarray(directions, dtype=np.float32), output=1)
        prim = np.asarray(res["primID"], dtype=np.int64)
        t = np.where(prim >= 0, np.asarray(res["tfar"], dtype=np.float64), np.nan)
        return t, prim

    def occluded(self, origins, directions, t_max=None) -> np.ndarray:
        """Bool per ray: any hit within ``(0, t_max]`` (None = unbounded)."""
        return occlusion_query(self._scene, self.origin, origins, directions, t_max)


#: Glossy normal slopes are clipped at this many standard deviations (bounds the lobe).
GLOSS_CLIP = 3.5


def light_direction(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """Unit vector toward the light: ``(cos e sin a, cos e cos a, sin e)`` (azimuth 0 = +Y,
    positive toward +X; elevation above the ground plane)."""
    a, e = np.radians(float(azimuth_deg)), np.radians(float(elevation_deg))
    return np.array([np.cos(e) * np.sin(a), np.cos(e) * np.cos(a), np.sin(e)])


@dataclass(frozen=True)
class Light:
    """A sun (``distance=None``) or a point light at ``distance`` from ``target`` along the
    direction ``(azimuth_deg, elevation_deg)``; ``softness_deg``: angular diameter of the light
    seen from the target (0 = hard)."""

    azimuth_deg: float
    elevation_deg: float
    softness_deg: float = 0.0
    distance: float | None = None

    def __post_init__(self):
        if not -90.0 <= float(self.elevation_deg) <= 90.0:
            raise ValueError(f"light elevation must be in [-90, 90] degrees, got {self.elevation_deg}")
        if not 0.0 <= float(self.softness_deg) < 180.0:
            raise ValueError(f"light softness must be in [0, 180) degrees, got {self.softness_deg}")
        if self.distance is not None and not float(self.distance) > 0:
            raise ValueError(f"point light distance must be > 0, got {self.distance}")

    @property
    def direction(self) -> np.ndarray:
        return light_direction(self.azimuth_deg, self.elevation_deg)

    def position(self, target) -> np.ndarray | None:
        """Point-light position for an object at ``target`` (None for a sun)."""
        if self.distance is None:
            return None
        return np.asarray(target, dtype=np.float64) + float(self.distance) * self.direction


def ground_points(camera: Camera, ground_z: float = 0.0):
    """Where each pixel's camera ray meets ``z = ground_z``: ``(G (H, W, 3), ray (H, W, 3),
    ok (H, W))``; ``ok`` is False at or above the horizon (and where the camera is not above
    the plane). ``ray`` is the world direction ``Rᵀ K⁻¹ (u, v, 1)``."""
    r = camera.rays(world=True)
    h = camera.position[2] - ground_z
    rz = r[..., 2]
    ok = (rz < -1e-9 * np.linalg.norm(r, axis=-1)) & (h > 0)
    t = np.where(ok, -h / np.where(ok, rz, -1.0), 0.0)
    G = camera.position + t[..., None] * r
    G[..., 2] = ground_z
    return G, r, ok


def _box_candidates(origins, dirs, bounds, t_max=None):
    """Rays ``origin + t·dir`` (t in [0, t_max]) that meet the axis-aligned box: cheap filter."""
    lo, hi = bounds
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / dirs
        t0 = (lo - origins) * inv
        t1 = (hi - origins) * inv
    tmin = np.nanmax(np.minimum(t0, t1), axis=-1)
    tmax = np.nanmin(np.maximum(t0, t1), axis=-1)
    tmin = np.maximum(tmin, 0.0)
    if t_max is not None:
        tmax = np.minimum(tmax, t_max)
    return tmax >= tmin


def _pad_bounds(tracer: Tracer, rel: float = 1e-3) -> np.ndarray:
    lo, hi = tracer.bounds
    pad = rel * float(np.linalg.norm(hi - lo)) + 1e-9
    return np.stack([lo - pad, hi + pad])


def _occluded(tracer: Tracer | OccluderScene, origins, dirs, t_max=None) -> np.ndarray:
    """Bool per ray: the mesh is hit within ``(0, t_max]`` (``t_max`` None = anywhere ahead)."""
    out = np.zeros(len(origins), dtype=bool)
    cand = _box_candidates(origins, dirs, _pad_bounds(tracer),
                           None if t_max is None else t_max)
    if cand.any():
        tm = None if t_max is None else (t_max[cand] if np.ndim(t_max) else t_max)
        out[cand] = tracer.occluded(origins[cand], dirs[cand], tm)
    return out


def _select(camera, ground_z, skip, window=None):
    """Ground points of the pixels inside ``window`` (``(y0, y1, x0, x1)``, None = all) that are
    not skipped; returns (G, r, ok, flat indices into the full image of the window's pixels)."""
    H, W = camera.height, camera.width
    y0, y1, x0, x1 = (0, H, 0, W) if window is None else window
    cam = camera if window is None else camera.cropped(x0, y0, x1 - x0, y1 - y0)
    G, r, ok = ground_points(cam, ground_z)
    if skip is not None:
        ok = ok & ~np.asarray(skip, dtype=bool)[y0:y1, x0:x1]
    flat = (np.arange(y0, y1)[:, None] * W + np.arange(x0, x1)[None, :])
    return G, r, ok, flat


def box_corners(bounds) -> np.ndarray:
    """The 8 corners (8, 3) of the axis-aligned box ``bounds = (lo, hi)``."""
    lo, hi = bounds
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])


def image_window(camera: Camera, pts: np.ndarray | None, pad: int = 2):
    """Pixel box ``(y0, y1, x0, x1)`` around the projections of points ``pts`` ``(n, 3)``: the image of
    their convex hull (projection keeps convexity for points in front of the camera); None (the
    whole image) when some point is behind the camera or unbounded."""
    if pts is None or not np.isfinite(pts).all():
        return None
    uv, z = camera.project(pts)
    if not (z > 0).all():
        return None
    H, W = camera.height, camera.width
    x0 = int(np.clip(np.floor(uv[:, 0].min()) - pad, 0, W))
    x1 = int(np.clip(np.ceil(uv[:, 0].max()) + pad + 1, 0, W))
    y0 = int(np.clip(np.floor(uv[:, 1].min()) - pad, 0, H))
    y1 = int(np.clip(np.ceil(uv[:, 1].max()) + pad + 1, 0, H))
    return (y0, max(y1, y0), x0, max(x1, x0))


def _shadow_footprint(bounds, ground_z: float, directions=None, position=None) -> np.ndarray | None:
    """Ground points whose convex hull contains the shadow of the box ``bounds``: the corners
    moved along the light rays onto ``z = ground_z`` (and the box's bottom corners). ``directions``
    (k, 3) toward a sun, or a point light ``position``. None when the shadow is unbounded."""
    c = box_corners(bounds)
    base = c.copy()
    base[:, 2] = ground_z
    out = [base]
    h = c[:, 2] - ground_z
    if position is None:
        for L in np.atleast_2d(directions):
            if L[2] <= 1e-6:
                return None
            out.append(c - (h / L[2])[:, None] * L)
    else:
        P = np.asarray(position, dtype=np.float64)
        if not (P[2] - ground_z > h.max() * (1 + 1e-6) + 1e-9):
            return None  # a corner at or above the light: its shadow reaches the horizon
        t = (P[2] - ground_z) / (P[2] - c[:, 2])
        out.append(P + t[:, None] * (c - P))
    return np.concatenate(out)


def _paste(camera, flat, ok, values, dtype=np.float32, ch=None):
    n = camera.height * camera.width
    out = np.zeros((n,) if ch is None else (n, ch), dtype=dtype)
    out[flat[ok]] = values
    return out.reshape((camera.height, camera.width) + (() if ch is None else (ch,)))


def _target(tracer: Tracer, ground_z: float) -> np.ndarray:
    lo, hi = tracer.bounds
    return np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, ground_z])


def hard_shadow(tracer, camera: Camera, light: Light, ground_z: float = 0.0,
                skip=None) -> np.ndarray:
    """``(H, W)`` float32, 1 where the ground point of the pixel is in the mesh's shadow.

    ``tracer``: a :class:`~orgdata.geometry.tracer.Tracer` or :class:`OccluderScene`
    (``Slab.scene()``); anything with ``bounds`` and ``first_hits``.

    ``skip``: ``(H, W)`` bool pixels not to trace (e.g. the object itself: its ground is hidden)."""
    P = light.position(_target(tracer, ground_z))
    b = _pad_bounds(tracer)
    win = image_window(camera, _shadow_footprint(b, ground_z, light.direction, P))
    G, _, ok, flat = _select(camera, ground_z, skip, win)
    o = G[ok]
    if P is None:
        d = np.broadcast_to(light.direction, o.shape)
        occ = _occluded(tracer, o, d)
    else:
        d = P - o
        occ = _occluded(tracer, o, d, np.ones(len(o)))
    return _paste(camera, flat, ok, occ)


def disc_samples(n: int, rng: np.random.Generator, count: int) -> np.ndarray:
    """``(count, n, 2)`` jittered stratified points on the unit disc (a ``k×k`` grid,
    ``k = ceil(√n)``, of strata mapped by Shirley's concentric map; each row its own jitter)."""
    k = int(np.ceil(np.sqrt(n)))
    g = (np.arange(k * k) % k, np.arange(k * k) // k)
    su = (g[0][None] + rng.random((count, k * k))) / k
    sv = (g[1][None] + rng.random((count, k * k))) / k
    a, b = 2 * su - 1, 2 * sv - 1
    use_a = np.abs(a) > np.abs(b)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where(use_a, a, b)
        phi = np.where(use_a, (np.pi / 4) * (b / a), np.pi / 2 - (np.pi / 4) * (a / b))
    phi = np.where((a == 0) & (b == 0), 0.0, phi)
    pts = np.stack([r * np.cos(phi), r * np.sin(phi)], axis=-1)
    if k * k != n:  # keep n strata spread evenly
        sel = np.round(np.linspace(0, k * k - 1, n)).astype(np.int64)
        pts = pts[:, sel]
    return pts


def _basis(w: np.ndarray):
    """Two unit vectors orthogonal to unit ``w`` (3,)."""
    a = np.array([1.0, 0.0, 0.0]) if abs(w[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(w, a)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(w, e1)


def soft_shadow(tracer: Tracer, camera: Camera, light: Light, samples: int = 32,
                ground_z: float = 0.0, skip=None, seed: int = 0) -> np.ndarray:
    """``(H, W)`` float32 fraction of the light disc hidden by the mesh (0…1).

    ``light.softness_deg`` is the disc's angular diameter seen from the object; 0 gives
    :func:`hard_shadow`. ``samples`` stratified jittered rays per pixel (a different jitter per
    pixel, seeded by ``seed``: deterministic)."""
    if light.softness_deg <= 0 or samples <= 1:
        return hard_shadow(tracer, camera, light, ground_z, skip)
    w = light.direction
    e1, e2 = _basis(w)
    tan_half = np.tan(np.radians(light.softness_deg) / 2)
    P = light.position(_target(tracer, ground_z))
    b = _pad_bounds(tracer)
    ring = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    rim = np.cos(ring)[:, None] * e1 + np.sin(ring)[:, None] * e2
    if P is None:
        dirs = w + tan_half * 1.05 * rim  # the footprint of every direction in the cone
        foot = _shadow_footprint(b, ground_z, dirs / np.linalg.norm(dirs, axis=1, keepdims=True))
    else:
        radius = float(light.distance) * tan_half
        foot = None
        parts = [_shadow_footprint(b, ground_z, position=q) for q in P + 1.05 * radius * rim]
        if all(f is not None for f in parts):
            foot = np.concatenate(parts)
    win = image_window(camera, foot)
    G, _, ok, flat = _select(camera, ground_z, skip, win)
    o = G[ok]
    n = len(o)
    rng = np.random.default_rng(seed)
    disc = disc_samples(samples, rng, n)  # (n, s, 2)
    if P is None:
        # Directions inside the sun's cone (tangent-plane disc, then normalised).
        d = w + tan_half * (disc[..., :1] * e1 + disc[..., 1:] * e2)
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        occ = _occluded(tracer, np.repeat(o, samples, axis=0), d.reshape(-1, 3))
    else:
        pts = P + radius * (disc[..., :1] * e1 + disc[..., 1:] * e2)  # (n, s, 3)
        d = (pts - o[:, None]).reshape(-1, 3)
        occ = _occluded(tracer, np.repeat(o, samples, axis=0), d, np.ones(len(d)))
    frac = occ.reshape(n, samples).mean(axis=1) if n else np.zeros(0)
    return _paste(camera, flat, ok, frac)


def sample_colour(camera: Camera, rgba: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear lookup of the object's straight-alpha RGBA ``(H, W, 4)`` uint8 at the projections
    of ``X`` (n, 3) into ``camera``: premultiplied interpolation (no background colour bleeds into
    the object's edge), returned as straight RGB (n, 3) in [0, 1] and alpha (n,) (0 for points
    behind the camera). Callers that look up one image many times convert it once with
    :func:`premultiplied` and call :func:`sample_premultiplied`."""
    return sample_premultiplied(camera, premultiplied(rgba), X)


def premultiplied(rgba: np.ndarray) -> np.ndarray:
    """Straight-alpha RGBA ``(H, W, 4)`` uint8 → premultiplied float64 in [0, 1]."""
    img = np.asarray(rgba).astype(np.float64) / 255.0
    return np.concatenate([img[..., :3] * img[..., 3:], img[..., 3:]], axis=-1)


def sample_premultiplied(camera: Camera, pre: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`sample_colour` on an image already converted by :func:`premultiplied`."""
    H, W = pre.shape[:2]
    uv, z = camera.project(X)
    uv = np.where(np.isfinite(uv), uv, 0.0)
    u = np.clip(uv[:, 0], 0, W - 1)
    v = np.clip(uv[:, 1], 0, H - 1)
    u0 = np.minimum(np.floor(u).astype(np.int64), W - 2 if W > 1 else 0)
    v0 = np.minimum(np.floor(v).astype(np.int64), H - 2 if H > 1 else 0)
    fu, fv = u - u0, v - v0
    u1, v1 = np.minimum(u0 + 1, W - 1), np.minimum(v0 + 1, H - 1)
    c = (pre[v0, u0] * ((1 - fu) * (1 - fv))[:, None] + pre[v0, u1] * (fu * (1 - fv))[:, None]
         + pre[v1, u0] * ((1 - fu) * fv)[:, None] + pre[v1, u1] * (fu * fv)[:, None])
    a = c[:, 3]
    rgb = np.where(a[:, None] > 1e-6, c[:, :3] / np.maximum(a, 1e-6)[:, None], 0.0)
    return rgb, np.where(z > 0, np.clip(a, 0.0, 1.0), 0.0)


def reflection(tracer: Tracer, camera: Camera, rgba, ground_z: float = 0.0, skip=None,
               glossiness_deg: float = 0.0, samples: int = 16, seed: int = 0):
    """Mirror (``glossiness_deg = 0``) or glossy reflection of the mesh in the ground.

    Returns ``(rgb (H, W, 3) float32 straight colour, coverage (H, W) float32)``: coverage is
    the fraction of reflected rays that hit the mesh (0/1 for a mirror); the colour is the mean
    over the hits. ``rgba``: the image
    ``(H, W, 4)`` uint8 the colours are looked up in (hits project into it). Glossy: each of
    ``samples`` rays reflects at a normal tilted by a 2D Gaussian of ``glossiness_deg``
    (standard deviation per axis, in slope; clipped at :data:`GLOSS_CLIP` σ), rays that end up
    below the ground count as misses."""
    rgba = np.asarray(rgba)
    if rgba.shape[:2] != (camera.height, camera.width) or rgba.ndim != 3 or rgba.shape[2] != 4:
        raise ValueError(f"reflection: rgba has shape {rgba.shape}, expected "
                         f"({camera.height}, {camera.width}, 4)")
    # Mirror rays that can reach the box are camera rays toward the mirrored box (a glossy lobe
    # widens that: no window then).
    mirrored = box_corners(_pad_bounds(tracer))
    mirrored[:, 2] = 2 * ground_z - mirrored[:, 2]
    win = image_window(camera, mirrored) if glossiness_deg <= 0 else None
    G, r, ok, flat = _select(camera, ground_z, skip, win)
    o = G[ok]
    d = r[ok]
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    s = 1 if glossiness_deg <= 0 else max(1, int(samples))
    sigma = np.tan(np.radians(glossiness_deg)) if s > 1 else 0.0
    if s > 1:
        # Only pixels whose reflected lobe can reach the box's bounding sphere get samples: a
        # normal tilted by α turns the mirror ray by at most 2α; slopes are clipped at 3.5 σ.
        lo, hi = _pad_bounds(tracer)
        c, rho = (lo + hi) / 2, float(np.linalg.norm(hi - lo)) / 2
        v = c - o
        dist = np.linalg.norm(v, axis=1)
        m = d * np.array([1.0, 1.0, -1.0])
        ang = np.arccos(np.clip(np.einsum("ij,ij->i", m, v) / np.maximum(dist, 1e-12), -1, 1))
        reach = 2 * np.arctan(GLOSS_CLIP * sigma) + np.arcsin(np.clip(rho / np.maximum(dist, 1e-12), 0, 1))
        keep = (ang <= reach) | (dist <= rho)
        ok = ok.copy()
        ok[ok] = keep
        o, d = o[keep], d[keep]
    n_px = len(o)
    if s == 1:
        nrm = np.broadcast_to(np.array([0.0, 0.0, 1.0]), (n_px, 1, 3))
    else:
        rng = np.random.default_rng(seed)
        slope = sigma * rng.standard_normal((n_px, s, 2))
        norm = np.linalg.norm(slope, axis=-1, keepdims=True)
        slope *= np.minimum(1.0, GLOSS_CLIP * sigma / np.maximum(norm, 1e-300))
        nrm = np.concatenate([-slope, np.ones((n_px, s, 1))], axis=-1)
        nrm /= np.linalg.norm(nrm, axis=-1, keepdims=True)
    dd = d[:, None, :]
    refl = dd - 2 * np.sum(dd * nrm, axis=-1, keepdims=True) * nrm  # (n, s, 3)
    refl = refl.reshape(-1, 3)
    org = np.repeat(o, s, axis=0)
    up = refl[:, 2] > 1e-9
    col = np.zeros((len(refl), 3))
    cov = np.zeros(len(refl))
    cand = np.flatnonzero(up)
    cand = cand[_box_candidates(org[cand], refl[cand], _pad_bounds(tracer))]
    if len(cand):
        t, prim = tracer.first_hits(org[cand], refl[cand])
        hit = prim >= 0
        hi = cand[hit]
        X = org[hi] + t[hit, None] * refl[hi]
        rgb, a = sample_colour(camera, rgba, X)
        # Coverage is the hit itself. A hit seen only in the mirror (the underside) projects
        # next to the silhouette, where the alpha-weighted look-up still gives the edge colour;
        # one that lands on no object pixel at all takes the object's mean colour.
        if (a <= 1e-3).any():
            obj = rgba[..., 3] > 127
            mean = (rgba[obj, :3].astype(np.float64).mean(axis=0) / 255.0 if obj.any()
                    else np.zeros(3))
            rgb[a <= 1e-3] = mean
        col[hi] = rgb
        cov[hi] = 1.0
    cov = cov.reshape(n_px, s)
    csum = col.reshape(n_px, s, 3).sum(axis=1)
    c = cov.sum(axis=1)
    rgb_px = np.where(c[:, None] > 0, csum / np.maximum(c, 1e-12)[:, None], 0.0)
    return (_paste(camera, flat, ok, rgb_px, ch=3),
            _paste(camera, flat, ok, cov.mean(axis=1) if n_px else np.zeros(0)))
