"""Pinhole camera in the orgdata convention (see docs/geometry.md).

Frames: image ``u`` = column (right), ``v`` = row (down), pixel (i, j) has its centre at
``(u, v) = (j, i)``; camera OpenCV (x right, y down, z forward), ``X_cam = R (X_world - C)``;
world Z up with the ground at ``Z = 0``.

Angles are radians inside functions; names ending in ``_deg`` are degrees.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "Camera",
    "image_bbox_px",
    "focal_from_vfov",
    "vfov_from_focal",
    "intrinsics",
    "rotation_from_angles",
    "angles_from_rotation",
    "world_up_in_camera",
]


def focal_from_vfov(height: int | float, vfov: float) -> float:
    """Focal length in pixels from the vertical field of view (radians): ``H / (2 tan(vfov/2))``."""
    return float(height) / (2.0 * np.tan(vfov / 2.0))


def vfov_from_focal(height: int | float, f: float) -> float:
    """Vertical field of view (radians) from the focal length in pixels: ``2 atan(H / 2f)``."""
    return 2.0 * float(np.arctan(float(height) / (2.0 * f)))


def intrinsics(width: int, height: int, vfov: float, principal_point=None) -> np.ndarray:
    """3x3 ``K`` with square pixels; the principal point defaults to ``((W-1)/2, (H-1)/2)``."""
    f = focal_from_vfov(height, vfov)
    if principal_point is None:
        cx, cy = (width - 1) / 2.0, (height - 1) / 2.0
    else:
        cx, cy = map(float, principal_point)
    return np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])


def rotation_from_angles(pitch: float, roll: float, yaw: float) -> np.ndarray:
    """World→camera rotation ``R`` (rows are the camera axes in world coordinates).

    pitch: elevation of the optical axis above horizontal (positive looks up);
    roll: positive turns the camera clockwise as the photographer sees it;
    yaw: heading, 0 looks along +Y, positive turns toward +X. All radians.
    """
    cp, sp = np.cos(pitch), np.sin(pitch)
    cr, sr = np.cos(roll), np.sin(roll)
    cy, sy = np.cos(yaw), np.sin(yaw)
    fwd = np.array([cp * sy, cp * cy, sp])
    r0 = np.array([cy, -sy, 0.0])
    d0 = np.cross(fwd, r0)
    x_c = cr * r0 + sr * d0
    y_c = -sr * r0 + cr * d0
    return np.stack([x_c, y_c, fwd])


def world_up_in_camera(R: np.ndarray) -> np.ndarray:
    """``a = R (0, 0, 1)`` = ``(-sin φ cos θ, -cos φ cos θ, sin θ)``: all the perspective information."""
    return np.asarray(R, dtype=np.float64)[..., :, 2]


def angles_from_rotation(R: np.ndarray) -> tuple[float, float, float]:
    """(pitch, roll, yaw) in radians from a world→camera rotation; inverse of :func:`rotation_from_angles`."""
    R = np.asarray(R, dtype=np.float64)
    a = R[:, 2]
    pitch = float(np.arcsin(np.clip(a[2], -1.0, 1.0)))
    roll = float(np.arctan2(-a[0], -a[1]))
    yaw = float(np.arctan2(R[2, 0], R[2, 1]))
    return pitch, roll, yaw


def _as_rot(R) -> np.ndarray:
    R = np.asarray(R, dtype=np.float64).reshape(3, 3)
    return R


@dataclass(frozen=True, eq=False)  # numpy fields: compare with np.allclose, not ==
class Camera:
    """An image-sized pinhole camera: ``K`` (3x3), world→camera ``R`` (3x3) and centre ``position``.

    Build it with :meth:`from_angles` or :meth:`look_at`; every other quantity derives from these.
    """

    width: int
    height: int
    K: np.ndarray
    R: np.ndarray
    position: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self):
        object.__setattr__(self, "K", np.asarray(self.K, dtype=np.float64).reshape(3, 3))
        object.__setattr__(self, "R", _as_rot(self.R))
        object.__setattr__(self, "position", np.asarray(self.position, dtype=np.float64).reshape(3))
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    # construction ---------------------------------------------------------------------------
    @classmethod
    def from_angles(cls, width: int, height: int, vfov_deg: float, pitch_deg: float,
                    roll_deg: float, yaw_deg: float, position=(0.0, 0.0, 0.0),
                    principal_point=None) -> "Camera":
        K = intrinsics(width, height, np.radians(vfov_deg), principal_point)
        R = rotation_from_angles(np.radians(pitch_deg), np.radians(roll_deg), np.radians(yaw_deg))
        return cls(width, height, K, R, np.asarray(position, dtype=np.float64))

    @classmethod
    def look_at(cls, width: int, height: int, vfov_deg: float, position, target,
                roll_deg: float = 0.0, principal_point=None) -> "Camera":
        """Camera at ``position`` whose optical axis passes through ``target`` (which then
        projects onto the principal point), turned by ``roll_deg``."""
        position = np.asarray(position, dtype=np.float64)
        fwd = np.asarray(target, dtype=np.float64) - position
        n = np.linalg.norm(fwd)
        if n == 0:
            raise ValueError("look_at: target equals position")
        fwd = fwd / n
        pitch = np.arcsin(np.clip(fwd[2], -1, 1))
        yaw = np.arctan2(fwd[0], fwd[1])
        return cls.from_angles(width, height, vfov_deg, np.degrees(pitch), roll_deg,
                               np.degrees(yaw), position, principal_point)

    # derived quantities ---------------------------------------------------------------------
    @property
    def f(self) -> float:
        return float(self.K[0, 0])

    @property
    def principal_point(self) -> np.ndarray:
        return self.K[:2, 2].copy()

    @property
    def t(self) -> np.ndarray:
        return -self.R @ self.position

    @property
    def vfov_deg(self) -> float:
        return float(np.degrees(vfov_from_focal(self.height, self.K[1, 1])))

    @property
    def angles(self) -> tuple[float, float, float]:
        """(pitch, roll, yaw) in radians."""
        return angles_from_rotation(self.R)

    @property
    def pitch_deg(self) -> float:
        return float(np.degrees(self.angles[0]))

    @property
    def roll_deg(self) -> float:
        return float(np.degrees(self.angles[1]))

    @property
    def yaw_deg(self) -> float:
        return float(np.degrees(self.angles[2]))

    @property
    def up(self) -> np.ndarray:
        """World up in camera coordinates (``a`` in geometry.md)."""
        return world_up_in_camera(self.R)

    # mapping --------------------------------------------------------------------------------
    def world_to_camera(self, X) -> np.ndarray:
        X = np.asarray(X, dtype=np.float64)
        return (X - self.position) @ self.R.T

    def project(self, X) -> tuple[np.ndarray, np.ndarray]:
        """Project world points ``(..., 3)`` → pixel coordinates ``(..., 2)`` and camera z-depth ``(...)``.

        Points with ``z <= 0`` get NaN coordinates (they have no image)."""
        Xc = self.world_to_camera(X)
        z = Xc[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uvw = Xc @ self.K.T
            uv = uvw[..., :2] / uvw[..., 2:3]
        uv = np.where((z > 0)[..., None], uv, np.nan)
        return uv, z

    def pixel_grid(self) -> tuple[np.ndarray, np.ndarray]:
        """(u, v) of every pixel centre, each ``(H, W)``."""
        v, u = np.mgrid[0:self.height, 0:self.width].astype(np.float64)
        return u, v

    def rays(self, u=None, v=None, world: bool = True) -> np.ndarray:
        """Ray directions ``K⁻¹ (u, v, 1)`` for pixel coordinates (default: every pixel centre).

        Not normalised: the camera z-component is 1, so ``P = C + d · ray`` has z-depth ``d``.
        With ``world=True`` the directions are rotated into the world frame (``Rᵀ K⁻¹ (u,v,1)``)."""
        if u is None:
            u, v = self.pixel_grid()
        u = np.asarray(u, dtype=np.float64)
        v = np.asarray(v, dtype=np.float64)
        Kinv = np.linalg.inv(self.K)
        pix = np.stack([u, v, np.ones_like(u)], axis=-1)
        r = pix @ Kinv.T
        if world:
            r = r @ self.R
        return r

    # transforms (geometry.md §7) ------------------------------------------------------------
    def cropped(self, x0: int, y0: int, width: int, height: int) -> "Camera":
        """The camera of the crop whose top-left pixel is (x0, y0): principal point moves to c - (x0, y0)."""
        K = self.K.copy()
        K[0, 2] -= x0
        K[1, 2] -= y0
        return Camera(width, height, K, self.R, self.position)

    def resized(self, scale: float) -> "Camera":
        """Isotropic resize by ``scale``: ``f → s f`` and ``u' = (u + ½) s - ½``."""
        K = self.K.copy()
        K[0, 0] *= scale
        K[1, 1] *= scale
        K[0, 2] = (K[0, 2] + 0.5) * scale - 0.5
        K[1, 2] = (K[1, 2] + 0.5) * scale - 0.5
        return Camera(int(round(self.width * scale)), int(round(self.height * scale)), K,
                      self.R, self.position)

    def rotated(self, angle_deg: float, centre=None) -> "Camera":
        """The camera of the picture turned ``angle_deg`` counter-clockwise on screen about the
        pixel ``centre`` (default the image centre ``((W-1)/2, (H-1)/2)``), same size.

        A pixel moves as ``u' = Q (u - o) + o`` with ``Q = [[cos a, sin a], [-sin a, cos a]]``
        (image y points down). That is the camera turned about its optical axis,
        ``R' = diag(Q, 1) R`` (roll grows by ``angle_deg``), with the principal point carried
        along: ``c' = Q (c - o) + o``; focal length and position are unchanged."""
        a = np.radians(float(angle_deg))
        Q = np.array([[np.cos(a), np.sin(a)], [-np.sin(a), np.cos(a)]])
        o = (np.array([(self.width - 1) / 2.0, (self.height - 1) / 2.0]) if centre is None
             else np.asarray(centre, dtype=np.float64))
        K = self.K.copy()
        K[:2, 2] = Q @ (K[:2, 2] - o) + o
        Rz = np.eye(3)
        Rz[:2, :2] = Q
        return Camera(self.width, self.height, K, Rz @ self.R, self.position)

    def flipped(self) -> "Camera":
        """Horizontal mirror of the image: the mirrored world (x → -x in camera frame) seen by a
        camera with negated roll and yaw; the principal point mirrors to ``W - 1 - cx``."""
        M = np.diag([-1.0, 1.0, 1.0])
        K = self.K.copy()
        K[0, 2] = self.width - 1 - K[0, 2]
        # Mirror world X as well so that R stays a proper rotation (det +1).
        Rf = M @ self.R @ M
        return Camera(self.width, self.height, K, Rf, M @ self.position)

    def to_dict(self) -> dict:
        return {"width": self.width, "height": self.height, "K": self.K.tolist(),
                "R": self.R.tolist(), "position": self.position.tolist(),
                "vfov_deg": self.vfov_deg, "pitch_deg": self.pitch_deg,
                "roll_deg": self.roll_deg, "yaw_deg": self.yaw_deg}

    @classmethod
    def from_dict(cls, d: dict) -> "Camera":
        return cls(d["width"], d["height"], np.asarray(d["K"]), np.asarray(d["R"]),
                   np.asarray(d["position"]))


def image_bbox_px(camera: "Camera", points, margin_px: int = 2) -> tuple[int, int, int, int] | None:
    """The pixel rectangle ``(x0, y0, x1, y1)`` (x1/y1 exclusive, row 0 = top) that holds the
    image of every world point ``points`` (..., 3) of ``camera``, widened by ``margin_px`` on
    each side and clipped to the image; ``None`` when a point lies at or behind the camera
    plane (its image is unbounded: render the whole frame). An empty image gives a 1-px box."""
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if P.size == 0:
        return None
    Xc = (P - camera.position) @ camera.R.T
    z = Xc[:, 2]
    if not (z > 1e-9).all():
        return None
    uv = (Xc @ camera.K.T)[:, :2] / z[:, None]
    W, H = camera.width, camera.height
    # pixel u covers [u - 0.5, u + 0.5] (centres at integers)
    x0 = int(np.clip(np.floor(uv[:, 0].min() + 0.5) - margin_px, 0, W - 1))
    y0 = int(np.clip(np.floor(uv[:, 1].min() + 0.5) - margin_px, 0, H - 1))
    x1 = int(np.clip(np.floor(uv[:, 0].max() + 0.5) + 1 + margin_px, x0 + 1, W))
    y1 = int(np.clip(np.floor(uv[:, 1].max() + 0.5) + 1 + margin_px, y0 + 1, H))
    return x0, y0, x1, y1
