"""Import: one checked file into the (reset) Blender scene, its meshes kept, its textures and
vertex colours made to render, and the whole normalised onto the ground.

Functions of the current scene (bpy imported inside them), called by
:meth:`~orgdata.blender.session.BlenderSession.load_object`; the file checks before import are
pre-flight's (no bpy).
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import io
import re as _re
from PIL import Image

from ..errors import warning
from ..meshes import AssetError, check_triangle_budget, prepare_input, format_of
from .evaluated import (RENDERABLE, EvaluatedScene, allowed_roots, check_file_readers, image_files, judge_scene,
                        render_visible)
from ..geometry.normalize import apply_transform, ground_normalisation

__all__ = ["AssetError", "LoadedObject", "import_object", "prepare_input", "check_triangle_budget", "IMPORTERS"]


@dataclass
class LoadedObject:
    """An imported, checked and normalised object.

    ``triangles`` ``(n, 3, 3)`` float64 are world coordinates from the evaluated depsgraph (what
    Cycles renders); ``object_to_world`` ``(4, 4)`` is the normalisation applied to the file's
    Blender-space coordinates (uniform scale so the largest extent is 1, centred in x/y, lowest
    point at z = 0). ``warnings``: one-line ``kind: detail`` strings (pre-flight's and the
    importer's; kinds in :data:`orgdata.errors.WARNING_KINDS`)."""

    source: str
    triangles: np.ndarray
    object_to_world: np.ndarray
    warnings: list[str] = field(default_factory=list)
    n_meshes: int = 0
    #: No image texture on any material and no vertex colours rendered.
    untextured: bool = False
    vertex_colors: bool = False  # a colour attribute drives the material (ours or the file's)
    #: Metres per file unit where the file states it (pre-flight read it), else None.
    meters_per_unit: float | None = None


def import_object(path: Path, prep, up_axis: str = "y", max_triangles: int | None = None) -> LoadedObject:
    """Import ``prep`` (pre-flight's PreparedInput of ``path``) into the empty scene through the
    registry kind's importer (:data:`IMPORTERS`), judge what Blender evaluated
    (:func:`orgdata.blender.evaluated.judge_scene`: the meshes the render shows, instances made
    real, images and file-reading nodes, budgets), make its textures and colours render and
    normalise it. Raises :class:`AssetError` for bad input."""
    _import(prep, up_axis)
    warnings = list(prep.warnings)
    if max_triangles is None and prep.limits is not None:
        max_triangles = prep.limits.max_triangles
    scene = judge_scene(prep, warnings, max_triangles)
    _fix_textures(warnings)
    vcol = _use_vertex_colors(scene.objects)
    loaded = _normalise(path, scene, warnings)
    loaded.vertex_colors = vcol
    loaded.untextured = not vcol and not _has_image_texture(scene.objects)
    loaded.meters_per_unit = prep.meters_per_unit
    return loaded


def _material_has_image(mat) -> bool:
    nt = mat.node_tree
    return nt is not None and any(n.bl_idname == "ShaderNodeTexImage" and n.image is not None
                                  for n in nt.nodes)


def _has_image_texture(keep) -> bool:
    return any(s.material is not None and _material_has_image(s.material)
               for ob in keep for s in ob.material_slots)


def _wire_vertex_color(mat, attribute: str) -> None:
    """Make ``mat``'s Principled BSDF take its base colour from colour attribute ``attribute``
    (a Principled BSDF is added when the material has none)."""
    if mat.node_tree is None:  # materials have node trees by default since Blender 5
        mat.use_nodes = True
    nt = mat.node_tree
    bsdf = next((n for n in nt.nodes if n.bl_idname == "ShaderNodeBsdfPrincipled"), None)
    if bsdf is None:
        out = next((n for n in nt.nodes if n.bl_idname == "ShaderNodeOutputMaterial"), None)
        if out is None:
            out = nt.nodes.new("ShaderNodeOutputMaterial")
        bsdf = nt.nodes.new("ShaderNodeBsdfPrincipled")
        nt.links.new(bsdf.outputs[0], out.inputs["Surface"])
    node = nt.nodes.new("ShaderNodeVertexColor")
    node.layer_name = attribute
    nt.links.new(node.outputs["Color"], bsdf.inputs["Base Color"])


def _used_vertices(n: int, tris: np.ndarray) -> np.ndarray:
    """Boolean mask of the ``n`` vertices referenced by ``tris`` (O(n), unlike np.unique)."""
    used = np.zeros(n, dtype=bool)
    used[tris.ravel()] = True
    return used


def _axes(up_axis: str) -> dict:
    """Axis arguments of the importers that take the run's up axis (OBJ, PLY, STL): Y-up files
    give world (x, y, z) = file (x, -z, y); Z-up files are taken as they are."""
    return {"y": dict(forward_axis="NEGATIVE_Z", up_axis="Y"),
            "z": dict(forward_axis="Y", up_axis="Z")}[up_axis]


def _import_obj(p: str, prep, up_axis: str):
    import bpy  # lazy: bpy, worker only

    return bpy.ops.wm.obj_import(filepath=p, **_axes(up_axis))


def _import_gltf(p: str, prep, up_axis: str):
    import bpy  # lazy: bpy, worker only

    return bpy.ops.import_scene.gltf(filepath=p)


def _import_ply(p: str, prep, up_axis: str):
    import bpy  # lazy: bpy, worker only

    return bpy.ops.wm.ply_import(filepath=p, **_axes(up_axis))


def _import_stl(p: str, prep, up_axis: str):
    import bpy  # lazy: bpy, worker only

    return bpy.ops.wm.stl_import(filepath=p, **_axes(up_axis))


def _import_fbx(p: str, prep, up_axis: str):
    """ufbx (C++): reads binary and ASCII FBX and converts the file's GlobalSettings axes to
    Blender's; io_scene_fbx (Python) reads binary only and fails on lights in Blender 5
    (docs/blender.md). Animation off: the bind pose is the object."""
    import bpy  # lazy: bpy, worker only

    return bpy.ops.wm.fbx_import(filepath=p, use_anim=False, import_subdivision=False, use_custom_props=False)


def _import_abc(p: str, prep, up_axis: str):
    """No frame range change; the cache stays in the import folder until the next load."""
    import bpy  # lazy: bpy, worker only

    return bpy.ops.wm.alembic_import(filepath=p, set_frame_range=False, validate_meshes=True,
                                     is_sequence=False, as_background_job=False)


def _import_usd_kind(p: str, prep, up_axis: str):
    return _import_usd(p)


def _import_blend_kind(p: str, prep, up_axis: str):
    return _import_blend(p, prep)


#: The Blender importer of each registry ``kind`` (:class:`orgdata.meshes.MeshFormat`):
#: ``(path, prep, up_axis) -> operator result``. tests/test_meshes.py checks that every kind the
#: registry names for the blender renderer has one here.
IMPORTERS = {"obj": _import_obj, "gltf": _import_gltf, "ply": _import_ply, "stl": _import_stl,
             "usd": _import_usd_kind, "blend": _import_blend_kind, "fbx": _import_fbx, "abc": _import_abc}


def _import(prep, up_axis: str = "y") -> None:
    """Import ``prep.import_path`` with the importer its registry kind names."""
    importer = IMPORTERS.get(prep.kind)
    if importer is None:  # a registry entry without a Blender importer: never guessed
        raise AssetError(f"no Blender importer for {Path(prep.import_path).suffix.lower() or prep.kind!r} "
                         f"files (registry kind {prep.kind!r})")
    try:
        r = importer(str(prep.import_path), prep, up_axis)
    except MemoryError:
        raise  # the worker's memory cap: said with its number (orgdata.pipeline.worker)
    except AssetError:
        raise
    except Exception as e:  # the importers raise RuntimeError with Blender's report
        reason = importer_reason(e)
        if memory_error_line(reason):  # a Python importer ran into the worker's memory cap
            raise MemoryError(reason) from None
        raise AssetError(f"import failed: {reason}") from None
    if "FINISHED" not in r:
        raise AssetError(f"import failed: importer returned {sorted(r)}")
    fmt = format_of(prep.import_path)
    if fmt is not None and fmt.importer_up_axis is not None:
        _reorient(fmt.importer_up_axis(Path(prep.import_path)), up_axis)


def _reorient(converted: str, wanted: str) -> None:
    """Importers that convert axes themselves (FBX, Alembic) took the file as ``converted``-up;
    an explicit ``--up-axis`` for the other axis is honoured by turning the imported roots
    ±90° about X (Y-up → Z-up is +90°)."""
    if converted == wanted:
        return
    import bpy  # lazy: bpy, worker only
    from mathutils import Matrix  # lazy: bpy, worker only

    R = Matrix.Rotation(np.pi / 2 if wanted == "y" else -np.pi / 2, 4, "X")
    bpy.context.view_layer.update()
    for ob in bpy.data.objects:
        if ob.parent is None:
            ob.matrix_world = R @ ob.matrix_world
    bpy.context.view_layer.update()


def no_scripts() -> None:
    """Make sure nothing in a file can run Python: Blender's "Auto Run Python Scripts" off
    (the factory default, made explicit: text blocks registered to run on load and Python
    driver expressions are then refused)."""
    import bpy  # lazy: bpy, worker only

    bpy.context.preferences.filepaths.use_scripts_auto_execute = False
    if bpy.context.preferences.filepaths.use_scripts_auto_execute:
        raise RuntimeError("cannot switch off Blender's auto-run of scripts")


def _import_usd(p: str):
    """``wm.usd_import`` of a sanitised layer: meshes only (no cameras, lights, world or
    volumes), render purpose, visible prims only, instances as real meshes (a prototype's
    collection would be hidden), meshes validated (a file's indices may be out of range), the
    stage's up axis and metersPerUnit applied by the importer."""
    import bpy  # lazy: bpy, worker only

    no_scripts()
    return bpy.ops.wm.usd_import(
        filepath=p, import_cameras=False, import_lights=False, create_world_material=False,
        import_volumes=False, set_frame_range=False, support_scene_instancing=False,
        import_visible_only=True, import_render=True, import_proxy=False, import_guide=False,
        import_usd_preview=True, import_textures_mode="IMPORT_PACK", validate_meshes=True,
        relative_path=False)


def _drop_python_drivers() -> list[str]:
    """Remove every driver whose expression needs Python (Blender's simple expressions are
    evaluated without it): with auto-run off Blender would refuse them anyway; removed, the
    property keeps the value the file stored. Returns the warnings."""
    import bpy  # lazy: bpy, worker only

    dropped = []
    for attr in dir(bpy.data):
        coll = getattr(bpy.data, attr, None)
        if not isinstance(coll, bpy.types.bpy_prop_collection):
            continue
        for idb in list(coll):
            if not isinstance(idb, bpy.types.ID):
                break
            owners = [idb] + [t for t in (getattr(idb, "node_tree", None),) if isinstance(t, bpy.types.ID)]
            for owner in owners:
                ad = getattr(owner, "animation_data", None)
                if ad is None:
                    continue
                for fc in list(ad.drivers):
                    d = fc.driver
                    if d.type == "SCRIPTED" and not d.is_simple_expression:
                        dropped.append(f"{owner.name}.{fc.data_path}: {d.expression[:60]}")
                        ad.drivers.remove(fc)
    if not dropped:
        return []
    return [warning("script-blocked", f"{len(dropped)} Python driver(s) not run: {'; '.join(dropped[:3])}")]


def _world_matrix(ob):
    """``ob``'s world matrix from its parent chain (the file's stored ``matrix_world`` is only
    as fresh as its last evaluation); bone and vertex parents: the stored one."""
    if ob.parent is None:
        return ob.matrix_basis.copy()
    if ob.parent_type != "OBJECT":
        return ob.matrix_world.copy()
    return _world_matrix(ob.parent) @ ob.matrix_parent_inverse @ ob.matrix_basis


def _import_blend(p: str, prep):
    """Append the scene the file opens with (pre-flight read its name) and move the objects
    its render shows into the current scene: collection instances made real, the file's
    frame. Nothing in the file runs (:func:`no_scripts`, :func:`_drop_python_drivers`)."""
    import bpy  # lazy: bpy, worker only

    no_scripts()
    name = prep.importer_options.get("scene")
    with bpy.data.libraries.load(p, link=False) as (src, dst):
        if name not in src.scenes:
            raise AssetError(f"scene {name!r} not found in the file")
        dst.scenes = [name]
    sc = dst.scenes[0]
    if sc is None:
        raise AssetError(f"scene {name!r} could not be appended")
    prep.warnings.extend(_drop_python_drivers())
    for t in list(bpy.data.texts):  # never run; not part of the object
        bpy.data.texts.remove(t)
    # before anything is evaluated (and reads a file)
    check_file_readers(allowed_roots(prep), Path(prep.source).resolve().parent, prep.limits)
    layers = [v for v in sc.view_layers if v.use] or list(sc.view_layers)
    target = bpy.context.scene
    target.frame_current = sc.frame_current
    shown = render_visible(sc, layers[0])
    ids = {ob.name_full for ob in shown}
    for ob in shown:
        p = ob.parent
        if p is not None and p.name_full not in ids and p.type in RENDERABLE:
            # a hidden renderable parent is deleted with the rest: keep the child where it is
            mw = _world_matrix(ob)
            ob.parent = None
            ob.matrix_world = mw
        target.collection.objects.link(ob)
    instancers = [ob for ob in shown if ob.instance_type == "COLLECTION" and ob.instance_collection is not None]
    bpy.data.scenes.remove(sc)
    bpy.context.view_layer.update()
    if instancers:
        for ob in target.objects:
            ob.select_set(ob in instancers)
        bpy.context.view_layer.objects.active = instancers[0]
        bpy.ops.object.duplicates_make_real(use_base_parent=False, use_hierarchy=True)
        for ob in instancers:
            ob.instance_type = "NONE"
    return {"FINISHED"}


_EXC_LINE = re.compile(r"^(?:[A-Za-z_][\w.]*\.)?[A-Z]\w*(?:Error|Exception|Exit|Interrupt|Warning)\b")
_FRAME = re.compile(r'File "([^"]+)", line (\d+)')


def importer_reason(e: BaseException) -> str:
    """One line for an importer's exception. Blender reports a Python importer's error as a
    RuntimeError holding the traceback (cut in the middle when long, a ``Location:`` line
    appended), so the line is the exception's own last line and the innermost frame it came
    from: ``IndexError: list index out of range (at gltf2_io_binary.py:71)``."""
    text = str(e).strip()
    lines = [x.strip() for x in text.splitlines() if x.strip() and not x.strip().startswith("Location:")]
    frames = _FRAME.findall(text)
    after = lines
    if frames:  # the exception line follows the innermost frame
        last_frame = max(i for i, x in enumerate(lines) if _FRAME.search(x))
        after = lines[last_frame + 1:] or lines
    exc = [x for x in after if _EXC_LINE.match(x)]
    line = exc[-1] if exc else (after[-1] if after else type(e).__name__)
    line = re.sub(r"^Error:\s*", "", line)
    if frames:
        f, n = frames[-1]
        line = f"{line} (at {os.path.basename(f)}:{n})"
    return " ".join(line.split())[:300]


def memory_error_line(reason: str) -> bool:
    """Whether an importer's reason is a Python MemoryError (raised inside Blender's operator)."""
    return re.match(r"^(?:[\w.]*\.)?\w*MemoryError\b", reason) is not None


#: A texture Blender could not load whose header declares at least this many pixels (16K²,
#: 1 GiB as 8-bit RGBA) is reported as too large rather than undecodable.
_LARGE_TEXTURE_PX = 1 << 28


def _declared_pixels(img) -> int | None:
    """Width × height that ``img``'s file or packed data declares in its header (no decode),
    or None when the header cannot be read."""
    try:
        src = io.BytesIO(bytes(img.packed_file.data)) if img.packed_file is not None else img.filepath_from_user()
        with Image.open(src) as im:
            return int(im.width) * int(im.height)
    except Image.DecompressionBombError as e:  # PIL refuses to open it: the message has the count
        m = _re.search(r"\((\d+) pixels\)", str(e))
        return int(m.group(1)) if m else None
    except Exception:
        return None


def _image_problem(img) -> str | None:
    """Why Blender cannot render ``img`` (``texture-missing`` / ``texture-undecodable`` /
    ``texture-too-large``), or None. Reading ``size`` makes Blender load the image: (0, 0) is a
    failed load (a missing file, a corrupt PNG, a garbage data URI, more pixels than the
    worker's memory cap allows: Blender's allocation then fails cleanly)."""
    if img is None:
        return "texture-missing"
    if img.source not in ("FILE", "SEQUENCE", "MOVIE", "TILED"):
        return None  # generated or a render result: nothing to read
    if img.source == "TILED":  # a UDIM tile set renders while any of its tiles loads
        if any(tuple(t.size) != (0, 0) for t in img.tiles):
            return None
        files = image_files(img)
        return "texture-missing" if not any(os.path.isfile(f) for f in files) else "texture-undecodable"
    if tuple(img.size) != (0, 0):
        return None
    if img.packed_file is None and not os.path.isfile(img.filepath_from_user()):
        return "texture-missing"
    px = _declared_pixels(img)
    return "texture-too-large" if px is not None and px >= _LARGE_TEXTURE_PX else "texture-undecodable"


def _fix_textures(warnings: list[str]) -> None:
    """Image nodes whose image Blender cannot load render magenta: remove them, so the material
    shows its own base colour (an OBJ's ``Kd``, a glTF ``baseColorFactor``), and say so
    (``texture-missing: NAME`` / ``texture-undecodable: NAME``, once per image)."""
    import bpy  # lazy: bpy, worker only
    texture_warnings = [w for w in warnings if "texture" in w]
    for mat in bpy.data.materials:
        nt = mat.node_tree
        if nt is None:
            continue
        for node in list(nt.nodes):
            if node.bl_idname != "ShaderNodeTexImage":
                continue
            kind = _image_problem(node.image)
            if kind is None:
                continue
            img = node.image
            name = "<none>" if img is None else (os.path.basename(img.filepath) or img.name)
            if not any(name in w for w in texture_warnings):  # pre-flight said it already
                texture_warnings.append(name)
                if kind == "texture-missing":
                    what = "not found"
                elif kind == "texture-too-large":
                    what = f"declares {_declared_pixels(img) / 1e6:.0f} Mpx, more than Blender could allocate"
                else:
                    what = "Blender could not decode it"
                warnings.append(f"{kind}: {name} ({what}; material {mat.name!r} shows its base colour)")
            for link in node.outputs["Color"].links:
                # glTF: baseColorFactor × texture in a MULTIPLY mix; without the texture the
                # factor alone is the base colour (the other input would otherwise stay grey)
                to = link.to_node
                if to.bl_idname in ("ShaderNodeMix", "ShaderNodeMixRGB") and getattr(to, "blend_type", "") == "MULTIPLY":
                    link.to_socket.default_value = (1.0, 1.0, 1.0, 1.0)
            nt.nodes.remove(node)


def _use_vertex_colors(keep) -> bool:
    """Render a mesh's colour attribute when no material uses it (PLY/OBJ importers store
    per-vertex colours as an attribute but wire no material; glTF's COLOR_0 is wired by its
    importer). Slots without a material, or whose material has no image texture, get the
    attribute as base colour. Returns whether any mesh renders vertex colours."""
    import bpy  # lazy: bpy, worker only
    used = False
    for ob in keep:
        me = ob.data
        attrs = me.color_attributes
        if not len(attrs):
            continue
        name = attrs[attrs.render_color_index].name if attrs.render_color_index >= 0 else attrs[0].name
        mats = [s.material for s in ob.material_slots]
        if any(m is not None and m.node_tree is not None and any(
                n.bl_idname in ("ShaderNodeVertexColor", "ShaderNodeAttribute") for n in m.node_tree.nodes)
                for m in mats):
            used = True  # the file's own material uses it
            continue
        vc_mat = None

        def vertex_color_material():
            nonlocal vc_mat
            if vc_mat is None:
                vc_mat = bpy.data.materials.new(f"orgdata_vertex_color_{name}")
                _wire_vertex_color(vc_mat, name)
            return vc_mat

        if not mats:
            me.materials.append(vertex_color_material())
            used = True
            continue
        for i, m in enumerate(mats):
            if m is None:
                ob.material_slots[i].material = vertex_color_material()
                used = True
            elif not _material_has_image(m):
                _wire_vertex_color(m, name)
                used = True
    return used


def _normalise(path: Path, scene: EvaluatedScene, warnings: list[str]) -> LoadedObject:
    """Put the evaluated scene on the ground with the one normalisation of the package
    (:func:`orgdata.geometry.normalize.ground_normalisation`, over the vertices the triangles
    use), applied in Blender to an empty that parents every root object."""
    import bpy  # lazy: bpy, worker only
    from mathutils import Matrix  # lazy: bpy, worker only

    verts, tris = scene.vertices, scene.triangles
    if scene.n_triangles == 0:
        raise AssetError("zero triangles (no faces)")
    used = np.concatenate([v[_used_vertices(len(v), t)] for v, t in zip(verts, tris) if len(t)])
    if not np.isfinite(used).all():
        raise AssetError("NaN/inf vertex coordinates")
    try:
        N = ground_normalisation(used)
    except ValueError:
        raise AssetError("degenerate geometry (zero size)") from None
    # Parent every root object to one empty carrying N: armatures, skinned children and
    # node hierarchies follow, and the depsgraph gives exactly what Cycles renders.
    root = bpy.data.objects.new("orgdata_normalise", None)
    bpy.context.scene.collection.objects.link(root)
    for ob in list(bpy.data.objects):
        if ob is not root and ob.parent is None:
            ob.parent = root
            ob.matrix_parent_inverse.identity()
    root.matrix_world = Matrix(N.tolist())
    bpy.context.view_layer.update()
    N_used = np.array(root.matrix_world, dtype=np.float64)
    # Parenting moves every object by N_used and changes nothing else, so the evaluated
    # vertices are the ones read above, transformed (a second depsgraph read costs seconds
    # on a 1M-triangle mesh and agrees to float32 rounding).
    triangles = apply_transform(np.concatenate([v[t] for v, t in zip(verts, tris) if len(t)]), N_used)
    return LoadedObject(source=str(path), triangles=triangles, object_to_world=N_used,
                        warnings=warnings, n_meshes=len(scene.objects))
