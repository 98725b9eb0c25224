"""Per-process scratch folders that never pile up in ``/tmp``.

A Blender worker keeps its last view and the sanitised copy of its current asset in a scratch
folder. Workers are recycled, killed by their timeout watchdog or by the OOM killer, so "remove
it on exit" is not enough: each folder's name carries its host and pid, and every new worker
(and every run's driver) first removes the folders of processes on this host that no longer
exist.
"""
from __future__ import annotations

import atexit
import os
import shutil
import socket
import tempfile
from pathlib import Path

__all__ = ["process_tmpdir", "sweep_stale", "pid_alive"]


def _host() -> str:
    return socket.gethostname().replace("_", "-") or "host"


def pid_alive(pid: int) -> bool:
    """True if a process ``pid`` runs on this host (also one of another user). A zombie — a
    process that has ended but whose parent has not reaped it — holds no lock and writes
    nothing: it is not alive, although signal 0 still reaches its pid."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass
    try:
        import psutil
    except ImportError:  # pragma: no cover - psutil is a dependency
        return True
    try:
        return psutil.Process(pid).status() != psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return False
    except psutil.Error:  # pragma: no cover - no access to ask: signal 0 is all there is
        return True


def sweep_stale(prefix: str, root: str | Path | None = None) -> int:
    """Remove ``<root>/<prefix><host>_<pid>_*`` folders of dead processes of this host; returns
    how many were removed. Folders of other hosts (a shared /tmp) are left alone."""
    root = Path(root or tempfile.gettempdir())
    host = _host()
    n = 0
    for p in root.glob(f"{prefix}*"):
        rest = p.name[len(prefix):]
        parts = rest.split("_")
        if len(parts) < 3 or parts[0] != host or not parts[1].isdigit() or not p.is_dir():
            continue
        pid = int(parts[1])
        if pid != os.getpid() and not pid_alive(pid):
            shutil.rmtree(p, ignore_errors=True)
            n += 1
    return n


def process_tmpdir(prefix: str) -> Path:
    """A new scratch folder named for this host and process, removed at interpreter exit; stale
    folders of the same prefix left by dead processes are swept first."""
    sweep_stale(prefix)
    d = Path(tempfile.mkdtemp(prefix=f"{prefix}{_host()}_{os.getpid()}_"))
    atexit.register(shutil.rmtree, d, True)
    return d
