"""``orgdata eval``: the evaluation protocol (the paper's Table 4 layout) for ORG predictions and
external depth estimators, against ground-truth views, beside trivial references.

docs/reconstruct.md ("`orgdata eval`") states every definition, which metrics separate models on
object-centric views and how the numbers relate to the paper's Table 4; the summary:

Views: the ground truth's views of ``split`` under the split of the run that made the
checkpoint (:mod:`orgdata.tools.runsplit`: its split seed or qc index), by default its **test**
split. Views of objects the run trained on are refused unless ``include_train``; a
``checkpoint`` of another run than the one the predictions record is refused. Views without an
input are listed as missing, views whose input is unusable as failed, never fatal; **every row
(methods and references) is scored on the same views**, those every method could be scored on,
and each method's coverage is reported (``result["problems"]`` is non-empty when a method missed
views: ``orgdata eval`` exits 1).

Methods (rows): ``ORG`` (predicted pixel heights + the camera recovered from the predicted
fields, :func:`~orgdata.geometry.from_fields.geometry_from_labels`); ``ORG ph + constant camera``;
``<estimator> + <camera>`` for external depth/disparity maps. References, computed on every view
some method was scored on: :data:`REFERENCE_FLAT` (a constant depth map through the external
estimators' path, constant camera) and :data:`REFERENCE_MEAN` (the mean ground-truth pixel
heights, latitude and up direction of the evaluated views as constant maps, reprojected with
the constant camera). The constant camera is fixed (:data:`EYEBALLED_CAMERA`), never derived
from the ground truth.

Per view, over the ground-truth object mask ``M`` (object pixels with a finite depth), every
method's front depth gets the same scale-and-shift fit onto the true depth (LeReS's
``recover_metric_depth``: scale only when the slope is ≤ 0; for a disparity in disparity space):
AbsRel, δ1, depth nRMSE and ``CD s+t`` use that aligned depth; LSIV (OASIS) fits the method's own
cloud per ground-truth region; ``CD LeReS`` scale-calibrates the method's own cloud (the LeReS protocol: the shift is the
method's); ``CD raw`` is the own cloud as it is (methods with a scale of their own only). Field
and camera errors as in :mod:`orgdata.geometry.metrics`. Aggregates: mean and median over views
(LSIV: Σ sse / Σ pixels), with a 95 % bootstrap interval over objects (fixed seed; only from
:data:`~orgdata.geometry.metrics.MIN_CI_OBJECTS` objects on), for all views and the small /
medium / large pitch split.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import json
from tqdm import tqdm

from ..errors import ParameterError
from ..dataset.format import ViewRow, camera_of
from ..geometry import metrics as M
from ..geometry.camera import Camera
from ..geometry.fields import perspective_fields
from ..geometry.from_fields import FIELD_CHANNELS, camera_from_fields, geometry_from_labels, place_camera
from .runsplit import RunSplit, SplitRefused, run_split, run_dir_of
from ..dataset.reader import Dataset
from ..dataset.viewfiles import find_view_file, read_camera, read_map, view_stem
from ..dataset.splits import ViewIndex

__all__ = ["EYEBALLED_CAMERA", "METRICS", "GEOMETRY_METRICS", "FIELD_METRICS", "CD_MAX_POINTS",
           "REFERENCE_FLAT", "REFERENCE_MEAN", "REFERENCES", "Truth", "Estimate", "MeanReference",
           "truth_of", "org_estimate", "depth_estimate", "flat_estimate", "mean_estimate",
           "mean_reference", "score", "evaluate", "evaluate_rows", "evaluate_datasets", "format_table",
           "constant_camera", "SplitRefused", "NothingInCommon"]

#: The baseline's fixed camera (degrees): an eyeballed everyday photo, not a dataset statistic.
EYEBALLED_CAMERA = {"vfov_deg": 50.0, "pitch_deg": -20.0, "roll_deg": 0.0}
CD_MAX_POINTS = 20000
REFERENCE_FLAT = "reference: flat depth + constant camera"
REFERENCE_MEAN = "reference: mean ph and fields + constant camera"
REFERENCES = (REFERENCE_FLAT, REFERENCE_MEAN)

#: key → (table header, lower is better)
GEOMETRY_METRICS = {
    "abs_rel_pct": ("AbsRel %", True), "delta1_pct": ("δ1 %", False), "depth_nrmse": ("depth nRMSE", True),
    "lsiv": ("LSIV", True), "chamfer_leres": ("CD LeReS", True), "chamfer_st": ("CD s+t", True),
    "chamfer": ("CD raw", True), "coverage_pct": ("cover %", False),
}
FIELD_METRICS = {
    "ph_l1_px": ("ph L1 px", True), "ph_mse_px2": ("ph MSE px²", True),
    "latitude_l1_deg": ("lat L1°", True), "latitude_mse_deg2": ("lat MSE °²", True),
    "up_l1_deg": ("up L1°", True), "up_mse_deg2": ("up MSE °²", True),
    "vfov_abs_err_deg": ("|Δvfov|°", True), "pitch_abs_err_deg": ("|Δpitch|°", True),
    "roll_abs_err_deg": ("|Δroll|°", True),
}
METRICS = {**GEOMETRY_METRICS, **FIELD_METRICS}
_MEDIANS = ("abs_rel_pct", "depth_nrmse", "chamfer_leres", "chamfer_st", "ph_l1_px", "latitude_l1_deg",
            "up_l1_deg")


def _f64(a):
    return np.asarray(a, dtype=np.float64)


def _strided(p: np.ndarray, n: int) -> np.ndarray:
    return p if len(p) <= n else p[(np.arange(n) * (len(p) / n)).astype(np.int64)]


def constant_camera(width: int, height: int, spec: dict = EYEBALLED_CAMERA) -> Camera:
    """The baseline camera for an image of that size (yaw 0, at the origin)."""
    return Camera.from_angles(width, height, spec["vfov_deg"], spec["pitch_deg"], spec["roll_deg"], 0.0)


def _centred(camera: Camera) -> Camera:
    """The camera with yaw 0 at the origin: the frame of the camera-centred clouds."""
    c = place_camera(camera)
    return Camera(c.width, c.height, c.K, c.R)


def _nan_points(valid, pts):
    return np.where(valid[..., None], pts, np.nan)


@dataclass
class Truth:
    """Ground truth of one view, prepared once for every method: ``camera`` (yaw 0, at the
    origin), ``mask`` (object ∩ finite depth), ``depth`` (front, camera z-depth), ``cam_points``
    (camera-frame front points for LSIV), ``front`` / ``back`` (camera-centred, world-axes,
    scale-free points, NaN where none), ``cloud`` (strided, for Chamfer) and the labels."""

    row: ViewRow
    camera: Camera
    camera_height: float
    mask: np.ndarray
    depth: np.ndarray
    cam_points: np.ndarray
    front: np.ndarray
    back: np.ndarray
    cloud: np.ndarray


def truth_of(gt: ViewRow) -> Truth:
    true_cam = camera_of(gt)
    h = float(true_cam.position[2])
    if not h > 0:
        raise ValueError(f"ground truth {gt.object_id}:{gt.view}: camera height {h} is not above the ground")
    cam = _centred(true_cam)
    lab = gt.labels
    d_f, d_b = _f64(lab["depth_front"]), _f64(lab["depth_back"])
    obj = gt.mask
    m = obj & np.isfinite(d_f) & (d_f > 0)
    mb = obj & np.isfinite(d_b) & (d_b > 0)
    rays = cam.rays(world=True)
    front = _nan_points(m, np.nan_to_num(d_f)[..., None] * rays / h)
    back = _nan_points(mb, np.nan_to_num(d_b)[..., None] * rays / h)
    cam_pts = _nan_points(m, np.nan_to_num(d_f)[..., None] * cam.rays(world=False))
    cloud = np.concatenate([front[m], back[mb]])
    return Truth(gt, cam, h, m, d_f, cam_pts, front, back, _strided(cloud, CD_MAX_POINTS))


@dataclass
class Estimate:
    """What a method says about one view: its ``camera`` (yaw 0, at the origin), its front
    ``depth`` as it gives it (``kind`` ``"depth"``: camera z-depth up to the method's own scale;
    ``"disparity"``: inverse depth up to scale and shift; NaN where none), the back depth in the
    front's units (ORG; None for a depth map), whether ``own_scale`` (the depth is in camera
    heights without any ground truth, e.g. ORG's scale-free frame; a depth map's units are
    arbitrary), the fields to score and the pixel heights (or None)."""

    camera: Camera
    depth: np.ndarray
    kind: str
    depth_back: np.ndarray | None
    own_scale: bool
    fields: tuple[np.ndarray, np.ndarray, np.ndarray]
    ph: tuple[np.ndarray, np.ndarray] | None


def _check_pred(pred: ViewRow, gt: ViewRow):
    lab = pred.labels
    for k in FIELD_CHANNELS:
        if k not in lab:
            raise ValueError(f"prediction lacks channel {k!r}")
        if lab[k].shape != (gt.height, gt.width):
            raise ValueError(f"channel {k} is {lab[k].shape[1]}x{lab[k].shape[0]}, the ground truth "
                             f"is {gt.width}x{gt.height}")


def org_estimate(pred: ViewRow, truth: Truth, camera: Camera | None = None) -> Estimate:
    """ORG: the prediction's pixel heights with the camera recovered from its fields (or the
    given ``camera``), via :func:`~orgdata.geometry.from_fields.geometry_from_labels` over the
    ground-truth object mask."""
    return _org_estimate(pred, truth, camera)[0]


def _labels_estimate(labels: dict, truth: Truth, camera: Camera | None, fields=None) -> tuple[Estimate, Camera]:
    """Pixel heights (+ fields) → geometry (recovered camera unless ``camera``): the estimate and
    the (uncentred) camera used. ``fields``: what to score as the method's fields (default the
    labels' own when the camera is recovered, else the camera's closed-form fields)."""
    geo = geometry_from_labels(labels, mask=truth.row.mask, camera=camera)
    depth = np.where(geo.front.valid, geo.front.depth, np.nan)
    back = np.where(geo.back.valid, geo.back.depth, np.nan)
    if fields is None:
        if camera is None:
            fields = (_f64(labels["latitude"]), _f64(labels["up_x"]), _f64(labels["up_y"]))
        else:
            pf = perspective_fields(geo.camera)
            fields = (pf.latitude, pf.up_x, pf.up_y)
    return Estimate(_centred(geo.camera), depth, "depth", back, True, fields,
                    (_f64(labels["ph_front"]), _f64(labels["ph_back"]))), geo.camera


def _org_estimate(pred: ViewRow, truth: Truth, camera: Camera | None) -> tuple[Estimate, Camera]:
    """:func:`org_estimate` and the (uncentred) camera it used: the recovered one is what
    ``--camera recovered`` needs for the same view."""
    _check_pred(pred, truth.row)
    return _labels_estimate(pred.labels, truth, camera)


def depth_estimate(depth_map: np.ndarray, kind: str, camera: Camera, truth: Truth) -> Estimate:
    """An external depth (or disparity) map, over the object mask, with ``camera``: its values
    as they are (the alignment happens in :func:`score`, the same for every method)."""
    H, W = truth.row.height, truth.row.width
    d = _f64(depth_map)
    if d.shape != (H, W):
        raise ValueError(f"the map is {d.shape[1]}x{d.shape[0]}, the ground truth is {W}x{H}")
    if kind not in M.DEPTH_KINDS:
        raise ValueError(f"kind must be one of {M.DEPTH_KINDS}, got {kind!r}")
    if (camera.height, camera.width) != (H, W):
        raise ValueError(f"the camera is {camera.width}x{camera.height}, the ground truth is {W}x{H}")
    cam = _centred(camera)
    pf = perspective_fields(cam)
    with np.errstate(invalid="ignore"):
        est = np.where(truth.row.mask & np.isfinite(d), d, np.nan)
    return Estimate(cam, est, kind, None, False, (pf.latitude, pf.up_x, pf.up_y), None)


def flat_estimate(truth: Truth) -> Estimate:
    """:data:`REFERENCE_FLAT`: a constant depth map (a fronto-parallel plane once aligned) with
    the constant camera, through the same path as any external depth map."""
    H, W = truth.row.height, truth.row.width
    return depth_estimate(np.ones((H, W)), "depth", constant_camera(W, H), truth)


@dataclass(frozen=True)
class MeanReference:
    """The mean predictor: the mean ground-truth front and back pixel heights (px) over the
    object pixels of the evaluated views, their mean latitude (radians) and mean up direction
    (unit ``(up_x, up_y)``, image axes)."""

    ph_front_px: float
    ph_back_px: float
    latitude_rad: float
    up_x: float
    up_y: float

    def to_dict(self) -> dict:
        return {"ph_front_px": self.ph_front_px, "ph_back_px": self.ph_back_px,
                "latitude_deg": float(np.degrees(self.latitude_rad)), "up_x": self.up_x, "up_y": self.up_y}


def _mean_sums(r: ViewRow) -> np.ndarray:
    """One ground-truth view's share of :func:`mean_reference`: sums and counts ``(8,)``."""
    acc = np.zeros(8)
    lab, m = r.labels, r.mask
    for j, k in enumerate(("ph_front", "ph_back", "latitude")):
        x = _f64(lab[k])[m]
        x = x[np.isfinite(x)]
        acc[2 * j] += x.sum()
        acc[2 * j + 1] += x.size
    ux, uy = _f64(lab["up_x"])[m], _f64(lab["up_y"])[m]
    ok = np.isfinite(ux) & np.isfinite(uy)
    n = np.hypot(ux[ok], uy[ok])
    n[n == 0] = 1.0
    acc[6] += (ux[ok] / n).sum()
    acc[7] += (uy[ok] / n).sum()
    return acc


def _mean_of_sums(acc: np.ndarray) -> MeanReference:
    mean = [acc[2 * j] / acc[2 * j + 1] if acc[2 * j + 1] else float("nan") for j in range(3)]
    norm = float(np.hypot(acc[6], acc[7]))
    ux, uy = (acc[6] / norm, acc[7] / norm) if norm > 0 else (0.0, -1.0)
    return MeanReference(float(mean[0]), float(mean[1]), float(mean[2]), float(ux), float(uy))


def mean_reference(rows) -> MeanReference:
    """:class:`MeanReference` of ground-truth ``rows`` (an iterable of ViewRow): pixel-weighted
    means over each view's object mask (finite values)."""
    return _mean_of_sums(sum((_mean_sums(r) for r in rows), np.zeros(8)))


def mean_estimate(ref: MeanReference, truth: Truth) -> Estimate:
    """:data:`REFERENCE_MEAN`: ``ref``'s constants as maps over the object mask, reprojected with
    the constant camera (constant fields describe no camera); its fields are the constants."""
    H, W = truth.row.height, truth.row.width
    obj = truth.row.mask
    lab = {"ph_front": np.where(obj, ref.ph_front_px, np.nan), "ph_back": np.where(obj, ref.ph_back_px, np.nan)}
    fields = (np.full((H, W), ref.latitude_rad), np.full((H, W), ref.up_x), np.full((H, W), ref.up_y))
    return _labels_estimate(lab, truth, constant_camera(W, H), fields)[0]


def _angle_err(a, b):
    return abs((a - b + 180.0) % 360.0 - 180.0)


def _own_depth(d: np.ndarray, kind: str) -> np.ndarray:
    """A method's depth in its own units: a disparity inverted where positive."""
    if kind == "depth":
        return d
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(d > 0, 1.0 / d, np.nan)


def _cloud(depth_front, depth_back, camera: Camera):
    """Camera-centred world-axes points ``(front, back | None)`` of z-depth maps (NaN where none)."""
    rays = camera.rays(world=True)
    out = []
    for d in (depth_front, depth_back):
        if d is None:
            out.append(None)
            continue
        with np.errstate(invalid="ignore"):
            v = np.isfinite(d) & (d > 0)
        out.append(_nan_points(v, np.nan_to_num(d)[..., None] * rays))
    return out


def _chamfer(front, back, truth: Truth, scale: float = 1.0) -> float:
    P = np.concatenate([p[np.isfinite(p).all(axis=-1)] for p in (front, back) if p is not None])
    if not len(P) or not len(truth.cloud) or not np.isfinite(scale):
        return float("nan")
    return M.chamfer_distance(scale * _strided(P, CD_MAX_POINTS), truth.cloud)


def score(est: Estimate, truth: Truth) -> dict:
    """Per-view values of :data:`METRICS` (plus ``lsiv_sse`` / ``lsiv_n``, ``leres_scale`` and
    ``gt_pitch_deg``) of ``est`` (docs/reconstruct.md states each)."""
    gt, m = truth.row, truth.mask
    gl = gt.labels
    h = truth.camera_height
    with np.errstate(invalid="ignore"):
        has = m & np.isfinite(est.depth)
    # one scale-and-shift fit onto the true depth for every method (AbsRel's fit)
    aligned = M.align_depth(est.depth, truth.depth, has, est.kind)
    with np.errstate(invalid="ignore"):
        vp = m & np.isfinite(aligned) & (aligned > 0)
    out = {  # the fit above, once: the metrics take the aligned depth as it is
        "abs_rel_pct": 100 * M.abs_rel(aligned, truth.depth, has, align=False),
        "delta1_pct": 100 * M.delta1(aligned, truth.depth, has, align=False),
        "depth_nrmse": M.depth_nrmse(aligned, truth.depth, has, align=False),
        "coverage_pct": 100 * float(vp.sum() / max(m.sum(), 1)),
    }
    # the fit's parameters (LeReS's recover_metric_depth: scale only when the slope is ≤ 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        target = truth.depth if est.kind == "depth" else 1.0 / truth.depth
        s_fit, t_fit, out["depth_fit_fallback"] = M.depth_fit(est.depth, target, has & (truth.depth > 0))
    # LSIV (OASIS): the method's own cloud, fitted per ground-truth region
    own = _own_depth(est.depth, est.kind)
    with np.errstate(invalid="ignore"):
        ov = has & np.isfinite(own) & (own > 0)
    pts = np.where(ov[..., None], np.nan_to_num(own)[..., None] * est.camera.rays(world=False), np.nan)
    sse, n = M.lsiv_terms(pts, truth.cam_points, m, ov)
    out["lsiv_sse"], out["lsiv_n"] = sse, n
    out["lsiv"] = sse / n if n else float("nan")
    # CD s+t: the aligned depth (the back surface with the front's s, t), in camera heights
    back_al = None
    if est.depth_back is not None and est.kind == "depth":
        back_al = s_fit * est.depth_back + t_fit if np.isfinite(s_fit) else None
    f_al, b_al = _cloud(np.where(vp, aligned, np.nan) / h, None if back_al is None else back_al / h, est.camera)
    out["chamfer_st"] = _chamfer(f_al, b_al, truth)
    # CD LeReS: the method's own cloud, scale-calibrated by per-pixel correspondences
    own_f, own_b = _cloud(np.where(has, _own_depth(est.depth, est.kind), np.nan), est.depth_back, est.camera)
    pairs = [(own_f, truth.front)] + ([(own_b, truth.back)] if own_b is not None else [])
    s_star = M.leres_scale(np.concatenate([p.reshape(-1, 3) for p, _ in pairs]),
                           np.concatenate([g.reshape(-1, 3) for _, g in pairs]))
    out["leres_scale"] = s_star
    out["chamfer_leres"] = _chamfer(own_f, own_b, truth, s_star)
    out["chamfer"] = _chamfer(own_f, own_b, truth) if est.own_scale else float("nan")
    lat, ux, uy = est.fields
    obj = gt.mask
    if est.ph is not None:
        p = np.stack(est.ph, -1)
        g = np.stack([_f64(gl["ph_front"]), _f64(gl["ph_back"])], -1)
        out["ph_l1_px"], out["ph_mse_px2"] = M.ph_l1_px(p, g, obj), M.ph_mse_px2(p, g, obj)
    else:
        out["ph_l1_px"] = out["ph_mse_px2"] = float("nan")
    glat, gux, guy = _f64(gl["latitude"]), _f64(gl["up_x"]), _f64(gl["up_y"])
    out["latitude_l1_deg"] = M.latitude_l1_deg(lat, glat, obj)
    out["latitude_mse_deg2"] = M.latitude_mse_deg2(lat, glat, obj)
    out["up_l1_deg"] = M.up_l1_deg(ux, uy, gux, guy, obj)
    out["up_mse_deg2"] = M.up_mse_deg2(ux, uy, gux, guy, obj)
    c, t = est.camera, truth.camera
    out["vfov_abs_err_deg"] = abs(c.vfov_deg - t.vfov_deg)
    out["pitch_abs_err_deg"] = abs(c.pitch_deg - t.pitch_deg)
    out["roll_abs_err_deg"] = _angle_err(c.roll_deg, t.roll_deg)
    out["gt_pitch_deg"] = t.pitch_deg
    return out


# methods -----------------------------------------------------------------------------------

@dataclass(frozen=True)
class _DepthSource:
    directory: Path
    kind: str

    @property
    def name(self) -> str:
        return f"{self.directory.name} ({self.kind})"


def _camera_label(cam_src) -> str:
    if cam_src == "constant":
        return "constant camera"
    if cam_src == "recovered":
        return "ORG camera"
    return f"cameras {Path(cam_src).name}"


class _Methods:
    """The methods of one evaluation and how each gets its estimate for a view."""

    def __init__(self, predictions, depth_sources, cameras):
        self.pred = Dataset(predictions) if predictions is not None else None
        self.pred_keys = self.pred.index() if self.pred is not None else {}
        self.depths = list(depth_sources)
        self.cameras = list(cameras)
        for c in self.cameras:
            if c == "recovered" and self.pred is None:
                raise ParameterError("$cameras recovered needs ORG PREDICTIONS (the camera comes from "
                                     "their fields)")
            if c not in ("constant", "recovered") and not Path(c).exists():
                raise FileNotFoundError(f"{c}: no such camera file or directory")
        self.names = []
        if self.pred is not None:
            self.names += ["ORG", "ORG ph + constant camera"]
        for ds in self.depths:
            for c in self.cameras:
                self.names.append(f"{ds.name} + {_camera_label(c)}")

    def _pred_row(self, key, cache):
        if "pred" not in cache:
            cache["pred"] = self.pred.get(*key)
        return cache["pred"]

    def _camera(self, cam_src, key, truth, cache) -> Camera:
        W, H = truth.row.width, truth.row.height
        if cam_src == "constant":
            return constant_camera(W, H)
        if cam_src == "recovered":
            if key not in self.pred_keys:
                raise LookupError(f"no ORG prediction of {key[0]}:{key[1]} in {self.pred.root} for its camera")
            if "rec_cam" not in cache:
                lab = self._pred_row(key, cache).labels
                _check_pred(self._pred_row(key, cache), truth.row)
                cache["rec_cam"] = camera_from_fields(lab["latitude"], lab["up_x"], lab["up_y"])[0]
            return cache["rec_cam"]
        p = Path(cam_src)
        if p.is_dir():
            f = find_view_file(p, key[0], key[1], (".json",))
            if f is None:
                raise LookupError(f"no camera file {p}/{_stem(key)}.json")
            return read_camera(f, W, H)
        return read_camera(p, W, H)

    def missing(self, key) -> dict[str, str]:
        """Method name → why it has no input for this view (only the methods that have none)."""
        out = {}
        if self.pred is not None and key not in self.pred_keys:
            out["ORG"] = out["ORG ph + constant camera"] = f"no prediction in {self.pred.root}"
        for ds in self.depths:
            if find_view_file(ds.directory, *key) is None:
                for c in self.cameras:
                    out[f"{ds.name} + {_camera_label(c)}"] = f"no file {ds.directory}/{_stem(key)}.(npy|exr|png)"
        return out

    def estimates(self, key, truth):
        """Yield ``(method name, Estimate | LookupError (missing) | ValueError (failed))``."""
        cache: dict = {}
        if self.pred is not None:
            if key not in self.pred_keys:
                miss = LookupError(f"no prediction in {self.pred.root}")
                yield "ORG", miss
                yield "ORG ph + constant camera", miss
            else:
                for name, cam in (("ORG", None),
                                  ("ORG ph + constant camera", constant_camera(truth.row.width, truth.row.height))):
                    try:
                        est, used = _org_estimate(self._pred_row(key, cache), truth, cam)
                    except ValueError as e:
                        yield name, e
                        continue
                    if cam is None:  # the camera recovered from the fields: recovered once per view
                        cache["rec_cam"] = used
                    yield name, est
        for ds in self.depths:
            f = find_view_file(ds.directory, *key)
            dmap = err = None
            if f is None:
                err = LookupError(f"no file {ds.directory}/{_stem(key)}.(npy|exr|png)")
            else:
                try:
                    dmap = read_map(f)
                except ValueError as e:
                    err = e
            for c in self.cameras:
                name = f"{ds.name} + {_camera_label(c)}"
                if err is not None:
                    yield name, err
                    continue
                try:
                    yield name, depth_estimate(dmap, ds.kind, self._camera(c, key, truth, cache), truth)
                except (ValueError, LookupError) as e:
                    yield name, e


def _stem(key) -> str:
    return view_stem(*key)


def _ci_of(rows: list[dict], k: str) -> list[float]:
    """95 % bootstrap interval over objects of the mean of ``k`` over views (LSIV: Σsse/Σn);
    NaN, NaN below :data:`~orgdata.geometry.metrics.MIN_CI_OBJECTS` objects."""
    by: dict[str, list[float]] = {}
    for r in rows:
        acc = by.setdefault(r["object_id"], [0.0, 0.0])
        if k == "lsiv":
            acc[0] += r["lsiv_sse"]
            acc[1] += r["lsiv_n"]
        elif np.isfinite(r[k]):
            acc[0] += r[k]
            acc[1] += 1
    if sum(v[1] > 0 for v in by.values()) < M.MIN_CI_OBJECTS:
        return [float("nan"), float("nan")]
    num, den = (np.array([v[j] for v in by.values()]) for j in (0, 1))
    return list(M.bootstrap_ratio_ci(num, den))


def _summarise(per_view: list[dict]) -> dict:
    objects = len({r["object_id"] for r in per_view})
    res = {"n": len(per_view), "objects": objects, "ci_objects": objects,
           "depth_fit_fallbacks": int(sum(bool(r.get("depth_fit_fallback")) for r in per_view))}
    for k in METRICS:
        res[k] = M.aggregate([r[k] for r in per_view])
        res[k]["ci95"] = _ci_of(per_view, k)
    n = sum(r["lsiv_n"] for r in per_view)
    # OASIS: squared errors summed over the dataset / pixel count
    res["lsiv"]["dataset"] = sum(r["lsiv_sse"] for r in per_view) / n if n else float("nan")
    return res


def _blocks(rows: list[dict], splits: list[str]) -> dict:
    block = {"all": _summarise(rows)}
    for b in ("small", "medium", "large"):
        sel = [r for r, s in zip(rows, splits) if s == b]
        if sel:
            block[b] = _summarise(sel)
    return block


def _collect(keys, truth_for, methods, progress=False) -> dict:
    """Score every method and the references on ``keys`` under the one rule of the report:
    **every row on the same views**, those on which every method (and the references) could be
    scored. Pass 1 scores the methods and the flat reference; the mean predictor is then fitted
    on the common views and scored on them (pass 2 reads their ground truth again)."""
    names = methods.names + list(REFERENCES)
    per = {n: {} for n in names}
    missing = {n: [] for n in names}
    failed = {n: [] for n in names}
    gt_failed, sums = [], {}

    def put(name, key, est, truth):
        rec = {"object_id": key[0], "view": key[1]}
        if isinstance(est, LookupError):
            missing[name].append({**rec, "reason": str(est.args[0] if est.args else est)})
        elif isinstance(est, Exception):
            failed[name].append({**rec, "reason": str(est)})
        else:
            per[name][key] = {**rec, **score(est, truth)}

    for key in tqdm(keys, disable=not progress, desc="eval", unit="view"):
        miss = methods.missing(key)
        if len(miss) == len(methods.names):  # nothing to score: do not even read the ground truth
            for n in methods.names:
                missing[n].append({"object_id": key[0], "view": key[1], "reason": miss[n]})
            continue
        try:
            truth = truth_for(key)
        except (ValueError, KeyError) as e:
            gt_failed.append({"object_id": key[0], "view": key[1], "reason": str(e)})
            continue
        for name, est in list(methods.estimates(key, truth)) + [(REFERENCE_FLAT, _try(lambda: flat_estimate(truth)))]:
            put(name, key, est, truth)
        sums[key] = _mean_sums(truth.row)
    common = [k for k in keys if all(k in per[n] for n in methods.names + [REFERENCE_FLAT])]
    mean_ref = _mean_of_sums(sum((sums[k] for k in common), np.zeros(8))) if common else None
    for key in common:
        truth = truth_for(key)
        put(REFERENCE_MEAN, key, _try(lambda: mean_estimate(mean_ref, truth)), truth)
    common = [k for k in common if k in per[REFERENCE_MEAN]]
    return {"per": per, "missing": missing, "failed": failed, "gt_failed": gt_failed, "common": common,
            "mean_ref": mean_ref, "names": list(methods.names)}


def _try(f):
    try:
        return f()
    except ValueError as e:
        return e


class NothingInCommon(ValueError):
    """No view on which every method could be scored: the report would compare nothing."""


def _coverage(col, n_keys: int) -> dict:
    return {n: {"scored": len(col["per"][n]), "selected": n_keys, "missing": len(col["missing"][n]),
                "failed": len(col["failed"][n])} for n in col["names"] + list(REFERENCES)}


def _result(keys, col) -> dict:
    names, common = col["names"], col["common"]
    cover = _coverage(col, len(keys))
    if not common:
        reasons = [f"{n}: scored on {c['scored']} of {c['selected']} views"
                   + (f" ({(col['failed'][n] or col['missing'][n])[0]['reason']})"
                      if col["failed"][n] or col["missing"][n] else "")
                   for n, c in cover.items() if n in names]
        if col["gt_failed"]:
            reasons.append("ground truth: " + col["gt_failed"][0]["reason"])
        raise NothingInCommon("no view on which every method could be scored (" + "; ".join(reasons)
                              + "): evaluate the methods separately")
    pitches = [col["per"][names[0] if names else REFERENCE_FLAT][k]["gt_pitch_deg"] for k in common]
    ref = float(np.mean(pitches))  # the pitch split's centre: the mean true pitch of the scored views
    split = [str(s) for s in M.pitch_split(pitches, ref)]
    result = {"views": len(keys), "views_scored": len(common),
              "objects_scored": len({k[0] for k in common}), "common_views": [list(k) for k in common],
              "coverage": cover, "constant_camera": dict(EYEBALLED_CAMERA),
              "mean_gt_pitch_deg": ref, "methods": {}, "references": list(REFERENCES),
              "missing": {}, "failed": {}, "ground_truth_failed": col["gt_failed"], "per_view": {},
              "bootstrap": {"samples": M.BOOTSTRAP_SAMPLES, "seed": M.BOOTSTRAP_SEED, "over": "objects",
                            "level": 0.95, "min_objects": M.MIN_CI_OBJECTS}}
    cols = list(METRICS) + ["leres_scale", "depth_fit_fallback"]
    for name in names + list(REFERENCES):
        rows = [col["per"][name][k] for k in common]
        result["methods"][name] = _blocks(rows, split)
        result["missing"][name] = col["missing"][name]
        result["failed"][name] = col["failed"][name]
        result["per_view"][name] = [{"object_id": r["object_id"], "view": r["view"], "split": s,
                                     **{k: r[k] for k in cols}} for r, s in zip(rows, split)]
    result["problems"] = _problems(result)
    return result


def _problems(result) -> list[str]:
    """What makes ``orgdata eval`` exit 1: views a method (or the ground truth) could not be
    scored on."""
    out = []
    for name, c in result["coverage"].items():
        if c["failed"] or (name not in REFERENCES and (c["missing"] or c["scored"] < c["selected"])):
            out.append(f"{name}: scored on {c['scored']} of {c['selected']} views ({c['failed']} failed, "
                       f"{c['missing']} missing)")
    if result["ground_truth_failed"]:
        out.append(f"ground truth: {len(result['ground_truth_failed'])} view(s) unusable")
    return out


def _resolve_split(predictions, checkpoint, split, index, split_seed) -> tuple[RunSplit, str]:
    """The run split of the evaluation: ``checkpoint``'s, else the predictions' record, else
    none (``split_seed``). ``split`` None → ``"test"``."""
    rs = None
    for src in (checkpoint, predictions):
        if src is not None:
            rs = run_split(src)
            if rs is not None:
                break
    if checkpoint is not None and rs is None:
        raise SplitRefused(f"{checkpoint}: not a run directory, checkpoint file or prediction folder "
                         "(no config.json / predictions.json)")
    if checkpoint is not None and predictions is not None:
        _check_same_run(predictions, checkpoint, rs)
    if rs is None:
        rs = RunSplit(None, 0 if split_seed is None else int(split_seed))
    elif split_seed is not None and int(split_seed) != rs.seed and index is None and rs.index is None:
        raise SplitRefused(f"$split_seed {split_seed} contradicts the split seed {rs.seed} of {rs.run}: "
                         "drop $split_seed (the run's split is used)")
    return rs, split or "test"


def _recorded_checkpoint(predictions) -> tuple[str | None, str | None]:
    """``(run directory, checkpoint path)`` that ``predictions.json`` records (None, None: none)."""
    man = Path(predictions) / "predictions.json"
    try:
        d = json.loads(man.read_text())
    except (OSError, ValueError):
        return None, None
    ck = (d.get("checkpoint") or {}).get("path") if isinstance(d, dict) else None
    run = (d.get("split") or {}).get("run") if isinstance(d.get("split"), dict) else None
    if run is None and ck and Path(ck).exists():
        r = run_dir_of(ck)
        run = str(r) if r is not None else None
    return run, ck


def _check_same_run(predictions, checkpoint, given: RunSplit):
    """``--checkpoint`` must name the run the predictions came from: another run's split could
    hold the very views the predicting checkpoint trained on."""
    rec_run, rec_ck = _recorded_checkpoint(predictions)
    if rec_run is None or given.run is None:
        return
    if Path(rec_run).resolve() != Path(given.run).resolve():
        raise SplitRefused(
            f"$checkpoint {checkpoint} is run {given.run}, but {predictions} was predicted by "
            f"{rec_ck or rec_run} (run {rec_run}, predictions.json): its split would score views "
            "the predicting checkpoint may have trained on. Drop $checkpoint (the recorded run's split "
            "is used) or name that run")


def evaluate(ground_truth, predictions=None, depth=(), depth_kinds=("depth",), cameras=("constant",),
             split: str | None = None, index=None, limit: int | None = None, progress: bool = False,
             split_seed: int | None = None, checkpoint=None, include_train: bool = False) -> dict:
    """Evaluate ORG ``predictions`` and/or external ``depth`` folders against ``ground_truth``.

    ``split`` (default ``"test"``) of the run that made the checkpoint: ``checkpoint`` (a run
    directory, a checkpoint file or a prediction folder), else the run the ``predictions`` record
    (:func:`orgdata.tools.runsplit.run_split`), else the plain hash split with ``split_seed``
    (default 0). ``index``: an ``orgdata qc`` index instead of the run's split. Views of objects
    the run trained on raise :class:`SplitRefused` unless ``include_train``. ``depth_kinds``:
    one kind for every folder or one per folder; ``cameras``: for the depth folders, each of
    ``"constant"``, ``"recovered"`` (needs ``predictions``), a directory of per-view camera JSON
    files or one JSON file for every view. Returns the result dict (:func:`format_table`)."""
    depth = [Path(d) for d in depth]
    kinds = list(depth_kinds) or ["depth"]
    if len(kinds) == 1:
        kinds = kinds * len(depth)
    if depth and len(kinds) != len(depth):
        raise ValueError(f"{len(kinds)} depth kinds for {len(depth)} depth folders: give one, or one per folder")
    for k in kinds:
        if k not in M.DEPTH_KINDS:
            raise ValueError(f"depth kind must be one of {', '.join(M.DEPTH_KINDS)}, got {k!r}")
    if predictions is None and not depth:
        raise ParameterError("nothing to evaluate: give ORG PREDICTIONS and/or $depth DIR")
    for d in depth:
        if not d.is_dir():
            raise FileNotFoundError(f"{d}: not a directory of depth maps")
    rs, split = _resolve_split(predictions, checkpoint, split, index, split_seed)
    if index is None and predictions is not None:  # predictions made from a qc index: its views
        index = _views_index_of(predictions)
    gt = Dataset(ground_truth)
    if index is not None and not isinstance(index, ViewIndex):
        index = ViewIndex(index)
    keys = rs.select(gt.keys(), split, index)
    if not keys:
        raise ValueError(f"{ground_truth}: no view of split {split!r} under {rs.describe()}"
                         + (f" in the index {index.path}" if index is not None else ""))
    trained = rs.trained_objects({o for o, _ in keys})
    n_train_views = sum(o in trained for o, _ in keys)
    if trained and not include_train:
        ex = ", ".join(sorted(trained)[:3])
        raise SplitRefused(f"{n_train_views} of the {len(keys)} views of split {split!r} belong to "
                           f"{len(trained)} object(s) {rs.run} trained on (e.g. {ex}): a score on them "
                           "is no held-out number. Evaluate $split test (the default) or val, or pass "
                           "$include_train to score them anyway")
    methods = _Methods(predictions, [_DepthSource(d, k) for d, k in zip(depth, kinds)], cameras)
    for ds in methods.depths:
        if not any(find_view_file(ds.directory, *k) for k in keys):
            raise ValueError(f"{ds.directory}: no file is named after a view of the ground truth "
                             f"(expected e.g. {_stem(keys[0])}.npy / .exr / .png; "
                             "`orgdata export DATASET --images DIR` writes the images under these names)")
    if limit is not None:
        if int(limit) < 1:
            raise ValueError(f"limit must be ≥ 1, got {limit}")
        keys = keys[:int(limit)]
    col = _collect(keys, lambda k: truth_of(gt.get(*k)), methods, progress)
    res = _result(keys, col)
    mean_ref = col["mean_ref"]
    res.update({"ground_truth": str(ground_truth), "predictions": None if predictions is None else str(predictions),
                "depth": [{"directory": str(d.directory), "kind": d.kind} for d in methods.depths],
                "cameras": [str(c) for c in cameras] if depth else [],
                "split": {"name": split, **rs.to_dict(), "index": str(index.path) if index is not None else rs.index,
                          "described": rs.describe(), "objects": len({o for o, _ in keys}), "views": len(keys),
                          "train_objects_included": len(trained), "train_views_included": n_train_views},
                "index": None if index is None else str(index.path),
                "mean_reference": None if mean_ref is None else mean_ref.to_dict()})
    return res


def _views_index_of(predictions) -> str | None:
    """The qc index ``orgdata predict --index`` selected the predicted views with, if any."""
    man = Path(predictions) / "predictions.json"
    try:
        vi = (json.loads(man.read_text()).get("split") or {}).get("views_index")
    except (OSError, ValueError, AttributeError):
        return None
    return vi if vi and Path(vi).is_file() else None


class _RowMethods:
    """ORG's two rows for in-memory prediction rows (:func:`evaluate_rows`)."""

    names = ["ORG", "ORG ph + constant camera"]

    def __init__(self, preds: dict):
        self.preds = preds

    def missing(self, key) -> dict[str, str]:
        return {} if key in self.preds else {n: "no prediction" for n in self.names}

    def estimates(self, key, truth):
        p = self.preds[key]
        for name, cam in zip(self.names, (None, constant_camera(truth.row.width, truth.row.height))):
            yield name, _try(lambda cam=cam: org_estimate(p, truth, cam))


def evaluate_rows(pairs) -> dict:
    """ORG rows of :func:`evaluate` (and the references) for in-memory ``[(pred ViewRow, gt
    ViewRow), ...]``, under the same rules."""
    pairs = list(pairs)
    if not pairs:
        raise ValueError("no view of the ground truth has a prediction: nothing to evaluate")
    keys = [(g.object_id, g.view) for _, g in pairs]
    gts = {(g.object_id, g.view): g for _, g in pairs}
    col = _collect(keys, lambda k: truth_of(gts[k]), _RowMethods({(g.object_id, g.view): p for p, g in pairs}))
    res = _result(keys, col)
    res["mean_reference"] = col["mean_ref"].to_dict()
    return res


def evaluate_datasets(pred_dir, gt_dir, limit: int | None = None, split: str | None = None, index=None,
                      include_train: bool = False) -> dict:
    """ORG predictions in ``pred_dir`` against ``gt_dir`` (:func:`evaluate` without depth folders)."""
    return evaluate(gt_dir, predictions=pred_dir, split=split, index=index, limit=limit,
                    include_train=include_train)


# table --------------------------------------------------------------------------------------

def _fmt(x: float) -> str:
    if x is None or not np.isfinite(x):
        return "–"
    if x != 0 and abs(x) < 1e-3:
        return f"{x:.1e}"
    return f"{x:.4f}" if abs(x) < 10 else f"{x:.2f}"


def _cell(s: dict, k: str, stat: str) -> str:
    v = s[k]["dataset"] if k == "lsiv" and stat == "mean" else s[k][stat]
    if stat != "mean":
        return _fmt(v)
    lo, hi = s[k].get("ci95", (float("nan"), float("nan")))
    return _fmt(v) + ("" if not (np.isfinite(lo) and np.isfinite(hi)) else f" [{_fmt(lo)}, {_fmt(hi)}]")


_SPLIT_TITLES = {"all": "Overall", "small": "Small pitch (|pitch − mean| < 10°)",
                 "medium": "Medium pitch (10–30°)", "large": "Large pitch (> 30°)"}


def _table(result, metrics, stat, title, splits=("all", "small", "medium", "large")) -> list[str]:
    heads = ["method", "views", "objects"] + [metrics[k][0] + (" ↓" if metrics[k][1] else " ↑") for k in metrics]
    lines = [title]
    said = False
    refs = set(result.get("references", ()))
    for split in splits:
        body = []
        for name, block in result["methods"].items():
            if split in block:
                s = block[split]
                body.append("| " + " | ".join([("*" + name + "*") if name in refs else name, str(s["n"]),
                                                str(s.get("objects", "–"))] + [_cell(s, k, stat) for k in metrics]) + " |")
        if body:
            lines += ["", f"{_SPLIT_TITLES[split]}:", "", "| " + " | ".join(heads) + " |",
                      "|" + "---|" * len(heads)] + body
            few = min(b[split]["objects"] for b in result["methods"].values() if split in b)
            if stat == "mean" and few < M.MIN_CI_OBJECTS and not said:
                said = True  # once per table
                lines += ["", f"No interval where a row has fewer than {M.MIN_CI_OBJECTS} objects (here "
                          f"{few}): a bootstrap over so few objects covers far less than 95 %."]
    return lines


def format_table(result: dict, stat: str = "mean") -> str:
    """Markdown: where the views come from; the geometry table (AbsRel %, δ1 %, depth nRMSE,
    LSIV, CD LeReS / s+t / raw, coverage) and the fields-and-camera table (L1 and MSE), each for
    all views and the pitch split, methods then the *references* (italic), means with their 95 %
    bootstrap interval over objects; medians; what was missing or failed."""
    sp = result.get("split")
    lines = []
    if isinstance(sp, dict):
        lines += [f"Views: split {sp['name']} of {sp['described']}"
                  + (f", qc index {sp['index']}" if sp.get("index") else "")
                  + f": {sp['objects']} objects, {sp['views']} views selected; "
                  f"{result['objects_scored']} objects, {result['views_scored']} views scored."]
        if sp.get("train_views_included"):
            lines.append(f"WARNING: includes {sp['train_views_included']} views of {sp['train_objects_included']} "
                         "objects the checkpoint trained on (training views included on request): not a held-out score.")
        if sp.get("note"):
            lines.append(sp["note"])
        lines.append("")
    cover = result.get("coverage", {})
    lines += [f"Every row is scored on the same {result['views_scored']} views: those on which every method "
              "could be scored. Views a method could not be scored on (failed or missing) count against "
              "its coverage below, and are left out of every row.", "",
              "| method | scored | failed | missing | of views |", "|---|---|---|---|---|"]
    for name, c in cover.items():
        if name not in REFERENCES or c["failed"]:
            lines.append(f"| {name} | {c['scored']} | {c['failed']} | {c['missing']} | {c['selected']} |")
    lines.append("")
    lines += _table(result, GEOMETRY_METRICS, stat, f"Geometry ({stat}s over views [95 % bootstrap interval "
                    f"over the row's objects, from {M.MIN_CI_OBJECTS} objects on]; LSIV: Σsse / Σpixels; "
                    "CD in camera heights²)")
    lines += [""] + _table(result, FIELD_METRICS, stat, f"Fields and camera ({stat}s over views, over the "
                           "object mask)", splits=("all",))
    lines += ["", "Medians over views (all):", "",
              "| method | " + " | ".join(METRICS[k][0] for k in _MEDIANS) + " |",
              "|" + "---|" * (len(_MEDIANS) + 1)]
    for name, block in result["methods"].items():
        s = block["all"]
        lines.append("| " + " | ".join([name] + [_fmt(s[k]["median"]) for k in _MEDIANS]) + " |")
    cc = result["constant_camera"]
    mr = result.get("mean_reference")
    lines += ["", f"References (italic), on the same views: a constant depth map aligned in scale and shift "
              f"like every method, and the mean predictor"
              + (f" (ph front {mr['ph_front_px']:.1f} px, back {mr['ph_back_px']:.1f} px, latitude "
                 f"{mr['latitude_deg']:.1f}°, up ({mr['up_x']:.2f}, {mr['up_y']:.2f}))" if mr else "")
              + f", both with the constant camera (fixed, eyeballed): vfov {cc['vfov_deg']:.0f}°, pitch "
              f"{cc['pitch_deg']:.0f}°, roll {cc['roll_deg']:.0f}°. A method that does not beat them in depth "
              "nRMSE, LSIV, CD and the field errors has learnt nothing about the shape or the camera; AbsRel "
              "and δ1 barely separate anything on object-centric views (docs/reconstruct.md)."]
    lines.append(f"{result['views']} ground-truth views selected, {result['views_scored']} scored; pitch split "
                 f"around their mean true pitch {result['mean_gt_pitch_deg']:.1f}° (small < 10°, medium "
                 "10–30°, large > 30°). ↑ higher is better, ↓ lower.")
    for what in ("missing", "failed"):
        for name, items in result[what].items():
            if items:
                ex = "; ".join(f"{i['object_id']}:{i['view']} ({i['reason']})" for i in items[:3])
                more = f" and {len(items) - 3} more" if len(items) > 3 else ""
                lines.append(f"{name}: {len(items)} view(s) {what}: {ex}{more}")
    if result.get("ground_truth_failed"):
        items = result["ground_truth_failed"]
        lines.append(f"ground truth: {len(items)} view(s) unusable: "
                     + "; ".join(f"{i['object_id']}:{i['view']} ({i['reason']})" for i in items[:3]))
    fb = {n: b["all"]["depth_fit_fallbacks"] for n, b in result["methods"].items() if b["all"]["depth_fit_fallbacks"]}
    if fb:
        lines.append("Depth fit with a slope ≤ 0 (scale only, as LeReS; the map's near and far are swapped): "
                     + ", ".join(f"{n} {k} view(s)" for n, k in fb.items()))
    return "\n".join(lines)
