"""Ground truths from Cycles for the shadow and compose benchmarks: the loaded object over the
library's shadow-catcher plane (:func:`orgdata.blender.shadow_catcher.add_shadow_catcher`) under
a sun in a black world, a plain lit render for figures, and a mirror ground for reflections.

Works inside a :class:`~orgdata.blender.session.BlenderSession` after ``load_object``. With a
transparent film, Cycles writes the catcher's shadow density into the alpha channel (object pixels
are opaque), so

    shadow mask = alpha > threshold, minus the object's own pixels.
"""
from __future__ import annotations

import contextlib
import dataclasses

import numpy as np

from orgdata.blender.shadow_catcher import CATCHER_NAME, add_shadow_catcher
from orgdata.geometry.sampler import LightSample

__all__ = ["MIRROR_NAME", "render_shadow_catcher", "render_lit", "render_mirror_truth",
           "reflection_mask_from_rgb", "shadow_mask_from_alpha", "sun"]

#: Blender's default sun angle (0.526°), used for the near-hard truth.
DEFAULT_SUN_ANGLE_RAD = 0.009180432185530663


def sun(direction_to_light, strength: float):
    L = np.asarray(direction_to_light, dtype=np.float64)
    L = L / np.linalg.norm(L)
    return LightSample("SUN", tuple((5.0 * L).tolist()), tuple((-L).tolist()), float(strength), 0.0)


@contextlib.contextmanager
def _sun_angle(angle_rad: float):
    """Set every sun's angle just before each render inside the block: the session creates (or
    reuses) its lights inside render_view, and a soft render must not leak into the next one."""
    import bpy

    def set_angle(scene, *_):
        for o in scene.objects:
            if o.type == "LIGHT" and o.data.type == "SUN":
                o.data.angle = angle_rad

    bpy.app.handlers.render_pre.append(set_angle)
    try:
        yield
    finally:
        if set_angle in bpy.app.handlers.render_pre:
            bpy.app.handlers.render_pre.remove(set_angle)


def render_shadow_catcher(session, camera, direction_to_light, settings, samples: int = 16,
                          sun_strength: float = 3.0, sun_angle_deg: float | None = None) -> np.ndarray:
    """RGBA (H, W, 4) uint8 of the loaded object and its caught shadow under a sun toward
    ``direction_to_light`` (unit, ground frame), black world. ``sun_angle_deg``: the sun's
    angular diameter (soft shadow); None keeps Blender's default 0.526° (near-hard).
    ``settings``: an ``orgdata.spec.RenderSettings``."""
    import bpy

    ob = add_shadow_catcher()
    ob.hide_render = False
    st = dataclasses.replace(settings, engine="CYCLES", samples=int(samples), denoise=False)

    angle = DEFAULT_SUN_ANGLE_RAD if sun_angle_deg is None else float(np.radians(sun_angle_deg))
    with _sun_angle(angle):
        return session.render_view(camera, [sun(direction_to_light, sun_strength)], 0.0, st).rgba


def render_lit(session, camera, direction_to_light, settings, samples: int = 8,
               sun_strength: float = 1.5, world_strength: float = 0.35) -> np.ndarray:
    """A plain lit RGBA of the object (catcher hidden) for figures."""
    import bpy

    ob = bpy.data.objects.get(CATCHER_NAME)
    if ob is not None:
        ob.hide_render = True
    st = dataclasses.replace(settings, engine="CYCLES", samples=int(samples), denoise=False)
    try:
        with _sun_angle(DEFAULT_SUN_ANGLE_RAD):
            return session.render_view(camera, [sun(direction_to_light, sun_strength)],
                                       world_strength, st).rgba
    finally:
        if ob is not None:
            ob.hide_render = False


def shadow_mask_from_alpha(rgba: np.ndarray, object_mask: np.ndarray,
                           threshold: float = 0.5) -> np.ndarray:
    """Catcher shadow: alpha > ``threshold`` outside ``object_mask``."""
    a = np.asarray(rgba)[..., 3].astype(np.float64) / 255.0
    return (a > threshold) & ~np.asarray(object_mask, dtype=bool)


MIRROR_NAME = "orgdata_mirror_ground"


def render_mirror_truth(session, camera, settings, samples: int = 8,
                        half_size: float = 200.0) -> np.ndarray:
    """RGBA (H, W, 4) uint8 of the loaded object made a white emitter over a perfect mirror
    ground (metallic, roughness 0) in a black world: ground pixels are bright exactly where the
    mirrored camera ray meets the object. The object's materials are restored afterwards."""
    import bpy

    catcher = bpy.data.objects.get(CATCHER_NAME)
    if catcher is not None:
        catcher.hide_render = True
    ground = bpy.data.objects.get(MIRROR_NAME)
    if ground is None:
        s = float(half_size)
        me = bpy.data.meshes.new(MIRROR_NAME)
        me.from_pydata([(-s, -s, 0.0), (s, -s, 0.0), (s, s, 0.0), (-s, s, 0.0)], [], [(0, 1, 2, 3)])
        ground = bpy.data.objects.new(MIRROR_NAME, me)
        bpy.context.scene.collection.objects.link(ground)
        mat = bpy.data.materials.new(MIRROR_NAME)
        mat.use_nodes = True
        bsdf = next(n for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeBsdfPrincipled")
        bsdf.inputs["Base Color"].default_value = (1.0, 1.0, 1.0, 1.0)
        bsdf.inputs["Metallic"].default_value = 1.0
        bsdf.inputs["Roughness"].default_value = 0.0
        me.materials.append(mat)
    ground.hide_render = False
    emit = bpy.data.materials.get("orgdata_white_emitter")
    if emit is None:
        emit = bpy.data.materials.new("orgdata_white_emitter")
        emit.use_nodes = True
        nt = emit.node_tree
        for n in list(nt.nodes):
            nt.nodes.remove(n)
        out = nt.nodes.new("ShaderNodeOutputMaterial")
        em = nt.nodes.new("ShaderNodeEmission")
        em.inputs["Color"].default_value = (1.0, 1.0, 1.0, 1.0)
        em.inputs["Strength"].default_value = 1.0
        nt.links.new(em.outputs[0], out.inputs["Surface"])
    saved = []
    for ob in bpy.context.scene.objects:
        if ob.type != "MESH" or ob.name in (CATCHER_NAME, MIRROR_NAME):
            continue
        slots = [(s.link, s.material) for s in ob.material_slots]
        saved.append((ob, slots))
        if not ob.material_slots:
            ob.data.materials.append(emit)
        for s in ob.material_slots:
            s.material = emit
    st = dataclasses.replace(settings, engine="CYCLES", samples=int(samples), denoise=False)
    try:
        return session.render_view(camera, [], 0.0, st).rgba
    finally:
        for ob, slots in saved:
            if not slots:
                ob.data.materials.pop()
            for s, (_, m) in zip(ob.material_slots, slots):
                s.material = m
        ground.hide_render = True
        if catcher is not None:
            catcher.hide_render = False


def reflection_mask_from_rgb(rgba: np.ndarray, object_mask: np.ndarray,
                             threshold: float = 0.5) -> np.ndarray:
    """Mirror truth: ground pixels (opaque: the sky above the horizon is transparent) brighter
    than ``threshold``, outside ``object_mask``."""
    rgba = np.asarray(rgba)
    luma = rgba[..., :3].astype(np.float64).mean(axis=-1) / 255.0
    return (luma > threshold) & (rgba[..., 3] > 127) & ~np.asarray(object_mask, dtype=bool)
