"""loky process pools, started by loky itself (the render workers, ``validate --jobs``, an
engine worker's confined child).

loky and joblib's vendored copy of it both register their start method as ``"loky"`` in
``multiprocessing``'s one table of contexts, and the one imported last wins. A pool asked for
loky's default context after joblib was imported (by a user's code or a library of theirs, in a
process that renders or validates) would start joblib's worker processes, which import all of
joblib (~0.2 CPU-s each) and run another version of loky's worker loop. These pools name loky's
own context instead.
"""
from __future__ import annotations

__all__ = ["reusable_executor", "last_reusable_executor", "process_pool"]

#: The executor :func:`reusable_executor` returned last (loky >= 3.7 keeps its reusable
#: executor per thread: a stop handled on another thread finds it here).
_LAST: list = [None]


def reusable_executor(workers: int | None = None, **kwargs):
    """loky's reusable executor of ``workers`` processes (None: one per core; ``kwargs``:
    timeout, env, initializer, ...), kept for later calls with the same arguments."""
    from loky import get_reusable_executor  # lazy: loky, only where a pool starts
    from loky.backend.context import ctx_loky

    _LAST[0] = get_reusable_executor(workers, context=ctx_loky, **kwargs)
    return _LAST[0]


def last_reusable_executor():
    """The executor :func:`reusable_executor` returned last in this process, or None."""
    return _LAST[0]


def process_pool(workers: int, **kwargs):
    """A loky ``ProcessPoolExecutor`` of its own (not the reusable one)."""
    from loky import ProcessPoolExecutor  # lazy: loky, only where a pool starts
    from loky.backend.context import ctx_loky

    return ProcessPoolExecutor(max_workers=workers, context=ctx_loky, **kwargs)
