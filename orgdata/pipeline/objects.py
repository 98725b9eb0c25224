"""Object tables: ``orgdata render --objects TABLE`` instead of folders.

A table (CSV, JSONL or Parquet; ``.gz`` for the text ones) has one row per object:

=================  ==========================================================================
column             meaning
=================  ==========================================================================
``path``           the mesh file, absolute or relative to the table's folder (required)
``object_id``      the id (optional; see ``id_from``)
``license``        any spelling; normalised (:func:`orgdata.dataset.licenses.normalize_license`)
``attribution``    author / title / URL as it must be credited
``source_url``     where the object comes from
``up_axis``        ``auto``, ``y`` or ``z``: the file's up axis (``y``/``z`` win over its header)
``tags``           a list or a comma-separated string (kept in ``meta_json``)
anything else      kept, as JSON, in each row's ``meta_json``
=================  ==========================================================================

The Objaverse-XL annotation table (``fileIdentifier``, ``source``, ``license``, ``fileType``,
``sha256``, ``metadata``) reads as it is once a ``path`` column is added: the id is then its
``sha256``, ``source_url`` its ``fileIdentifier``. Objaverse 1.0 annotations (``uid``, ``name``,
``user``, ``viewerUrl``, ``license``) give the id from ``uid`` and an attribution "name by
author"; a bare listing of ``glbs/000-023/<uid>.glb`` files takes ``id_from="stem"``.

Problems of one row never stop the run: a missing file fails at render time as an ``input``
failure ("no such file"), a bad ``up_axis`` as an ``input`` failure naming the row. A row with an
empty ``path`` (an object not downloaded) is skipped and counted. Only problems of the table
itself (unreadable, no ``path`` column, two rows with one id for different files) are errors.
"""
from __future__ import annotations

import csv
import gzip
import io
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
import pyarrow.parquet as pq

from ..bulk import gc_paused
from ..errors import ParameterError
from ..dataset.licenses import license_matches, normalize_license
from ..meshes import (UP_AXES, UP_AXIS_CHOICES, Asset, LeftOut, ObjectMeta, renderer_problem,
                      resolve_up_axis, discover)

__all__ = ["TableError", "ObjectTable", "read_object_table", "select_assets", "ID_FROM", "TABLE_SUFFIXES"]

#: How object ids are made (``--id-from``); any other value names a column.
ID_FROM = ("auto", "stem", "path")
TABLE_SUFFIXES = (".csv", ".tsv", ".jsonl", ".ndjson", ".json", ".parquet", ".pq")
#: Columns with a meaning of their own (not copied into meta_json).
_OWN = ("path", "object_id", "license", "licence", "attribution", "source_url", "up_axis")
_AUTO_ID = ("object_id", "uid", "sha256")


class TableError(ParameterError):
    """The object table itself cannot be used; the message names the file and the reason."""


@dataclass
class ObjectTable:
    """What :func:`read_object_table` found."""

    path: str
    assets: list[Asset]
    rows: int = 0
    #: Rows dropped by the licence filter, by normalised licence id.
    excluded_by_license: dict[str, int] = field(default_factory=dict)
    no_path: int = 0  # rows with an empty path (skipped)
    duplicates: int = 0  # rows repeating an id for the same file (kept once)
    id_column: str = ""

    def summary(self) -> str:
        parts = [f"{len(self.assets)} objects from {self.rows} rows of {self.path}"
                 + (f" (ids from {self.id_column})" if self.id_column else "")]
        if self.excluded_by_license:
            n = sum(self.excluded_by_license.values())
            top = ", ".join(f"{k} {v}" for k, v in sorted(self.excluded_by_license.items(),
                                                          key=lambda kv: -kv[1])[:6])
            parts.append(f"{n} left out by $licenses ({top})")
        if self.no_path:
            parts.append(f"{self.no_path} rows without a path skipped")
        if self.duplicates:
            parts.append(f"{self.duplicates} duplicate rows (same id and file) kept once")
        return "; ".join(parts)


# --- reading the rows -------------------------------------------------------------------------
def _open_text(path: Path):
    raw = gzip.open(path, "rb") if path.suffix.lower() == ".gz" else open(path, "rb")
    return io.TextIOWrapper(raw, encoding="utf-8-sig", newline="")


def _kind(path: Path) -> str:
    name = path.name.lower()
    if name.endswith(".gz"):
        name = name[:-3]
    for suf in TABLE_SUFFIXES:
        if name.endswith(suf):
            return {".tsv": "tsv", ".ndjson": "jsonl", ".pq": "parquet"}.get(suf, suf[1:])
    raise TableError(f"{path}: not an object table: the name must end in "
                     f"{', '.join(TABLE_SUFFIXES)} (optionally .gz for the text formats)")


def _rows(path: Path):
    """``(line or row number, dict)`` for every row; numbers as a user would count them."""
    kind = _kind(path)
    if kind in ("csv", "tsv"):
        csv.field_size_limit(1 << 30)  # metadata columns can be long
        with _open_text(path) as f:
            reader = csv.DictReader(f, delimiter="\t" if kind == "tsv" else ",")
            if not reader.fieldnames:
                raise TableError(f"{path}: empty table (no header line)")
            for i, row in enumerate(reader):
                if None in row:
                    raise TableError(f"{path}: line {reader.line_num}: more fields than the header has")
                yield reader.line_num, {k.strip(): (v if v != "" else None) for k, v in row.items()}
        return
    if kind in ("jsonl", "json"):
        with _open_text(path) as f:
            text_start = f.read(1)
            if kind == "json" and text_start == "[":  # a JSON array of objects
                try:
                    data = json.loads(text_start + f.read())
                except json.JSONDecodeError as e:
                    raise TableError(f"{path}: not valid JSON: {e}") from None
                for i, row in enumerate(data, 1):
                    if not isinstance(row, dict):
                        raise TableError(f"{path}: item {i} is not an object")
                    yield i, row
                return
            def lines():  # streamed: a table of a million objects is gigabytes of JSON
                yield text_start + f.readline()
                yield from f

            for n, line in enumerate(lines(), 1):
                if not line.strip():
                    continue
                try:
                    row = json.loads(line)
                except json.JSONDecodeError as e:
                    raise TableError(f"{path}: line {n}: not valid JSON ({e.msg})") from None
                if not isinstance(row, dict):
                    raise TableError(f"{path}: line {n}: not a JSON object")
                yield n, row
        return

    try:
        pf = pq.ParquetFile(path)
    except Exception as e:  # noqa: BLE001 - name the file and the reason
        raise TableError(f"{path}: not a readable Parquet file ({type(e).__name__}: {e})") from None
    n = 0
    for batch in pf.iter_batches(batch_size=8192):
        for row in batch.to_pylist():
            n += 1
            yield n, row


def _text(v) -> str | None:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return None
    s = str(v).strip()
    return s or None


def _maybe_json(v):
    """Nested values stored as JSON text (CSV cells, Objaverse-XL's ``metadata``) as objects."""
    if isinstance(v, str) and v[:1] in "[{":
        try:
            return json.loads(v)
        except json.JSONDecodeError:
            return v
    return v


def _author(row: dict) -> str | None:
    for k in ("author", "creator", "artist"):
        if _text(row.get(k)):
            return _text(row[k])
    user = _maybe_json(row.get("user"))
    if isinstance(user, dict):  # Objaverse 1.0 / Sketchfab: user.displayName, user.username
        return _text(user.get("displayName")) or _text(user.get("username"))
    return _text(user)


def _attribution(row: dict) -> str:
    if _text(row.get("attribution")):
        return _text(row["attribution"])
    title = _text(row.get("title")) or _text(row.get("name"))
    author = _author(row)
    if title and author:
        return f'"{title}" by {author}'
    return f"by {author}" if author else (f'"{title}"' if title else "")


def _source_url(row: dict) -> str:
    for k in ("source_url", "viewerUrl", "fileIdentifier", "uri", "url"):
        v = _text(row.get(k))
        if v and v.startswith(("http://", "https://")):
            return v
    return _text(row.get("source_url")) or ""


def _tags(v):
    v = _maybe_json(v)
    if v is None:
        return None
    if isinstance(v, str):
        return [t.strip() for t in v.split(",") if t.strip()]
    if isinstance(v, list):  # Sketchfab tags are {"name": ..., "slug": ...}
        return [t.get("name", t.get("slug")) if isinstance(t, dict) else t for t in v]
    return v


def _up_axis(v) -> tuple[str | None, str]:
    """(axis or None, problem)."""
    s = _text(v)
    if s is None:
        return None, ""
    a = s.lower().replace("-up", "").replace("_up", "").lstrip("+").strip()
    if a == "auto":
        return None, ""
    if a in UP_AXES:
        return a, ""
    return None, f"bad up_axis {s!r} in the object table (allowed: {', '.join(UP_AXIS_CHOICES)})"


def _relative_id(p: str, base: Path) -> str:
    """The path as written ('/'-separated), relative to the table's folder when inside it."""
    q = Path(p).expanduser()
    if q.is_absolute():
        try:
            return q.resolve().relative_to(base).as_posix()
        except ValueError:
            return q.as_posix()
    return Path(p.replace("\\", "/")).as_posix()


@gc_paused()  # one Asset and ObjectMeta per row (orgdata.bulk)
def read_object_table(path: str | Path, id_from: str = "auto", licenses: list[str] | None = None,
                      up_axis: str | None = None) -> ObjectTable:
    """Read an object table (module docstring) into assets sorted by id.

    ``id_from``: ``auto`` (the ``object_id`` column, else ``uid``, else ``sha256``, else the
    path as written), ``stem`` (file name without extension: Objaverse 1.0's ``<uid>.glb``),
    ``path`` (as written in the table), or a column name. ``licenses``: keep only rows whose
    normalised licence matches one of these (ids in any spelling, or patterns such as
    ``cc-by-*``). ``up_axis``: the run's up axis for OBJ/PLY/STL rows without their own.

    Raises :class:`TableError` when the table cannot be used."""
    path = Path(path)
    if not path.is_file():
        raise TableError(f"{path}: no such object table")
    if up_axis is not None and up_axis not in UP_AXIS_CHOICES:
        raise TableError(f"up axis must be one of {', '.join(UP_AXIS_CHOICES)}, got {up_axis!r}")
    base = path.resolve().parent
    out = ObjectTable(str(path), [])
    seen: dict[str, tuple[int, str]] = {}
    id_col = None
    try:
        rows = _rows(path)
        for n, row in rows:
            out.rows += 1
            if out.rows == 1:
                if "path" not in row:
                    raise TableError(f"{path}: no 'path' column (columns: {', '.join(map(str, row))}); "
                                     "add the local file of each object as 'path'")
                if id_from == "auto":
                    id_col = next((c for c in _AUTO_ID if c in row), None)
                elif id_from not in ("stem", "path"):
                    if id_from not in row:
                        raise TableError(f"{path}: $id_from {id_from}: no such column "
                                         f"(columns: {', '.join(map(str, row))})")
                    id_col = id_from
                out.id_column = id_col or (id_from if id_from in ("stem", "path") else "path")
            p = _text(row.get("path"))
            if p is None:
                out.no_path += 1
                continue
            lic = normalize_license(row.get("license", row.get("licence")))
            if licenses and not license_matches(lic, licenses):
                out.excluded_by_license[lic] = out.excluded_by_license.get(lic, 0) + 1
                continue
            p = p.replace("\\", "/")  # a table written on Windows
            src = Path(p).expanduser()
            src = src if src.is_absolute() else base / src
            if id_from == "stem":
                oid = Path(p).stem
            elif id_from == "path" or id_col is None:
                oid = _relative_id(p, base)
            else:
                oid = _text(row.get(id_col))
                if oid is None:
                    raise TableError(f"{path}: row {n}: empty {id_col!r} (the object id column)")
            source = str(src.resolve())
            if oid in seen:
                if seen[oid][1] == source:
                    out.duplicates += 1
                    continue
                raise TableError(f"{path}: rows {seen[oid][0]} and {n} give the same object id {oid!r} "
                                 f"for different files ({seen[oid][1]} and {source}); choose another "
                                 "$id_from")
            seen[oid] = (n, source)
            ax, problem = _up_axis(row.get("up_axis"))
            used, warn = resolve_up_axis(source, ax or up_axis)
            if problem:
                problem = f"{problem} (row {n} of {path.name})"
            extra = {k: _maybe_json(v) for k, v in row.items() if k not in _OWN and v is not None}
            if "tags" in extra:
                extra["tags"] = _tags(extra["tags"])
            raw_lic = _text(row.get("license", row.get("licence")))
            if raw_lic and raw_lic != lic:
                extra["license_raw"] = raw_lic
            if warn:
                extra["up_axis_note"] = warn
            meta = ObjectMeta(license=lic, attribution=_attribution(row), source_url=_source_url(row),
                              meta_json=json.dumps(extra, sort_keys=True, default=str, ensure_ascii=False))
            out.assets.append(Asset(oid, source, used, meta, problem))
    except TableError:
        raise
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        raise TableError(f"{path}: cannot read the object table ({type(e).__name__}: {e})") from None
    if out.rows == 0:
        raise TableError(f"{path}: the object table has no rows")
    out.assets.sort(key=lambda a: a.object_id)
    return out


def select_assets(inputs, objects: str | None = None, id_from: str = "auto",
                  licenses: list[str] | None = None,
                  up_axis: str | None = None,
                  renderer: str | None = None) -> tuple[list[Asset], str, list[LeftOut]]:
    """The objects of a run: from folders/files ``inputs`` or from the object table ``objects``
    (exactly one of them), with ``--license`` and ``--up-axis`` applied. Returns the assets, a
    one-line note for the user ('' for folders) and the files left out (of the folders; of a
    table, the rows whose format ``renderer`` does not read). ``render`` and ``plan`` both call
    this, so they compute the same plan. Raises ValueError (TableError, FileNotFoundError) for bad
    arguments."""
    if objects and inputs:
        raise ParameterError("give mesh folders or $objects TABLE, not both")
    if objects:
        t = read_object_table(objects, id_from=id_from, licenses=licenses, up_axis=up_axis)
        kept, left = [], []
        for a in t.assets:
            why = renderer_problem(a.source, renderer)
            if why:
                left.append(LeftOut(a.object_id, "renderer", why))
            else:
                kept.append(a)
        return kept, t.summary(), left
    if not inputs:
        raise ParameterError("nothing to render: give mesh folders/files or $objects TABLE")
    if licenses:
        raise ParameterError("$licenses needs $objects TABLE (folders carry no licences)")
    if id_from != "auto":
        raise ParameterError("$id_from goes with $objects TABLE")
    # a plan opens no file: a header's up axis is read by the worker that renders the object
    found = discover(list(inputs), up_axis=up_axis, renderer=renderer, read_headers=False)
    return found.assets, "", found.left_out
