"""``sensor_msgs/Imu`` messages of a ROS 1 bag read straight from their wire bytes, all of a
topic at once.

A dive logs about 200 IMU samples a second; deserialising each into message objects and
then taking its fields apart one by one was most of the time a reconstruction spent
reading its navigation (about 40 us a sample, 5 s for a 10-minute dive). The ROS 1
layout of ``sensor_msgs/Imu`` is fixed after the header's ``frame_id`` string: a
quaternion, three 3-vectors and three 3 x 3 covariances, little-endian float64 without
padding. Messages that share one ``frame_id`` length (one driver writes one frame name)
are therefore rows of one structured array.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_BODY_BYTES = 8 * (4 + 9 + 3 + 9 + 3 + 9)


@dataclass(frozen=True)
class ImuColumns:
    """The fields of ``n`` IMU messages, in message order: header stamps ``sec`` and
    ``nanosec`` (n,) int64; ``orientation`` (n, 4) xyzw; ``orientation_cov0`` (n,) the
    first orientation covariance entry (-1: no orientation); ``angular_velocity`` (rad/s)
    and ``linear_acceleration`` (m/s^2) (n, 3); all float64 as recorded."""

    sec: np.ndarray
    nanosec: np.ndarray
    orientation: np.ndarray
    orientation_cov0: np.ndarray
    angular_velocity: np.ndarray
    linear_acceleration: np.ndarray


def _dtype(frame_id_bytes: int) -> np.dtype:
    return np.dtype(
        [
            ("seq", "<u4"),
            ("sec", "<u4"),
            ("nsec", "<u4"),
            ("frame_len", "<u4"),
            ("frame_id", f"V{frame_id_bytes}"),
            ("q", "<f8", (4,)),
            ("q_cov", "<f8", (9,)),
            ("w", "<f8", (3,)),
            ("w_cov", "<f8", (9,)),
            ("a", "<f8", (3,)),
            ("a_cov", "<f8", (9,)),
        ]
    )


def imu_columns(raws: list[bytes]) -> ImuColumns | None:
    """The fields of ROS 1 ``sensor_msgs/Imu`` wire messages ``raws``; None when they are
    not all one length with one ``frame_id`` length that fits it (then deserialise them one
    by one, which also says what is wrong with a damaged one)."""
    if not raws:
        return None
    size = len(raws[0])
    n_frame = size - 16 - _BODY_BYTES
    if n_frame < 0 or any(len(r) != size for r in raws):
        return None
    rec = np.frombuffer(b"".join(raws), dtype=_dtype(n_frame))
    if not (rec["frame_len"] == n_frame).all():
        return None
    return ImuColumns(
        sec=rec["sec"].astype(np.int64),
        nanosec=rec["nsec"].astype(np.int64),
        orientation=np.ascontiguousarray(rec["q"]),
        orientation_cov0=np.ascontiguousarray(rec["q_cov"][:, 0]),
        angular_velocity=np.ascontiguousarray(rec["w"]),
        linear_acceleration=np.ascontiguousarray(rec["a"]),
    )
