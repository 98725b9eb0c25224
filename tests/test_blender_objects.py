"""Real Cycles renders of what object corpora bring: vertex-coloured PLY/OBJ scans, Z-up files,
meshes over the triangle budget, untextured objects and the exposure rule."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.blender
bpy = pytest.importorskip("bpy")
trimesh = pytest.importorskip("trimesh")
from scipy.ndimage import binary_erosion  # noqa: E402

from orgdata.blender import AssetError  # noqa: E402
from orgdata.geometry.camera import Camera  # noqa: E402
from orgdata.geometry.exposure import srgb_decode  # noqa: E402
from orgdata.geometry.tracer import Tracer  # noqa: E402
from orgdata.meshes import Limits  # noqa: E402
from orgdata.spec import load_spec  # noqa: E402

SPEC = load_spec("test")
ASSETS = Path(__file__).parent / "assets"
#: One colour per box face, sRGB bytes: +x, -x, +y, -y, +z, -z (file axes).
FACE_COLORS = np.array([[210, 40, 40], [40, 190, 40], [40, 60, 220], [220, 200, 30], [200, 40, 200],
                        [30, 200, 210]], dtype=np.uint8)


@pytest.fixture
def session(blender_session):
    """conftest's Blender session (one per test process)."""
    return blender_session


def _coloured_box(tmp_path: Path):
    """A box whose faces have their own 4 vertices, each face one colour: written as PLY
    (uchar red/green/blue) and OBJ (``v x y z r g b``)."""
    verts, faces, cols = [], [], []
    for axis in range(3):
        for sign in (1.0, -1.0):
            k = len(verts)
            u, w = [(axis + 1) % 3, (axis + 2) % 3]
            quad = []
            for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
                p = np.zeros(3)
                p[axis], p[u], p[w] = sign * 0.5, a * 0.5, b * 0.5
                quad.append(p)
            verts += quad
            f = [[k, k + 1, k + 2], [k, k + 2, k + 3]]
            faces += f if sign > 0 else [t[::-1] for t in f]
            cols += [FACE_COLORS[2 * axis + (sign < 0)]] * 4
    verts, faces, cols = np.array(verts), np.array(faces), np.array(cols)
    m = trimesh.Trimesh(verts, faces, process=False)
    m.visual = trimesh.visual.ColorVisuals(m, vertex_colors=np.column_stack([cols, np.full(len(cols), 255)]))
    ply = tmp_path / "scan.ply"
    m.export(ply)
    obj = tmp_path / "print.obj"
    with open(obj, "w") as f:
        for v, c in zip(verts, cols / 255.0):
            f.write(f"v {v[0]:.6f} {v[1]:.6f} {v[2]:.6f} {c[0]:.6f} {c[1]:.6f} {c[2]:.6f}\n")
        for t in faces + 1:
            f.write(f"f {t[0]} {t[1]} {t[2]}\n")
    return ply, obj


def _face_of(normals_world: np.ndarray, M: np.ndarray) -> np.ndarray:
    """Index into FACE_COLORS of world normals, through the Y-up import (world = (x, -z, y))."""
    file_n = normals_world @ np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]]).T  # world → file axes
    axis = np.abs(file_n).argmax(1)
    sign = np.take_along_axis(file_n, axis[:, None], 1)[:, 0]
    return 2 * axis + (sign < 0)


@pytest.mark.parametrize("fmt", ["ply", "obj"])
def test_vertex_colours_render(session, tmp_path, fmt):
    ply, obj = _coloured_box(tmp_path)
    lo = session.load_object(ply if fmt == "ply" else obj)
    assert lo.vertex_colors and not lo.untextured
    tracer = Tracer(lo.triangles)
    tri = lo.triangles
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    faces = _face_of(n, lo.object_to_world)
    settings = dataclasses.replace(SPEC.render, samples=16)
    got, want = [], []
    for pos in ((1.6, -1.9, 1.5), (-1.8, 1.5, 1.4)):  # two views: five faces seen in all
        cam = Camera.look_at(96, 96, 40.0, pos, (0.0, 0.0, 0.5))
        out = session.render_view(cam, [], 1.0, settings)  # a uniform white world only
        tr = tracer.trace(cam)
        inner = binary_erosion(tr.mask, iterations=2)
        got.append(out.rgba[inner][:, :3].astype(float))
        want.append(faces[tr.prim_front[inner]])
    got, want = np.concatenate(got), np.concatenate(want)
    assert len(set(want.tolist())) >= 5
    # Principled's specular adds the white world to every channel, (1 - F)·albedo + F in linear
    # light: the chromaticity (x - min) / (max - min) of a pixel is free of F and must be its face's.
    def chroma(c):
        lin = srgb_decode(np.asarray(c, dtype=float) / 255.0)
        lo_, hi_ = lin.min(-1, keepdims=True), lin.max(-1, keepdims=True)
        return (lin - lo_) / np.maximum(hi_ - lo_, 1e-6)

    cg, cf = chroma(got), chroma(FACE_COLORS)
    nearest = np.linalg.norm(cg[:, None] - cf[None], axis=2).argmin(1)
    share = float((nearest == want).mean())
    err = np.abs(cg - cf[want]).mean()
    # the strongest channel (where F matters least) is the face's own, in brightness too
    top = np.abs(got.max(1) - FACE_COLORS[want].max(1).astype(float))
    print(f"{fmt}: {share:.2%} of {len(got)} object pixels have their face's colour; chroma error "
          f"{err:.3f}; strongest channel off by {np.median(top):.1f}/255 (median)")
    assert share >= 0.99 and err <= 0.1 and np.median(top) <= 20
    # a grey render would have no chroma at all
    assert np.median(got.max(1) - got.min(1)) > 60


def test_z_up_file_and_triangle_budget(session, tmp_path):
    m = trimesh.creation.box(extents=(0.4, 0.7, 1.0))  # tall along the file's z
    p = tmp_path / "printable.stl"
    m.export(p)
    tz = session.load_object(p, up_axis="z").triangles.reshape(-1, 3)
    ty = session.load_object(p, up_axis="y").triangles.reshape(-1, 3)
    np.testing.assert_allclose(np.ptp(tz, 0), [0.4, 0.7, 1.0], atol=1e-6)  # stands upright
    np.testing.assert_allclose(np.ptp(ty, 0), [0.4, 1.0, 0.7], atol=1e-6)  # lies on its side
    with pytest.raises(AssetError, match=r"^12 triangles exceed the triangle budget job.max_triangles = 10$"):
        session.load_object(p, limits=Limits(max_triangles=10))
    # a quad OBJ: the file's face count is a lower bound, the imported polygons give the count
    q = tmp_path / "quads.obj"
    q.write_text(m.export(file_type="obj"))
    with pytest.raises(AssetError, match="12 triangles exceed"):
        session.load_object(q, limits=Limits(max_triangles=11))
    assert len(session.load_object(q, limits=Limits(max_triangles=12)).triangles) == 12


def test_untextured_flag(session):
    assert session.load_object(ASSETS / "BoxTextured.glb").untextured is False
    assert session.load_object(ASSETS / "spot.obj").untextured is False
    assert session.load_object(ASSETS / "penguin.obj").untextured is True


@pytest.mark.parametrize("denoise", [False, True])
def test_exposure_rule_scales_light_into_range(session, tmp_path, denoise):
    """A white box under a strong sun over-exposes; the rule develops it as if every light were
    scaled by the recorded factor, and that equals rendering with the scaled lights, also through
    OIDN (the paper spec's prefilter NONE: the denoiser sees the unscaled film, which is why the
    rule needs no pre-pass)."""
    from orgdata.dataset.quality import view_measures
    from orgdata.geometry.sampler import LightSample

    (tmp_path / "w.mtl").write_text("newmtl white\nKd 1 1 1\nKs 0 0 0\n")
    p = tmp_path / "white.obj"
    p.write_text("mtllib w.mtl\nusemtl white\n" + trimesh.creation.box().export(file_type="obj"))
    lo = session.load_object(p)
    cam = Camera.look_at(64, 64, 40.0, (1.8, -2.2, 1.6), (0, 0, 0.5))
    mask = Tracer(lo.triangles).trace(cam).mask
    sun = [LightSample("SUN", (2, -2, 3), (-0.485, 0.485, -0.728), 6.0, 0.5)]
    settings = dataclasses.replace(SPEC.render, samples=16, denoise=denoise, denoise_prefilter="NONE")
    raw = session.render_view(cam, sun, 1.5, settings)
    exp = load_spec("test").exposure
    exp = dataclasses.replace(exp, mode="median")
    session.check(settings, exposure=exp)  # the probe frame goes through the rule's EXR too
    lo = session.load_object(p)
    ruled = session.render_view(cam, sun, 1.5, settings, exposure=exp)
    k = ruled.exposure_scale
    before, after = view_measures(raw.rgba, mask), view_measures(ruled.rgba, mask)
    print(f"exposure factor {k:.3f}; clipped {before['clipped_fraction']:.2f} → {after['clipped_fraction']:.2f}, "
          f"median luma {before['luminance_median']:.2f} → {after['luminance_median']:.2f}")
    assert raw.exposure_scale == 1.0 and k < 1.0
    assert before["clipped_fraction"] > 0.3 and after["clipped_fraction"] < 0.05
    # the same image as lights and world scaled by k (linear light transport), up to noise
    scaled = session.render_view(cam, [dataclasses.replace(sun[0], energy=6.0 * k)], 1.5 * k, settings)
    diff = np.abs(scaled.rgba[mask].astype(int) - ruled.rgba[mask].astype(int))[:, :3]
    print(f"denoise {denoise}: |ruled - scaled lights| median {np.median(diff):.0f}, 95th percentile "
          f"{np.percentile(diff, 95):.0f}, max {diff.max()} (8-bit levels)")
    assert np.median(diff) <= 1 and np.percentile(diff, 95) <= 4
    # the median luminance now lies in range (luma of sRGB values ≈ sRGB of luminance)
    lo_t, hi_t = exp.median_luminance
    assert lo_t - 0.05 <= after["luminance_median"] <= hi_t + 0.05
