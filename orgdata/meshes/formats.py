"""The format registry: one entry per mesh file type, everything the seam knows about it.

A :class:`MeshFormat` says which suffixes it covers, how its file is checked and sanitised
before import (``preflight``: containment, limits, a sanitised copy in the import folder), which
importer reads it (``kind``: the renderers dispatch on it), how many triangles the file states
before import (``triangles``) and the up axis the file itself fixes (``up_axis``). Discovery,
pre-flight and both renderers read this table only; a new format is one entry.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from .alembic import prepare_abc
from .archive import prepare_zip, zip_meters_per_unit, zip_up_axis
from .base import Limits, PreparedInput
from .blend import blend_meters_per_unit, blend_triangles, prepare_blend
from .collada import dae_meters_per_unit, dae_triangles, dae_up_axis, prepare_dae
from .fbx import fbx_meters_per_unit, fbx_triangles, fbx_up_axis, prepare_fbx
from .gltf import gltf_triangles, prepare_gltf
from .obj import obj_triangles, prepare_obj
from .off import off_triangles, prepare_off
from .plystl import ply_triangles, prepare_ply, prepare_stl, stl_triangles
from .refs import ImportDir
from .threemf import prepare_3mf, threemf_meters_per_unit, threemf_triangles
from .usd import prepare_usd, usd_meters_per_unit, usd_triangles, usd_up_axis

__all__ = ["MeshFormat", "ALL_RENDERERS", "FORMATS", "SUPPORTED_SUFFIXES", "format_of", "SIDECAR_SUFFIXES",
           "suffixes_read_by"]


@dataclass(frozen=True)
class _Fixed:
    """A file fact that the format fixes for every file (answered without reading the file)."""

    value: object

    def __call__(self, path: Path):
        return self.value


def _fixed(value):
    """A file fact that the format fixes for every file (or None: the file does not say)."""
    return _Fixed(value)


#: Every renderer (``orgdata.pipeline.renderers``) reads the format.
ALL_RENDERERS = frozenset({"blender", "embree"})


@dataclass(frozen=True)
class MeshFormat:
    name: str
    suffixes: tuple[str, ...]
    #: The importer (``obj``, ``gltf``, ``ply``, ``stl``): what a renderer calls (a converted
    #: format names the importer of what it is converted to; ``archive``: its member's).
    kind: str
    preflight: Callable[[Path, ImportDir, Limits], PreparedInput]
    #: A lower bound on the triangles, read from the file without importing it (None: unknown).
    triangles: Callable[[Path], int | None]
    #: The up axis the file states (``y``/``z``: an FBX GlobalSettings, a USD ``upAxis``), or
    #: None when it states none: ``--up-axis auto`` uses it, an explicit ``--up-axis`` wins over
    #: it unless ``up_axis_by_spec`` (:func:`orgdata.meshes.discovery.resolve_up_axis`).
    up_axis: Callable[[Path], str | None]
    #: Empty files are valid (an empty OBJ fails later, as "imports no mesh").
    empty_ok: bool = False
    #: The renderers whose importer reads it (embree reads through trimesh).
    renderers: frozenset = ALL_RENDERERS
    #: Metres per file unit where the file states it (USD ``metersPerUnit``, FBX
    #: ``UnitScaleFactor`` / 100, Collada ``<unit meter>``), else None.
    meters_per_unit: Callable[[Path], float | None] = _fixed(None)
    #: The stated up axis is always applied, so no ``--up-axis`` overrides it: the format's
    #: specification fixes it (glTF +Y, 3MF +Z, .blend is Blender's Z-up world) or the
    #: importer/converter applies the file's own header whatever is asked (USD, Collada).
    up_axis_by_spec: bool = False

    @property
    def up_axis_in_file(self) -> bool:
        """:attr:`up_axis` reads the file (a header: FBX, USD, Collada, a zip's member), rather
        than answering for the format; planning leaves that read to the worker."""
        return not isinstance(self.up_axis, _Fixed)


_ENTRIES = (
    MeshFormat("Wavefront OBJ", (".obj",), "obj", prepare_obj, obj_triangles, _fixed(None), empty_ok=True),
    # glTF 2.0 defines +Y up
    MeshFormat("glTF 2.0", (".glb", ".gltf"), "gltf", prepare_gltf, gltf_triangles, _fixed("y"),
               up_axis_by_spec=True),
    MeshFormat("PLY", (".ply",), "ply", prepare_ply, ply_triangles, _fixed(None)),
    MeshFormat("STL", (".stl",), "stl", prepare_stl, stl_triangles, _fixed(None)),
    # the stage's upAxis / metersPerUnit (USD's fallbacks: Y, 0.01); Blender's importer applies them
    MeshFormat("USD", (".usd", ".usda", ".usdc", ".usdz"), "usd", prepare_usd, usd_triangles, usd_up_axis,
               renderers=frozenset({"blender"}), meters_per_unit=usd_meters_per_unit, up_axis_by_spec=True),
    # Blender's own file: Z up, metres × the scene's unit scale
    MeshFormat("Blender", (".blend",), "blend", prepare_blend, blend_triangles, _fixed("z"),
               renderers=frozenset({"blender"}), meters_per_unit=blend_meters_per_unit, up_axis_by_spec=True),
    # Blender 5 reads none of these three: pre-flight converts them to a +Y-up GLB
    # (orgdata.meshes.convert), which both renderers import as glTF.
    MeshFormat("Collada", (".dae",), "gltf", prepare_dae, dae_triangles, dae_up_axis,
               meters_per_unit=dae_meters_per_unit, up_axis_by_spec=True),
    # 3MF is +Z up by its specification, millimetres unless its `unit` says otherwise
    MeshFormat("3MF", (".3mf",), "gltf", prepare_3mf, threemf_triangles, _fixed("z"),
               meters_per_unit=threemf_meters_per_unit, up_axis_by_spec=True),
    MeshFormat("OFF", (".off",), "gltf", prepare_off, off_triangles, _fixed(None)),
    # one mesh member per archive (orgdata.meshes.archive); its own entry does the rest
    MeshFormat("zip archive", (".zip",), "archive", prepare_zip, _fixed(None), zip_up_axis,
               meters_per_unit=zip_meters_per_unit),
    # Blender's FBX importer (ufbx) converts the file's GlobalSettings axes itself
    MeshFormat("FBX", (".fbx",), "fbx", prepare_fbx, fbx_triangles, fbx_up_axis,
               renderers=frozenset({"blender"}), meters_per_unit=fbx_meters_per_unit),
    # Alembic states neither counts nor units; Y up by convention (Blender converts it)
    MeshFormat("Alembic", (".abc",), "abc", prepare_abc, _fixed(None), _fixed(None),
               renderers=frozenset({"blender"})),
)

#: suffix (lower case, with the dot) → its format.
FORMATS: dict[str, MeshFormat] = {s: f for f in _ENTRIES for s in f.suffixes}
#: Every suffix the seam renders, in registry order.
SUPPORTED_SUFFIXES: tuple[str, ...] = tuple(FORMATS)
#: Files that travel with meshes (materials, buffers, textures): left out as sidecars.
SIDECAR_SUFFIXES = (".mtl", ".bin", ".png", ".jpg", ".jpeg", ".tga", ".bmp", ".tif", ".tiff", ".exr",
                    ".hdr", ".webp", ".dds", ".ktx2", ".gif")


def format_of(path: str | Path) -> MeshFormat | None:
    """The registry entry of a file (by its suffix, any case), or None."""
    return FORMATS.get(os.path.splitext(os.fspath(path))[1].lower())


def suffixes_read_by(renderer: str | None) -> tuple[str, ...]:
    """The registry's suffixes whose format ``renderer`` reads (None: every suffix)."""
    return tuple(s for s in SUPPORTED_SUFFIXES if renderer is None or renderer in FORMATS[s].renderers)
