"""Where a paper view's CPU goes: the stages of one worker's object, timed one by one.

The worker's own steps (orgdata/pipeline/worker.py) run serially in this process, without the
side thread, so that each stage's process CPU time (every thread: Cycles', OIDN's, Embree's)
is its own: the Blender session's start (import bpy, the spec check), the object's import and
normalisation, its Embree scene, per view the scene setup (render settings, camera, lights,
world), the Cycles render itself (between Blender's ``render_pre`` and ``render_post``
handlers: scene sync, path tracing, OIDN), the EXR of the light passes written and read back
(``save_passes``), the PNG written and read back, the light level and the exposure rule, the
exact rim alpha, the traced contact shadow, the labels (Embree front/back pixel height,
perspective fields), the row's encode (PNG, the labels' EXR, the per-view measures) and the
commit (the object's rows staged as one Parquet file). The spec is `render_specs/paper.toml`
(``--before``: also the paper spec before issue 27, bench_paper_speed's ``before_spec``), on
bench_paper_speed's objects. Writes docs/benchmarks/paper_profile.json.

    .venv/bin/python benchmarks/bench_paper_profile.py [--objects 6] [--views 6] [--before]
"""
from __future__ import annotations

import argparse
import collections
import functools
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from _report import Report  # noqa: E402
from bench_paper_speed import before_spec, write_inputs  # noqa: E402
from orgdata.blender import rendering  # noqa: E402
from orgdata.blender.world import hdri_names  # noqa: E402
from orgdata.dataset import format as fmt  # noqa: E402
from orgdata.dataset.format import ViewRow, row_to_record  # noqa: E402
from orgdata.dataset.store import DatasetStore  # noqa: E402
from orgdata.geometry.labels import view_labels  # noqa: E402
from orgdata.geometry.sampler import sample_lights, sample_view, sample_world  # noqa: E402
from orgdata.geometry.tracer import Tracer, bounding_sphere  # noqa: E402
from orgdata.pipeline.renderers import get_renderer  # noqa: E402
from orgdata.pipeline.worker import _object_facts, ObjectTask  # noqa: E402
from orgdata.spec import load_spec  # noqa: E402

#: (key, what the stage is), in the order of a worker's object.
STAGES = [
    ("load", "object import + checks + normalisation (`load_object`)"),
    ("tracer", "Embree scene of the triangles + per-object facts"),
    ("setup", "scene setup per view (render settings, border, camera, lights, world)"),
    ("cycles", "Cycles render: sync, path tracing, OIDN (render_pre → render_post)"),
    ("save_passes", "EXR of the light passes written + read back"),
    ("png", "PNG `save_render` + read-back, Blender's other per-render work"),
    ("light", "light level + exposure rule (numpy on the passes)"),
    ("rim", "exact rim alpha (Embree, 8×8 sub-pixel rays on the rim)"),
    ("shadow", "traced contact shadow (Embree, 128 environment rays)"),
    ("shadow_render", "Cycles contact-shadow render and its EXR (before issue 27)"),
    ("labels", "labels: Embree front/back trace + pixel height + perspective fields"),
    ("encode_png", "encode: RGB PNG"),
    ("encode_labels", "encode: labels EXR"),
    ("measures", "encode: per-view quality measures"),
    ("row", "encode: the rest of the row"),
    ("commit", "commit: the object's rows staged (Parquet, zstd)"),
]


class Timers:
    """Process CPU seconds per stage key; :meth:`wrap` times a module function under a key."""

    def __init__(self):
        self.cpu = collections.defaultdict(float)
        self.active: list[str] = []

    def wrap(self, mod, name: str, key: str) -> None:
        f = getattr(mod, name)

        @functools.wraps(f)
        def timed(*a, **k):
            c = time.process_time()
            self.active.append(key)
            try:
                return f(*a, **k)
            finally:
                self.active.pop()
                self.cpu[key] += time.process_time() - c

        setattr(mod, name, timed)

    def block(self, key: str, c0: float) -> None:
        self.cpu[key] += time.process_time() - c0


def profile(spec, sources: list[Path], views: int, T: Timers, renderer, tmp: Path) -> int:
    """Run the worker's steps for every object of ``sources`` with ``spec``; returns the views."""
    maps = hdri_names(spec.lights)
    W, H = spec.image.width, spec.image.height
    store = DatasetStore(tmp / "ds")
    store.ensure_dirs()
    n = 0
    for k, src in enumerate(sources):
        oid = f"obj{k}"
        c = time.process_time()
        mesh = renderer.load(str(src))
        T.block("load", c)
        c = time.process_time()
        tracer = Tracer(mesh.triangles)
        center, radius = bounding_sphere(mesh.triangles)
        facts = _object_facts(ObjectTask(str(tmp), oid, str(src), {}, 7), mesh, tracer)
        T.block("tracer", c)
        renderer.share_tracer(lambda: tracer)
        records = []
        for v in range(views):
            sv = sample_view(spec.camera, W, H, 7, oid, v, center, radius)
            lights, world = sample_lights(spec.lights, 7, oid, v, center, radius)
            ws = sample_world(spec.lights, 7, oid, v, maps)
            c = time.process_time()
            out = renderer.render(sv.camera, lights, ws.strength, spec.render,
                                  hdri=(ws.hdri, ws.rotation_deg, spec.lights.hdri_dir), exposure=spec.exposure)
            T.block("render_view", c)
            c = time.process_time()
            labels = view_labels(tracer.trace(sv.camera), sv.camera)
            T.block("labels", c)
            if out.shadow_alpha is not None:
                labels = {**labels, "shadow_alpha": out.shadow_alpha}
            cam = sv.camera
            row = ViewRow(object_id=oid, view=v, source=str(src), seed=7, width=W, height=H, vfov_deg=sv.vfov_deg,
                          pitch_deg=cam.pitch_deg, roll_deg=cam.roll_deg, yaw_deg=cam.yaw_deg, K=cam.K, R=cam.R,
                          camera_position=cam.position, object_to_world=mesh.object_to_world, rgba=out.rgba,
                          labels=labels, elevation_deg=sv.elevation_deg, fill=sv.fill, attempts=sv.attempts,
                          lights=[x.__dict__ for x in lights] + [ws.record()], spec_hash=spec.hash,
                          **renderer.execution(), orgdata_version="bench", **facts,
                          exposure_scale=out.exposure_scale, light_level=out.light_level, warnings=mesh.warnings)
            c = time.process_time()
            records.append(row_to_record(row))
            T.block("row_total", c)
            n += 1
        c = time.process_time()
        store.stage_rows(oid, records)
        T.block("commit", c)
        renderer.end_object()
    return n


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--objects", type=int, default=6)
    ap.add_argument("--views", type=int, default=6, help="views per object (the paper spec's 6)")
    ap.add_argument("--before", action="store_true", help="also the paper spec before issue 27")
    args = ap.parse_args()
    rep = Report("paper_profile", "Where a paper view's CPU goes (issue 27)",
                 description=__doc__.split("\n\n", 1)[1].rsplit("\n\n", 1)[0])
    tmp = Path(tempfile.mkdtemp(prefix="bench-paper-profile-"))
    sources = write_inputs(tmp / "in", args.objects)

    c_bpy = time.process_time()
    import bpy  # noqa: E402 - the session's start: counted with it below
    bpy_s = time.process_time() - c_bpy
    T = Timers()
    for name in ("setup_render", "set_border", "setup_camera", "setup_lights"):
        T.wrap(rendering, name, "setup")
    T.wrap(rendering._world, "apply_hdri", "setup")
    T.wrap(rendering._world, "clear_hdri", "setup")
    for name, key in (("save_passes", "save_passes"), ("light_level_of", "light"), ("exposure_gain", "light"),
                      ("apply_exact_rim_alpha", "rim"), ("traced_contact_shadow", "shadow"),
                      ("render_contact_shadow", "shadow_render")):
        T.wrap(rendering, name, key)
    for name, key in (("encode_png", "encode_png"), ("encode_labels", "encode_labels"), ("view_measures", "measures")):
        T.wrap(fmt, name, key)
    started = {}

    @bpy.app.handlers.persistent
    def pre(*_):
        started["c"] = time.process_time()

    @bpy.app.handlers.persistent
    def post(*_):
        # the contact-shadow render (before issue 27) is a Cycles render too: its own stage
        key = "shadow_render_cycles" if "shadow_render" in T.active else "cycles"
        T.cpu[key] += time.process_time() - started.pop("c")

    bpy.app.handlers.render_pre.append(pre)
    bpy.app.handlers.render_post.append(post)

    now = load_spec("paper")
    specs = [("paper.toml", now)] + ([("before issue 27", before_spec(now))] if args.before else [])
    c = time.process_time()
    renderer = get_renderer("blender", "cpu")
    start_s = time.process_time() - c + bpy_s
    c = time.process_time()
    renderer.check(now)
    check_s = time.process_time() - c
    per_view = {}
    for label, spec in specs:
        T.cpu.clear()
        T.active.clear()
        nviews = profile(spec, sources, args.views, T, renderer, tmp / label.replace(" ", "_"))
        cpu = dict(T.cpu)
        inner = sum(cpu.get(k, 0.0) for k in ("setup", "save_passes", "light", "rim", "shadow", "shadow_render",
                                               "cycles"))
        cpu["png"] = cpu.get("render_view", 0.0) - inner
        encode = sum(cpu.get(k, 0.0) for k in ("encode_png", "encode_labels", "measures"))
        cpu["row"] = cpu.get("row_total", 0.0) - encode
        per_view[label] = {k: cpu.get(k, 0.0) / nviews for k, _ in STAGES}
        per_view[label]["total"] = sum(per_view[label].values())
        per_view[label]["views"] = nviews
    rows = []
    for k, what in STAGES:
        if all(per_view[lab][k] == 0.0 for lab, _ in specs):
            continue
        rows.append([what] + [f"{per_view[lab][k]:.3f}" for lab, _ in specs]
                    + [f"{100 * per_view[lab][k] / per_view[lab]['total']:.0f} %" for lab, _ in specs])
    rows.append(["**total per view**"] + [f"{per_view[lab]['total']:.3f}" for lab, _ in specs] + ["" for _ in specs])
    rep.table(f"CPU s per view by stage ({args.views} views per object, {len(sources)} objects, one process, 512²)",
              ["stage"] + [f"{lab} CPU s" for lab, _ in specs] + [f"{lab} share" for lab, _ in specs], rows)
    p = per_view["paper.toml"]
    outside = p["total"] - p["cycles"]
    rep.summary("paper.toml: CPU per view outside the Cycles render (setup, I/O, rim alpha, shadow, labels, "
                "encode, commit)", "measured", f"{outside:.2f} of {p['total']:.2f} CPU s "
                f"({100 * outside / p['total']:.0f} %); Cycles {p['cycles']:.2f}", met=None)
    rep.text(f"Once per worker process: the Blender session's start (import bpy, the empty scene) "
             f"{start_s:.2f} CPU s and the spec check "
             f"{check_s:.2f} CPU s (not in the table; shared by every object the worker renders, up to "
             f"`worker_max_objects`).")
    rep.figures["paper_profile"] = {"per_view": per_view, "session_start_s": start_s, "check_s": check_s}
    rep.write()
    shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
