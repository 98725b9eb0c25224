"""``[render] shadow_method = "traced"`` in a real Blender session: the contact shadow traced
through the object's triangles agrees with Cycles' shadow-catcher render of the same view within
the tolerance docs/render.md states, and leaves the object's render alone."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.blender
bpy = pytest.importorskip("bpy")

from orgdata.blender.world import resolve_hdri  # noqa: E402
from orgdata.geometry.sampler import LightSample, sample_view  # noqa: E402
from orgdata.spec import load_spec  # noqa: E402

ASSETS = Path(__file__).parent / "assets"
#: docs/render.md, "The traced contact shadow": the traced matte against a converged Cycles one
#: (worst view), and an IoU of the > 0.2 regions for this view's clear, sun-lit shadow.
MEAN_ABS, P99_ABS, IOU_02, MASS = 0.015, 0.15, 0.7, (0.85, 1.15)


def _agree(ref, m):
    d = np.abs(ref - m)
    iou = ((ref > 0.2) & (m > 0.2)).sum() / max(((ref > 0.2) | (m > 0.2)).sum(), 1)
    return float(d.mean()), float(np.quantile(d, 0.99)), float(iou), float(m.sum() / ref.sum())


@pytest.mark.parametrize("world", ["sunset", "uniform"])
def test_traced_matte_agrees_with_the_cycles_render(blender_session, world):
    """Fox under an environment map (or a uniform world), a sun and an area light, 96²: the
    traced matte against Cycles' shadow render at half size and 256 samples without the
    denoiser (mean and p99 |Δ|, IoU of the > 0.2 regions, total shadow); the RGBA is the render
    without a shadow, the matte 0 on the object's own pixels and never above 1 − alpha."""
    s = blender_session
    lo = s.load_object(ASSETS / "Fox.glb")
    P = lo.triangles.reshape(-1, 3)
    c = (P.min(0) + P.max(0)) / 2
    r = float(np.linalg.norm(P - c, axis=1).max())
    paper = load_spec("paper")
    cam = sample_view(paper.camera, 96, 96, 3, "fox", 0, c, r).camera
    lights = [LightSample("SUN", (2.0, 2.0, 3.0), tuple(-np.array([0.5, 0.4, 0.77])), 1.5, 0.0),
              LightSample("AREA", (-1.5, 1.0, 2.0), tuple(-np.array([-1.5, 1.0, 1.5]) / 2.35), 60.0, 0.4)]
    hdri = (resolve_hdri(f"builtin/{world}.exr", ""), 75.0) if world != "uniform" else None
    base = dataclasses.replace(paper.render, samples=4, denoise=False, device="cpu", contact_shadows=True,
                               crop_to_object=False)
    cyc = s.render_view(cam, lights, 0.8, dataclasses.replace(base, shadow_samples=256, shadow_scale=0.5,
                                                               shadow_denoise=False, shadow_method="cycles"), hdri=hdri)
    tr = s.render_view(cam, lights, 0.8, dataclasses.replace(base, shadow_method="traced", shadow_scale=0.5,
                                                              shadow_rays=128), hdri=hdri)
    plain = s.render_view(cam, lights, 0.8, dataclasses.replace(base, contact_shadows=False), hdri=hdri)
    assert np.array_equal(tr.rgba, plain.rgba) and np.array_equal(cyc.rgba, plain.rgba)
    sa, alpha = tr.shadow_alpha, tr.rgba[..., 3] / 255.0
    assert sa.shape == (96, 96) and sa.dtype == np.float32
    assert (sa[tr.rgba[..., 3] == 255] == 0).all() and (sa <= 1.0 - alpha + 1e-6).all() and sa.min() >= 0
    mean, p99, iou, mass = _agree(cyc.shadow_alpha, sa)
    print(f"{world}: traced vs Cycles 256 spp: mean |Δ| {mean:.4f}, p99 {p99:.3f}, IoU > 0.2 {iou:.2f}, "
          f"mass {mass:.3f}; Cycles shadow mass {cyc.shadow_alpha.sum():.0f} px")
    assert (cyc.shadow_alpha > 0.2).sum() > 100  # a real shadow to compare
    assert mean <= MEAN_ABS and p99 <= P99_ABS and iou >= IOU_02 and MASS[0] <= mass <= MASS[1]
    again = s.render_view(cam, lights, 0.8, dataclasses.replace(base, shadow_method="traced", shadow_scale=0.5,
                                                                 shadow_rays=128), hdri=hdri)
    assert np.array_equal(again.shadow_alpha, sa)  # the same view: the same matte
