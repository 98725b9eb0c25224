"""Every colour a file carries reaches the image, or a warning says why not: PLY face colours
and its ``TextureFile``, colour columns in a plain ``OFF`` header, and PLY data with blank or
``comment`` lines among its rows. Each file is rendered by Blender at 32² and its object's
pixels measured against the colour the file states."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import trimesh

from orgdata.meshes import AssetError, prepare_input

pytestmark = pytest.mark.blender
bpy = pytest.importorskip("bpy")

from orgdata.geometry.sampler import sample_view  # noqa: E402
from orgdata.spec import load_spec  # noqa: E402

SPEC = load_spec("test")


@pytest.fixture
def session(blender_session):
    return blender_session

RED, GREEN = (230, 20, 20), (20, 200, 20)


def _box() -> trimesh.Trimesh:
    return trimesh.creation.box(extents=(1.0, 0.8, 0.6))


def _ascii_ply(mesh: trimesh.Trimesh, face_rgb=None, uv: bool = False, texture: str | None = None,
               junk_rows: bool = False, vertex_rgb=None) -> bytes:
    V, F = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    head = ["ply", "format ascii 1.0"] + ([f"comment TextureFile {texture}"] if texture else [])
    head += [f"element vertex {len(V)}", "property float x", "property float y", "property float z"]
    head += ["property float s", "property float t"] if uv else []
    head += ["property uchar red", "property uchar green", "property uchar blue"] if vertex_rgb is not None else []
    head += [f"element face {len(F)}", "property list uchar int vertex_indices"]
    head += ["property uchar red", "property uchar green", "property uchar blue"] if face_rgb is not None else []
    rows = [" ".join(f"{x:.6f}" for x in v) + (f" {v[0] + 0.5:.6f} {v[1] + 0.5:.6f}" if uv else "")
            + ("" if vertex_rgb is None else " " + " ".join(map(str, vertex_rgb))) for v in V]
    for i, f in enumerate(F):
        rows.append("3 " + " ".join(map(str, f)) + ("" if face_rgb is None else " " + " ".join(map(str, face_rgb[i]))))
    if junk_rows:  # what hand-edited and some exporters' files hold between rows
        rows.insert(3, "")
        rows.insert(len(V) + 1, "comment faces follow")
        rows.insert(len(V) + 2, "   ")
    return ("\n".join(head + ["end_header"] + rows) + "\n").encode()


def _object_rgb(session, path: Path) -> tuple[np.ndarray, object]:
    """The object's pixels (alpha > 0.9) of a 32² front view under a uniform white world."""
    lo = session.load_object(path)
    P = lo.triangles.reshape(-1, 3)
    c = (P.min(0) + P.max(0)) / 2
    r = float(np.linalg.norm(P - c, axis=1).max())
    sv = sample_view(SPEC.camera, 32, 32, 0, "c", 0, c, r)
    out = session.render_view(sv.camera, [], 1.0, dataclasses.replace(SPEC.render, samples=4))
    rgba = out.rgba.astype(np.float64)
    px = rgba[rgba[..., 3] > 230][:, :3]
    assert len(px) > 50, "the object covers too few pixels to judge its colour"
    return px, lo


def _is(px: np.ndarray, rgb) -> bool:
    """Most pixels have the hue of ``rgb``: its strongest channel ≥ 2× each other channel."""
    k = int(np.argmax(rgb))
    others = [j for j in range(3) if j != k]
    return float(np.mean(np.all(px[:, [k]] >= 2 * px[:, others] + 1, axis=1))) > 0.8


def test_ply_face_colours_render(session, tmp_path):
    m = _box()
    p = tmp_path / "faces.ply"
    p.write_bytes(_ascii_ply(m, face_rgb=np.tile(RED, (len(m.faces), 1))))
    px, lo = _object_rgb(session, p)
    assert _is(px, RED), px.mean(0)
    assert lo.vertex_colors and lo.warnings == []
    # per face, not averaged over shared vertices: two colours stay two colours
    two = np.array([RED if i % 2 else GREEN for i in range(len(m.faces))])
    (tmp_path / "two.ply").write_bytes(_ascii_ply(m, face_rgb=two))
    (tmp_path / "imp_two").mkdir()
    prep = prepare_input(tmp_path / "two.ply", tmp_path / "imp_two")
    g = next(iter(trimesh.load(prep.import_path, force="scene").geometry.values()))
    assert {tuple(c) for c in np.asarray(g.visual.vertex_colors)[:, :3]} == {RED, GREEN}
    # binary PLY face colours (trimesh's own writer) the same
    b = m.copy()
    b.visual.face_colors = np.c_[two, np.full(len(two), 255)].astype(np.uint8)
    (tmp_path / "two_bin.ply").write_bytes(b.export(file_type="ply", encoding="binary"))
    (tmp_path / "imp_bin").mkdir()
    prep = prepare_input(tmp_path / "two_bin.ply", tmp_path / "imp_bin")
    assert prep.kind == "gltf"
    g = next(iter(trimesh.load(prep.import_path, force="scene").geometry.values()))
    assert {tuple(c) for c in np.asarray(g.visual.vertex_colors)[:, :3]} == {RED, GREEN}


def test_ply_vertex_and_face_colours_render_the_face_colours_and_say_so(session, tmp_path):
    """Both on one PLY (Blender's reader would show the vertex colours and drop the face
    colours without a word): the face colours, the more specific, are rendered, and a warning
    says the vertex colours are not."""
    m = _box()
    p = tmp_path / "both.ply"
    p.write_bytes(_ascii_ply(m, face_rgb=np.tile(RED, (len(m.faces), 1)), vertex_rgb=GREEN))
    px, lo = _object_rgb(session, p)
    assert _is(px, RED), px.mean(0)
    assert lo.warnings == ["colors-unread: the PLY carries vertex and face colours: its face colours (the "
                           "more specific) are rendered, its vertex colours not"]


def test_ply_polygon_face_colours_are_kept_per_polygon(tmp_path):
    """Quads and a pentagon with face colours: each polygon's triangles carry its colour."""
    V = [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0), (2, 0, 0), (2, 1, 0), (3, 0.5, 0)]
    text = "\n".join(["ply", "format ascii 1.0", f"element vertex {len(V)}", "property float x", "property float y",
                      "property float z", "element face 2", "property list uchar int vertex_indices",
                      "property uchar red", "property uchar green", "property uchar blue", "end_header"]
                     + [" ".join(map(str, v)) for v in V]
                     + ["4 0 1 2 3 " + " ".join(map(str, RED)), "5 1 4 6 5 2 " + " ".join(map(str, GREEN))])
    (tmp_path / "poly.ply").write_text(text + "\n")
    (tmp_path / "imp").mkdir()
    prep = prepare_input(tmp_path / "poly.ply", tmp_path / "imp")
    g = next(iter(trimesh.load(prep.import_path, force="scene").geometry.values()))
    assert len(g.faces) == 2 + 3
    per_tri = np.asarray(g.visual.vertex_colors)[np.asarray(g.faces)[:, 0], :3]
    assert [tuple(c) for c in per_tri].count(RED) == 2 and [tuple(c) for c in per_tri].count(GREEN) == 3


def test_ply_texture_file_renders(session, tmp_path):
    from PIL import Image

    Image.new("RGB", (8, 8), RED).save(tmp_path / "red.png")
    p = tmp_path / "textured.ply"
    p.write_bytes(_ascii_ply(_box(), uv=True, texture="red.png"))
    px, lo = _object_rgb(session, p)
    assert _is(px, RED), px.mean(0)
    assert not lo.untextured and lo.warnings == []
    # a texture and face colours on one surface: the texture shows, the face colours are said
    (tmp_path / "tex_faces.ply").write_bytes(_ascii_ply(_box(), uv=True, texture="red.png",
                                                        face_rgb=np.tile(GREEN, (12, 1))))
    px, lo = _object_rgb(session, tmp_path / "tex_faces.ply")
    assert _is(px, RED), px.mean(0)
    assert lo.warnings == ["colors-unread: the PLY's face colours are not rendered: its TextureFile red.png "
                           "colours the surface"]
    # a TextureFile with no texture coordinates cannot be mapped: said, not silently grey
    (tmp_path / "nouv.ply").write_bytes(_ascii_ply(_box(), texture="red.png"))
    lo = session.load_object(tmp_path / "nouv.ply")
    assert lo.warnings == ["texture-unmapped: TextureFile red.png: the PLY has no texture coordinates to map "
                           "it with: not rendered"]


def test_ascii_ply_with_blank_and_comment_rows_loads(session, tmp_path):
    p = tmp_path / "junk.ply"
    p.write_bytes(_ascii_ply(_box(), junk_rows=True))
    lo = session.load_object(p)
    assert len(lo.triangles) == 12


def test_plain_off_header_with_colour_columns(session, tmp_path):
    """``OFF`` (no ``C``) whose vertex rows carry ``r g b``: read as colours (values 0..255 or
    in [0, 1]); three columns with negative values cannot be colours: said."""
    m = _box()
    V, F = np.asarray(m.vertices), np.asarray(m.faces)
    rows = [" ".join(f"{x:.6f}" for x in v) + " 230 20 20" for v in V]
    text = "OFF\n" + f"{len(V)} {len(F)} 0\n" + "\n".join(rows) + "\n" + "\n".join("3 " + " ".join(map(str, f)) for f in F)
    (tmp_path / "plain.off").write_text(text + "\n")
    px, lo = _object_rgb(session, tmp_path / "plain.off")
    assert _is(px, RED), px.mean(0)
    assert lo.vertex_colors and lo.warnings == []
    rows = [" ".join(f"{x:.6f}" for x in v) + " 0 -1 0" for v in V]
    text = "OFF\n" + f"{len(V)} {len(F)} 0\n" + "\n".join(rows) + "\n" + "\n".join("3 " + " ".join(map(str, f)) for f in F)
    (tmp_path / "normals.off").write_text(text + "\n")
    imp = tmp_path / "imp_n"
    imp.mkdir()
    assert prepare_input(tmp_path / "normals.off", imp).warnings == [
        "colors-unread: vertex rows carry 3 more columns than x y z under a plain OFF header and they "
        "are not colours (values -1 to 0): ignored"]


def test_bad_ply_still_fails_with_its_reason(tmp_path):
    p = tmp_path / "x.ply"
    p.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\n")
    (tmp_path / "imp").mkdir()
    with pytest.raises(AssetError, match="no end_header"):
        prepare_input(p, tmp_path / "imp")


def _textured_3mf(path: Path, png: bytes | None) -> Path:
    """A 3MF box whose every triangle is mapped by a ``texture2dgroup`` onto ``/3D/Texture/t.png``
    (``png``: its bytes; None: the package lacks it), one more triangle coloured green."""
    import zipfile

    m = _box()
    V, F = np.asarray(m.vertices), np.asarray(m.faces)
    verts = "".join(f'<vertex x="{x:.6f}" y="{y:.6f}" z="{z:.6f}"/>' for x, y, z in V)
    tris = "".join(f'<triangle v1="{a}" v2="{b}" v3="{c}" pid="2" p1="0" p2="1" p3="2"/>' for a, b, c in F)
    model = f"""<?xml version="1.0" encoding="UTF-8"?>
<model unit="millimeter" xmlns="http://schemas.microsoft.com/3dmanufacturing/core/2015/02"
 xmlns:m="http://schemas.microsoft.com/3dmanufacturing/material/2015/02">
 <resources>
  <m:texture2d id="1" path="/3D/Texture/t.png" contenttype="image/png"/>
  <m:texture2dgroup id="2" texid="1"><m:tex2coord u="0.1" v="0.1"/><m:tex2coord u="0.9" v="0.1"/><m:tex2coord u="0.5" v="0.9"/></m:texture2dgroup>
  <object id="3" type="model"><mesh><vertices>{verts}</vertices><triangles>{tris}</triangles></mesh></object>
 </resources>
 <build><item objectid="3"/></build>
</model>"""
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("3D/3dmodel.model", model)
        if png is not None:
            z.writestr("3D/Texture/t.png", png)
    return path


def test_3mf_texture_renders(session, tmp_path):
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.new("RGB", (8, 8), RED).save(buf, format="PNG")
    px, lo = _object_rgb(session, _textured_3mf(tmp_path / "tex.3mf", buf.getvalue()))
    assert _is(px, RED), px.mean(0)
    assert not lo.untextured and lo.warnings == []
    (tmp_path / "imp").mkdir()
    prep = prepare_input(_textured_3mf(tmp_path / "lacks.3mf", None), tmp_path / "imp")
    assert prep.warnings == ["texture-missing: 3MF texture /3D/Texture/t.png is not in the package: "
                             "its triangles show their colour"]


def _alembic_box(path: Path, soup: bool = False, scope: bytes = b"fvr") -> Path:
    """A RED box through Blender's Alembic exporter (a face-corner ``C4f`` colour set); ``soup``:
    every triangle with its own three vertices, so that the set's array is also one colour
    per vertex; ``scope``: the set's ``geoScope`` rewritten in its metadata (same length)."""
    me = bpy.data.meshes.new("abc_box")
    m = _box()
    V, F = np.asarray(m.vertices), np.asarray(m.faces)
    if soup:
        V, F = V[F.ravel()], np.arange(3 * len(F)).reshape(-1, 3)
    me.from_pydata(V.tolist(), [], F.tolist())
    col = me.color_attributes.new("Col", "BYTE_COLOR", "CORNER")
    for d in col.data:
        d.color = (*(c / 255 for c in RED), 1.0)
    ob = bpy.data.objects.new("abc_box", me)
    sc = bpy.data.scenes.new("abc_export")  # a scene of its own: nothing the session loaded
    sc.collection.objects.link(ob)
    try:
        with bpy.context.temp_override(scene=sc, view_layer=sc.view_layers[0]):
            bpy.ops.wm.alembic_export(filepath=str(path), selected=False, vcolors=True, start=1, end=1)
    finally:
        bpy.data.objects.remove(ob)
        bpy.data.meshes.remove(me)
        bpy.data.scenes.remove(sc)
    if scope != b"fvr":
        data = path.read_bytes()
        assert data.count(b"geoScope=fvr;interpretation=rgba") == 1
        path.write_bytes(data.replace(b"geoScope=fvr;interpretation=rgba", b"geoScope=" + scope + b";interpretation=rgba"))
    return path


def test_alembic_colour_set_renders(session, tmp_path):
    """A face-corner colour set (what Blender's and Maya's exporters write: a C4f
    ``arbGeomParam`` of face-varying scope) reaches the image."""
    px, lo = _object_rgb(session, _alembic_box(tmp_path / "c.abc"))
    assert _is(px, RED), px.mean(0)
    assert lo.vertex_colors and len(lo.triangles) == 12 and lo.warnings == []


def test_alembic_vertex_scope_colour_set_renders(session, tmp_path):
    """A colour set of vertex scope (one colour per vertex, what Houdini and point caches
    write) reaches the image: the same box, its set declared ``vtx``."""
    px, lo = _object_rgb(session, _alembic_box(tmp_path / "v.abc", soup=True, scope=b"vtx"))
    assert _is(px, RED), px.mean(0)
    assert lo.vertex_colors and lo.warnings == []


def test_alembic_uniform_scope_colour_set_is_said(session, tmp_path):
    """A colour set of uniform (per-face) scope: Blender's importer would look its colours up
    by vertex index (scrambled, or past the array): left out, and said."""
    p = _alembic_box(tmp_path / "u.abc", soup=True, scope=b"uni")
    lo = session.load_object(p)
    assert not lo.vertex_colors and len(lo.triangles) == 12
    assert lo.warnings == ["colors-unread: Alembic colour set of uniform (per-face) scope: Blender's Alembic "
                           "importer maps face-varying and vertex colour sets only (it would scramble these): "
                           "not rendered"]
