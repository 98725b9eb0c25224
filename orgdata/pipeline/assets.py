"""Find the objects to render: every mesh file under the inputs, each with a stable id."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

__all__ = ["Asset", "discover_assets", "MESH_SUFFIXES"]

MESH_SUFFIXES = (".obj", ".glb", ".gltf", ".ply", ".stl")


@dataclass(frozen=True)
class Asset:
    object_id: str  # path relative to its input root, '/'-separated, with extension
    source: str  # absolute path


def discover_assets(inputs: list[str | Path]) -> list[Asset]:
    """Every ``.obj/.glb/.gltf/.ply/.stl`` under ``inputs`` (recursively), sorted by id.

    The id is the path relative to its input root (``chairs/0001.glb``); with several input
    roots it is prefixed with the root's folder name so ids stay unique. A file given directly
    is its own root (id = file name). Hidden files and folders are skipped."""
    roots = [Path(p) for p in inputs]
    for r in roots:
        if not r.exists():
            raise FileNotFoundError(f"{r}: input does not exist")
    prefix = len(roots) > 1
    assets: dict[str, Asset] = {}
    for r in roots:
        r_abs = r.resolve()
        if r_abs.is_file():
            files = [r_abs] if r_abs.suffix.lower() in MESH_SUFFIXES else []
            base = r_abs.parent
        else:
            files = sorted(p for p in r_abs.rglob("*") if p.suffix.lower() in MESH_SUFFIXES
                           and p.is_file()
                           and not any(part.startswith(".") for part in p.relative_to(r_abs).parts))
            base = r_abs
        for f in files:
            rel = f.relative_to(base).as_posix()
            oid = f"{r_abs.name}/{rel}" if prefix and r_abs.is_dir() else rel
            if oid in assets:
                raise ValueError(f"two inputs give the same object id {oid!r}: "
                                 f"{assets[oid].source} and {f}")
            assets[oid] = Asset(oid, str(f))
    return [assets[k] for k in sorted(assets)]
