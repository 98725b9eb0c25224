"""`orgdata reconstruct` and `orgdata eval` on a tiny traced dataset written as real Parquet."""
import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import trimesh
from click.testing import CliRunner

from orgdata.cli import main
from orgdata.dataset.format import SCHEMA, ViewRow, row_to_record
from orgdata.geometry.camera import Camera
from orgdata.geometry.labels import view_labels
from orgdata.geometry.tracer import Tracer
from orgdata.tools.evaluate import evaluate_datasets

SIZE = 64
MESHES = {
    "box": lambda: trimesh.creation.box(extents=(1.0, 0.6, 0.8)),
    "cyl": lambda: trimesh.creation.cylinder(radius=0.4, height=1.2, sections=32),
    "ball": lambda: trimesh.creation.icosphere(subdivisions=2, radius=0.5),
}
VIEWS = [((2.2, -2.5, 1.6), 50.0, 0.0), ((-3.0, -1.0, 0.9), 40.0, 6.0), ((0.3, 2.0, 3.4), 60.0, -8.0)]


def _rows():
    rows = []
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
    return rows


def _write(rows, root):
    (root / "shards").mkdir(parents=True)
    table = pa.Table.from_pylist([row_to_record(r) for r in rows], schema=SCHEMA)
    pq.write_table(table, root / "shards" / "x.parquet", row_group_size=4)
    return root


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds")
    rows = _rows()
    gt = _write(rows, root / "gt")
    same = _write(rows, root / "same")
    pert = []
    for r in rows:
        lab = dict(r.labels)
        lab["ph_front"] = lab["ph_front"] * 1.1
        lab["ph_back"] = lab["ph_back"] * 1.1
        pert.append(ViewRow(**{**r.__dict__, "labels": lab}))
    return {"gt": gt, "same": same, "pert": _write(pert, root / "pert"), "rows": rows}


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
    assert cam2["frame"] == "scale-free"
    assert abs(cam2["vfov_deg"] - cam["vfov_deg"]) < 0.05
    assert abs(cam2["pitch_deg"] - cam["pitch_deg"]) < 0.05
    assert abs(cam2["fit"]["roll_deg"] - cam["roll_deg"]) < 0.05
    v2 = np.asarray(trimesh.load(out2 / "cloud.ply").vertices)
    h = cam["position"][2]
    obj2 = v2[np.asarray(trimesh.load(out2 / "cloud.ply").colors)[:, 1] == 120]
    assert obj2[:, 2].max() * h == pytest.approx(obj[:, 2].max(), rel=2e-3)
    bad = runner.invoke(main, ["reconstruct", str(data["gt"]), "--row", "nope:3", "--out", str(out2)])
    assert bad.exit_code != 0 and "nope:3" in bad.output


def test_eval_identical_and_perturbed(data):
    same = evaluate_datasets(data["same"], data["gt"])
    f = same["methods"]["fields"]["all"]
    assert same["views"] == 9 and f["n"] == 9
    assert f["abs_rel"]["mean"] < 1e-3 and f["delta1"]["mean"] == 1.0
    assert f["ph_l1_px"]["mean"] == 0.0
    assert f["latitude_l1_deg"]["mean"] < 1e-4 and f["up_l1_deg"]["mean"] < 0.05
    assert f["chamfer"]["mean"] < 1e-4 and f["lsiv"]["dataset"] < 1e-4
    assert f["vfov_abs_err_deg"]["max" if False else "mean"] < 0.05
    # the constant camera is worse on the fields and on depth
    c = same["methods"]["constant camera"]["all"]
    assert c["latitude_l1_deg"]["mean"] > 1.0 and c["up_l1_deg"]["mean"] > 1.0
    assert c["chamfer"]["mean"] > f["chamfer"]["mean"]
    # pitch split: every view lands in one bucket
    assert sum(b["n"] for k, b in same["methods"]["fields"].items() if k != "all") == 9

    pert = evaluate_datasets(data["pert"], data["gt"])
    p = pert["methods"]["fields"]["all"]
    # ph × 1.1: L1 = 0.1 · mean ph over the mask (front and back together), per view
    expect = []
    for r in data["rows"]:
        m = r.labels["mask"] > 0.5
        both = np.concatenate([r.labels["ph_front"][m], r.labels["ph_back"][m]]).astype(np.float32)
        expect.append(0.1 * np.abs(both.astype(np.float64)).mean())
    assert p["ph_l1_px"]["mean"] == pytest.approx(np.mean(expect), rel=1e-4)
    assert p["latitude_l1_deg"]["mean"] < 1e-4       # fields untouched
    assert p["abs_rel"]["mean"] > 1e-3 and p["chamfer"]["mean"] > f["chamfer"]["mean"]


def test_eval_cli_table_and_json(data):
    runner = CliRunner()
    res = runner.invoke(main, ["eval", str(data["pert"]), str(data["gt"])])
    assert res.exit_code == 0, res.output
    for col in ("AbsRel", "δ1", "LSIV", "CD", "ph L1", "lat L1", "up L1", "constant camera", "fields"):
        assert col in res.output
    res = runner.invoke(main, ["eval", str(data["pert"]), str(data["gt"]), "--json"])
    assert res.exit_code == 0
    js = json.loads(res.output)
    assert js["views"] == 9 and len(js["per_view"]) == 9
