"""Inputs (a dataset row, or an RGBA image + field maps), one call that casts everything, and
the composite over a background.

Frames:

- a **dataset row** keeps its world frame: the row's ``K``, ``R`` and camera position (metric,
  true yaw), so light azimuths mean the same as the renderer's;
- **image + fields**: the camera is recovered from the latitude / up fields with
  :func:`orgdata.geometry.from_fields.camera_from_fields` (the recovery ``predict``, ``eval`` and
  ``reconstruct`` use; the slab's foot pixels then follow that camera's own up field, as there);
  yaw is unobservable, so the frame has yaw 0 (azimuth 0 = the camera's heading, away from the
  viewer) and the camera 1 unit above the ground (scale-free; shadows of a sun do not depend on
  the scale).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import OpenEXR
from PIL import Image

from ..dataset.format import camera_of
from ..geometry.camera import Camera
from ..geometry.from_fields import FIELD_CHANNELS  # re-exported: what an IMAGE + FIELDS input needs
from ..geometry.from_fields import camera_from_fields
from .casting import Light, hard_shadow, reflection, soft_shadow
from .slab import Slab, build_slab

__all__ = ["ShadowInput", "ShadowResult", "input_from_row", "input_from_fields", "read_fields",
           "cast", "composite", "parse_background", "FIELD_CHANNELS"]



@dataclass
class ShadowInput:
    """Everything the caster needs: image ``rgba`` ``(H, W, 4)`` uint8, the ``camera`` of the
    frame, pixel heights (pixels, NaN off the object), the object ``mask``, optional ``up``
    fields for the foot pixels and optional ``depth_front`` (for the depth-only baseline)."""

    rgba: np.ndarray
    camera: Camera
    ph_front: np.ndarray
    ph_back: np.ndarray | None
    mask: np.ndarray
    up: tuple[np.ndarray, np.ndarray] | None = None
    depth_front: np.ndarray | None = None
    source: str = ""
    camera_note: str = ""


@dataclass
class ShadowResult:
    """``shadow`` ``(H, W)`` 0…1; ``reflection_rgb`` ``(H, W, 3)`` and ``reflection_coverage``
    ``(H, W)`` (0…1); ``composite`` ``(H, W, 3)`` uint8; the ``slab``; ``seconds`` per stage."""

    shadow: np.ndarray
    reflection_rgb: np.ndarray
    reflection_coverage: np.ndarray
    composite: np.ndarray
    slab: Slab
    seconds: dict = field(default_factory=dict)

    def shadow_png(self) -> np.ndarray:
        """Shadow layer as 8-bit grey (255 = full shadow)."""
        return np.round(np.clip(self.shadow, 0, 1) * 255).astype(np.uint8)

    def reflection_png(self) -> np.ndarray:
        """Reflection layer as straight-alpha RGBA uint8 (alpha = coverage)."""
        rgb = np.round(np.clip(self.reflection_rgb, 0, 1) * 255).astype(np.uint8)
        a = np.round(np.clip(self.reflection_coverage, 0, 1) * 255).astype(np.uint8)
        return np.concatenate([rgb, a[..., None]], axis=-1)


def _mask_from(labels: dict, rgba: np.ndarray | None, ph: np.ndarray) -> np.ndarray:
    if "mask" in labels:
        return np.asarray(labels["mask"], dtype=np.float64) > 0.5
    if rgba is not None:
        return np.asarray(rgba)[..., 3] > 127
    return np.isfinite(ph)


def input_from_row(row, predicted_labels: dict | None = None, recover: bool = False) -> ShadowInput:
    """A dataset ``ViewRow``: ground-truth labels (or ``predicted_labels``, a channel dict of the
    same view) with the row's camera; ``recover=True`` (or a row whose K/R are NaN) recovers the
    camera from the (predicted) fields instead (scale-free, yaw 0). A row of a prediction shard
    set (``orgdata predict``) carries the camera recovered from its predicted fields."""
    labels = row.labels if predicted_labels is None else predicted_labels
    missing = [c for c in ("ph_front", "ph_back") if c not in labels]
    if missing:
        raise ValueError(f"row {row.object_id}:{row.view}: labels lack {missing}")
    ph_f = np.asarray(labels["ph_front"], dtype=np.float64)
    ph_b = np.asarray(labels["ph_back"], dtype=np.float64)
    mask = _mask_from(labels, row.rgba, ph_f) & np.isfinite(ph_f)
    src = f"{row.object_id}:{row.view}" + (" (predicted)" if predicted_labels is not None else "")
    no_camera = not (np.isfinite(np.asarray(row.K, dtype=np.float64)).all()
                     and np.isfinite(np.asarray(row.R, dtype=np.float64)).all()
                     and np.isfinite(np.asarray(row.camera_position, dtype=np.float64)).all())
    if recover or no_camera:  # e.g. a prediction row written without a recovered camera
        if not all(c in labels for c in ("latitude", "up_x", "up_y")):
            raise ValueError(f"row {row.object_id}:{row.view}: no camera in the row and no "
                             "latitude/up fields to recover one from")
        cam, note = _recover(labels, mask)
        return ShadowInput(row.rgba, cam, ph_f, ph_b, mask, None, None, src, note)
    cam = camera_of(row)
    depth = row.labels.get("depth_front")
    return ShadowInput(row.rgba, cam, ph_f, ph_b, mask, None,
                       None if depth is None else np.asarray(depth, dtype=np.float64), src,
                       "row camera (K, R, position)")


def _recover(fields: dict, mask: np.ndarray) -> tuple[Camera, str]:
    cam, fit = camera_from_fields(fields["latitude"], fields["up_x"], fields["up_y"], camera_height=1.0)
    note = (f"recovered: vfov {fit.vfov_deg:.2f}°, pitch {fit.pitch_deg:.2f}°, roll "
            f"{fit.roll_deg:.2f}° (residual {fit.residual_deg:.3f}°), yaw 0, camera height 1")
    return cam, note


def read_fields(path) -> dict[str, np.ndarray]:
    """Read an EXR of field maps (channels :data:`FIELD_CHANNELS`, optional ``mask``) as float64."""
    path = Path(path)
    try:
        with OpenEXR.File(str(path), separate_channels=True) as f:
            chans = {name: np.array(ch.pixels, dtype=np.float64)
                     for name, ch in f.channels().items()}
    except Exception as e:
        raise ValueError(f"{path}: not a readable EXR ({type(e).__name__}: {e})") from None
    missing = [c for c in FIELD_CHANNELS if c not in chans]
    if missing:
        raise ValueError(f"{path}: missing channels {missing} (has {sorted(chans)})")
    shapes = {c: chans[c].shape for c in FIELD_CHANNELS}
    if len(set(shapes.values())) != 1 or len(next(iter(shapes.values()))) != 2:
        raise ValueError(f"{path}: channels must be equal (H, W) maps, got {shapes}")
    return chans


def input_from_fields(rgba, fields: dict, source: str = "") -> ShadowInput:
    """An RGBA image with its pixel-height and perspective-field maps: the camera is recovered
    from the fields (scale-free, yaw 0); the foot pixels follow that camera's up field."""
    rgba = np.asarray(rgba)
    ph_f = np.asarray(fields["ph_front"], dtype=np.float64)
    if rgba.ndim != 3 or rgba.shape[2] != 4 or rgba.shape[:2] != ph_f.shape:
        raise ValueError(f"{source or 'image'}: RGBA image {rgba.shape} does not match the fields "
                         f"{ph_f.shape}")
    mask = _mask_from(fields, rgba, ph_f) & np.isfinite(ph_f)
    if not mask.any():
        raise ValueError(f"{source or 'fields'}: no object pixel (mask/alpha empty or ph all NaN)")
    cam, note = _recover(fields, mask)
    return ShadowInput(rgba, cam, ph_f, np.asarray(fields["ph_back"], dtype=np.float64), mask,
                       None, None, source, note)


def parse_background(spec, shape: tuple[int, int]) -> np.ndarray:
    """``(H, W, 3)`` float in [0, 1] from ``None`` (light grey), a colour (``#rrggbb``,
    ``r,g,b`` in 0–255, or a grey level 0–1) or an image path (resized to the image)."""
    H, W = shape
    if spec is None:
        return np.full((H, W, 3), 0.82)
    if isinstance(spec, (tuple, list, np.ndarray)):
        c = np.asarray(spec, dtype=np.float64)
        return np.broadcast_to(c / (255.0 if c.max() > 1 else 1.0), (H, W, 3)).copy()
    s = str(spec).strip()
    if s.startswith("#") and len(s) == 7:
        c = np.array([int(s[i:i + 2], 16) for i in (1, 3, 5)], dtype=np.float64) / 255.0
        return np.broadcast_to(c, (H, W, 3)).copy()
    p = Path(s)
    if p.exists():
        try:
            with Image.open(p) as im:
                im = im.convert("RGB").resize((W, H), Image.LANCZOS)
                return np.asarray(im, dtype=np.float64) / 255.0
        except Exception as e:
            raise ValueError(f"{p}: background is not a readable image ({e})") from None
    try:
        parts = [float(x) for x in s.split(",")]
    except ValueError:
        raise ValueError(f"background {s!r}: not a file, '#rrggbb', 'r,g,b' or a grey level") from None
    if len(parts) == 1:
        return np.full((H, W, 3), float(np.clip(parts[0], 0, 1)))
    if len(parts) == 3:
        c = np.asarray(parts) / 255.0
        return np.broadcast_to(np.clip(c, 0, 1), (H, W, 3)).copy()
    raise ValueError(f"background {s!r}: give 1 or 3 numbers")


def composite(rgba, shadow, refl_rgb, refl_cov, background, reflection_strength: float = 0.0,
              shadow_opacity: float = 0.7) -> np.ndarray:
    """Background darkened by the shadow, the reflection blended in with
    ``reflection_strength × coverage``, the object (its alpha) on top. Returns uint8 RGB."""
    img = np.asarray(rgba, dtype=np.float64) / 255.0
    out = np.asarray(background, dtype=np.float64) * (1.0 - shadow_opacity * np.clip(shadow, 0, 1))[..., None]
    k = (float(reflection_strength) * np.clip(refl_cov, 0, 1))[..., None]
    out = out * (1 - k) + k * refl_rgb
    a = img[..., 3:]
    out = out * (1 - a) + img[..., :3] * a
    return np.round(np.clip(out, 0, 1) * 255).astype(np.uint8)


def cast(inp: ShadowInput, light: Light, *, reflection_strength: float = 0.0,
         glossiness_deg: float = 0.0, samples: int = 32, background=None,
         shadow_opacity: float = 0.7, seed: int = 0) -> ShadowResult:
    """Build the slab of ``inp``, cast its shadow for ``light`` (soft if ``light.softness_deg``
    > 0) and, with ``reflection_strength`` > 0, its reflection; composite over ``background``
    (see :func:`parse_background`)."""

    sec = {}
    t0 = time.perf_counter()
    slab = build_slab(inp.camera, inp.ph_front, inp.ph_back, inp.mask, up=inp.up)
    tracer = slab.scene()
    sec["slab"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    if light.softness_deg > 0:
        sh = soft_shadow(tracer, inp.camera, light, samples, skip=inp.mask, seed=seed)
    else:
        sh = hard_shadow(tracer, inp.camera, light, skip=inp.mask)
    sec["shadow"] = time.perf_counter() - t0
    H, W = inp.mask.shape
    rgb = np.zeros((H, W, 3), dtype=np.float32)
    cov = np.zeros((H, W), dtype=np.float32)
    if reflection_strength > 0:
        t0 = time.perf_counter()
        rgb, cov = reflection(tracer, inp.camera, inp.rgba, skip=inp.mask,
                              glossiness_deg=glossiness_deg, samples=samples, seed=seed)
        sec["reflection"] = time.perf_counter() - t0
    bg = parse_background(background, (H, W))
    comp = composite(inp.rgba, sh, rgb, cov, bg, reflection_strength, shadow_opacity)
    return ShadowResult(sh, rgb, cov, comp, slab, sec)
