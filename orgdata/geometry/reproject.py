"""Pixel height + camera → foot pixels, camera z-depth and 3D points (geometry.md §5).

For a pixel ``p`` with pixel height ``ph`` (pixels) the foot pixel is exact:
``p̃ = p - ph · U(p)`` (the image of the vertical line through the point is tangent to the up
vector ``U``). With world-oriented rays from the camera centre ``r(p) = Rᵀ K⁻¹ (u, v, 1)ᵀ =
(X, Y, Z)`` and the ground at ``Z = -h_c`` below the camera, the foot has depth ``d̃ = -h_c / Z̃``
and horizontal position ``(X_n, Y_n) = d̃ (X̃, Ỹ)``; the point on the same vertical line is, in
least squares, ``d = (X·X_n + Y·Y_n) / (X² + Y²)`` and ``P = C + d · r``. ``d`` is the camera
z-depth because ``K⁻¹ (u, v, 1)`` has unit z. The paper's printed ``X_n Y_n / (X Y)`` is *not*
used (it equals d², is 0/0 on whole image columns and mirrors the cloud).

Frames (pick one with ``camera_height`` / ``use_position``):

- scale-free (default): camera at ``(0, 0, 1)``, ground ``z = 0``, lengths in camera heights;
- metric: camera at ``(0, 0, camera_height)``;
- world: camera at ``camera.position`` (needs ``position_z > 0``); with the true camera this
  reproduces the world coordinates of the traced points.

Rays keep the camera's yaw (``R``); a camera recovered up to yaw has yaw 0.

Pixels without a solution are reported in ``valid`` and their outputs are 0, never NaN:
no or negative pixel height, an up vector that is undefined (vertical vanishing point), a foot
at or above the horizon (``Z̃ ≥ 0``: it never meets the ground) and near-vertical rays
(``X² + Y² ≈ 0``, where the least-squares solve is degenerate).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .camera import Camera
from .fields import SINGULAR_COS_EPS, up_at

__all__ = ["Reprojection", "reproject", "foot_pixels", "VERTICAL_RAY_EPS", "HORIZON_EPS"]

#: A ray with ``(X² + Y²) / |r|² < VERTICAL_RAY_EPS`` is treated as vertical (within ~0.57°).
VERTICAL_RAY_EPS = SINGULAR_COS_EPS ** 2
#: A foot ray must point down by at least this much (``-Z̃ / |r̃|``, ~0.057°) to meet the ground.
HORIZON_EPS = 1e-3


@dataclass(frozen=True)
class Reprojection:
    """Result of :func:`reproject` for one surface (front or back), arrays ``(H, W[, k])``.

    ``valid``: a point was recovered. ``depth``: camera z-depth (0 where not valid).
    ``points``: 3D points in the chosen ground frame (0 where not valid). ``height``: height of
    each point above the ground (``points[..., 2]``). ``foot_uv``: foot pixels ``p - ph·U``
    (0 where not valid). ``camera_position``: the camera centre used for the frame.
    ``camera_height``: its height above the ground (1 in the scale-free frame)."""

    valid: np.ndarray
    depth: np.ndarray
    points: np.ndarray
    foot_uv: np.ndarray
    camera_position: np.ndarray
    camera_height: float

    @property
    def height(self) -> np.ndarray:
        return self.points[..., 2]


def foot_pixels(camera: Camera, ph_px, u=None, v=None, up=None) -> tuple[np.ndarray, np.ndarray]:
    """Foot pixels ``p̃ = p - ph · U(p)`` ``(..., 2)`` and whether ``U`` is defined there.

    ``up``: optional ``(up_x, up_y)`` fields to use instead of the camera's closed-form
    up vectors (e.g. a predicted up field); default :func:`~orgdata.geometry.fields.up_at`."""
    if u is None:
        u, v = camera.pixel_grid()
    u = np.asarray(u, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    ph = np.asarray(ph_px, dtype=np.float64)
    if up is None:
        ux, uy, g = up_at(camera.K, camera.R, u, v)
        ok = g > 1e-9 * camera.f
    else:
        ux = np.asarray(up[0], dtype=np.float64)
        uy = np.asarray(up[1], dtype=np.float64)
        n = np.hypot(ux, uy)
        ok = np.isfinite(n) & (n > 0.5)
        with np.errstate(invalid="ignore", divide="ignore"):
            ux, uy = ux / n, uy / n
    ok = ok & np.isfinite(ux) & np.isfinite(uy)
    foot = np.stack([u - ph * ux, v - ph * uy], axis=-1)
    return foot, ok


def reproject(camera: Camera, ph_px, mask=None, *, camera_height: float | None = None,
              use_position: bool = False, up=None) -> Reprojection:
    """3D points of the pixels of ``camera`` from their pixel heights (geometry.md §5).

    ``ph_px``: ``(H, W)`` pixel heights in pixels (NaN = no value). ``mask``: optional ``(H, W)``
    bool of the pixels to reconstruct (default: every pixel with a finite ph). ``camera_height``:
    metric height of the camera above the ground (default 1: scale-free). ``use_position``: put
    the camera at ``camera.position`` (its z is the camera height) so the points come out in
    world coordinates. ``up``: optional ``(up_x, up_y)`` fields replacing the closed-form ``U``.
    """
    H, W = camera.height, camera.width
    ph = np.asarray(ph_px, dtype=np.float64)
    if ph.shape != (H, W):
        raise ValueError(f"reproject: ph_px has shape {ph.shape}, the camera is {H}x{W}")
    if use_position:
        if camera_height is not None:
            raise ValueError("reproject: give camera_height or use_position, not both")
        C = camera.position.copy()
        h_c = float(C[2])
        if not h_c > 0:
            raise ValueError(f"reproject: camera position z = {h_c} is not above the ground")
    else:
        h_c = 1.0 if camera_height is None else float(camera_height)
        if not h_c > 0:
            raise ValueError(f"reproject: camera_height must be > 0, got {camera_height}")
        C = np.array([0.0, 0.0, h_c])

    valid = np.isfinite(ph) & (ph >= 0)
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != (H, W):
            raise ValueError(f"reproject: mask has shape {mask.shape}, the camera is {H}x{W}")
        valid &= mask
    ph0 = np.where(valid, ph, 0.0)
    u, v = camera.pixel_grid()
    foot, up_ok = foot_pixels(camera, ph0, u, v, up=up)
    valid &= up_ok
    foot = np.where(valid[..., None], foot, 0.0)

    r = camera.rays(u, v, world=True)                     # (H, W, 3), camera z = 1
    rf = camera.rays(foot[..., 0], foot[..., 1], world=True)
    X, Y, Z = r[..., 0], r[..., 1], r[..., 2]
    Zf = rf[..., 2]
    horiz2 = X * X + Y * Y
    valid &= horiz2 > VERTICAL_RAY_EPS * (horiz2 + Z * Z)
    valid &= -Zf > HORIZON_EPS * np.linalg.norm(rf, axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        d_foot = np.where(valid, -h_c / Zf, 0.0)
        Xn, Yn = d_foot * rf[..., 0], d_foot * rf[..., 1]
        d = np.where(valid, (X * Xn + Y * Yn) / np.where(valid, horiz2, 1.0), 0.0)
    # A point behind the camera is no solution either (noise can push a foot that far).
    valid &= d > 0
    d = np.where(valid, d, 0.0)
    P = np.where(valid[..., None], C + d[..., None] * r, 0.0)
    foot = np.where(valid[..., None], foot, 0.0)
    return Reprojection(valid=valid, depth=d, points=P, foot_uv=foot, camera_position=C,
                        camera_height=h_c)
