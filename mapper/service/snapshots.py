"""The server's map: one writer, many readers, consistent snapshots, periodic persistence.

:class:`MapStore` owns the one :class:`~mapper.pipeline.DivePipeline` (and through it the live
:class:`~mapper.voxel.OccupancyMap`). Every mutation runs on a single writer thread, in
submission order. After a batch of mutations the writer takes ``map.snapshot()`` (a consistent
copy) and publishes it as an immutable :class:`MapView`; readers only ever touch the latest
published view, so a query sees exactly one map version and never a half-integrated frame.
Swapping the view is one reference assignment.

The pipeline is either a :class:`~mapper.pipeline.DivePipeline` in this process or a
:class:`~mapper.service.worker.PipelineWorker` (the same pipeline in a child process, with a
delta-fed replica for readers); the store treats both alike.

Crash safety: every ``snapshot_interval`` seconds, when the version changed, the writer saves
the live map to ``snapshot_path`` (the map's ``save`` is atomic and checksummed) plus a small
JSON sidecar with the pipeline counters. A ``kill -9`` therefore loses at most one interval
(plus the time of a save in progress); ``stop()`` drains the writer and saves a final
snapshot.
"""

from __future__ import annotations

import json
import logging
import os
import queue
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mapper.service.limits import ServiceError
from mapper.service.startup import keep_previous

log = logging.getLogger("mapper.service")


@dataclass(frozen=True)
class MapView:
    """One published, read-only map version with the pipeline counters at that version."""

    map: Any  # an OccupancyMap snapshot; never mutated after publication
    version: int
    epoch: int  # increases when the map object is replaced (load); deltas do not cross it
    frames_integrated: int
    keyframes: int
    last_update_stamp: float
    stats: dict = field(default_factory=dict)  # the snapshot's ``stats()``
    buffer: Any = None  # the replica buffer this view reads (see MapStore.reading)
    published_at: float = field(default_factory=time.monotonic)


def _meta_path(path: Path) -> Path:
    return path.with_name(path.name + ".meta.json")


def read_meta(path: Path) -> dict:
    p = _meta_path(Path(path))
    if not p.exists():
        return {}
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError):
        log.warning("ignoring unreadable snapshot metadata %s", p)
        return {}


def _write_meta(path: Path, meta: dict) -> None:
    p = _meta_path(path)
    tmp = p.with_name(p.name + ".tmp")
    with open(tmp, "w") as f:
        json.dump(meta, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, p)


def map_changes(m: Any, since: int, generation: int = 0) -> dict:
    """The voxel blocks of map ``m`` changed after version ``since`` with the map's version
    fields: what a replica needs to catch up. (Uses the block arrays of ``mapper.voxel``'s
    store, as ``OccupancyMap.snapshot`` and the map file do.)"""
    from mapper.voxel.queries import states_of

    store = m._store
    buf, keys = store.active()
    stamps = store.stamps_view()[buf, 0]
    changed = stamps > since
    counts = store.counts_view()[buf[changed]]
    return {
        "generation": int(generation),
        "version": int(m.version),
        "reset_version": int(m._reset_version),
        "frames": len(m.frame_ids()),
        "keys": keys[changed].copy(),
        "counts": counts,
        "states": states_of(counts.transpose(0, 2, 1), m.config),
        "stamps": stamps[changed].copy(),
        "dropped": int(m._dropped),
        "config": m.config,
    }


class _Buffer:
    """One replica voxel store; mutated only by the writer while no reader holds it."""

    def __init__(self) -> None:
        self.store = None
        self.version = -1
        self.reset_version = -1
        self.generation = -1
        self.readers = 0
        self.states = None  # (capacity, 512) int8 voxel states by store buffer index
        self.n_occupied = None  # (capacity,) occupied voxels per block
        self.n_free = None  # (capacity,) free voxels per block


_STOP = object()
_ORIGIN = np.zeros((1, 3))
#: Blocks (8^3 voxels, 4 KiB of counts each) applied to a replica between two GIL releases.
_APPLY_CHUNK = 256


class MapStore:
    """Single-writer owner of the pipeline and publisher of consistent map views."""

    def __init__(
        self,
        pipeline_factory: Callable[[Path | None], Any],
        map_path: str | Path | None = None,
        *,
        snapshot_path: str | Path | None = None,
        snapshot_interval: float = 10.0,
        publish_interval: float = 0.0,
    ) -> None:
        """``pipeline_factory(map_file_or_None)`` makes the pipeline (DivePipeline or
        PipelineWorker) on a new map or on a saved one."""
        if snapshot_interval <= 0:
            raise ServiceError(f"snapshot_interval: must be > 0 s, got {snapshot_interval}")
        self._factory = pipeline_factory
        self._pipeline = pipeline_factory(Path(map_path) if map_path else None)
        self._restore_counters(read_meta(Path(map_path)) if map_path else {})
        self._epoch = 0
        self.snapshot_path = Path(snapshot_path) if snapshot_path else None
        self.snapshot_interval = float(snapshot_interval)
        self.publish_interval = float(publish_interval)
        self.warm_distance = True
        #: Save (fsynced) after every batch of writes, before its acks: an acknowledged
        #: frame then survives a crash (``mapper serve --durable``; costs a save per batch).
        self.durable = False
        #: a :class:`~mapper.service.timing.StageTimer` (diagnosis) or None
        self.timer = None
        #: Called with each integrated frame's result on the writer thread, and the pipeline
        #: when it runs in this process (so the live view shows the graph's track, dead
        #: reckoning and loop closures; it must return at once and never raise).
        self.frame_observer: Callable[[Any, Any], None] | None = None
        self._jobs: queue.Queue = queue.Queue()
        self._changed = threading.Condition()
        self._readers = threading.Condition()
        self._buffers = [_Buffer(), _Buffer()]
        self._current = 1
        self._saved_version: tuple[int, int] | None = None
        self._stopping = threading.Event()
        self._view = self._make_view()
        self._writer = threading.Thread(target=self._writer_loop, name="map-writer", daemon=True)
        self._saver = threading.Thread(target=self._saver_loop, name="map-saver", daemon=True)
        self._started = False

    def _restore_counters(self, c: dict) -> None:
        self._keyframes = int(c.get("keyframes", 0))
        self._keyframe_ids: set[int] = set()
        self._last_stamp = float(c.get("last_update_stamp", 0.0))

    # -- readers -------------------------------------------------------------------------
    @property
    def view(self) -> MapView:
        """The latest published view (consistent; safe from any thread)."""
        return self._view

    @contextmanager
    def reading(self):
        """``with store.reading() as view``: the latest view, pinned (its replica buffer is
        not reused by the writer until every reader of it has left)."""
        with self._readers:
            view = self._view
            if view.buffer is not None:
                view.buffer.readers += 1
        try:
            yield view
        finally:
            if view.buffer is not None:
                with self._readers:
                    view.buffer.readers -= 1
                    if view.buffer.readers == 0:
                        self._readers.notify_all()

    @property
    def pending(self) -> int:
        return self._jobs.qsize()

    @property
    def stopping(self) -> bool:
        return self._stopping.is_set()

    def wait_for_change(self, version: int, epoch: int, timeout: float) -> MapView:
        """Block until the published view differs from (version, epoch) or timeout."""
        with self._changed:
            self._changed.wait_for(
                lambda: (
                    self._view.version != version
                    or self._view.epoch != epoch
                    or self._stopping.is_set()
                ),
                timeout=timeout,
            )
            return self._view

    # -- writer ----------------------------------------------------------------------------
    def start(self) -> None:
        if not self._started:
            self._started = True
            self._writer.start()
            if self.snapshot_path is not None:
                self._saver.start()

    def submit(self, fn: Callable[[Any], Any], mutates: bool = True) -> Future:
        """Run ``fn(pipeline)`` on the writer thread; the future resolves after the result is
        published (so a caller that saw the future finish sees its effect in queries)."""
        fut: Future = Future()
        if self._stopping.is_set():
            fut.set_exception(ServiceError("server is shutting down"))
            return fut
        self._jobs.put((fn, mutates, fut))
        return fut

    def _writer_loop(self) -> None:
        # Jobs run as soon as they arrive; their results are held until the next publish,
        # which happens at most every ``publish_interval`` s (each publish builds the
        # readers' caches, so under a heavy stream it is coalesced over many frames).
        held: list = []
        dirty = False
        last_publish = 0.0
        while True:
            timeout = None
            if held:
                timeout = max(0.0, last_publish + self.publish_interval - time.monotonic())
            try:
                item = self._jobs.get(timeout=timeout)
            except queue.Empty:
                item = None
            batch = []
            if item is not None and item is not _STOP:
                batch.append(item)
                while len(batch) < 1024:
                    try:
                        nxt = self._jobs.get_nowait()
                    except queue.Empty:
                        break
                    if nxt is _STOP:
                        item = _STOP
                        break
                    batch.append(nxt)
            timer = self.timer
            for fn, mutates, fut in batch:
                if not fut.set_running_or_notify_cancel():
                    continue  # withdrawn by its caller (deadline passed) before it ran
                t0 = time.monotonic()
                try:
                    held.append((fut, True, fn(self._pipeline)))
                except Exception as e:  # a bad message must not kill the writer
                    held.append((fut, False, e))
                dirty |= mutates
                if timer is not None:
                    timer.event("job", t0, time.monotonic())
            due = time.monotonic() >= last_publish + self.publish_interval
            if held and (due or not dirty or item is _STOP):
                if dirty:
                    try:
                        self._publish()
                    except Exception:
                        log.exception("publishing a map snapshot failed")
                    last_publish = time.monotonic()
                    if self.durable and self.snapshot_path is not None:
                        self._save_durably(held)
                for fut, ok, value in held:
                    if ok:
                        fut.set_result(value)
                    else:
                        fut.set_exception(value)
                held, dirty = [], False
            if item is _STOP:
                return

    def _save_durably(self, held: list) -> None:
        """Durable mode: the snapshot holds the batch before anyone is told it is in; if
        the save fails, the batch's writes are reported as not durable (refused)."""
        try:
            self.save_job(self.snapshot_path)(self._pipeline)
            self._saved_version = (self._view.epoch, self._view.version)
        except Exception as e:
            log.exception("durable snapshot to %s failed", self.snapshot_path)
            err = ServiceError(f"integrated but not saved (durable mode): {e}")
            held[:] = [(fut, False, err) if ok else (fut, ok, v) for fut, ok, v in held]

    def _changes(self, since: int) -> dict:
        p = self._pipeline
        if hasattr(p, "changes"):  # a PipelineWorker
            return p.changes(since)
        return map_changes(p.map, since, self._epoch)

    def _next_buffer(self) -> _Buffer:
        """The buffer not published last, once its readers have left (a reader pinned for
        over a second gets the old store to itself and the writer starts a fresh one)."""
        i = 1 - self._current
        with self._readers:
            if not self._readers.wait_for(lambda: self._buffers[i].readers == 0, timeout=1.0):
                self._buffers[i] = _Buffer()
        self._current = i
        return self._buffers[i]

    def _make_view(self) -> MapView:
        """Bring the next replica buffer up to the live map and wrap it as a read-only map.

        Two buffers alternate: while readers use the published one, the writer applies to
        the other only the blocks changed since that buffer's version (O(change), no copy of
        the whole map: an Open3D hash-map clone holds the GIL for ~90 ms at 16 MB)."""
        from mapper.voxel import OccupancyMap
        from mapper.voxel.config import FREE, OCCUPIED
        from mapper.voxel.queries import states_of
        from mapper.voxel.store import VoxelStore

        timer = self.timer
        t0 = time.monotonic()
        b = self._next_buffer()
        t1 = time.monotonic()
        ch = self._changes(max(b.version, 0))
        t2 = time.monotonic()
        if (
            b.store is None
            or ch["generation"] != b.generation
            or ch["reset_version"] != b.reset_version
            or ch["version"] < b.version
        ):
            if b.version > 0:
                ch = self._changes(0)
            b.store = VoxelStore(capacity=max(4096, 2 * len(ch["keys"])))
            b.states = None
        cfg = ch["config"]
        states = ch.get("states")  # computed by the worker (it has the CPU time to spare)
        if states is None and len(ch["keys"]):
            states = states_of(ch["counts"].transpose(0, 2, 1), cfg)
        buf = np.zeros(0, np.int64)
        if len(ch["keys"]):
            buf = b.store.ensure(ch["keys"])
            counts, stamps = b.store.counts_view(), b.store.stamps_view()
            for s in range(0, len(buf), _APPLY_CHUNK):
                sl = slice(s, s + _APPLY_CHUNK)
                counts[buf[sl]] = ch["counts"][sl]
                stamps[buf[sl], 0] = ch["stamps"][sl]
                time.sleep(0)  # let waiting query threads take the GIL between chunks
        t3 = time.monotonic()
        # Voxel states (and per-block occupied/free counts for the stats) are kept per
        # buffer and replaced only for the changed blocks.
        counts = b.store.counts_view()
        if b.states is None or b.states.shape[0] != counts.shape[0]:  # new or rehashed
            active, _ = b.store.active()
            b.states = np.full((counts.shape[0], counts.shape[2]), -1, np.int8)
            b.n_occupied = np.zeros(counts.shape[0], np.int64)
            b.n_free = np.zeros(counts.shape[0], np.int64)
            for s in range(0, len(active), _APPLY_CHUNK):
                a = active[s : s + _APPLY_CHUNK]
                st = states_of(counts[a].transpose(0, 2, 1), cfg)
                b.states[a] = st
                b.n_occupied[a] = (st == OCCUPIED).sum(axis=1)
                b.n_free[a] = (st == FREE).sum(axis=1)
                time.sleep(0)
        elif len(buf):
            b.states[buf] = states
            b.n_occupied[buf] = (states == OCCUPIED).sum(axis=1)
            b.n_free[buf] = (states == FREE).sum(axis=1)
        b.version, b.reset_version, b.generation = (
            ch["version"],
            ch["reset_version"],
            ch["generation"],
        )
        snap = OccupancyMap(cfg)
        snap._store = b.store
        snap._version = ch["version"]
        snap._reset_version = ch["reset_version"]
        snap._dropped = ch["dropped"]
        active, keys = b.store.active()
        snap._cache["states"] = (snap._version, (keys.copy(), b.states[active]))
        frames = int(ch["frames"])
        t4 = time.monotonic()
        # Build the snapshot's lazy caches (voxel states, the distance index) here, on the
        # writer thread, so that no reader pays for them on its first query.
        n_occ, n_free = int(b.n_occupied[active].sum()), int(b.n_free[active].sum())
        stats = {
            "voxels": n_occ + n_free,
            "occupied": n_occ,
            "free": n_free,
            "blocks": len(active),
            "frames": frames,
            "store_bytes": b.store.nbytes(),
            "dropped_points": int(ch["dropped"]),
            "version": int(ch["version"]),
            "resolution": cfg.resolution,
        }
        time.sleep(0)
        occ = snap.occupied_points()
        if len(occ):
            half = 0.5 * float(snap.config.resolution)
            stats["bounds_min"] = (occ.min(axis=0) - half).tolist()
            stats["bounds_max"] = (occ.max(axis=0) + half).tolist()
        time.sleep(0)
        t5 = time.monotonic()
        if self.warm_distance:
            snap.distance(_ORIGIN, max_distance=1.0)
        if timer is not None:
            t6 = time.monotonic()
            for name, a, z in (
                ("pub.wait_buffer", t0, t1),
                ("pub.changes", t1, t2),
                ("pub.apply", t2, t3),
                ("pub.states", t3, t4),
                ("pub.stats", t4, t5),
                ("pub.warm", t5, t6),
            ):
                timer.event(name, a, z)
        return MapView(
            map=snap,
            version=int(snap.version),
            epoch=self._epoch,
            frames_integrated=frames,
            keyframes=max(self._keyframes, len(self._keyframe_ids)),
            last_update_stamp=self._last_stamp,
            stats=stats,
            buffer=b,
        )

    def _publish(self) -> None:
        t0 = time.monotonic()
        view = self._make_view()
        if self.timer is not None:
            self.timer.event("publish", t0, time.monotonic())
        with self._readers:
            self._view = view
        with self._changed:
            self._changed.notify_all()

    # called on the writer thread by the server's jobs
    def note_preview(self, result: Any) -> None:
        """A frame carved ahead of its navigation (``preview_pair``): queryable now, so the
        last update stamp moves; the frame observer hears of it once it is placed."""
        self._last_stamp = max(self._last_stamp, float(result.stamp))

    def note_frame(self, result: Any) -> None:
        self._last_stamp = max(self._last_stamp, float(result.stamp))
        kid = getattr(result, "keyframe_id", None)
        if kid is not None and int(kid) >= 0:
            self._keyframe_ids.add(int(kid))
        if self.frame_observer is not None:
            in_process = hasattr(self._pipeline, "navigator")  # not a worker's proxy
            self.frame_observer(result, self._pipeline if in_process else None)

    def replace_map(self, path: str | Path) -> None:
        """Writer-thread only: restart the pipeline on the saved map ``path`` (Load)."""
        path = Path(path)
        if hasattr(self._pipeline, "load"):
            self._pipeline.load(path)
        else:
            before = int(self._pipeline.map.version)
            self._pipeline = self._factory(path)
            self._pipeline.map.continue_after(before)  # versions never go back
        self._restore_counters(read_meta(path))
        self._epoch += 1

    @property
    def pipeline_alive(self) -> bool:
        """False once a pipeline worker process has died (an in-process one never does)."""
        return bool(getattr(self._pipeline, "alive", True))

    def restart_pipeline(self) -> Path | None:
        """Writer-thread only: replace a dead pipeline by a new one on the newest snapshot
        that loads (else an empty map); returns the snapshot used. What was integrated after
        that snapshot is lost, as after a crash of the whole server; the map version goes
        on above the last one served."""
        from mapper.errors import MapperError
        from mapper.service.startup import snapshot_candidates

        close = getattr(self._pipeline, "close", None)
        if close is not None:
            close(timeout=1.0)
        # The snapshot (or the empty map) is older than what was published: without this
        # its version would be reused for a different map (a planner cache keyed by
        # version would be misled), as once after Load.
        served = int(self._view.version)
        paths = snapshot_candidates(self.snapshot_path) if self.snapshot_path else []
        for path in [*paths, None]:
            try:
                self._pipeline = self._factory(path)
            except MapperError as e:
                log.warning("restart: snapshot %s does not load (%s)", path, e)
                continue
            if hasattr(self._pipeline, "continue_after"):  # a PipelineWorker
                self._pipeline.continue_after(served)
            else:
                self._pipeline.map.continue_after(served)
            self._restore_counters(read_meta(path) if path else {})
            self._epoch += 1
            self._buffers = [_Buffer(), _Buffer()]  # the replicas start over on the new map
            return path
        raise ServiceError("restart: the pipeline could not be started")

    # -- persistence -----------------------------------------------------------------------
    def save_job(self, path: Path):
        """A writer job that saves the live map and its counters to ``path``."""

        def job(p):
            if path == self.snapshot_path:
                # the snapshot it replaces stays as .prev, the fallback if this one is lost
                keep_previous(path)
            saved = p.map.save(path)  # a PipelineWorker returns the version it saved
            frames = int(p.frames_integrated) if hasattr(p, "changes") else len(p.map.frame_ids())
            meta = {
                "frames_integrated": frames,
                "keyframes": max(self._keyframes, len(self._keyframe_ids)),
                "last_update_stamp": self._last_stamp,
                "version": int(saved) if isinstance(saved, int) else int(p.map.version),
                "saved_at_unix": time.time(),
            }
            _write_meta(path, meta)
            return meta

        return job

    def save(self, path: str | Path, timeout: float | None = None) -> dict:
        """Save the live map (all integrated writes so far) atomically to ``path``."""
        return self.submit(self.save_job(Path(path)), mutates=False).result(timeout=timeout)

    def _saver_loop(self) -> None:
        # a fixed cadence: a save starts every interval, however long the previous one took
        next_t = time.monotonic() + self.snapshot_interval
        while not self._stopping.wait(max(0.0, next_t - time.monotonic())):
            next_t += self.snapshot_interval
            self._save_snapshot()
            next_t = max(next_t, time.monotonic())

    def _save_snapshot(self) -> None:
        view = self._view
        key = (view.epoch, view.version)
        if self.snapshot_path is None or key == self._saved_version:
            return
        try:
            self.save(self.snapshot_path)
            self._saved_version = key
            log.info("snapshot v%d saved to %s", view.version, self.snapshot_path)
        except Exception:
            if not self._stopping.is_set():
                log.exception("periodic snapshot to %s failed", self.snapshot_path)

    def stop(self, save: bool = True, timeout: float = 120.0) -> None:
        """Finish queued writes, save a final snapshot (optionally), stop the threads."""
        if self._started and self._writer.is_alive():
            if save and self.snapshot_path is not None:
                try:
                    self.save(self.snapshot_path, timeout=timeout)
                except Exception:
                    log.exception("final snapshot to %s failed", self.snapshot_path)
            self._jobs.put(_STOP)
            self._writer.join(timeout)
        self._stopping.set()
        with self._changed:
            self._changed.notify_all()
        if self._saver.is_alive():
            self._saver.join(timeout)
        # fail whatever arrived after the stop marker
        while True:
            try:
                item = self._jobs.get_nowait()
            except queue.Empty:
                break
            if item is not _STOP:
                item[2].set_exception(ServiceError("server is shutting down"))
        close = getattr(self._pipeline, "close", None)
        if close is not None:
            close()
