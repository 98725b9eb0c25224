"""The evaluated scene is the truth (orgdata.blender.evaluated): sound files that a parser's
prediction rendered wrong or refused render as Blender evaluates them, aligned with the traced
labels; nodes that read files outside the asset fail as ``input`` naming the path. Every file
is built here with bpy (in a child process, so the shared session's scene is untouched)."""
from __future__ import annotations

import dataclasses
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.blender
bpy = pytest.importorskip("bpy")

from test_blender import SPEC  # noqa: E402
from test_usd_blend import _view  # noqa: E402


@pytest.fixture
def session(blender_session):
    """conftest's Blender session (one per test process)."""
    return blender_session

from orgdata.blender import AssetError  # noqa: E402
from orgdata.geometry.tracer import Tracer  # noqa: E402

SIZE = 48

_BUILD = r'''
import sys, os
from pathlib import Path
import bpy, bmesh
from PIL import Image

out = Path(sys.argv[1])

def cube(name, size=1.0, at=(0, 0, 0), uv_shift=0.0):
    me = bpy.data.meshes.new(name)
    bm = bmesh.new()
    uv = bm.loops.layers.uv.new("UVMap")
    bmesh.ops.create_cube(bm, size=size, calc_uvs=True)
    if uv_shift:
        for f in bm.faces:
            for l in f.loops:
                l[uv].uv.x += uv_shift
    bm.to_mesh(me)
    bm.free()
    ob = bpy.data.objects.new(name, me)
    ob.location = at
    return ob

def image_material(name, img):
    mat = bpy.data.materials.new(name)
    nt = mat.node_tree
    node = nt.nodes.new("ShaderNodeTexImage")
    node.image = img
    bsdf = next(n for n in nt.nodes if n.bl_idname == "ShaderNodeBsdfPrincipled")
    nt.links.new(node.outputs["Color"], bsdf.inputs["Base Color"])
    return mat

def reset():
    bpy.ops.wm.read_factory_settings(use_empty=True)

def geometry_nodes(name):
    ng = bpy.data.node_groups.new(name, "GeometryNodeTree")
    ng.interface.new_socket("Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
    ng.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    return ng, ng.nodes.new("NodeGroupInput"), ng.nodes.new("NodeGroupOutput")

# 1. FBX: a renderable mesh hidden only in the viewport
reset()
ob = cube("hidden_cube")
bpy.context.scene.collection.objects.link(ob)
ob.hide_viewport = True
(out / "fbx").mkdir()
bpy.ops.export_scene.fbx(filepath=str(out / "fbx" / "viewport_hidden.fbx"), use_selection=False)

# 2. a Geometry-Nodes instancer: a plane whose nodes put a cube on each of its 4 corners
reset()
proto = cube("proto", size=0.3)
plane = bpy.data.objects.new("instancer", bpy.data.meshes.new("plane"))
bm = bmesh.new()
bmesh.ops.create_grid(bm, x_segments=1, y_segments=1, size=1.0)
bm.to_mesh(plane.data)
bm.free()
for o in (proto, plane):
    bpy.context.scene.collection.objects.link(o)
proto.hide_render = True
ng, gi, go = geometry_nodes("scatter")
iop = ng.nodes.new("GeometryNodeInstanceOnPoints")
info = ng.nodes.new("GeometryNodeObjectInfo")
info.inputs["Object"].default_value = proto
ng.links.new(gi.outputs[0], iop.inputs["Points"])
ng.links.new(info.outputs["Geometry"], iop.inputs["Instance"])
ng.links.new(iop.outputs[0], go.inputs[0])
plane.modifiers.new("scatter", "NODES").node_group = ng
(out / "gn").mkdir()
bpy.ops.wm.save_as_mainfile(filepath=str(out / "gn" / "instancer.blend"))

# 3. a .blend linking an object from a library in a subfolder, whose image path is
#    relative to that library (//red.png beside lib.blend)
reset()
(out / "lib" / "sub").mkdir(parents=True)
Image.new("RGB", (8, 8), (240, 20, 20)).save(out / "lib" / "sub" / "red.png")
ob = cube("Linked0")
img = bpy.data.images.load(str(out / "lib" / "sub" / "red.png"))
ob.data.materials.append(image_material("red", img))
bpy.context.scene.collection.objects.link(ob)
bpy.ops.wm.save_as_mainfile(filepath=str(out / "lib" / "sub" / "lib.blend"), relative_remap=True)
reset()
with bpy.data.libraries.load(str(out / "lib" / "sub" / "lib.blend"), link=True, relative=False) as (src, dst):
    dst.objects = ["Linked0"]
bpy.context.scene.collection.objects.link(dst.objects[0])
bpy.ops.wm.save_as_mainfile(filepath=str(out / "lib" / "main.blend"), relative_remap=True)

# 4. a UDIM tile set: two cubes, one in tile 1001 (red), one in tile 1002 (blue)
reset()
(out / "udim").mkdir()
Image.new("RGB", (8, 8), (240, 20, 20)).save(out / "udim" / "tex.1001.png")
Image.new("RGB", (8, 8), (20, 20, 240)).save(out / "udim" / "tex.1002.png")
img = bpy.data.images.new("tex", 8, 8, tiled=True)
img.tiles.new(1002)
img.source = "TILED"
img.filepath = str(out / "udim" / "tex.<UDIM>.png")
mat = image_material("udim", img)
for name, at, shift in (("red", (-0.8, 0, 0), 0.0), ("blue", (0.8, 0, 0), 1.0)):
    o = cube(name, at=at, uv_shift=shift)
    o.data.materials.append(mat)
    bpy.context.scene.collection.objects.link(o)
bpy.ops.wm.save_as_mainfile(filepath=str(out / "udim" / "tiles.blend"), relative_remap=True)

# 5. a packed 8 x 8 image
reset()
(out / "packed").mkdir()
Image.new("RGB", (8, 8), (240, 20, 20)).save(out / "packed" / "red.png")
img = bpy.data.images.load(str(out / "packed" / "red.png"))
img.pack()
ob = cube("packed")
ob.data.materials.append(image_material("packed", img))
bpy.context.scene.collection.objects.link(ob)
bpy.ops.wm.save_as_mainfile(filepath=str(out / "packed" / "packed.blend"))
(out / "packed" / "red.png").unlink()

# 6. Geometry-Nodes Import OBJ nodes: one reading a mesh outside the asset's folder, one a mesh
#    inside it given by the modifier, one whose path is computed
(out / "outside").mkdir()
(out / "outside" / "far.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
(out / "reader").mkdir()
(out / "reader" / "part.obj").write_text("v 0 0 2\nv 1 0 2\nv 0 1 2\nf 1 2 3\n")
for name, path, via in (("literal", str(out / "outside" / "far.obj"), "literal"),
                        ("modifier", str(out / "outside" / "far.obj"), "modifier"),
                        ("beside", "//part.obj", "literal"),
                        ("joined", "x", "join")):
    reset()
    ob = cube("base")
    bpy.context.scene.collection.objects.link(ob)
    ng, gi, go = geometry_nodes("reader")
    imp = ng.nodes.new("GeometryNodeImportOBJ")
    join = ng.nodes.new("GeometryNodeJoinGeometry")
    ng.links.new(gi.outputs[0], join.inputs[0])
    ng.links.new(imp.outputs[0], join.inputs[0])
    ng.links.new(join.outputs[0], go.inputs[0])
    mod = ob.modifiers.new("reader", "NODES")
    mod.node_group = ng
    if via == "literal":
        imp.inputs["Path"].default_value = path
    elif via == "modifier":
        item = ng.interface.new_socket("Path", in_out="INPUT", socket_type="NodeSocketString")
        ng.links.new(gi.outputs["Path"], imp.inputs["Path"])
        mod[item.identifier] = path
    else:
        s = ng.nodes.new("FunctionNodeInputString")
        s.string = str(out / "outside" / "far")
        j = ng.nodes.new("GeometryNodeStringJoin")
        ng.links.new(s.outputs[0], j.inputs["Strings"])
        ng.links.new(j.outputs[0], imp.inputs["Path"])
    bpy.ops.wm.save_as_mainfile(filepath=str(out / "reader" / f"{name}.blend"), relative_remap=False)
print("built")
'''


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    out = tmp_path_factory.mktemp("evaluated")
    p = subprocess.run([sys.executable, "-c", textwrap.dedent(_BUILD), str(out)], capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0 and "built" in p.stdout, p.stdout[-2000:] + p.stderr[-2000:]
    return out


def _render(session, lo, samples: int = 4):
    """One view of ``lo`` and the labels traced for it."""
    camera, lights, world = _view(lo, SIZE, seed=3)
    out = session.render_view(camera, lights, world, dataclasses.replace(SPEC.render, samples=samples))
    return out, Tracer(lo.triangles).trace(camera)


def _iou(out, tr) -> float:
    alpha = out.rgba[..., 3] > 127
    return float((alpha & tr.mask).sum() / max((alpha | tr.mask).sum(), 1))


def test_fbx_mesh_hidden_only_in_the_viewport_renders(session, built):
    """``hide_viewport`` is not ``hide_render``: Cycles renders the mesh, so it is the object
    (it used to fail as "imports no mesh")."""
    lo = session.load_object(built / "fbx" / "viewport_hidden.fbx")
    assert len(lo.triangles) == 12 and lo.n_meshes == 1
    out, tr = _render(session, lo)
    assert tr.mask.sum() > 50 and _iou(out, tr) > 0.9


def test_geometry_nodes_instancer_renders_its_instances(session, built):
    """The depsgraph's instances are the object: 4 cubes of 12 triangles (it used to be "zero
    triangles"), the labels aligned with the pixels Cycles renders."""
    lo = session.load_object(built / "gn" / "instancer.blend")
    assert len(lo.triangles) == 48
    P = lo.triangles.reshape(-1, 3)
    assert abs(np.ptp(P, axis=0).max() - 1.0) < 1e-6  # 4 cubes spread over the plane's corners
    out, tr = _render(session, lo)
    assert tr.mask.sum() > 20 and _iou(out, tr) > 0.85, (tr.mask.sum(), _iou(out, tr))


def test_library_image_relative_to_its_library_renders(session, built):
    """An image of a linked library, relative to that library (``//red.png`` beside
    ``sub/lib.blend``), is inside the asset: no false ``reference-outside``, and it renders red."""
    lo = session.load_object(built / "lib" / "main.blend")
    assert lo.warnings == [] and not lo.untextured
    out, tr = _render(session, lo)
    rgb = out.rgba[..., :3][out.rgba[..., 3] > 250].astype(int)
    assert len(rgb) > 50 and (rgb[:, 0] > 2 * rgb[:, 2]).mean() > 0.9
    assert _iou(out, tr) > 0.9


def test_udim_tile_set_renders_every_tile(session, built):
    """A UDIM tile set is one image of several files: both tiles reach the image (the red cube
    from tile 1001, the blue one from 1002), not a literal ``<UDIM>`` file name's flat colour."""
    lo = session.load_object(built / "udim" / "tiles.blend")
    assert lo.warnings == [] and not lo.untextured
    out, tr = _render(session, lo)
    seen = tr.mask & (out.rgba[..., 3] > 250)
    rgb = out.rgba[..., :3].astype(int)
    for side, (a, b) in ((tr.point_front[..., 0] < 0, (0, 2)), (tr.point_front[..., 0] > 0, (2, 0))):
        px = rgb[seen & side]  # the traced hits on one cube: its tile's colour
        assert len(px) > 10 and (px[:, a] > px[:, b] + 30).mean() > 0.8
    assert _iou(out, tr) > 0.9


def test_loaded_images_are_held_to_the_pixel_budget(session, built):
    """Every image Blender loaded, packed ones included, is held to ``job.max_texture_px`` from
    its header, as in every format: over it is an ``input`` failure naming the image."""
    from orgdata.meshes import Limits

    # pre-flight reads the packed PNG's header first (meshes/blend.py); the post-import judge is
    # the same budget for images only Blender resolves
    with pytest.raises(AssetError, match=r"texture red\.png .*64 px, over job.max_texture_px = 63"):
        session.load_object(built / "packed" / "packed.blend", limits=Limits(max_texture_px=63))
    lo = session.load_object(built / "packed" / "packed.blend", limits=Limits(max_texture_px=64))
    assert not lo.untextured


@pytest.mark.parametrize("name", ["literal", "modifier"])
def test_node_reading_a_file_outside_the_asset_fails_naming_it(session, built, name):
    """A Geometry-Nodes Import OBJ node whose path (a literal, or the modifier's value) names a
    file outside the asset's folder is an ``input`` failure naming the path; the file's
    triangle never becomes geometry."""
    far = str(built / "outside" / "far.obj")
    with pytest.raises(AssetError, match="outside the asset folder") as e:
        session.load_object(built / "reader" / f"{name}.blend")
    assert far in str(e.value) and "GeometryNodeImportOBJ" in str(e.value)


def test_node_reading_a_file_beside_the_blend_reads_it(session, built):
    """An Import OBJ node's ``//part.obj`` is the file beside the .blend, inside the asset: the
    node reads it (not a missing file beside pre-flight's sanitised copy), and its triangle is
    part of the object."""
    lo = session.load_object(built / "reader" / "beside.blend")
    assert len(lo.triangles) == 13
    assert np.ptp(lo.triangles.reshape(-1, 3)[:, 2]) == pytest.approx(1.0)


def test_node_reading_a_computed_path_is_refused(session, built):
    with pytest.raises(AssetError, match="path is computed by GeometryNodeStringJoin"):
        session.load_object(built / "reader" / "joined.blend")


def _gltf(path: Path, indices: list[int], depth: int = 1, cycle: bool = False) -> Path:
    """A square pyramid (5 vertices) as a .gltf with embedded buffers, its mesh on the leaf of
    a chain of ``depth`` nodes (``cycle``: the leaf's child is the chain's second node)."""
    import base64
    import json
    import struct

    pos = [(-0.5, -0.5, 0), (0.5, -0.5, 0), (0.5, 0.5, 0), (-0.5, 0.5, 0), (0, 0, 1)]
    pb = b"".join(struct.pack("<3f", *p) for p in pos)
    ib = b"".join(struct.pack("<H", i) for i in indices)
    buf = pb + ib + b"\0" * (-len(ib) % 4)
    nodes = [{"children": [i + 1]} for i in range(depth - 1)] + [{"mesh": 0}]
    if cycle:
        nodes[-1]["children"] = [1]
    path.write_text(json.dumps({
        "asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}], "nodes": nodes,
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "indices": 1}]}],
        "buffers": [{"byteLength": len(buf), "uri": "data:application/octet-stream;base64,"
                     + base64.b64encode(buf).decode()}],
        "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": len(pb)},
                        {"buffer": 0, "byteOffset": len(pb), "byteLength": len(ib)}],
        "accessors": [{"bufferView": 0, "componentType": 5126, "count": 5, "type": "VEC3",
                       "min": [-0.5, -0.5, 0], "max": [0.5, 0.5, 1]},
                      {"bufferView": 1, "componentType": 5123, "count": len(indices), "type": "SCALAR"}]}))
    return path


_SIDES = [0, 1, 4, 1, 2, 4, 2, 3, 4, 3, 0, 4]


@pytest.mark.parametrize("case", ["ragged", "deep", "cycle", "sound"])
def test_both_renderers_give_the_same_verdict(session, tmp_path, case):
    """The verdict on a bad file is pre-flight's, shared by both renderers: an index count that
    is not a multiple of 3 (Blender's importer drew what it could, trimesh failed) and a
    10,000-deep node chain (trimesh read it, Blender's importer ran out of recursion) fail the
    same way in both; the same file made sound renders in both, with the same triangles."""
    from orgdata.pipeline.renderers import EmbreeRenderer

    path = {"ragged": lambda p: _gltf(p, _SIDES + [0, 1]), "deep": lambda p: _gltf(p, _SIDES, depth=10_000),
            "cycle": lambda p: _gltf(p, _SIDES, depth=3, cycle=True),
            "sound": lambda p: _gltf(p, _SIDES, depth=3)}[case](tmp_path / f"{case}.gltf")
    verdicts = []
    for load in (EmbreeRenderer().load, session.load_object):
        try:
            got = load(str(path))
            corners = np.unique(np.round(got.triangles.reshape(-1, 3), 5) + 0.0, axis=0)
            verdicts.append(("ok", len(got.triangles), corners.tobytes()))
        except AssetError as e:
            verdicts.append(("input", str(e)))
    assert verdicts[0] == verdicts[1], verdicts
    expect = {"ragged": "14 indices (accessor 1), not a multiple of 3", "deep": "deeper than 256",
              "cycle": "two parents or is its own child: not a tree"}
    if case in expect:
        assert verdicts[0][0] == "input" and expect[case] in verdicts[0][1]
    else:
        assert verdicts[0][0] == "ok"
