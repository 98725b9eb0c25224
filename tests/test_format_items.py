"""Smaller format cases that failed a sound file or gave the wrong reason: a glTF whose
animation sampler is malformed (its meshes are fine), a multi-layer USD asset discovered as one
object, a Draco-compressed USD named as such, a USD ``assetInfo`` that is not a layer."""
from __future__ import annotations

import base64
import json
import struct
from pathlib import Path

import numpy as np
import pytest
import trimesh

from orgdata.meshes import AssetError, prepare_input


def _imp(tmp: Path, name: str) -> Path:
    d = tmp / f"imp_{name}"
    d.mkdir()
    return d


def _animated_gltf(path: Path, interpolation) -> Path:
    """A box .gltf with one translation animation of node 0 whose sampler's interpolation is
    ``interpolation`` (its keyframe data valid, in a data-URI buffer)."""
    files = trimesh.creation.box().export(file_type="gltf")
    gj = json.loads(files["model.gltf"])
    for name, data in files.items():
        if name != "model.gltf":
            (path.parent / name).write_bytes(data)
    times, moves = np.array([0, 1], "<f4"), np.array([[0, 0, 0], [0, 1, 0]], "<f4")
    blob = times.tobytes() + moves.tobytes()
    gj["buffers"].append({"byteLength": len(blob),
                          "uri": "data:application/octet-stream;base64," + base64.b64encode(blob).decode()})
    b = len(gj["buffers"]) - 1
    gj["bufferViews"] += [{"buffer": b, "byteOffset": 0, "byteLength": 8},
                          {"buffer": b, "byteOffset": 8, "byteLength": 24}]
    v = len(gj["bufferViews"])
    gj["accessors"] += [{"bufferView": v - 2, "componentType": 5126, "count": 2, "type": "SCALAR",
                         "min": [0.0], "max": [1.0]},
                        {"bufferView": v - 1, "componentType": 5126, "count": 2, "type": "VEC3"}]
    a = len(gj["accessors"])
    gj["animations"] = [{"name": "move", "samplers": [{"input": a - 2, "output": a - 1, "interpolation": interpolation}],
                         "channels": [{"sampler": 0, "target": {"node": 0, "path": "translation"}}]}]
    path.write_text(json.dumps(gj))
    return path


def test_gltf_with_a_malformed_animation_keeps_its_meshes(tmp_path):
    bad = _animated_gltf(tmp_path / "bad.gltf", 0)
    prep = prepare_input(bad, _imp(tmp_path, "bad"))
    assert prep.warnings == ["animation-dropped: glTF animation 0 (move): sampler 0 interpolation 0 is malformed: "
                             "animation removed, meshes kept"]
    assert "animations" not in json.loads(prep.import_path.read_text())
    ok = _animated_gltf(tmp_path / "ok.gltf", "STEP")
    prep = prepare_input(ok, _imp(tmp_path, "ok"))
    assert prep.warnings == [] and json.loads(prep.import_path.read_text())["animations"][0]["name"] == "move"


@pytest.mark.blender
def test_gltf_with_a_malformed_animation_renders(blender_session, tmp_path):
    lo = blender_session.load_object(_animated_gltf(tmp_path / "bad.gltf", 0))
    assert len(lo.triangles) == 12 and [w.split(":")[0] for w in lo.warnings] == ["animation-dropped"]


# --- USD -------------------------------------------------------------------------------------------
_TRI = '''def Mesh "tri"
{
    int[] faceVertexCounts = [3]
    int[] faceVertexIndices = [0, 1, 2]
    point3f[] points = [(0, 0, 0), (1, 0, 0), (0, 1, 0)]
}
'''


def test_a_multi_layer_usd_asset_is_one_object(tmp_path):
    """The root layer is the object; its sublayer, reference and payload (and what they compose
    in turn) are left out as its parts. A USD file nothing composes stays an object."""
    pytest.importorskip("pxr")
    from pxr import Sdf

    from orgdata.meshes import discover

    (tmp_path / "parts").mkdir()
    (tmp_path / "main.usda").write_text(
        '#usda 1.0\n(\n    subLayers = [@./geo.usda@]\n)\n'
        'def "r" (\n    references = @./parts/part.usda@\n)\n{\n}\n'
        'def "p" (\n    payload = @./parts/heavy.usdc@\n)\n{\n}\n')
    (tmp_path / "geo.usda").write_text("#usda 1.0\n" + _TRI)
    (tmp_path / "parts" / "part.usda").write_text('#usda 1.0\n(\n    subLayers = [@./deep.usda@]\n)\n' + _TRI)
    (tmp_path / "parts" / "deep.usda").write_text("#usda 1.0\n" + _TRI)
    layer = Sdf.Layer.CreateNew(str(tmp_path / "parts" / "heavy.usdc"))
    layer.ImportFromString("#usda 1.0\n" + _TRI)
    layer.Save()
    (tmp_path / "other.usda").write_text("#usda 1.0\n" + _TRI)
    d = discover([tmp_path])
    assert [a.object_id for a in d.assets] == ["main.usda", "other.usda"]
    assert sorted((x.path, x.kind, x.reason) for x in d.left_out) == [
        (p, "sidecar", "USD layer composed by main.usda")
        for p in ("geo.usda", "parts/deep.usda", "parts/heavy.usdc", "parts/part.usda")]


def test_usd_asset_info_is_not_a_missing_layer(tmp_path):
    pytest.importorskip("pxr")
    p = tmp_path / "main.usda"
    p.write_text('#usda 1.0\ndef Xform "Model" (\n    assetInfo = {\n        asset identifier = @./Model.usd@\n'
                 '        string name = "Model"\n    }\n    kind = "component"\n)\n{\n' + _TRI + "}\n")
    prep = prepare_input(p, _imp(tmp_path, "m"))
    assert prep.warnings == []


def test_draco_compressed_usd_is_named(tmp_path):
    pytest.importorskip("pxr")
    (tmp_path / "mesh.drc").write_bytes(b"DRACO\x02\x02\x01\x01\x00\x00")
    p = tmp_path / "main.usda"
    p.write_text('#usda 1.0\ndef Mesh "m" (\n    references = @./mesh.drc@\n)\n{\n}\n')
    with pytest.raises(AssetError) as e:
        prepare_input(p, _imp(tmp_path, "d"))
    assert str(e.value) == ("USD meshes are Draco-compressed (./mesh.drc): Blender's USD importer has no Draco "
                            "decoder, so they would be missing from the render")
