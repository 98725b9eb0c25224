"""Both renderers give one verdict on the same file: rendered (with the same triangles) or an
``input`` failure, never one of each. The files are small procedural copies of what public test
folders hold (assimp's ``test/models``: ``invalid/malformed.obj``, ``glTF2/wrongTypes``, the
glTF Asset Generator's ``Mesh_PrimitiveMode`` set) plus the hostile cases of issue 30 (an index
count not a multiple of 3, a 10,000-deep node tree). Each is loaded by the Embree renderer
(trimesh) and by the Blender session, as a worker does."""
from __future__ import annotations

import base64
import csv
import json
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from orgdata.errors import InputError
from orgdata.pipeline.renderers import EmbreeRenderer
from orgdata.tools.qc import load_rules, run_qc

BOX = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], float)
TRI = [0, 2, 1, 0, 3, 2, 4, 5, 6, 4, 6, 7, 0, 1, 5, 0, 5, 4, 2, 3, 7, 2, 7, 6, 1, 2, 6, 1, 6, 5, 0, 4, 7, 0, 7, 3]


def _gltf(positions, indices=None, mode=None, nodes=None, **top) -> dict:
    pos = np.asarray(positions, np.float32)
    raw = pos.tobytes()
    acc = [{"bufferView": 0, "componentType": 5126, "count": len(pos), "type": "VEC3",
            "min": np.nan_to_num(pos).min(0).tolist(), "max": np.nan_to_num(pos).max(0).tolist()}]
    views = [{"buffer": 0, "byteLength": len(raw)}]
    prim = {"attributes": {"POSITION": 0}}
    if indices is not None:
        idx = np.asarray(indices, np.uint16).tobytes()
        views.append({"buffer": 0, "byteOffset": len(raw), "byteLength": len(idx)})
        acc.append({"bufferView": 1, "componentType": 5123, "count": len(indices), "type": "SCALAR"})
        prim["indices"] = 1
        raw += idx
    if mode is not None:
        prim["mode"] = mode
    doc = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}], "nodes": nodes or [{"mesh": 0}],
           "meshes": [{"primitives": [prim]}], "accessors": acc, "bufferViews": views,
           "buffers": [{"byteLength": len(raw), "uri": "data:application/octet-stream;base64,"
                        + base64.b64encode(raw).decode()}]}
    doc.update(top)
    return doc


#: name → (file text, expected verdict: "ok" or the start of the ``input`` reason)
def _cases() -> dict[str, tuple[str, str]]:
    quad = [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]]
    deep = [{"children": [i + 1]} for i in range(9999)] + [{"mesh": 0}]
    textured = _gltf(BOX, TRI, materials=[{"name": 7, "normalTexture": {"index": 0, "scale": "not a number"},
                                           "pbrMetallicRoughness": {"baseColorTexture": {
                                               "index": 0, "extensions": {"KHR_texture_transform": "no"}}}}])
    textured["meshes"][0]["primitives"][0]["material"] = 0
    textured["scenes"][0]["name"] = 42
    textured["textures"] = [{}]  # no source: the material's colour shows
    webgl = _gltf(BOX, TRI, extensionsUsed=["KHR_technique_webgl"], extensionsRequired=["KHR_technique_webgl"])
    v = "".join(f"v {x} {y} {z}\n" for x, y, z in BOX)
    return {
        "box.gltf": (json.dumps(_gltf(BOX, TRI)), "ok"),
        "indices_not_multiple_of_3.gltf": (json.dumps(_gltf(BOX, TRI + [1, 2])), "mesh 0: a TRIANGLES primitive has 38"),
        "deep_node_tree.gltf": (json.dumps(_gltf(BOX, TRI, nodes=deep)), "node hierarchy 257+ levels deep"),
        "index_out_of_range.gltf": (json.dumps(_gltf(BOX, TRI[:-1] + [99])), "mesh 0: index 99 out of range"),
        # sound: a fan (trimesh reads none) and a strip, non-indexed and indexed
        "fan.gltf": (json.dumps(_gltf(quad, mode=6)), "ok"),
        "fan_indexed.gltf": (json.dumps(_gltf(quad, [0, 1, 2, 3], mode=6)), "ok"),
        "strip_indexed.gltf": (json.dumps(_gltf(quad, [0, 1, 3, 2], mode=5)), "ok"),
        # sound geometry, wrong-typed presentation members (Blender's reader failed the whole file)
        "wrong_types.gltf": (json.dumps(textured), "ok"),
        "requires_webgl.gltf": (json.dumps(webgl), "requires glTF extension KHR_technique_webgl"),
        "obj_one_bad_face.obj": (v + "f 1 2 3\nf 1 3 4\nf 2 3 12\n", "face index 12 out of range"),
        "obj_index_zero.obj": (v + "f 1 2 3\nf 0 3 4\n", "face index 0 out of range"),
        "obj_slashes.obj": (v + "vt 0 0\nf 1/1 2/1 3/1\nf -1/1 -2/1 -3/1\n", "ok"),
        "stl_nan.stl": ("solid x\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex nan 0 0\nvertex 0 1 0\n"
                        "endloop\nendfacet\nendsolid x\n", "NaN/inf vertex coordinates"),
        "ply_one_bad_face.ply": (_ply("3 0 1 2\n3 0 1 3\n3 1 2 9\n"), "face 2 names vertex 9, outside"),
        "ply_negative_index.ply": (_ply("3 0 1 2\n3 0 1 -1\n"), "face 1 names vertex -1, outside"),
        "ply_quads.ply": (_ply("4 0 1 2 3\n4 0 1 3 2\n"), "ok"),
        "ply_fewer_rows.ply": (_ply("3 0 1 2\n3 0 1 3\n").replace("element face 2", "element face 5"),
                               "truncated PLY file (6 data rows, the header declares 4 vertices and 5 faces)"),
        # sound: the counts glued to the keyword, after blanks and before a comment (trimesh's whitespace.off)
        "off_glued_counts.off": ("\t   OFF4 4 6 # tetrahedron\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n"
                                 "3 0 2 1\n3 0 1 3\n3 1 2 3\n3 0 3 2\n", "ok"),
        "off_index_out_of_range.off": ("OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 5\n", "face index out of range"),
    }


def _ply(faces: str) -> str:
    """An ASCII PLY of four vertices and the given face rows."""
    n = faces.count("\n")
    return ("ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n"
            f"element face {n}\nproperty list uchar int vertex_indices\nend_header\n"
            "0 0 0\n1 0 0\n0 1 0\n0 0 1\n" + faces)


def _verdict(load, path: Path) -> tuple[str, int | str]:
    try:
        return "ok", len(load(str(path)).triangles)
    except InputError as e:
        return "input", str(e)


@pytest.fixture(scope="module")
def bad_files(tmp_path_factory) -> dict[str, tuple[Path, str]]:
    d = tmp_path_factory.mktemp("verdicts")
    out = {}
    for name, (text, want) in _cases().items():
        (d / name).write_text(text)
        out[name] = (d / name, want)
    stl = b"\0" * 80 + struct.pack("<I", 1) + struct.pack("<12fH", 0, 0, 1, 0, 0, 0, float("inf"), 0, 0, 0, 1, 0, 0)
    (d / "stl_binary_inf.stl").write_bytes(stl)
    face = struct.pack("<B3i", 3, 0, 1, 2) + struct.pack("<B3i", 3, 0, 2, 4)
    ply = (b"ply\nformat binary_little_endian 1.0\nelement vertex 4\nproperty float x\nproperty float y\n"
           b"property float z\nelement face 2\nproperty list uchar int vertex_indices\nend_header\n"
           + np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], "<f4").tobytes() + face)
    (d / "ply_binary_bad_face.ply").write_bytes(ply)
    out["ply_binary_bad_face.ply"] = (d / "ply_binary_bad_face.ply", "face 1 names vertex 4, outside")
    out["stl_binary_inf.stl"] = (d / "stl_binary_inf.stl", "NaN/inf vertex coordinates")
    return out


@pytest.mark.blender
def test_both_renderers_give_one_verdict(blender_session, bad_files):
    embree = EmbreeRenderer()
    try:
        for name, (path, want) in bad_files.items():
            e = _verdict(embree.load, path)
            b = _verdict(blender_session.load_object, path)
            assert e[0] == b[0], f"{name}: embree {e}, blender {b}"
            if want == "ok":
                assert e[0] == "ok" and e[1] == b[1], f"{name}: embree {e}, blender {b}"
            else:
                assert e[0] == "input" and want in e[1] and want in b[1], f"{name}: embree {e}, blender {b}"
    finally:
        embree.close()


def test_wrong_typed_members_are_said(bad_files):
    from orgdata.meshes import prepare_input

    path, _ = bad_files["wrong_types.gltf"]
    imp = path.parent / "imp_wrong_types"
    imp.mkdir()
    prep = prepare_input(path, imp)
    kinds = [w.split(":")[0] for w in prep.warnings]
    # one warning per member kind: the two wrong names, the scale, the extension
    assert kinds == ["gltf-repaired"] * 3, prep.warnings
    doc = json.loads(Path(prep.import_path).read_text())
    mat = doc["materials"][0]
    assert "name" not in mat and mat["normalTexture"] == {"index": 0} and "name" not in doc["scenes"][0]
    assert mat["pbrMetallicRoughness"]["baseColorTexture"] == {"index": 0, "extensions": {}}


def test_fan_becomes_the_specifications_triangles(bad_files):
    """A fan 0-1-2-3 is triangles (0, 1, 2), (0, 2, 3); a strip 0-1-3-2 is (0, 1, 3), (1, 2, 3)
    (its second triangle's first two corners swapped, so both face the same way)."""
    from orgdata.meshes import prepare_input

    for name, want in (("fan.gltf", [[0, 1, 2], [0, 2, 3]]), ("strip_indexed.gltf", [[0, 1, 3], [1, 2, 3]])):
        path, _ = bad_files[name]
        imp = path.parent / f"imp_{name}"
        imp.mkdir()
        doc = json.loads(Path(prepare_input(path, imp).import_path).read_text())
        prim = doc["meshes"][0]["primitives"][0]
        assert prim["mode"] == 4
        raw = base64.b64decode(doc["buffers"][-1]["uri"].split(",", 1)[1])
        assert np.frombuffer(raw, "<u4").reshape(-1, 3).tolist() == want


def test_texture_failed_counts_an_unmapped_texture(tmp_path):
    """qc's ``texture_failed`` rule (switched on) drops an object whose texture could not be
    mapped (``texture-unmapped``: a PLY ``TextureFile`` without texture coordinates), as it
    drops a missing one; the other object stays."""
    from PIL import Image

    Image.new("RGB", (4, 4), (200, 30, 30)).save(tmp_path / "red.png")
    head = ["ply", "format ascii 1.0", "comment TextureFile red.png", f"element vertex {len(BOX)}",
            "property float x", "property float y", "property float z", "element face 12",
            "property list uchar int vertex_indices", "end_header"]
    rows = [" ".join(map(str, p)) for p in BOX] + ["3 " + " ".join(map(str, TRI[i:i + 3])) for i in range(0, 36, 3)]
    (tmp_path / "nouv.ply").write_text("\n".join(head + rows) + "\n")
    (tmp_path / "plain.obj").write_text("".join(f"v {x} {y} {z}\n" for x, y, z in BOX)
                                        + "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in np.reshape(TRI, (-1, 3))))
    table = tmp_path / "objects.csv"
    with open(table, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["object_id", "path"])
        w.writerows([["nouv", str(tmp_path / "nouv.ply")], ["plain", str(tmp_path / "plain.obj")]])
    out = tmp_path / "ds"
    subprocess.run([sys.executable, "-m", "orgdata.cli", "render", "--objects", str(table), "--out", str(out),
                    "--spec", "test", "--views", "1", "--renderer", "embree", "--quiet"], check=True,
                   capture_output=True)
    rules = tmp_path / "rules.toml"
    rules.write_text("[rules.texture_failed]\nenabled = true\n")
    rep = run_qc(out, tmp_path / "index.parquet", load_rules(rules))
    assert rep.by_rule["texture_failed"] == (1, 1)
    idx = pq.read_table(tmp_path / "index.parquet").to_pylist()
    assert {r["object_id"] for r in idx if "texture_failed" in r["failed_rules"]} == {"nouv"}
