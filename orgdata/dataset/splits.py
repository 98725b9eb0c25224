"""Train/val/test splits by object, and the view index that ``orgdata qc`` writes.

One implementation of "which split is this object in" for the whole package: the loader, ``qc``,
``eval``/``predict --split`` all call :func:`object_splits` (:func:`split_of`, plus one rule for
tiny datasets, so that training, predict and eval agree on every dataset size). All views of an object land in the same
split (the paper splits 8:1:1 by object), and the answer depends only on the object id, the split
seed and the fractions: never on file order or on which other objects exist.

The index (``INDEX.parquet``, written by ``orgdata qc``) has one row per view:

==================  ==============  ==============================================================
column              type            meaning
==================  ==============  ==============================================================
``object_id``       string          as in the shards
``view``            int32           as in the shards
``keep``            bool            passed every QC rule
``failed_rules``    list<string>    names of the rules it failed (empty when kept)
``split``           string          ``train`` / ``val`` / ``test`` (:func:`split_of`)
==================  ==============  ==============================================================

plus ``fallback_rules`` (list<string>: the rules that judged the view by their fallback, its
measure missing) and any measure columns ``qc`` copied (``mask_fraction``, ...). Readers need
only the five above.
"""
from __future__ import annotations

import hashlib
from pathlib import Path

__all__ = ["SPLITS", "DEFAULT_FRACTIONS", "split_of", "split_unit", "object_splits", "INDEX_COLUMNS", "read_index",
           "ViewIndex", "select_views"]

SPLITS = ("train", "val", "test")
#: The paper's 8:1:1.
DEFAULT_FRACTIONS = (0.8, 0.1, 0.1)
INDEX_COLUMNS = ("object_id", "view", "keep", "failed_rules", "split")


def split_unit(object_id: str, seed: int = 0) -> float:
    """A uniform number in [0, 1) fixed by ``(seed, object_id)`` (blake2b, machine-independent)."""
    h = hashlib.blake2b(f"{int(seed)}\x00{object_id}".encode("utf-8"), digest_size=8).digest()
    return int.from_bytes(h, "big") / 2.0 ** 64


def split_of(object_id: str, seed: int = 0, fractions: tuple[float, float, float] = DEFAULT_FRACTIONS) -> str:
    """``"train"``, ``"val"`` or ``"test"`` for ``object_id``: train if the object's unit number is
    below ``fractions[0]``, val below ``fractions[0] + fractions[1]``, else test."""
    fr = tuple(float(f) for f in fractions)
    if len(fr) != 3 or min(fr) < 0 or abs(sum(fr) - 1.0) > 1e-9:
        raise ValueError(f"split fractions must be three non-negative numbers summing to 1, got {fractions}")
    u = split_unit(object_id, seed)
    if u < fr[0]:
        return "train"
    return "val" if u < fr[0] + fr[1] else "test"


def object_splits(object_ids, seed: int = 0, fractions=DEFAULT_FRACTIONS) -> dict[str, str]:
    """``object_id → "train" | "val" | "test"``: :func:`~orgdata.dataset.splits.split_of`, then
    one adjustment for tiny datasets: when the hash puts no object in val and there are at
    least 2 objects, the object closest to the val interval moves there (from train if train
    keeps ≥ 1 object, else from test). Test is otherwise exactly ``split_of``'s."""
    ids = sorted(set(object_ids))
    out = {o: split_of(o, seed, fractions) for o in ids}
    if len(ids) >= 2 and "val" not in out.values():
        train = [o for o in ids if out[o] == "train"]
        test = [o for o in ids if out[o] == "test"]
        if len(train) >= 2 or not test:
            pick = max(train, key=lambda o: split_unit(o, seed))  # just below the val interval
        else:
            pick = min(test, key=lambda o: split_unit(o, seed))   # just above it
        out[pick] = "val"
    return out


class ViewIndex:
    """An ``orgdata qc`` index read back: ``(object_id, view) → (keep, split)``."""

    def __init__(self, path: str | Path):
        import pyarrow.parquet as pq  # lazy: pyarrow (0.3 s) for a light module

        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"{self.path}: no such index file (write one with `orgdata qc`)")
        try:
            t = pq.read_table(self.path)
        except Exception as e:  # noqa: BLE001 - name the file and the reason
            raise ValueError(f"{self.path}: not a readable Parquet index ({e})") from None
        missing = [c for c in INDEX_COLUMNS if c not in t.column_names]
        if missing:
            raise ValueError(f"{self.path}: not an orgdata qc index: missing columns {missing}")
        oid = t.column("object_id").to_pylist()
        view = t.column("view").to_pylist()
        keep = t.column("keep").to_pylist()
        split = t.column("split").to_pylist()
        bad = sorted({s for s in split if s not in SPLITS})
        if bad:
            raise ValueError(f"{self.path}: unknown split values {bad} (expected {', '.join(SPLITS)})")
        self._rows = {(o, int(v)): (bool(k), s) for o, v, k, s in zip(oid, view, keep, split)}

    def __len__(self) -> int:
        return len(self._rows)

    def __contains__(self, key) -> bool:
        return (key[0], int(key[1])) in self._rows

    def selects(self, object_id: str, view: int, split: str) -> bool:
        """True if the view is kept and in ``split`` (``"all"``: any split). Views missing from
        the index are not selected."""
        r = self._rows.get((object_id, int(view)))
        return r is not None and r[0] and (split == "all" or r[1] == split)

    def kept_objects(self, split: str = "all") -> set[str]:
        """Objects with at least one kept view (in ``split``; ``"all"``: any)."""
        return {o for (o, _v), (k, s) in self._rows.items() if k and (split == "all" or s == split)}

    def counts(self) -> dict[str, int]:
        out = {s: 0 for s in SPLITS}
        out["dropped"] = 0
        for keep, s in self._rows.values():
            if keep:
                out[s] += 1
            else:
                out["dropped"] += 1
        return out


def read_index(path: str | Path) -> ViewIndex:
    return ViewIndex(path)


def select_views(keys, split: str = "all", index: ViewIndex | None = None, seed: int = 0,
                 fractions: tuple[float, float, float] = DEFAULT_FRACTIONS) -> list[tuple[str, int]]:
    """The ``(object_id, view)`` keys of ``split`` (``"all"``, ``"train"``, ``"val"``, ``"test"``),
    in their given order: with an ``index`` its kept views of that split (views it does not list
    are left out), else every key whose object :func:`split_of` puts there (``"all"``: every key)."""
    if split != "all" and split not in SPLITS:
        raise ValueError(f"split must be all or one of {', '.join(SPLITS)}, got {split!r}")
    keys = [(o, int(v)) for o, v in keys]
    if index is not None:
        return [k for k in keys if index.selects(k[0], k[1], split)]
    if split == "all":
        return keys
    of = object_splits([o for o, _ in keys], seed, fractions)
    return [k for k in keys if of[k[0]] == split]
