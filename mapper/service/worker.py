"""The pipeline in a worker process.

With two cores and the GIL, running fusion + pose graph + map integration in the serving
process makes every planner query wait behind them. :class:`PipelineWorker` runs the one
:class:`~mapper.pipeline.DivePipeline` (the single writer, with the authoritative map) in a
spawned child process at a lower CPU priority. After each batch of writes the serving
process asks it for the voxel blocks changed since the version its replica holds
(:meth:`PipelineWorker.changes`) and applies them to the replica buffers of
:class:`~mapper.service.snapshots.MapStore`; only changed 8^3 blocks cross the pipe, so a
publish costs O(change), not O(map). Saving goes to the worker, whose map also holds the
frames needed to re-place them after a resume.
"""

from __future__ import annotations

import dataclasses
import logging
import multiprocessing as mp
import os
import threading
from pathlib import Path
from typing import Any

import numpy as np

from mapper.errors import MapperError
from mapper.service.limits import ServiceError

log = logging.getLogger("mapper.service")


class WorkerError(MapperError):
    """The pipeline worker process failed or died."""


class RemoteRejection(MapperError, ValueError):
    """The worker refused a message (its MapperError/ValueError, re-raised here)."""


class RemoteFailure(MapperError):
    """An unexpected exception in the worker (a bug); the message says which."""


# ------------------------------------------------------------------------------ child side
def _worker_main(
    conn,
    rig,
    pipeline_config,
    map_path,
    niceness: int = 0,
    env=None,
    frame_clouds=False,
    idle: bool = False,
) -> None:
    import warnings

    for key, value in (env or {}).items():  # before any library reads it
        if value is None:
            os.environ.pop(key, None)
        else:
            os.environ[key] = str(value)

    if niceness:
        # Planner queries come first: when CPU is short the pipeline, not the server, waits.
        try:
            os.nice(niceness)
        except OSError:
            pass
    if idle and not _schedule_idle():
        log.info("no SCHED_IDLE here: the pipeline worker runs niced only")

    from mapper.pipeline import DivePipeline
    from mapper.voxel import OccupancyMap

    warnings.simplefilter("ignore")  # navigation warnings would flood the server's log

    from mapper.service.snapshots import map_changes

    generation = 0

    def make(path):
        nonlocal generation
        generation += 1
        m = OccupancyMap.load(path) if path else None
        return DivePipeline(rig, pipeline_config, occupancy_map=m)

    try:
        p = make(map_path)
    except Exception as e:
        conn.send((False, (type(e).__name__, str(e), isinstance(e, ValueError))))
        return
    from mapper.fusion_process import warm_up

    # Before "ready": the first ingested pair must not wait for the kernels to load (or,
    # on the first run after an install, to compile: 20-60 s) past its client's deadline.
    warm_up(p.fusion, rig)
    conn.send((True, "ready"))
    while True:
        try:
            op, args = conn.recv()
        except (EOFError, OSError):
            return
        try:
            if op == "stop":
                conn.send((True, None))
                return
            if op in ("add_pair", "preview_pair"):
                value = getattr(p, op)(*args)
                if not frame_clouds:
                    value = value and dataclasses.replace(value, cloud=None)
            elif op == "add_cloud":
                value = p.add_cloud(*args)
                value = value and dataclasses.replace(value, cloud=None)
            elif op == "add_nav":
                value = p.add_nav(*args)
            elif op == "finish":
                value = p.finish(exact=bool(args and args[0]))
            elif op == "clear_box":
                value = p.map.clear_box(*args)
            elif op == "clear_sphere":
                value = p.map.clear_sphere(*args)
            elif op == "reset":
                value = p.map.reset()
            elif op == "changes":
                value = map_changes(p.map, args[0], generation)
            elif op == "save":
                p.map.save(*args)
                value = int(p.map.version)
            elif op == "load":
                before = int(p.map.version)
                p = make(*args)
                value = p.map.continue_after(before)  # versions never go back
            elif op == "continue_after":
                value = p.map.continue_after(*args)
            else:
                raise ValueError(f"unknown worker op {op!r}")
            conn.send((True, value))
        except Exception as e:
            conn.send((False, (type(e).__name__, str(e), isinstance(e, ValueError))))


def _schedule_idle() -> bool:
    """Put this process under Linux's ``SCHED_IDLE`` policy; False where there is none.

    Niceness only weights the CPU shares: a niced worker in the middle of its time slice
    still keeps a woken query thread waiting for the core. A ``SCHED_IDLE`` task is
    preempted as soon as any normal task wakes, so the pipeline runs on what the server and
    the planners leave (benchmarks/service_load.py, medians of 3 runs: stream p99 while
    ingesting 4.62 ms niced only, 2.66 ms idle too), and unprivileged processes may lower themselves to it. The price: if
    queries ever keep every core busy, the map falls behind ingest (the acks say so), where
    niceness alone would still give the pipeline a small share (``--no-pipeline-idle``)."""
    if not hasattr(os, "SCHED_IDLE"):
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    except OSError:
        return False
    return True


# ----------------------------------------------------------------------------- parent side
class _RemoteMap:
    """The worker's live map as the MapStore jobs see it (``p.map.clear_box`` ...)."""

    def __init__(self, worker: PipelineWorker) -> None:
        self._w = worker

    def clear_box(self, box_min, box_max):
        return self._w.call("clear_box", np.asarray(box_min, float), np.asarray(box_max, float))

    def clear_sphere(self, center, radius):
        return self._w.call("clear_sphere", np.asarray(center, float), float(radius))

    def reset(self):
        return self._w.call("reset")

    def save(self, path):
        return self._w.call("save", str(path))


class PipelineWorker:
    """A DivePipeline in a child process; call only from the MapStore writer thread."""

    def __init__(
        self,
        rig: Any,
        pipeline_config: Any = None,
        map_path: str | Path | None = None,
        niceness: int = 19,
        env: dict | None = None,
        frame_clouds: bool = False,
        idle: bool = True,
    ):
        """``env``: environment changes for the child (value None: unset), applied before
        it imports the pipeline. ``frame_clouds``: frame results keep their fused cloud.
        ``idle``: the child runs under ``SCHED_IDLE`` where the OS has it (Linux), beside
        its ``niceness``."""
        # The worker's answers unpickle to pipeline types (frame results ...): import their
        # modules now, before serving, not on the first ingest message (an import holds the
        # GIL for seconds and would stall every planner query meanwhile).
        import mapper.pipeline  # noqa: F401

        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(
            target=_worker_main,
            args=(
                child,
                rig,
                pipeline_config,
                str(map_path) if map_path else None,
                niceness,
                dict(env or {}),
                frame_clouds,
                idle,
            ),
            name="mapper-pipeline",
            daemon=True,
        )
        self._proc.start()
        child.close()
        self._lock = threading.Lock()
        self.frames = 0
        self._recv_ready()
        self.map = _RemoteMap(self)

    def _recv_ready(self) -> None:
        if not self._conn.poll(300):
            raise WorkerError("pipeline worker did not start within 300 s")
        ok, value = self._conn.recv()
        if not ok:
            name, msg, _ = value
            self._proc.join(5)
            raise ServiceError(f"pipeline worker failed to start: {name}: {msg}")

    def call(self, op: str, *args):
        with self._lock:
            try:
                self._conn.send((op, args))
                ok, value = self._conn.recv()
            except (EOFError, OSError, BrokenPipeError) as e:
                raise WorkerError(
                    f"pipeline worker died (exit code {self._proc.exitcode}): {e}"
                ) from None
        if ok:
            return value
        name, msg, is_value = value
        raise (RemoteRejection if is_value else RemoteFailure)(f"{name}: {msg}")

    @property
    def pid(self) -> int | None:
        """The worker process's id."""
        return self._proc.pid

    @property
    def alive(self) -> bool:
        """Whether the worker process is running."""
        return self._proc.is_alive()

    # the DivePipeline surface used by the server's jobs
    def add_pair(self, pair, fused=None):
        return self.call("add_pair", pair, fused)

    def preview_pair(self, pair, fused, imu_ahead=()):
        return self.call("preview_pair", pair, fused, tuple(imu_ahead))

    def add_cloud(self, stamp, points_body, T_map_body=None):
        return self.call("add_cloud", stamp, points_body, T_map_body)

    def add_nav(self, sample):
        return self.call("add_nav", sample)

    def finish(self, exact: bool = False) -> None:
        self.call("finish", exact)

    def changes(self, since: int) -> dict:
        """Blocks changed after ``since`` in the worker's map (see ``map_changes``)."""
        ch = self.call("changes", int(since))
        self.frames = int(ch["frames"])
        return ch

    @property
    def frames_integrated(self) -> int:
        return self.frames

    def load(self, path: str | Path) -> None:
        self.call("load", str(path))

    def continue_after(self, version: int) -> int:
        """Give the worker's map a version above ``version`` (see
        ``OccupancyMap.continue_after``); returns the new version."""
        return int(self.call("continue_after", int(version)))

    def close(self, timeout: float = 30.0) -> None:
        if self._proc.is_alive():
            try:
                self.call("stop")
            except MapperError:
                pass
            self._proc.join(timeout)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(5)
