"""Render setup: a spec's RenderSettings, the camera, the lights and the world on a Blender
scene, one view rendered and read back (RGBA, Z pass, contact shadow, exposure rule).

Functions of a scene (bpy imported inside them); :class:`~orgdata.blender.session.BlenderSession`
calls them for the loaded object.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import numpy as np
import OpenEXR
from PIL import Image

from ._bpy import capture_fds
from . import world as _world
from ..dataset.quality import LIT_ALBEDO_MIN, light_level
from ..geometry.coverage import centre_hits, exact_rim_alpha
from ..geometry.exposure import luminance, exposure_gain as _gain
from ..geometry.ground_shadow import EnvironmentLight, contact_shadow, upsample_bilinear
from .shadow_catcher import add_shadow_catcher

if TYPE_CHECKING:  # pragma: no cover
    from ..geometry.camera import Camera
    from ..geometry.tracer import Tracer
    from ..spec import ExposureSpec, RenderSettings

__all__ = ["RenderEnv", "RenderOutput", "blender_camera_matrix", "render_view", "setup_render",
           "setup_camera", "setup_lights", "set_border", "exposure_gain", "render_contact_shadow", "traced_contact_shadow",
           "light_level_of", "save_passes", "apply_exact_rim_alpha", "PIXEL_FILTER", "FILTER_WIDTH_PX"]

_FLIP_YZ = np.diag([1.0, -1.0, -1.0])
#: Blender 5.0's default per-type bounce limits (capped by ``max_bounces`` per render).
_TYPE_BOUNCES = {"diffuse_bounces": 4, "glossy_bounces": 4, "transmission_bounces": 12, "volume_bounces": 0}
#: Cycles' pixel filter, set on every render (Blender's defaults): the filter
#: :func:`apply_exact_rim_alpha` integrates.
PIXEL_FILTER = "BLACKMAN_HARRIS"
FILTER_WIDTH_PX = 1.5


@dataclass(frozen=True)
class RenderEnv:
    """What a render needs from its session: ``tmp`` its scratch folder (the view's PNG/EXR),
    ``log_path`` where Blender's output goes (None: untouched), ``gpu_backend`` the probed
    Cycles backend (None: the CPU), ``persistent_data`` keep Cycles' synced scene between views."""

    tmp: Path
    log_path: str | None = None
    gpu_backend: str | None = None
    persistent_data: bool = True


@dataclass
class RenderOutput:
    """``rgba`` (H, W, 4) uint8, straight alpha, row 0 = top; ``depth`` (H, W) float32 camera
    z-depth from Blender's Z pass (NaN on background) or None; ``shadow_alpha`` see
    :func:`render_contact_shadow`; ``exposure_scale`` the light factor the exposure rule applied
    (1 when off); ``light_level`` see :func:`light_level_of`."""

    rgba: np.ndarray
    depth: np.ndarray | None = None
    #: (H, W) float32 contact shadow, ``(1 - alpha) · density`` (``contact_shadows`` only).
    shadow_alpha: np.ndarray | None = None
    exposure_scale: float = 1.0
    #: :func:`light_level_of` (NaN: Workbench, which has no light passes).
    light_level: float = float("nan")


def blender_camera_matrix(camera) -> np.ndarray:
    """Blender camera ``matrix_world`` (4x4, camera→world, camera looks along -Z, +Y up) for an
    OpenCV camera: ``R_opencv = diag(1,-1,-1) · R_blender(world→camera)`` (geometry.md §2)."""
    Rb = _FLIP_YZ @ np.asarray(camera.R, dtype=np.float64)
    M = np.eye(4)
    M[:3, :3] = Rb.T
    M[:3, 3] = camera.position
    return M


def _check_intrinsics(camera) -> None:
    K = camera.K
    W, H = camera.width, camera.height
    if abs(K[0, 0] - K[1, 1]) > 1e-9 * K[1, 1] or abs(K[0, 1]) > 1e-12:
        raise ValueError(f"Blender camera needs square pixels and no skew, got K={K.tolist()}")
    c = np.array([(W - 1) / 2.0, (H - 1) / 2.0])
    if np.abs(K[:2, 2] - c).max() > 1e-6:
        raise ValueError(f"principal point {K[:2, 2].tolist()} is not the image centre {c.tolist()}: "
                         "Blender renders uncropped views only (crop afterwards, geometry.md §7)")


def _read_alpha(path: Path) -> np.ndarray:
    """The A channel of a single-part RGBA EXR, ``(h, w)`` float32."""
    with OpenEXR.File(str(path), separate_channels=True) as f:
        ch = f.channels()
        return np.array(ch["A"].pixels, dtype=np.float32)


def enable_gpu(scene, backend: str) -> None:
    """Render ``scene`` on every non-CPU device of Cycles backend ``backend``."""
    import bpy  # lazy: bpy, worker only
    prefs = bpy.context.preferences.addons["cycles"].preferences
    if prefs.compute_device_type != backend:
        prefs.compute_device_type = backend
        prefs.refresh_devices()
    for d in prefs.get_devices_for_type(backend):
        d.use = d.type != "CPU"
    scene.cycles.device = "GPU"


# ---------------------------------------------------------------------------------------------
def setup_render(scene, camera: Camera, settings: RenderSettings, want_depth: bool, env: RenderEnv) -> None:
    r = scene.render
    r.engine = settings.engine
    r.resolution_x, r.resolution_y = camera.width, camera.height
    r.resolution_percentage = 100
    r.pixel_aspect_x = r.pixel_aspect_y = 1.0
    r.film_transparent = True
    # Views 2..N of one object reuse the synced scene (field notes: 15–20% faster).
    r.use_persistent_data = env.persistent_data
    vs = scene.view_settings
    vs.view_transform = settings.view_transform
    vs.look = "None"
    vs.exposure = 0.0
    vs.gamma = 1.0
    scene.display_settings.display_device = "sRGB"
    layer = scene.view_layers[0]
    layer.use_pass_z = bool(want_depth)
    want = settings.engine == "CYCLES"
    for name in _LIGHT_PASSES:  # the albedo-free light estimate (light_level_of)
        if getattr(layer, f"use_pass_{name}") != want:  # an unchanged write still resyncs the film
            setattr(layer, f"use_pass_{name}", want)
    if settings.engine == "CYCLES":
        c = scene.cycles
        c.samples = int(settings.samples)
        c.use_adaptive_sampling = False
        c.use_denoising = bool(settings.denoise)
        c.seed = 0
        c.use_animated_seed = False
        c.max_bounces = int(settings.max_bounces)
        # Per-type limits: Blender's defaults capped by max_bounces. From the constants, not
        # the scene's current values: those would ratchet down across views with different
        # settings (a 2-bounce view left every later view at 2).
        for k, default in _TYPE_BOUNCES.items():
            setattr(c, k, min(default, int(settings.max_bounces)))
        c.transparent_max_bounces = max(8, int(settings.max_bounces))
        _setup_sampling(c, settings, env)
        if env.gpu_backend and settings.device != "cpu":
            enable_gpu(scene, env.gpu_backend)
        else:
            c.device = "CPU"
    else:
        sh = scene.display.shading
        sh.light = "STUDIO"
        sh.color_type = "TEXTURE"


def _setup_sampling(c, settings: RenderSettings, env: RenderEnv) -> None:
    """Adaptive sampling, OIDN, light tree and caustics from ``settings`` (field notes and
    docs/benchmarks.md, "quality": where the time goes and what each setting buys)."""
    thr = float(settings.adaptive_threshold)
    c.use_adaptive_sampling = thr > 0
    if thr > 0:
        c.adaptive_threshold = thr
        c.adaptive_min_samples = int(settings.adaptive_min_samples)  # 0: Cycles' automatic minimum
    c.denoiser = "OPENIMAGEDENOISE"
    c.denoising_input_passes = "RGB_ALBEDO_NORMAL"
    c.denoising_prefilter = settings.denoise_prefilter
    c.denoising_quality = settings.denoise_quality
    # OIDN on the GPU only when Cycles renders there (on a CPU-only machine the flag changes
    # nothing: bench_quality measures it).
    c.denoising_use_gpu = bool(env.gpu_backend) and settings.device != "cpu"
    c.pixel_filter_type = PIXEL_FILTER
    c.filter_width = FILTER_WIDTH_PX
    c.use_light_tree = bool(settings.light_tree)
    c.caustics_reflective = c.caustics_refractive = bool(settings.caustics)
    c.sample_clamp_indirect = float(settings.sample_clamp_indirect)
    c.sample_clamp_direct = float(settings.sample_clamp_direct)
    c.blur_glossy = float(settings.blur_glossy)
    # Path guiding runs on the CPU only (Cycles ignores it on OptiX/CUDA/HIP/Metal/oneAPI).
    c.use_guiding = bool(settings.path_guiding)
    if settings.path_guiding:
        c.use_surface_guiding = c.use_volume_guiding = True
        c.guiding_training_samples = int(settings.guiding_training_samples)


def setup_camera(scene, camera: Camera) -> None:
    import bpy  # lazy: bpy, worker only
    from mathutils import Matrix  # lazy: bpy, worker only
    _check_intrinsics(camera)
    ob = scene.camera
    if ob is None:
        data = bpy.data.cameras.new("orgdata_camera")
        ob = bpy.data.objects.new("orgdata_camera", data)
        scene.collection.objects.link(ob)
        scene.camera = ob
    d = ob.data
    d.type = "PERSP"
    d.sensor_fit = "VERTICAL"
    d.angle_y = 2.0 * float(np.arctan(camera.height / (2.0 * camera.K[1, 1])))
    d.shift_x = d.shift_y = 0.0
    d.clip_start = 1e-4
    d.clip_end = 1e5
    ob.matrix_world = Matrix(blender_camera_matrix(camera).tolist())


def setup_lights(scene, lights, world_strength: float) -> None:
    import bpy  # lazy: bpy, worker only
    from mathutils import Vector  # lazy: bpy, worker only
    # Update light objects in place (deleting and re-adding objects makes persistent data
    # resync the scene); drop any left over from a view with more lights.
    existing = sorted((o for o in scene.objects if o.type == "LIGHT"), key=lambda o: o.name)
    for ob in existing[len(lights):]:
        data = ob.data
        bpy.data.objects.remove(ob, do_unlink=True)
        if data.users == 0:
            bpy.data.lights.remove(data)
    for i, ls in enumerate(lights):
        if i < len(existing):
            ob = existing[i]
            data = ob.data
            if data.type != ls.type:
                data.type = ls.type
                data = ob.data
        else:
            data = bpy.data.lights.new(f"orgdata_light_{i:02d}", ls.type)
            ob = bpy.data.objects.new(f"orgdata_light_{i:02d}", data)
            scene.collection.objects.link(ob)
        data.energy = float(ls.energy)
        if ls.type == "AREA":
            data.size = float(ls.size)
        elif ls.type in ("POINT", "SPOT"):
            data.shadow_soft_size = float(ls.size)
        ob.location = tuple(map(float, ls.position))
        # Blender lights shine along their local -Z.
        ob.rotation_mode = "QUATERNION"
        ob.rotation_quaternion = Vector(tuple(map(float, ls.direction))).to_track_quat("-Z", "Y")
    world = scene.world
    if world is None:
        world = bpy.data.worlds.new("orgdata_world")
        scene.world = world
    nt = world.node_tree
    bg = next((n for n in nt.nodes if n.bl_idname == "ShaderNodeBackground"), None)
    if bg is None:
        bg = nt.nodes.new("ShaderNodeBackground")
        out = next(n for n in nt.nodes if n.bl_idname == "ShaderNodeOutputWorld")
        nt.links.new(bg.outputs[0], out.inputs[0])
    bg.inputs["Color"].default_value = (1.0, 1.0, 1.0, 1.0)
    bg.inputs["Strength"].default_value = float(world_strength)


def set_border(scene, box: tuple[int, int, int, int] | None) -> None:
    """Render only the pixel rectangle ``box`` = ``(x0, y0, x1, y1)`` (row 0 = top, x1/y1
    exclusive) of the full-size frame, the rest transparent (a Cycles border render, not
    cropped); ``None``: the whole frame. Blender's border is in fractions, y from the bottom."""
    r = scene.render
    if box is None:
        if r.use_border:
            r.use_border = False
        return
    W, H = r.resolution_x, r.resolution_y
    x0, y0, x1, y1 = box
    r.use_border, r.use_crop_to_border = True, False
    r.border_min_x, r.border_max_x = x0 / W, x1 / W
    r.border_min_y, r.border_max_y = 1.0 - y1 / H, 1.0 - y0 / H


def render_view(scene, camera: Camera, lights, world_strength: float, settings: RenderSettings,
                env: RenderEnv, want_depth: bool = False, hdri=None,
                exposure: ExposureSpec | None = None, box: tuple[int, int, int, int] | None = None,
                tracer: Callable[[], Tracer] | None = None) -> RenderOutput:
    """Render ``scene`` (an object loaded) from ``camera``; see
    :meth:`~orgdata.blender.session.BlenderSession.render_view`. ``box``: the pixel rectangle
    to render (:func:`set_border`; None: the whole frame). ``tracer``: returns the tracer of
    the rendered triangles, for ``settings.exact_rim_alpha`` (:func:`apply_exact_rim_alpha`)
    and ``shadow_method = "traced"``; called after the render, so a tracer built on another
    thread meanwhile is waited for only then."""
    import bpy  # lazy: bpy, worker only

    # Setting the Cycles device and denoiser makes Cycles list its devices, which prints a
    # CUEW/HIPEW warning per process on a machine without those drivers: into the log too.
    with capture_fds(env.log_path):
        setup_render(scene, camera, settings, want_depth, env)
        set_border(scene, box)
        setup_camera(scene, camera)
        setup_lights(scene, lights, world_strength)
        if hdri is not None:
            _world.apply_hdri(scene.world, hdri[0], hdri[1])
        else:
            _world.clear_hdri(scene.world)
    img_settings = scene.render.image_settings
    png = env.tmp / "view.png"
    exr = env.tmp / "view.exr"
    gain = 1.0
    cycles = settings.engine == "CYCLES"
    passes = None
    with capture_fds(env.log_path):
        bpy.ops.render.render(write_still=False)
        result = bpy.data.images["Render Result"]
        expose = exposure is not None and exposure.mode == "median"
        if cycles or want_depth or expose:  # one scene-linear EXR: the light passes, the exposure, the depth
            passes = save_passes(scene, result, exr, full_float=want_depth)
        if expose:
            gain = exposure_gain(passes["Combined"], exposure)
            scene.view_settings.exposure = float(np.log2(gain))
        img_settings.media_type = "IMAGE"
        img_settings.file_format = "PNG"
        img_settings.color_mode = "RGBA"
        img_settings.color_depth = "8"
        img_settings.compression = 0
        result.save_render(str(png), scene=scene)
    with Image.open(png) as im:
        rgba = np.array(im.convert("RGBA"), dtype=np.uint8)
    if cycles and settings.exact_rim_alpha and tracer is not None:
        rgba = apply_exact_rim_alpha(rgba, tracer(), camera, settings.samples, box)
    depth = _depth_of(passes, exr) if want_depth else None
    if depth is not None and box is not None:  # outside the border nothing was rendered: background
        inside = np.zeros(depth.shape, bool)
        inside[box[1]:box[3], box[0]:box[2]] = True
        depth[~inside] = np.nan
    level = light_level_of(passes, gain) if cycles and passes is not None else float("nan")
    shadow = None
    if cycles and settings.contact_shadows:
        if settings.shadow_method == "traced":
            if tracer is None:
                raise ValueError("render_view: shadow_method = \"traced\" needs the loaded object's tracer")
            shadow = traced_contact_shadow(tracer(), camera, lights, world_strength, scene.world, hdri, settings, rgba)
        else:
            shadow = render_contact_shadow(scene, settings, rgba, env)
    return RenderOutput(rgba=rgba, depth=depth, shadow_alpha=shadow, exposure_scale=gain, light_level=level)


def apply_exact_rim_alpha(rgba: np.ndarray, tracer: Tracer, camera: Camera, samples: int,
                          box: tuple[int, int, int, int] | None = None) -> np.ndarray:
    """``rgba`` (H, W, 4) uint8, straight alpha, rendered with ``samples`` per pixel, with the
    alpha of its rim replaced by the exact coverage through Cycles' pixel filter
    (:func:`orgdata.geometry.coverage.exact_rim_alpha`, traced on ``tracer``'s triangles;
    ``box``: the rendered rectangle, or None for the whole frame). The straight colour stays:
    the premultiplied colour of a rim pixel becomes its colour times the exact coverage."""
    hit = centre_hits(tracer.any_hits, camera, box)
    res = exact_rim_alpha(rgba[..., 3] / 255.0, hit, tracer.any_hits, camera, samples, width_px=FILTER_WIDTH_PX)
    out = rgba.copy()
    out[..., 3] = np.round(res.alpha * 255.0).astype(np.uint8)
    return out


#: Cycles' albedo-free light passes (``Diffuse Direct`` = light a white diffuse surface would
#: return) and the albedo passes that say where each applies.
_LIGHT_PASSES = ("diffuse_direct", "diffuse_indirect", "diffuse_color", "glossy_direct", "glossy_indirect",
                 "glossy_color")


def save_passes(scene, result, path: Path, full_float: bool = False) -> dict[str, np.ndarray]:
    """Save the render ``result``'s passes as one multilayer EXR ``path`` (half floats unless
    ``full_float``: the Z pass needs 32 bits) and read them back (:func:`_read_passes`)."""
    ims = scene.render.image_settings
    ims.media_type = "MULTI_LAYER_IMAGE"
    ims.file_format = "OPEN_EXR_MULTILAYER"
    ims.color_depth = "32" if full_float else "16"
    ims.exr_codec = "NONE"
    result.save_render(str(path), scene=scene)
    return _read_passes(path)


def _read_passes(path: Path) -> dict[str, np.ndarray]:
    """``{pass name: (H, W[, C]) float32}`` of a multilayer EXR Blender wrote (``Combined``
    RGBA, ``Diffuse Direct`` RGB, ``Depth`` …; the view layer's prefix dropped)."""
    out = {}
    with OpenEXR.File(str(path)) as f:
        for part in f.parts:
            for name, ch in part.channels.items():
                key = name.split(".", 1)[1] if "." in name else name
                if key.endswith(".Z"):
                    key = key[:-2]
                out[key] = np.array(ch.pixels, dtype=np.float32)
    return out


def _depth_of(passes, path: Path) -> np.ndarray:
    z = passes.get("Depth") if passes else None
    if z is None:
        raise RuntimeError(f"{path}: Blender wrote no Z pass")
    z = np.array(z, dtype=np.float32)
    z[~np.isfinite(z) | (z >= 1e9)] = np.nan
    return z


def light_level_of(passes: dict[str, np.ndarray], scale: float) -> float:
    """The view's ``light_level`` (orgdata.dataset.quality) from Cycles' passes: on the object's
    pixels (alpha > 0.5) with a diffuse part, its diffuse light; on those with only a glossy
    part (metals, glass), its glossy light."""
    need = ("Combined", "Diffuse Direct", "Diffuse Indirect", "Diffuse Color", "Glossy Direct",
            "Glossy Indirect", "Glossy Color")
    if any(k not in passes for k in need):
        return float("nan")
    obj = passes["Combined"][..., 3] > 0.5
    diff = (luminance(passes["Diffuse Color"]) > LIT_ALBEDO_MIN) & obj
    gloss = (luminance(passes["Glossy Color"]) > LIT_ALBEDO_MIN) & obj & ~diff
    light = np.where(diff[..., None], passes["Diffuse Direct"][..., :3] + passes["Diffuse Indirect"][..., :3],
                     passes["Glossy Direct"][..., :3] + passes["Glossy Indirect"][..., :3])
    return light_level(light, diff | gloss, scale)


def render_contact_shadow(scene, settings: RenderSettings, rgba: np.ndarray, env: RenderEnv) -> np.ndarray:
    """The object's shadow on the ground, ``(H, W)`` float32 in [0, 1]: the fraction of each
    pixel covered by shadow where the object does not cover it, ``(1 - alpha) · s``.

    A second Cycles render at ``shadow_scale`` × the resolution and ``shadow_samples``: the
    ``z = 0`` shadow catcher visible, the object hidden from camera rays (it still casts
    shadows and occludes the world light), direct light only. With a transparent film the
    catcher's alpha is then exactly the shadow density ``s = 1 - mean(shadow ratio)``
    (Cycles' matte-with-shadow with an empty matte), so the object's own pixels of the main
    render are never touched. Bilinearly upsampled (pixel centres aligned) to full size."""
    import bpy  # lazy: bpy, worker only

    catcher = add_shadow_catcher()
    meshes = [o for o in scene.objects if o.type == "MESH" and o is not catcher
              and not o.name.startswith("orgdata_")]
    r, c = scene.render, scene.cycles
    saved = (r.resolution_percentage, c.samples, c.use_denoising, c.use_adaptive_sampling,
             c.max_bounces, scene.view_layers[0].use_pass_z, c.denoising_prefilter, r.use_border)
    exr = env.tmp / "shadow.exr"
    img = r.image_settings
    try:
        catcher.hide_render = False
        r.use_border = False  # the shadow reaches beyond the object's rectangle
        for o in meshes:
            o.visible_camera = False
        r.resolution_percentage = max(1, int(round(100 * float(settings.shadow_scale))))
        c.samples = int(settings.shadow_samples)
        # OIDN on the shadow catcher pass (Cycles then derives the alpha from the denoised
        # pass): the few-sample ratio is speckled otherwise. One OIDN pass, FAST prefilter.
        c.use_denoising = bool(settings.shadow_denoise)
        c.denoising_prefilter = "FAST"
        c.use_adaptive_sampling = False
        c.max_bounces = 0  # direct light: the shadow ratio needs no bounce off the ground
        scene.view_layers[0].use_pass_z = False
        with capture_fds(env.log_path):
            bpy.ops.render.render(write_still=False)
            img.media_type = "IMAGE"
            img.file_format = "OPEN_EXR"
            img.color_mode = "RGBA"
            img.color_depth = "32"
            img.exr_codec = "NONE"
            bpy.data.images["Render Result"].save_render(str(exr), scene=scene)
    finally:
        catcher.hide_render = True
        for o in meshes:
            o.visible_camera = True
        (r.resolution_percentage, c.samples, c.use_denoising, c.use_adaptive_sampling,
         c.max_bounces, scene.view_layers[0].use_pass_z, c.denoising_prefilter, r.use_border) = saved
    s = _read_alpha(exr)
    H, W = rgba.shape[:2]
    s = np.clip(upsample_bilinear(s, H, W), 0.0, 1.0)
    a = rgba[..., 3].astype(np.float32) / 255.0
    return (s * (1.0 - a)).astype(np.float32)


def traced_contact_shadow(tracer, camera: Camera, lights, world_strength: float, world, hdri,
                          settings: RenderSettings, rgba: np.ndarray) -> np.ndarray:
    """The contact shadow without a second render (``shadow_method = "traced"``): the same
    ``(1 - alpha) · s`` as :func:`render_contact_shadow`, with the density ``s`` traced through
    the object's triangles towards the view's lights and its world (the environment map the
    world shows, its strength and rotation; :func:`orgdata.geometry.ground_shadow.contact_shadow`)
    at ``shadow_scale`` with ``shadow_rays`` environment directions."""
    radiance = _world.environment_radiance(world) if hdri is not None else None
    envl = EnvironmentLight(radiance, float(world_strength), float(hdri[1]) if hdri is not None else 0.0)
    a = rgba[..., 3].astype(np.float32) / 255.0
    rays = int(settings.shadow_rays)
    s = contact_shadow(tracer, camera, lights, envl, scale=float(settings.shadow_scale), rays=rays,
                       light_rays=max(4, rays // 4), alpha=a)
    return (s * (1.0 - a)).astype(np.float32)


def exposure_gain(combined: np.ndarray, exposure: ExposureSpec) -> float:
    """The exposure rule's light factor, from the linear render's ``Combined`` pass (H, W, 4)."""
    px = np.asarray(combined, dtype=np.float32)
    return _gain(px[..., :3], px[..., 3] > 0.5, exposure.median_luminance, exposure.max_stops,
                 exposure.max_clipped_fraction)
