"""Put the object into the background photo: slab, placement, re-render, shadow, composite.

:func:`compose` is the whole computation (no file is touched); :func:`write_outputs` writes the
composite and the ``--debug`` files afterwards, each atomically, so a failure never leaves a
partial output behind. See docs/compose.md.
"""
from __future__ import annotations

import io
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image

from ..fileio import atomic_write_bytes
from ..errors import ParameterError
from ..geometry.camera import Camera
from ..shadow import Light, ShadowInput, Slab, build_slab, composite, hard_shadow, soft_shadow
from ..shadow.casting import OccluderScene
from .camera import check_size
from .inputs import require_back
from .placement import Placement, place
from .render import SlabRender, render_slab

__all__ = ["ComposeResult", "compose", "write_outputs", "encode_image", "check_suffix", "DEBUG_FILES"]

#: Files written into ``--debug DIR``.
DEBUG_FILES = ("slab.ply", "mask.png", "shadow.png", "seen.png", "object.png", "compose.json")


@dataclass
class ComposeResult:
    """``composite`` ``(H, W, 3)`` uint8; ``render`` the re-rendered object (colour, alpha, seen);
    ``shadow`` ``(H, W)`` 0…1 matte on the background's ground (zeros without a light); the
    ``placement``, the object's ``slab`` (its own frame), the background ``camera``, the ``light``
    and ``seconds`` per stage."""

    composite: np.ndarray
    render: SlabRender
    shadow: np.ndarray
    placement: Placement
    slab: Slab
    camera: Camera
    object: ShadowInput
    light: Light | None
    seconds: dict = field(default_factory=dict)

    @property
    def coverage(self) -> float:
        """Share of the composite object's texture (alpha-weighted) taken from texels the object's
        camera saw; the rest was filled from the nearest seen texel."""
        return self.render.coverage

    @property
    def mask(self) -> np.ndarray:
        return self.render.alpha

    def placed_vertices(self) -> np.ndarray:
        return self.placement.apply(self.slab.vertices)

    def object_rgba(self) -> np.ndarray:
        """The re-rendered object alone, straight-alpha RGBA uint8."""
        rgb = np.round(np.clip(self.render.rgb, 0, 1) * 255)
        a = np.round(np.clip(self.render.alpha, 0, 1) * 255)
        return np.concatenate([rgb, a[..., None]], axis=-1).astype(np.uint8)

    def ply_bytes(self) -> bytes:
        """The placed slab (background frame) as a binary PLY, vertices coloured from the nearest
        object texel."""
        import trimesh  # lazy: trimesh and scipy, seconds to import; only the occluder mesh needs them
        from scipy.spatial import cKDTree

        valid = self.slab.valid
        _, k = cKDTree(self.slab.front[valid]).query(self.slab.vertices)
        rgba = self.object.rgba[valid][k].copy()
        rgba[:, 3] = 255
        mesh = trimesh.Trimesh(self.placed_vertices(), self.slab.faces, vertex_colors=rgba,
                               process=False)
        data = mesh.export(file_type="ply", encoding="binary")
        return data if isinstance(data, bytes) else data.encode()

    def summary(self) -> dict:
        bg = self.camera
        return {"object": self.object.source, "object_camera": self.object.camera.to_dict(),
                "object_camera_note": self.object.camera_note,
                "background_camera": bg.to_dict(), "placement": self.placement.to_dict(),
                "coverage": self.coverage, "object_pixels": float(self.render.alpha.sum()),
                "slab_triangles": int(len(self.slab.faces)),
                "light": None if self.light is None else {
                    "azimuth_deg": self.light.azimuth_deg, "elevation_deg": self.light.elevation_deg,
                    "softness_deg": self.light.softness_deg, "distance": self.light.distance},
                "shadow_pixels": int((self.shadow > 0.5).sum()), "seconds": self.seconds}


def _as_float_rgb(background) -> np.ndarray:
    bg = np.asarray(background)
    if bg.ndim != 3 or bg.shape[2] not in (3, 4):
        raise ValueError(f"background must be an (H, W, 3) image, got shape {bg.shape}")
    bg = bg[..., :3]
    return bg.astype(np.float64) / 255.0 if bg.dtype == np.uint8 else bg.astype(np.float64)


def compose(obj: ShadowInput, background, camera: Camera, at_uv, *, height_px: float | None = None,
            scale: float | None = None, yaw_deg: float = 0.0, light: Light | None = None,
            samples: int = 32, shadow_opacity: float = 0.7, supersample: int = 3, seed: int = 0,
            background_name: str = "background") -> ComposeResult:
    """Compose ``obj`` into ``background`` (``(H, W, 3)`` uint8 or float in [0, 1]) seen by
    ``camera`` (its ground frame, :mod:`.camera`), the object's foot at pixel ``at_uv``.

    Size: ``height_px`` or ``scale`` (:func:`.placement.place`); ``yaw_deg`` turns the object about
    the vertical through its foot. ``light`` (background frame, azimuth 0 = +Y): the slab's
    shadow on the ground darkens the photo by ``1 - shadow_opacity × shadow`` (soft when
    ``light.softness_deg > 0``, ``samples`` rays per pixel). ``supersample``: sub-rays per pixel
    side of the object's re-render (soft edges). Raises ``ValueError`` naming the input at fault."""
    sec = {}
    bg = _as_float_rgb(background)
    check_size(camera, bg.shape, background_name)
    require_back(obj)
    if not 0 <= float(shadow_opacity) <= 1:
        raise ParameterError(f"$shadow_opacity must be in [0, 1], got {shadow_opacity}", shadow_opacity)
    if int(samples) < 1:
        raise ParameterError(f"$samples must be ≥ 1, got {samples}", samples)
    t0 = time.perf_counter()
    # The slab exactly as `orgdata shadow` builds it (orgdata.shadow.scene.cast).
    slab = build_slab(obj.camera, obj.ph_front, obj.ph_back, obj.mask, up=obj.up)
    sec["slab"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    pl = place(slab.vertices, obj.camera, camera, at_uv, height_px=height_px, scale=scale,
               yaw_deg=yaw_deg, source=background_name)
    sec["placement"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    scene = OccluderScene(pl.apply(slab.vertices), slab.faces)  # the placed slab, for both
    ren = render_slab(slab, obj.rgba, pl, camera, supersample, scene)
    sec["render"] = time.perf_counter() - t0
    if not ren.alpha.sum() > 0:
        raise ParameterError(f"the placed object covers no pixel of {background_name} (it is smaller "
                             "than a pixel or outside the frame): give a larger $height_px or $scale")
    H, W = camera.height, camera.width
    shadow = np.zeros((H, W), np.float32)
    if light is not None:
        t0 = time.perf_counter()
        skip = ren.alpha >= 1.0  # fully covered: the ground there is hidden
        if light.softness_deg > 0:
            shadow = soft_shadow(scene, camera, light, int(samples), skip=skip, seed=seed)
        else:
            shadow = hard_shadow(scene, camera, light, skip=skip)
        sec["shadow"] = time.perf_counter() - t0
    rgba255 = np.concatenate([ren.rgb, ren.alpha[..., None]], axis=-1).astype(np.float64) * 255.0
    zeros = np.zeros((H, W), np.float32)
    comp = composite(rgba255, shadow, np.zeros((H, W, 3), np.float32), zeros, bg, 0.0,
                     float(shadow_opacity))
    return ComposeResult(comp, ren, shadow, pl, slab, camera, obj, light, sec)


def check_suffix(path) -> str:
    """The PIL format of ``path``'s suffix; ``ValueError`` for one PIL cannot write."""
    fmt = Image.registered_extensions().get(Path(path).suffix.lower())
    if fmt is None or fmt not in Image.SAVE:
        raise ValueError(f"{path}: unknown image suffix (use .png, .jpg, .tif, ...)")
    return fmt


def encode_image(arr: np.ndarray, path) -> bytes:
    """``arr`` (uint8 grey, RGB or RGBA) encoded in the format of ``path``'s suffix."""
    fmt = check_suffix(path)
    im = Image.fromarray(np.ascontiguousarray(arr))
    if fmt == "JPEG" and im.mode == "RGBA":
        im = im.convert("RGB")
    buf = io.BytesIO()
    im.save(buf, format=fmt, **({"quality": 95} if fmt == "JPEG" else {}))
    return buf.getvalue()


def write_outputs(res: ComposeResult, out, debug_dir=None) -> list[str]:
    """Write the composite to ``out`` and, with ``debug_dir``, :data:`DEBUG_FILES`; everything is
    encoded first and each file written atomically. Returns the paths written."""
    out = Path(out)
    files = [(out, encode_image(res.composite, out))]
    if debug_dir is not None:
        d = Path(debug_dir)
        u8 = lambda a: np.round(np.clip(a, 0, 1) * 255).astype(np.uint8)  # noqa: E731
        files += [(d / "slab.ply", res.ply_bytes()),
                  (d / "mask.png", encode_image(u8(res.render.alpha), "m.png")),
                  (d / "shadow.png", encode_image(u8(res.shadow), "s.png")),
                  (d / "seen.png", encode_image(u8(res.render.seen * (res.render.alpha > 0)), "s.png")),
                  (d / "object.png", encode_image(res.object_rgba(), "o.png")),
                  (d / "compose.json", (json.dumps(res.summary(), indent=1) + "\n").encode())]
    for p, data in files:
        p.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(p, data)
    return [str(p) for p, _ in files]
