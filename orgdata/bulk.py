"""Building millions of small records at once without paying the cyclic garbage collector.

A corpus's assets, a plan's objects and a plan read from ``plan.json`` are millions of small
acyclic objects (frozen dataclasses, strings, lists). CPython's cyclic collector runs every
700 new container objects and, as the heap grows, rescans it: with 800,000 objects, making
the assets took 4.6 CPU-s with the collector on and 1.3 with it paused, the plan 2.6 and 0.5,
reading its ``plan.json`` 3.7–4.6 and 1.2–2.1.
Reference counting still frees everything that is garbage; only cycles wait for the next
collection after the pause, and these loops make none.
"""
from __future__ import annotations

import contextlib
import gc
from collections.abc import Iterator

__all__ = ["gc_paused"]


@contextlib.contextmanager
def gc_paused() -> Iterator[None]:
    """Pause the cyclic garbage collector for the ``with`` block (or a function it decorates)
    and restore its previous state after it, also on an exception. Nesting is safe: an inner
    pause leaves the collector as the outer one found it."""
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was_enabled:
            gc.enable()
