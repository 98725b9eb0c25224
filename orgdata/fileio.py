"""File mechanics every room shares: atomic writes (temporary name, fsync, rename) and file hashes.

A kill at any moment leaves either a file's old content or its new one, never a partial file:
the dataset store, checkpoints, predictions, exports and reports all write through here.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import time
from pathlib import Path

__all__ = ["atomic_path", "atomic_write_bytes", "atomic_write_json", "sha256_file", "fsync_dir"]


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    """The hex sha256 of the file at ``path``, read in ``chunk``-byte pieces."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while b := f.read(chunk):
            h.update(b)
    return h.hexdigest()


def fsync_dir(path: Path) -> None:
    """fsync a directory (so a rename inside it survives a power loss); errors are ignored."""
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


@contextlib.contextmanager
def atomic_path(path: Path, tmp_dir: Path | None = None):
    """A temporary path to write ``path``'s new content into (for writers that stream, e.g. a
    ``pyarrow.parquet.ParquetWriter``): when the block ends normally the file is fsynced and
    renamed onto ``path``; on an exception it is removed and ``path`` keeps its old content.
    The temporary file is ``tmp_dir/.<name>.<pid>.<ns>.part`` (``tmp_dir`` defaults to
    ``path``'s folder and must be on the same filesystem)."""
    path = Path(path)
    tmp_dir = Path(tmp_dir or path.parent)
    tmp_dir.mkdir(parents=True, exist_ok=True)
    tmp = tmp_dir / f".{path.name}.{os.getpid()}.{time.monotonic_ns()}.part"
    try:
        yield tmp
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    fsync_dir(path.parent)


def atomic_write_bytes(path: Path, data: bytes, tmp_dir: Path | None = None) -> None:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_path`)."""
    with atomic_path(path, tmp_dir) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)


def atomic_write_json(path: Path, obj, tmp_dir: Path | None = None) -> None:
    """Write ``obj`` as JSON (indent 1, keys in their order, a final newline) atomically."""
    atomic_write_bytes(path, (json.dumps(obj, indent=1, sort_keys=False) + "\n").encode(), tmp_dir)
