"""The machine, not the object: a full disk, a quota, a read-only or forbidden folder.

An ``OSError`` with one of :data:`ENV_ERRNOS` while a worker writes its staging files, Blender
writes its scratch files, or the driver commits a shard says nothing about the object being
rendered. Such a run stops like a setup error (exit status 2, nothing recorded against any
object), and a rerun once there is space completes without ``--retry-failed``.
"""
from __future__ import annotations

import errno
import os
import shutil
import tempfile
from pathlib import Path

from ..errors import SetupError

__all__ = ["ENV_ERRNOS", "EnvironmentProblem", "environment_errno", "describe", "probe_writable",
           "free_bytes", "human_bytes", "temp_folder", "environment_failure"]

#: No space, over quota, read-only filesystem, permission denied, file too large (``ulimit -f``).
ENV_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.EFBIG}
# Libraries that wrap the OS error in their own (pyarrow: "IOError: ... error: No space left")
_MESSAGES = {os.strerror(e): e for e in ENV_ERRNOS}


class EnvironmentProblem(SetupError):
    """The output or the temp folder cannot be written (``ENV_ERRNOS``): a setup error."""


def environment_errno(exc: BaseException) -> int | None:
    """The errno of ``exc`` (or of an exception it was raised from) when it is one of
    :data:`ENV_ERRNOS`, else None."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        if isinstance(exc, OSError) and exc.errno in ENV_ERRNOS:
            return exc.errno
        text = str(exc)
        for msg, code in _MESSAGES.items():
            if msg in text:
                return code
        exc = exc.__cause__ or exc.__context__
    return None


def free_bytes(path: str | Path) -> int | None:
    """Free bytes (for this user) on the filesystem of ``path`` or its nearest existing parent."""
    p = Path(path)
    while not p.exists() and p != p.parent:
        p = p.parent
    try:
        return shutil.disk_usage(p).free
    except OSError:
        return None


def human_bytes(n: float | None) -> str:
    if n is None:
        return "unknown"
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if abs(n) < 1024 or unit == "TiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} TiB"  # pragma: no cover


def temp_folder() -> Path:
    """The temp folder the workers' scratch files go to (``TMPDIR``)."""
    return Path(tempfile.gettempdir())


def _where(exc: BaseException) -> str | None:
    while exc is not None:
        if isinstance(exc, OSError) and exc.filename:
            return str(exc.filename)
        exc = exc.__cause__ or exc.__context__
    return None


def describe(exc: BaseException | None, out: str | Path, code: int | None = None) -> str:
    """One message: what failed, the path, and the free space of the output and temp folders."""
    code = code if code is not None else (environment_errno(exc) if exc is not None else None)
    what = os.strerror(code) if code else "cannot write"
    path = _where(exc) if exc is not None else None
    folders = [("output folder", Path(out)), ("temp folder", temp_folder())]
    space = "; ".join(f"{name} {p}: {human_bytes(free_bytes(p))} free" for name, p in folders)
    hint = {errno.EDQUOT: "raise the quota or free space",
            errno.EROFS: "make the folder writable or use another $out or TMPDIR",
            errno.EACCES: "make the folder writable or use another $out or TMPDIR",
            errno.EPERM: "make the folder writable or use another $out or TMPDIR",
            errno.EFBIG: "raise the file size limit (ulimit -f)"}.get(code, "free space")
    return (f"{what}" + (f": {path}" if path else "") + f" ({space}). This is the machine, not an "
            f"object: {hint}, then rerun the same command (no $retry_failed needed)")


def probe_writable(folders, size: int = 1 << 16) -> tuple[int, str] | None:
    """Try to write ``size`` bytes into each folder: ``(errno, folder)`` of the first that cannot
    be written for an environment reason, None when all can. Tells a failure of Blender's own
    writes (which carry no errno) apart from a bad object."""
    for d in folders:
        d = Path(d)
        p = d / f".orgdata-probe-{os.getpid()}"
        try:
            with open(p, "wb") as f:
                f.write(b"\0" * size)
                f.flush()
                os.fsync(f.fileno())
        except OSError as e:
            if e.errno in ENV_ERRNOS:
                return e.errno, str(d)
        finally:
            try:
                p.unlink()
            except OSError:
                pass
    return None


def environment_failure(exc: BaseException, out: str | Path) -> int | None:
    """The errno that makes ``exc`` (raised while rendering an object into dataset ``out``) the
    environment's fault, or None when it may be the object's: an :data:`ENV_ERRNOS` error on a
    path under ``out`` or the temp folder (or on no named path), or any error at a moment when
    one of those folders cannot be written (Blender's own writes carry no errno)."""
    code = environment_errno(exc)
    if code is not None:
        where = _where(exc)
        if where is None:
            return code
        w = Path(where).absolute()
        for d in (Path(out).absolute(), temp_folder().absolute()):
            if w == d or d in w.parents:
                return code
    probe = probe_writable([Path(out) / ".tmp", temp_folder()])
    return probe[0] if probe else None
