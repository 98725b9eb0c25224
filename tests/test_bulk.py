"""orgdata.bulk.gc_paused: the collector is off inside, restored after (also on an error and
when nested), and garbage cycles made inside are still collected once it is back."""
import gc
import weakref

import pytest

from orgdata.bulk import gc_paused


class _Node:
    pass


def test_paused_inside_restored_after_even_on_error_and_nested():
    assert gc.isenabled()
    with gc_paused():
        assert not gc.isenabled()
        with gc_paused():
            assert not gc.isenabled()
        assert not gc.isenabled()  # the inner pause restores the outer one's state
    assert gc.isenabled()
    with pytest.raises(ValueError):
        with gc_paused():
            raise ValueError("x")
    assert gc.isenabled()
    gc.disable()
    try:
        with gc_paused():
            pass
        assert not gc.isenabled()  # a caller's own pause stays
    finally:
        gc.enable()


def test_as_a_decorator_and_cycles_made_inside_are_collected_after():
    @gc_paused()
    def make_cycle():
        assert not gc.isenabled()
        a, b = _Node(), _Node()
        a.other, b.other = b, a
        return weakref.ref(a)

    ref = make_cycle()
    assert gc.isenabled()
    assert ref() is not None  # a cycle: reference counting alone cannot free it
    gc.collect()
    assert ref() is None
