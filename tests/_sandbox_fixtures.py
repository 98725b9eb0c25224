"""Blender-made hostile files for tests/test_sandbox.py: run as a script by a Python with bpy.

``python _sandbox_fixtures.py CANARY_DIR OUT_DIR`` writes, under OUT_DIR, one folder per file:
an FBX whose material's texture is the canary PNG (absolute path), a .blend whose image is the
canary PNG, a .blend that links a mesh from the canary .blend library, and one .blend per
Geometry Nodes Import node (OBJ, STL, PLY, CSV, Text, VDB) whose Path is a canary file. Each
also holds a plain cube, so the object renders when nothing outside is read. The canary VDB
(``canary.vdb``, a level set of a cube) is written here too, by a Geometry Nodes bake.
"""
import sys
from pathlib import Path

import bpy

canary, out = Path(sys.argv[1]).resolve(), Path(sys.argv[2]).resolve()


def reset():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.mesh.primitive_cube_add(size=1.0, location=(0, 0, 0.5))
    return bpy.context.active_object


def textured(ob, image_path: Path):
    mat = bpy.data.materials.new("m")
    mat.use_nodes = True
    nt = mat.node_tree
    tex = nt.nodes.new("ShaderNodeTexImage")
    tex.image = bpy.data.images.load(str(image_path), check_existing=False)
    bsdf = next(n for n in nt.nodes if n.bl_idname == "ShaderNodeBsdfPrincipled")
    nt.links.new(tex.outputs["Color"], bsdf.inputs["Base Color"])
    ob.data.materials.append(mat)


def save(folder: str, name: str = "scene.blend"):
    d = out / folder
    d.mkdir(parents=True, exist_ok=True)
    bpy.ops.wm.save_as_mainfile(filepath=str(d / name), compress=False, relative_remap=False)


def write_vdb(path: Path) -> None:
    """A real OpenVDB file at ``path``: a cube's volume through Mesh to Volume and a Bake node
    baked to disk (Blender writes a baked volume as a .vdb blob)."""
    import shutil
    import tempfile

    ob = reset()
    ng = bpy.data.node_groups.new("vdb", "GeometryNodeTree")
    ng.interface.new_socket("Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
    ng.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    gin, gout = ng.nodes.new("NodeGroupInput"), ng.nodes.new("NodeGroupOutput")
    m2v = ng.nodes.new("GeometryNodeMeshToVolume")
    m2v.inputs["Voxel Amount"].default_value = 8
    bake = ng.nodes.new("GeometryNodeBake")
    bake.bake_items.new("GEOMETRY", "Geometry")
    ng.links.new(gin.outputs[0], m2v.inputs[0])
    ng.links.new(m2v.outputs[0], bake.inputs[0])
    ng.links.new(bake.outputs[0], gout.inputs[0])
    mod = ob.modifiers.new("vdb", "NODES")
    mod.node_group = ng
    bpy.context.view_layer.update()
    bpy.context.evaluated_depsgraph_get()
    tmp = Path(tempfile.mkdtemp())
    b = mod.bakes[0]
    b.bake_mode, b.bake_target, b.use_custom_path, b.directory = "STILL", "DISK", True, str(tmp)
    with bpy.context.temp_override(object=ob, active_object=ob):
        bpy.ops.object.geometry_node_bake_single(session_uid=ob.session_uid, modifier_name=mod.name,
                                                 bake_id=b.bake_id)
    blobs = sorted((tmp / "blobs").glob("*.vdb"))
    assert len(blobs) == 1, list(tmp.rglob("*"))
    shutil.copy(blobs[0], path)
    shutil.rmtree(tmp)


write_vdb(canary / "canary.vdb")

# a canary library: a mesh to link
reset().name = "CanaryMesh"
bpy.ops.wm.save_as_mainfile(filepath=str(canary / "canary.blend"))

# FBX with an absolute texture path
ob = reset()
textured(ob, canary / "canary.png")
(out / "fbx_texture").mkdir(parents=True, exist_ok=True)
bpy.ops.export_scene.fbx(filepath=str(out / "fbx_texture" / "box.fbx"), path_mode="ABSOLUTE",
                         embed_textures=False)

# .blend with an image file outside
ob = reset()
textured(ob, canary / "canary.png")
bpy.data.images[0].filepath = str(canary / "canary.png")
save("blend_image")

# .blend linking an object from a library outside
reset()
with bpy.data.libraries.load(str(canary / "canary.blend"), link=True) as (src, dst):
    dst.objects = ["CanaryMesh"]
for o in dst.objects:
    bpy.context.scene.collection.objects.link(o)
save("blend_library")

# one .blend per Geometry Nodes Import node, its Path at a canary file
NODES = {"GeometryNodeImportOBJ": "box.obj", "GeometryNodeImportSTL": "box.stl",
         "GeometryNodeImportPLY": "box.ply", "GeometryNodeImportCSV": "points.csv",
         "GeometryNodeImportText": "canary.txt", "GeometryNodeImportVDB": "canary.vdb"}
for kind, fname in NODES.items():
    ob = reset()
    ng = bpy.data.node_groups.new("import", "GeometryNodeTree")
    ng.interface.new_socket("Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
    ng.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    gin, gout = ng.nodes.new("NodeGroupInput"), ng.nodes.new("NodeGroupOutput")
    imp = ng.nodes.new(kind)
    imp.inputs["Path"].default_value = str(canary / fname)
    join = ng.nodes.new("GeometryNodeJoinGeometry")
    geo = imp.outputs[0]
    if kind == "GeometryNodeImportText":
        s2c = ng.nodes.new("GeometryNodeStringToCurves")
        ng.links.new(imp.outputs[0], s2c.inputs["String"])
        fill = ng.nodes.new("GeometryNodeFillCurve")
        real = ng.nodes.new("GeometryNodeRealizeInstances")
        ng.links.new(s2c.outputs[0], real.inputs[0])
        ng.links.new(real.outputs[0], fill.inputs[0])
        geo = fill.outputs[0]
    elif kind == "GeometryNodeImportOBJ":
        real = ng.nodes.new("GeometryNodeRealizeInstances")
        ng.links.new(imp.outputs[0], real.inputs[0])
        geo = real.outputs[0]
    elif kind == "GeometryNodeImportCSV":
        p2v = ng.nodes.new("GeometryNodePointsToVertices")
        ng.links.new(imp.outputs[0], p2v.inputs[0])
        m2 = ng.nodes.new("GeometryNodeMeshCube")
        inst = ng.nodes.new("GeometryNodeInstanceOnPoints")
        ng.links.new(p2v.outputs[0], inst.inputs["Points"])
        ng.links.new(m2.outputs[0], inst.inputs["Instance"])
        real = ng.nodes.new("GeometryNodeRealizeInstances")
        ng.links.new(inst.outputs[0], real.inputs[0])
        geo = real.outputs[0]
    ng.links.new(gin.outputs[0], join.inputs[0])
    ng.links.new(geo, join.inputs[0])
    ng.links.new(join.outputs[0], gout.inputs[0])
    mod = ob.modifiers.new("import", "NODES")
    mod.node_group = ng
    save(f"gn_{kind[len('GeometryNodeImport'):].lower()}")
