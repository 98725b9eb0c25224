"""Alembic (``.abc``) pre-flight (no bpy here): the Ogawa container checked before Blender's
importer reads it.

An Ogawa archive is a tree of groups and data blocks addressed by 64-bit file offsets: a
16-byte header (``Ogawa``, a frozen flag the writer sets to 0xff when it closes the file, a
version, the root group's offset), then groups (a child count and one offset per child, the top
bit marking data) and data blocks (a size and the bytes). Blender's importer (the Alembic
library) trusts those offsets: a damaged or hostile file aborts or crashes the whole Blender
process (measured on the Alembic project's own fuzzer files), which would cost the worker and
every object queued behind it. So every offset and size is checked against the file here, and
the group tree is walked once (no cycles, bounded).

Colour sets (``C3f``/``C4f`` geometry parameters, interpretation ``rgb``/``rgba``) reach the
image in the scopes Blender's importer maps: face-varying (one colour per face corner, what
Blender and Maya write) and vertex or varying (one per vertex). A set of uniform (one per face)
or constant scope it would read by vertex index, which scrambles the colours (or reads past the
array): such a set is left out of an imported copy (its interpretation renamed, the same number
of bytes) with a ``colors-unread`` warning naming its scope.

Alembic files name no other files (no textures; layers are added by the user of Blender's cache
file, not by the archive), so otherwise nothing needs sanitising: the file is imported in place. HDF5
Alembic archives (the pre-2013 container) are refused: Blender reads Ogawa only. Alembic has
no unit or up-axis metadata (by convention Y up: Blender's importer converts Y-up to Z-up).
"""
from __future__ import annotations

import mmap
import re
import struct
from pathlib import Path

from .base import AssetError, Limits, MeshFormat, PreparedInput, fixed_fact
from .refs import ImportDir, warning

__all__ = ["prepare_abc", "check_ogawa", "colour_set_scopes", "OGAWA_MAGIC", "HDF5_MAGIC"]

OGAWA_MAGIC = b"Ogawa"
HDF5_MAGIC = b"\x89HDF\r\n\x1a\n"
_DATA_BIT = 1 << 63
#: More groups than this in one archive is not a mesh file we render (and bounds the walk).
_MAX_GROUPS = 2_000_000


def check_ogawa(path: Path) -> None:
    """Raise :class:`AssetError` unless ``path`` is a closed Ogawa archive whose every group and
    data offset lies inside the file."""
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(16)
        if head.startswith(HDF5_MAGIC):
            raise AssetError("HDF5 Alembic archive: Blender reads Ogawa Alembic files only "
                             "(convert it with abcconvert -toOgawa)", path)
        if not head.startswith(OGAWA_MAGIC):
            raise AssetError("not a valid Alembic file (no Ogawa header)", path)
        if len(head) < 16:
            raise AssetError("truncated Alembic file (shorter than its header)", path)
        if head[5] != 0xFF:
            raise AssetError("Alembic archive was never closed by its writer (Ogawa header not frozen)", path)
        version = struct.unpack_from(">H", head, 6)[0]
        if version != 1:
            raise AssetError(f"unsupported Ogawa version {version}", path)
        root = struct.unpack_from("<Q", head, 8)[0]
        stack, seen = [root], set()
        while stack:
            off = stack.pop()
            if off == 0:
                continue  # an empty group
            if off in seen:
                raise AssetError(f"not a valid Alembic file (group at byte {off} is reached twice)", path)
            seen.add(off)
            if len(seen) > _MAX_GROUPS:
                raise AssetError(f"Alembic archive has more than {_MAX_GROUPS} groups", path)
            if off < 16 or off + 8 > size:
                raise AssetError(f"not a valid Alembic file (a group offset {off} lies outside the file, "
                                 f"{size} bytes: truncated or damaged)", path)
            f.seek(off)
            n = struct.unpack("<Q", f.read(8))[0]
            if n > (size - off - 8) // 8:
                raise AssetError(f"not a valid Alembic file (group at byte {off} declares {n} children, "
                                 "more than the file holds)", path)
            children = struct.unpack(f"<{n}Q", f.read(8 * n)) if n else ()
            for c in children:
                if c & _DATA_BIT:
                    d = c & ~_DATA_BIT
                    if d == 0:
                        continue  # empty data
                    if d < 16 or d + 8 > size:
                        raise AssetError(f"not a valid Alembic file (a data offset {d} lies outside the file, "
                                         f"{size} bytes: truncated or damaged)", path)
                    f.seek(d)
                    ln = struct.unpack("<Q", f.read(8))[0]
                    if ln > size - d - 8:
                        raise AssetError(f"not a valid Alembic file (data at byte {d} declares {ln} bytes, "
                                         f"{size - d - 8} follow: truncated or damaged)", path)
                else:
                    stack.append(c)


#: A property's metadata as Alembic serialises it: ``key=value`` pairs joined by ``;``.
_METADATA = re.compile(rb"[A-Za-z_][A-Za-z0-9_]*=[\x20-\x3a\x3c-\x7e]*(?:;[A-Za-z_][A-Za-z0-9_]*=[\x20-\x3a\x3c-\x7e]*)*")
#: Geometry scopes (Alembic's ``geoScope`` codes) whose colour sets Blender's importer maps.
_MAPPED_SCOPES = {"fvr": "face-varying", "vtx": "vertex", "var": "varying"}
_UNMAPPED_SCOPES = {"uni": "uniform (per-face)", "con": "constant"}


def colour_set_scopes(data) -> list[tuple[int, int, str]]:
    """Every colour-set metadata string in the archive bytes ``data``: ``(offset of its
    interpretation value, its length, geoScope code)`` — a C3f/C4f geometry parameter whose
    ``interpretation`` is ``rgb``/``rgba``; the code is ``""`` when the metadata names none."""
    found = []
    for m in _METADATA.finditer(data):
        text = m.group()
        if b"interpretation=rgb" not in text or b"isGeomParam=true" not in text:
            continue
        kv = dict(p.split(b"=", 1) for p in text.split(b";"))
        if kv.get(b"interpretation") not in (b"rgb", b"rgba") or kv.get(b"podName", b"float32_t") != b"float32_t":
            continue
        at = m.start() + text.index(b"interpretation=") + len(b"interpretation=")
        found.append((at, len(kv[b"interpretation"]), kv.get(b"geoScope", b"").decode("ascii", "replace")))
    return found


def prepare_abc(path: Path, out: ImportDir, limits: Limits) -> PreparedInput:
    check_ogawa(path)
    with open(path, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as mm:
        unmapped = [(at, n, sc) for at, n, sc in colour_set_scopes(mm) if sc in _UNMAPPED_SCOPES]
        if not unmapped:
            return PreparedInput(path, path, "abc", [])
        data = bytearray(mm)
    for at, n, _ in unmapped:
        data[at:at + n] = b"unread"[:n]  # no C3f/C4f colour set any more: Blender skips it
    dst = out.main_path(path)
    dst.write_bytes(bytes(data))
    scopes = sorted({_UNMAPPED_SCOPES[sc] for _, _, sc in unmapped})
    return PreparedInput(path, dst, "abc", [warning(
        "colors-unread", f"Alembic colour set of {' and '.join(scopes)} scope: Blender's Alembic importer "
                         "maps face-varying and vertex colour sets only (it would scramble these): not rendered")])


#: The registry entry (orgdata.meshes.formats): Alembic states neither counts nor units; Y up
#: by convention, which Blender's importer converts.
ENTRIES = (MeshFormat("Alembic", (".abc",), "abc", prepare_abc, fixed_fact(None), fixed_fact(None),
                      renderers=frozenset({"blender"}), importer_up_axis=fixed_fact("y")),)
