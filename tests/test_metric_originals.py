"""Each metric of orgdata.geometry.metrics against a small, independent transcription of the
function it is named after, on fixed inputs, equal to float tolerance; or the deliberate
difference, with its measured size (docs/reconstruct.md, "What the definitions rest on").

Sources (read from the repositories' snapshots):
- OASIS LSIV: princeton-vl/oasis @ 5835d24c331d78e91becba29f7e4a53ccd3e376e,
  experiments/depth/valid2.py `metric_gt_no_order` and eval/metric_depth/surface_wise_3D_MSE.py
  (`obtain_surface_ids`, `back_project`, `closed_form_solution`, `surface_wise_3D_MSE_no_order`).
- LeReS: aim-uofa/AdelaiDepth @ d85181982bd2a42c912fd8a48c40cdc7ec71d553,
  LeReS/Train/lib/utils/evaluate_depth_error.py `recover_metric_depth`, `evaluate_rel_err`.
- MiDaS: isl-org/MiDaS @ 454597711a62eabcbf7d1e89f3fb9f569051ac9b holds no evaluation code; the
  authors' evaluation (`BadPixelMetric`: disparity scale-and-shift, `depth_cap`) is the
  gist ranftlr/a1c7a24ebb24ce0e2f2ace5bce917022, read in the copies the code search holds.
- PyTorch3D `chamfer_distance` (pytorch3d/loss/chamfer.py, default reductions), read through the
  code search (no snapshot pinned).
"""
import numpy as np
import pytest
from scipy import ndimage

from orgdata.geometry import metrics as M

# --- transcriptions (numpy; cv2.connectedComponents(connectivity=4) → ndimage.label, 4-connected) ---


def _oasis_obtain_surface_ids(gt_depth):
    valid = (gt_depth > 0).astype(np.uint8)
    ids, _ = ndimage.label(valid, structure=ndimage.generate_binary_structure(2, 1))
    ids = ids.astype(np.uint8)
    ids[gt_depth <= 0] = 0
    for i in np.unique(ids):
        if np.sum(ids == i) < 10:
            ids[ids == i] = 0
    return ids


def _oasis_back_project(depth, f, surface_ids, b_normalize=False):
    h, w = depth.shape[:2]
    xv, yv = np.meshgrid(np.linspace(0, w - 1, w), np.linspace(0, h - 1, h))
    mask = surface_ids > 0
    xv -= 0.5 * w
    yv -= 0.5 * h
    X = xv[mask] / (f + 1e-8) * depth[mask]
    Y = yv[mask] / (f + 1e-8) * depth[mask]
    Z = depth[mask]
    XYZ = np.stack([X, Y, Z]).transpose()
    if b_normalize:
        XYZ /= (np.std(X, ddof=1) + 1e-8)
    sid = np.stack([surface_ids[mask]] * 3).transpose()
    return XYZ, sid


def _oasis_closed_form_solution(pred, gt):
    n = gt.shape[0] + 1e-8
    x1, y1, z1 = gt[:, 0], gt[:, 1], gt[:, 2]
    x2, y2, z2 = pred[:, 0], pred[:, 1], pred[:, 2]
    den = np.sum(x1 ** 2) + np.sum(y1 ** 2) + np.sum(z1 ** 2) - np.sum(z1) * np.sum(z1) / n
    scale = (np.sum(x1 * x2) + np.sum(y1 * y2) + np.sum(z1 * z2) - np.sum(z1) * np.sum(z2) / n) / den
    delta = (np.sum(z2) - scale * np.sum(z1)) / n
    temp = scale * gt
    temp[:, -1] += delta
    return np.sum(np.square(temp - pred))


def _oasis_surface_wise_3d_mse_no_order(pred, gt, focal_pred, focal_gt, surface_ids):
    n_pixel = float(np.sum(surface_ids > 0))
    xyz_pred, _ = _oasis_back_project(pred, focal_pred, surface_ids, b_normalize=True)
    xyz_gt, sid = _oasis_back_project(gt, focal_gt, surface_ids, b_normalize=False)
    loss = 0.0
    for s in [i for i in np.unique(sid) if i != 0]:
        m = sid == s
        loss += _oasis_closed_form_solution(xyz_pred[m].reshape(-1, 3), xyz_gt[m].reshape(-1, 3))
    return loss, n_pixel


def _oasis_metric_gt_no_order(gt_np, pred_np, focal_pred, focal_gt):
    """valid2.py: the ground truth goes in as `pred` (normalised), the prediction as `gt`."""
    ids = _oasis_obtain_surface_ids(gt_np)
    return _oasis_surface_wise_3d_mse_no_order(pred=gt_np, gt=pred_np, focal_pred=focal_gt, focal_gt=focal_pred,
                                               surface_ids=ids)


def _leres_recover_metric_depth(pred, gt, mask0=None):
    mask = gt > 1e-8
    if mask0 is not None and mask0.sum() > 0:
        mask = mask & (mask0 > 0)
    a, b = np.polyfit(pred[mask], gt[mask], deg=1)
    if a > 0:
        return a * pred + b
    return pred * (np.mean(gt[mask]) / np.mean(pred[mask]))


def _leres_abs_rel_delta1(pred, gt):
    """evaluate_rel_err, one image: pixels with gt and pred > 1e-9."""
    m = (gt > 1e-9) & (pred > 1e-9)
    g, p = gt[m], pred[m]
    ratio = np.amax(np.stack([g / p, p / g]), axis=0)
    return np.mean(np.abs(g - p) / g), np.mean(ratio < 1.25)


def _midas_bad_pixel(prediction, target, mask, depth_cap, threshold=1.25):
    """BadPixelMetric.__call__ for one image, numpy."""
    target_disparity = np.zeros_like(target)
    target_disparity[mask == 1] = 1.0 / target[mask == 1]
    a_00 = np.sum(mask * prediction * prediction)
    a_01 = np.sum(mask * prediction)
    a_11 = np.sum(mask)
    b_0 = np.sum(mask * prediction * target_disparity)
    b_1 = np.sum(mask * target_disparity)
    det = a_00 * a_11 - a_01 * a_01
    scale, shift = ((a_11 * b_0 - a_01 * b_1) / det, (-a_01 * b_0 + a_00 * b_1) / det) if det > 0 else (0.0, 0.0)
    aligned = scale * prediction + shift
    cap = 1.0 / depth_cap
    aligned[aligned < cap] = cap
    depth = 1.0 / aligned
    err = np.zeros_like(depth)
    err[mask == 1] = np.maximum(depth[mask == 1] / target[mask == 1], target[mask == 1] / depth[mask == 1])
    err[mask == 1] = err[mask == 1] > threshold
    return 100 * np.sum(err) / np.sum(mask), depth


def _pytorch3d_chamfer(x, y):
    """Default reductions: squared distances, mean over points, cham_x + cham_y."""
    d = ((x[:, None, :] - y[None, :, :]) ** 2).sum(-1)
    return d.min(axis=1).mean() + d.min(axis=0).mean()


# --- fixed inputs -----------------------------------------------------------------------------

H, W = 24, 32


def _scene(seed=0):
    """Ground-truth depth with two surfaces (one 4-connected only diagonally to a corner pixel),
    a 6-pixel speck OASIS drops, and background 0; a prediction with its own scale and errors."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:H, 0:W].astype(float)
    gt = np.zeros((H, W))
    a = (u > 2) & (u < 14) & (v > 3) & (v < 20)
    b = (u > 16) & (u < 29) & (v > 5) & (v < 22)
    gt[a] = 3.0 + 0.05 * u[a] + 0.02 * v[a]
    gt[b] = 5.0 - 0.04 * u[b] + 0.03 * v[b] ** 1.2
    gt[1:3, 20:23] = 4.0                       # 6 pixels: under OASIS's 10-pixel minimum
    gt[20, 14] = 4.1                           # touches region a only diagonally
    pred = np.where(gt > 0, 0.4 * gt + 0.3 + rng.normal(0, 0.05, gt.shape), 0.0)
    return gt, pred


def _points(depth, f):
    """Camera-frame points with OASIS's principal point (W/2, H/2) and focal f."""
    v, u = np.mgrid[0:H, 0:W].astype(float)
    return np.stack([(u - 0.5 * W) / f * depth, (v - 0.5 * H) / f * depth, depth], -1)


def test_lsiv_equals_oasis_metric_gt_no_order():
    gt, pred = _scene()
    f_gt, f_pred = 30.0, 41.0                  # the prediction's own focal length
    loss, n_pixel = _oasis_metric_gt_no_order(gt, pred, f_pred, f_gt)
    sse, n = M.lsiv_terms(_points(pred, f_pred), _points(gt, f_gt), gt > 0)
    assert n == n_pixel and n < (gt > 0).sum()  # the speck (and the diagonal pixel) dropped
    assert sse == pytest.approx(loss, rel=1e-6)
    # and on a second, noisier scene
    gt, pred = _scene(1)
    pred = np.where(gt > 0, 1.0 / np.maximum(gt, 1e-3) + 0.2, 0.0)  # a wrong shape
    loss, n_pixel = _oasis_metric_gt_no_order(gt, pred, 35.0, 35.0)
    sse, n = M.lsiv_terms(_points(pred, 35.0), _points(gt, 35.0), gt > 0)
    assert (sse, n) == (pytest.approx(loss, rel=1e-6), n_pixel)


def test_lsiv_holes_in_a_prediction_do_not_split_regions():
    """OASIS's predictions are dense; here a prediction's holes are left out of the fit and the
    count (the coverage column reports them), the regions stay those of the ground truth."""
    gt, pred = _scene()
    P, G = _points(pred, 30.0), _points(gt, 30.0)
    holes = np.zeros((H, W), bool)
    holes[::3, ::3] = True                     # a NaN grid
    Ph = np.where(holes[..., None], np.nan, P)
    sse, n = M.lsiv_terms(Ph, G, gt > 0)
    full_sse, full_n = M.lsiv_terms(P, G, gt > 0)
    assert n == full_n - (holes & (_oasis_obtain_surface_ids(gt) > 0)).sum()
    assert sse / n == pytest.approx(full_sse / full_n, rel=0.5)   # the same order, not 1000×


def test_depth_alignment_equals_leres_recover_metric_depth():
    gt, pred = _scene()
    m = gt > 0
    ours = M.align_depth(pred, gt, m)
    np.testing.assert_allclose(ours[m], _leres_recover_metric_depth(pred, gt, m)[m], rtol=1e-10)
    inverted = np.where(m, 10.0 - gt, 0.0)      # slope < 0: LeReS's fallback
    np.testing.assert_allclose(M.align_depth(inverted, gt, m)[m],
                               _leres_recover_metric_depth(inverted, gt, m)[m], rtol=1e-10)


def test_abs_rel_delta1_equal_leres_per_image():
    gt, pred = _scene()
    m = gt > 0
    aligned = _leres_recover_metric_depth(pred, gt, m)
    rel, d1 = _leres_abs_rel_delta1(np.where(m, aligned, 0.0), np.where(m, gt, 0.0))
    assert M.abs_rel(aligned, gt, m, align=False) == pytest.approx(rel, rel=1e-12)
    assert M.delta1(aligned, gt, m, align=False) == pytest.approx(d1, rel=1e-12)
    # deliberate difference: an aligned depth ≤ 0 is a miss here; LeReS drops the pixel
    a = aligned.copy()
    a[m.nonzero()[0][:20], m.nonzero()[1][:20]] = -1.0
    _, d1_leres = _leres_abs_rel_delta1(np.where(m, a, 0.0), np.where(m, gt, 0.0))
    ours = M.delta1(a, gt, m, align=False)
    assert ours == pytest.approx(d1_leres * (m.sum() - 20) / m.sum(), rel=1e-12) and ours < d1_leres


def test_disparity_alignment_equals_midas_bad_pixel():
    gt, _ = _scene()
    m = (gt > 0).astype(float)
    rng = np.random.default_rng(5)
    disp = np.where(gt > 0, 2.0 / np.maximum(gt, 1e-9) + 0.1 + rng.normal(0, 0.02, gt.shape), 0.0)
    # orgdata's cap is 10 × the view's farthest true depth: the same as MiDaS's with that depth_cap
    bad, depth = _midas_bad_pixel(disp, gt, m, depth_cap=M.DISPARITY_DEPTH_CAP * gt.max())
    ours = M.align_depth(disp, gt, gt > 0, kind="disparity")
    np.testing.assert_allclose(ours[gt > 0], depth[gt > 0], rtol=1e-9)
    assert 100 * (1 - M.delta1(disp, gt, gt > 0, kind="disparity")) == pytest.approx(bad, abs=1e-9)
    # deliberate difference: MiDaS caps at a fixed depth per dataset (NYU: 10, in metres); a scene
    # in other units (here 4× farther: 12-22) is clipped whole by it, not by the relative cap
    far = 4.0 * gt
    disp = np.where(far > 0, 2.0 / np.maximum(far, 1e-9) + 0.1 + rng.normal(0, 0.002, gt.shape), 0.0)
    bad_nyu, _ = _midas_bad_pixel(disp, far, m, depth_cap=10.0)
    bad_ours = 100 * (1 - M.delta1(disp, far, far > 0, kind="disparity"))
    assert bad_nyu > 50.0 and bad_ours < 5.0, (bad_nyu, bad_ours)


def test_chamfer_equals_pytorch3d_default():
    rng = np.random.default_rng(7)
    a, b = rng.normal(0, 1, (300, 3)), rng.normal(0.2, 1.1, (170, 3))
    assert M.chamfer_distance(a, b) == pytest.approx(_pytorch3d_chamfer(a, b), rel=1e-12)
