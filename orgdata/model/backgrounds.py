"""Training-time backgrounds: the rendered object (and its contact shadow) over a background
drawn per sample. Pure numpy + Pillow.

The renders have a transparent film, so a network trained on them alone only ever sees objects
over black. :func:`composite` puts the straight-alpha RGBA over a background — a solid colour, a
linear gradient, or a random crop of an image from a folder — with the row's ``shadow_alpha``
channel (``[render] contact_shadows``, dataset/format.py) darkening the background under the
object::

    out = rgb·α + background·(1 − α − k·shadow_alpha),   k ~ U(shadow_opacity)

Only the picture changes: where α = 1 the output is the render's own colour, and the labels
(pixel heights, mask, fields) are never touched. Draws come from the generator passed in, so the
loader's seeding (``(seed, aug_seed)``) makes them reproducible.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
from PIL import Image

__all__ = ["BackgroundConfig", "KINDS", "IMAGE_SUFFIXES", "composite", "draw_background",
           "composite_view"]

KINDS = ("black", "solid", "gradient", "image")
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".webp", ".bmp", ".tif", ".tiff")


@dataclass(frozen=True)
class BackgroundConfig:
    """``kinds``: drawn uniformly per sample (``black`` = the plain render, premultiplied);
    ``p``: probability that a sample gets a background at all (else black); ``image_dir``: the
    folder ``image`` crops come from (required for it); ``shadow_opacity``: range of the factor
    ``k`` on the contact shadow ((0, 0) ignores it); ``crop_scale``: an image is scaled so that
    it covers the view at ``U(crop_scale)`` × the smallest covering scale, then cropped at
    random."""

    kinds: tuple[str, ...] = ("solid", "gradient")
    p: float = 0.8
    image_dir: str | None = None
    shadow_opacity: tuple[float, float] = (0.6, 1.0)
    crop_scale: tuple[float, float] = (1.0, 2.0)

    def __post_init__(self):
        bad = [k for k in self.kinds if k not in KINDS]
        if bad or not self.kinds:
            raise ValueError(f"background kinds {list(self.kinds)}: each must be one of {', '.join(KINDS)}")
        if not 0.0 <= self.p <= 1.0:
            raise ValueError(f"background p = {self.p} must lie in [0, 1]")
        lo, hi = self.shadow_opacity
        if not 0.0 <= lo <= hi <= 1.0:
            raise ValueError(f"background shadow_opacity {list(self.shadow_opacity)} must be [low, high] in [0, 1]")
        if not 0.0 < self.crop_scale[0] <= self.crop_scale[1]:
            raise ValueError(f"background crop_scale {list(self.crop_scale)} must be 0 < low ≤ high")
        if "image" in self.kinds and not self.image_dir:
            raise ValueError("background kind 'image' needs an image folder (background_dir)")

    def check(self) -> int:
        """Before training: the image folder exists and holds images (ValueError naming it).
        Returns the number of background images (0 without the ``image`` kind)."""
        return len(_image_files(str(self.image_dir))) if "image" in self.kinds else 0


@lru_cache(maxsize=8)
def _image_files(folder: str) -> tuple[Path, ...]:
    d = Path(folder)
    if not d.is_dir():
        raise ValueError(f"background folder {d}: no such folder")
    files = tuple(sorted(p for p in d.rglob("*") if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES))
    if not files:
        raise ValueError(f"background folder {d} holds no images ({', '.join(IMAGE_SUFFIXES)})")
    return files


def _image_crop(path: Path, H: int, W: int, rng: np.random.Generator, crop_scale) -> np.ndarray:
    try:
        with Image.open(path) as im:
            im = im.convert("RGB")
    except Exception as e:  # noqa: BLE001 - name the file, never train on a silent substitute
        raise ValueError(f"background image {path}: cannot read it ({type(e).__name__}: {e})") from None
    w, h = im.size
    s = max(W / w, H / h) * rng.uniform(*crop_scale)
    nw, nh = max(W, int(np.ceil(w * s))), max(H, int(np.ceil(h * s)))
    im = im.resize((nw, nh), Image.BILINEAR)
    x0 = int(rng.integers(0, nw - W + 1))
    y0 = int(rng.integers(0, nh - H + 1))
    return np.asarray(im.crop((x0, y0, x0 + W, y0 + H)), dtype=np.float32) / 255.0


def draw_background(H: int, W: int, rng: np.random.Generator, cfg: BackgroundConfig) -> np.ndarray | None:
    """One background ``(H, W, 3)`` float32 in [0, 1], or None for ``black`` (no composite)."""
    if rng.uniform() >= cfg.p:
        return None
    kind = cfg.kinds[int(rng.integers(len(cfg.kinds)))]
    if kind == "black":
        return None
    if kind == "solid":
        return np.broadcast_to(rng.uniform(0, 1, 3).astype(np.float32), (H, W, 3))
    if kind == "gradient":
        c0, c1 = rng.uniform(0, 1, (2, 3)).astype(np.float32)
        phi = rng.uniform(0, 2 * np.pi)
        yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
        t = np.cos(phi) * (xx / max(W - 1, 1)) + np.sin(phi) * (yy / max(H - 1, 1))
        t = (t - t.min()) / max(float(t.max() - t.min()), 1e-6)
        return c0 + t[..., None] * (c1 - c0)
    files = _image_files(str(cfg.image_dir))
    return _image_crop(files[int(rng.integers(len(files)))], H, W, rng, cfg.crop_scale)


def composite(image: np.ndarray, alpha: np.ndarray, shadow_alpha: np.ndarray | None,
              rng: np.random.Generator, cfg: BackgroundConfig) -> np.ndarray | None:
    """``image`` (H, W, 3) straight colour in [0, 1] with ``alpha`` (H, W) in [0, 1] (and the
    optional ``shadow_alpha`` (H, W)) over a background drawn from ``rng``: ``(H, W, 3)``
    float32, or None when the draw is ``black`` (keep the premultiplied render)."""
    H, W = alpha.shape
    bg = draw_background(H, W, rng, cfg)
    if bg is None:
        return None
    a = np.asarray(alpha, np.float32)[..., None]
    keep = 1.0 - a
    if shadow_alpha is not None and cfg.shadow_opacity[1] > 0:
        k = np.float32(rng.uniform(*cfg.shadow_opacity))
        keep = keep - k * np.clip(np.asarray(shadow_alpha, np.float32), 0.0, 1.0)[..., None]
    out = np.asarray(image, np.float32) * a + bg * np.clip(keep, 0.0, 1.0)
    return np.clip(out, 0.0, 1.0, out=out)


def composite_view(view, shadow_alpha, rng: np.random.Generator, cfg: BackgroundConfig):
    """:func:`composite` on a loader :class:`~orgdata.model.augment.View` with the row's
    ``shadow_alpha`` label (None when the row has none): the same View with an opaque picture,
    or the View itself for a ``black`` draw. Labels and camera are not touched."""
    shadow = shadow_alpha if cfg.shadow_opacity[1] > 0 else None
    rgba = view.rgba
    out = composite(rgba[..., :3].astype(np.float32) / 255.0, rgba[..., 3].astype(np.float32) / 255.0,
                    shadow, rng, cfg)
    if out is None:
        return view
    pic = np.empty_like(rgba)
    pic[..., :3] = np.round(out * 255.0).astype(np.uint8)
    pic[..., 3] = 255
    return dataclasses.replace(view, rgba=pic)
