"""The live session's reorder buffer: out in stamp order, late items dropped and counted."""

from __future__ import annotations

from dataclasses import dataclass

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mapper.devices.driver import DeviceError
from mapper.live.time_order import TimeOrder


@dataclass(frozen=True)
class Ping:
    stamp: float


@dataclass(frozen=True)
class Imu:
    stamp: float


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.tuples(st.floats(0, 10), st.floats(0, 0.5), st.booleans()), max_size=60),
    st.floats(0, 0.6),
)
def test_released_items_are_in_stamp_order_and_none_is_lost_or_reordered(items, hold):
    """Items arrive ``delay`` after their stamp; each arrival releases what is due. Every
    item is released exactly once or counted late, and what is released is sorted."""
    order = TimeOrder(hold_s=hold)
    arrivals = sorted((t + d, i, Ping(t) if p else Imu(t)) for i, (t, d, p) in enumerate(items))
    out, taken = [], 0
    for now, _, item in arrivals:
        out += order.ready(now)
        taken += order.push(item)
    out += order.drain()
    assert [x.stamp for x in out] == sorted(x.stamp for x in out)
    assert len(out) == taken and taken + sum(order.late.values()) == len(items)
    # an item is late only if it arrived after something newer had been released
    if all(d <= hold - 1e-9 for _, d, _ in items):  # (clear of rounding at d == hold)
        assert not order.late


def test_a_late_item_is_counted_by_kind_and_bad_settings_are_named():
    order = TimeOrder(hold_s=0.2)
    order.push(Imu(1.0))
    assert order.ready(1.1) == [] and len(order) == 1
    assert order.ready(1.2) == [Imu(1.0)]
    assert order.push(Ping(0.9)) is False  # older than what the pipeline already has
    assert order.push(Imu(float("nan"))) is False
    assert order.late == {"Ping": 1, "Imu": 1}
    with pytest.raises(DeviceError, match="hold_s"):
        TimeOrder(hold_s=-1)
