"""The evaluated scene is the truth: after import, one function (:func:`judge_scene`) reads
what Blender's depsgraph will render and decides budgets, warnings and failures from that.

Pre-flight (:mod:`orgdata.meshes.preflight`, no bpy) reads a file to *predict* what Blender will
build; any feature its parser does not know is a hole. So once the importer has run, this
module looks at what Blender actually holds (bpy imported inside the functions):

- **renderable objects whatever their viewport flag**: ``hide_render`` (of the object and the
  collections above it, and the view layer's exclusions) decides, as for Cycles; the viewport
  flags and viewport-only modifier settings are made to agree with the render's, so the
  (viewport) depsgraph the labels are traced from is the one Cycles renders;
- **realised instances** (``Depsgraph.object_instances``: Geometry-Nodes instancers, USD point
  instancers, particles, dupli-verts), each made a real mesh object;
- **images actually loaded**, with the path Blender reads: ``bpy.path.abspath(path,
  library=image.library)`` (a linked library's image is relative to that library), and for a
  UDIM tile set (``source == 'TILED'``) every tile's file; an image reading a file outside the
  asset is dropped with a ``reference-outside`` warning, and every image's declared pixels are
  held to ``job.max_texture_px`` (packed ones included);
- **what else reads files**: Geometry-Nodes *Import OBJ/STL/PLY/CSV/Text/VDB* nodes, IES and
  OSL script nodes, volume, cache-file, sound, font, movie-clip and library datablocks; one
  reading a file outside the asset is an ``input`` failure naming the path (the OS sandbox is
  what makes an unknown reader harmless; this is the reason a user reads);
- **the triangle budget** on the evaluated geometry (subdivision, instances and nodes
  included).
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import warning
from ..meshes import AssetError, Limits, check_triangle_budget
from ..meshes.refs import sanitiser_off
from ..meshes.images import declared_size

__all__ = ["EvaluatedScene", "judge_scene", "check_file_readers", "image_files", "realise_instances",
           "render_visible", "renderable_meshes", "evaluated_geometry", "RENDERABLE", "MAX_INSTANCES",
           "FILE_NODE_PREFIX", "FILE_DATABLOCKS", "datablock_path", "NODE_FILE_BYTES", "node_file_budget"]

#: Object types that Cycles can render; anything of these types we do not keep is deleted.
RENDERABLE = {"MESH", "CURVE", "CURVES", "SURFACE", "META", "FONT", "POINTCLOUD", "VOLUME",
              "GREASEPENCIL", "GPENCIL", "LIGHT", "CAMERA", "LIGHT_PROBE"}
#: Instances one file may make real (each becomes an object; the triangle budget is checked
#: on the result).
MAX_INSTANCES = 100_000
#: Geometry-Nodes nodes that read a file named by their ``Path`` input (Import OBJ, STL, PLY,
#: CSV, Text, VDB in Blender 5).
FILE_NODE_PREFIX = "GeometryNodeImport"
#: Bytes per element of the triangle budget (:attr:`Limits.max_elements`, 3 × ``job.max_triangles``)
#: that the file of a Geometry-Nodes import node may hold, judged from its size before anything
#: is evaluated: a node's file over it is an ``input`` failure instead of an evaluation that runs
#: until ``job.timeout_s`` (Import Text feeding String to Curves and Fill Curve makes a glyph of
#: each character). Text: a filled glyph is up to ~85 triangles (58 KB of text under the default
#: budget); CSV: a row is a point;
#: OBJ/PLY/STL/VDB: a few tens of bytes per element of any real file.
NODE_FILE_BYTES = {"GeometryNodeImportText": 1 / 256, "GeometryNodeImportCSV": 16}
#: For the import nodes not in :data:`NODE_FILE_BYTES`.
NODE_FILE_BYTES_DEFAULT = 64


def node_file_budget(bl_idname: str, limits: Limits | None = None) -> int:
    """The most bytes the file of an import node ``bl_idname`` may hold under ``limits``."""
    per = NODE_FILE_BYTES.get(bl_idname, NODE_FILE_BYTES_DEFAULT)
    return max(1, int(per * (limits or Limits()).max_elements))


#: Datablock collections whose ``filepath`` Blender reads (images are judged on their own).
FILE_DATABLOCKS = (("volumes", "volume file"), ("cache_files", "cache file"), ("sounds", "sound"),
                    ("fonts", "font"), ("movieclips", "movie clip"), ("libraries", "linked library"))


@dataclass
class EvaluatedScene:
    """What the render shows: the kept mesh ``objects`` and, per object, its evaluated world
    vertex coordinates ``vertices[i]`` ``(n_i, 3)`` float64 and triangle vertex indices
    ``triangles[i]`` ``(m_i, 3)`` int32 (what Cycles renders and the labels are traced from)."""

    objects: list
    vertices: list[np.ndarray] = field(default_factory=list)
    triangles: list[np.ndarray] = field(default_factory=list)

    @property
    def n_triangles(self) -> int:
        return int(sum(len(t) for t in self.triangles))


def judge_scene(prep, warnings: list[str], max_triangles: int | None = None) -> EvaluatedScene:
    """Judge the imported scene of ``prep`` (pre-flight's PreparedInput; its ``limits`` are the
    budgets): the module docstring's steps, in the order that lets nothing read a file before it
    is judged. Appends warnings to ``warnings``; raises :class:`AssetError` for bad input."""
    limits = prep.limits or Limits()
    allowed = allowed_roots(prep)
    check_file_readers(allowed, Path(prep.source).resolve().parent, limits)
    _judge_images(allowed, limits, warnings)
    _viewport_as_render()
    _check_original_budget(max_triangles)
    realise_instances()
    keep = renderable_meshes()
    verts, tris = evaluated_geometry(keep)
    scene = EvaluatedScene(keep, verts, tris)
    check_triangle_budget(scene.n_triangles, max_triangles)
    return scene


def allowed_roots(prep) -> list[Path]:
    """Folders a loaded file may come from: the import folder (pre-flight's sanitised copies, or
    the asset's folder for a file imported in place) and the asset's own folder."""
    return list(dict.fromkeys([Path(prep.import_path).parent.resolve(), Path(prep.source).resolve().parent]))


def _inside(path: str, allowed: list[Path]) -> bool:
    try:
        target = Path(path).resolve()
    except (OSError, RuntimeError):
        return False
    for root in allowed:
        try:
            target.relative_to(root)
            return True
        except ValueError:
            continue
    return False


def datablock_path(raw: str, owner) -> str:
    """The file Blender reads for ``raw`` of datablock ``owner``: ``//`` relative to the
    library the datablock comes from (a linked one's own file), else to the main file."""
    import bpy  # lazy: bpy, worker only

    lib = getattr(owner, "library", None)
    return os.path.normpath(bpy.path.abspath(raw, library=lib))


def _udim_tile_name(pattern: str, number: int) -> str:
    """A tile's file from a tile-set path: ``<UDIM>`` → ``1001``, ``<UVTILE>`` → ``u1_v1``."""
    u, v = (number - 1001) % 10 + 1, (number - 1001) // 10 + 1
    return pattern.replace("<UDIM>", str(number)).replace("<UVTILE>", f"u{u}_v{v}")


def image_files(img) -> list[str]:
    """The absolute files ``img`` reads (none for packed, generated or pathless images): its
    path, resolved against its own library; for a UDIM tile set, each tile's file."""
    if img.source not in ("FILE", "SEQUENCE", "MOVIE", "TILED") or img.packed_file is not None:
        return []
    raw = img.filepath
    if not raw.strip():
        return []
    base = datablock_path(raw, img)
    if img.source == "TILED":
        return [_udim_tile_name(base, t.number) for t in img.tiles]
    return [base]


def check_file_readers(allowed: list[Path], asset_dir: Path | None = None,
                       limits: Limits | None = None) -> None:
    """Fail (:class:`AssetError`, ``input``) when a node or datablock would read a file outside
    ``allowed``: Geometry-Nodes import nodes (their ``Path``: a literal value, or a group input
    given by the object's modifier; any other computed path is refused, since what it names
    cannot be judged), IES/OSL nodes with an external file, and the datablocks of
    :data:`FILE_DATABLOCKS`. Run right after import, before anything is evaluated.

    An import node's ``//`` path names a file beside the *original* main file, which pre-flight's
    sanitised copy (in the import folder ``allowed[0]``; appending rebases the path onto it) does
    not hold: where that file is inside ``asset_dir`` (the asset's folder), the node's path is set
    to it, so the node reads what the file means.

    The file an import node names is held to :func:`node_file_budget` of ``limits`` (its size,
    from ``stat``: nothing is read), also with the sanitiser off."""
    import bpy  # lazy: bpy, worker only

    given = _modifier_paths()
    if sanitiser_off():  # tests of the OS sandbox: only the kernel stands in the importer's way
        for nt, node, what in _import_nodes():
            for raw, owner, _ in _node_paths(nt, node, given) or ():
                _check_node_file_size(raw, owner, node, what, limits)
        return

    def judge(raw: str, owner, what: str, redirect: bool = True) -> str | None:
        """None: fine as it is; a path: what to read instead; raises when outside."""
        if not raw or not raw.strip() or raw.startswith("<builtin>"):
            return None
        path = datablock_path(raw, owner)
        if _inside(path, allowed) and (not redirect or os.path.isfile(path)):
            return None
        if redirect and asset_dir is not None and getattr(owner, "library", None) is None:
            # appending rebased the main file's "//x" onto the sanitised copy's folder
            alt = None
            if raw.startswith("//"):
                alt = Path(asset_dir) / raw[2:]
            elif _inside(path, allowed[:1]):
                alt = Path(asset_dir) / Path(path).resolve().relative_to(allowed[0])
            if alt is not None and _inside(str(alt), [Path(asset_dir).resolve()]) and alt.is_file():
                return os.path.normpath(alt)
        if not _inside(path, allowed):
            raise AssetError(f"{what} reads {raw!r} ({path}), outside the asset folder: refused")
        return None

    trees = list(bpy.data.node_groups)
    for coll in (bpy.data.materials, bpy.data.worlds, bpy.data.lights):
        trees += [d.node_tree for d in coll if getattr(d, "node_tree", None) is not None]
    for nt in trees:
        for node in nt.nodes:
            what = f"node {node.name!r} ({node.bl_idname}) of node tree {nt.name!r}"
            if node.bl_idname.startswith(FILE_NODE_PREFIX):
                if node.inputs.get("Path") is None:
                    continue
                named = _node_paths(nt, node, given)
                if named is None:
                    raise AssetError(f"{what} reads a file whose path is computed by "
                                     f"{node.inputs['Path'].links[0].from_node.bl_idname}: "
                                     "what it reads cannot be judged, refused")
                for raw, owner, put in named:
                    alt = judge(raw, owner, what)
                    if alt is not None and put is not None:
                        put(alt)  # the file the node will read: the one held to its budget
                        raw = alt
                    _check_node_file_size(raw, owner, node, what, limits)
            elif node.bl_idname in ("ShaderNodeTexIES", "ShaderNodeScript") and getattr(node, "mode", "") == "EXTERNAL":
                judge(node.filepath, nt, what, redirect=False)
    for attr, what in FILE_DATABLOCKS:
        for d in getattr(bpy.data, attr, ()):
            if getattr(d, "packed_file", None) is not None:
                continue
            judge(getattr(d, "filepath", ""), d, f"{what} {d.name!r}", redirect=False)


def _import_nodes():
    """(node tree, node, description) of every Geometry-Nodes import node with a ``Path``."""
    import bpy  # lazy: bpy, worker only

    for nt in bpy.data.node_groups:
        for node in nt.nodes:
            if node.bl_idname.startswith(FILE_NODE_PREFIX) and node.inputs.get("Path") is not None:
                yield nt, node, f"node {node.name!r} ({node.bl_idname}) of node tree {nt.name!r}"


def _node_paths(nt, node, given: dict):
    """[(string value, owner, setter or None)]: the paths the import node ``node`` of ``nt`` is
    given, its literal ``Path`` or what modifiers and group defaults (``given``, from
    :func:`_modifier_paths`) hand the group input it is linked to; None when other nodes
    compute it."""
    sock = node.inputs["Path"]
    if not sock.is_linked:
        return [(sock.default_value, nt, lambda value, s=sock: setattr(s, "default_value", value))]
    link = sock.links[0]
    if link.from_node.bl_idname == "NodeGroupInput":
        return given.get((nt.name_full, link.from_socket.identifier), [])
    return None


def _check_node_file_size(raw: str, owner, node, what: str, limits: Limits | None) -> None:
    """:class:`AssetError` when the file ``raw`` (of ``owner``) that the import node ``node``
    reads is larger than its budget (:func:`node_file_budget`); only ``stat`` is used."""
    if not raw or not raw.strip():
        return
    path = datablock_path(raw, owner)
    try:
        size = os.stat(path).st_size if os.path.isfile(path) else 0
    except OSError:
        return
    budget = node_file_budget(node.bl_idname, limits)
    if size > budget:
        raise AssetError(f"{what} reads {path}: {size:,} bytes, over the budget of {budget:,} "
                         f"bytes for its file (from job.max_triangles): refused before "
                         "evaluation")


def _modifier_paths() -> dict:
    """(node tree, group input identifier) → [(string value, owner, setter or None)] given by
    Geometry-Nodes modifiers (and group defaults): the path a group input hands to an import node."""
    import bpy  # lazy: bpy, worker only

    out: dict = {}
    for ob in bpy.data.objects:
        for mod in ob.modifiers:
            if mod.type != "NODES" or mod.node_group is None:
                continue
            for item in mod.node_group.interface.items_tree:
                if getattr(item, "in_out", "") != "INPUT" or not getattr(item, "socket_type", "").startswith("NodeSocketString"):
                    continue
                try:
                    v = mod[item.identifier]
                except KeyError:
                    v = getattr(item, "default_value", "")
                if isinstance(v, str):
                    put = (lambda value, m=mod, k=item.identifier: m.__setitem__(k, value))
                    out.setdefault((mod.node_group.name_full, item.identifier), []).append((v, ob, put))
    for ng in bpy.data.node_groups:  # a group input's default, where no modifier sets it
        for item in ng.interface.items_tree:
            if getattr(item, "in_out", "") == "INPUT" and isinstance(getattr(item, "default_value", None), str):
                out.setdefault((ng.name_full, item.identifier), []).append((item.default_value, ng, None))
    return out


def _declared_px(img, files: list[str]) -> list[tuple[str, int]]:
    """(label, width × height) each of ``img``'s sources declares in its header (packed data
    or files), read without decoding; sources whose header states nothing are left out."""
    heads = []
    if img.packed_file is not None:
        heads.append((img.name, bytes(img.packed_file.data)[:1 << 20]))
    for f in files:
        try:
            with open(f, "rb") as fh:
                heads.append((os.path.basename(f), fh.read(1 << 20)))
        except OSError:
            continue
    out = []
    for label, data in heads:
        _, size = declared_size(data)
        if size is not None:
            out.append((label, int(size[0]) * int(size[1])))
    return out


def _judge_images(allowed: list[Path], limits: Limits, warnings: list[str]) -> None:
    """Images actually loaded: one that reads a file outside ``allowed`` (a reference pre-flight
    did not know of) is removed before anything reads its pixels (Blender loads images lazily),
    with a ``reference-outside`` warning; every source over ``limits.texture_px`` fails the
    object, in every format alike."""
    import bpy  # lazy: bpy, worker only

    for img in list(bpy.data.images):
        files = image_files(img)
        outside = [f for f in files if not _inside(f, allowed)]
        if outside and not sanitiser_off():
            for mat in bpy.data.materials:
                nt = mat.node_tree
                for node in [n for n in nt.nodes if n.bl_idname == "ShaderNodeTexImage" and n.image == img] if nt else []:
                    nt.nodes.remove(node)
            raw = img.filepath
            bpy.data.images.remove(img)
            warnings.append(warning("reference-outside", f"image {raw} not followed (outside the asset folder)"))
            continue
        budget = limits.texture_px
        for label, px in _declared_px(img, files):
            if px > budget:
                raise AssetError(f"texture {label} declares {px} px, over job.max_texture_px = {budget}")


def _viewport_as_render() -> None:
    """Make the viewport show what the render shows, so the depsgraph the labels come from is
    the render's: renderable objects and collections un-hidden in the viewport (an FBX node
    hidden only in the viewport still renders), modifiers enabled as for render, subdivision at
    its render level. Only what differs is set (each assignment re-tags the depsgraph)."""
    import bpy  # lazy: bpy, worker only

    changed = False

    def put(owner, name: str, value) -> None:
        nonlocal changed
        if getattr(owner, name) != value:
            setattr(owner, name, value)
            changed = True

    for coll in bpy.data.collections:
        if not coll.hide_render:
            put(coll, "hide_viewport", False)
    for lc in _layer_collections(bpy.context.view_layer.layer_collection):
        if not lc.exclude and not lc.collection.hide_render:
            put(lc, "hide_viewport", False)
    in_layer = bpy.context.view_layer.objects
    for ob in bpy.data.objects:
        if ob.hide_render:
            continue
        put(ob, "hide_viewport", False)
        if ob.name in in_layer and ob.hide_get():
            ob.hide_set(False)
            changed = True
        for mod in ob.modifiers:
            put(mod, "show_viewport", mod.show_render)
            if mod.type in ("SUBSURF", "MULTIRES"):
                put(mod, "levels", mod.render_levels)
    if changed:
        bpy.context.view_layer.update()


def _layer_collections(lc):
    yield lc
    for child in lc.children:
        yield from _layer_collections(child)


def _check_original_budget(max_triangles: int | None) -> None:
    """The file's own polygons (``loops - 2·polygons``), before anything is evaluated: a mesh
    already over the budget never reaches the depsgraph."""
    if max_triangles is None:
        return
    import bpy  # lazy: bpy, worker only

    meshes = {ob.data.name_full: ob.data for ob in render_visible(bpy.context.scene, bpy.context.view_layer)
              if ob.type == "MESH"}
    check_triangle_budget(sum(len(me.loops) - 2 * len(me.polygons) for me in meshes.values()), max_triangles)


def _copy_mesh(src, name: str):
    """A new mesh datablock holding the evaluated mesh ``src`` (a Geometry-Nodes instance's
    geometry, which ``new_from_object`` would re-evaluate from the instancer and lose)."""
    import bmesh  # lazy: bpy, worker only
    import bpy  # lazy: bpy, worker only

    me = bpy.data.meshes.new(name)
    bm = bmesh.new()
    try:
        bm.from_mesh(src)
        bm.to_mesh(me)
    finally:
        bm.free()
    for m in src.materials:
        me.materials.append(m)
    return me


def realise_instances() -> None:
    """Make every instance real (a Geometry-Nodes instancer, a USD PointInstancer, particles or
    dupli-verts): Cycles renders instances, but the labels are traced from the evaluated meshes,
    which do not hold them. Each instance becomes a mesh object at its world matrix; the
    instancer keeps only its own geometry."""
    import bpy  # lazy: bpy, worker only

    dg = bpy.context.evaluated_depsgraph_get()
    dg.update()
    made, instancers, meshes = [], set(), {}
    for inst in dg.object_instances:
        if not inst.is_instance or inst.object.type != "MESH":
            continue
        if len(made) >= MAX_INSTANCES:
            raise AssetError(f"more than {MAX_INSTANCES} instances")
        parent = inst.parent.original
        instancers.add(parent.name_full)
        key = inst.object.data.as_pointer()  # the evaluated geometry the instance shows
        if key not in meshes:  # one mesh per geometry, shared by its copies
            if inst.object.original == parent:  # geometry made by the instancer's own nodes
                meshes[key] = _copy_mesh(inst.object.data, f"{parent.name}_instance")
            else:
                meshes[key] = bpy.data.meshes.new_from_object(inst.object, preserve_all_data_layers=True,
                                                               depsgraph=dg)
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


def render_visible(scene, view_layer) -> list:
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


def renderable_meshes() -> list:
    """Keep the mesh objects the render shows (:func:`render_visible`: ``hide_render`` decides,
    not the viewport flags); delete the rest of the renderable types, helpers (glTF's hidden
    bone-shape ``Icosphere`` in ``glTF_not_exported``), imported lights and cameras."""
    import bpy  # lazy: bpy, worker only

    shown = {ob.name_full for ob in render_visible(bpy.context.scene, bpy.context.view_layer)}
    keep, drop = [], []
    for ob in bpy.data.objects:
        helper = any(c.name.startswith("glTF_not_exported") for c in ob.users_collection)
        if ob.type == "MESH" and not helper and ob.name_full in shown:
            keep.append(ob)
        elif ob.type in RENDERABLE or helper:
            drop.append(ob)
    for ob in drop:
        bpy.data.objects.remove(ob, do_unlink=True)
    if not keep:
        raise AssetError("imports no mesh")
    return keep


def evaluated_geometry(objects) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """World vertex coordinates (float64) and triangle vertex indices of each evaluated mesh."""
    import bpy  # lazy: bpy, worker only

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
