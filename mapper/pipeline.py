"""The one dive pipeline: sonar pairs and navigation samples in, a consistent map out.

``mapper reconstruct`` and the gRPC server's ingest both drive a :class:`DivePipeline`; there
is no second implementation of this loop. Per sonar frame it runs, in order:

1. per-frame fusion of the orthogonal pair into a body-frame cloud (:mod:`mapper.fusion`);
2. the pose graph, which places the frame relative to a keyframe (:mod:`mapper.odometry`);
3. the voxel map: occupied evidence from the cloud, free space carved from both images, and
   re-placement of every frame whose keyframe the graph moved (:mod:`mapper.voxel`); with
   ``PipelineConfig.defer_map`` (offline) this waits for :meth:`DivePipeline.finish`.

The stages never import each other; they meet here. Inputs must arrive in time order (nav
samples up to a ping's stamp before the ping): :func:`merge_streams` does that for logs.
"""

from __future__ import annotations

import heapq
import time
import tomllib
from collections import defaultdict, deque
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from concurrent.futures import Executor, ThreadPoolExecutor
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from mapper.errors import MapperError
from mapper.fusion import FusedCloud, FusionConfig, OrthogonalFusion
from mapper.fusion.fused_pair import FanGeometry, FusedPair
from mapper.fusion_process import FusedStream, fused_in_process, log_pairs
from mapper.measurements import DepthSample, DvlSample, ImuSample
from mapper.odometry import NavConfig, Navigator
from mapper.prefetch import prefetched
from mapper.rig import Rig
from mapper.sonar import SonarPair
from mapper.voxel import MapConfig, OccupancyMap, SonarFan

NavSample = ImuSample | DvlSample | DepthSample

__all__ = [
    "DivePipeline",
    "FanGeometry",
    "FrameResult",
    "FusedPair",
    "FusedStream",
    "PipelineConfig",
    "PipelineError",
    "fused_in_process",
    "log_pairs",
    "merge_streams",
    "prefetched",
    "run",
]

_T = TypeVar("_T")


class PipelineError(MapperError, ValueError):
    """A pipeline setting or input is invalid."""


@dataclass(frozen=True)
class PipelineConfig:
    """Settings of every stage. Defaults reproduce the paper (fast matching with clustering).

    ``carve`` turns sonar free-space carving on; ``keep_clouds`` keeps each frame's fused cloud
    so that per-frame clouds can be written after the dive.

    Re-placement after the graph moves keyframes is coalesced and budgeted: a loop closure
    moves hundreds of frames at once, and re-carving each costs tens of ms, so each new frame
    earns ``replace_budget_ms`` of re-placement time (banked up to four frames' worth), spent
    on the frames that moved most; a frame that moves again before its turn is re-placed once,
    at its latest pose. Frames whose content
    would shift by less than ``replace_tolerance_m`` (default: half a voxel) stay put.
    :meth:`DivePipeline.finish` re-places everything still pending; when that is most
    frames the map is rebuilt from all of them, in ``rebuild_processes`` processes
    (:meth:`OccupancyMap.move_frames`; 1 keeps it in this process). A budget of 0 defers
    all re-placement to :meth:`DivePipeline.finish` (offline work, with no live map to
    keep current).

    With ``defer_map`` the map is built once in :meth:`DivePipeline.finish` from every frame
    at its final pose; nobody may read the map before then (:attr:`DivePipeline.map`
    refuses). Frames are placed in the pose graph as they come, but none is carved twice:
    offline, the live map would be thrown away by the re-placement at the end. The
    frames are added as in a rebuild, in ``rebuild_processes`` processes; integer counts
    make the map the same as integrating them one by one at those poses.
    """

    fusion: FusionConfig = field(default_factory=FusionConfig)
    navigation: NavConfig = field(default_factory=NavConfig)
    map: MapConfig = field(default_factory=MapConfig)
    carve: bool = True
    keep_clouds: bool = True
    replace_budget_ms: float = 10.0
    replace_tolerance_m: float | None = None
    rebuild_processes: int = 1
    defer_map: bool = False

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> PipelineConfig:
        """Strict: tables ``[fusion]``, ``[navigation]``, ``[map]``, ``[pipeline]``."""
        allowed = {"fusion", "navigation", "map", "pipeline"}
        unknown = sorted(set(data) - allowed)
        if unknown:
            raise PipelineError(
                f"config: unknown table [{unknown[0]}]; allowed tables are {sorted(allowed)}"
            )
        pipe = dict(data.get("pipeline", {}))
        extra = sorted(set(pipe) - {"carve", "keep_clouds"})
        if extra:
            raise PipelineError(
                f"config: pipeline.{extra[0]}: unknown key; allowed keys are carve, keep_clouds"
            )
        for key, value in pipe.items():
            if not isinstance(value, bool):
                raise PipelineError(
                    f"config: pipeline.{key}: expected true or false, got {value!r}"
                )
        return cls(
            fusion=FusionConfig.from_dict(data.get("fusion", {})),
            navigation=NavConfig.from_dict(data.get("navigation", {})),
            map=MapConfig.from_dict(data.get("map", {})),
            **pipe,
        )

    @classmethod
    def from_toml(cls, path: str | Path) -> PipelineConfig:
        path = Path(path)
        try:
            data = tomllib.loads(path.read_text())
        except OSError as e:
            raise PipelineError(
                f"config {path}: cannot read ({e.strerror}); check the path"
            ) from None
        except tomllib.TOMLDecodeError as e:
            raise PipelineError(f"config {path}: not valid TOML ({e})") from None
        try:
            return cls.from_dict(data)
        except MapperError as e:
            raise PipelineError(f"config {path}: {e}") from None


@dataclass(frozen=True)
class FrameResult:
    """What one frame did. ``moved_frames`` counts frames re-placed after graph updates."""

    frame_id: int
    stamp: float
    n_points: int
    keyframe_id: int
    is_keyframe: bool
    moved_frames: int
    T_map_body: np.ndarray
    timings_ms: dict[str, float]
    cloud: FusedCloud | None = None
    #: What navigation refused while placing this frame (e.g. pose-graph factors of
    #: degenerate samples); the frame was still placed, at the last good estimate.
    notes: tuple[str, ...] = ()


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1e3


class DivePipeline:
    """Fusion -> pose graph -> voxel map, frame by frame. Single writer: not thread-safe."""

    def __init__(
        self,
        rig: Rig,
        config: PipelineConfig | None = None,
        occupancy_map: OccupancyMap | None = None,
    ) -> None:
        self.rig = rig
        self.config = config or PipelineConfig()
        self.fusion = OrthogonalFusion(rig, self.config.fusion)
        self.navigator = Navigator(rig, self.config.navigation)
        self._map = occupancy_map if occupancy_map is not None else OccupancyMap(self.config.map)
        # A resumed map keeps its frames; new frame ids continue after them.
        self._next_frame_id = max(self._map.frame_ids(), default=-1) + 1
        # Each frame hangs off one keyframe by a fixed relative pose, so that when the graph
        # moves the keyframe, every frame on it is re-placed rigidly with it.
        self._anchor: dict[int, tuple[int, np.ndarray]] = {}
        self._frames_of: dict[int, list[int]] = defaultdict(list)
        self.clouds: dict[int, FusedCloud] = {}
        self.stamps: dict[int, float] = {}
        self.timings: dict[str, list[float]] = defaultdict(list)
        self._last_stamp = -np.inf
        #: Frames that arrived before the first IMU sample and were not placed.
        self.frames_skipped = 0
        # Re-placement bookkeeping: the pose each frame is integrated at, and the poses the
        # graph has since moved frames to that the map has not caught up with.
        self._placed: dict[int, np.ndarray] = {}
        self._pending: dict[int, np.ndarray] = {}
        self._pending_kf: dict[int, np.ndarray] = {}  # moved keyframes, re-placement deferred
        # With defer_map: body points and fans of the frames the map has not seen yet.
        self._deferred: dict[int, tuple[np.ndarray, tuple[SonarFan, ...]]] = {}
        # Live previews (preview_pair): stamp -> (frame id, pose the map holds it at,
        # vertical ping's stamp).
        self._previews: dict[float, tuple[int, np.ndarray, float]] = {}
        #: Previewed frames, those moved when their navigation came, those whose pair
        #: never came (removed), and how far each one's content moved (m, latest 4096).
        self.preview_stats = {"previewed": 0, "moved": 0, "withdrawn": 0}
        self.preview_shifts_m: deque[float] = deque(maxlen=4096)
        tol = self.config.replace_tolerance_m
        self._tolerance = self._map.config.resolution / 2 if tol is None else tol
        self._reach = max(rig.horizontal.range_m, rig.vertical.range_m)
        self._replace_credit_ms = 0.0

    @property
    def map(self) -> OccupancyMap:
        """The voxel map. With ``defer_map`` it is refused while frames wait for
        :meth:`finish`: it would lack them, and nothing should act on such a map."""
        if self._deferred:
            raise PipelineError(
                f"map: {len(self._deferred)} frames wait for finish() (defer_map is set); "
                "call finish() before reading the map"
            )
        return self._map

    @property
    def frames_integrated(self) -> int:
        """Frames placed by this pipeline (in the map, or waiting for it with ``defer_map``)."""
        return len(self._anchor)

    def add_nav(self, sample: NavSample) -> str | None:
        """Feed one navigation sample (IMU, DVL or depth), in time order. Returns None when
        navigation used it, else why it was dropped (stale stamp, NaN, implausible)."""
        t0 = time.perf_counter()
        dropped = self.navigator.add_nav(sample)
        self.timings["navigation_ms"].append(_ms(t0))
        return dropped

    def _fans(self, h: FanGeometry, v: FanGeometry, cloud: FusedCloud) -> list[SonarFan]:
        fans = []
        for which, sonar, geom, first, runs in (
            ("horizontal", self.rig.horizontal, h, cloud.first_return_h, cloud.detections_h),
            ("vertical", self.rig.vertical, v, cloud.first_return_v, cloud.detections_v),
        ):
            fans.append(
                SonarFan(
                    T_body_sonar=self.rig.sonar_mount(which),
                    bearings=geom.bearings,
                    first_return=first,
                    vertical_aperture=geom.vertical_aperture,
                    min_range=max(geom.min_range, self.config.fusion.blanking_m),
                    max_range=geom.max_range,
                    beam_width=sonar.beamwidth_rad,
                    range_resolution=geom.range_resolution,
                    detections=runs,
                )
            )
        return fans

    def _check_time(self, stamp: float, what: str) -> None:
        if not np.isfinite(stamp):
            raise PipelineError(f"{what}.stamp: must be finite (got {stamp})")
        if stamp < self._last_stamp:
            raise PipelineError(
                f"{what}.stamp: {stamp:.6f} s is earlier than the previous frame "
                f"({self._last_stamp:.6f} s); feed frames in time order"
            )
        self._last_stamp = stamp

    def _waiting_for_navigation(self) -> bool:
        # Recordings often start the sonars before the IMU: such frames have no attitude to
        # be placed with, so they are counted and skipped rather than failing the dive.
        if self.navigator.ready:
            return False
        self.frames_skipped += 1
        return True

    def fuse(self, pair: SonarPair) -> tuple[FusedCloud, float]:
        """Fusion alone (pure, thread-safe): the cloud and its time in ms."""
        t0 = time.perf_counter()
        cloud = self.fusion.process(pair)
        return cloud, _ms(t0)

    def add_pair(
        self,
        pair: SonarPair,
        fused: tuple[FusedCloud, float] | None = None,
        T_map_body: np.ndarray | None = None,
    ) -> FrameResult | None:
        """Fuse one concurrent ping pair and place it in the map; None if it came before
        the first IMU sample (counted in ``frames_skipped``). ``fused`` is this pair's
        :meth:`fuse` result when it was computed ahead. With ``T_map_body`` (4, 4) the frame
        is placed there (e.g. a true pose, to evaluate the map without navigation error)
        and the pose graph neither sees nor moves it, as in :meth:`add_cloud`."""
        self._check_time(pair.stamp, "pair")
        previewed = self._previews.get(pair.stamp)
        if previewed is not None and previewed[2] != pair.vertical.stamp:
            self._withdraw_preview(pair.stamp)  # previewed with another vertical ping
        fixed = None if T_map_body is None else self._fixed_pose(T_map_body)
        if fixed is None and self._waiting_for_navigation():
            return None
        cloud, t_fusion = fused if fused is not None else self.fuse(pair)
        h, v = FanGeometry.of(pair.horizontal), FanGeometry.of(pair.vertical)
        return self._place_fused(pair.stamp, h, v, cloud, t_fusion, fixed)

    @staticmethod
    def _fixed_pose(T_map_body: np.ndarray) -> np.ndarray:
        T = np.asarray(T_map_body, dtype=np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise PipelineError("T_map_body: expected a finite 4x4 transform")
        return T

    def add_fused(self, fused: FusedPair) -> FrameResult | None:
        """Place a pair fused elsewhere (e.g. by :func:`fused_in_process`); the same as
        :meth:`add_pair` with that pair and its fusion result."""
        self._check_time(fused.stamp, "pair")
        if self._waiting_for_navigation():
            return None
        return self._place_fused(
            fused.stamp, fused.horizontal, fused.vertical, fused.cloud, fused.fusion_ms
        )

    def preview_pair(
        self,
        pair: SonarPair,
        fused: tuple[FusedCloud, float],
        imu_ahead: Sequence[ImuSample] = (),
    ) -> FrameResult | None:
        """Live maps: carve a pair fused ahead (its :meth:`fuse` result) at once, at the pose
        navigation predicts for it (:meth:`Navigator.preview_pose`: dead reckoning carried
        forward by the gyro of ``imu_ahead``, IMU samples received but not fed yet), before
        the navigation up to its stamp has come (a DVL reports every 125-250 ms).

        When the pair itself comes to :meth:`add_pair`, in time order, the frame keeps its
        id and joins the pose graph as any other; the map moves it to that pose when its
        content would shift by ``replace_tolerance_m`` or more, else leaves it (as it does
        for small moves of the graph); :meth:`finish` with ``exact`` places it exactly. A
        preview whose pair never comes is removed when a later frame comes. None (nothing
        done) with ``defer_map``, before the first IMU and depth samples, or for a stamp
        not after the previous frame's or already previewed. A pair previewed before it
        was decided (:meth:`OnlinePairer.tentative`) that is decided with another vertical
        ping is removed when that one comes."""
        stamp = float(pair.stamp)
        if self.config.defer_map or stamp <= self._last_stamp or stamp in self._previews:
            return None
        T = self.navigator.preview_pose(stamp, imu_ahead)
        if T is None:
            return None
        t0 = time.perf_counter()
        cloud, t_fusion = fused
        h, v = FanGeometry.of(pair.horizontal), FanGeometry.of(pair.vertical)
        fans = self._fans(h, v, cloud) if self.config.carve else []
        frame_id = self._next_frame_id
        self._map.integrate_frame(frame_id, T, cloud.points, fans)
        self._next_frame_id += 1
        self._previews[stamp] = (frame_id, T, float(pair.vertical.stamp))
        self.preview_stats["previewed"] += 1
        return FrameResult(
            frame_id=frame_id,
            stamp=stamp,
            n_points=len(cloud.points),
            keyframe_id=-1,
            is_keyframe=False,
            moved_frames=0,
            T_map_body=T,
            timings_ms={"fusion_ms": t_fusion, "preview_ms": _ms(t0)},
            cloud=cloud,
        )

    def _withdraw_previews(self, before: float) -> None:
        """Remove the previews stamped before ``before`` (s): their pairs never came."""
        for stamp in [t for t in self._previews if t < before]:
            self._withdraw_preview(stamp)

    def _withdraw_preview(self, stamp: float) -> None:
        fid, _, _ = self._previews.pop(stamp)
        self._map.remove_frame(fid)
        self.preview_stats["withdrawn"] += 1

    def _content_shift(self, new: np.ndarray, old: np.ndarray) -> np.ndarray:
        """How far frames' content moves between poses ``old`` and ``new`` (F, 4, 4), m:
        translation plus rotation at the sonar's reach."""
        cos = (np.einsum("nij,nij->n", new[:, :3, :3], old[:, :3, :3]) - 1.0) / 2.0
        shift = np.linalg.norm(new[:, :3, 3] - old[:, :3, 3], axis=1)
        return shift + np.arccos(np.clip(cos, -1.0, 1.0)) * self._reach

    def _place_fused(
        self,
        stamp: float,
        h: FanGeometry,
        v: FanGeometry,
        cloud: FusedCloud,
        t_fusion: float,
        fixed_pose: np.ndarray | None = None,
    ) -> FrameResult:
        fans = self._fans(h, v, cloud) if self.config.carve else []
        return self._integrate(
            stamp, cloud.points, fans, cloud, {"fusion_ms": t_fusion}, fixed_pose
        )

    def add_cloud(
        self, stamp: float, points_body: np.ndarray, T_map_body: np.ndarray | None = None
    ) -> FrameResult | None:
        """Place an already-fused body-frame cloud; at ``T_map_body`` if given, else at the
        navigation estimate (then it follows its keyframe when the graph moves it; None
        before the first IMU sample, as for :meth:`add_pair`)."""
        self._check_time(stamp, "cloud")
        points = np.asarray(points_body)
        if points.ndim != 2 or points.shape[1] != 3:
            raise PipelineError(f"points_body: expected shape (N, 3), got {points.shape}")
        fixed = None if T_map_body is None else self._fixed_pose(T_map_body)
        if fixed is None and self._waiting_for_navigation():
            return None
        return self._integrate(float(stamp), points.astype(np.float64), [], None, {}, fixed)

    def _integrate(
        self,
        stamp: float,
        points: np.ndarray,
        fans: list[SonarFan],
        cloud: FusedCloud | None,
        timings: dict[str, float],
        fixed_pose: np.ndarray | None,
    ) -> FrameResult:
        t0 = time.perf_counter()
        if fixed_pose is None:
            placement = self.navigator.add_frame(stamp, points if len(points) else None)
            notes = tuple(self.navigator.graph.pop_refused())
            T, keyframe_id, is_keyframe = (
                placement.T_map_body,
                placement.keyframe_id,
                placement.is_keyframe,
            )
        else:  # placed by the caller: the pose graph neither sees nor moves it
            T, keyframe_id, is_keyframe = np.asarray(fixed_pose, np.float64), -1, False
            notes = ()
        timings["graph_ms"] = _ms(t0)

        t0 = time.perf_counter()
        # a previewed pair (a cloud, with no fans, never is) keeps its frame
        preview = None
        if fixed_pose is None and cloud is not None:
            preview = self._previews.pop(stamp, None)
        if self._previews:
            self._withdraw_previews(stamp)
        placed_at = T
        if preview is not None:
            frame_id, placed_at, _ = preview
            shift = float(self._content_shift(T[None], placed_at[None])[0])
            self.preview_shifts_m.append(shift)
            if shift >= self._tolerance:
                self._map.move_frames({frame_id: T})
                placed_at = T
                self.preview_stats["moved"] += 1
        else:
            frame_id = self._next_frame_id
            self._next_frame_id += 1
            if self.config.defer_map:
                self._deferred[frame_id] = (points, tuple(fans))
            else:
                self._map.integrate_frame(frame_id, T, points, fans)
        timings["map_ms"] = _ms(t0)
        if fixed_pose is None:
            self._anchor[frame_id] = (placement.keyframe_id, placement.T_keyframe_frame)
            self._frames_of[placement.keyframe_id].append(frame_id)
            if frame_id not in self._deferred:
                self._placed[frame_id] = placed_at
        else:
            self._anchor[frame_id] = (-1, T)
        self.stamps[frame_id] = stamp
        if cloud is not None and self.config.keep_clouds:
            self.clouds[frame_id] = cloud

        t0 = time.perf_counter()
        moved = self._replace_moved(self.config.replace_budget_ms)
        timings["replace_ms"] = _ms(t0)
        for key, value in timings.items():
            self.timings[key].append(value)
        if cloud is not None:
            for key, value in cloud.timings_ms.items():
                self.timings[f"fusion.{key}"].append(value)
        return FrameResult(
            frame_id=frame_id,
            stamp=stamp,
            n_points=len(points),
            keyframe_id=keyframe_id,
            is_keyframe=is_keyframe,
            moved_frames=moved,
            T_map_body=T,
            timings_ms=timings,
            cloud=cloud,
            notes=notes,
        )

    def _replace_moved(self, budget_ms: float | None = None) -> int:
        """Queue the frames of moved keyframes, then re-place the most displaced ones within
        ``budget_ms`` (None: all). Returns the number of frames re-placed."""
        moved = self.navigator.pop_moved_keyframes()
        if budget_ms is not None and budget_ms <= 0:
            # Deferred: keep each moved keyframe's latest pose; its frames are worked out
            # once, when re-placement happens (a loop closure moves every keyframe).
            self._pending_kf.update(moved)
            return 0
        if self._pending_kf:
            moved = {**self._pending_kf, **moved}
            self._pending_kf.clear()
        for kf, T_map_kf in moved.items():
            for fid in self._frames_of.get(kf, ()):
                if fid in self._placed:  # not deferred (defer_map): the map holds it
                    self._pending[fid] = T_map_kf @ self._anchor[fid][1]
        if not self._pending:
            return 0
        ids = np.fromiter(self._pending, dtype=np.int64, count=len(self._pending))
        new = np.stack([self._pending[i] for i in ids])
        old = np.stack([self._placed[i] for i in ids])
        shift = self._content_shift(new, old)
        for fid in ids[shift < self._tolerance]:
            del self._pending[fid]
        order = ids[shift >= self._tolerance][np.argsort(-shift[shift >= self._tolerance])]
        if budget_ms is None:  # all at once, so the map can take its bulk path
            batch = {int(fid): self._pending.pop(int(fid)) for fid in order}
            self._map.move_frames(batch, processes=self.config.rebuild_processes)
            self._placed.update(batch)
            return len(batch)
        self._replace_credit_ms = min(self._replace_credit_ms + budget_ms, 4 * budget_ms)
        done = 0
        for fid in order:
            if self._replace_credit_ms <= 0:
                break
            t0 = time.perf_counter()
            T = self._pending.pop(int(fid))
            self._map.move_frames({int(fid): T})
            self._placed[int(fid)] = T
            self._replace_credit_ms -= _ms(t0)
            done += 1
        return done

    @property
    def frames_pending_replacement(self) -> int:
        """Frames the graph moved that the map has not re-placed yet, and with ``defer_map``
        the frames waiting for :meth:`finish`: those whose current pose the map lacks."""
        deferred = {
            fid
            for kf in self._pending_kf
            for fid in self._frames_of.get(kf, ())
            if fid in self._placed
        }
        return len(deferred | self._pending.keys()) + len(self._deferred)

    def frame_pose(self, frame_id: int) -> np.ndarray:
        """Current ``T_map_body`` of an integrated frame."""
        kf, T_rel = self._anchor[frame_id]
        return T_rel if kf < 0 else self.navigator.keyframe_pose(kf) @ T_rel

    def finish(
        self,
        pool: Executor | None = None,
        alongside: Callable[[], _T] | None = None,
        exact: bool = False,
    ) -> _T | None:
        """Final optimisation, then re-place every frame still pending and, with
        ``defer_map``, integrate the deferred frames at their final poses in one bulk call
        (its time is recorded as the ``finish_ms`` stage), on the workers of ``pool`` when
        given (:func:`mapper.voxel.rebuild_pool.rebuild_pool`, started early).

        ``alongside`` runs on a thread of this process from the moment every pose is final
        while the frames are carved: work that needs the poses but not the map (e.g.
        writing the clouds), which the rebuild's workers then wait for less. Its result is
        returned and its exception raised here.

        With ``exact`` every frame in the map that the graph moved at all is re-placed,
        also those that moved less than ``replace_tolerance_m`` (left in place while
        mapping live): the map is then the one a reconstruction of the same dive builds,
        voxel for voxel, at the cost of re-placing nearly every frame once."""
        t0 = time.perf_counter()
        self._withdraw_previews(np.inf)
        self.navigator.finish()
        # Before the deferred frames join the map: what the graph reported moving is then
        # applied to the frames already in it only, and the new ones go in at their
        # current poses, which already hold every move.
        self._replace_moved()
        if exact:
            now = {fid: self.frame_pose(fid) for fid in self._placed}
            stale = {fid: T for fid, T in now.items() if not np.array_equal(T, self._placed[fid])}
            if stale:
                self._map.move_frames(stale, processes=self.config.rebuild_processes)
                self._placed.update(stale)
        with ThreadPoolExecutor(1) if alongside is not None else nullcontext() as side:
            beside = side.submit(alongside) if alongside is not None else None
            if self._deferred:
                frames = {
                    fid: (self.frame_pose(fid), pts, fans)
                    for fid, (pts, fans) in self._deferred.items()
                }
                self._map.integrate_frames(
                    frames, processes=self.config.rebuild_processes, pool=pool
                )
                self._placed.update(
                    (fid, T) for fid, (T, _, _) in frames.items() if self._anchor[fid][0] >= 0
                )
                self._deferred.clear()
        self.timings["finish_ms"].append(_ms(t0))
        return beside.result() if beside is not None else None

    def stage_ms(self) -> dict[str, float]:
        """Median time per call of each stage (ms)."""
        return {k: float(np.median(v)) for k, v in self.timings.items() if v}


def merge_streams(
    pairs: Iterable[SonarPair], nav: Iterable[NavSample], nav_time_offset: float = 0.0
) -> Iterator[SonarPair | NavSample]:
    """Interleave pairs and nav samples by time; nav first on ties, so a ping sees the
    navigation up to its own time. Nav samples carry sensor stamps, which are
    ``nav_time_offset`` (s, the rig's ``nav_time_offset_s``) behind sonar time. Each input
    must already be in time order."""
    keyed_pairs = ((p.stamp, 1, i, p) for i, p in enumerate(pairs))
    keyed_nav = ((s.stamp + nav_time_offset, 0, i, s) for i, s in enumerate(nav))
    for _, _, _, item in heapq.merge(keyed_nav, keyed_pairs, key=lambda k: (k[0], k[1], k[2])):
        yield item


def run(
    pipeline: DivePipeline,
    stream: Iterable[SonarPair | NavSample],
    on_frame: Callable[[FrameResult], None] | None = None,
) -> int:
    """Feed a merged stream through the pipeline; returns the number of frames placed.

    Fusion needs nothing but the pair, so it runs one thread ahead of the pose graph and the
    map: on two cores the next frame is fused while this one is carved. The order in which
    frames reach the graph and the map is unchanged, so the result is the same. Items that
    are already :class:`FusedPair` (e.g. from :func:`fused_in_process`) are placed as they
    come.
    """
    n = 0
    ahead: deque = deque()  # (item, future of its fusion or None), in stream order
    pairs_ahead = 0

    def place_first() -> None:
        nonlocal n, pairs_ahead
        item, fused = ahead.popleft()
        if isinstance(item, FusedPair):
            result = pipeline.add_fused(item)
        elif fused is None:
            pipeline.add_nav(item)
            return
        else:
            pairs_ahead -= 1
            result = pipeline.add_pair(item, fused.result())
        if result is not None:
            n += 1
            if on_frame is not None:
                on_frame(result)

    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="fusion") as pool:
        for item in stream:
            if isinstance(item, SonarPair):
                ahead.append((item, pool.submit(pipeline.fuse, item)))
                pairs_ahead += 1
            else:
                ahead.append((item, None))
            # One pair fuses while everything before it is placed; with no pair fusing here,
            # nothing waits.
            while ahead and (pairs_ahead > 1 or pairs_ahead == 0):
                place_first()
        while ahead:
            place_first()
    return n
