"""Environment-map (HDRI) worlds: which maps a spec draws from, and the Blender world nodes.

A spec with ``[lights] world = "hdri"`` lights every view with one environment map, drawn per
view by :func:`orgdata.geometry.sampler.sample_world` from :func:`hdri_names`: the 8 CC0 maps
that ship with Blender (Poly Haven, 1K; ``bpy/5.0/datafiles/studiolights/world``, their licence
in ``license.txt`` there) when ``hdri_builtin``, plus every ``*.exr``/``*.hdr`` in ``hdri_dir``.
Names are ``builtin/<file>`` and ``hdri_dir/<file>``, sorted, so every worker draws from the
same list. The film stays transparent: the map lights the object (and shows in its reflections)
but is not behind it.

:func:`hdri_names` and :func:`resolve_hdri` need no bpy; the node functions run inside a
:class:`~orgdata.blender.session.BlenderSession`.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..errors import SetupError
from ..geometry.ground_shadow import EnvironmentLight

__all__ = ["BUILTIN_HDRIS", "HDRI_SUFFIXES", "hdri_names", "resolve_hdri", "builtin_hdri_dir",
           "apply_hdri", "clear_hdri", "check_hdris", "environment_radiance"]

#: The maps in Blender 5.0's ``datafiles/studiolights/world`` (CC0, Poly Haven).
BUILTIN_HDRIS = ("city.exr", "courtyard.exr", "forest.exr", "interior.exr", "night.exr",
                 "studio.exr", "sunrise.exr", "sunset.exr")
HDRI_SUFFIXES = (".exr", ".hdr")
#: Resolution of Cycles' world importance map for environment maps (see :func:`apply_hdri`;
#: 0 = Cycles' AUTOMATIC).
IMPORTANCE_MAP_PX = 512
_ENV = "orgdata_hdri"
_MAP = "orgdata_hdri_mapping"
_COORD = "orgdata_hdri_coords"


def hdri_names(light_spec) -> list[str]:
    """The sorted map names a spec's views draw from. A missing or empty ``hdri_dir``, or no
    map at all, is a :class:`SetupError` (the run cannot light any view)."""
    names = [f"builtin/{n}" for n in BUILTIN_HDRIS] if light_spec.hdri_builtin else []
    if light_spec.hdri_dir:
        d = Path(light_spec.hdri_dir)
        if not d.is_dir():
            raise SetupError(f"[lights] hdri_dir = {str(d)!r}: no such folder")
        user = sorted(p.name for p in d.iterdir() if p.is_file() and p.suffix.lower() in HDRI_SUFFIXES)
        if not user:
            raise SetupError(f"[lights] hdri_dir = {str(d)!r} holds no environment maps "
                             f"({', '.join('*' + s for s in HDRI_SUFFIXES)})")
        names += [f"hdri_dir/{n}" for n in user]
    if not names:
        raise SetupError("[lights] world = \"hdri\" with hdri_builtin = false and no hdri_dir: "
                         "no environment map to draw from")
    return names


def builtin_hdri_dir() -> Path:
    """Blender's own ``studiolights/world`` folder (needs bpy)."""
    import bpy  # lazy: bpy, worker only

    return Path(bpy.utils.system_resource("DATAFILES", path="studiolights/world"))


def resolve_hdri(name: str, hdri_dir: str) -> Path:
    """The file of a map name from :func:`hdri_names`."""
    kind, _, file = name.partition("/")
    if kind == "builtin":
        return builtin_hdri_dir() / file
    if kind == "hdri_dir":
        return Path(hdri_dir) / file
    raise ValueError(f"unknown environment map name {name!r} (expected builtin/… or hdri_dir/…)")


def _load_image(path: Path):
    import bpy  # lazy: bpy, worker only

    try:
        img = bpy.data.images.load(str(path), check_existing=True)
    except RuntimeError as e:
        raise SetupError(f"environment map {path}: Blender cannot read it "
                         f"({' '.join(str(e).split())[:200]})") from None
    if img.size[0] == 0 or img.size[1] == 0:
        raise SetupError(f"environment map {path}: Blender reads no pixels from it")
    return img


def check_hdris(light_spec) -> int:
    """Load every map of the spec once (a probe before any object): an unreadable file is a
    :class:`SetupError` naming it. Returns the number of maps."""
    import bpy  # lazy: bpy, worker only

    names = hdri_names(light_spec)
    for n in names:
        p = resolve_hdri(n, light_spec.hdri_dir)
        if not p.is_file():
            raise SetupError(f"environment map {p}: no such file")
        img = _load_image(p)
        bpy.data.images.remove(img)
    return len(names)


def _background(world):
    nt = world.node_tree
    return nt, next(n for n in nt.nodes if n.bl_idname == "ShaderNodeBackground")


def apply_hdri(world, path: Path, rotation_deg: float) -> None:
    """Feed the world's Background node from ``path`` through a Mapping node rotating the
    lookup direction by ``rotation_deg`` about Z (the strength is the Background's, set by the
    session). Nodes are created once per scene and updated in place."""
    nt, bg = _background(world)
    env = nt.nodes.get(_ENV)
    if env is None:
        env = nt.nodes.new("ShaderNodeTexEnvironment")
        env.name = _ENV
        mapping = nt.nodes.new("ShaderNodeMapping")
        mapping.name = _MAP
        coords = nt.nodes.new("ShaderNodeTexCoord")
        coords.name = _COORD
        nt.links.new(coords.outputs["Generated"], mapping.inputs["Vector"])
        nt.links.new(mapping.outputs["Vector"], env.inputs["Vector"])
    path = Path(path)
    if env.image is None or Path(env.image.filepath).resolve() != path.resolve():
        env.image = _load_image(path)
    nt.nodes[_MAP].inputs["Rotation"].default_value = (0.0, 0.0, math.radians(float(rotation_deg)))
    # The world's light-importance map is rebuilt whenever the world changes (every view: new
    # map or rotation). AUTOMATIC sizes it from the 1K maps at 1024 and cost ~1.5 CPU s per
    # render here; 512 costs ~0.05 s (bench_quality measures the quality).
    if IMPORTANCE_MAP_PX:
        world.cycles.sampling_method = "MANUAL"
        world.cycles.sample_map_resolution = IMPORTANCE_MAP_PX
    else:  # Cycles' own choice
        world.cycles.sampling_method = "AUTOMATIC"
    if not any(lk.to_socket == bg.inputs["Color"] for lk in nt.links):
        nt.links.new(env.outputs["Color"], bg.inputs["Color"])


def clear_hdri(world) -> None:
    """Back to the uniform colour of the Background node (unlink the map, keep the nodes)."""
    nt, bg = _background(world)
    for lk in list(nt.links):
        if lk.to_socket == bg.inputs["Color"]:
            nt.links.remove(lk)


_RADIANCE: dict[tuple[str, str], object] = {}


def environment_radiance(world):
    """The linear RGB pixels of the map the world's Environment Texture shows, ``(h, w, 3)``
    float32, row 0 = the top (the zenith of an equirectangular map), averaged down to
    :data:`orgdata.geometry.ground_shadow.ENV_MAP_WIDTH` columns; None when the world has no
    map (a uniform world). Kept per process by image and file (a run draws from a few maps)."""
    nt, bg = _background(world)
    env = nt.nodes.get(_ENV)
    if env is None or env.image is None or not any(lk.to_socket == bg.inputs["Color"] for lk in nt.links):
        return None
    img = env.image
    key = (img.name, img.filepath)
    px = _RADIANCE.get(key)
    if px is None:
        w, h = img.size
        buf = np.empty(w * h * img.channels, np.float32)
        img.pixels.foreach_get(buf)  # scene-linear floats, row 0 = the bottom
        rgb = buf.reshape(h, w, img.channels)[::-1, :, :3]
        if len(_RADIANCE) >= 16:  # a folder of many maps: keep the last few
            _RADIANCE.clear()
        px = _RADIANCE[key] = EnvironmentLight.reduced(rgb)
    return px
