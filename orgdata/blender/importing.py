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

from ..errors import warning
from ..meshes import AssetError, check_triangle_budget, prepare_input

__all__ = ["AssetError", "LoadedObject", "import_object", "prepare_input", "check_triangle_budget"]

#: Object types that Cycles can render; anything of these types we do not keep is deleted.
_RENDERABLE = {"MESH", "CURVE", "CURVES", "SURFACE", "META", "FONT", "POINTCLOUD", "VOLUME",
               "GREASEPENCIL", "GPENCIL", "LIGHT", "CAMERA", "LIGHT_PROBE"}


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


def import_object(path: Path, prep, up_axis: str = "y", max_triangles: int | None = None) -> LoadedObject:
    """Import ``prep`` (pre-flight's PreparedInput of ``path``) into the empty scene, keep its
    visible meshes, check the triangle budget, make its textures and colours render and
    normalise it. Raises :class:`AssetError` for bad input."""
    _import(prep, up_axis)
    warnings = list(prep.warnings)
    _drop_images_outside(prep, warnings)
    keep = _select_meshes()
    _check_budget(keep, max_triangles)
    _fix_textures(warnings)
    vcol = _use_vertex_colors(keep)
    loaded = _normalise(path, keep, warnings)
    loaded.vertex_colors = vcol
    loaded.untextured = not vcol and not _has_image_texture(keep)
    return loaded


def _drop_images_outside(prep, warnings: list[str]) -> None:
    """A second line behind pre-flight's sanitised copy: an image the importer created from a
    path outside the import folder (a reference pre-flight did not know of) is removed before
    anything reads its pixels (Blender loads images lazily), with a ``reference-outside``
    warning. Packed images (embedded data) and generated ones read no file."""
    import bpy

    from ..meshes import warning

    from ..meshes.refs import sanitiser_off

    if sanitiser_off():  # tests of the OS sandbox
        return
    root = Path(prep.import_path).parent.resolve()
    allowed = {Path(prep.source).resolve()} if prep.import_path == prep.source else set()
    for img in list(bpy.data.images):
        if img.source not in ("FILE", "SEQUENCE", "MOVIE", "TILED") or img.packed_file is not None:
            continue
        raw = img.filepath
        if not raw.strip():
            continue  # names no file
        try:
            target = Path(bpy.path.abspath(raw)).resolve()
            target.relative_to(root)
            continue
        except ValueError:
            if target in allowed:
                continue
        except (OSError, RuntimeError):
            pass
        for mat in bpy.data.materials:
            nt = mat.node_tree
            for node in [n for n in nt.nodes if n.bl_idname == "ShaderNodeTexImage" and n.image == img] if nt else []:
                nt.nodes.remove(node)
        bpy.data.images.remove(img)
        warnings.append(warning("reference-outside", f"image {raw} not followed (outside the asset folder)"))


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


def _check_budget(keep, max_triangles: int | None) -> None:
    """Count triangles from the imported polygons (``loops - 2·polygons``), before anything is
    evaluated, and fail a mesh over the budget."""
    if max_triangles is None:
        return
    check_triangle_budget(sum(len(ob.data.loops) - 2 * len(ob.data.polygons) for ob in keep), max_triangles)


def _used_vertices(n: int, tris: np.ndarray) -> np.ndarray:
    """Boolean mask of the ``n`` vertices referenced by ``tris`` (O(n), unlike np.unique)."""
    used = np.zeros(n, dtype=bool)
    used[tris.ravel()] = True
    return used


def _import(prep, up_axis: str = "y") -> None:
    import bpy
    p = str(prep.import_path)
    # Y-up files: world (x, y, z) = file (x, -z, y); Z-up files are taken as they are.
    axes = {"y": dict(forward_axis="NEGATIVE_Z", up_axis="Y"),
            "z": dict(forward_axis="Y", up_axis="Z")}[up_axis]
    try:
        if prep.kind == "obj":
            r = bpy.ops.wm.obj_import(filepath=p, **axes)
        elif prep.kind == "gltf":
            r = bpy.ops.import_scene.gltf(filepath=p)
        elif prep.kind == "ply":
            r = bpy.ops.wm.ply_import(filepath=p, **axes)
        elif prep.kind == "usd":
            r = _import_usd(p)
            _realise_instances()
        elif prep.kind == "blend":
            r = _import_blend(p, prep)
            _realise_instances()
        elif prep.kind == "fbx":
            # ufbx (C++): reads binary and ASCII FBX and converts the file's GlobalSettings axes
            # to Blender's; io_scene_fbx (Python) reads binary only and fails on lights in
            # Blender 5 (docs/blender.md). Animation off: the bind pose is the object.
            r = bpy.ops.wm.fbx_import(filepath=p, use_anim=False, import_subdivision=False,
                                      use_custom_props=False)
        elif prep.kind == "abc":
            # no frame range change; the cache stays in the import folder until the next load
            r = bpy.ops.wm.alembic_import(filepath=p, set_frame_range=False, validate_meshes=True,
                                          is_sequence=False, as_background_job=False)
        else:
            r = bpy.ops.wm.stl_import(filepath=p, **axes)
    except MemoryError:
        raise  # the worker's memory cap: said with its number (orgdata.pipeline.worker)
    except Exception as e:  # the importers raise RuntimeError with Blender's report
        reason = importer_reason(e)
        if memory_error_line(reason):  # a Python importer ran into the worker's memory cap
            raise MemoryError(reason) from None
        raise AssetError(f"import failed: {reason}") from None
    if "FINISHED" not in r:
        raise AssetError(f"import failed: importer returned {sorted(r)}")
    if prep.kind in ("fbx", "abc"):
        _reorient(_converted_axis(prep), up_axis)


def _converted_axis(prep) -> str:
    """The up axis the importer converted from: FBX's GlobalSettings (Y when it states none,
    the FBX default), Alembic's Y convention."""
    if prep.kind == "fbx":
        from ..meshes.fbx import fbx_up_axis

        return fbx_up_axis(prep.import_path) or "y"
    return "y"


def _reorient(converted: str, wanted: str) -> None:
    """Importers that convert axes themselves (FBX, Alembic) took the file as ``converted``-up;
    an explicit ``--up-axis`` for the other axis is honoured by turning the imported roots
    ±90° about X (Y-up → Z-up is +90°)."""
    if converted == wanted:
        return
    import bpy
    from mathutils import Matrix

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
    import bpy

    bpy.context.preferences.filepaths.use_scripts_auto_execute = False
    if bpy.context.preferences.filepaths.use_scripts_auto_execute:
        raise RuntimeError("cannot switch off Blender's auto-run of scripts")


def _import_usd(p: str):
    """``wm.usd_import`` of a sanitised layer: meshes only (no cameras, lights, world or
    volumes), render purpose, visible prims only, instances as real meshes (a prototype's
    collection would be hidden), meshes validated (a file's indices may be out of range), the
    stage's up axis and metersPerUnit applied by the importer."""
    import bpy

    no_scripts()
    return bpy.ops.wm.usd_import(
        filepath=p, import_cameras=False, import_lights=False, create_world_material=False,
        import_volumes=False, set_frame_range=False, support_scene_instancing=False,
        import_visible_only=True, import_render=True, import_proxy=False, import_guide=False,
        import_usd_preview=True, import_textures_mode="IMPORT_PACK", validate_meshes=True,
        relative_path=False)


#: Instances one file may make real (each becomes an object; the triangle budget is checked
#: on the result).
MAX_INSTANCES = 100_000


def _realise_instances() -> None:
    """Make every remaining instance real (a USD PointInstancer, a geometry-nodes scatter,
    particles or dupli-verts in a .blend): Cycles renders instances, but the labels are traced
    from the evaluated meshes, which do not hold them. Each instance becomes a mesh object at
    its world matrix; the instancer keeps only its own geometry."""
    import bpy

    dg = bpy.context.evaluated_depsgraph_get()
    dg.update()
    made, instancers, meshes = [], set(), {}
    for inst in dg.object_instances:
        if not inst.is_instance or inst.object.type != "MESH":
            continue
        if len(made) >= MAX_INSTANCES:
            raise AssetError(f"more than {MAX_INSTANCES} instances")
        instancers.add(inst.parent.original.name_full)
        key = inst.object.data.as_pointer()  # the evaluated geometry the instance shows
        if key not in meshes:  # one mesh per geometry, shared by its copies
            meshes[key] = bpy.data.meshes.new_from_object(inst.object, preserve_all_data_layers=True, depsgraph=dg)
        made.append((f"{inst.object.original.name}_instance", meshes[key], inst.matrix_world.copy()))
    if not made:
        return
    coll = bpy.context.scene.collection
    for name, me, mw in made:
        ob = bpy.data.objects.new(name, me)
        coll.objects.link(ob)
        ob.matrix_world = mw
    for name in instancers:
        ob = bpy.data.objects.get(name)
        if ob is None:
            continue
        if ob.instance_type in ("VERTS", "FACES"):  # its children render only as the copies
            for child in list(ob.children):
                bpy.data.objects.remove(child, do_unlink=True)
        ob.instance_type = "NONE"
        if not ob.show_instancer_for_render:  # the file renders the copies, not the instancer
            bpy.data.objects.remove(ob, do_unlink=True)
        elif ob.type == "MESH":  # its own evaluated mesh, without the instances
            ev = ob.evaluated_get(dg)
            own = bpy.data.meshes.new_from_object(ev, preserve_all_data_layers=True, depsgraph=dg)
            ob.modifiers.clear()
            ob.data = own
            if not len(own.polygons):  # bare points that only placed the copies
                bpy.data.objects.remove(ob, do_unlink=True)
        else:  # a point cloud or empty that only carried instances: the copies replace it
            bpy.data.objects.remove(ob, do_unlink=True)
    bpy.context.view_layer.update()


def _render_visible(scene, view_layer) -> list:
    """Objects of ``scene`` that its render shows: in a collection the view layer does not
    exclude, with no collection on the way hidden for render, and not hidden for render."""
    seen, out = set(), []

    def walk(lc, hidden: bool):
        hidden = hidden or lc.exclude or lc.collection.hide_render
        if lc.exclude:
            return
        for ob in lc.collection.objects:
            if not hidden and not ob.hide_render and ob.name_full not in seen:
                seen.add(ob.name_full)
                out.append(ob)
        for child in lc.children:
            walk(child, hidden)

    walk(view_layer.layer_collection, False)
    return out


def _drop_python_drivers() -> list[str]:
    """Remove every driver whose expression needs Python (Blender's simple expressions are
    evaluated without it): with auto-run off Blender would refuse them anyway; removed, the
    property keeps the value the file stored. Returns the warnings."""
    import bpy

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
    import bpy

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
    layers = [v for v in sc.view_layers if v.use] or list(sc.view_layers)
    target = bpy.context.scene
    target.frame_current = sc.frame_current
    shown = _render_visible(sc, layers[0])
    ids = {ob.name_full for ob in shown}
    for ob in shown:
        p = ob.parent
        if p is not None and p.name_full not in ids and p.type in _RENDERABLE:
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


def _select_meshes():
    """Keep visible, renderable mesh objects; delete helpers (e.g. glTF's hidden bone-shape
    ``Icosphere`` in ``glTF_not_exported``), imported lights and cameras."""
    import bpy
    keep, drop = [], []
    for ob in bpy.data.objects:
        helper = any(c.name.startswith("glTF_not_exported") for c in ob.users_collection)
        if ob.type == "MESH" and not helper and not ob.hide_render and ob.visible_get():
            keep.append(ob)
        elif ob.type in _RENDERABLE or helper:
            drop.append(ob)
    for ob in drop:
        bpy.data.objects.remove(ob, do_unlink=True)
    if not keep:
        raise AssetError("imports no mesh")
    return keep


#: A texture Blender could not load whose header declares at least this many pixels (16K²,
#: 1 GiB as 8-bit RGBA) is reported as too large rather than undecodable.
_LARGE_TEXTURE_PX = 1 << 28


def _declared_pixels(img) -> int | None:
    """Width × height that ``img``'s file or packed data declares in its header (no decode),
    or None when the header cannot be read."""
    import io
    import re as _re

    from PIL import Image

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
    import bpy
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
    import bpy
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


def _evaluated_vertices(objects) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """World vertex coordinates (float64) and triangle vertex indices of each evaluated mesh."""
    import bpy
    dg = bpy.context.evaluated_depsgraph_get()
    dg.update()
    verts, tris = [], []
    for ob in objects:
        ev = ob.evaluated_get(dg)
        me = ev.to_mesh()
        try:
            n = len(me.vertices)
            co = np.empty(n * 3, dtype=np.float32)
            me.vertices.foreach_get("co", co)
            me.calc_loop_triangles()
            t = np.empty(len(me.loop_triangles) * 3, dtype=np.int32)
            me.loop_triangles.foreach_get("vertices", t)
            M = np.array(ev.matrix_world, dtype=np.float64)
        finally:
            ev.to_mesh_clear()
        co = co.reshape(-1, 3).astype(np.float64)
        verts.append(co @ M[:3, :3].T + M[:3, 3])
        tris.append(t.reshape(-1, 3))
    return verts, tris


def _normalise(path: Path, keep, warnings: list[str]) -> LoadedObject:
    import bpy
    verts, tris = _evaluated_vertices(keep)
    n_tri = sum(len(t) for t in tris)
    if n_tri == 0:
        raise AssetError("zero triangles (no faces)")
    used = np.concatenate([v[_used_vertices(len(v), t)] for v, t in zip(verts, tris) if len(t)])
    if not np.isfinite(used).all():
        raise AssetError("NaN/inf vertex coordinates")
    lo, hi = used.min(axis=0), used.max(axis=0)
    extent = float((hi - lo).max())
    if not extent > 0:
        raise AssetError("degenerate geometry (zero size)")
    s = 1.0 / extent
    N = np.diag([s, s, s, 1.0])
    N[:3, 3] = [-s * (lo[0] + hi[0]) / 2, -s * (lo[1] + hi[1]) / 2, -s * lo[2]]
    # Parent every root object to one empty carrying N: armatures, skinned children and
    # node hierarchies follow, and the depsgraph gives exactly what Cycles renders.
    root = bpy.data.objects.new("orgdata_normalise", None)
    bpy.context.scene.collection.objects.link(root)
    for ob in list(bpy.data.objects):
        if ob is not root and ob.parent is None:
            ob.parent = root
            ob.matrix_parent_inverse.identity()
    from mathutils import Matrix
    root.matrix_world = Matrix(N.tolist())
    bpy.context.view_layer.update()
    N_used = np.array(root.matrix_world, dtype=np.float64)
    # Parenting moves every object by N_used and changes nothing else, so the evaluated
    # vertices are the ones read above, transformed (a second depsgraph read costs seconds
    # on a 1M-triangle mesh and agrees to float32 rounding).
    triangles = np.concatenate([v[t] for v, t in zip(verts, tris) if len(t)])
    triangles = triangles @ N_used[:3, :3].T + N_used[:3, 3]
    return LoadedObject(source=str(path), triangles=triangles, object_to_world=N_used,
                        warnings=warnings, n_meshes=len(keep))
