"""The heading transient at the start of dead reckoning, and its correction.

Dead reckoning takes its first attitude from one raw AHRS sample, then a complementary filter
(time constant ``attitude_smoothing_tau_s``) pulls the gyro-propagated attitude towards the
AHRS output, whose white noise it averages out. The first sample's yaw noise (the AHRS's
``orientation_sigma_rad``, 0.5 deg on the default rig) is therefore not a turn of the vehicle,
yet dead reckoning turns it out over the first few time constants. The first keyframe fixes
the map frame's heading with that first sample, so every later pose, and the whole map around
the start, appears rotated by it: on the simulated 10-minute pier and mooring dives, 0.2-0.3
deg, i.e. several cm at the 20-40 m the dives reach from their start.

:class:`InitialHeading` follows the gyro alone (the same propagation as dead reckoning,
without the AHRS pull) from the first IMU sample. For ``window_s`` seconds it reports the yaw
turning the dead-reckoned attitude onto that gyro chain; afterwards it holds the mean of that
offset over the window's last ``average_s`` seconds, once the filter has settled on the AHRS
average. Left-multiplied onto every dead-reckoned pose, this keeps the relative headings the
gyro measured during the transient and changes nothing after it (a constant rotation leaves
relative poses unchanged), so the first pose is the one consistent with the AHRS average.
"""

from __future__ import annotations

import math

import numpy as np

from mapper.odometry.attitude_step import so3_exp
from mapper.transforms import yaw_of


def yaw_rotation(yaw: float) -> np.ndarray:
    """4x4 rotation by ``yaw`` (rad) about the map's z axis through the map origin."""
    T = np.eye(4)
    c, s = math.cos(yaw), math.sin(yaw)
    T[:2, :2] = [[c, -s], [s, c]]
    return T


class InitialHeading:
    """Yaw offset (rad, about the map's z) from the dead-reckoned attitude to the gyro-only
    chain started at the first IMU sample; frozen after ``window_s`` (s) at its mean over the
    last ``average_s`` (s). ``window_s = 0`` disables it (offset 0)."""

    def __init__(self, window_s: float, average_s: float) -> None:
        self.window_s = float(window_s)
        self.average_s = min(float(average_s), self.window_s)
        self._t0: float | None = None
        self._t: float | None = None
        self._R_gyro: np.ndarray | None = None
        self._offset = 0.0
        self._sum = 0.0
        self._n = 0
        self._ts: list[float] = []  # the window's sample stamps (s) and offsets (rad)
        self._offsets: list[float] = []
        self.frozen: float | None = None if self.window_s > 0 else 0.0

    def add(self, t: float, R_dr: np.ndarray, omega_body: np.ndarray) -> None:
        """One IMU sample at ``t`` (s) after dead reckoning took it: its attitude ``R_dr``
        (body to map) and body rate ``omega_body`` (rad/s), propagated like dead reckoning."""
        if self.frozen is not None:
            return
        if self._t0 is None:
            self._t0, self._t, self._R_gyro = t, t, np.array(R_dr, dtype=np.float64)
            self._ts.append(t)
            self._offsets.append(0.0)
            return
        self._R_gyro = self._R_gyro @ so3_exp(np.asarray(omega_body, np.float64) * (t - self._t))
        self._t = t
        d = yaw_of(self._R_gyro) - yaw_of(R_dr)
        self._offset = (d + math.pi) % (2 * math.pi) - math.pi
        self._ts.append(t)
        self._offsets.append(self._offset)
        if t - self._t0 >= self.window_s - self.average_s:
            self._sum += self._offset
            self._n += 1
        if t - self._t0 >= self.window_s:
            self.frozen = self._sum / max(self._n, 1)

    @property
    def offset(self) -> float:
        """The current yaw offset (rad): live during the window, then the frozen mean."""
        return self._offset if self.frozen is None else self.frozen

    def correct(self, T_dr: np.ndarray) -> np.ndarray:
        """A dead-reckoned ``T_map_body`` (4x4) with the current offset applied."""
        if self.offset == 0.0:
            return T_dr
        return yaw_rotation(self.offset) @ T_dr

    def correct_history(self, stamps: np.ndarray, T_dr: np.ndarray) -> np.ndarray:
        """Dead-reckoned poses ``(M, 4, 4)`` at ``stamps`` (s, increasing) with the offset each
        had when it was dead-reckoned: that of the newest IMU sample at or before it, as
        :meth:`correct` applies it to a frame."""
        if not self._ts or len(stamps) == 0:
            return T_dr
        k = np.searchsorted(self._ts, stamps, side="right") - 1
        live = np.asarray(self._offsets)[np.clip(k, 0, None)]
        yaw = np.where(k >= len(self._ts) - 1, self.offset, np.where(k < 0, 0.0, live))
        c, s = np.cos(yaw), np.sin(yaw)
        R = np.zeros((len(yaw), 4, 4))
        R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1] = c, -s, s, c
        R[:, 2, 2] = R[:, 3, 3] = 1.0
        return R @ T_dr
