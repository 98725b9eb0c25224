"""A resumed `orgdata predict` into a folder that holds failed views reports them and exits 1
(they still have no geometry), instead of "0 failed"."""
import json

import numpy as np
from click.testing import CliRunner

from orgdata.cli import main
from orgdata.dataset.reader import Dataset

SIZE = 32


def test_a_resume_reports_the_failed_views_it_skips(tmp_path, monkeypatch):
    import orgdata.model.predict as P
    from orgdata.model._testdata import write_shards

    write_shards(tmp_path / "ds", ["a", "b"], views=2, size=SIZE)
    rows = {(r.object_id, r.view): r for r in Dataset(tmp_path / "ds").rows()}
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"train": {"split_seed": 0}, "network": {}, "data": None}))
    bad = ("b", 1)

    class Fake:  # the oracle labels; constant fields (no camera recovers) for one view
        size, device, split_seed = SIZE, "cpu", 0
        checkpoint = {"path": str(run), "sha256": "3" * 64, "step": 1}

        def labels(self, rgba):
            key = next(k for k, r in rows.items() if np.array_equal(r.rgba[..., :3], rgba[..., :3]))
            lab = {k: np.asarray(v, np.float32).copy() for k, v in rows[key].labels.items()}
            lab["mask"] = (rgba[..., 3] > 127).astype(np.float32)
            if key == bad:
                lab["latitude"][:] = 0.1
                lab["up_x"][:] = 0.0
                lab["up_y"][:] = -1.0
            return lab

    monkeypatch.setattr(P, "load_predictor", lambda *a, **k: Fake())
    args = ["predict", "--checkpoint", str(run), "--dataset", str(tmp_path / "ds"), "--out", str(tmp_path / "p"),
            "--split", "all", "--no-pictures", "--quiet"]
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 1 and "3 ok, 1 failed" in r.output, r.output
    r = CliRunner().invoke(main, args)                   # the resume: every view already there
    assert r.exit_code == 1, r.output
    assert "resumed: 4 view(s)" in r.output and "1 of the skipped view(s) had failed" in r.output
    assert "failed earlier b:1: no geometry: degenerate camera fit" in r.output
    r = CliRunner().invoke(main, args + ["--redo"])     # predicted again: the same failure, said as such
    assert r.exit_code == 1 and "3 ok, 1 failed" in r.output and "failed earlier" not in r.output
