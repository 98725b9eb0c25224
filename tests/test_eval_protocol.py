"""The eval protocol: held-out views of the checkpoint's run by default (training views refused),
the trivial references beside every method, metrics that tell a model from a flat plane, the
bootstrap intervals; and `predict` resuming into its own folder."""
import json

import numpy as np
import pytest
from click.testing import CliRunner

from orgdata.cli import main
from orgdata.dataset.format import ViewRow
from orgdata.dataset.reader import Dataset
from orgdata.dataset.splits import object_splits
from orgdata.dataset.viewfiles import write_map
from orgdata.tools.evaluate import REFERENCE_FLAT, REFERENCE_MEAN, evaluate

SIZE = 48
#: separating metrics: a model fitted to the labels must beat both references on each
SEPARATING = ("depth_nrmse", "lsiv", "chamfer_leres", "chamfer_st", "ph_l1_px", "latitude_l1_deg",
              "up_l1_deg", "vfov_abs_err_deg", "pitch_abs_err_deg")


def _ids():
    """Object ids whose seed-0 split has ≥ 3 train, ≥ 1 val and ≥ 2 test objects."""
    ids = []
    for i in range(200):
        ids.append(f"obj-{i}")
        sp = list(object_splits(ids).values())
        if len(ids) >= 6 and sp.count("test") >= 2 and sp.count("train") >= 3 and sp.count("val") >= 1:
            return ids
    raise AssertionError("no split found")


def _fitted(row: ViewRow, rng) -> ViewRow:
    """What a network that fits the labels predicts: pixel heights with a few % smooth error and
    per-pixel noise, fields with ~1° latitude and ~2° up-vector noise."""
    lab = {k: np.asarray(v, np.float64).copy() for k, v in row.labels.items()}
    H, W = lab["latitude"].shape
    v = np.linspace(-1, 1, H)[:, None]
    for k in ("ph_front", "ph_back"):
        lab[k] = lab[k] * (1 + 0.04 * v + rng.normal(0, 0.02, (H, W)))
    lab["latitude"] = lab["latitude"] + np.radians(rng.normal(0, 1.0, (H, W)))
    a = np.radians(rng.normal(0, 2.0, (H, W)))
    ux, uy = lab["up_x"], lab["up_y"]
    lab["up_x"], lab["up_y"] = ux * np.cos(a) - uy * np.sin(a), ux * np.sin(a) + uy * np.cos(a)
    return ViewRow(**{**row.__dict__, "labels": {k: v.astype(np.float32) for k, v in lab.items()}})


def _write(rows, root):
    import pyarrow as pa
    import pyarrow.parquet as pq

    from orgdata.dataset.format import SCHEMA, encode_labels, row_to_record

    (root / "shards").mkdir(parents=True)
    # every channel stored, as `orgdata predict` stores a network's labels (not derivable from a camera)
    recs = [row_to_record(r, labels_exr=encode_labels(r.labels, full=True)) for r in rows]
    pq.write_table(pa.Table.from_pylist(recs, schema=SCHEMA),
                   root / "shards" / "s.parquet", row_group_size=4)
    return root


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    from orgdata.model._testdata import write_shards

    root = tmp_path_factory.mktemp("protocol")
    ids = _ids()
    write_shards(root / "ds", ids, views=2, size=SIZE)
    rows = list(Dataset(root / "ds").rows())
    rng = np.random.default_rng(0)
    model = _write([_fitted(r, rng) for r in rows], root / "model")
    # a run that trained on this dataset with split seed 0 (what eval reads of it: config.json)
    run = root / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"train": {"split_seed": 0, "split_fractions": [0.8, 0.1, 0.1],
                                                           "index": None}, "network": {},
                                                 "data": str((root / "ds").resolve())}))
    # an external "estimator" that outputs a constant plane, with ±10 % noise
    flat = root / "flat"
    for r in rows:
        write_map(flat, r.object_id, r.view, 3.0 * (1 + rng.uniform(-0.1, 0.1, (SIZE, SIZE))))
    return {"root": root, "ds": root / "ds", "model": model, "run": run, "flat": flat, "ids": ids,
            "split": object_splits(ids), "rows": rows}



def strict_json(text: str):
    """``--json`` output parsed as RFC 8259 JSON: a bare NaN/Infinity fails the test."""
    def refuse(name):
        raise AssertionError(f"--json printed {name}, which strict JSON parsers refuse")
    return json.loads(text, parse_constant=refuse)


def test_default_is_the_runs_test_split_and_training_views_are_refused(data):
    runner = CliRunner()
    test_objs = sorted(o for o, s in data["split"].items() if s == "test")
    r = runner.invoke(main, ["eval", str(data["model"]), str(data["ds"]), "--checkpoint", str(data["run"]),
                             "--json", "--quiet"])
    assert r.exit_code == 0, r.output
    js = strict_json(r.stdout)
    assert sorted({v["object_id"] for v in js["per_view"]["ORG"]}) == test_objs
    assert js["split"]["name"] == "test" and js["split"]["run"] == str(data["run"].resolve())
    assert js["split"]["objects"] == len(test_objs) and js["split"]["views"] == 2 * len(test_objs)
    # the printed report says which split, how many objects and views, from which run
    r = runner.invoke(main, ["eval", str(data["model"]), str(data["ds"]), "--checkpoint", str(data["run"]),
                             "--quiet"])
    assert r.exit_code == 0, r.output
    first = r.output.splitlines()[0]
    assert (f"split test of run {data['run'].resolve()}" in first and f"{len(test_objs)} objects" in first
            and f"{2 * len(test_objs)} views" in first)
    # training views: refused (exit 2, one message), unless --include-train
    n_train = sum(1 for s in data["split"].values() if s == "train")
    for split in ("all", "train"):
        r = runner.invoke(main, ["eval", str(data["model"]), str(data["ds"]), "--checkpoint", str(data["run"]),
                                 "--split", split, "--quiet"])
        assert r.exit_code == 2, r.output
        assert f"{n_train} object(s)" in r.output and "--include-train" in r.output and "Traceback" not in r.output
    r = runner.invoke(main, ["eval", str(data["model"]), str(data["ds"]), "--checkpoint", str(data["run"]),
                             "--split", "all", "--include-train", "--quiet"])
    assert r.exit_code == 0 and "WARNING: includes" in r.output and "not a held-out score" in r.output
    # a --depth-only evaluation of the run's split, and a contradicting --split-seed
    r = runner.invoke(main, ["eval", str(data["ds"]), "--depth", str(data["flat"]), "--checkpoint", str(data["run"]),
                             "--split", "train", "--quiet"])
    assert r.exit_code == 2 and "--include-train" in r.output
    r = runner.invoke(main, ["eval", str(data["model"]), str(data["ds"]), "--checkpoint", str(data["run"]),
                             "--split-seed", "5", "--quiet"])
    assert r.exit_code == 2 and "split seed 0" in r.output


def test_references_sit_below_a_model_that_fits_the_labels(data):
    res = evaluate(data["ds"], predictions=data["model"], depth=[data["flat"]], split="all")  # no run: no refusal
    m = res["methods"]
    org, flat, mean = m["ORG"]["all"], m[REFERENCE_FLAT]["all"], m[REFERENCE_MEAN]["all"]
    n = len(data["rows"])
    assert org["n"] == flat["n"] == mean["n"] == n                       # the same views
    for k in SEPARATING:
        for ref, name in ((flat, "flat"), (mean, "mean")):
            if np.isfinite(ref[k]["mean"]):
                assert org[k]["mean"] < ref[k]["mean"], (k, name, org[k]["mean"], ref[k]["mean"])
    assert org["lsiv"]["dataset"] < min(flat["lsiv"]["dataset"], mean["lsiv"]["dataset"])
    # the flat plane is the yardstick of the scale-and-shift-invariant depth error: exactly 1
    assert flat["depth_nrmse"]["mean"] == pytest.approx(1.0, abs=1e-9)
    assert org["depth_nrmse"]["mean"] < 0.5
    # a constant-depth "estimator" with ±10 % noise scores like the flat reference, not like a model
    est = m["flat (depth) + constant camera"]["all"]
    assert est["depth_nrmse"]["mean"] > 0.9 and est["chamfer_st"]["mean"] > 2 * org["chamfer_st"]["mean"]
    assert np.isnan(est["chamfer"]["mean"])                             # no scale of its own: no raw CD
    # the mean predictor is the mean of the ground truth over the evaluated views
    ph = np.concatenate([np.asarray(r.labels["ph_front"], float)[r.mask] for r in data["rows"]])
    assert res["mean_reference"]["ph_front_px"] == pytest.approx(np.nanmean(ph), rel=1e-6)
    # intervals: none behind fewer than 10 objects (here 6); test_eval_honesty checks them from 10 on
    assert org["objects"] == len(data["ids"]) < 10
    for s in (org, flat, mean):
        assert all(np.isnan(s[k]["ci95"]).all() for k in ("abs_rel_pct", "chamfer_st", "lsiv"))
    assert res["bootstrap"] == {"samples": 1000, "seed": 0, "over": "objects", "level": 0.95, "min_objects": 10}


def test_report_prints_references_beside_methods_in_the_table4_layout(data):
    r = CliRunner().invoke(main, ["eval", str(data["model"]), str(data["ds"]), "--split", "all", "--quiet"])
    assert r.exit_code == 0, r.output
    out = r.output
    for s in ("Overall:", f"*{REFERENCE_FLAT}*", f"*{REFERENCE_MEAN}*", "depth nRMSE", "CD s+t", "CD LeReS",
              "95 % bootstrap interval over the row's objects, from 10 objects on", "Small pitch", "Medium pitch",
              "No interval where a row has fewer than 10 objects (here 6)", "Every row is scored on the same 12 views"):
        assert s in out, s
    overall = out[out.index("Overall:"):out.index("Small pitch") if "Small pitch" in out else None]
    assert overall.index("| ORG |") < overall.index(REFERENCE_FLAT)
    assert "[" not in overall.split("| ORG |")[1].splitlines()[0]        # 6 objects: no interval


def test_predict_resumes_into_its_own_folder(data, tmp_path, monkeypatch):
    """A rerun skips the views already written and says so; a killed run's committed views count."""
    import orgdata.model.predict as P
    import orgdata.tools.predictions as PR

    calls = []
    truth = {(r.object_id, r.view): r for r in data["rows"]}

    class Fake:  # a predictor: the oracle labels of the view whose picture it gets
        size, device, split_seed = SIZE, "cpu", 0
        checkpoint = {"path": str(data["run"]), "sha256": "1" * 64, "step": 3}

        def labels(self, rgba):
            key = next(k for k, r in truth.items() if np.array_equal(r.rgba[..., :3], rgba[..., :3]))
            calls.append(key)
            lab = dict(truth[key].labels)
            lab["mask"] = (rgba[..., 3] > 127).astype(np.float32)
            return lab

    monkeypatch.setattr(P, "load_predictor", lambda *a, **k: Fake())
    out = tmp_path / "pred"
    args = ["predict", "--checkpoint", str(data["run"]), "--dataset", str(data["ds"]), "--out", str(out),
            "--split", "all", "--no-pictures", "--quiet"]
    # a run killed after its 3rd view (rows are committed every view here)
    monkeypatch.setattr(PR, "_ROW_GROUP", 1)
    real_add = PR.PredictionFolder.add

    def dying_add(self, *a, **k):
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real_add(self, *a, **k)

    monkeypatch.setattr(PR.PredictionFolder, "add", dying_add)
    with pytest.raises(KeyboardInterrupt):
        PR.predict_dataset(Fake(), data["ds"], out, split="all", pictures=False, progress=False)
    assert json.loads((out / "predictions.json").read_text())["complete"] is False
    monkeypatch.setattr(PR.PredictionFolder, "add", real_add)
    calls.clear()
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 0, r.output
    n = len(data["rows"])
    assert "resumed: 2 view(s) already predicted" in r.output and len(calls) == n - 2
    assert sorted(Dataset(out).keys()) == sorted(truth) and not (out / ".partial").exists()
    man = json.loads((out / "predictions.json").read_text())
    assert man["complete"] and man["split"]["run"] == str(data["run"].resolve()) and man["split_name"] == "all"
    calls.clear()
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 0 and f"resumed: {n} view(s)" in r.output and calls == []
    r = CliRunner().invoke(main, args + ["--redo", "--limit", "2"])
    assert r.exit_code == 0 and len(calls) == 2 and "resumed" not in r.output
    # another checkpoint into this folder: refused, exit 2, nothing written
    before = (out / "predictions.parquet").read_bytes()
    monkeypatch.setattr(Fake, "checkpoint", {"path": "other", "sha256": "2" * 64, "step": 9})
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 2 and "another checkpoint" in r.output and "Traceback" not in r.output
    assert (out / "predictions.parquet").read_bytes() == before
    # eval of this folder defaults to the run's test split recorded in predictions.json
    r = CliRunner().invoke(main, ["eval", str(out), str(data["ds"]), "--json", "--quiet"])
    assert r.exit_code == 0, r.output
    js = strict_json(r.stdout)
    assert js["split"]["name"] == "test" and js["split"]["run"] == str(data["run"].resolve())
