"""A dataset opened for browsing: lazy shard access, a small index of the filterable columns,
and the query (filters, counts, sort, pages) over it.

Nothing reads a shard's image or label bytes up front. Opening reads each shard's Parquet footer
and its small columns (ids, camera angles, measures, licence, source, warnings): that is the
index, written per shard into the cache folder (keyed by the shard's location, size and
modification time), so the second open of an unchanged dataset reads only the cached files. A
page then reads the row groups its views are in (:meth:`Source.record`), keeping the last few
decoded in memory.

A shard whose footer or columns do not read is recorded as a :class:`ShardError` (its rows are
not in the index, the others are); a row group that does not read raises :class:`RowError`
naming the shard and the reason, for that request only.
"""
from __future__ import annotations

import collections
import contextlib
import hashlib
import json
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from ..dataset.records import FailureClass
from ..dataset.remote import default_cache_dir, is_remote, join, list_shards, open_location
from ..dataset.splits import object_splits

__all__ = ["Source", "ShardError", "RowError", "Query", "Result", "FACETS", "RANGES", "SORTS",
           "open_source", "MAX_REF_CHARS"]

#: facet name → label: categorical (one value per view) or multi-valued (warnings, qc rules)
FACETS = {"split": "split", "qc": "qc verdict", "rule": "qc rule", "warning": "warning kind",
          "format": "source format", "license": "licence", "status": "prediction"}
#: range filters: column → (label, unit)
RANGES = {"vfov_deg": ("vfov", "°"), "pitch_deg": ("pitch", "°"), "roll_deg": ("roll", "°"),
          "mask_fraction": ("mask fraction", ""), "luminance_median": ("luminance", ""),
          "ph_max_px": ("largest pixel height", "px")}
#: sort keys: "id" is shard order (object id, then view)
SORTS = ("id", *RANGES)
#: the longest ``OBJECT_ID:VIEW`` a request may name; longer ones are not looked up (404)
MAX_REF_CHARS = 4096
NONE_VALUE = "(none)"
_SMALL = ("object_id", "view", "source", "license", "warnings", "status", "reason", *RANGES)
_INDEX_VERSION = 2
_ROW_GROUPS_KEPT = 32


class RowError(RuntimeError):
    """A row (or its row group) that cannot be read or decoded; the message names why."""


@dataclass(frozen=True)
class ShardError:
    shard: str
    reason: str


def _source_format(src: str | None) -> str:
    """``.glb`` → ``glb``; ``model.tar.zip`` → ``zip``; no suffix → ``(none)``."""
    name = str(src or "").replace("\\", "/").rsplit("/", 1)[-1]
    stem, dot, suf = name.rpartition(".")
    return suf.lower() if dot and stem.strip(".") and suf else NONE_VALUE


def _formats(sources: pa.ChunkedArray | pa.Array) -> pa.Array:
    """:func:`_source_format` of each value, computed once per distinct value."""
    d = pc.dictionary_encode(pc.fill_null(sources.cast(pa.string()), ""))
    d = d.combine_chunks() if isinstance(d, pa.ChunkedArray) else d
    values = pa.array([_source_format(x) for x in d.dictionary.to_pylist()], pa.string())
    return values.take(d.indices)


def _kind(warning: str) -> str:
    return warning.split(":", 1)[0].strip() or warning


@dataclass
class _Facet:
    """Boolean matrix ``(views, values)``: which value(s) each view has."""

    values: list[str]
    has: np.ndarray

    @classmethod
    def single(cls, labels) -> "_Facet":
        """From one string per view (an Arrow array or a list)."""
        arr = labels if isinstance(labels, (pa.Array, pa.ChunkedArray)) else pa.array(list(labels), pa.string())
        d = pc.dictionary_encode(arr)
        d = d.combine_chunks() if isinstance(d, pa.ChunkedArray) else d
        values = d.dictionary.to_pylist()
        order = sorted(range(len(values)), key=lambda k: values[k])
        rank = np.empty(len(values), dtype=np.int64)
        rank[order] = np.arange(len(values))
        idx = rank[d.indices.to_numpy(zero_copy_only=False)] if len(values) else np.zeros(0, np.int64)
        has = np.zeros((len(arr), len(values)), dtype=bool)
        has[np.arange(len(arr)), idx] = True
        return cls([values[k] for k in order], has)

    @classmethod
    def multi(cls, lists) -> "_Facet":
        """From a list of strings per view (an Arrow list array); views with none: ``(none)``."""
        arr = lists if isinstance(lists, (pa.Array, pa.ChunkedArray)) else pa.array(list(lists), pa.list_(pa.string()))
        arr = arr.combine_chunks() if isinstance(arr, pa.ChunkedArray) else arr
        n = len(arr)
        flat = pc.list_flatten(arr)
        parents = pc.list_parent_indices(arr).to_numpy(zero_copy_only=False)
        values = sorted(set(flat.to_pylist())) + [NONE_VALUE]
        code = {v: i for i, v in enumerate(values)}
        has = np.zeros((n, len(values)), dtype=bool)
        if len(flat):
            d = pc.dictionary_encode(flat)
            remap = np.array([code[v] for v in d.dictionary.to_pylist()], dtype=np.int64)
            has[parents, remap[d.indices.to_numpy(zero_copy_only=False)]] = True
        has[:, -1] = ~has[:, :-1].any(axis=1)
        return cls(values, has)


@dataclass
class Query:
    """What a grid page asks for: one value per facet, ``(lo, hi)`` per range (None = open),
    object id text (case-insensitive substring), sort key and order, page."""

    facets: dict[str, str] = field(default_factory=dict)
    ranges: dict[str, tuple[float | None, float | None]] = field(default_factory=dict)
    text: str = ""
    sort: str = "id"
    descending: bool = False
    page: int = 0
    per_page: int = 60

    @classmethod
    def from_args(cls, args) -> "Query":
        """From a request's query arguments; unknown names and unparsable numbers are ignored."""
        def num(s):
            try:
                x = float(s)
            except (TypeError, ValueError):
                return None
            return x if np.isfinite(x) else None

        facets = {k: args.get(k) for k in FACETS if args.get(k)}
        ranges = {}
        for c in RANGES:
            lo, hi = num(args.get(f"{c}_min")), num(args.get(f"{c}_max"))
            if lo is not None or hi is not None:
                ranges[c] = (lo, hi)
        sort = args.get("sort") if args.get("sort") in SORTS else "id"
        try:
            page = max(0, int(args.get("page", 0)))
        except (TypeError, ValueError):
            page = 0
        try:
            per = min(500, max(1, int(args.get("per_page", 60))))
        except (TypeError, ValueError):
            per = 60
        return cls(facets, ranges, (args.get("q") or "")[:MAX_REF_CHARS], sort, args.get("order") == "desc",
                   page, per)


@dataclass
class Result:
    total: int  #: views that match the query
    rows: np.ndarray  #: index positions of this page's views, in order
    counts: dict[str, list[tuple[str, int]]]  #: facet → [(value, views matching the other filters)]
    totals: dict[str, int]  #: facet → views matching the other filters (its "all")
    spans: dict[str, tuple[float, float, int]]  #: range column → (min, max, views) matching the others


class Source:
    """One dataset location (a folder, an ``s3://`` prefix or an ``orgdata predict`` folder) opened
    for browsing. ``qc_index``: an ``orgdata qc`` index (its split, keep and failed rules are the
    facets ``split``, ``qc``, ``rule``). ``FileNotFoundError`` when the location holds no shards."""

    def __init__(self, location, cache_dir=None, qc_index=None, workers: int = 4):
        self.location = str(location).rstrip("/") or str(location)
        self.remote = is_remote(self.location)
        if not self.remote and not Path(self.location).is_dir():
            raise FileNotFoundError(f"{self.location}: no such dataset folder")
        self.shards = list_shards(self.location)
        self.fs, self.root = open_location(self.location)
        self.manifest = self._json("manifest.json")
        self.predictions = self._json("predictions.json")
        self.cache_dir = Path(cache_dir) if cache_dir else default_cache_dir().parent / "view-index"
        self.errors: list[ShardError] = []
        self._lock = threading.Lock()
        self._shard_locks = [threading.Lock() for _ in self.shards]
        self._files: dict[int, pq.ParquetFile] = {}
        self._groups: collections.OrderedDict = collections.OrderedDict()
        self._build(workers)
        if qc_index is not None:
            self._apply_qc(qc_index)

    # files -------------------------------------------------------------------------------

    def _json(self, name: str) -> dict:
        path = f"{self.root}/{name}"
        try:
            with self.fs.open_input_stream(path) as f:
                return json.loads(f.read())
        except (FileNotFoundError, ValueError):
            return {}
        except OSError as e:
            if "not found" in str(e).lower() or "does not exist" in str(e).lower() or "NoSuchKey" in str(e):
                return {}
            raise

    def _fs_path(self, shard: str) -> str:
        return open_location(shard)[1]

    def _parquet(self, si: int) -> pq.ParquetFile:
        pf = self._files.get(si)
        if pf is None:
            pf = self._files[si] = pq.ParquetFile(self.fs.open_input_file(self._fs_path(self.shards[si])))
        return pf

    def shard_name(self, si: int) -> str:
        s = self.shards[si]
        return s[len(self.location) + 1:] if s.startswith(self.location + "/") else s

    # index -------------------------------------------------------------------------------

    def _cache_file(self, si: int) -> Path | None:
        try:
            info = self.fs.get_file_info(self._fs_path(self.shards[si]))
        except OSError:
            return None
        mtime = info.mtime_ns if info.mtime_ns is not None else 0
        loc = self.shards[si] if self.remote else str(Path(self.shards[si]).resolve())
        key = hashlib.blake2b(f"{_INDEX_VERSION}\0{loc}\0{info.size}\0{mtime}".encode(), digest_size=12).hexdigest()
        return self.cache_dir / f"{key}.parquet"

    def _shard_index(self, si: int) -> pa.Table | ShardError:
        cache = self._cache_file(si)
        if cache is not None and cache.is_file():
            with contextlib.suppress(Exception):
                return pq.read_table(cache)
        try:
            with self._shard_locks[si]:
                pf = self._parquet(si)
                names = pf.schema_arrow.names
                if "object_id" not in names or "view" not in names:
                    return ShardError(self.shard_name(si), "no object_id/view columns: not an orgdata shard")
                t = pf.read(columns=[c for c in _SMALL if c in names])
                md = pf.metadata
                group = np.repeat(np.arange(md.num_row_groups, dtype=np.int32),
                                  [md.row_group(g).num_rows for g in range(md.num_row_groups)])
                row = np.concatenate([np.arange(md.row_group(g).num_rows, dtype=np.int32)
                                      for g in range(md.num_row_groups)] or [np.zeros(0, np.int32)])
        except Exception as e:  # a damaged file: any reader error, said on its card
            self._files.pop(si, None)
            return ShardError(self.shard_name(si), f"cannot read it ({type(e).__name__}: {e})".replace("\n", " "))
        n = t.num_rows
        cols = {"object_id": t.column("object_id").cast(pa.string()), "view": t.column("view").cast(pa.int32()),
                "group": pa.array(group), "row": pa.array(row)}
        for c in RANGES:
            cols[c] = t.column(c).cast(pa.float64()) if c in names else pa.nulls(n, pa.float64())
        for c in ("license", "status", "reason"):
            cols[c] = t.column(c).cast(pa.string()) if c in names else pa.nulls(n, pa.string())
        cols["format"] = _formats(t.column("source")) if "source" in names else pa.array([NONE_VALUE] * n)
        ws = t.column("warnings").to_pylist() if "warnings" in names else [None] * n
        cols["warning_kinds"] = pa.array([sorted({_kind(w) for w in x}) if x else [] for x in ws],
                                         pa.list_(pa.string()))
        out = pa.table(cols)
        if cache is not None:
            with contextlib.suppress(OSError):
                cache.parent.mkdir(parents=True, exist_ok=True)
                tmp = cache.with_name(f".{cache.name}.{os.getpid()}.{threading.get_ident()}.tmp")
                pq.write_table(out, tmp)
                os.replace(tmp, cache)
        return out

    def _build(self, workers: int) -> None:
        with ThreadPoolExecutor(max(1, min(workers, len(self.shards)))) as ex:
            parts = list(ex.map(self._shard_index, range(len(self.shards))))
        tables, shard_of = [], []
        for si, p in enumerate(parts):
            if isinstance(p, ShardError):
                self.errors.append(p)
                continue
            tables.append(p)
            shard_of.append(np.full(p.num_rows, si, dtype=np.int32))
        if tables:
            t = pa.concat_tables(tables)
        else:
            t = pa.table({"object_id": pa.array([], pa.string()), "view": pa.array([], pa.int32()),
                          "group": pa.array([], pa.int32()), "row": pa.array([], pa.int32()),
                          **{c: pa.array([], pa.float64()) for c in RANGES},
                          **{c: pa.array([], pa.string()) for c in ("license", "status", "reason", "format")},
                          "warning_kinds": pa.array([], pa.list_(pa.string()))})
        self.table = t
        self.n = t.num_rows
        self.object_ids = t.column("object_id").combine_chunks()
        self.ids = self.object_ids.to_pylist()
        self.views = t.column("view").to_numpy()
        self.shard = np.concatenate(shard_of) if shard_of else np.zeros(0, np.int32)
        self.group = t.column("group").to_numpy()
        self.row = t.column("row").to_numpy()
        self.numbers = {c: t.column(c).to_numpy(zero_copy_only=False).astype(np.float64) for c in RANGES}
        self.key = dict(zip(zip(self.ids, self.views.tolist()), range(self.n)))
        self.longest_ref = max((len(o) for o in set(self.ids)), default=0) + 12
        self.facets: dict[str, _Facet] = {}
        self.facets["license"] = _Facet.single(pc.fill_null(t.column("license"), "unknown"))
        self.facets["format"] = _Facet.single(t.column("format"))
        self.facets["warning"] = _Facet.multi(t.column("warning_kinds"))
        status = t.column("status")
        if status.null_count < len(status):
            self.facets["status"] = _Facet.single(pc.fill_null(status, NONE_VALUE))
        self.reasons = t.column("reason").to_pylist()

        d = pc.dictionary_encode(self.object_ids)
        split = object_splits(d.dictionary.to_pylist())
        self.facets["split"] = _Facet.single(
            pa.array([split[o] for o in d.dictionary.to_pylist()], pa.string()).take(d.indices))

    def _apply_qc(self, path) -> None:
        """The facets of an ``orgdata qc`` index: its split, keep (kept / dropped / not in the
        index) and failed rules. ``ValueError`` naming the file when it is not such an index."""
        try:
            t = pq.read_table(path, columns=["object_id", "view", "keep", "failed_rules", "split"])
        except Exception as e:
            raise ValueError(f"{path}: not an orgdata qc index ({e})".replace("\n", " ")) from None
        verdict = ["not in index"] * self.n
        split = ["not in index"] * self.n
        rules: list[list[str]] = [[] for _ in range(self.n)]
        for o, v, keep, failed, sp in zip(*(t.column(c).to_pylist() for c in t.column_names)):
            i = self.key.get((o, int(v)))
            if i is None:
                continue
            verdict[i] = "kept" if keep else "dropped"
            split[i] = sp or NONE_VALUE
            rules[i] = list(failed or ())
        self.facets["qc"] = _Facet.single(verdict)
        self.facets["rule"] = _Facet.multi(rules)
        self.facets["split"] = _Facet.single(split)

    # query -------------------------------------------------------------------------------

    def _masks(self, q: Query) -> dict[str, np.ndarray]:
        masks = {}
        for name, value in q.facets.items():
            f = self.facets.get(name)
            if f is None:
                continue
            masks[f"facet:{name}"] = f.has[:, f.values.index(value)] if value in f.values else np.zeros(self.n, bool)
        for c, (lo, hi) in q.ranges.items():
            x = self.numbers[c]
            with np.errstate(invalid="ignore"):
                m = np.isfinite(x)
                if lo is not None:
                    m &= x >= lo
                if hi is not None:
                    m &= x <= hi
            masks[f"range:{c}"] = m
        if q.text:
            masks["text"] = pc.match_substring(self.object_ids, q.text, ignore_case=True).to_numpy(
                zero_copy_only=False).astype(bool)
        return masks

    def query(self, q: Query) -> Result:
        """The views matching ``q``, one page of them in ``q``'s order, and per facet value (per
        range) the views that match every *other* filter: what choosing that value would give."""
        masks = self._masks(q)

        def others(skip: str) -> np.ndarray:
            m = np.ones(self.n, dtype=bool)
            for k, x in masks.items():
                if k != skip:
                    m &= x
            return m

        sel = others("")
        counts, totals = {}, {}
        for name, f in self.facets.items():
            m = others(f"facet:{name}")
            c = f.has[m].sum(axis=0)
            counts[name] = [(v, int(k)) for v, k in zip(f.values, c)]
            totals[name] = int(m.sum())
        spans = {}
        for c in RANGES:
            x = self.numbers[c][others(f"range:{c}")]
            x = x[np.isfinite(x)]
            spans[c] = (float(x.min()), float(x.max()), int(len(x))) if len(x) else (float("nan"), float("nan"), 0)
        idx = np.flatnonzero(sel)
        if q.sort != "id":
            x = self.numbers[q.sort][idx]
            key = np.where(np.isfinite(x), -x if q.descending else x, np.inf)  # no value: last
            idx = idx[np.argsort(key, kind="stable")]
        elif q.descending:
            idx = idx[::-1]
        start = q.page * q.per_page
        return Result(int(len(idx)), idx[start:start + q.per_page], counts, totals, spans)

    # rows --------------------------------------------------------------------------------

    def find(self, ref: str) -> int | None:
        """Index position of the view ``OBJECT_ID:VIEW``, or None (also for refs longer than any id)."""
        if not isinstance(ref, str) or len(ref) > min(self.longest_ref, MAX_REF_CHARS):
            return None
        obj, sep, view = ref.rpartition(":")
        if not sep or not view.isdigit() or len(view) > 9:
            return None
        return self.key.get((obj, int(view)))

    def ref(self, i: int) -> str:
        return f"{self.ids[i]}:{int(self.views[i])}"

    def record(self, i: int, labels: bool = True) -> dict:
        """The row at index position ``i`` as a record dict (payloads encoded); ``labels=False``
        leaves ``labels_exr`` out. :class:`RowError` when its row group does not read."""
        return self._read(i, "full" if labels else "light")

    def image_record(self, i: int) -> dict:
        """Only the ``rgb_png`` of row ``i`` (what a thumbnail needs), as ``{"rgb_png": ...}``."""
        return self._read(i, "rgb")

    def _read(self, i: int, part: str) -> dict:
        si, g, r = int(self.shard[i]), int(self.group[i]), int(self.row[i])
        key = (si, g, part)
        with self._lock:
            t = self._groups.get(key)
            if t is not None:
                self._groups.move_to_end(key)
        if t is None:
            try:
                with self._shard_locks[si]:
                    pf = self._parquet(si)
                    names = pf.schema_arrow.names
                    cols = {"full": None, "rgb": ["rgb_png"],
                            "light": [c for c in names if c != "labels_exr"]}[part]
                    t = pf.read_row_group(g, columns=cols)
            except Exception as e:
                raise RowError(f"{self.shard_name(si)} row group {g}: cannot read it "
                               f"({type(e).__name__}: {e})".replace("\n", " ")) from None
            with self._lock:
                self._groups[key] = t
                while len(self._groups) > _ROW_GROUPS_KEPT:
                    self._groups.popitem(last=False)
        if r >= t.num_rows:
            raise RowError(f"{self.shard_name(si)} row group {g}: has {t.num_rows} rows, not {r + 1}")
        return t.slice(r, 1).to_pylist()[0]

    # failures and logs -------------------------------------------------------------------

    @property
    def failures(self) -> list[dict]:
        """The failure records (JSON), each with its class by the one rule for records without
        one (:class:`~orgdata.dataset.records.FailureClass`)."""
        return [{**f, "class": FailureClass.of(f.get("class")).value}
                for f in self.manifest.get("failures") or self.predictions.get("failures") or []]

    def failure_log(self, k: int, limit: int = 64 * 1024) -> str | None:
        """The tail of failure ``k``'s log, or None when there is none to serve: the manifest
        names it, relative, under ``logs/``, with no ``..``, and (local) neither it nor a folder
        on its way is a symbolic link and it is a regular file."""
        fails = self.failures
        if not 0 <= k < len(fails):
            return None
        rel = str(fails[k].get("log") or "")
        p = PurePosixPath(rel)
        if not rel or p.is_absolute() or ".." in p.parts or "\\" in rel or p.parts[:1] != ("logs",) \
                or any(c in rel for c in "\0%"):
            return None
        if self.remote:
            try:
                with self.fs.open_input_file(f"{self.root}/{rel}") as f:
                    size = f.size()
                    f.seek(max(0, size - limit))
                    return f.read().decode("utf-8", "replace")
            except OSError:
                return None
        here = Path(self.location)
        if here.is_symlink():
            here = here.resolve()
        for part in p.parts:
            here = here / part
            if here.is_symlink():
                return None
        if not here.is_file():
            return None
        with open(here, "rb") as f:
            f.seek(max(0, here.stat().st_size - limit))
            return f.read().decode("utf-8", "replace")


def open_source(location, cache_dir=None, qc_index=None) -> Source:
    """:class:`Source` of ``location``; ``FileNotFoundError`` / ``ValueError`` with one line when
    it is not there, holds no shards, or ``qc_index`` is not an index."""
    return Source(location, cache_dir=cache_dir, qc_index=qc_index)


def dataset_label(source: Source) -> str:
    return join(source.location) if source.remote else str(Path(source.location).resolve())
