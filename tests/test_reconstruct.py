"""End to end: a short simulated dive through ``mapper reconstruct``."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

import mapper.voxel.occupancy_map as om
from mapper._open3d import o3d
from mapper.cli import main
from mapper.eval.trajectory import read_tum
from mapper.odometry import NavConfig
from mapper.pipeline import DivePipeline, PipelineConfig, PipelineError, merge_streams
from mapper.sim.dive import simulate_dive
from mapper.sim.record import write_dive
from mapper.voxel import OCCUPIED, OccupancyMap

DIVE_S = 8.0
# Fused points against the true surface on this short field dive (see the fusion benchmark
# for the paper's tank replicas); a regression in any stage pushes it over.
MAE_BOUND_CM = 15.0


@pytest.fixture(scope="module")
def short_dive(tmp_path_factory):
    root = tmp_path_factory.mktemp("dive")
    bag = root / "pier.bag"
    write_dive(simulate_dive("pier", duration_s=DIVE_S, seed=1), bag)
    return bag


@pytest.fixture(scope="module")
def reconstructed(short_dive, tmp_path_factory):
    out = tmp_path_factory.mktemp("out")
    code = main(["reconstruct", str(short_dive), "--out", str(out), "--quiet"])
    assert code == 0
    return out


def test_every_artefact_exists_and_loads(reconstructed):
    out = reconstructed
    clouds = sorted((out / "clouds").glob("*.ply"))
    assert len(clouds) >= 0.8 * DIVE_S * 5
    frame = o3d.io.read_point_cloud(str(clouds[len(clouds) // 2]))
    assert len(frame.points) > 0
    merged = o3d.io.read_point_cloud(str(out / "cloud.ply"))
    assert len(merged.points) > len(frame.points)
    mesh = o3d.io.read_triangle_mesh(str(out / "mesh.ply"))
    assert len(mesh.triangles) > 0
    occupancy_map = OccupancyMap.load(out / "map.vmap")
    assert occupancy_map.stats()["occupied"] > 0
    stamps, poses = read_tum(out / "trajectory.tum")
    assert len(stamps) == len(clouds) and np.all(np.diff(stamps) > 0)
    assert np.allclose(np.linalg.det(poses[:, :3, :3]), 1.0)
    report = (out / "report.md").read_text()
    for png in ("view_isometric.png", "view_top.png", "view_side.png", "trajectory.png"):
        assert png in report
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_accuracy_is_reported_and_bounded(reconstructed):
    report = (reconstructed / "report.md").read_text()
    row = next(line for line in report.splitlines() if line.startswith("| mae_cm"))
    mae = float(row.split("|")[2])
    assert math.isfinite(mae) and mae <= MAE_BOUND_CM
    # The same clouds at their true poses: never worse than the navigated map by much less,
    # and the ratio the report gives is the quotient of the two.
    value = {
        line.split("|")[1].strip(): float(line.split("|")[2])
        for line in report.splitlines()
        if line.startswith("| true_pose_mae_cm") or line.startswith("| map_mae_ratio")
    }
    assert 0 < value["true_pose_mae_cm"] <= mae * 1.05
    assert value["map_mae_ratio"] == pytest.approx(mae / value["true_pose_mae_cm"], rel=1e-3)
    # what a pilot reads to judge the navigation
    lines = {line.split("|")[1].strip(): line for line in report.splitlines() if "|" in line}
    assert int(lines["keyframes"].split("|")[2]) > 0
    assert "accepted" in lines["loop closures"]
    assert "deg/s" in lines["gyro heading bias (estimated)"]
    # with ground truth in the log, every accepted closure is checked against it
    accepted = int(lines["loop closures"].split("|")[2].split()[0])
    assert float(lines["loop_closures_accepted"].split("|")[2]) == accepted
    assert float(lines["loop_closures_false"].split("|")[2]) == 0


def test_merge_streams_puts_nav_before_a_ping_of_the_same_stamp():
    class P:  # a stand-in carrying only a stamp, as merge_streams reads nothing else
        def __init__(self, stamp):
            self.stamp = stamp

    pairs = [P(1.0), P(2.0)]
    nav = [P(0.5), P(1.0), P(1.5), P(2.5)]
    order = [(type(x) is P and x in pairs, x.stamp) for x in merge_streams(pairs, nav)]
    assert order == [
        (False, 0.5),
        (False, 1.0),
        (True, 1.0),
        (False, 1.5),
        (True, 2.0),
        (False, 2.5),
    ]


def test_pipeline_rejects_out_of_order_frames_and_bad_config():
    dive = simulate_dive("pier", duration_s=1.0, seed=2)
    pipe = DivePipeline(dive.rig)
    frames = list(dive.frames())
    for item in merge_streams([f.pair for f in frames[:2]], dive.nav_samples()):
        if hasattr(item, "horizontal"):
            pipe.add_pair(item)
        else:
            pipe.add_nav(item)
    with pytest.raises(PipelineError, match="earlier than the previous frame"):
        pipe.add_pair(frames[0].pair)
    with pytest.raises(PipelineError, match=r"pipeline\.colour"):
        PipelineConfig.from_dict({"pipeline": {"colour": True}})
    with pytest.raises(PipelineError, match=r"\[mapping\]"):
        PipelineConfig.from_dict({"mapping": {}})
    assert pipe.map.stats()["frames"] == 2
    assert (pipe.map.occupancy(pipe.map.occupied_points()) == OCCUPIED).all()


def test_deferred_replacement_catches_up_at_finish():
    dive = simulate_dive("pier", duration_s=2.0, seed=3)
    pipe = DivePipeline(dive.rig, PipelineConfig(replace_budget_ms=0.0))
    frames = list(dive.frames())
    for item in merge_streams([f.pair for f in frames], dive.nav_samples()):
        if hasattr(item, "horizontal"):
            pipe.add_pair(item)
        else:
            pipe.add_nav(item)
    # The graph moves the first keyframe by 20 cm: with no budget, the map waits for finish().
    kf0 = next(iter(pipe._frames_of))
    shifted = pipe.navigator.keyframe_pose(kf0).copy()
    shifted[0, 3] += 0.2
    real_pop = pipe.navigator.pop_moved_keyframes
    pipe.navigator.pop_moved_keyframes = lambda: {kf0: shifted, **real_pop()}
    pipe._replace_moved(0.0)
    moved = list(pipe._frames_of[kf0])
    assert pipe.frames_pending_replacement == len(moved) > 0
    pipe.navigator.pop_moved_keyframes = real_pop
    pipe.finish()
    assert pipe.frames_pending_replacement == 0
    for fid in moved:
        expected = shifted @ pipe._anchor[fid][1]
        np.testing.assert_allclose(pipe.map.frame_pose(fid), expected, atol=1e-12)


def _voxel_counts(m: OccupancyMap) -> dict[tuple[int, int, int], tuple[int, int]]:
    """Every voxel with evidence -> (hits, misses), whatever the block allocation."""
    from mapper.voxel.store import _LOCAL

    changes = m.export_changes(0)
    keys, counts = changes["keys"], changes["counts"]
    b, v = np.nonzero(counts.sum(axis=1) > 0)
    vk = (keys[b] << 3) + _LOCAL[v]
    return dict(zip(map(tuple, vk.tolist()), map(tuple, counts[b, :, v].tolist()), strict=True))


def test_deferred_map_equals_the_map_re_placed_at_finish(monkeypatch):
    """With defer_map every frame is carved once, at finish, at its final pose: the map then
    equals the one integrated live and re-placed at finish. Moves are reported and
    re-placed whatever their size here, so that the live map ends at the final poses too."""
    monkeypatch.setattr(om, "_MIN_FRAMES_PER_PROCESS", 4)  # a short dive, still two processes
    dive = simulate_dive("pier", duration_s=4.0, seed=3)
    nav = NavConfig(moved_threshold_m=0.0, moved_threshold_deg=0.0)
    live_config = PipelineConfig(
        navigation=nav, replace_budget_ms=0.0, replace_tolerance_m=0.0, rebuild_processes=2
    )
    live = DivePipeline(dive.rig, live_config)
    deferred = DivePipeline(dive.rig, dataclasses.replace(live_config, defer_map=True))
    frames = [f.pair for f in dive.frames(truth=False)]
    placed = {}
    for item in merge_streams(frames, dive.nav_samples()):
        if not hasattr(item, "horizontal"):
            live.add_nav(item)
            deferred.add_nav(item)
            continue
        fused = live.fuse(item)  # pure: the same cloud for both
        a, b = live.add_pair(item, fused), deferred.add_pair(item, fused)
        assert (a is None) == (b is None)
        if a is not None:
            assert a.frame_id == b.frame_id and np.array_equal(a.T_map_body, b.T_map_body)
            assert "map_ms" in b.timings_ms
            placed[a.frame_id] = a.T_map_body
    n = len(placed)
    assert n >= 10 and deferred.frames_integrated == live.frames_integrated == n
    # nothing may read a map that lacks the frames
    assert deferred.frames_pending_replacement == n
    with pytest.raises(PipelineError, match="finish"):
        deferred.map  # noqa: B018

    live.finish()
    # work beside the carving sees the final poses (reconstruct writes the clouds there)
    beside = deferred.finish(alongside=lambda: {i: deferred.frame_pose(i) for i in placed})
    assert deferred.frames_pending_replacement == live.frames_pending_replacement == 0
    for fid in placed:
        np.testing.assert_array_equal(beside[fid], deferred.frame_pose(fid))
    # the graph moved frames after they were placed, so the live map had to re-place them
    assert sum(not np.array_equal(live.frame_pose(i), T) for i, T in placed.items()) > 0
    counts = _voxel_counts(live.map)
    assert len(counts) > 1000
    assert _voxel_counts(deferred.map) == counts
    assert deferred.map.stats()["occupied"] == live.map.stats()["occupied"] > 100
    assert deferred.map.stats()["free"] == live.map.stats()["free"]
    assert deferred.map.frame_ids() == live.map.frame_ids() == sorted(placed)
    for fid in placed:
        np.testing.assert_array_equal(deferred.frame_pose(fid), live.frame_pose(fid))
        np.testing.assert_array_equal(deferred.map.frame_pose(fid), deferred.frame_pose(fid))


def test_an_error_beside_the_final_carving_is_raised_by_finish():
    dive = simulate_dive("pier", duration_s=1.0, seed=3)
    pipe = DivePipeline(dive.rig, PipelineConfig(defer_map=True))

    def fails() -> None:
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        pipe.finish(alongside=fails)
    assert pipe.finish(alongside=lambda: 7) == 7
