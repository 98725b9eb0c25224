"""``job.texture_max_side_px``: textures larger than the render can show are imported as a
downscaled copy (OBJ/MTL maps, PLY TextureFile, glTF files, GLB bufferViews, data URIs), with a
``texture-downscaled`` warning on the rows; the RGB stays close to the full-size render; off (the
default) changes nothing; the pixel budget still refuses a bomb before anything is decoded."""
from __future__ import annotations

import base64
import dataclasses
import hashlib
import io
import json
import struct
import zlib
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from PIL import Image

from orgdata.errors import warning_kind
from orgdata.meshes import AssetError, Limits, prepare_input
from orgdata.spec import ADDED_KEYS, EXECUTION_KEYS, load_spec, spec_diff

SPEC = load_spec("test").with_overrides(views=1)
SIDE = 2048
QUAD_OBJ = ("v -0.5 0 0\nv 0.5 0 0\nv 0.5 1 0\nv -0.5 1 0\n"
            "vt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nusemtl m\nf 1/1 2/2 3/3 4/4\n")


def _pattern(side: int = SIDE, alpha: bool = True) -> Image.Image:
    """A known pattern: a 4×4 checker of saturated colours (cells side/4) over a diagonal
    gradient, alpha a horizontal ramp 64..255."""
    y, x = np.indices((side, side))
    cell = (x // (side // 4) + y // (side // 4)) % 2
    r = np.where(cell, 230, 30)
    g = (x + y) * 255 // (2 * side - 2)
    b = np.where(cell, 40, 210)
    rgb = np.dstack([r, g, b]).astype(np.uint8)
    if not alpha:
        return Image.fromarray(rgb, "RGB")
    a = (64 + x * 191 // (side - 1)).astype(np.uint8)
    return Image.fromarray(np.dstack([rgb, a]), "RGBA")


def _png(im: Image.Image) -> bytes:
    buf = io.BytesIO()
    im.save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def _quad(folder: Path, name: str = "quad", texture: bytes | None = None) -> Path:
    """A standing 1×1 quad (OBJ, Y-up) whose MTL maps ``{name}.png`` on it (Kd and d)."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / f"{name}.png").write_bytes(texture if texture is not None else _png(_pattern(alpha=False)))
    (folder / f"{name}.mtl").write_text(f"newmtl m\nKd 1 1 1\nmap_Kd {name}.png\n")
    p = folder / f"{name}.obj"
    p.write_text(f"mtllib {name}.mtl\n" + QUAD_OBJ)
    return p


def _prep(path: Path, tmp: Path, limits: Limits | None = None):
    tmp.mkdir()
    return prepare_input(path, tmp, limits)


def _images(folder: Path) -> dict[str, Image.Image]:
    out = {}
    for f in folder.iterdir():
        if f.suffix.lower() in (".png", ".jpg"):
            with Image.open(f) as im:
                im.load()
                out[f.name] = im.copy()
    return out


# --- pre-flight, every format -----------------------------------------------------------------

def test_obj_texture_is_downscaled_with_alpha_and_one_warning(tmp_path):
    src = _png(_pattern())
    p = _quad(tmp_path / "a", texture=src)
    (tmp_path / "a" / "quad.mtl").write_text("newmtl m\nmap_Kd quad.png\nmap_d quad.png\n")  # one file, two maps
    off = _prep(p, tmp_path / "off")
    assert off.warnings == []
    [full] = [f for f in (tmp_path / "off").iterdir() if f.suffix == ".png"]
    assert full.read_bytes() == src  # off: the file itself (a link or a copy), untouched

    prep = _prep(p, tmp_path / "on", Limits(texture_max_side_px=256))
    assert prep.warnings == ["texture-downscaled: quad.png (map_Kd) downscaled from 2048×2048 to 256×256 "
                             "(job.texture_max_side_px = 256)"]
    [(name, im)] = _images(tmp_path / "on").items()
    assert im.size == (256, 256) and im.mode == "RGBA"
    mtl = next(f for f in (tmp_path / "on").iterdir() if f.suffix == ".mtl").read_text()
    assert mtl.count(name) == 2  # both maps name the one downscaled copy
    # independent reference: a box average of the original over 8×8 blocks
    ref = np.asarray(_pattern(), dtype=float).reshape(256, 8, 256, 8, 4).mean(axis=(1, 3))
    got = np.asarray(im, dtype=float)
    inner = (slice(2, -2), slice(2, -2))  # Lanczos rings at the cell edges only
    assert np.abs(got - ref)[inner].mean() < 4.0
    assert abs(got[..., 3].mean() - ref[..., 3].mean()) < 1.0  # alpha kept


def test_no_downscale_when_the_texture_is_within_the_side(tmp_path):
    p = _quad(tmp_path / "a", texture=_png(_pattern(64)))
    prep = _prep(p, tmp_path / "t", Limits(texture_max_side_px=64))
    assert prep.warnings == [] and [im.size for im in _images(tmp_path / "t").values()] == [(64, 64)]


def test_aspect_kept_and_jpeg_stays_jpeg(tmp_path):
    buf = io.BytesIO()
    _pattern(SIDE, alpha=False).crop((0, 0, 2048, 512)).save(buf, format="JPEG", quality=90)
    p = _quad(tmp_path / "a", texture=buf.getvalue())
    prep = _prep(p, tmp_path / "t", Limits(texture_max_side_px=300))
    assert "from 2048×512 to 300×75" in prep.warnings[0]
    [(name, im)] = _images(tmp_path / "t").items()
    assert name.endswith(".jpg") and im.size == (300, 75)
    assert (tmp_path / "t" / name).read_bytes()[:2] == b"\xff\xd8"  # a JPEG


def test_ply_texture_file_is_downscaled(tmp_path):
    d = tmp_path / "a"
    d.mkdir()
    (d / "t.png").write_bytes(_png(_pattern(1024, alpha=False)))
    head = ("ply\nformat ascii 1.0\ncomment TextureFile t.png\nelement vertex 3\nproperty float x\n"
            "property float y\nproperty float z\nproperty float s\nproperty float t\n"
            "element face 1\nproperty list uchar int vertex_indices\nend_header\n")
    (d / "m.ply").write_text(head + "0 0 0 0 0\n1 0 0 1 0\n0 1 0 0 1\n3 0 1 2\n")
    prep = _prep(d / "m.ply", tmp_path / "t", Limits(texture_max_side_px=128))
    assert [warning_kind(w) for w in prep.warnings] == ["texture-downscaled"]
    [(name, im)] = _images(tmp_path / "t").items()
    assert im.size == (128, 128) and prep.kind == "gltf"  # a mapped TextureFile renders through a GLB
    import trimesh

    g = next(iter(trimesh.load(prep.import_path, force="scene").geometry.values()))
    assert g.visual.material.baseColorTexture.size == (128, 128)


def _gltf(image: dict, bin_image: bytes | None = None) -> tuple[dict, bytes]:
    """A one-triangle glTF with one textured material; ``bin_image`` goes into the buffer
    (bufferView 3) for a GLB."""
    pos = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32).tobytes()
    uv = np.array([[0, 0], [1, 0], [0, 1]], np.float32).tobytes()
    idx = np.array([0, 1, 2], np.uint16).tobytes() + b"\0\0"
    blob = pos + uv + idx
    views = [{"buffer": 0, "byteOffset": 0, "byteLength": 36}, {"buffer": 0, "byteOffset": 36, "byteLength": 24},
             {"buffer": 0, "byteOffset": 60, "byteLength": 6}]
    if bin_image is not None:
        views.append({"buffer": 0, "byteOffset": len(blob), "byteLength": len(bin_image)})
        blob += bin_image + b"\0" * (-len(bin_image) % 4)
    gj = {"asset": {"version": "2.0"}, "buffers": [{"byteLength": len(blob)}], "bufferViews": views,
          "accessors": [{"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3",
                         "min": [0, 0, 0], "max": [1, 1, 0]},
                        {"bufferView": 1, "componentType": 5126, "count": 3, "type": "VEC2"},
                        {"bufferView": 2, "componentType": 5123, "count": 3, "type": "SCALAR"}],
          "meshes": [{"primitives": [{"attributes": {"POSITION": 0, "TEXCOORD_0": 1}, "indices": 2,
                                      "material": 0}]}],
          "materials": [{"pbrMetallicRoughness": {"baseColorTexture": {"index": 0}}}],
          "textures": [{"source": 0}], "images": [image], "nodes": [{"mesh": 0}], "scenes": [{"nodes": [0]}],
          "scene": 0}
    return gj, blob


def _glb(gj: dict, blob: bytes) -> bytes:
    js = json.dumps(gj).encode()
    js += b" " * (-len(js) % 4)
    body = struct.pack("<II", len(js), 0x4E4F534A) + js + struct.pack("<II", len(blob), 0x004E4942) + blob
    return struct.pack("<III", 0x46546C67, 2, 12 + len(body)) + body


@pytest.mark.parametrize("where", ["file", "data-uri", "glb-bufferview"])
def test_gltf_images_are_downscaled_and_the_copy_points_at_them(tmp_path, where):
    png = _png(_pattern(1024))
    d = tmp_path / "a"
    d.mkdir()
    if where == "glb-bufferview":
        gj, blob = _gltf({"bufferView": 3, "mimeType": "image/png"}, png)
        p = d / "m.glb"
        p.write_bytes(_glb(gj, blob))
    else:
        uri = "tex.png" if where == "file" else "data:image/png;base64," + base64.b64encode(png).decode()
        if where == "file":
            (d / "tex.png").write_bytes(png)
        gj, blob = _gltf({"uri": uri})
        gj["buffers"][0]["uri"] = "data:application/octet-stream;base64," + base64.b64encode(blob).decode()
        p = d / "m.gltf"
        p.write_text(json.dumps(gj))
    off = _prep(p, tmp_path / "off")
    assert off.warnings == []
    prep = _prep(p, tmp_path / "on", Limits(texture_max_side_px=200))
    assert [warning_kind(w) for w in prep.warnings] == ["texture-downscaled"], prep.warnings
    assert "from 1024×1024 to 200×200" in prep.warnings[0]
    assert prep.import_path != p and prep.import_path.parent == tmp_path / "on"
    raw = prep.import_path.read_bytes()
    out = json.loads(raw[20:20 + struct.unpack_from("<I", raw, 12)[0]]) if raw[:4] == b"glTF" else json.loads(raw)
    [img] = out["images"]
    assert "bufferView" not in img
    with Image.open(tmp_path / "on" / img["uri"]) as im:
        assert im.size == (200, 200) and im.mode == "RGBA"


def test_the_pixel_budget_still_refuses_a_bomb_before_decoding(tmp_path):
    """A PNG declaring 60000×60000 (14 GB decoded) with downscaling on: an input failure from
    its header (the test's data limit would kill a decode)."""
    ihdr = struct.pack(">IIBBBBB", 60000, 60000, 8, 6, 0, 0, 0)
    chunk = lambda t, b: struct.pack(">I", len(b)) + t + b + struct.pack(">I", zlib.crc32(t + b))  # noqa: E731
    bomb = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 1000)) + chunk(b"IEND", b"")
    p = _quad(tmp_path / "a", texture=bomb)
    with pytest.raises(AssetError, match=r"60000×60000 = 3600000000 px, over job.max_texture_px"):
        _prep(p, tmp_path / "t", Limits(texture_max_side_px=512))


def test_the_key_is_identity_and_absent_means_off():
    """Identity, but only when on: off (the default, what orgdata did before the key) keeps the
    spec's hash, so rows rendered with it off carry the spec_hash they carried before."""
    assert "job.texture_max_side_px" not in EXECUTION_KEYS
    assert ADDED_KEYS["job.texture_max_side_px"] == 0
    assert SPEC.job.texture_max_side_px == 0
    on = dataclasses.replace(SPEC, job=dataclasses.replace(SPEC.job, texture_max_side_px=512))
    assert on.hash != SPEC.hash
    # the hash as computed without the key: sha256 of the identity keys' JSON
    d = SPEC.to_dict()
    d.pop("name")
    for k in EXECUTION_KEYS | set(ADDED_KEYS):  # every added key is at its default in SPEC
        sec, key = k.split(".")
        del d[sec][key]
    assert SPEC.hash == hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()
    assert Limits.from_job(on.job) == Limits(SPEC.job.max_triangles, SPEC.job.max_texture_px, 512)
    from orgdata.dataset.store import _normalised

    older = SPEC.to_dict()
    del older["job"]["texture_max_side_px"]  # a plan written before the key existed
    assert spec_diff(_normalised(older), SPEC.to_dict()) == []
    assert [k for k, *_ in spec_diff(_normalised(older), on.to_dict())] == ["job.texture_max_side_px"]


def test_the_spec_reaches_preflight_in_the_embree_renderer(tmp_path):
    from orgdata.pipeline.run import render_dataset

    _quad(tmp_path / "in")
    on = dataclasses.replace(SPEC, job=dataclasses.replace(SPEC.job, texture_max_side_px=128))
    s = render_dataset([tmp_path / "in"], tmp_path / "ds", on, renderer="embree", progress=False)
    assert s.done == 1 and not s.failures
    [row] = pq.read_table(tmp_path / "ds" / "shards").select(["warnings"]).to_pylist()
    assert [warning_kind(w) for w in row["warnings"]] == ["texture-downscaled"]


# --- Blender: what the render shows -------------------------------------------------------------

def _render(session, path: Path, limits: Limits | None, size: int = 48) -> tuple[np.ndarray, list[str]]:
    from orgdata.geometry.camera import Camera

    lo = session.load_object(path, limits=limits)
    tri = lo.triangles.reshape(-1, 3)
    c = (tri.min(0) + tri.max(0)) / 2
    cam = Camera.look_at(size, size, 40.0, (c[0] + 0.3, c[1] - 2.4, c[2] + 0.4), tuple(c))
    out = session.render_view(cam, [], 1.0, dataclasses.replace(SPEC.render, samples=8))
    return out.rgba, list(lo.warnings)


@pytest.mark.blender
def test_blender_render_of_the_downscaled_texture_is_close_to_full_size(blender_session, tmp_path):
    p = _quad(tmp_path / "in")
    full, w_full = _render(blender_session, p, Limits())
    same, w_same = _render(blender_session, p, Limits(texture_max_side_px=SIDE))  # at the side: no copy
    small, w_small = _render(blender_session, p, Limits(texture_max_side_px=256))
    assert w_full == w_same == []
    assert np.array_equal(full, same)  # off, or within the side: bit-identical
    assert [warning_kind(w) for w in w_small] == ["texture-downscaled"]
    obj = full[..., 3] == 255
    assert obj.sum() > 300  # the quad fills a good part of the view
    rgb_full, rgb_small = full[..., :3].astype(float), small[..., :3].astype(float)
    # the checker reaches the render: both colours present
    assert (rgb_full[obj][:, 0] > 150).sum() > 50 and (rgb_full[obj][:, 2] > 150).sum() > 50
    diff = np.abs(rgb_full - rgb_small)[obj].mean()
    assert diff < 4.0, diff  # 8-bit levels; a flat colour instead of the texture is ~60


@pytest.mark.blender
def test_blender_rows_carry_the_warning(tmp_path):
    from orgdata.pipeline.run import render_dataset

    _quad(tmp_path / "in")
    on = dataclasses.replace(SPEC, image=dataclasses.replace(SPEC.image, width=32, height=32),
                             job=dataclasses.replace(SPEC.job, texture_max_side_px=256))
    s = render_dataset([tmp_path / "in"], tmp_path / "ds", on, renderer="blender", device="cpu", progress=False)
    assert s.done == 1 and not s.failures
    assert s.warnings_by_kind() == {"texture-downscaled": 1}
    [row] = pq.read_table(tmp_path / "ds" / "shards").select(["warnings", "untextured"]).to_pylist()
    assert row["warnings"] == ["texture-downscaled: quad.png (map_Kd) downscaled from 2048×2048 to 256×256 "
                               "(job.texture_max_side_px = 256)"]
    assert not row["untextured"]
