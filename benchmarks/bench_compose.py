"""`orgdata compose` against Blender: the object re-rendered in another photo's perspective.

For every mesh (the licensed assets of tests/assets plus procedural composite shapes) Blender
imports and normalises it; one view is rendered with Cycles (the object's photo) and its
ground-truth labels are traced from Blender's own triangles (Tracer + view_labels). Then, for
background cameras whose pitch differs from the object's by 0°, 10°, 20° and 30° (looking further
down), the object is composed standing at a fixed background pixel with a fixed image height and
a sun, and compared with Blender rendering the *true mesh* placed by the same similarity from the
background camera (the background camera is moved into the object's frame by the inverse
similarity, `Placement.camera_in_object_frame`, which gives the same image):

- (a) compose: slab from the ground-truth labels with the row's camera;
- (a') compose from the fields only: the object's camera recovered from its latitude/up fields;
- (b) direct paste: the object's photo scaled so that its mask is as tall as Blender's reference
  (the most favourable scale it could get), its foot (the projected contact centre) at the pixel;
- shadow: compose's hard sun shadow vs Cycles' shadow catcher for the same sun, on the ground
  pixels outside both object masks.

    .venv/bin/python benchmarks/bench_compose.py              # ~10 min on 2 busy cores
    .venv/bin/python benchmarks/bench_compose.py --limit 2    # quick look

Writes docs/benchmarks/compose.json (benchmarks/_report.py) and docs/compose.png.
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from _report import ROOT, Report, asset_path

ASSETS = ["spot.obj", "penguin.obj", "Fox.glb", "alien.glb", "BoxTextured.glb", "hand_lowres.obj",
          "sword.obj"]
PITCH_CHANGES = (0, 10, 20, 30)
BG_SIZE = (320, 240)


def iou(a, b) -> float:
    u = np.count_nonzero(a | b)
    return float(np.count_nonzero(a & b) / u) if u else 1.0


def background_image(camera, tile: float = 0.35) -> np.ndarray:
    """A synthetic photo of the background camera: a checkered ground (tiles of ``tile`` camera
    heights) fading with distance, a sky gradient above the horizon. (H, W, 3) uint8."""
    from orgdata.shadow.casting import ground_points

    G, r, ok = ground_points(camera)
    h = camera.position[2]
    k = (np.floor(G[..., 0] / (tile * h)) + np.floor(G[..., 1] / (tile * h))) % 2
    dist = np.hypot(G[..., 0], G[..., 1]) / h
    fade = np.exp(-dist / 12.0)[..., None]
    ground = np.where(k[..., None] > 0, [196, 178, 150], [150, 132, 108]) * fade + (1 - fade) * [185, 185, 180]
    zn = r[..., 2] / np.linalg.norm(r, axis=-1)
    sky = np.array([200, 220, 240]) * (1 - 0.35 * np.clip(zn, 0, 1)[..., None])
    return np.clip(np.where(ok[..., None], ground, sky), 0, 255).astype(np.uint8)


def paste(rgba, foot_uv, at_uv, k, shape):
    """The object's photo scaled by ``k`` about its foot pixel, the foot at ``at_uv``: RGBA float
    (H, W, 4) in [0, 1] (bilinear; premultiplied, returned straight)."""
    from scipy.ndimage import map_coordinates

    H, W = shape
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    su = foot_uv[0] + (u - at_uv[0]) / k
    sv = foot_uv[1] + (v - at_uv[1]) / k
    img = rgba.astype(np.float64) / 255.0
    a = map_coordinates(img[..., 3], [sv, su], order=1, cval=0.0)
    rgb = np.stack([map_coordinates(img[..., c] * img[..., 3], [sv, su], order=1, cval=0.0)
                    for c in range(3)], axis=-1)
    rgb = np.where(a[..., None] > 1e-6, rgb / np.maximum(a, 1e-6)[..., None], 0.0)
    return np.concatenate([rgb, a[..., None]], axis=-1)


def rows_extent(mask) -> int:
    r = np.flatnonzero(mask.any(axis=1))
    return int(r[-1] - r[0] + 1) if len(r) else 0


def meshes(tmp: Path, n_procedural: int) -> list[Path]:
    from orgdata.geometry.shapes import write_procedural_assets

    return [asset_path(a) for a in ASSETS] + write_procedural_assets(tmp / "proc", n_procedural, seed=3)


def run(args):
    from orgdata.blender import BlenderSession
    from _cycles_truth import (render_lit, render_shadow_catcher,
                               shadow_mask_from_alpha)
    from orgdata.compose import compose
    from orgdata.geometry.camera import Camera
    from orgdata.geometry.labels import view_labels
    from orgdata.geometry.sampler import sample_view
    from orgdata.geometry.tracer import Tracer
    from orgdata.shadow import Light, ShadowInput, input_from_fields, light_direction
    from orgdata.spec import CameraSpec, load_spec

    tmp = Path(tempfile.mkdtemp(prefix="bench_compose_"))
    paths = meshes(tmp, args.procedural)
    if args.limit:
        paths = paths[:args.limit]
    settings = load_spec("test").render
    cspec = CameraSpec(vfov_deg=(40.0, 50.0), elevation_deg=(8.0, 14.0), roll_deg=(-3.0, 3.0),
                       fill=(0.6, 0.7))
    S = args.size
    W, H = BG_SIZE
    session = BlenderSession(device="cpu", log_path=str(tmp / "blender.log"))
    rows, figure = [], {}
    for p in paths:
        name = p.stem
        tris = session.load_object(p).triangles
        tracer = Tracer(tris)
        # the camera aims at the bounding sphere as the render pipeline's does (pipeline/worker.py)
        sv = sample_view(cspec, S, S, 11, name, 0, tracer.origin, tracer.radius)
        cam_o = sv.camera
        rng = np.random.default_rng([11, len(name), S])
        # the object's photo: lit from the camera's side and above
        L_photo = light_direction(sv.yaw_deg + 180 + 35, 50)
        t0 = time.perf_counter()
        photo = render_lit(session, cam_o, L_photo, settings, samples=args.samples)
        t_photo = time.perf_counter() - t0
        tr = tracer.trace(cam_o)
        labels = view_labels(tr, cam_o)
        obj = ShadowInput(photo, cam_o, labels["ph_front"], labels["ph_back"], tr.mask, source=name)
        obj_fields = input_from_fields(photo, labels, source=name)
        # sun to the side of the background camera's view, as a photographer would see it
        az = float(rng.choice([-1, 1]) * rng.uniform(60, 120))
        el = float(rng.uniform(35, 50))
        light = Light(az, el)
        for dp in PITCH_CHANGES:
            bg = Camera.from_angles(W, H, args.bg_vfov, cam_o.pitch_deg - dp, 0.0, 0.0,
                                    (0.0, 0.0, float(cam_o.position[2])))
            at = (W / 2 + float(rng.uniform(-20, 20)), 0.70 * H)
            photo_bg = background_image(bg)
            t0 = time.perf_counter()
            res = compose(obj, photo_bg, bg, at, height_px=args.height_frac * H, light=light,
                          supersample=args.supersample)
            t_compose = time.perf_counter() - t0
            res_f = compose(obj_fields, photo_bg, bg, at, height_px=args.height_frac * H,
                            supersample=args.supersample)
            cam_ref = res.placement.camera_in_object_frame(bg)
            L_obj = res.placement.direction_to_object(light.direction)
            t0 = time.perf_counter()
            ref = render_lit(session, cam_ref, L_obj, settings, samples=args.samples)
            cat = render_shadow_catcher(session, cam_ref, L_obj, settings, samples=args.samples)
            t_blender = time.perf_counter() - t0
            ref_mask = ref[..., 3] > 127
            ref_shadow = shadow_mask_from_alpha(cat, ref_mask)
            ours = res.render.alpha > 0.5
            foot_o, _ = cam_o.project(res.placement.contact[None])
            k = rows_extent(ref_mask) / max(rows_extent(tr.mask), 1)
            pasted = paste(photo, foot_o[0], at, k, (H, W))
            free = ~(ref_mask | ours)
            r = {"object": name, "pitch_change": dp, "object_pitch": cam_o.pitch_deg,
                 "bg_pitch": bg.pitch_deg, "ref_px": int(ref_mask.sum()),
                 "iou_compose": iou(ours, ref_mask), "iou_fields": iou(res_f.render.alpha > 0.5, ref_mask),
                 "iou_paste": iou(pasted[..., 3] > 0.5, ref_mask),
                 "shadow_px": int((ref_shadow & free).sum()),
                 "iou_shadow": iou((res.shadow > 0.5) & free, ref_shadow & free),
                 "coverage": res.coverage, "t_compose": t_compose, "t_blender": t_blender,
                 "t_photo": t_photo, "light": (az, el)}
            rows.append(r)
            print(f"{name:>14s} Δpitch {dp:2d}°  compose {r['iou_compose']:.3f}  fields "
                  f"{r['iou_fields']:.3f}  paste {r['iou_paste']:.3f}  shadow {r['iou_shadow']:.3f}"
                  f"  coverage {r['coverage']:.2f}  ({t_compose:.2f} s; Blender {t_blender:.1f} s)",
                  flush=True)
            if name in args.figure and dp == args.figure_pitch:
                figure[name] = (photo_bg, pasted, res, ref, cat, ref_mask, r)
    session.close()
    return rows, [figure[n] for n in args.figure if n in figure]


def draw_figure(items, path: Path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(items), 3, figsize=(9.6, 2.75 * len(items)))
    axes = np.atleast_2d(axes)
    for i, (bg, pasted, res, ref, cat, ref_mask, r) in enumerate(items):
        b = bg.astype(float) / 255
        a = pasted[..., 3:]
        paste_img = b * (1 - a) + pasted[..., :3] * a
        catcher = cat[..., 3].astype(float) / 255 * ~ref_mask
        ra = ref[..., 3:].astype(float) / 255
        blender = (b * (1 - 0.7 * catcher[..., None])) * (1 - ra) + ref[..., :3] / 255 * ra
        cols = [(f"direct paste (IoU {r['iou_paste']:.2f})", paste_img),
                (f"orgdata compose (IoU {r['iou_compose']:.2f}, shadow {r['iou_shadow']:.2f})",
                 res.composite / 255),
                ("Blender: true mesh + shadow catcher", blender)]
        for j, (title, im) in enumerate(cols):
            ax = axes[i, j]
            ax.imshow(np.clip(im, 0, 1))
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(title, fontsize=8)
            if j == 0:
                ax.set_ylabel(f"{r['object']}\npitch {r['object_pitch']:.0f}° → {r['bg_pitch']:.0f}°",
                              fontsize=8)
    fig.suptitle("The object's photo put into a background seen from a steeper camera: paste vs "
                 "compose vs Blender (silhouette IoU against Blender)", fontsize=9)
    fig.tight_layout(rect=(0, 0, 1, 0.98))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def timing(reps: int = 3) -> list[list]:
    """Seconds per stage of one compose at photo sizes a user has (spot, traced labels, a 512²
    object photo), median of ``reps``."""
    import trimesh

    from orgdata.compose import compose
    from orgdata.geometry.camera import Camera
    from orgdata.geometry.labels import view_labels
    from orgdata.geometry.normalize import YUP_TO_ZUP, apply_transform, ground_normalisation
    from orgdata.geometry.tracer import Tracer
    from orgdata.shadow import Light, ShadowInput

    m = trimesh.load(asset_path("spot.obj"), force="mesh")
    tris = apply_transform(m.triangles, YUP_TO_ZUP)
    tris = apply_transform(tris, ground_normalisation(tris))
    cam = Camera.look_at(512, 512, 45, (1.4, -1.9, 0.9), (0, 0, 0.4))
    tr = Tracer(tris).trace(cam)
    lab = view_labels(tr, cam)
    rgba = np.zeros((512, 512, 4), np.uint8)
    rgba[tr.mask] = (170, 140, 120, 255)
    obj = ShadowInput(rgba, cam, lab["ph_front"], lab["ph_back"], tr.mask, source="spot")
    out = []
    for (W, H), frac in (((640, 480), 0.45), ((1280, 960), 0.45), ((1920, 1080), 0.6)):
        bg = Camera.from_angles(W, H, 55, cam.pitch_deg - 15, 0, 0, (0, 0, cam.position[2]))
        photo = np.full((H, W, 3), 128, np.uint8)
        runs = []
        for _ in range(reps):
            t0 = time.perf_counter()
            res = compose(obj, photo, bg, (W / 2, 0.75 * H), height_px=frac * H,
                          light=Light(100, 40))
            runs.append((time.perf_counter() - t0, res.seconds, float(res.render.alpha.sum())))
        k = int(np.argsort([r[0] for r in runs])[len(runs) // 2])
        total, sec, px = runs[k]
        out.append([f"{W}×{H}", int(frac * H), int(px), round(sec["slab"], 3),
                    round(sec["placement"], 3), round(sec["render"], 3), round(sec["shadow"], 3),
                    round(total, 3)])
    return out


def new_report(args) -> Report:
    """Made when the run starts, so the report records the start time and the load then."""
    return Report("compose", "Composition into another perspective vs Blender (`orgdata compose`)",
                 description=(
                     "Each mesh (tests/assets plus procedural composite shapes) is imported and "
                     "normalised by `BlenderSession.load_object`; one view of it (camera from "
                     f"`sample_view`: vfov 40–50°, elevation 8–14°, roll ±3°, {args.size}² ) is rendered "
                     "with Cycles as the object's photo and its ground-truth labels are traced from "
                     "Blender's own triangles. Background cameras "
                     f"({BG_SIZE[0]}×{BG_SIZE[1]}, vfov {args.bg_vfov:g}°, roll 0, at the object camera's "
                     "height) look further down than the object's by the pitch change. compose puts the "
                     f"object's foot at a fixed pixel (70 % down the image), {args.height_frac:.0%} of "
                     "the image tall, with a sun to the side (azimuth 60–120° left or right of the "
                     "heading, elevation 35–50°). The reference is Blender (Cycles, "
                     f"{args.samples} samples) rendering the true mesh placed by the same similarity: "
                     "the background camera is moved into the object's frame by its inverse "
                     "(`Placement.camera_in_object_frame`) and the sun direction turned with it; the "
                     "reference silhouette is its alpha > 0.5, the reference shadow Cycles' shadow "
                     "catcher (`orgdata/blender/shadow_catcher.py`). Silhouette IoU: (a) compose from "
                     "the ground-truth labels and the row's camera, (a') compose from the fields "
                     "only (camera recovered from latitude/up), (b) a direct paste of the object's "
                     "photo scaled to the reference's mask height (favourable to the paste), its "
                     "projected contact centre at the foot pixel. Shadow IoU: compose's hard sun "
                     "shadow vs the catcher, on ground pixels outside both object masks."))


def report(rep: Report, rows, args, figure_path, seconds, timing_rows=None):
    objs = sorted({r["object"] for r in rows}, key=lambda o: [r["object"] for r in rows].index(o))
    by_dp = {dp: [r for r in rows if r["pitch_change"] == dp] for dp in PITCH_CHANGES}
    by_dp = {dp: rs for dp, rs in by_dp.items() if rs}
    mean = lambda rs, k: float(np.mean([r[k] for r in rs]))  # noqa: E731
    rep.table("Silhouette IoU with Blender's render of the true mesh, per pitch change (mean over meshes)",
              ["pitch change", "meshes", "(a) compose", "(a') compose, fields only", "(b) direct paste",
               "compose ahead of paste", "shadow IoU", "texture seen by the object's camera"],
              [[f"{dp}°", len(rs), mean(rs, "iou_compose"), mean(rs, "iou_fields"), mean(rs, "iou_paste"),
                f"{sum(r['iou_compose'] > r['iou_paste'] for r in rs)}/{len(rs)}", mean(rs, "iou_shadow"),
                mean(rs, "coverage")] for dp, rs in by_dp.items()])
    rep.table("Per mesh and pitch change",
              ["mesh", "pitch change", "object pitch", "background pitch", "reference px",
               "(a) compose", "(a') fields only", "(b) paste", "shadow px", "shadow IoU", "coverage",
               "compose s", "Blender s"],
              [[r["object"], r["pitch_change"], round(r["object_pitch"], 1), round(r["bg_pitch"], 1),
                r["ref_px"], r["iou_compose"], r["iou_fields"], r["iou_paste"], r["shadow_px"],
                r["iou_shadow"], r["coverage"], r["t_compose"], r["t_blender"]] for r in rows])
    low = [r for r in rows if r["pitch_change"] <= 20]
    a_low = mean(low, "iou_compose") if low else float("nan")
    rep.summary("compose silhouette IoU vs Blender, pitch change ≤ 20° (mean)", "≥ 0.85",
                f"{a_low:.3f} over {len(low)} views", met=a_low >= 0.85)
    ahead = {dp: mean(rs, "iou_compose") > mean(rs, "iou_paste") for dp, rs in by_dp.items() if dp > 0}
    rep.summary("compose ahead of a direct paste at every pitch change > 0° (mean IoU)",
                "ahead at 10°, 20°, 30°",
                ", ".join(f"{dp}°: {mean(by_dp[dp], 'iou_compose'):.3f} vs {mean(by_dp[dp], 'iou_paste'):.3f}"
                          for dp in ahead), met=bool(ahead) and all(ahead.values()))
    sh = mean(rows, "iou_shadow")
    rep.summary("shadow IoU vs Blender's shadow catcher (mean)", "≥ 0.8",
                f"{sh:.3f} over {len(rows)} views (lowest {min(r['iou_shadow'] for r in rows):.3f})",
                met=sh >= 0.8)
    worst = min(rows, key=lambda r: r["iou_compose"])
    per_obj_low = {o: np.mean([r["iou_compose"] for r in low if r["object"] == o]) for o in objs}
    rep.text(f"{len(objs)} meshes × {len(by_dp)} pitch changes. compose's mean silhouette IoU is "
             + ", ".join(f"{mean(rs, 'iou_compose'):.3f} at {dp}°" for dp, rs in by_dp.items())
             + "; the direct paste's "
             + ", ".join(f"{mean(rs, 'iou_paste'):.3f}" for rs in by_dp.values())
             + f". The lowest view is {worst['object']} at {worst['pitch_change']}° "
             f"({worst['iou_compose']:.3f}); per mesh at ≤ 20° the lowest mean is "
             f"{min(per_obj_low, key=per_obj_low.get)} ({min(per_obj_low.values()):.3f}). From the "
             f"fields only (recovered camera) the mean is {mean(rows, 'iou_fields'):.3f} against "
             f"{mean(rows, 'iou_compose'):.3f} with the row's camera. The share of the composite's "
             f"texture seen by the object's camera falls from {mean(list(by_dp.values())[0], 'coverage'):.2f} "
             f"to {mean(list(by_dp.values())[-1], 'coverage'):.2f} as the pitch change grows (the "
             "rest, mostly the top the object's camera never saw, is filled from the nearest seen "
             "texel). compose takes "
             f"{np.median([r['t_compose'] for r in rows]):.2f} s per view (median, "
             f"{BG_SIZE[0]}×{BG_SIZE[1]}, {args.supersample}² sub-rays, with the shadow); the whole "
             f"benchmark ran {seconds / 60:.1f} min.")
    if timing_rows:
        rep.table("Time per compose (spot, 512² object photo with traced labels, hard sun; "
                  "median of 3, wall seconds on this loaded machine)",
                  ["background", "height px", "object px", "slab s", "placement s", "render s",
                   "shadow s", "total s"], timing_rows,
                  note="render: 3×3 sub-rays per pixel of the object's image box (Embree), an "
                       "occlusion ray per hit and the texture look-up; shadow: one ray per ground "
                       "pixel of the shadow's image box.")
    if figure_path is not None:
        rep.image(figure_path, "direct paste vs orgdata compose vs Blender (true mesh + shadow "
                               f"catcher) at a {args.figure_pitch}° pitch change")
    rep.write()


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=256, help="the object's photo, pixels per side")
    ap.add_argument("--bg-vfov", type=float, default=50.0)
    ap.add_argument("--height-frac", type=float, default=0.42, help="--height-px as a share of the background")
    ap.add_argument("--samples", type=int, default=16, help="Cycles samples")
    ap.add_argument("--supersample", type=int, default=3)
    ap.add_argument("--procedural", type=int, default=2, help="procedural composite shapes")
    ap.add_argument("--limit", type=int, default=0)
    ap.add_argument("--figure", nargs="*", default=["spot", "Fox", "BoxTextured", "shape_0001"])
    ap.add_argument("--figure-pitch", type=int, default=30)
    ap.add_argument("--figure-path", default=str(ROOT / "docs" / "compose.png"))
    ap.add_argument("--no-write", action="store_true", help="print only (no JSON, no figure)")
    args = ap.parse_args()
    t0 = time.perf_counter()
    rep = new_report(args)
    rows, figure = run(args)
    fig_path = None
    if figure and not args.no_write:
        fig_path = Path(args.figure_path)
        draw_figure(figure, fig_path)
        print(f"figure: {fig_path}")
    tim = timing()
    for r in tim:
        print("timing", r)
    if not args.no_write:
        report(rep, rows, args, fig_path, time.perf_counter() - t0, tim)


if __name__ == "__main__":
    main()
