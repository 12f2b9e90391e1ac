"""One IMU sample's attitude update, compiled: the per-sample arithmetic of
:class:`~mapper.odometry.dead_reckoning.DeadReckoner`.

A dive has ~10^5 IMU samples and each needs a few 3x3 products, two rotation exponentials
and a quaternion; NumPy spends more time per call on such small arrays than on the
arithmetic, which made the attitude the largest serial cost of a reconstruction. Here the
same formulas run as plain loops in one call per sample. All matrices are ``R_map_body``
(3, 3) float64; rates rad/s, specific force m/s^2, times s.
"""

from __future__ import annotations

import math

import numba
import numpy as np

_G = 9.80665


@numba.njit(cache=True, nogil=True, inline="always")
def _matmul(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    out = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            out[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j]
    return out


@numba.njit(cache=True, nogil=True, inline="always")
def _so3_exp(x: float, y: float, z: float) -> np.ndarray:
    """Rodrigues' formula for the rotation vector (x, y, z) rad."""
    th2 = x * x + y * y + z * z
    th = math.sqrt(th2)
    K = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    R = np.eye(3) + K
    if th < 1e-9:
        return R
    a = math.sin(th) / th
    b = (1.0 - math.cos(th)) / th2
    KK = _matmul(K, K)
    for i in range(3):
        for j in range(3):
            R[i, j] = (1.0 if i == j else 0.0) + a * K[i, j] + b * KK[i, j]
    return R


@numba.njit(cache=True, nogil=True)
def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rotation matrix of the rotation vector ``w`` (3,) rad."""
    return _so3_exp(w[0], w[1], w[2])


@numba.njit(cache=True, nogil=True)
def quat_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a quaternion ``[x, y, z, w]`` (normalised here)."""
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    x, y, z, w = q[0] / n, q[1] / n, q[2] / n, q[3] / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


@numba.njit(cache=True, nogil=True)
def sample_ok(w: np.ndarray, f: np.ndarray, q: np.ndarray, has_q: bool) -> bool:
    """Finite rate and force, and (when ``has_q``) a finite quaternion within 0.1 of unit
    squared norm."""
    for k in range(3):
        if not (math.isfinite(w[k]) and math.isfinite(f[k])):
            return False
    if has_q:
        n2 = 0.0
        for k in range(4):
            if not math.isfinite(q[k]):
                return False
            n2 += q[k] * q[k]
        return abs(n2 - 1.0) < 0.1
    return True


@numba.njit(cache=True, nogil=True)
def attitude_step(
    R_prev: np.ndarray,
    w: np.ndarray,
    f: np.ndarray,
    q: np.ndarray,
    has_q: bool,
    R_body_imu: np.ndarray,
    R_align: np.ndarray,
    R_imu_body: np.ndarray,
    dt: float,
    tau: float,
    tilt_tau: float,
    M: np.ndarray,
) -> np.ndarray:
    """The attitude after one IMU step of ``dt`` from ``R_prev``, and ``M`` (the attitude
    integral) advanced in place by that step's trapezoid. ``w`` and ``f`` are the IMU's
    rate and specific force in its own frame, ``R_body_imu`` its mount.

    With an orientation ``q`` (the IMU's own, map <- imu), the measured attitude is
    ``R_align @ R(q) @ R_imu_body``; with ``tau > 0`` the gyro-propagated attitude is pulled
    towards it by ``min(1, dt / tau)`` of the error (a complementary filter), unless they
    differ by more than ~6 deg, when the measurement is taken. Without one, the gyro
    propagation gets an accelerometer tilt correction of time constant ``tilt_tau`` while
    the specific force is within 1 m/s^2 of gravity.
    """
    w_b = np.empty(3)
    f_b = np.empty(3)
    for i in range(3):
        w_b[i] = R_body_imu[i, 0] * w[0] + R_body_imu[i, 1] * w[1] + R_body_imu[i, 2] * w[2]
        f_b[i] = R_body_imu[i, 0] * f[0] + R_body_imu[i, 1] * f[1] + R_body_imu[i, 2] * f[2]
    if has_q:
        R_meas = _matmul(_matmul(R_align, quat_matrix(q)), R_imu_body)
        if tau > 0:
            R = _matmul(R_prev, _so3_exp(w_b[0] * dt, w_b[1] * dt, w_b[2] * dt))
            # E = R^T R_meas; e = vee of its skew part
            E = _matmul(R.T.copy(), R_meas)
            ex = 0.5 * (E[2, 1] - E[1, 2])
            ey = 0.5 * (E[0, 2] - E[2, 0])
            ez = 0.5 * (E[1, 0] - E[0, 1])
            if ex * ex + ey * ey + ez * ez > 0.01:
                R = R_meas
            else:
                k = min(1.0, dt / tau)
                R = _matmul(R, _so3_exp(k * ex, k * ey, k * ez))
        else:
            R = R_meas
    else:
        R = _matmul(R_prev, _so3_exp(w_b[0] * dt, w_b[1] * dt, w_b[2] * dt))
        g = math.sqrt(f_b[0] * f_b[0] + f_b[1] * f_b[1] + f_b[2] * f_b[2])
        if abs(g - _G) < 1.0 and tilt_tau > 0:
            k = min(1.0, dt / tilt_tau)
            u = R[2, :]  # R^T e_z: the predicted up direction in the body frame
            m0, m1, m2 = f_b[0] / g, f_b[1] / g, f_b[2] / g
            cx = u[1] * m2 - u[2] * m1
            cy = u[2] * m0 - u[0] * m2
            cz = u[0] * m1 - u[1] * m0
            R = _matmul(R, _so3_exp(-k * cx, -k * cy, -k * cz))
    for i in range(3):
        for j in range(3):
            M[i, j] += 0.5 * (R_prev[i, j] + R[i, j]) * dt  # R linear between samples
    return R
