"""``orgdata export DATASET_DIR --format arrays --out DIR``: a copy any loader opens without
orgdata or an EXR decoder.

The copy has the same rows as the dataset, shard for shard (``DIR/shards/<the input shard's
name>``, row groups as in the input), with ``labels_exr`` replaced by one numeric column per
label map, derived maps included (what :func:`orgdata.dataset.format.labels_of` returns):
``fixed_size_list<fixed_size_list<float32>[W]>[H]`` (``mask``: uint8 0/1), row-major ``(H, W)``,
NaN where the map has no value, null where a row lacks an optional map. Nested fixed-size lists
rather than Arrow's ``arrow.fixed_shape_tensor`` extension: ``datasets`` refuses that extension
type ("does not have a datasets dtype equivalent"), while nested fixed-size lists come out of
``datasets`` (numpy format), polars (``Series.to_numpy()``), Lance and pyarrow as ``(H, W)``
arrays, and of duckdb and Ray as lists (docs/format.md §5 shows each). Float maps are written
with Parquet's ``BYTE_STREAM_SPLIT`` encoding and ZSTD; the schema carries the ``datasets``
features (``Image`` for ``rgb_png``, fixed-length ``List`` of ``List`` for each map: the feature
``datasets`` reads from these Arrow types; its ``Array2D`` is a Python extension type of its own,
which polars and Ray read as object arrays).

Each output shard is written under ``DIR/.tmp`` and renamed into place when complete; a bad
input shard is reported by name and costs no other shard. ``DIR/export.json`` lists the shards
written (rows, bytes, sha256, source file) and the failures.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from tqdm import tqdm

from ..dataset.format import conform, labels_of, OPTIONAL_CHANNELS, SCHEMA
from ..dataset.hf import with_features
from ..dataset.reader import require_dataset
from ..fileio import atomic_path, atomic_write_json, sha256_file

__all__ = ["ARRAY_LAYOUT", "ZSTD_LEVEL", "ArraysReport", "arrays_schema", "check_out_dir", "export_arrays",
           "map_type", "to_arrays"]

#: schema metadata ``orgdata_layout`` of the copy
ARRAY_LAYOUT = "arrays"
#: map order in the copy (maps labels_of returns beyond these follow, sorted)
_ORDER = ("ph_front", "ph_back", "depth_front", "depth_back", "latitude", "up_x", "up_y", "mask",
          "shadow_alpha")
_DICTIONARY = ["object_id", "source", "spec_hash", "render_device", "blender_version", "orgdata_version",
               "license"]
#: ZSTD level of the copy: a one-off export, read many times (level 9 is ~20 % smaller than the
#: default 1 on 512² maps for about twice the write time; reading is as fast)
ZSTD_LEVEL = 9


def _dtype(channel: str):
    return pa.uint8() if channel == "mask" else pa.float32()


def map_type(channel: str, height: int, width: int) -> pa.DataType:
    """The Arrow type of one label map column: ``height`` lists of ``width`` values."""
    return pa.list_(pa.list_(_dtype(channel), width), height)


def _leaf(channel: str) -> str:
    return f"{channel}.list.element.list.element"  # the Parquet leaf column of a nested list


def arrays_schema(channels, height: int, width: int) -> pa.Schema:
    """The copy's schema: :data:`~orgdata.dataset.format.SCHEMA` without ``labels_exr``, then
    one column per map of ``channels``, with the ``datasets`` features."""
    fields = [f for f in SCHEMA if f.name != "labels_exr"]
    fields += [pa.field(c, map_type(c, height, width)) for c in channels]
    meta = {**{k.decode(): v.decode() for k, v in (SCHEMA.metadata or {}).items() if k != b"huggingface"},
            "orgdata_layout": ARRAY_LAYOUT}
    return with_features(pa.schema(fields, metadata=meta), images=("rgb_png",))


def _channels(first: dict) -> list[str]:
    """The maps of the copy: those of the dataset's first row (a spec gives every row the same
    maps; a later row without an optional one has a null there)."""
    names = set(labels_of(first))
    return [c for c in _ORDER if c in names] + sorted(names - set(_ORDER))


def to_arrays(table: pa.Table, schema: pa.Schema, where: str = "") -> pa.Table:
    """Rows of ``table`` (a dataset's rows, any format version) in the copy's ``schema``
    (:func:`arrays_schema`). ``ValueError`` naming ``where`` and the row when a row's size is
    not the schema's or it lacks a map that is not optional."""
    base = conform(table, SCHEMA, where)
    maps = [f for f in schema if f.name not in SCHEMA.names]
    shape = (maps[0].type.list_size, maps[0].type.value_type.list_size)
    stacks: dict[str, list] = {f.name: [] for f in maps}
    for i, rec in enumerate(base.drop_columns(["rgb_png"]).to_pylist()):  # what labels_of may need
        here = f"{where} row {i} ({table.column('object_id')[i].as_py()}:{table.column('view')[i].as_py()})"
        if (rec["height"], rec["width"]) != shape:
            raise ValueError(f"{here}: {rec['width']}x{rec['height']} pixels, the copy's maps are "
                             f"{shape[1]}x{shape[0]} (one size per dataset)")
        try:
            labels = labels_of(rec)
        except Exception as e:  # noqa: BLE001 - an undecodable payload: name the row
            raise ValueError(f"{here}: labels_exr does not decode: {type(e).__name__}: {e}") from None
        for f in maps:
            a = labels.get(f.name)
            if a is None and f.name not in OPTIONAL_CHANNELS:
                raise ValueError(f"{here}: no {f.name!r} label map")
            if a is not None and np.shape(a) != shape:
                raise ValueError(f"{here}: map {f.name!r} is {np.shape(a)}, the row says {shape}")
            stacks[f.name].append(a)
        extra = set(labels) - set(stacks)
        if extra:
            raise ValueError(f"{here}: has label maps {sorted(extra)} that the dataset's first row "
                             "has not (the copy has one set of maps)")
    out = base.drop_columns(["labels_exr"])
    n = base.num_rows
    for f in maps:
        dt = f.type.value_type.value_type.to_pandas_dtype()
        present = np.array([a is not None for a in stacks[f.name]], bool)
        flat = np.zeros((n,) + shape, dt)
        for i, a in enumerate(stacks[f.name]):
            if a is not None:
                flat[i] = a
        inner = pa.FixedSizeListArray.from_arrays(pa.array(flat.ravel()), shape[1])
        outer = pa.FixedSizeListArray.from_arrays(inner, shape[0],
                                                  mask=None if present.all() else pa.array(~present))
        out = out.append_column(f, outer)
    return out.select(schema.names).cast(schema)


def check_out_dir(out: str | Path) -> Path:
    """``out`` when it is absent or an empty directory; ``ValueError`` otherwise (a copy never
    writes over anything)."""
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ValueError(f"{out} is not empty: the arrays copy goes into a new or empty directory")
    return out


@dataclass
class ArraysReport:
    out: str
    shards: list[dict] = field(default_factory=list)  # {file, source, rows, bytes, sha256}
    failures: list[str] = field(default_factory=list)  # "<input file>: reason"
    channels: list[str] = field(default_factory=list)
    shape: tuple[int, int] = (0, 0)
    input_bytes: int = 0

    @property
    def rows(self) -> int:
        return sum(s["rows"] for s in self.shards)

    @property
    def bytes(self) -> int:
        return sum(s["bytes"] for s in self.shards)

    def text(self) -> str:
        lines = [f"wrote {len(self.shards)} shards, {self.rows} rows, {self.bytes / 1e6:.1f} MB "
                 f"({self.bytes / max(self.input_bytes, 1):.2f}x the input's {self.input_bytes / 1e6:.1f} MB) "
                 f"to {self.out}: rgb_png as images, {len(self.channels)} maps of "
                 f"{self.shape[0]}x{self.shape[1]} ({', '.join(self.channels)})"]
        lines += [f"  FAILED {f}" for f in self.failures]
        return "\n".join(lines)


def export_arrays(dataset_dir: str | Path, out_dir: str | Path, progress: bool = False) -> ArraysReport:
    """Write the arrays copy of ``dataset_dir`` into ``out_dir`` (module docstring). Raises
    ``ValueError`` for a non-empty ``out_dir`` or a dataset without rows, before writing."""
    out = check_out_dir(out_dir)
    ds = require_dataset(dataset_dir)
    first = None
    for p in ds.shard_paths:
        try:
            pf = pq.ParquetFile(p)
            if pf.metadata.num_rows:
                first = pf.read_row_group(0).slice(0, 1).to_pylist()[0]
                break
        except Exception:  # noqa: BLE001 - an unreadable shard is reported when its turn comes
            continue
    if first is None:
        raise ValueError(f"{ds.root}: no readable rows to export")
    rep = ArraysReport(str(out), channels=_channels(first), shape=(int(first["height"]), int(first["width"])))
    schema = arrays_schema(rep.channels, *rep.shape)
    floats = [_leaf(c) for c in rep.channels if schema.field(c).type.value_type.value_type != pa.uint8()]
    (out / "shards").mkdir(parents=True, exist_ok=True)
    tmp_dir = out / ".tmp"
    total = 0
    for p in ds.shard_paths:
        try:
            total += pq.ParquetFile(p).metadata.num_rows
        except Exception:  # noqa: BLE001 - reported below
            pass
    bar = tqdm(total=total, disable=not progress, desc="export arrays", unit="view")
    for p in ds.shard_paths:
        final = out / "shards" / p.name
        try:
            pf = pq.ParquetFile(p)
            rows = 0
            with atomic_path(final, tmp_dir) as tmp:
                writer = pq.ParquetWriter(tmp, schema, compression="zstd", compression_level=ZSTD_LEVEL,
                                          use_byte_stream_split=floats,
                                          use_dictionary=[c for c in _DICTIONARY if c in schema.names],
                                          write_page_checksum=True)
                try:
                    for g in range(pf.num_row_groups):
                        t = to_arrays(pf.read_row_group(g), schema, str(p))
                        writer.write_table(t, row_group_size=max(t.num_rows, 1))
                        rows += t.num_rows
                        bar.update(t.num_rows)
                finally:
                    writer.close()
        except Exception as e:  # noqa: BLE001 - one bad input file costs only its own copy
            msg = str(e).splitlines()[0] if str(e) else ""
            rep.failures.append(msg if msg.startswith(str(p)) else f"{p}: {type(e).__name__}: {msg}")
            continue
        rep.input_bytes += p.stat().st_size
        rep.shards.append({"file": f"shards/{p.name}", "source": str(p), "rows": rows,
                           "bytes": final.stat().st_size, "sha256": sha256_file(final)})
    bar.close()
    atomic_write_json(out / "export.json", {
        "layout": ARRAY_LAYOUT, "source": str(ds.root.resolve()),
        "orgdata_format": (schema.metadata or {}).get(b"orgdata_format", b"").decode(),
        "shape": list(rep.shape), "channels": {c: str(schema.field(c).type.value_type.value_type)
                                               for c in rep.channels},
        "shards": rep.shards, "failures": rep.failures,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}, tmp_dir)
    if tmp_dir.is_dir() and not any(tmp_dir.iterdir()):
        tmp_dir.rmdir()
    return rep
