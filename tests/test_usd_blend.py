"""USD (USDA, USDC, USDZ) and .blend files: real licensed files render aligned with the traced
labels, the file's counts hold the triangle budget before import, up axis and units are read,
bad files fail as ``input`` with the reason, no script inside a file ever runs, and nothing
outside the asset's folder is opened (inotify canary). Assets: tests/assets/LICENSES.md."""
from __future__ import annotations

import dataclasses
import gzip
import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.blender
bpy = pytest.importorskip("bpy")
pytest.importorskip("pxr")

from test_blender import SPEC, _check_alignment, _reason  # noqa: E402
from test_containment import _OpenWatch  # noqa: E402

from orgdata.blender import AssetError  # noqa: E402
from orgdata.blender import importing  # noqa: E402
from orgdata.geometry.sampler import sample_lights, sample_view  # noqa: E402
from orgdata.meshes import Limits, format_of, prepare_input  # noqa: E402
from orgdata.meshes.preflight import triangle_lower_bound  # noqa: E402

ASSETS = Path(__file__).parent / "assets"
SIZE = 128


@pytest.fixture
def session(blender_session):
    """conftest's Blender session (one per test process)."""
    return blender_session


def _usdc_from_package(tmp_path: Path) -> Path:
    """CesiumMan's root layer (a USDC crate) and its texture, unpacked beside it."""
    with zipfile.ZipFile(ASSETS / "CesiumMan.usdz") as z:
        z.extractall(tmp_path / "pkg")
    return tmp_path / "pkg" / "CesiumMan.imported.usdc"


def _asset(tmp_path: Path, name: str) -> Path:
    return _usdc_from_package(tmp_path) if name == "CesiumMan.imported.usdc" else ASSETS / name


# --- real files render aligned ------------------------------------------------------------
@pytest.mark.parametrize("name", ["UtahTeapot.usd", "CesiumMan.usdz", "CesiumMan.imported.usdc",
                                  "BlenderDefault_250_Compressed.blend", "CubeHierarchy_248.blend",
                                  "HUMAN.blend"])
def test_alignment_usd_blend(session, tmp_path, name):
    path = _asset(tmp_path, name)
    lo, rows = _check_alignment(session, path, views=1, size=SIZE)
    if name.startswith("CesiumMan"):
        # a skinned figure; its USD preview surface with the (packed) texture comes through
        assert lo.n_meshes == 1 and not lo.untextured and lo.warnings == []
        imgs = [n.image for m in bpy.data.materials if m.node_tree for n in m.node_tree.nodes
                if n.bl_idname == "ShaderNodeTexImage" and n.image is not None]
        assert imgs and all(tuple(i.size) != (0, 0) for i in imgs)
    elif name == "CubeHierarchy_248.blend":
        assert lo.n_meshes == 11  # a 2.48 file: every mesh of the hierarchy, lamp and camera dropped
    elif name == "HUMAN.blend":  # its image is an absolute Windows path: never followed
        assert lo.warnings == ["reference-outside: image C:\\Users\\Tobias\\Pictures\\human-proportion2.jpeg "
                               "not followed (outside the asset folder)"]
    else:
        assert lo.warnings == []


def test_registry_renderers_and_facts(tmp_path):
    for s in (".usd", ".usda", ".usdc", ".usdz", ".blend"):
        assert format_of(f"x{s.upper()}").renderers == frozenset({"blender"})
    up = tmp_path / "z.usda"
    up.write_text('#usda 1.0\n(\n    upAxis = "Z"\n    metersPerUnit = 0.025\n)\n')
    assert format_of(up).up_axis(up) == "z" and format_of(up).meters_per_unit(up) == 0.025
    bare = tmp_path / "bare.usda"
    bare.write_text("#usda 1.0\n")
    assert format_of(bare).up_axis(bare) == "y" and format_of(bare).meters_per_unit(bare) == 0.01  # USD fallbacks
    teapot = ASSETS / "UtahTeapot.usd"
    assert format_of(teapot).up_axis(teapot) == "y" and format_of(teapot).meters_per_unit(teapot) == 1.0
    z = ASSETS / "CesiumMan.usdz"
    assert format_of(z).up_axis(z) == "y" and format_of(z).meters_per_unit(z) == 1.0
    b = ASSETS / "HUMAN.blend"
    assert format_of(b).up_axis(b) == "z" and format_of(b).meters_per_unit(b) == 1.0


def test_blend_unit_scale_and_counts(session, tmp_path):
    """A file written by Blender 5 (zstd-compressed): its unit scale and face counts are read
    without bpy, and agree with what Blender imports."""
    path = tmp_path / "scaled.blend"
    _write_blend(path, n_cubes=3, scale_length=0.25, compress=True)
    assert path.read_bytes()[:4] == b"\x28\xb5\x2f\xfd"
    fmt = format_of(path)
    assert fmt.meters_per_unit(path) == 0.25
    assert triangle_lower_bound(path) == 36
    lo = session.load_object(path)
    assert len(lo.triangles) == 36 and lo.n_meshes == 3


# --- triangle budget before import ---------------------------------------------------------
@pytest.mark.parametrize("name", ["UtahTeapot.usd", "CesiumMan.usdz", "CesiumMan.imported.usdc",
                                  "CubeHierarchy_248.blend", "HUMAN.blend"])
def test_budget_before_import(session, tmp_path, name):
    path = _asset(tmp_path, name)
    n = triangle_lower_bound(path)
    lo = session.load_object(path)
    if name == "HUMAN.blend":  # a subdivision modifier: the file's count is a lower bound
        assert 0 < n < len(lo.triangles)
    else:  # the others state exactly what renders
        assert n == len(lo.triangles)
    with pytest.raises(AssetError, match=f"{n} triangles exceed the triangle budget"):
        prepare_input(path, tmp_path / "imp", Limits(max_triangles=n - 1))
    if name == "HUMAN.blend":  # the budget holds what renders: the evaluated subdivision
        with pytest.raises(AssetError, match=f"{len(lo.triangles)} triangles exceed the triangle budget"):
            session.load_object(path, limits=Limits(max_triangles=n))
    session.load_object(path, limits=Limits(max_triangles=len(lo.triangles)))


def test_usda_counts_and_up_axis_honoured(session, tmp_path):
    """A hand-written tall box (2 along the up axis): Y-up and Z-up stages both stand upright,
    and a quad and a pentagon count 2 + 3 triangles."""
    for up in ("Y", "Z"):
        p = tmp_path / f"box_{up}.usda"
        p.write_text(_usda_box(up))
        assert triangle_lower_bound(p) == 12
        lo = session.load_object(p)
        ext = np.ptp(lo.triangles.reshape(-1, 3), axis=0)
        np.testing.assert_allclose(ext, [0.5, 0.5, 1.0], atol=1e-6)
    poly = tmp_path / "poly.usda"
    poly.write_text('#usda 1.0\ndef Mesh "m"\n{\n    int[] faceVertexCounts = [4, 5]\n'
                    '    int[] faceVertexIndices = [0, 1, 2, 3, 0, 1, 2, 3, 4]\n'
                    '    point3f[] points = [(0,0,0), (1,0,0), (1,1,0), (0,1,0), (0.5,1.5,0)]\n}\n')
    assert triangle_lower_bound(poly) == 5


def _usda_box(up: str) -> str:
    """A 1 × 1 × 2 box, its long side along ``up``."""
    import trimesh

    ext = (1.0, 2.0, 1.0) if up == "Y" else (1.0, 1.0, 2.0)
    m = trimesh.creation.box(extents=ext)
    pts = ", ".join(f"({x:g}, {y:g}, {z:g})" for x, y, z in m.vertices)
    idx = ", ".join(str(int(i)) for i in m.faces.ravel())
    counts = ", ".join(["3"] * len(m.faces))
    return (f'#usda 1.0\n(\n    upAxis = "{up}"\n    metersPerUnit = 1\n)\ndef Mesh "box"\n{{\n'
            f"    int[] faceVertexCounts = [{counts}]\n    int[] faceVertexIndices = [{idx}]\n"
            f"    point3f[] points = [{pts}]\n}}\n")


# --- bad files ------------------------------------------------------------------------------
def test_bad_usd_files(session, tmp_path):
    garbage = tmp_path / "garbage.usda"
    garbage.write_text("#usda 1.0\ndef Mesh \"m\" {{{ nonsense\n")
    assert "unreadable USD file" in _reason(session, garbage)
    with zipfile.ZipFile(ASSETS / "CesiumMan.usdz") as z:
        crate = z.read("CesiumMan.imported.usdc")
    cut = tmp_path / "cut.usdc"
    cut.write_bytes(crate[: len(crate) // 2])
    assert "unreadable USD file" in _reason(session, cut)
    notzip = tmp_path / "notzip.usdz"
    notzip.write_bytes(b"PK\x03\x04 not really a zip")
    assert "not a USDZ package" in _reason(session, notzip)
    onlypng = tmp_path / "onlypng.usdz"
    with zipfile.ZipFile(onlypng, "w") as z:
        z.writestr("tex.png", b"\x89PNG")
    assert "does not start with a USD layer" in _reason(session, onlypng)
    nomesh = tmp_path / "nomesh.usda"
    nomesh.write_text('#usda 1.0\ndef Xform "x"\n{\n}\n')
    assert _reason(session, nomesh) == "imports no mesh"


def test_bad_blend_files(session, tmp_path):
    # a real 2.60 file written on a big-endian machine (assimp's yxa_1.blend)
    assert "big-endian .blend file" in _reason(session, ASSETS.parent / "assets_invalid" / "yxa_1.blend")
    data = gzip.decompress((ASSETS / "BlenderDefault_250_Compressed.blend").read_bytes())
    cut = tmp_path / "cut.blend"
    cut.write_bytes(data[: len(data) // 2])
    assert "truncated .blend file" in _reason(session, cut)
    text = tmp_path / "text.blend"
    text.write_text("hello")
    assert "not a .blend file" in _reason(session, text)
    blend5 = tmp_path / "blend5.blend"
    _write_blend(blend5, compress=True)
    z = blend5.read_bytes()
    badz = tmp_path / "badz.blend"
    badz.write_bytes(z[:100] + b"x" * 3000 + z[3100:])
    assert "corrupt compressed .blend file (ZstdError" in _reason(session, badz)
    badgz = tmp_path / "badgz.blend"
    badgz.write_bytes(gzip.compress(data)[:2000])
    assert "corrupt compressed .blend file" in _reason(session, badgz)


# --- no script inside a file ever runs ------------------------------------------------------
def _write_blend(path: Path, n_cubes: int = 1, scale_length: float = 1.0, compress: bool = False,
                 canary: Path | None = None, link_from: Path | None = None, image: str | None = None,
                 name: str = "cube", remap: str = "NONE") -> None:
    """Write a .blend with one scene of ``n_cubes`` cubes, without touching the current scene
    (``bpy.data.libraries.write``). ``canary``: a text block registered to run on load and a
    Python driver on the first cube, each writing a file in that folder. ``link_from``: also
    link object ``Linked0`` from that library. ``image``: a material with an image at that path."""
    import bmesh

    made = []
    sc = bpy.data.scenes.new("Made")
    made.append(sc)
    sc.unit_settings.scale_length = scale_length
    for i in range(n_cubes):
        me = bpy.data.meshes.new(f"{name}{i}")
        bm = bmesh.new()
        bmesh.ops.create_cube(bm, size=1.0)
        bm.to_mesh(me)
        bm.free()
        ob = bpy.data.objects.new(f"{name}{i}", me)
        ob.location = (2.0 * i, 0, 0)
        sc.collection.objects.link(ob)
        made += [me, ob]
    first = sc.collection.objects[0]
    if canary is not None:
        t = bpy.data.texts.new("autorun.py")
        t.write(f"import pathlib\npathlib.Path({str(canary / 'text_ran')!r}).write_text('ran')\n")
        t.use_module = True
        t.use_fake_user = True
        made.append(t)
        fc = first.driver_add("location", 2)
        fc.driver.type = "SCRIPTED"
        fc.driver.expression = f"__import__('pathlib').Path({str(canary / 'driver_ran')!r}).write_text('x') * 0 + 5"
    if link_from is not None:
        with bpy.data.libraries.load(str(link_from), link=True) as (src, dst):
            dst.objects = ["Linked0"]
        sc.collection.objects.link(dst.objects[0])
        made.append(dst.objects[0])
    if image is not None:
        img = bpy.data.images.new("tex", 4, 4)
        img.source = "FILE"
        img.filepath = image
        mat = bpy.data.materials.new("m")
        nt = mat.node_tree
        node = nt.nodes.new("ShaderNodeTexImage")
        node.image = img
        bsdf = next(n for n in nt.nodes if n.bl_idname == "ShaderNodeBsdfPrincipled")
        nt.links.new(node.outputs["Color"], bsdf.inputs["Base Color"])
        first.data.materials.append(mat)
        made += [img, mat]
    bpy.data.libraries.write(str(path), set(made), path_remap=remap, compress=compress)
    bpy.data.batch_remove([idb for idb in made if idb.library is None])


def test_no_script_in_a_blend_runs(session, tmp_path, monkeypatch):
    canary = tmp_path / "canary"
    canary.mkdir()
    path = tmp_path / "scripts.blend"
    _write_blend(path, canary=canary)
    lo = session.load_object(path)
    _render(session, lo)
    assert sorted(p.name for p in canary.iterdir()) == []
    assert bpy.context.preferences.filepaths.use_scripts_auto_execute is False
    assert any(w.startswith("script-blocked: 1 Python driver(s) not run") for w in lo.warnings), lo.warnings
    # the driver's value (5) did not move the cube: it stands where the file stored it
    assert lo.n_meshes == 1 and abs(np.ptp(lo.triangles.reshape(-1, 3), axis=0) - 1.0).max() < 1e-6
    # the canary can fail: with auto-run on and the driver kept, Blender runs it
    monkeypatch.setattr(importing, "_drop_python_drivers", lambda: [])
    monkeypatch.setattr(importing, "no_scripts",
                        lambda: setattr(bpy.context.preferences.filepaths, "use_scripts_auto_execute", True))
    try:
        session.load_object(path)
        assert (canary / "driver_ran").exists()
    finally:
        bpy.context.preferences.filepaths.use_scripts_auto_execute = False


def test_usd_importer_has_no_hooks(session):
    """USD files hold no code; the importer's only code path is an add-on's ``USDHook``, and
    none is registered in a render session."""
    assert bpy.types.USDHook.__subclasses__() == []


def _view(lo, size: int = 32, seed: int = 1):
    """A sampled camera, lights and world strength framing the loaded object ``lo``."""
    P = lo.triangles.reshape(-1, 3)
    c = (P.min(0) + P.max(0)) / 2
    r = float(np.linalg.norm(P - c, axis=1).max())
    sv = sample_view(SPEC.camera, size, size, seed, "x", 0, c, r)
    lights, world = sample_lights(SPEC.lights, seed, "x", 0, c, r)
    return sv.camera, lights, world


def _render(session, lo, size: int = 32):
    camera, lights, world = _view(lo, size)
    return session.render_view(camera, lights, world, dataclasses.replace(SPEC.render, samples=1))


# --- containment: nothing outside the asset's folder is opened ------------------------------
MARK = "ORGDATA-CANARY-USD"


def _write_usd_canaries(outside: Path) -> None:
    from PIL import Image

    outside.mkdir(parents=True, exist_ok=True)
    (outside / "canary.usda").write_text(_usda_box("Z").replace("def Mesh \"box\"", "def Mesh \"canary\"")
                                         + f"# {MARK}\n")
    Image.new("RGB", (4, 4), (0, 255, 0)).save(outside / "canary.png")


def _usda(folder: Path, head: str = "", body: str = "", extra: str = "") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    box = _usda_box("Z").split(")\n", 1)[1]  # the mesh without the header
    p = folder / "main.usda"
    p.write_text(f"#usda 1.0\n(\n    upAxis = \"Z\"\n{head})\n{box.rstrip()[:-1]}{body}}}\n{extra}")
    return p


def _tex_material(file: str) -> dict:
    body = '    rel material:binding = </mat>\n'
    extra = f'''def Material "mat"
{{
    token outputs:surface.connect = </mat/pbs.outputs:surface>
    def Shader "pbs"
    {{
        uniform token info:id = "UsdPreviewSurface"
        color3f inputs:diffuseColor.connect = </mat/tex.outputs:rgb>
        token outputs:surface
    }}
    def Shader "tex"
    {{
        uniform token info:id = "UsdUVTexture"
        asset inputs:file = @{file}@
        float3 outputs:rgb
    }}
}}
'''
    return {"body": body, "extra": extra}


@pytest.fixture
def hostile_usd_blend(tmp_path):
    outside = tmp_path / "outside"
    _write_usd_canaries(outside)
    c = outside.resolve()
    src = tmp_path / "in"
    cases = {}
    cases["usd_sublayer"] = _usda(src / "usd_sublayer", head="    subLayers = [@../../outside/canary.usda@]\n")
    cases["usd_reference"] = _usda(src / "usd_reference", extra=f'def "r" (\n    references = @{c}/canary.usda@\n)\n{{\n}}\n')
    cases["usd_payload"] = _usda(src / "usd_payload", extra='def "p" (\n    payload = @../../outside/canary.usda@\n)\n{\n}\n')
    cases["usd_texture"] = _usda(src / "usd_texture", **_tex_material("../../outside/canary.png"))
    cases["usd_texture_uri"] = _usda(src / "usd_texture_uri", **_tex_material((c / "canary.png").as_uri()))
    cases["usd_clip"] = _usda(src / "usd_clip", extra=(
        'def "c" (\n    clips = {\n        dictionary default = {\n'
        '            asset[] assetPaths = [@../../outside/canary.usda@]\n'
        '            string primPath = "/canary"\n            double2[] active = [(0, 0)]\n'
        '            double2[] times = [(0, 0)]\n        }\n    }\n)\n{\n}\n'))
    # inside a package: a layer reference out of it; a member named outside it (the archive
    # rule: the package is refused, nothing of it written)
    pkg = src / "usdz_escape"
    pkg.mkdir(parents=True)
    with zipfile.ZipFile(pkg / "escape.usdz", "w", zipfile.ZIP_STORED) as z:
        z.writestr("root.usda", _usda_box("Z") + 'def "r" (\n    references = @../../outside/canary.usda@\n)\n{\n}\n')
    cases["usdz_escape"] = pkg / "escape.usdz"
    with zipfile.ZipFile(pkg / "planted.usdz", "w", zipfile.ZIP_STORED) as z:
        z.writestr("root.usda", _usda_box("Z"))
        z.writestr("../../outside/planted.usda", "#usda 1.0\n")
    cases["usdz_member_outside"] = pkg / "planted.usdz"
    # .blend: an object linked from an outside library, an image by absolute and // paths
    _write_blend(outside / "canary.blend", name="Linked")
    (src / "blend_library").mkdir(parents=True)
    _write_blend(src / "blend_library" / "lib.blend", link_from=c / "canary.blend")
    cases["blend_library"] = src / "blend_library" / "lib.blend"
    (src / "blend_image_abs").mkdir()
    _write_blend(src / "blend_image_abs" / "img.blend", image=str(c / "canary.png"))
    cases["blend_image_abs"] = src / "blend_image_abs" / "img.blend"
    (src / "blend_image_rel").mkdir()
    _write_blend(src / "blend_image_rel" / "img.blend", image="//../../outside/canary.png")
    cases["blend_image_rel"] = src / "blend_image_rel" / "img.blend"
    # a library inside the folder is followed, and its own image outside is not
    (src / "blend_library_inside" / "sub").mkdir(parents=True)
    _write_blend(src / "blend_library_inside" / "sub" / "lib.blend", name="Linked", image=str(c / "canary.png"))
    _write_blend(src / "blend_library_inside" / "main.blend",
                 link_from=src / "blend_library_inside" / "sub" / "lib.blend", remap="RELATIVE")
    cases["blend_library_inside"] = src / "blend_library_inside" / "main.blend"
    # inside references are followed: a sublayer with a texture, a .blend's // image
    inside = src / "usd_inside"
    _usda(inside / "sub", **_tex_material("./tex/t.png"))
    (inside / "sub" / "tex").mkdir()
    from PIL import Image

    Image.new("RGB", (4, 4), (200, 100, 40)).save(inside / "sub" / "tex" / "t.png")
    (inside / "main.usda").write_text('#usda 1.0\n(\n    upAxis = "Z"\n    subLayers = [@./sub/main.usda@]\n)\n')
    cases["usd_inside"] = inside / "main.usda"
    (src / "blend_inside").mkdir()
    Image.new("RGB", (4, 4), (40, 100, 200)).save(src / "blend_inside" / "t.png")
    _write_blend(src / "blend_inside" / "img.blend", image="//t.png")
    cases["blend_inside"] = src / "blend_inside" / "img.blend"
    return cases, outside


def test_usd_and_blend_canary_never_read(session, hostile_usd_blend):
    cases, outside = hostile_usd_blend
    watch = _OpenWatch(outside)
    results = {}
    try:
        for name, path in cases.items():
            try:
                lo = session.load_object(path)
                _render(session, lo)
                results[name] = lo
            except AssetError as e:
                results[name] = e
        events = watch.events()
    finally:
        watch.close()
    assert events == [], f"files in the canary folder were opened: {events}"
    assert not (outside / "planted.usda").exists() and not (outside.parent / "planted.usda").exists()
    for name, r in results.items():
        if name == "usdz_member_outside":
            assert isinstance(r, AssetError) and "is not a relative path inside the archive" in str(r), r
            continue
        assert not isinstance(r, AssetError), (name, r)
        outside_warn = [w for w in r.warnings if w.startswith("reference-outside: ")]
        if name == "blend_library_inside":  # its cube and the library's, the library's image refused
            assert r.n_meshes == 2 and r.untextured and outside_warn == [
                f"reference-outside: image {outside.resolve() / 'canary.png'} not followed (outside the asset folder)"], r.warnings
            continue
        if name.endswith("_inside"):
            assert r.warnings == [] and not r.untextured, (name, r.warnings)
        else:
            assert outside_warn, (name, r.warnings)
            assert r.untextured, name
        # the canary mesh (a 1 × 1 × 2 box) never joined the object: one unit cube / box stays
        assert r.n_meshes == 1, (name, r.n_meshes)


def test_blend_visibility_and_instances_as_the_file_says(session, tmp_path):
    """Without what the file's render hides (an object hidden for render, an excluded
    collection, a collection hidden for render), with its collection instances made real
    where they stand."""
    import bmesh

    made = []

    def cube(name, at):
        me = bpy.data.meshes.new(name)
        bm = bmesh.new()
        bmesh.ops.create_cube(bm, size=1.0)
        bm.to_mesh(me)
        bm.free()
        ob = bpy.data.objects.new(name, me)
        ob.location = at
        made.extend([me, ob])
        return ob

    sc = bpy.data.scenes.new("Main")
    shown, hidden = cube("shown", (0, 0, 0)), cube("hidden", (0, 0, 20))
    hidden.hide_render = True
    for ob in (shown, hidden):
        sc.collection.objects.link(ob)
    excluded = bpy.data.collections.new("excluded")
    excluded.objects.link(cube("in_excluded", (0, 0, 30)))
    off = bpy.data.collections.new("off")
    off.hide_render = True
    off.objects.link(cube("in_off", (0, 0, 40)))
    proto = bpy.data.collections.new("proto")  # not in the scene: shown only through the instance
    proto.objects.link(cube("proto_cube", (0, 0, 0.5)))
    inst = bpy.data.objects.new("instance", None)
    inst.instance_type = "COLLECTION"
    inst.instance_collection = proto
    inst.location = (3, 0, 0)
    inst.scale = (1, 1, 2)
    for c in (excluded, off):
        sc.collection.children.link(c)
    sc.collection.objects.link(inst)
    sc.view_layers[0].layer_collection.children["excluded"].exclude = True
    # a shown child of a parent hidden for render stays where the parent put it (x = -3)
    parent, child = cube("hidden_parent", (-2, 0, 0)), cube("child", (-1, 0, 0))
    parent.hide_render = True
    child.parent = parent
    sc.collection.objects.link(parent)
    sc.collection.objects.link(child)
    made += [sc, excluded, off, proto, inst]
    path = tmp_path / "vis.blend"
    bpy.data.libraries.write(str(path), set(made), path_remap="NONE")
    bpy.data.batch_remove(made)
    lo = session.load_object(path)
    assert lo.n_meshes == 3 and len(lo.triangles) == 36
    # the unit cube at the origin (z -0.5..0.5), the instanced cube, its z 0..1 scaled by the
    # instance to 0..2, at x = 3, and the child at x = -3
    P = lo.triangles.reshape(-1, 3) / lo.object_to_world[0, 0]  # back to file units
    np.testing.assert_allclose(np.ptp(P, axis=0), [7.0, 1.0, 2.5], atol=1e-6)
    assert "hidden" not in bpy.data.objects and "in_off" not in bpy.data.objects
    assert "hidden_parent" not in bpy.data.objects
    assert "in_excluded" not in bpy.data.objects


def test_usd_invisible_prims_stay_out(session, tmp_path):
    p = tmp_path / "vis.usda"
    box = _usda_box("Z").split(")\n", 1)[1]
    hidden = box.replace('def Mesh "box"\n{\n', 'def Mesh "hidden"\n{\n    token visibility = "invisible"\n'
                         '    double3 xformOp:translate = (0, 0, 10)\n    uniform token[] xformOpOrder = ["xformOp:translate"]\n')
    guide = box.replace('def Mesh "box"\n{\n', 'def Mesh "guide"\n{\n    uniform token purpose = "guide"\n'
                        '    double3 xformOp:translate = (0, 0, 20)\n    uniform token[] xformOpOrder = ["xformOp:translate"]\n')
    p.write_text('#usda 1.0\n(\n    upAxis = "Z"\n)\n' + box + hidden + guide)
    lo = session.load_object(p)
    assert lo.n_meshes == 1 and len(lo.triangles) == 12


def test_usd_blob_names_and_non_usd_arcs(session, tmp_path):
    """A ``model.usdz`` / ``model.usda`` symlink to a content-addressed blob imports by the
    link's suffix; a composition arc to a file of another format (an ``.mtlx`` could include
    files of its own) is not followed."""
    blobs = tmp_path / "blobs"
    blobs.mkdir()
    shutil.copyfile(ASSETS / "CesiumMan.usdz", blobs / "2e176a78")
    (blobs / "9f0c11aa").write_text(_usda_box("Z"))
    (tmp_path / "model.usdz").symlink_to(blobs / "2e176a78")
    (tmp_path / "box.usda").symlink_to(blobs / "9f0c11aa")
    assert session.load_object(tmp_path / "model.usdz").n_meshes == 1
    assert len(session.load_object(tmp_path / "box.usda").triangles) == 12
    folder = tmp_path / "arc"
    folder.mkdir()
    (folder / "look.mtlx").write_text('<?xml version="1.0"?>\n<materialx version="1.38"/>\n')
    p = _usda(folder, extra='def "m" (\n    references = @./look.mtlx@\n)\n{\n}\n')
    lo = session.load_object(p)
    assert lo.warnings == ["reference-outside: layer ./look.mtlx not followed (not a USD layer)"]


def test_blend_packed_image_renders_textured(session, tmp_path):
    """A packed image is used from the file (its path, here outside the folder, is never read
    and draws no warning)."""
    from PIL import Image

    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    Image.new("RGB", (8, 8), (250, 30, 30)).save(elsewhere / "red.png")
    img = bpy.data.images.load(str(elsewhere / "red.png"))
    img.pack()
    (tmp_path / "asset").mkdir()
    path = tmp_path / "asset" / "packed.blend"
    _write_blend(path, image=str(elsewhere / "red.png"))
    bpy.data.images.remove(img)
    # _write_blend made its own image at that path: pack it in the written file instead
    with bpy.data.libraries.load(str(path)) as (src, dst):
        dst.scenes = list(src.scenes)
    sc = dst.scenes[0]
    im = next(i for i in bpy.data.images if i.filepath == str(elsewhere / "red.png"))
    im.reload()
    im.pack()
    made = [sc] + list(sc.objects) + [o.data for o in sc.objects] + list(bpy.data.materials) + [im]
    bpy.data.libraries.write(str(path), set(made), path_remap="NONE")
    bpy.data.batch_remove(made)
    (elsewhere / "red.png").unlink()  # the packed copy is all there is
    lo = session.load_object(path)
    assert lo.warnings == [] and not lo.untextured
    out = _render(session, lo, size=32)
    rgb = out.rgba[..., :3][out.rgba[..., 3] > 250].astype(int)
    assert (rgb[:, 0] > 2 * rgb[:, 1]).mean() > 0.9  # red, from the packed texture


def test_render_run_with_usd_and_blend(tmp_path):
    """A render run plans, renders and records USD and .blend objects like the others (the
    worker's pre-flight, import and rows), with their warnings on the rows."""
    from _shards import shard_rows

    from orgdata.pipeline.run import render_dataset

    src = tmp_path / "in"
    src.mkdir()
    for name in ("CesiumMan.usdz", "HUMAN.blend"):
        shutil.copyfile(ASSETS / name, src / name)
    spec = dataclasses.replace(SPEC.with_overrides(views=1),
                               image=dataclasses.replace(SPEC.image, width=32, height=32))
    out = tmp_path / "ds"
    s = render_dataset([src], out, spec, seed=0, workers=1, renderer="blender", progress=False)
    assert s.exit_code == 0
    rows = shard_rows(out)
    assert sorted(oid for oid, _ in rows) == ["CesiumMan.usdz", "HUMAN.blend"]
    assert rows[("CesiumMan.usdz", 0)]["untextured"] is False
    assert list(rows[("HUMAN.blend", 0)]["warnings"]) == [
        "reference-outside: image C:\\Users\\Tobias\\Pictures\\human-proportion2.jpeg not followed "
        "(outside the asset folder)"]


INSTANCED_USDA = '''#usda 1.0
(
    upAxis = "Z"
    metersPerUnit = 1
)
class Xform "proto"
{
    def Cube "c"
    {
        double size = 1
    }
}
def "a" (
    instanceable = true
    references = </proto>
)
{
}
def "b" (
    instanceable = true
    references = </proto>
)
{
    double3 xformOp:translate = (3, 0, 0)
    uniform token[] xformOpOrder = ["xformOp:translate"]
}
def PointInstancer "pi"
{
    rel prototypes = [</pi/Protos/s>]
    int[] protoIndices = [0, 0]
    point3f[] positions = [(0, 0, 2), (0, 3, 0)]
    def Xform "Protos"
    {
        def Sphere "s"
        {
            double radius = 0.5
        }
    }
}
'''


def test_usd_instances_render_aligned(session, tmp_path):
    """Instanceable references and a PointInstancer become real meshes: what Cycles renders is
    what the labels are traced from (the instancer's points are not rendered twice)."""
    p = tmp_path / "instanced.usda"
    p.write_text(INSTANCED_USDA)
    lo, rows = _check_alignment(session, p, views=1, size=SIZE)
    assert lo.n_meshes == 4
    P = lo.triangles.reshape(-1, 3) / lo.object_to_world[0, 0]
    # boxes at x 0 and 3, spheres (tessellated: within 3 %) at z 2 and y 3
    np.testing.assert_allclose(np.ptp(P, axis=0), [4.0, 4.0, 3.0], atol=0.03)


def test_usda_up_axis_from_the_header_agrees_with_pxr(tmp_path):
    """Discovery asks every file its up axis: a USDA answers from its metadata block alone,
    the same as pxr's full parse, with strings and nested dictionaries in the way."""
    from pxr import Sdf

    from orgdata.meshes.usd import _usda_header

    tricky = tmp_path / "tricky.usda"
    tricky.write_text('#usda 1.0\n# a comment (with a paren\n(\n    doc = """upAxis = "Q" ) ("""\n'
                      '    customLayerData = {\n        string upAxis = "X"\n    }\n'
                      '    metersPerUnit = 2.5e-2\n    upAxis = "Z"\n)\n'
                      + _usda_box("Z").split(")\n", 1)[1])
    plain = tmp_path / "plain.usda"
    plain.write_text("#usda 1.0\n" + _usda_box("Z").split(")\n", 1)[1])
    for p in (tricky, plain, ASSETS / "UtahTeapot.usd"):
        layer = Sdf.Layer.OpenAsAnonymous(str(p))
        ref = {k: layer.pseudoRoot.GetInfo(k) if layer.pseudoRoot.HasInfo(k) else None
               for k in ("upAxis", "metersPerUnit")}
        assert _usda_header(p) == ref, p
    assert _usda_header(tricky) == {"upAxis": "Z", "metersPerUnit": 0.025}


def test_blend_dupli_verts_made_real(session, tmp_path):
    """A mesh instancing its child at each vertex (dupli-verts): the copies render, the child
    itself and the instancer's bare vertices do not."""
    import bmesh

    me = bpy.data.meshes.new("proto")
    bm = bmesh.new()
    bmesh.ops.create_cube(bm, size=1.0)
    bm.to_mesh(me)
    bm.free()
    child = bpy.data.objects.new("proto", me)
    child.location = (0, 0, 50)  # where it would stand if it rendered itself
    pts = bpy.data.meshes.new("points")
    pts.from_pydata([(0, 0, 0), (3, 0, 0), (0, 3, 0)], [], [])
    parent = bpy.data.objects.new("points", pts)
    parent.instance_type = "VERTS"
    child.parent = parent
    sc = bpy.data.scenes.new("S")
    sc.collection.objects.link(parent)
    sc.collection.objects.link(child)
    made = [me, child, pts, parent, sc]
    path = tmp_path / "dupli.blend"
    bpy.data.libraries.write(str(path), set(made), path_remap="NONE")
    bpy.data.batch_remove(made)
    lo = session.load_object(path)
    assert lo.n_meshes == 3 and len(lo.triangles) == 36
    P = lo.triangles.reshape(-1, 3) / lo.object_to_world[0, 0]
    np.testing.assert_allclose(np.ptp(P, axis=0), [4.0, 4.0, 1.0], atol=1e-6)
