"""Background iteration: order, errors at their item, and early stops, per batch size."""

from __future__ import annotations

import threading

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mapper.prefetch import prefetched


@settings(max_examples=50, deadline=None)
@given(n=st.integers(0, 300), depth=st.integers(1, 8), batch=st.integers(1, 64))
def test_every_item_in_order(n, depth, batch):
    assert list(prefetched(range(n), depth=depth, batch=batch)) == list(range(n))


@pytest.mark.parametrize("batch", [1, 7, 256])
def test_error_is_raised_after_the_items_before_it(batch):
    def items():
        yield from range(10)
        raise ValueError("record 10 is corrupt")

    got = []
    with pytest.raises(ValueError, match="record 10"):
        for x in prefetched(items(), depth=2, batch=batch):
            got.append(x)
    assert got == list(range(10))


@pytest.mark.parametrize("batch", [1, 16])
def test_stop_event_and_closing_end_the_reader(batch):
    produced = []

    def items():
        for k in range(10**6):
            produced.append(k)
            yield k

    stop = threading.Event()
    it = prefetched(items(), depth=2, stop=stop, batch=batch)
    assert next(it) == 0
    stop.set()
    it.close()
    n = len(produced)
    threading.Event().wait(0.3)
    assert len(produced) - n <= batch + 1  # the thread stopped reading
    assert len(produced) < 10**6
