"""Fusion in a child process (``fused_in_process``) gives the same frames, in the same
order, as fusing in this process, and the pipeline places them identically."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from mapper.fusion import FusionError, OrthogonalFusion
from mapper.fusion.worker import log_pairs
from mapper.logs import DiveLog
from mapper.pipeline import (
    DivePipeline,
    FusedPair,
    PipelineConfig,
    fused_in_process,
    merge_streams,
    run,
)
from mapper.reconstruct import recorded_rig
from mapper.sim.dive import simulate_dive
from mapper.sim.record import write_dive


@pytest.fixture(scope="module")
def bag_and_rig(tmp_path_factory):
    bag = tmp_path_factory.mktemp("proc") / "pier.bag"
    write_dive(simulate_dive("pier", duration_s=3.0, seed=5), bag)
    log = DiveLog.open(bag)
    return bag, recorded_rig(log)


def _pairs_then_fail(log_path: str, rig, n_good: int):
    for i, pair in enumerate(DiveLog.open(log_path, rig).pairs()):
        if i == n_good:
            raise ValueError("bad ping in the log")
        yield pair


def _failing_pairs(log_path: str, rig, n_good: int):
    return _pairs_then_fail(log_path, rig, n_good)


def test_child_process_fuses_exactly_as_this_process(bag_and_rig):
    bag, rig = bag_and_rig
    pairs = list(DiveLog.open(bag, rig).pairs())
    fusion = OrthogonalFusion(rig)
    got = list(fused_in_process(rig, fusion.config, functools.partial(log_pairs, str(bag), rig)))
    assert len(got) == len(pairs) > 10
    for item, pair in zip(got, pairs, strict=True):
        assert isinstance(item, FusedPair) and item.stamp == pair.stamp
        ref = fusion.process(pair)
        np.testing.assert_array_equal(item.cloud.points, ref.points)
        np.testing.assert_array_equal(item.cloud.first_return_h, ref.first_return_h)
        np.testing.assert_array_equal(item.cloud.first_return_v, ref.first_return_v)
        np.testing.assert_array_equal(item.horizontal.bearings, pair.horizontal.bearings)
        assert item.vertical.max_range == pair.vertical.ranges[-1]
        assert item.horizontal.vertical_aperture == pair.horizontal.vertical_aperture
        assert item.fusion_ms > 0


def test_pipeline_places_fused_pairs_as_it_places_pairs(bag_and_rig):
    bag, rig = bag_and_rig
    log = DiveLog.open(bag, rig)
    config = PipelineConfig()
    ref = DivePipeline(rig, config)
    n_ref = run(ref, merge_streams(log.pairs(), log.nav(), rig.nav_time_offset_s))
    ref.finish()

    pipe = DivePipeline(rig, config)
    fused = fused_in_process(rig, config.fusion, functools.partial(log_pairs, str(bag), rig))
    n = run(pipe, merge_streams(fused, log.nav(), rig.nav_time_offset_s))
    pipe.finish()
    assert n == n_ref > 10
    assert sorted(pipe.stamps) == sorted(ref.stamps)
    for fid in ref.stamps:
        np.testing.assert_array_equal(pipe.frame_pose(fid), ref.frame_pose(fid))
    occ = pipe.map.occupied_points()
    assert len(occ) > 100
    np.testing.assert_array_equal(occ, ref.map.occupied_points())
    np.testing.assert_array_equal(pipe.map.free_points(), ref.map.free_points())


def test_an_error_in_the_child_is_raised_in_the_parent(bag_and_rig):
    bag, rig = bag_and_rig
    it = fused_in_process(
        rig, PipelineConfig().fusion, functools.partial(_failing_pairs, str(bag), rig, 2)
    )
    assert next(it).stamp < next(it).stamp
    with pytest.raises(ValueError, match="bad ping"):
        next(it)


def test_closing_early_stops_the_child(bag_and_rig):
    bag, rig = bag_and_rig
    it = fused_in_process(rig, PipelineConfig().fusion, functools.partial(log_pairs, str(bag), rig))
    assert isinstance(next(it), FusedPair)
    it.close()  # joins or terminates the child; must not hang


def test_a_child_that_dies_is_reported(bag_and_rig):
    bag, rig = bag_and_rig
    with pytest.raises(FusionError, match="fusion worker exited"):
        list(fused_in_process(rig, PipelineConfig().fusion, functools.partial(_exit_hard)))


def _exit_hard():
    import os

    os._exit(3)
