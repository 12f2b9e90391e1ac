"""Read dive logs: sonar ping pairs matched by time, merged navigation, ground truth, scene.

Both ROS 1 bags (``*.bag``) and ROS 2 bags (a directory, or a ``.db3`` / ``.mcap`` file inside
one) are read through ``rosbags.highlevel.AnyReader``, which deserialises each message with
the definition embedded in the bag. Every failure -- a missing or truncated file, a missing
sonar topic, an unexpected message type, an undecodable image, a size disagreement, a
non-finite navigation value -- is raised as one :class:`~mapper.logs.errors.LogError` that
names the file, topic and message.
"""

from __future__ import annotations

import heapq
import json
import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image
from scipy.spatial.transform import Rotation

from mapper.logs import schema
from mapper.logs.bag1_layout import bounded_decompressor, check_layout
from mapper.logs.bag1_messages import connection_messages
from mapper.logs.codec import (
    MAX_PING_PIXELS,
    NS_PER_S,
    ImageDecodeError,
    centideg_to_bearings,
    decode_image,
    header_stamp_ns,
    ns_to_stamp,
    ranges_from_resolution,
    reversed_columns,
)
from mapper.logs.errors import LogArgumentError, LogError
from mapper.logs.imu_wire import ImuColumns, imu_columns
from mapper.logs.schema import Topics, ros1_name
from mapper.measurements import DepthSample, DvlSample, ImuSample, NavSample, PoseSample
from mapper.rig import Rig, SonarConfig, default_rig
from mapper.sonar import PolarImage, SonarError, SonarPair

# Fields the reader uses, per message type: a bag whose own definition lacks one is refused
# at open, naming the field, instead of failing deep inside a loop.
_REQUIRED_FIELDS = {
    schema.OCULUS_PING: (
        "header",
        "bearings",
        "range_resolution",
        "num_ranges",
        "num_beams",
        "ping",
    ),
    schema.IMU: (
        "header",
        "orientation",
        "orientation_covariance",
        "angular_velocity",
        "linear_acceleration",
    ),
    schema.RTI_DVL: ("header", "velocity", "altitude"),
    schema.BAR30_DEPTH: ("header", "pressure_abs", "depth"),
    schema.ODOMETRY: ("header", "pose", "twist"),
    schema.STRING: ("data",),
}


MAX_GYRO_RAD_S = 35.0
"""rad/s; no vehicle IMU measures more (the VN100's range is 2000 deg/s = 34.9 rad/s)."""
MAX_ACCEL_M_S2 = 160.0
"""m/s^2; 16 g, the VN100's accelerometer range."""
MAX_SCENE_BYTES = 4 << 20
"""Bytes of a scene record (JSON); the largest built-in scene needs a few kB."""
MAX_SCENE_DEPTH = 16
"""Nesting depth of a scene record; the simulator writes at most 4 (rig matrices)."""
QUAT_NORM_TOLERANCE = 0.01
"""A logged quaternion whose norm is off by more than this is not a rotation (float32
rounding and driver normalisation stay far below it); within it, it is passed on as recorded."""
_WHY_GYRO = f"angular_velocity beyond {MAX_GYRO_RAD_S} rad/s"
_WHY_ACCEL = f"linear_acceleration beyond {MAX_ACCEL_M_S2} m/s^2"
_WHY_QUAT = f"orientation not a unit quaternion (norm off by > {QUAT_NORM_TOLERANCE})"


def _not_unit(quat: Sequence[float]) -> bool:
    """Whether a quaternion's norm (summed exactly) is off 1 by more than the tolerance."""
    return abs(math.sqrt(math.fsum(c * c for c in quat)) - 1.0) > QUAT_NORM_TOLERANCE


def nearest(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each stamp of ``a``, the index into ``b`` of its nearest stamp and the distance
    (s). Ties go to the earlier stamp, then to the lower index, so the answer never depends
    on stamps that come later. ``b`` must not be empty; neither needs to be sorted."""
    order = np.argsort(b, kind="stable")
    bs = b[order]
    k = np.searchsorted(bs, a, side="left")  # bs[k - 1] < a <= bs[k]
    lo = np.clip(k - 1, 0, bs.size - 1)
    hi = np.clip(k, 0, bs.size - 1)
    d_lo, d_hi = np.abs(a - bs[lo]), np.abs(bs[hi] - a)
    pick = np.where(d_hi < d_lo, hi, lo)
    pick = np.searchsorted(bs, bs[pick], side="left")  # the first of equal stamps
    return order[pick], np.minimum(d_lo, d_hi)


def match_pairs(h_stamps: np.ndarray, v_stamps: np.ndarray, slop: float) -> list[tuple[int, int]]:
    """Pair horizontal ping ``i`` with vertical ping ``j`` when each is the other's nearest
    in time (mutual nearest neighbours, ties to the earlier ping) and they are at most
    ``slop`` apart; every other ping stays unpaired. Each pairing depends only on the pings
    within its own time difference, never on a chain of neighbours, so a live pairer
    (:class:`mapper.devices.ping_pairing.OnlinePairer`) decides exactly as this does, as soon
    as both streams have passed the pair. Returns pairs sorted by ``i``. Stamps in seconds.
    """
    h = np.asarray(h_stamps, dtype=np.float64)
    v = np.asarray(v_stamps, dtype=np.float64)
    if slop < 0 or not math.isfinite(slop):
        raise LogError(f"slop: must be a finite number of seconds >= 0 (got {slop})")
    if h.size == 0 or v.size == 0:
        return []
    nn_v, d = nearest(h, v)
    nn_h, _ = nearest(v, h)
    mutual = (nn_h[nn_v] == np.arange(h.size)) & (d <= slop)
    return [(int(i), int(nn_v[i])) for i in np.flatnonzero(mutual)]


@dataclass(frozen=True)
class TopicSummary:
    """One topic of a log: ROS 1 type name, count, first/last bag time (s), mean rate (Hz)."""

    topic: str
    msgtype: str
    count: int
    first: float
    last: float
    rate_hz: float
    role: str | None


@dataclass(frozen=True)
class LogSummary:
    """What ``mapper inspect`` prints."""

    path: str
    format: str
    start: float
    end: float
    duration: float
    topics: tuple[TopicSummary, ...]
    n_pairs_estimate: int
    missing: tuple[str, ...]

    def table(self) -> str:
        """A plain-text table: one row per topic, then duration, pairs and missing roles."""
        head = ("topic", "type", "role", "count", "rate Hz", "first s", "last s")
        rows = [
            (
                t.topic,
                t.msgtype,
                t.role or "-",
                str(t.count),
                f"{t.rate_hz:.2f}" if t.count > 1 else "-",
                f"{t.first:.3f}",
                f"{t.last:.3f}",
            )
            for t in self.topics
        ]
        widths = [max(len(r[k]) for r in [head, *rows]) for k in range(len(head))]
        right = {3, 4, 5, 6}

        def fmt(r: tuple[str, ...]) -> str:
            return "  ".join(
                c.rjust(w) if k in right else c.ljust(w)
                for k, (c, w) in enumerate(zip(r, widths, strict=True))
            ).rstrip()

        lines = [
            f"{self.path} ({self.format}): {len(self.topics)} topics, "
            f"{sum(t.count for t in self.topics)} messages, {self.duration:.3f} s "
            f"({self.start:.3f} .. {self.end:.3f})",
            fmt(head),
            fmt(tuple("-" * w for w in widths)),
            *(fmt(r) for r in rows),
            f"sonar pairs (estimate): {self.n_pairs_estimate}",
        ]
        if self.missing:
            lines.append("missing: " + ", ".join(self.missing))
        return "\n".join(lines)


def _bound_chunks(bag, chunks: dict[int, tuple[str, int]], label: str) -> None:
    """Make each compressed chunk of an open rosbags ROS 1 reader decompress to no more
    than its declared size (and refuse it if it holds another size)."""
    for pos, chunk in list(bag.chunks.items()):
        compression, size = chunks[pos]
        if compression != "none":
            bag.chunks[pos] = chunk._replace(
                decompressor=bounded_decompressor(compression, size, label, pos)
            )


def _is_ros2(path: Path) -> bool:
    return path.is_dir() or path.suffix in (".db3", ".mcap")


def _finite(topic: str, idx: int, stamp: float, field: str, values) -> None:
    arr = np.asarray(values, dtype=np.float64)
    if not np.isfinite(arr).all():
        raise LogError(
            f"{topic}: message {idx} at stamp {stamp:.6f} s has a non-finite {field} "
            f"({np.array2string(arr, precision=4)}); the recording is damaged"
        )


@dataclass(frozen=True)
class LogIndex:
    """What one opening of a log learned that another process opening the same files can
    reuse (picklable): each ROS 1 file's verified record layout, keyed by path, with the
    size and modification time (ns) it was verified at, and the sonar topics' header stamps
    (s). :meth:`DiveLog.open` re-verifies any file whose size or time differ."""

    layouts: dict[str, tuple[int, int, dict[int, tuple[str, int]]]]
    sonar_stamps: dict[str, np.ndarray]


def _signature(path: Path) -> tuple[int, int]:
    st = path.stat()
    return st.st_size, st.st_mtime_ns


class DiveLog:
    """A dive log opened for reading. Use :meth:`open`; close with :meth:`close` or ``with``.

    Opening validates the file, the presence of both sonar topics and the message type (and
    the fields the reader needs) on every known topic that is present. Contents -- images
    and navigation values -- are checked as they are read.
    """

    def __init__(self, path: Path, rig: Rig, topics: Topics, reader, depth_from_pressure: bool):
        self.path = path
        self.rig = rig
        self.topics = topics
        self.depth_from_pressure = depth_from_pressure
        self._reader = reader
        self._conns: dict[str, list] = {}
        for c in reader.connections:
            self._conns.setdefault(c.topic, []).append(c)
        self._times: dict[str, np.ndarray] | None = None
        #: Navigation samples :meth:`nav` dropped as implausible: "topic: reason" -> count.
        self.dropped: dict[str, int] = {}
        self._sonar_stamps: dict[str, np.ndarray] | None = None
        # the decoded navigation streams and their drop counts, kept after the first read:
        # a reconstruction's preflight and its pipeline both walk them
        self._nav: tuple[list[list[NavSample]], dict[str, int]] | None = None
        self._layouts: dict[str, tuple[int, int, dict[int, tuple[str, int]]]] = {}

    # -- opening ---------------------------------------------------------------------------
    @classmethod
    def open(
        cls,
        path: str | Path | Sequence[str | Path],
        rig: Rig | None = None,
        topics: Topics | None = None,
        *,
        depth_from_pressure: bool = True,
        known: LogIndex | None = None,
    ) -> DiveLog:
        """Open a log. ``rig`` defaults to the built-in rig, ``topics`` to the rig's.

        ``path`` is a ROS 1 ``.bag``, a ROS 2 bag (directory, ``.db3`` or ``.mcap``), or a
        list of ROS 1 bags split from one recording (read as one log, merged by time).
        ``depth_from_pressure``: depth comes from ``pressure_abs`` through the rig's water
        density and atmospheric pressure (the driver's own ``depth`` field assumes salt
        water unless configured); ``False`` uses the logged ``depth`` field.
        ``known``: another opening's :meth:`index` of the same files, so that a worker
        process skips what was verified and indexed there (files changed since are
        verified again).
        """
        from rosbags.highlevel import AnyReader

        paths = [Path(p) for p in ([path] if isinstance(path, str | Path) else path)]
        if not paths:
            raise LogError("path: no dive log given")
        rig = rig or default_rig()
        topics = topics or Topics.from_rig(rig)
        for p in paths:
            if not p.exists():
                raise LogError(f"{p}: no such file or directory")
        if len(paths) > 1 and any(_is_ros2(p) or p.suffix != ".bag" for p in paths):
            raise LogError(
                f"{paths[0]}: several files can only be read together if all are ROS 1 .bag files"
            )
        label = paths[0] if len(paths) == 1 else Path(f"{paths[0]} (+{len(paths) - 1} more)")
        bag_paths = [
            p.parent if p.is_file() and p.suffix in (".db3", ".mcap") else p for p in paths
        ]
        ros2 = _is_ros2(paths[0])
        kind = "ROS 2 bag" if ros2 else "ROS 1 bag"
        # rosbags trusts the index; the record walk refuses lengths and sizes that do not fit
        # (naming the offset) before anything is read or allocated.
        verified: dict[str, tuple[int, int, dict[int, tuple[str, int]]]] = {}
        # A ROS 2 bag has no layout check, nor a signature to trust another's index by.
        unchanged = known is not None and not ros2
        for p in [] if ros2 else paths:
            sig = _signature(p)
            seen = known.layouts.get(str(p)) if known is not None else None
            if seen is not None and seen[:2] == sig:
                chunks = seen[2]
            else:
                chunks, unchanged = check_layout(p, str(p)), False
            verified[str(p)] = (*sig, chunks)
        layouts = [v[2] for v in verified.values()]
        try:
            reader = AnyReader(bag_paths, default_typestore=schema.typestore(ros2))
            reader.open()
            for sub, p, chunks in zip(reader.readers, paths, layouts, strict=False):
                _bound_chunks(sub, chunks, str(p))
        except Exception as e:  # noqa: BLE001 - any failure here means an unreadable file
            raise LogError(
                f"{label}: not a readable {kind} ({type(e).__name__}: {e}); the file may be "
                "truncated or corrupt (a ROS 1 bag cut short loses its index; `rosbag reindex` "
                "can rebuild it)"
            ) from None
        path = label
        log = cls(path, rig, topics, reader, depth_from_pressure)
        log._layouts = verified
        sonars = (topics.horizontal, topics.vertical)
        if unchanged and all(t in known.sonar_stamps for t in sonars):
            log._sonar_stamps = {t: known.sonar_stamps[t] for t in sonars}
        try:
            log._validate()
        except BaseException:
            log.close()
            raise
        return log

    def _validate(self) -> None:
        present = self._reader.topics
        listing = ", ".join(
            f"{t} ({ros1_name(i.msgtype or '?')}, {i.msgcount})" for t, i in sorted(present.items())
        )
        for role, topic in (
            ("horizontal", self.topics.horizontal),
            ("vertical", self.topics.vertical),
        ):
            info = present.get(topic)
            if info is None or info.msgcount == 0:
                raise LogError(
                    f"{self.path}: no messages on the {role} sonar topic {topic}; the log has "
                    f"{listing or 'no topics'}. If the sonar was recorded under another name, pass "
                    f"Topics(...) to DiveLog.open (mapper inspect: --{role}-topic)"
                )
        fielddefs = self._reader.typestore.fielddefs
        roles = self.topics.roles()
        for topic, expected in self.topics.expected_types().items():
            if topic not in present:
                continue
            for conn in self._conns.get(topic, []):
                if conn.msgtype != expected:
                    raise LogError(
                        f"{self.path}: topic {topic} ({roles[topic]}) carries "
                        f"{ros1_name(conn.msgtype)}, expected {ros1_name(expected)}"
                    )
                names = {f[0] for f in fielddefs.get(conn.msgtype, ((), ()))[1]}
                missing = [f for f in _REQUIRED_FIELDS[expected] if f not in names]
                if missing:
                    raise LogError(
                        f"{self.path}: topic {topic}: the recorded {ros1_name(expected)} "
                        f"definition lacks field {missing[0]!r}; this is not the message the "
                        "reader knows"
                    )

    def index(self) -> LogIndex:
        """This opening's :class:`LogIndex`, for :meth:`open` in another process (the sonar
        stamps are read now if they were not yet)."""
        return LogIndex(layouts=dict(self._layouts), sonar_stamps=dict(self._sonar_index()))

    def with_rig(self, rig: Rig) -> DiveLog:
        """The same open files read with another rig (its topics, mounts and pressure
        model), validated again; this log is closed (the new one owns the reader)."""
        self._check_open()
        topics = Topics.from_rig(rig)
        log = type(self)(self.path, rig, topics, self._reader, self.depth_from_pressure)
        log._layouts = self._layouts
        t, u = topics, self.topics
        if (t.horizontal, t.vertical) == (u.horizontal, u.vertical):
            log._sonar_stamps = self._sonar_stamps
        log._validate()
        self._reader = None
        return log

    def close(self) -> None:
        if self._reader is not None:
            try:
                self._reader.close()
            finally:
                self._reader = None

    def __enter__(self) -> DiveLog:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- low level -------------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._reader is None:
            raise LogError(f"{self.path}: the log is closed")

    def _raw_messages(
        self, topics: list[str], wanted: Callable[[str, int], bool] | None = None
    ) -> Iterator[tuple[object, int, bytes]]:
        """(connection, per-topic index, serialised message) in bag order, with read errors
        turned into LogError; with ``wanted``, only the messages it accepts."""
        self._check_open()
        conns = [c for t in topics for c in self._conns.get(t, [])]
        if not conns:
            return
        counters = dict.fromkeys(topics, 0)
        it = self._reader.messages(connections=conns)
        while True:
            try:
                conn, _, raw = next(it)
            except StopIteration:
                return
            except LogError:
                raise
            except Exception as e:  # noqa: BLE001 - rosbags raises many kinds on bad data
                raise LogError(
                    f"{self.path}: cannot read messages on {', '.join(topics)} "
                    f"({type(e).__name__}: {e}); the file is truncated or corrupt"
                ) from None
            idx = counters[conn.topic]
            counters[conn.topic] = idx + 1
            if wanted is not None and not wanted(conn.topic, idx):
                continue
            yield conn, idx, raw

    def _topics_raw(self, topics: list[str]) -> Iterator[tuple[object, int, bytes]]:
        """(connection, per-topic index, serialised message), each topic in the order it
        was recorded, one topic after the other: the ROS 1 topics of one connection read
        by the index, each bag's chunks once for all of them
        (:func:`~mapper.logs.bag1_messages.connection_messages`), any other through
        rosbags."""
        single = {}
        if not self._reader.is2:
            single = {t: c[0] for t in topics if len(c := self._conns.get(t, [])) == 1}
        by_bag: dict[int, list] = {}
        for conn in single.values():
            by_bag.setdefault(id(conn.owner), []).append(conn)
        raws: dict[tuple[int, int], list[bytes] | None] = {}
        for conns in by_bag.values():
            try:
                read = connection_messages(conns[0].owner, [c.id for c in conns])
            except OSError as e:
                raise LogError(
                    f"{self.path}: cannot read messages on {', '.join(single)} ({e}); the "
                    "file is truncated or corrupt"
                ) from None
            raws.update(((id(conns[0].owner), c), r) for c, r in read.items())
        for topic in topics:
            conn = single.get(topic)
            got = None if conn is None else raws[(id(conn.owner), conn.id)]
            if got is None:
                yield from self._raw_messages([topic])
            else:
                yield from ((conn, idx, raw) for idx, raw in enumerate(got))

    def _deserialize(self, topic: str, idx: int, raw: bytes, msgtype: str) -> object:
        try:
            return self._reader.deserialize(raw, msgtype)
        except Exception as e:  # noqa: BLE001
            raise LogError(
                f"{self.path}: topic {topic}: message {idx} "
                f"({ros1_name(msgtype)}) does not deserialise ({e}); it is corrupt"
            ) from None

    def _messages(
        self, topics: list[str], wanted: Callable[[str, int], bool] | None = None
    ) -> Iterator[tuple[str, int, object]]:
        """(topic, per-topic index, message) in bag order, with errors turned into LogError;
        with ``wanted``, only the messages it accepts are deserialised and yielded."""
        for conn, idx, raw in self._raw_messages(topics, wanted):
            yield conn.topic, idx, self._deserialize(conn.topic, idx, raw, conn.msgtype)

    def _topic_times(self) -> dict[str, np.ndarray]:
        """Bag record times (ns) per topic, from the ROS 1 index or by a pass over the data."""
        if self._times is None:
            times: dict[str, list] = {t: [] for t in self._conns}
            for topic, conns in self._conns.items():
                for c in conns:
                    idx = getattr(c.owner, "indexes", None)
                    if idx is not None and c.id in idx:
                        times[topic].extend(e.time for e in idx[c.id])
                    else:
                        times[topic] = None  # type: ignore[assignment]
            if any(v is None for v in times.values()):
                times = {t: [] for t in self._conns}
                for conn, t, _ in self._reader.messages():
                    times[conn.topic].append(t)
            self._times = {t: np.sort(np.asarray(v, dtype=np.int64)) for t, v in times.items()}
        return self._times

    # -- properties ------------------------------------------------------------------------
    @property
    def start(self) -> float:
        """Earliest bag time (s)."""
        ts = [v[0] for v in self._topic_times().values() if v.size]
        return ns_to_stamp(int(min(ts))) if ts else 0.0

    @property
    def end(self) -> float:
        """Latest bag time (s)."""
        ts = [v[-1] for v in self._topic_times().values() if v.size]
        return ns_to_stamp(int(max(ts))) if ts else 0.0

    @property
    def duration(self) -> float:
        return self.end - self.start

    @property
    def n_pairs_estimate(self) -> int:
        """min(horizontal, vertical) ping counts; :meth:`pairs` may give fewer."""
        info = self._reader.topics
        return min(info[self.topics.horizontal].msgcount, info[self.topics.vertical].msgcount)

    def summary(self) -> LogSummary:
        times = self._topic_times()
        info = self._reader.topics
        roles = self.topics.roles()
        rows = []
        for topic in sorted(self._conns):
            t = times[topic]
            first = ns_to_stamp(int(t[0])) if t.size else 0.0
            last = ns_to_stamp(int(t[-1])) if t.size else 0.0
            rate = (t.size - 1) / (last - first) if t.size > 1 and last > first else 0.0
            rows.append(
                TopicSummary(
                    topic=topic,
                    msgtype=ros1_name(info[topic].msgtype or "(mixed)"),
                    count=int(info[topic].msgcount),
                    first=first,
                    last=last,
                    rate_hz=float(rate),
                    role=roles.get(topic),
                )
            )
        missing = tuple(
            f"{role} ({topic})"
            for topic, role in roles.items()
            if topic not in self._conns and role not in ("ground truth", "scene")
        )
        return LogSummary(
            path=str(self.path),
            format="ROS 2" if _is_ros2(self.path) else "ROS 1",
            start=self.start,
            end=self.end,
            duration=self.duration,
            topics=tuple(rows),
            n_pairs_estimate=self.n_pairs_estimate,
            missing=missing,
        )

    # -- sonar -----------------------------------------------------------------------------
    def _sonar_index(self) -> dict[str, np.ndarray]:
        """Header stamps (s) of every ping per sonar topic, in bag order (first pass)."""
        if self._sonar_stamps is None:
            th, tv = self.topics.horizontal, self.topics.vertical
            stamps: dict[str, list[float]] = {th: [], tv: []}
            for topic, _, msg in self._messages([th, tv]):
                stamps[topic].append(ns_to_stamp(header_stamp_ns(msg.header)))
            self._sonar_stamps = {t: np.asarray(v, dtype=np.float64) for t, v in stamps.items()}
        return self._sonar_stamps

    def _ping_to_image(self, msg, sonar: SonarConfig, topic: str, idx: int) -> PolarImage:
        stamp = ns_to_stamp(header_stamp_ns(msg.header))
        where = f"{self.path}: topic {topic}: ping {idx} (stamp {stamp:.6f} s)"
        n_r, n_b = int(msg.num_ranges), int(msg.num_beams)
        if n_r * n_b > MAX_PING_PIXELS:
            raise LogError(
                f"{where}: num_ranges x num_beams = {n_r} x {n_b}, more than the "
                f"{MAX_PING_PIXELS} pixels a ping may have; the message is corrupt"
            )
        try:
            img = decode_image(msg.ping.data, (n_r, n_b))
        except ImageDecodeError as e:
            raise LogError(f"{where}: {e}") from None
        if img.shape != (n_r, n_b):
            raise LogError(
                f"{where}: the image is {img.shape[1]} x {img.shape[0]} (beams x range bins) "
                f"but num_beams x num_ranges say {n_b} x {n_r}"
            )
        if len(msg.bearings) != n_b:
            raise LogError(f"{where}: {len(msg.bearings)} bearings for num_beams = {n_b}")
        res = float(msg.range_resolution)
        if not (math.isfinite(res) and res > 0):
            raise LogError(f"{where}: range_resolution must be > 0 m (got {res})")
        bearings = centideg_to_bearings(msg.bearings, sonar.bearing_sign)
        if n_b > 1 and bearings[-1] < bearings[0]:
            bearings = bearings[::-1].copy()
            img = reversed_columns(img)
        try:
            return PolarImage(
                intensities=np.ascontiguousarray(img),
                ranges=ranges_from_resolution(res, n_r),
                bearings=bearings,
                stamp=stamp,
                vertical_aperture=sonar.vertical_aperture_rad,
            )
        except SonarError as e:
            raise LogError(f"{where}: {e}") from None

    @staticmethod
    def _resize_like(v: PolarImage, h: PolarImage) -> PolarImage:
        """The vertical image resampled (bilinear) to the horizontal's shape, as the paper's
        authors did; ranges and bearings are respaced evenly over the vertical's own span,
        so the geometry of each pixel stays true."""
        n_r, n_b = h.shape
        img = np.asarray(
            Image.fromarray(v.intensities).resize((n_b, n_r), resample=Image.Resampling.BILINEAR)
        )
        return PolarImage(
            intensities=img,
            ranges=np.linspace(v.ranges[0], v.ranges[-1], n_r),
            bearings=np.linspace(v.bearings[0], v.bearings[-1], n_b),
            stamp=v.stamp,
            vertical_aperture=v.vertical_aperture,
        )

    def pairs(
        self, slop: float | None = None, part: tuple[int, int] | None = None
    ) -> Iterator[SonarPair]:
        """Horizontal/vertical pings paired by header stamp (:func:`match_pairs`, slop
        ``rig.pair_slop_s`` by default), in horizontal ping order. Pings without a partner
        are dropped. If the two images differ in shape, the vertical one is resized to the
        horizontal's (:meth:`_resize_like`).

        ``part=(k, n)`` gives only pairs ``k, k + n, k + 2n, ...`` of that list, for ``n``
        readers sharing a log; the other pings are not decoded."""
        slop = self.rig.pair_slop_s if slop is None else float(slop)
        if part is not None and not (
            isinstance(part, tuple)
            and len(part) == 2
            and all(isinstance(x, int) for x in part)
            and 0 <= part[0] < part[1]
        ):
            raise LogArgumentError(f"part: expected (k, n) with integers 0 <= k < n, got {part!r}")
        th, tv = self.topics.horizontal, self.topics.vertical
        stamps = self._sonar_index()
        matched = match_pairs(stamps[th], stamps[tv], slop)
        if part is not None:
            matched = matched[part[0] :: part[1]]
        return self._iter_pairs(matched)

    def _iter_pairs(self, matched: list[tuple[int, int]]) -> Iterator[SonarPair]:
        th, tv = self.topics.horizontal, self.topics.vertical
        want = {th: {i for i, _ in matched}, tv: {j for _, j in matched}}
        have: dict[tuple[str, int], PolarImage] = {}
        nxt = 0
        for topic, idx, msg in self._messages([th, tv], lambda t, i: i in want[t]):
            sonar = self.rig.horizontal if topic == th else self.rig.vertical
            have[(topic, idx)] = self._ping_to_image(msg, sonar, topic, idx)
            while nxt < len(matched):
                i, j = matched[nxt]
                if (th, i) not in have or (tv, j) not in have:
                    break
                h, v = have.pop((th, i)), have.pop((tv, j))
                if v.shape != h.shape:
                    v = self._resize_like(v, h)
                nxt += 1
                yield SonarPair(horizontal=h, vertical=v)

    # -- navigation ------------------------------------------------------------------------
    def _drop(self, topic: str, why: str, n: int = 1) -> None:
        key = f"{topic}: {why}"
        self.dropped[key] = self.dropped.get(key, 0) + n

    def _imu(self, topic: str, idx: int, msg) -> ImuSample | None:
        # Plain floats until the sample is kept: a dive has ~10^5 of them, and NumPy's
        # per-call cost on 3-vectors was most of the log's decoding time.
        stamp = ns_to_stamp(header_stamp_ns(msg.header))
        w = msg.angular_velocity
        a = msg.linear_acceleration
        gyro = (float(w.x), float(w.y), float(w.z))
        acc = (float(a.x), float(a.y), float(a.z))
        if not all(map(math.isfinite, gyro)):
            _finite(topic, idx, stamp, "angular_velocity", gyro)
        if not all(map(math.isfinite, acc)):
            _finite(topic, idx, stamp, "linear_acceleration", acc)
        # A glitched sample (a bit flip, a saturated burst) is what a vehicle's IMU does now
        # and then: it is dropped and counted, not allowed to end the dive.
        if max(map(abs, gyro)) > MAX_GYRO_RAD_S:
            self._drop(topic, _WHY_GYRO)
            return None
        if max(map(abs, acc)) > MAX_ACCEL_M_S2:
            self._drop(topic, _WHY_ACCEL)
            return None
        q = msg.orientation
        quat = (float(q.x), float(q.y), float(q.z), float(q.w))
        if msg.orientation_covariance[0] == -1.0 or not any(quat):
            orientation = None
        else:
            if not all(map(math.isfinite, quat)):
                _finite(topic, idx, stamp, "orientation", quat)
            if _not_unit(quat):
                self._drop(topic, _WHY_QUAT)
                return None
            orientation = np.array(quat)  # as recorded: a round trip stays bit-exact
        return ImuSample(stamp, np.array(gyro), np.array(acc), orientation)

    def _imu_batch(self, topic: str, items: list[tuple[int, bytes]]) -> list[ImuSample]:
        """The samples of the ROS 1 IMU messages ``items`` ((index, wire bytes)) that
        :meth:`_imu` keeps, and the same drop counts: read as columns
        (:mod:`mapper.logs.imu_wire`) when every message is whole and finite, else one by
        one, which names the first damaged message."""
        cols = imu_columns([raw for _, raw in items])
        samples = None if cols is None else self._imu_from_columns(topic, cols)
        if samples is not None:
            return samples
        decoded = (
            self._imu(topic, idx, self._deserialize(topic, idx, raw, schema.IMU))
            for idx, raw in items
        )
        return [s for s in decoded if s is not None]

    def _imu_from_columns(self, topic: str, c: ImuColumns) -> list[ImuSample] | None:
        """:meth:`_imu` over columns; None where a value is not finite (an error that the
        one-by-one path reports with the message's index and stamp)."""
        w, a, q = c.angular_velocity, c.linear_acceleration, c.orientation
        if not (np.isfinite(w).all() and np.isfinite(a).all()):
            return None
        bad_w = np.abs(w).max(axis=1) > MAX_GYRO_RAD_S
        bad_a = ~bad_w & (np.abs(a).max(axis=1) > MAX_ACCEL_M_S2)
        has_q = (c.orientation_cov0 != -1.0) & q.any(axis=1)
        tested = has_q & ~bad_w & ~bad_a
        if not np.isfinite(q[tested]).all():
            return None
        off = np.abs(np.sqrt((q * q).sum(axis=1)) - 1.0)
        bad_q = tested & (off > QUAT_NORM_TOLERANCE)
        # the one-by-one test sums with math.fsum: within rounding of the tolerance, ask it
        for i in np.flatnonzero(tested & (np.abs(off - QUAT_NORM_TOLERANCE) < 1e-12)):
            bad_q[i] = _not_unit(q[i].tolist())
        for bad, why in ((bad_w, _WHY_GYRO), (bad_a, _WHY_ACCEL), (bad_q, _WHY_QUAT)):
            if bad.any():
                self._drop(topic, why, int(bad.sum()))
        stamps = [
            ns_to_stamp(sec * NS_PER_S + ns)
            for sec, ns in zip(c.sec.tolist(), c.nanosec.tolist(), strict=True)
        ]
        keep = np.flatnonzero(~(bad_w | bad_a | bad_q)).tolist()
        with_q = has_q.tolist()
        return [ImuSample(stamps[i], w[i], a[i], q[i] if with_q[i] else None) for i in keep]

    def _dvl(self, topic: str, idx: int, msg) -> DvlSample:
        stamp = ns_to_stamp(header_stamp_ns(msg.header))
        v = np.array([msg.velocity.x, msg.velocity.y, msg.velocity.z], dtype=np.float64)
        _finite(topic, idx, stamp, "velocity", v)
        alt = float(msg.altitude)
        if math.isinf(alt):
            _finite(topic, idx, stamp, "altitude", alt)
        lost = bool(np.any(np.abs(v) >= schema.DVL_INVALID_THRESHOLD)) or alt <= 0.0
        if lost:
            return DvlSample(stamp, np.full(3, np.nan), False, alt if alt > 0 else math.nan)
        return DvlSample(stamp, v, True, alt)

    def _depth(self, topic: str, idx: int, msg) -> DepthSample:
        stamp = ns_to_stamp(header_stamp_ns(msg.header))
        p_mbar = float(msg.pressure_abs)
        depth_field = float(msg.depth)
        _finite(topic, idx, stamp, "pressure_abs", p_mbar)
        _finite(topic, idx, stamp, "depth", depth_field)
        pressure = p_mbar * schema.MBAR_TO_PA
        if self.depth_from_pressure and pressure > 0:
            depth = float(self.rig.pressure.depth_from_pressure(pressure))
        else:
            depth = depth_field
            if pressure <= 0:
                pressure = float(self.rig.pressure.pressure_from_depth(depth))
        return DepthSample(stamp, depth, pressure)

    def nav(self) -> Iterator[NavSample]:
        """IMU, DVL and depth samples merged by their recorded (sensor) stamps.

        The rig's ``nav_time_offset_s`` is not applied here: the navigation stage applies it,
        so that logs and live ingest hand it the same sensor times.

        Each topic keeps the order in which it was recorded: duplicate or out-of-order stamps
        are passed through, not repaired (the navigation stage drops and counts them); the
        merge interleaves topics by stamp, IMU before DVL before depth on ties. A lost DVL
        bottom lock (a velocity sentinel such as -99.999 or -32.768 m/s, or altitude <= 0)
        gives ``DvlSample(valid=False)`` with NaN velocity. Non-finite values are a
        :class:`LogError` naming topic and stamp. IMU samples no IMU can measure (a rate
        beyond :data:`MAX_GYRO_RAD_S`, a specific force beyond :data:`MAX_ACCEL_M_S2`, an
        orientation that is not a unit quaternion) are dropped and counted in
        :attr:`dropped` (``"topic: reason" -> count``). The file is decoded once; later
        calls replay the same samples.
        """
        if self._nav is None:
            t = self.topics
            convert = {t.imu: self._imu, t.dvl: self._dvl, t.depth: self._depth}
            streams: dict[str, list[NavSample]] = {t.imu: [], t.dvl: [], t.depth: []}
            self.dropped = {}
            # ROS 1 IMU messages, ~95 % of the navigation, are read as columns at the end
            imu_wire: list[tuple[int, bytes]] = []
            wire_ok = not self._reader.is2
            for conn, idx, raw in self._topics_raw([t.imu, t.dvl, t.depth]):
                topic = conn.topic
                if topic == t.imu and wire_ok and conn.msgtype == schema.IMU:
                    imu_wire.append((idx, raw))
                    continue
                sample = convert[topic](
                    topic, idx, self._deserialize(topic, idx, raw, conn.msgtype)
                )
                if sample is not None:
                    streams[topic].append(sample)
            if imu_wire:
                streams[t.imu].extend(self._imu_batch(t.imu, imu_wire))
            self._nav = (list(streams.values()), dict(self.dropped))
        lists, dropped = self._nav
        self.dropped = dict(dropped)
        return heapq.merge(*lists, key=lambda s: s.stamp)

    def ground_truth(self) -> list[PoseSample]:
        """Ground-truth ``T_map_body`` poses (map-frame velocity), [] if the log has none."""
        out = []
        topic = self.topics.ground_truth
        for _, idx, msg in self._messages([topic]):
            stamp = ns_to_stamp(header_stamp_ns(msg.header))
            p, q = msg.pose.pose.position, msg.pose.pose.orientation
            # plain floats for the checks, as for IMU samples: ~10^4 poses per dive
            pose = (
                float(p.x),
                float(p.y),
                float(p.z),
                float(q.x),
                float(q.y),
                float(q.z),
                float(q.w),
            )
            if not all(map(math.isfinite, pose)):
                _finite(topic, idx, stamp, "pose", pose)
            pos, quat = np.array(pose[:3]), np.array(pose[3:])
            norm = math.sqrt(math.fsum(c * c for c in pose[3:]))
            if abs(norm - 1.0) > QUAT_NORM_TOLERANCE:
                # Ground truth is not a vehicle's sensor: a pose without a rotation means the
                # record is broken, and every accuracy figure would be wrong.
                raise LogError(
                    f"{self.path}: topic {topic} (ground truth): message {idx} at stamp "
                    f"{stamp:.6f} s: pose.pose.orientation has norm {norm:.6g}, not a unit "
                    "quaternion; repair the ground truth or remove the topic from the log "
                    "(`rosbag filter`) to reconstruct without accuracy figures"
                )
            lin = msg.twist.twist.linear
            if msg.twist.covariance[0] == -1.0:
                vel = None
            else:
                vb = (float(lin.x), float(lin.y), float(lin.z))
                if not all(map(math.isfinite, vb)):
                    _finite(topic, idx, stamp, "twist", vb)
                vel = vb  # body frame here; rotated below, all at once
            out.append((stamp, pos, quat, vel))
        moving = [k for k, row in enumerate(out) if row[3] is not None]
        v_map: dict[int, np.ndarray] = {}
        if moving:
            q = np.array([out[k][2] for k in moving])
            v = Rotation.from_quat(q).apply(np.array([out[k][3] for k in moving]))
            v_map = dict(zip(moving, v, strict=True))
        return [PoseSample(t, p, q, v_map.get(k)) for k, (t, p, q, _) in enumerate(out)]

    def scene(self) -> dict | None:
        """The simulated scene recorded in the log (JSON on the scene topic), or None.

        The text is bounded before it is parsed (:data:`MAX_SCENE_BYTES`, nesting depth
        :data:`MAX_SCENE_DEPTH`), so a hostile record cannot exhaust memory or the stack.
        Its schema is the simulator's (:mod:`mapper.sim.scene_record`)."""
        for topic, idx, msg in self._messages([self.topics.scene]):
            where = f"{self.path}: topic {topic}: message {idx}"
            text = msg.data
            if len(text) > MAX_SCENE_BYTES:
                raise LogError(
                    f"{where}: the scene record is {len(text)} bytes, more than the "
                    f"{MAX_SCENE_BYTES} a scene needs; it is not a scene record"
                )
            depth = _json_depth(text)
            if depth > MAX_SCENE_DEPTH:
                raise LogError(
                    f"{where}: the scene record nests {depth} levels deep, more than the "
                    f"{MAX_SCENE_DEPTH} a scene has; it is not a scene record"
                )
            try:
                scene = json.loads(text)
            except (json.JSONDecodeError, RecursionError) as e:
                raise LogError(f"{where} is not JSON ({e})") from None
            if not isinstance(scene, dict):
                raise LogError(f"{where} is not a JSON object")
            return scene
        return None


def _json_depth(text: str) -> int:
    """Deepest nesting of ``[``/``{`` in JSON text, outside strings (no parsing)."""
    depth = deepest = 0
    in_string = escaped = False
    for ch in text:
        if in_string:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == '"':
                in_string = False
        elif ch == '"':
            in_string = True
        elif ch in "[{":
            depth += 1
            deepest = max(deepest, depth)
        elif ch in "]}":
            depth -= 1
    return deepest
