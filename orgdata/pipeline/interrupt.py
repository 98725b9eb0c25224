"""Stopping a render on a signal: stop dispatching, end every process of the run, keep what is done.

The driver's handler (:class:`StopRequest`) turns the first stop signal into
:class:`RunInterrupted`, raised where the driver waits for workers (never in the middle of a
commit: those run under :meth:`StopRequest.deferred`). The driver then ends its workers with
:func:`end_run_processes` (loky workers and both resource trackers, a local Dask cluster, a
local Ray instance, and anything else it started), commits the shards whose objects are all
staged, and exits with 128 + the signal number. Workers ignore stop signals
(:func:`orgdata.signals.ignore_in_worker`): only the driver decides, so a worker is never half
way through writing a staging file when the driver has already left.
"""
from __future__ import annotations

import contextlib
import os
import threading
import time
import psutil

from ..signals import signal_name
from ..pools import last_reusable_executor

__all__ = ["RunInterrupted", "StopRequest", "end_run_processes", "descendants"]


class RunInterrupted(BaseException):
    """The run was stopped by ``signum``. A BaseException (like KeyboardInterrupt), so that no
    ``except Exception`` on the way (an engine's error handling) mistakes it for a failure.

    After the driver's clean-up it carries the counts for the one-line message."""

    def __init__(self, signum: int, done: int = 0, planned: int = 0, shards: int = 0):
        super().__init__(signum)
        self.signum, self.done, self.planned, self.shards = int(signum), done, planned, shards

    @property
    def name(self) -> str:
        return signal_name(self.signum)

    def __str__(self) -> str:
        return (f"stopped by {self.name}: {self.done} of {self.planned} objects done "
                f"({self.shards} shards committed)")


class StopRequest:
    """The run's signal handler: records the first signal; raises :class:`RunInterrupted` in
    the main thread unless inside :meth:`deferred` (then at the end of that block)."""

    def __init__(self):
        self.signum: int | None = None
        self._deferred = 0
        self._raising = True

    def __call__(self, signum: int) -> None:
        if self.signum is None:
            self.signum = signum
        if self._raising and not self._deferred:
            self._raising = False  # once: the clean-up runs without further interruptions
            raise RunInterrupted(self.signum)

    @contextlib.contextmanager
    def deferred(self):
        """A block a signal must not cut (a shard commit, a failure being staged)."""
        self._deferred += 1
        try:
            yield
        finally:
            self._deferred -= 1
        self.check()

    def check(self) -> None:
        if self.signum is not None and self._raising and not self._deferred:
            self._raising = False
            raise RunInterrupted(self.signum)

    @property
    def stopped(self) -> bool:
        return self.signum is not None


def descendants() -> list:
    """Every living descendant process of this one (``psutil.Process`` objects)."""
    try:
        return psutil.Process().children(recursive=True)
    except psutil.Error:  # pragma: no cover
        return []


def _trackers():
    """(tracker object, pid) of the loky and multiprocessing resource trackers running for us."""
    out = []
    with contextlib.suppress(Exception):
        from loky.backend.resource_tracker import _resource_tracker as t

        out.append(t)
    with contextlib.suppress(Exception):
        from multiprocessing.resource_tracker import _resource_tracker as t

        out.append(t)
    return [(t, getattr(t, "_pid", None)) for t in out if getattr(t, "_pid", None)]


def _gone(p) -> bool:
    try:
        return not p.is_running() or p.status() == psutil.STATUS_ZOMBIE
    except psutil.Error:
        return True


def _freeze(procs, skip: set[int]) -> list:
    """SIGSTOP ``procs`` and any descendant that appears meanwhile, so that no supervisor (a
    Dask nanny, Ray's raylet) restarts a worker while they are being killed; returns them all."""
    frozen = {p.pid: p for p in procs if p.pid not in skip}
    for _ in range(5):
        for p in list(frozen.values()):
            with contextlib.suppress(psutil.Error):
                p.suspend()
        new = [c for c in descendants() if c.pid not in frozen and c.pid not in skip]
        if not new:
            break
        frozen.update((c.pid, c) for c in new)
    return list(frozen.values())


def _kill_and_wait(procs, timeout_s: float) -> list:
    """SIGKILL ``procs`` and wait until they are gone (dead or zombies: their parent's own
    bookkeeping reaps them, e.g. loky's); returns those still alive after ``timeout_s``."""
    for p in procs:
        with contextlib.suppress(psutil.Error):
            p.kill()
    t0 = time.monotonic()
    alive = [p for p in procs if not _gone(p)]
    while alive and time.monotonic() - t0 < timeout_s:
        time.sleep(0.02)
        alive = [p for p in alive if not _gone(p)]
    return alive


def _bounded(fn, timeout_s: float) -> None:
    """Run ``fn`` in a thread, waiting at most ``timeout_s`` (a cluster's close can hang)."""
    t = threading.Thread(target=_quiet, args=(fn,), daemon=True)
    t.start()
    t.join(timeout_s)


def _quiet(fn) -> None:
    try:
        fn()
    except Exception:  # noqa: BLE001 - best effort: whatever is left is killed afterwards
        pass


def end_run_processes(backend: str, timeout_s: float = 5.0) -> list[int]:
    """End every process this run started; returns the pids ended.

    Workers are killed outright (they ignore stop signals, and a killed object is simply
    rendered again by the next run), then the engines are shut down so that their own
    bookkeeping (loky's semaphores and memory-mapped folders, Dask's nannies, Ray's raylet)
    is released. The resource trackers stay: they exit as soon as this process does, after
    removing whatever is still registered with them."""
    t0 = time.monotonic()
    if backend == "dask":  # before any worker dies: its nanny would replace it
        from .backends import stop_local_restarts  # lazy: the backends load numpy and pyarrow

        _bounded(stop_local_restarts, 1.0)
    before = descendants()
    tracker_pids = {pid for _, pid in _trackers()}
    workers = _freeze(before, tracker_pids)
    _kill_and_wait(workers, max(0.5, timeout_s - (time.monotonic() - t0)))

    def _loky_down():
        # Its workers are dead: loky's own manager thread sees a broken pool and cleans up
        # (queues, semaphores, memory-mapped folders). Not shutdown(): run from this thread it
        # races that manager over the queued work items (a KeyError traceback in loky).
        ex = last_reusable_executor()
        thread = getattr(ex, "_executor_manager_thread", None) if ex is not None else None
        if thread is not None:
            thread.join(3.0)

    if backend == "dask":  # its processes are gone: forget the cluster, do not wait on it
        from .backends import forget_local_cluster  # lazy: the backends load numpy and pyarrow

        _bounded(forget_local_cluster, 1.5)
    elif backend == "ray":
        def _ray_down():
            import ray  # lazy: ray, the cluster extra

            if ray.is_initialized():
                ray.shutdown()

        _bounded(_ray_down, 1.5)
    _bounded(_loky_down, 3.0)
    left = [p for p in descendants() if p.pid not in tracker_pids]
    if left:
        _kill_and_wait(left, 2.0)
    with contextlib.suppress(psutil.Error):  # reap what no engine reaped (never the trackers)
        for p in workers + left:
            with contextlib.suppress(ChildProcessError, OSError):
                if p.pid not in tracker_pids:
                    os.waitpid(p.pid, os.WNOHANG)
    return [p.pid for p in before if p.pid not in tracker_pids]
