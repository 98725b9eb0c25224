"""One bomb rule for every container and one pixel budget for every format.

A ``.zip``, a ``.usdz`` package and a 3MF package are judged by the same archive policy
(:func:`orgdata.meshes.archive.safe_members`) before a byte is written: member count, total
bytes, each member's ratio and the whole archive's ratio against its size on disk. The bombs
here are built from one deflated MiB of zeros repeated (a valid deflate stream, written
without ever holding the expanded bytes), so each test file stays around 1 MB.
"""
from __future__ import annotations

import os
import struct
import tempfile
import zlib
from pathlib import Path

import pytest

from orgdata.meshes import AssetError, Limits, prepare_input, triangle_lower_bound
from orgdata.meshes.archive import MAX_RATIO

MiB = 1 << 20


def _deflated_zeros(mib: int) -> tuple[bytes, int]:
    """A raw deflate stream of ``mib`` MiB of zeros (~1 KiB per MiB) and its CRC-32: one MiB
    compressed after a full flush is the same bytes every time, so it is compressed once."""
    c = zlib.compressobj(9, zlib.DEFLATED, -15)
    piece = c.compress(bytes(MiB)) + c.flush(zlib.Z_FULL_FLUSH)
    crc, one = 0, bytes(MiB)
    for _ in range(mib):
        crc = zlib.crc32(one, crc)
    return piece * mib + c.flush(zlib.Z_FINISH), crc


def _raw_zip(path: Path, members: list[tuple[str, bytes, int, int, int]]) -> Path:
    """A zip of ``(name, data, crc, uncompressed size, method)`` members (8: deflated, 0:
    stored) whose data is written as given (the zip format, without zipfile's compressor)."""
    local, central = bytearray(), bytearray()
    for name, data, crc, size, method in members:
        n = name.encode()
        off = len(local)
        local += struct.pack("<IHHHHHIIIHH", 0x04034B50, 20, 0, method, 0, 0, crc, len(data), size,
                             len(n), 0) + n + data
        central += struct.pack("<IHHHHHHIIIHHHHHII", 0x02014B50, 20, 20, 0, method, 0, 0, crc, len(data),
                               size, len(n), 0, 0, 0, 0, 0, off) + n
    eocd = struct.pack("<IHHHHIIH", 0x06054B50, 0, 0, len(members), len(members), len(central), len(local), 0)
    path.write_bytes(bytes(local + central + eocd))
    return path


def _stored(name: str, data: bytes) -> tuple[str, bytes, int, int, int]:
    return name, data, zlib.crc32(data), len(data), 0


_BOX_USDA = b"""#usda 1.0
(
    upAxis = "Z"
)
def Mesh "box"
{
    int[] faceVertexCounts = [3]
    int[] faceVertexIndices = [0, 1, 2]
    point3f[] points = [(0, 0, 0), (1, 0, 0), (0, 1, 0)]
}
"""


def _written(folder: Path) -> int:
    return sum(f.stat().st_size for f in folder.rglob("*") if f.is_file())


def _refused(path: Path, tmp: Path, words: str) -> None:
    imp = tmp / f"imp_{path.name}"
    imp.mkdir()
    with pytest.raises(AssetError) as e:
        prepare_input(path, imp)
    assert words in str(e.value), str(e.value)
    assert _written(imp) == 0, f"{_written(imp):,} bytes written before the bomb was refused"


def test_usdz_with_a_1_gib_member_is_refused_like_the_same_zip(tmp_path):
    """The member that a .zip refuses at 200× is refused in a .usdz too, before the package is
    unpacked anywhere (pre-flight's import folder, or TMPDIR for the triangle count)."""
    zeros, crc = _deflated_zeros(1024)
    member = ("pad.bin", zeros, crc, 1024 * MiB, 8)
    usdz = _raw_zip(tmp_path / "bomb.usdz", [_stored("root.usda", _BOX_USDA), member])
    z = _raw_zip(tmp_path / "bomb.zip", [_stored("root.usda", _BOX_USDA), member])
    assert usdz.stat().st_size < 1.1e6
    want = f"member 'pad.bin' expands {1024 * MiB / len(zeros):.0f}× ({len(zeros)} → {1024 * MiB} bytes), over {MAX_RATIO}× (zip bomb guard)"
    _refused(z, tmp_path, want)
    _refused(usdz, tmp_path, want.replace("member", "USDZ package member", 1))
    scratch = tmp_path / "scratch"
    scratch.mkdir()
    old = tempfile.tempdir
    tempfile.tempdir = str(scratch)
    try:
        assert triangle_lower_bound(usdz) is None  # the bound is unknown: the package is not unpacked
    finally:
        tempfile.tempdir = old
    assert _written(scratch) == 0


def test_many_small_members_are_one_bomb(tmp_path):
    """1024 members of 1 MiB of zeros each: no member is over the per-member floor, the
    archive as a whole expands ~1000× and is refused before writing its 1 GiB."""
    zeros, crc = _deflated_zeros(1)
    members = [(f"pad/{i:04d}.bin", zeros, crc, MiB, 8) for i in range(1024)]
    obj = b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"
    z = _raw_zip(tmp_path / "many.zip", [_stored("m.obj", obj)] + members)
    assert z.stat().st_size < 1.5e6
    with pytest.raises(AssetError) as e:
        imp = tmp_path / "imp"
        imp.mkdir()
        prepare_input(z, imp)
    r = str(e.value)
    assert f"as a whole ({z.stat().st_size:,} → {1024 * MiB + len(obj):,} bytes in 1025 members), " \
           f"over {MAX_RATIO}× (zip bomb guard)" in r, r
    assert _written(imp) == 0
    # the same rule holds for a 3MF package (its thumbnails and textures are members too)
    tmf = _raw_zip(tmp_path / "many.3mf", [_stored("3D/3dmodel.model", b"<model/>")] + members)
    _refused(tmf, tmp_path, "3MF package expands")
    # and for a USDZ package
    usdz = _raw_zip(tmp_path / "many.usdz", [_stored("root.usda", _BOX_USDA)] + members)
    _refused(usdz, tmp_path, "USDZ package expands")


def test_an_ordinary_compressed_archive_is_not_a_bomb(tmp_path):
    """A text mesh compresses ~5×: far from the ratio; a small archive of zeros (under the
    1 MiB floor) is not held to a ratio at all."""
    import zipfile

    rows = "".join(f"v {i * 0.001:.6f} {(i * 7919) % 1000 * 0.001:.6f} {(i * 104729) % 997 * 0.001:.6f}\n"
                   for i in range(60000))
    obj = (rows + "f 1 2 3\n").encode()
    with zipfile.ZipFile(tmp_path / "ok.zip", "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("m.obj", obj)
        zf.writestr("pad.txt", bytes(512 << 10))
    imp = tmp_path / "imp"
    imp.mkdir()
    prep = prepare_input(tmp_path / "ok.zip", imp, Limits())
    assert prep.kind == "obj" and prep.import_path.is_file()


def _blend_with_packed_png(path: Path, declare: tuple[int, int] | None, filepath: str | None = None) -> Path:
    """A .blend of one textured triangle whose image is a packed 4×4 PNG, its header then made
    to declare ``declare`` (width, height) px: the bytes of a 60000² image's header without
    its 14 GB. ``filepath``: the image is that file instead (not packed)."""
    bpy = pytest.importorskip("bpy")
    img = bpy.data.images.new("bomb", 4, 4)
    if filepath is None:
        img.pixels = [1.0, 0.0, 0.0, 1.0] * 16
        img.pack()
    else:
        img.source = "FILE"
        img.filepath = filepath
    me = bpy.data.meshes.new("tri")
    me.from_pydata([(0, 0, 0), (1, 0, 0), (0, 1, 0)], [], [(0, 1, 2)])
    ob = bpy.data.objects.new("tri", me)
    mat = bpy.data.materials.new("m")
    node = mat.node_tree.nodes.new("ShaderNodeTexImage")
    node.image = img
    me.materials.append(mat)
    sc = bpy.data.scenes.new("Packed")
    sc.collection.objects.link(ob)
    made = {img, me, ob, mat, sc}
    bpy.data.libraries.write(str(path), made, compress=False)
    bpy.data.batch_remove(list(made))
    if declare is not None:
        data = bytearray(path.read_bytes())
        at = data.index(b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR") + 16
        data[at:at + 8] = struct.pack(">II", *declare)
        path.write_bytes(bytes(data))
    return path


@pytest.mark.blender
def test_a_packed_image_in_a_blend_is_held_to_the_pixel_budget(tmp_path):
    """The 60000² PNG that fails an OBJ/glTF/FBX as ``input`` fails a .blend that packs it,
    in pre-flight, from its header; a small packed image passes."""
    bomb = _blend_with_packed_png(tmp_path / "bomb.blend", (60000, 60000))
    ok = _blend_with_packed_png(tmp_path / "ok.blend", None)
    _refused(bomb, tmp_path, "texture bomb (packed in the .blend): PNG declares 60000×60000 = 3600000000 px, "
                             "over job.max_texture_px")
    imp = tmp_path / "imp_ok"
    imp.mkdir()
    assert prepare_input(ok, imp).kind == "blend"


def _png_header(w: int, h: int) -> bytes:
    """The first bytes of a PNG that declares ``w``×``h`` px (no pixel data behind them)."""
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + b"IHDR" + ihdr + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))


def test_a_usd_texture_is_held_to_the_pixel_budget(tmp_path):
    """Blender's USD importer loads ``inputs:file`` as it is: a 60000² PNG beside a USD, or in a
    .usdz, fails in pre-flight as it does beside an OBJ."""
    pytest.importorskip("pxr")
    usda = _BOX_USDA + b'''def Material "m"
{
    def Shader "tex"
    {
        uniform token info:id = "UsdUVTexture"
        asset inputs:file = @./big.png@
    }
}
'''
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "m.usda").write_bytes(usda)
    (tmp_path / "a" / "big.png").write_bytes(_png_header(60000, 60000))
    want = "texture ./big.png: PNG declares 60000×60000 = 3600000000 px, over job.max_texture_px"
    _refused(tmp_path / "a" / "m.usda", tmp_path, want)
    usdz = _raw_zip(tmp_path / "m.usdz", [_stored("m.usda", usda), _stored("big.png", _png_header(60000, 60000))])
    imp = tmp_path / "imp_z"
    imp.mkdir()
    with pytest.raises(AssetError, match="texture ./big.png: PNG declares 60000×60000"):
        prepare_input(usdz, imp)


@pytest.mark.blender
def test_a_blend_image_file_is_held_to_the_pixel_budget(tmp_path):
    (tmp_path / "big.png").write_bytes(_png_header(60000, 60000))
    _blend_with_packed_png(tmp_path / "img.blend", None, filepath="//big.png")
    _refused(tmp_path / "img.blend", tmp_path, "texture //big.png: PNG declares 60000×60000")
