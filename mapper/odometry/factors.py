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


def heading_corrected(
    T_rel: gtsam.Pose3, bias: float, dt: float, up_body: np.ndarray
) -> gtsam.Pose3:
    """The dead-reckoned relative pose ``T_rel`` (``dt`` s) with the turn a heading bias
    ``bias`` (rad/s) about ``up_body`` (the map's vertical in the end frame) taken out:
    ``T_rel Exp(-bias dt up_body)``."""
    return T_rel.compose(gtsam.Pose3(gtsam.Rot3.Expmap(-bias * dt * up_body), np.zeros(3)))


def heading_bias_between_error(
    Xi: gtsam.Pose3,
    Xj: gtsam.Pose3,
    bias: float,
    T_rel: gtsam.Pose3,
    dt: float,
    up_body: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Error (6,) of a dead-reckoned relative pose ``T_rel`` (``dt`` s long) whose heading
    drifted by a gyro bias ``bias`` (rad/s) about the vertical, and its Jacobians w.r.t.
    ``Xi``, ``Xj`` (6x6) and the bias (6x1).

    The attitude that dead reckoning integrates turns by ``bias * dt`` about the map's vertical
    more than the vehicle did; ``up_body`` is that vertical in keyframe j's body frame, so the
    true relative pose is ``M`` (:func:`heading_corrected`) and ``e = Log(M^-1 Xi^-1 Xj)``
    (``BetweenFactorPose3``'s error with ``M`` as the measurement). The position increment's
    own bias error (``bias dt`` times the distance) is second order and left out.
    """
    M = heading_corrected(T_rel, bias, dt, up_body)
    H_di, H_dj = np.zeros((6, 6), order="F"), np.zeros((6, 6), order="F")
    D = Xi.between(Xj, H_di, H_dj)
    H_m, H_d = np.zeros((6, 6), order="F"), np.zeros((6, 6), order="F")
    e = M.localCoordinates(D, H_m, H_d)
    # M(b + db) = M(b) Exp([-db dt up_body, 0]): right perturbation of the measurement
    dM = np.zeros((6, 1))
    dM[:3, 0] = -dt * up_body
    return e, H_d @ H_di, H_d @ H_dj, np.asfortranarray(H_m @ dM)


def heading_bias_between_factor(
    key_i: int,
    key_j: int,
    key_bias: int,
    T_rel: np.ndarray,
    dt: float,
    up_body: np.ndarray,
    noise: gtsam.noiseModel.Base,
) -> gtsam.CustomFactor:
    """Between factor of a dead-reckoned ``T_rel`` (4x4) on (Pose3 i, Pose3 j, the gyro's
    heading bias as a 1-vector in rad/s); see :func:`heading_bias_between_error`."""
    T = gtsam.Pose3(np.asarray(T_rel, dtype=np.float64))
    up = np.asarray(up_body, dtype=np.float64) / np.linalg.norm(up_body)
    dt = float(dt)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list | None) -> np.ndarray:
        ki, kj, kb = this.keys()
        b = float(values.atVector(kb)[0])
        e, Hi, Hj, Hb = heading_bias_between_error(
            values.atPose3(ki), values.atPose3(kj), b, T, dt, up
        )
        if H is not None:
            H[0], H[1], H[2] = Hi, Hj, Hb
        return e

    return gtsam.CustomFactor(noise, [key_i, key_j, key_bias], error)


def robust(noise: gtsam.noiseModel.Base, kind: str, k: float) -> gtsam.noiseModel.Base:
    """Wrap a noise model in a Huber or Cauchy M-estimator (``kind='none'`` leaves it)."""
    if kind == "huber":
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(k), noise)
    if kind == "cauchy":
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy.Create(k), noise)
    return noise
