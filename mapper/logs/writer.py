"""Write dive logs as ROS 1 bags, with the messages real BlueROV2 + Oculus vehicles record."""

from __future__ import annotations

import json
import math
import shutil
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from types import TracebackType
from typing import Literal

import numpy as np
from rosbags.rosbag1 import Writer, WriterError
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.rosbag2 import WriterError as WriterError2

from mapper.logs import schema
from mapper.logs.codec import (
    bearings_to_centideg,
    encode_image,
    header_stamp_ns,
    make_header,
    ranges_from_resolution,
    stamp_to_ns,
)
from mapper.logs.errors import LogArgumentError, LogError
from mapper.logs.schema import Topics
from mapper.measurements import DepthSample, DvlSample, ImuSample, PoseSample
from mapper.rig import Rig, SonarConfig
from mapper.sonar import PolarImage, SonarPair
from mapper.transforms import quat_to_matrix

Which = Literal["horizontal", "vertical"]
_CHUNK_COMPRESSION = {"bz2": Writer.CompressionFormat.BZ2, "lz4": Writer.CompressionFormat.LZ4}
_MAX_PENDING = 32  # queued messages before a write call blocks (bounds memory)
_SALINITY_PPT = {"fresh": 0.0, "salt": 35.0}
_SPEED_OF_SOUND = {"fresh": 1481.0, "salt": 1500.0}


# -- display settings in the Oculus fire message ----------------------------------------
# The Oculus fire message holds a receiver gain (``gain``, float64 percent) and a gamma
# correction byte (``gamma``, uint8; the device default is 127). The image a ping carries
# was made with a display gain (dB added before the log window) and a display gamma
# (exponent on the normalised level; 1 = linear in dB), and a log must say which, since
# detection thresholds read the 8-bit values. Our mapping (the Oculus documentation gives
# no dB or exponent scale for either field, so this is a convention, not the device's):
#
# * ``gamma`` byte = round(254 * gamma): 127 is gamma 0.5 (the device default) and 254 is
#   gamma 1 (the simulator's default, linear in dB); bytes 1-255 hold gammas 1/254-1.004 in
#   steps of 1/254. A larger gamma cannot be logged.
# * ``gain`` = the rig's ``gain_percent`` + 1 % per dB of display gain: a ping without a
#   display gain logs the rig's gain, as before; the result must lie in [0, 100] %.
GAMMA_BYTE_PER_UNIT = 254.0
GAIN_PERCENT_PER_DB = 1.0
DEFAULT_GAMMA_BYTE = 127  # written when the caller does not know the display gamma


def encode_display(
    gain_db: float, gamma: float | None, base_gain_percent: float
) -> tuple[float, int]:
    """Display gain (dB) and gamma -> the Oculus fire message's ``gain`` (percent) and
    ``gamma`` (byte), by the mapping above; ``gamma=None`` gives the device default byte.
    Raises :class:`LogArgumentError` naming the value that does not fit."""
    g = float(gain_db)
    if not math.isfinite(g):
        raise LogArgumentError(f"gain_db: must be a finite number of dB (got {gain_db})")
    percent = float(base_gain_percent) + GAIN_PERCENT_PER_DB * g
    if not 0.0 <= percent <= 100.0:
        raise LogArgumentError(
            f"gain_db: {g} dB on the rig's {base_gain_percent} % gives {percent} %, outside the "
            "Oculus gain field's 0-100 %; use a display gain within "
            f"[{-base_gain_percent / GAIN_PERCENT_PER_DB}, "
            f"{(100.0 - base_gain_percent) / GAIN_PERCENT_PER_DB}] dB"
        )
    if gamma is None:
        return percent, DEFAULT_GAMMA_BYTE
    gm = float(gamma)
    byte = round(GAMMA_BYTE_PER_UNIT * gm) if math.isfinite(gm) else -1
    if not 1 <= byte <= 255:
        raise LogArgumentError(
            f"gamma: the Oculus gamma byte holds display gammas {1 / GAMMA_BYTE_PER_UNIT:.4f}-"
            f"{255 / GAMMA_BYTE_PER_UNIT:.4f} as round({GAMMA_BYTE_PER_UNIT:g} gamma); got "
            f"{gamma}. Use a display gamma in that range"
        )
    return percent, int(byte)


def decode_display(
    gain_percent: float, gamma_byte: int, base_gain_percent: float
) -> tuple[float, float]:
    """Inverse of :func:`encode_display`: the fire message's ``gain`` (percent) and
    ``gamma`` (byte) -> display gain (dB) and gamma, for a rig whose base gain is
    ``base_gain_percent``. The gamma comes back to within 1/508."""
    return (
        (float(gain_percent) - float(base_gain_percent)) / GAIN_PERCENT_PER_DB,
        int(gamma_byte) / GAMMA_BYTE_PER_UNIT,
    )


def _vec3(v, name: str, finite: bool = True) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64)
    if a.shape != (3,):
        raise LogArgumentError(f"{name}: expected shape (3,), got {a.shape}")
    if finite and not np.isfinite(a).all():
        raise LogArgumentError(f"{name}: contains NaN or inf ({a})")
    return a


def _quat(q, name: str) -> np.ndarray:
    a = np.asarray(q, dtype=np.float64)
    if a.shape != (4,) or not np.isfinite(a).all():
        raise LogArgumentError(f"{name}: expected 4 finite numbers (x, y, z, w), got {a}")
    return a


class DiveLogWriter:
    """Context manager writing one dive to a ROS 1 bag.

    ``rig`` gives the topics (unless ``topics`` is passed), each sonar's bearing sign, part
    number and fire settings, and the water for pressure. Pings are stored as
    ``sonar_oculus/OculusPing`` with a PNG (lossless, the default and what the simulator
    uses) or JPEG (quality 80, as the public driver publishes) image. Image columns are
    flipped so that logged bearings increase along the columns like the device's; the
    reader flips them back, so a write -> read round-trip is bit-exact for images and for
    float64 navigation fields. Logged bearings are int16 centidegrees, so bearings come
    back rounded to 0.005 deg, and stamps to 1 ns (see :mod:`mapper.logs.codec`).

    The format follows the path: ``*.bag`` is a ROS 1 bag; a path without a suffix is a
    ROS 2 bag directory (``ros2_storage`` ``"mcap"`` or ``"sqlite3"``, CDR serialisation,
    definitions embedded), which :class:`~mapper.logs.reader.DiveLog` reads the same way.
    With ``background`` (the default) image encoding, serialisation and file writes run on
    one writer thread, in call order, overlapping the caller's work; arguments are still
    checked in the call, and an error of a background write is raised by a later call or by
    :meth:`close`. ``chunk_compression`` (``"bz2"`` or ``"lz4"``, ROS 1 only) compresses
    the bag's chunks as ``rosbag record --bz2/--lz4`` does. ``overwrite=True`` replaces an
    existing log; otherwise an existing path is an error.
    """

    def __init__(
        self,
        path: str | Path,
        rig: Rig,
        compression: str = "png",
        *,
        topics: Topics | None = None,
        overwrite: bool = False,
        jpeg_quality: int = 80,
        ros2_storage: str = "mcap",
        chunk_compression: str | None = None,
        background: bool = True,
    ) -> None:
        if compression not in ("png", "jpeg"):
            raise LogArgumentError(f"compression: must be 'png' or 'jpeg' (got {compression!r})")
        self.path = Path(path)
        self.rig = rig
        self.compression = compression
        self.jpeg_quality = int(jpeg_quality)
        self.topics = topics or Topics.from_rig(rig)
        if self.path.suffix == ".bag":
            self.ros2 = False
        elif self.path.suffix == "":
            self.ros2 = True
            if ros2_storage not in ("mcap", "sqlite3"):
                raise LogArgumentError(
                    f"ros2_storage: must be 'mcap' or 'sqlite3' (got {ros2_storage!r})"
                )
        else:
            raise LogArgumentError(
                f"path: {self.path.name!r}: name a ROS 1 bag '*.bag', or a ROS 2 bag directory "
                "without a suffix"
            )
        if chunk_compression is not None and (
            self.ros2 or chunk_compression not in _CHUNK_COMPRESSION
        ):
            raise LogArgumentError(
                f"chunk_compression: must be None, 'bz2' or 'lz4', for ROS 1 bags only "
                f"(got {chunk_compression!r})"
            )
        self._ts = schema.typestore(ros2=self.ros2)
        self._conns: dict[str, object] = {}
        self._ping_ids = {"horizontal": 0, "vertical": 0}
        self._scene: str | None = None
        self._t_min: int | None = None
        self._last_ns: dict[str, int] = {}
        self._counts: dict[str, int] = {}
        self._pending: deque[Future] = deque()
        self._pool = (
            ThreadPoolExecutor(max_workers=1, thread_name_prefix="dive-log-writer")
            if background
            else None
        )
        if self.path.exists():
            if not overwrite:
                raise LogError(f"{self.path}: exists already; remove it or pass overwrite=True")
            if self.path.is_dir():
                if not (self.path / "metadata.yaml").exists():
                    raise LogError(
                        f"{self.path}: is a directory but not a ROS 2 bag; not removing it"
                    )
                shutil.rmtree(self.path)
            else:
                self.path.unlink()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            if self.ros2:
                plugin = StoragePlugin.MCAP if ros2_storage == "mcap" else StoragePlugin.SQLITE3
                self._writer = Writer2(self.path, version=9, storage_plugin=plugin)
            else:
                self._writer = Writer(self.path)
                if chunk_compression is not None:
                    self._writer.set_compression(_CHUNK_COMPRESSION[chunk_compression])
            # sqlite3 connections belong to the thread that opens them: open, write and
            # close all happen on the writer thread.
            self._call(self._writer.open)
        except (WriterError, WriterError2, OSError) as e:
            if self._pool is not None:
                self._pool.shutdown(wait=False)
            raise LogError(f"{self.path}: cannot create the bag ({e})") from None
        self._open = True

    # -- context manager -----------------------------------------------------------------
    def __enter__(self) -> DiveLogWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def close(self) -> None:
        """Finish pending writes, write the scene (if any) and the index, close the file.
        Idempotent. An error of a background write is raised here at the latest."""
        if not self._open:
            return
        try:
            self._drain(0)
            if self._scene is not None:
                String = self._ts.types[schema.STRING]
                self._call(
                    self._write_now,
                    self.topics.scene,
                    schema.STRING,
                    self._t_min or 0,
                    String(data=self._scene),
                    1,
                )
                self._counts[self.topics.scene] = 1
        finally:
            self._open = False
            try:
                self._call(self._writer.close)
            finally:
                if self._pool is not None:
                    self._pool.shutdown(wait=True, cancel_futures=True)

    @property
    def counts(self) -> dict[str, int]:
        """Messages per topic written so far (waits for pending background writes); the
        scene counts once :meth:`write_scene` was called."""
        if self._open:
            self._drain(0)
        counts = dict(self._counts)
        if self._scene is not None:
            counts[self.topics.scene] = 1
        return counts

    # -- plumbing --------------------------------------------------------------------------
    def _put(self, topic: str, msgtype: str, ns: int, msg) -> None:
        """Queue one message; ``msg`` may be a callable that builds it (run off-thread)."""
        if not self._open:
            raise LogError(f"{self.path}: the writer is closed")
        if self._pool is None:
            self._write_now(topic, msgtype, ns, msg)
            return
        self._drain(_MAX_PENDING)
        self._pending.append(self._pool.submit(self._write_now, topic, msgtype, ns, msg))

    def _call(self, fn, *args):
        """Run ``fn`` on the writer thread (or inline without one) and wait for it."""
        if self._pool is None:
            return fn(*args)
        return self._pool.submit(fn, *args).result()

    def _drain(self, keep: int) -> None:
        """Collect finished background writes (re-raising their errors); block until at
        most ``keep`` are pending."""
        while self._pending and (self._pending[0].done() or len(self._pending) > keep):
            self._pending.popleft().result()

    def _write_now(self, topic: str, msgtype: str, ns: int, msg, latching: int | None = None):
        """Write ``msg`` (header stamp ``ns``). The bag record time is the stamp, held
        non-decreasing per topic like the receive time ``rosbag record`` logs, so a reader
        sees each topic in the order it was written even if its stamps go back. Runs on the
        writer thread only (rosbags writers are not thread-safe)."""
        if callable(msg):
            msg = msg()
        conn = self._conns.get(topic)
        if conn is None:
            if self.ros2:
                conn = self._writer.add_connection(topic, msgtype, typestore=self._ts)
            else:
                conn = self._writer.add_connection(
                    topic, msgtype, typestore=self._ts, callerid="/mapper", latching=latching
                )
            self._conns[topic] = conn
        if self.ros2:
            data = self._ts.serialize_cdr(msg, msgtype)
        else:
            data = self._ts.serialize_ros1(msg, msgtype)
        bag_ns = max(ns, self._last_ns.get(topic, 0))
        self._last_ns[topic] = bag_ns
        self._writer.write(conn, bag_ns, data)
        self._t_min = ns if self._t_min is None else min(self._t_min, ns)
        if latching is None:
            self._counts[topic] = self._counts.get(topic, 0) + 1

    # -- sonar -----------------------------------------------------------------------------
    def write_pair(
        self,
        pair: SonarPair,
        ping_id: int | None = None,
        *,
        gain_db: float = 0.0,
        gamma: float | None = None,
    ) -> None:
        """Write both pings of a pair, each at its own stamp, with the same ``ping_id`` and
        display settings (see :meth:`write_ping`)."""
        if not isinstance(pair, SonarPair):
            raise LogArgumentError(f"pair: expected a SonarPair, got {type(pair).__name__}")
        self.write_ping(
            pair.horizontal, "horizontal", ping_id=ping_id, gain_db=gain_db, gamma=gamma
        )
        self.write_ping(pair.vertical, "vertical", ping_id=ping_id, gain_db=gain_db, gamma=gamma)

    def write_ping(
        self,
        image: PolarImage,
        which: Which,
        ping_id: int | None = None,
        *,
        gain_db: float = 0.0,
        gamma: float | None = None,
    ) -> None:
        """Write one ping of the ``which`` sonar. Intensities must be uint8 and ranges the
        Oculus grid ``range_resolution * (1 + i)``. ``gain_db`` and ``gamma`` are the
        display gain (dB) and gamma the image was made with; they are recorded in the fire
        message's ``gain`` and ``gamma`` fields by :func:`encode_display` (``gamma=None``,
        unknown, records the device default byte 127)."""
        if which not in ("horizontal", "vertical"):
            raise LogArgumentError(f"which: must be 'horizontal' or 'vertical' (got {which!r})")
        if not isinstance(image, PolarImage):
            raise LogArgumentError(f"image: expected a PolarImage, got {type(image).__name__}")
        if image.intensities.dtype != np.uint8:
            raise LogArgumentError(
                f"image.intensities: a logged ping is 8-bit; quantise to uint8 first "
                f"(got {image.intensities.dtype})"
            )
        n_r, n_b = image.shape
        if n_r < 1 or n_b < 2:
            raise LogArgumentError(f"image: needs >= 1 range bin and >= 2 beams, got {image.shape}")
        res = float(image.ranges[0])
        if not np.allclose(image.ranges, ranges_from_resolution(res, n_r), rtol=0, atol=1e-9):
            raise LogArgumentError(
                "image.ranges: an Oculus ping holds bins at range_resolution * (1 + i); "
                f"these ranges are not on that grid (first {image.ranges[0]}, last {image.ranges[-1]})"
            )
        sonar: SonarConfig = getattr(self.rig, which)
        gain_percent, gamma_byte = encode_display(gain_db, gamma, sonar.gain_percent)
        logged = bearings_to_centideg(image.bearings, sonar.bearing_sign)
        img = image.intensities
        if logged[-1] < logged[0]:  # the device orders columns by increasing logged bearing
            logged = logged[::-1]
            img = img[:, ::-1]
        if not (np.diff(logged.astype(np.int32)) > 0).all():
            raise LogArgumentError(
                "image.bearings: two beams round to the same 0.01 deg; the log cannot hold them"
            )
        if ping_id is None:
            ping_id = self._ping_ids[which]
        self._ping_ids[which] = int(ping_id) + 1
        ns = stamp_to_ns(image.stamp, "image.stamp")
        ts = self._ts
        header = make_header(ts, ns, frame_id=f"{which}_sonar", seq=int(ping_id) % 2**32)
        Fire = ts.types[schema.OCULUS_FIRE]
        Ping = ts.types[schema.OCULUS_PING]
        Compressed = ts.types["sensor_msgs/msg/CompressedImage"]
        water = self.rig.pressure.water
        fire = Fire(
            header=header,
            mode=int(sonar.mode),
            gamma=gamma_byte,
            flags=0,
            range=float(res * n_r),
            gain=gain_percent,
            speed_of_sound=_SPEED_OF_SOUND.get(water, 1500.0),
            salinity=_SALINITY_PPT.get(water, 0.0),
        )
        img = np.array(img, dtype=np.uint8, order="C", copy=True)  # the caller may reuse it
        compression, quality = self.compression, self.jpeg_quality

        def build():  # on the writer thread: encoding releases the GIL
            return Ping(
                header=header,
                fire_msg=fire,
                ping_id=int(ping_id) % 2**32,
                part_number=int(sonar.part_number),
                start_time=(ns // 1_000_000) % 2**32,
                bearings=np.ascontiguousarray(logged),
                range_resolution=res,
                num_ranges=n_r,
                num_beams=n_b,
                ping=Compressed(
                    header=header, format=compression, data=encode_image(img, compression, quality)
                ),
            )

        topic = self.topics.horizontal if which == "horizontal" else self.topics.vertical
        self._put(topic, schema.OCULUS_PING, ns, build)

    def write_ping_message(self, msg, which: Which) -> None:
        """Write an already built ``sonar_oculus/OculusPing`` (a live head's, from
        :func:`mapper.devices.oculus_ros.ping_message` with this writer's ROS version) on
        the ``which`` sonar's topic, at its header stamp."""
        if which not in ("horizontal", "vertical"):
            raise LogArgumentError(f"which: must be 'horizontal' or 'vertical' (got {which!r})")
        kind = getattr(msg, "__msgtype__", type(msg).__name__)
        ros1 = "seq" in getattr(getattr(msg, "header", None), "__dataclass_fields__", ())
        if kind != schema.OCULUS_PING or ros1 == self.ros2:
            raise LogArgumentError(
                f"msg: expected a ROS {2 if self.ros2 else 1} {schema.OCULUS_PING}, got "
                f"{kind}; build it with ros2={self.ros2}"
            )
        topic = self.topics.horizontal if which == "horizontal" else self.topics.vertical
        self._put(topic, schema.OCULUS_PING, header_stamp_ns(msg.header), msg)

    # -- navigation ------------------------------------------------------------------------
    def write_imu(self, s: ImuSample) -> None:
        """``sensor_msgs/Imu``. Without an orientation, ``orientation_covariance[0] = -1``
        (the ROS convention for "no orientation"). Covariances come from the rig's noise."""
        ts = self._ts
        ns = stamp_to_ns(s.stamp, "s.stamp")
        w = _vec3(s.angular_velocity, "s.angular_velocity")
        a = _vec3(s.linear_acceleration, "s.linear_acceleration")
        imu = self.rig.imu
        ocov = np.zeros(9)
        if s.orientation is None:
            q = np.zeros(4)
            ocov[0] = -1.0
        else:
            q = _quat(s.orientation, "s.orientation")
            ocov[[0, 4, 8]] = imu.orientation_sigma_rad**2
        gcov = np.zeros(9)
        gcov[[0, 4, 8]] = imu.gyro_noise_density**2 * imu.rate_hz
        acov = np.zeros(9)
        acov[[0, 4, 8]] = imu.accel_noise_density**2 * imu.rate_hz
        V3 = ts.types["geometry_msgs/msg/Vector3"]
        Q = ts.types["geometry_msgs/msg/Quaternion"]
        Imu = ts.types[schema.IMU]
        msg = Imu(
            header=make_header(ts, ns, "imu"),
            orientation=Q(x=q[0], y=q[1], z=q[2], w=q[3]),
            orientation_covariance=ocov,
            angular_velocity=V3(x=w[0], y=w[1], z=w[2]),
            angular_velocity_covariance=gcov,
            linear_acceleration=V3(x=a[0], y=a[1], z=a[2]),
            linear_acceleration_covariance=acov,
        )
        self._put(self.topics.imu, schema.IMU, ns, msg)

    def write_dvl(self, s: DvlSample) -> None:
        """``rti_dvl/DVL``. An invalid sample (no bottom lock) is written as the RTI driver
        records it: every velocity component ``-99.999`` m/s."""
        ts = self._ts
        ns = stamp_to_ns(s.stamp, "s.stamp")
        if s.valid:
            v = _vec3(s.velocity, "s.velocity")
        else:
            v = np.full(3, schema.DVL_INVALID_VELOCITY)
        alt = float(s.altitude)
        if math.isinf(alt):
            raise LogArgumentError(f"s.altitude: must be finite or NaN (unknown), got {alt}")
        V3 = ts.types["geometry_msgs/msg/Vector3"]
        Dvl = ts.types[schema.RTI_DVL]
        msg = Dvl(
            header=make_header(ts, ns, "dvl"),
            velocity=V3(x=v[0], y=v[1], z=v[2]),
            temperature=0.0,  # not simulated
            altitude=alt,
            time=ns / 1e9,
        )
        self._put(self.topics.dvl, schema.RTI_DVL, ns, msg)

    def write_depth(self, s: DepthSample) -> None:
        """``bar30_depth/Depth``: pressures in mbar as float32 (``pressure_diff`` relative to
        the rig's atmospheric pressure), ``depth`` m as float32. The reader takes depth from
        ``pressure_abs`` through the rig (see :class:`~mapper.logs.reader.DiveLog`)."""
        ts = self._ts
        ns = stamp_to_ns(s.stamp, "s.stamp")
        p, d = float(s.pressure), float(s.depth)
        if not (math.isfinite(p) and math.isfinite(d)) or p <= 0:
            raise LogArgumentError(
                f"s: pressure must be finite and > 0 Pa and depth finite (got {p}, {d})"
            )
        atm = self.rig.pressure.atmospheric_pressure_pa
        Depth = ts.types[schema.BAR30_DEPTH]
        msg = Depth(
            header=make_header(ts, ns, "bar30"),
            time=np.float32(ns / 1e9),
            pressure_abs=np.float32(p / schema.MBAR_TO_PA),
            pressure_diff=np.float32((p - atm) / schema.MBAR_TO_PA),
            temperature=np.float32(0.0),  # not simulated
            depth=np.float32(d),
        )
        self._put(self.topics.depth, schema.BAR30_DEPTH, ns, msg)

    # -- ground truth ----------------------------------------------------------------------
    def write_ground_truth(self, s: PoseSample) -> None:
        """``nav_msgs/Odometry`` (frame ``map``, child ``base_link``): ``T_map_body`` and, per
        the nav_msgs convention, the linear velocity in the body frame. A missing velocity
        is flagged by ``twist.covariance[0] = -1``."""
        ts = self._ts
        ns = stamp_to_ns(s.stamp, "s.stamp")
        p = _vec3(s.position, "s.position")
        q = _quat(s.orientation, "s.orientation")
        tcov = np.zeros(36)
        if s.velocity is None:
            vb = np.zeros(3)
            tcov[0] = -1.0
        else:
            vb = quat_to_matrix(q).T @ _vec3(s.velocity, "s.velocity")
        t = ts.types
        msg = t[schema.ODOMETRY](
            header=make_header(ts, ns, "map"),
            child_frame_id="base_link",
            pose=t["geometry_msgs/msg/PoseWithCovariance"](
                pose=t["geometry_msgs/msg/Pose"](
                    position=t["geometry_msgs/msg/Point"](x=p[0], y=p[1], z=p[2]),
                    orientation=t["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
                ),
                covariance=np.zeros(36),
            ),
            twist=t["geometry_msgs/msg/TwistWithCovariance"](
                twist=t["geometry_msgs/msg/Twist"](
                    linear=t["geometry_msgs/msg/Vector3"](x=vb[0], y=vb[1], z=vb[2]),
                    angular=t["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                ),
                covariance=tcov,
            ),
        )
        self._put(self.topics.ground_truth, schema.ODOMETRY, ns, msg)

    def write_scene(self, scene: dict) -> None:
        """Record the simulated scene as JSON (``std_msgs/String``, latched). Written once,
        at :meth:`close`, stamped with the log's first message time; a second call replaces
        the first."""
        if not isinstance(scene, dict):
            raise LogArgumentError(f"scene: expected a dict, got {type(scene).__name__}")
        try:
            self._scene = json.dumps(scene, allow_nan=False, sort_keys=True)
        except (TypeError, ValueError) as e:
            raise LogArgumentError(f"scene: not JSON-serialisable ({e})") from None
