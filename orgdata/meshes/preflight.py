"""Pre-import checks and sanitised copies of asset files (no bpy here).

Blender "imports fine" many bad files (NaN vertices become 0.0, an empty OBJ creates nothing),
both importers follow references outside the asset folder, and a few header bytes can make
them allocate gigabytes. So before import we read the file ourselves, through its entry in the
format registry (:mod:`orgdata.meshes.formats`): check it is what its extension says, hold
what it declares against the budgets (:class:`~orgdata.meshes.base.Limits`), scan it for
NaN/inf coordinates, and write a sanitised copy whose every reference names a checked file
copied into the import folder (:mod:`orgdata.meshes.refs`).
"""
from __future__ import annotations

import os
import struct
import zipfile
import zlib
from pathlib import Path

from .base import AssetError, Limits, PreparedInput, check_triangle_budget
from .formats import SUPPORTED_SUFFIXES, format_of, is_mesh_name, mesh_suffixes
from .refs import ImportDir, sanitiser_off

__all__ = ["prepare_input", "triangle_lower_bound", "file_meters_per_unit", "FACT_ERRORS"]

#: What a registry fact reader (``triangles``, ``meters_per_unit``) raises for a file it cannot
#: read: the fact is then unknown. Anything else (an ``AttributeError``, a ``TypeError``) is a bug
#: in the reader and propagates: swallowed, it would silently switch the triangle budget off.
FACT_ERRORS = (OSError, EOFError, ValueError, AssetError, struct.error, UnicodeDecodeError, zlib.error,
               zipfile.BadZipFile)


def triangle_lower_bound(path: str | os.PathLike) -> int | None:
    """A lower bound on the triangles of a mesh file, read from the file without importing it
    (the registry's ``triangles``: STL facets, PLY ``element face``, OBJ ``f`` lines, glTF index
    counts / 3). None when the file does not say (or is not a known format)."""
    path = Path(path)
    fmt = format_of(path)
    if fmt is None:
        return None
    try:
        return fmt.triangles(path)
    except FACT_ERRORS:
        return None


def file_meters_per_unit(path: str | os.PathLike) -> float | None:
    """Metres per unit of a mesh file where the file states it (the registry's
    ``meters_per_unit``: FBX ``UnitScaleFactor``, USD ``metersPerUnit``, ...), else None."""
    path = Path(path)
    fmt = format_of(path)
    if fmt is None:
        return None
    try:
        v = fmt.meters_per_unit(path)
    except FACT_ERRORS:
        return None
    return float(v) if v is not None and v > 0 and v == v and v != float("inf") else None


def prepare_input(path: str | os.PathLike, tmp: Path, limits: Limits | None = None,
                  up_axis: str | None = None) -> PreparedInput:
    """Check ``path`` and return what to import (a sanitised copy in the empty folder ``tmp``
    where needed).

    Raises :class:`AssetError` for a missing/unsupported file, a file that is not what its
    extension says, truncated data, sizes that do not fit the bytes behind them, NaN/inf
    coordinates, more triangles than ``limits.max_triangles`` (as far as the file says:
    :func:`triangle_lower_bound`) or a texture over ``limits.max_texture_px`` pixels (default:
    the spec's ``job.max_texture_px``). Unusable references (outside the asset's folder,
    missing, undecodable) are dropped from the copy with a warning; textures with a side over
    ``limits.texture_max_side_px`` (when set) are imported as a downscaled copy, with a warning.
    ``limits`` None: the spec's defaults (no triangle budget). ``up_axis`` (``y``/``z``; None: ``y``):
    the up axis of a file converted to glTF in pre-flight whose format states none (OFF; Collada
    and 3MF are turned +Y up by their own)."""
    limits = limits or Limits()
    max_triangles = limits.max_triangles
    path = Path(path)
    if not path.is_file():
        raise AssetError("no such file", path)
    fmt = format_of(path)
    if fmt is None:
        raise AssetError(f"unsupported file type {path.suffix.lower()!r} "
                         f"(supported: {', '.join(SUPPORTED_SUFFIXES)})", path)
    if max_triangles is not None:  # before a huge file is copied or imported
        check_triangle_budget(triangle_lower_bound(path), max_triangles, path)
    if path.stat().st_size == 0 and not fmt.empty_ok:
        raise AssetError("empty file", path)
    # A symlinked mesh is read where it lies: its references resolve against its own folder.
    real = path.resolve()
    out = ImportDir(Path(tmp), suffix=path.suffix.lower(), up_axis=up_axis)
    if fmt.container is not None:
        prep = _prepare_member(real, fmt, out, limits)
        prep.source = path
        return prep
    prep = fmt.preflight(real, out, limits)
    prep.limits = limits
    prep.meters_per_unit = file_meters_per_unit(real)
    if sanitiser_off():  # tests of the OS sandbox: the importer gets the file as it is
        prep.import_path, prep.warnings = real, []
    if prep.import_path == real and real.suffix.lower() != path.suffix.lower():
        # imported in place from a name without the suffix (a content-addressed blob): give the
        # importer the name it knows the format by
        named = out.main_path(real)
        named.symlink_to(prep.import_path)
        prep.import_path = named
    prep.source = path
    return prep


def _prepare_member(path: Path, fmt, out: ImportDir, limits: Limits) -> PreparedInput:
    """A container (``fmt.container``): extract it into ``out.root/archive`` under its checks and
    pre-flight its one mesh member like a plain file (its own triangle budget, references and
    textures); the member's errors and warnings name it."""
    member_path, name = fmt.container.extract(path, out.root / "archive", is_mesh_name, mesh_suffixes())
    member_out = out.root / "member"
    member_out.mkdir()
    try:
        prep = prepare_input(member_path, member_out, limits, up_axis=out.up_axis)
    except AssetError as e:
        raise AssetError(f"member {name}: {e.reason}", path) from None
    prep.warnings = [_in_member(w, name) for w in prep.warnings]
    return prep


def _in_member(line: str, name: str) -> str:
    kind, sep, detail = line.partition(": ")
    return f"{kind}: member {name}: {detail}" if sep else line
