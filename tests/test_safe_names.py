"""Per-view file names for object ids of any length or characters (export --images, predict's
view folders, eval's lookup), and predict going on past a picture it cannot predict or draw."""
import json

import numpy as np
import pytest
from click.testing import CliRunner
from PIL import Image

from orgdata.cli import main
from orgdata.dataset.format import rgb_png_of
from orgdata.dataset.reader import Dataset
from orgdata.dataset.viewfiles import MAX_STEM_BYTES, find_view_file, view_stem, write_map

LONG = "x" * 300
IDS = ["short", LONG, "sub/dir:a*b?c\"d<e>f|g\\h\x01i", "é" * 140]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    from orgdata.model._testdata import write_shards

    root = tmp_path_factory.mktemp("names")
    write_shards(root / "ds", IDS, views=2, size=24)
    return root


def test_view_stem_is_a_safe_unique_name():
    assert view_stem("spot/spot.obj", 0) == "spot__spot.obj@0"          # plain ids keep their names
    stems = {view_stem(i, v) for i in IDS + [LONG + "y", "x" * 299] for v in (0, 1)}
    assert len(stems) == 12                                              # one per (id, view)
    for s in stems:
        assert len(s.encode()) <= MAX_STEM_BYTES and "/" not in s and "\x00" not in s
        assert not set(s) & set('\\:*?"<>|\x01')
    assert view_stem(LONG, 3) == view_stem(LONG, 3) and view_stem(LONG, 3).endswith("@3")


def test_export_images_and_eval_lookup_with_long_ids(data, tmp_path):
    out = tmp_path / "imgs"
    r = CliRunner().invoke(main, ["export", str(data / "ds"), "--images", str(out), "--split", "all"])
    assert r.exit_code == 0, r.output
    ds = Dataset(data / "ds")
    assert len(list(out.iterdir())) == 8
    for o, v in ds.keys():
        p = find_view_file(out, o, v, (".png",))
        assert p is not None and p.read_bytes() == rgb_png_of(ds.get_record(o, v))
    # an estimator's maps under the same names are found and scored by eval
    maps = tmp_path / "maps"
    for o, v in ds.keys():
        write_map(maps, o, v, np.nan_to_num(ds.get(o, v).labels["depth_front"].astype(float)))
    r = CliRunner().invoke(main, ["eval", str(data / "ds"), "--depth", str(maps), "--split", "all",
                                  "--json", "--quiet"])
    assert r.exit_code == 0, r.output
    js = json.loads(r.stdout)
    assert js["methods"]["maps (depth) + constant camera"]["all"]["n"] == 8


@pytest.mark.torch
def test_predict_dataset_long_ids_and_a_picture_it_cannot_draw(data, tmp_path):
    pytest.importorskip("torch")
    from orgdata.model.train import TrainConfig, train

    run = tmp_path / "run"
    train(data / "ds", TrainConfig(model="tiny", steps=1, batch_size=2, size=32, workers=0, val_every=1000,
                                   val_batches=1, ckpt_every=1, log_every=1, device="cpu"), run, progress=False)
    out = tmp_path / "pred"
    r = CliRunner().invoke(main, ["predict", "--checkpoint", str(run), "--dataset", str(data / "ds"), "--split",
                                  "all", "--out", str(out), "--no-pictures", "--quiet"])
    assert r.exit_code in (0, 1), r.output          # 1: the 1-step net's cameras do not recover
    assert "Traceback" not in r.output and "File name too long" not in r.output
    assert sorted(Dataset(out).keys()) == sorted(Dataset(data / "ds").keys())
    for o, v in Dataset(out).keys():
        assert (out / view_stem(o, v) / "labels.exr").is_file()
    # a 1x1 picture (nothing to draw a figure of) between two good ones
    rgba = np.zeros((40, 48, 4), np.uint8)
    rgba[10:30, 12:36] = (200, 100, 50, 255)
    Image.fromarray(rgba).save(tmp_path / "a.png")
    Image.fromarray(np.full((1, 1, 4), 255, np.uint8)).save(tmp_path / "one.png")
    Image.fromarray(rgba).save(tmp_path / "b.png")
    out = tmp_path / "imgs"
    r = CliRunner().invoke(main, ["predict", "--checkpoint", str(run), "--images", str(tmp_path / "a.png"),
                                  str(tmp_path / "one.png"), str(tmp_path / "b.png"), "--out", str(out), "--quiet"])
    assert r.exit_code == 1, r.output                # some failed
    assert "Traceback" not in r.output and "failed one:0" in r.output
    man = json.loads((out / "predictions.json").read_text())
    assert man["complete"] is True
    assert [f["object_id"] for f in man["failures"] if f["object_id"] == "one"] == ["one"]
    assert {"a", "b"} <= {o for o, _ in Dataset(out).keys()}     # the image after it was predicted
    assert (out / "b@0" / "fields.png").is_file()
