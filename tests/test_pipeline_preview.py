"""Live previews: a pair carved at its predicted pose before its navigation has come, then
placed in time order, leaves the map exactly as placing it only in time order does."""

from __future__ import annotations

import numpy as np
import pytest

from mapper.measurements import DvlSample, ImuSample
from mapper.pipeline import DivePipeline, PipelineConfig, merge_streams
from mapper.sim.dive import simulate_dive
from mapper.sonar import SonarPair

HOLD_S = 0.25  # how long the navigation lags a ping live (a DVL reports every 200 ms)


@pytest.fixture(scope="module")
def dive_items():
    dive = simulate_dive("pier", duration_s=8.0, seed=4)
    pairs = [dive.frame(i, truth=False).pair for i in range(dive.n_frames)]
    nav = list(dive.nav_samples())
    return dive.rig, list(merge_streams(pairs, nav, dive.rig.nav_time_offset_s))


def _evidence(pipeline: DivePipeline) -> tuple[np.ndarray, np.ndarray]:
    """Every block's key and hit/miss counts, sorted by key; blocks with no evidence left
    (a removed frame's) dropped."""
    ch = pipeline.map.export_changes(0)
    keep = ch["counts"].reshape(len(ch["keys"]), -1).any(axis=1)
    keys, counts = ch["keys"][keep], ch["counts"][keep]
    order = np.lexsort(keys.T)
    return keys[order], counts[order]


def _assert_same_map(a: DivePipeline, b: DivePipeline) -> None:
    (ka, ca), (kb, cb) = _evidence(a), _evidence(b)
    np.testing.assert_array_equal(ka, kb)
    np.testing.assert_array_equal(ca, cb)
    assert len(ka) > 10


def _assert_same_final_map(a: DivePipeline, b: DivePipeline) -> None:
    """After the final pass, every frame at its final pose: the same map."""
    for pipe in (a, b):
        pipe.finish(exact=True)
    _assert_same_map(a, b)


def _live(
    rig,
    items,
    hold_s: float,
    preview: bool,
    skip: set[float] = frozenset(),
    config: PipelineConfig | None = None,
):
    """Feed ``items`` as a live session does: each pair is previewed when it is fused (at
    its stamp, with the navigation ``hold_s`` behind and the IMU samples received since),
    and placed once the navigation has passed it. Pairs stamped in ``skip`` are previewed
    but never placed (lost in time order)."""
    p = DivePipeline(rig, config or PipelineConfig())
    fed = 0
    for k, item in enumerate(items):
        if not isinstance(item, SonarPair):
            continue
        while fed < k and items[fed].stamp <= item.stamp - hold_s:  # navigation so far
            if not isinstance(items[fed], SonarPair):
                p.add_nav(items[fed])
            else:
                _place(p, items[fed], skip)
            fed += 1
        if preview and item.stamp > p._last_stamp:
            ahead = [s for s in items[fed:k] if isinstance(s, ImuSample)]
            p.preview_pair(item, p.fuse(item), ahead)
    for item in items[fed:]:
        if isinstance(item, SonarPair):
            _place(p, item, skip)
        else:
            p.add_nav(item)
    return p


def _place(p: DivePipeline, pair: SonarPair, skip) -> None:
    if pair.stamp not in skip:
        p.add_pair(pair, p.fuse(pair))


def test_previews_then_placement_give_the_map_of_placement_alone(dive_items):
    rig, items = dive_items
    ordered = _live(rig, items, HOLD_S, preview=False)
    live = _live(rig, items, HOLD_S, preview=True)
    stats = live.preview_stats
    assert stats["previewed"] == ordered.frames_integrated - 1  # the first frame has no IMU
    assert stats["withdrawn"] == 0
    # the gyro carries the attitude: most previews are within the tolerance (half a voxel)
    shifts = np.array(live.preview_shifts_m)
    assert len(shifts) == stats["previewed"]
    assert np.median(shifts) < 0.02 and stats["moved"] < 0.25 * stats["previewed"], shifts
    _assert_same_final_map(live, ordered)
    assert live.frames_integrated == ordered.frames_integrated


def test_previews_that_miss_by_the_tolerance_are_moved_when_placed(dive_items):
    rig, items = dive_items
    strict = PipelineConfig(replace_tolerance_m=1e-4)
    ordered = _live(rig, items, HOLD_S, preview=False, config=strict)
    live = _live(rig, items, HOLD_S, preview=True, config=strict)
    assert live.preview_stats["moved"] == live.preview_stats["previewed"] > 30
    _assert_same_final_map(live, ordered)


def test_the_gyro_ahead_makes_the_predicted_pose_the_placed_one(dive_items):
    rig, items = dive_items
    p = DivePipeline(rig, PipelineConfig())
    errs = {True: [], False: []}
    pairs = [k for k, it in enumerate(items) if isinstance(it, SonarPair)]
    fed = 0
    for k in pairs[1:]:
        stamp = items[k].stamp
        while items[fed].stamp <= stamp - HOLD_S:
            if not isinstance(items[fed], SonarPair):
                p.add_nav(items[fed])
            fed += 1
        ahead = [s for s in items[fed:k] if isinstance(s, ImuSample)]
        guesses = {g: p.navigator.preview_pose(stamp, ahead if g else ()) for g in errs}
        # the truth of this test: the navigation up to the stamp, in a copy
        q = DivePipeline(rig, PipelineConfig())
        for s in items[:k]:
            if not isinstance(s, SonarPair):
                q.add_nav(s)
        T = q.navigator.add_frame(stamp, None).T_map_body
        for g, T_guess in guesses.items():
            errs[g].append(float(q._content_shift(T[None], T_guess[None])[0]))
        if len(errs[True]) >= 6:
            break
    # No keyframe yet, so the preview is dead reckoning alone. With the gyro it misses the
    # navigated pose by what the DVL's newer velocity and the AHRS smoothing add (1-2 cm
    # of content shift at the sonar's reach); with the attitude held, by ten times more.
    assert max(errs[True]) < 0.03, errs
    assert max(errs[True]) < 0.25 * max(errs[False]), errs


def test_preview_pose_changes_nothing(dive_items):
    rig, items = dive_items
    a, b = DivePipeline(rig, PipelineConfig()), DivePipeline(rig, PipelineConfig())
    assert a.navigator.preview_pose(items[0].stamp) is None  # no IMU sample yet
    imu = next(s for s in items if isinstance(s, ImuSample))
    a.add_nav(imu)
    b.add_nav(imu)
    assert a.navigator.preview_pose(imu.stamp + 0.1) is None  # no depth yet: z is a guess
    placed = []
    for k, item in enumerate(items[:400]):
        if isinstance(item, SonarPair):
            ahead = [s for s in items[k : k + 30] if isinstance(s, ImuSample)]
            a.navigator.preview_pose(item.stamp + 0.1, ahead)
            ra, rb = (
                a.navigator.add_frame(item.stamp, None),
                b.navigator.add_frame(item.stamp, None),
            )
            placed.append((ra.T_map_body, rb.T_map_body))
        elif item is not imu:
            a.add_nav(item)
            b.add_nav(item)
    assert placed
    for Ta, Tb in placed:
        np.testing.assert_array_equal(Ta, Tb)


def test_a_preview_whose_pair_never_comes_is_withdrawn(dive_items):
    rig, items = dive_items
    stamps = [it.stamp for it in items if isinstance(it, SonarPair)]
    lost = {stamps[5], stamps[9]}
    live = _live(rig, items, HOLD_S, preview=True, skip=lost)
    ordered = _live(rig, items, HOLD_S, preview=False, skip=lost)
    assert live.preview_stats["withdrawn"] == 2
    _assert_same_final_map(live, ordered)


def test_a_preview_after_the_last_pair_is_withdrawn_at_the_end(dive_items):
    rig, items = dive_items
    p = DivePipeline(rig, PipelineConfig())
    pairs = [it for it in items if isinstance(it, SonarPair)]
    for it in items:
        if not isinstance(it, SonarPair):
            p.add_nav(it)
        if isinstance(it, SonarPair) and it is pairs[3]:
            break
    assert p.preview_pair(pairs[3], p.fuse(pairs[3])) is not None
    assert p.map.frame_ids()  # queryable at once
    assert p.preview_pair(pairs[3], p.fuse(pairs[3])) is None  # once per pair
    p.finish()
    assert p.map.frame_ids() == [] and p.preview_stats["withdrawn"] == 1


def test_no_preview_without_attitude_or_when_the_map_is_deferred(dive_items):
    rig, items = dive_items
    pair = next(it for it in items if isinstance(it, SonarPair))
    p = DivePipeline(rig, PipelineConfig())
    assert p.preview_pair(pair, p.fuse(pair)) is None  # no IMU sample yet
    d = DivePipeline(rig, PipelineConfig(defer_map=True))
    for it in items:
        if isinstance(it, ImuSample | DvlSample):
            d.add_nav(it)
        if it.stamp > pair.stamp + 1:
            break
    later = next(it for it in items if isinstance(it, SonarPair) and it.stamp > pair.stamp + 1)
    assert d.preview_pair(later, d.fuse(later)) is None


def test_a_preview_decided_with_another_vertical_ping_is_replaced(dive_items):
    """A tentative pair (previewed before the pairer decided) whose horizontal ping is
    decided with another vertical ping: the pair that comes replaces the preview."""
    import dataclasses

    rig, items = dive_items
    pairs = [k for k, it in enumerate(items) if isinstance(it, SonarPair)]
    k = pairs[4]
    a, b = DivePipeline(rig, PipelineConfig()), DivePipeline(rig, PipelineConfig())
    for it in items[:k]:
        for p in (a, b):
            if isinstance(it, SonarPair):
                p.add_pair(it)
            else:
                p.add_nav(it)
    pair = items[k]
    other = SonarPair(pair.horizontal, dataclasses.replace(pair.vertical, stamp=pair.stamp + 0.01))
    tentative = SonarPair(pair.horizontal, items[pairs[3]].vertical)  # an older ping's image
    assert a.preview_pair(tentative, a.fuse(tentative)) is not None
    a.add_pair(other)
    b.add_pair(other)
    assert a.preview_stats == {"previewed": 1, "moved": 0, "withdrawn": 1}
    _assert_same_map(a, b)
