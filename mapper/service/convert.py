"""numpy <-> protobuf conversion for the ``mapper.v1`` contract, with the request checks.

Decoders raise :class:`~mapper.service.limits.RequestError` naming the field (e.g.
``pair.horizontal.bearings``) so the server can answer ``INVALID_ARGUMENT`` or
``RESOURCE_EXHAUSTED``. Packed point arrays are row-major ``[x0, y0, z0, x1, ...]``.
"""

from __future__ import annotations

import numpy as np

from mapper.measurements import DepthSample, DvlSample, ImuSample
from mapper.service import packed
from mapper.service.limits import RESOURCE_EXHAUSTED, RequestError
from mapper.service.proto_gen import mapper_pb2 as pb
from mapper.sonar import PolarImage, SonarError, SonarPair
from mapper.transforms import make_transform, matrix_to_quat, quat_to_matrix


def finite_scalar(value: float, field: str, *, positive: bool = False) -> float:
    v = float(value)
    if not np.isfinite(v):
        raise RequestError(field, f"must be finite, got {v}")
    if positive and v <= 0:
        raise RequestError(field, f"must be > 0, got {v}")
    return v


#: Largest accepted map/body coordinate magnitude (m): 100 km around the map origin.
MAX_COORDINATE_M = 1.0e5


def array_from_repeated(
    values, field: str, length: int | None = None, bound: float | None = None
) -> np.ndarray:
    """A repeated double field as a finite float64 array (optionally of an exact length and
    with every |value| <= ``bound``)."""
    a = np.asarray(values, dtype=np.float64)
    if length is not None and a.shape[0] != length:
        raise RequestError(field, f"expected {length} values, got {a.shape[0]}")
    if not np.isfinite(a).all():
        bad = int(np.flatnonzero(~np.isfinite(a))[0])
        raise RequestError(field, f"contains NaN or inf (first at index {bad})")
    if bound is not None and a.size and np.abs(a).max() > bound:
        bad = int(np.argmax(np.abs(a)))
        raise RequestError(field, f"value {a[bad]:g} at index {bad} is beyond +-{bound:g} m")
    return a


def points_from_proto(
    msg: pb.Points, field: str, max_points: int, *, allow_empty: bool = True
) -> np.ndarray:
    """``Points`` -> ``(N, 3) float64``; checks length, finiteness and the point limit."""
    n_values = len(msg.xyz)
    if n_values % 3:
        raise RequestError(f"{field}.xyz", f"length {n_values} is not a multiple of 3")
    if n_values // 3 > max_points:
        raise RequestError(
            f"{field}.xyz",
            f"{n_values // 3} points exceed the limit of {max_points} per request; split it",
            RESOURCE_EXHAUSTED,
        )
    if not n_values and not allow_empty:
        raise RequestError(f"{field}.xyz", "is empty")
    return array_from_repeated(msg.xyz, f"{field}.xyz", bound=MAX_COORDINATE_M).reshape(-1, 3)


def points_to_proto(points: np.ndarray) -> pb.Points:
    p = np.ascontiguousarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points: expected shape (N, 3), got {p.shape}")
    if len(p) >= packed.PACKED_MIN_POINTS:
        # the same message from its wire bytes: .tolist() made a Python float per value
        # (1.3 ms for 10 000 points, a fifth of a batch distance call through loopback)
        return pb.Points.FromString(packed.doubles_bytes(1, p.ravel()))
    return pb.Points(xyz=p.ravel().tolist())


def box_from_proto(box_min, box_max, field: str) -> tuple[np.ndarray, np.ndarray]:
    lo = array_from_repeated(box_min, "box_min", 3, MAX_COORDINATE_M)
    hi = array_from_repeated(box_max, "box_max", 3, MAX_COORDINATE_M)
    if not (hi > lo).all():
        raise RequestError("box_max", f"must exceed box_min on every axis ({lo} vs {hi})")
    return lo, hi


def pose_from_proto(msg: pb.Pose, field: str) -> np.ndarray:
    """``Pose`` -> 4x4 ``T_map_body``."""
    t = array_from_repeated(msg.position, f"{field}.position", 3, MAX_COORDINATE_M)
    q = array_from_repeated(msg.orientation_xyzw, f"{field}.orientation_xyzw", 4)
    norm = float(np.linalg.norm(q))
    if norm < 1e-9:
        raise RequestError(f"{field}.orientation_xyzw", "quaternion has zero norm")
    return make_transform(t, quat_to_matrix(q / norm))


def pose_to_proto(T: np.ndarray) -> pb.Pose:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"T_map_body: expected shape (4, 4), got {T.shape}")
    return pb.Pose(position=T[:3, 3].tolist(), orientation_xyzw=matrix_to_quat(T[:3, :3]).tolist())


def image_from_proto(
    msg: pb.SonarImage, field: str, default_aperture: float, max_pixels: int
) -> PolarImage:
    """``SonarImage`` -> :class:`PolarImage` (uint8)."""
    nr, nb = int(msg.n_ranges), int(msg.n_beams)
    if nr < 1:
        raise RequestError(f"{field}.n_ranges", f"must be >= 1, got {nr}")
    if nb < 1:
        raise RequestError(f"{field}.n_beams", f"must be >= 1, got {nb}")
    if nr * nb > max_pixels:
        raise RequestError(
            f"{field}.n_ranges", f"{nr} x {nb} pixels exceed {max_pixels}", RESOURCE_EXHAUSTED
        )
    if len(msg.intensities) != nr * nb:
        raise RequestError(
            f"{field}.intensities",
            f"expected n_ranges * n_beams = {nr * nb} bytes, got {len(msg.intensities)}",
        )
    img = np.frombuffer(msg.intensities, dtype=np.uint8).reshape(nr, nb)
    if len(msg.ranges):
        ranges = array_from_repeated(msg.ranges, f"{field}.ranges", nr)
    else:
        res = finite_scalar(msg.range_resolution, f"{field}.range_resolution", positive=True)
        ranges = res * (1.0 + np.arange(nr, dtype=np.float64))
    bearings = array_from_repeated(msg.bearings, f"{field}.bearings", nb)
    stamp = finite_scalar(msg.stamp, f"{field}.stamp")
    aperture = finite_scalar(msg.vertical_aperture, f"{field}.vertical_aperture")
    if aperture < 0 or aperture >= np.pi:
        raise RequestError(f"{field}.vertical_aperture", f"must be in [0, pi), got {aperture}")
    try:
        return PolarImage(
            img, ranges, bearings, stamp=stamp, vertical_aperture=aperture or default_aperture
        )
    except SonarError as e:
        raise RequestError(field, str(e)) from e


def image_to_proto(image: PolarImage) -> pb.SonarImage:
    img = image.intensities
    if img.dtype != np.uint8:
        img = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    return pb.SonarImage(
        stamp=float(image.stamp),
        n_ranges=img.shape[0],
        n_beams=img.shape[1],
        intensities=np.ascontiguousarray(img).tobytes(),
        ranges=np.asarray(image.ranges, float).tolist(),
        bearings=np.asarray(image.bearings, float).tolist(),
        vertical_aperture=float(image.vertical_aperture),
    )


def pair_from_proto(
    msg: pb.SonarPair, field: str, apertures: tuple[float, float], max_pixels: int
) -> SonarPair:
    if not msg.HasField("horizontal"):
        raise RequestError(f"{field}.horizontal", "missing")
    if not msg.HasField("vertical"):
        raise RequestError(f"{field}.vertical", "missing")
    h = image_from_proto(msg.horizontal, f"{field}.horizontal", apertures[0], max_pixels)
    v = image_from_proto(msg.vertical, f"{field}.vertical", apertures[1], max_pixels)
    return SonarPair(h, v)


def pair_to_proto(pair: SonarPair) -> pb.SonarPair:
    return pb.SonarPair(
        horizontal=image_to_proto(pair.horizontal), vertical=image_to_proto(pair.vertical)
    )


def imu_from_proto(msg: pb.ImuSample, field: str) -> ImuSample:
    q = None
    if len(msg.orientation_xyzw):
        q = array_from_repeated(msg.orientation_xyzw, f"{field}.orientation_xyzw", 4)
        n = float(np.linalg.norm(q))
        if n < 1e-9:
            raise RequestError(f"{field}.orientation_xyzw", "quaternion has zero norm")
        q = q / n
    return ImuSample(
        stamp=finite_scalar(msg.stamp, f"{field}.stamp"),
        angular_velocity=array_from_repeated(msg.angular_velocity, f"{field}.angular_velocity", 3),
        linear_acceleration=array_from_repeated(
            msg.linear_acceleration, f"{field}.linear_acceleration", 3
        ),
        orientation=q,
    )


def dvl_from_proto(msg: pb.DvlSample, field: str) -> DvlSample:
    alt = float(msg.altitude)
    if np.isinf(alt):
        raise RequestError(f"{field}.altitude", "must not be inf")
    valid = bool(msg.valid)
    if valid:
        velocity = array_from_repeated(msg.velocity, f"{field}.velocity", 3)
    elif len(msg.velocity) not in (0, 3):
        raise RequestError(f"{field}.velocity", f"expected 0 or 3 values, got {len(msg.velocity)}")
    else:  # lost bottom lock: the velocity is ignored, as the proto documents
        velocity = np.full(3, np.nan)
    return DvlSample(
        stamp=finite_scalar(msg.stamp, f"{field}.stamp"),
        velocity=velocity,
        valid=valid,
        altitude=alt if alt > 0 else float("nan"),
    )


def depth_from_proto(msg: pb.DepthSample, field: str) -> DepthSample:
    """``DepthSample`` -> :class:`~mapper.measurements.DepthSample`. The contract's pressure
    0 (unknown) becomes NaN, which tells navigation to use ``depth`` instead."""
    pressure = finite_scalar(msg.pressure, f"{field}.pressure")
    if pressure < 0:
        raise RequestError(
            f"{field}.pressure",
            f"must be >= 0 Pa (0 = unknown, then depth is used), got {pressure}",
        )
    return DepthSample(
        stamp=finite_scalar(msg.stamp, f"{field}.stamp"),
        depth=finite_scalar(msg.depth, f"{field}.depth"),
        pressure=pressure if pressure > 0 else float("nan"),
    )


def nav_to_request(sample, seq: int = 0) -> pb.IngestRequest:
    """A navigation sample (:mod:`mapper.measurements`) -> ``IngestRequest``."""
    if isinstance(sample, ImuSample):
        return pb.IngestRequest(
            seq=seq,
            imu=pb.ImuSample(
                stamp=float(sample.stamp),
                angular_velocity=np.asarray(sample.angular_velocity, float).tolist(),
                linear_acceleration=np.asarray(sample.linear_acceleration, float).tolist(),
                orientation_xyzw=[]
                if sample.orientation is None
                else np.asarray(sample.orientation, float).tolist(),
            ),
        )
    if isinstance(sample, DvlSample):
        alt = float(sample.altitude)
        return pb.IngestRequest(
            seq=seq,
            dvl=pb.DvlSample(
                stamp=float(sample.stamp),
                velocity=np.asarray(sample.velocity, float).tolist(),
                valid=bool(sample.valid),
                altitude=alt if np.isfinite(alt) else 0.0,
            ),
        )
    if isinstance(sample, DepthSample):
        pressure = float(sample.pressure)
        return pb.IngestRequest(
            seq=seq,
            depth=pb.DepthSample(
                stamp=float(sample.stamp),
                depth=float(sample.depth),
                pressure=pressure if np.isfinite(pressure) else 0.0,  # the contract's unknown
            ),
        )
    raise TypeError(f"sample: expected ImuSample, DvlSample or DepthSample, got {type(sample)}")


def cloud_to_proto(
    stamp: float, points_body: np.ndarray, T_map_body: np.ndarray | None = None
) -> pb.FusedCloud:
    msg = pb.FusedCloud(stamp=float(stamp), points_body=points_to_proto(points_body))
    if T_map_body is not None:
        msg.pose.CopyFrom(pose_to_proto(T_map_body))
    return msg


def cloud_from_proto(
    msg: pb.FusedCloud, field: str, max_points: int
) -> tuple[float, np.ndarray, np.ndarray | None]:
    stamp = finite_scalar(msg.stamp, f"{field}.stamp")
    pts = points_from_proto(msg.points_body, f"{field}.points_body", max_points)
    T = pose_from_proto(msg.pose, f"{field}.pose") if msg.HasField("pose") else None
    return stamp, pts, T


def mount_to_proto(T_body_sensor: np.ndarray) -> pb.Mount:
    """A 4x4 ``T_body_sensor`` -> ``Mount`` (position m, unit quaternion xyzw)."""
    T = np.asarray(T_body_sensor, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"T_body_sensor: expected shape (4, 4), got {T.shape}")
    return pb.Mount(position=T[:3, 3].tolist(), orientation_xyzw=matrix_to_quat(T[:3, :3]).tolist())


def _sonar_to_proto(rig, which: str) -> pb.SonarGeometry:
    s = getattr(rig, which)
    return pb.SonarGeometry(
        model=s.model,
        mount=mount_to_proto(rig.sonar_mount(which)),
        horizontal_aperture=float(s.horizontal_aperture_rad),
        vertical_aperture=float(s.vertical_aperture_rad),
        n_beams=int(s.n_beams),
        range=float(s.range_m),
        range_resolution=float(s.range_resolution_m),
        bearing_sign=int(s.bearing_sign),
        beamwidth=float(s.beamwidth_rad),
    )


def rig_to_proto(rig) -> pb.Rig:
    """A :class:`~mapper.rig.Rig` -> ``Rig``: the geometry a client needs to feed raw
    samples (sonar mounts with the pair's pitch, navigation sensor mounts, the pressure
    sensor's conversion)."""
    return pb.Rig(
        name=rig.name,
        nav_time_offset=float(rig.nav_time_offset_s),
        pitch=float(rig.pitch_rad),
        preset=rig.preset,
        horizontal=_sonar_to_proto(rig, "horizontal"),
        vertical=_sonar_to_proto(rig, "vertical"),
        imu=pb.ImuGeometry(
            model=rig.imu.model,
            mount=mount_to_proto(rig.imu.mount.T_body_sensor),
            rate=float(rig.imu.rate_hz),
            publishes_orientation=bool(rig.imu.publishes_orientation),
        ),
        dvl=pb.DvlGeometry(
            model=rig.dvl.model,
            mount=mount_to_proto(rig.dvl.mount.T_body_sensor),
            rate=float(rig.dvl.rate_hz),
            max_speed=float(rig.dvl.max_speed_mps),
        ),
        pressure=pb.PressureGeometry(
            model=rig.pressure.model,
            mount=mount_to_proto(rig.pressure.mount.T_body_sensor),
            rate=float(rig.pressure.rate_hz),
            water_density=float(rig.pressure.water_density_kg_m3),
            atmospheric_pressure=float(rig.pressure.atmospheric_pressure_pa),
            depth_sigma=float(rig.pressure.depth_sigma_m),
        ),
    )


def hit_voxel_index(
    hit: np.ndarray, entry: np.ndarray, unit_dirs: np.ndarray, resolution: float
) -> np.ndarray:
    """Index (N, 3) int64 of the voxel each ray entered at ``entry`` (N, 3) m along
    ``unit_dirs``; zeros for misses. The entry point lies on the voxel's boundary, so the
    voxel is the one a step of a ten-thousandth of a voxel further along the ray is in."""
    hit = np.asarray(hit, bool)
    out = np.zeros((len(hit), 3), np.int64)
    if hit.any():
        inside = entry[hit] + unit_dirs[hit] * (1e-4 * resolution)
        out[hit] = np.floor(inside / resolution).astype(np.int64)
    return out


_DEVICE_STATES = {
    "connecting": pb.DEVICE_STATE_CONNECTING,
    "ok": pb.DEVICE_STATE_OK,
    "degraded": pb.DEVICE_STATE_DEGRADED,
}


def device_status(health) -> pb.DeviceStatus:
    """A :class:`~mapper.devices.driver.DeviceHealth` as ``mapper.v1.DeviceStatus``."""
    age = health.last_message_age_s
    return pb.DeviceStatus(
        name=health.name,
        state=_DEVICE_STATES.get(health.state, pb.DEVICE_STATE_UNSPECIFIED),
        since=float(health.since),
        reason=health.reason,
        messages=int(health.messages),
        garbled=int(health.garbled),
        reconnects=int(health.reconnects),
        last_message_age=-1.0 if age is None else float(age),
    )
