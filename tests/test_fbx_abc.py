"""FBX and Alembic: real licensed files rendered by Blender with the alignment bounds, the
triangle budget before import, bad files as ``input``, texture containment (inotify canary),
``--up-axis auto`` and the file's units on the row. Licences: tests/assets/LICENSES.md."""
from __future__ import annotations

import dataclasses
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from orgdata.dataset.records import read_left_out
from orgdata.meshes import AssetError, Limits, discover, file_meters_per_unit, prepare_input, triangle_lower_bound
from orgdata.meshes.fbx import fbx_up_axis, read_fbx
from orgdata.dataset.records import objects_done

ASSETS = Path(__file__).parent / "assets"
SPIDER = ASSETS / "fbx" / "spider" / "spider.fbx"  # binary FBX 7.4, external textures (absolute paths)
EMBEDDED = ASSETS / "fbx" / "box_embedded_ascii.fbx"  # ASCII FBX 7.4, Z-up, an embedded PNG
BOX = ASSETS / "fbx" / "box_binary.fbx"  # binary FBX 7.4, no GlobalSettings axis
HAND_ABC = ASSETS / "abc" / "hand_lowres.abc"  # Ogawa, exported from hand_lowres.obj


# --- pre-flight, no bpy ----------------------------------------------------------------------
def test_fbx_reader_facts_of_real_files():
    assert [read_fbx(p).binary for p in (SPIDER, EMBEDDED, BOX)] == [True, False, True]
    # spider: 19 meshes of 1368 triangles in all (Blender counts the same after import)
    assert triangle_lower_bound(SPIDER) == 1368 and triangle_lower_bound(EMBEDDED) == 8
    assert fbx_up_axis(SPIDER) == "y" and fbx_up_axis(EMBEDDED) == "z"
    assert file_meters_per_unit(SPIDER) == pytest.approx(0.01) and file_meters_per_unit(EMBEDDED) == 1.0
    assert file_meters_per_unit(ASSETS / "spot.obj") is None and triangle_lower_bound(HAND_ABC) is None


def test_fbx_budget_fails_before_import(tmp_path):
    with pytest.raises(AssetError, match=r"1368 triangles exceed the triangle budget job.max_triangles = 1000"):
        prepare_input(SPIDER, tmp_path, Limits(max_triangles=1000))
    assert list(tmp_path.iterdir()) == []  # nothing was even copied


def test_binary_fbx_declaring_more_than_its_bytes_is_refused(tmp_path):
    """A compressed array's header claims 10⁹ elements behind a few bytes: refused before ufbx
    allocates them."""
    data = bytearray(BOX.read_bytes())
    i = data.index(b"PolygonVertexIndex") + len(b"PolygonVertexIndex")
    assert chr(data[i]) == "i"
    length, enc, clen = np.frombuffer(bytes(data[i + 1:i + 13]), "<u4")
    data[i + 1:i + 9] = np.array([10 ** 9, 1], "<u4").tobytes()
    p = tmp_path / "bomb.fbx"
    p.write_bytes(bytes(data))
    with pytest.raises(AssetError, match="declares 1000000000 elements, more than its"):
        prepare_input(p, tmp_path / "imp", Limits())


BAD_FBX = {
    "garbage.fbx": (lambda: b"\x00\x01garbage" * 50, "neither the binary nor the ASCII FBX header"),
    "truncated_binary.fbx": (lambda: BOX.read_bytes()[:9000], "truncated"),
    "truncated_ascii.fbx": (lambda: EMBEDDED.read_bytes()[:300000], "truncated (a string at byte"),
    "cut_ascii.fbx": (lambda: EMBEDDED.read_bytes()[:EMBEDDED.read_bytes().rindex(b"}")], "truncated (node"),
    # assimp's transparentTest.fbx has this header: spaces where the NUL and 0x1a belong
    "bad_header.fbx": (lambda: b"Kaydara FBX Binary   \x1a " + BOX.read_bytes()[23:], "damaged binary header"),
    "empty.fbx": (lambda: b"", "empty file"),
}


def _ogawa_fuzzer_files():
    return sorted((Path(__file__).parent / "assets_invalid" / "abc").glob("*.abc"))


BAD_ABC = {
    "hdf5.abc": (lambda: b"\x89HDF\r\n\x1a\n" + b"\x00" * 100, "HDF5 Alembic archive"),
    "truncated.abc": (lambda: HAND_ABC.read_bytes()[:40000], "lies outside the file"),
    "open.abc": (lambda: HAND_ABC.read_bytes()[:5] + b"\x00" + HAND_ABC.read_bytes()[6:], "never closed"),
    "text.abc": (lambda: b"not alembic\n", "no Ogawa header"),
}


@pytest.mark.parametrize("name", sorted(BAD_FBX) + sorted(BAD_ABC))
def test_bad_file_is_input_naming_the_reason(tmp_path, name):
    make, why = {**BAD_FBX, **BAD_ABC}[name]
    p = tmp_path / name
    p.write_bytes(make())
    (tmp_path / "imp").mkdir()
    with pytest.raises(AssetError, match=re.escape(why)):
        prepare_input(p, tmp_path / "imp", Limits())


def test_alembic_fuzzer_files_that_abort_blender_are_refused_first(tmp_path):
    """Real files from the Alembic project's fuzzer corpus: each aborts or crashes a Blender
    process that imports it (SIGABRT/SIGSEGV, measured); pre-flight refuses them."""
    files = _ogawa_fuzzer_files()
    assert len(files) >= 3
    for p in files:
        with pytest.raises(AssetError, match="not a valid Alembic file"):
            prepare_input(p, tmp_path, Limits())


def test_up_axis_auto_takes_the_file_axis_and_explicit_wins(tmp_path):
    for p in (SPIDER, EMBEDDED):
        shutil.copy(p, tmp_path / p.name)
    shutil.copy(ASSETS / "spot.obj", tmp_path / "spot.obj")
    shutil.copy(ASSETS / "BoxTextured.glb", tmp_path / "box.glb")
    axes = {a.object_id: a.up_axis for a in discover([tmp_path]).assets}
    assert axes == {"spider.fbx": "y", "box_embedded_ascii.fbx": "z", "spot.obj": "y", "box.glb": "y"}
    assert {a.object_id: a.up_axis for a in discover([tmp_path], up_axis="auto").assets} == axes
    # explicit axes override what the file states; glTF keeps +Y (its specification)
    assert {a.object_id: a.up_axis for a in discover([tmp_path], up_axis="y").assets} == {
        "spider.fbx": "y", "box_embedded_ascii.fbx": "y", "spot.obj": "y", "box.glb": "y"}
    assert {a.object_id: a.up_axis for a in discover([tmp_path], up_axis="z").assets} == {
        "spider.fbx": "z", "box_embedded_ascii.fbx": "z", "spot.obj": "z", "box.glb": "y"}


def test_up_axis_auto_keeps_old_plans(tmp_path):
    """Plans of folders without axis metadata are the same as before ``auto`` (the default):
    a resume of an old dataset is not refused."""
    from click.testing import CliRunner

    from orgdata.cli import main

    src = tmp_path / "in"
    src.mkdir()
    shutil.copy(ASSETS / "spot.obj", src / "spot.obj")
    shutil.copy(ASSETS / "BoxTextured.glb", src / "box.glb")
    plans = []
    for extra in ([], ["--up-axis", "y"], ["--up-axis", "auto"]):
        out = tmp_path / f"p{len(plans)}"
        r = CliRunner().invoke(main, ["plan", str(src), "--out", str(out), "--spec", "test",
                                      "--renderer", "embree", *extra])
        assert r.exit_code == 0, r.output
        plans.append(json.loads((out / "plan.json").read_text()))
    assert plans[0] == plans[1] == plans[2]
    assert all(len(o) == 3 for o in plans[0]["objects"])  # no axis item: y, as before


def test_old_rows_read_meters_per_unit_as_nan():
    from orgdata.dataset.format import SCHEMA, record_to_row

    assert SCHEMA.field("meters_per_unit").type == "double"
    rec = {"object_id": "a", "view": 0, "source": "a.obj", "seed": 0, "width": 1, "height": 1,
           "vfov_deg": 50.0, "pitch_deg": 0.0, "roll_deg": 0.0, "yaw_deg": 0.0, "K": [0.0] * 9,
           "R": [0.0] * 9, "camera_position": [0.0] * 3, "object_to_world": [0.0] * 16}
    assert np.isnan(record_to_row(rec, decode=False).meters_per_unit)


# --- Blender --------------------------------------------------------------------------------
bpy_needed = pytest.mark.blender


@pytest.fixture(scope="module")
def session(blender_session):
    return blender_session


@bpy_needed
@pytest.mark.parametrize("path", [SPIDER, EMBEDDED, BOX, HAND_ABC], ids=lambda p: p.name)
def test_real_files_render_aligned(session, path):
    from test_blender import _check_alignment

    # The spider's thin legs are mostly rim at 128² (IoU 0.972 there, every mismatch on the
    # rim); it stands on 8 leg tips that pixel-centre rays of one view seldom hit (6.0e-3 at
    # 256²; the vertices reach z = 0 exactly, asserted to 1e-5).
    spider = path == SPIDER
    lo, rows = _check_alignment(session, path, views=1, size=256 if spider else 128,
                                lowest_tol=1e-2 if spider else 2e-3)
    assert lo.warnings == []
    if path == SPIDER:  # textures named by absolute paths, found beside the file
        assert lo.n_meshes == 19 and not lo.untextured and len(lo.triangles) == 1368
    if path == EMBEDDED:  # the embedded PNG comes through, packed
        import bpy

        assert not lo.untextured
        assert [im.packed_file is not None for im in bpy.data.images if im.source == "FILE"] == [True]


@bpy_needed
def test_alembic_budget_after_import(session):
    with pytest.raises(AssetError, match="1602 triangles exceed the triangle budget"):
        session.load_object(HAND_ABC, limits=Limits(max_triangles=1000))


@bpy_needed
def test_fbx_budget_fails_before_blender_imports(session):
    import bpy

    with pytest.raises(AssetError, match="1368 triangles exceed"):
        session.load_object(SPIDER, limits=Limits(max_triangles=1000))
    assert len(bpy.data.objects) == 0 and len(bpy.data.meshes) == 0


def _export_fbx(obj: Path, out: Path, up: str) -> None:
    """The OBJ (Y-up) as an FBX whose GlobalSettings say ``up`` (Blender's exporter turns the
    coordinates to match)."""
    import bpy

    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.wm.obj_import(filepath=str(obj), forward_axis="NEGATIVE_Z", up_axis="Y")
    fw = {"Y": "-Z", "Z": "Y"}[up.upper()]
    r = bpy.ops.export_scene.fbx(filepath=str(out), axis_up=up.upper(), axis_forward=fw, bake_anim=False,
                                 add_leaf_bones=False, object_types={"MESH"}, path_mode="STRIP")
    assert "FINISHED" in r


@bpy_needed
def test_fbx_y_up_and_z_up_headers_both_stand_upright(session, tmp_path):
    """The same mesh as an FBX that says Y-up and one that says Z-up (coordinates turned to
    match) both import as the OBJ does; an explicit --up-axis overrides the header."""
    from test_blender import SPEC

    from orgdata.geometry.sampler import sample_view
    from orgdata.geometry.tracer import Tracer

    obj = ASSETS / "hand_lowres.obj"
    for up in ("y", "z"):
        _export_fbx(obj, tmp_path / f"hand_{up}up.fbx", up)
    assert [fbx_up_axis(tmp_path / f"hand_{u}up.fbx") for u in "yz"] == ["y", "z"]

    def box(tris):
        P = tris.reshape(-1, 3)
        return np.concatenate([P.min(0), P.max(0)])

    ref = session.load_object(obj).triangles
    ref_lying = session.load_object(obj, up_axis="z").triangles
    for up in ("y", "z"):
        got = session.load_object(tmp_path / f"hand_{up}up.fbx", up_axis=up).triangles
        np.testing.assert_allclose(box(got), box(ref), atol=1e-4)
        # the rendered silhouette is the OBJ's traced one
        c = (box(ref)[:3] + box(ref)[3:]) / 2
        r = float(np.linalg.norm(ref.reshape(-1, 3) - c, axis=1).max())
        sv = sample_view(SPEC.camera, 64, 64, 7, "hand", 0, c, r)
        from orgdata.geometry.sampler import sample_lights

        lights, world = sample_lights(SPEC.lights, 7, "hand", 0, c, r)
        out = session.render_view(sv.camera, lights, world, dataclasses.replace(SPEC.render, samples=8))
        mask = Tracer(ref).trace(sv.camera).mask
        alpha = out.rgba[..., 3] > 127
        assert (alpha & mask).sum() / (alpha | mask).sum() >= 0.95, up
    # an explicit axis overrides the header: the Y-up file read as Z-up lies as the OBJ read so
    got = session.load_object(tmp_path / "hand_yup.fbx", up_axis="z").triangles
    np.testing.assert_allclose(box(got), box(ref_lying), atol=1e-4)
    assert not np.allclose(box(ref_lying), box(ref), atol=1e-2)


# --- containment: inotify canary ---------------------------------------------------------------
def _hostile_binary(src: Path, dst: Path, rel: str, name: str | None = None) -> None:
    """spider.fbx with every Video/Texture path replaced: ``RelativeFilename`` = ``rel``,
    every other path = ``name`` (default ``rel``)."""
    from orgdata.meshes.fbx import _objects, _path_slots, _rewrite

    f = read_fbx(src)
    edits = {}
    for o in _objects(f):
        if o.name in ("Video", "Texture"):
            for node, i, _ in _path_slots(o):
                edits[(id(node), i)] = rel if node.name.lower() == "relativefilename" else (name or rel)
    assert len(edits) >= 8
    dst.parent.mkdir(parents=True, exist_ok=True)
    dst.write_bytes(_rewrite(f, edits, set()))


def _hostile_ascii(dst: Path, rel: str, absolute: str) -> None:
    """box_embedded_ascii.fbx without its embedded image, naming the canary instead (Windows
    separators in the relative path, an absolute FileName and Path property)."""
    t = EMBEDDED.read_text(encoding="utf-8", errors="surrogateescape")
    t = re.sub(r'Content: ,\s*"[^"]*"', 'Content: ""', t)
    t = re.sub(r'RelativeFilename: "[^"]*"', lambda m: f'RelativeFilename: "{rel}"', t)
    t = re.sub(r'(File[nN]ame): "[^"]*"', lambda m: f'{m.group(1)}: "{absolute}"', t)
    t = re.sub(r'(P: "Path", "KString", "XRefUrl", "", )"[^"]+"', lambda m: f'{m.group(1)}"{absolute}"', t)
    dst.parent.mkdir(parents=True, exist_ok=True)
    dst.write_text(t, encoding="utf-8", errors="surrogateescape")


@bpy_needed
def test_fbx_textures_never_read_outside_the_folder(tmp_path):
    """inotify on a canary folder: Blender's FBX importer opens nothing in it, whatever path
    the file gives (``..``, ``..\\`` Windows separators, absolute, a symlink out), and the
    objects render untextured with a ``reference-outside`` warning; embedded and inside
    textures come through. The same run records each file's units."""
    from _shards import shard_rows
    from test_containment import MARKER, _OpenWatch, _png

    from orgdata.pipeline.run import render_dataset
    from orgdata.spec import load_spec

    outside = tmp_path / "outside"
    outside.mkdir()
    _png(outside / "canary.png", (0, 255, 0))
    png = (outside / "canary.png").resolve()
    src = tmp_path / "in"
    _hostile_binary(SPIDER, src / "bin_dotdot" / "spider.fbx", "../../outside/canary.png", str(png))
    _hostile_binary(SPIDER, src / "bin_link" / "spider.fbx", "tex.png")
    (src / "bin_link" / "tex.png").symlink_to(png)
    _hostile_ascii(src / "ascii_win" / "box.fbx", r"..\..\outside\canary.png", str(png))
    _hostile_ascii(src / "ascii_abs" / "box.fbx", str(png), "C:\\Users\\x\\..\\..\\outside\\canary.png")
    shutil.copytree(SPIDER.parent, src / "inside")  # textures beside the file: followed
    shutil.copy(EMBEDDED, src / "embedded.fbx")  # the packed image comes through
    spec = load_spec("test").with_overrides(views=1)
    spec = dataclasses.replace(spec, image=dataclasses.replace(spec.image, width=32, height=32))
    watch = _OpenWatch(outside)
    try:
        out = tmp_path / "ds"
        s = render_dataset([src], out, spec, seed=0, workers=1, renderer="blender", progress=False)
        events = watch.events()
    finally:
        watch.close()
    assert events == [], f"files in the canary folder were opened: {events}"
    assert s.exit_code == 0
    m = json.loads((out / "manifest.json").read_text())
    rows = {oid: r for (oid, _), r in shard_rows(out).items()}
    hostile = ["ascii_abs/box.fbx", "ascii_win/box.fbx", "bin_dotdot/spider.fbx", "bin_link/spider.fbx"]
    assert objects_done(out) == sorted(hostile + ["embedded.fbx", "inside/spider.fbx"])
    for oid in hostile:
        assert any(w.startswith("reference-outside: ") for w in rows[oid]["warnings"]), (oid, rows[oid]["warnings"])
    assert rows["ascii_win/box.fbx"]["untextured"] and rows["ascii_abs/box.fbx"]["untextured"]
    for oid in ("embedded.fbx", "inside/spider.fbx"):
        assert not rows[oid]["untextured"] and not rows[oid]["warnings"], (oid, rows[oid]["warnings"])
    for r in rows.values():
        for v in r.values():
            if isinstance(v, (bytes, str)):
                assert MARKER not in (v if isinstance(v, bytes) else v.encode())
    # the file's own units and axis, per row
    assert rows["inside/spider.fbx"]["meters_per_unit"] == pytest.approx(0.01)
    assert rows["embedded.fbx"]["meters_per_unit"] == 1.0 and rows["embedded.fbx"]["up_axis"] == "z"
    assert rows["inside/spider.fbx"]["up_axis"] == "y"


def test_embree_run_lists_blender_only_files_left_out(tmp_path):
    """With --renderer embree, FBX and Alembic files are not objects: the plan, the summary and
    the manifest list them with the reason; an OBJ beside them renders with NaN units."""
    from _shards import shard_rows

    from orgdata.pipeline.run import render_dataset
    from orgdata.spec import load_spec

    src = tmp_path / "in"
    src.mkdir()
    shutil.copy(BOX, src / "box.fbx")
    shutil.copy(HAND_ABC, src / "hand.abc")
    shutil.copy(ASSETS / "hand_lowres.obj", src / "hand.obj")
    found = discover([src], renderer="embree")
    out = tmp_path / "ds"
    s = render_dataset([src], out, load_spec("test").with_overrides(views=1), seed=0, workers=1,
                       renderer="embree", progress=False, assets=found.assets, left_out=found.left_out)
    assert s.exit_code == 0
    m = json.loads((out / "manifest.json").read_text())
    assert {x["path"]: x["reason"] for x in read_left_out(out)} == {
        "box.fbx": "FBX needs the blender renderer", "hand.abc": "Alembic needs the blender renderer"}
    assert ".abc: 1 file, Alembic needs the blender renderer (hand.abc)" in s.table()
    assert objects_done(out) == ["hand.obj"]
    (row,) = shard_rows(out).values()
    assert np.isnan(row["meters_per_unit"]) and row["up_axis"] == "y"


def test_validate_checks_meters_per_unit():
    from orgdata.tools.validate import _quality_problems

    def problems(v):
        return [m for c, m in _quality_problems({"meters_per_unit": v}, None, None) if "meters_per_unit" in m]

    assert problems(float("nan")) == [] and problems(0.01) == []
    assert problems(-1.0) and problems(0.0) and problems(float("inf"))


def test_fbx_embedded_texture_held_to_the_pixel_budget(tmp_path):
    with pytest.raises(AssetError, match=r"texture embedded image uv_test.png: PNG declares .* over job.max_texture_px = 1000"):
        prepare_input(EMBEDDED, tmp_path, Limits(max_texture_px=1000))
    imp = tmp_path / "small"
    imp.mkdir()
    prep = prepare_input(EMBEDDED, imp, Limits(texture_max_side_px=16))
    assert [w.split(":")[0] for w in prep.warnings] == ["texture-downscaled"]
    copy = read_fbx(prep.import_path)
    from orgdata.meshes.fbx import _content, _objects, _path_slots

    (video,) = [o for o in _objects(copy) if o.name == "Video"]
    assert _content(copy, video) is None  # the small copy replaces the packed original
    names = {t for o in _objects(copy) if o.name in ("Video", "Texture") for _, _, t in _path_slots(o)}
    (name,) = names
    from PIL import Image

    assert max(Image.open(imp / name).size) == 16


def test_object_table_rows_blender_only_are_left_out_with_embree(tmp_path):
    from orgdata.pipeline.objects import select_assets

    shutil.copy(BOX, tmp_path / "box.fbx")
    shutil.copy(ASSETS / "spot.obj", tmp_path / "spot.obj")
    table = tmp_path / "objects.jsonl"
    table.write_text('{"object_id": "f", "path": "box.fbx", "up_axis": "auto"}\n'
                     '{"object_id": "o", "path": "spot.obj"}\n')
    assets, _, left = select_assets([], str(table), renderer="embree")
    assert [a.object_id for a in assets] == ["o"]
    assert [(x.path, x.reason) for x in left] == [("f", "FBX needs the blender renderer")]
    assets, _, left = select_assets([], str(table), renderer="blender")
    assert [(a.object_id, a.up_axis) for a in assets] == [("f", "y"), ("o", "y")] and left == []


@bpy_needed
def test_images_from_paths_outside_the_import_folder_are_dropped(session, tmp_path):
    """The second line behind the sanitised copy: an image an importer made from a path
    pre-flight did not rewrite is removed (nodes and image) before its pixels are read."""
    import bpy

    from orgdata.blender.evaluated import _judge_images, allowed_roots
    from orgdata.meshes import Limits, PreparedInput

    session.load_object(BOX)
    imp = tmp_path / "imp"
    imp.mkdir()
    (imp / "ok.png").write_bytes(b"")
    outside = bpy.data.images.new("far", 4, 4)
    outside.source, outside.filepath = "FILE", str(tmp_path / "elsewhere" / "far.png")
    inside = bpy.data.images.new("near", 4, 4)
    inside.source, inside.filepath = "FILE", str(imp / "ok.png")
    mat = bpy.data.materials.new("m")
    node = mat.node_tree.nodes.new("ShaderNodeTexImage")
    node.image = outside
    warnings: list[str] = []
    _judge_images(allowed_roots(PreparedInput(BOX, imp / "box.fbx", "fbx")), Limits(), warnings)
    assert [im.name for im in bpy.data.images] == ["near"]
    assert not any(n.bl_idname == "ShaderNodeTexImage" for n in mat.node_tree.nodes)
    assert warnings == [f"reference-outside: image {tmp_path / 'elsewhere' / 'far.png'} not followed "
                        "(outside the asset folder)"]
