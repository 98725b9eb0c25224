"""Where the object stands in the background: foot point, scale and heading.

The object's slab lives in its own ground frame (``z = 0`` ground, its camera at ``C_o``); the
background's ground frame has its camera at ``(0, 0, h_b)`` (:mod:`.camera`). The placement is
the similarity

    X_b = G + s · M(δ) · (X_o - c)

- ``c``: the object's **foot**, the centre of its ground contact (:func:`contact_center`);
- ``G``: the background's ground point under the pixel ``--at U,V`` (:func:`foot_point`);
- ``M(δ)``: a turn about the vertical by the heading change ``δ = ψ_b - ψ_o + yaw`` (clockwise
  seen from above, the sense of camera yaw and light azimuth in geometry.md §1), so that with
  ``yaw = 0`` the background camera sees the same side of the object as the object's camera did;
- ``s``: from the object's image height at that spot (:func:`scale_for_height`) or a scale factor
  ``S`` with ``s = S · h_b / h_o`` (``S = 1``: as large, relative to the camera's height above the
  ground, as in the object's own photo).

Ground maps onto ground (``z = 0`` stays ``z = 0``), so the object stands on the background's
ground exactly as it stood on its own.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ParameterError
from ..geometry.camera import Camera
from ..geometry.fields import horizon_line, up_at
from ..geometry.reproject import HORIZON_EPS
from ..shadow.casting import ground_points

__all__ = ["Placement", "check_in_image", "foot_point", "contact_center", "heading_rotation", "image_extent",
           "scale_for_height", "place"]


def heading_rotation(delta_deg: float) -> np.ndarray:
    """3×3 rotation about +Z that turns headings by ``delta_deg`` clockwise seen from above:
    the heading ``(sin ψ, cos ψ, 0)`` goes to ``(sin(ψ+δ), cos(ψ+δ), 0)``."""
    d = np.radians(float(delta_deg))
    c, s = np.cos(d), np.sin(d)
    return np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class Placement:
    """The similarity ``X_b = foot + scale · M(turn_deg) · (X_o - contact)`` (module docstring).

    ``foot_uv``: the background pixel of the foot; ``foot``: ``G`` on the background's ground;
    ``contact``: ``c`` in the object's frame (``z = 0``); ``turn_deg``: the heading change ``δ``
    (includes the user's ``yaw_deg``)."""

    foot_uv: tuple[float, float]
    foot: np.ndarray
    contact: np.ndarray
    scale: float
    turn_deg: float
    yaw_deg: float

    @property
    def rotation(self) -> np.ndarray:
        return heading_rotation(self.turn_deg)

    @property
    def matrix(self) -> np.ndarray:
        """4×4 object frame → background frame."""
        A = self.scale * self.rotation
        T = np.eye(4)
        T[:3, :3] = A
        T[:3, 3] = self.foot - A @ self.contact
        return T

    def apply(self, X) -> np.ndarray:
        """Object-frame points ``(..., 3)`` → background frame."""
        X = np.asarray(X, dtype=np.float64)
        return self.foot + self.scale * ((X - self.contact) @ self.rotation.T)

    def inverse(self, X) -> np.ndarray:
        """Background-frame points ``(..., 3)`` → object frame."""
        X = np.asarray(X, dtype=np.float64)
        return self.contact + ((X - self.foot) @ self.rotation) / self.scale

    def direction_to_object(self, d) -> np.ndarray:
        """A background-frame direction (e.g. toward the sun) in the object's frame."""
        return np.asarray(d, dtype=np.float64) @ self.rotation

    def camera_in_object_frame(self, camera: Camera) -> Camera:
        """The background ``camera`` moved into the object's frame by the inverse similarity:
        it sees the unplaced object exactly as ``camera`` sees the placed one (same image, since
        a uniform scale of camera coordinates does not change the projection):
        ``R' = R M``, ``C' = c + Mᵀ (C - G) / s``."""
        M = self.rotation
        return Camera(camera.width, camera.height, camera.K, camera.R @ M,
                      self.inverse(camera.position))

    def to_dict(self) -> dict:
        return {"foot_uv": list(self.foot_uv), "foot": self.foot.tolist(),
                "contact": self.contact.tolist(), "scale": self.scale, "turn_deg": self.turn_deg,
                "yaw_deg": self.yaw_deg, "matrix": self.matrix.tolist()}


def _horizon_v(camera: Camera, u: float) -> float | None:
    l = horizon_line(camera)
    return None if abs(l[1]) < 1e-12 else float(-(l[0] * u + l[2]) / l[1])


def check_in_image(u: float, v: float, width: int, height: int, source: str = "the background") -> None:
    """``ValueError`` unless pixel ``(u, v)`` (column, row from the top-left pixel's centre) lies
    on an image of ``width`` × ``height`` pixels."""
    W, H = width, height
    if not (np.isfinite(u) and np.isfinite(v) and -0.5 <= u <= W - 0.5 and -0.5 <= v <= H - 0.5):
        raise ParameterError(f"$at_uv {u:g},{v:g} lies outside {source} ({W}x{H} pixels; u is the "
                             "column, v the row, from the top-left pixel's centre)")


def foot_point(camera: Camera, u: float, v: float, source: str = "the background") -> np.ndarray:
    """The ground point ``(x, y, 0)`` seen at pixel ``(u, v)`` of ``camera`` (its centre's z is
    the camera height). ``ValueError`` when the pixel is outside the image or its ray does not
    meet the ground (at or above the horizon, within ``HORIZON_EPS``)."""
    check_in_image(u, v, camera.width, camera.height, source)
    # The one-pixel crop whose pixel centre is (u, v): the same ray (geometry.md §7).
    G, r, ok = ground_points(camera.cropped(u, v, 1, 1))
    r = r[0, 0]
    if not (ok[0, 0] and -r[2] > HORIZON_EPS * np.linalg.norm(r)):
        vh = _horizon_v(camera, u)
        where = "" if vh is None else f" (the horizon crosses column {u:g} at row {vh:.1f})"
        raise ParameterError(f"$at_uv {u:g},{v:g} is at or above the horizon of {source}{where}: there "
                             "is no ground there for the object to stand on; pick a point below it")
    return G[0, 0].copy()


def contact_center(vertices, heading_deg: float = 0.0, rel: float = 0.02) -> np.ndarray:
    """The object's foot ``(x, y, 0)``: the centre of the bounding box of the vertices within
    ``rel`` × the object's height above its lowest vertex (its ground contact; a table's four
    feet give the table's centre, not the nearest legs' pixel-weighted mean). The box's axes are
    the object camera's level right and heading (``heading_deg`` = its yaw), so the foot is the
    same point of the object in any ground frame (a row's world frame or a recovered camera's
    yaw-0 frame)."""
    V = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    z = V[:, 2]
    lo, hi = float(z.min()), float(z.max())
    Q = heading_rotation(-float(heading_deg))  # the camera's heading becomes +Y
    local = V[z <= lo + rel * max(hi - lo, 1e-12)] @ Q.T
    a, b = local[:, :2].min(axis=0), local[:, :2].max(axis=0)
    centre = np.array([(a[0] + b[0]) / 2, (a[1] + b[1]) / 2, 0.0])
    return centre @ Q


def image_extent(camera: Camera, X, foot_uv) -> float:
    """Extent in pixels of the projections of points ``X`` (n, 3) along the image up vector at
    ``foot_uv`` (geometry.md §3; the row direction for an upright camera); ``inf`` when a point
    is not in front of the camera."""
    uv, z = camera.project(np.asarray(X, dtype=np.float64))
    if not (z > 0).all():
        return float("inf")
    ux, uy, _ = up_at(camera.K, camera.R, float(foot_uv[0]), float(foot_uv[1]))
    e = uv @ np.array([float(ux), float(uy)])
    return float(e.max() - e.min())


def _hull_points(V: np.ndarray) -> np.ndarray:
    """Vertices of the convex hull of ``V`` (the extent under a projection is a maximum of
    linear-fractional functions, attained on the hull), or ``V`` itself when it is flat."""
    from scipy.spatial import ConvexHull, QhullError  # lazy: scipy costs ~0.5 s to import

    try:
        return V[ConvexHull(V).vertices]
    except (QhullError, ValueError):
        return V


def scale_for_height(camera: Camera, vertices, rotation, contact, foot, foot_uv,
                     height_px: float, s0: float = 1.0) -> float:
    """The scale ``s`` at which the placed object's image extent along the up vector
    (:func:`image_extent`) is ``height_px``. Each point's image moves monotonically from the
    foot's image as ``s`` grows, so the extent is non-decreasing in ``s``: bracket, then bisect
    in ``log s``. ``ValueError`` when no scale reaches it (an upward-looking camera's vertical
    vanishing point bounds the image of a tall object)."""
    H = float(height_px)
    if not (np.isfinite(H) and H > 0):
        raise ParameterError(f"$height_px must be > 0, got {height_px}", height_px)
    D = (_hull_points(np.asarray(vertices, dtype=np.float64)) - contact) @ np.asarray(rotation).T

    def ext(s):
        return image_extent(camera, foot + s * D, foot_uv)

    if ext(s0) < H:
        lo, hi = s0, 2.0 * s0
        for _ in range(80):
            if ext(hi) >= H:
                break
            lo, hi = hi, 2.0 * hi
        else:
            raise ParameterError(f"$height_px {H:g}: the object cannot appear that tall at "
                                 f"({foot_uv[0]:g}, {foot_uv[1]:g}) (its image extent there stays "
                                 f"below {ext(hi):.1f} px: the camera looks up toward the vertical "
                                 "vanishing point, which bounds the image of any tall object)")
    else:
        lo, hi = 0.5 * s0, s0
        for _ in range(200):
            if ext(lo) < H:
                break
            lo, hi = 0.5 * lo, lo
        else:
            raise ParameterError(f"$height_px {H:g}: no scale makes the object that small")
    for _ in range(64):
        mid = np.sqrt(lo * hi)
        if ext(mid) < H:
            lo = mid
        else:
            hi = mid
        if hi / lo - 1 < 1e-9:
            break
    return float(np.sqrt(lo * hi))


def place(vertices, object_camera: Camera, camera: Camera, at_uv, *, height_px: float | None = None,
          scale: float | None = None, yaw_deg: float = 0.0, source: str = "the background",
          contact=None) -> Placement:
    """The placement of an object (its slab ``vertices`` in its own ground frame, seen by
    ``object_camera``) standing at background pixel ``at_uv`` of ``camera``.

    Size: ``height_px`` (the image extent along the up vector at the foot, :func:`image_extent`)
    or ``scale`` ``S`` (``s = S · h_b / h_o``; default 1); not both. ``contact``: the object's
    foot in its frame (default :func:`contact_center`)."""
    if height_px is not None and scale is not None:
        raise ParameterError("give $height_px or $scale, not both")
    V = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    u, v = float(at_uv[0]), float(at_uv[1])
    G = foot_point(camera, u, v, source)
    c = (contact_center(V, object_camera.yaw_deg) if contact is None
         else np.asarray(contact, dtype=np.float64))
    delta = camera.yaw_deg - object_camera.yaw_deg + float(yaw_deg)
    M = heading_rotation(delta)
    h_o = float(object_camera.position[2])
    h_b = float(camera.position[2])
    if not (h_o > 0 and h_b > 0):
        raise ValueError(f"camera heights must be > 0 (object {h_o}, background {h_b})")
    s0 = h_b / h_o
    if height_px is not None:
        s = scale_for_height(camera, V, M, c, G, (u, v), height_px, s0)
    else:
        S = 1.0 if scale is None else float(scale)
        if not (np.isfinite(S) and S > 0):
            raise ParameterError(f"$scale must be > 0, got {scale}", scale)
        s = S * s0
    return Placement((u, v), G, c, float(s), float(delta), float(yaw_deg))
