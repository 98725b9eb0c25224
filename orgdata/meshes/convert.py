"""Formats Blender 5 cannot import (Collada, 3MF, OFF) become a GLB in pre-flight (no bpy here).

trimesh reads the checked, sanitised file (a Collada file's XML re-serialised with its
texture references rewritten to import-folder names) with a resolver that asks
:func:`orgdata.meshes.refs.resolve_reference` about every name (:class:`ContainedResolver`),
and its scene is written as a GLB in the import folder, +Y up as glTF defines: the file's up
axis (``up_axis``, ``y``/``z``) is baked into the root transform, so both renderers import the
result with their glTF importer (kind ``gltf``) and get the file's object standing upright.
Units are left as they are (the pipeline normalises scale; ``meters_per_unit`` records them).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .base import AssetError, Limits, PreparedInput, check_triangle_budget
from .refs import ImportDir, resolve_reference

__all__ = ["ContainedResolver", "UP_TO_Y", "write_glb"]

#: A rotation taking coordinates whose up axis is the key onto +Y up (glTF's frame).
UP_TO_Y = {
    "y": np.eye(4),
    # Z up → Y up: (x, y, z) → (x, z, -y)
    "z": np.array([[1.0, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1]]),
    # X up → Y up: (x, y, z) → (-y, x, z)
    "x": np.array([[0.0, -1, 0, 0], [1, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]),
}


class _Contained:
    """A trimesh resolver for the import folder: every name is decided by
    :func:`~orgdata.meshes.refs.resolve_reference` (as a URI, inside ``root``), so trimesh can
    read nothing but the checked copies placed there. Made a ``trimesh.resolvers.Resolver``
    by :func:`ContainedResolver` (trimesh is imported only when a file is read)."""

    def __init__(self, root: Path, folder: Path | None = None):
        self.root = Path(root)
        self.folder = Path(folder) if folder is not None else self.root

    def get(self, name: str) -> bytes:
        r = resolve_reference(self.folder, str(name), uri=True, boundary=self.root)
        if r.target is None:
            raise FileNotFoundError(f"{name}: {r.why}")
        return r.target.read_bytes()

    def write(self, name, data):
        raise PermissionError("the import folder is read-only to importers")

    def namespaced(self, namespace: str):
        """The same boundary, names resolved from the subfolder ``namespace`` (one that leaves
        the root resolves nothing)."""
        sub = (self.folder / str(namespace)).resolve()
        try:
            sub.relative_to(self.root.resolve())
        except ValueError:
            sub = self.root / ".orgdata-outside"  # does not exist: every name is missing
        return ContainedResolver(self.root, sub)

    def keys(self):
        return [p.relative_to(self.folder).as_posix() for p in self.folder.rglob("*") if p.is_file()]


_RESOLVER_CLASS: list = []


def ContainedResolver(root: Path, folder: Path | None = None):  # noqa: N802 - a class to its callers
    """A ``trimesh.resolvers.Resolver`` reading only what :func:`resolve_reference` allows
    inside ``root`` (names relative to ``folder``, default ``root``)."""
    if not _RESOLVER_CLASS:
        from trimesh.resolvers import Resolver  # lazy: trimesh, seconds of start-up

        _RESOLVER_CLASS.append(type("ContainedResolver", (_Contained, Resolver), {"__module__": __name__}))
    return _RESOLVER_CLASS[0](root, folder)


def write_glb(scene, out: ImportDir, source: Path, up: str, limits: Limits,
              warnings: list[str]) -> PreparedInput:
    """Write the trimesh ``scene`` (read from ``source``, up axis ``up``) as a +Y-up GLB in
    the import folder and return what to import. :class:`AssetError` for a scene with no
    triangles, NaN/inf coordinates or more triangles than ``limits.max_triangles``."""
    import trimesh  # lazy: trimesh, seconds of start-up

    geoms = [g for g in scene.geometry.values() if isinstance(g, trimesh.Trimesh)]
    n = sum(len(g.faces) for g in geoms)
    if not geoms or n == 0:
        raise AssetError("imports no mesh (no triangles)", source)
    check_triangle_budget(n, limits.max_triangles, source)
    for g in geoms:
        if not np.isfinite(np.asarray(g.vertices)).all():
            raise AssetError("NaN/inf vertex coordinates", source)
    if up != "y":
        scene.apply_transform(UP_TO_Y[up])
    dst = out.root / f"{out.main_path(source).stem}.glb"
    try:
        data = scene.export(file_type="glb")
    except Exception as e:  # noqa: BLE001 - trimesh's exporter on what its loader made
        raise AssetError(f"conversion to glTF failed: {type(e).__name__}: {' '.join(str(e).split())[:160]}",
                         source) from None
    dst.write_bytes(data)
    return PreparedInput(source, dst, "gltf", warnings)
