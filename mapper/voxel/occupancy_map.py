"""The occupancy map facade: the one object the pipeline, the server and the exporters use.

Thread-safety: the map is single-writer. Mutating calls (``integrate_frame(s)``,
``move_frames``, ``remove_frame``, ``insert_pointcloud``, ``clear_*``, ``reset``) must come
from one thread, and readers must not query the live object while it is being written
(Open3D's tensor API does not release or rely on the GIL). Readers take ``snapshot()``: a
deep copy of the store with its own caches, consistent at one ``version``, which the server
swaps atomically after each write batch.
"""

from __future__ import annotations

import multiprocessing
import time
from collections.abc import Mapping, Sequence
from concurrent.futures import Executor
from contextlib import nullcontext
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from mapper.voxel.config import (
    DISTANCE_METHODS,
    FREE,
    OCCUPIED,
    UNKNOWN,
    FrameStats,
    MapConfig,
    MapError,
    SonarFan,
    _as_transform,
)
from mapper.voxel.esdf import DistanceField
from mapper.voxel.frames import FrameRecord, frame_contribution, summed_contributions
from mapper.voxel.queries import (
    DistanceIndex,
    box_keys,
    dense_box,
    probabilities_of,
    raycast,
    states_of,
)
from mapper.voxel.raycast_insert import scan_blocks
from mapper.voxel.rebuild_pool import worker_pool
from mapper.voxel.store import BLOCK_VOXELS, VoxelStore, _pack, _unpack

if TYPE_CHECKING:
    from mapper.voxel.esdf_live import LiveDistanceField

_MIN_FRAMES_PER_PROCESS = 64  # below this a rebuild is not worth starting processes for


def _can_start_workers(processes: int, n_frames: int) -> bool:
    return (
        int(processes) > 1
        and n_frames >= _MIN_FRAMES_PER_PROCESS * int(processes)
        and not multiprocessing.current_process().daemon
    )


_KEY_LIMIT = float(2**20 - 16)  # voxel keys are packed in 3 x 21 bits (e.g. +-52 km at 5 cm)


def _check_points(points: object, name: str, allow_nonfinite: bool) -> tuple[np.ndarray, int]:
    """Validate (N, 3) floating points; returns the finite rows (float64) and how many were
    dropped. With ``allow_nonfinite=False`` any NaN/inf raises."""
    if not isinstance(points, np.ndarray):
        raise MapError(
            f"{name}: expected a numpy array of shape (N, 3), got {type(points).__name__}"
        )
    if points.ndim != 2 or points.shape[1] != 3:
        raise MapError(f"{name}: expected shape (N, 3), got {points.shape}")
    if not np.issubdtype(points.dtype, np.floating):
        raise MapError(f"{name}: dtype must be float32 or float64, got {points.dtype}")
    p = points.astype(np.float64, copy=False)
    if np.isfinite(p).all():  # a flat test first: the row-wise one costs ~2 ms per 100 k
        return p, 0
    finite = np.isfinite(p).all(axis=1)
    n_bad = int(len(p) - finite.sum())
    if n_bad:
        if not allow_nonfinite:
            raise MapError(
                f"{name}: {n_bad} rows contain NaN or inf (first at row {np.argmin(finite)})"
            )
        p = p[finite]
    return p, n_bad


def _check_vec3(v: object, name: str) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64) if not isinstance(v, np.ndarray) else v
    if a.shape != (3,) or not np.issubdtype(a.dtype, np.number):
        raise MapError(f"{name}: expected a 3-vector, got shape {getattr(a, 'shape', None)}")
    a = a.astype(np.float64)
    if not np.isfinite(a).all():
        raise MapError(f"{name}: contains NaN or inf")
    return a


class OccupancyMap:
    """Sparse log-odds voxel occupancy map (map frame, z up, metres) on an Open3D hash map.

    Evidence is kept as unclamped integer hit/miss counts per voxel and clamped when read,
    so frames can be removed and re-placed exactly. ``version`` increments on every
    mutation.
    """

    def __init__(self, config: MapConfig | None = None) -> None:
        config = MapConfig() if config is None else config
        if not isinstance(config, MapConfig):
            raise MapError(f"config: expected a MapConfig, got {type(config).__name__}")
        self.config = config
        self._store = VoxelStore()
        self._frames: dict[int, FrameRecord] = {}
        # True while every count in the store comes from frames (no ray-cast inserts, clears
        # or loaded foreign evidence): re-placing most frames may then rebuild from them.
        self._frames_only = True
        self._version = 0
        self._reset_version = 0
        self._dropped = 0
        self._last_update_stamp: float | None = None
        self._cache: dict[str, tuple[int, object]] = {}
        # live distance fields (method "live"), keyed by unknown_as_occupied: kept across
        # versions and brought up to date from the block stamps
        self._live: dict[bool, LiveDistanceField] = {}

    # ------------------------------------------------------------------ helpers
    @property
    def version(self) -> int:
        """Map version; increments on every mutation."""
        return self._version

    def continue_after(self, version: int) -> int:
        """Give this map a version above ``version``, when it replaces a map that was at
        ``version`` (a load): versions then never go back, and one number names one map.
        Returns the new version."""
        if not isinstance(version, (int, np.integer)) or version < 0:
            raise MapError(f"version: expected a non-negative int, got {version!r}")
        self._version = max(self._version, int(version)) + 1
        self._cache.clear()
        return self._version

    def _bump(self) -> int:
        self._version += 1
        self._last_update_stamp = time.time()
        return self._version

    def _cached(self, name: str, build):
        hit = self._cache.get(name)
        if hit is not None and hit[0] == self._version:
            return hit[1]
        value = build()
        self._cache[name] = (self._version, value)
        return value

    def _check_range(self, points: np.ndarray, name: str) -> None:
        if len(points) and max(-points.min(), points.max()) >= _KEY_LIMIT * self.config.resolution:
            self._keys(points, name)

    def _keys(self, points: np.ndarray, name: str = "points") -> np.ndarray:
        q = points / self.config.resolution
        if len(q) and np.abs(q).max() >= _KEY_LIMIT:
            limit = _KEY_LIMIT * self.config.resolution
            raise MapError(
                f"{name}: coordinates beyond +-{limit:.0f} m from the map origin at this "
                "resolution; re-centre the map frame"
            )
        return np.floor(q).astype(np.int32)

    def _centres(self, keys: np.ndarray) -> np.ndarray:
        return (keys.astype(np.float64) + 0.5) * self.config.resolution

    def _apply(self, bkeys: np.ndarray, hit: np.ndarray, miss: np.ndarray, sign: int) -> None:
        self._store.add(bkeys, hit, miss, sign, self._version)

    # ------------------------------------------------------------------ sonar frames
    def integrate_frame(
        self,
        frame_id: int,
        T_map_body: np.ndarray,
        points_body: np.ndarray,
        fans: Sequence[SonarFan] = (),
    ) -> FrameStats:
        """Integrate one frame: a hit per voxel holding a fused point (body frame, m) and a
        miss per voxel carved free by the fans. The frame is kept for re-placement; an
        existing ``frame_id`` is replaced."""
        t0 = time.perf_counter()
        rec, n_bad = self._frame_record(frame_id, T_map_body, points_body, fans)
        if rec.frame_id in self._frames:
            self._remove(self._frames.pop(rec.frame_id))
        bkeys, hit, miss = self._contribution(rec, rec.T_map_body)
        self._bump()
        self._apply(bkeys, hit, miss, +1)
        self._frames[rec.frame_id] = rec
        self._dropped += n_bad
        return FrameStats(
            rec.frame_id,
            int(len(points_body)),
            n_bad,
            0,
            int(hit.sum()),
            int(miss.sum()),
            time.perf_counter() - t0,
        )

    def integrate_frames(
        self,
        frames: Mapping[int, tuple[np.ndarray, np.ndarray, Sequence[SonarFan]]],
        processes: int = 1,
        pool: Executor | None = None,
        keep: bool = True,
    ) -> int:
        """Integrate many frames ``{frame_id: (T_map_body (4, 4), points_body (N, 3) body
        frame m, fans)}`` at once; returns how many. With ``keep=False`` only their evidence
        is added, not their inputs: the map cannot re-place or remove them afterwards, and
        holds no memory for them (a site map merged from dives whose own maps keep them). Integer counts make the map the same
        as :meth:`integrate_frame` on each in turn; each frame is checked as there, and
        all of them before any is added. The contributions are added as in a rebuild
        (:meth:`move_frames`): summed in ``processes`` processes when there are enough
        frames and this process is not a daemon, with the workers of ``pool`` (e.g.
        :func:`mapper.voxel.rebuild_pool.rebuild_pool`, started early) when given."""
        if not isinstance(frames, Mapping):
            raise MapError(
                "frames: expected a mapping frame_id -> (T_map_body, points_body, fans), "
                f"got {type(frames).__name__}"
            )
        records, n_bad = [], 0
        for fid, frame in frames.items():
            if not isinstance(frame, Sequence) or len(frame) != 3:
                raise MapError(
                    f"frames[{fid}]: expected a tuple (T_map_body, points_body, fans), "
                    f"got {type(frame).__name__}"
                )
            rec, bad = self._frame_record(fid, *frame)
            records.append(rec)
            n_bad += bad
        if not records:
            return 0
        for rec in records:
            if rec.frame_id in self._frames:
                self._remove(self._frames.pop(rec.frame_id))
        self._bump()
        self._add_frames(records, processes, pool)
        if not keep:
            for rec in records:
                del self._frames[rec.frame_id]
            self._frames_only = False  # counts that no kept frame accounts for
        self._dropped += n_bad
        return len(records)

    def _frame_record(
        self,
        frame_id: object,
        T_map_body: object,
        points_body: object,
        fans: Sequence[SonarFan],
    ) -> tuple[FrameRecord, int]:
        """One frame checked (errors name the argument) and kept as a record with its finite
        points; also how many non-finite rows were dropped. Mutates nothing."""
        if not isinstance(frame_id, (int, np.integer)):
            raise MapError(f"frame_id: expected an int, got {type(frame_id).__name__}")
        T = _as_transform(T_map_body, "T_map_body")
        pts, n_bad = _check_points(points_body, "points_body", allow_nonfinite=True)
        fans = tuple(fans)
        for i, f in enumerate(fans):
            if not isinstance(f, SonarFan):
                raise MapError(f"fans[{i}]: expected a SonarFan, got {type(f).__name__}")
        self._check_range(pts @ T[:3, :3].T + T[:3, 3], "points_body")
        rec = FrameRecord(int(frame_id), T, np.array(pts, dtype=np.float64, order="C"), fans)
        return rec, n_bad

    def _contribution(self, rec: FrameRecord, T: np.ndarray):
        return frame_contribution(
            T,
            rec.points_body,
            rec.fans,
            self.config.resolution,
            self.config.margin,
            self.config.veto_depth,
        )

    def _remove(self, rec: FrameRecord) -> None:
        bkeys, hit, miss = self._contribution(rec, rec.T_map_body)
        self._bump()
        self._apply(bkeys, hit, miss, -1)

    def move_frames(self, new_poses: Mapping[int, np.ndarray], processes: int = 1) -> int:
        """Re-place frames at new poses ``{frame_id: T_map_body}``; unknown ids raise.
        Returns the number of frames moved. Equal to integrating them there from scratch.

        When most frames move, the map is rebuilt from every frame; with ``processes`` > 1
        the frames' contributions are summed in that many worker processes (integer counts:
        the same map), unless this process is itself a daemon process, which may not
        start any."""
        if not isinstance(new_poses, Mapping):
            raise MapError(
                f"new_poses: expected a mapping frame_id -> (4, 4), got {type(new_poses).__name__}"
            )
        checked = {}
        for fid, T in new_poses.items():
            if fid not in self._frames:
                raise MapError(f"new_poses: frame_id {fid} was never integrated")
            checked[fid] = _as_transform(T, f"new_poses[{fid}]")
        checked = {
            fid: T
            for fid, T in checked.items()
            if not np.array_equal(T, self._frames[fid].T_map_body)
        }
        if self._frames_only and 2 * len(checked) > len(self._frames):
            # Moving most frames: zeroing and re-adding every frame costs one contribution per
            # frame instead of two per moved frame, with the same integer counts.
            self._bump()
            buf, _ = self._store.active()
            if len(buf):
                self._store.zero(buf, np.ones((len(buf), 512), dtype=bool), self._version)
            records = [
                FrameRecord(fid, checked.get(fid, rec.T_map_body), rec.points_body, rec.fans)
                for fid, rec in self._frames.items()
            ]
            self._add_frames(records, processes)
            return len(checked)
        moved = 0
        for fid, T in checked.items():
            rec = self._frames[fid]
            self._remove(rec)
            new = FrameRecord(fid, T, rec.points_body, rec.fans)
            bkeys, hit, miss = self._contribution(new, T)
            self._apply(bkeys, hit, miss, +1)
            self._frames[fid] = new
            moved += 1
        return moved

    def _add_frames(
        self, records: list[FrameRecord], processes: int, pool: Executor | None = None
    ) -> None:
        """Add the contributions of ``records``, each at its own pose, and keep them: in
        ``processes`` processes when that is worth it (the same integer counts). The caller
        has bumped the version and removed any earlier evidence of these frames."""
        if _can_start_workers(processes, len(records)):
            self._add_in_processes(records, int(processes), pool)
        else:
            for rec in records:
                self._apply(*self._contribution(rec, rec.T_map_body), +1)
        self._frames.update((rec.frame_id, rec) for rec in records)

    def _add_in_processes(
        self, records: list[FrameRecord], processes: int, pool: Executor | None = None
    ) -> None:
        """Add the contributions of ``records`` with ``processes - 1`` spawned workers (those
        of ``pool`` when given; it stays open).

        The frames are cut into runs of consecutive frames (few blocks each, so a worker's
        summed counts are small to send back); the workers take runs from the front and
        this process carves runs from the back until the two meet, so that neither waits
        for the other when the machine is shared."""
        res, margin, depth = self.config.resolution, self.config.margin, self.config.veto_depth
        n_runs = max(4 * processes, min(64, len(records) // 32))
        cuts = np.linspace(0, len(records), n_runs + 1).astype(int)
        runs = [records[a:b] for a, b in zip(cuts[:-1], cuts[1:], strict=True) if b > a]
        own = worker_pool(processes - 1) if pool is None else None
        with own if own is not None else nullcontext(pool) as pool:
            futures = [pool.submit(summed_contributions, run, res, margin, depth) for run in runs]
            for run, future in zip(reversed(runs), reversed(futures), strict=True):
                if not future.cancel():  # a worker has it: the rest is theirs
                    break
                for rec in run:
                    bkeys, hit, miss = frame_contribution(
                        rec.T_map_body, rec.points_body, rec.fans, res, margin, depth, threads=False
                    )
                    self._apply(bkeys, hit, miss, +1)
            for future in futures:
                if not future.cancelled():
                    keys, counts = future.result()
                    self._store.add_counts(keys, counts, self._version)

    def remove_frame(self, frame_id: int) -> None:
        """Subtract a frame's evidence exactly and forget it."""
        if frame_id not in self._frames:
            raise MapError(f"frame_id: {frame_id} was never integrated")
        self._remove(self._frames.pop(frame_id))

    def frame_ids(self) -> list[int]:
        return sorted(self._frames)

    def frame_pose(self, frame_id: int) -> np.ndarray:
        if frame_id not in self._frames:
            raise MapError(f"frame_id: {frame_id} was never integrated")
        return self._frames[frame_id].T_map_body.copy()

    def frame_points(self, frame_id: int) -> np.ndarray:
        """The frame's finite points (N, 3), body frame, m (a copy)."""
        if frame_id not in self._frames:
            raise MapError(f"frame_id: {frame_id} was never integrated")
        return self._frames[frame_id].points_body.copy()

    def frame(self, frame_id: int) -> FrameRecord:
        """The frame's kept inputs: pose ``T_map_body``, body points and sonar fans (the
        map's own arrays, read-only by convention: re-place a frame with
        :meth:`move_frames`)."""
        if frame_id not in self._frames:
            raise MapError(f"frame_id: {frame_id} was never integrated")
        return self._frames[frame_id]

    # ------------------------------------------------------------------ generic sensors
    def insert_pointcloud(
        self, points_map: np.ndarray, origin_map: np.ndarray, max_range: float | None = None
    ) -> FrameStats:
        """Ray-cast insertion of map-frame points seen from ``origin_map`` (OctoMap
        semantics, see ``raycast_insert``). Not re-placeable."""
        self._frames_only = False
        t0 = time.perf_counter()
        pts, n_bad = _check_points(points_map, "points_map", allow_nonfinite=True)
        origin = _check_vec3(origin_map, "origin_map")
        rng = self.config.max_range if max_range is None else float(max_range)
        if not (np.isfinite(rng) and rng > 0):
            raise MapError(f"max_range: must be a positive number of metres, got {max_range}")
        self._check_range(pts, "points_map")
        self._check_range(origin[None], "origin_map")
        bkeys, hm, fm, n_far = scan_blocks(pts, origin, self.config.resolution, rng)
        self._bump()
        self._apply(bkeys, hm, fm, +1)
        self._dropped += n_bad
        return FrameStats(
            None,
            int(len(points_map)),
            n_bad,
            n_far,
            int(hm.sum()),
            int(fm.sum()),
            time.perf_counter() - t0,
        )

    # ------------------------------------------------------------------ point queries
    def _query_counts(self, points: object, name: str = "points") -> np.ndarray:
        p, _ = _check_points(points, name, allow_nonfinite=False)
        return self._lookup_points(p)

    def _lookup_points(self, p: np.ndarray) -> np.ndarray:
        """Hit/miss counts at finite points; points beyond the key range are unknown."""
        q = p / self.config.resolution
        inside = (np.abs(q) < _KEY_LIMIT).all(axis=1)
        if inside.all():
            return self._store.lookup(np.floor(q).astype(np.int32))
        out = np.zeros((len(p), 2), np.int32)
        out[inside] = self._store.lookup(np.floor(q[inside]).astype(np.int32))
        return out

    def occupancy(self, points: np.ndarray) -> np.ndarray:
        """(N,) int8 UNKNOWN / FREE / OCCUPIED at map-frame points (N, 3)."""
        return states_of(self._query_counts(points), self.config)

    def probability(self, points: np.ndarray) -> np.ndarray:
        """(N,) float32 occupancy probability (clamped); 0.5 where unknown."""
        return probabilities_of(self._query_counts(points), self.config)

    def _all_states(self) -> tuple[np.ndarray, np.ndarray]:
        """Block keys (A, 3) and states (A, 512) of every stored block (cached)."""

        def build():
            buf, keys = self._store.active()
            counts = self._store.counts_view()[buf]
            return keys.copy(), states_of(counts.transpose(0, 2, 1), self.config)

        return self._cached("states", build)

    def _voxels_with(self, state: int) -> np.ndarray:
        keys, st = self._all_states()
        b, v = np.nonzero(st == state)
        if len(b) == 0:
            return np.zeros((0, 3), np.int32)
        return (keys[b] << 3) + _local_offsets()[v]

    def known_voxels(self) -> tuple[np.ndarray, np.ndarray]:
        """Every voxel with evidence: keys (M, 3) int32 (``floor(p / resolution)``, map
        frame) and their unclamped hit/miss counts (M, 2) int32, for exporters that need
        the evidence itself (log-odds, number of observations)."""
        buf, keys = self._store.active()
        counts = self._store.counts_view()[buf].transpose(0, 2, 1).reshape(-1, 2)
        vk = ((keys[:, None, :] << 3) + _local_offsets()[None]).reshape(-1, 3)
        known = counts.sum(axis=1) > 0
        return vk[known].astype(np.int32), counts[known].astype(np.int32)

    def occupied_points(self) -> np.ndarray:
        """(M, 3) centres of the occupied voxels (map frame, m)."""
        return self._cached("occupied", lambda: self._centres(self._voxels_with(OCCUPIED)))

    def free_points(self) -> np.ndarray:
        """(M, 3) centres of the free voxels (map frame, m)."""
        return self._centres(self._voxels_with(FREE))

    def _distance_index(self, unknown_as_occupied: bool) -> DistanceIndex:
        if not unknown_as_occupied:
            return self._cached("dist", lambda: DistanceIndex(self.occupied_points()))
        return self._cached(
            "dist_unknown", lambda: DistanceIndex(self._centres(self._frontier_keys()))
        )

    def _frontier_keys(self) -> np.ndarray:
        """Occupied voxels plus unknown voxels face-adjacent to a known one. Along any
        segment the voxels traversed are face-adjacent, so the nearest unknown voxel is
        within half a voxel diagonal of the nearest frontier voxel."""
        keys, st = self._all_states()
        b, v = np.nonzero(st != UNKNOWN)
        known = (keys[b] << 3) + _local_offsets()[v]
        occ = self._voxels_with(OCCUPIED)
        nbrs = [occ]
        for axis in range(3):
            for s in (-1, 1):
                n = known.copy()
                n[:, axis] += s
                nbrs_state = states_of(self._store.lookup(n), self.config)
                nbrs.append(n[nbrs_state == UNKNOWN])
        allk = np.concatenate(nbrs)
        if len(allk) == 0:
            return allk
        return _unpack(np.unique(_pack(allk)))

    def _distance_field(self, unknown_as_occupied: bool) -> DistanceField:
        cfg = self.config

        def build(keys_of):
            return lambda: DistanceField(
                keys_of(), cfg.resolution, cfg.distance_field_reach, cfg.distance_field_max_bytes
            )

        if not unknown_as_occupied:
            return self._cached("field", build(lambda: self._voxels_with(OCCUPIED)))
        return self._cached("field_unknown", build(self._frontier_keys))

    def update_distance_field(self, unknown_as_occupied: bool = False) -> dict:
        """Bring the live distance field (``method="live"`` of :meth:`distance`) up to the
        current version now, e.g. in the writer right after a frame, so that the next query
        does not pay for it; queries do it themselves otherwise (once per version). Returns
        what the update did: ``blocks`` examined, obstacle voxels ``inserted`` / ``removed``,
        ``ms``, and ``rebuild`` when it started over."""
        return dict(self._live_field(bool(unknown_as_occupied)).last_update)

    def _live_field(self, unknown_as_occupied: bool) -> LiveDistanceField:
        """The live field of obstacles (occupied voxels, or the frontier set), updated from
        the blocks whose stamp is newer than the version it holds."""
        f = self._live.get(unknown_as_occupied)
        if f is None:
            from mapper.voxel.esdf_live import LiveDistanceField  # numba: on first use

            cfg = self.config
            f = LiveDistanceField(
                cfg.resolution, cfg.distance_field_reach, cfg.distance_field_max_bytes
            )
            self._live[unknown_as_occupied] = f
        if f.version == self._version and f.reset_version == self._reset_version:
            return f
        buf, keys = self._store.active()
        if f.version < 0 or f.reset_version != self._reset_version:
            changed = None
        else:
            changed = keys[self._store.stamps_view()[buf, 0] > f.version]
            # Re-placing most frames rewrites every block: starting over is then cheaper
            # than a raise over the whole map.
            if len(changed) > f.rebuild_fraction * len(keys):
                changed = None
        if changed is None:
            obstacles = (
                self._frontier_keys() if unknown_as_occupied else self._voxels_with(OCCUPIED)
            )
            f.rebuild(obstacles)
        elif len(changed):
            if unknown_as_occupied:
                # a block's frontier voxels depend on its face neighbours' states
                steps = np.array([[0, 0, 0], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0],
                                  [0, 0, 1], [0, 0, -1]], np.int32)  # fmt: skip
                changed = _unpack(np.unique(_pack((changed[:, None] + steps).reshape(-1, 3))))
            f.update_blocks(changed, self._obstacle_masks(changed, unknown_as_occupied))
        else:
            f.last_update = {"blocks": 0, "inserted": 0, "removed": 0, "ms": 0.0}
        f.version, f.reset_version = self._version, self._reset_version
        return f

    def _block_states(self, bkeys: np.ndarray) -> np.ndarray:
        """(T, 512) int8 states of blocks ``bkeys`` (T, 3); UNKNOWN where not stored."""
        out = np.full((len(bkeys), BLOCK_VOXELS), UNKNOWN, np.int8)
        buf, found = self._store.find(bkeys)
        if found.any():
            counts = self._store.counts_view()[buf[found]]
            out[found] = states_of(counts.transpose(0, 2, 1), self.config)
        return out

    def _obstacle_masks(self, bkeys: np.ndarray, unknown_as_occupied: bool) -> np.ndarray:
        """(T, 512) bool obstacle voxels of blocks ``bkeys``: the occupied ones, plus (with
        ``unknown_as_occupied``) the unknown ones face-adjacent to a known voxel, as
        :meth:`_frontier_keys`."""
        own = self._block_states(bkeys)
        if not unknown_as_occupied:
            return own == OCCUPIED
        n = len(bkeys)
        pad = np.full((n, 10, 10, 10), UNKNOWN, np.int8)
        pad[:, 1:9, 1:9, 1:9] = own.reshape(n, 8, 8, 8)
        inner = slice(1, 9)
        for axis in range(3):
            for s in (-1, 1):
                step = np.zeros(3, np.int32)
                step[axis] = s
                nb = self._block_states(bkeys + step).reshape(n, 8, 8, 8)
                # the neighbour's layer touching this block, placed in the padding
                src = [slice(None)] * 3
                src[axis] = 0 if s > 0 else 7
                dst = [inner] * 3
                dst[axis] = 9 if s > 0 else 0
                pad[(slice(None), *dst)] = nb[(slice(None), *src)]
        known = pad != UNKNOWN
        touch = np.zeros((n, 8, 8, 8), bool)
        for axis in range(3):
            for s in (0, 2):
                sl = [inner] * 3
                sl[axis] = slice(s, s + 8)
                touch |= known[(slice(None), *sl)]
        own3 = own.reshape(n, 8, 8, 8)
        return ((own3 == OCCUPIED) | ((own3 == UNKNOWN) & touch)).reshape(n, BLOCK_VOXELS)

    def distance(
        self,
        points: np.ndarray,
        max_distance: float = 5.0,
        unknown_as_occupied: bool = False,
        method: str | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Distance (N,) m from each point to the nearest occupied voxel centre, the unit
        gradient (N, 3) pointing away from it, and that centre (N, 3). Beyond
        ``max_distance`` the distance is ``max_distance``, the gradient 0 and the nearest
        point NaN. With ``unknown_as_occupied`` unknown voxels count as obstacles (a point
        in an unknown voxel gets distance 0 and gradient 0).

        ``method`` (default ``config.distance_method``, itself ``"exact"``):
        ``"exact"`` searches a KD-tree (:mod:`mapper.voxel.kdtree`) over the occupied
        centres (exact up to float32 near-ties); ``"field"`` looks the point up in a distance
        field (``esdf``) built once per map version: the distance is exact to the returned
        centre, never below the true minimum and above it by at most
        ``sqrt(3) * resolution`` (measured: 99.6 % exact, max 0.02 m at 0.10 m voxels).
        Points farther than ``config.distance_field_reach`` from every obstacle, and every
        point when the field would exceed ``config.distance_field_max_bytes``, take the
        exact path.

        Why ``"exact"`` is the default (benchmarks/voxel_map.py, 1.25 M occupied voxels,
        batches of 100 k): the field answers about 1.8x more queries per second (4.8 M vs
        2.7 M on two cores), but its build per map version costs about 21 CPU s and 650 MB
        against 0.3 s for the KD-tree, and the padded grid costs about 1 CPU s even for a
        one-voxel map at 0.05 m with a 5 m reach. It pays off after roughly 75 M queries per
        version, i.e. for static maps or query-heavy planners (set
        ``distance_method="field"``), not for a live map whose every version is queried a few
        thousand times.

        ``"live"`` answers from a distance field kept current across versions
        (:mod:`mapper.voxel.esdf_live`): at the first live query of a new version (or at
        :meth:`update_distance_field`) only the blocks changed since the version it holds are
        applied, as obstacle insertions (a lowering wave) and removals (a raise). It answers
        as ``"field"`` does: the exact distance to a real obstacle centre, never below the true
        minimum; the error bound and its proof are in that module (tested: within
        ``sqrt(3) * resolution``). A reset, or a change of more than half of the blocks,
        rebuilds it. A :meth:`snapshot` does not share it (it builds its own on its first
        live query). The writer brings it up to date eagerly with
        :meth:`update_distance_field` after each frame (the field is map state, so the single
        writer updates it, and no reader's query pays for it); a query that finds it behind
        updates it first, so an answer never comes from an older version.

        Why ``"exact"`` stays the default although ``"live"`` answers faster and costs less
        per version on a live map (benchmarks/voxel_map.py, 1.25 M occupied voxels: a 47 ms
        median update per 10 Hz sonar frame against 0.4 s to rebuild the KD-tree per
        version): its grid holds 4 bytes per voxel within ``Ri`` of the obstacles (0.9 GB for
        a 120 x 120 m seabed at 0.10 m with a 5 m reach, against tens of MB for the tree), it
        costs a 4 s rebuild to start, and every snapshot (what the service's readers query)
        would build its own. Set ``distance_method="live"`` for an in-process planner on the
        writer's map."""
        p, _ = _check_points(points, "points", allow_nonfinite=False)
        if not (np.isfinite(max_distance) and max_distance > 0):
            raise MapError(f"max_distance: must be a positive number of metres, got {max_distance}")
        method = self.config.distance_method if method is None else method
        if method not in DISTANCE_METHODS:
            raise MapError(f"method: expected one of {DISTANCE_METHODS}, got {method!r}")
        unknown_as_occupied = bool(unknown_as_occupied)
        md = float(max_distance)

        def exact(pts: np.ndarray, cap: float):
            return self._distance_index(unknown_as_occupied).query(pts, cap)

        if method == "exact":
            dist, grad, nearest = exact(p, md)
        elif method == "live":
            dist, grad, nearest = self._live_field(unknown_as_occupied).query(p, md, exact)
        else:
            dist, grad, nearest = self._distance_field(unknown_as_occupied).query(p, md, exact)
        if unknown_as_occupied and len(p):
            unk = states_of(self._lookup_points(p), self.config) == UNKNOWN
            dist[unk] = 0.0
            grad[unk] = 0.0
            nearest[unk] = p[unk]
        return dist, grad, nearest

    def raycast(
        self, origins: np.ndarray, directions: np.ndarray, max_range: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """First occupied voxel along each ray: ``hit`` (N,) bool, the point where the ray
        enters it (N, 3) (NaN if no hit) and the distance (N,) m (inf if no hit)."""
        o, _ = _check_points(origins, "origins", allow_nonfinite=False)
        d, _ = _check_points(directions, "directions", allow_nonfinite=False)
        if len(o) != len(d):
            raise MapError(f"directions: expected {len(o)} rows to match origins, got {len(d)}")
        if len(d) and (np.linalg.norm(d, axis=1) == 0).any():
            raise MapError("directions: contains zero vectors")
        if not (np.isfinite(max_range) and max_range > 0):
            raise MapError(f"max_range: must be a positive number of metres, got {max_range}")
        if len(o) == 0:
            return np.zeros(0, bool), np.zeros((0, 3)), np.zeros(0)
        return raycast(self._store, self.config, o, d, float(max_range))

    # ------------------------------------------------------------------ boxes
    def _box(self, box_min: object, box_max: object) -> tuple[np.ndarray, np.ndarray, int]:
        lo = _check_vec3(box_min, "box_min")
        hi = _check_vec3(box_max, "box_max")
        if (hi < lo).any():
            raise MapError(f"box_max: must be >= box_min on every axis ({hi} < {lo})")
        kmin, kmax = box_keys(lo, hi, self.config.resolution)
        n = int(np.prod(kmax - kmin + 1))
        return kmin, kmax, n

    def occupancy_grid(
        self, box_min: np.ndarray, box_max: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, float]:
        """Dense int8 states (nx, ny, nz) of the voxels covering the box, the map-frame
        corner (3,) of voxel [0, 0, 0] and the resolution. Refused beyond max_box_voxels."""
        kmin, kmax, n = self._box(box_min, box_max)
        if n > self.config.max_box_voxels:
            raise MapError(
                f"box: {n} voxels requested, above max_box_voxels={self.config.max_box_voxels}; "
                "query a smaller box"
            )
        counts, _, _ = dense_box(self._store, kmin, kmax)
        return states_of(counts, self.config), kmin * self.config.resolution, self.config.resolution

    def clear_box(self, box_min: np.ndarray, box_max: np.ndarray) -> int:
        """Forget all evidence inside the box (voxels become unknown); returns how many
        known voxels were cleared. Frames integrated before a clear are still re-placeable,
        but their subtraction inside the cleared region floors at zero."""
        kmin, kmax, _ = self._box(box_min, box_max)
        buf, keys = self._store.active()
        near = ((keys >= kmin >> 3) & (keys <= kmax >> 3)).all(axis=1)
        buf, keys = buf[near], keys[near]
        if len(buf) == 0:
            return 0
        vk = (keys[:, None, :] << 3) + _local_offsets()[None]
        mask = ((vk >= kmin) & (vk <= kmax)).all(axis=2)
        return self._zero(buf, mask)

    def clear_sphere(self, center: np.ndarray, radius: float) -> int:
        """Forget all evidence of voxels whose centre lies within ``radius`` m of ``center``."""
        c = _check_vec3(center, "center")
        if not (np.isfinite(radius) and radius >= 0):
            raise MapError(f"radius: must be a non-negative number of metres, got {radius}")
        buf, keys = self._store.active()
        if len(buf) == 0:
            return 0
        res = self.config.resolution
        bc = (keys.astype(np.float64) * 8 + 4) * res
        near = np.linalg.norm(bc - c, axis=1) <= radius + 8 * res
        buf, keys = buf[near], keys[near]
        vk = (keys[:, None, :] << 3) + _local_offsets()[None]
        centres = (vk + 0.5) * res
        mask = ((centres - c) ** 2).sum(axis=2) <= radius * radius
        return self._zero(buf, mask)

    def _zero(self, buf: np.ndarray, mask: np.ndarray) -> int:
        keep = mask.any(axis=1)
        if not keep.any():
            return 0
        self._frames_only = False
        self._bump()
        return self._store.zero(buf[keep], mask[keep], self._version)

    def reset(self) -> None:
        """Drop every voxel and every frame."""
        self._store = VoxelStore()
        self._frames.clear()
        self._frames_only = True
        self._bump()
        self._reset_version = self._version

    # ------------------------------------------------------------------ streaming, stats
    def changed_since(self, version: int) -> tuple[np.ndarray, np.ndarray]:
        """Voxels of every 8^3 block changed after ``version``: centres (M, 3) and int8
        states (M,), UNKNOWN included, so a client copy can overwrite those blocks.
        ``version=0`` is a full fetch and returns the known voxels only (a fresh client
        starts all-unknown). A version before the last ``reset`` raises
        :class:`MapError` (fetch the whole map again with 0)."""
        if not isinstance(version, (int, np.integer)) or version < 0 or version > self._version:
            raise MapError(f"version: expected an int in [0, {self._version}], got {version!r}")
        if 0 < version < self._reset_version:
            raise MapError(
                f"version: {version} predates the reset at version {self._reset_version}; "
                "fetch the whole map again"
            )
        buf, keys = self._store.active()
        changed = self._store.stamps_view()[buf, 0] > version
        buf, keys = buf[changed], keys[changed]
        if len(buf) == 0:
            return np.zeros((0, 3)), np.zeros(0, np.int8)
        st = states_of(self._store.counts_view()[buf].transpose(0, 2, 1), self.config)
        vk = ((keys[:, None, :] << 3) + _local_offsets()[None]).reshape(-1, 3)
        st = st.reshape(-1)
        if version == 0:
            known = st != UNKNOWN
            vk, st = vk[known], st[known]
        return self._centres(vk), st

    def export_changes(self, since: int = 0) -> dict:
        """Raw evidence of the blocks changed after version ``since`` (0: every block), for
        replicas in another process: ``keys`` (T, 3) int32 block keys, ``counts`` (T, 2,
        512) int32 hits/misses, ``stamps`` (T,) int64, plus ``version``, ``reset_version``,
        ``frames``, ``dropped`` and ``config``. A replica whose reset version differs
        must ask again with ``since=0``."""
        if not isinstance(since, (int, np.integer)) or since < 0:
            raise MapError(f"since: expected a non-negative int, got {since!r}")
        buf, keys = self._store.active()
        stamps = self._store.stamps_view()[buf, 0]
        changed = stamps > since
        return {
            "version": self._version,
            "reset_version": self._reset_version,
            "keys": keys[changed].copy(),
            "counts": self._store.counts_view()[buf[changed]].copy(),
            "stamps": stamps[changed].copy(),
            "frames": len(self._frames),
            "dropped": self._dropped,
            "config": self.config,
        }

    def apply_changes(self, changes: dict) -> None:
        """Bring a replica up to date with :meth:`export_changes` of the writer: changed
        blocks are overwritten; a different ``reset_version`` (or ``since=0`` export
        applied to an empty replica) rebuilds the store. Replicas hold no frames."""
        try:
            keys = np.ascontiguousarray(changes["keys"], dtype=np.int32)
            counts = np.asarray(changes["counts"], dtype=np.int32)
            stamps = np.asarray(changes["stamps"], dtype=np.int64)
            version, reset = int(changes["version"]), int(changes["reset_version"])
        except (KeyError, TypeError, ValueError) as e:
            raise MapError(f"changes: not an export_changes() result ({e})") from e
        if keys.ndim != 2 or keys.shape[1] != 3 or counts.shape != (len(keys), 2, 512):
            raise MapError(f"changes: inconsistent shapes {keys.shape}, {counts.shape}")
        if changes.get("config", self.config) != self.config:
            raise MapError("changes: exported by a map with a different config")
        if reset != self._reset_version:
            self._store = VoxelStore(capacity=max(256, 2 * len(keys)))
        if len(keys):
            buf = self._store.ensure(keys)
            self._store.counts_view()[buf] = counts
            self._store.stamps_view()[buf, 0] = stamps
        self._version = version
        self._reset_version = reset
        self._dropped = int(changes.get("dropped", self._dropped))
        self._last_update_stamp = time.time()
        self._cache.clear()

    def stats(self) -> dict:
        """Voxel counts (known total / occupied / free), frames, bytes, version, stamp."""
        _, st = self._all_states()
        occ = int((st == OCCUPIED).sum())
        free = int((st == FREE).sum())
        frame_bytes = sum(r.nbytes() for r in self._frames.values())
        return {
            "voxels": occ + free,
            "occupied": occ,
            "free": free,
            "blocks": self._store.n_blocks(),
            "frames": len(self._frames),
            "bytes": self._store.nbytes() + frame_bytes,
            "store_bytes": self._store.nbytes(),
            "dropped_points": self._dropped,
            "version": self._version,
            "last_update_stamp": self._last_update_stamp,
            "resolution": self.config.resolution,
        }

    def snapshot(self) -> OccupancyMap:
        """A consistent copy for concurrent readers (the store is cloned; frame records are
        immutable and shared). Querying the copy never touches the live map."""
        snap = OccupancyMap.__new__(OccupancyMap)
        snap.config = self.config
        snap._store = self._store.clone()
        snap._frames = dict(self._frames)
        snap._frames_only = self._frames_only
        snap._version = self._version
        snap._reset_version = self._reset_version
        snap._dropped = self._dropped
        snap._last_update_stamp = self._last_update_stamp
        snap._cache = dict(self._cache)
        # A live field is updated in place by the map that owns it: a copy would cost its
        # whole grid per snapshot, so a snapshot builds its own on its first "live" query.
        snap._live = {}
        return snap

    # ------------------------------------------------------------------ persistence, export
    def save(self, path: str | Path) -> None:
        """Write the map (config, voxels, frames) to one file atomically."""
        from mapper.voxel.persistence import save_map

        save_map(self, Path(path))

    @classmethod
    def load(cls, path: str | Path) -> OccupancyMap:
        """Read a map written by :meth:`save`; MapError if truncated, corrupt or foreign."""
        from mapper.voxel.persistence import load_map

        m = load_map(Path(path))
        m._frames_only = False  # the file may hold evidence that is not in its frames
        return m

    def extract_mesh(self, color_by_height: bool = True):
        """Triangle mesh (legacy ``o3d.geometry.TriangleMesh``) of the occupied surfaces."""
        from mapper.voxel.mesh import extract_mesh

        return extract_mesh(self, color_by_height)

    def export_mesh(self, path: str | Path) -> None:
        """Write the mesh as .ply, .obj or .stl (by suffix)."""
        from mapper.voxel.mesh import export_mesh

        export_mesh(self, Path(path))

    def export_points(self, path: str | Path) -> None:
        """Write the occupied voxel centres as .ply or .pcd (by suffix)."""
        from mapper.voxel.mesh import export_points

        export_points(self, Path(path))


def _local_offsets() -> np.ndarray:
    from mapper.voxel.store import _LOCAL

    return _LOCAL
