"""Processes that have a core each run their BLAS and OpenMP libraries on one thread."""

from __future__ import annotations

import functools

import numpy as np
import pytest
from threadpoolctl import threadpool_info

from mapper.fusion import FusionError
from mapper.library_threads import one_thread_each
from mapper.observer import DiveObserver
from mapper.pipeline import PipelineConfig, fused_in_process
from mapper.reconstruct import reconstruct
from mapper.rig import default_rig
from mapper.sim.dive import simulate_dive
from mapper.sim.record import write_dive
from mapper.voxel.rebuild_pool import worker_pool


def _thread_counts() -> dict[str, int]:
    return {f"{p['internal_api']}:{p['filepath']}": p["num_threads"] for p in threadpool_info()}


def _report_threads(part=None):
    """``open_pairs`` for a fusion worker: reports the worker's thread counts (an error
    is the one thing a worker hands back before its first pair)."""
    raise FusionError(f"threads {sorted(set(_thread_counts().values()))}")


def test_one_thread_each_limits_and_restores_this_process():
    np.dot(np.ones((64, 64)), np.ones((64, 64)))  # BLAS loaded
    before = _thread_counts()
    assert before  # NumPy's OpenBLAS at least
    with one_thread_each():
        assert set(_thread_counts().values()) == {1}
    assert _thread_counts() == before


def test_fusion_workers_run_their_libraries_on_one_thread():
    rig = default_rig()
    with pytest.raises(FusionError, match=r"threads \[1\]"):
        next(fused_in_process(rig, PipelineConfig().fusion, functools.partial(_report_threads)))


def test_rebuild_workers_run_their_libraries_on_one_thread():
    with worker_pool(1) as pool:
        counts = pool.submit(_thread_counts).result(timeout=120)
    assert counts and set(counts.values()) == {1}


class _ThreadsSeen(DiveObserver):
    def __init__(self) -> None:
        self.seen: set[int] = set()

    def frame(self, result, pipeline) -> None:
        self.seen |= set(_thread_counts().values())


def test_a_reconstruction_runs_its_libraries_on_one_thread_and_gives_them_back(tmp_path):
    bag = tmp_path / "pier.bag"
    write_dive(simulate_dive("pier", duration_s=2.0, seed=3), bag)
    np.dot(np.ones((64, 64)), np.ones((64, 64)))
    before = _thread_counts()
    observer = _ThreadsSeen()
    reconstruct(bag, tmp_path / "out", progress=False, observer=observer)
    assert observer.seen == {1}
    assert _thread_counts() == before
