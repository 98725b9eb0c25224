"""What every format's pre-flight shares: the error, the result, the limits (no bpy here)."""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable
import numpy as np

from ..errors import InputError
from ..spec import JobSpec

__all__ = ["AssetError", "PreparedInput", "Limits", "check_triangle_budget", "vertex_color_verdict",
           "MeshFormat", "Container", "ALL_RENDERERS", "fixed_fact"]


class AssetError(InputError):
    """Bad input asset; ``str(e)`` is a one-line reason (the path is in ``e.path``)."""

    def __init__(self, reason: str, path: str | os.PathLike | None = None):
        super().__init__(reason)
        self.reason = reason
        self.path = None if path is None else str(path)


def check_triangle_budget(n: int | None, max_triangles: int | None, path=None) -> None:
    """Fail (:class:`AssetError`) an asset of ``n`` triangles over ``job.max_triangles``
    (``None`` for either: nothing to check). Called before import with the file's own count and
    after import with the mesh's, since the file's count is only a lower bound."""
    if n is not None and max_triangles is not None and n > max_triangles:
        raise AssetError(f"{n} triangles exceed the triangle budget job.max_triangles = {max_triangles}", path)


def vertex_color_verdict(col) -> tuple[str, str]:
    """What to do with per-vertex colours ``col`` (n, k) in [0, 1] by convention: ``("drop",
    why)`` when any is NaN/inf (a half-coloured mesh renders arbitrarily), ``("clamp", why)``
    when finite values leave [0, 1], ``("", "")`` when they are fine. ``why`` is the text of the
    ``vertex-colors:`` warning."""
    col = np.asarray(col, dtype=np.float64)
    n = len(col)
    bad = ~np.isfinite(col)
    if bad.any():
        return "drop", f"{int(bad.any(axis=1).sum())} of {n} vertices have NaN/inf colours: vertex colours dropped"
    out = (col < 0) | (col > 1)
    if out.any():
        return "clamp", (f"{int(out.any(axis=1).sum())} of {n} vertices have colours outside [0, 1] "
                         f"(range {col.min():g} to {col.max():g}): clamped")
    return "", ""


def _job_default(name: str) -> int:
    return getattr(JobSpec(), name)


@dataclass(frozen=True)
class Limits:
    """Budgets checked before an importer allocates: ``max_triangles`` (``job.max_triangles``;
    None: no triangle budget) and ``max_texture_px`` (``job.max_texture_px``; None: the spec's
    default). Element counts a file declares without data behind them (a glTF accessor with no
    bufferView) are held to 3 × the triangle budget (the spec's default when there is none).
    ``texture_max_side_px`` (``job.texture_max_side_px``; 0: off): textures whose longer side
    is above it are imported as a downscaled copy of that longer side."""

    max_triangles: int | None = None
    max_texture_px: int | None = None
    texture_max_side_px: int = 0

    @classmethod
    def from_job(cls, job) -> "Limits":
        """The limits of a spec's ``[job]`` section (:class:`orgdata.spec.JobSpec`)."""
        return cls(job.max_triangles, job.max_texture_px, job.texture_max_side_px)

    @property
    def texture_px(self) -> int:
        return self.max_texture_px if self.max_texture_px is not None else _job_default("max_texture_px")

    @property
    def max_elements(self) -> int:
        n = self.max_triangles if self.max_triangles is not None else _job_default("max_triangles")
        return 3 * int(n)


@dataclass
class PreparedInput:
    """What to hand to the importer: ``import_path`` (the original, or a sanitised copy in the
    import folder), the importer ``kind`` (:data:`orgdata.meshes.formats.FORMATS`) and the
    warnings collected while checking (one line each, :data:`orgdata.errors.WARNING_KINDS`)."""

    source: Path
    import_path: Path
    kind: str
    warnings: list[str] = field(default_factory=list)
    #: What the importer needs to know that the file says (``.blend``: the ``scene`` to append).
    importer_options: dict = field(default_factory=dict)
    #: The budgets pre-flight held the file to; the post-import judge holds what the importer
    #: built to the same ones (None: the spec's defaults).
    limits: Limits | None = None
    #: Metres per file unit where the file states it (the registry's ``meters_per_unit``, read
    #: once here so no later stage opens the file again), else None.
    meters_per_unit: float | None = None


@dataclass(frozen=True)
class FixedFact:
    """A file fact that the format fixes for every file, answered without reading the file."""

    value: object

    def __call__(self, path: Path):
        return self.value


def fixed_fact(value) -> FixedFact:
    """A file fact that the format fixes for every file (or None: the file does not say)."""
    return FixedFact(value)


#: Every renderer (``orgdata.pipeline.renderers``) reads the format.
ALL_RENDERERS = frozenset({"blender", "embree"})


@dataclass(frozen=True)
class Container:
    """How a container format (a ``.zip`` of one mesh) gives up its object; no format is
    named here, the registry passes ``is_mesh`` (whether a member name is a mesh of a
    non-container format) and ``supported`` (those suffixes, for messages).

    ``extract(path, dest, is_mesh, supported)``: check and extract every member under ``dest``,
    return the mesh member's path and its name in the archive. ``extract_mesh(path, dest,
    is_mesh, supported)``: the mesh member alone (to read a fact the member's file states), or
    None when the archive has no single mesh member. ``mesh_name(path, is_mesh, supported)``:
    the member's name without extracting anything (None: none)."""

    extract: Callable[[Path, Path, Callable[[str], bool], tuple], tuple[Path, str]]
    extract_mesh: Callable[[Path, Path, Callable[[str], bool], tuple], Path | None]
    mesh_name: Callable[[Path, Callable[[str], bool], tuple], str | None]


@dataclass(frozen=True)
class MeshFormat:
    """One file type's entry in the registry (:mod:`orgdata.meshes.formats`), exported by the
    module that reads the type and collected there; nothing here names another format."""

    name: str
    suffixes: tuple[str, ...]
    #: The importer (``obj``, ``gltf``, ``ply``, ``stl``, ``usd``, ``blend``, ``fbx``, ``abc``): the
    #: key of each renderer's importer table (``orgdata.blender.importing.IMPORTERS``); a converted
    #: format names the importer of what it is converted to; ``archive``: its member's).
    kind: str
    #: The file's check and sanitised copy (None for a container: its member's pre-flight runs).
    preflight: Callable[[Path, "object", Limits], PreparedInput] | None
    #: A lower bound on the triangles, read from the file without importing it (None: unknown).
    #: For a file it cannot read it raises only a parse error
    #: (:data:`orgdata.meshes.preflight.FACT_ERRORS`): anything else is a reader bug.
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
    meters_per_unit: Callable[[Path], float | None] = fixed_fact(None)
    #: The stated up axis is always applied, so no ``--up-axis`` overrides it: the format's
    #: specification fixes it (glTF +Y, 3MF +Z, .blend is Blender's Z-up world) or the
    #: importer/converter applies the file's own header whatever is asked (USD, Collada).
    up_axis_by_spec: bool = False
    #: The importer converts the file's axes itself (FBX GlobalSettings, Alembic's Y): the up
    #: axis it converted from; an explicit other ``--up-axis`` then turns the imported roots.
    importer_up_axis: Callable[[Path], str] | None = None
    #: A container of one mesh member (:class:`Container`), else None.
    container: Container | None = None

    @property
    def up_axis_in_file(self) -> bool:
        """:attr:`up_axis` reads the file (a header: FBX, USD, Collada, a zip's member), rather
        than answering for the format; planning leaves that read to the worker."""
        return not isinstance(self.up_axis, FixedFact)
