"""The files an imported scene names (bpy imported inside): what the OS sandbox may have refused.

Blender reports a file it could not open in many ways — an error line in its log, a missing
image, an empty Geometry Nodes output, nothing at all for a linked library — so the scene is
asked instead: every data-block path (images, libraries, caches, volumes, sounds, fonts, movie
clips) and the ``Path`` input of every Geometry Nodes *Import* node. A confined worker turns
those outside what it may read into warnings (:func:`orgdata.sandbox.policy.refused`).
"""
from __future__ import annotations

import re

from .evaluated import FILE_DATABLOCKS, FILE_NODE_PREFIX, datablock_path, image_files

__all__ = ["scene_file_paths", "log_paths"]


def scene_file_paths() -> list[tuple[str, str]]:
    """``(what, absolute path)`` of every file the current Blender data names (packed and
    generated data excluded), enumerated as the post-import judge does
    (:mod:`orgdata.blender.evaluated`): images with their tiles, the file-reading data-blocks,
    and the literal ``Path`` of every Geometry Nodes *Import* node."""
    import bpy  # lazy: bpy, worker only

    out = [(f"image {img.name!r}", f) for img in bpy.data.images for f in image_files(img)]
    for coll, what in FILE_DATABLOCKS:
        for block in getattr(bpy.data, coll, ()):
            raw = getattr(block, "filepath", "") or ""
            if not raw.strip() or raw.startswith("<builtin>") or getattr(block, "packed_file", None) is not None:
                continue
            out.append((f"{what} {block.name!r}", datablock_path(raw, block)))
    for ng in bpy.data.node_groups:
        for node in ng.nodes:
            if not node.bl_idname.startswith(FILE_NODE_PREFIX):
                continue
            sock = node.inputs.get("Path")
            path = getattr(sock, "default_value", "") if sock is not None else ""
            if path and path.strip():
                kind = node.bl_idname[len(FILE_NODE_PREFIX):]
                out.append((f"Geometry Nodes Import {kind} node", datablock_path(path, ng)))
    return out


_PATH = re.compile(r"(/[^\s'\"`:@]+)")
#: What Blender's importers (C++ and Python), Cycles' image loader and USD say of a file they
#: could not open, lower case.
_CANNOT = ("denied", "cannot open", "cannot read", "cannot load", "failed to open", "could not open",
           "missing image file", "unable to open")


def log_paths(text: str) -> list[str]:
    """Absolute paths in Blender's log lines that report a file it could not open."""
    out = []
    for line in text.splitlines():
        low = line.lower()
        if any(c in low for c in _CANNOT):
            out += [m.rstrip("/.") or "/" for m in _PATH.findall(line)]
    return out
