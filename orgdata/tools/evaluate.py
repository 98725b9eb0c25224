"""``orgdata eval``: the paper's evaluation protocol (Table 4) for ORG predictions and external
depth estimators, against ground-truth views.

Views: the ground truth's views of ``split`` (``orgdata.dataset.splits.select_views``: the 8:1:1
object split, or the kept views of an ``orgdata qc`` index), at most ``limit``. Each method is
scored on the views it has an input for; views without one are listed as missing, views whose
input is unusable (unreadable file, wrong size, no recoverable camera) as failed, never fatal.

Methods (rows of the table):

- ``ORG``: predicted pixel heights + the camera recovered from the predicted fields, through
  :func:`orgdata.geometry.from_fields.geometry_from_labels` (the one recover-then-reproject
  function every command uses). Predictions are any folder ``orgdata.dataset.reader.Dataset``
  opens (``orgdata predict``'s ``predictions.parquet``, or a shard set); only the label channels
  ``ph_front``, ``ph_back``, ``latitude``, ``up_x``, ``up_y`` are read.
- ``ORG ph + constant camera``: the same pixel heights with the fixed :data:`EYEBALLED_CAMERA`
  (what the predicted fields buy).
- ``<estimator> + <camera>``: one map per view from an external depth estimator
  (:mod:`orgdata.dataset.viewfiles` names and reads them), ``depth`` or ``disparity`` (inverse
  depth), unprojected with the constant camera, with per-view camera JSON files of an external
  estimator (``viewfiles.read_camera``), or with ORG's recovered camera.

The constant camera is fixed and documented (vfov 50°, pitch −20°, roll 0: an "eyeballed"
camera, as the paper's baseline uses), never derived from ground-truth statistics.

Per view, over the ground-truth object mask ``M`` (pixels with a finite ground-truth depth):

- ``AbsRel %``, ``δ1 %`` (× 100): front depth against the stored ``depth_front`` after the
  least-squares scale and shift (:func:`~orgdata.geometry.metrics.align_depth`; a disparity is
  aligned in disparity space and inverted), on ``M`` ∩ pixels with an estimate;
- ``LSIV``: camera-frame front points (``d · K⁻¹(u, v, 1)``, each with its own ``K``), OASIS
  definition; the dataset value is Σ sse / Σ pixels over the views of a split;
- ``CD`` / ``CD LeReS``: Chamfer distance (PyTorch3D convention: sum of both directional means
  of squared distances) between the estimated and the true cloud, without and with LeReS scale
  calibration. Both clouds are camera-centred with world axes (z up, yaw 0); the truth is
  divided by its camera height (the scale-free frame ORG predicts in), the estimate is as the
  method gives it. Calibration: ``s* = Σ⟨p_i, g_i⟩ / Σ‖p_i‖²`` over pixels ``i`` where both
  have a point (front with front, back with back), i.e. the least-squares depth scale, then
  ``CD(s*·P, G)``. ORG clouds are front + back, depth estimators front only; at most
  :data:`CD_MAX_POINTS` regularly strided points per cloud. Units: camera heights².
  A depth map's points: ``d · Rᵀ K⁻¹(u, v, 1)`` with ``d`` the map after the same
  least-squares scale and shift onto the ground truth as for AbsRel (in disparity space for a
  disparity), in camera heights: an affine-invariant depth has no 3D shape without a shift, so
  the external estimators' clouds get the true scale and shift, an upper bound for them, while
  ORG's uncalibrated cloud uses no ground truth at all.
- fields: ``ph L1`` (px) / ``ph MSE`` (px²), front and back together; latitude and up-vector
  angle L1 (°) / MSE (°²): the predicted fields for ``ORG``, the closed-form fields of the
  camera used for every other method; camera errors |Δvfov|, |Δpitch|, |Δroll| (°).

Per-view values are aggregated as mean and median over views, for all views and for the small /
medium / large pitch-diversity split (|pitch - mean ground-truth pitch of the evaluated views|,
10° and 30°).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..dataset.format import ViewRow
from ..geometry import metrics as M
from ..geometry.camera import Camera
from ..geometry.fields import perspective_fields
from ..geometry.from_fields import FIELD_CHANNELS, camera_from_fields, geometry_from_labels, place_camera

__all__ = ["EYEBALLED_CAMERA", "METRICS", "GEOMETRY_METRICS", "FIELD_METRICS", "CD_MAX_POINTS",
           "Truth", "Estimate", "truth_of", "org_estimate", "depth_estimate", "score",
           "evaluate", "evaluate_rows", "evaluate_datasets", "format_table", "constant_camera"]

#: The baseline's fixed camera (degrees): an eyeballed everyday photo, not a dataset statistic.
EYEBALLED_CAMERA = {"vfov_deg": 50.0, "pitch_deg": -20.0, "roll_deg": 0.0}
CD_MAX_POINTS = 20000

#: key → (table header, lower is better)
GEOMETRY_METRICS = {
    "abs_rel_pct": ("AbsRel %", True), "delta1_pct": ("δ1 %", False), "lsiv": ("LSIV", True),
    "chamfer": ("CD", True), "chamfer_leres": ("CD LeReS", True), "coverage_pct": ("cover %", False),
}
FIELD_METRICS = {
    "ph_l1_px": ("ph L1 px", True), "ph_mse_px2": ("ph MSE px²", True),
    "latitude_l1_deg": ("lat L1°", True), "latitude_mse_deg2": ("lat MSE °²", True),
    "up_l1_deg": ("up L1°", True), "up_mse_deg2": ("up MSE °²", True),
    "vfov_abs_err_deg": ("|Δvfov|°", True), "pitch_abs_err_deg": ("|Δpitch|°", True),
    "roll_abs_err_deg": ("|Δroll|°", True),
}
METRICS = {**GEOMETRY_METRICS, **FIELD_METRICS}
_MEDIANS = ("abs_rel_pct", "delta1_pct", "chamfer", "chamfer_leres", "ph_l1_px", "latitude_l1_deg",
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
    from ..dataset.format import camera_of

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
    """What a method says about one view: its ``camera`` (yaw 0, at the origin), front ``depth``
    (camera z-depth, NaN where none) of ``kind`` depth/disparity for AbsRel/δ1, ``front`` /
    ``back`` camera-centred world-axes points (NaN where none; back may be None), ``depth_for_points``
    (the depth behind ``front``, for LSIV), the fields to score and the pixel heights (or None)."""

    camera: Camera
    depth: np.ndarray
    kind: str
    front: np.ndarray
    back: np.ndarray | None
    depth_for_points: np.ndarray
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


def _org_estimate(pred: ViewRow, truth: Truth, camera: Camera | None) -> tuple[Estimate, Camera]:
    """:func:`org_estimate` and the (uncentred) camera it used: the recovered one is what
    ``--camera recovered`` needs for the same view."""
    _check_pred(pred, truth.row)
    geo = geometry_from_labels(pred.labels, mask=truth.row.mask, camera=camera)
    C = geo.camera.position
    front = _nan_points(geo.front.valid, geo.front.points - C)
    back = _nan_points(geo.back.valid, geo.back.points - C)
    depth = np.where(geo.front.valid, geo.front.depth, np.nan)
    lab = pred.labels
    if camera is None:
        fields = (_f64(lab["latitude"]), _f64(lab["up_x"]), _f64(lab["up_y"]))
    else:
        pf = perspective_fields(geo.camera)
        fields = (pf.latitude, pf.up_x, pf.up_y)
    return Estimate(_centred(geo.camera), depth, "depth", front, back, depth, fields,
                    (_f64(lab["ph_front"]), _f64(lab["ph_back"]))), geo.camera


def depth_estimate(depth_map: np.ndarray, kind: str, camera: Camera, truth: Truth) -> Estimate:
    """An external depth (or disparity) map unprojected with ``camera`` over the object mask,
    after its least-squares scale and shift onto the ground truth (module docstring)."""
    H, W = truth.row.height, truth.row.width
    d = _f64(depth_map)
    if d.shape != (H, W):
        raise ValueError(f"the map is {d.shape[1]}x{d.shape[0]}, the ground truth is {W}x{H}")
    if kind not in M.DEPTH_KINDS:
        raise ValueError(f"kind must be one of {M.DEPTH_KINDS}, got {kind!r}")
    if (camera.height, camera.width) != (H, W):
        raise ValueError(f"the camera is {camera.width}x{camera.height}, the ground truth is {W}x{H}")
    cam = _centred(camera)
    # the ground-truth-aligned depth, in camera heights like the true cloud (module docstring)
    pdepth = M.align_depth(d, truth.depth, truth.mask, kind) / truth.camera_height
    with np.errstate(invalid="ignore"):
        v = truth.row.mask & np.isfinite(pdepth) & (pdepth > 0)
    pdepth = np.where(v, pdepth, np.nan)
    front = _nan_points(v, np.nan_to_num(pdepth)[..., None] * cam.rays(world=True))
    pf = perspective_fields(cam)
    with np.errstate(invalid="ignore"):
        est = np.where(truth.row.mask & np.isfinite(d), d, np.nan)
    return Estimate(cam, est, kind, front, None, pdepth, (pf.latitude, pf.up_x, pf.up_y), None)


def _angle_err(a, b):
    return abs((a - b + 180.0) % 360.0 - 180.0)


def score(est: Estimate, truth: Truth) -> dict:
    """Per-view values of :data:`METRICS` (plus ``lsiv_sse`` / ``lsiv_n``) of ``est``."""
    gt, m = truth.row, truth.mask
    gl = gt.labels
    with np.errstate(invalid="ignore"):
        has = m & np.isfinite(est.depth)
        vp = m & np.isfinite(est.depth_for_points) & (est.depth_for_points > 0)
    out = {
        "abs_rel_pct": 100 * M.abs_rel(est.depth, truth.depth, has, kind=est.kind),
        "delta1_pct": 100 * M.delta1(est.depth, truth.depth, has, kind=est.kind),
        "coverage_pct": 100 * float(vp.sum() / max(m.sum(), 1)),
    }
    pts = np.where(vp[..., None], np.nan_to_num(est.depth_for_points)[..., None]
                   * est.camera.rays(world=False), np.nan)
    sse, n = M.lsiv_terms(pts, truth.cam_points, vp)
    out["lsiv_sse"], out["lsiv_n"] = sse, n
    out["lsiv"] = sse / n if n else float("nan")
    # Chamfer, raw and LeReS-calibrated: the scale from per-pixel correspondences
    pairs = [(est.front, truth.front)] + ([(est.back, truth.back)] if est.back is not None else [])
    s = M.leres_scale(np.concatenate([p.reshape(-1, 3) for p, _ in pairs]),
                      np.concatenate([g.reshape(-1, 3) for _, g in pairs]))
    P = np.concatenate([p[np.isfinite(p).all(axis=-1)] for p, _ in pairs])
    out["leres_scale"] = s
    if len(P) and len(truth.cloud):
        Ps = _strided(P, CD_MAX_POINTS)
        out["chamfer"] = M.chamfer_distance(Ps, truth.cloud)
        out["chamfer_leres"] = M.chamfer_distance(s * Ps, truth.cloud) if np.isfinite(s) else float("nan")
    else:
        out["chamfer"] = out["chamfer_leres"] = float("nan")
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
        from ..dataset.reader import Dataset

        self.pred = Dataset(predictions) if predictions is not None else None
        self.pred_keys = self.pred.index() if self.pred is not None else {}
        self.depths = list(depth_sources)
        self.cameras = list(cameras)
        for c in self.cameras:
            if c == "recovered" and self.pred is None:
                raise ValueError("--camera recovered needs ORG PREDICTIONS (the camera comes from "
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
        from ..dataset.viewfiles import find_view_file, read_camera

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
        from ..dataset.viewfiles import find_view_file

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
        from ..dataset.viewfiles import find_view_file, read_map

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
    from ..dataset.viewfiles import view_stem

    return view_stem(*key)


def _summarise(per_view: list[dict]) -> dict:
    res = {"n": len(per_view)}
    for k in METRICS:
        res[k] = M.aggregate([r[k] for r in per_view])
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


def _collect(keys, truth_for, methods: _Methods, progress=False) -> dict:
    from tqdm import tqdm

    per = {n: [] for n in methods.names}
    missing = {n: [] for n in methods.names}
    failed = {n: [] for n in methods.names}
    gt_failed = []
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
        for name, est in methods.estimates(key, truth):
            rec = {"object_id": key[0], "view": key[1]}
            if isinstance(est, LookupError):
                missing[name].append({**rec, "reason": str(est.args[0] if est.args else est)})
            elif isinstance(est, Exception):
                failed[name].append({**rec, "reason": str(est)})
            else:
                per[name].append({**rec, **score(est, truth)})
    return {"per": per, "missing": missing, "failed": failed, "gt_failed": gt_failed}


def _result(keys, col, names: list[str]) -> dict:
    pitches = {}
    for rows in col["per"].values():
        for r in rows:
            pitches[(r["object_id"], r["view"])] = r["gt_pitch_deg"]
    if not pitches:
        reasons = [f"{n}: {(col['failed'][n] or col['missing'][n] or [{'reason': '?'}])[0]['reason']}"
                   for n in names]
        if col["gt_failed"]:
            reasons.append("ground truth: " + col["gt_failed"][0]["reason"])
        raise ValueError("no view could be evaluated (" + "; ".join(reasons) + ")")
    ref = float(np.mean(list(pitches.values())))
    result = {"views": len(keys), "constant_camera": dict(EYEBALLED_CAMERA),
              "mean_gt_pitch_deg": ref, "methods": {}, "missing": {}, "failed": {},
              "ground_truth_failed": col["gt_failed"], "per_view": {}}
    cols = list(METRICS) + ["leres_scale"]
    for name in names:
        rows = col["per"][name]
        split = [str(s) for s in M.pitch_split([r["gt_pitch_deg"] for r in rows], ref)] if rows else []
        if rows:
            result["methods"][name] = _blocks(rows, split)
        result["missing"][name] = col["missing"][name]
        result["failed"][name] = col["failed"][name]
        result["per_view"][name] = [{"object_id": r["object_id"], "view": r["view"], "split": s,
                                     **{k: r[k] for k in cols}} for r, s in zip(rows, split)]
    return result


def evaluate(ground_truth, predictions=None, depth=(), depth_kinds=("depth",), cameras=("constant",),
             split: str = "all", index=None, limit: int | None = None, progress: bool = False,
             split_seed: int = 0) -> dict:
    """Evaluate ORG ``predictions`` and/or external ``depth`` folders against ``ground_truth``.

    ``depth_kinds``: one kind for every folder or one per folder; ``cameras``: for the depth
    folders, each of ``"constant"``, ``"recovered"`` (needs ``predictions``), a directory of
    per-view camera JSON files or one JSON file for every view. ``index``: an ``orgdata qc``
    index (path or :class:`~orgdata.dataset.splits.ViewIndex`). Returns the result dict
    (:func:`format_table` prints it)."""
    from ..dataset.reader import Dataset
    from ..dataset.splits import ViewIndex, select_views
    from ..dataset.viewfiles import find_view_file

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
        raise ValueError("nothing to evaluate: give ORG PREDICTIONS and/or --depth DIR")
    for d in depth:
        if not d.is_dir():
            raise FileNotFoundError(f"{d}: not a directory of depth maps")
    gt = Dataset(ground_truth)
    if index is not None and not isinstance(index, ViewIndex):
        index = ViewIndex(index)
    keys = select_views(gt.keys(), split, index, seed=split_seed)
    if not keys:
        raise ValueError(f"{ground_truth}: no view of split {split!r}"
                         + (f" in the index {index.path}" if index is not None else ""))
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
    res = _result(keys, col, methods.names)
    res.update({"ground_truth": str(ground_truth), "predictions": None if predictions is None else str(predictions),
                "depth": [{"directory": str(d.directory), "kind": d.kind} for d in methods.depths],
                "cameras": [str(c) for c in cameras] if depth else [], "split": split,
                "index": None if index is None else str(index.path)})
    return res


def evaluate_rows(pairs) -> dict:
    """ORG rows of :func:`evaluate` for in-memory ``[(pred ViewRow, gt ViewRow), ...]``."""
    pairs = list(pairs)
    if not pairs:
        raise ValueError("no view of the ground truth has a prediction: nothing to evaluate")
    names = ["ORG", "ORG ph + constant camera"]
    col = {"per": {n: [] for n in names}, "missing": {n: [] for n in names},
           "failed": {n: [] for n in names}, "gt_failed": []}
    for p, g in pairs:
        truth = truth_of(g)
        for name, cam in (("ORG", None), ("ORG ph + constant camera", constant_camera(g.width, g.height))):
            rec = {"object_id": g.object_id, "view": g.view}
            try:
                col["per"][name].append({**rec, **score(org_estimate(p, truth, cam), truth)})
            except ValueError as e:
                col["failed"][name].append({**rec, "reason": str(e)})
    return _result([(g.object_id, g.view) for _, g in pairs], col, names)


def evaluate_datasets(pred_dir, gt_dir, limit: int | None = None, split: str = "all", index=None) -> dict:
    """ORG predictions in ``pred_dir`` against ``gt_dir`` (:func:`evaluate` without depth folders)."""
    return evaluate(gt_dir, predictions=pred_dir, split=split, index=index, limit=limit)


# table --------------------------------------------------------------------------------------

def _fmt(x: float) -> str:
    if x is None or not np.isfinite(x):
        return "–"
    if x != 0 and abs(x) < 1e-3:
        return f"{x:.1e}"
    return f"{x:.4f}" if abs(x) < 10 else f"{x:.2f}"


def _table(result, metrics, stat, title) -> list[str]:
    heads = ["method", "split", "n"] + [metrics[k][0] for k in metrics]
    lines = [title, "", "| " + " | ".join(heads) + " |", "|" + "---|" * len(heads)]
    for name, block in result["methods"].items():
        for split, s in block.items():
            vals = [s[k]["dataset"] if k == "lsiv" and stat == "mean" else s[k][stat] for k in metrics]
            lines.append("| " + " | ".join([name, split, str(s["n"])] + [_fmt(v) for v in vals]) + " |")
    return lines


def format_table(result: dict, stat: str = "mean") -> str:
    """Markdown: geometry table (AbsRel %, δ1 %, LSIV, CD raw and LeReS-calibrated, coverage),
    fields-and-camera table (L1 and MSE), medians of the whole set, then what was missing or failed."""
    lines = _table(result, GEOMETRY_METRICS, stat, f"Geometry ({stat}s over views; LSIV: Σsse / Σpixels "
                   "of the split; CD in camera heights²)")
    lines += [""] + _table(result, FIELD_METRICS, stat, f"Fields and camera ({stat}s over views, "
                           "over the object mask)")
    lines += ["", "Medians over views (all):", "",
              "| method | " + " | ".join(METRICS[k][0] for k in _MEDIANS) + " |",
              "|" + "---|" * (len(_MEDIANS) + 1)]
    for name, block in result["methods"].items():
        s = block["all"]
        lines.append("| " + " | ".join([name] + [_fmt(s[k]["median"]) for k in _MEDIANS]) + " |")
    cc = result["constant_camera"]
    lines += ["", f"{result['views']} ground-truth views; constant camera (fixed, eyeballed): vfov "
              f"{cc['vfov_deg']:.0f}°, pitch {cc['pitch_deg']:.0f}°, roll {cc['roll_deg']:.0f}°; pitch "
              f"split around {result['mean_gt_pitch_deg']:.1f}° (small < 10°, medium 10–30°, large > 30°). "
              "δ1 and coverage higher is better, all else lower."]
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
    return "\n".join(lines)
