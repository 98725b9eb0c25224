"""The two implementations of :class:`orgdata.pipeline.renderer.Renderer`, so the pipeline does
not care which one runs.

- ``blender``: Cycles through ``orgdata.blender`` (bpy imported lazily, in the worker).
- ``embree``: no Blender at all; trimesh import and a Lambert shading of the traced hits.
  Labels are identical in kind (same tracer); the RGB is a plain shaded image. Used for
  label-only datasets, CI-speed tests and machines without bpy.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import tempfile
from pathlib import Path

from ..errors import InputError, SetupError
from ..tempdirs import process_tmpdir
from .renderer import LoadedMesh, Rendered, Renderer, check_device
from ..geometry.normalize import YUP_TO_ZUP, apply_transform, ground_normalisation
from ..meshes import check_triangle_budget, prepare_input
from ..meshes.formats import import_up_axis
from ..dataset.quality import light_level
from ..blender import BlenderSession
from ..meshes.convert import ContainedResolver
from ..blender.world import hdri_names, resolve_hdri
from ..geometry.exposure import exposure_gain

if TYPE_CHECKING:
    from ..meshes import Limits

__all__ = ["LoadedMesh", "Rendered", "Renderer", "EmbreeRenderer", "BlenderRenderer", "get_renderer",
           "RENDERERS"]

RENDERERS = ("blender", "embree")


class EmbreeRenderer(Renderer):
    name = "embree"
    needs_trace = True  # shades the traced first hits

    def __init__(self, device: str = "cpu"):
        check_device(self.name, device)
        self.objects_loaded = 0
        self._tris = None
        self._colors = None  # (n, 3) per-triangle base colour from vertex colours, or None
        self._tmp = None

    def check(self, spec) -> None:
        """Nothing to set up beyond the imports (done by now), except that a ``world = "hdri"``
        spec must name maps to draw from (the rows record the draws)."""
        if spec.lights.world == "hdri":
            hdri_names(spec.lights)

    def execution(self) -> dict[str, str]:
        return {"render_device": "cpu", "blender_version": ""}

    @property
    def device_note(self) -> str:
        return "embree (CPU)"

    def load(self, path: str, log_path: str | None = None, up_axis: str = "y",
             limits: Limits | None = None) -> LoadedMesh:
        """Check and import ``path`` with trimesh, normalised onto the ground. Any failure of
        the importer on the file is the file's fault (:class:`InputError`)."""
        # The same checks and reference sanitising as the Blender session: import the
        # sanitised copy, so references outside the asset's folder are not followed here either.
        if self._tmp is None:
            self._tmp = process_tmpdir("orgdata_embree_")
        with tempfile.TemporaryDirectory(dir=self._tmp) as tmp:
            prep = prepare_input(path, Path(tmp), limits, up_axis=up_axis)
            try:
                geoms = _trimesh_geometry(prep.import_path)
                check_triangle_budget(sum(len(g.faces) for g in geoms), limits and limits.max_triangles)
                tris = np.concatenate([g.triangles for g in geoms]) if geoms else np.zeros((0, 3, 3))
                colors = _face_colors(geoms)
                textured = any(getattr(g.visual, "kind", None) == "texture"
                               and _has_image(getattr(g.visual, "material", None)) for g in geoms)
            except InputError:
                raise
            except Exception as e:  # trimesh raises many types for bad files
                msg = " ".join(str(e).split())[:200]
                raise InputError(f"failed to import: {type(e).__name__}: {msg}") from None
        if not geoms:
            raise InputError("imports no mesh")
        if len(tris) == 0:
            raise InputError("mesh has no faces")
        if not np.isfinite(tris).all():
            raise InputError("NaN/inf vertex coordinates")
        # the same convention as the Blender importers: Y-up → Z-up unless the file is Z-up;
        # a format that fixes its axis by specification wins (glTF is +Y up, a converted
        # Collada/3MF/OFF file was made so): the registry says
        up = YUP_TO_ZUP if import_up_axis(prep.import_path, up_axis) == "y" else np.eye(4)
        tris = apply_transform(tris, up)
        T = ground_normalisation(tris)
        self._tris = apply_transform(tris, T)
        self._colors = colors
        self.objects_loaded += 1
        return LoadedMesh(self._tris, T @ up, list(prep.warnings),
                          untextured=not textured and self._colors is None,
                          meters_per_unit=prep.meters_per_unit)

    def render(self, camera, lights, world_strength, settings, trace=None, hdri=None,
               exposure=None) -> "Rendered":
        """Lambert-shaded RGBA of the traced first hits (``trace`` is the view's TraceResult).
        The shading is treated as linear light and scaled by the exposure rule like the Blender
        renderer's (orgdata.geometry.exposure). Environment maps and contact shadows are Cycles
        features: ``hdri`` only sets the ambient term's strength here, and no ``shadow_alpha`` is
        made."""
        H, W = camera.height, camera.width
        rgba = np.zeros((H, W, 4), dtype=np.uint8)
        prim = trace.prim_front
        hit = prim >= 0
        t = self._tris[prim[hit]]
        n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
        n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-300
        view = camera.position - trace.point_front[hit]
        n *= np.sign(np.einsum("ij,ij->i", n, view))[:, None]  # face the camera
        shade = np.full(len(n), float(world_strength) * 0.35)
        for lt in lights:
            ldir = -np.asarray(lt.direction)
            shade += 0.6 * np.clip(n @ ldir, 0, None)
        base = np.array([0.8, 0.75, 0.7]) if self._colors is None else self._colors[prim[hit]]
        col = shade[:, None] * base
        gain = 1.0
        if exposure is not None and exposure.mode == "median":
            gain = exposure_gain(col, np.ones(len(col), dtype=bool), exposure.median_luminance,
                                 exposure.max_stops, exposure.max_clipped_fraction)
        col = np.clip(col * gain, 0, 1)
        rgba[hit, :3] = np.round(col * 255).astype(np.uint8)
        rgba[hit, 3] = 255

        # the shading term is the light a white surface would return: albedo-free by construction
        level = light_level(np.repeat(shade[:, None], 3, axis=1), np.ones(len(shade), dtype=bool), gain)
        return Rendered(rgba, None, gain, level)

    def share_tracer(self, source) -> None:
        pass  # it shades the worker's own trace

    def end_object(self) -> None:
        pass

    def close(self) -> None:
        pass


class BlenderRenderer(Renderer):
    name = "blender"
    needs_trace = False

    def __init__(self, device: str = "cpu"):
        self.requested_device = device
        self.session = BlenderSession(device=device)
        self.objects_loaded = 0

    def check(self, spec) -> None:
        """Raise :class:`SetupError` if Blender refuses ``spec``'s render settings or the device
        cannot render a frame."""
        self.session.check(spec.render, exposure=spec.exposure)
        self.session.check_world(spec.lights)

    def execution(self) -> dict[str, str]:
        return {"render_device": self.session.render_device,
                "blender_version": self.session.blender_version}

    @property
    def device_note(self) -> str:
        """One line for the user: what renders, and why when ``auto`` fell back to the CPU
        (naming the parameter as ``$device``: :func:`orgdata.errors.in_words`)."""
        s = self.session
        if s.gpu_backend:
            return f"Cycles on {s.render_device} ($device {self.requested_device})"
        if self.requested_device == "auto":
            return (f"Cycles on the CPU: $device auto found no GPU (probed {', '.join(s.probed) or 'none'}); "
                    "rendering falls back to the CPU")
        return "Cycles on the CPU ($device cpu)"

    def load(self, path: str, log_path: str | None = None, up_axis: str = "y",
             limits: Limits | None = None) -> LoadedMesh:
        if log_path is not None:
            self.session.log_path = log_path
        obj = self.session.load_object(path, up_axis=up_axis, limits=limits)
        self.objects_loaded += 1
        return LoadedMesh(np.asarray(obj.triangles, dtype=np.float64),
                          np.asarray(obj.object_to_world, dtype=np.float64), list(obj.warnings),
                          untextured=obj.untextured, meters_per_unit=obj.meters_per_unit)

    def render(self, camera, lights, world_strength, settings, trace=None, hdri=None,
               exposure=None) -> Rendered:
        """``hdri``: ``(map name, rotation_deg, hdri_dir)`` of a ``world = "hdri"`` view, or None."""
        if hdri is not None:
            hdri = (resolve_hdri(hdri[0], hdri[2]), hdri[1])
        out = self.session.render_view(camera, lights, world_strength, settings, hdri=hdri, exposure=exposure)
        return Rendered(out.rgba, out.shadow_alpha, out.exposure_scale, out.light_level)

    def share_tracer(self, source) -> None:
        self.session.share_tracer(source)

    def end_object(self) -> None:
        """The object is done: Blender's output no longer goes to its log (which is removed on
        success, or belongs to a dataset this long-lived worker may never see again)."""
        self.session.log_path = None

    def close(self) -> None:
        self.session.close()


def _trimesh_geometry(path):
    """The triangle meshes of a file, read by trimesh with every reference decided by
    ``orgdata.meshes.refs.resolve_reference`` inside the file's folder (the sanitised copy
    names nothing else)."""
    import trimesh  # lazy: trimesh, seconds of start-up

    scene = trimesh.load(str(path), force="scene", resolver=ContainedResolver(Path(path).parent))
    return [g for g in scene.dump() if isinstance(g, trimesh.Trimesh)] if scene.geometry else []


def _has_image(material) -> bool:
    """A trimesh material with an image texture (OBJ/MTL: ``image``; glTF: ``baseColorTexture``)."""
    return material is not None and any(getattr(material, k, None) is not None
                                        for k in ("image", "baseColorTexture"))


def _face_colors(geoms) -> np.ndarray | None:
    """Per-triangle base colour (the mean of its vertices' colours, sRGB 0..1) of meshes that
    carry vertex colours, in the order of ``np.concatenate([g.triangles ...])``; None if none do."""
    if not any(getattr(g.visual, "kind", None) == "vertex" for g in geoms):
        return None
    parts = []
    for g in geoms:
        if getattr(g.visual, "kind", None) == "vertex":
            vc = np.asarray(g.visual.vertex_colors, dtype=np.float64)[:, :3] / 255.0
            parts.append(vc[g.faces].mean(axis=1))
        else:
            parts.append(np.tile([0.8, 0.75, 0.7], (len(g.faces), 1)))
    return np.concatenate(parts)


def get_renderer(name: str, device: str = "cpu") -> Renderer:
    if name == "embree":
        return EmbreeRenderer(device)
    if name == "blender":
        return BlenderRenderer(device)
    raise ValueError(f"unknown renderer {name!r} (choose from {', '.join(RENDERERS)})")
