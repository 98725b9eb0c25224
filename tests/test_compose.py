"""orgdata compose: horizon formula, placement, re-render, texture, shadow, CLI and its faults.

The reference for every geometric check is the true box, moved by the placement compose chose,
traced from the background camera (real Embree, :class:`orgdata.geometry.tracer.Tracer`)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from orgdata.compose import (camera_from_fields, camera_from_horizon, compose, foot_point,
                             horizon_angles, read_camera_json)
from orgdata.geometry.camera import Camera
from orgdata.geometry.fields import horizon_line, perspective_fields
from orgdata.geometry.labels import view_labels
from orgdata.geometry.normalize import apply_transform
from orgdata.geometry.tracer import Tracer
from orgdata.shadow import Light, ShadowInput, hard_shadow

BOX = (0.6, 0.4, 0.8)
#: One colour per box face (±x, ±y, ±z).
FACE_RGB = np.array([(230, 40, 40), (40, 200, 60), (50, 80, 230), (230, 210, 40), (200, 60, 220),
                     (40, 210, 210)], dtype=np.uint8)
BG_SIZE = (160, 120)


def iou(a, b):
    return float((a & b).sum() / max((a | b).sum(), 1))


def face_ids(tris):
    """Face index 0..5 of each box triangle from its outward normal."""
    n = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    axis = np.abs(n).argmax(axis=1)
    return 2 * axis + (n[np.arange(len(n)), axis] < 0)


@pytest.fixture(scope="module")
def box():
    """The box, its camera, traced labels and an image whose faces have distinct colours."""
    m = trimesh.creation.box(BOX)
    m.apply_translation((0, 0, BOX[2] / 2))
    tris = m.triangles
    cam = Camera.look_at(128, 96, 45, (1.5, -2.3, 1.3), (0, 0, 0.4), roll_deg=4)
    tr = Tracer(tris).trace(cam)
    labels = view_labels(tr, cam)
    rgba = np.zeros((cam.height, cam.width, 4), np.uint8)
    rgba[tr.mask, :3] = FACE_RGB[face_ids(tris)[tr.prim_front[tr.mask]]]
    rgba[tr.mask, 3] = 255
    obj = ShadowInput(rgba, cam, labels["ph_front"], labels["ph_back"], tr.mask,
                      source="box:0")
    return tris, cam, tr, labels, obj


def bg_camera(obj_cam, pitch_change, width=BG_SIZE[0], height=BG_SIZE[1], roll=0.0, h=1.0):
    return Camera.from_angles(width, height, 50.0, obj_cam.pitch_deg - pitch_change, roll, 0.0,
                              (0.0, 0.0, h))


def truth_trace(tris, res):
    """The true box placed as compose placed its slab, traced from the background camera."""
    return Tracer(apply_transform(tris, res.placement.matrix)).trace(res.camera)


GREY = np.full((BG_SIZE[1], BG_SIZE[0], 3), 0.8)


# --- the horizon formula (geometry.md §9) -----------------------------------------------------
@pytest.mark.parametrize("size, vfov, pitch, roll", [((160, 120), 50, -20, 0), ((160, 120), 50, 0, 0),
                                                     ((120, 200), 35, 12, -7), ((640, 480), 70, -35, 25),
                                                     ((300, 200), 20, 3, 60)])
def test_horizon_angles_invert_camera_from_angles(size, vfov, pitch, roll):
    W, H = size
    cam = Camera.from_angles(W, H, vfov, pitch, roll, 33.0)
    l = horizon_line(cam)
    us = np.array([0.1 * W, 0.8 * W])
    p = np.stack([us, -(l[0] * us + l[2]) / l[1]], axis=1)
    got = horizon_angles(W, H, vfov, p[0], p[1])
    assert np.allclose(got, (pitch, roll), atol=1e-9)
    assert np.allclose(horizon_angles(W, H, vfov, p[1], p[0]), got, atol=1e-9)  # order free
    bc = camera_from_horizon(W, H, vfov, p[0], p[1], camera_height=2.0)
    ref = Camera.from_angles(W, H, vfov, pitch, roll, 0.0, (0, 0, 2.0))
    assert np.allclose(bc.camera.R, ref.R, atol=1e-9) and np.allclose(bc.camera.K, ref.K)
    assert bc.camera.position.tolist() == [0.0, 0.0, 2.0]


def test_horizon_faults():
    with pytest.raises(ValueError, match="vertical"):
        horizon_angles(100, 80, 50, (50, 0), (50, 70))
    with pytest.raises(ValueError, match="apart"):
        horizon_angles(100, 80, 50, (50, 40), (50.2, 40))
    with pytest.raises(ValueError, match="vfov"):
        horizon_angles(100, 80, 190, (0, 40), (99, 40))


def test_camera_from_exact_fields():
    cam = Camera.from_angles(96, 72, 48, -18, 5, 0)
    pf = perspective_fields(cam)
    bc = camera_from_fields(pf.latitude, pf.up_x, pf.up_y, camera_height=1.5)
    assert abs(bc.camera.vfov_deg - 48) < 0.05 and abs(bc.camera.pitch_deg + 18) < 0.05
    assert abs(bc.camera.roll_deg - 5) < 0.05 and bc.camera.position[2] == 1.5


# --- placement ----------------------------------------------------------------------------------
def test_foot_point_is_the_ground_under_the_pixel(box):
    cam = bg_camera(box[1], -10, h=1.7)  # pitch about -8°: the horizon is in view
    G = foot_point(cam, 70.3, 90.6)
    assert G[2] == 0.0
    uv, z = cam.project(G[None])
    assert np.allclose(uv[0], (70.3, 90.6), atol=1e-9) and z[0] > 0
    l = horizon_line(cam)
    v_h = -(l[0] * 70 + l[2]) / l[1]
    with pytest.raises(ValueError, match="above the horizon"):
        foot_point(cam, 70, v_h - 1)
    with pytest.raises(ValueError, match="outside"):
        foot_point(cam, 70, 500)


def test_contact_center_is_the_same_point_in_any_ground_frame():
    """A table's four feet: the foot is the centre between them, whatever the frame's yaw (the
    box of the contact is aligned with the object camera's heading)."""
    from orgdata.compose import contact_center
    from orgdata.compose.placement import heading_rotation

    legs = np.array([[x, y, z] for x in (-0.4, 0.4) for y in (-0.2, 0.3) for z in (0.0, 0.5)])
    top = np.array([[0.0, 0.05, 0.55], [0.3, -0.1, 0.6]])
    V = np.concatenate([legs, top, [[0.38, 0.28, 0.005]]]) + [1.0, 2.0, 0.0]
    c = contact_center(V, heading_deg=0.0)
    assert np.allclose(c, [1.0, 2.05, 0.0])
    M = heading_rotation(37.0)
    moved = V @ M.T + [5.0, -3.0, 0.0]
    assert np.allclose(contact_center(moved, heading_deg=37.0), M @ c + [5.0, -3.0, 0.0])


def test_same_camera_reproduces_the_object_image(box):
    """Background camera = the object's camera (moved over the origin), foot at the projection
    of the object's contact centre, scale 1: the re-render is the object's own image."""
    tris, cam, tr, _, obj = box
    bg = Camera(cam.width, cam.height, cam.K, cam.R, (0.0, 0.0, cam.position[2]))
    from orgdata.compose import contact_center
    from orgdata.shadow import build_slab

    c = contact_center(build_slab(cam, obj.ph_front, obj.ph_back, obj.mask).vertices, cam.yaw_deg)
    uv, _ = cam.project(c[None])
    res = compose(obj, np.full((cam.height, cam.width, 3), 0.5), bg, uv[0])
    a = res.render.alpha > 0.5
    assert iou(a, tr.mask) >= 0.99
    # away from colour edges (sub-ray averaging is a one-pixel box filter) the colours are exact
    from scipy.ndimage import maximum_filter, minimum_filter

    img = obj.rgba[..., :3].astype(int)
    flat = ((maximum_filter(img, (3, 3, 1)) == minimum_filter(img, (3, 3, 1))).all(axis=-1)
            & (minimum_filter(obj.rgba[..., 3], 3) == 255))
    inner = flat & (res.render.alpha >= 1)
    assert inner.sum() > 0.7 * tr.mask.sum()
    assert np.abs(res.render.rgb[inner] * 255 - obj.rgba[inner, :3]).max() <= 1.0
    assert res.coverage > 0.999
    assert abs(res.placement.scale - 1.0) < 1e-12 and abs(res.placement.turn_deg) < 1e-9


@pytest.mark.parametrize("pitch_change, yaw", [(0, 0), (20, 0), (30, 0), (20, 90), (10, 200)])
def test_silhouette_matches_the_traced_true_box(box, pitch_change, yaw):
    tris, cam, *_ , obj = box
    bg = bg_camera(cam, pitch_change, roll=0.0)
    res = compose(obj, GREY, bg, (80, 88), height_px=52, yaw_deg=yaw)
    truth = truth_trace(tris, res).mask
    got = res.render.alpha > 0.5
    assert truth.sum() > 800
    assert iou(got, truth) >= 0.95
    rows = np.flatnonzero(got.any(axis=1))
    assert abs((rows[-1] - rows[0] + 1) - 52) <= 1.5          # --height-px, measured on the mask
    soft = (res.render.alpha > 0.05) & (res.render.alpha < 0.95)
    assert soft.sum() > 20 and (soft & ~(truth ^ got)).sum() > 0  # antialiased edges exist
    # the foot stands on the ground point under --at and the ground maps onto the ground
    assert np.allclose(res.placement.foot, foot_point(bg, 80, 88))
    assert np.allclose(res.placed_vertices()[:, 2], res.placement.scale * res.slab.vertices[:, 2])


def test_texture_comes_from_the_faces_the_object_camera_saw(box):
    """Turned by 90°, the background camera sees a side the object's camera never saw: seen
    faces keep their colour, unseen pixels are flagged and the coverage is their share."""
    tris, cam, *_, obj = box
    bg = bg_camera(cam, 20)
    res = compose(obj, GREY, bg, (80, 90), height_px=60, yaw_deg=90)
    tb = truth_trace(tris, res)
    from scipy.ndimage import maximum_filter, minimum_filter

    fid = face_ids(tris)
    n = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    seen_face = np.einsum("ij,ij->i", n, cam.position - tris[:, 0]) > 0  # a convex box
    F = np.where(tb.mask, fid[np.maximum(tb.prim_front, 0)], -1)
    # pixels two or more pixels away from the true box's face edges and outline
    inner = (maximum_filter(F, 5) == minimum_filter(F, 5)) & tb.mask & (res.render.alpha >= 1.0)
    prim = tb.prim_front[inner]
    seen = seen_face[prim]
    assert inner.sum() > 500 and 0.1 < seen.mean() < 0.9   # both kinds are in view
    col = res.render.rgb[inner] * 255
    ok = np.abs(col[seen] - FACE_RGB[fid[prim[seen]]]).max(axis=1) <= 3
    assert ok.mean() >= 0.95
    assert (res.render.seen[inner][~seen] < 0.5).mean() >= 0.95
    assert (res.render.seen[inner][seen] > 0.5).mean() >= 0.95
    # unseen pixels take a colour of the object (the nearest seen texel), never black
    assert (res.render.rgb[inner][~seen].max(axis=1) > 0.1).all()
    # over every pixel (edges included, where the slab's walls stand in for grazing faces)
    a, sn = res.render.alpha, res.render.seen
    on_seen = np.zeros(F.shape, bool)
    on_seen[tb.mask] = seen_face[tb.prim_front[tb.mask]]
    assert (a * sn)[on_seen].sum() / a[on_seen].sum() >= 0.85
    assert (a * sn)[tb.mask & ~on_seen].sum() / a[tb.mask & ~on_seen].sum() <= 0.05
    assert abs(res.coverage - on_seen[tb.mask].mean()) < 0.1


def test_shadow_matches_the_true_box_and_darkens_multiplicatively(box):
    tris, cam, *_, obj = box
    bg = bg_camera(cam, 10)
    light = Light(110.0, 35.0)
    res = compose(obj, GREY, bg, (80, 80), height_px=50, light=light, shadow_opacity=0.6)
    tb = truth_trace(tris, res)
    truth = hard_shadow(Tracer(apply_transform(tris, res.placement.matrix)), bg, light,
                        skip=tb.mask) > 0.5
    free = ~tb.mask & (res.render.alpha == 0)
    got = res.shadow > 0.5
    assert (truth & free).sum() > 300
    assert iou(got & free, truth & free) >= 0.95
    full = free & (res.shadow >= 1.0)
    assert np.abs(res.composite[full].astype(float) - 0.8 * 0.4 * 255).max() <= 1.0
    assert (res.composite[free & (res.shadow == 0)] == round(0.8 * 255)).all()
    # a soft light: a penumbra around about the same amount of shadow
    soft = compose(obj, GREY, bg, (80, 80), height_px=50, light=Light(110.0, 35.0, 8.0),
                   samples=16).shadow
    assert ((soft > 0.05) & (soft < 0.95) & free).sum() > 50
    assert abs(soft[free].sum() - res.shadow[free].sum()) < 0.15 * res.shadow[free].sum()


def test_scale_is_relative_to_the_camera_heights(box):
    tris, cam, *_, obj = box
    h_o = cam.position[2]
    for S, h_b in ((1.0, h_o), (0.5, 2.0)):
        res = compose(obj, GREY, bg_camera(cam, 10, h=h_b), (80, 95), scale=S)
        assert abs(res.placement.scale - S * h_b / h_o) < 1e-12
        top = truth_trace(tris, res)  # the true box's top is at 0.8 s
        assert abs(res.placed_vertices()[:, 2].max() - BOX[2] * res.placement.scale) < 0.02
        assert top.mask.any()


# --- camera JSON ----------------------------------------------------------------------------------
def test_camera_json_forms(tmp_path):
    W, H = BG_SIZE
    ref = Camera.from_angles(W, H, 50, -20, 3, 0, (0, 0, 1.6))
    forms = {
        "angles": {"vfov_deg": 50, "pitch_deg": -20, "roll_deg": 3, "width": W, "height": H},
        "short": {"vfov": 50, "pitch": -20, "roll": 3},
        "KR": {"K": ref.K.ravel().tolist(), "R": ref.R.tolist(), "camera_position": [4, 5, 1.6]},
        "export": {**ref.to_dict()},
    }
    for name, d in forms.items():
        p = tmp_path / f"{name}.json"
        p.write_text(json.dumps(d))
        bc = read_camera_json(p, W, H, camera_height=None if name in ("KR", "export") else 1.6)
        assert np.allclose(bc.camera.R, ref.R, atol=1e-12) and np.allclose(bc.camera.K, ref.K)
        assert np.allclose(bc.camera.position, [0, 0, 1.6])


@pytest.mark.parametrize("content, match", [
    ({"vfov_deg": 50, "pitch_deg": -20}, r"missing keys.*roll_deg"),
    ({"K": np.eye(3).tolist()}, r"missing keys.*\['R'\]"),
    ({"vfov_deg": 50, "pitch_deg": -20, "roll_deg": 0, "width": 320, "height": 240},
     r"320x240 but the background is 160x120"),
    ({"K": [[100, 0, 319.5], [0, 100, 239.5], [0, 0, 1]], "R": np.eye(3).tolist()}, "another"),
    ({"K": np.eye(3).tolist(), "R": (2 * np.eye(3)).tolist(), "width": 160, "height": 120},
     "not a rotation"),
])
def test_camera_json_faults(tmp_path, content, match):
    p = tmp_path / "cam.json"
    p.write_text(json.dumps(content))
    with pytest.raises(ValueError, match=match) as e:
        read_camera_json(p, *BG_SIZE)
    assert "cam.json" in str(e.value)
    p.write_text("{not json")
    with pytest.raises(ValueError, match="not a readable camera JSON"):
        read_camera_json(p, *BG_SIZE)


# --- command line -------------------------------------------------------------------------------
def _write_rows(root, rows_labels_exr):
    import pyarrow as pa
    import pyarrow.parquet as pq

    from orgdata.dataset.format import SCHEMA, row_to_record

    (root / "shards").mkdir(parents=True)
    recs = [row_to_record(r, labels_exr=x) for r, x in rows_labels_exr]
    pq.write_table(pa.Table.from_pylist(recs, schema=SCHEMA), root / "shards" / "shard-00000.parquet")
    return root


def _row(obj, object_id="box", labels=None):
    from orgdata.dataset.format import ViewRow

    cam = obj.camera
    lab = {k: np.asarray(v, np.float32) for k, v in labels.items()}
    return ViewRow(object_id, 0, "box.obj", 0, cam.width, cam.height, cam.vfov_deg, cam.pitch_deg,
                   cam.roll_deg, cam.yaw_deg, cam.K, cam.R, cam.position, np.eye(4), obj.rgba, lab)


@pytest.fixture(scope="module")
def files(box, tmp_path_factory):
    """A dataset with the box row, the same labels as a prediction set, an image + fields EXR,
    a background photo and its camera JSON."""
    from PIL import Image

    from orgdata.dataset.format import encode_labels

    *_, labels, obj = box
    d = tmp_path_factory.mktemp("compose")
    ds = _write_rows(d / "ds", [(_row(obj, labels=labels), None)])
    pred = _write_rows(d / "pred", [(_row(obj, labels=labels), None)])
    img = d / "box.png"
    Image.fromarray(obj.rgba).save(img)
    # the same labels in the folder `orgdata predict --images box.png` writes (its own writer)
    from orgdata.tools.predictions import PredictionFolder

    folder = PredictionFolder(d / "predicted", {"path": "oracle", "sha256": "0" * 64, "step": 0}, 64)
    (key,) = folder.image_keys([img])
    with folder.writing([key]):
        folder.add(key, str(img), obj.rgba, labels, pictures=False)
    exr = d / "box_fields.exr"
    exr.write_bytes(encode_labels(labels, full=True))
    W, H = BG_SIZE
    v, u = np.mgrid[0:H, 0:W]
    photo = np.stack([90 + u // 2, 120 + v // 3, 150 + 0 * u], axis=-1).astype(np.uint8)
    bg = d / "photo.png"
    Image.fromarray(photo).save(bg)
    cam = d / "bg.json"
    cam.write_text(json.dumps({"vfov_deg": 50, "pitch_deg": -12.0, "roll_deg": 2,
                               "width": W, "height": H}))
    return {"dir": d, "ds": ds, "pred": pred, "img": img, "exr": exr, "bg": bg, "cam": cam,
            "photo": photo, "predicted": d / "predicted"}


def run_cli(*args):
    from click.testing import CliRunner

    from orgdata.cli import main

    return CliRunner().invoke(main, ["compose", *map(str, args)])


def _read(p, mode=None):
    from PIL import Image

    with Image.open(p) as im:
        return np.asarray(im if mode is None else im.convert(mode))


def test_cli_dataset_row_with_debug(files, box, tmp_path):
    tris = box[0]
    out, dbg = tmp_path / "comp.png", tmp_path / "debug"
    r = run_cli(files["ds"], "--row", "box:0", "--background", files["bg"], "--camera", files["cam"],
                "--at", "84,86", "--height-px", "55", "--yaw", "30", "--light-azimuth", "120",
                "--light-elevation", "40", "--out", out, "--debug", dbg)
    assert r.exit_code == 0, r.output
    assert "texture seen by the object's camera" in r.output
    comp = _read(out)
    assert comp.shape == files["photo"].shape
    summary = json.loads((dbg / "compose.json").read_text())
    T = np.array(summary["placement"]["matrix"])
    bc = read_camera_json(files["cam"], *BG_SIZE)
    truth = Tracer(apply_transform(tris, T)).trace(bc.camera).mask
    mask = _read(dbg / "mask.png") > 127
    assert iou(mask, truth) >= 0.95
    shadow = _read(dbg / "shadow.png") > 127
    assert shadow.sum() > 200
    free = ~mask & (_read(dbg / "mask.png") == 0)
    # darkened by the shadow, untouched elsewhere
    assert (comp[shadow & free].astype(int) < files["photo"][shadow & free]).all()
    assert (comp[~shadow & free & (_read(dbg / "shadow.png") == 0)]
            == files["photo"][~shadow & free & (_read(dbg / "shadow.png") == 0)]).all()
    ply = trimesh.load(dbg / "slab.ply", process=False)
    from orgdata.shadow import build_slab

    from orgdata.dataset.format import labels_of
    from orgdata.dataset.reader import Dataset

    obj = box[-1]
    L = labels_of(Dataset(files["ds"]).get_record("box", 0))  # the row as its reader gives it
    slab = build_slab(obj.camera, L["ph_front"].astype(np.float64), L["ph_back"].astype(np.float64), obj.mask)
    assert len(ply.faces) == summary["slab_triangles"] == len(slab.faces)
    assert np.abs(ply.vertices - apply_transform(slab.vertices, T)).max() < 1e-3
    assert 0 < summary["coverage"] <= 1 and _read(dbg / "object.png").shape[2] == 4
    assert (_read(dbg / "seen.png") > 0).sum() > 0.5 * mask.sum()

    # --horizon with the JSON camera's horizon and vfov gives the same composite
    l = horizon_line(bc.camera)
    p = [(u, -(l[0] * u + l[2]) / l[1]) for u in (10.0, 150.0)]
    out2 = tmp_path / "hz.png"
    r = run_cli(files["ds"], "--row", "box:0", "--background", files["bg"], "--vfov", "50",
                "--horizon", ",".join(f"{x:.9f}" for x in (*p[0], *p[1])), "--at", "84,86",
                "--height-px", "55", "--yaw", "30", "--light-azimuth", "120", "--light-elevation",
                "40", "--out", out2)
    assert r.exit_code == 0, r.output
    assert np.abs(_read(out2).astype(int) - comp).max() <= 1


def test_cli_fields_and_predictions_agree_with_the_row(files, tmp_path):
    """The camera recovered from the (here exact) fields has yaw 0 and height 1; compose's turn
    and scale make the composite the same as with the row's true camera."""
    common = ["--background", files["bg"], "--camera", files["cam"], "--at", "80,84",
              "--height-px", "50"]
    outs = {}
    for name, src in (("row", [files["ds"], "--row", "box:0"]),
                      ("fields", [files["img"], "--fields", files["exr"]]),
                      ("pred_row", [files["ds"], "--row", "box:0", "--predictions", files["pred"]]),
                      ("image_pred", [files["img"], "--predictions", files["pred"]]),
                      ("predict_folder", [files["img"], "--predictions", files["predicted"]]),
                      ("predict_folder_row", [files["predicted"], "--row", "box:0"])):
        dbg = tmp_path / name
        r = run_cli(*src, *common, "--out", tmp_path / f"{name}.png", "--debug", dbg)
        assert r.exit_code == 0, (name, r.output)
        outs[name] = _read(dbg / "mask.png") > 127
        if name != "row":
            assert "recovered" in r.output or name.startswith(("image_pred", "predict_folder"))
    for name in ("fields", "pred_row", "image_pred", "predict_folder", "predict_folder_row"):
        assert iou(outs[name], outs["row"]) >= 0.95, name


def _assert_refused(r, tmp_path, *names):
    assert r.exit_code != 0, r.output
    for n in names:
        assert n in r.output, (n, r.output)
    assert not (tmp_path / "out.png").exists() and not (tmp_path / "dbg").exists()


def test_cli_fault_foot_above_the_horizon(files, tmp_path):
    r = run_cli(files["ds"], "--row", "box:0", "--background", files["bg"], "--camera", files["cam"],
                "--at", "80,3", "--out", tmp_path / "out.png", "--debug", tmp_path / "dbg")
    _assert_refused(r, tmp_path, "--at 80,3", "above the horizon", "photo.png")


def test_cli_fault_camera_json_missing_keys(files, tmp_path):
    cam = tmp_path / "partial.json"
    cam.write_text(json.dumps({"vfov_deg": 50, "pitch_deg": -20}))
    r = run_cli(files["ds"], "--row", "box:0", "--background", files["bg"], "--camera", cam,
                "--at", "80,90", "--out", tmp_path / "out.png", "--debug", tmp_path / "dbg")
    _assert_refused(r, tmp_path, "partial.json", "missing keys", "roll_deg")


def test_cli_fault_background_of_another_size(files, tmp_path):
    cam = tmp_path / "big.json"
    cam.write_text(json.dumps({"vfov_deg": 50, "pitch_deg": -20, "roll_deg": 0, "width": 320,
                               "height": 240}))
    r = run_cli(files["ds"], "--row", "box:0", "--background", files["bg"], "--camera", cam,
                "--at", "80,90", "--out", tmp_path / "out.png", "--debug", tmp_path / "dbg")
    _assert_refused(r, tmp_path, "big.json", "320x240", "160x120")


def test_cli_fault_row_without_back_pixel_heights(files, box, tmp_path):
    import OpenEXR

    from orgdata.dataset.format import encode_labels

    *_, labels, obj = box
    chans = {k: np.asarray(v, np.float32) for k, v in labels.items() if k != "ph_back"}
    import io
    buf = io.BytesIO()
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                 chans).write(buf)
    nan_back = dict(labels, ph_back=np.full_like(labels["ph_back"], np.nan))
    ds = _write_rows(tmp_path / "noback", [(_row(obj, "nochannel", labels), buf.getvalue()),
                                           # the full layout: a format-5 row derives ph_back from its depth
                                           (_row(obj, "allnan", nan_back), encode_labels(nan_back, full=True))])
    for row, why in (("nochannel:0", "ph_back"), ("allnan:0", "no back pixel heights")):
        r = run_cli(ds, "--row", row, "--background", files["bg"], "--camera", files["cam"],
                    "--at", "80,90", "--out", tmp_path / "out.png", "--debug", tmp_path / "dbg")
        _assert_refused(r, tmp_path, row, why)


def test_cli_other_refusals(files, tmp_path):
    before = files["bg"].read_bytes()
    base = [files["ds"], "--row", "box:0", "--background", files["bg"]]
    cases = [
        ([*base, "--camera", files["cam"], "--at", "80,90", "--out", files["bg"]], "overwrite an input"),
        ([*base, "--at", "80,90", "--out", tmp_path / "out.png"], "exactly one of"),
        ([*base, "--camera", files["cam"], "--vfov", "50", "--horizon", "0,1,2,3", "--at", "80,90",
          "--out", tmp_path / "out.png"], "exactly one of"),
        ([*base, "--camera", files["cam"], "--at", "80", "--out", tmp_path / "out.png"], "U,V"),
        ([*base, "--camera", files["cam"], "--at", "80,90", "--light-azimuth", "10",
          "--out", tmp_path / "out.png"], "together"),
        ([*base, "--camera", files["cam"], "--at", "80,90", "--out", tmp_path / "out.xyz"], "suffix"),
        ([*base, "--camera", files["cam"], "--at", "80,90", "--height-px", "5000",
          "--out", tmp_path / "out.png"], None),
        ([files["img"], "--background", files["bg"], "--camera", files["cam"], "--at", "80,90",
          "--out", tmp_path / "out.png"], "--fields"),
    ]
    for args, msg in cases:
        r = run_cli(*args)
        if msg is None:  # a huge object is fine: it is simply large
            assert r.exit_code == 0, r.output
            (tmp_path / "out.png").unlink()
            continue
        assert r.exit_code != 0 and msg in r.output, (args, r.output)
        assert not (tmp_path / "out.png").exists() and not (tmp_path / "out.xyz").exists()
    assert files["bg"].read_bytes() == before


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """A tiny network's run directory (one training step): its weights are rewritten below."""
    pytest.importorskip("torch")
    from orgdata.model._testdata import write_shards
    from orgdata.model.train import TrainConfig, train

    d = tmp_path_factory.mktemp("tiny_run")
    write_shards(d / "tr", ["t-0", "t-1"], views=1, size=32, row_group_size=4)
    cfg = TrainConfig(model="tiny", steps=1, batch_size=2, size=32, workers=0,
                      val_every=1000, ckpt_every=1, log_every=1, seed=1, device="cpu")
    train(d / "tr", cfg, d / "run", progress=False)
    return d / "run"


def _with_weights(run, dst, edit):
    """A copy of ``run`` at ``dst`` whose latest weights are ``edit(net)``'s; returns the network."""
    import shutil

    import torch
    from safetensors.torch import save

    from orgdata.model.train import latest_checkpoint, load_checkpoint

    shutil.copytree(run, dst)
    net, _, _ = load_checkpoint(dst)
    with torch.no_grad():
        edit(net)
    Path(latest_checkpoint(dst)["weights"]).write_bytes(save(
        {k: t.detach().contiguous() for k, t in net.state_dict().items()}, metadata={"step": "1", "objective": "org"}))
    return net


def _constant_fields(net):
    """Every output a constant: latitude 0 and up (0, -1) at every pixel."""
    head = net.head[-1]
    head.weight.zero_()
    head.bias.copy_(head.bias.new_tensor([0.0, 0.0, 0.5, -1.0, 0.0]))


def _green_is_latitude(net):
    """The picture's green channel passed through the stem and head as the latitude output (the
    encoder's path zeroed) and up (0, -1): on the photo (green rising downwards) a latitude that
    falls from about +0.22 rad at the top row to -0.22 at the bottom, a pitch-0 camera's."""
    for conv, bn, _ in net.stem:
        conv.weight.zero_()
        conv.weight[1, 1, 1, 1] = 1.0
        bn.running_mean.zero_(), bn.running_var.fill_(1.0), bn.weight.fill_(1.0), bn.bias.zero_()
        bn.bias[1] = 10.0  # positive through the ReLU
    net.to_stem.weight.zero_()
    net.to_stem.bias.zero_()
    h1, _, h2 = net.head
    h1.weight.zero_(), h1.bias.zero_(), h2.weight.zero_(), h2.bias.zero_()
    h1.weight[1, 1, 1, 1] = 1.0
    h2.weight[2, 1, 0, 0], h2.bias[2], h2.bias[3] = -0.22, 4.987, -1.0


def test_cli_checkpoint_background_camera(files, tiny_run, tmp_path):
    """--checkpoint predicts the background's fields with the network and recovers the camera
    from them: the same camera as the recovery on the network's own prediction of the photo."""
    from orgdata.compose import camera_from_checkpoint
    from orgdata.model.predict import predict_image

    net = _with_weights(tiny_run, tmp_path / "run", _green_is_latitude)
    rgba = np.concatenate([files["photo"], np.full(files["photo"].shape[:2] + (1,), 255, np.uint8)], -1)
    lab = predict_image(net, rgba, 32)
    lat = lab["latitude"][:, 80]
    assert lat[0] > 0.15 and lat[-1] < -0.15 and np.all(np.diff(lat) <= 1e-6)  # the construction holds
    expect = camera_from_fields(lab["latitude"], lab["up_x"], lab["up_y"])
    got = camera_from_checkpoint(files["photo"], tmp_path / "run")
    assert np.allclose(got.camera.R, expect.camera.R) and np.allclose(got.camera.K, expect.camera.K)
    r = run_cli(files["ds"], "--row", "box:0", "--background", files["bg"], "--checkpoint",
                tmp_path / "run", "--at", "80,110", "--out", tmp_path / "out.png")
    assert r.exit_code == 0, r.output
    assert (tmp_path / "out.png").exists()


def test_cli_checkpoint_without_a_usable_camera_is_refused(files, tiny_run, tmp_path):
    """A network whose fields give no usable camera (every pixel the same latitude): a clear error
    and nothing written."""
    from orgdata.compose import camera_from_checkpoint
    from orgdata.model.predict import predict_image

    net = _with_weights(tiny_run, tmp_path / "run", _constant_fields)
    rgba = np.concatenate([files["photo"], np.full(files["photo"].shape[:2] + (1,), 255, np.uint8)], -1)
    lab = predict_image(net, rgba, 32)
    assert np.ptp(lab["latitude"]) == 0 and np.all(lab["up_y"] == -1)  # the construction holds
    with pytest.raises(ValueError, match="no usable camera|no camera"):
        camera_from_fields(lab["latitude"], lab["up_x"], lab["up_y"])
    with pytest.raises(ValueError, match="no usable camera|no camera"):
        camera_from_checkpoint(files["photo"], tmp_path / "run")
    r = run_cli(files["ds"], "--row", "box:0", "--background", files["bg"], "--checkpoint",
                tmp_path / "run", "--at", "80,90", "--out", tmp_path / "out.png", "--debug",
                tmp_path / "dbg")
    _assert_refused(r, tmp_path, "photo.png", "camera")
