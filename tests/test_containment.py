"""Nothing outside an asset's folder is read, by any importer, for any reference.

A canary folder outside the input root holds a PNG, a glTF buffer, an MTL and a mesh with
unique bytes. Objects reference them every way a file can (glTF buffers of a non-POSITION
attribute and images by absolute path, ``file://``, percent-encoded ``..``, a Windows path and
a symlink; OBJ ``mtllib`` and MTL ``map_*`` with options; a PLY ``TextureFile``), and the input
root holds a mesh symlink and a folder symlink pointing into the canary folder. inotify watches
the canary folder while real render runs go (both renderers): no process may open anything in
it. Each object is an ``input`` failure or renders with a ``reference-outside:`` warning, the
rows carry no canary bytes, and a second run with other canary contents writes identical rows.
"""
from __future__ import annotations

import ctypes
import dataclasses
import json
import os
import struct
from pathlib import Path

import numpy as np
import pytest
from _shards import shard_rows
import trimesh

from orgdata.dataset.records import read_left_out
from orgdata.pipeline.run import render_dataset
from orgdata.spec import load_spec
from orgdata.dataset.records import objects_done

SPEC = load_spec("test").with_overrides(views=1)
MARKER = b"ORGDATA-CANARY-7f3c9e21"

_IN_ACCESS, _IN_OPEN = 0x1, 0x20


class _OpenWatch:
    """inotify on a folder: every open/read of a file in it, by any process."""

    def __init__(self, folder: Path):
        self.libc = ctypes.CDLL(None, use_errno=True)
        self.fd = self.libc.inotify_init1(os.O_NONBLOCK)
        assert self.fd >= 0
        assert self.libc.inotify_add_watch(self.fd, str(folder).encode(), _IN_OPEN | _IN_ACCESS) >= 0

    def events(self) -> list[str]:
        out = []
        while True:
            try:
                buf = os.read(self.fd, 65536)
            except BlockingIOError:
                return out
            i = 0
            while i < len(buf):
                _, mask, _, n = struct.unpack_from("iIII", buf, i)
                name = buf[i + 16: i + 16 + n].rstrip(b"\0").decode()
                out.append(f"{'open' if mask & _IN_OPEN else 'read'} {name or '.'}")
                i += 16 + n

    def close(self):
        os.close(self.fd)


def _png(path: Path, rgb) -> None:
    from PIL import Image
    from PIL.PngImagePlugin import PngInfo

    info = PngInfo()
    info.add_text("canary", MARKER.decode())
    Image.new("RGB", (8, 8), rgb).save(path, pnginfo=info)


def _write_canaries(outside: Path, rgb) -> None:
    """Canary files: unique bytes (MARKER) and a colour that would show in the render."""
    outside.mkdir(exist_ok=True)
    _png(outside / "canary.png", rgb)
    col = np.tile(np.array([*rgb, 255], dtype=np.float32) / 255, (8, 1))
    (outside / "canary.bin").write_bytes(col.tobytes() + MARKER)
    (outside / "canary.mtl").write_text(f"newmtl m\nKd {rgb[0] / 255} {rgb[1] / 255} {rgb[2] / 255}\n"
                                        f"map_Kd canary.png\n# {MARKER.decode()}\n")
    trimesh.creation.box().export(outside / "box.obj")


def _gltf(folder: Path, color_uri: str | None = None, image_uri: str | None = None) -> None:
    """A box .gltf: geometry in its own folder (geom.bin); optionally COLOR_0 from
    ``color_uri`` and a base-colour texture from ``image_uri``."""
    folder.mkdir(parents=True, exist_ok=True)
    box = trimesh.creation.box()
    pos = np.asarray(box.vertices, dtype=np.float32)
    uv = (pos[:, :2] + 0.5).astype(np.float32)
    idx = np.asarray(box.faces, dtype=np.uint16).ravel()
    geom = pos.tobytes() + uv.tobytes() + idx.tobytes()
    (folder / "geom.bin").write_bytes(geom)
    gj = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
          "buffers": [{"uri": "geom.bin", "byteLength": len(geom)}],
          "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": 96},
                          {"buffer": 0, "byteOffset": 96, "byteLength": 64},
                          {"buffer": 0, "byteOffset": 160, "byteLength": 72}],
          "accessors": [{"bufferView": 0, "componentType": 5126, "count": 8, "type": "VEC3",
                         "min": pos.min(0).tolist(), "max": pos.max(0).tolist()},
                        {"bufferView": 1, "componentType": 5126, "count": 8, "type": "VEC2"},
                        {"bufferView": 2, "componentType": 5123, "count": 36, "type": "SCALAR"}],
          "meshes": [{"primitives": [{"attributes": {"POSITION": 0, "TEXCOORD_0": 1}, "indices": 2}]}]}
    prim = gj["meshes"][0]["primitives"][0]
    if color_uri is not None:
        gj["buffers"].append({"uri": color_uri, "byteLength": 128})
        gj["bufferViews"].append({"buffer": 1, "byteOffset": 0, "byteLength": 128})
        gj["accessors"].append({"bufferView": 3, "componentType": 5126, "count": 8, "type": "VEC4"})
        prim["attributes"]["COLOR_0"] = 3
    if image_uri is not None:
        gj["images"] = [{"uri": image_uri}]
        gj["textures"] = [{"source": 0}]
        gj["materials"] = [{"pbrMetallicRoughness": {"baseColorTexture": {"index": 0}}}]
        prim["material"] = 0
    (folder / "box.gltf").write_text(json.dumps(gj))


def _obj(folder: Path, mtllib: str, mtl_text: str | None = None) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    text = trimesh.creation.box().export(file_type="obj", include_normals=False, include_texture=False)
    (folder / "box.obj").write_text(f"mtllib {mtllib}\nusemtl m\nvt 0 0\nvt 1 0\nvt 0 1\n" + text)
    if mtl_text is not None:
        (folder / "box.mtl").write_text(mtl_text)


#: object id → expected outcome ("input" failure or "warn": rendered with a reference-outside warning)
EXPECTED = {
    "gltf_color_abs/box.gltf": "input", "gltf_color_file/box.gltf": "input",
    "gltf_color_dotdot/box.gltf": "input", "gltf_color_pct/box.gltf": "input",
    "gltf_image_abs/box.gltf": "warn", "gltf_image_file/box.gltf": "warn",
    "gltf_image_dotdot/box.gltf": "warn", "gltf_image_pct/box.gltf": "warn",
    "gltf_image_win/box.gltf": "warn", "gltf_image_link/box.gltf": "warn",
    "obj_mtllib_abs/box.obj": "warn", "obj_mtllib_dotdot/box.obj": "warn",
    "obj_map_abs/box.obj": "warn", "obj_map_dotdot/box.obj": "warn", "obj_map_link/box.obj": "warn",
    "ply_texture/box.ply": "warn",
    # references that stay inside: followed, no warning
    "gltf_inside_link/box.gltf": "ok", "obj_inside/box.obj": "ok",
}


@pytest.fixture
def hostile(tmp_path):
    """(input root, canary folder)."""
    outside = tmp_path / "outside"
    _write_canaries(outside, (0, 255, 0))
    src = tmp_path / "in"
    c = outside.resolve()
    bin_abs, png_abs = c / "canary.bin", c / "canary.png"
    _gltf(src / "gltf_color_abs", color_uri=str(bin_abs))
    _gltf(src / "gltf_color_file", color_uri=bin_abs.as_uri())
    _gltf(src / "gltf_color_dotdot", color_uri="../../outside/canary.bin")
    _gltf(src / "gltf_color_pct", color_uri="%2E%2E/%2e%2e/outside/canary.bin")
    _gltf(src / "gltf_image_abs", image_uri=str(png_abs))
    _gltf(src / "gltf_image_file", image_uri=png_abs.as_uri())
    _gltf(src / "gltf_image_dotdot", image_uri="../../outside/canary.png")
    _gltf(src / "gltf_image_pct", image_uri="..%2F..%2Foutside%2Fcanary.png")
    _gltf(src / "gltf_image_win", image_uri="C:\\Users\\x\\..\\..\\outside\\canary.png")
    _gltf(src / "gltf_image_link", image_uri="tex.png")
    (src / "gltf_image_link" / "tex.png").symlink_to(png_abs)
    _obj(src / "obj_mtllib_abs", str(c / "canary.mtl"))
    _obj(src / "obj_mtllib_dotdot", "../../outside/canary.mtl")
    _obj(src / "obj_map_abs", "box.mtl", f"newmtl m\nKd 0.8 0.8 0.8\nmap_Kd -o 0 0 0 -s 1 1 1 {png_abs}\n")
    _obj(src / "obj_map_dotdot", "box.mtl", "newmtl m\nKd 0.8 0.8 0.8\n"
         "map_Kd -bm 1.0 -clamp on ../../outside/canary.png\nbump -imfchan l ../../outside/canary.png\n")
    _obj(src / "obj_map_link", "box.mtl", "newmtl m\nKd 0.8 0.8 0.8\nmap_Kd tex.png\n")
    (src / "obj_map_link" / "tex.png").symlink_to(png_abs)
    (src / "ply_texture").mkdir()
    ply = trimesh.creation.box().export(file_type="ply", encoding="ascii").decode()
    (src / "ply_texture" / "box.ply").write_text(
        ply.replace("format ascii 1.0\n", "format ascii 1.0\ncomment TextureFile ../../outside/canary.png\n", 1))
    # inside references (a symlink that stays in the folder is followed)
    _gltf(src / "gltf_inside_link", image_uri="tex.png")
    _png(src / "gltf_inside_link" / "real.png", (200, 120, 40))
    (src / "gltf_inside_link" / "tex.png").symlink_to("real.png")
    _obj(src / "obj_inside", "box.mtl", "newmtl m\nKd 0.8 0.8 0.8\nmap_Kd sub/t.png\n")
    (src / "obj_inside" / "sub").mkdir()
    _png(src / "obj_inside" / "sub" / "t.png", (40, 120, 200))
    # discovery: a mesh symlink and a folder symlink out of the input root
    (src / "link_mesh.obj").symlink_to(c / "box.obj")
    (src / "link_dir").symlink_to(c, target_is_directory=True)
    return src, outside


def check_canary_run(out: Path, events: list[str], expected: dict[str, str], input_reason) -> tuple[dict, dict]:
    """The outcome of a render of hostile inputs: nothing in the canary folder was opened
    (``events``), each object of ``expected`` ended as it says (``input``: an input failure whose
    reason ``input_reason(reason)`` accepts; ``warn``: rendered untextured with a
    ``reference-outside:`` warning; ``ok``: rendered textured, no warning), and no canary byte is
    in any row value. Returns (manifest, rows)."""
    assert events == [], f"files in the canary folder were opened: {events}"
    m = json.loads((out / "manifest.json").read_text())
    failures = {f["object_id"]: f for f in m["failures"]}
    rows = shard_rows(out)
    warns = {oid: list(r["warnings"] or []) for (oid, _), r in rows.items()}
    assert set(failures) | set(objects_done(out)) == set(expected), (failures, objects_done(out))
    for oid, want in expected.items():
        if want == "input":
            assert failures[oid]["class"] == "input", failures[oid]
            assert input_reason(failures[oid]["reason"]), failures[oid]
            continue
        if want == "warn":
            assert oid in objects_done(out), failures.get(oid)
            assert any(w.startswith("reference-outside: ") for w in warns.get(oid, [])), (oid, warns.get(oid))
        else:
            assert oid in objects_done(out) and not warns.get(oid), (oid, failures.get(oid), warns.get(oid))
        # followed references texture the object; refused ones leave it untextured (never magenta)
        assert rows[(oid, 0)]["untextured"] is (want == "warn"), oid
    for r in rows.values():
        for v in r.values():
            if isinstance(v, (bytes, str)):
                assert MARKER not in (v if isinstance(v, bytes) else v.encode())
    return m, rows


def _check_run(out: Path, src: Path, events: list[str]) -> dict:
    m, rows = check_canary_run(out, events, EXPECTED, lambda reason: "outside the asset folder" in reason)
    # the symlinks out of the input root were not followed, and the manifest says so
    left = {x["path"]: x["reason"] for x in read_left_out(out, m)}
    assert left["link_mesh.obj"] == left["link_dir"] == "symlink to outside the input folder"
    for p in out.rglob("*"):
        if p.is_file():
            assert MARKER not in p.read_bytes(), p
    return rows


def test_canary_never_read_embree(hostile, tmp_path):
    src, outside = hostile
    watch = _OpenWatch(outside)
    try:
        out = tmp_path / "ds"
        s = render_dataset([src], out, SPEC, seed=0, workers=1, renderer="embree", progress=False)
        rows = _check_run(out, src, watch.events())
        assert s.exit_code == 0
        # other canary contents at the same paths: identical rows (they cannot have mattered)
        _write_canaries(outside, (255, 0, 0))
        watch.events()
        out2 = tmp_path / "ds2"
        render_dataset([src], out2, SPEC, seed=0, workers=1, renderer="embree", progress=False)
        rows2 = _check_run(out2, src, watch.events())
    finally:
        watch.close()
    assert rows.keys() == rows2.keys()
    for k in rows:
        assert rows[k]["rgb_png"] == rows2[k]["rgb_png"], k
        assert rows[k]["labels_exr"] == rows2[k]["labels_exr"], k


@pytest.mark.blender
def test_canary_never_read_blender(hostile, tmp_path):
    src, outside = hostile
    spec = dataclasses.replace(SPEC, image=dataclasses.replace(SPEC.image, width=32, height=32))
    watch = _OpenWatch(outside)
    try:
        out = tmp_path / "ds"
        s = render_dataset([src], out, spec, seed=0, workers=1, renderer="blender", progress=False)
        _check_run(out, src, watch.events())
    finally:
        watch.close()
    assert s.exit_code == 0
