"""The format registry: one entry per mesh file type, everything the seam knows about it.

Each format module exports its entries (``ENTRIES``, :class:`~orgdata.meshes.base.MeshFormat`):
which suffixes it covers, how its file is checked and sanitised before import (``preflight``:
containment, limits, a sanitised copy in the import folder), which importer reads it (``kind``:
the key of each renderer's importer table), how many triangles the file states before import
(``triangles``), the up axis the file itself fixes (``up_axis``) and whether a container holds
it (``container``). This module collects them, in the order below; the format modules import
nothing of it (a container asks for its member's entry through the ``is_mesh`` predicate it is
given). Discovery, pre-flight and both renderers read this table only; a new format is one
module with its ``ENTRIES`` and one line here.
"""
from __future__ import annotations

import dataclasses
import os
import tempfile
from pathlib import Path

from . import alembic, archive, blend, collada, fbx, gltf, obj, off, plystl, threemf, usd
from .base import ALL_RENDERERS, AssetError, MeshFormat

__all__ = ["MeshFormat", "ALL_RENDERERS", "FORMATS", "SUPPORTED_SUFFIXES", "format_of", "SIDECAR_SUFFIXES",
           "suffixes_read_by", "is_mesh_name", "mesh_suffixes", "import_up_axis"]

#: The modules whose entries make the registry, in registry order (``SUPPORTED_SUFFIXES``).
_MODULES = (obj, gltf, plystl, usd, blend, collada, threemf, off, archive, fbx, alembic)


def _member_fact(container_fmt: MeshFormat, fact: str):
    """A container's ``fact`` (``up_axis`` / ``meters_per_unit``): its mesh member's. A fact fixed
    by the member's format (glTF: +Y) is read without extracting anything; one the member's file
    states (Collada ``<up_axis>``) from a temporary extraction of that member alone. None when
    unknown."""
    def read(path: Path):
        c = container_fmt.container
        name = c.mesh_name(Path(path), is_mesh_name, mesh_suffixes())
        if name is None:
            return None
        reader = getattr(format_of(name), fact)
        with tempfile.TemporaryDirectory(prefix="orgdata_zipfact_") as tmp:
            try:  # a fact fixed by the format answers for a file that is not there
                return reader(Path(tmp) / f"absent{os.path.splitext(name)[1].lower()}")
            except (OSError, ValueError, AssetError):
                pass
            member = c.extract_mesh(Path(path), Path(tmp), is_mesh_name, mesh_suffixes())
            if member is None:
                return None
            try:
                return reader(member)
            except (AssetError, OSError, ValueError):
                return None
    return read


def _entries() -> tuple[MeshFormat, ...]:
    out = []
    for mod in _MODULES:
        for f in mod.ENTRIES:
            if f.container is not None:
                f = dataclasses.replace(f, up_axis=_member_fact(f, "up_axis"),
                                        meters_per_unit=_member_fact(f, "meters_per_unit"))
            out.append(f)
    return tuple(out)


_ENTRIES = _entries()

#: suffix (lower case, with the dot) → its format.
FORMATS: dict[str, MeshFormat] = {s: f for f in _ENTRIES for s in f.suffixes}
if len(FORMATS) != sum(len(f.suffixes) for f in _ENTRIES):  # pragma: no cover - a registry bug
    raise RuntimeError("two format entries claim the same suffix")
#: Every suffix the seam renders, in registry order.
SUPPORTED_SUFFIXES: tuple[str, ...] = tuple(FORMATS)
#: Files that travel with meshes (materials, buffers, textures): left out as sidecars.
SIDECAR_SUFFIXES = (".mtl", ".bin", ".png", ".jpg", ".jpeg", ".tga", ".bmp", ".tif", ".tiff", ".exr",
                    ".hdr", ".webp", ".dds", ".ktx2", ".gif")


def format_of(path: str | Path) -> MeshFormat | None:
    """The registry entry of a file (by its suffix, any case), or None."""
    return FORMATS.get(os.path.splitext(os.fspath(path))[1].lower())


def is_mesh_name(name: str) -> bool:
    """Whether a (member) file name is a mesh of a format that is not itself a container."""
    f = format_of(name)
    return f is not None and f.container is None


def mesh_suffixes() -> tuple[str, ...]:
    """The suffixes of :func:`is_mesh_name`, in registry order."""
    return tuple(s for s in SUPPORTED_SUFFIXES if FORMATS[s].container is None)


def suffixes_read_by(renderer: str | None) -> tuple[str, ...]:
    """The registry's suffixes whose format ``renderer`` reads (None: every suffix)."""
    return tuple(s for s in SUPPORTED_SUFFIXES if renderer is None or renderer in FORMATS[s].renderers)


def import_up_axis(import_path: str | Path, requested: str) -> str:
    """The up axis of the coordinates an importer reads from ``import_path`` (pre-flight's
    :attr:`~orgdata.meshes.base.PreparedInput.import_path`): the one its format fixes by
    specification (a GLB, converted ones included: ``y``), else ``requested`` (the run's
    resolved ``--up-axis`` of an OBJ/PLY/STL)."""
    fmt = format_of(import_path)
    if fmt is not None and fmt.up_axis_by_spec and fmt.container is None:
        try:
            fixed = fmt.up_axis(Path(import_path))
        except (OSError, ValueError, AssetError):
            fixed = None
        if fixed in ("y", "z"):
            return fixed
    return requested
