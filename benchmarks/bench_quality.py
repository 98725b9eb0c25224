"""Cycles quality vs speed: PSNR/SSIM against a 1024-spp reference and time per view, side by side.

For each asset (textured and untextured meshes from tests/assets plus a procedural shape) one
512² view is drawn with the paper spec's camera ranges and the new lighting (an environment map
from Blender's 8 CC0 HDRIs plus 0–3 random lights, see ``LIGHTS``). Every setting renders that
exact scene in one warm Blender session, one after the other per asset, so all settings see the
same load. The reference (1024 spp, no denoise, no adaptive sampling, 12 bounces) is rendered
once and cached under ``bench-out/quality/ref/`` (keyed by asset, scene and Blender version);
later runs reuse it.

Settings: the spp × denoise grid (no denoise, OIDN with the FAST prefilter, and today's
ACCURATE prefilter at 32 and 128 spp), then one factor at a time around a base (32 spp + OIDN,
FAST prefilter): prefilter NONE, OIDN quality BALANCED/FAST, adaptive sampling, bounce limits,
light tree off, caustics off, and the cost of contact shadows (the shadow-catcher render).

Metrics, over the object's pixels (reference or test alpha > 0), on premultiplied colour in
[0, 1]: PSNR, and SSIM (Gaussian window σ = 1.5, Wang et al. 2004) averaged over those pixels.
Environment light is noisy: the 1024-spp reference is itself only ~40–46 dB from converged on
these scenes, which caps any PSNR measured against it. Its noise is estimated per asset from the
plain 128-spp render (both unbiased means: MSE = σ²/n + σ²/N) and subtracted from every MSE:
"PSNR vs converged", the number the choice uses. (``--speed``, issue 27's study, measures it
without that model: two independent references, see ``REF_SEED_B``; and develops every render
with the paper spec's exposure rule, references and candidates with one light factor, see
``fixed_exposure``.)
Time: wall seconds of ``render_view`` (render + PNG/EXR I/O) and the process CPU seconds it
used (all Cycles/OIDN threads). This machine is shared, so wall time swings with other work;
CPU seconds do not, and the speed-up against today's setting is computed from them (a render
that uses every core for its whole duration has wall = CPU / cores). images/min = 60 / wall.

First, where OIDN's time goes: denoise on/off at 1 spp (render cost ~0), prefilter and quality
modes, guiding passes, denoising_use_gpu on a CPU-only machine, and without persistent data (a
fresh denoiser per render), each repeated.

    .venv/bin/python benchmarks/bench_quality.py [--size 512] [--assets N] [--ref-spp 1024] [--quick]

Writes docs/benchmarks/quality.json and docs/quality_curve.png.
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import hashlib
import json
import os
import re
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from _report import Report, asset_path  # noqa: E402

from orgdata.spec import LightSpec, RenderSettings, load_spec  # noqa: E402

ASSETS = ["spot.obj", "Fox.glb", "BoxTextured.glb", "alien.glb", "penguin.obj", "hand_lowres.obj"]
TEXTURED = {"spot.obj", "Fox.glb", "BoxTextured.glb", "alien.glb", "CesiumMan.usdz"}
#: The lighting the benchmark renders with (the paper spec's new [lights]).
LIGHTS = LightSpec(count=(0, 3), world="hdri", hdri_strength=(0.6, 1.4))
BASE = dict(samples=32, denoise=True, denoise_prefilter="FAST", denoise_quality="HIGH",
            adaptive_threshold=0.0, max_bounces=6, light_tree=True, caustics=True)
TODAY = dict(samples=128, denoise=True, denoise_prefilter="ACCURATE", denoise_quality="HIGH",
             adaptive_threshold=0.0, max_bounces=6, light_tree=True, caustics=True)
#: The reference is a border render of the object's rectangle: the same pixels as the whole frame
#: without the denoiser (tests/test_blender.py::test_crop_to_object_renders_the_same_object_pixels).
REF = dict(samples=1024, denoise=False, adaptive_threshold=0.0, max_bounces=12, light_tree=True,
           caustics=True, crop_to_object=True)
GOAL_PSNR = 40.0
GOAL_SPEEDUP = 3.0
#: ``--speed``: the second reference's seed (rendered by ``--refs-only``): the first one's own
#: noise is half the mean squared difference of the two (no model of how noise falls with
#: samples). Without it, the 128-spp render's (seed ``NOISE_SEED``): MSE · n / (N + n), which
#: assumes the variance falls as 1/n.
REF_SEED_B = 1
NOISE_SEED = 1
#: ``--speed``: the candidates' seed, independent of both references' samples (the session's
#: seed 0 shares its first samples with reference A, whose noise then partly cancels).
CANDIDATE_SEED = 2
#: The exposure rule every render is developed with (and the reference, whose key includes it):
#: the paper spec's [exposure], what a user's rows get; None (``--no-exposure``): undeveloped,
#: the scores before issue 27's floor work.
EXPOSURE = load_spec("paper").exposure


def settings_list(quick: bool) -> list[tuple[str, str, dict]]:
    """(group, label, RenderSettings overrides); the first is today's paper setting."""
    out = [("today", "128 spp + OIDN (ACCURATE) = paper today", TODAY)]
    spps = (16, 32, 64) if quick else (16, 32, 64, 128)
    for spp in spps:
        out.append(("grid", f"{spp} spp, no denoise", {**BASE, "samples": spp, "denoise": False}))
        out.append(("grid", f"{spp} spp + OIDN (FAST)", {**BASE, "samples": spp}))
    out.append(("grid", "32 spp + OIDN (ACCURATE)", {**BASE, "denoise_prefilter": "ACCURATE"}))
    oat = [
        ("32 spp + OIDN (prefilter NONE)", {"denoise_prefilter": "NONE"}),
        ("32 spp + OIDN (FAST), quality BALANCED", {"denoise_quality": "BALANCED"}),
        ("32 spp + OIDN (FAST), quality FAST", {"denoise_quality": "FAST"}),
        ("≤64 spp adaptive 0.05 + OIDN (FAST)", {"samples": 64, "adaptive_threshold": 0.05}),
        ("≤128 spp adaptive 0.1, no denoise", {"samples": 128, "adaptive_threshold": 0.1, "denoise": False}),
        ("32 spp + OIDN (FAST), 2 bounces", {"max_bounces": 2}),
        ("32 spp + OIDN (FAST), 12 bounces", {"max_bounces": 12}),
        ("32 spp + OIDN (FAST), light tree off", {"light_tree": False}),
        ("32 spp + OIDN (FAST), caustics off", {"caustics": False}),
        ("32 spp + OIDN (FAST) + contact shadows", {"contact_shadows": True}),
    ]
    if quick:
        oat = oat[:1] + oat[3:4] + oat[-1:]
    out += [("one factor", lab, {**BASE, **kw}) for lab, kw in oat]
    return out


# --- image metrics ------------------------------------------------------------------------
def premultiplied(rgba: np.ndarray) -> np.ndarray:
    x = rgba.astype(np.float64) / 255.0
    return x[..., :3] * x[..., 3:4]


def object_pixels(ref: np.ndarray, test: np.ndarray) -> np.ndarray:
    return (ref[..., 3] > 0) | (test[..., 3] > 0)


def psnr(ref: np.ndarray, test: np.ndarray) -> float:
    m = object_pixels(ref, test)
    mse = float(((premultiplied(ref) - premultiplied(test))[m] ** 2).mean())
    return float("inf") if mse == 0 else 10.0 * np.log10(1.0 / mse)


def ssim(ref: np.ndarray, test: np.ndarray, sigma: float = 1.5) -> float:
    """Mean SSIM over the object's pixels (per channel, then averaged), Gaussian window."""
    from scipy.ndimage import gaussian_filter

    c1, c2 = 0.01 ** 2, 0.03 ** 2
    a, b = premultiplied(ref), premultiplied(test)
    m = object_pixels(ref, test)
    vals = []
    for ch in range(3):
        x, y = a[..., ch], b[..., ch]
        g = lambda z: gaussian_filter(z, sigma, truncate=3.5)  # noqa: E731
        mx, my = g(x), g(y)
        sxx, syy, sxy = g(x * x) - mx * mx, g(y * y) - my * my, g(x * y) - mx * my
        s = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sxx + syy + c2))
        vals.append(s[m].mean())
    return float(np.mean(vals))


# --- scenes -------------------------------------------------------------------------------
@dataclasses.dataclass
class Scene:
    name: str
    path: Path
    camera: object
    lights: list
    world: object  # WorldSample
    textured: bool
    desc: dict | None = None  # camera, lights and world as drawn (the reference's cache key)


def _cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


@contextlib.contextmanager
def cycles_seed(seed: int):
    """Render with Cycles seed ``seed`` inside the block (the session renders with seed 0): the
    second reference, independent of the first and of the candidates."""
    from orgdata.blender import rendering

    orig = rendering._setup_sampling

    def seeded(c, settings, env):
        orig(c, settings, env)
        c.seed = seed

    rendering._setup_sampling = seeded
    try:
        yield
    finally:
        rendering._setup_sampling = orig


@contextlib.contextmanager
def fixed_exposure(gain: float | None):
    """Inside the block the exposure rule develops every render with the light factor ``gain``
    (None: the rule's own factor, as in a user's rows); the factor the rule itself chose for the
    last render is in ``fixed_exposure.own``. The rule reads the render's brightest 2 % (its
    clipping limit), which noise moves: the raw 1024-spp reference gets another factor than a
    denoised render of the same scene (hand: 0.307 against 0.32), a brightness difference of the
    whole object that would swamp the noise this study measures. So references and candidates
    are developed alike, with the first reference's factor, and each candidate's own factor is
    reported next to its score."""
    from orgdata.blender import rendering

    orig = rendering.exposure_gain

    def gain_of(combined, exposure):
        fixed_exposure.own = orig(combined, exposure)
        return fixed_exposure.own if gain is None else float(gain)

    rendering.exposure_gain = gain_of
    try:
        yield
    finally:
        rendering.exposure_gain = orig


fixed_exposure.own = float("nan")


def timed_render(session, sc: Scene, st: RenderSettings, hdri):
    t0, c0 = time.perf_counter(), _cpu()
    out = session.render_view(sc.camera, sc.lights, sc.world.strength, st, hdri=hdri, exposure=EXPOSURE)
    return out, time.perf_counter() - t0, _cpu() - c0


def make_scenes(tmp: Path, n_assets: int, size: int) -> list[tuple[str, Path, bool]]:
    from orgdata.geometry.shapes import write_procedural_assets

    items = [(a, asset_path(a), a in TEXTURED) for a in ASSETS[: max(0, n_assets - 1)]]
    proc = write_procedural_assets(tmp / "procedural", 1, seed=3)[0]
    items.append(("procedural composite", proc, False))
    return items


def ref_key(name: str, path: Path, sc_desc: dict, size: int, spp: int, blender: str, exposure=None) -> str:
    """The reference's cache key; ``exposure`` (an ExposureSpec or None) only enters it when set,
    so the undeveloped references keep their keys."""
    h = hashlib.sha256()
    h.update(path.read_bytes())
    key = {"name": name, "scene": sc_desc, "size": size, "spp": spp, "ref": REF, "blender": blender}
    if exposure is not None:
        key["exposure"] = dataclasses.asdict(exposure)
    h.update(json.dumps(key, sort_keys=True, default=str).encode())
    return h.hexdigest()[:16]


# --- where OIDN's time goes ----------------------------------------------------------------
def median_row(session, sc: Scene, st: RenderSettings, hdri, repeats: int, label: str) -> list:
    """``[label, median wall s, median CPU s]`` of ``repeats`` renders of one setting."""
    walls, cpus = zip(*(timed_render(session, sc, st, hdri)[1:] for _ in range(repeats)))
    row = [label, float(np.median(walls)), float(np.median(cpus))]
    print(f"  {label}: wall {row[1]:.2f} s, CPU {row[2]:.2f} s", flush=True)
    return row


def oidn_breakdown(session, sc: Scene, hdri, repeats: int) -> list[list]:
    base = RenderSettings(**{**BASE, "samples": 1, "denoise": False, "device": "cpu"})
    cases = [
        ("1 spp, no denoise", {}, True),
        ("1 spp + OIDN, prefilter ACCURATE, quality HIGH (paper today)",
         {"denoise": True, "denoise_prefilter": "ACCURATE"}, True),
        ("1 spp + OIDN, prefilter FAST, quality HIGH", {"denoise": True, "denoise_prefilter": "FAST"}, True),
        ("1 spp + OIDN, prefilter NONE, quality HIGH", {"denoise": True, "denoise_prefilter": "NONE"}, True),
        ("1 spp + OIDN, prefilter FAST, quality BALANCED",
         {"denoise": True, "denoise_prefilter": "FAST", "denoise_quality": "BALANCED"}, True),
        ("1 spp + OIDN, prefilter FAST, quality FAST",
         {"denoise": True, "denoise_prefilter": "FAST", "denoise_quality": "FAST"}, True),
        ("1 spp + OIDN ACCURATE, no persistent data (new denoiser per render)",
         {"denoise": True, "denoise_prefilter": "ACCURATE"}, False),
        ("1 spp + OIDN FAST, no persistent data", {"denoise": True, "denoise_prefilter": "FAST"}, False),
    ]
    rows = []
    for label, kw, persistent in cases:
        st = dataclasses.replace(base, **kw)
        session.use_persistent_data = persistent
        rows.append(median_row(session, sc, st, hdri, repeats, label))
    session.use_persistent_data = True
    # The denoise cost: each row minus the no-denoise row.
    off_w, off_c = rows[0][1], rows[0][2]
    return [[lab, w, c, w - off_w, c - off_c] for lab, w, c in rows]


def _extra_passes_cost(session, sc: Scene, hdri, repeats: int) -> list[list]:
    """Guiding passes and denoising_use_gpu (the session sets RGB_ALBEDO_NORMAL and use_gpu
    only with a GPU: measured here through a render_pre handler that overrides them)."""
    import bpy

    override = {}

    def hook(scene, *_):
        for k, v in override.items():
            setattr(scene.cycles, k, v)

    bpy.app.handlers.render_pre.append(hook)
    base = RenderSettings(**{**BASE, "samples": 1, "denoise": True, "denoise_prefilter": "NONE", "device": "cpu"})
    rows = []
    try:
        for label, kw in [("guiding passes RGB only (prefilter NONE)", {"denoising_input_passes": "RGB"}),
                          ("guiding passes RGB + albedo (prefilter NONE)", {"denoising_input_passes": "RGB_ALBEDO"}),
                          ("guiding passes RGB + albedo + normal (prefilter NONE)", {}),
                          ("prefilter ACCURATE, denoising_use_gpu = True on a CPU-only machine",
                           {"denoising_use_gpu": True, "denoising_prefilter": "ACCURATE"})]:
            override.clear()
            override.update(kw)
            rows.append(median_row(session, sc, base, hdri, repeats, label))
    finally:
        bpy.app.handlers.render_pre.remove(hook)
    return rows


# --- figure -------------------------------------------------------------------------------
def plot(results: list[dict], today_cpu: float, out: Path, chosen: str | None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8.2, 5.2))
    series = {"no denoise": [], "OIDN (FAST)": []}
    for r in results:
        if r["group"] == "grid":
            key = "no denoise" if "no denoise" in r["label"] else ("OIDN (FAST)" if "FAST" in r["label"] else None)
            if key:
                series[key].append((today_cpu / r["cpu_s"], r["psnr_true_min"], r["label"].split(" ")[0]))
    for key, pts in series.items():
        pts.sort()
        if pts:
            x, y, lab = zip(*pts)
            ax.plot(x, y, "o-", label=f"spp × {key}")
            for xi, yi, li in pts:
                ax.annotate(f"{li} spp", (xi, yi), textcoords="offset points", xytext=(4, 4), fontsize=7)
    for r in results:
        if r["group"] == "one factor" or "ACCURATE" in r["label"]:
            mk = "s" if r["group"] == "one factor" else "^"
            ax.plot(today_cpu / r["cpu_s"], r["psnr_true_min"], mk, color="0.45", ms=5)
            ax.annotate(r["label"].replace("32 spp + OIDN (FAST), ", ""), (today_cpu / r["cpu_s"], r["psnr_true_min"]),
                        textcoords="offset points", xytext=(4, -9), fontsize=6, color="0.35")
        if r["label"] == chosen:
            ax.plot(today_cpu / r["cpu_s"], r["psnr_true_min"], "*", color="crimson", ms=16, zorder=5,
                    label=f"paper spec default: {chosen}")
    ax.axhline(GOAL_PSNR, color="crimson", lw=0.8, ls="--")
    ax.axvline(GOAL_SPEEDUP, color="crimson", lw=0.8, ls="--")
    ax.set_xscale("log")
    ax.set_xlabel("speed-up over today's paper setting (CPU seconds per view, log scale)")
    ax.set_ylabel("object PSNR vs the converged image, worst asset (dB)")
    ax.set_title("Cycles quality vs speed, 512², one view per asset", fontsize=10)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8, loc="lower left")
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


def reference(session, sc: Scene, hdri, size: int, out: Path, ref_spp: int, seed: int = 0, render: bool = True):
    """The scene's ``ref_spp`` reference rendered with Cycles seed ``seed``, cached under
    ``out/ref`` (the key has the seed only when it is not 0, so the seed-0 references keep theirs):
    ``(RGBA, render wall s, cached)``; ``render=False``: ``(None, nan, False)`` when it is not
    cached. With ``EXPOSURE`` the undeveloped image of the same render is cached too, under the
    key of a run without it."""
    from PIL import Image

    name, path, desc = sc.name, sc.path, sc.desc
    if seed:
        desc = {**desc, "seed": seed}
    ref_png = out / "ref" / f"{ref_key(name, path, desc, size, ref_spp, session.blender_version, EXPOSURE)}.png"
    if ref_png.exists():
        ref = np.asarray(Image.open(ref_png).convert("RGBA"))
        return ref, json.loads(ref_png.with_suffix(".json").read_text())["wall_s"], True
    st = RenderSettings(**{**REF, "samples": ref_spp, "device": "cpu"})
    gain = None
    if seed and EXPOSURE is not None:  # developed with reference A's factor (fixed_exposure)
        gain = reference_gain(session, sc, size, out, ref_spp)
        desc["gain"] = gain
        ref_png = out / "ref" / f"{ref_key(name, path, desc, size, ref_spp, session.blender_version, EXPOSURE)}.png"
        if ref_png.exists():
            ref = np.asarray(Image.open(ref_png).convert("RGBA"))
            return ref, json.loads(ref_png.with_suffix(".json").read_text())["wall_s"], True
    if not render:
        return None, float("nan"), False
    with cycles_seed(seed), fixed_exposure(gain):
        o, ref_s, _ = timed_render(session, sc, st, hdri)
    Image.fromarray(o.rgba).save(ref_png)
    ref_png.with_suffix(".json").write_text(json.dumps({"asset": name, "wall_s": ref_s,
                                                        "exposure_scale": o.exposure_scale, **desc}))
    if EXPOSURE is not None:  # the same render undeveloped: the --no-exposure run's reference, free
        import bpy

        plain = {k: v for k, v in desc.items() if k != "gain"}
        raw_png = out / "ref" / f"{ref_key(name, path, plain, size, ref_spp, session.blender_version)}.png"
        bpy.context.scene.view_settings.exposure = 0.0
        bpy.data.images["Render Result"].save_render(str(raw_png), scene=bpy.context.scene)
        raw_png.with_suffix(".json").write_text(json.dumps({"asset": name, "wall_s": ref_s, **plain}))
    return o.rgba, ref_s, False


def reference_gain(session, sc: Scene, size: int, out: Path, ref_spp: int) -> float:
    """The exposure factor the rule gave reference A (seed 0) of the scene (rendered first)."""
    key = ref_key(sc.name, sc.path, sc.desc, size, ref_spp, session.blender_version, EXPOSURE)
    return float(json.loads((out / "ref" / f"{key}.json").read_text())["exposure_scale"])


def load_scene(session, name, path, textured, size, maps, out: Path, ref_spp: int):
    """Load an asset, draw its view (paper camera, ``LIGHTS``) and get its reference (cached
    under ``out/ref``): ``(Scene, hdri, reference RGBA, assets-table row)``."""
    from PIL import Image

    from orgdata.blender.world import resolve_hdri
    from orgdata.geometry.sampler import sample_lights, sample_view, sample_world
    from orgdata.geometry.tracer import bounding_sphere

    lo = session.load_object(path)
    centre, radius = bounding_sphere(lo.triangles)  # the sphere the sampler frames (no Embree scene)
    sv = sample_view(load_spec("paper").camera, size, size, 0, name, 0, centre, radius)
    lights, _ = sample_lights(LIGHTS, 0, name, 0, centre, radius)
    ws = sample_world(LIGHTS, 0, name, 0, maps)
    sc = Scene(name, path, sv.camera, lights, ws, textured)
    hdri = (resolve_hdri(ws.hdri, ""), ws.rotation_deg)
    desc = {"camera": [sv.vfov_deg, sv.elevation_deg, sv.roll_deg, sv.yaw_deg, sv.fill],
            "lights": [l.__dict__ for l in lights], "world": ws.record()}
    sc.desc = desc
    ref, ref_s, cached = reference(session, sc, hdri, size, out, ref_spp)
    info = [name, "yes" if textured else "no", len(lo.triangles), ws.hdri, len(lights),
            f"{ref_s:.0f} s" + (" (cached)" if cached else "")]
    return sc, hdri, ref, info


def importance_sweep(session, items, maps, out: Path, size: int, ref_spp: int) -> None:
    """The environment light's sampling: Cycles' world importance map at 512 px (this session's
    default, cheap to rebuild per view) vs AUTOMATIC (1024 for the 1K maps), with the light
    tree on and off, at the candidate settings. Writes docs/benchmarks/quality_importance.json."""
    from orgdata.blender import world as world_mod

    cands = [("32 spp + OIDN (FAST)", BASE), ("32 spp + OIDN (NONE)", {**BASE, "denoise_prefilter": "NONE"}),
             ("64 spp + OIDN (FAST)", {**BASE, "samples": 64}), ("128 spp + OIDN (FAST)", {**BASE, "samples": 128})]
    variants = [(px, tree) for px in (world_mod.IMPORTANCE_MAP_PX, 0) for tree in (True, False)]
    rows, t0 = [], time.perf_counter()
    for name, path, textured in items:
        sc, hdri, ref, info = load_scene(session, name, path, textured, size, maps, out, ref_spp)
        world_mod.IMPORTANCE_MAP_PX = variants[0][0]
        raw = RenderSettings(**{**BASE, "samples": 128, "denoise": False, "device": "cpu"})
        o, _, _ = timed_render(session, sc, raw, hdri)
        floor = 10 ** (-psnr(ref, o.rgba) / 10) * 128 / (ref_spp + 128)
        for px, tree in variants:
            world_mod.IMPORTANCE_MAP_PX = px
            for label, kw in cands:
                st = RenderSettings(**{**kw, "light_tree": tree, "device": "cpu"})
                o, w, c = timed_render(session, sc, st, hdri)
                p = psnr(ref, o.rgba)
                pt = 10 * np.log10(1 / max(10 ** (-p / 10) - floor, 1e-12))
                rows.append([name, info[3], info[4], label, px or "AUTOMATIC", "on" if tree else "off", c, w, p, pt])
                print(f"   {name} {label} map {px or 'AUTO'} tree {tree}: {c:.2f} CPU s, {p:.2f} / {pt:.2f} dB", flush=True)
    world_mod.IMPORTANCE_MAP_PX = variants[0][0]
    rep = Report("quality_importance", f"Environment-light sampling: importance map and light tree ({size}²)",
                 description=importance_sweep.__doc__.split("\n\n")[0].replace("\n", " "))
    rep.table("Per asset and setting", ["asset", "environment map", "lights", "setting", "importance map px",
                                        "light tree", "CPU s", "wall s", "PSNR vs reference dB",
                                        "PSNR vs converged dB"], rows)
    agg = []
    for px, tree in variants:
        for label, _ in cands:
            sel = [r for r in rows if r[3] == label and r[4] == (px or "AUTOMATIC") and r[5] == ("on" if tree else "off")]
            agg.append([label, px or "AUTOMATIC", "on" if tree else "off", float(np.mean([r[6] for r in sel])),
                        float(min(r[9] for r in sel))])
    rep.table("Summary (mean CPU s, worst asset)", ["setting", "importance map px", "light tree", "CPU s/view",
                                                    "PSNR vs converged, min dB"], agg)
    rep.text(f"{len(items)} assets; run time {time.perf_counter() - t0:.0f} s, load average at the end "
             f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs.")
    rep.figures["rows"] = rows
    rep.write()


#: Issue 27: the paper spec's setting before it (32 spp + OIDN, prefilter NONE, whole frame,
#: contact shadows at half size) and the candidates, measured side by side by ``--speed``.
PAPER_BEFORE = dict(samples=32, denoise=True, denoise_prefilter="NONE", denoise_quality="HIGH",
                    adaptive_threshold=0.0, max_bounces=6, light_tree=True, caustics=True, crop_to_object=False)
PAPER_NOW = {**PAPER_BEFORE, "crop_to_object": True}
SPEED_CANDIDATES = [
    ("32 spp + OIDN (NONE), cropped", PAPER_NOW),
    ("48 spp + OIDN (NONE), cropped", {**PAPER_NOW, "samples": 48}),
    ("48 spp + OIDN (NONE), cropped, light tree off", {**PAPER_NOW, "samples": 48, "light_tree": False}),
    ("64 spp + OIDN (NONE), cropped", {**PAPER_NOW, "samples": 64}),
    ("64 spp + OIDN (NONE), cropped, light tree off", {**PAPER_NOW, "samples": 64, "light_tree": False}),
    # the error of thin parts is on their rim (sword: 99 % of the squared error): adaptive
    # sampling spends samples there
    ("≤256 spp adaptive 0.02 + OIDN (NONE), cropped", {**PAPER_NOW, "samples": 256, "adaptive_threshold": 0.02}),
    ("≤256 spp adaptive 0.02 + OIDN (NONE), cropped, light tree off",
     {**PAPER_NOW, "samples": 256, "adaptive_threshold": 0.02, "light_tree": False}),
    # the rim's error is the alpha's sampling noise: the exact coverage (orgdata.geometry.coverage)
    ("32 spp + OIDN (NONE), cropped, exact rim alpha", {**PAPER_NOW, "exact_rim_alpha": True}),
    ("28 spp + OIDN (NONE), cropped, exact rim alpha", {**PAPER_NOW, "samples": 28, "exact_rim_alpha": True}),
    ("24 spp + OIDN (NONE), cropped, exact rim alpha", {**PAPER_NOW, "samples": 24, "exact_rim_alpha": True}),
    ("48 spp + OIDN (NONE), cropped, exact rim alpha", {**PAPER_NOW, "samples": 48, "exact_rim_alpha": True}),
    ("32 spp + OIDN (NONE), cropped, exact rim alpha, light tree off",
     {**PAPER_NOW, "exact_rim_alpha": True, "light_tree": False}),
    ("24 spp + OIDN (NONE), cropped, exact rim alpha, light tree off",
     {**PAPER_NOW, "samples": 24, "exact_rim_alpha": True, "light_tree": False}),
    # the floor (issue 27): inside the object, half the hand's error at 32 spp is the denoiser's
    # bias (the same across seeds), which falls with samples; spend them where the noise is
    ("≤48 spp adaptive 0.02, min 16 + OIDN (NONE), cropped, exact rim alpha",
     {**PAPER_NOW, "samples": 48, "adaptive_threshold": 0.02, "adaptive_min_samples": 16, "exact_rim_alpha": True}),
    # OIDN HIGH is about a third of the main render's CPU: a cheaper denoiser, more samples
    ("40 spp + OIDN (NONE, BALANCED), cropped, exact rim alpha",
     {**PAPER_NOW, "samples": 40, "denoise_quality": "BALANCED", "exact_rim_alpha": True}),
    ("32 spp + OIDN (NONE), cropped, exact rim alpha, direct clamp 4",
     {**PAPER_NOW, "exact_rim_alpha": True, "sample_clamp_direct": 4.0}),
    # one factor at a time against fireflies and for the light's sampling
    ("32 spp + OIDN (NONE), cropped, exact rim alpha, indirect clamp 3",
     {**PAPER_NOW, "exact_rim_alpha": True, "sample_clamp_indirect": 3.0}),
    ("32 spp + OIDN (NONE), cropped, exact rim alpha, caustics off",
     {**PAPER_NOW, "exact_rim_alpha": True, "caustics": False}),
    ("32 spp + OIDN (NONE), cropped, exact rim alpha, path guiding",
     {**PAPER_NOW, "exact_rim_alpha": True, "path_guiding": True}),
]
#: The paper spec's main render before the floor work (32 spp, cropped, exact rim alpha).
TODAY = "32 spp + OIDN (NONE), cropped, exact rim alpha"
#: (label, shadow_samples, shadow_scale) of the contact-shadow render: before, and candidates.
SHADOW_BEFORE = ("half size, 8 spp, denoised (before)", 8, 0.5)
SHADOW_CANDIDATES = [("quarter size, 8 spp, denoised", 8, 0.25), ("quarter size, 16 spp, denoised", 16, 0.25)]
#: Assets the spec was not tuned on (issue 27): the thin sword and the open hand.
HELD_OUT = ["hand_lowres.obj", "sword.obj", "CesiumMan.usdz"]


def rim_alpha_error(ref: np.ndarray, test: np.ndarray) -> dict:
    """|Δα| against the reference's alpha (both (H, W, 4) uint8) on the rim: the pixels where
    either alpha is fractional (0 < α < 1). ``rim_px``, ``rim_dalpha_mean``, ``rim_dalpha_max``."""
    ra, ta = ref[..., 3] / 255.0, test[..., 3] / 255.0
    rim = ((ra > 0) & (ra < 1)) | ((ta > 0) & (ta < 1))
    d = np.abs(ra - ta)[rim]
    return {"rim_px": int(rim.sum()), "rim_dalpha_mean": float(d.mean()) if d.size else 0.0,
            "rim_dalpha_max": float(d.max()) if d.size else 0.0}


def _matte_agreement(a: np.ndarray, b: np.ndarray) -> dict:
    """How shadow matte ``b`` agrees with ``a`` (both (H, W) in [0, 1]): mean and 99th-percentile
    absolute difference, IoU of the > 0.2 and > 0.5 regions, and the ratio of total shadow."""
    d = np.abs(a - b)
    def iou(t):  # NaN where neither matte reaches t (nothing to compare)
        union = ((a > t) | (b > t)).sum()
        return float(((a > t) & (b > t)).sum() / union) if union else float("nan")

    return {"mean_abs": float(d.mean()), "p99_abs": float(np.quantile(d, 0.99)), "iou_02": iou(0.2),
            "iou_05": iou(0.5), "mass_ratio": float(b.sum() / max(a.sum(), 1e-9))}


def speed_study(session, items, maps, out: Path, size: int, ref_spp: int, candidates=None,
                name: str = "quality_speed", shadows: bool = True, undeveloped=()) -> None:
    """Issue 27, side by side per asset in one warm session: the paper setting before (whole
    frame) vs the candidates (Cycles renders only the object's pixel rectangle, more samples,
    light tree, the exact rim alpha), object PSNR/SSIM against the cached 1024-spp reference and against the
    converged image (the reference's own noise estimated from a plain 128-spp render, as in the
    main study), CPU seconds per render; and the contact-shadow render before (half size, 8 spp)
    vs cheaper ones: CPU seconds and the matte's agreement with the one before; the rim's
    alpha against the reference's (mean and max |Δα| where either is fractional). Writes
    docs/benchmarks/NAME.json (``--report-name``, default quality_speed)."""
    global EXPOSURE
    import bpy

    from orgdata.blender import rendering

    report_name = name  # (the loop below names assets)
    settings = [("before", "32 spp + OIDN (NONE), whole frame (paper before)", PAPER_BEFORE)]
    settings += [("candidate", lab, kw) for lab, kw in SPEED_CANDIDATES if not candidates or lab in candidates]
    rows, shadow_rows, floors, t0 = [], [], [], time.perf_counter()
    for name, path, textured in items:
        sc, hdri, ref_a, info = load_scene(session, name, path, textured, size, maps, out, ref_spp)
        ref = ref_a
        ref_b, _, _ = reference(session, sc, hdri, size, out, ref_spp, REF_SEED_B, render=False)
        raw = RenderSettings(**{**PAPER_BEFORE, "samples": 128, "denoise": False, "crop_to_object": True,
                                "device": "cpu"})
        gain = reference_gain(session, sc, size, out, ref_spp) if EXPOSURE is not None else None
        floor_model = float("nan")
        if ref_b is None:
            with cycles_seed(NOISE_SEED), fixed_exposure(gain):
                o, _, _ = timed_render(session, sc, raw, hdri)
            floor_model = 10 ** (-psnr(ref_a, o.rgba) / 10) * 128 / (ref_spp + 128)
        with fixed_exposure(gain):
            o, _, _ = timed_render(session, sc, raw, hdri)  # the estimate before: seed 0, nested in A's samples
        floor_same = 10 ** (-psnr(ref_a, o.rgba) / 10) * 128 / (ref_spp + 128)
        if ref_b is not None:  # model-free: half the squared difference of two independent references
            m_ab = object_pixels(ref_a, ref_b)
            floor = float(((premultiplied(ref_a) - premultiplied(ref_b))[m_ab] ** 2).mean()) / 2
            method = "two references"
        else:
            floor, method = floor_model, "128-spp model"
        db = lambda mse: float(10 * np.log10(1 / mse)) if mse == mse else float("nan")  # noqa: E731
        print(f"   {name} reference A vs converged: {db(floor):.2f} dB ({method}; the 128-spp model with an "
              f"independent seed {db(floor_model):.2f} dB, with seed 0 as before {db(floor_same):.2f} dB)", flush=True)
        floors.append({"asset": name, "method": method, "reference_psnr_true": db(floor),
                       "model_independent_seed": db(floor_model), "model_seed_0": db(floor_same)})
        alpha0 = None
        for group, label, kw in settings:
            st = RenderSettings(**{**kw, "device": "cpu"})
            with fixed_exposure(gain), cycles_seed(CANDIDATE_SEED):
                o, w, c = timed_render(session, sc, st, hdri)
            own = fixed_exposure.own / gain if gain else 1.0
            p, s = psnr(ref, o.rgba), ssim(ref, o.rgba)
            pt = float(10 * np.log10(1 / max(10 ** (-p / 10) - floor, 1e-12)))
            p_a = psnr(ref_a, o.rgba)  # the measurement before: reference A and the 128-spp estimate
            pt_before = float(10 * np.log10(1 / max(10 ** (-p_a / 10) - floor_same, 1e-12)))
            a = o.rgba[..., 3] > 0
            alpha0 = a if alpha0 is None else alpha0
            iou = float((a & alpha0).sum() / max((a | alpha0).sum(), 1))
            rim = rim_alpha_error(ref, o.rgba)
            rows.append({"asset": name, "held_out": name in HELD_OUT, "group": group, "label": label,
                         "settings": kw, "cpu_s": c, "wall_s": w, "psnr": p, "psnr_true": pt, "ssim": s,
                         "alpha_iou_vs_before": iou, "psnr_true_measured_before": pt_before,
                         "reference_psnr_true": db(floor), "floor_method": method,
                         "exposure_scale": o.exposure_scale, "own_exposure_vs_reference": own, **rim})
            print(f"   {name} {label}: {c:.2f} CPU s, {p:.2f} / {pt:.2f} dB, SSIM {s:.4f}, alpha IoU {iou:.4f}, "
                  f"rim |Δα| mean {rim['rim_dalpha_mean']:.4f} max {rim['rim_dalpha_max']:.3f}, "
                  f"measured before {pt_before:.2f} dB, own exposure factor {own:.3f}× the reference's", flush=True)
        if EXPOSURE is not None and undeveloped:  # how the exposure rule moves the score
            kept, EXPOSURE = EXPOSURE, None
            try:
                ra, _, _ = reference(session, sc, hdri, size, out, ref_spp)
                rb, _, _ = reference(session, sc, hdri, size, out, ref_spp, REF_SEED_B, render=False)
                m_ab = object_pixels(ra, rb) if rb is not None else None
                f0 = float(((premultiplied(ra) - premultiplied(rb))[m_ab] ** 2).mean()) / 2 if rb is not None else 0
                for label in (undeveloped if rb is not None else ()):  # only with the model-free floor
                    kw = next(k for g, lab, k in settings if lab == label)
                    with cycles_seed(CANDIDATE_SEED):
                        o, w, c = timed_render(session, sc, RenderSettings(**{**kw, "device": "cpu"}), hdri)
                    p = psnr(ra, o.rgba)
                    pt = float(10 * np.log10(1 / max(10 ** (-p / 10) - f0, 1e-12)))
                    rows.append({"asset": name, "held_out": name in HELD_OUT, "group": "undeveloped",
                                 "label": label + ", no exposure rule", "settings": kw, "cpu_s": c, "wall_s": w,
                                 "psnr": p, "psnr_true": pt, "ssim": ssim(ra, o.rgba),
                                 "reference_psnr_true": float(10 * np.log10(1 / f0))})
                    print(f"   {name} {label}, no exposure rule: {c:.2f} CPU s, {p:.2f} / {pt:.2f} dB", flush=True)
            finally:
                EXPOSURE = kept
        scene = bpy.context.scene
        mattes = {}
        for label, spp, scale in ([SHADOW_BEFORE] + SHADOW_CANDIDATES if shadows else []):
            st = RenderSettings(**{**PAPER_BEFORE, "device": "cpu", "contact_shadows": True, "shadow_samples": spp,
                                   "shadow_scale": scale})
            c0 = _cpu()
            m = rendering.render_contact_shadow(scene, st, o.rgba, session._env())
            mattes[label] = m
            agree = _matte_agreement(mattes[SHADOW_BEFORE[0]], m)
            shadow_rows.append({"asset": name, "label": label, "cpu_s": _cpu() - c0, **agree})
            print(f"   {name} shadow {label}: {shadow_rows[-1]['cpu_s']:.2f} CPU s, {agree}", flush=True)
    speed_report(rows, shadow_rows, size, len(items), time.perf_counter() - t0, os.getloadavg()[0], report_name,
                 floors=floors).write()


def speed_report(rows: list[dict], shadow_rows: list[dict], size: int, n_items: int, run_s: float,
                 load_end: float, name: str = "quality_speed", floors=None) -> Report:
    """The ``--speed`` study's tables from its raw rows (also ``--speed-reanalyse``); ``floors``:
    per asset, the reference's own noise by each estimate."""
    for r in shadow_rows:  # a matte compared with itself that has no pixel above t: nothing to compare
        for k in ("iou_02", "iou_05"):
            if r[k] == 0.0 and r["label"] == SHADOW_BEFORE[0]:
                r[k] = float("nan")
                for x in shadow_rows:
                    if x["asset"] == r["asset"]:
                        x[k] = float("nan")
    undeveloped = [r for r in rows if r["group"] == "undeveloped"]
    rows = [r for r in rows if r["group"] != "undeveloped"]
    settings = list(dict.fromkeys((r["group"], r["label"]) for r in rows))
    rep = Report(name, f"Issue 27: half the CPU per paper view, every asset ≥ {GOAL_PSNR:.0f} dB ({size}²)",
                 description=" ".join(speed_study.__doc__.split()))
    labels = [lab for _, lab in settings]
    names = list(dict.fromkeys(r["asset"] for r in rows))
    nanmin = lambda xs: float(np.nanmin(xs)) if not np.all(np.isnan(xs)) else float("nan")  # noqa: E731
    agg = []
    before_cpu = float(np.mean([r["cpu_s"] for r in rows if r["group"] == "before"]))
    for lab in labels:
        sel = [r for r in rows if r["label"] == lab]
        cpu = float(np.mean([r["cpu_s"] for r in sel]))
        agg.append([lab, cpu, cpu / before_cpu, min(r["psnr_true"] for r in sel),
                    min(r["psnr_true"] for r in sel if not r["held_out"]) if any(not r["held_out"] for r in sel) else float("nan"),
                    min(r["ssim"] for r in sel), min(r["alpha_iou_vs_before"] for r in sel),
                    float(np.mean([r.get("rim_dalpha_mean", float("nan")) for r in sel])),
                    max(r.get("rim_dalpha_max", float("nan")) for r in sel)])
    rep.table("Main render (mean CPU s per view over the assets; min = worst asset)",
              ["setting", "CPU s/view", "× before", "PSNR vs converged, min dB (all)",
               "PSNR vs converged, min dB (bench assets)", "SSIM min", "alpha IoU vs before, min",
               "rim |Δα| vs reference, mean", "rim |Δα| max"], agg,
              note="rim: the pixels where the reference's or the setting's alpha is fractional; |Δα| against "
                   "the 1024-spp reference's alpha (itself within ~0.016 of the exact coverage: "
                   "sqrt(¼ / 1024)); mean = the mean over the assets of each asset's mean.")
    ssim_lab = {(r["asset"], r["label"]): r["ssim"] for r in rows}
    psnr_lab = {(r["asset"], r["label"]): r["psnr_true"] for r in rows}
    rep.table("Per asset against the paper setting before issue 27: ΔPSNR vs converged (dB) / ΔSSIM",
              ["setting"] + names,
              [[lab] + [f"{psnr_lab[(n, lab)] - psnr_lab[(n, labels[0])]:+.2f} / "
                        f"{ssim_lab[(n, lab)] - ssim_lab[(n, labels[0])]:+.4f}" for n in names
                        if (n, lab) in ssim_lab] for lab in labels[1:]])
    per = [[lab] + [f"{r['psnr']:.1f} / {r['psnr_true']:.1f} ({r['cpu_s']:.1f} s)"
                    for n in names for r in rows if r["asset"] == n and r["label"] == lab] for lab in labels]
    rep.table("Per asset: PSNR vs reference / vs converged (dB), CPU s", ["setting"] + names, per)
    sl = [lab for lab, _, _ in [SHADOW_BEFORE] + SHADOW_CANDIDATES] if shadow_rows else []
    sagg = []
    for lab in sl:
        sel = [r for r in shadow_rows if r["label"] == lab]
        sagg.append([lab, float(np.mean([r["cpu_s"] for r in sel])), max(r["mean_abs"] for r in sel),
                     max(r["p99_abs"] for r in sel), nanmin([r["iou_02"] for r in sel]),
                     nanmin([r["iou_05"] for r in sel]),
                     min(r["mass_ratio"] for r in sel), max(r["mass_ratio"] for r in sel)])
    if shadow_rows:
        rep.table("Contact-shadow render vs the one before (worst asset)",
                  ["shadow render", "CPU s/view", "mean |Δ| max", "p99 |Δ| max", "IoU > 0.2 min", "IoU > 0.5 min",
                   "shadow mass ratio min", "max"], sagg)
        rep.table("Contact shadow per asset", ["asset", "shadow render", "CPU s", "mean |Δ|", "p99 |Δ|", "IoU > 0.2",
                                               "IoU > 0.5", "mass ratio"],
                  [[r["asset"], r["label"], r["cpu_s"], r["mean_abs"], r["p99_abs"], r["iou_02"], r["iou_05"],
                    r["mass_ratio"]] for r in shadow_rows])
    paper = load_spec("paper").render
    keys = ("samples", "light_tree", "crop_to_object", "adaptive_threshold", "denoise_prefilter", "exact_rim_alpha",
            "caustics", "max_bounces", "sample_clamp_indirect", "blur_glossy", "path_guiding", "adaptive_min_samples")
    mine = next((lab for lab, kw in SPEED_CANDIDATES
                 if all(getattr(RenderSettings(**kw), k) == getattr(paper, k) for k in keys)), None)
    shadow_now = next((lab for lab, spp, sc in [SHADOW_BEFORE] + SHADOW_CANDIDATES
                       if spp == paper.shadow_samples and sc == paper.shadow_scale), None)
    if mine and shadow_now and shadow_rows:
        done = [n for n in names if any(r["asset"] == n for r in shadow_rows)]
        cpu = lambda lab, sh, n: (next(r["cpu_s"] for r in rows if r["asset"] == n and r["label"] == lab)  # noqa: E731
                                  + next(r["cpu_s"] for r in shadow_rows if r["asset"] == n and r["label"] == sh))
        before_lab = labels[0]
        b = float(np.mean([cpu(before_lab, SHADOW_BEFORE[0], n) for n in done]))
        m = float(np.mean([cpu(mine, shadow_now, n) for n in done]))
        sel = [r for r in rows if r["label"] == mine]
        bench = [r for r in sel if not r["held_out"]]
        held = [r for r in sel if r["held_out"]]
        worst = min(bench, key=lambda r: r["psnr_true"])
        ss_b = {r["asset"]: r["ssim"] for r in rows if r["label"] == before_lab}
        rep.summary("paper spec now, main + shadow render: CPU per view ÷ before issue 27 (quality_speed assets)",
                    "≤ 0.5×", f"{m / b:.2f}× ({m:.2f} vs {b:.2f} CPU s; {mine}, shadow {shadow_now})", met=m / b <= 0.5)
        rep.summary("paper spec now: worst bench asset, PSNR vs converged", f"≥ {GOAL_PSNR:.0f} dB",
                    f"{worst['asset']} {worst['psnr_true']:.1f} dB (before: "
                    f"{min(r['psnr_true'] for r in rows if r['label'] == before_lab and not r['held_out']):.1f} dB)",
                    met=worst["psnr_true"] >= GOAL_PSNR)
        if held:
            wh = min(held, key=lambda r: r["psnr_true"])
            rep.summary("paper spec now: worst held-out asset, PSNR vs converged", f"≥ {GOAL_PSNR:.0f} dB",
                        f"{wh['asset']} {wh['psnr_true']:.1f} dB", met=wh["psnr_true"] >= GOAL_PSNR)
        lower = [r["asset"] for r in sel if r["ssim"] < ss_b[r["asset"]]]
        drop = max(ss_b[r["asset"]] - r["ssim"] for r in sel)
        rep.summary("paper spec now: SSIM per asset not lower than before", "none lower",
                    (", ".join(lower) + f" lower, by at most {drop:.5f}") if lower else "none lower", met=not lower)
        sh = [r for r in shadow_rows if r["label"] == shadow_now]
        rep.text(f"The paper spec ships **{mine}** with the shadow render at **{shadow_now}**: main + shadow "
                 f"{m:.2f} CPU s per view against {b:.2f} before ({m / b:.2f}×) on {len(done)} assets; worst bench "
                 f"asset {worst['asset']} at {worst['psnr_true']:.1f} dB against the converged image. The shadow "
                 f"matte agrees with the one before within a mean |Δ| ≤ {max(r['mean_abs'] for r in sh):.4f}, "
                 f"99th percentile |Δ| ≤ {max(r['p99_abs'] for r in sh):.3f}, total shadow "
                 f"{min(r['mass_ratio'] for r in sh):.3f}–{max(r['mass_ratio'] for r in sh):.3f}× (the tolerance "
                 "this study states).")
    if mine and not shadow_rows and mine in labels:
        before_lab = labels[0]
        sel = [r for r in rows if r["label"] == mine]
        prev = [r for r in rows if r["label"] == SPEED_CANDIDATES[0][0]]
        m = float(np.mean([r["cpu_s"] for r in sel]))
        b = float(np.mean([r["cpu_s"] for r in rows if r["label"] == before_lab]))
        rep.summary("paper spec now, main render: CPU per view ÷ before issue 27 (whole frame, 32 spp)", "smaller",
                    f"{m / b:.2f}× ({m:.2f} vs {b:.2f} CPU s; {mine})", met=m < b)
        if prev:
            p = float(np.mean([r["cpu_s"] for r in prev]))
            rep.summary(f"paper spec now, main render: CPU ÷ {SPEED_CANDIDATES[0][0]}", "smaller",
                        f"{m / p:.2f}× ({m:.2f} vs {p:.2f} CPU s)", met=m < p)
        for which, part in (("bench", [r for r in sel if not r["held_out"]]), ("held-out", [r for r in sel if r["held_out"]])):
            if part:
                w = min(part, key=lambda r: r["psnr_true"])
                rep.summary(f"paper spec now: worst {which} asset, PSNR vs converged", f"≥ {GOAL_PSNR:.0f} dB",
                            f"{w['asset']} {w['psnr_true']:.1f} dB", met=w["psnr_true"] >= GOAL_PSNR)
        ss_b = {r["asset"]: r["ssim"] for r in rows if r["label"] == before_lab}
        ps_b = {r["asset"]: r["psnr_true"] for r in rows if r["label"] == before_lab}
        lower = [r["asset"] for r in sel if r["ssim"] < ss_b[r["asset"]]]
        worse = [r["asset"] for r in sel if r["psnr_true"] < ps_b[r["asset"]]]
        rep.summary("paper spec now: SSIM per asset not lower than before issue 27", "none lower",
                    ", ".join(f"{a} {next(r['ssim'] for r in sel if r['asset'] == a) - ss_b[a]:+.4f}" for a in lower)
                    or "none lower", met=not lower)
        rep.summary("paper spec now: PSNR per asset not lower than before issue 27", "none lower",
                    ", ".join(f"{a} {next(r['psnr_true'] for r in sel if r['asset'] == a) - ps_b[a]:+.2f} dB"
                              for a in worse) or "none lower", met=not worse)
    if any("psnr_true_measured_before" in r for r in rows):
        rep.table("How the measurement moved (the paper setting's rows, PSNR vs converged, dB): the score as "
                  "measured before the floor work (against reference A, its noise estimated from a seed-0 "
                  "128-spp render) and as measured now (against the independent reference B, its noise from "
                  "the two references)",
                  ["setting", "asset", "reference A vs converged", "as measured before", "now"],
                  [[r["label"], r["asset"], r["reference_psnr_true"], r["psnr_true_measured_before"], r["psnr_true"]]
                   for r in rows if r["label"] in (labels[0], TODAY, mine)])
    if floors:
        rep.table("The 1024-spp reference's own noise (PSNR of reference A against the converged image, dB), "
                  "by three estimates: used (two independent references where both are rendered, else the "
                  "128-spp render with another seed), the 128-spp model with another seed, and with seed 0 "
                  "(the estimate before: its samples are A's first 128, so it reads A as cleaner)",
                  ["asset", "used", "from", "128-spp model, independent seed", "128-spp model, seed 0 (before)"],
                  [[f["asset"], f["reference_psnr_true"], f["method"], f["model_independent_seed"],
                    f["model_seed_0"]] for f in floors])
    if undeveloped:
        dev = {(r["asset"], r["label"]): r for r in rows}
        rep.table("The exposure rule: the same setting scored without it (undeveloped, as the bench did before) "
                  "and with it (what a user's rows get), against the references developed alike",
                  ["setting", "asset", "exposure × (reference A's)", "the setting's own ÷ it",
                   "PSNR vs converged, undeveloped", "developed", "Δ dB", "SSIM undeveloped", "developed"],
                  [[u["label"], u["asset"], dev[(u["asset"], lab)]["exposure_scale"],
                    dev[(u["asset"], lab)]["own_exposure_vs_reference"], u["psnr_true"],
                    dev[(u["asset"], lab)]["psnr_true"], dev[(u["asset"], lab)]["psnr_true"] - u["psnr_true"],
                    u["ssim"], dev[(u["asset"], lab)]["ssim"]]
                   for u in undeveloped for lab in [u["label"].removesuffix(", no exposure rule")]
                   if (u["asset"], lab) in dev])
    rep.text(f"{len(names)} assets ({', '.join(names)}; held out: {', '.join(HELD_OUT)}); run time "
             f"{run_s:.0f} s, load average at the end {load_end:.1f} on "
             f"{os.cpu_count()} CPUs (shared: CPU seconds are the comparison, wall times are not). "
             "IoU is NaN where neither matte has a pixel above the threshold.")
    rep.figures["rows"] = rows + undeveloped
    rep.figures["shadow_rows"] = shadow_rows
    rep.figures["meta"] = {"size": size, "n_items": n_items, "run_s": run_s, "load_end": load_end}
    rep.figures["floors"] = floors or []
    return rep


def speed_rows_from_log(path: Path) -> tuple[list[dict], list[dict], list[str]]:
    """The ``--speed`` study's rows from the lines a run printed (a run stopped before its end
    writes no JSON): ``(rows, shadow_rows, complete assets)``, only assets with every setting and
    every shadow render printed."""
    import ast

    kw = {"32 spp + OIDN (NONE), whole frame (paper before)": ("before", PAPER_BEFORE)}
    kw.update({lab: ("candidate", k) for lab, k in SPEED_CANDIDATES})
    names = list(dict.fromkeys(ASSETS + ["procedural composite"] + HELD_OUT))
    rows, shadow = [], []
    for line in path.read_text().splitlines():
        line = line.strip()
        name = next((n for n in names if line.startswith(n + " ")), None)
        if not name:
            continue
        rest = line[len(name) + 1:]
        if rest.startswith("shadow "):
            lab, d = rest[len("shadow "):].split(": ", 1)
            cpu, dd = d.split(" CPU s, ", 1)
            shadow.append({"asset": name, "label": lab, "cpu_s": float(cpu), **ast.literal_eval(dd)})
            continue
        m = re.match(r"(.*): ([\d.]+) CPU s, ([\d.]+) / ([\d.]+) dB, SSIM ([\d.]+), alpha IoU ([\d.]+)"
                     r"(?:, rim \|Δα\| mean ([\d.]+) max ([\d.]+))?", rest)
        if not m or m.group(1) not in kw:
            continue
        g, k = kw[m.group(1)]
        rows.append({"asset": name, "held_out": name in HELD_OUT, "group": g, "label": m.group(1), "settings": k,
                     "cpu_s": float(m.group(2)), "wall_s": float("nan"), "psnr": float(m.group(3)),
                     "psnr_true": float(m.group(4)), "ssim": float(m.group(5)),
                     "alpha_iou_vs_before": float(m.group(6))})
        if m.group(7):
            rows[-1].update(rim_dalpha_mean=float(m.group(7)), rim_dalpha_max=float(m.group(8)))
    nset = len({r["label"] for r in rows})
    nsh = 1 + len(SHADOW_CANDIDATES) if shadow else 0  # a run with --no-shadows printed none
    done = [n for n in dict.fromkeys(r["asset"] for r in rows)
            if sum(r["asset"] == n for r in rows) == nset and sum(r["asset"] == n for r in shadow) == nsh]
    return ([r for r in rows if r["asset"] in done], [r for r in shadow if r["asset"] in done], done)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--assets", type=int, default=6, help="number of assets (the last is procedural)")
    ap.add_argument("--ref-spp", type=int, default=1024)
    ap.add_argument("--repeats", type=int, default=3, help="repeats of each OIDN breakdown render")
    ap.add_argument("--quick", action="store_true", help="fewer settings (a smoke run)")
    ap.add_argument("--out", default=str(ROOT / "bench-out" / "quality"))
    ap.add_argument("--reanalyse", metavar="JSON", help="rebuild the report from a results JSON (no rendering)")
    ap.add_argument("--rerun", nargs="+", metavar="LABEL",
                    help="with --reanalyse: render these settings again on every asset (cached references) "
                         "and replace their measurements before rebuilding the report")
    ap.add_argument("--note", default="", help="with --reanalyse or --speed-from-log: a sentence to keep in the report")
    ap.add_argument("--importance", nargs="*", metavar="ASSET",
                    help="only the environment-light sampling sweep, on these assets (default: all)")
    ap.add_argument("--speed", nargs="*", metavar="ASSET",
                    help="only the issue-27 study (before vs candidates, shadow renders), on these assets "
                         "(default: the bench assets and the held-out ones)")
    ap.add_argument("--refs-only", action="store_true",
                    help="with --speed: only render (or find) the cached references of these assets")
    ap.add_argument("--candidates", nargs="+", metavar="LABEL", help="with --speed: only these candidates")
    ap.add_argument("--report-name", default="quality_speed", help="with --speed: the result file's name")
    ap.add_argument("--no-shadows", action="store_true", help="with --speed: leave out the shadow renders")
    ap.add_argument("--undeveloped", nargs="+", metavar="LABEL", default=(),
                    help="with --speed: also render these settings without the exposure rule (how it moves the score)")
    ap.add_argument("--no-exposure", action="store_true",
                    help="develop no render with the paper spec's exposure rule (the scores before the floor work)")
    ap.add_argument("--speed-reanalyse", metavar="JSON", help="rebuild the --speed report from its JSON")
    ap.add_argument("--speed-from-log", nargs=2, metavar=("LOG", "RUN_S"),
                    help="rebuild the --speed report from the lines a stopped run printed, and its run time")
    args = ap.parse_args()
    global EXPOSURE
    if args.no_exposure:
        EXPOSURE = None
    if args.speed_from_log:
        rows, shadow_rows, done = speed_rows_from_log(Path(args.speed_from_log[0]))
        rep = speed_report(rows, shadow_rows, args.size, len(done), float(args.speed_from_log[1]), os.getloadavg()[0],
                           args.report_name)
        rep.text((args.note + " ") if args.note else "The run was stopped at the session's deadline before every asset "
                 "was done; ")
        rep.text(f"This report was built from the lines the run printed for the {len(done)} complete assets "
                 f"({', '.join(done)}) (`--speed-from-log`; run time = the last printed line's time minus the "
                 "process start; wall times are not in the lines: NaN).")
        return rep.write()
    if args.speed_reanalyse:
        old = json.loads(Path(args.speed_reanalyse).read_text())
        f = old["figures"]
        m = f.get("meta") or {  # written by a run without the stored meta: from its prose
            "size": int(old["title"].split("(")[-1].split("²")[0]),
            "n_items": len({r["asset"] for r in f["rows"]}),
            "run_s": next(float(x.group(1)) for t in old["texts"] for x in [re.search(r"run time (\d+) s", t)] if x),
            "load_end": next(float(x.group(1)) for t in old["texts"]
                             for x in [re.search(r"load average at the end ([\d.]+)", t)] if x)}
        rep = speed_report(f["rows"], f["shadow_rows"], m["size"], m["n_items"], m["run_s"], m["load_end"],
                           old["name"], floors=f.get("floors"))
        rep.command, rep.started, rep.machine_start = old["command"], old["started"], old["machine"]
        if not rep.command.startswith(".venv/bin/python benchmarks/"):  # run from a wrapper script
            rep.command = rep.command.replace(".venv/bin/python bench_quality.py", ".venv/bin/python benchmarks/bench_quality.py")
            rep.text("This run was started through a wrapper that let each asset wait for its reference, "
                     "which a second process was rendering beside it; the measurements are this script's.")
        return rep.write()
    if args.reanalyse and not args.rerun:
        return reanalyse(Path(args.reanalyse), note=args.note)

    from PIL import Image

    from orgdata.blender import BlenderSession
    from orgdata.blender.world import hdri_names

    out = Path(args.out)
    (out / "ref").mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix="bench-quality-"))
    size = args.size
    session = BlenderSession(device="cpu", log_path=str(tmp / "blender.log"))
    maps = hdri_names(LIGHTS)
    settings = settings_list(args.quick)
    rows: dict[str, list] = {lab: [] for _, lab, _ in settings}
    oidn_rows, extra_rows, ref_info = None, None, []
    items = make_scenes(tmp, args.assets, size)
    if args.rerun:
        old = json.loads(Path(args.reanalyse).read_text())
        by_label = {r["label"]: r for r in old["figures"]["results"]}
        missing = [lab for lab in args.rerun if lab not in by_label]
        if missing:
            raise SystemExit(f"--rerun: no such setting(s) {missing} in {args.reanalyse}")
        for name, path, textured in items:
            sc, hdri, ref, _ = load_scene(session, name, path, textured, size, maps, out, args.ref_spp)
            for lab in args.rerun:
                st = RenderSettings(**{**by_label[lab]["settings"], "device": "cpu"})
                o, w, c = timed_render(session, sc, st, hdri)
                x = {"asset": name, "wall_s": w, "cpu_s": c, "psnr": psnr(ref, o.rgba), "ssim": ssim(ref, o.rgba)}
                print(f"   {name} {lab}: {c:.2f} CPU s, PSNR {x['psnr']:.2f} dB", flush=True)
                pa = by_label[lab]["per_asset"]
                pa[[y["asset"] for y in pa].index(name)] = x
        merged = Path(args.out) / "rerun.json"
        merged.write_text(json.dumps(old))
        reanalyse(merged, note=f"Rendered again in a second run (`{' '.join(sys.argv[1:])}`): {', '.join(args.rerun)}.")
        if args.importance is None:
            return
    if args.speed is not None:
        allitems = items + [(n, asset_path(n), n in TEXTURED) for n in HELD_OUT]
        sel = [it for it in allitems if not args.speed or it[0] in args.speed]
        if args.speed:  # in the order given
            sel.sort(key=lambda it: args.speed.index(it[0]))
        if args.refs_only:
            for name, path, textured in sel:
                sc, hdri, _, info = load_scene(session, name, path, textured, size, maps, out, args.ref_spp)
                print(f"reference {name}: {info[-1]}", flush=True)
                _, ref_s, cached = reference(session, sc, hdri, size, out, args.ref_spp, REF_SEED_B)
                print(f"reference {name} (seed {REF_SEED_B}): {ref_s:.0f} s" + (" (cached)" if cached else ""),
                      flush=True)
            return None
        return speed_study(session, sel, maps, out, size, args.ref_spp, candidates=args.candidates,
                           name=args.report_name, shadows=not args.no_shadows, undeveloped=args.undeveloped)
    if args.importance is not None:
        sel = [it for it in items if not args.importance or it[0] in args.importance]
        return importance_sweep(session, sel, maps, out, size, args.ref_spp)
    t_start = time.perf_counter()
    for ai, (name, path, textured) in enumerate(items):
        sc, hdri, ref, info = load_scene(session, name, path, textured, size, maps, out, args.ref_spp)
        ref_info.append(info)
        print(f"[{ai + 1}/{len(items)}] {name}: reference {info[-1]}, {info[3]}, {info[4]} lights", flush=True)
        if ai == 0:
            print("where OIDN's time goes (1 spp):", flush=True)
            oidn_rows = oidn_breakdown(session, sc, hdri, args.repeats)
            extra_rows = _extra_passes_cost(session, sc, hdri, args.repeats)
        for group, label, kw in settings:
            st = RenderSettings(**{**kw, "device": "cpu"})
            o, w, c = timed_render(session, sc, st, hdri)
            p, s = psnr(ref, o.rgba), ssim(ref, o.rgba)
            rows[label].append({"asset": name, "wall_s": w, "cpu_s": c, "psnr": p, "ssim": s})
            print(f"   {label}: {w:.2f} s wall, {c:.2f} s CPU, PSNR {p:.2f} dB, SSIM {s:.4f}", flush=True)
        if ai == 0:  # one figure of the shadow channel and the chosen look, for docs
            o = session.render_view(sc.camera, sc.lights, sc.world.strength,
                                    RenderSettings(**{**BASE, "contact_shadows": True, "device": "cpu"}), hdri=hdri)
            Image.fromarray(o.rgba).save(out / "example_rgba.png")
            Image.fromarray(np.round(o.shadow_alpha * 255).astype(np.uint8)).save(out / "example_shadow.png")
    session.close()

    results = []
    for group, label, kw in settings:
        results.append({"group": group, "label": label, "settings": kw, "per_asset": rows[label]})
    meta = {"assets": [n for n, _, _ in items], "ref_info": ref_info, "oidn_rows": oidn_rows,
            "extra_rows": extra_rows, "size": size, "repeats": args.repeats, "ref_spp": args.ref_spp,
            "total_s": time.perf_counter() - t_start, "load_end": os.getloadavg()[0]}
    build_report(results, meta).write()


def reference_floor_mse(results: list[dict], ref_spp: int) -> dict[str, float]:
    """Per asset, the reference's own noise (MSE against the converged image), estimated from the
    plain n-spp render of the same scene: both are unbiased Monte-Carlo means, so with
    independent samples MSE(n vs ref) = σ²/n + σ²/N and the reference's part is
    MSE_n · n / (N + n). (Cycles reuses the first n of the reference's N samples, which makes the
    true share larger, n / (N − n): this estimate is the conservative one.)"""
    raw = [r for r in results if not r["settings"].get("denoise") and not r["settings"].get("adaptive_threshold")]
    if not raw:
        return {}
    r = max(raw, key=lambda r: r["settings"]["samples"])
    n = r["settings"]["samples"]
    return {x["asset"]: 10 ** (-x["psnr"] / 10) * n / (ref_spp + n) for x in r["per_asset"]}


def summarise(results: list[dict], floor: dict[str, float]) -> None:
    """Add the per-setting aggregates (mean times, worst/mean PSNR, SSIM) in place; ``psnr_true``
    subtracts the reference's estimated noise from each MSE (PSNR against the converged image)."""
    for r in results:
        pa = r["per_asset"]
        for x in pa:
            mse = 10 ** (-x["psnr"] / 10)
            f = floor.get(x["asset"], 0.0)
            x["psnr_true"] = float(10 * np.log10(1 / max(mse - f, 1e-12)))
        r.update(wall_s=float(np.mean([x["wall_s"] for x in pa])), cpu_s=float(np.mean([x["cpu_s"] for x in pa])),
                 psnr_min=float(min(x["psnr"] for x in pa)), psnr_mean=float(np.mean([x["psnr"] for x in pa])),
                 psnr_true_min=float(min(x["psnr_true"] for x in pa)), ssim_min=float(min(x["ssim"] for x in pa)))


def build_report(results: list[dict], meta: dict) -> Report:
    """Tables, curve, choice and prose from the raw per-asset measurements (also used by
    ``--reanalyse``, which rebuilds the report from a results JSON without rendering)."""
    size, names = meta["size"], meta["assets"]
    floor = reference_floor_mse(results, meta["ref_spp"])
    summarise(results, floor)
    today = results[0]
    ok = [r for r in results[1:] if r["psnr_true_min"] >= GOAL_PSNR and not r["settings"].get("contact_shadows")]
    best = max(ok, key=lambda r: today["cpu_s"] / r["cpu_s"]) if ok else None
    shadow_row = next((r for r in results if r["settings"].get("contact_shadows")), None)
    base_row = next(r for r in results if r["settings"] == BASE)

    rep = Report("quality", f"Cycles quality vs speed ({size}², PSNR/SSIM against {meta['ref_spp']} spp)",
                 description=" ".join(" ".join(__doc__.split("\n\n")[:4]).split()))
    table = [[r["group"], r["label"], 60.0 / r["wall_s"], r["wall_s"], r["cpu_s"], today["cpu_s"] / r["cpu_s"],
              r["psnr_min"], r["psnr_true_min"], r["psnr_mean"], r["ssim_min"]] for r in results]
    rep.table(f"Settings ({len(names)} assets, one {size}² view each; mean time per view)",
              ["group", "setting", "img/min (wall)", "wall s/view", "CPU s/view", "speed-up (CPU)",
               "PSNR min dB", "PSNR vs converged, min dB", "PSNR mean dB", "SSIM min"], table,
              note="speed-up = today's CPU s/view ÷ this setting's; PSNR/SSIM over object pixels, premultiplied "
                   "colour, against the reference; 'vs converged' removes the reference's own estimated noise "
                   "(next table); min = worst asset.")
    if floor:
        rep.table(f"The {meta['ref_spp']}-spp reference's own noise (estimated from the plain-render row)",
                  ["asset", "reference PSNR vs converged (dB)"],
                  [[a, 10 * np.log10(1 / f)] for a, f in floor.items()],
                  note="PSNR against the reference cannot exceed this by much: above it, the reference's "
                       "noise dominates the measured error.")
    per = [[r["label"]] + [f"{x['psnr']:.1f} / {x['psnr_true']:.1f}" for x in r["per_asset"]] for r in results]
    rep.table("PSNR per asset, against the reference / against the converged image (dB)", ["setting"] + names, per)
    rep.table("Assets and scenes", ["asset", "textured", "triangles", "environment map", "lights",
                                    "reference render"], meta["ref_info"])
    oidn_rows, extra_rows = meta.get("oidn_rows"), meta.get("extra_rows")
    if oidn_rows:
        rep.table("Where OIDN's time goes (1 spp, so the render itself costs almost nothing; median of "
                  f"{meta['repeats']})", ["render", "wall s", "CPU s", "denoise wall s", "denoise CPU s"], oidn_rows)
        rep.table("Guiding passes and denoising_use_gpu (1 spp + OIDN)", ["render", "wall s", "CPU s"], extra_rows)
        acc, fast, nop = oidn_rows[1], oidn_rows[2], oidn_rows[6]
        rep.text(f"OIDN at {size}²: the ACCURATE prefilter (Blender's default, the paper spec's until now) "
                 f"costs {acc[4]:.2f} CPU s ({acc[3]:.2f} s wall) per view against {fast[4]:.2f} CPU s "
                 f"({fast[3]:.2f} s wall) for FAST: ACCURATE runs OIDN three times (albedo, normal, then "
                 f"colour), FAST once with the guiding passes as they are. Without persistent data a new "
                 f"denoiser is made per render: {nop[4]:.2f} CPU s of denoising per view (the session keeps "
                 "persistent data on, so the denoiser is made once per object).")
    fast = [r for r in results[1:] if today["cpu_s"] / r["cpu_s"] >= GOAL_SPEEDUP and not r["settings"].get("contact_shadows")]
    alt = max(fast, key=lambda r: r["psnr_true_min"]) if fast else None
    sp = lambda r: today["cpu_s"] / r["cpu_s"]  # noqa: E731
    if best:
        rep.summary(f"fastest setting with PSNR ≥ {GOAL_PSNR:.0f} dB (vs converged) on every asset", "≥ 3× today",
                    f"{best['label']}: {sp(best):.1f}×, worst asset {best['psnr_true_min']:.1f} dB", met=sp(best) >= GOAL_SPEEDUP)
        rep.text(f"Fastest setting with object PSNR ≥ {GOAL_PSNR:.0f} dB against the converged image on every "
                 f"asset: **{best['label']}**, {sp(best):.1f}× today's CPU time per view ({today['cpu_s']:.1f} → "
                 f"{best['cpu_s']:.1f} CPU s), worst asset {best['psnr_true_min']:.1f} dB (today "
                 f"{today['psnr_true_min']:.1f} dB); against the noisy reference itself "
                 f"{best['psnr_min']:.1f} dB (today {today['psnr_min']:.1f} dB); SSIM ≥ {best['ssim_min']:.3f}.")
    else:
        rep.summary(f"a setting with PSNR ≥ {GOAL_PSNR:.0f} dB (vs converged) on every asset", "exists", "none", met=False)
    if alt:
        rep.summary(f"best worst-asset PSNR at ≥ {GOAL_SPEEDUP:.0f}× today", f"≥ {GOAL_PSNR:.0f} dB",
                    f"{alt['label']}: {alt['psnr_true_min']:.1f} dB at {sp(alt):.1f}×", met=alt["psnr_true_min"] >= GOAL_PSNR)
    paper = load_spec("paper").render
    keys = ("samples", "denoise", "denoise_prefilter", "denoise_quality", "adaptive_threshold", "max_bounces",
            "light_tree", "caustics")
    mine = next((r for r in results if all(RenderSettings(**r["settings"]).__getattribute__(k) == getattr(paper, k)
                                           for k in keys)), None)
    if mine:
        rep.summary("paper spec's render settings (render_specs/paper.toml)", f"≥ {GOAL_SPEEDUP:.0f}×, ≥ {GOAL_PSNR:.0f} dB",
                    f"{mine['label']}: {sp(mine):.1f}×, worst asset {mine['psnr_true_min']:.1f} dB vs converged, "
                    f"{mine['psnr_min']:.1f} dB vs the reference",
                    met=sp(mine) >= GOAL_SPEEDUP and mine["psnr_true_min"] >= GOAL_PSNR)
    if mine:
        good = [x for x in mine["per_asset"] if x["psnr_true"] >= GOAL_PSNR]
        worst = min(mine["per_asset"], key=lambda x: x["psnr_true"])
        rep.text(f"The paper spec uses **{mine['label']}**: {sp(mine):.1f}× today's CPU time per view "
                 f"({mine['cpu_s']:.1f} CPU s), object PSNR ≥ {GOAL_PSNR:.0f} dB against the converged image on "
                 f"{len(good)} of {len(mine['per_asset'])} assets, worst {worst['asset']} at "
                 f"{worst['psnr_true']:.1f} dB (SSIM ≥ {mine['ssim_min']:.3f}, today {today['ssim_min']:.3f})."
                 + (f" {GOAL_PSNR:.0f} dB on every asset needs {best['label']}, only {sp(best):.1f}× today."
                    if best and best is not mine else ""))
    plot(results, today["cpu_s"], ROOT / "docs" / "quality_curve.png", mine["label"] if mine else None)
    rep.image(ROOT / "docs" / "quality_curve.png", "Worst-asset object PSNR (against the converged image) "
              "against speed-up over today's paper setting; star: the paper spec's setting; dashed: the goal "
              "(40 dB, 3×)")
    if shadow_row:
        rep.text(f"Contact shadows (the second, shadow-catcher render at half resolution, 16 spp, direct "
                 f"light) add {100 * (shadow_row['cpu_s'] / base_row['cpu_s'] - 1):.0f}% CPU time to the base "
                 f"setting ({base_row['cpu_s']:.2f} → {shadow_row['cpu_s']:.2f} CPU s per view).")
    rep.text(f"Run time {meta['total_s']:.0f} s; load average at the end {meta['load_end']:.1f} on "
             f"{os.cpu_count()} CPUs (other work was running: wall times are noisy, CPU seconds are the comparison).")
    for n in meta.get("notes", []):
        rep.text(n)
    rep.figures["results"] = results
    rep.figures["meta"] = meta
    return rep


def reanalyse(path: Path, note: str = "") -> None:
    """Rebuild docs/benchmarks/quality.json and the curve from a results JSON's raw measurements."""
    old = json.loads(Path(path).read_text())
    results = [{k: r[k] for k in ("group", "label", "settings", "per_asset")} for r in old["figures"]["results"]]
    for r in results:  # the derived per-asset value is recomputed
        for x in r["per_asset"]:
            x.pop("psnr_true", None)
    meta = old["figures"].get("meta")
    if meta is None:  # written before meta was stored: take it from the tables
        tabs = {t["title"].split(" (")[0]: t for t in old["tables"]}
        size = int(old["title"].split("(")[1].split("²")[0])
        meta = {"assets": [x["asset"] for x in results[0]["per_asset"]], "ref_info": tabs["Assets and scenes"]["rows"],
                "oidn_rows": tabs.get("Where OIDN's time goes", {}).get("rows"),
                "extra_rows": tabs.get("Guiding passes and denoising_use_gpu", {}).get("rows"), "size": size,
                "repeats": 3, "ref_spp": 1024,
                "total_s": next((float(m.group(1)) for t in old["texts"]
                                 for m in [re.search(r"Total run time (\d+) s", t)] if m), float("nan")),
                "load_end": old["machine"].get("load_avg_end", [float("nan")])[0]}
    if note:
        meta.setdefault("notes", []).append(note)
    rep = build_report(results, meta)
    rep.command, rep.started, rep.machine_start = old["command"], old["started"], old["machine"]
    rep.text("Analysis rebuilt from the run's raw measurements (`benchmarks/bench_quality.py --reanalyse`).")
    rep.write()


if __name__ == "__main__":
    main()
