"""The object's contact shadow on the ground, traced with Embree instead of rendered.

The matte the Cycles shadow-catcher render writes (``orgdata.blender.rendering.
render_contact_shadow``) is, at each ground point ``p`` (``z = 0``), the shadow density

    s(p) = 1 − mean over R, G, B of  E_free(p) / E(p)

where ``E`` is the direct irradiance the view's lights and its environment give the ground
there and ``E_free`` the part the object does not block (Cycles' shadow-catcher ratio with
direct light only). This module computes the same quantity from the object's triangles:
occlusion rays from the ground points towards every light and towards the environment, in
pure numpy and Embree (:meth:`orgdata.geometry.tracer.Tracer.occluded`).

Lights, in Cycles' units (measured against Cycles' ``Diffuse Direct`` pass of a white plane:
``E = π · Diffuse Direct``):

- ``SUN`` of strength ``S`` (W/m²): ``E = S cos θ``, a cone of Blender's default angle
  (:data:`SUN_ANGLE_RAD`) around ``-direction``;
- ``POINT`` / ``SPOT`` of power ``P`` (W) and radius ``size``: ``E = P cos θ / (4π d²)``, sampled
  on the disk of radius ``size`` facing the object (soft edges); a spot also by its cone
  (Blender's default 45°, blend 0.15);
- ``AREA`` of power ``P``, a square of edge ``size`` facing ``direction`` (Blender's track-to
  frame): ``E = P/(π A) ∫ cos θ_l cos θ / d² dA``, sampled on the square;
- the environment (an equirectangular map, Cycles' mapping: ``u = ½ − φ/2π``, ``v`` up from the
  nadir, rotated by ``rotation_deg`` about Z through a Mapping node; or a uniform white world):
  ``E = ∫ L(ω) cos θ dω``, importance-sampled from the map's luminance × cos θ × solid angle.

Every view uses one set of sample directions (environment, sun) and light points, shared by
all its ground pixels and drawn from a seed (:func:`view_seed`, a hash of the view), so the
matte is a deterministic, noise-free sum of hard shadows; the bounding box of the object cast
along each sample onto the ground says which ground pixels that sample's ray can be blocked
for, and only those rays are traced. The matte is computed at ``scale`` × the image size and
upsampled bilinearly (pixel centres aligned, :func:`upsample_bilinear`); pixels the object
covers entirely (and all their neighbours) are not traced at all.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from .camera import Camera

__all__ = ["EnvironmentLight", "contact_shadow", "upsample_bilinear", "view_seed", "SUN_ANGLE_RAD",
           "GROUND_HALF_SIZE", "ENV_MAP_WIDTH"]

#: Blender's default sun angle (``SunLight.angle``, the full apparent diameter), radians.
SUN_ANGLE_RAD = 0.009180432185530663
#: Blender's default spot cone (``spot_size``, full angle) and its blend.
SPOT_SIZE_RAD, SPOT_BLEND = 0.7853981852531433, 0.15
#: The shadow catcher's half side (orgdata.blender.shadow_catcher): ground beyond it is none.
GROUND_HALF_SIZE = 200.0
#: Width the environment map is averaged down to before it is importance-sampled (1.4° pixels).
ENV_MAP_WIDTH = 256
_REC709 = np.array([0.2126, 0.7152, 0.0722])


@dataclass(frozen=True, eq=False)
class EnvironmentLight:
    """The world light of a view: ``radiance`` ``(h, w, 3)`` float32 linear RGB of an
    equirectangular map, row 0 = the zenith, column ``j`` at ``u = (j + ½)/w`` (None: a uniform
    white world), multiplied by ``strength``; the map turned by ``rotation_deg`` about Z (the
    session's Mapping node: the map's direction ``R_z(rotation) · ω`` lights world direction ω)."""

    radiance: np.ndarray | None
    strength: float
    rotation_deg: float = 0.0

    @staticmethod
    def reduced(radiance: np.ndarray, width: int = ENV_MAP_WIDTH) -> np.ndarray:
        """``radiance`` (h, w, 3) box-averaged to at most ``width`` columns (by whole factors)."""
        img = np.asarray(radiance, dtype=np.float32)[..., :3]
        h, w = img.shape[:2]
        f = 1
        while w // (f * 2) >= width and h % (f * 2) == 0 and w % (f * 2) == 0:
            f *= 2
        if f == 1:
            return img
        return img.reshape(h // f, f, w // f, f, 3).mean(axis=(1, 3))


def upsample_bilinear(img: np.ndarray, H: int, W: int) -> np.ndarray:
    """Bilinear resize of ``img`` (h, w) to (H, W) with pixel centres aligned: output pixel
    ``u`` samples input ``(u + ½)·w/W − ½`` (edges clamped)."""
    h, w = img.shape
    if (h, w) == (H, W):
        return img

    def axis(n_out, n_in):
        x = np.clip((np.arange(n_out) + 0.5) * (n_in / n_out) - 0.5, 0, n_in - 1)
        i0 = np.minimum(np.floor(x).astype(np.int64), max(n_in - 2, 0))
        return i0, np.minimum(i0 + 1, n_in - 1), (x - i0).astype(np.float32)

    y0, y1, fy = axis(H, h)
    x0, x1, fx = axis(W, w)
    top = img[y0][:, x0] * (1 - fx) + img[y0][:, x1] * fx
    bot = img[y1][:, x0] * (1 - fx) + img[y1][:, x1] * fx
    return top * (1 - fy)[:, None] + bot * fy[:, None]


def view_seed(camera: Camera, lights, environment: EnvironmentLight) -> int:
    """A 64-bit seed from everything that defines a view's light and camera: the same view
    draws the same samples on every machine and run."""
    h = hashlib.blake2b(digest_size=8)
    for a in (camera.K, camera.R, camera.position):
        h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
    for ls in lights:
        h.update(repr((ls.type, tuple(ls.position), tuple(ls.direction), float(ls.energy), float(ls.size))).encode())
    h.update(repr((float(environment.strength), float(environment.rotation_deg),
                   None if environment.radiance is None else environment.radiance.shape)).encode())
    return int.from_bytes(h.digest(), "little")


@dataclass
class _Samples:
    """One light's samples: ``dirs`` (n, 3) unit directions towards a distant light, or
    ``points`` (n, 3) points on a finite one; ``rgb`` (n, 3) the irradiance weight of each
    directional sample (constant over the ground), or the finite light's ``kind``, ``energy``,
    ``normal`` (area lights) and ``axis`` (spots) for the per-point weight."""

    dirs: np.ndarray | None = None
    points: np.ndarray | None = None
    rgb: np.ndarray | None = None
    kind: str = ""
    energy: float = 0.0
    normal: np.ndarray | None = None


def _stratified(rng: np.random.Generator, n: int) -> np.ndarray:
    """``n`` points of the unit square, one per cell of a ⌈√n⌉² jittered grid (cells drawn)."""
    k = int(np.ceil(np.sqrt(n)))
    cells = rng.permutation(k * k)[:n]
    return (np.stack([cells % k, cells // k], axis=1) + rng.random((n, 2))) / k


def _frame(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Blender's ``to_track_quat('-Z', 'Y')`` frame of a light shining along ``n``: local X
    horizontal, local Y = (−n) × X."""
    x = np.array([n[1], -n[0], 0.0])
    if np.linalg.norm(x) < 1e-9:
        x = np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    return x, np.cross(-n, x)


def _environment_samples(env: EnvironmentLight, n: int, rng) -> _Samples | None:
    if env.strength <= 0 or n <= 0:
        return None
    rad = env.radiance if env.radiance is not None else np.ones((16, 32, 3), np.float32)
    rad = EnvironmentLight.reduced(rad)
    h, w = rad.shape[:2]
    top = h // 2  # rows above the horizon (polar angle < 90°)
    polar = np.pi * (np.arange(top) + 0.5) / h
    domega = (2 * np.pi / w) * (np.pi / h) * np.sin(polar)
    weight = rad[:top].astype(np.float64) * (np.cos(polar) * domega)[:, None, None] * float(env.strength)
    lum = weight @ _REC709
    total = lum.sum()
    if not total > 0:
        return None
    cdf = np.cumsum(lum.ravel())
    pick = np.minimum(np.searchsorted(cdf, (np.arange(n) + rng.random(n)) / n * cdf[-1], side="right"),
                      cdf.size - 1)
    i, j = np.divmod(pick, w)
    th = np.pi * (i + rng.random(n)) / h
    ph = np.pi * (1.0 - 2.0 * (j + rng.random(n)) / w)
    d_map = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], axis=1)
    a = -np.radians(env.rotation_deg)  # world = R_z(-rotation) · map direction
    rz = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    p = lum.ravel()[pick] / total
    rgb = weight.reshape(-1, 3)[pick] / (p[:, None] * n)
    return _Samples(dirs=d_map @ rz.T, rgb=rgb)


def _light_samples(ls, n: int, rng, centre: np.ndarray) -> _Samples:
    kind = ls.type
    direction = np.asarray(ls.direction, dtype=np.float64)
    direction = direction / np.linalg.norm(direction)
    if kind == "SUN":
        m = max(1, min(n, 4))
        xi = _stratified(rng, m)
        half = SUN_ANGLE_RAD / 2
        cos_t = 1.0 - xi[:, 0] * (1.0 - np.cos(half))
        sin_t = np.sqrt(np.maximum(0.0, 1.0 - cos_t ** 2))
        phi = 2 * np.pi * xi[:, 1]
        x, y = _frame(direction)
        to_sun = -direction
        dirs = (cos_t[:, None] * to_sun + (sin_t * np.cos(phi))[:, None] * x
                + (sin_t * np.sin(phi))[:, None] * y)
        e = float(ls.energy) * np.maximum(dirs[:, 2], 0.0) / m
        return _Samples(dirs=dirs, rgb=np.repeat(e[:, None], 3, axis=1))
    pos = np.asarray(ls.position, dtype=np.float64)
    xi = _stratified(rng, n)
    size = float(ls.size)
    if kind == "AREA":
        x, y = _frame(direction)
        pts = pos + ((xi[:, 0] - 0.5) * size)[:, None] * x + ((xi[:, 1] - 0.5) * size)[:, None] * y
        return _Samples(points=pts, kind=kind, energy=float(ls.energy), normal=direction)
    # POINT / SPOT: the sphere light seen from the object, a disk facing it
    axis = centre - pos
    axis = axis / max(np.linalg.norm(axis), 1e-12)
    x, y = _frame(axis)
    r = size * np.sqrt(xi[:, 0])
    phi = 2 * np.pi * xi[:, 1]
    pts = pos + (r * np.cos(phi))[:, None] * x + (r * np.sin(phi))[:, None] * y
    return _Samples(points=pts, kind=kind, energy=float(ls.energy), normal=direction)


def _point_weight(s: _Samples, k: int, p: np.ndarray) -> np.ndarray:
    """Irradiance at ground points ``p`` (m, 3) from light point ``k`` of ``s`` (÷ its count)."""
    w = s.points[k] - p
    d2 = np.einsum("ij,ij->i", w, w)
    d = np.sqrt(d2)
    cos_g = np.maximum(w[:, 2] / d, 0.0)
    n = len(s.points)
    if s.kind == "AREA":
        cos_l = np.maximum(-(w @ s.normal) / d, 0.0)
        return s.energy / np.pi * cos_l * cos_g / d2 / n
    e = s.energy / (4 * np.pi) * cos_g / d2 / n
    if s.kind == "SPOT":  # Cycles' spot attenuation: smoothstep over the blend of the cone
        t = -(w @ s.normal) / d
        c = np.cos(SPOT_SIZE_RAD / 2)
        x = np.clip((t - c) / max((1.0 - c) * SPOT_BLEND, 1e-9), 0.0, 1.0)
        e = e * np.where(t > c, x * x * (3 - 2 * x), 0.0)
    return e


def _cast_box(lo: np.ndarray, hi: np.ndarray, *, direction=None, point=None):
    """The ground rectangle ``(x0, y0, x1, y1)`` that the box ``lo``–``hi`` casts onto z = 0
    along ``direction`` (towards a distant light, z > 0) or from the light ``point``; None
    when it is unbounded (a light not above the box)."""
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    if direction is not None:
        if direction[2] <= 1e-6:
            return None
        g = corners[:, :2] - corners[:, 2:3] * (direction[:2] / direction[2])
    else:
        if point[2] <= hi[2] + 1e-9:
            return None
        g = point[:2] + (corners[:, :2] - point[:2]) * (point[2] / (point[2] - corners[:, 2]))[:, None]
    return g[:, 0].min(), g[:, 1].min(), g[:, 0].max(), g[:, 1].max()


def _low_res_skip(alpha: np.ndarray, h: int, w: int) -> np.ndarray | None:
    """``(h, w)`` bool: low-resolution pixels whose bilinear footprint (the pixel and its 8
    neighbours) the object covers entirely in ``alpha`` (H, W) — their shadow is multiplied by
    ``1 − alpha = 0``. None when the sizes are not whole multiples."""
    H, W = alpha.shape
    if H % h or W % w:
        return None
    full = alpha.reshape(h, H // h, w, W // w).min(axis=(1, 3)) >= 1.0
    pad = np.pad(full, 1, constant_values=False)
    out = np.ones((h, w), bool)
    for dy in range(3):
        for dx in range(3):
            out &= pad[dy:dy + h, dx:dx + w]
    return out


def contact_shadow(tracer, camera: Camera, lights, environment: EnvironmentLight, *, scale: float = 0.5,
                   rays: int = 64, light_rays: int = 16, seed: int | None = None,
                   alpha: np.ndarray | None = None) -> np.ndarray:
    """The shadow density ``s`` (module docstring) of the object that ``tracer``
    (:class:`~orgdata.geometry.tracer.Tracer`, world coordinates, resting on z = 0) holds, on
    the ground seen by ``camera``: ``(H, W)`` float32 in [0, 1], 0 where a pixel's ray does not
    reach the ground (the sky, beyond :data:`GROUND_HALF_SIZE`).

    ``lights``: the view's :class:`~orgdata.geometry.sampler.LightSample` list; ``environment``:
    its world. ``scale``: the resolution the matte is traced at (fraction of the image size;
    bilinearly upsampled). ``rays``: sample directions of the environment; ``light_rays``:
    sample points of each point/area light (4 for a sun). ``seed``: the samples' seed
    (default :func:`view_seed`). ``alpha`` (H, W) in [0, 1], optional: the object's coverage;
    low-resolution pixels that only feed covered pixels are not traced (their value is then
    0, and ``(1 − alpha) · s`` is unchanged)."""
    H, W = camera.height, camera.width
    h, w = max(1, int(round(H * scale))), max(1, int(round(W * scale)))
    rng = np.random.default_rng(view_seed(camera, lights, environment) if seed is None else seed)
    lo, hi = tracer.bounds
    centre = (lo + hi) / 2
    srcs = [s for s in [_environment_samples(environment, int(rays), rng)] if s is not None]
    srcs += [_light_samples(ls, int(light_rays), rng, centre) for ls in lights]

    # ground points of the low-resolution pixel centres (full-resolution pixel coordinates)
    u = (np.arange(w) + 0.5) * (W / w) - 0.5
    v = (np.arange(h) + 0.5) * (H / h) - 0.5
    uu, vv = np.meshgrid(u, v)
    d = camera.rays(uu.ravel(), vv.ravel())
    C = np.asarray(camera.position, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -C[2] / d[:, 2]
    ok = (d[:, 2] < 0) & (t > 0)
    P = C + np.where(ok, t, 0.0)[:, None] * d
    ok &= (np.abs(P[:, 0]) <= GROUND_HALF_SIZE) & (np.abs(P[:, 1]) <= GROUND_HALF_SIZE)
    if alpha is not None:
        skip = _low_res_skip(np.asarray(alpha, dtype=np.float32), h, w)
        if skip is not None:
            ok &= ~skip.ravel()
    gi = np.flatnonzero(ok)
    g = P[gi]
    eps = 1e-5 * max(float(np.max(hi - lo)), 1e-6)

    # every (ground point, sample) pair whose ray can meet the object's box, traced in batches
    lost = np.zeros((len(g), 3))
    batch: list[tuple[_Samples, int, np.ndarray]] = []
    queued = 0

    def flush():
        if not batch:
            return
        org = np.concatenate([g[idx] for _, _, idx in batch])
        org[:, 2] += eps
        dirs = np.empty_like(org)
        far = np.full(len(org), np.inf)
        off = 0
        for s, k, idx in batch:
            sl = slice(off, off + len(idx))
            if s.dirs is not None:
                dirs[sl] = s.dirs[k]
            else:
                vec = s.points[k] - org[sl]
                dist = np.sqrt(np.einsum("ij,ij->i", vec, vec))
                dirs[sl] = vec / dist[:, None]
                far[sl] = dist * (1.0 - 1e-6)
            off += len(idx)
        blocked = tracer.occluded(org, dirs, far)
        off = 0
        for s, k, idx in batch:
            b = idx[blocked[off:off + len(idx)]]
            off += len(idx)
            if len(b):  # idx holds each ground point once: a plain fancy-index add
                lost[b] += s.rgb[k] if s.dirs is not None else _point_weight(s, k, g[b])[:, None]
        batch.clear()

    for s in srcs:
        n = len(s.dirs) if s.dirs is not None else len(s.points)
        for k in range(n):
            box = (_cast_box(lo, hi, direction=s.dirs[k]) if s.dirs is not None
                   else _cast_box(lo, hi, point=s.points[k]))
            if box is None:
                if s.dirs is not None:
                    continue  # a direction at or below the horizon lights no ground
                idx = np.arange(len(g))
            else:
                idx = np.flatnonzero((g[:, 0] >= box[0]) & (g[:, 0] <= box[2]) & (g[:, 1] >= box[1])
                                     & (g[:, 1] <= box[3]))
            if len(idx):
                batch.append((s, k, idx))
                queued += len(idx)
                if queued >= 1 << 18:
                    flush()
                    queued = 0
    flush()

    # the irradiance at the shadowed points, all of it, per channel
    dens = np.zeros(h * w, np.float32)
    hit = np.flatnonzero(lost.any(axis=1))
    if len(hit):
        gp = g[hit]
        total = np.zeros((len(hit), 3))
        for s in srcs:
            if s.dirs is not None:
                total += s.rgb.sum(axis=0)
            else:
                for k in range(len(s.points)):
                    total += _point_weight(s, k, gp)[:, None]
        with np.errstate(divide="ignore", invalid="ignore"):
            frac = np.where(total > 0, lost[hit] / total, 0.0)
        dens[gi[hit]] = np.clip(frac.mean(axis=1), 0.0, 1.0)
    return np.clip(upsample_bilinear(dens.reshape(h, w), H, W), 0.0, 1.0).astype(np.float32)
