"""The import seam (orgdata.meshes): limits before allocation, undecodable textures, bad
indices, vertex colours, discovery that leaves nothing out silently, the format registry."""
from __future__ import annotations

import base64
import dataclasses
import io
import json
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import trimesh
from click.testing import CliRunner

from orgdata.cli import main
from orgdata.meshes import Limits
from orgdata.pipeline.run import render_dataset
from orgdata.spec import load_spec
from orgdata.dataset.records import objects_done

SPEC = load_spec("test").with_overrides(views=1)
SMALL = dataclasses.replace(SPEC, image=dataclasses.replace(SPEC.image, width=32, height=32))
REPO = Path(__file__).resolve().parents[1]


# --- file builders (independent of orgdata's own readers and writers) ------------------------
def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def _png_bomb(w: int = 60000, h: int = 60000) -> bytes:
    """A PNG whose header declares w×h RGB pixels; a few rows of data follow (decoding it all
    would need w*h*3 bytes)."""
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    idat = zlib.compress(b"\x00" * (3 * w + 1) * 4)
    return b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", idat) + _chunk(b"IEND", b"")


def _png(rgb=(200, 60, 30), size=(8, 8)) -> bytes:
    from PIL import Image

    b = io.BytesIO()
    Image.new("RGB", size, rgb).save(b, "PNG")
    return b.getvalue()


def _corrupt_png() -> bytes:
    data = bytearray(_png(size=(64, 64)))
    i = data.index(b"IDAT") + 12
    data[i:i + 8] = b"\xde\xad\xbe\xef\xde\xad\xbe\xef"  # damaged pixel data (its CRC no longer holds)
    return bytes(data)


def _pack_glb(gj: dict, binary: bytes) -> bytes:
    js = json.dumps(gj).encode()
    js += b" " * (-len(js) % 4)
    binary += b"\x00" * (-len(binary) % 4)
    body = struct.pack("<II", len(js), 0x4E4F534A) + js + struct.pack("<II", len(binary), 0x004E4942) + binary
    return b"glTF" + struct.pack("<II", 2, 12 + len(body)) + body


def _box_gltf(image: dict | None = None, extra_bin: bytes = b"", indices=None) -> tuple[dict, bytes]:
    """A box as (glTF JSON, BIN) with UVs; ``image``: the images[0] entry (textured material)."""
    box = trimesh.creation.box()
    pos = np.asarray(box.vertices, dtype=np.float32)
    uv = (pos[:, :2] + 0.5).astype(np.float32)
    idx = np.asarray(box.faces if indices is None else indices, dtype=np.uint16).ravel()
    b = pos.tobytes() + uv.tobytes() + idx.tobytes()
    b += b"\x00" * (-len(b) % 4)
    off = len(b)
    b += extra_bin
    gj = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
          "buffers": [{"byteLength": len(b)}],
          "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": 96},
                          {"buffer": 0, "byteOffset": 96, "byteLength": 64},
                          {"buffer": 0, "byteOffset": 160, "byteLength": 2 * len(idx)}],
          "accessors": [{"bufferView": 0, "componentType": 5126, "count": 8, "type": "VEC3",
                         "min": pos.min(0).tolist(), "max": pos.max(0).tolist()},
                        {"bufferView": 1, "componentType": 5126, "count": 8, "type": "VEC2"},
                        {"bufferView": 2, "componentType": 5123, "count": len(idx), "type": "SCALAR"}],
          "meshes": [{"primitives": [{"attributes": {"POSITION": 0, "TEXCOORD_0": 1}, "indices": 2}]}]}
    if extra_bin:
        gj["bufferViews"].append({"buffer": 0, "byteOffset": off, "byteLength": len(extra_bin)})
    if image is not None:
        gj["images"] = [image]
        gj["textures"] = [{"source": 0}]
        gj["materials"] = [{"pbrMetallicRoughness": {"baseColorTexture": {"index": 0}}}]
        gj["meshes"][0]["primitives"][0]["material"] = 0
    return gj, b


def _textured_obj(folder: Path, tex_name: str, tex: bytes) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / tex_name).write_bytes(tex)
    (folder / "m.mtl").write_text(f"newmtl m\nKd 0.8 0.8 0.8\nmap_Kd {tex_name}\n")
    text = trimesh.creation.box().export(file_type="obj", include_normals=False, include_texture=False)
    p = folder / "box.obj"
    p.write_text("mtllib m.mtl\nusemtl m\nvt 0 0\nvt 1 0\nvt 0 1\n" + text)
    return p


def _manifest(out: Path) -> dict:
    return json.loads((out / "manifest.json").read_text())


def _warnings(out: Path) -> dict[str, list[str]]:
    """``{object_id: warnings}`` as the rows carry them (every view of an object the same)."""
    from orgdata.dataset.reader import Dataset

    return {r["object_id"]: list(r["warnings"] or [])
            for r in Dataset(out).records(columns=["object_id", "warnings"])}


# --- resource bombs: refused before allocation, with the numbers ------------------------------
def _bombs(src: Path) -> None:
    # a POSITION accessor of 2^31 elements with no bufferView (zeros): 24 GiB if allocated
    gj, b = _box_gltf()
    gj["accessors"][0] = {"componentType": 5126, "count": 2 ** 31, "type": "VEC3"}
    gj["accessors"][2]["count"] = 36
    (src / "accessor_bomb.glb").write_bytes(_pack_glb(gj, b))
    # an accessor that claims more elements than its bufferView holds
    gj, b = _box_gltf()
    gj["accessors"][1]["count"] = 100000
    (src / "accessor_short.glb").write_bytes(_pack_glb(gj, b))
    # the 60000² PNG, every way a texture arrives
    bomb = _png_bomb()
    _textured_obj(src / "obj_tex", "big.png", bomb)
    gj, b = _box_gltf(image={"uri": "big.png"})
    (src / "gltf_tex").mkdir()
    (src / "gltf_tex" / "big.png").write_bytes(bomb)
    (src / "gltf_tex" / "box.gltf").write_text(json.dumps(
        {**gj, "buffers": [{"uri": "data:application/octet-stream;base64," + base64.b64encode(b).decode(),
                            "byteLength": len(b)}]}))
    gj, b = _box_gltf(image={"bufferView": 3, "mimeType": "image/png"}, extra_bin=bomb)
    (src / "glb_tex.glb").write_bytes(_pack_glb(gj, b))
    gj, b = _box_gltf(image={"uri": "data:image/png;base64," + base64.b64encode(bomb).decode()})
    (src / "datauri_tex.glb").write_bytes(_pack_glb(gj, b))


BOMB_REASONS = {
    "accessor_bomb.glb": "accessor 0 declares 2147483648 elements",
    "accessor_short.glb": "accessor 1 declares 100000 elements (800000 bytes) but bufferView 1 holds 64 bytes",
    "obj_tex/box.obj": "60000×60000 = 3600000000 px, over job.max_texture_px = 268435456",
    "gltf_tex/box.gltf": "60000×60000 = 3600000000 px",
    "glb_tex.glb": "60000×60000 = 3600000000 px",
    "datauri_tex.glb": "60000×60000 = 3600000000 px",
}


def test_resource_bombs_are_input_failures_under_a_memory_cap(tmp_path):
    """In a process capped at 2 GiB of address space (the 2³¹ accessor alone would take
    24 GiB, the PNG 10 GB), every bomb is an `input` failure naming its numbers."""
    src = tmp_path / "in"
    src.mkdir()
    _bombs(src)
    out = tmp_path / "ds"
    code = f"""
import json, resource, sys
resource.setrlimit(resource.RLIMIT_AS, (2 << 30, 2 << 30))
from orgdata.pipeline.renderers import EmbreeRenderer
from orgdata.meshes import discover_assets
from orgdata.errors import InputError
r = EmbreeRenderer()
out = {{}}
for a in discover_assets([{str(src)!r}]):
    try:
        r.load(a.source)
        out[a.object_id] = "loaded"
    except InputError as e:
        out[a.object_id] = "input: " + str(e)
    except BaseException as e:
        out[a.object_id] = "internal: " + type(e).__name__
print(json.dumps(out))
"""
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                       env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin", "OMP_NUM_THREADS": "1"})
    assert p.returncode == 0, p.stderr[-2000:]
    got = json.loads(p.stdout.strip().splitlines()[-1])
    assert set(got) == set(BOMB_REASONS)
    for oid, want in BOMB_REASONS.items():
        assert got[oid].startswith("input: ") and want in got[oid], (oid, got[oid])
    # and through a real run: input failures, exit 0, nothing rendered
    s = render_dataset([src], out, SPEC, renderer="embree", progress=False)
    m = _manifest(out)
    assert {f["object_id"]: f["class"] for f in m["failures"]} == {k: "input" for k in BOMB_REASONS}
    assert s.exit_code == 0


def _blender_run(tmp_path, build) -> Path:
    src = tmp_path / "in"
    src.mkdir()
    build(src)
    out = tmp_path / "ds"
    render_dataset([src], out, SMALL, renderer="blender", progress=False)
    return out


@pytest.mark.blender
def test_resource_bombs_never_reach_blender(tmp_path):
    out = _blender_run(tmp_path, _bombs)
    reasons = {f["object_id"]: (f["class"], f["reason"]) for f in _manifest(out)["failures"]}
    for oid, want in BOMB_REASONS.items():
        assert reasons[oid][0] == "input" and want in reasons[oid][1], (oid, reasons[oid])


def test_texture_budget_is_the_spec_key(tmp_path):
    """``job.max_texture_px`` decides; it is an execution key (no identity change)."""
    from orgdata.meshes import AssetError, prepare_input
    from orgdata.spec import EXECUTION_KEYS

    assert "job.max_texture_px" in EXECUTION_KEYS
    p = _textured_obj(tmp_path / "a", "t.png", _png(size=(64, 32)))
    (tmp_path / "t1").mkdir()
    (tmp_path / "t2").mkdir()
    assert prepare_input(p, tmp_path / "t1", Limits(max_texture_px=2048)).warnings == []
    with pytest.raises(AssetError, match=r"64×32 = 2048 px, over job.max_texture_px = 2047"):
        prepare_input(p, tmp_path / "t2", Limits(max_texture_px=2047))


# --- undecodable textures: dropped with a warning, never magenta ------------------------------
def _undecodable(src: Path) -> None:
    _textured_obj(src / "obj_corrupt", "bad.png", _corrupt_png())
    _textured_obj(src / "obj_garbage", "bad.png", b"this is not an image at all" * 10)
    gj, b = _box_gltf(image={"uri": "data:image/png;base64,!!!not-base64!!!"})
    (src / "garbage_datauri.glb").write_bytes(_pack_glb(gj, b))
    gj, b = _box_gltf(image={"bufferView": 3, "mimeType": "image/png"}, extra_bin=_corrupt_png())
    (src / "corrupt_embedded.glb").write_bytes(_pack_glb(gj, b))


UNDECODABLE = ("obj_corrupt/box.obj", "obj_garbage/box.obj", "garbage_datauri.glb", "corrupt_embedded.glb")


def _check_undecodable(out: Path) -> None:
    m = _manifest(out)
    assert objects_done(out) == sorted(UNDECODABLE), m["failures"]
    w = _warnings(out)
    for oid in UNDECODABLE:
        assert any(x.startswith("texture-undecodable: ") for x in w[oid]), (oid, w.get(oid))
        assert not any(x.startswith("texture-missing") for x in w[oid]), (oid, w[oid])
    from orgdata.dataset.format import decode_png, rgb_png_of

    for sh in m["shards"]:
        for r in pq.read_table(out / sh["file"]).to_pylist():
            assert r["untextured"] is True, r["object_id"]
            rgba = decode_png(rgb_png_of(r)).astype(int)
            obj = rgba[..., 3] > 0
            magenta = (rgba[..., 0] > 180) & (rgba[..., 1] < 80) & (rgba[..., 2] > 180) & obj
            assert obj.sum() > 20 and magenta.sum() == 0, r["object_id"]


def test_undecodable_textures_are_dropped_with_a_warning(tmp_path):
    src = tmp_path / "in"
    src.mkdir()
    _undecodable(src)
    out = tmp_path / "ds"
    render_dataset([src], out, SPEC, renderer="embree", progress=False)
    _check_undecodable(out)


@pytest.mark.blender
def test_undecodable_textures_never_render_magenta(tmp_path):
    _check_undecodable(_blender_run(tmp_path, _undecodable))


# --- indices, vertex colours ------------------------------------------------------------------
def test_out_of_range_index_is_an_input_failure(tmp_path):
    faces = np.asarray(trimesh.creation.box().faces).copy()
    faces[3, 1] = 99
    gj, b = _box_gltf(indices=faces)
    (tmp_path / "in").mkdir()
    (tmp_path / "in" / "badindex.glb").write_bytes(_pack_glb(gj, b))
    out = tmp_path / "ds"
    s = render_dataset([tmp_path / "in"], out, SPEC, renderer="embree", progress=False)
    (f,) = _manifest(out)["failures"]
    assert f["class"] == "input" and "index 99 out of range" in f["reason"] and "8 vertices" in f["reason"]
    assert s.exit_code == 0


def test_embree_importer_errors_are_input_failures(tmp_path, monkeypatch):
    """Whatever trimesh raises on a file that passed pre-flight is the file's fault."""
    from orgdata.errors import InputError
    from orgdata.pipeline import renderers

    p = tmp_path / "box.obj"
    trimesh.creation.box().export(p)

    def broken(path):
        raise IndexError("index 12 is out of bounds for axis 0 with size 8")

    monkeypatch.setattr(renderers, "_trimesh_geometry", broken)
    with pytest.raises(InputError, match="failed to import: IndexError: index 12 is out of bounds"):
        renderers.EmbreeRenderer().load(str(p))


def _obj_colored(path: Path, colors: list[str]) -> None:
    v = trimesh.creation.box().vertices
    lines = [f"v {x} {y} {z} {c}" for (x, y, z), c in zip(v, colors)]
    faces = trimesh.creation.box().faces + 1
    path.write_text("\n".join(lines + [f"f {a} {b} {c}" for a, b, c in faces]) + "\n")


def test_nan_vertex_colours_render_with_a_warning(tmp_path):
    src = tmp_path / "in"
    src.mkdir()
    _obj_colored(src / "nancolor.obj", ["0.5 nan 0.2"] + ["0.5 0.5 0.2"] * 7)
    _obj_colored(src / "bright.obj", ["2.0 0.5 -1"] + ["0.5 0.5 0.2"] * 7)
    (src / "nancoord.obj").write_text("v 0 0 0 1 1 1\nv 1 0 0 1 1 1\nv 0 nan 0 1 1 1\nf 1 2 3\n")
    out = tmp_path / "ds"
    render_dataset([src], out, SPEC, renderer="embree", progress=False)
    m = _manifest(out)
    assert objects_done(out) == ["bright.obj", "nancolor.obj"]
    (f,) = m["failures"]
    assert f["object_id"] == "nancoord.obj" and f["reason"] == "NaN/inf vertex coordinates (line 3)"
    w = _warnings(out)
    assert w["nancolor.obj"] == ["vertex-colors: 1 of 8 vertices have NaN/inf colours: vertex colours dropped"]
    assert w["bright.obj"] == ["vertex-colors: 1 of 8 vertices have colours outside [0, 1] "
                               "(range -1 to 2): clamped"]
    rows = {r["object_id"]: r for sh in m["shards"] for r in pq.read_table(out / sh["file"]).to_pylist()}
    assert rows["nancolor.obj"]["untextured"] is True  # colours dropped
    assert rows["bright.obj"]["untextured"] is False  # colours kept, clamped


# --- discovery: nothing is skipped silently ---------------------------------------------------
def _mixed_folder(src: Path) -> None:
    src.mkdir()
    _textured_obj(src, "tex.png", _png())
    (src / "box.obj").rename(src / "x.obj")
    (src / "m.mtl").rename(src / "x.mtl")
    (src / "x.obj").write_text((src / "x.obj").read_text().replace("mtllib m.mtl", "mtllib x.mtl"))
    for name in ("cube.fbx", "scene.max", "pack.rar", "README", ".DS_Store"):
        (src / name).write_bytes(b"\x00data")
    (src / ".git").mkdir()
    (src / ".git" / "HEAD").write_text("ref")
    (src / "textures").mkdir()
    (src / "textures" / "wood.jpg").write_bytes(b"jpg")
    (src / "orphans").mkdir()
    (src / "orphans" / "lonely.png").write_bytes(b"png")
    (src / "same").mkdir()
    (src / "same" / "alias.obj").symlink_to("../x.obj")  # the same file again, inside the root
    (src / "more").symlink_to("textures", target_is_directory=True)  # a folder already listed


LEFT_OUT = {
    ".DS_Store": "hidden", ".git/": "hidden", "README": "no suffix",
    "cube.fbx": "FBX needs the blender renderer", "pack.rar": "unsupported suffix .rar",
    "scene.max": "unsupported suffix .max", "tex.png": "sidecar of x.obj", "x.mtl": "sidecar of x.obj",
    "textures/wood.jpg": "sidecar of x.obj", "orphans/lonely.png": "sidecar of x.obj",
    "same/alias.obj": "same file as x.obj", "more/": "symlink to the folder textures/, listed at its own path",
}


def test_discovery_lists_every_file_left_out(tmp_path):
    from orgdata.meshes import discover, left_out_lines

    src = tmp_path / "in"
    _mixed_folder(src)
    d = discover([src], renderer="embree")
    assert [a.object_id for a in d.assets] == ["x.obj"]
    assert {x.path: x.reason for x in d.left_out} == LEFT_OUT
    lines = left_out_lines(d.left_out)
    assert ".fbx: 1 file, FBX needs the blender renderer (cube.fbx)" in lines
    # the Blender renderer reads FBX: an object (a bad one here, failed as input when rendered)
    assert "cube.fbx" in [a.object_id for a in discover([src], renderer="blender").assets]
    assert ".png: 2 files, sidecar of x.obj (orphans/lonely.png, tex.png)" in lines


def test_a_sidecar_belongs_to_the_mesh_that_names_it(tmp_path):
    """spot.obj reads cow.mtl (mtllib), which reads cow_texture.png (map_Kd): both are spot.obj's,
    not the first mesh of the folder's."""
    from orgdata.meshes import discover, left_out_lines

    src = tmp_path / "in"
    src.mkdir()
    tri = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"
    (src / "spot.obj").write_text("# spot\nmtllib cow.mtl\nusemtl m\n" + tri)
    (src / "apple.obj").write_text(tri)
    (src / "BoxTextured.obj").write_text(tri)
    (src / "cow.mtl").write_text("newmtl m\nKd 1 1 1\nmap_Kd -s 1 1 1 cow_texture.png\n")
    (src / "cow_texture.png").write_bytes(b"png")
    (src / "apple.png").write_bytes(b"png")
    d = discover([src], renderer="embree")
    got = {x.path: x.reason for x in d.left_out}
    assert got == {"cow.mtl": "sidecar of spot.obj", "cow_texture.png": "sidecar of spot.obj",
                   "apple.png": "sidecar of apple.obj"}
    assert ".mtl: 1 file, sidecar of spot.obj (cow.mtl)" in left_out_lines(d.left_out)


def test_plan_and_summary_list_files_left_out(tmp_path):
    src = tmp_path / "in"
    _mixed_folder(src)
    r = CliRunner().invoke(main, ["plan", str(src), "--out", str(tmp_path / "p"), "--spec", "test",
                                  "--renderer", "embree"])
    assert r.exit_code == 0, r.output
    assert "left out (not objects): 12 files" in r.output
    assert ".fbx: 1 file, FBX needs the blender renderer (cube.fbx)" in r.output
    assert ".rar: 1 file, unsupported suffix .rar (pack.rar)" in r.output
    out = tmp_path / "ds"
    r = CliRunner().invoke(main, ["render", str(src), "--out", str(out), "--spec", "test", "--views", "1",
                                  "--renderer", "embree", "--quiet"])
    assert r.exit_code == 0, r.output
    assert "left out (not objects): 12 files, listed in left_out.json" in r.output
    assert ".max: 1 file, unsupported suffix .max (scene.max)" in r.output
    m = _manifest(out)
    assert {x["path"]: x["reason"] for x in json.loads((out / "left_out.json").read_text())} == LEFT_OUT
    assert m["left_out_count"] == len(LEFT_OUT) and "left_out" not in m  # counted, listed aside
    assert objects_done(out) == ["x.obj"]


def test_folder_without_meshes_says_what_it_holds(tmp_path):
    src = tmp_path / "in"
    src.mkdir()
    (src / "cube.fbx").write_bytes(b"fbx")
    (src / "notes.txt").write_text("x")
    r = CliRunner().invoke(main, ["render", str(src), "--out", str(tmp_path / "o"), "--renderer", "embree"])
    assert r.exit_code == 2
    assert "left out:" in r.output and ".fbx: 1 file, FBX needs the blender renderer (cube.fbx)" in r.output


def test_unsupported_file_given_by_name_is_a_usage_error(tmp_path):
    from orgdata.meshes import SUPPORTED_SUFFIXES

    p = tmp_path / "cube.xyz"
    p.write_bytes(b"x")
    r = CliRunner().invoke(main, ["render", str(p), "--out", str(tmp_path / "o"), "--renderer", "embree"])
    assert r.exit_code == 2
    assert "unsupported suffix .xyz" in r.output and ", ".join(SUPPORTED_SUFFIXES) in r.output
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("name", ["cube.fbx", "anim.abc"])
def test_blender_only_file_given_by_name_with_embree_is_a_usage_error(tmp_path, name):
    p = tmp_path / name
    p.write_bytes(b"x")
    for cmd in ("render", "plan"):
        r = CliRunner().invoke(main, [cmd, str(p), "--out", str(tmp_path / "o"), "--renderer", "embree"])
        assert r.exit_code == 2, r.output
        assert f"{p}: {'FBX' if name.endswith('fbx') else 'Alembic'} needs the blender renderer" in r.output
        assert ".obj" in r.output and ".fbx, " not in r.output  # what embree reads instead
        assert not (tmp_path / "o").exists()


def test_symlinks_follow_one_rule(tmp_path):
    """A symlink (mesh or folder) is followed when its target stays inside the input root."""
    from orgdata.meshes import discover

    outside = tmp_path / "outside"
    outside.mkdir()
    trimesh.creation.box().export(outside / "o.obj")
    src = tmp_path / "in"
    (src / "real").mkdir(parents=True)
    trimesh.creation.box().export(src / "real" / "a.obj")
    (src / "linked").symlink_to("real", target_is_directory=True)
    (src / "out_dir").symlink_to(outside, target_is_directory=True)
    (src / "out_mesh.obj").symlink_to(outside / "o.obj")
    (src / "loop").symlink_to(".", target_is_directory=True)
    (src / "broken.obj").symlink_to("nowhere.obj")
    # a mesh name linked to a content-addressed blob inside the root (a download cache)
    (src / "blobs").mkdir()
    trimesh.creation.box().export(src / "blobs" / "9f2c", file_type="obj")
    (src / "chair.obj").symlink_to("blobs/9f2c")
    (src / "real" / "again.obj").symlink_to("a.obj")
    d = discover([src])
    assert [(a.object_id, a.source) for a in d.assets] == [("chair.obj", str(src / "chair.obj")),
                                                           ("real/a.obj", str(src / "real" / "a.obj"))]
    assert {x.path: x.reason for x in d.left_out} == {
        "blobs/9f2c": "same file as chair.obj", "broken.obj": "broken symlink",
        "linked/": "symlink to the folder real/, listed at its own path",
        "loop/": "symlink to the folder ./, listed at its own path",
        "out_dir": "symlink to outside the input folder", "out_mesh.obj": "symlink to outside the input folder",
        "real/again.obj": "same file as real/a.obj"}
    from orgdata.pipeline.renderers import EmbreeRenderer

    assert len(EmbreeRenderer().load(d.assets[0].source).triangles) == 12  # chair.obj -> blobs/9f2c


def test_registry_is_the_one_suffix_list():
    from orgdata.meshes import FORMATS, SUPPORTED_SUFFIXES, format_of

    assert SUPPORTED_SUFFIXES[:5] == (".obj", ".glb", ".gltf", ".ply", ".stl")
    assert {".usd", ".usda", ".usdc", ".usdz", ".blend"} <= set(SUPPORTED_SUFFIXES)
    assert {"obj", "gltf", "ply", "stl", "usd", "blend"} <= {f.kind for f in FORMATS.values()}
    assert {".dae", ".3mf", ".off", ".zip"} <= set(SUPPORTED_SUFFIXES)
    assert {"obj", "gltf", "ply", "stl", "archive"} <= {f.kind for f in FORMATS.values()}
    # converted in pre-flight: imported as the glTF they become
    assert {format_of(f"x{s}").kind for s in (".dae", ".3mf", ".off")} == {"gltf"}
    assert {".fbx", ".abc"} <= set(SUPPORTED_SUFFIXES)
    assert {"obj", "gltf", "ply", "stl", "fbx", "abc"} <= {f.kind for f in FORMATS.values()}
    assert format_of("A.GLB").kind == "gltf" and format_of("X.FBX").kind == "fbx" and format_of("x.xyz") is None
    assert format_of("x.gltf").up_axis(Path("x.gltf")) == "y" and format_of("x.obj").up_axis(Path("x.obj")) is None
    # no other suffix tuple in the package
    hits = [p for p in (REPO / "orgdata").rglob("*.py")
            if '(".obj", ".glb"' in p.read_text() and p.name != "formats.py"]
    assert hits == []


def test_seam_imports_nothing_above_it():
    """orgdata.meshes sits below pipeline and blender: importing it loads neither, nor bpy."""
    code = ("import sys, orgdata.meshes; print(sorted(m for m in sys.modules if m == 'bpy' or "
            "m.startswith(('orgdata.pipeline', 'orgdata.blender', 'orgdata.tools', 'orgdata.cli'))))")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                       env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"})
    assert p.returncode == 0 and p.stdout.strip() == "[]", p.stdout + p.stderr


@pytest.mark.parametrize("mutate,reason", [
    (lambda gj: gj.update(meshes={"a": 1}), "'meshes' is not a list of objects"),
    (lambda gj: gj["accessors"][0].update(componentType=7), "componentType 7 is not a glTF component type"),
    (lambda gj: gj["bufferViews"][0].update(byteLength=10 ** 9), "bufferView 0 ends at byte 1000000000"),
    (lambda gj: gj["meshes"][0]["primitives"][0]["attributes"].update(POSITION=42), "POSITION accessor 42 does not exist"),
    (None, "nested too deeply"),
], ids=["meshes-type", "component-type", "view-past-buffer", "no-accessor", "deep-json"])
def test_hostile_gltf_structure_is_an_input_failure(tmp_path, mutate, reason):
    from orgdata.meshes import AssetError, prepare_input

    gj, b = _box_gltf()
    if mutate is None:  # JSON nested deeper than Python's parser recurses
        p = tmp_path / "deep.gltf"
        text = json.dumps({**gj, "buffers": [{"uri": "b.bin", "byteLength": len(b)}]})
        p.write_text(text[:-1] + ', "extras": ' + "[" * 100000 + "]" * 100000 + "}")
        (tmp_path / "b.bin").write_bytes(b)
    else:
        mutate(gj)
        p = tmp_path / "bad.glb"
        p.write_bytes(_pack_glb(gj, b))
    (tmp_path / "t").mkdir()
    with pytest.raises(AssetError, match=reason):
        prepare_input(p, tmp_path / "t")


def test_extension_uris_are_removed_and_extras_kept(tmp_path):
    """A ``uri`` anywhere else in the JSON (an extension an importer might follow) is removed
    with a warning; ``extras`` (application data) are left alone."""
    from orgdata.meshes import prepare_input
    from orgdata.meshes.gltf import read_glb

    gj, b = _box_gltf()
    gj["asset"]["extras"] = {"uri": "https://example.org/model"}
    gj["extensions"] = {"KHR_audio": {"sources": [{"uri": "/etc/passwd"}]}}
    (tmp_path / "a.glb").write_bytes(_pack_glb(gj, b))
    (tmp_path / "t").mkdir()
    prep = prepare_input(tmp_path / "a.glb", tmp_path / "t")
    assert prep.warnings == ["reference-outside: glTF.extensions.KHR_audio.sources[0] uri /etc/passwd "
                             "not followed (not a buffer or image reference)"]
    out = read_glb(prep.import_path, prep.import_path.read_bytes())[0]
    assert "uri" not in out["extensions"]["KHR_audio"]["sources"][0]
    assert out["asset"]["extras"] == {"uri": "https://example.org/model"}


@pytest.mark.parametrize("encoding", ["ascii", "binary"])
def test_ply_float_colours_nan_dropped_out_of_range_clamped(tmp_path, encoding):
    """A PLY with float vertex colours: NaN drops them, values outside [0, 1] are clamped; the
    mesh renders either way (its coordinates are fine)."""
    from orgdata.pipeline.renderers import EmbreeRenderer

    box = trimesh.creation.box()
    v = np.asarray(box.vertices, dtype=np.float32)
    kinds = {"nan": np.float32([np.nan, 0.5, 0.5]), "bright": np.float32([1.5, -0.25, 0.5])}
    for name, first in kinds.items():
        col = np.full((8, 3), 0.5, dtype=np.float32)
        col[0] = first
        head = (f"ply\nformat {'ascii' if encoding == 'ascii' else 'binary_little_endian'} 1.0\n"
                "element vertex 8\nproperty float x\nproperty float y\nproperty float z\n"
                "property float red\nproperty float green\nproperty float blue\n"
                "element face 12\nproperty list uchar int vertex_indices\nend_header\n").encode()
        if encoding == "ascii":
            body = "".join(" ".join(f"{x:g}" for x in (*p, *c)) + "\n" for p, c in zip(v, col))
            body += "".join(f"3 {a} {b} {c}\n" for a, b, c in box.faces)
            data = head + body.encode()
        else:
            vert = np.concatenate([v, col], axis=1).astype("<f4").tobytes()
            faces = b"".join(struct.pack("<Biii", 3, *map(int, f)) for f in box.faces)
            data = head + vert + faces
        (tmp_path / f"{name}.ply").write_bytes(data)
    r = EmbreeRenderer()
    nan = r.load(str(tmp_path / "nan.ply"))
    assert nan.warnings == ["vertex-colors: 1 of 8 vertices have NaN/inf colours: vertex colours dropped"]
    assert len(nan.triangles) == 12 and nan.untextured
    bright = r.load(str(tmp_path / "bright.ply"))
    assert bright.warnings == ["vertex-colors: 1 of 8 vertices have colours outside [0, 1] "
                               "(range -0.25 to 1.5): clamped"]
    assert len(bright.triangles) == 12 and not bright.untextured
    assert np.isfinite(r._colors).all() and r._colors.max() <= 1.0


def test_meshes_package_has_no_import_cycle():
    """Each format module exports its registry entries and the registry imports them, never the
    other way round: the import graph of orgdata.meshes (module-level and in-function imports,
    read with ast) has no cycle."""
    import ast

    pkg = REPO / "orgdata" / "meshes"
    mods = {p.stem for p in pkg.glob("*.py")}
    graph = {}
    for p in pkg.glob("*.py"):
        deps = set()
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level == 1:
                if node.module:
                    deps.add(node.module.split(".")[0])
                else:
                    deps |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and (node.module or "").startswith("orgdata.meshes."):
                deps.add(node.module.split(".")[2])
        graph[p.stem] = {d for d in deps if d in mods and d != p.stem}
    assert graph["formats"] >= {"archive", "obj", "gltf", "threemf"}  # the registry collects the entries
    state: dict[str, int] = {}

    def visit(m, path):
        state[m] = 1
        for d in sorted(graph[m]):
            assert state.get(d) != 1, f"import cycle: {' -> '.join(path + [m, d])}"
            if d not in state:
                visit(d, path + [m])
        state[m] = 2

    for m in sorted(graph):
        if m not in state and m != "__init__":
            visit(m, [])


@pytest.mark.blender
def test_every_registry_kind_has_its_importer_and_no_other_guess():
    """The Blender importer table covers every kind the registry gives the blender renderer (a
    converted format's is glTF; a container's is its member's); a kind it lacks is an explicit
    error, never the STL importer."""
    pytest.importorskip("bpy")
    from orgdata.blender import importing
    from orgdata.meshes import FORMATS, AssetError, PreparedInput

    kinds = {f.kind for f in FORMATS.values() if "blender" in f.renderers and f.container is None}
    assert kinds == set(importing.IMPORTERS)
    with pytest.raises(AssetError, match=r"no Blender importer for '\.xyz' files \(registry kind 'xyz'\)"):
        importing._import(PreparedInput(Path("a.xyz"), Path("a.xyz"), "xyz"))


def test_a_reader_bug_is_not_an_unknown_count(monkeypatch, tmp_path):
    """triangle_lower_bound answers None for a file its reader cannot parse, but a bug in the
    reader (AttributeError, TypeError) surfaces: swallowed, it would turn the triangle budget off."""
    import dataclasses

    from orgdata.meshes import formats, preflight

    p = tmp_path / "a.stl"
    p.write_bytes(b"solid x\nendsolid x\n")
    assert preflight.triangle_lower_bound(p) == 0
    (tmp_path / "b.glb").write_bytes(b"glTF junk")
    assert preflight.triangle_lower_bound(tmp_path / "b.glb") is None  # a parse error: unknown

    def buggy(path):
        return None.count  # a reader bug

    monkeypatch.setitem(formats.FORMATS, ".stl", dataclasses.replace(formats.FORMATS[".stl"], triangles=buggy))
    with pytest.raises(AttributeError):
        preflight.triangle_lower_bound(p)
    with pytest.raises(AttributeError):
        preflight.prepare_input(p, tmp_path / "imp", Limits(max_triangles=10))


def test_gltf_triangle_count_of_odd_shapes_is_a_number(tmp_path):
    """A hostile glTF's odd JSON shapes (meshes that are not objects, a string count) read as
    no triangles, not as a reader error."""
    from orgdata.meshes.gltf import gltf_triangles

    p = tmp_path / "x.gltf"
    p.write_text(json.dumps({"asset": {"version": "2.0"}, "meshes": [1, {"primitives": [2, {"attributes": 3}]},
                             {"primitives": [{"indices": 0}]}], "accessors": [{"count": "9"}]}))
    assert gltf_triangles(p) == 0


def test_udim_tile_sets_are_followed_tile_by_tile(tmp_path):
    """A tile-set path (``tex.<UDIM>.png``) names every tile file beside it inside the folder;
    the import folder gets them under one prefix, and its pattern names the copies."""
    from orgdata.meshes.refs import ImportDir, resolve_tile_set

    asset = tmp_path / "asset"
    (asset / "t").mkdir(parents=True)
    for n in (1001, 1002, 1011):
        (asset / "t" / f"tex.{n}.png").write_bytes(b"png")
    (asset / "t" / "tex.9999.png").write_bytes(b"not a UDIM tile")
    (tmp_path / "tex.1003.png").write_bytes(b"outside")
    tiles, ref = resolve_tile_set(asset, "t/tex.<UDIM>.png")
    assert [t for t, _ in tiles] == ["1001", "1002", "1011"] and ref.target is not None
    imp = ImportDir(tmp_path / "imp")
    imp.root.mkdir()
    name = imp.tile_set(tiles, "tex.<UDIM>.png")
    assert name.endswith("tex.<UDIM>.png")
    assert sorted(p.name for p in imp.root.iterdir()) == [name.replace("<UDIM>", str(n)) for n in (1001, 1002, 1011)]
    assert resolve_tile_set(asset, "../tex.<UDIM>.png")[1].problem == "outside"
    assert resolve_tile_set(asset, "t/none.<UDIM>.png")[1].problem == "missing"
