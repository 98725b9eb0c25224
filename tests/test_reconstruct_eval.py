"""`orgdata reconstruct`, `orgdata eval` (ORG rows and external depth baselines) and
`orgdata export --images`, on a tiny traced dataset written as real Parquet."""
import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import trimesh
from click.testing import CliRunner
from scipy.spatial import cKDTree

from orgdata.cli import main
from orgdata.dataset.format import SCHEMA, ViewRow, encode_labels, rgb_png_of, row_to_record
from orgdata.dataset.reader import Dataset
from orgdata.dataset.viewfiles import point_cloud_ply, view_stem, write_map
from orgdata.geometry.camera import Camera
from orgdata.geometry.labels import view_labels
from orgdata.geometry.tracer import Tracer
from orgdata.tools.evaluate import evaluate, evaluate_datasets

SIZE = 64
MESHES = {
    "box": lambda: trimesh.creation.box(extents=(1.0, 0.6, 0.8)),
    "cyl": lambda: trimesh.creation.cylinder(radius=0.4, height=1.2, sections=32),
    "ball": lambda: trimesh.creation.icosphere(subdivisions=2, radius=0.5),
}
VIEWS = [((2.2, -2.5, 1.6), 50.0, 0.0), ((-3.0, -1.0, 0.9), 40.0, 6.0), ((0.3, 2.0, 3.4), 60.0, -8.0)]
ORG, CONST = "ORG", "ORG ph + constant camera"


def _rows():
    rows, traces = [], []
    for name, make in MESHES.items():
        tris = np.array(make().triangles, dtype=np.float64)
        tris[..., 2] -= tris[..., 2].min()
        tracer = Tracer(tris)
        for view, (pos, vfov, roll) in enumerate(VIEWS):
            cam = Camera.look_at(SIZE, SIZE, vfov, pos, (0, 0, 0.4), roll_deg=roll)
            t = tracer.trace(cam)
            labels = view_labels(t, cam)
            rgba = np.zeros((SIZE, SIZE, 4), np.uint8)
            shade = np.clip(255 * (1.2 - np.nan_to_num(t.depth_front) / 6), 0, 255)
            rgba[..., 0] = np.where(t.mask, shade, 0)
            rgba[..., 1] = np.where(t.mask, 120, 0)
            rgba[..., 3] = np.where(t.mask, 255, 0)
            rows.append(ViewRow(
                object_id=name, view=view, source="test", seed=view, width=SIZE, height=SIZE,
                vfov_deg=cam.vfov_deg, pitch_deg=cam.pitch_deg, roll_deg=cam.roll_deg,
                yaw_deg=cam.yaw_deg, K=cam.K, R=cam.R, camera_position=cam.position,
                object_to_world=np.eye(4), rgba=rgba, labels=labels))
            traces.append((cam, t))
    return rows, traces


def _write(rows, root):
    """Rows with every channel stored, as `orgdata predict` stores a network's labels (a perturbed
    set's fields and pixel heights are not derivable from its camera and depths)."""
    (root / "shards").mkdir(parents=True)
    table = pa.Table.from_pylist([row_to_record(r, labels_exr=encode_labels(r.labels, full=True)) for r in rows],
                                 schema=SCHEMA)
    pq.write_table(table, root / "shards" / "x.parquet", row_group_size=4)
    return root


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds")
    rows, traces = _rows()
    gt = _write(rows, root / "gt")
    same = _write(rows, root / "same")
    pert = []
    for r in rows:
        lab = dict(r.labels)
        lab["ph_front"] = lab["ph_front"] * 1.1
        lab["ph_back"] = lab["ph_back"] * 1.1
        pert.append(ViewRow(**{**r.__dict__, "labels": lab}))
    stored = {k: Dataset(gt).get(*k) for k in Dataset(gt).keys()}  # the labels as stored (float16/24)
    return {"gt": gt, "same": same, "pert": _write(pert, root / "pert"), "rows": rows,
            "traces": traces, "stored": stored, "root": root}


def test_point_cloud_ply_reads_back_in_trimesh_and_matches_its_writer():
    """orgdata's PLY writer against trimesh's reader and writer: the same points and colours
    read back, and the same bytes as trimesh's binary export except the comment line."""
    rng = np.random.default_rng(4)
    pts = rng.normal(size=(257, 3)) * [1, 10, 0.01]
    cols = rng.integers(0, 256, size=(257, 4), dtype=np.uint8)
    data = point_cloud_ply(pts, cols)
    back = trimesh.load(trimesh.util.wrap_as_stream(data), file_type="ply")
    assert np.array_equal(np.asarray(back.vertices), pts.astype(np.float32).astype(np.float64))
    assert np.array_equal(np.asarray(back.colors), cols)
    theirs = trimesh.PointCloud(pts, colors=cols).export(file_type="ply", encoding="binary")
    strip = lambda b: b"\n".join(line for line in b.split(b"\n", 12) if not line.startswith(b"comment"))  # noqa: E731
    assert strip(data) == strip(theirs)
    assert point_cloud_ply(np.zeros((0, 3)), np.zeros((0, 4))).endswith(b"element vertex 0\n" + b"".join(
        b"property %s %s\n" % (t, k) for t, k in [(b"float", b"x"), (b"float", b"y"), (b"float", b"z"),
                                                  (b"uchar", b"red"), (b"uchar", b"green"), (b"uchar", b"blue"),
                                                  (b"uchar", b"alpha")]) + b"end_header\n")
    with pytest.raises(ValueError, match="3 points but 2 colours"):
        point_cloud_ply(np.zeros((3, 3)), np.zeros((2, 4)))


def test_reconstruct_gt_and_predictions(data, tmp_path):
    runner = CliRunner()
    out = tmp_path / "gt"
    res = runner.invoke(main, ["reconstruct", str(data["gt"]), "--row", "cyl:1", "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert {"camera.json", "depth.exr", "depth.png", "cloud.ply", "view.png"} <= {p.name for p in out.iterdir()}
    cam = json.loads((out / "camera.json").read_text())
    assert cam["frame"] == "world"
    cloud = trimesh.load(out / "cloud.ply")
    v = np.asarray(cloud.vertices)
    assert len(v) > 1000 and np.isfinite(v).all()
    # the cylinder (radius 0.4, height 1.2 on z = 0) is reconstructed where it is
    obj = v[np.asarray(cloud.colors)[:, 1] == 120]
    assert obj[:, 2].min() > -1e-3 and obj[:, 2].max() < 1.2 + 1e-3
    assert np.hypot(obj[:, 0], obj[:, 1]).max() < 0.4 + 1e-3
    assert obj[:, 2].max() > 1.1
    import OpenEXR
    with OpenEXR.File(str(out / "depth.exr"), separate_channels=True) as f:
        ch = f.channels()
        d = ch["depth_front"].pixels
        assert np.isfinite(d).all() and (ch["valid_front"].pixels > 0).sum() > 200
    # from "predictions" (here: the same labels): recovered camera, scale-free cloud
    out2 = tmp_path / "pred"
    res = runner.invoke(main, ["reconstruct", str(data["gt"]), "--row", "cyl:1", "--out", str(out2),
                               "--source", str(data["same"])])
    assert res.exit_code == 0, res.output
    cam2 = json.loads((out2 / "camera.json").read_text())
    assert cam2["frame"] == "scale-free" and cam2["position"] == [0.0, 0.0, 1.0] and cam2["yaw_deg"] == 0.0
    assert abs(cam2["vfov_deg"] - cam["vfov_deg"]) < 0.05
    assert abs(cam2["pitch_deg"] - cam["pitch_deg"]) < 0.05
    assert abs(cam2["fit"]["roll_deg"] - cam["roll_deg"]) < 0.05
    assert cam2["residual_deg"] == cam2["fit"]["residual_deg"] < 0.05
    v2 = np.asarray(trimesh.load(out2 / "cloud.ply").vertices)
    h = cam["position"][2]
    obj2 = v2[np.asarray(trimesh.load(out2 / "cloud.ply").colors)[:, 1] == 120]
    assert obj2[:, 2].max() * h == pytest.approx(obj[:, 2].max(), rel=2e-3)
    bad = runner.invoke(main, ["reconstruct", str(data["gt"]), "--row", "nope:3", "--out", str(out2)])
    assert bad.exit_code != 0 and "nope:3" in bad.output


def _latitude(cam: Camera) -> np.ndarray:
    """Latitude of every pixel ray, straight from geometry.md §3 (independent of orgdata.geometry.fields)."""
    v, u = np.mgrid[0:cam.height, 0:cam.width].astype(float)
    f, (cx, cy) = cam.K[0, 0], cam.K[:2, 2]
    r = np.stack([(u - cx) / f, (v - cy) / f, np.ones_like(u)], -1)
    return np.arcsin(r @ cam.R[:, 2] / np.linalg.norm(r, axis=-1))


def test_eval_identical_and_perturbed(data):
    same = evaluate_datasets(data["same"], data["gt"], split="all")
    f = same["methods"][ORG]["all"]
    assert same["views"] == 9 and f["n"] == 9
    assert f["abs_rel_pct"]["mean"] < 0.1 and f["delta1_pct"]["mean"] == 100.0
    assert f["ph_l1_px"]["mean"] == 0.0 and f["ph_mse_px2"]["mean"] == 0.0
    assert f["latitude_l1_deg"]["mean"] < 1e-4 and f["up_l1_deg"]["mean"] < 0.05
    assert f["chamfer"]["mean"] < 1e-4 and f["chamfer_leres"]["mean"] < 1e-4 and f["lsiv"]["dataset"] < 1e-4
    org_views = same["per_view"][ORG]
    assert max(r["vfov_abs_err_deg"] for r in org_views) < 0.05
    assert all(abs(r["leres_scale"] - 1) < 1e-3 for r in org_views)  # exact labels: nothing to calibrate
    # the constant camera is the fixed eyeballed one (vfov 50°, pitch -20°, roll 0), whatever the data
    assert same["constant_camera"] == {"vfov_deg": 50.0, "pitch_deg": -20.0, "roll_deg": 0.0}
    const = {(r["object_id"], r["view"]): r for r in same["per_view"][CONST]}
    eyeball = Camera.from_angles(SIZE, SIZE, 50.0, -20.0, 0.0, 0.0)
    for row in data["rows"]:
        r = const[(row.object_id, row.view)]
        assert r["vfov_abs_err_deg"] == pytest.approx(abs(row.vfov_deg - 50.0), abs=1e-9)
        assert r["pitch_abs_err_deg"] == pytest.approx(abs(row.pitch_deg + 20.0), abs=1e-9)
        assert r["roll_abs_err_deg"] == pytest.approx(abs(row.roll_deg), abs=1e-9)
        st = data["stored"][(row.object_id, row.view)]
        d = np.degrees(_latitude(eyeball) - st.labels["latitude"].astype(float))[st.mask]
        assert r["latitude_l1_deg"] == pytest.approx(np.abs(d).mean(), rel=1e-6)
        assert r["latitude_mse_deg2"] == pytest.approx((d ** 2).mean(), rel=1e-6)
    c = same["methods"][CONST]["all"]
    assert c["chamfer"]["mean"] > f["chamfer"]["mean"]
    # pitch split: every view lands in one bucket
    assert sum(b["n"] for k, b in same["methods"][ORG].items() if k != "all") == 9

    pert = evaluate_datasets(data["pert"], data["gt"], split="all")
    p = pert["methods"][ORG]["all"]
    # ph × 1.1: L1 = 0.1 · mean ph and MSE = 0.01 · mean ph² over the mask (front and back), per view
    l1, mse = [], []
    for r in data["rows"]:
        m = r.labels["mask"] > 0.5
        both = np.concatenate([r.labels["ph_front"][m], r.labels["ph_back"][m]]).astype(np.float32)
        l1.append(0.1 * np.abs(both.astype(np.float64)).mean())
        mse.append(0.01 * (both.astype(np.float64) ** 2).mean())
    assert p["ph_l1_px"]["mean"] == pytest.approx(np.mean(l1), rel=1e-4)
    assert p["ph_mse_px2"]["mean"] == pytest.approx(np.mean(mse), rel=2e-4)
    assert p["latitude_l1_deg"]["mean"] < 1e-4       # fields untouched
    assert p["abs_rel_pct"]["mean"] > 0.1 and p["chamfer"]["mean"] > f["chamfer"]["mean"]
    # LeReS calibration removes part of the error of too-tall pixel heights
    assert p["chamfer_leres"]["mean"] < p["chamfer"]["mean"]


def test_eval_cli_table_and_json(data):
    runner = CliRunner()
    res = runner.invoke(main, ["eval", str(data["pert"]), str(data["gt"]), "--split", "all", "--quiet"])
    assert res.exit_code == 0, res.output
    for col in ("AbsRel %", "δ1 %", "LSIV", "CD raw", "CD LeReS", "CD s+t", "depth nRMSE", "ph L1 px", "ph MSE px²", "lat L1°",
                "lat MSE °²", "up L1°", "up MSE °²", "|Δvfov|°", CONST, ORG,
                "vfov 50°, pitch -20°, roll 0°"):
        assert col in res.output, col
    res = runner.invoke(main, ["eval", str(data["pert"]), str(data["gt"]), "--split", "all", "--json", "--quiet"])
    assert res.exit_code == 0
    js = json.loads(res.stdout)
    assert js["views"] == 9 and len(js["per_view"][ORG]) == 9
    # --limit must be ≥ 1
    res = runner.invoke(main, ["eval", str(data["pert"]), str(data["gt"]), "--limit", "0"])
    assert res.exit_code == 2 and "--limit" in res.output
    res = runner.invoke(main, ["eval", str(data["pert"]), str(data["gt"]), "--split", "all", "--limit", "2",
                               "--json", "--quiet"])
    assert res.exit_code == 0 and json.loads(res.stdout)["methods"][ORG]["all"]["n"] == 2
    res = runner.invoke(main, ["eval", str(data["gt"])])
    assert res.exit_code == 2 and "--depth" in res.output


def test_eval_split_and_index(data, tmp_path):
    from orgdata.dataset.splits import object_splits

    by_split = {}
    for o, sp in object_splits(MESHES).items():  # the split training uses (tiny-dataset rule included)
        by_split.setdefault(sp, []).append(o)
    for split in ("train", "val", "test"):
        objs = by_split.get(split, [])
        if objs:
            r = evaluate_datasets(data["same"], data["gt"], split=split)
            assert sorted({v["object_id"] for v in r["per_view"][ORG]}) == sorted(objs)
        else:
            with pytest.raises(ValueError, match="no view of split"):
                evaluate_datasets(data["same"], data["gt"], split=split)
    idx = tmp_path / "index.parquet"
    pq.write_table(pa.table({"object_id": ["box", "box", "cyl", "ball"], "view": [0, 1, 2, 0],
                             "keep": [True, True, False, True], "failed_rules": [[], [], ["x"], []],
                             "split": ["test", "train", "test", "test"]}), idx)
    res = CliRunner().invoke(main, ["eval", str(data["same"]), str(data["gt"]), "--index", str(idx),
                                    "--split", "test", "--json", "--quiet"])
    assert res.exit_code == 0, res.output
    js = json.loads(res.stdout)
    assert js["views"] == 2
    assert sorted((v["object_id"], v["view"]) for v in js["per_view"][ORG]) == [("ball", 0), ("box", 0)]


# external estimators ------------------------------------------------------------------------

def _front_vs_full_cd(cam, t):
    """CD between the true front cloud and the true front + back cloud, both camera-centred and
    divided by the camera height, straight from the traced points."""
    h = cam.position[2]
    fr = (t.point_front[t.mask] - cam.position) / h
    full = np.concatenate([fr, (t.point_back[t.mask] - cam.position) / h])
    d1 = cKDTree(full).query(fr)[0]
    d2 = cKDTree(fr).query(full)[0]
    return float(np.mean(d1 ** 2) + np.mean(d2 ** 2))


def test_eval_depth_baselines_with_known_answers(data, tmp_path):
    from PIL import Image

    rng = np.random.default_rng(0)
    dep, disp, png, cams, exact = (tmp_path / n for n in ("depth", "disp", "png16", "cams", "exact"))
    expect = {}
    for st in data["stored"].values():
        key = (st.object_id, st.view)
        d_true = st.labels["depth_front"].astype(np.float64)
        m = st.mask & np.isfinite(d_true) & (d_true > 0)
        est = np.full(d_true.shape, 7.0)           # background: anything, it is not scored
        noise = rng.normal(0, 0.12, m.sum()) * d_true[m]
        est[m] = 2.5 * (d_true[m] + noise) + 0.7   # known scale, shift and noise
        est = est.astype(np.float32)               # as the file holds it
        write_map(dep, *key, est)
        s, t = np.polyfit(est[m].astype(float), d_true[m], 1)   # the expected alignment, by numpy
        aligned = s * est[m] + t
        ratio = np.maximum(aligned / d_true[m], d_true[m] / aligned)
        expect[key] = (100 * np.mean(np.abs(aligned - d_true[m]) / d_true[m]), 100 * np.mean(ratio < 1.25))
        write_map(exact, *key, 2.5 * np.nan_to_num(d_true) + 0.7)  # no noise: AbsRel 0, δ1 100 %
        q = np.zeros_like(d_true)
        q[m] = 3.0 / d_true[m] + 0.2                # exact inverse depth, other scale and shift
        write_map(disp, *key, q, suffix=".exr")
        png.mkdir(exist_ok=True)
        Image.fromarray(np.round(np.nan_to_num(d_true) * 1000).astype(np.uint16)).save(
            png / f"{view_stem(*key)}.png")
        cams.mkdir(exist_ok=True)
        (cams / f"{view_stem(*key)}.json").write_text(json.dumps({"K": st.K.tolist(), "R": st.R.tolist()}))
    assert 0 < min(e[1] for e in expect.values()) < 100   # the noise does push some pixels past 1.25
    res = evaluate(data["gt"], depth=[dep, disp, png, exact], depth_kinds=["depth", "disparity", "depth", "depth"],
                   cameras=["constant", str(cams)], split="all")
    per = {n: {(r["object_id"], r["view"]): r for r in rows} for n, rows in res["per_view"].items()}
    for key, (absrel, d1) in expect.items():
        for cam_name in ("constant camera", "cameras cams"):
            r = per[f"depth (depth) + {cam_name}"][key]
            assert r["abs_rel_pct"] == pytest.approx(absrel, rel=1e-6)
            assert r["delta1_pct"] == pytest.approx(d1, abs=1e-9)
            assert per[f"exact (depth) + {cam_name}"][key]["abs_rel_pct"] < 1e-4
            assert per[f"exact (depth) + {cam_name}"][key]["delta1_pct"] == 100.0
            assert per[f"disp (disparity) + {cam_name}"][key]["abs_rel_pct"] < 1e-3
            assert per[f"disp (disparity) + {cam_name}"][key]["delta1_pct"] == 100.0
            assert per[f"png16 (depth) + {cam_name}"][key]["abs_rel_pct"] < 0.1  # mm quantisation
            assert np.isnan(r["ph_l1_px"])
    # with the true camera (per-view JSON) and an exact disparity, the aligned cloud is the true
    # front: CD s+t = front vs front + back, computed from the traced points; a depth map has no
    # scale of its own, so no raw CD
    for row, (cam, t) in zip(data["rows"], data["traces"]):
        key = (row.object_id, row.view)
        r = per["disp (disparity) + cameras cams"][key]
        assert r["chamfer_st"] == pytest.approx(_front_vs_full_cd(cam, t), rel=2e-3)
        assert np.isnan(r["chamfer"]) and r["depth_nrmse"] < 1e-3
        assert r["latitude_l1_deg"] < 0.03 and r["vfov_abs_err_deg"] < 1e-9
        assert r["roll_abs_err_deg"] < 1e-9 and r["pitch_abs_err_deg"] < 1e-9
        rc = per["disp (disparity) + constant camera"][key]
        assert rc["vfov_abs_err_deg"] == pytest.approx(abs(row.vfov_deg - 50.0), abs=1e-9)
        if abs(row.vfov_deg - 50.0) > 5:  # (view 0's camera is close to the eyeballed one)
            assert rc["chamfer_st"] > 1.2 * r["chamfer_st"]
    assert res["methods"]["depth (depth) + constant camera"]["all"]["n"] == 9
    assert all(not v for v in res["missing"].values()) and all(not v for v in res["failed"].values())


def test_eval_depth_missing_bad_files_and_cameras(data, tmp_path):
    keys = sorted(data["stored"])
    dep = tmp_path / "est"
    for key in keys:
        write_map(dep, *key, np.nan_to_num(data["stored"][key].labels["depth_front"].astype(float)))
    (dep / f"{view_stem(*keys[0])}.npy").unlink()                      # missing
    (dep / f"{view_stem(*keys[1])}.npy").write_bytes(b"not numpy")      # corrupt
    write_map(dep, *keys[2], np.ones((8, 8)))                           # wrong size
    cams = tmp_path / "cams"
    cams.mkdir()
    (cams / f"{view_stem(*keys[3])}.json").write_text(json.dumps({"vfov_deg": 50, "pitch_deg": -10}))
    for key in keys[4:]:
        (cams / f"{view_stem(*key)}.json").write_text(json.dumps({"vfov_deg": 50, "pitch_deg": -10,
                                                                   "roll_deg": 0}))
    runner = CliRunner()
    res = runner.invoke(main, ["eval", str(data["gt"]), "--depth", str(dep), "--camera", "constant",
                               "--camera", str(cams), "--split", "all", "--json", "--quiet"])
    assert res.exit_code == 1, res.output             # ran, and some views could not be scored
    js = json.loads(res.stdout)
    const, files = "est (depth) + constant camera", "est (depth) + cameras cams"
    # every row on the views every method was scored on; each method's own coverage beside
    assert js["methods"][const]["all"]["n"] == 5 and js["coverage"][const]["scored"] == 6
    assert js["coverage"][files]["scored"] == 5 and js["views_scored"] == 5
    miss = {(m["object_id"], m["view"]): m["reason"] for m in js["missing"][const]}
    assert list(miss) == [keys[0]] and f"{view_stem(*keys[0])}" in miss[keys[0]]
    fail = {(m["object_id"], m["view"]): m["reason"] for m in js["failed"][const]}
    assert set(fail) == {keys[1], keys[2]}
    assert f"{view_stem(*keys[1])}.npy" in fail[keys[1]] and "8x8" in fail[keys[2]]
    fail = {(m["object_id"], m["view"]): m["reason"] for m in js["failed"][files]}
    assert "missing keys" in fail[keys[3]] and f"{view_stem(*keys[3])}.json" in fail[keys[3]]
    assert js["methods"][files]["all"]["n"] == 5
    # the printed table says what was missing and what failed
    res = runner.invoke(main, ["eval", str(data["gt"]), "--depth", str(dep), "--split", "all", "--quiet"])
    assert res.exit_code == 1 and "1 view(s) missing" in res.output and "2 view(s) failed" in res.output
    # a folder whose names match no view is a setup error, said once
    other = tmp_path / "other"
    write_map(other, "nothing", 0, np.ones((SIZE, SIZE)))
    res = runner.invoke(main, ["eval", str(data["gt"]), "--depth", str(other), "--split", "all"])
    assert res.exit_code == 2 and "no file is named after a view" in res.output and "box@0.npy" in res.output
    # ORG's recovered camera needs ORG predictions
    res = runner.invoke(main, ["eval", str(data["gt"]), "--depth", str(dep), "--camera", "recovered", "--split", "all"])
    assert res.exit_code == 2 and "PREDICTIONS" in res.output
    res = runner.invoke(main, ["eval", str(data["same"]), str(data["gt"]), "--depth", str(dep), "--camera",
                               "recovered", "--split", "all", "--json", "--quiet"])
    assert res.exit_code == 1, res.output
    js = json.loads(res.stdout)
    rec = js["methods"]["est (depth) + ORG camera"]["all"]
    assert rec["n"] == 6 and js["methods"][ORG]["all"]["n"] == 6 and rec["vfov_abs_err_deg"]["mean"] < 0.05 and {ORG, CONST} <= set(js["methods"])


def test_export_images_for_estimators(data, tmp_path):
    from PIL import Image

    from orgdata.dataset.splits import object_splits

    out = tmp_path / "imgs"
    res = CliRunner().invoke(main, ["export", str(data["gt"]), "--images", str(out), "--split", "all"])
    assert res.exit_code == 0, res.output
    ds = Dataset(data["gt"])
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted(f"{view_stem(*k)}.png" for k in ds.keys())
    rec = ds.get_record("cyl", 1)
    assert (out / "cyl@1.png").read_bytes() == rgb_png_of(rec)       # the stored RGBA as it is
    rgb_out = tmp_path / "rgb"
    res = CliRunner().invoke(main, ["export", str(data["gt"]), "--images", str(rgb_out), "--rgb", "--split", "all"])
    assert res.exit_code == 0
    with Image.open(rgb_out / "cyl@1.png") as im:
        assert im.mode == "RGB"
        a = np.asarray(im)
    rgba = data["stored"][("cyl", 1)].rgba
    assert (a[rgba[..., 3] == 0] == 0).all() and (a[rgba[..., 3] == 255] == rgba[rgba[..., 3] == 255][:, :3]).all()
    of = object_splits({o for o, _ in ds.keys()})
    split = of["box"]
    res = CliRunner().invoke(main, ["export", str(data["gt"]), "--images", str(tmp_path / "s"), "--split", split])
    assert res.exit_code == 0
    want = sorted(f"{view_stem(o, v)}.png" for o, v in ds.keys() if of[o] == split)
    assert sorted(p.name for p in (tmp_path / "s").iterdir()) == want
    res = CliRunner().invoke(main, ["export", str(data["gt"]), "--images", str(out), "--row", "cyl:1"])
    assert res.exit_code == 2
    # the single-view export keeps working
    res = CliRunner().invoke(main, ["export", str(data["gt"]), "--row", "cyl:1", "--out", str(tmp_path / "v")])
    assert res.exit_code == 0 and (tmp_path / "v" / "labels.exr").exists()
