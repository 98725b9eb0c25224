"""Predictions of a ``depth``-objective network (the Table-3 ablation) as per-view depth maps.

``orgdata train --objective depth`` trains the ORG network to regress the object's camera
z-depth up to scale and shift (:mod:`orgdata.model.objectives`). :func:`predict_depth_dataset`
writes its prediction for every view of a dataset split as one file per view named by
:func:`orgdata.dataset.viewfiles.view_stem` (``write_map``), which is what
``orgdata eval --depth DIR`` scores (after its scale-and-shift calibration), like any external
depth estimator's maps.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..dataset import format as fmt
from ..fileio import atomic_write_json
from ..dataset.viewfiles import MAP_SUFFIXES, write_map
from ..errors import ParameterError
from .data import ShardDataset
from .infer import forward_letterboxed
from .train import load_checkpoint

__all__ = ["predict_depth_dataset", "MARKER"]

#: written last into the output directory: what produced the maps (and proof that it may be
#: rewritten by the same checkpoint)
MARKER = "depth_predictions.json"


def _check_out_dir(out: Path, checkpoint: str) -> None:
    if not out.exists() or not any(out.iterdir()):
        return
    marker = out / MARKER
    if marker.is_file():
        try:
            prev = json.loads(marker.read_text()).get("checkpoint")
        except json.JSONDecodeError:
            prev = None
        if prev == checkpoint:
            return
        raise ParameterError(f"{out}: holds depth predictions of another checkpoint ({prev}); "
                             "use another $out_dir")
    raise ParameterError(f"{out}: not empty and not a depth prediction directory (no {MARKER}); "
                         "use an empty or new $out_dir")


def predict_depth_dataset(checkpoint, data, out_dir, split: str = "test", index=None,
                          size: int | None = None, device="cpu", progress: bool = True,
                          suffix: str = ".npy", limit: int | None = None) -> Path:
    """Write ``OUT/<view_stem>.npy`` (or ``.exr``) for every view of ``split`` of ``data``: the
    depth-objective network's output at the view's resolution (letterboxed like every
    prediction, :func:`~orgdata.model.infer.forward_letterboxed`), float32, every pixel (the
    loss only saw object pixels: score it on the object mask). The split is the run's (its
    ``split_seed`` and, unless ``index`` is given, its qc index). Returns ``out_dir``.

    Refuses a checkpoint of another objective, an empty split, and a non-empty ``out_dir`` that
    is not an earlier output of the same checkpoint."""
    if suffix not in MAP_SUFFIXES[:2]:
        raise ValueError(f"suffix must be .npy or .exr, got {suffix!r}")
    out = Path(out_dir)
    ck = str(Path(checkpoint).resolve())
    net, cfg, step = load_checkpoint(checkpoint, device, objective="depth")
    _check_out_dir(out, ck)
    S = int(size or cfg.size)
    idx = index if index is not None else cfg.index
    ds = ShardDataset(data, split, S, index=idx, split_seed=cfg.split_seed,
                      split_fractions=tuple(cfg.split_fractions))
    if len(ds) == 0:
        raise ValueError(f"{data}: no views in split {split!r} "
                         f"({'index ' + str(idx) if idx else 'split by object hash, seed ' + str(cfg.split_seed)})")
    n = len(ds) if limit is None else min(len(ds), int(limit))
    out.mkdir(parents=True, exist_ok=True)
    for i in tqdm(range(n), disable=not progress, desc="predict depth"):
        rec = ds.record(i)
        rgba = fmt.decode_png(fmt.rgb_png_of(rec))
        pred, _ = forward_letterboxed(net, rgba, S, device)
        write_map(out, rec["object_id"], int(rec["view"]), np.asarray(pred[0], np.float32), suffix)
    atomic_write_json(out / MARKER, {"checkpoint": ck, "step": step, "objective": "depth",
                                     "data": str(Path(data).resolve()), "split": split,
                                     "index": str(idx) if idx else None, "views": n, "size": S})
    return out
