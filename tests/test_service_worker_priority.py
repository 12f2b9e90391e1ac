"""The pipeline worker yields the CPU to the serving process: niced, and on Linux under
SCHED_IDLE, so that a woken query thread never waits for the worker's time slice."""

from __future__ import annotations

import os

import pytest
from service_helpers import imu_at

from mapper.rig import default_rig
from mapper.service.worker import PipelineWorker


@pytest.mark.skipif(not hasattr(os, "SCHED_IDLE"), reason="SCHED_IDLE is Linux's")
def test_the_pipeline_worker_runs_idle_and_niced_and_still_works():
    w = PipelineWorker(default_rig(), niceness=19, idle=True)
    try:
        assert os.sched_getscheduler(w.pid) == os.SCHED_IDLE
        assert os.getpriority(os.PRIO_PROCESS, w.pid) == min(19, os.nice(0) + 19)
        assert w.add_nav(imu_at(1.0)) is None  # the pipeline answers at that priority
        assert w.changes(0)["frames"] == 0
    finally:
        w.close()
    plain = PipelineWorker(default_rig(), niceness=0, idle=False)
    try:
        assert os.sched_getscheduler(plain.pid) == os.sched_getscheduler(0)
    finally:
        plain.close()
