"""``orgdata predict``'s output folder: what a person looks at, and what ``eval`` reads.

Layout of ``OUT/``::

    predictions.json        what made it: checkpoint (path, weights sha256, step), network size,
                            orgdata version, counts, the failures with their reasons, complete flag
    predictions.parquet     the index: one row per predicted view, in the dataset row format
                            (orgdata.dataset.reader.Dataset opens OUT, so `eval`, `reconstruct
                            --source OUT`, `shadow --predictions OUT` read it) plus the columns
                            status ("ok" / "failed"), reason, dir, residual_deg, checkpoint_sha256
    <view stem>/            one folder per view, named by orgdata.dataset.viewfiles.view_stem:
        fields.png          latitude contours every 10° (horizon bold) and up-vector arrows
        ph_front.png        front / back pixel height, colour map with a colour bar (pixels,
        ph_back.png         one scale for both)
        labels.exr          float32 ph_front, ph_back (px, NaN off the object), latitude (rad),
                            up_x, up_y (image axes, y down), mask: `orgdata shadow IMAGE --fields`
        camera.json         vfov, pitch, roll (degrees), K, R, position, fit residual (degrees)
        depth.exr           depth_front, depth_back (camera z-depth in camera heights, 0 where
                            invalid), valid_front, valid_back
        cloud.ply           front + back points coloured from the image, standing on a grey
                            patch of ground points at z = 0 (scale-free frame, camera at (0, 0, 1))

Camera, depth and cloud come from :func:`orgdata.geometry.from_fields.geometry_from_labels`, the
function ``eval``, ``reconstruct`` and ``shadow`` use, on the labels exactly as stored, so the
same view gives the same geometry in every command.

Rules:

- ``OUT`` must be new, empty, or an earlier prediction folder of the same checkpoint (the same
  weights, by sha256) at the same network size; anything else (a dataset, another checkpoint's
  predictions, other files) is refused before anything is written (:class:`FolderRefused`;
  ``orgdata predict`` exits 2): predict another checkpoint into another ``--out``.
- Rerunning with the same checkpoint **resumes**: views that already have a row (from a finished
  run, or committed by a run that was killed) are skipped and counted (``redo=True`` predicts
  them again); an image keeps the ``object_id``/``view`` it got the first time, found by its
  absolute path; a dataset view keeps its own. Every other view is kept.
- A view whose camera cannot be recovered (or whose pixels all fail to reproject) is
  ``status = "failed"`` with the reason; its fields, pictures and labels are still written, the
  run goes on. A picture that cannot be read, predicted or drawn (e.g. a 1×1 image) is a failure
  without a row, with its reason; the run goes on.
- Every file is written atomically. The rows are committed every few views to ``OUT/.partial/``
  and merged into the index, streamed to a temporary file and renamed at the end; a killed run
  leaves the previous index (and ``complete: false``) plus its committed rows: rerun it.
- ``predictions.json`` records the object split of the checkpoint's run (``split``:
  :class:`orgdata.tools.runsplit.RunSplit`) and the split the views came from (``split_name``),
  so ``eval`` scores the run's held-out views by default.
"""
from __future__ import annotations

import contextlib
import json
import os
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pyarrow as pa
import shutil
from tqdm import tqdm

from ..errors import ParameterError, InputError
from ..dataset import format as fmt
from ..dataset.hf import with_features
import pyarrow.parquet as pq

from ..fileio import atomic_path, atomic_write_bytes, atomic_write_json
from ..dataset.viewfiles import view_stem
from ..geometry.from_fields import geometry_from_labels
from .preview import fields_picture, ph_picture
from .reconstruct import exr_bytes, from_geometry, write_geometry_files
from .. import __version__
from .runsplit import RunSplit, run_split
from ..dataset.reader import Dataset
from ..dataset.splits import ViewIndex

__all__ = ["INDEX_NAME", "MANIFEST_NAME", "VIEW_FILES", "LABEL_FILE_CHANNELS", "INDEX_SCHEMA",
           "PredictionFolder", "FolderRefused", "write_view_files", "predict_images", "predict_dataset"]

INDEX_NAME = "predictions.parquet"
PARTIAL_DIR = ".partial"
MANIFEST_NAME = "predictions.json"
VIEW_FILES = ("fields.png", "ph_front.png", "ph_back.png", "labels.exr", "camera.json", "depth.exr",
              "cloud.ply")
LABEL_FILE_CHANNELS = ("ph_front", "ph_back", "latitude", "up_x", "up_y", "mask")
_EXTRA = [("status", pa.string()), ("reason", pa.string()), ("dir", pa.string()),
          ("residual_deg", pa.float64()), ("checkpoint_sha256", pa.string())]
INDEX_SCHEMA = with_features(pa.schema(list(fmt.SCHEMA) + [pa.field(n, t) for n, t in _EXTRA],
                                       metadata=fmt.SCHEMA.metadata), images=("rgb_png",))
_ROW_GROUP = 16


class FolderRefused(ParameterError):
    """``--out`` holds something this run must not write into."""


@dataclass
class ViewResult:
    object_id: str
    view: int
    status: str
    reason: str = ""
    files: list = field(default_factory=list)


def write_view_files(out_dir, rgba, labels: dict, source: str, pictures: bool = True,
                     extra: dict | None = None):
    """The per-view files of the module docstring for ``labels`` (storage units, the prediction's
    ``mask`` channel = the object) into ``out_dir``. Returns ``(FieldGeometry | None, reason,
    files written)``; the geometry is None (and ``reason`` says why) when the camera cannot be
    recovered or no pixel reprojects: then camera.json, depth.exr and cloud.ply are not written
    (stale copies of them are removed)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    geo, reason = None, ""
    try:
        geo = geometry_from_labels(labels)
        write_geometry_files(from_geometry(geo, rgba), out, source, extra)
        written += ["camera.json", "depth.exr", "cloud.ply"]
    except ValueError as e:
        geo, reason = None, f"no geometry: {e}"
    shape = np.shape(labels["ph_front"])
    atomic_write_bytes(out / "labels.exr", exr_bytes(
        {k: np.asarray(labels.get(k, np.full(shape, np.nan)), np.float32) for k in LABEL_FILE_CHANNELS}))
    written.append("labels.exr")
    if pictures:
        title = ("camera not recovered" if geo is None else
                 f"vfov {geo.fit.vfov_deg:.1f}°  pitch {geo.fit.pitch_deg:+.1f}°  roll "
                 f"{geo.fit.roll_deg:+.1f}°  (fit residual {geo.fit.residual_deg:.2f}°)")
        atomic_write_bytes(out / "fields.png", fields_picture(rgba, labels["latitude"], labels["up_x"],
                                                              labels["up_y"], title))
        ph = [np.asarray(labels[k], np.float64) for k in ("ph_front", "ph_back")]
        fin = np.concatenate([p[np.isfinite(p)] for p in ph])
        vmax = float(fin.max()) if fin.size else 1.0
        for k, p in zip(("ph_front", "ph_back"), ph):
            atomic_write_bytes(out / f"{k}.png", ph_picture(p, vmax, f"pixel height, {k[3:]} (px)"))
            written.append(f"{k}.png")
        written.append("fields.png")
    for name in VIEW_FILES:  # a rerun must not leave another run's files beside these
        if name not in written:
            (out / name).unlink(missing_ok=True)
    return geo, reason, written


class PredictionFolder:
    """One run's access to ``OUT`` (module docstring): the refusal check happens on creation."""

    def __init__(self, root, checkpoint: dict, network_size: int, split: dict | None = None):
        self.root = Path(root)
        self.checkpoint = dict(checkpoint)
        self.size = int(network_size)
        self.split = split
        self.index_path = self.root / INDEX_NAME
        self.manifest_path = self.root / MANIFEST_NAME
        self.partial_dir = self.root / PARTIAL_DIR
        self.old_manifest = self._check()
        self._old_keys: dict[tuple[str, int], str] = {}
        self._old_failed: dict[tuple[str, int], str] = {}
        self._parts = sorted(self.partial_dir.glob("part-*.parquet")) if self.old_manifest else []
        if self.index_path.exists() or self._parts:
            self._read_old_index()
        self._n_parts = 0
        self._writer = None
        self._buffer: list[dict] = []
        self.skipped = 0
        self.skipped_failures: list[dict] = []  # skipped views that had failed before
        self.results: list[ViewResult] = []
        self.failures: list[dict] = []

    # refusal -------------------------------------------------------------------------------
    def _check(self) -> dict | None:
        r = self.root
        if r.exists() and not r.is_dir():
            raise FolderRefused(f"{r}: exists and is not a directory")
        if not r.exists() or not any(r.iterdir()):
            return None
        if not self.manifest_path.is_file():
            has = sorted(p.name for p in r.iterdir())[:5]
            what = ("a dataset (manifest.json / shards/)" if {"manifest.json", "shards"} & set(has)
                    else "other files: " + ", ".join(has))
            raise FolderRefused(f"{r}: not empty and not an orgdata prediction folder (it holds {what}); "
                                "predict into a new or empty $out_dir")
        try:
            old = json.loads(self.manifest_path.read_text())
            old_ck = old["checkpoint"]
            old_sha, old_size = old_ck["sha256"], int(old["network_size"])
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise FolderRefused(f"{self.manifest_path}: not a readable prediction manifest "
                                f"({type(e).__name__}: {e}); predict into a new or empty $out_dir") from None
        if old_sha != self.checkpoint["sha256"]:
            raise FolderRefused(
                f"{r}: holds predictions of another checkpoint ({old_ck.get('path')}, step "
                f"{old_ck.get('step')}, weights sha256 {old_sha[:12]}); this run uses "
                f"{self.checkpoint.get('path')} (step {self.checkpoint.get('step')}, sha256 "
                f"{self.checkpoint['sha256'][:12]}): predict into another $out_dir")
        if old_size != self.size:
            raise FolderRefused(f"{r}: its predictions were made at network size {old_size}, this run "
                                f"uses {self.size}: predict into another $out_dir")
        return old

    _OLD_COLUMNS = ("object_id", "view", "source", "status", "reason")

    def _remember(self, t):
        cols = [t.column(c).to_pylist() if c in t.column_names else [None] * t.num_rows for c in self._OLD_COLUMNS]
        for o, v, s, status, reason in zip(*cols):
            self._old_keys[(o, int(v))] = s
            if status is not None and status != "ok":
                self._old_failed[(o, int(v))] = reason or status
            else:
                self._old_failed.pop((o, int(v)), None)

    def _read_old_index(self):
        empty = pa.table({c: pa.array([], pa.string()) for c in self._OLD_COLUMNS})
        try:
            t = (pq.read_table(self.index_path, columns=list(self._OLD_COLUMNS))
                 if self.index_path.exists() else empty)
        except Exception as e:  # noqa: BLE001 - name the file
            raise FolderRefused(f"{self.index_path}: unreadable ({type(e).__name__}: {e}); predict "
                                "into a new $out_dir") from None
        self._remember(t)
        good = []
        for p in self._parts:  # rows a killed run committed
            try:
                t = pq.read_table(p, columns=list(self._OLD_COLUMNS))
            except Exception:  # noqa: BLE001 - a torn part is ignored: its views are predicted again
                continue
            good.append(p)
            self._remember(t)
        self._parts = good

    def earlier_failures(self, keys) -> list[dict]:
        """Those of ``keys`` whose row in this folder (from an earlier run) is a failed view, with
        the reason: a resume that skips them must still report them."""
        return [{"object_id": k[0], "view": int(k[1]), "reason": self._old_failed[(k[0], int(k[1]))]}
                for k in keys if (k[0], int(k[1])) in self._old_failed]

    def written(self, keys) -> list[tuple[str, int]]:
        """Those of ``keys`` that already have a row in this folder (to skip on a resume)."""
        return [k for k in keys if (k[0], int(k[1])) in self._old_keys]

    # keys ----------------------------------------------------------------------------------
    def image_keys(self, paths) -> list[tuple[str, int]]:
        """``(object_id, view)`` per image: the key an earlier run gave the same absolute path,
        else ``(file stem, first free view number)``."""
        by_source = {s: k for k, s in self._old_keys.items()}
        for f in (self.old_manifest or {}).get("failures", []):
            by_source.setdefault(f.get("source"), (f["object_id"], int(f["view"])))
        used = set(self._old_keys) | {(f["object_id"], int(f["view"]))
                                      for f in (self.old_manifest or {}).get("failures", [])}
        keys, mine = [], set()
        for p in paths:
            src = str(Path(p).resolve())
            k = by_source.get(src)
            if k is None or k in mine:
                stem, v = Path(p).stem, 0
                while (stem, v) in used or (stem, v) in mine:
                    v += 1
                k = (stem, v)
            keys.append(k)
            mine.add(k)
        return keys

    # writing -------------------------------------------------------------------------------
    def _manifest(self, complete: bool) -> dict:
        now = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        old = self.old_manifest or {}
        split = self.split if self.split is not None else old.get("split")
        extra = {"split": split} if split is not None else {}
        if self.split is not None and self.split.get("name"):
            extra["split_name"] = self.split["name"]
        return {"kind": "orgdata predictions", "orgdata_version": __version__,
                "checkpoint": self.checkpoint, "network_size": self.size, **extra,
                "created": (self.old_manifest or {}).get("created", now), "updated": now,
                "complete": complete}

    @contextlib.contextmanager
    def writing(self, planned):
        """Open the run: claim the folder, stream the index (keeping the earlier views not in
        ``planned``); on a normal exit the index is renamed into place and the manifest updated."""
        planned = {(o, int(v)) for o, v in planned}
        self.root.mkdir(parents=True, exist_ok=True)
        old_failures = [f for f in (self.old_manifest or {}).get("failures", [])
                        if (f["object_id"], int(f["view"])) not in planned]
        atomic_write_json(self.manifest_path, {**self._manifest(False), "failures": old_failures})
        kept = 0
        parts = [pq.read_table(p) for p in self._parts]
        in_parts = {(o, int(v)) for t in parts
                    for o, v in zip(t.column("object_id").to_pylist(), t.column("view").to_pylist())}
        self.partial_dir.mkdir(exist_ok=True)
        with atomic_path(self.index_path) as tmp:
            writer = pq.ParquetWriter(tmp, INDEX_SCHEMA, compression="zstd")
            try:
                sources = []
                if self.index_path.exists():
                    pf = pq.ParquetFile(self.index_path)
                    sources += [(pf.read_row_group(g), in_parts) for g in range(pf.num_row_groups)]
                sources += [(t, set()) for t in parts]  # a killed run's rows supersede older ones
                for t, newer in sources:
                    keys = zip(t.column("object_id").to_pylist(), t.column("view").to_pylist())
                    keep = [(o, int(v)) not in planned and (o, int(v)) not in newer for o, v in keys]
                    if any(keep):
                        t = fmt.conform(t.filter(pa.array(keep)), INDEX_SCHEMA, str(self.index_path))
                        writer.write_table(t)
                        kept += t.num_rows
                self._writer = writer
                yield self
                self._flush()
            finally:
                self._writer = None
                writer.close()

        shutil.rmtree(self.partial_dir, ignore_errors=True)  # merged into the index just renamed
        failures = sorted(old_failures + self.failures, key=lambda f: (f["object_id"], f["view"]))
        ok = sum(r.status == "ok" for r in self.results)
        atomic_write_json(self.manifest_path, {
            **self._manifest(True), "views": kept + sum(r.status != "error" for r in self.results),
            "this_run": {"ok": ok, "failed": len(self.results) - ok}, "failures": failures})

    def _flush(self):
        if self._buffer:
            t = pa.Table.from_pylist(self._buffer, schema=INDEX_SCHEMA)
            self._writer.write_table(t)
            # committed for a resume after a kill (merged and removed at the end of the run)
            with atomic_path(self.partial_dir / f"part-{os.getpid()}-{time.time_ns()}-{self._n_parts:05d}.parquet") as p:
                pq.write_table(t, p, compression="zstd")
            self._n_parts += 1
            self._buffer.clear()

    def fail(self, key, source: str, reason: str) -> ViewResult:
        """Record a view that produced nothing (e.g. an unreadable picture)."""
        self.failures.append({"object_id": key[0], "view": int(key[1]), "source": source, "reason": reason})
        r = ViewResult(key[0], int(key[1]), "error", reason)
        self.results.append(r)
        return r

    def add(self, key, source: str, rgba, labels: dict, pictures: bool = True,
            stored: bool = False) -> ViewResult:
        """Write one predicted view (its folder and its index row). ``stored``: ``labels`` are
        already at the row format's precision (:meth:`Predictor.labels` returns them so), which
        saves a second EXR round trip."""
        oid, view = key[0], int(key[1])
        stem = view_stem(oid, view)
        if not stored:
            labels = fmt.as_stored(labels)  # the geometry of exactly what the index will hold
        geo, reason, files = write_view_files(
            self.root / stem, rgba, labels, source, pictures,
            extra={"object_id": oid, "view": view, "image": source,
                   "checkpoint": self.checkpoint.get("path"), "checkpoint_step": self.checkpoint.get("step")})
        H, W = rgba.shape[:2]
        nan = float("nan")
        lab = {k: np.asarray(v, np.float32) for k, v in labels.items()}
        if geo is not None:
            c, fit = geo.camera, geo.fit
            K, R, pos = c.K, c.R, c.position
            vfov, pitch, roll, res = fit.vfov_deg, fit.pitch_deg, fit.roll_deg, fit.residual_deg
            for side, r in (("front", geo.front), ("back", geo.back)):
                lab[f"depth_{side}"] = np.where(r.valid, r.depth, np.nan).astype(np.float32)
        else:
            K, R, pos = np.full((3, 3), nan), np.full((3, 3), nan), np.full(3, nan)
            vfov = pitch = roll = res = nan
        for side in ("front", "back"):
            lab.setdefault(f"depth_{side}", np.full((H, W), np.nan, np.float32))
        row = fmt.ViewRow(object_id=oid, view=view, source=source, seed=0, width=W, height=H,
                          vfov_deg=vfov, pitch_deg=pitch, roll_deg=roll, yaw_deg=0.0, K=K, R=R,
                          camera_position=pos, object_to_world=np.eye(4), rgba=rgba, labels=lab)
        status = "ok" if geo is not None else "failed"
        # a network's fields are not those of a camera: every channel stored (the full layout)
        exr = fmt.encode_labels(lab, full=True)
        self._buffer.append({**fmt.row_to_record(row, labels_exr=exr), "status": status, "reason": reason, "dir": stem,
                             "residual_deg": res, "checkpoint_sha256": self.checkpoint["sha256"]})
        if len(self._buffer) >= _ROW_GROUP:
            self._flush()
        if status != "ok":
            self.failures.append({"object_id": oid, "view": view, "source": source, "reason": reason})
        r = ViewResult(oid, view, status, reason, files)
        self.results.append(r)
        return r

    def add_or_fail(self, key, source: str, rgba, predict, pictures: bool = True) -> ViewResult:
        """:meth:`add` of ``predict(rgba)`` (stored-precision labels); any error while predicting
        or writing this view (a picture too small to draw, a network that refuses the size ...)
        is this view's failure with its reason, and the run goes on."""
        try:
            return self.add(key, source, rgba, predict(rgba), pictures, stored=True)
        except InputError as e:  # the picture's own problem: its reason as it is
            return self.fail(key, source, " ".join(str(e).split()))
        except Exception as e:  # noqa: BLE001 - one view's problem, never the run's
            return self.fail(key, source, f"{type(e).__name__}: {e}")

    def summary(self) -> dict:
        ok = [r for r in self.results if r.status == "ok"]
        bad = [r for r in self.results if r.status != "ok"]
        return {"out": str(self.root), "index": str(self.index_path), "ok": len(ok), "failed": len(bad),
                "skipped": self.skipped, "failed_earlier": list(self.skipped_failures),
                "rows": sum(r.status != "error" for r in self.results),
                "failures": [{"object_id": r.object_id, "view": r.view, "reason": r.reason} for r in bad]}


def _run_split_of(predictor):
    """The object split of the run that made ``predictor``'s checkpoint."""
    rs = run_split(predictor.checkpoint["path"]) if predictor.checkpoint.get("path") else None
    return rs if rs is not None else RunSplit(None, predictor.split_seed)


def predict_images(predictor, images, out_dir, masks=None, masker=None, pictures: bool = True,
                   progress: bool = True, redo: bool = False) -> dict:
    """Predict each image file into the prediction folder ``out_dir``. ``masks``: None or one
    mask file per image; ``masker``: a callable ``rgb → mask`` (e.g.
    :class:`~orgdata.model.predict.RembgMasker`). Pictures that cannot be read, or whose mask
    is missing or does not fit, or that cannot be predicted or drawn, are recorded as failures;
    the others go on. Images that already have a row in ``out_dir`` are skipped unless ``redo``.
    Returns the :meth:`PredictionFolder.summary`."""
    images = [Path(p) for p in images]
    if not images:
        raise ValueError("no images to predict")
    if masks and len(masks) != len(images):
        raise ParameterError(f"{len(masks)} masks for {len(images)} images: give one mask per image ($masks)")
    from ..model.predict import load_rgba  # lazy: torch (the train extra)

    folder = PredictionFolder(out_dir, predictor.checkpoint, predictor.size,
                              split={**_run_split_of(predictor).to_dict(), "name": None})
    keys = folder.image_keys(images)
    done = set() if redo else set(folder.written(keys))
    todo = [(k, p, key) for k, (p, key) in enumerate(zip(images, keys)) if key not in done]
    folder.skipped = len(keys) - len(todo)
    folder.skipped_failures = folder.earlier_failures(sorted(done))
    with folder.writing([key for _, _, key in todo]):
        for k, p, key in tqdm(todo, disable=not progress, desc="predict", unit="image"):
            src = str(p.resolve())
            try:
                rgba = load_rgba(p, masks[k] if masks else None, masker)
            except Exception as e:  # noqa: BLE001 - an unreadable picture is its own failure
                folder.fail(key, src, str(e) if isinstance(e, ValueError) else f"{type(e).__name__}: {e}")
                continue
            folder.add_or_fail(key, src, rgba, predictor.labels, pictures)
    return folder.summary()


def predict_dataset(predictor, data, out_dir, split: str | None = None, index=None, limit: int | None = None,
                    pictures: bool = True, progress: bool = True, split_seed: int | None = None,
                    redo: bool = False) -> dict:
    """Predict the views of a dataset: ``split`` (default ``"test"``) of the object split of the
    run that made the checkpoint (:func:`orgdata.tools.runsplit.run_split`: its split seed or qc
    index; ``split_seed`` or ``index`` override it), keeping their ``object_id`` / ``view`` so
    that ``orgdata eval OUT DATASET`` pairs them with the ground truth. Views already predicted
    into ``out_dir`` are skipped unless ``redo``."""
    ds = Dataset(data)
    if index is not None and not isinstance(index, ViewIndex):
        index = ViewIndex(index)
    split = split or "test"
    rs = _run_split_of(predictor)
    if split_seed is not None:
        rs = replace(rs, seed=int(split_seed))
    keys = rs.select(ds.keys(), split, index)
    if limit is not None:
        if int(limit) < 1:
            raise ValueError(f"limit must be ≥ 1, got {limit}")
        keys = keys[:int(limit)]
    if not keys:
        raise ValueError(f"{data}: no view of split {split!r} under {rs.describe()}"
                         + (f" in the index {index.path}" if index is not None else ""))
    record = {**rs.to_dict(), "name": split, "views_index": str(index.path) if index is not None else None}
    folder = PredictionFolder(out_dir, predictor.checkpoint, predictor.size, split=record)
    done = set() if redo else set(folder.written(keys))
    todo = [k for k in keys if k not in done]
    folder.skipped = len(keys) - len(todo)
    folder.skipped_failures = folder.earlier_failures(sorted(done))
    with folder.writing(todo):
        for key in tqdm(todo, disable=not progress, desc="predict", unit="view"):
            si = ds.index()[key][0]
            src = f"{ds.shard_paths[si]}"
            try:
                rec = ds.get_record(*key)
                rgba = fmt.decode_png(fmt.rgb_png_of(rec))
                if not (rgba[..., 3] > 127).any():
                    raise ValueError("the view's alpha is empty (no object pixel)")
            except Exception as e:  # noqa: BLE001 - a broken row is this view's failure
                folder.fail(key, src, f"{type(e).__name__}: {e}" if not isinstance(e, ValueError) else str(e))
                continue
            rgba = rgba.copy()
            rgba[..., 3] = np.where(rgba[..., 3] > 127, 255, 0)
            folder.add_or_fail(key, src, rgba, predictor.labels, pictures)
    where = f" in the index {index.path}" if index is not None else ""
    return {**folder.summary(), "split": f"split {split} of {rs.describe()}{where}: "
                                         f"{len({o for o, _ in keys})} objects, {len(keys)} views"}
