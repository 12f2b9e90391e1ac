"""The compiled IMU attitude step against the same formulas in NumPy, and the dead
reckoner on an IMU whose orientation output starts late."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from mapper.measurements import ImuSample
from mapper.odometry.attitude_step import attitude_step, quat_matrix, sample_ok
from mapper.odometry.config import NavConfig
from mapper.odometry.dead_reckoning import DeadReckoner
from mapper.rig import default_rig
from mapper.transforms import rpy_to_matrix


def _exp(w: np.ndarray) -> np.ndarray:
    th = np.linalg.norm(w)
    K = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if th < 1e-9:
        return np.eye(3) + K
    return np.eye(3) + math.sin(th) / th * K + (1 - math.cos(th)) / th**2 * (K @ K)


def _quat(q: np.ndarray) -> np.ndarray:
    x, y, z, w = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _reference(R_prev, w, f, q, R_body_imu, R_align, dt, tau, tilt_tau):
    """The NumPy formulas the dead reckoner used before they were compiled."""
    w_b, f_b = R_body_imu @ w, R_body_imu @ f
    if q is not None:
        R_meas = R_align @ _quat(q) @ R_body_imu.T
        if tau > 0:
            R = R_prev @ _exp(w_b * dt)
            E = R.T @ R_meas
            e = 0.5 * np.array([E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1]])
            R = R_meas if e @ e > 0.01 else R @ _exp(min(1.0, dt / tau) * e)
        else:
            R = R_meas
    else:
        R = R_prev @ _exp(w_b * dt)
        g = np.linalg.norm(f_b)
        if abs(g - 9.80665) < 1.0 and tilt_tau > 0:
            k = min(1.0, dt / tilt_tau)
            R = R @ _exp(-k * np.cross(R[2, :], f_b / g))
    return R, 0.5 * (R_prev + R) * dt


angle = st.floats(-math.pi, math.pi)
rate = st.floats(-3.0, 3.0)


@settings(max_examples=200, deadline=None)
@given(
    rpy=st.tuples(angle, angle, angle),
    mount=st.tuples(angle, angle, angle),
    align=angle,
    w=st.tuples(rate, rate, rate),
    f=st.tuples(st.floats(-12, 12), st.floats(-12, 12), st.floats(-12, 12)),
    q=st.one_of(
        st.none(), st.tuples(*[st.floats(-1, 1)] * 4).filter(lambda v: sum(map(abs, v)) > 0.1)
    ),
    dt=st.floats(1e-4, 0.05),
    tau=st.sampled_from([0.0, 0.5, 1.0]),
    tilt_tau=st.sampled_from([0.0, 20.0]),
)
def test_compiled_step_equals_the_numpy_formulas(rpy, mount, align, w, f, q, dt, tau, tilt_tau):
    R_prev = rpy_to_matrix(*rpy)
    R_body_imu = rpy_to_matrix(*mount)
    R_align = rpy_to_matrix(0.0, 0.0, align)
    w, f = np.array(w), np.array(f)
    qa = None if q is None else np.array(q)
    R_ref, dM_ref = _reference(R_prev, w, f, qa, R_body_imu, R_align, dt, tau, tilt_tau)
    M = np.full((3, 3), 0.25)
    R = attitude_step(
        R_prev,
        w,
        f,
        np.zeros(4) if qa is None else qa,
        qa is not None,
        R_body_imu,
        R_align,
        R_body_imu.T.copy(),
        dt,
        tau,
        tilt_tau,
        M,
    )
    np.testing.assert_allclose(R, R_ref, atol=1e-12)
    np.testing.assert_allclose(M - 0.25, dM_ref, atol=1e-12)


def test_quat_matrix_and_sample_checks():
    q = np.array([0.1, -0.2, 0.3, 0.9])
    np.testing.assert_allclose(quat_matrix(q), _quat(q), atol=1e-15)
    ok = np.ones(3)
    assert sample_ok(ok, ok, np.array([0.0, 0.0, 0.0, 1.0]), True)
    assert sample_ok(ok, ok, np.zeros(4), False)
    assert not sample_ok(np.array([np.nan, 0, 0]), ok, np.zeros(4), False)
    assert not sample_ok(ok, np.array([0, np.inf, 0]), np.zeros(4), False)
    assert not sample_ok(ok, ok, np.array([0.0, 0.0, 0.0, 1.5]), True)  # not a unit quaternion
    assert not sample_ok(ok, ok, np.array([0.0, np.nan, 0.0, 1.0]), True)


def test_orientation_output_that_starts_late_keeps_the_heading():
    """An IMU whose first samples carry no orientation (the AHRS still converging) and
    later ones do: the heading integrated so far carries on, with no jump and no crash."""
    rig = default_rig()
    dr = DeadReckoner(rig, NavConfig(), {})
    R_imu_body = rig.imu.mount.T_body_sensor[:3, :3].T
    yaw_rate = 0.2  # rad/s about the map's z
    w_imu = R_imu_body @ np.array([0.0, 0.0, yaw_rate])
    f_imu = R_imu_body @ np.array([0.0, 0.0, 9.80665])
    for k in range(101):  # 1 s without orientation: yaw 0.2 rad by the gyro
        dr.add_imu(ImuSample(k * 0.01, w_imu, f_imu, None))
    yaw_before = math.atan2(dr.R[1, 0], dr.R[0, 0])
    assert abs(yaw_before - 0.2) < 1e-3
    # The AHRS reports an unrelated absolute heading (1.5 rad) from now on.
    for k in range(101, 201):
        a = 1.5 + yaw_rate * (k - 101) * 0.01
        R_map_imu = rpy_to_matrix(0.0, 0.0, a) @ R_imu_body
        x, y, z, w = _xyzw(R_map_imu)
        assert dr.add_imu(ImuSample(k * 0.01, w_imu, f_imu, np.array([x, y, z, w])))
    yaw_after = math.atan2(dr.R[1, 0], dr.R[0, 0])
    assert abs(yaw_after - 0.4) < 2e-3  # 0.2 rad more, continuous with the gyro's heading


def _xyzw(R: np.ndarray) -> tuple[float, float, float, float]:
    from scipy.spatial.transform import Rotation

    return tuple(Rotation.from_matrix(R).as_quat())
