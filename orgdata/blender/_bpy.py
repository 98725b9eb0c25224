"""Importing bpy, and sending Blender's C-level output to a log file (no bpy at module level)."""
from __future__ import annotations

import contextlib
import ctypes
import os
import sys

__all__ = ["import_bpy", "capture_fds"]


@contextlib.contextmanager
def capture_fds(log_path: str | None):
    """Send C-level stdout/stderr (Blender's own logging) to ``log_path`` (appended)."""
    if log_path is None:
        yield
        return
    sys.stdout.flush()
    sys.stderr.flush()
    fd = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    saved = (os.dup(1), os.dup(2))
    try:
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        yield
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        try:
            ctypes.CDLL(None).fflush(None)
        except Exception:
            pass
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for f in (fd, *saved):
            os.close(f)


def import_bpy():
    """Import the bpy wheel. A process that already imported bpy has Blender's
    ``bpy/<ver>/scripts/modules`` on ``sys.path``, and worker processes spawned from it (loky,
    multiprocessing) inherit that ``sys.path``: there ``import bpy`` would find the pure-Python
    ``scripts/modules/bpy`` package first and fail with "No module named '_bpy'". Drop those
    entries before the first import in a process."""
    if "bpy" not in sys.modules:
        sys.path[:] = [p for p in sys.path if "/scripts/" not in p.replace(os.sep, "/")
                       or "/bpy/" not in p.replace(os.sep, "/")]
    import bpy  # lazy: bpy, worker only

    return bpy
