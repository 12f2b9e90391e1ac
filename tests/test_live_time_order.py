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


@settings(max_examples=60, deadline=None)
@given(
    st.lists(
        st.tuples(st.sampled_from(["imu", "dvl"]), st.floats(0.001, 0.3), st.floats(0, 0.2)),
        max_size=60,
    ),
    st.floats(0.25, 0.6),
)
def test_named_sources_release_in_order_and_lose_nothing(steps, hold):
    """Each source sends in stamp order (gaps ``step``) with a delay under ``hold``: items
    come out sorted, none late, and none waits for ``hold`` once every source is past it."""
    order = TimeOrder(hold_s=hold, sources=("imu", "dvl"), jitter_s=0.0)
    clock = {"imu": 0.0, "dvl": 0.0}
    arrivals = []
    for k, (src, step, delay) in enumerate(steps):
        clock[src] += step
        arrivals.append((clock[src] + delay, k, src, Imu(clock[src])))
    arrivals.sort(key=lambda a: (a[0], a[1]))
    # per source, arrival order must be stamp order, as a device sends
    for src in clock:
        mine = [a[3].stamp for a in arrivals if a[2] == src]
        if mine != sorted(mine):
            return
    out = []
    for now, _, src, item in arrivals:
        order.push(item, src)
        out += order.ready(now)
        assert all(x.stamp <= min(clock.values()) or x.stamp <= now - hold for x in out)
    out += order.drain()
    assert [x.stamp for x in out] == sorted(x.stamp for x in out)
    assert len(out) == len(steps) and not order.late


def test_an_item_waits_only_for_the_sources_not_for_hold():
    order = TimeOrder(hold_s=0.3, sources=("imu", "dvl"), jitter_s=0.0)
    order.push(Imu(1.00), "imu")
    order.push(Ping(1.01))  # accounted for by the caller's limit
    order.push(Imu(1.02), "imu")
    assert order.ready(1.03) == []  # the DVL has said nothing yet: hold applies
    order.push(Imu(1.05), "dvl")
    assert [x.stamp for x in order.ready(1.06, limit=1.005)] == [1.00]  # e.g. a pair pends
    assert [x.stamp for x in order.ready(1.06)] == [1.01, 1.02]  # not 1.05: imu at 1.02
    assert [x.stamp for x in order.ready(1.36)] == [1.05]  # the imu went silent: hold
