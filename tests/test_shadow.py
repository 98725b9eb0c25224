"""orgdata.shadow: slab shadows and reflections against analytic answers (real Embree)."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from orgdata.geometry.camera import Camera
from orgdata.geometry.labels import view_labels
from orgdata.geometry.tracer import Tracer
from orgdata.shadow import (Light, build_slab, cast, depth_sheet, hard_shadow, input_from_fields,
                            input_from_row, light_direction, reflection, soft_shadow)
from orgdata.shadow.casting import ground_points

BOX = (0.6, 0.4, 0.8)


def iou(a, b):
    return float((a & b).sum() / max((a | b).sum(), 1))


@pytest.fixture(scope="module")
def box():
    m = trimesh.creation.box(BOX)
    m.apply_translation((0, 0, BOX[2] / 2))
    return m.triangles


@pytest.fixture(scope="module")
def scene(box):
    cam = Camera.look_at(160, 160, 45, (1.6, -2.4, 1.5), (0, 0, 0.4), roll_deg=6)
    tr = Tracer(box).trace(cam)
    labels = view_labels(tr, cam)
    slab = build_slab(cam, labels["ph_front"], labels["ph_back"], tr.mask)
    return cam, tr, labels, slab


def analytic_box_shadow(cam, L):
    """Ground pixels inside the convex hull of the box footprint and its top corners moved
    along the sun direction onto z = 0."""
    from matplotlib.path import Path
    from scipy.spatial import ConvexHull

    hx, hy, h = BOX[0] / 2, BOX[1] / 2, BOX[2]
    base = np.array([[x, y] for x in (-hx, hx) for y in (-hy, hy)])
    top = base - h / L[2] * L[:2]
    pts = np.concatenate([base, top])
    hull = Path(pts[ConvexHull(pts).vertices])
    G, _, ok = ground_points(cam)
    inside = hull.contains_points(G[..., :2].reshape(-1, 2)).reshape(ok.shape)
    return inside & ok


@pytest.mark.parametrize("az, el", [(40.0, 40.0), (200.0, 30.0), (300.0, 55.0)])
def test_box_hard_shadow_matches_analytic_polygon(scene, box, az, el):
    cam, tr, _, slab = scene
    light = Light(az, el)
    truth = analytic_box_shadow(cam, light.direction) & ~tr.mask
    ours = hard_shadow(slab.scene(), cam, light, skip=tr.mask) > 0.5
    mesh = hard_shadow(Tracer(box), cam, light, skip=tr.mask) > 0.5
    assert truth.sum() > 200
    assert iou(mesh, truth) >= 0.97          # the caster itself on the true box
    assert iou(ours, truth) >= 0.95          # slab from GT pixel heights


def test_slab_points_are_the_traced_points(scene):
    cam, tr, _, _ = scene
    labels = view_labels(tr, cam)
    slab = build_slab(cam, labels["ph_front"], labels["ph_back"], tr.mask, extend_px=0.0)
    m = slab.valid
    assert m.sum() == tr.mask.sum()
    assert np.abs(slab.front[m] - tr.point_front[m]).max() < 1e-9
    assert np.abs(slab.back[m] - tr.point_back[m]).max() < 1e-9
    # sits on the ground and is closed: every edge of the mesh is shared by two faces
    assert abs(slab.bounds[0, 2]) < 1e-9
    f = slab.faces
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    _, cnt = np.unique(e[:, 0] * len(slab.vertices) + e[:, 1], return_counts=True)
    assert (cnt % 2 == 0).mean() > 0.999


def test_shadow_touches_the_contact(scene):
    """Light from behind the box (as seen from the camera): the shadow comes toward the camera
    and the ground pixels right under the object's bottom outline are dark."""
    cam, tr, _, slab = scene
    heading = np.degrees(np.arctan2(cam.R[2, 0], cam.R[2, 1]))
    light = Light(heading, 35.0)  # along the camera heading = behind the object
    sh = hard_shadow(slab.scene(), cam, light, skip=tr.mask) > 0.5
    cols = np.flatnonzero(tr.mask.any(axis=0))
    cols = cols[len(cols) // 5: -len(cols) // 5]  # away from the outline's corners
    touching = []
    for j in cols:
        i = np.flatnonzero(tr.mask[:, j]).max()  # lowest object pixel of the column
        touching.append(sh[i + 1, j])
    assert np.mean(touching) >= 0.95
    # ... whereas the depth-only sheet with its ground through the lowest *visible* point is
    # not guaranteed to; here the box's base is visible, so it touches as well
    sheet = depth_sheet(cam, tr.depth_front, tr.mask)
    assert abs(sheet.ground_z) < 0.01


def test_grid_boundary_edges_match_the_sorted_count():
    from orgdata.shadow.slab import boundary_edges, grid_boundary_edges, grid_triangles

    rng = np.random.default_rng(3)
    valid = rng.random((40, 50)) > 0.3
    valid[10:30, 10:40] = True
    a = np.sort(boundary_edges(grid_triangles(valid)), axis=1)
    b = np.sort(grid_boundary_edges(valid), axis=1)
    assert len(a) == len(b) > 100
    assert (a[np.lexsort(a.T[::-1])] == b[np.lexsort(b.T[::-1])]).all()


def test_light_direction_convention():
    assert np.allclose(light_direction(0, 0), [0, 1, 0])
    assert np.allclose(light_direction(90, 0), [1, 0, 0])
    assert np.allclose(light_direction(0, 90), [0, 0, 1], atol=1e-12)
    with pytest.raises(ValueError, match="elevation"):
        Light(0, 120)


def test_soft_shadow_with_tiny_light_equals_hard(scene):
    cam, tr, _, slab = scene
    sc = slab.scene()
    hard = hard_shadow(sc, cam, Light(40, 40), skip=tr.mask)
    soft = soft_shadow(sc, cam, Light(40, 40, softness_deg=0.02), samples=16, skip=tr.mask)
    assert np.mean(np.abs(soft - hard) > 0.5) < 0.002
    big = soft_shadow(sc, cam, Light(40, 40, softness_deg=12.0), samples=36, skip=tr.mask)
    partial = (big > 0.05) & (big < 0.95)
    assert partial.sum() > 50                      # a penumbra exists
    assert abs(big.sum() - hard.sum()) / hard.sum() < 0.15  # about the same total shadow
    # point light: tiny and far away = sun
    far = hard_shadow(sc, cam, Light(40, 40, distance=1e4), skip=tr.mask)
    assert iou(far > 0.5, hard > 0.5) > 0.99
    pt_soft = soft_shadow(sc, cam, Light(40, 40, 0.02, distance=5.0), 16, skip=tr.mask)
    pt_hard = hard_shadow(sc, cam, Light(40, 40, distance=5.0), skip=tr.mask)
    assert np.mean(np.abs(pt_soft - pt_hard) > 0.5) < 0.002
    assert pt_hard.sum() > hard.sum()  # a near point light casts a larger shadow


def test_mirror_reflection_is_the_mirror_image(scene, box):
    cam, tr, _, slab = scene
    H, W = cam.height, cam.width
    v, u = np.mgrid[0:H, 0:W]
    rgba = np.zeros((H, W, 4), np.uint8)  # colour codes the pixel: R = u, G = v
    rgba[..., 0], rgba[..., 1] = u, v
    rgba[tr.mask, 3] = 255
    rgb, cov = reflection(slab.scene(), cam, rgba, skip=tr.mask)
    mirrored = box.copy()
    mirrored[..., 2] *= -1
    mt = Tracer(mirrored).trace(cam)
    expect = mt.mask & ~tr.mask
    got = cov > 0.5
    assert expect.sum() > 300
    assert iou(got, expect) >= 0.95
    # each reflected pixel shows the point whose mirror image its ray hits
    q = expect & got
    M = mt.point_front[q]
    P = M * np.array([1.0, 1.0, -1.0])
    uv, _ = cam.project(P)
    col = rgb[q][:, :2] * 255.0
    visible = tr.mask[np.clip(np.round(uv[:, 1]).astype(int), 0, H - 1),
                      np.clip(np.round(uv[:, 0]).astype(int), 0, W - 1)]
    err = np.linalg.norm(col - uv, axis=1)[visible]
    assert visible.mean() > 0.8
    assert np.median(err) < 1.0 and np.mean(err < 2.0) > 0.9
    # glossy: blurrier but about the same coverage
    _, gcov = reflection(slab.scene(), cam, rgba, skip=tr.mask, glossiness_deg=3, samples=8)
    assert abs(gcov.sum() - cov.sum()) / cov.sum() < 0.2
    assert ((gcov > 0.05) & (gcov < 0.95)).sum() > ((cov > 0.05) & (cov < 0.95)).sum()


def test_fields_only_equals_row_camera(scene, box):
    """Recovered camera (scale-free, yaw 0) gives the same shadow once the light azimuth is
    turned into that frame."""
    cam, tr, labels, slab = scene
    rgba = np.zeros((cam.height, cam.width, 4), np.uint8)
    rgba[tr.mask] = 200
    inp = input_from_fields(rgba, labels)
    yaw = cam.yaw_deg
    a = hard_shadow(slab.scene(), cam, Light(40, 40), skip=tr.mask) > 0.5
    s2 = build_slab(inp.camera, inp.ph_front, inp.ph_back, inp.mask, up=inp.up)
    b = hard_shadow(s2.scene(), inp.camera, Light(40 - yaw, 40), skip=tr.mask) > 0.5
    assert iou(a, b) >= 0.97
    assert abs(s2.bounds[1, 2] - slab.bounds[1, 2] / cam.position[2]) < 0.01  # camera height 1


def test_depth_sheet_baseline_misses_the_back(scene, box):
    """Front-only sheet (no back surface, ground through its lowest point): over a ring of sun
    azimuths the closed slab follows the true shadow, the sheet does not."""
    cam, tr, labels, slab = scene
    sheet = depth_sheet(cam, labels["depth_front"], tr.mask)
    inter = np.zeros(2)
    union = np.zeros(2)
    for az in range(0, 360, 45):
        light = Light(az, 35)
        truth = hard_shadow(Tracer(box), cam, light, skip=tr.mask) > 0.5
        for k, m in enumerate([hard_shadow(slab.scene(), cam, light, skip=tr.mask) > 0.5,
                               hard_shadow(sheet.scene(), cam, light, ground_z=sheet.ground_z,
                                           skip=tr.mask) > 0.5]):
            inter[k] += (m & truth).sum()
            union[k] += (m | truth).sum()
    ours, base = inter / union  # pooled IoU over the ring
    assert ours >= 0.95
    assert base <= ours - 0.05


# --------------------------------------------------------------------------------------------
def _write_dataset(tmp_path, cam, tr, labels, name="ds", full=False):
    """One row; ``full``: every channel stored (a prediction set: its pixel heights are not the
    depths' own)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from orgdata.dataset.format import SCHEMA, ViewRow, encode_labels, row_to_record

    rgba = np.zeros((cam.height, cam.width, 4), np.uint8)
    rgba[tr.mask] = (180, 120, 90, 255)
    row = ViewRow("box", 0, "box.obj", 0, cam.width, cam.height, cam.vfov_deg, cam.pitch_deg,
                  cam.roll_deg, cam.yaw_deg, cam.K, cam.R, cam.position, np.eye(4), rgba,
                  {k: np.asarray(v, np.float32) for k, v in labels.items()})
    root = tmp_path / name
    (root / "shards").mkdir(parents=True)
    exr = encode_labels(row.labels, full=True) if full else None
    pq.write_table(pa.Table.from_pylist([row_to_record(row, labels_exr=exr)], schema=SCHEMA),
                   root / "shards" / "shard-00000.parquet")
    return root, row


def test_cli_dataset_row_and_image_fields(scene, tmp_path):
    from click.testing import CliRunner
    from PIL import Image

    from orgdata.cli import main
    from orgdata.dataset.format import encode_labels

    cam, tr, labels, _ = scene
    root, row = _write_dataset(tmp_path, cam, tr, labels)
    runner = CliRunner()
    out = tmp_path / "row.png"
    r = runner.invoke(main, ["shadow", str(root), "--row", "box:0", "--light-azimuth-world", "40",
                             "--light-elevation", "40", "--reflection", "0.5",
                             "--background", "#c0c8d0", "--out", str(out)])
    assert r.exit_code == 0, r.output
    with Image.open(out) as im:
        assert im.size == (cam.width, cam.height) and im.mode == "RGB"
        comp = np.asarray(im)
    with Image.open(tmp_path / "row.shadow.png") as im:
        sh = np.asarray(im) > 127
    ref = hard_shadow(build_slab(cam, labels["ph_front"], labels["ph_back"], tr.mask).scene(),
                      cam, Light(40, 40), skip=tr.mask) > 0.5
    assert iou(sh, ref) > 0.99
    assert (tmp_path / "row.reflection.png").exists()
    # shadowed background is darker than the plain background colour
    plain = ~sh & ~tr.mask
    assert comp[sh].mean() < 0.6 * comp[plain].mean()

    # --predictions: a shard set whose pixel heights are halved gives a shorter shadow
    half = {k: (v * 0.5 if k.startswith("ph_") else v) for k, v in labels.items()}
    pred, _ = _write_dataset(tmp_path, cam, tr, half, name="pred", full=True)
    out3 = tmp_path / "pred.png"
    r = runner.invoke(main, ["shadow", str(root), "--row", "box:0", "--predictions", str(pred),
                             "--light-azimuth-world", "40", "--light-elevation", "40", "--out", str(out3)])
    assert r.exit_code == 0, r.output
    assert "(predicted)" in r.output
    with Image.open(tmp_path / "pred.shadow.png") as im:
        sh3 = np.asarray(im) > 127
    assert 0.3 * sh.sum() < sh3.sum() < 0.9 * sh.sum()

    # IMAGE + FIELDS (the same view, camera recovered from the fields)
    img = tmp_path / "img.png"
    Image.fromarray(row.rgba).save(img)
    exr = tmp_path / "fields.exr"
    exr.write_bytes(encode_labels(labels, full=True))
    out2 = tmp_path / "img_out.png"
    r = runner.invoke(main, ["shadow", str(img), "--fields", str(exr), "--light-azimuth",
                             str(40 - cam.yaw_deg), "--light-elevation", "40", "--softness", "4",
                             "--samples", "9", "--out", str(out2)])
    assert r.exit_code == 0, r.output
    assert "recovered" in r.output
    with Image.open(out2) as im:
        assert im.size == (cam.width, cam.height)
    with Image.open(tmp_path / "img_out.shadow.png") as im:
        sh2 = np.asarray(im) > 127
    assert iou(sh2, ref) > 0.9

    # bad input: clear errors
    r = runner.invoke(main, ["shadow", str(img), "--light-azimuth", "0", "--light-elevation", "30",
                             "--out", str(out2)])
    assert r.exit_code != 0 and "--fields" in r.output
    r = runner.invoke(main, ["shadow", str(root), "--row", "nope:3", "--light-azimuth", "0",
                             "--light-elevation", "30", "--out", str(out2)])
    assert r.exit_code != 0 and "nope:3" in r.output
    bad = tmp_path / "bad.exr"
    bad.write_bytes(encode_labels({**labels}, full=True))  # complete file ...
    import OpenEXR
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                 {"ph_front": np.zeros((8, 8), np.float32)}).write(str(bad))  # ... overwritten
    r = runner.invoke(main, ["shadow", str(img), "--fields", str(bad), "--light-azimuth", "0",
                             "--light-elevation", "30", "--out", str(out2)])
    assert r.exit_code != 0 and "bad.exr" in r.output and "missing channels" in r.output


def test_row_without_camera_recovers_it(scene, tmp_path):
    """A prediction row written without a camera (NaN K/R): recovered from its fields."""
    cam, tr, labels, slab = scene
    _, row = _write_dataset(tmp_path, cam, tr, labels)
    row.K = np.full((3, 3), np.nan)
    row.R = np.full((3, 3), np.nan)
    inp = input_from_row(row)
    assert "recovered" in inp.camera_note
    assert abs(inp.camera.vfov_deg - cam.vfov_deg) < 0.1
    assert inp.camera.position.tolist() == [0.0, 0.0, 1.0]
    a = hard_shadow(slab.scene(), cam, Light(40, 40), skip=tr.mask) > 0.5
    b = cast(inp, Light(40 - cam.yaw_deg, 40)).shadow > 0.5
    assert iou(a, b) > 0.95


def test_cast_row_composite(scene, tmp_path):
    cam, tr, labels, _ = scene
    _, row = _write_dataset(tmp_path, cam, tr, labels)
    inp = input_from_row(row)
    res = cast(inp, Light(40, 40), background=(255, 255, 255), shadow_opacity=0.7)
    assert res.composite.shape == (cam.height, cam.width, 3)
    assert (res.composite[tr.mask] == (180, 120, 90)).all()  # the object stays on top
    assert abs(int(res.composite[res.shadow > 0.5].max()) - 255 * 0.3) <= 1
    assert res.composite[(res.shadow == 0) & ~tr.mask].min() == 255
    res = cast(inp, Light(40, 40), reflection_strength=0.4, background=(255, 255, 255))
    refl = res.reflection_coverage > 0.99
    assert refl.sum() > 100
    # 40 % of the object's colour over the (possibly shadowed) background
    expect = 0.6 * 255 * (1 - 0.7 * res.shadow[refl])[:, None] + 0.4 * np.array([180, 120, 90])
    assert np.abs(res.composite[refl] - expect).max() <= 1.5
