"""Perspective fields (latitude and up-vector per pixel), closed form from K and R.

geometry.md §3. With ``a = R (0,0,1)`` and ``r = K⁻¹ (u, v, 1)``:

- latitude ``λ = asin(a·r / |r|)`` in radians, 0 on the horizon, positive above it;
- up vector ``g = f (a_x, a_y) - a_z (p - c)``, ``U = g / |g|`` in image axes (y down).

The up field is singular at the vertical vanishing point; pixels with ``cos λ < eps`` are flagged
in :attr:`PerspectiveFields.singular` and their up vector is set to NaN (never silently garbage).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .camera import Camera, world_up_in_camera

__all__ = [
    "PerspectiveFields",
    "latitude_at",
    "up_at",
    "perspective_fields",
    "vertical_vanishing_point",
    "horizon_line",
    "SINGULAR_COS_EPS",
]

#: Pixels whose ray is within ~0.57° of vertical (``cos λ < 0.01``) have no usable up vector.
SINGULAR_COS_EPS = 1e-2


def _unpack_K(K):
    K = np.asarray(K, dtype=np.float64)
    return K[0, 0], K[1, 1], K[0, 2], K[1, 2]


def latitude_at(K, R, u, v, dtype=np.float64) -> np.ndarray:
    """Latitude (radians) of the rays through pixel coordinates ``(u, v)`` (any broadcastable
    shape; a row ``(1, W)`` and a column ``(H, 1)`` give the ``(H, W)`` field cheaply).
    ``dtype=np.float32`` halves the cost where ~1e-7 rad is enough (training targets)."""
    fx, fy, cx, cy = _unpack_K(K)
    a = world_up_in_camera(R)
    x = (np.asarray(u, dtype=dtype) - dtype(cx)) / dtype(fx)
    y = (np.asarray(v, dtype=dtype) - dtype(cy)) / dtype(fy)
    dot = (dtype(a[0]) * x + dtype(a[2])) + dtype(a[1]) * y
    r = np.sqrt((x * x + dtype(1.0)) + y * y)
    return np.arcsin(np.clip(dot / r, -1.0, 1.0))


def up_at(K, R, u, v, dtype=np.float64, components: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit up vectors at ``(u, v)``: returns ``(up_x, up_y, norm_g)`` with ``g = f (a_x, a_y) - a_z (p - c)``.

    ``norm_g`` is ``|g|`` in pixels (0 at the vertical vanishing point): callers mask on it or on latitude.
    Where ``|g| == 0`` the returned components are NaN (0/0). ``g_x`` depends on ``u`` only and
    ``g_y`` on ``v`` only, so a row and a column broadcast to the full field cheaply.
    ``components=False`` returns ``(g_x, g_y, norm_g)`` instead (pixel heights need ``g`` itself)."""
    fx, fy, cx, cy = _unpack_K(K)
    a = world_up_in_camera(R)
    du = np.asarray(u, dtype=dtype) - dtype(cx)
    dv = np.asarray(v, dtype=dtype) - dtype(cy)
    gx = dtype(fx * a[0]) - dtype(a[2]) * du
    gy = dtype(fy * a[1]) - dtype(a[2]) * dv
    if not components:
        return gx, gy, np.sqrt(gx * gx + gy * gy)  # hypot is ~8× dearer; |g| is far from overflow
    n = np.hypot(gx, gy)
    with np.errstate(divide="ignore", invalid="ignore"):
        ux = gx / n
        uy = gy / n
    return ux, uy, n


@dataclass(frozen=True)
class PerspectiveFields:
    """Per-pixel fields of one camera, each ``(H, W)``: ``latitude`` (radians), ``up_x``, ``up_y``
    (unit, image axes, y down) and ``singular`` (True near the vertical vanishing point, where
    ``up_x``/``up_y`` are NaN)."""

    latitude: np.ndarray
    up_x: np.ndarray
    up_y: np.ndarray
    singular: np.ndarray

    @property
    def up(self) -> np.ndarray:
        return np.stack([self.up_x, self.up_y], axis=-1)

    @property
    def up_angle(self) -> np.ndarray:
        """``atan2(up_y, up_x)`` in radians (image axes, y down; upright camera gives -π/2)."""
        return np.arctan2(self.up_y, self.up_x)


def perspective_fields(camera: Camera, eps: float = SINGULAR_COS_EPS,
                       dtype=np.float64) -> PerspectiveFields:
    """Latitude and up fields at every pixel centre of ``camera``; ``dtype=np.float32`` is about
    twice as fast at ~1e-7 rad (training targets), float64 is exact to ~1e-15."""
    # A row and a column broadcast to the (H, W) fields: no full pixel grid is built.
    u = np.arange(camera.width, dtype=dtype)[None, :]
    v = np.arange(camera.height, dtype=dtype)[:, None]
    lat = latitude_at(camera.K, camera.R, u, v, dtype=dtype)
    ux, uy, _ = up_at(camera.K, camera.R, u, v, dtype=dtype)
    singular = np.abs(lat) > np.arccos(eps)  # cos λ < eps, without a cosine per pixel
    if singular.any():
        ux = np.where(singular, np.nan, ux)
        uy = np.where(singular, np.nan, uy)
    return PerspectiveFields(lat, ux, uy, singular)


def vertical_vanishing_point(camera: Camera) -> np.ndarray:
    """Homogeneous vertical vanishing point ``K a`` (3,). Finite (w != 0) when pitch != 0;
    then its pixel is ``c - (f / tan θ)(sin φ, cos φ)``."""
    return camera.K @ camera.up


def horizon_line(camera: Camera) -> np.ndarray:
    """Horizon as a homogeneous line ``l`` (``l · (u, v, 1) = 0``): the image of the plane through
    the camera centre normal to world up, ``l = K⁻ᵀ a``. Equivalent to
    ``sin φ (u - cx) + cos φ (v - cy) = f tan θ`` for square pixels."""
    return np.linalg.inv(camera.K).T @ camera.up
