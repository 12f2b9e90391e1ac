"""Rigid transforms as 4x4 homogeneous matrices (float64).

Conventions (ROS REP 103): right-handed, ``T_a_b`` maps points in frame *b* into frame *a*;
quaternions are ``[x, y, z, w]``; roll-pitch-yaw are intrinsic Z-Y-X (yaw, then pitch, then
roll), angles in radians. Positive pitch turns the x axis towards -z, i.e. nose down.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation


def make_transform(translation: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """4x4 transform from a translation (3,) in metres and a 3x3 rotation matrix."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(rotation, dtype=np.float64)
    T[:3, 3] = np.asarray(translation, dtype=np.float64)
    return T


def rpy_to_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Rotation matrix from roll, pitch, yaw in radians (R = Rz(yaw) Ry(pitch) Rx(roll))."""
    return Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix()


def matrix_to_rpy(R: np.ndarray) -> np.ndarray:
    """(roll, pitch, yaw) in radians of a rotation matrix."""
    yaw, pitch, roll = Rotation.from_matrix(R).as_euler("ZYX")
    return np.array([roll, pitch, yaw])


def quat_to_matrix(q_xyzw: np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit quaternion [x, y, z, w]."""
    return Rotation.from_quat(q_xyzw).as_matrix()


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternion [x, y, z, w] of a rotation matrix, with w >= 0."""
    q = Rotation.from_matrix(R).as_quat()
    return q if q[3] >= 0 else -q


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform."""
    R = T[:3, :3]
    Ti = np.eye(4)
    Ti[:3, :3] = R.T
    Ti[:3, 3] = -R.T @ T[:3, 3]
    return Ti


def apply(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to (N, 3) points."""
    return points @ T[:3, :3].T + T[:3, 3]


def yaw_of(R: np.ndarray) -> float | np.ndarray:
    """Heading (rad) of a body-to-map rotation or pose (3, 3) / (4, 4), or of a stack of
    them: the angle of the body x axis about the map's z."""
    if np.ndim(R) == 2:  # one rotation: scalar maths (dead reckoning calls it per sample)
        return math.atan2(R[1, 0], R[0, 0])
    R = np.asarray(R)
    return np.arctan2(R[..., 1, 0], R[..., 0, 0])


def planar_alignment(T_to: np.ndarray, T_from: np.ndarray) -> np.ndarray:
    """The x-y translation and rotation about z taking pose ``T_from`` onto ``T_to`` in
    position and heading (both (4, 4) in level frames, z up): what relates two frames that
    share gravity and depth but not their horizontal origin and heading."""
    yaw = yaw_of(T_to) - yaw_of(T_from)
    T = np.eye(4)
    T[:3, :3] = rpy_to_matrix(0.0, 0.0, yaw)
    T[:2, 3] = T_to[:2, 3] - (T[:3, :3] @ T_from[:3, 3])[:2]
    return T
