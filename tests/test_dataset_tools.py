"""orgdata preview / stats / export on a real (embree-rendered) dataset."""
from __future__ import annotations

import json

import numpy as np
import pytest
import pyarrow.parquet as pq
from click.testing import CliRunner
from PIL import Image

from orgdata.cli import main
from orgdata.dataset.format import LABEL_CHANNELS, decode_png, labels_of, rgb_png_of
from orgdata.dataset.reader import Dataset


def invoke(*args):
    res = CliRunner().invoke(main, [str(a) for a in args])
    return res.exit_code, res.output


def test_preview_sheet_and_single_row(embree_dataset, tmp_path):
    code, out = invoke("preview", embree_dataset, "--out", tmp_path / "sheet.png", "--rows", 3,
                       "--objects", "box.obj", "sphere.obj")
    assert code == 0, out
    # 4 views of those objects, 3 drawn: the note says how many were left out and how to see them
    assert "(3 of 4 views; 1 more view not drawn: --rows 0 draws all 4" in out
    im = np.asarray(Image.open(tmp_path / "sheet.png").convert("RGB"))
    assert im.shape[0] > 600 and im.shape[1] > 900  # 3 rows of 5 panels
    assert im.std() > 20  # not blank
    code, out = invoke("preview", embree_dataset, "--out", tmp_path / "all.png", "--rows", 0,
                       "--objects", "box.obj", "sphere.obj")
    assert code == 0 and out.rstrip().endswith("(4 of 4 views)"), out
    code, out = invoke("preview", embree_dataset, "--out", tmp_path / "one.png", "--row", "cylinder.obj:1")
    assert code == 0 and "(1 view)" in out
    assert Image.open(tmp_path / "one.png").size[0] > 1000
    code, out = invoke("preview", embree_dataset, "--out", tmp_path / "x.png", "--row", "nope.obj:0")
    assert code == 2 and "no row nope.obj:0: no object 'nope.obj'" in out
    code, out = invoke("preview", embree_dataset, "--out", tmp_path / "x.png", "--objects", "nope.obj")
    assert code == 2 and "no rows of object(s) nope.obj" in out


def test_stats_counts_and_distributions(embree_dataset, tmp_path):
    code, out = invoke("stats", embree_dataset, "--json", "--out-dir", tmp_path / "st")
    assert code == 0, out
    s = json.loads(out)
    t = pq.read_table(embree_dataset / "shards", columns=["vfov_deg", "pitch_deg", "mask_fraction"])
    assert s["views"] == 8 and s["objects_done"] == 4 and s["failures"] == 0
    assert s["image_sizes"] == {"64x64": 8}
    assert np.isclose(s["distributions"]["vfov_deg"]["mean"], np.mean(t["vfov_deg"].to_numpy()))
    assert np.isclose(s["distributions"]["pitch_deg"]["min"], np.min(t["pitch_deg"].to_numpy()))
    assert 0 < s["distributions"]["mask_fraction"]["median"] < 1
    size = (embree_dataset / "shards" / "shard-00000.parquet").stat().st_size
    assert np.isclose(s["bytes"]["per_view"], size / 8)
    assert s["bytes"]["per_view_by_column"]["labels_exr"] < s["bytes"]["per_view"]
    for c in ("vfov_deg", "pitch_deg", "roll_deg", "mask_fraction", "ph_max_px"):
        assert (tmp_path / "st" / f"hist_{c}.png").stat().st_size > 1000
    assert json.loads((tmp_path / "st" / "stats.json").read_text())["views"] == 8
    code, out = invoke("stats", embree_dataset, "--no-plots")
    assert code == 0 and "objects done         4" in out and "vertical field of view" in out


def test_stats_groups_failures(embree_dataset_copy):
    m = json.loads((embree_dataset_copy / "manifest.json").read_text())
    m["failures"] = [{"object_id": f"bad{i}.obj", "source": "x", "log": None,
                      "reason": r} for i, r in enumerate(["imports no mesh", "imports no mesh",
                                                          "failed to import: ValueError: bad header"])]
    (embree_dataset_copy / "manifest.json").write_text(json.dumps(m))
    code, out = invoke("stats", embree_dataset_copy, "--json", "--no-plots")
    assert json.loads(out)["failures_by_reason"] == {"imports no mesh": 2, "failed to import": 1}


def test_export_writes_plain_files(embree_dataset, tmp_path):
    import OpenEXR

    code, out = invoke("export", embree_dataset, "--row", "tower.obj:1", "--out", tmp_path / "v")
    assert code == 0, out
    rec = Dataset(embree_dataset).get_record("tower.obj", 1)
    d = tmp_path / "v"
    assert (d / "rgb.png").read_bytes() == rgb_png_of(rec)
    assert np.array_equal(np.asarray(Image.open(d / "rgb.png")), decode_png(rgb_png_of(rec)))
    # every channel, the derived ones of a format-5 row included, as the reader gives them
    L = labels_of(rec)
    assert set(L) == set(LABEL_CHANNELS)
    with OpenEXR.File(str(d / "labels.exr"), separate_channels=True) as f:
        assert f.header()["dataWindow"][1].tolist() == [63, 63]
        got = {k: c.pixels for k, c in f.channels().items()}
    assert set(got) == set(L)
    for name in L:
        assert np.allclose(got[name], L[name], rtol=1e-3, atol=5e-4, equal_nan=True), name
    for name in L:
        vis = np.asarray(Image.open(d / f"{name}.png"))
        assert vis.shape == (64, 64, 4)
        if name.startswith(("ph", "depth")):  # transparent exactly where there is no value
            assert np.array_equal(vis[..., 3] == 0, np.isnan(L[name]))
    cam = json.loads((d / "camera.json").read_text())
    assert cam["object_id"] == "tower.obj" and cam["view"] == 1
    assert np.allclose(np.asarray(cam["K"]).ravel(), rec["K"])
    assert np.allclose(np.asarray(cam["R"]).ravel(), rec["R"])
    code, out = invoke("export", embree_dataset, "--row", "tower.obj", "--out", tmp_path / "w")
    assert code == 2 and "must look like OBJECT_ID:VIEW" in out


def test_rows_by_unambiguous_short_id(embree_dataset):
    from orgdata.dataset.reader import Dataset

    ds = Dataset(embree_dataset)
    assert ds.resolve_object_id("box") == "box.obj" == ds.resolve_object_id("box.obj")
    assert ds.get("cylinder", 1).object_id == "cylinder.obj"
    with pytest.raises(KeyError, match="no row nothing:0: no object 'nothing'"):
        ds.get("nothing", 0)
