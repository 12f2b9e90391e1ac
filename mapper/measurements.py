"""Navigation measurements as they come off the vehicle, in time order.

Times are float seconds (the ROS header stamp). Vectors are float64 numpy arrays in the
sensor's own frame as mounted on the body (see the rig); quaternions are ``[x, y, z, w]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ImuSample:
    """Angular rate (rad/s), specific force (m/s^2, includes +g upward when at rest) and,
    when the device publishes one, its attitude ``orientation`` (map <- imu, xyzw)."""

    stamp: float
    angular_velocity: np.ndarray
    linear_acceleration: np.ndarray
    orientation: np.ndarray | None = None


@dataclass(frozen=True)
class DvlSample:
    """Body-frame velocity (m/s) of the DVL; ``valid`` is False when bottom lock is lost."""

    stamp: float
    velocity: np.ndarray
    valid: bool = True
    altitude: float = float("nan")


@dataclass(frozen=True)
class DepthSample:
    """Sensor depth (m, positive down) and absolute pressure (Pa)."""

    stamp: float
    depth: float
    pressure: float


@dataclass(frozen=True)
class PoseSample:
    """Ground-truth (or estimated) ``T_map_body``: position (m), orientation (xyzw), and
    linear velocity in the map frame (m/s)."""

    stamp: float
    position: np.ndarray
    orientation: np.ndarray
    velocity: np.ndarray | None = None


NavSample = ImuSample | DvlSample | DepthSample
