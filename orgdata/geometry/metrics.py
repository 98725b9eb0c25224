"""The paper's evaluation metrics (Table 4), each with its exact convention (geometry.md §8).

Per-image functions take ``(H, W)`` maps (or ``(H, W, 3)`` points) and a bool ``mask`` of the
pixels to score; pixels where either input is not finite are dropped from the mask. Each returns
one float (NaN when no pixel is left). :func:`aggregate` turns per-image values into the
reported mean and median over images; :func:`pitch_split` assigns each image to the small /
medium / large pitch-diversity bucket.
"""
from __future__ import annotations

import numpy as np

__all__ = [
    "scale_shift", "depth_fit", "align_depth", "abs_rel", "delta1", "depth_nrmse", "lsiv_terms", "lsiv", "chamfer_distance",
    "leres_scale", "ph_l1_px", "ph_mse_px2", "latitude_l1_deg", "latitude_mse_deg2", "up_l1_deg",
    "up_mse_deg2", "aggregate", "pitch_split", "PITCH_SPLIT_DEG", "DEPTH_KINDS",
    "DISPARITY_DEPTH_CAP", "bootstrap_ratio_ci", "BOOTSTRAP_SAMPLES", "BOOTSTRAP_SEED",
    "LSIV_MIN_REGION_PX", "MIN_CI_OBJECTS",
]

#: Resamples and seed of :func:`bootstrap_ratio_ci` (fixed: a rerun prints the same interval).
BOOTSTRAP_SAMPLES = 1000
BOOTSTRAP_SEED = 0

#: Fewest objects behind a printed 95 % interval. Measured coverage of the percentile bootstrap
#: of a mean over objects (skewed per-object values, 400 trials): 47 % at 2 objects, 80 % at 5,
#: 88.5 % at 10, 90.5 % at 15 (docs/reconstruct.md): below 10 the "95 %" would mislead.
MIN_CI_OBJECTS = 10
#: OASIS drops ground-truth regions under this many pixels (``obtain_surface_ids``).
LSIV_MIN_REGION_PX = 10

#: Bucket edges (degrees) on |pitch - mean pitch|: small < 10, medium 10-30, large > 30.
PITCH_SPLIT_DEG = (10.0, 30.0)
#: What an external estimate holds: depth (any scale and shift) or disparity (inverse depth, any
#: scale and shift, e.g. MiDaS).
DEPTH_KINDS = ("depth", "disparity")
#: An aligned disparity is capped below at ``1 / (cap · max ground-truth depth)`` before it is
#: inverted, so a disparity that the fit pushes to ≤ 0 becomes a far depth, not an infinite one
#: (MiDaS's evaluation caps depth the same way, at a fixed per-dataset depth, e.g. 10 m on NYU;
#: object renders have no fixed units, so the cap is relative to the view's farthest true depth).
DISPARITY_DEPTH_CAP = 10.0


def _mask(mask, *arrays):
    m = np.ones(np.shape(arrays[0])[:2], dtype=bool) if mask is None else np.asarray(mask, dtype=bool).copy()
    for a in arrays:
        a = np.asarray(a, dtype=np.float64)
        m &= np.isfinite(a) if a.ndim == m.ndim else np.isfinite(a).all(axis=-1)
    return m


def scale_shift(pred, gt, mask=None) -> tuple[float, float]:
    """Least-squares ``(s, t)`` minimising ``Σ (s·pred + t - gt)²`` over the mask pixels."""
    m = _mask(mask, pred, gt)
    p, g = np.asarray(pred, np.float64)[m], np.asarray(gt, np.float64)[m]
    if p.size < 2:
        return float("nan"), float("nan")
    A = np.stack([p, np.ones_like(p)], axis=1)
    (s, t), *_ = np.linalg.lstsq(A, g, rcond=None)
    return float(s), float(t)


def depth_fit(pred, gt, mask=None) -> tuple[float, float, bool]:
    """LeReS's ``recover_metric_depth`` (AdelaiDepth, LeReS/Train/lib/utils/evaluate_depth_error.py):
    the least-squares ``(s, t)`` of ``s·pred + t`` onto ``gt`` over the mask pixels when the
    slope is positive; otherwise the scale-only ``s = mean gt / mean pred``, ``t = 0`` (a fit
    never turns near into far). Returns ``(s, t, fell_back)``; NaN, NaN, False with < 2 pixels."""
    m = _mask(mask, pred, gt)
    p, g = np.asarray(pred, np.float64)[m], np.asarray(gt, np.float64)[m]
    s, t = scale_shift(p, g)
    if not np.isfinite(s):
        return s, t, False
    if s > 0:
        return s, t, False
    mp = float(p.mean())
    return (float(g.mean()) / mp if mp != 0 else float("nan")), 0.0, True


def align_depth(pred, gt, mask=None, kind: str = "depth") -> np.ndarray:
    """An estimate aligned onto ground-truth depth ``gt`` (> 0) over the mask pixels (finite in
    both): ``kind="depth"``: :func:`depth_fit` (least-squares ``s·pred + t``, scale only when
    the slope is ≤ 0, as LeReS); ``kind="disparity"``: the same fit of ``q`` onto ``1 / gt`` (the
    MiDaS protocol; the slope guard is ours), depth ``1 / max(q, 1 / (DISPARITY_DEPTH_CAP · max
    gt))``. Returns the aligned depth ``(H, W)``, NaN outside the fitted pixels (all NaN when
    fewer than 2 pixels are left)."""
    if kind not in DEPTH_KINDS:
        raise ValueError(f"kind must be one of {DEPTH_KINDS}, got {kind!r}")
    p, g = np.asarray(pred, np.float64), np.asarray(gt, np.float64)
    with np.errstate(invalid="ignore"):
        m = _mask(mask, p, g) & (g > 0)
    out = np.full(p.shape, np.nan)
    if m.sum() < 2:
        return out
    if kind == "depth":
        s, t, _ = depth_fit(p[m], g[m])
        out[m] = s * p[m] + t
    else:
        s, t, _ = depth_fit(p[m], 1.0 / g[m])
        q = np.maximum(s * p[m] + t, 1.0 / (DISPARITY_DEPTH_CAP * float(g[m].max())))
        out[m] = 1.0 / q
    return out


def _aligned(pred, gt, mask, align, kind="depth"):
    g_all = np.asarray(gt, np.float64)
    with np.errstate(invalid="ignore"):
        m = _mask(mask, pred, gt) & (g_all > 0)
    if align:
        p_all = align_depth(pred, gt, m, kind)
        m &= np.isfinite(p_all)
    elif kind == "disparity":
        with np.errstate(divide="ignore"):
            p_all = 1.0 / np.asarray(pred, np.float64)
    else:
        p_all = np.asarray(pred, np.float64)
    return p_all[m], g_all[m]


def abs_rel(pred, gt, mask=None, align: bool = True, kind: str = "depth") -> float:
    """AbsRel = mean over mask pixels of ``|d - d*| / d*`` (``d*`` = ground-truth depth > 0),
    after :func:`align_depth` of ``pred`` (a depth, or with ``kind="disparity"`` an inverse
    depth) onto ``gt`` on those same pixels (``align=False`` skips the fit). A fraction (× 100
    for the paper's percent). One image; average per image with :func:`aggregate`."""
    p, g = _aligned(pred, gt, mask, align, kind)
    return float(np.mean(np.abs(p - g) / g)) if g.size else float("nan")


def delta1(pred, gt, mask=None, align: bool = True, kind: str = "depth") -> float:
    """δ1 = share of mask pixels with ``max(d/d*, d*/d) < 1.25`` after the same alignment as
    :func:`abs_rel`; an aligned depth ≤ 0 counts as a miss. A fraction (× 100 for percent)."""
    p, g = _aligned(pred, gt, mask, align, kind)
    if not g.size:
        return float("nan")
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.maximum(p / g, g / p)
    return float(np.mean((p > 0) & (ratio < 1.25)))


def depth_nrmse(pred, gt, mask=None, kind: str = "depth", align: bool = True) -> float:
    """Scale-and-shift-invariant depth RMSE normalised by the ground truth's spread:
    ``sqrt(mean (d - d*)²) / std(d*)`` over the mask pixels, ``d`` = :func:`align_depth` of
    ``pred`` onto ``gt`` on those pixels. For ``kind="depth"`` this is ``sqrt(1 - r²)`` (``r``:
    Pearson correlation of ``pred`` and ``gt``): 0 for a perfect shape, exactly 1 for a constant
    map (the fit makes it the mean depth), above 1 only for a disparity fit gone wrong. Unlike
    AbsRel it does not divide by the distance to the object, so on object-centric views (depth
    spread a few % of the distance) it still tells a shape from a flat plane. NaN when fewer
    than 2 pixels are left or the ground truth is constant. ``align=False``: ``pred`` is
    already aligned."""
    p, g = _aligned(pred, gt, mask, align, kind)
    if g.size < 2:
        return float("nan")
    sd = float(g.std())
    return float(np.sqrt(np.mean((p - g) ** 2)) / sd) if sd > 0 else float("nan")


def lsiv_terms(pred_points, gt_points, mask=None, pred_valid=None) -> tuple[float, int]:
    """OASIS LSIV of one image as ``(sum of squared errors, pixel count)``: princeton-vl/oasis,
    ``experiments/depth/valid2.py: metric_gt_no_order`` with ``eval/metric_depth/
    surface_wise_3D_MSE.py``.

    Points are camera-frame ``(H, W, 3)`` (x right, y down, z = depth): the ground truth's over
    ``mask`` (its valid pixels) and the prediction's **own** cloud as it gives it (no fit to the
    ground truth first). As OASIS: the regions are the 4-connected components of the ground
    truth's valid pixels alone, those under :data:`LSIV_MIN_REGION_PX` pixels dropped; the
    ground-truth cloud is divided once by the standard deviation (``ddof=1``) of its x over the
    remaining pixels; per region the prediction gets one closed-form scale ``s`` and shift ``t``
    along z minimising ``Σ ‖s·P + t·e_z - G/σ‖²``; the residuals are summed. The dataset value
    is ``Σ sse / Σ count`` over images (:func:`lsiv` for one image), no square root.
    ``pred_valid``: pixels where the prediction has a point (default: finite ones); inside a
    region only those are fitted and counted (OASIS's predictions are dense; holes never split a
    region)."""
    from scipy import ndimage  # lazy: scipy costs ~0.5 s to import; one metric needs it

    G = np.asarray(gt_points, np.float64)
    P = np.asarray(pred_points, np.float64)
    m = _mask(mask, gt_points)
    labels, n = ndimage.label(m, structure=ndimage.generate_binary_structure(2, 1))
    sizes = np.bincount(labels.ravel(), minlength=n + 1)
    keep = m & (sizes[labels] >= LSIV_MIN_REGION_PX)
    if keep.sum() < 2:
        return 0.0, 0
    sigma = float(np.std(G[keep][:, 0], ddof=1)) + 1e-8
    has = keep & np.isfinite(P).all(axis=-1)
    if pred_valid is not None:
        has &= np.asarray(pred_valid, bool)
    sse, count = 0.0, 0
    for k in np.unique(labels[has]):
        sel = has & (labels == k)
        g, p = G[sel] / sigma, P[sel]
        # normal equations of [s, t] with rows (p_x,0), (p_y,0), (p_z,1) → (g_x, g_y, g_z)
        a11 = float((p * p).sum())
        a12 = float(p[:, 2].sum())
        a22 = float(len(p))
        b1 = float((p * g).sum())
        b2 = float(g[:, 2].sum())
        det = a11 * a22 - a12 * a12
        if abs(det) > 0:
            s = (b1 * a22 - a12 * b2) / det
            t = (a11 * b2 - a12 * b1) / det
        else:  # one pixel (or a degenerate cloud): the shift alone
            s, t = 0.0, b2 / a22
        r = s * p - g
        r[:, 2] += t
        sse += float((r * r).sum())
        count += len(p)
    return sse, count


def lsiv(pred_points, gt_points, mask=None, pred_valid=None) -> float:
    """:func:`lsiv_terms` of one image as ``sse / count`` (NaN when no region is scored)."""
    sse, n = lsiv_terms(pred_points, gt_points, mask, pred_valid)
    return sse / n if n else float("nan")


def chamfer_distance(a, b) -> float:
    """Symmetric Chamfer distance between point sets ``(n, 3)`` and ``(m, 3)``, PyTorch3D's
    convention: ``mean_a min_b ‖a - b‖² + mean_b min_a ‖b - a‖²`` (squared distances, sum of
    the two directional means, no square root). Nearest neighbours by ``scipy.spatial.cKDTree``."""
    from scipy.spatial import cKDTree  # lazy: as above

    a = np.asarray(a, np.float64).reshape(-1, 3)
    b = np.asarray(b, np.float64).reshape(-1, 3)
    a = a[np.isfinite(a).all(axis=1)]
    b = b[np.isfinite(b).all(axis=1)]
    if not len(a) or not len(b):
        return float("nan")
    # sliding-midpoint trees without node compaction: exact all the same, and 4x faster when one
    # cloud is a regular planar grid (a flat-depth reference) and the other lies off it
    kw = {"balanced_tree": False, "compact_nodes": False}
    da, _ = cKDTree(b, **kw).query(a, workers=1)
    db, _ = cKDTree(a, **kw).query(b, workers=1)
    return float(np.mean(da ** 2) + np.mean(db ** 2))


def leres_scale(pred_points, gt_points) -> float:
    """LeReS scale calibration (the ORG supplement: "a linear scaling following LeReS"): the
    least-squares scale ``s* = argmin_s Σ ‖s·p_i - g_i‖² = Σ ⟨p_i, g_i⟩ / Σ ‖p_i‖²`` of predicted
    points ``p_i`` onto their ground-truth points ``g_i`` (``(n, 3)`` each, row ``i`` = the same
    pixel; rows with a non-finite coordinate in either are dropped). Both clouds must share the
    origin the scale acts about (the camera centre: scaling about it is scaling the depth). When
    ``s* ≤ 0`` the scale is ``mean ‖g‖ / mean ‖p‖`` instead, as ``recover_metric_depth`` falls back
    to a ratio of means (a calibration never mirrors a cloud). NaN when no row is left."""
    p = np.asarray(pred_points, np.float64).reshape(-1, 3)
    g = np.asarray(gt_points, np.float64).reshape(-1, 3)
    ok = np.isfinite(p).all(axis=1) & np.isfinite(g).all(axis=1)
    den = float((p[ok] * p[ok]).sum())
    if not den > 0:
        return float("nan")
    s = float((p[ok] * g[ok]).sum() / den)
    if s > 0:
        return s
    return float(np.linalg.norm(g[ok], axis=1).mean() / np.linalg.norm(p[ok], axis=1).mean())


def _ph_diff(pred, gt, mask):
    p, g = np.asarray(pred, np.float64), np.asarray(gt, np.float64)
    m = np.ones(p.shape, bool) if mask is None else np.broadcast_to(
        np.asarray(mask, bool).reshape(np.shape(mask) + (1,) * (p.ndim - np.ndim(mask))), p.shape)
    m = m & np.isfinite(p) & np.isfinite(g)
    return p[m] - g[m]


def _mean(x, power=1) -> float:
    return float(np.mean(np.abs(x) ** power)) if x.size else float("nan")


def ph_l1_px(pred, gt, mask=None) -> float:
    """Mean ``|ph - ph*|`` in pixels over the mask pixels (pass front and back maps stacked
    along a new last axis to score both: they are flattened together)."""
    return _mean(_ph_diff(pred, gt, mask))


def ph_mse_px2(pred, gt, mask=None) -> float:
    """Mean ``(ph - ph*)²`` in pixels² over the same pixels as :func:`ph_l1_px`."""
    return _mean(_ph_diff(pred, gt, mask), 2)


def _lat_diff_deg(pred, gt, mask):
    m = _mask(mask, pred, gt)
    return np.degrees(np.asarray(pred, np.float64)[m] - np.asarray(gt, np.float64)[m])


def latitude_l1_deg(pred, gt, mask=None) -> float:
    """Mean ``|λ - λ*|`` in degrees over the mask pixels (inputs in radians)."""
    return _mean(_lat_diff_deg(pred, gt, mask))


def latitude_mse_deg2(pred, gt, mask=None) -> float:
    """Mean ``(λ - λ*)²`` in degrees² over the mask pixels (inputs in radians)."""
    return _mean(_lat_diff_deg(pred, gt, mask), 2)


def _up_angle_deg(pred_x, pred_y, gt_x, gt_y, mask):
    m = _mask(mask, pred_x, pred_y, gt_x, gt_y)
    px, py = np.asarray(pred_x, np.float64)[m], np.asarray(pred_y, np.float64)[m]
    gx, gy = np.asarray(gt_x, np.float64)[m], np.asarray(gt_y, np.float64)[m]
    return np.degrees(np.arctan2(np.abs(px * gy - py * gx), px * gx + py * gy))


def up_l1_deg(pred_x, pred_y, gt_x, gt_y, mask=None) -> float:
    """Mean angle between predicted and true up vectors in degrees (``atan2(|u×u*|, u·u*)``,
    in [0, 180]; inputs need not be unit) over the mask pixels."""
    return _mean(_up_angle_deg(pred_x, pred_y, gt_x, gt_y, mask))


def up_mse_deg2(pred_x, pred_y, gt_x, gt_y, mask=None) -> float:
    """Mean squared angle (degrees²) between predicted and true up vectors over the mask pixels."""
    return _mean(_up_angle_deg(pred_x, pred_y, gt_x, gt_y, mask), 2)


def aggregate(per_image) -> dict:
    """Mean and median over images of per-image values (NaN images ignored; ``n`` counts the rest)."""
    x = np.asarray(per_image, np.float64)
    x = x[np.isfinite(x)]
    if not x.size:
        return {"mean": float("nan"), "median": float("nan"), "n": 0}
    return {"mean": float(x.mean()), "median": float(np.median(x)), "n": int(x.size)}


def bootstrap_ratio_ci(num, den, samples: int = BOOTSTRAP_SAMPLES, seed: int = BOOTSTRAP_SEED,
                       level: float = 0.95) -> tuple[float, float]:
    """Percentile bootstrap interval of ``Σ num / Σ den`` over resampled groups (objects).

    ``num``, ``den``: ``(n_groups,)`` per-group sums (e.g. the sum of a per-view metric over an
    object's views and the object's view count, which makes the statistic the mean over views;
    or an object's LSIV squared errors and pixel count). Groups are drawn with replacement
    ``samples`` times with a fixed ``seed``; returns the ``(1 - level) / 2`` and ``(1 + level)
    / 2`` quantiles (NaN, NaN without a group; a single group gives its value twice)."""
    num = np.asarray(num, np.float64)
    den = np.asarray(den, np.float64)
    n = len(num)
    if not n or not (den > 0).any():
        return float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    draws = rng.integers(0, n, size=(int(samples), n))
    w = np.zeros((int(samples), n))
    np.add.at(w, (np.repeat(np.arange(int(samples)), n), draws.ravel()), 1.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        stat = (w @ num) / (w @ den)
    stat = stat[np.isfinite(stat)]
    if not stat.size:
        return float("nan"), float("nan")
    a = (1.0 - level) / 2
    lo, hi = np.quantile(stat, [a, 1.0 - a])
    return float(lo), float(hi)


def pitch_split(pitch_deg, reference_deg: float | None = None) -> np.ndarray:
    """Bucket per image: ``"small"`` if ``|pitch - ref| < 10°``, ``"medium"`` if 10-30°,
    ``"large"`` if > 30° (a pitch exactly at 10° / 30° goes to medium), with ``ref`` the mean
    ground-truth pitch of the evaluated images unless given."""
    p = np.asarray(pitch_deg, np.float64)
    ref = float(np.mean(p)) if reference_deg is None else float(reference_deg)
    d = np.abs(p - ref)
    lo, hi = PITCH_SPLIT_DEG
    return np.where(d < lo, "small", np.where(d <= hi, "medium", "large"))
