"""`orgdata qc` (rules → keep/split index), `credits`, `stats` by licence and the validate checks
of the quality columns, on a small table of procedural objects with known defects (embree)."""
from __future__ import annotations

import csv
import json
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from orgdata.cli import main
from orgdata.dataset.splits import ViewIndex, split_of
from orgdata.fileio import sha256_file
from orgdata.geometry.shapes import on_slab, separated_pair, simple_shape, wire_chair, write_obj
from orgdata.tools.qc import QCError, load_rules, run_qc

DEFECT = {"slab": "ground_plane", "pair": "several_objects", "shifted": "misaligned"}


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    """6 clean objects, a clean chair on wire legs (thinner than a pixel: its silhouette breaks
    up) and one of each geometric defect, a table with mixed licences, rendered with 3 views
    each; `shifted` has its labels moved 4 px against its image (fault drill)."""
    import os

    root = tmp_path_factory.mktemp("qc")
    rng = np.random.default_rng(4)
    rows = []
    lic = ["by", "cc0", "by-nc", "CC-BY 4.0"]
    for i in range(6):
        write_obj(simple_shape(rng), root / "m" / f"clean{i}.obj")
        rows.append({"object_id": f"clean{i}", "path": f"m/clean{i}.obj", "license": lic[i % 4],
                     "attribution": f"Shape {i} by Ann" if i != 3 else ""})
    write_obj(wire_chair(), root / "m" / "chair.obj")
    rows.append({"object_id": "chair", "path": "m/chair.obj", "license": "by", "attribution": "Chair by Di"})
    write_obj(on_slab(simple_shape(rng)), root / "m" / "slab.obj")
    write_obj(separated_pair(simple_shape(rng), simple_shape(rng), gap=1.2), root / "m" / "pair.obj")
    write_obj(simple_shape(rng), root / "m" / "shifted.obj")
    for name in DEFECT:
        rows.append({"object_id": name, "path": f"m/{name}.obj", "license": "by", "attribution": f"{name} by Bo"})
    table = root / "objects.csv"
    with open(table, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["object_id", "path", "license", "attribution"])
        w.writeheader()
        w.writerows(rows)
    out = root / "ds"
    env = dict(os.environ, ORGDATA_FAULT_INJECT="misalign:shifted")
    import subprocess
    import sys

    subprocess.run([sys.executable, "-m", "orgdata.cli", "render", "--objects", str(table), "--out", str(out),
                    "--spec", "test", "--views", "3", "--renderer", "embree", "--quiet"], check=True, env=env,
                   capture_output=True)
    return root, table, out


def test_qc_flags_each_defect_and_splits_by_object(corpus, tmp_path):
    root, table, ds = corpus
    before = {p.name: sha256_file(p) for p in (ds / "shards").iterdir()}
    idx = tmp_path / "index.parquet"
    r = CliRunner().invoke(main, ["qc", str(ds), "--out", str(idx)])
    assert r.exit_code == 0, r.output
    assert {p.name: sha256_file(p) for p in (ds / "shards").iterdir()} == before  # never rewritten
    t = pq.read_table(idx).to_pylist()
    assert len(t) == 30
    failed = {}
    for row in t:
        failed.setdefault(row["object_id"], set()).update(row["failed_rules"])
        assert row["keep"] == (not row["failed_rules"])
        assert row["split"] == split_of(row["object_id"])  # all views of an object in one split
    lighting = {"flat", "overexposed", "too_dark"}  # per-view: the sampled lights, not the object
    for name, rule in DEFECT.items():
        assert failed[name] - lighting == {rule}, (name, failed[name])
    assert all(not failed[f"clean{i}"] - lighting for i in range(6)), failed
    # the chair's legs split its mask (the mask_components rule dropped it), yet it is one body
    shards = pq.read_table(ds / "shards").to_pylist()
    assert max(r["mask_components"] for r in shards if r["object_id"] == "chair") >= 2
    assert not failed["chair"] - lighting, failed["chair"]
    assert {r["object_id"]: r["bodies"] for r in shards} == {**{o: 1 for o in failed}, "pair": 2}
    for row in t:  # a lighting rule fired only where its measure says so
        if "flat" in row["failed_rules"]:
            assert row["luminance_std"] < 0.02
        if "overexposed" in row["failed_rules"]:
            assert row["clipped_fraction"] > 0.05
    vi = ViewIndex(idx)
    assert sum(vi.counts().values()) == 30 and vi.counts()["dropped"] == sum(not r["keep"] for r in t) >= 9
    assert "ground_plane" in r.output and "several_objects" in r.output


def test_rules_file_overrides_and_errors(corpus, tmp_path):
    _, _, ds = corpus
    rules = tmp_path / "rules.toml"
    rules.write_text('[split]\nseed = 3\n[rules.ground_plane]\nenabled = false\n'
                     '[rules.big]\ncolumn = "mask_fraction"\nabove = 0.0\n')
    cfg = load_rules(rules)
    assert cfg.seed == 3 and not next(r for r in cfg.rules if r.name == "ground_plane").enabled
    rep = run_qc(ds, tmp_path / "i.parquet", cfg)
    rows = pq.read_table(tmp_path / "i.parquet").to_pylist()
    assert all("big" in r["failed_rules"] and "ground_plane" not in r["failed_rules"] for r in rows)
    assert all(r["split"] == split_of(r["object_id"], seed=3) for r in rows) and rep.kept == 0
    (tmp_path / "bad.toml").write_text('[rules.x]\ncolumn = "mask_fraction"\nbelow = 1\nabove = 2\n')
    with pytest.raises(QCError, match=r"bad.toml.*\[rules.x\] needs exactly one of below / above / equals"):
        load_rules(tmp_path / "bad.toml")
    (tmp_path / "fb.toml").write_text('[rules.too_dark]\nfallback = { column = "dark_fraction", over = 0.5 }\n')
    with pytest.raises(QCError, match=r"fb.toml.*\[rules.too_dark\] fallback: unknown key\(s\) \['over'\]"):
        load_rules(tmp_path / "fb.toml")
    # a rule moved to another column loses the default's fallback (it was for the old column)
    (tmp_path / "col.toml").write_text('[rules.too_dark]\ncolumn = "dark_fraction"\nabove = 0.6\n')
    r_dark = next(r for r in load_rules(tmp_path / "col.toml").rules if r.name == "too_dark")
    assert r_dark.fallback is None and r_dark.text() == "dark_fraction > 0.6"
    (tmp_path / "nocol.toml").write_text('[rules.x]\ncolumn = "no_such_column"\nbelow = 1\n')
    r = CliRunner().invoke(main, ["qc", str(ds), "--rules", str(tmp_path / "nocol.toml"), "--out", str(tmp_path / "j.parquet")])
    assert r.exit_code == 2 and "no column(s) ['no_such_column']" in r.output and not (tmp_path / "j.parquet").exists()
    r = CliRunner().invoke(main, ["qc", str(ds), "--out", str(ds / "shards" / "index.parquet")])
    assert r.exit_code == 2 and "never rewritten" in r.output
    # --license drops the others
    run_qc(ds, tmp_path / "k.parquet", licenses=["cc0-1.0"])
    rows = pq.read_table(tmp_path / "k.parquet").to_pylist()
    assert {r["object_id"] for r in rows if r["keep"]} <= {"clean1", "clean5"}
    assert {r["object_id"] for r in rows if "license" not in r["failed_rules"]} == {"clean1", "clean5"}


def test_credits_stats_and_validate(corpus, tmp_path):
    _, table, ds = corpus
    out = tmp_path / "CREDITS.md"
    r = CliRunner().invoke(main, ["credits", str(ds), "--out", str(out)])
    text = out.read_text()
    # clean3 is CC-BY 4.0 without attribution: listed, and the command says so (exit 1)
    assert r.exit_code == 1 and "clean3" in r.output and "*(no attribution recorded)* (`clean3`)" in out.read_text()
    assert "## Creative Commons Attribution 4.0 (CC BY 4.0) — [cc-by-4.0](https://creativecommons.org/licenses/by/4.0/)" in text
    assert "- Shape 0 by Ann (`clean0`)" in text and "Non-commercial use only." in text
    assert text.index("cc-by-4.0") < text.index("cc0-1.0")  # attribution licences first
    # only kept objects, with the index; and a corrected table wins over the rows
    idx = tmp_path / "idx.parquet"
    run_qc(ds, idx)
    fixed = tmp_path / "fixed.csv"
    shutil.copy(table, fixed)
    fixed.write_text(fixed.read_text().replace("clean3,m/clean3.obj,CC-BY 4.0,", "clean3,m/clean3.obj,CC-BY 4.0,Shape 3 by Cy"))
    (tmp_path / "m").symlink_to(table.parent / "m")
    r = CliRunner().invoke(main, ["credits", str(ds), "--out", str(out), "--index", str(idx), "--objects", str(fixed)])
    text = out.read_text()
    assert r.exit_code == 0, r.output
    assert "slab" not in text and "Shape 3 by Cy" in text
    s = json.loads(CliRunner().invoke(main, ["stats", str(ds), "--json", "--no-plots"]).output)
    assert s["licenses"] == {"cc-by-4.0": {"objects": 7, "views": 21}, "cc0-1.0": {"objects": 2, "views": 6},
                             "cc-by-nc-4.0": {"objects": 1, "views": 3}}
    from orgdata.tools.validate import validate_dataset

    rep = validate_dataset(ds)
    # the drill's shifted labels are caught by validate too (they disagree with the camera; a
    # format-5 row derives its pixel heights from the shifted depths, so ph_max_px disagrees too)
    assert {p.object_id for p in rep.problems} == {"shifted"}, rep.details()
    assert "physics" in {p.check for p in rep.problems} <= {"physics", "values"}, rep.details()
    # a measure column that no longer matches its image is found
    bad = tmp_path / "bad"
    shutil.copytree(ds, bad)
    m = json.loads((bad / "manifest.json").read_text())
    p = bad / m["shards"][0]["file"]
    t = pq.read_table(p)
    col = t.column("alpha_iou").to_pylist()
    col[0] = 0.5
    t = t.set_column(t.schema.get_field_index("alpha_iou"), "alpha_iou", pa.array(col, pa.float32()))
    pq.write_table(t, p)
    rep = validate_dataset(bad)
    assert any("alpha_iou column 0.5 differs" in p.message and p.check == "values" for p in rep.problems), rep.details()


def test_object_bodies_counts_separate_bodies_in_3d():
    """Analytic cases: parts that touch, a gap below the closing tolerance, a part enclosed by a
    shell, a speck below the area share are one body; two objects apart are two."""
    import trimesh

    from orgdata.dataset.quality import object_bodies
    from orgdata.geometry.shapes import box

    def at(m, x=0.0, z=0.0):
        m = m.copy()
        m.apply_translation((x, 0, z))
        return m

    cube = box((1.0, 1.0, 1.0))
    cat = trimesh.util.concatenate
    assert object_bodies(cube.triangles) == 1
    assert object_bodies(wire_chair(leg_width=0.005).triangles) == 1  # legs far thinner than a cell
    assert object_bodies(cat([cube, at(cube, x=1.0)]).triangles) == 1  # touching
    assert object_bodies(cat([cube, at(cube, x=1.01)]).triangles) == 1  # a 0.5 % gap closes
    assert object_bodies(cat([cube, at(cube, x=1.5)]).triangles) == 2  # 25 % apart: two bodies
    assert object_bodies(cat([cube, at(cube, x=2.2), at(cube, x=4.4)]).triangles) == 3
    shell = box((3.0, 3.0, 3.0))
    assert object_bodies(cat([shell, at(box((0.5, 0.5, 0.5)), z=1.0)]).triangles) == 1  # enclosed
    speck = at(box((0.05, 0.05, 0.05)), x=1.5)  # 0.25 % of the cube's area, 1 cube away
    assert object_bodies(cat([cube, speck]).triangles) == 1
    assert object_bodies(cat([cube, speck]).triangles, min_share=0.001) == 2
    assert object_bodies(np.zeros((0, 3, 3))) == 0


def _same_partition(a, b) -> bool:
    """Two label arrays that split the same cells into the same components (numbers aside)."""
    if a.max() != b.max() or not np.array_equal(a > 0, b > 0):
        return False
    return np.unique(np.stack([a[a > 0], b[b > 0]]), axis=1).shape[1] == a.max()


def test_grid_morphology_is_scipys():
    """The numpy grid morphology of view_measures and object_bodies against scipy.ndimage (the
    reference) on random grids of every density and shape, 1 cell wide included: the same
    components up to numbering (6- and 26-connected in 3D, 8-connected in 2D), the same cube
    dilation, filled holes, and cross dilation and erosion."""
    from scipy import ndimage

    from orgdata.dataset import quality as Q

    rng = np.random.default_rng(7)
    cube, square = np.ones((3, 3, 3), dtype=bool), np.ones((3, 3), dtype=bool)
    for _ in range(150):
        m = rng.random(tuple(int(x) for x in rng.integers(1, 20, 3))) < rng.uniform(0.05, 0.75)
        for diagonal, structure in ((True, cube), (False, None)):
            ours, n = Q.grid_components(m, diagonal=diagonal)
            ref, k = ndimage.label(m, structure=structure)
            assert n == k and _same_partition(ours, ref)
        assert np.array_equal(Q.dilate_cube(m), ndimage.binary_dilation(m, structure=cube))
        assert np.array_equal(Q.fill_holes(m), ndimage.binary_fill_holes(m))
        flat = m[0]
        assert np.array_equal(Q._cross_dilation(flat), ndimage.binary_dilation(flat))
        assert np.array_equal(Q._cross_erosion(flat), ndimage.binary_erosion(flat))
        ours, n = Q.grid_components(flat[None], diagonal=True)
        ref, k = ndimage.label(flat, structure=square)
        assert n == k and _same_partition(ours[0], ref)
    shell = np.zeros((7, 7, 7), dtype=bool)
    shell[1:6, 1:6, 1:6] = True
    shell[2:5, 2:5, 2:5] = False  # a closed hollow fills ...
    assert Q.fill_holes(shell).sum() == 125
    shell[3, 3, 1] = False  # ... one open to the outside through a face does not
    assert Q.fill_holes(shell).sum() == shell.sum()
    assert Q.grid_components(np.zeros((3, 4, 5), dtype=bool), diagonal=True)[1] == 0
