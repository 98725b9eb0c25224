"""The four honesty rules of `orgdata eval` (docs/reconstruct.md, "The report's rules"): every row
on the same views, a --checkpoint that contradicts predictions.json refused, a depth fit that
never flips near and far, intervals only behind enough objects; and exit 1 when a method missed
views."""
import json

import numpy as np
import pytest
from click.testing import CliRunner

from orgdata.cli import main
from orgdata.dataset.format import ViewRow
from orgdata.dataset.reader import Dataset
from orgdata.dataset.viewfiles import write_map
from orgdata.geometry import metrics as M
from orgdata.tools.evaluate import REFERENCE_FLAT, REFERENCE_MEAN, evaluate, evaluate_rows, format_table

SIZE = 40


def _write(rows, root):
    import pyarrow as pa
    import pyarrow.parquet as pq

    from orgdata.dataset.format import SCHEMA, encode_labels, row_to_record

    (root / "shards").mkdir(parents=True)
    recs = [row_to_record(r, labels_exr=encode_labels(r.labels, full=True)) for r in rows]
    pq.write_table(pa.Table.from_pylist(recs, schema=SCHEMA), root / "shards" / "s.parquet", row_group_size=4)
    return root


def _degenerate(row: ViewRow) -> ViewRow:
    """An untrained network's output: constant latitude and up, no camera recovers from it."""
    lab = {k: np.asarray(v, np.float32).copy() for k, v in row.labels.items()}
    lab["latitude"][:] = 0.1
    lab["up_x"][:] = 0.0
    lab["up_y"][:] = -1.0
    return ViewRow(**{**row.__dict__, "labels": lab})


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    from orgdata.model._testdata import write_shards

    root = tmp_path_factory.mktemp("honesty")
    ids = [f"thing-{i}" for i in range(5)]
    write_shards(root / "ds", ids, views=2, size=SIZE)
    rows = list(Dataset(root / "ds").rows())
    keys = [(r.object_id, r.view) for r in rows]
    missing = set(keys[1:3])                  # no prediction at all
    failed = {keys[4]}                        # a prediction whose camera does not recover
    preds = [(_degenerate(r) if (r.object_id, r.view) in failed else r) for r in rows
             if (r.object_id, r.view) not in missing]
    pred = _write(preds, root / "pred")
    return {"root": root, "ds": root / "ds", "pred": pred, "rows": rows, "keys": keys, "missing": missing,
            "failed": failed}


def test_every_row_is_scored_on_the_same_views(data):
    """A model that failed on some views and lacks others is compared with the references on the
    views it was scored on, in every table, the pitch split and --json; exit 1."""
    r = CliRunner().invoke(main, ["eval", str(data["pred"]), str(data["ds"]), "--split", "all", "--json",
                                  "--quiet"])
    assert r.exit_code == 1, r.output                     # ran, and the model missed views
    js = json.loads(r.stdout)
    common = sorted(set(data["keys"]) - data["missing"] - data["failed"])
    assert sorted(map(tuple, js["common_views"])) == common and js["views_scored"] == len(common)
    rows = ["ORG", "ORG ph + constant camera", REFERENCE_FLAT, REFERENCE_MEAN]
    assert set(js["per_view"]) == set(rows)
    for name in rows:
        assert sorted((v["object_id"], v["view"]) for v in js["per_view"][name]) == common, name
        blocks = js["methods"][name]
        assert blocks["all"]["n"] == len(common)
        assert sum(b["n"] for k, b in blocks.items() if k != "all") == len(common)
    # the pitch split is the same for every row, around the mean pitch of these views
    split = {n: [(v["object_id"], v["view"], v["split"]) for v in js["per_view"][n]] for n in rows}
    assert all(s == split["ORG"] for s in split.values())
    pitches = {(r.object_id, r.view): r.pitch_deg for r in data["rows"]}
    assert js["mean_gt_pitch_deg"] == pytest.approx(np.mean([pitches[k] for k in common]), abs=1e-6)
    # the mean predictor is fitted on these views only
    ph = np.concatenate([np.asarray(r.labels["ph_front"], float)[r.mask] for r in data["rows"]
                         if (r.object_id, r.view) in set(common)])
    assert js["mean_reference"]["ph_front_px"] == pytest.approx(np.nanmean(ph), rel=1e-5)
    cov = js["coverage"]["ORG"]
    assert cov == {"scored": len(common), "selected": len(data["keys"]), "missing": 2, "failed": 1}
    assert any("ORG: scored on" in p for p in js["problems"])
    # the printed report says the rule and the coverage
    r = CliRunner().invoke(main, ["eval", str(data["pred"]), str(data["ds"]), "--split", "all", "--quiet"])
    assert r.exit_code == 1
    assert f"Every row is scored on the same {len(common)} views" in r.output
    assert f"| ORG | {len(common)} | 1 | 2 | {len(data['keys'])} |" in r.output
    assert "problem: ORG: scored on" in r.output


def test_no_view_in_common_is_exit_1(data, tmp_path):
    rows = [r for r in data["rows"]]
    bad = _write([_degenerate(r) for r in rows], tmp_path / "bad")
    r = CliRunner().invoke(main, ["eval", str(bad), str(data["ds"]), "--split", "all", "--quiet"])
    assert r.exit_code == 1 and "no view on which every method could be scored" in r.output
    assert "degenerate camera fit" in r.output and "Traceback" not in r.output


def _run(root, name, seed):
    run = root / name
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"train": {"split_seed": seed, "split_fractions": [0.8, 0.1, 0.1],
                                                           "index": None}, "network": {},
                                                 "data": str(root / "elsewhere")}))
    return run


def test_checkpoint_of_another_run_is_refused(data, tmp_path):
    """Predictions of run A scored with --checkpoint B: B's split may hold A's training views."""
    import shutil

    a, b = _run(tmp_path, "run-a", 0), _run(tmp_path, "run-b", 7)
    pred = tmp_path / "pred"
    shutil.copytree(data["pred"], pred)
    (pred / "predictions.json").write_text(json.dumps({
        "kind": "orgdata predictions", "checkpoint": {"path": str(a), "sha256": "1" * 64, "step": 5},
        "network_size": SIZE, "split": {"run": str(a.resolve()), "seed": 0, "fractions": [0.8, 0.1, 0.1],
                                        "index": None, "data": None}}))
    r = CliRunner().invoke(main, ["eval", str(pred), str(data["ds"]), "--checkpoint", str(b), "--quiet"])
    assert r.exit_code == 2, r.output
    assert str(b) in r.output and str(a.resolve()) in r.output and "Traceback" not in r.output
    # the run it came from (or none) is accepted
    r = CliRunner().invoke(main, ["eval", str(pred), str(data["ds"]), "--checkpoint", str(a), "--split", "all",
                                  "--include-train", "--json", "--quiet"])
    assert r.exit_code in (0, 1) and json.loads(r.stdout)["split"]["run"] == str(a.resolve())


def test_an_inverted_depth_map_is_not_a_perfect_one(data, tmp_path):
    """Near and far swapped: the least-squares slope is negative; LeReS's recover_metric_depth then
    scales by the ratio of means instead, and so does the point-cloud calibration."""
    rng = np.random.default_rng(3)
    gt = rng.uniform(2.0, 3.0, (12, 12))
    inv = 5.0 - gt                                       # an exact affine map with slope -1
    s, t, fell_back = M.depth_fit(inv, gt)
    assert fell_back and s == pytest.approx(gt.mean() / inv.mean()) and t == 0.0
    assert M.abs_rel(inv, gt) > 0.1 and M.delta1(inv, gt) < 1.0 and M.depth_nrmse(inv, gt) > 1.0
    # a correct map still gets its least-squares scale and shift
    assert M.depth_fit(2 * gt + 1, gt)[:2] == pytest.approx((0.5, -0.5)) and not M.depth_fit(2 * gt + 1, gt)[2]
    g = rng.uniform(1, 2, (50, 3))
    assert M.leres_scale(-g, g) > 0 and M.leres_scale(-g, g) == pytest.approx(1.0)
    # through eval: an estimator that outputs the inverted true depth
    inverted, exact = tmp_path / "inverted", tmp_path / "exact"
    for row in data["rows"]:
        st = Dataset(data["ds"]).get(row.object_id, row.view)
        d = np.nan_to_num(st.labels["depth_front"].astype(np.float64))
        far = np.nanmax(np.where(st.mask, d, np.nan))
        write_map(inverted, row.object_id, row.view, np.where(st.mask, 2 * far - d, 0.0))
        write_map(exact, row.object_id, row.view, d)
    res = evaluate(data["ds"], depth=[inverted, exact], split="all")
    bad, good = (res["methods"][f"{n} (depth) + constant camera"]["all"] for n in ("inverted", "exact"))
    assert good["abs_rel_pct"]["mean"] < 1e-3 and good["depth_fit_fallbacks"] == 0
    assert bad["depth_fit_fallbacks"] == len(data["rows"])
    assert bad["abs_rel_pct"]["mean"] > 1.0 and bad["delta1_pct"]["mean"] < 100.0
    assert bad["depth_nrmse"]["mean"] > 1.0                # worse than the flat plane's exact 1
    assert bad["depth_nrmse"]["mean"] > res["methods"][REFERENCE_FLAT]["all"]["depth_nrmse"]["mean"]
    assert all(v["leres_scale"] > 0 for v in res["per_view"]["inverted (depth) + constant camera"])
    assert "Depth fit with a slope ≤ 0" in format_table(res)


def test_intervals_need_enough_objects(tmp_path):
    """Below MIN_CI_OBJECTS objects no interval is printed (and --json holds null), with the number
    of objects said; from it on, every mean has one."""
    from orgdata.model._testdata import write_shards

    n = M.MIN_CI_OBJECTS
    write_shards(tmp_path / "ds", [f"o{i}" for i in range(n)], views=1, size=32)
    rows = list(Dataset(tmp_path / "ds").rows())
    res = evaluate_rows([(r, r) for r in rows])
    s = res["methods"]["ORG"]["all"]
    assert s["objects"] == n
    lo, hi = s["ph_l1_px"]["ci95"]
    assert np.isfinite(lo) and lo <= s["ph_l1_px"]["mean"] <= hi
    few = evaluate_rows([(r, r) for r in rows[:n - 1]])
    s = few["methods"]["ORG"]["all"]
    assert s["objects"] == n - 1
    assert all(np.isnan(s[k]["ci95"]).all() for k in ("abs_rel_pct", "lsiv", "chamfer_st", "ph_l1_px"))
    text = format_table(few)
    assert f"fewer than {n} objects (here {n - 1})" in text
    overall = text[text.index("Overall:"):]
    assert "[" not in overall.split("| ORG |")[1].splitlines()[0]
    overall = format_table(res)[format_table(res).index("Overall:"):]
    assert "[" in overall.split("| ORG |")[1].splitlines()[0]
