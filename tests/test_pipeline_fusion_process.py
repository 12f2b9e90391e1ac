"""Fusion in a child process (``fused_in_process``) gives the same frames, in the same
order, as fusing in this process, and the pipeline places them identically."""

from __future__ import annotations

import functools
import multiprocessing

import numpy as np
import pytest

from mapper.fusion import FusionError, OrthogonalFusion
from mapper.logs import DiveLog, LogError
from mapper.pipeline import (
    DivePipeline,
    FanGeometry,
    FusedPair,
    FusedStream,
    PipelineConfig,
    fused_in_process,
    log_pairs,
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


def _part_fails(log_path: str, rig, n_good: int, failing: int, part):
    """Worker ``failing``'s part raises after ``n_good`` of its pairs; the others read on."""
    for i, pair in enumerate(DiveLog.open(log_path, rig).pairs(part=part)):
        if part[0] == failing and i == n_good:
            raise ValueError(f"bad ping in part {part}")
        yield pair


def _failing_part(log_path: str, rig, n_good: int, failing: int, part):
    return _part_fails(log_path, rig, n_good, failing, part)


def _part_exits(log_path: str, rig, failing: int, part):
    if part[0] == failing:
        import os

        os._exit(3)
    return log_pairs(log_path, rig, part=part)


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
    assert all(p.is_alive() for p in it._procs)  # fusing before the first item is asked for
    assert isinstance(next(it), FusedPair)
    it.close()  # joins or terminates the child; must not hang
    assert not any(p.is_alive() for p in it._procs)
    with pytest.raises(StopIteration):
        next(it)


def test_a_child_that_dies_is_reported(bag_and_rig):
    bag, rig = bag_and_rig
    with pytest.raises(FusionError, match="fusion worker exited"):
        list(fused_in_process(rig, PipelineConfig().fusion, functools.partial(_exit_hard)))


def _exit_hard():
    import os

    os._exit(3)


def test_log_parts_interleave_back_to_every_pair(bag_and_rig):
    bag, rig = bag_and_rig
    log = DiveLog.open(bag, rig)
    every = [p.stamp for p in log.pairs()]
    assert len(every) > 10
    for n in (1, 2, 3):
        parts = [[p.stamp for p in log.pairs(part=(k, n))] for k in range(n)]
        assert [len(p) for p in parts] == [len(every[k::n]) for k in range(n)]
        merged = [parts[i % n][i // n] for i in range(len(every))]
        assert merged == every
    with pytest.raises(LogError, match="part"):
        log.pairs(part=(2, 2))


def test_log_parts_decode_only_their_own_pings(bag_and_rig, monkeypatch):
    bag, rig = bag_and_rig
    log = DiveLog.open(bag, rig)
    n_all = len(list(log.pairs()))
    decoded = []
    real = DiveLog._ping_to_image
    monkeypatch.setattr(
        DiveLog, "_ping_to_image", lambda self, *a: (decoded.append(a[2:]), real(self, *a))[1]
    )
    n_part = len(list(log.pairs(part=(1, 2))))
    assert n_part == n_all // 2
    assert len(decoded) == 2 * n_part  # one horizontal and one vertical ping per pair


def test_two_workers_fuse_exactly_as_this_process_in_order(bag_and_rig):
    bag, rig = bag_and_rig
    pairs = list(DiveLog.open(bag, rig).pairs())
    fusion = OrthogonalFusion(rig)
    got = list(
        fused_in_process(
            rig, fusion.config, functools.partial(log_pairs, str(bag), rig), workers=2, depth=4
        )
    )
    assert [item.stamp for item in got] == [pair.stamp for pair in pairs]
    # an odd count: worker 0 has one more pair, and worker 1's end marker ends the stream
    assert len(got) > 10 and len(got) % 2 == 1
    for item, pair in zip(got, pairs, strict=True):
        ref = fusion.process(pair)
        np.testing.assert_array_equal(item.cloud.points, ref.points)
        np.testing.assert_array_equal(item.cloud.first_return_h, ref.first_return_h)
        np.testing.assert_array_equal(item.cloud.first_return_v, ref.first_return_v)
        np.testing.assert_array_equal(
            item.vertical.bearings, FanGeometry.of(pair.vertical).bearings
        )
        assert item.horizontal.max_range == pair.horizontal.ranges[-1]


def test_an_error_in_the_second_worker_is_raised_at_its_pair(bag_and_rig):
    # worker 1 fails while worker 0 still has pairs to hand over: the merge must deliver
    # every pair before the failing one, then raise (the first worker's failure is the
    # one-worker case, test_an_error_in_the_child_is_raised_in_the_parent)
    bag, rig = bag_and_rig
    failing = 1
    stamps = [p.stamp for p in DiveLog.open(bag, rig).pairs()]
    open_pairs = functools.partial(_failing_part, str(bag), rig, 1, failing)
    it = fused_in_process(rig, PipelineConfig().fusion, open_pairs, workers=2)
    # the failing worker's second pair is pair 2 + failing: every pair before it arrives
    got = [next(it).stamp for _ in range(2 + failing)]
    assert got == stamps[: 2 + failing]
    with pytest.raises(ValueError, match=rf"bad ping in part \({failing}, 2\)"):
        next(it)


def test_a_worker_that_dies_is_reported_and_closing_stops_both(bag_and_rig):
    bag, rig = bag_and_rig
    open_pairs = functools.partial(_part_exits, str(bag), rig, 1)
    it = fused_in_process(rig, PipelineConfig().fusion, open_pairs, workers=2)
    assert isinstance(next(it), FusedPair)  # from worker 0
    with pytest.raises(
        FusionError, match=r"fusion worker 1 of 2 exited unexpectedly \(exit code 3"
    ):
        next(it)
    it = fused_in_process(
        rig, PipelineConfig().fusion, functools.partial(log_pairs, str(bag), rig), workers=2
    )
    assert isinstance(next(it), FusedPair)
    it.close()  # joins or terminates both children; must not hang
    assert not [p for p in multiprocessing.active_children() if p.name.startswith("mapper-fu")]
    with pytest.raises(FusionError, match="workers"):
        next(fused_in_process(rig, PipelineConfig().fusion, _exit_hard, workers=0))


def test_workers_spawned_before_their_job_fuse_the_same_pairs(bag_and_rig):
    # reconstruct spawns the workers before it opens the log (their imports overlap the
    # opening) and hands them the job afterwards: the stream is the one-call stream's
    bag, rig = bag_and_rig
    config = PipelineConfig().fusion
    open_pairs = functools.partial(log_pairs, str(bag), rig)
    stream = FusedStream(workers=2)
    with pytest.raises(FusionError, match=r"call start\(\) first"):
        next(stream)
    got = [p.stamp for p in stream.start(rig, config, open_pairs)]
    want = [p.stamp for p in fused_in_process(rig, config, open_pairs, workers=2)]
    assert got == want and len(got) > 5
    with pytest.raises(FusionError, match="already started"):
        stream.start(rig, config, open_pairs)


def test_a_stream_closed_before_its_job_stops_its_idle_workers():
    stream = FusedStream(workers=2)
    procs = list(stream._procs)
    stream.close()
    assert all(p.exitcode is not None for p in procs)
    with pytest.raises(FusionError, match="closed"):
        stream.start(None, None, None)


_ORPHAN_SCRIPT = """
import functools, pickle, sys, time
from mapper.fusion_process import fused_in_process, log_pairs

if __name__ == "__main__":
    bag, setup = sys.argv[1], sys.argv[2]
    with open(setup, "rb") as f:
        rig, config = pickle.load(f)
    stream = fused_in_process(rig, config, functools.partial(log_pairs, bag, rig), depth=2)
    next(stream)
    print(" ".join(str(p.pid) for p in stream._procs), flush=True)
    time.sleep(600)  # killed here, with full queues and the stream never closed
"""


def test_workers_stop_when_their_parent_is_killed(bag_and_rig, tmp_path):
    import os
    import pickle
    import signal
    import subprocess
    import sys
    import time

    bag, rig = bag_and_rig
    script = tmp_path / "parent.py"
    script.write_text(_ORPHAN_SCRIPT)
    setup = tmp_path / "setup.pkl"
    setup.write_bytes(pickle.dumps((rig, PipelineConfig().fusion)))
    # The parent imports only the fusion runner, as a small driver would: quick to start.
    parent = subprocess.Popen(
        [sys.executable, str(script), str(bag), str(setup)], stdout=subprocess.PIPE, text=True
    )
    try:
        pids = [int(p) for p in parent.stdout.readline().split()]
        assert len(pids) == 1
        time.sleep(1.0)  # the workers fill their queues and block on them
        parent.send_signal(signal.SIGKILL)
        parent.wait(timeout=10)
        deadline = time.monotonic() + 20.0
        alive = pids
        while alive and time.monotonic() < deadline:
            time.sleep(0.2)
            alive = [p for p in pids if _running(p)]
        assert alive == [], "fusion workers outlived their killed parent"
    finally:
        if parent.poll() is None:
            parent.kill()
        for p in pids if "pids" in locals() else []:
            if _running(p):
                os.kill(p, signal.SIGKILL)


def _running(pid: int) -> bool:
    """True while ``pid`` exists and is not a zombie."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ", 1)[1][0] != "Z"
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return False


def test_live_fusion_hands_back_each_pair_in_order_and_survives_its_child(bag_and_rig):
    """Pairs handed over one at a time come back in order, fused as in this process; a
    pair the child cannot fuse, and every pair once the child is gone, comes back unfused
    (the caller fuses it itself) and nothing is lost."""
    import dataclasses
    import threading
    import time

    from mapper.fusion_process import LiveFusion

    bag, rig = bag_and_rig
    pairs = list(DiveLog.open(bag, rig).pairs())[:6]
    fusion = OrthogonalFusion(rig)
    got, done = [], threading.Event()

    def take(pair, result):
        got.append((pair, result))
        if len(got) == len(pairs) + 2:
            done.set()

    live = LiveFusion(rig, fusion.config, take)
    try:
        assert live.wait_ready(120)
        h = pairs[2].horizontal
        swapped = dataclasses.replace(h, ranges=h.ranges + 500.0)  # out of the other's fan
        for p in [*pairs[:3], dataclasses.replace(pairs[2], horizontal=swapped), *pairs[3:5]]:
            live.submit(p)
        deadline = time.monotonic() + 60
        while live.pending() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert live.oldest() == float("inf")
        live._proc.kill()  # the child dies: what comes next is handed back unfused
        live._proc.join()
        live.submit(pairs[5])
        live.submit(pairs[0])
        assert done.wait(10)
    finally:
        live.close()
    results = [r for _, r in got]
    assert [p.stamp for p, _ in got][:3] == [p.stamp for p in pairs[:3]]
    assert results[3] is None and results[6] is None and results[7] is None
    assert live.failed == 3
    for (pair, result), ref in zip([got[i] for i in (0, 1, 2, 4, 5)], pairs[:5], strict=True):
        assert pair is ref
        np.testing.assert_array_equal(result[0].points, fusion.process(ref).points)
        assert result[1] > 0
