"""Real bpy/Cycles tests of orgdata.blender: alignment of Blender's pixels with the traced labels,
bad-input rules, determinism and scene reset. Run with ``-s`` to see the measured numbers."""
from __future__ import annotations

import dataclasses
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.blender
bpy = pytest.importorskip("bpy")
trimesh = pytest.importorskip("trimesh")
from scipy.ndimage import binary_dilation, binary_erosion  # noqa: E402

from orgdata.blender import AssetError, BlenderSession  # noqa: E402
from orgdata.geometry.camera import Camera  # noqa: E402
from orgdata.geometry.sampler import sample_lights, sample_view  # noqa: E402
from orgdata.geometry.tracer import Tracer  # noqa: E402
from orgdata.spec import load_spec  # noqa: E402

ASSETS = Path(__file__).parent / "assets"  # shipped with the repository (licences: assets/LICENSES.md)
ASSET_FILES = ["spot.obj", "penguin.obj", "hand_lowres.obj", "sword.obj", "Fox.glb",
               "BoxTextured.glb", "alien.glb"]
SPEC = load_spec("test")
SIZE = 256


@pytest.fixture
def session(blender_session):
    """conftest's Blender session (one per test process)."""
    return blender_session


def _sphere(tris: np.ndarray):
    P = tris.reshape(-1, 3)
    c = (P.min(0) + P.max(0)) / 2
    return c, float(np.linalg.norm(P - c, axis=1).max())


def _procedural(tmp_path: Path, name: str) -> tuple[Path, np.ndarray]:
    """Export a trimesh primitive; returns the path and its expected normalised extents."""
    kind, ext = name.split(".")
    if kind == "box":
        m = trimesh.creation.box(extents=(1.0, 0.6, 0.4))
    elif kind == "cylinder":
        m = trimesh.creation.cylinder(radius=0.3, height=1.2, sections=48)
    else:
        m = trimesh.creation.icosphere(subdivisions=3, radius=0.7)
    p = tmp_path / f"{kind}.{ext}"
    m.export(p)
    e = m.extents  # file (x, y, z), Y up -> Blender (x, -z, y)
    e_bl = np.array([e[0], e[2], e[1]])
    return p, e_bl / e_bl.max()


def _check_alignment(session, path: Path, views: int, expected_extents=None, options=None, hdri=None,
                     size: int = SIZE, up_axis: str = "y", lowest_tol: float = 2e-3):
    t0 = time.perf_counter()
    lo = session.load_object(path, up_axis=up_axis)
    t_load = time.perf_counter() - t0
    tris = lo.triangles
    assert tris.ndim == 3 and tris.shape[1:] == (3, 3) and tris.dtype == np.float64
    P = tris.reshape(-1, 3)
    ext = P.max(0) - P.min(0)
    assert abs(ext.max() - 1.0) < 1e-5, ext
    assert abs(P[:, 2].min()) < 1e-5
    assert np.allclose((P.min(0) + P.max(0))[:2] / 2, 0.0, atol=1e-5)
    if expected_extents is not None:
        np.testing.assert_allclose(ext, expected_extents, atol=1e-5)
    center, radius = _sphere(tris)
    tracer = Tracer(tris)
    # 16 spp: with 4 the alpha of edge pixels is too coarse (it over-covers thin parts: the
    # sword's IoU is 0.978 at 4 spp, 0.989 at 16, 0.995 at 64; every mismatch is on the 1-px rim).
    settings = dataclasses.replace(SPEC.render, samples=16, **(options or {}))
    rows = []
    for view in range(views):
        sv = sample_view(SPEC.camera, size, size, 7, path.name, view, center, radius)
        lights, world = sample_lights(SPEC.lights, 7, path.name, view, center, radius)
        t0 = time.perf_counter()
        out = session.render_view(sv.camera, lights, world, settings, want_depth=True, hdri=hdri)
        t_render = time.perf_counter() - t0
        assert out.rgba.shape == (size, size, 4) and out.rgba.dtype == np.uint8
        assert out.depth.shape == (size, size) and out.depth.dtype == np.float32
        tr = tracer.trace(sv.camera)
        alpha = out.rgba[..., 3] > 127
        iou = (alpha & tr.mask).sum() / (alpha | tr.mask).sum()
        interior = binary_erosion(tr.mask, iterations=2)
        rim = binary_dilation(tr.mask) & ~binary_erosion(tr.mask)
        off_rim = int(((alpha ^ tr.mask) & ~rim).sum())
        d = out.depth[interior].astype(np.float64)
        ref = tr.depth_front[interior]
        with np.errstate(invalid="ignore"):
            agree = np.abs(d - ref) <= 0.005 * ref
        agree_frac = float(agree.mean())
        pts = np.concatenate([tr.point_front[tr.mask], tr.point_back[tr.mask]])
        zmin = float(pts[:, 2].min())
        rows.append((view, iou, agree_frac, zmin, t_render))
        print(f"{path.name} view {view}: IoU {iou:.4f}  depth within 0.5% on {agree_frac:.4%} of "
              f"{interior.sum()} interior px  lowest z {zmin:+.2e}  off-rim mismatches {off_rim}  render {t_render:.2f} s "
              f"(load {t_load:.2f} s, {len(tris)} tris, {lo.n_meshes} meshes)")
        assert iou >= 0.98, f"{path.name} view {view}: IoU {iou:.4f}"
        assert off_rim == 0, f"{path.name} view {view}: {off_rim} mismatched pixels off the 1-px rim"
        assert agree_frac >= 0.99, f"{path.name} view {view}: depth agreement {agree_frac:.4f}"
        assert (pts[:, 2] >= -1e-4).all()
        # The lowest visible point touches the ground only if the camera sees the bottom rim.
        assert zmin >= -1e-4
    # The lowest traced point over the views is on the ground up to pixel sampling: cameras look
    # from above, so pixel-centre rays rarely pass exactly through the lowest vertex (hand_lowres:
    # 1.03e-3 at 256²). The vertices themselves reach z = 0 exactly (asserted above, 1e-5).
    lowest = min(r[3] for r in rows)
    print(f"{path.name}: lowest traced point over {views} view(s) z = {lowest:.2e}")
    assert lowest < lowest_tol * SIZE / size  # pixel sampling: the bound grows with the pixel size
    return lo, rows


@pytest.mark.parametrize("name", ["box.obj", "cylinder.obj", "icosphere.obj",
                                  "box.glb", "cylinder.glb", "icosphere.glb"])
def test_alignment_procedural(session, tmp_path, name):
    path, expected = _procedural(tmp_path, name)
    lo, rows = _check_alignment(session, path, views=1, expected_extents=expected)
    assert lo.n_meshes == 1 and lo.warnings == []


@pytest.mark.parametrize("name", ASSET_FILES)
def test_alignment_assets(session, name):
    path = ASSETS / name
    lo, rows = _check_alignment(session, path, views=2)
    if name == "alien.glb":
        assert lo.n_meshes == 6
    if name == "Fox.glb":  # the hidden bone-shape Icosphere is not part of the object
        assert lo.n_meshes == 1 and "Icosphere" not in bpy.data.objects
    assert lo.warnings == []


def test_lowest_point_on_ground_seen_from_below_rim(session, tmp_path):
    """A camera level with the ground sees the box's bottom edge: traced points reach z = 0."""
    path, _ = _procedural(tmp_path, "box.obj")
    lo = session.load_object(path)
    cam = Camera.look_at(SIZE, SIZE, 50.0, position=(0.3, -2.5, 0.05), target=(0.0, 0.0, 0.1))
    tr = Tracer(lo.triangles).trace(cam)
    z = tr.point_front[tr.mask][:, 2]
    assert z.min() >= -1e-4 and z.min() < 1e-3


# --- bad input ------------------------------------------------------------------------------
def _reason(session, path) -> str:
    with pytest.raises(AssetError) as ei:
        session.load_object(path)
    assert ei.value.path == str(path)
    assert "\n" not in str(ei.value)
    return str(ei.value)


def test_empty_obj(session, tmp_path):
    p = tmp_path / "empty.obj"
    p.write_text("")
    assert "imports no mesh" in _reason(session, p)


def test_faceless_obj(session, tmp_path):
    p = tmp_path / "points.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    assert "zero triangles" in _reason(session, p)


def test_nan_vertex_obj(session, tmp_path):
    p = tmp_path / "nan.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n")
    assert "NaN/inf vertex coordinates" in _reason(session, p)
    p.write_text("v 0 0 0\nv 1 0 0\nv 0 -inf 0\nf 1 2 3\n")
    assert "NaN/inf" in _reason(session, p)


def test_binary_garbage_obj(session, tmp_path):
    p = tmp_path / "garbage.obj"
    p.write_bytes(bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8)))
    assert "not a text OBJ file" in _reason(session, p)


def test_glb_that_is_text(session, tmp_path):
    p = tmp_path / "fake.glb"
    p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    assert _reason(session, p) == "not a valid glTF file (bad magic)"


def test_truncated_glb(session, tmp_path):
    src = ASSETS / "BoxTextured.glb"
    if src.exists():
        data = src.read_bytes()
    else:
        tmp = tmp_path / "box.glb"
        trimesh.creation.box().export(tmp)
        data = tmp.read_bytes()
    p = tmp_path / "trunc.glb"
    p.write_bytes(data[: len(data) // 2])
    assert "truncated GLB" in _reason(session, p)


def test_mtllib_outside_folder_not_followed(session, tmp_path):
    """``mtllib ../outside.mtl`` (with a red texture next to it) is dropped with a warning."""
    from PIL import Image
    outside = tmp_path / "outside"
    asset = tmp_path / "asset"
    outside.mkdir()
    asset.mkdir()
    Image.new("RGB", (8, 8), (255, 0, 0)).save(outside / "red.png")
    (tmp_path / "outside.mtl").write_text("newmtl m\nKd 0.8 0.8 0.8\nmap_Kd outside/red.png\n")
    (asset / "inside.mtl").write_text(f"newmtl m2\nKd 0.8 0.8 0.8\nmap_Kd {outside / 'red.png'}\n")
    box = trimesh.creation.box()
    obj = box.export(file_type="obj", include_normals=False, include_texture=False)
    p = asset / "box.obj"
    p.write_text("mtllib ../outside.mtl\nmtllib inside.mtl\nusemtl m\n" + obj)
    lo = session.load_object(p)
    assert any("reference-outside: mtllib ../outside.mtl not followed" in w for w in lo.warnings)
    assert any("reference-outside: map_Kd" in w and "red.png" in w for w in lo.warnings), lo.warnings
    assert not any("red" in im.name or "red" in im.filepath for im in bpy.data.images)
    assert len(lo.triangles) == 12


def test_missing_texture_warns_and_loads(session, tmp_path):
    (tmp_path / "m.mtl").write_text("newmtl m\nKd 0.2 0.7 0.2\nmap_Kd nothere.png\n")
    obj = trimesh.creation.box().export(file_type="obj", include_normals=False, include_texture=False)
    p = tmp_path / "box.obj"
    p.write_text("mtllib m.mtl\nusemtl m\n" + obj)
    lo = session.load_object(p)
    assert any("texture-missing: nothere.png (map_Kd) not found: flat material used" in w for w in lo.warnings), lo.warnings
    assert len(lo.triangles) == 12
    # Still renders, and the flat material has no image node left (no magenta).
    tris = lo.triangles
    c, r = _sphere(tris)
    sv = sample_view(SPEC.camera, 64, 64, 0, "m", 0, c, r)
    out = session.render_view(sv.camera, [], 1.0, SPEC.render)
    assert (out.rgba[..., 3] > 127).sum() > 100
    for mat in bpy.data.materials:
        if mat.node_tree:
            assert not any(n.bl_idname == "ShaderNodeTexImage" for n in mat.node_tree.nodes)


def test_missing_gltf_texture_warns(session, tmp_path):
    """A .gltf whose image uri escapes the folder loads with a warning and a flat material."""
    import json
    box = trimesh.creation.box()
    p = tmp_path / "a" / "box.gltf"
    p.parent.mkdir()
    files = box.export(file_type="gltf")
    gj = json.loads(files["model.gltf"])
    for name, data in files.items():
        if name != "model.gltf":
            (p.parent / name).write_bytes(data)
    gj["images"] = [{"uri": "../../x.png"}]
    gj["textures"] = [{"source": 0}]
    gj["materials"] = [{"pbrMetallicRoughness": {"baseColorTexture": {"index": 0}}}]
    for m in gj["meshes"]:
        for prim in m["primitives"]:
            prim["material"] = 0
    p.write_text(json.dumps(gj))
    lo = session.load_object(p)
    assert any("reference-outside: image ../../x.png not followed" in w for w in lo.warnings), lo.warnings
    assert len(lo.triangles) == 12


def test_principal_point_must_be_centre(session, tmp_path):
    path, _ = _procedural(tmp_path, "box.obj")
    session.load_object(path)
    cam = Camera.look_at(64, 64, 40.0, (0, -3, 1), (0, 0, 0.3), principal_point=(30.0, 31.5))
    with pytest.raises(ValueError, match="principal point"):
        session.render_view(cam, [], 1.0, SPEC.render)


# --- determinism, reset, logging ----------------------------------------------------------------
def test_deterministic(session, tmp_path):
    path, _ = _procedural(tmp_path, "icosphere.obj")
    lo = session.load_object(path)
    c, r = _sphere(lo.triangles)
    sv = sample_view(SPEC.camera, 64, 64, 1, "d", 0, c, r)
    lights, world = sample_lights(SPEC.lights, 1, "d", 0, c, r)
    a = session.render_view(sv.camera, lights, world, SPEC.render, want_depth=True)
    b = session.render_view(sv.camera, lights, world, SPEC.render, want_depth=True)
    session.load_object(path)  # fresh scene, no persistent data
    c2 = session.render_view(sv.camera, lights, world, SPEC.render, want_depth=True)
    assert np.array_equal(a.rgba, b.rgba)
    assert np.array_equal(a.rgba, c2.rgba)
    np.testing.assert_array_equal(a.depth, c2.depth)


def test_scene_reset_does_not_accumulate(session, tmp_path):
    names = ["spot.obj", "Fox.glb", "spot.obj", "BoxTextured.glb", "spot.obj"]
    paths = [ASSETS / n for n in names]
    if not all(p.exists() for p in paths):
        paths = [_procedural(tmp_path, n)[0] for n in
                 ["box.obj", "icosphere.glb", "box.obj", "cylinder.glb", "box.obj"]]
    counts = []
    for p in paths:
        lo = session.load_object(p)
        c, r = _sphere(lo.triangles)
        sv = sample_view(SPEC.camera, 64, 64, 0, p.name, 0, c, r)
        session.render_view(sv.camera, *sample_lights(SPEC.lights, 0, p.name, 0, c, r), SPEC.render)
        counts.append((len(bpy.data.objects), len(bpy.data.meshes), len(bpy.data.materials),
                       len(bpy.data.images), len(bpy.data.lights), len(bpy.data.cameras)))
    print("bpy.data (objects, meshes, materials, images, lights, cameras) per load:", counts)
    assert counts[0] == counts[2] == counts[4]
    assert max(c[1] for c in counts) <= 2 and max(c[3] for c in counts) <= 3


def test_log_captures_blender_output(tmp_path):
    log = tmp_path / "b.log"
    path, _ = _procedural(tmp_path, "box.obj")
    s = BlenderSession(device="auto", log_path=str(log))
    try:
        s.load_object(path)
        assert s.objects_loaded == 1
        # what auto picks follows the machine: an NVIDIA/AMD device node means a GPU is there
        has_gpu = any(Path("/dev").glob("nvidia[0-9]*")) or Path("/dev/kfd").exists()
        assert s.device == ("gpu" if has_gpu else "cpu")
        if not has_gpu:  # every GPU backend of this build was probed before falling back
            assert s.render_device == "cpu" and {"OPTIX", "CUDA", "HIP", "ONEAPI"} <= set(s.probed)
    finally:
        s.close()
    assert "box.obj" in log.read_text()


def test_import_does_not_load_bpy():
    code = "import sys, orgdata.blender; assert 'bpy' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_lights_updated_in_place(session, tmp_path):
    """Lights are reused between views (persistent data) and match the requested list."""
    from orgdata.geometry.sampler import LightSample
    path, _ = _procedural(tmp_path, "box.obj")
    lo = session.load_object(path)
    c, r = _sphere(lo.triangles)
    cam = sample_view(SPEC.camera, 64, 64, 0, "l", 0, c, r).camera
    mk = lambda t: LightSample(t, (2.0, -2.0, 3.0), (-0.485, 0.485, -0.728), 300.0, 0.5)  # noqa: E731
    for types in (["AREA", "POINT"], ["SUN"], ["POINT", "AREA", "SPOT"], []):
        session.render_view(cam, [mk(t) for t in types], 0.5, SPEC.render)
        lights = sorted((o for o in bpy.context.scene.objects if o.type == "LIGHT"), key=lambda o: o.name)
        assert [o.data.type for o in lights] == types
        assert len(bpy.data.lights) == len(types)


@pytest.mark.parametrize("wh", [(224, 128), (128, 200)])
def test_alignment_non_square(session, tmp_path, wh):
    """sensor_fit='VERTICAL' + angle_y = vfov holds for landscape and portrait images."""
    W, H = wh
    path, _ = _procedural(tmp_path, "cylinder.obj")
    lo = session.load_object(path)
    c, r = _sphere(lo.triangles)
    sv = sample_view(SPEC.camera, W, H, 3, "ns", 0, c, r)
    lights, world = sample_lights(SPEC.lights, 3, "ns", 0, c, r)
    out = session.render_view(sv.camera, lights, world, dataclasses.replace(SPEC.render, samples=16),
                              want_depth=True)
    assert out.rgba.shape == (H, W, 4) and out.depth.shape == (H, W)
    tr = Tracer(lo.triangles).trace(sv.camera)
    alpha = out.rgba[..., 3] > 127
    iou = (alpha & tr.mask).sum() / (alpha | tr.mask).sum()
    inner = binary_erosion(tr.mask, iterations=2)
    rel = np.abs(out.depth[inner] - tr.depth_front[inner]) / tr.depth_front[inner]
    print(f"{W}x{H}: IoU {iou:.4f}, depth median rel diff {np.median(rel):.1e}")
    assert iou >= 0.98 and (rel <= 0.005).mean() >= 0.99


def test_nan_vertex_glb(session, tmp_path):
    """NaN in a GLB's POSITION buffer is found by decoding the accessor (min/max removed)."""
    import json
    import struct
    p = tmp_path / "box.glb"
    trimesh.creation.box().export(p)
    data = bytearray(p.read_bytes())
    jlen = struct.unpack_from("<I", data, 12)[0]
    gj = json.loads(bytes(data[20:20 + jlen]))
    acc_i = gj["meshes"][0]["primitives"][0]["attributes"]["POSITION"]
    acc = gj["accessors"][acc_i]
    acc.pop("min", None)
    acc.pop("max", None)
    bv = gj["bufferViews"][acc["bufferView"]]
    js = json.dumps(gj).encode()
    js += b" " * (-len(js) % 4)
    binchunk = bytearray(data[20 + jlen + 8:])
    struct.pack_into("<f", binchunk, bv.get("byteOffset", 0) + acc.get("byteOffset", 0) + 4, float("nan"))
    body = struct.pack("<II", len(js), 0x4E4F534A) + js + struct.pack("<II", len(binchunk), 0x004E4942) + binchunk
    q = tmp_path / "nan.glb"
    q.write_bytes(b"glTF" + struct.pack("<II", 2, 12 + len(body)) + body)
    assert _reason(session, q) == "NaN/inf vertex coordinates"
    # The same file without the NaN loads.
    assert len(session.load_object(p).triangles) == 12


def test_workers_spawned_after_bpy_import_still_import_bpy(tmp_path, monkeypatch):
    """bpy puts its scripts/modules on sys.path; loky children inherit it and would then find
    the pure-Python ``bpy`` package first ("No module named '_bpy'")."""
    import sys

    import bpy  # noqa: F401  (as any earlier test or user code in this process)
    from orgdata.geometry.shapes import write_procedural_assets
    from orgdata.pipeline.run import render_dataset
    from orgdata.spec import load_spec

    assert any("/bpy/" in p and "/scripts/" in p for p in sys.path)
    # a changed ORGDATA_* environment makes the driver start a fresh loky pool, spawned now
    monkeypatch.setenv("ORGDATA_TEST_FRESH_POOL", str(id(tmp_path)))
    write_procedural_assets(tmp_path / "in", 1, seed=0)
    s = render_dataset([tmp_path / "in"], tmp_path / "out", load_spec("test"), workers=1,
                       renderer="blender", progress=False)
    assert (s.done, s.failed, s.views) == (1, 0, 2), s.failures


def test_ply_and_stl_import_like_obj_in_both_renderers(tmp_path):
    """Every format gets the same Y-up → Z-up conversion and ground normalisation, in Blender
    and in the Blender-free renderer."""
    import trimesh

    from orgdata.pipeline.renderers import BlenderRenderer, EmbreeRenderer

    m = trimesh.creation.box(extents=(0.4, 1.0, 0.7))  # Y-up file: 1.0 tall
    bounds = {}
    for ext in ("obj", "ply", "stl"):
        p = tmp_path / f"box.{ext}"
        m.export(p)
        for r in (BlenderRenderer("cpu"), EmbreeRenderer()):
            t = r.load(str(p)).triangles.reshape(-1, 3)
            bounds[(ext, r.name)] = np.round(np.stack([t.min(0), t.max(0)]), 6)
    ref = bounds[("obj", "blender")]
    np.testing.assert_allclose(ref, [[-0.2, -0.35, 0], [0.2, 0.35, 1.0]], atol=1e-6)
    for k, b in bounds.items():
        np.testing.assert_allclose(b, ref, atol=1e-6, err_msg=str(k))


def test_check_refuses_settings_blender_rejects(session):
    """BlenderSession.check builds a scene from the render settings and renders one tiny frame:
    a value Blender refuses is a SetupError before any object is loaded."""
    from orgdata.errors import SetupError

    session.check(SPEC.render)  # the built-in settings pass
    bad = dataclasses.replace(SPEC.render, view_transform="Bogus")
    with pytest.raises(SetupError, match=r"Blender refused the render settings .*enum \"Bogus\" not found"):
        session.check(bad)
    session.check(SPEC.render)  # the session is usable afterwards


# --- issue 13: every new render option keeps alpha/mask and depth aligned ---------------------
#: Every option of the new paper spec at once: adaptive sampling, OIDN with the FAST prefilter,
#: contact shadows (a second render), light tree off, caustics off, the render cropped to the
#: object's pixel rectangle and the exact rim alpha (the other values).
NEW_OPTIONS = dict(adaptive_threshold=0.05, denoise=True, denoise_prefilter="FAST", denoise_quality="BALANCED",
                   contact_shadows=True, shadow_samples=4, light_tree=False, caustics=False, max_bounces=4,
                   crop_to_object=True, exact_rim_alpha=True)


def _forest(rotation=30.0):
    from orgdata.blender.world import resolve_hdri
    return (resolve_hdri("builtin/forest.exr", ""), rotation)


@pytest.mark.parametrize("name", ["sword.obj", "Fox.glb", "box.obj"])
def test_alignment_with_every_new_option(session, tmp_path, name):
    """HDRI world + adaptive sampling + OIDN + contact shadows: the RGBA is still the object's
    (alpha vs traced mask IoU ≥ 0.98, mismatches only on the rim, depth within 0.5%)."""
    path = ASSETS / name if name != "box.obj" else _procedural(tmp_path, name)[0]
    _check_alignment(session, path, views=1, options=NEW_OPTIONS, hdri=_forest())


def test_builtin_hdris_are_blenders():
    from orgdata.blender.world import BUILTIN_HDRIS, builtin_hdri_dir
    d = builtin_hdri_dir()
    assert tuple(sorted(p.name for p in d.glob("*.exr"))) == BUILTIN_HDRIS
    assert (d / "license.txt").is_file()


def test_hdri_lights_the_object_and_stays_out_of_the_background(session, tmp_path):
    path, _ = _procedural(tmp_path, "icosphere.obj")
    lo = session.load_object(path)
    c, r = _sphere(lo.triangles)
    cam = sample_view(SPEC.camera, 96, 96, 2, "h", 0, c, r).camera
    st = dataclasses.replace(SPEC.render, samples=8)
    uniform = session.render_view(cam, [], 1.0, st).rgba
    a = session.render_view(cam, [], 1.0, st, hdri=_forest(0.0)).rgba
    b = session.render_view(cam, [], 1.0, st, hdri=_forest(180.0)).rgba
    again = session.render_view(cam, [], 1.0, st, hdri=_forest(0.0)).rgba
    mask = Tracer(lo.triangles).trace(cam).mask
    rim = binary_dilation(mask, iterations=2)
    assert (a[~rim, 3] == 0).all() and (b[~rim, 3] == 0).all()  # the map is not behind the object
    inner = binary_erosion(mask, iterations=2)
    diff = lambda x, y: np.abs(x[inner, :3].astype(int) - y[inner, :3].astype(int)).mean()  # noqa: E731
    print(f"mean |RGB| difference on the object: uniform vs forest {diff(uniform, a):.1f}, "
          f"forest 0° vs 180° {diff(a, b):.1f}")
    assert diff(uniform, a) > 5 and diff(a, b) > 2  # the map and its rotation light the object
    assert np.array_equal(a, again)  # back to the same rotation: the same pixels
    session.render_view(cam, [], 1.0, st)  # and back to the uniform world
    assert np.array_equal(session.render_view(cam, [], 1.0, st).rgba, uniform)


def test_new_defaults_are_deterministic(session, tmp_path):
    """Same seed → identical pixels with adaptive sampling, OIDN, an HDRI and contact shadows,
    also after a fresh scene."""
    path, _ = _procedural(tmp_path, "cylinder.obj")
    lo = session.load_object(path)
    c, r = _sphere(lo.triangles)
    sv = sample_view(SPEC.camera, 80, 80, 1, "d", 0, c, r)
    lights, world = sample_lights(SPEC.lights, 1, "d", 0, c, r)
    paper = load_spec("paper").render
    assert paper.denoise and paper.contact_shadows  # what the paper spec uses
    # the paper's settings, fewer samples, and adaptive sampling on whatever the spec says
    st = dataclasses.replace(paper, samples=min(paper.samples, 16), shadow_samples=4, device="cpu",
                             adaptive_threshold=max(paper.adaptive_threshold, 0.05))
    outs = [session.render_view(sv.camera, lights, world, st, hdri=_forest())]
    outs.append(session.render_view(sv.camera, lights, world, st, hdri=_forest()))
    session.load_object(path)
    outs.append(session.render_view(sv.camera, lights, world, st, hdri=_forest()))
    for o in outs[1:]:
        assert np.array_equal(o.rgba, outs[0].rgba)
        assert np.array_equal(o.shadow_alpha, outs[0].shadow_alpha)


def test_contact_shadow_matches_traced_hard_shadow(session, tmp_path):
    """A sun in a black world: shadow_alpha > 0.5 lies where issue 8's caster traces the hard
    shadow (IoU ≥ 0.85), it is zero where the object covers the pixel and never above 1 − alpha;
    the RGBA is the render without the shadow pass."""
    from orgdata.geometry.sampler import LightSample
    from orgdata.shadow.casting import Light, hard_shadow

    def _sun(to_light, strength):  # a sun 5 m out toward the light, pointing back at the origin
        L = np.asarray(to_light, dtype=np.float64) / np.linalg.norm(to_light)
        return LightSample("SUN", tuple((5.0 * L).tolist()), tuple((-L).tolist()), float(strength), 0.0)
    p = tmp_path / "table.obj"
    import trimesh
    parts = [trimesh.creation.box((0.9, 0.06, 0.6), trimesh.transformations.translation_matrix((0, 0.57, 0)))]
    for sx in (-1, 1):
        for sz in (-1, 1):
            parts.append(trimesh.creation.box((0.06, 0.54, 0.06),
                                              trimesh.transformations.translation_matrix((sx * 0.38, 0.27, sz * 0.24))))
    trimesh.util.concatenate(parts).export(p)  # Y-up file: a table with 4 legs
    lo = session.load_object(p)
    tracer = Tracer(lo.triangles)
    cam = Camera.look_at(160, 160, 50.0, position=(1.2, -2.4, 1.9), target=(0.1, 0.0, 0.2))
    ious = []
    for (az, el), denoise in (((40.0, 55.0), False), ((200.0, 40.0), False), ((200.0, 40.0), True)):
        light = Light(az, el)
        st = dataclasses.replace(SPEC.render, samples=8, contact_shadows=True, shadow_samples=16, shadow_scale=0.5,
                                 shadow_denoise=denoise)
        out = session.render_view(cam, [_sun(light.direction, 3.0)], 0.0, st)
        plain = session.render_view(cam, [_sun(light.direction, 3.0)], 0.0, dataclasses.replace(st, contact_shadows=False))
        assert np.array_equal(out.rgba, plain.rgba) and plain.shadow_alpha is None
        sa, alpha = out.shadow_alpha, out.rgba[..., 3] / 255.0
        assert sa.shape == (160, 160) and sa.dtype == np.float32
        assert (sa[out.rgba[..., 3] == 255] == 0).all()
        assert (sa <= 1.0 - alpha + 1e-6).all() and sa.min() >= 0
        obj = tracer.trace(cam).mask
        truth = (hard_shadow(tracer, cam, light, skip=obj) > 0.5) & ~obj
        got = (sa > 0.5) & ~obj
        iou = (truth & got).sum() / (truth | got).sum()
        ious.append(iou)
        print(f"sun az {az} el {el}, shadow denoise {denoise}: shadow IoU {iou:.3f} ({truth.sum()} traced shadow px)")
        assert truth.sum() > 200
    assert min(ious) >= 0.85, ious


def test_bounce_limits_do_not_carry_over_between_views(session, tmp_path):
    """Per-type bounce limits come from Blender's defaults each render: a 2-bounce view does not
    leave the next 6-bounce view at 2 (its pixels equal the same view rendered before)."""
    path, _ = _procedural(tmp_path, "icosphere.obj")
    lo = session.load_object(path)
    c, r = _sphere(lo.triangles)
    sv = sample_view(SPEC.camera, 48, 48, 1, "b", 0, c, r)
    lights, world = sample_lights(SPEC.lights, 1, "b", 0, c, r)
    six = dataclasses.replace(SPEC.render, max_bounces=6)
    a = session.render_view(sv.camera, lights, world, six).rgba
    session.render_view(sv.camera, lights, world, dataclasses.replace(six, max_bounces=2))
    assert bpy.context.scene.cycles.diffuse_bounces == 2
    b = session.render_view(sv.camera, lights, world, six).rgba
    assert bpy.context.scene.cycles.diffuse_bounces == 4 and bpy.context.scene.cycles.transmission_bounces == 6
    assert np.array_equal(a, b)


# --- issue 27: the render cropped to the object's rectangle ---------------------------------
def test_crop_to_object_renders_the_same_object_pixels(session, tmp_path):
    """``crop_to_object``: Cycles renders only the rectangle of the object's projected vertices.
    Without the denoiser the pixels are the whole-frame render's, bit for bit (Cycles seeds each
    pixel by its position); outside the rectangle everything is transparent and the depth is
    NaN (background), and the rectangle holds every pixel of the traced mask. With the denoiser
    the alpha stays identical and the colour within a few levels (OIDN sees less of the frame;
    at 8 spp here ~2 levels mean, at 512² and 32 spp its quality against the converged image is
    bench_quality's ``--speed`` study). The shadow render after a
    cropped one still covers the whole frame."""
    from orgdata.geometry.camera import image_bbox_px

    path, _ = _procedural(tmp_path, "box.obj")
    lo = session.load_object(path)
    c, r = _sphere(lo.triangles)
    sv = sample_view(SPEC.camera, 96, 80, 3, "crop", 0, c, r)
    lights, world = sample_lights(SPEC.lights, 3, "crop", 0, c, r)
    st = dataclasses.replace(SPEC.render, samples=8, denoise=False, device="cpu")
    whole = session.render_view(sv.camera, lights, world, st, want_depth=True, hdri=_forest())
    crop = session.render_view(sv.camera, lights, world, dataclasses.replace(st, crop_to_object=True),
                               want_depth=True, hdri=_forest())
    box = image_bbox_px(sv.camera, lo.triangles)
    x0, y0, x1, y1 = box
    assert 0 < (x1 - x0) * (y1 - y0) < 0.8 * 96 * 80  # a real crop: the test is not vacuous
    assert np.array_equal(crop.rgba, whole.rgba)
    assert np.array_equal(np.isnan(crop.depth), np.isnan(whole.depth))
    np.testing.assert_allclose(crop.depth[~np.isnan(crop.depth)], whole.depth[~np.isnan(whole.depth)])
    mask = Tracer(lo.triangles).trace(sv.camera).mask
    inside = np.zeros(mask.shape, bool)
    inside[y0:y1, x0:x1] = True
    assert mask.sum() > 100 and not (mask & ~inside).any()
    den = dataclasses.replace(st, denoise=True, denoise_prefilter="NONE")
    a = session.render_view(sv.camera, lights, world, den, hdri=_forest()).rgba
    b = session.render_view(sv.camera, lights, world, dataclasses.replace(den, crop_to_object=True),
                            hdri=_forest()).rgba
    assert np.array_equal(a[..., 3], b[..., 3])
    d = np.abs(a[..., :3].astype(int) - b[..., :3].astype(int))[a[..., 3] > 0]
    print(f"denoised: mean |RGB| difference {d.mean():.3f}, max {d.max()}")
    assert d.mean() < 3.0
    sh = dataclasses.replace(st, samples=4, contact_shadows=True, shadow_samples=4)
    s_whole = session.render_view(sv.camera, lights, world, sh, hdri=_forest()).shadow_alpha
    s_crop = session.render_view(sv.camera, lights, world, dataclasses.replace(sh, crop_to_object=True),
                                 hdri=_forest()).shadow_alpha
    assert (s_whole[~inside] > 0.05).sum() > 20  # the shadow reaches outside the object's rectangle
    np.testing.assert_allclose(s_crop, s_whole, atol=1e-6)


# --- issue 27: the exact rim alpha -------------------------------------------------------------
def _rim_view(session, path, size=128):
    lo = session.load_object(path)
    c, r = _sphere(lo.triangles)
    sv = sample_view(SPEC.camera, size, size, 5, "rim", 0, c, r)
    lights, world = sample_lights(SPEC.lights, 5, "rim", 0, c, r)
    return sv.camera, lights, world


def test_exact_rim_alpha_is_closer_to_a_high_spp_render(session):
    """``exact_rim_alpha``: on the sword's rim (thin blade) the alpha of an 8-spp render is
    much closer to a 512-spp render's than the plain 8-spp alpha; the straight colour, and the
    alpha off the rim, are the plain render's."""
    cam, lights, world = _rim_view(session, ASSETS / "sword.obj")
    st = dataclasses.replace(SPEC.render, samples=8, denoise=False, crop_to_object=True, device="cpu")
    plain = session.render_view(cam, lights, world, st, hdri=_forest()).rgba
    exact = session.render_view(cam, lights, world, dataclasses.replace(st, exact_rim_alpha=True),
                                hdri=_forest()).rgba
    ref = session.render_view(cam, lights, world, dataclasses.replace(st, samples=512), hdri=_forest()).rgba
    ra, pa, ea = (x[..., 3] / 255.0 for x in (ref, plain, exact))
    rim = ((ra > 0) & (ra < 1)) | ((pa > 0) & (pa < 1))
    d_plain, d_exact = np.abs(pa - ra)[rim].mean(), np.abs(ea - ra)[rim].mean()
    print(f"rim pixels {rim.sum()}: mean |Δα| vs 512 spp: plain {d_plain:.4f}, exact {d_exact:.4f}")
    assert rim.sum() > 100
    assert d_exact < 0.5 * d_plain
    assert np.array_equal(exact[..., :3], plain[..., :3])
    assert (exact[..., 3] != plain[..., 3]).sum() > 50
    assert np.array_equal(exact[..., 3][~rim & (pa == 0)], plain[..., 3][~rim & (pa == 0)])


def test_exact_rim_alpha_keeps_a_translucent_material(session, tmp_path):
    """A material of alpha 0.5 (Principled BSDF ``Alpha``): a box seen through its front and
    back faces has Cycles' alpha about 1 − 0.5² = 0.75 inside (16 spp), and the exact rim alpha leaves every
    pixel of it as Cycles rendered it (never made opaque); the same box opaque gets its rim
    replaced."""
    import bpy

    path, _ = _procedural(tmp_path, "box.obj")
    cam, lights, world = _rim_view(session, path, size=96)
    st = dataclasses.replace(SPEC.render, samples=16, denoise=False, crop_to_object=True, device="cpu")
    opaque = session.render_view(cam, lights, world, st, hdri=_forest()).rgba
    opaque_x = session.render_view(cam, lights, world, dataclasses.replace(st, exact_rim_alpha=True),
                                   hdri=_forest()).rgba
    assert (opaque_x[..., 3] != opaque[..., 3]).sum() > 20  # the guard is not simply always on
    mat = bpy.data.materials.new("half_alpha")
    if not mat.node_tree:  # Blender 5 gives a new material its node tree already
        mat.use_nodes = True
    mat.node_tree.nodes["Principled BSDF"].inputs["Alpha"].default_value = 0.5
    for ob in bpy.context.scene.objects:
        if ob.type == "MESH" and not ob.name.startswith("orgdata_"):
            ob.data.materials.clear()
            ob.data.materials.append(mat)
    plain = session.render_view(cam, lights, world, st, hdri=_forest()).rgba
    exact = session.render_view(cam, lights, world, dataclasses.replace(st, exact_rim_alpha=True),
                                hdri=_forest()).rgba
    inside = binary_erosion(opaque[..., 3] == 255, iterations=2)
    a_in = plain[..., 3][inside] / 255.0
    assert inside.sum() > 100 and 0.6 < a_in.mean() < 0.9 and (a_in < 0.98).mean() > 0.9
    assert np.array_equal(exact, plain)


def test_exact_rim_alpha_uses_the_shared_tracer_once(session):
    """The worker offers its label tracer (``share_tracer``): the rim step asks for it once per
    object, after the render, and renders the same pixels as with a tracer of its own; the
    next load forgets it."""
    cam, lights, world = _rim_view(session, ASSETS / "sword.obj", size=64)
    st = dataclasses.replace(SPEC.render, samples=4, denoise=False, crop_to_object=True, exact_rim_alpha=True,
                             device="cpu")
    own = session.render_view(cam, lights, world, st).rgba
    calls = []
    cam, lights, world = _rim_view(session, ASSETS / "sword.obj", size=64)
    tracer = Tracer(session._loaded.triangles)
    session.share_tracer(lambda: calls.append(1) or tracer)
    shared = [session.render_view(cam, lights, world, st).rgba for _ in range(2)]
    assert len(calls) == 1
    assert np.array_equal(shared[0], own) and np.array_equal(shared[1], own)
    _rim_view(session, ASSETS / "sword.obj", size=64)
    session.render_view(cam, lights, world, st)
    assert len(calls) == 1


# --- issue 27: the quality floor's Cycles sampling keys -------------------------------------
def test_floor_sampling_keys_reach_cycles(session):
    """``sample_clamp_indirect``, ``sample_clamp_direct``, ``blur_glossy``, ``path_guiding``
    (with its training samples) and ``adaptive_min_samples`` are set on Cycles for the render;
    each changes the pixels (so Cycles used it), and the defaults come back on the next render at Blender's values, with
    the pixels of a render that never set them (nothing carries over between views). The cow:
    a convex shape has no indirect light to clamp."""
    lo = session.load_object(ASSETS / "spot.obj")
    c, r = _sphere(lo.triangles)
    sv = sample_view(SPEC.camera, 40, 40, 1, "f", 0, c, r)
    lights, world = sample_lights(SPEC.lights, 1, "f", 0, c, r)
    base = dataclasses.replace(SPEC.render, samples=8, denoise=False, max_bounces=4)
    hdri = _forest()
    a = session.render_view(sv.camera, lights, world, base, hdri=hdri).rgba
    cyc = bpy.context.scene.cycles
    defaults = (10.0, 0.0, 1.0, False)  # Blender's own
    assert (cyc.sample_clamp_indirect, cyc.sample_clamp_direct, cyc.blur_glossy, cyc.use_guiding) == defaults
    cases = [(dict(sample_clamp_indirect=0.05), lambda: cyc.sample_clamp_indirect == pytest.approx(0.05)),
             (dict(sample_clamp_direct=0.05), lambda: cyc.sample_clamp_direct == pytest.approx(0.05)),
             (dict(path_guiding=True, guiding_training_samples=4),
              lambda: cyc.use_guiding and cyc.use_surface_guiding and cyc.guiding_training_samples == 4)]
    for kw, on_cycles in cases:
        b = session.render_view(sv.camera, lights, world, dataclasses.replace(base, **kw), hdri=hdri).rgba
        assert on_cycles(), kw
        assert not np.array_equal(a, b), f"{kw}: the pixels did not change"
    # the adaptive minimum: a loose threshold stops pixels early; a minimum of every sample
    # gives the non-adaptive render's pixels
    loose = dataclasses.replace(base, samples=32, adaptive_threshold=0.5)
    early = session.render_view(sv.camera, lights, world, dataclasses.replace(loose, adaptive_min_samples=4),
                                hdri=hdri).rgba
    assert cyc.use_adaptive_sampling and cyc.adaptive_min_samples == 4
    full = session.render_view(sv.camera, lights, world, dataclasses.replace(loose, adaptive_min_samples=32),
                               hdri=hdri).rgba
    assert cyc.adaptive_min_samples == 32
    plain = session.render_view(sv.camera, lights, world, dataclasses.replace(base, samples=32), hdri=hdri).rgba
    assert not np.array_equal(early, full) and np.array_equal(full, plain)
    session.render_view(sv.camera, lights, world, dataclasses.replace(base, blur_glossy=0.0), hdri=hdri)
    assert cyc.blur_glossy == 0.0
    again = session.render_view(sv.camera, lights, world, base, hdri=hdri).rgba
    defaults = (10.0, 0.0, 1.0, False)  # Blender's own
    assert (cyc.sample_clamp_indirect, cyc.sample_clamp_direct, cyc.blur_glossy, cyc.use_guiding) == defaults
    assert np.array_equal(a, again)
