"""Augmentations that keep the ground truth exact (geometry.md §7). Pure numpy + Pillow.

A :class:`View` carries the picture, the ray-dependent labels (pixel heights, mask) and the
camera. Every geometric op transforms the camera with :meth:`Camera.flipped` / ``.cropped`` /
``.resized``; latitude and up are then recomputed in closed form from the transformed camera
(:func:`View.fields`), so they are exact at every output pixel centre. Pixel heights are
resampled with nearest neighbour (the label of the nearest source ray, never a blend across the
object's silhouette) and multiplied by the resize scale.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from PIL import Image

from ..geometry.camera import Camera
from ..geometry.fields import perspective_fields

__all__ = ["View", "AugmentConfig", "flip", "rotate", "inscribed_square", "crop", "resize",
           "color_jitter", "augment", "center_square", "to_planes"]


@dataclass(frozen=True)
class View:
    """``rgba`` (H, W, 4) uint8; ``ph_front_px``/``ph_back_px`` (H, W) float32 pixels (NaN off
    the object); ``mask`` (H, W) bool; ``camera`` of exactly this image. ``latitude``/``up_x``/
    ``up_y`` are optional stored fields (used only when not recomputing); ``depth`` an optional
    camera z-depth map (world units; flips, crops and resizes leave its values unchanged)."""

    rgba: np.ndarray
    ph_front_px: np.ndarray
    ph_back_px: np.ndarray
    mask: np.ndarray
    camera: Camera
    latitude: np.ndarray | None = None
    up_x: np.ndarray | None = None
    up_y: np.ndarray | None = None
    depth: np.ndarray | None = None

    def fields(self, recompute: bool = True, dtype=np.float64):
        """(latitude, up_x, up_y) of this view; closed form from the camera when ``recompute``
        (:func:`~orgdata.geometry.fields.perspective_fields`). The loader asks for float32
        (~1e-7 rad, at about half the cost); the default float64 is exact to ~1e-15."""
        if recompute or self.latitude is None:
            pf = perspective_fields(self.camera, dtype=dtype)
            return pf.latitude, pf.up_x, pf.up_y
        return self.latitude, self.up_x, self.up_y


def _map(v: View, fn, up_x_sign: float = 1.0, picture: bool = True) -> dict:
    keys = ("rgba", "ph_front_px", "ph_back_px", "mask") if picture else ("ph_front_px", "ph_back_px", "mask")
    out = {k: fn(getattr(v, k)) for k in keys}
    for k in ("latitude", "up_y", "depth"):
        a = getattr(v, k)
        out[k] = None if a is None else fn(a)
    out["up_x"] = None if v.up_x is None else up_x_sign * fn(v.up_x)
    return out


def flip(v: View) -> View:
    """Horizontal mirror: every map mirrored, ``up_x`` negated (roll negates in the camera)."""
    return View(camera=v.camera.flipped(), **_map(v, lambda a: a[:, ::-1], up_x_sign=-1.0))


def rotate(v: View, angle_deg: float) -> View:
    """Turn the picture ``angle_deg`` counter-clockwise on screen about the image centre, same
    size: the camera rolls by ``angle_deg`` about its optical axis (:meth:`Camera.rotated`), so
    every label stays exact. The picture is resampled bilinearly (Pillow); ph, mask, depth and
    stored fields take the nearest source pixel (ph is an image distance: a rotation keeps it);
    stored up vectors turn with the picture. Pixels from outside the source are empty (alpha 0,
    ph NaN, mask False): :func:`augment` crops inside :func:`inscribed_square`."""
    H, W = v.mask.shape
    cam = v.camera.rotated(angle_deg)
    a = np.radians(float(angle_deg))
    ca, sa = np.cos(a), np.sin(a)
    o = np.array([(W - 1) / 2.0, (H - 1) / 2.0])
    # source of each output pixel: u = Qᵀ (u' - o) + o, as one flat index (a 1-D take is much
    # cheaper than 2-D fancy indexing); pixels from outside point at a spare empty element
    du = np.arange(W, dtype=np.float32) - np.float32(o[0])
    dv = np.arange(H, dtype=np.float32)[:, None] - np.float32(o[1])
    su = np.rint(np.float32(ca) * du - np.float32(sa) * dv + np.float32(o[0])).astype(np.int32)
    sv = np.rint(np.float32(sa) * du + np.float32(ca) * dv + np.float32(o[1])).astype(np.int32)
    inside = (su >= 0) & (su < W) & (sv >= 0) & (sv < H)
    flat = sv * np.int32(W) + su
    flat[~inside] = H * W

    def near(arr, empty):
        a = np.asarray(arr)
        return np.append(a.ravel(), np.asarray(empty, a.dtype)).take(flat)

    out = {k: None if getattr(v, k) is None else near(getattr(v, k), np.nan)
           for k in ("ph_front_px", "ph_back_px", "latitude", "depth")}
    out["mask"] = near(v.mask, False)
    if v.up_x is not None and v.up_y is not None:
        ux, uy = near(v.up_x, np.nan), near(v.up_y, np.nan)
        out["up_x"], out["up_y"] = ca * ux + sa * uy, -sa * ux + ca * uy
    else:
        out["up_x"] = out["up_y"] = None
    # Pillow's affine maps output to input in its own coordinates (pixel centres at +½), in
    # which the centre of the image is (W/2, H/2).
    cx, cy = W / 2.0, H / 2.0
    # (rounded: cos 90° = 6e-17 would put edge samples a hair outside the picture)
    data = tuple(round(float(x), 12) for x in
                 (ca, -sa, cx - ca * cx + sa * cy, sa, ca, cy - sa * cx - ca * cy))
    out["rgba"] = np.asarray(Image.fromarray(np.ascontiguousarray(v.rgba)).transform(
        (W, H), Image.AFFINE, data, resample=Image.BILINEAR))
    return View(camera=cam, **out)


def inscribed_square(width: int, height: int, angle_deg: float) -> int:
    """Side (pixels) of the largest centred axis-aligned square inside a ``width`` × ``height``
    picture turned by ``angle_deg`` about its centre: ``min(W, H) / (|cos a| + |sin a|)``."""
    a = np.radians(float(angle_deg))
    return max(1, int(np.floor(min(width, height) / (abs(np.cos(a)) + abs(np.sin(a))) + 1e-9)))


def crop(v: View, x0: int, y0: int, width: int, height: int) -> View:
    """Crop with top-left pixel ``(x0, y0)``: maps sliced, principal point moves to ``c - (x0, y0)``."""
    H, W = v.mask.shape
    if not (0 <= x0 and 0 <= y0 and x0 + width <= W and y0 + height <= H and width > 0 and height > 0):
        raise ValueError(f"crop ({x0}, {y0}, {width}, {height}) outside the {W}x{H} image")
    sl = (slice(y0, y0 + height), slice(x0, x0 + width))
    return View(camera=v.camera.cropped(x0, y0, width, height), **_map(v, lambda a: a[sl]))


def _nearest_index(n_out: int, scale: float, n_in: int) -> np.ndarray:
    """Source pixel nearest to each output pixel centre: ``u = (u' + ½) / s - ½``."""
    src = np.rint((np.arange(n_out) + 0.5) / scale - 0.5).astype(np.int64)
    return np.clip(src, 0, n_in - 1)


def resize(v: View, scale: float) -> View:
    """Isotropic resize by ``scale`` (output size ``round(W s) x round(H s)``): picture by
    Pillow bilinear (antialiased when shrinking), ph and mask by nearest neighbour with ph × s,
    camera by :meth:`Camera.resized`. Stored fields (if any) are resampled nearest: recompute
    them from the camera for exact values."""
    cam = v.camera.resized(scale)
    H, W = v.mask.shape
    iy = _nearest_index(cam.height, scale, H)
    ix = _nearest_index(cam.width, scale, W)

    def near(a):
        return a[iy][:, ix]  # two 1-D takes: much cheaper than one broadcast 2-D fancy index

    small = _map(v, near, picture=False)  # the picture is resized by Pillow
    small["rgba"] = np.asarray(Image.fromarray(np.ascontiguousarray(v.rgba)).resize(
        (cam.width, cam.height), Image.BILINEAR))
    small["ph_front_px"] = small["ph_front_px"] * np.float32(scale)
    small["ph_back_px"] = small["ph_back_px"] * np.float32(scale)
    out = small
    return View(camera=cam, **out)


_LUMA = np.array([0.299, 0.587, 0.114], np.float32)


def color_jitter(rgb: np.ndarray, rng: np.random.Generator, brightness: float = 0.3,
                 contrast: float = 0.3, saturation: float = 0.3) -> np.ndarray:
    """Random brightness / contrast / saturation on planar float RGB in [0, 1] ``(3, H, W)``;
    labels untouched.

    All three are affine in the colour, so they are folded into one 3×3 matrix and an offset:
    brightness ``x b``; contrast ``(x - m) c + m`` around the mean luma ``m`` of the brightened
    image; saturation ``(x - y) s + y`` around each pixel's luma ``y``."""
    b = rng.uniform(1 - brightness, 1 + brightness)
    c = rng.uniform(1 - contrast, 1 + contrast)
    s = rng.uniform(1 - saturation, 1 + saturation)
    x = np.asarray(rgb, np.float32).reshape(3, -1)
    m = float(_LUMA @ x.mean(axis=1)) * b
    sat = s * np.eye(3) + (1 - s) * np.outer(np.ones(3), _LUMA)
    M = (sat * (c * b)).astype(np.float32)
    o = (sat @ np.full(3, (1 - c) * m)).astype(np.float32)
    out = M @ x  # (3, 3) @ (3, N): one sgemm
    out += o[:, None]
    return np.clip(out, 0.0, 1.0, out=out).reshape(np.shape(rgb))


@dataclass(frozen=True)
class AugmentConfig:
    """``flip_p``: mirror probability; ``crop_scale``: side of the random square crop as a
    fraction of the shorter image side (at most the inscribed square when rotated); ``rotate_deg``:
    in-plane rotation drawn uniformly in ``±rotate_deg`` (0 disables); jitter strengths (0
    disables)."""

    flip_p: float = 0.5
    crop_scale: tuple[float, float] = (0.7, 1.0)
    brightness: float = 0.3
    contrast: float = 0.3
    saturation: float = 0.3
    rotate_deg: float = 0.0


def center_square(v: View, size: int) -> View:
    """Deterministic: the largest centred square, resized to ``size`` (validation/prediction)."""
    H, W = v.mask.shape
    c = min(H, W)
    if (H, W) != (c, c):
        v = crop(v, (W - c) // 2, (H - c) // 2, c, c)
    return v if c == size else resize(v, size / c)


def augment(v: View, size: int, rng: np.random.Generator, cfg: AugmentConfig = AugmentConfig()):
    """Random flip → random rotation (``cfg.rotate_deg``) → random square crop → resize to
    ``size``². Returns ``(view, planes)`` where ``planes`` (4, size, size) float32 is the picture
    in [0, 1], RGB colour-jittered, alpha last (not premultiplied).

    A rotated view is cropped inside its :func:`inscribed_square`, so no pixel from outside the
    source (an empty wedge whose edges would give the rotation away) reaches the network."""
    if rng.uniform() < cfg.flip_p:
        v = flip(v)
    H, W = v.mask.shape
    angle = float(rng.uniform(-cfg.rotate_deg, cfg.rotate_deg)) if cfg.rotate_deg > 0 else 0.0
    if angle:
        v = rotate(v, angle)
        side = inscribed_square(W, H, angle)
        lo_x, lo_y = (W - side) // 2, (H - side) // 2
        region = (lo_x, lo_y, side, side)
    else:
        region = (0, 0, W, H)
    rx, ry, rw, rh = region
    # the crop side is drawn against the whole picture (the same zoom as without rotation) and
    # clipped to the inscribed square
    c = int(np.clip(round(min(H, W) * rng.uniform(*cfg.crop_scale)), 1, min(rw, rh)))
    x0 = rx + int(rng.integers(0, rw - c + 1))
    y0 = ry + int(rng.integers(0, rh - c + 1))
    if (c, c) != (H, W):
        v = crop(v, x0, y0, c, c)
    if c != size:
        v = resize(v, size / c)
    planes = to_planes(v.rgba)
    if cfg.brightness or cfg.contrast or cfg.saturation:
        planes[:3] = color_jitter(planes[:3], rng, cfg.brightness, cfg.contrast, cfg.saturation)
    return v, planes


def to_planes(rgba: np.ndarray) -> np.ndarray:
    """(H, W, 4) uint8 → (4, H, W) float32 in [0, 1]."""
    out = np.empty((4,) + rgba.shape[:2], np.float32)
    np.multiply(np.moveaxis(rgba, -1, 0), np.float32(1 / 255), out=out)
    return out
