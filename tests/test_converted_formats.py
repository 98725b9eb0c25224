"""Collada, 3MF, OFF (converted to GLB in pre-flight) and .zip archives: orientation by the
up-axis rule in both renderers, real assimp files rendered by Blender within the alignment
bounds, triangle budgets before conversion, bad files as ``input`` failures, XML and zip
bombs refused, and nothing outside the asset's folder read (inotify canary)."""
from __future__ import annotations

import dataclasses
import io
import json
import os
import re
import resource
import stat
import zipfile
from pathlib import Path

import numpy as np
import pytest
import trimesh

from orgdata.meshes import AssetError, Limits, discover, prepare_input, triangle_lower_bound
from orgdata.meshes.archive import MAX_MEMBERS, MAX_RATIO
from orgdata.meshes.formats import format_of
from orgdata.pipeline.run import render_dataset
from orgdata.spec import load_spec
from orgdata.dataset.records import objects_done

ASSETS = Path(__file__).parent / "assets"
SPEC = load_spec("test").with_overrides(views=1)

#: +Z-up coordinates from +Y-up ones: (x, y, z) → (x, -z, y).
Y_TO_Z = np.array([[1.0, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1]])


def _asym() -> trimesh.Trimesh:
    """A +Y-up shape no rotation or flip maps onto itself: a box, a cone on it off-centre."""
    base = trimesh.creation.box(extents=(1.0, 0.3, 0.6))
    cone = trimesh.creation.cone(radius=0.2, height=0.7, sections=24)
    cone.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0]))  # apex +Y
    cone.apply_translation([0.3, 0.15, 0.1])
    return trimesh.util.concatenate([base, cone])


def _dae(mesh: trimesh.Trimesh, up: str = "Y") -> bytes:
    from trimesh.exchange.dae import export_collada

    if up == "Z":
        mesh = mesh.copy()
        mesh.apply_transform(Y_TO_Z)
    return export_collada(mesh).replace(b"<up_axis>Y_UP</up_axis>", f"<up_axis>{up}_UP</up_axis>".encode())


def _textured_dae(mesh: trimesh.Trimesh, image_ref: str) -> bytes:
    """A Collada 1.4.1 file of ``mesh`` (+Y up) whose diffuse colour is the image ``image_ref``
    (``<init_from>``), UVs from x and y: the layout Blender's and Max's exporters write."""
    v = " ".join(f"{x:.6f}" for x in np.asarray(mesh.vertices).ravel())
    uv = np.c_[mesh.vertices[:, 0] + 0.5, mesh.vertices[:, 1] + 0.5]
    t = " ".join(f"{x:.6f}" for x in uv.ravel())
    p = " ".join(f"{i} {i}" for i in np.asarray(mesh.faces).ravel())
    nv, nf = len(mesh.vertices), len(mesh.faces)
    return f"""<?xml version="1.0" encoding="utf-8"?>
<COLLADA xmlns="http://www.collada.org/2005/11/COLLADASchema" version="1.4.1">
 <asset><unit name="meter" meter="1"/><up_axis>Y_UP</up_axis></asset>
 <library_images><image id="img"><init_from>{image_ref}</init_from></image></library_images>
 <library_effects><effect id="fx"><profile_COMMON>
  <newparam sid="surf"><surface type="2D"><init_from>img</init_from></surface></newparam>
  <newparam sid="samp"><sampler2D><source>surf</source></sampler2D></newparam>
  <technique sid="common"><lambert><diffuse><texture texture="samp" texcoord="UV0"/></diffuse></lambert></technique>
 </profile_COMMON></effect></library_effects>
 <library_materials><material id="mat"><instance_effect url="#fx"/></material></library_materials>
 <library_geometries><geometry id="g"><mesh>
  <source id="pos"><float_array id="pos-a" count="{3 * nv}">{v}</float_array><technique_common>
   <accessor source="#pos-a" count="{nv}" stride="3"><param name="X" type="float"/><param name="Y" type="float"/><param name="Z" type="float"/></accessor>
  </technique_common></source>
  <source id="uv"><float_array id="uv-a" count="{2 * nv}">{t}</float_array><technique_common>
   <accessor source="#uv-a" count="{nv}" stride="2"><param name="S" type="float"/><param name="T" type="float"/></accessor>
  </technique_common></source>
  <vertices id="vtx"><input semantic="POSITION" source="#pos"/></vertices>
  <triangles material="m" count="{nf}"><input semantic="VERTEX" source="#vtx" offset="0"/>
   <input semantic="TEXCOORD" source="#uv" offset="1" set="0"/><p>{p}</p></triangles>
 </mesh></geometry></library_geometries>
 <library_visual_scenes><visual_scene id="s"><node id="n"><instance_geometry url="#g"><bind_material>
  <technique_common><instance_material symbol="m" target="#mat"/></technique_common>
 </bind_material></instance_geometry></node></visual_scene></library_visual_scenes>
 <scene><instance_visual_scene url="#s"/></scene>
</COLLADA>
""".encode()


def _3mf(mesh: trimesh.Trimesh) -> bytes:
    m = mesh.copy()
    m.apply_transform(Y_TO_Z)  # 3MF is +Z up
    return m.export(file_type="3mf")


def _write_zip(path: Path, members: dict[str, bytes], symlinks: dict[str, str] | None = None) -> Path:
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        for name, data in members.items():
            z.writestr(name, data)
        for name, target in (symlinks or {}).items():
            info = zipfile.ZipInfo(name)
            info.create_system = 3
            info.external_attr = (stat.S_IFLNK | 0o777) << 16
            z.writestr(info, target)
    return path


def _orientation_inputs(tmp_path: Path) -> dict[str, tuple[Path, str | None]]:
    """The same shape in every format: name → (path, --up-axis)."""
    m = _asym()
    d = tmp_path / "in"
    d.mkdir()
    m.export(d / "shape.obj")
    (d / "y.dae").write_bytes(_dae(m, "Y"))
    (d / "z.dae").write_bytes(_dae(m, "Z"))
    (d / "shape.3mf").write_bytes(_3mf(m))
    m.export(d / "shape.off")
    mz = m.copy()
    mz.apply_transform(Y_TO_Z)
    mz.export(d / "zup.off")
    _write_zip(d / "archive.zip", {"model/z.dae": _dae(m, "Z"), "readme.txt": b"x"})
    return {"obj": (d / "shape.obj", None), "dae Y_UP": (d / "y.dae", None), "dae Z_UP": (d / "z.dae", None),
            "3mf": (d / "shape.3mf", None), "off": (d / "shape.off", None), "off --up-axis z": (d / "zup.off", "z"),
            "zip of a Z_UP dae": (d / "archive.zip", None)}


def _vertex_set(tris: np.ndarray) -> np.ndarray:
    v = np.unique(np.round(tris.reshape(-1, 3), 5), axis=0)
    return v[np.lexsort(v.T[::-1])]


def _load_all(renderer, inputs):
    out = {}
    for name, (path, up) in inputs.items():
        asset = discover([path], up).assets[0]
        out[name] = renderer.load(asset.source, up_axis=asset.up_axis)
    return out


def test_up_axis_rule_embree(tmp_path):
    """Every format stands the shape as the OBJ does: the file's own up axis (Collada
    ``<up_axis>``, 3MF's +Z) or the run's (OFF) is baked into the converted GLB."""
    from orgdata.pipeline.renderers import EmbreeRenderer

    inputs = _orientation_inputs(tmp_path)
    loaded = _load_all(EmbreeRenderer(), inputs)
    ref = _vertex_set(loaded["obj"].triangles)
    for name, lm in loaded.items():
        np.testing.assert_allclose(_vertex_set(lm.triangles), ref, atol=2e-5, err_msg=name)
    # a file that states its axis keeps it when the caller passes the default (or another) axis
    for name in ("dae Z_UP", "3mf", "zip of a Z_UP dae"):
        for up in ("y", "z"):
            lm = EmbreeRenderer().load(str(inputs[name][0]), up_axis=up)
            np.testing.assert_allclose(_vertex_set(lm.triangles), ref, atol=2e-5, err_msg=f"{name} at {up}")
    # the apex of the cone is the highest point (z = 1 after normalisation), off-centre in +x
    top = loaded["dae Z_UP"].triangles.reshape(-1, 3)
    apex = top[np.argmax(top[:, 2])]
    assert apex[2] == pytest.approx(1.0, abs=1e-6) and apex[0] > 0.2


@pytest.mark.blender
def test_up_axis_rule_blender_masks(tmp_path):
    """Blender renders every converted format with the OBJ's silhouette (alpha masks at 64²)
    and the OBJ's vertices."""
    from orgdata.geometry.sampler import sample_lights, sample_view
    from orgdata.pipeline.renderers import BlenderRenderer

    inputs = _orientation_inputs(tmp_path)
    r = BlenderRenderer("cpu")
    try:
        ref_tris = None
        masks = {}
        settings = dataclasses.replace(SPEC.render, samples=4)
        for name, (path, up) in inputs.items():
            asset = discover([path], up).assets[0]
            lm = r.load(asset.source, up_axis=asset.up_axis)
            if ref_tris is None:
                ref_tris = lm.triangles
            np.testing.assert_allclose(_vertex_set(lm.triangles), _vertex_set(ref_tris), atol=2e-5, err_msg=name)
            P = ref_tris.reshape(-1, 3)
            c = (P.min(0) + P.max(0)) / 2
            rad = float(np.linalg.norm(P - c, axis=1).max())
            sv = sample_view(SPEC.camera, 64, 64, 3, "shape", 0, c, rad)
            lights, world = sample_lights(SPEC.lights, 3, "shape", 0, c, rad)
            out = r.session.render_view(sv.camera, lights, world, settings)
            masks[name] = out.rgba[..., 3] > 127
    finally:
        r.close()
    ref = masks["obj"]
    assert ref.sum() > 300
    for name, m in masks.items():
        iou = (m & ref).sum() / (m | ref).sum()
        assert iou >= 0.99, (name, iou)


# --- real files (assimp's test/models; licences: assets/LICENSES.md) ----------------------------
REAL = ["kwxport_test_vcolors.dae", "cube_with_2UVs.DAE", "box.3mf", "production_components.3mf",
        "Wuson.off", "Cube.off"]


@pytest.mark.blender
@pytest.mark.parametrize("name", REAL)
def test_alignment_real_files(blender_session, name):
    """Blender's alpha and depth agree with the traced labels on each real file (the alignment
    test of tests/test_blender.py, at 128²), and the file's facts are the registry's."""
    import test_blender

    path = ASSETS / name
    asset = discover([path]).assets[0]
    lo, _ = test_blender._check_alignment(blender_session, path, views=1, size=128, up_axis=asset.up_axis)
    expected = {"kwxport_test_vcolors.dae": ("z", 0.0254, 12), "cube_with_2UVs.DAE": ("z", 0.0254, 12),
                "box.3mf": ("z", 1e-3, 12), "production_components.3mf": ("z", 1e-3, 8),
                "Wuson.off": ("y", None, 3732), "Cube.off": ("y", None, 12)}[name]
    fmt = format_of(path)
    assert (asset.up_axis, fmt.meters_per_unit(path), len(lo.triangles)) == expected
    if name == "kwxport_test_vcolors.dae":
        # its textures live in ../X/: not followed, said once each; its vertex colours render
        assert lo.vertex_colors and len(lo.warnings) == 3
        assert all(w.startswith("reference-outside: init_from ./../X/") for w in lo.warnings)
    else:
        assert lo.warnings == []


def test_textured_dae_keeps_its_texture(tmp_path):
    """A Collada texture next to the file reaches the GLB (both renderers import it)."""
    from PIL import Image

    d = tmp_path / "tex"
    (d / "maps").mkdir(parents=True)
    Image.new("RGB", (8, 8), (200, 40, 40)).save(d / "maps" / "red tex.png")
    (d / "m.dae").write_bytes(_textured_dae(_asym(), "maps/red%20tex.png"))
    prep = prepare_input(d / "m.dae", _imp(tmp_path, "m"))
    assert prep.kind == "gltf" and prep.warnings == []
    glb = trimesh.load(prep.import_path, force="scene")
    mat = next(iter(glb.geometry.values())).visual.material
    assert mat.baseColorTexture is not None
    assert np.asarray(mat.baseColorTexture.convert("RGB"))[0, 0].tolist() == [200, 40, 40]


def test_dae_textures_held_to_the_image_limits(tmp_path):
    """Collada textures pass the same checks as every texture: a PNG declaring 60000² fails
    the object before anything decodes it; a corrupt one is dropped with a warning."""
    import struct
    import zlib

    ihdr = struct.pack(">IIBBBBB", 60000, 60000, 8, 2, 0, 0, 0)
    big = b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + b"IHDR" + ihdr + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))
    (tmp_path / "big.png").write_bytes(big + b"\0" * 64)
    (tmp_path / "bad.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"garbage" * 20)
    (tmp_path / "big.dae").write_bytes(_textured_dae(_asym(), "big.png"))
    (tmp_path / "bad.dae").write_bytes(_textured_dae(_asym(), "bad.png"))
    with pytest.raises(AssetError) as e:
        prepare_input(tmp_path / "big.dae", _imp(tmp_path, "big"))
    assert "texture big.png: PNG declares 60000×60000 = 3600000000 px, over job.max_texture_px" in str(e.value)
    prep = prepare_input(tmp_path / "bad.dae", _imp(tmp_path, "bad"))
    assert [w.split(":")[0] for w in prep.warnings] == ["texture-undecodable"], prep.warnings


def test_collada_files_pycollada_would_lose(tmp_path):
    """What real exporters write and pycollada drops the mesh for (assimp's teapots.DAE,
    library_animation_clips.dae, cube_emptyTags.dae): decimal commas, a skinned mesh placed by
    ``<instance_controller>``, a binding to a material that does not exist. Each converts to the
    same vertices as the plain file."""
    m = _asym()
    good = _textured_dae(m, "t.png")
    comma = re.sub(rb'(<float_array id="pos-a" count="\d+">)([^<]+)',
                   lambda g: g.group(1) + g.group(2).replace(b".", b","), good)
    skin = good.replace(b"<library_visual_scenes>", b'<library_controllers><controller id="c"><skin source="#g">'
                        b"<bind_shape_matrix>1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1</bind_shape_matrix></skin></controller>"
                        b"</library_controllers><library_visual_scenes>")
    skin = skin.replace(b'<instance_geometry url="#g">', b'<instance_controller url="#c"><skeleton>#root</skeleton>')
    skin = skin.replace(b"</instance_geometry>", b"</instance_controller>")
    nomat = good.replace(b'target="#mat"', b'target="#missing"')
    ref = None
    for name, data in (("good", good), ("comma", comma), ("skin", skin), ("nomat", nomat)):
        (tmp_path / f"{name}.dae").write_bytes(data)
        prep = prepare_input(tmp_path / f"{name}.dae", _imp(tmp_path, name))
        v = _vertex_set(trimesh.load(prep.import_path, force="scene").to_geometry().triangles)
        ref = v if ref is None else ref
        np.testing.assert_allclose(v, ref, atol=1e-6, err_msg=name)


def _coloured_dae(values: str) -> bytes:
    """The textured test file with a per-vertex COLOR source of ``values`` (RGB, one per
    vertex) and no texture bound, so the colours are what renders."""
    n = len(_asym().vertices)
    col = (f'<source id="col"><float_array id="col-a" count="{3 * n}">{values}</float_array><technique_common>'
           f'<accessor source="#col-a" count="{n}" stride="3"><param name="R" type="float"/><param name="G" '
           'type="float"/><param name="B" type="float"/></accessor></technique_common></source>')
    d = _textured_dae(_asym(), "t.png").replace(b'<vertices id="vtx">', col.encode() + b'<vertices id="vtx">')
    d = d.replace(b'<input semantic="VERTEX" source="#vtx" offset="0"/>',
                  b'<input semantic="VERTEX" source="#vtx" offset="0"/><input semantic="COLOR" source="#col" offset="0"/>')
    d = re.sub(rb"<library_images>.*</library_images>", b"", d, flags=re.S)
    return re.sub(rb"<bind_material>.*</bind_material>", b"", d, flags=re.S)


def test_collada_vertex_colours_nan_and_out_of_range(tmp_path):
    """Collada vertex colours render; NaN/inf ones (pycollada would read 0.0: black) are
    dropped and out-of-range ones clamped, each with a warning; the mesh renders either way."""
    n = len(_asym().vertices)
    files = {"ok": " ".join(["0 0.5 1"] * n), "nan": " ".join(["nan 0.5 1"] + ["0 0.5 1"] * (n - 1)),
             "big": " ".join(["0 2.0 1"] * n)}
    preps = {}
    for name, values in files.items():
        (tmp_path / f"{name}.dae").write_bytes(_coloured_dae(values))
        preps[name] = prepare_input(tmp_path / f"{name}.dae", _imp(tmp_path, name))
    assert _glb_colours(preps["ok"]) == {(0, 128, 255)} and preps["ok"].warnings == []
    assert _glb_colours(preps["nan"]) == set()
    assert preps["nan"].warnings == ["vertex-colors: Collada colour source col holds NaN/inf: vertex colours dropped"]
    assert _glb_colours(preps["big"]) == {(0, 255, 255)}
    assert [w.split(":")[0] for w in preps["big"].warnings] == ["vertex-colors"]


def _glb_colours(prep) -> set[tuple[int, ...]]:
    g = trimesh.load(prep.import_path, force="scene").to_geometry()
    return {tuple(c) for c in np.asarray(g.visual.vertex_colors)[:, :3]} if g.visual.kind == "vertex" else set()


def test_off_variants_and_colours(tmp_path):
    """COFF vertex colours (0..255) and per-face colours of mixed polygons reach the GLB; NOFF
    normals are skipped; a NaN colour drops the colours with a warning, the mesh renders."""
    quad = "0 0 0\n1 0 0\n1 1 0\n0 1 0\n0.5 0.5 1\n"
    files = {
        "v.off": "COFF\n4 2 0\n0 0 0 255 0 0 255\n1 0 0 255 0 0 255\n1 1 0 0 0 255 255\n0 1 0 0 0 255 255\n"
                 "3 0 1 2\n3 0 2 3\n",
        "f.off": f"OFF\n5 3 0\n{quad}4 0 1 2 3 0 1 0\n3 0 1 4 1 0 0\n3 2 3 4 1 0 0\n",
        "n.off": "NOFF\n3 1 0\n0 0 0 0 0 1\n1 0 0 0 0 1\n0 1 0 0 0 1\n3 0 1 2\n",
        "nan.off": "COFF\n3 1 0\n0 0 0 1 0 0 1\n1 0 0 nan 0 0 1\n0 1 0 1 0 0 1\n3 0 1 2\n",
    }
    preps = {}
    for name, text in files.items():
        (tmp_path / name).write_text(text)
        preps[name] = prepare_input(tmp_path / name, _imp(tmp_path, name))
    assert _glb_colours(preps["v.off"]) == {(255, 0, 0), (0, 0, 255)}
    assert _glb_colours(preps["f.off"]) == {(0, 255, 0), (255, 0, 0)}
    g = trimesh.load(preps["f.off"].import_path, force="scene").to_geometry()
    assert len(g.faces) == 4  # the quad fanned into 2
    assert _glb_colours(preps["n.off"]) == set() and preps["n.off"].warnings == []
    assert _glb_colours(preps["nan.off"]) == set()
    assert preps["nan.off"].warnings == ["vertex-colors: vertex colours: 1 of 3 vertices have NaN/inf colours: "
                                         "vertex colours dropped"]


def _package(model: str) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr("_rels/.rels", '<?xml version="1.0"?><Relationships xmlns="http://schemas.openxmlformats.org/'
                   'package/2006/relationships"><Relationship Target="/3D/model.model" Id="r0" '
                   'Type="http://schemas.microsoft.com/3dmanufacturing/2013/01/3dmodel"/></Relationships>')
        z.writestr("3D/model.model", model)
    return buf.getvalue()


def test_3mf_colours_components_and_instances(tmp_path):
    """Base-material colours per triangle reach the GLB as vertex colours; an object placed by
    two build items (one through a component) renders twice, each at its transform; a support
    structure is not part of the object; a file requiring an extension we do not read fails."""
    box = trimesh.creation.box()
    verts = "".join(f'<vertex x="{x}" y="{y}" z="{z}"/>' for x, y, z in box.vertices)
    tris = "".join(f'<triangle v1="{a}" v2="{b}" v3="{c}" pid="5" p1="{k % 2}"/>'
                   for k, (a, b, c) in enumerate(box.faces))
    model = f"""<?xml version="1.0" encoding="UTF-8"?>
<model unit="centimeter" xmlns="http://schemas.microsoft.com/3dmanufacturing/core/2015/02">
 <resources>
  <basematerials id="5"><base name="red" displaycolor="#FF0000"/><base name="blue" displaycolor="#0000FFFF"/></basematerials>
  <object id="1" type="model"><mesh><vertices>{verts}</vertices><triangles>{tris}</triangles></mesh></object>
  <object id="3" type="support"><mesh><vertices>{verts}</vertices><triangles>{tris}</triangles></mesh></object>
  <object id="2" type="model"><components><component objectid="1" transform="1 0 0 0 1 0 0 0 1 3 0 0"/></components></object>
 </resources>
 <build><item objectid="1"/><item objectid="2" transform="1 0 0 0 1 0 0 0 1 0 0 2"/><item objectid="3"/></build>
</model>"""
    (tmp_path / "c.3mf").write_bytes(_package(model))
    lattice = model.replace('<model unit="centimeter"', '<model xmlns:b="http://schemas.microsoft.com/3dmanufacturing/'
                            'beamlattice/2017/02" requiredextensions="b" unit="centimeter"')
    (tmp_path / "lattice.3mf").write_bytes(_package(lattice))
    with pytest.raises(AssetError, match="requires the extension http://schemas.microsoft.com/3dmanufacturing/"
                                         "beamlattice/2017/02, which orgdata does not read"):
        prepare_input(tmp_path / "lattice.3mf", _imp(tmp_path, "lattice"))
    assert format_of(tmp_path / "c.3mf").meters_per_unit(tmp_path / "c.3mf") == pytest.approx(0.01)
    prep = prepare_input(tmp_path / "c.3mf", _imp(tmp_path, "c"))
    g = trimesh.load(prep.import_path, force="scene").to_geometry()
    assert len(g.faces) == 24
    cols = {tuple(c) for c in np.asarray(g.visual.vertex_colors)[:, :3]}
    assert cols == {(255, 0, 0), (0, 0, 255)}
    # +Z up file, +Y up GLB: the second box 3 cm along x and 2 cm up (GLB +y)
    np.testing.assert_allclose(g.bounds, [[-0.5, -0.5, -0.5], [3.5, 2.5, 0.5]], atol=1e-6)


# --- budgets: from the file's own counts, before anything is converted ---------------------------
def _imp(base: Path, name: str) -> Path:
    """An empty import folder (what a renderer gives pre-flight)."""
    d = base / f"imp_{name}"
    d.mkdir()
    return d


def _budget_reason(path: Path, n: int) -> str:
    with pytest.raises(AssetError) as e:
        prepare_input(path, _imp(path.parent, f"{path.name}_{n}_{os.urandom(4).hex()}"), Limits(max_triangles=n))
    return str(e.value)


def test_triangle_budget_before_conversion(tmp_path, monkeypatch):
    m = trimesh.creation.icosphere(subdivisions=2)  # 320 triangles
    (tmp_path / "s.dae").write_bytes(_dae(m))
    (tmp_path / "s.3mf").write_bytes(_3mf(m))
    m.export(tmp_path / "s.off")
    _write_zip(tmp_path / "s.zip", {"inner/s.off": (tmp_path / "s.off").read_bytes()})
    for p in ("s.dae", "s.3mf", "s.off"):
        assert triangle_lower_bound(tmp_path / p) == 320, p
    # refused from the counts: the converter never runs
    import orgdata.meshes.convert as conv

    def boom(*a, **k):
        raise AssertionError("converted although the file states too many triangles")

    for mod in ("orgdata.meshes.collada", "orgdata.meshes.threemf", "orgdata.meshes.off"):
        monkeypatch.setattr(f"{mod}.write_glb", boom)
    monkeypatch.setattr(conv, "write_glb", boom)
    for p in ("s.dae", "s.3mf", "s.off", "s.zip"):
        reason = _budget_reason(tmp_path / p, 100)
        assert "320 triangles exceed the triangle budget job.max_triangles = 100" in reason, (p, reason)
    assert _budget_reason(tmp_path / "s.zip", 100).startswith("member inner/s.off: ")


def test_polygon_counts_are_a_lower_bound_then_exact(tmp_path):
    """Cube.off states 6 quads: 6 ≤ budget 10 passes the header check, the 12 triangles fail."""
    src = ASSETS / "Cube.off"
    assert triangle_lower_bound(src) == 6
    import shutil

    shutil.copy(src, tmp_path / "Cube.off")
    reason = _budget_reason(tmp_path / "Cube.off", 10)
    assert "12 triangles exceed" in reason


# --- bad files ------------------------------------------------------------------------------------
#: assimp's own bad OFF, test/models/OFF/invalid.off @ 21bea12 (BSD-3-Clause, assets/LICENSES.md),
#: byte for byte: kept here so that tests/assets holds only files that render.
ASSIMP_INVALID_OFF = b"OFF\n3 4\n0.1 0.2 0.3\n0.2 0.3 0.4\n0.3 0.4 0.5\n0\n2\r20\n4\n"
BOMB = b"""<?xml version="1.0"?>
<!DOCTYPE COLLADA [
 <!ENTITY a "aaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaa">
 <!ENTITY b "&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;">
 <!ENTITY c "&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;">
 <!ENTITY d "&c;&c;&c;&c;&c;&c;&c;&c;&c;&c;&c;&c;&c;&c;&c;&c;&c;&c;&c;&c;&c;&c;&c;&c;&c;&c;&c;&c;&c;&c;">
 <!ENTITY e "&d;&d;&d;&d;&d;&d;&d;&d;&d;&d;&d;&d;&d;&d;&d;&d;&d;&d;&d;&d;&d;&d;&d;&d;&d;&d;&d;&d;&d;&d;">
 <!ENTITY f "&e;&e;&e;&e;&e;&e;&e;&e;&e;&e;&e;&e;&e;&e;&e;&e;&e;&e;&e;&e;&e;&e;&e;&e;&e;&e;&e;&e;&e;&e;">
 <!ENTITY g "&f;&f;&f;&f;&f;&f;&f;&f;&f;&f;&f;&f;&f;&f;&f;&f;&f;&f;&f;&f;&f;&f;&f;&f;&f;&f;&f;&f;&f;&f;">
]>
<COLLADA xmlns="http://www.collada.org/2005/11/COLLADASchema" version="1.4.1"><asset><contributor><author>&g;</author></contributor></asset></COLLADA>
"""
XXE = b"""<?xml version="1.0"?>
<!DOCTYPE model [<!ENTITY x SYSTEM "file:///etc/hostname">]>
<model xmlns="http://schemas.microsoft.com/3dmanufacturing/core/2015/02" unit="millimeter"><metadata name="Title">&x;</metadata></model>
"""


def _bad_files(d: Path) -> dict[str, str]:
    """Bad files written into ``d``: name → the words its reason must hold."""
    d.mkdir()
    dae = _dae(_asym())
    (d / "truncated.dae").write_bytes(dae[: len(dae) // 2])
    (d / "garbage.dae").write_bytes(os.urandom(4096))
    (d / "bomb.dae").write_bytes(BOMB)
    (d / "notcollada.dae").write_bytes(b"<?xml version='1.0'?><svg/>")
    good = _textured_dae(_asym(), "t.png")
    (d / "nan.dae").write_bytes(re.sub(rb'(<float_array id="pos-a" count="\d+">)[-\d.]+', rb"\1NaN", good))
    (d / "library.dae").write_bytes(re.sub(rb"<scene>.*</scene>", b"", good, flags=re.S))
    tm = _3mf(_asym())
    (d / "truncated.3mf").write_bytes(tm[: len(tm) // 2])
    (d / "garbage.3mf").write_bytes(os.urandom(4096))
    with zipfile.ZipFile(io.BytesIO(tm)) as z:
        parts = {n: z.read(n) for n in z.namelist()}
    model = next(n for n in parts if n.lower().endswith(".model"))
    _write_zip(d / "bomb.3mf", {**parts, model: XXE})
    (d / "garbage.off").write_bytes(os.urandom(4096).replace(b"\x00", b"\x01"))
    (d / "invalid.off").write_bytes(ASSIMP_INVALID_OFF)
    (d / "nan.off").write_text("OFF\n3 1 0\n0 0 0\n1 nan 0\n0 1 0\n3 0 1 2\n")
    (d / "range.off").write_text("OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n")
    (d / "huge_counts.off").write_text("OFF\n2000000000 1 0\n0 0 0\n")
    return {
        "truncated.dae": "not a valid Collada file (XML:",
        "garbage.dae": "not a valid Collada file",
        "bomb.dae": "declares 7 XML entities (entity expansion is refused",
        "notcollada.dae": "root element <svg>",
        "nan.dae": "NaN/inf vertex coordinates (Collada source pos)",  # pycollada would read 0.0
        "library.dae": "Collada file has no <scene><instance_visual_scene>",
        "truncated.3mf": "not a valid 3MF file",
        "garbage.3mf": "not a valid 3MF file",
        "bomb.3mf": "declares 1 XML entity",
        "garbage.off": "not a valid OFF file",
        "invalid.off": "not a valid OFF file (face 0 lists 0 of 20 indices)",
        "nan.off": "NaN/inf vertex coordinates (vertex 1)",
        "range.off": "face index out of range",
        "huge_counts.off": "truncated OFF file",
    }


def test_bad_files_fail_with_their_reason(tmp_path):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    for name, words in _bad_files(tmp_path / "bad").items():
        with pytest.raises(AssetError) as e:
            prepare_input(tmp_path / "bad" / name, _imp(tmp_path, name))
        assert words in str(e.value), (name, str(e.value))
    # the bomb (30⁶ × 80 bytes ≈ 58 GB expanded) was refused without expanding it
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before < 200_000  # KiB


def test_bad_files_are_input_failures_in_a_run(tmp_path):
    """A run renders the good files and records each bad one as ``input`` with its reason."""
    bad = _bad_files(tmp_path / "in")
    _asym().export(tmp_path / "in" / "good.off")
    out = tmp_path / "ds"
    s = render_dataset([tmp_path / "in"], out, SPEC, workers=1, renderer="embree", progress=False)
    m = json.loads((out / "manifest.json").read_text())
    fails = {f["object_id"]: f for f in m["failures"]}
    assert objects_done(out) == ["good.off"] and s.exit_code == 0
    for name, words in bad.items():
        assert fails[name]["class"] == "input" and words in fails[name]["reason"], fails[name]


# --- archives ---------------------------------------------------------------------------------------
def test_zip_member_rules(tmp_path):
    m = _asym()
    obj = m.export(file_type="obj")
    cases = {
        "one.zip": ({"a/shape.obj": obj, "a/notes.txt": b"x", "__MACOSX/a/._shape.obj": b"junk",
                     ".hidden/x.obj": obj}, None),
        "several.zip": ({"a.obj": obj, "b/a.obj": obj, "c.off": m.export(file_type="off")},
                        "archive holds 3 mesh files (a.obj, b/a.obj, c.off)"),
        "none.zip": ({"readme.txt": b"x", "t.png": b"y"}, "archive holds no mesh file of a supported type (it holds .png, .txt"),
        "dotdot.zip": ({"../escape.obj": obj}, "is not a relative path inside the archive"),
        "absolute.zip": ({"/etc/x.obj": obj}, "is not a relative path inside the archive"),
        "drive.zip": ({"C:\\x\\a.obj": obj}, "is not a relative path inside the archive"),
        "backslash.zip": ({"sub\\..\\..\\a.obj": obj}, "is not a relative path inside the archive"),
    }
    for name, (members, want) in cases.items():
        _write_zip(tmp_path / name, members)
    _write_zip(tmp_path / "twice.zip", {"a.obj": obj, "./a.obj": b"v 0 0 0"})  # one name once normalised
    cases["twice.zip"] = ({}, "holds 'a.obj' twice ('a.obj' and './a.obj'): ambiguous")
    _write_zip(tmp_path / "link.zip", {"shape.obj": obj}, symlinks={"tex.png": "/etc/passwd"})
    cases["link.zip"] = ({}, "member 'tex.png' is a symlink: refused")
    (tmp_path / "garbage.zip").write_bytes(os.urandom(2048))
    cases["garbage.zip"] = ({}, "not a valid zip archive")
    z = (tmp_path / "one.zip").read_bytes()
    (tmp_path / "truncated.zip").write_bytes(z[: len(z) // 2])
    cases["truncated.zip"] = ({}, "not a valid zip archive")
    for name, (_, want) in cases.items():
        if want is None:
            prep = prepare_input(tmp_path / name, _imp(tmp_path, name))
            assert prep.kind == "obj" and prep.import_path.is_file()
            continue
        with pytest.raises(AssetError) as e:
            prepare_input(tmp_path / name, _imp(tmp_path, name))
        assert want in str(e.value), (name, str(e.value))
    # discovery lists the archive as one object; its up axis is its member's
    (tmp_path / "d").mkdir()
    _write_zip(tmp_path / "d" / "z.zip", {"m.dae": _dae(m, "Z")})
    assert [(a.object_id, a.up_axis) for a in discover([tmp_path / "d"]).assets] == [("z.zip", "z")]


def test_zip_bombs_refused_before_writing(tmp_path, monkeypatch):
    ratio = tmp_path / "ratio.zip"
    with zipfile.ZipFile(ratio, "w", zipfile.ZIP_DEFLATED, compresslevel=9) as z:
        z.writestr("big.obj", b"\0" * (64 << 20))  # 64 MiB of zeros: ~1000×
    many = tmp_path / "many.zip"
    with zipfile.ZipFile(many, "w", zipfile.ZIP_STORED) as z:
        for i in range(MAX_MEMBERS + 1):
            z.writestr(f"f{i}.txt", b"")
    total = tmp_path / "total.zip"  # the total cap, at 1 KiB: two incompressible 800-byte members
    _write_zip(total, {"a.obj": os.urandom(800), "b.png": os.urandom(800)})
    for p, want in ((ratio, f"over {MAX_RATIO}× (zip bomb guard)"),
                    (many, f"more than {MAX_MEMBERS} (zip bomb guard)"),
                    (total, "members exceed 1,024 bytes uncompressed (zip bomb guard)")):
        if p is total:
            monkeypatch.setattr("orgdata.meshes.archive.MAX_UNCOMPRESSED_BYTES", 1024)
        imp = _imp(tmp_path, p.stem)
        with pytest.raises(AssetError) as e:
            prepare_input(p, imp)
        assert want in str(e.value)
        assert not any(f.is_file() for f in imp.rglob("*")), "members were written before the checks"


# --- containment: nothing outside the asset's folder is opened --------------------------------------
def _hostile(tmp_path: Path):
    from test_containment import _png, _write_canaries

    outside = tmp_path / "outside"
    _write_canaries(outside, (0, 255, 0))
    c = outside.resolve()
    src = tmp_path / "in"
    m = _asym()
    dae = _textured_dae(m, "TEXTURE")
    tag = b"<init_from>TEXTURE</init_from>"
    refs = {"dae_abs": str(c / "canary.png"), "dae_file": (c / "canary.png").as_uri(),
            "dae_dotdot": "../../outside/canary.png", "dae_pct": "..%2F..%2Foutside%2Fcanary.png",
            "dae_win": "C:\\x\\..\\..\\outside\\canary.png", "dae_link": "tex.png"}
    for name, ref in refs.items():
        (src / name).mkdir(parents=True)
        (src / name / "m.dae").write_bytes(dae.replace(tag, f"<init_from>{ref}</init_from>".encode()))
    (src / "dae_link" / "tex.png").symlink_to(c / "canary.png")
    (src / "dae_inside").mkdir()
    (src / "dae_inside" / "m.dae").write_bytes(dae.replace(tag, b"<init_from>t.png</init_from>"))
    _png(src / "dae_inside" / "t.png", (40, 120, 200))
    # archives: a member mesh whose references climb out of the extracted tree, a symlink member
    obj = m.export(file_type="obj", include_texture=False)
    (src / "zips").mkdir()
    _write_zip(src / "zips" / "mtl_out.zip", {"a/m.obj": f"mtllib ../../../../outside/canary.mtl\n{obj}".encode()})
    _write_zip(src / "zips" / "map_out.zip", {"m.obj": f"mtllib m.mtl\nusemtl x\n{obj}".encode(),
                                            "m.mtl": f"newmtl x\nmap_Kd {c / 'canary.png'}\n".encode()})
    _write_zip(src / "zips" / "link.zip", {"m.obj": obj.encode()}, symlinks={"t.png": str(c / "canary.png")})
    _write_zip(src / "zips" / "dotdot.zip", {"m.obj": obj.encode(), "../../outside/canary.png": b"x"})
    expected = {f"{k}/m.dae": "warn" for k in refs} | {"dae_inside/m.dae": "ok",
                                                       "zips/mtl_out.zip": "warn", "zips/map_out.zip": "warn",
                                                       "zips/link.zip": "input", "zips/dotdot.zip": "input"}
    return src, outside, expected


@pytest.mark.parametrize("renderer", ["embree", pytest.param("blender", marks=pytest.mark.blender)])
def test_canary_never_read(tmp_path, renderer):
    from test_containment import _OpenWatch, check_canary_run

    src, outside, expected = _hostile(tmp_path)
    spec = dataclasses.replace(SPEC, image=dataclasses.replace(SPEC.image, width=32, height=32))
    watch = _OpenWatch(outside)
    try:
        out = tmp_path / "ds"
        s = render_dataset([src], out, spec, seed=0, workers=1, renderer=renderer, progress=False)
        events = watch.events()
    finally:
        watch.close()
    check_canary_run(out, events, expected,
                     lambda reason: "refused" in reason or "not a relative path" in reason)
    assert s.exit_code == 0
