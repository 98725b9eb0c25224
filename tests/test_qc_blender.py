"""`orgdata qc` on real Cycles renders: unusual objects are kept, broken renders go.

A capsule with a black texture and magenta grid lines (more than half its pixels near black)
and a chair on wire legs thinner than a pixel (its silhouette breaks into pieces) are sound
objects; an all-black absorber, a render whose lights failed and two objects side by side are
not. Rows without the render-time measures (``light_level``, ``bodies``: datasets rendered before
them) are judged by the image-based fallbacks, and qc says so."""
from __future__ import annotations

import dataclasses
import math
import shutil

import numpy as np
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

pytestmark = pytest.mark.blender
pytest.importorskip("bpy")

from orgdata.cli import main  # noqa: E402
from orgdata.geometry.shapes import (grid_texture, separated_pair, simple_shape, wire_chair,  # noqa: E402
                                     write_obj, write_textured_obj)
from orgdata.tools.qc import load_rules, run_qc  # noqa: E402


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    import trimesh

    from orgdata.meshes import Asset
    from orgdata.pipeline.run import render_dataset
    from orgdata.spec import load_spec

    d = tmp_path_factory.mktemp("qcb")
    rng = np.random.default_rng(3)
    cap = trimesh.creation.capsule(radius=0.2, height=1.0, count=[24, 24])
    cap.apply_translation((0, 0, -cap.bounds[0][2]))
    grey = write_obj(simple_shape(rng), d / "in" / "grey.obj")
    main_objs = {"dark_capsule": write_textured_obj(cap, d / "in" / "cap.obj", grid_texture()),
                 "chair": write_obj(wire_chair(), d / "in" / "chair.obj"),
                 "black": write_obj(simple_shape(rng), d / "in" / "black.obj", color=(0, 0, 0)),
                 "pair": write_obj(separated_pair(simple_shape(rng), simple_shape(rng)), d / "in" / "pair.obj")}
    base = load_spec("test")  # 64², 4 spp, 2 views
    # bench_qc's lights: a plain grey object stays unclipped, so only a defect is over-exposed
    spec = dataclasses.replace(base, lights=dataclasses.replace(
        base.lights, energy_w=(1.0, 3.0), sun_strength=(0.2, 0.8), world_strength=(0.3, 0.5)))
    # lights that failed: a white surface would show ~1-5 % grey
    unlit = dataclasses.replace(spec, lights=dataclasses.replace(
        spec.lights, energy_w=(0.02, 0.05), sun_strength=(0.001, 0.002), world_strength=(0.001, 0.003)))
    rows = {}
    for name, sp, objs in (("main", spec, main_objs), ("unlit", unlit, {"unlit_grey": grey})):
        s = render_dataset([], d / name, sp, seed=0, workers=1, renderer="blender", progress=False,
                           assets=[Asset(o, str(p)) for o, p in objs.items()])
        assert not s.failures, s.failures
        run_qc(d / name, d / f"{name}.parquet", load_rules())
        for r in pq.read_table(d / f"{name}.parquet").to_pylist():
            rows[(r["object_id"], r["view"])] = r
        for r in pq.read_table(d / name / "shards").to_pylist():
            rows[(r["object_id"], r["view"])].update(
                {k: r[k] for k in ("light_level", "dark_fraction", "bodies", "mask_components")})
    return d, rows


def _of(rows, oid):
    return [r for (o, _), r in sorted(rows.items()) if o == oid]


def test_dark_material_and_thin_legs_kept_broken_renders_dropped(rendered):
    _, rows = rendered
    cap = _of(rows, "dark_capsule")
    # most of its pixels are near black (the image-only rule dropped it), yet the light was fine
    assert max(r["dark_fraction"] for r in cap) > 0.5
    assert all(r["light_level"] > 0.3 and "too_dark" not in r["failed_rules"] for r in cap), cap
    chair = _of(rows, "chair")
    assert max(r["mask_components"] for r in chair) >= 2  # the legs split its silhouette
    assert all(r["bodies"] == 1 and "several_objects" not in r["failed_rules"] for r in chair), chair
    for r in cap + chair:
        assert r["keep"], r
    unlit = _of(rows, "unlit_grey")
    assert all(r["light_level"] < 0.1 and "too_dark" in r["failed_rules"] for r in unlit), unlit
    assert not any(r["fallback_rules"] for r in unlit)
    # an all-black absorber has no light estimate: judged (and dropped) by its image
    black = _of(rows, "black")
    assert all(math.isnan(r["light_level"]) and r["dark_fraction"] > 0.5 for r in black)
    assert all("too_dark" in r["failed_rules"] and r["fallback_rules"] == ["too_dark"] for r in black), black
    pair = _of(rows, "pair")
    assert all(r["bodies"] == 2 and "several_objects" in r["failed_rules"] for r in pair), pair


def test_rows_without_the_measures_fall_back_and_say_so(rendered, tmp_path):
    d, _ = rendered
    old = tmp_path / "old"
    shutil.copytree(d / "main", old)
    for p in (old / "shards").glob("*.parquet"):  # as a dataset rendered before the columns
        t = pq.read_table(p)
        pq.write_table(t.drop_columns(["light_level", "bodies"]), p)
    out = tmp_path / "idx.parquet"
    r = CliRunner().invoke(main, ["qc", str(old), "--out", str(out)])
    assert r.exit_code == 0, r.output
    n = len(pq.read_table(out))
    assert f"({n} views without light_level judged by dark_fraction > 0.5" in r.output, r.output
    assert f"({n} views without bodies judged by mask_components > 1" in r.output, r.output
    rows = pq.read_table(out).to_pylist()
    assert all(set(x["fallback_rules"]) == {"too_dark", "several_objects"} for x in rows)
    # the image-only rules cannot tell these objects from defects: that is why the columns exist
    failed = {x["object_id"]: set() for x in rows}
    for x in rows:
        failed[x["object_id"]] |= set(x["failed_rules"])
    assert "several_objects" in failed["chair"] and "too_dark" in failed["dark_capsule"]


def test_light_level_is_the_light_not_the_albedo(blender_session, tmp_path):
    """A near-black material (albedo 0.004, black paint) and a light grey one (0.8) under the
    same lights and camera: the images differ by 200× in linear value, the light that reached
    them does not."""
    import trimesh

    from orgdata.dataset.quality import view_measures
    from orgdata.geometry.camera import Camera
    from orgdata.geometry.sampler import LightSample
    from orgdata.spec import load_spec

    settings = dataclasses.replace(load_spec("test").render, samples=8)
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.5)
    sphere.apply_translation((0, 0, 0.5))
    cam = Camera.look_at(64, 64, 40.0, (0.0, -3.0, 1.0), (0.0, 0.0, 0.5))
    lights = [LightSample("POINT", (2.0, -2.0, 2.5), tuple(-np.array([2.0, -2.0, 2.0]) / np.linalg.norm([2, -2, 2])),
                          40.0, 0.1)]
    got = {}
    for name, albedo in (("grey", 0.8), ("dark", 0.004)):
        p = write_obj(sphere, tmp_path / f"{name}.obj", color=(albedo,) * 3)
        blender_session.load_object(str(p))
        out = blender_session.render_view(cam, lights, 0.3, settings)
        m = view_measures(out.rgba, out.rgba[..., 3] > 127)
        got[name] = (out.light_level, m["dark_fraction"], m["luminance_median"])
    assert got["dark"][1] > 0.5 and got["grey"][1] < 0.05, got  # one looks black, one does not
    assert got["grey"][2] > 5 * got["dark"][2], got
    assert 0.3 < got["grey"][0] < 1.0 and abs(got["dark"][0] - got["grey"][0]) < 0.03, got
    # without lights and world the same dark sphere reads (near) zero
    out = blender_session.render_view(cam, [], 0.0, settings)
    assert out.light_level < 0.02, out.light_level
