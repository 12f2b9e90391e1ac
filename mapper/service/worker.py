"""The pipeline in a worker process, and the query replica it ships deltas to.

With two cores and the GIL, running fusion + pose graph + map integration in the serving
process makes every planner query wait behind them. :class:`PipelineWorker` runs the one
:class:`~mapper.pipeline.DivePipeline` (the single writer, with the authoritative map) in a
spawned child process. After each batch of writes the serving process asks for the voxel
blocks changed since the version it holds and applies them to its mirror of the voxel store;
readers get an immutable clone of that mirror (:meth:`PipelineWorker.replica`). Only changed
8^3 blocks cross the pipe, so a publish costs O(change), not O(map).

The replica answers every query (occupancy, probability, distance, grid, raycast, changes,
export, stats); saving goes to the worker, whose map also holds the frames needed to re-place
them after a resume.

The replica is assembled from :mod:`mapper.voxel` internals (``VoxelStore`` block arrays and
the map's version fields), the same ones ``OccupancyMap.snapshot`` and the map file use; the
voxel package should grow a public ``export_changes(since)`` / ``apply_changes`` pair so that
this module can drop them.
"""

from __future__ import annotations

import dataclasses
import logging
import multiprocessing as mp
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
def _changes(m, since: int) -> dict:
    store = m._store
    buf, keys = store.active()
    stamps = store.stamps_view()[buf, 0]
    changed = stamps > since
    return {
        "version": int(m.version),
        "reset_version": int(m._reset_version),
        "frames": len(m.frame_ids()),
        "keys": keys[changed].copy(),
        "counts": store.counts_view()[buf[changed]].copy(),
        "stamps": stamps[changed].copy(),
        "dropped": int(m._dropped),
        "config": m.config,
    }


def _worker_main(conn, rig, pipeline_config, map_path, niceness: int = 0) -> None:
    import os
    import warnings

    if niceness:
        # Planner queries come first: when CPU is short the pipeline, not the server, waits.
        try:
            os.nice(niceness)
        except OSError:
            pass

    from mapper.pipeline import DivePipeline
    from mapper.voxel import OccupancyMap

    warnings.simplefilter("ignore")  # navigation warnings would flood the server's log

    def make(path):
        m = OccupancyMap.load(path) if path else None
        return DivePipeline(rig, pipeline_config, occupancy_map=m)

    try:
        p = make(map_path)
    except Exception as e:
        conn.send((False, (type(e).__name__, str(e), isinstance(e, ValueError))))
        return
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
            if op == "add_pair":
                value = dataclasses.replace(p.add_pair(*args), cloud=None)
            elif op == "add_cloud":
                value = dataclasses.replace(p.add_cloud(*args), cloud=None)
            elif op == "add_nav":
                value = p.add_nav(*args)
            elif op == "clear_box":
                value = p.map.clear_box(*args)
            elif op == "clear_sphere":
                value = p.map.clear_sphere(*args)
            elif op == "reset":
                value = p.map.reset()
            elif op == "changes":
                value = _changes(p.map, *args)
            elif op == "save":
                p.map.save(*args)
                value = int(p.map.version)
            elif op == "load":
                p = make(*args)
                value = int(p.map.version)
            else:
                raise ValueError(f"unknown worker op {op!r}")
            conn.send((True, value))
        except Exception as e:
            conn.send((False, (type(e).__name__, str(e), isinstance(e, ValueError))))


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

    @property
    def version(self) -> int:
        return self._w.version


class PipelineWorker:
    """A DivePipeline in a child process; call only from the MapStore writer thread."""

    def __init__(
        self,
        rig: Any,
        pipeline_config: Any = None,
        map_path: str | Path | None = None,
        niceness: int = 10,
    ):
        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(
            target=_worker_main,
            args=(child, rig, pipeline_config, str(map_path) if map_path else None, niceness),
            name="mapper-pipeline",
            daemon=True,
        )
        self._proc.start()
        child.close()
        self._lock = threading.Lock()
        self._mirror = None
        self._mirror_reset = -1
        self.version = 0
        self.frames = 0
        self._config = None
        self._dropped = 0
        self._recv_ready()
        self.map = _RemoteMap(self)
        self.sync()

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

    # the DivePipeline surface used by the server's jobs
    def add_pair(self, pair):
        return self.call("add_pair", pair)

    def add_cloud(self, stamp, points_body, T_map_body=None):
        return self.call("add_cloud", stamp, points_body, T_map_body)

    def add_nav(self, sample):
        return self.call("add_nav", sample)

    @property
    def frames_integrated(self) -> int:
        return self.frames

    def load(self, path: str | Path) -> None:
        self.call("load", str(path))
        self._mirror = None  # the next sync is a full one
        self.sync()

    def sync(self) -> None:
        """Pull the blocks changed since the mirror's version into the mirror."""
        from mapper.voxel.store import VoxelStore

        since = self.version if self._mirror is not None else 0
        ch = self.call("changes", since)
        full = self._mirror is None or ch["reset_version"] != self._mirror_reset
        if full and since:
            ch = self.call("changes", 0)
        if full:
            self._mirror = VoxelStore(capacity=max(4096, 2 * len(ch["keys"])))
            self._mirror_reset = ch["reset_version"]
        if len(ch["keys"]):
            buf = self._mirror.ensure(ch["keys"])
            self._mirror.counts_view()[buf] = ch["counts"]
            self._mirror.stamps_view()[buf, 0] = ch["stamps"]
        self.version = ch["version"]
        self.frames = ch["frames"]
        self._config = ch["config"]
        self._dropped = ch["dropped"]

    def replica(self):
        """An immutable OccupancyMap over a clone of the mirror, for readers."""
        from mapper.voxel import OccupancyMap
        from mapper.voxel.store import VoxelStore

        self.sync()
        m = OccupancyMap(self._config)
        if self._mirror.n_blocks():
            m._store = self._mirror.clone()
        else:
            m._store = VoxelStore()
        m._version = self.version
        m._reset_version = self._mirror_reset
        m._dropped = self._dropped
        return m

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
