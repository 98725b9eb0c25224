"""The background photo's camera: from a JSON file, from a marked horizon line plus a vfov, or
from the ORG network's predicted perspective fields.

Every camera is returned in the background's **ground frame**: world Z up, the ground plane
``z = 0``, the camera centre at ``(0, 0, h)`` with ``h`` its height above the ground (1 when
scale-free, or metres with ``camera_height``). Yaw is 0 unless a JSON rotation ``R`` carries
one: light azimuths then count from the camera's heading (docs/compose.md).

The horizon formula is geometry.md §9: with square pixels, ``f = H / (2 tan(vfov/2))`` and the
principal point ``c`` at the image centre, the horizon ``sin φ (u - cx) + cos φ (v - cy) = f tan θ``
(§3) through two marked points ``p1``, ``p2`` (``d = p2 - p1`` oriented so ``d_u > 0``) gives

    roll  φ = atan2(-d_v, d_u)                 (|φ| < 90°: the horizon is not vertical)
    pitch θ = atan(n · (m - c) / f),  n = (sin φ, cos φ),  m = (p1 + p2) / 2.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..dataset.viewfiles import read_camera_file
from ..errors import ParameterError
from ..geometry import from_fields
from ..geometry.camera import Camera

__all__ = ["BackgroundCamera", "camera_from_horizon", "horizon_angles", "read_camera_json",
           "camera_from_fields", "camera_from_checkpoint", "background_camera", "check_size"]


@dataclass(frozen=True)
class BackgroundCamera:
    """A background ``camera`` (ground frame, centre at ``(0, 0, h)``) and how it was obtained."""

    camera: Camera
    note: str

    @property
    def height(self) -> float:
        return float(self.camera.position[2])


def _height(camera_height) -> float:
    h = 1.0 if camera_height is None else float(camera_height)
    if not (np.isfinite(h) and h > 0):
        raise ParameterError(f"$camera_height must be > 0, got {camera_height}", camera_height)
    return h


def horizon_angles(width: int, height: int, vfov_deg: float, p1, p2,
                   principal_point=None) -> tuple[float, float]:
    """``(pitch_deg, roll_deg)`` of the camera whose horizon passes through the image points
    ``p1``, ``p2`` (``(u, v)`` pixels, pixel centres as in geometry.md §1) at vertical field of
    view ``vfov_deg``; formula in the module docstring (geometry.md §9)."""
    if not 0 < float(vfov_deg) < 180:
        raise ParameterError(f"$vfov_deg must be in (0, 180) degrees, got {vfov_deg}", vfov_deg)
    p1 = np.asarray(p1, dtype=np.float64)
    p2 = np.asarray(p2, dtype=np.float64)
    d = p2 - p1
    if not np.isfinite(d).all() or np.hypot(*d) < 1.0:
        raise ParameterError(f"$horizon: the two points {p1.tolist()} and {p2.tolist()} must be at "
                             "least one pixel apart")
    if abs(d[0]) < 1e-9 * np.hypot(*d):
        raise ParameterError("$horizon: the marked line is vertical (a roll of ±90°): mark the "
                             "horizon of an upright photo")
    if d[0] < 0:
        d = -d
    roll = np.arctan2(-d[1], d[0])
    f = float(height) / (2.0 * np.tan(np.radians(float(vfov_deg)) / 2.0))
    c = (np.array([(width - 1) / 2.0, (height - 1) / 2.0]) if principal_point is None
         else np.asarray(principal_point, dtype=np.float64))
    n = np.array([np.sin(roll), np.cos(roll)])
    pitch = np.arctan(float(n @ ((p1 + p2) / 2.0 - c)) / f)
    return float(np.degrees(pitch)), float(np.degrees(roll))


def camera_from_horizon(width: int, height: int, vfov_deg: float, p1, p2,
                        camera_height: float | None = None) -> BackgroundCamera:
    """The camera (yaw 0, at ``(0, 0, camera_height or 1)``) whose horizon passes through
    ``p1`` and ``p2``."""
    pitch, roll = horizon_angles(width, height, vfov_deg, p1, p2)
    h = _height(camera_height)
    cam = Camera.from_angles(width, height, float(vfov_deg), pitch, roll, 0.0, (0.0, 0.0, h))
    return BackgroundCamera(cam, f"from the horizon line: vfov {float(vfov_deg):.2f}°, pitch "
                                 f"{pitch:.2f}°, roll {roll:.2f}°, camera height {h:g}")


def read_camera_json(path, width: int, height: int, camera_height: float | None = None) -> BackgroundCamera:
    """A background camera from a JSON file (:func:`orgdata.dataset.viewfiles.read_camera_file`
    reads and checks it) for a background of ``width × height`` pixels, placed in the ground
    frame: its ``camera_position`` z is the camera height unless ``camera_height`` is given."""
    path = Path(path)
    cf = read_camera_file(path, width, height, what="background")
    if camera_height is None and cf.has_position:
        if not cf.camera.position[2] > 0:
            raise ValueError(f"{path}: camera_position z = {cf.camera.position[2]} is not above the ground")
        camera_height = float(cf.camera.position[2])
    h = _height(camera_height)
    cam = Camera(cf.camera.width, cf.camera.height, cf.camera.K, cf.camera.R, (0.0, 0.0, h))
    return BackgroundCamera(cam, f"{path.name} ({cf.how}): vfov {cam.vfov_deg:.2f}°, pitch "
                                 f"{cam.pitch_deg:.2f}°, roll {cam.roll_deg:.2f}°, camera height {h:g}")


def camera_from_fields(latitude, up_x, up_y, camera_height: float | None = None,
                       source: str = "fields") -> BackgroundCamera:
    """The background camera recovered from perspective fields by the recovery every command
    shares (:func:`orgdata.geometry.from_fields.camera_from_fields`, yaw 0), refused when it is
    too far from a usable photo camera to place anything on its ground."""
    h = _height(camera_height)
    try:
        cam, fit = from_fields.camera_from_fields(latitude, up_x, up_y, h)
    except ValueError as e:
        raise ParameterError(f"{source}: no camera from the perspective fields ({e}): give the camera "
                             "with $camera_json or $horizon") from None
    if not (1.0 <= fit.vfov_deg <= 170.0 and abs(fit.pitch_deg) < 89.0 and abs(fit.roll_deg) < 89.0):
        raise ParameterError(f"{source}: the fields give no usable camera (vfov {fit.vfov_deg:.2f}°, "
                             f"pitch {fit.pitch_deg:.2f}°, roll {fit.roll_deg:.2f}°, field residual "
                             f"{fit.residual_deg:.2f}°): give the camera with $camera_json or $horizon")
    return BackgroundCamera(cam, f"recovered from {source}: vfov {fit.vfov_deg:.2f}°, pitch "
                                 f"{fit.pitch_deg:.2f}°, roll {fit.roll_deg:.2f}° (field residual "
                                 f"{fit.residual_deg:.2f}°), camera height {h:g}")


def camera_from_checkpoint(rgb, checkpoint, camera_height: float | None = None,
                           device: str = "cpu", size: int | None = None,
                           source: str = "background") -> BackgroundCamera:
    """Predict the background's perspective fields with a trained ORG network (``checkpoint``: a
    run directory or a ``.safetensors`` file, as ``orgdata predict``) over the whole photo and
    recover the camera from them. Needs the ``train`` extra (torch)."""
    try:
        from ..model.predict import load_predictor  # lazy: torch, the optional 'train' extra
    except ImportError as e:
        raise ParameterError(f"$checkpoint needs the 'train' extra (pip install '.[train]'): {e}") from None
    rgb = np.asarray(rgb)
    rgba = np.concatenate([rgb[..., :3].astype(np.uint8),
                           np.full(rgb.shape[:2] + (1,), 255, np.uint8)], axis=-1)
    try:
        predictor = load_predictor(checkpoint, device, size)
    except (OSError, ValueError, KeyError, RuntimeError) as e:  # torch: RuntimeError on bad weights
        raise ValueError(f"{checkpoint}: cannot load the network ({type(e).__name__}: {e})") from None
    lab = predictor.labels(rgba)
    return camera_from_fields(lab["latitude"], lab["up_x"], lab["up_y"], camera_height,
                              source=f"the fields predicted on {source} by {Path(checkpoint).name}")


def check_camera_sources(camera_json, horizon, vfov_deg, checkpoint) -> None:
    """``ValueError`` unless exactly one camera source is given (``horizon`` with ``vfov_deg``)."""
    given = [n for n, v in (("$camera_json", camera_json), ("$horizon", horizon),
                            ("$checkpoint", checkpoint)) if v is not None]
    if len(given) != 1:
        raise ParameterError("give the background camera with exactly one of $camera_json JSON, "
                             "$horizon U1,V1,U2,V2 $vfov_deg DEG or $checkpoint RUN"
                             + (f" (got {' and '.join(given)})" if given else ""))
    if (horizon is None) != (vfov_deg is None):
        raise ParameterError("$horizon and $vfov_deg go together")


def background_camera(photo, *, camera_json=None, horizon=None, vfov_deg: float | None = None,
                      checkpoint=None, camera_height: float | None = None, device: str = "cpu",
                      source: str = "background") -> BackgroundCamera:
    """The camera of ``photo`` ``(H, W, 3)`` from exactly one of ``camera_json`` (a path),
    ``horizon`` (``(u1, v1, u2, v2)``, with ``vfov_deg``) or ``checkpoint``."""
    check_camera_sources(camera_json, horizon, vfov_deg, checkpoint)
    H, W = np.asarray(photo).shape[:2]
    if camera_json is not None:
        return read_camera_json(camera_json, W, H, camera_height)
    if horizon is not None:
        h = [float(x) for x in horizon]
        return camera_from_horizon(W, H, vfov_deg, h[:2], h[2:], camera_height)
    return camera_from_checkpoint(photo, checkpoint, camera_height, device, source=source)


def check_size(camera: Camera, shape, what: str = "background") -> None:
    """Raise ``ValueError`` unless ``camera`` is ``shape`` ``(H, W)`` pixels."""
    H, W = int(shape[0]), int(shape[1])
    if (camera.width, camera.height) != (W, H):
        raise ValueError(f"{what} is {W}x{H} but its camera is {camera.width}x{camera.height}")
