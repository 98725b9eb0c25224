"""Metrics on hand-made cases with known answers."""
import numpy as np
import pytest

from orgdata.geometry import metrics as M


def test_scaled_shifted_depth_is_perfect():
    rng = np.random.default_rng(0)
    gt = rng.uniform(1, 5, (20, 30))
    mask = rng.random((20, 30)) > 0.3
    pred = (gt - 0.7) / 3.0
    pred[~mask] = 1e6  # outside the mask: must not matter
    assert M.scale_shift(pred, gt, mask) == pytest.approx((3.0, 0.7))
    assert M.abs_rel(pred, gt, mask) == pytest.approx(0.0, abs=1e-12)
    assert M.delta1(pred, gt, mask) == 1.0
    assert M.abs_rel(pred, gt, mask, align=False) > 0.5


def test_abs_rel_and_delta1_known_values():
    gt = np.array([[1.0, 2.0, 4.0, 8.0]])
    pred = gt * np.array([[1.1, 1.1, 1.3, 1.3]])
    # without alignment: |d - d*|/d* = 0.1, 0.1, 0.3, 0.3 → 0.2; ratios 1.1,1.1,1.3,1.3 → δ1 = 0.5
    assert M.abs_rel(pred, gt, align=False) == pytest.approx(0.2)
    assert M.delta1(pred, gt, align=False) == 0.5
    nan_gt = gt.copy()
    nan_gt[0, 3] = np.nan  # NaN pixels are dropped
    assert M.abs_rel(pred, nan_gt, align=False) == pytest.approx((0.1 + 0.1 + 0.3) / 3)


def test_chamfer_translated_cloud():
    g = np.stack(np.meshgrid(*(np.arange(5.0) * 10,) * 3, indexing="ij"), -1).reshape(-1, 3)
    t = np.array([0.3, -0.4, 0.0])  # |t| = 0.5, far below the 10-unit spacing
    assert M.chamfer_distance(g + t, g) == pytest.approx(2 * 0.25)
    assert M.chamfer_distance(g, g) == 0.0
    # asymmetric case: one extra far point in a adds its squared distance / n_a
    a = np.vstack([g, [[0.0, 0.0, -3.0]]])
    assert M.chamfer_distance(a, g) == pytest.approx(9.0 / len(a) + 9.0 / len(g) * 0)


def test_lsiv_invariant_to_scale_and_depth_shift():
    rng = np.random.default_rng(1)
    G = rng.uniform(-1, 1, (16, 16, 3)) + [0, 0, 5]
    mask = np.zeros((16, 16), bool)
    mask[2:7, 2:7] = True
    mask[9:15, 8:15] = True  # two regions, each with its own scale and shift
    P = G.copy()
    P[:8] = 2.5 * G[:8] + [0, 0, 1.0]
    P[8:] = 0.3 * G[8:] - [0, 0, 2.0]
    sse, n = M.lsiv_terms(P, G, mask)
    assert n == mask.sum() and sse == pytest.approx(0.0, abs=1e-18)
    # a lateral shift is not forgiven: known value for one region
    m1 = np.zeros((16, 16), bool)
    m1[2:7, 2:7] = True
    Q = G + [0.2, 0, 0]
    sd = G[m1][:, 0].std(ddof=1) + 1e-8  # OASIS: ddof=1 over the valid ground truth, once per image
    val = M.lsiv(Q, G, m1)
    # exact optimum: solve the same 2-parameter least squares by lstsq
    p, g = Q[m1], G[m1] / sd
    A = np.zeros((3 * len(p), 2))
    A[:, 0] = p.ravel()
    A[2::3, 1] = 1
    x, *_ = np.linalg.lstsq(A, g.ravel(), rcond=None)
    expect = ((A @ x - g.ravel()) ** 2).sum() / len(p)
    assert val == pytest.approx(expect, rel=1e-9) and val > 0


def test_field_l1s():
    rng = np.random.default_rng(2)
    ang = rng.uniform(-np.pi, np.pi, (10, 10))
    rot = ang + np.radians(5.0)
    assert M.up_l1_deg(np.cos(rot), np.sin(rot), np.cos(ang), np.sin(ang)) == pytest.approx(5.0)
    # non-unit inputs are fine; rotation the other way is also 5°
    rot = ang - np.radians(5.0)
    assert M.up_l1_deg(3 * np.cos(rot), 3 * np.sin(rot), np.cos(ang), np.sin(ang)) == pytest.approx(5.0)
    lat = rng.uniform(-1, 1, (10, 10))
    assert M.latitude_l1_deg(lat + np.radians(2.0), lat) == pytest.approx(2.0)
    ph = rng.uniform(0, 50, (10, 10, 2))
    mask = np.zeros((10, 10), bool)
    mask[:5] = True
    assert M.ph_l1_px(ph + 1.5, ph, mask) == pytest.approx(1.5)
    assert M.ph_l1_px(ph[..., 0] - 2.0, ph[..., 0], mask) == pytest.approx(2.0)


def test_aggregate_and_pitch_split():
    agg = M.aggregate([1.0, 2.0, 10.0, np.nan])
    assert agg == {"mean": pytest.approx(13 / 3), "median": 2.0, "n": 3}
    split = M.pitch_split([-20.0, -15.0, -25.0, 20.0, -45.0])  # mean -17
    assert list(split) == ["small", "small", "small", "large", "medium"]
    assert list(M.pitch_split([0.0, 10.0, 31.0], reference_deg=0.0)) == ["small", "medium", "large"]


def test_leres_scale_and_calibrated_chamfer_by_hand():
    # two points; the prediction is the truth at the wrong scale plus an error
    P = np.array([[1.0, 0.0, 0.0], [0.0, 2.0, 0.0]])
    G = np.array([[2.0, 0.0, 0.0], [0.0, 3.0, 0.0]])
    # s* = Σ<p, g> / Σ|p|² = (2 + 6) / (1 + 4) = 1.6
    assert M.leres_scale(P, G) == pytest.approx(1.6)
    # raw CD: nearest neighbours are the partners; |p-g|² = 1 and 1 → 1 + 1 = 2
    assert M.chamfer_distance(P, G) == pytest.approx(2.0)
    # calibrated: 1.6 P = (1.6, 0, 0), (0, 3.2, 0): squared errors 0.16 and 0.04 → mean 0.1, twice
    assert M.chamfer_distance(1.6 * P, G) == pytest.approx(0.2)
    # an exactly scaled cloud calibrates to zero; non-finite rows are ignored
    Q = np.vstack([0.25 * G, [np.nan, 0, 0]])
    assert M.leres_scale(Q, np.vstack([G, [1.0, 1.0, 1.0]])) == pytest.approx(4.0)
    assert np.isnan(M.leres_scale(np.zeros((3, 3)), G[:1].repeat(3, 0)))


def test_field_mse_and_ph_mse():
    rng = np.random.default_rng(3)
    ang = rng.uniform(-np.pi, np.pi, (8, 8))
    d = np.where(rng.random((8, 8)) < 0.5, 3.0, -1.0)  # degrees, both signs
    rot = ang + np.radians(d)
    assert M.up_mse_deg2(np.cos(rot), np.sin(rot), np.cos(ang), np.sin(ang)) == pytest.approx(np.mean(d ** 2))
    lat = rng.uniform(-1, 1, (8, 8))
    assert M.latitude_mse_deg2(lat + np.radians(d), lat) == pytest.approx(np.mean(d ** 2))
    ph = rng.uniform(0, 50, (8, 8))
    assert M.ph_mse_px2(ph + d, ph) == pytest.approx(np.mean(d ** 2))


def test_disparity_alignment():
    rng = np.random.default_rng(4)
    gt = rng.uniform(1, 5, (12, 12))
    disp = 4.0 / gt + 0.3        # inverse depth with another scale and shift
    aligned = M.align_depth(disp, gt, kind="disparity")
    np.testing.assert_allclose(aligned, gt, rtol=1e-10)
    assert M.abs_rel(disp, gt, kind="disparity") == pytest.approx(0.0, abs=1e-10)
    assert M.delta1(disp, gt, kind="disparity") == 1.0
    # treated as a depth it is badly wrong (depth and disparity are not affinely related)
    assert M.abs_rel(disp, gt) > 0.05
    # a disparity the fit pushes to ≤ 0 becomes a capped far depth, never inf / NaN
    bad = disp.copy()
    bad[0, 0] = -50.0
    a = M.align_depth(bad, gt, kind="disparity")
    assert np.isfinite(a).all() and a.max() <= M.DISPARITY_DEPTH_CAP * gt.max() * (1 + 1e-12)
    with pytest.raises(ValueError, match="kind"):
        M.align_depth(disp, gt, kind="inverse")
