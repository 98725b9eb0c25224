"""Read an orgdata dataset directory (or any folder of orgdata-format shards)."""
from __future__ import annotations

from pathlib import Path
from typing import Iterator

import pyarrow.parquet as pq

from .format import ViewRow, record_to_row
from .records import Manifest

__all__ = ["Dataset", "parse_row_ref", "require_dataset"]


def parse_row_ref(ref: str) -> tuple[str, int]:
    """``OBJECT_ID:VIEW`` → (object_id, view); the object id may itself contain ':'."""
    obj, sep, view = ref.rpartition(":")
    if not sep or not obj or not view.lstrip("-").isdigit():
        raise ValueError(f"row reference {ref!r} must look like OBJECT_ID:VIEW (e.g. chair/0001:3)")
    return obj, int(view)


def require_dataset(root: str | Path) -> "Dataset":
    """:class:`Dataset` ``root``; ``ValueError`` when the folder holds no dataset at all (no
    manifest, no shards, no prediction index) rather than an empty one."""
    ds = Dataset(root)
    if not ds.manifest and not ds.shard_paths:
        raise ValueError(f"{ds.root}: not an orgdata dataset (no manifest.json and no shards/*.parquet)")
    return ds


class Dataset:
    """A dataset directory: ``manifest.json`` (optional for prediction sets) plus ``shards/*.parquet``,
    or an ``orgdata predict`` folder (``predictions.parquet``).

    >>> ds = Dataset("demo-out")            # doctest: +SKIP
    >>> row = ds.get("spot/spot.obj", 0)    # doctest: +SKIP
    >>> row = ds.get("spot", 0)             # an unambiguous stem works too  # doctest: +SKIP
    """

    def __init__(self, root: str | Path):
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"{self.root}: not a dataset directory")
        mp = self.root / "manifest.json"
        #: the dataset's manifest (None: a folder without one, e.g. a prediction set)
        self.manifest: Manifest | None = Manifest.read(mp)
        if self.manifest is not None and self.manifest.shards:
            self.shard_paths = [self.root / s.file for s in self.manifest.shards]
        else:
            self.shard_paths = sorted((self.root / "shards").glob("*.parquet"))
        if not self.shard_paths and (self.root / "predictions.parquet").is_file():
            # an `orgdata predict` folder: its index holds the rows (orgdata.tools.predictions)
            self.shard_paths = [self.root / "predictions.parquet"]
        self._index: dict[tuple[str, int], tuple[int, int, int]] | None = None
        self._group = None

    def __len__(self) -> int:
        return sum(pq.ParquetFile(p).metadata.num_rows for p in self.shard_paths)

    def index(self) -> dict[tuple[str, int], tuple[int, int, int]]:
        """(object_id, view) → (shard number, row group, row within group), from two small columns."""
        if self._index is None:
            idx = {}
            for si, p in enumerate(self.shard_paths):
                pf = pq.ParquetFile(p)
                for g in range(pf.num_row_groups):
                    t = pf.read_row_group(g, columns=["object_id", "view"])
                    for r, (o, v) in enumerate(zip(t.column(0).to_pylist(), t.column(1).to_pylist())):
                        idx[(o, int(v))] = (si, g, r)
            self._index = idx
        return self._index

    def keys(self) -> list[tuple[str, int]]:
        return list(self.index())

    def records(self, columns=None) -> Iterator[dict]:
        """Every row as a plain dict (payloads still encoded), shard by shard."""
        for p in self.shard_paths:
            pf = pq.ParquetFile(p)
            for g in range(pf.num_row_groups):
                yield from pf.read_row_group(g, columns=columns).to_pylist()

    def rows(self, decode: bool = True) -> Iterator[ViewRow]:
        for rec in self.records():
            yield record_to_row(rec, decode=decode)

    def resolve_object_id(self, ref: str) -> str:
        """The object id ``ref`` names: the id itself, or an unambiguous short form — the file
        name (``spot.obj``), its stem (``spot``) or the id without extension (``spot/spot``).
        Raises ``KeyError`` naming the candidates when there are none or several."""
        ids = {o for o, _ in self.index()}
        if ref in ids:
            return ref
        def forms(oid: str) -> set[str]:
            name = oid.rsplit("/", 1)[-1]
            stem = name.rsplit(".", 1)[0]
            return {name, stem, oid.rsplit(".", 1)[0]}
        hits = sorted(o for o in ids if ref in forms(o))
        if len(hits) == 1:
            return hits[0]
        if hits:
            raise KeyError(f"{self.root}: {ref!r} is ambiguous: {', '.join(hits[:10])}")
        raise KeyError(f"{self.root}: no object {ref!r} (ids keep folder and extension, e.g. "
                       f"{next(iter(sorted(ids)), 'chairs/0001.glb')!r})")

    def get_record(self, object_id: str, view: int) -> dict:
        # exact ids first: resolving a short form walks every id, which per view of a dataset
        # walk (export, predict) would cost O(views²)
        loc = self.index().get((object_id, int(view)))
        if loc is None:
            try:
                object_id = self.resolve_object_id(object_id)
            except KeyError as e:
                reason = str(e.args[0]).split(": ", 1)[-1]
                raise KeyError(f"{self.root}: no row {object_id}:{view}: {reason}") from None
            loc = self.index().get((object_id, int(view)))
            if loc is None:
                raise KeyError(f"{self.root}: no row {object_id}:{view}") from None
        si, g, r = loc
        if self._group is None or self._group[0] != (si, g):
            # keep the last row group read: callers walking the index in order decode each once
            self._group = ((si, g), pq.ParquetFile(self.shard_paths[si]).read_row_group(g))
        return self._group[1].slice(r, 1).to_pylist()[0]

    def get(self, object_id: str, view: int, decode: bool = True) -> ViewRow:
        return record_to_row(self.get_record(object_id, view), decode=decode)
