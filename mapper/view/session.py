"""The live view of one dive: what the pipeline hands over, and when it is published.

:class:`DiveView` is the observer of :mod:`mapper.observer` (``reconstruct``, ``view``) and
of the service (``serve``). Its pipeline-side methods copy what a stream needs and offer a
job to the :class:`~mapper.view.publisher.Publisher`, each stream at most at its rate of
:class:`~mapper.view.config.ViewConfig`; messages are built and sent on the publisher's
thread. Nothing here raises into the pipeline.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from typing import Any

import numpy as np

from mapper.sonar import SonarPair
from mapper.transforms import apply
from mapper.view import messages as msg
from mapper.view.channels import WHICH, ViewSinks
from mapper.view.config import ViewConfig
from mapper.view.fan import fan_display, fan_points, polar_display
from mapper.view.mirror import MapMirror
from mapper.view.publisher import Publisher, RateGate
from mapper.voxel.config import OCCUPIED

log = logging.getLogger("mapper.view")

#: Poses per trajectory message (longer tracks are thinned evenly).
MAX_POSES = 2000


def _thin(T: np.ndarray, n: int = MAX_POSES) -> np.ndarray:
    if len(T) <= n:
        return T
    idx = np.linspace(0, len(T) - 1, n).round().astype(np.int64)
    return T[idx]


def _aligned(
    truth: tuple[np.ndarray, np.ndarray], stamp0: float, T_est0: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The true track in the map frame: the map starts at the vehicle's first pose, the
    truth is in the scene's frame; they are tied at the first frame by x, y and heading only
    (as ``mapper reconstruct``'s report does), so the view shows the drift."""
    from mapper.transforms import planar_alignment

    t, T = truth
    i = int(np.argmin(np.abs(t - stamp0)))
    return t, planar_alignment(T_est0, T[i]) @ T


class DiveView:
    """Publishes one dive to ``sinks``; ``rig`` gives the sonar mounts (``T_body_sonar``)."""

    def __init__(self, sinks: ViewSinks, rig: Any, config: ViewConfig | None = None) -> None:
        self.sinks = sinks
        self.config = config or ViewConfig()
        self.publisher = Publisher(self.config.queue)
        self._gate = RateGate()
        self._mirror = MapMirror()  # publisher thread only
        self._lock = threading.Lock()  # pipeline-side state shared with image readers
        self.set_rig(rig)
        self._map_since = 0
        self._map_reset: int | None = None
        self._runs: OrderedDict[float, tuple[np.ndarray, np.ndarray]] = OrderedDict()
        self._waiting_pair: SonarPair | None = None
        #: the map comes from a service's change feed (:func:`follow_store`), not from the
        #: pipeline handed to :meth:`frame`, whose map is then never read on its thread
        self.map_from_feed = False
        # placed poses and keyframes, for when the graph is not at hand or has none
        self._track: list[np.ndarray] = []
        self._keyframes: list[np.ndarray] = []
        self._truth: tuple[np.ndarray, np.ndarray] | None = None
        self.latest_stamp = -np.inf
        self._first: tuple[float, np.ndarray] | None = None
        self.done = threading.Event()
        self.frames = 0
        #: seconds the pipeline's thread spent in this view's calls (its cost to the map)
        self.pipeline_s = 0.0

    def set_rig(self, rig: Any) -> None:
        """The rig mapped with (its sonar mounts place the fans)."""
        self.rig = rig
        self._mounts = {w: rig.sonar_mount(w) for w in WHICH}

    # ------------------------------------------------------------ pipeline side
    def opened(self, log_path: Any, dive_log: Any) -> None:
        """A log is open: its rig (the mounts) is the one mapped with, and a background
        reader decodes every n-th sonar pair from it at the image rate (the offline job's
        fusion runs in child processes, which send no images back)."""
        from mapper.view.log_images import LogImages

        self.set_rig(dive_log.rig)
        try:
            LogImages(self, str(log_path), dive_log).start()
        except Exception:  # the map goes on without its images
            log.exception("view: no images from %s", log_path)

    def set_truth(self, stamps: np.ndarray, T_map_body: np.ndarray) -> None:
        """The true ``T_map_body`` (K, 4, 4) at ``stamps``, in the mapping frame."""
        with self._lock:
            self._truth = (np.asarray(stamps, np.float64), np.asarray(T_map_body, np.float64))

    def truth_from(self, dive_log: Any) -> None:
        """The log's ground truth, if it has any (simulated dives)."""
        from mapper.eval.trajectory import poses_from_samples

        samples = dive_log.ground_truth()
        if samples:
            self.set_truth(*poses_from_samples(samples))

    def pair(self, pair: SonarPair) -> None:
        """A sonar pair arrived (ingest, replay or a log reader); published at the image
        rate with the detections of its frame once that frame is placed."""
        if not self._gate.due("image", self.config.image_hz):
            return
        with self._lock:
            runs = self._runs.get(float(pair.stamp))
            if runs is None:
                self._waiting_pair = pair
                return
        self._offer_images(pair, runs)

    def frame(self, result: Any, pipeline: Any = None) -> None:
        """A frame was placed; ``pipeline`` (a DivePipeline in this process) gives the
        graph's current track and the map's changes, else the placed poses are shown."""
        t0 = time.perf_counter()
        try:
            self._frame(result, pipeline)
        except Exception:  # the map goes on without its view
            log.exception("view: frame %s", getattr(result, "frame_id", "?"))
        self.pipeline_s += time.perf_counter() - t0

    def _frame(self, result: Any, pipeline: Any) -> None:
        stamp, T = float(result.stamp), np.array(result.T_map_body, np.float64)
        cloud = result.cloud
        self.frames += 1
        if self._first is None:
            self._first = (stamp, T)
        with self._lock:
            self.latest_stamp = max(self.latest_stamp, stamp)
            if cloud is not None:
                self._runs[stamp] = (cloud.detections_h, cloud.detections_v)
                while len(self._runs) > 64:
                    self._runs.popitem(last=False)
            waiting = self._waiting_pair
            if waiting is not None and float(waiting.stamp) <= stamp:
                self._waiting_pair = None
        if waiting is not None and cloud is not None and float(waiting.stamp) == stamp:
            self._offer_images(waiting, (cloud.detections_h, cloud.detections_v))
        self._track.append(T)
        if result.is_keyframe:
            self._keyframes.append(T)
        if self._gate.due("frame", self.config.frame_hz):
            self._offer_frame(stamp, T, cloud)
        deferred = pipeline is not None and pipeline.config.defer_map
        if deferred and cloud is not None and len(cloud.points):
            res = pipeline.config.map.resolution
            pts = apply(T, cloud.points)
            self.publisher.offer("map_preview", lambda: self._mirror.add_hits(pts, res))
        if self._gate.due("map", self.config.map_hz):
            if pipeline is not None and not deferred and not self.map_from_feed:
                self.map_changes(pipeline.map.export_changes, stamp)
            elif deferred:
                self.publisher.offer("map", lambda: self._publish_map(stamp))
        if self._gate.due("trajectory", self.config.trajectory_hz):
            self._offer_trajectory(stamp, T, pipeline)

    def map_changes(self, export, stamp: float) -> None:
        """Publish the map's changes: ``export(since)`` is ``OccupancyMap.export_changes``
        of the map (or of a consistent replica of it); called at the map rate."""
        ch = export(self._map_since)
        full = ch["reset_version"] != self._map_reset
        if full and self._map_since:
            ch = export(0)

        def job() -> None:
            self._mirror.apply(ch, full=full)
            self._publish_map(stamp)

        # Only a handed-over change moves the mark: a dropped one is sent again next time.
        if self.publisher.offer("map", job):
            self._map_since, self._map_reset = int(ch["version"]), ch["reset_version"]

    @property
    def map_version(self) -> int:
        """The map version the view has published (-1: none yet)."""
        return self._mirror.version

    def restart_map(self) -> None:
        """The next :meth:`map_changes` sends the whole map (the map was replaced)."""
        self._map_since, self._map_reset = 0, None

    def finished(self, pipeline: Any) -> None:
        """The final map and track; these wait for room in the queue (up to 30 s)."""
        try:
            self._finished(pipeline)
        except Exception:  # the job's artefacts matter more than its view
            log.exception("view: the final map")
        self.done.set()

    def _finished(self, pipeline: Any) -> None:
        stamp = self.latest_stamp if np.isfinite(self.latest_stamp) else 0.0
        ch = pipeline.map.export_changes(0)

        def job() -> None:
            self._mirror.apply(ch, full=True)
            self._publish_map(stamp)

        self.publisher.offer("map", job, wait=30.0)
        last = max(pipeline.stamps, default=None)  # the track ends at the last frame
        T_last = None if last is None else pipeline.frame_pose(last)
        self._offer_trajectory(stamp, T_last, pipeline, wait=30.0)

    def close(self) -> None:
        """Publish what is queued, then close the MCAP file and the server."""
        self.done.set()
        self.publisher.close()
        self.sinks.close()

    # ------------------------------------------------------------ jobs (publisher thread)
    def _offer_frame(self, stamp: float, T: np.ndarray, cloud: Any) -> None:
        pts = val = None
        if cloud is not None:
            pts = cloud.points
            val = cloud.cost if self.config.cloud_color == "cost" else cloud.intensity
        name = self.config.cloud_color

        def job() -> None:
            ns = msg.stamp_ns(stamp)
            self.sinks.log("/tf", msg.transforms(stamp, T, self._mounts), ns)
            if pts is not None:
                self.sinks.log("/cloud", msg.point_cloud(stamp, msg.BODY, pts, val, name), ns)

        self.publisher.offer("frame", job)

    def _offer_images(self, pair: SonarPair, runs: tuple[np.ndarray, np.ndarray]) -> None:
        stamp = float(pair.stamp)

        def job() -> None:
            ns = msg.stamp_ns(stamp)
            for which, image, det in (
                ("horizontal", pair.horizontal, runs[0]),
                ("vertical", pair.vertical, runs[1]),
            ):
                w, frame = WHICH[which], msg.SONAR_FRAME[which]
                for kind, shown in (
                    ("polar", polar_display(image, det)),
                    ("fan", fan_display(image, det)),
                ):
                    self.sinks.log(
                        f"/sonar/{w}/{kind}", msg.raw_image(stamp, frame, shown.pixels), ns
                    )
                    self.sinks.log(
                        f"/sonar/{w}/{kind}/detections",
                        msg.detections(stamp, shown.detections, f"{which} CFAR"),
                        ns,
                    )
                pts, inten = fan_points(image)
                self.sinks.log(
                    f"/sonar/{w}/fan3d", msg.point_cloud(stamp, frame, pts, inten, "intensity"), ns
                )

        self.publisher.offer("images", job)

    def _publish_map(self, stamp: float) -> None:
        ns = msg.stamp_ns(stamp)
        grid = self._mirror.grid(self.config.cells, self.config.max_cells)
        if grid is None:
            return
        self.sinks.log("/map/voxels", msg.voxel_grid(stamp, grid), ns)
        keys, _ = self._mirror.voxels((OCCUPIED,))
        centres = (keys + 0.5) * self._mirror.resolution
        self.sinks.log(
            "/map/occupied", msg.point_cloud(stamp, msg.MAP, centres, centres[:, 2], "z"), ns
        )

    def _offer_trajectory(
        self, stamp: float, T_now: np.ndarray | None, pipeline: Any, wait: float = 0.0
    ) -> None:
        closures: list[tuple[int, int]] = []
        dr = None
        est = np.array(self._track, np.float64).reshape(-1, 4, 4)
        kf = np.array(self._keyframes, np.float64).reshape(-1, 4, 4)
        if pipeline is not None:
            nav = pipeline.navigator
            graph = np.array(nav.graph.poses(), np.float64, copy=True).reshape(-1, 4, 4)
            if len(graph):  # frames placed at given poses (no graph) keep the placed track
                kf = graph
                est = kf if T_now is None else np.concatenate([kf, T_now[None]])
                closures = [(int(c["i"]), int(c["j"])) for c in nav.loop_log]
            dr = nav.dead_reckoning()[1]
        with self._lock:
            truth = self._truth
        first = self._first

        def job() -> None:
            ns = msg.stamp_ns(stamp)
            true = None
            if truth is not None and first is not None:
                t, T_true = _aligned(truth, *first)
                true = T_true[t <= stamp]
            if len(est):
                self.sinks.log("/trajectory/estimated", msg.poses_in_frame(stamp, _thin(est)), ns)
            if dr is not None and len(dr):
                self.sinks.log(
                    "/trajectory/dead_reckoning", msg.poses_in_frame(stamp, _thin(dr)), ns
                )
            if true is not None and len(true):
                self.sinks.log("/trajectory/truth", msg.poses_in_frame(stamp, _thin(true)), ns)
            pos = kf[:, :3, 3]
            segs = [(pos[i], pos[j]) for i, j in closures if max(i, j) < len(pos)]
            self.sinks.log("/graph", msg.graph_scene(stamp, pos, segs), ns)

        self.publisher.offer("trajectory", job, wait=wait)

    def stats(self) -> dict:
        """Jobs published, dropped (queue full) and failed, per stream; the time the
        pipeline's thread spent in the view and the publisher thread's CPU time (s)."""
        p = self.publisher
        return {
            "published": dict(p.published),
            "dropped": dict(p.dropped),
            "failed": dict(p.failed),
            "frames": self.frames,
            "pipeline_s": self.pipeline_s,
            "publisher_cpu_s": p.busy_s,
        }
