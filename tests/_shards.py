"""Test helper: the rows physically in a dataset's ``shards/`` (not only those its manifest
lists), so a comparison also catches a stray or duplicated shard left behind."""
from __future__ import annotations

from pathlib import Path

import pyarrow.parquet as pq


def shard_rows(root: str | Path, columns: list[str] | None = None) -> dict[tuple[str, int], dict]:
    """``{(object_id, view): row}`` over every ``root/shards/*.parquet`` (``columns``: those,
    plus the key; None: all). A view found twice fails the test."""
    cols = None if columns is None else list(dict.fromkeys(["object_id", "view", *columns]))
    out: dict[tuple[str, int], dict] = {}
    for p in sorted((Path(root) / "shards").glob("*.parquet")):
        for r in pq.read_table(p, columns=cols).to_pylist():
            key = (r["object_id"], r["view"])
            assert key not in out, f"{key} is in two shards"
            out[key] = r
    return out


def as_version(table, version: int):
    """``table`` (this version's shard rows) as a writer of format ``version`` stored it: before 5,
    ``rgb_png`` the PNG bytes themselves and no ``datasets`` features; ``orgdata_format`` says
    ``version``. The label EXRs are left as they are (each row's EXR names its own layout)."""
    import pyarrow as pa

    from orgdata.dataset import format as fmt

    meta = dict(table.schema.metadata or {})
    if version < fmt.RGB_STRUCT_VERSION:
        i = table.schema.get_field_index("rgb_png")
        png = pa.array([fmt.rgb_png_of(r) for r in table.select(["rgb_png"]).to_pylist()], pa.binary())
        table = table.set_column(i, pa.field("rgb_png", pa.binary()), png)
        meta.pop(b"huggingface", None)
    return table.replace_schema_metadata({**meta, b"orgdata_format": str(version).encode()})
