"""`orgdata predict`: the prediction folder (files a person opens, the index `eval` reads), refusal
of folders it must not write into, failures recorded while the run goes on."""
import hashlib
import json

import numpy as np
import pytest
import trimesh
from click.testing import CliRunner
from PIL import Image

from orgdata.cli import main
from orgdata.dataset.reader import Dataset
from orgdata.geometry.camera import Camera
from orgdata.geometry.labels import view_labels
from orgdata.geometry.tracer import Tracer

torch = pytest.importorskip("torch")
pytestmark = pytest.mark.torch


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A tiny trained run (2 steps, 32²) with a checkpoint at each step, and its shards."""
    from orgdata.model._testdata import write_shards
    from orgdata.model.train import TrainConfig, train

    root = tmp_path_factory.mktemp("predict")
    write_shards(root / "ds", [f"t-{i}" for i in range(6)], views=2, size=32, row_group_size=4)
    cfg = TrainConfig(model="tiny", steps=2, batch_size=2, size=32, workers=0,
                      val_every=1000, val_batches=1, ckpt_every=1, log_every=1, seed=11, device="cpu")
    train(root / "ds", cfg, root / "run", progress=False)
    return root


@pytest.fixture(scope="module")
def traced():
    """A traced box view (true labels) and its RGBA picture."""
    mesh = trimesh.creation.box(extents=(0.8, 0.5, 0.9))
    tris = np.array(mesh.triangles, dtype=np.float64)
    tris[..., 2] -= tris[..., 2].min()
    cam = Camera.look_at(48, 40, 50.0, (1.6, -2.4, 1.4), (0, 0, 0.45), roll_deg=-5.0)
    t = Tracer(tris).trace(cam)
    rgba = np.zeros((40, 48, 4), np.uint8)
    rgba[t.mask] = (210, 90, 40, 255)
    return cam, t, view_labels(t, cam), rgba


def _sha(p):
    return hashlib.sha256(p.read_bytes()).hexdigest()


def _oracle(monkeypatch, labels):
    """Replace the network by an oracle returning the true labels (on the image's mask), so that
    the camera recovers; everything after the network is the real code."""
    import orgdata.model.predict as P

    def fake(net, rgba, size, device="cpu"):
        m = rgba[..., 3] > 127
        lab = {k: np.asarray(labels[k], np.float64) for k in ("ph_front", "ph_back", "latitude", "up_x", "up_y")}
        for k in ("ph_front", "ph_back"):
            lab[k] = np.where(m, lab[k], np.nan)
        lab["mask"] = m.astype(np.float32)
        return lab

    monkeypatch.setattr(P, "predict_image", fake)


def test_prediction_files_are_readable(run, traced, tmp_path, monkeypatch):
    import OpenEXR

    from orgdata.shadow import read_fields

    cam, t, lab, rgba = traced
    Image.fromarray(rgba).save(tmp_path / "box.png")
    _oracle(monkeypatch, lab)
    out = tmp_path / "out"
    r = CliRunner().invoke(main, ["predict", "--checkpoint", str(run / "run"), "--images",
                                  str(tmp_path / "box.png"), "--out", str(out), "--quiet"])
    assert r.exit_code == 0, r.output
    d = out / "box@0"
    assert {p.name for p in d.iterdir()} == {"fields.png", "ph_front.png", "ph_back.png", "labels.exr",
                                            "camera.json", "depth.exr", "cloud.ply"}
    for name in ("fields.png", "ph_front.png", "ph_back.png"):
        with Image.open(d / name) as im:
            assert im.format == "PNG" and min(im.size) > 100
    camj = json.loads((d / "camera.json").read_text())
    for k in ("vfov_deg", "pitch_deg", "roll_deg", "K", "R", "residual_deg", "position", "width", "height"):
        assert k in camj, k
    assert abs(camj["vfov_deg"] - cam.vfov_deg) < 0.05 and abs(camj["pitch_deg"] - cam.pitch_deg) < 0.05
    assert abs(camj["roll_deg"] - cam.roll_deg) < 0.05 and camj["residual_deg"] < 0.1
    assert np.asarray(camj["K"]).shape == (3, 3) and np.asarray(camj["R"]).shape == (3, 3)
    with OpenEXR.File(str(d / "labels.exr"), separate_channels=True) as f:
        ch = f.channels()
        assert set(ch) == {"ph_front", "ph_back", "latitude", "up_x", "up_y", "mask"}
        assert all(c.pixels.dtype == np.float32 and c.pixels.shape == (40, 48) for c in ch.values())
        np.testing.assert_allclose(ch["ph_front"].pixels[t.mask], lab["ph_front"][t.mask], rtol=2e-5)
    assert set(read_fields(d / "labels.exr")) >= {"ph_front", "ph_back", "latitude", "up_x", "up_y"}
    with OpenEXR.File(str(d / "depth.exr"), separate_channels=True) as f:
        ch = f.channels()
        assert set(ch) == {"depth_front", "depth_back", "valid_front", "valid_back"}
        v = ch["valid_front"].pixels > 0
        assert v.sum() > 0.95 * t.mask.sum()
        # depth in camera heights
        np.testing.assert_allclose(ch["depth_front"].pixels[v], t.depth_front[v] / cam.position[2], rtol=3e-3)
    cloud = trimesh.load(d / "cloud.ply")
    pts, col = np.asarray(cloud.vertices), np.asarray(cloud.colors)[:, :3]
    ground = (col == 150).all(axis=1)
    assert ground.sum() == 3600 and np.abs(pts[ground, 2]).max() < 1e-12   # stands on z = 0
    obj = pts[~ground]
    assert len(obj) > 1.9 * t.mask.sum()                                     # front + back
    assert obj[:, 2].min() > -0.01 and obj[:, 2].max() == pytest.approx(0.9 / cam.position[2], rel=0.02)
    # the index: a readable row per view, with status, and the manifest naming the checkpoint
    rows = list(Dataset(out).rows())
    assert [(r.object_id, r.view) for r in rows] == [("box", 0)]
    assert rows[0].rgba.shape == (40, 48, 4) and np.isfinite(rows[0].K).all()
    import pyarrow.parquet as pq
    idx = pq.read_table(out / "predictions.parquet", columns=["status", "reason", "dir"]).to_pylist()
    assert idx == [{"status": "ok", "reason": "", "dir": "box@0"}]
    man = json.loads((out / "predictions.json").read_text())
    assert man["complete"] and man["network_size"] == 32 and man["views"] == 1 and man["failures"] == []
    assert man["checkpoint"]["sha256"] == _sha(run / "run" / "checkpoints" / "step_0000002.safetensors")
    # eval reads the folder
    r = CliRunner().invoke(main, ["eval", str(out), str(out), "--split", "all", "--quiet"])
    assert r.exit_code == 0 and "ORG" in r.output


def test_failures_are_recorded_and_the_run_goes_on(run, tmp_path):
    rgba = np.zeros((40, 48, 4), np.uint8)
    rgba[10:30, 12:36] = (200, 100, 50, 255)
    Image.fromarray(rgba).save(tmp_path / "a.png")
    Image.fromarray(rgba[10:13, 12:16]).save(tmp_path / "tiny.png")   # 12 pixels: no camera
    (tmp_path / "broken.png").write_bytes(b"\x89PNG not really")
    out = tmp_path / "out"
    r = CliRunner().invoke(main, ["predict", "--checkpoint", str(run / "run"), "--images",
                                  str(tmp_path / "tiny.png"), str(tmp_path / "broken.png"),
                                  str(tmp_path / "a.png"), "--out", str(out), "--quiet"])
    assert r.exit_code == 1, r.output   # the run completed; the failures are listed (exit 1)
    man = json.loads((out / "predictions.json").read_text())
    fails = {f["object_id"]: f["reason"] for f in man["failures"]}
    assert "valid pixels" in fails["tiny"] and "broken.png" in fails["broken"]
    assert "failed tiny:0" in r.output and "failed broken:0" in r.output
    # the views after the failures were predicted: fields, pictures and labels written, indexed
    for stem in ("tiny@0", "a@0"):
        assert {"labels.exr", "fields.png", "ph_front.png", "ph_back.png"} <= {p.name for p in (out / stem).iterdir()}
    import pyarrow.parquet as pq
    idx = {r["dir"]: r for r in pq.read_table(out / "predictions.parquet",
                                              columns=["dir", "status", "reason"]).to_pylist()}
    assert set(idx) == {"tiny@0", "a@0"} and idx["tiny@0"]["status"] == "failed"
    # a view without a camera has no camera.json / depth.exr / cloud.ply, and the row says why
    for stem, row in idx.items():
        has = (out / stem / "camera.json").exists()
        assert has == (row["status"] == "ok") and (row["reason"] == "") == has
    assert not (out / "broken@0").exists()


def test_a_picture_too_small_is_its_own_failure_with_a_reason(run, tmp_path):
    """A 1×1 (or 1-pixel-wide) picture: the view fails saying why, not with a library's error."""
    for name, (w, h) in {"dot": (1, 1), "line": (5, 1)}.items():
        Image.new("RGBA", (w, h), (200, 100, 50, 255)).save(tmp_path / f"{name}.png")
    out = tmp_path / "out"
    r = CliRunner().invoke(main, ["predict", "--checkpoint", str(run / "run"), "--images",
                                  str(tmp_path / "dot.png"), str(tmp_path / "line.png"), "--out", str(out),
                                  "--quiet"])
    assert r.exit_code == 1, r.output
    fails = {f["object_id"]: f["reason"] for f in json.loads((out / "predictions.json").read_text())["failures"]}
    assert fails == {"dot": "the picture is 1×1 px; predict needs at least 2×2",
                     "line": "the picture is 5×1 px; predict needs at least 2×2"}


def test_refuses_folders_it_must_not_write_into(run, tmp_path):
    ds = run / "ds"
    before = {p: _sha(p) for p in ds.rglob("*") if p.is_file()}
    runner = CliRunner()
    # into a ground-truth dataset (issue 11: it used to overwrite shards/shard-00000.parquet)
    r = runner.invoke(main, ["predict", "--checkpoint", str(run / "run"), "--dataset", str(ds), "--out",
                             str(ds), "--split", "all", "--quiet"])
    assert r.exit_code == 2 and str(ds) in r.output and "not an orgdata prediction folder" in r.output
    assert {p: _sha(p) for p in ds.rglob("*") if p.is_file()} == before
    # a folder with other files
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    r = runner.invoke(main, ["predict", "--checkpoint", str(run / "run"), "--dataset", str(ds), "--out",
                             str(other), "--split", "all", "--limit", "1", "--quiet"])
    assert r.exit_code == 2 and "notes.txt" in r.output and sorted(p.name for p in other.iterdir()) == ["notes.txt"]
    # the same checkpoint may add to its own folder; another checkpoint may not
    out = tmp_path / "p"
    r = runner.invoke(main, ["predict", "--checkpoint", str(run / "run"), "--dataset", str(ds), "--out",
                             str(out), "--split", "val", "--no-pictures", "--quiet"])
    assert r.exit_code in (0, 1), r.output   # 1: the untrained net's cameras do not recover
    first = set(Dataset(out).keys())
    assert first and all(o == "t-2" for o, _ in first)        # split_of's val object of t-0 … t-5
    assert not list(out.glob("*/fields.png"))
    r = runner.invoke(main, ["predict", "--checkpoint", str(run / "run"), "--dataset", str(ds), "--out",
                             str(out), "--split", "all", "--limit", "1", "--no-pictures", "--quiet"])
    assert r.exit_code in (0, 1), r.output   # 1: the untrained net's cameras do not recover
    assert set(Dataset(out).keys()) == first | {("t-0", 0)}    # earlier views kept
    import pyarrow as pa
    import pyarrow.parquet as pq
    idx = tmp_path / "index.parquet"
    pq.write_table(pa.table({"object_id": ["t-4", "t-4", "t-5"], "view": [0, 1, 0], "keep": [True, False, True],
                             "failed_rules": [[], ["mask_small"], []], "split": ["test", "test", "train"]}), idx)
    r = runner.invoke(main, ["predict", "--checkpoint", str(run / "run"), "--dataset", str(ds), "--out",
                             str(out), "--index", str(idx), "--split", "test", "--no-pictures", "--quiet"])
    assert r.exit_code in (0, 1), r.output   # 1: the untrained net's cameras do not recover
    assert set(Dataset(out).keys()) == first | {("t-0", 0), ("t-4", 0)}   # only the index's kept test view
    index = _sha(out / "predictions.parquet")
    step1 = run / "run" / "checkpoints" / "step_0000001.safetensors"
    r = runner.invoke(main, ["predict", "--checkpoint", str(step1), "--dataset", str(ds), "--out", str(out),
                             "--split", "all", "--limit", "1", "--quiet"])
    assert r.exit_code == 2 and "another checkpoint" in r.output and "step_0000001" in r.output
    assert _sha(out / "predictions.parquet") == index


def test_bad_options_are_refused_before_anything_is_written(run, tmp_path):
    rgb = np.full((20, 24, 3), 128, np.uint8)
    Image.fromarray(rgb).save(tmp_path / "photo.jpg")
    runner = CliRunner()
    out = tmp_path / "out"
    r = runner.invoke(main, ["predict", "--checkpoint", str(run / "run"), "--images", str(tmp_path / "photo.jpg"),
                             "--out", str(out)])
    assert r.exit_code == 2 and "no alpha channel and no mask" in r.output and "--mask" in r.output
    assert not out.exists()
    model = tmp_path / "u2net.onnx"
    model.write_bytes(b"onnx")
    r = runner.invoke(main, ["predict", "--checkpoint", str(run / "run"), "--images", str(tmp_path / "photo.jpg"),
                             "--mask-model", str(model), "--out", str(out)])
    try:
        import rembg  # noqa: F401
    except ImportError:
        assert r.exit_code == 2 and "rembg" in r.output
    else:  # with rembg installed this file is no ONNX model
        assert r.exit_code == 2 and "u2net.onnx" in r.output
    assert not out.exists()
    r = runner.invoke(main, ["predict", "--checkpoint", str(run / "run"), "--dataset", str(run / "ds"),
                             "--out", str(out), "--limit", "0"])
    assert r.exit_code == 2 and "--limit" in r.output and not out.exists()
    Image.fromarray(np.zeros((20, 24), np.uint8)).save(tmp_path / "m.png")
    r = runner.invoke(main, ["predict", "--checkpoint", str(run / "run"), "--images", str(tmp_path / "photo.jpg"),
                             "--mask", str(tmp_path / "m.png"), "--mask", str(tmp_path / "m.png"), "--out", str(out)])
    assert r.exit_code == 2 and "2 --mask for 1 images" in r.output and not out.exists()
    # an empty mask is that image's failure; with nothing predicted at all the exit status is 1
    r = runner.invoke(main, ["predict", "--checkpoint", str(run / "run"), "--images", str(tmp_path / "photo.jpg"),
                             "--mask", str(tmp_path / "m.png"), "--out", str(out), "--quiet"])
    assert r.exit_code == 1 and "mask is empty" in r.output and "0 ok, 1 failed" in r.output


def test_image_keys_survive_reruns(run, traced, tmp_path, monkeypatch):
    cam, t, lab, rgba = traced
    _oracle(monkeypatch, lab)
    a, b = tmp_path / "x" / "box.png", tmp_path / "y" / "box.png"   # two files with one stem
    for p in (a, b):
        p.parent.mkdir()
        Image.fromarray(rgba).save(p)
    out = tmp_path / "out"
    args = ["predict", "--checkpoint", str(run / "run"), "--out", str(out), "--no-pictures", "--quiet"]
    assert CliRunner().invoke(main, args + ["--images", str(a)]).exit_code == 0
    assert CliRunner().invoke(main, args + ["--images", str(b), str(a)]).exit_code == 0
    rows = {(r.object_id, r.view): r.source for r in Dataset(out).rows()}
    assert rows == {("box", 0): str(a.resolve()), ("box", 1): str(b.resolve())}
