"""What every format's pre-flight shares: the error, the result, the limits (no bpy here)."""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import InputError

__all__ = ["AssetError", "PreparedInput", "Limits", "check_triangle_budget", "vertex_color_verdict"]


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
    import numpy as np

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
    from ..spec import JobSpec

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
