"""Which views a checkpoint trained on: the object split of the run that made it.

``predict --dataset``, ``eval`` and ``export --images`` default to the **test** split of that
run, and ``eval`` refuses views of objects the run trained on unless asked (``--include-train``).
The split is what ``orgdata train`` recorded in ``RUN_DIR/config.json`` (``train.split_seed``,
``train.split_fractions``, ``train.index``; ``data`` = the training dataset), read here without
torch. A prediction folder carries the same record in ``predictions.json`` (``split``), so
``eval`` knows the split of the predictions it scores even when the run directory has moved.

The train objects are those of the run's own dataset that :func:`orgdata.dataset.splits.
object_splits` (or the run's qc index) put in ``train``: exactly what the loader trained on.
When that dataset cannot be read any more, the split of the evaluated dataset's own objects
stands in (the same hash, so the same answer for every object both hold).
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from ..dataset.reader import Dataset
from ..dataset.splits import DEFAULT_FRACTIONS, ViewIndex, object_splits, select_views
from ..errors import NamesParameters, ParameterError

__all__ = ["RunSplit", "run_split", "run_dir_of", "SplitRefused"]


class SplitRefused(ParameterError):
    """The selected views include objects the checkpoint trained on."""


class IndexGone(NamesParameters, FileNotFoundError):
    """The qc index a run trained with is no longer where the run recorded it."""


@dataclass(frozen=True)
class RunSplit:
    """The object split of one training run (``run`` None: no run known, the default hash split
    with ``seed``)."""

    run: str | None = None
    seed: int = 0
    fractions: tuple[float, float, float] = DEFAULT_FRACTIONS
    index: str | None = None
    data: str | None = None

    def view_index(self) -> ViewIndex | None:
        if self.index is None:
            return None
        try:
            return ViewIndex(self.index)
        except FileNotFoundError:
            raise IndexGone(f"{self.index}: the qc index run {self.run} trained with is gone; "
                            "pass $index to name it") from None

    def select(self, keys, split: str, index=None) -> list[tuple[str, int]]:
        """The keys of ``split`` under this run's split (``index``: another qc index instead)."""
        if index is not None and not isinstance(index, ViewIndex):
            index = ViewIndex(index)
        return select_views(keys, split, index if index is not None else self.view_index(),
                            seed=self.seed, fractions=self.fractions)

    def trained_objects(self, object_ids) -> set[str]:
        """Those of ``object_ids`` the run trained on (empty when no run is known)."""
        ids = set(object_ids)
        if self.run is None:
            return set()
        if self.index is not None:
            return ids & self.view_index().kept_objects("train")
        train_ids = None
        if self.data and Path(self.data).is_dir():
            try:
                train_ids = {o for o, _ in Dataset(self.data).keys()}
            except (OSError, ValueError):
                train_ids = None
        split = object_splits(train_ids if train_ids else ids, self.seed, self.fractions)
        return {o for o in ids if split.get(o) == "train"}

    def describe(self) -> str:
        how = (f"qc index {self.index}" if self.index else
               f"split seed {self.seed}, fractions {'/'.join(f'{f:g}' for f in self.fractions)}")
        return f"run {self.run} ({how})" if self.run else f"no run given ({how}; name the checkpoint's run to use its split)"

    def to_dict(self) -> dict:
        return {"run": self.run, "seed": self.seed, "fractions": list(self.fractions), "index": self.index,
                "data": self.data}

    @classmethod
    def from_dict(cls, d: dict) -> "RunSplit":
        return cls(d.get("run"), int(d.get("seed", 0)), tuple(float(x) for x in d.get("fractions", DEFAULT_FRACTIONS)),
                   d.get("index"), d.get("data"))


def run_dir_of(path) -> Path | None:
    """The run directory of a run directory or of a ``.safetensors`` file in its ``checkpoints/``."""
    p = Path(path).resolve()
    run = p if p.is_dir() else p.parent.parent
    return run if (run / "config.json").is_file() else None


def run_split(path) -> RunSplit | None:
    """The :class:`RunSplit` of a run directory, a checkpoint file inside one, or an ``orgdata
    predict`` folder (its ``predictions.json``); None when ``path`` is none of these or records
    no run. Raises ``ValueError`` naming the file when a record is unreadable."""
    p = Path(path)
    man = p / "predictions.json" if p.is_dir() else None
    if man is not None and man.is_file():
        try:
            d = json.loads(man.read_text())
        except (OSError, ValueError) as e:
            raise ValueError(f"{man}: unreadable ({e})") from None
        if isinstance(d.get("split"), dict):
            return RunSplit.from_dict(d["split"])
        ck = (d.get("checkpoint") or {}).get("path")
        return run_split(ck) if ck and Path(ck).exists() else None
    run = run_dir_of(p)
    if run is None:
        return None
    cfg = run / "config.json"
    try:
        d = json.loads(cfg.read_text())
        t = d["train"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{cfg}: not a readable run config ({type(e).__name__}: {e})") from None
    index = t.get("index")
    if index and not Path(index).is_absolute():
        index = str((run / index).resolve()) if (run / index).exists() else str(Path(index).resolve())
    return RunSplit(str(run), int(t.get("split_seed", 0)),
                    tuple(float(x) for x in t.get("split_fractions", DEFAULT_FRACTIONS)), index, d.get("data"))
