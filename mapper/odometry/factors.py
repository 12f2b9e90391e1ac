"""Custom GTSAM factors with analytic Jacobians, and the built-in ones we configure.

Pose3 tangent order is [rotation (3), translation (3)]; a perturbation is applied on the right,
``R' = R Exp(w)``, ``t' = t + R v``, so ``d(R a)/dw = -R [a]x`` and ``d(R^T b)/dw = [R^T b]x``.
"""

from __future__ import annotations

import gtsam
import numpy as np


def skew(a: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


def dvl_velocity_error(
    pose: gtsam.Pose3, v_map: np.ndarray, v_body_meas: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``e = R^T v_map - v_body`` (m/s) with its Jacobians w.r.t. the pose (3x6) and the
    map-frame velocity (3x3)."""
    R = pose.rotation().matrix()
    vb = R.T @ np.asarray(v_map, dtype=np.float64)
    H_pose = np.zeros((3, 6), order="F")
    H_pose[:, :3] = skew(vb)
    H_vel = np.asfortranarray(R.T)
    return vb - v_body_meas, H_pose, H_vel


def dvl_velocity_factor(
    pose_key: int, vel_key: int, v_body: np.ndarray, noise: gtsam.noiseModel.Base
) -> gtsam.CustomFactor:
    """DVL factor on (Pose3, map-frame velocity): the body velocity measured by the DVL (m/s,
    already moved to the body origin)."""
    meas = np.asarray(v_body, dtype=np.float64).copy()

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list | None) -> np.ndarray:
        k0, k1 = this.keys()
        e, Hp, Hv = dvl_velocity_error(values.atPose3(k0), values.atVector(k1), meas)
        if H is not None:
            H[0] = Hp
            H[1] = Hv
        return e

    return gtsam.CustomFactor(noise, [pose_key, vel_key], error)


def depth_error(
    pose: gtsam.Pose3, depth_meas: float, lever: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``e = -(t + R r)_z - d`` (m): predicted minus measured depth of a sensor at ``lever``
    (body frame) with its 1x6 Jacobian."""
    R = pose.rotation().matrix()
    t = pose.translation()
    pred = -(t[2] + R[2] @ lever)
    H = np.zeros((1, 6), order="F")
    H[0, :3] = (R @ skew(lever))[2]
    H[0, 3:] = -R[2]
    return np.array([pred - depth_meas]), H


def depth_factor(
    pose_key: int, depth_m: float, sigma_m: float, lever: np.ndarray | None = None
) -> gtsam.CustomFactor:
    """Unary depth factor (positive down) on a Pose3; ``lever`` is the sensor mount (m)."""
    r = np.zeros(3) if lever is None else np.asarray(lever, dtype=np.float64).copy()
    d = float(depth_m)
    noise = gtsam.noiseModel.Isotropic.Sigma(1, float(sigma_m))

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list | None) -> np.ndarray:
        e, Hp = depth_error(values.atPose3(this.keys()[0]), d, r)
        if H is not None:
            H[0] = Hp
        return e

    return gtsam.CustomFactor(noise, [pose_key], error)


def attitude_factor(pose_key: int, up_body: np.ndarray, sigma_rad: float) -> gtsam.NonlinearFactor:
    """Roll/pitch from gravity: the map's up axis seen in the body frame (unit (3,))."""
    up = np.asarray(up_body, dtype=np.float64)
    return gtsam.AttitudeFactorPose3(
        pose_key,
        gtsam.Unit3(np.array([0.0, 0.0, 1.0])),
        gtsam.noiseModel.Isotropic.Sigma(2, float(sigma_rad)),
        gtsam.Unit3(up / np.linalg.norm(up)),
    )


def robust(noise: gtsam.noiseModel.Base, kind: str, k: float) -> gtsam.noiseModel.Base:
    """Wrap a noise model in a Huber or Cauchy M-estimator (``kind='none'`` leaves it)."""
    if kind == "huber":
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(k), noise)
    if kind == "cauchy":
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy.Create(k), noise)
    return noise
