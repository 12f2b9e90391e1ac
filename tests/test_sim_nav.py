"""Simulated navigation sensors: IMU at rest, DVL dropouts, depth, determinism."""

import dataclasses

import numpy as np
import pytest

from mapper.rig import GRAVITY_M_S2, default_rig
from mapper.sim.nav_sensors import (
    dropout_mask,
    ground_truth,
    noise_free_rig,
    simulate_depth,
    simulate_dvl,
    simulate_imu,
)
from mapper.sim.scenes import make_scene
from mapper.sim.trajectories import Trajectory, make_trajectory
from mapper.transforms import quat_to_matrix


def _still(duration=20.0, depth=2.0, yaw=0.3, scene=None):
    return Trajectory(
        "still",
        duration,
        lambda t: np.tile([1.0, 2.0, -depth], (len(t), 1)),
        lambda t: np.tile([0.0, 0.0, yaw], (len(t), 1)),
        scene,
    )


def test_imu_at_rest_measures_plus_g():
    rig = default_rig()
    imu = simulate_imu(_still(), rig, np.random.default_rng(0))
    assert len(imu) == pytest.approx(20.0 * rig.imu.rate_hz, abs=1)
    acc = np.array([s.linear_acceleration for s in imu])
    gyro = np.array([s.angular_velocity for s in imu])
    np.testing.assert_allclose(acc.mean(axis=0), [0, 0, GRAVITY_M_S2], atol=0.08)
    # noise as configured: density * sqrt(rate)
    sig = rig.imu.accel_noise_density * np.sqrt(rig.imu.rate_hz)
    assert np.std(acc[:, 0] - acc[:, 0].mean()) == pytest.approx(sig, rel=0.15)
    assert np.abs(gyro.mean(axis=0)).max() < 5 * rig.imu.gyro_bias_initial_sigma
    q = np.array([s.orientation for s in imu])
    R = quat_to_matrix(q)
    yaw = np.arctan2(R[:, 1, 0], R[:, 0, 0])
    assert np.abs(yaw - 0.3).max() < 0.1


def test_imu_noise_free_matches_kinematics_on_a_moving_trajectory():
    rig = noise_free_rig(default_rig())
    traj = make_trajectory("pier", make_scene("pier"), 30.0)
    imu = simulate_imu(traj, rig, np.random.default_rng(0))
    t = np.array([s.stamp for s in imu])
    # integrate the gyro + accelerometer and compare the velocity change with the truth
    R = traj.rotation(t)
    f = np.array([s.linear_acceleration for s in imu])
    a_map = np.einsum("nij,nj->ni", R, f) + [0, 0, -GRAVITY_M_S2]
    dv = np.trapezoid(a_map, t, axis=0)
    v = traj.velocity_map(t)
    np.testing.assert_allclose(dv, v[-1] - v[0], atol=1e-4)
    q = np.array([s.orientation for s in imu])
    np.testing.assert_allclose(np.abs(np.einsum("nij,nij->n", quat_to_matrix(q), R)), 3.0)


def test_dvl_dropouts_occur_and_are_flagged():
    rig = default_rig()
    dvl_cfg = dataclasses.replace(rig.dvl, dropout_rate_per_s=0.05, dropout_mean_s=3.0)
    rig = dataclasses.replace(rig, dvl=dvl_cfg)
    scene = make_scene("pier")
    traj = make_trajectory("pier", scene, 300.0)
    dvl = simulate_dvl(traj, rig, np.random.default_rng(4))
    valid = np.array([s.valid for s in dvl])
    assert 0.05 < 1 - valid.mean() < 0.35  # expected 1 - exp(-rate * mean) = 14 % lost
    lost_v = np.array([s.velocity for s in dvl])[~valid]
    assert np.isnan(lost_v).all()
    # runs, not isolated samples: mean run length ~ dropout_mean_s * rate
    edges = np.flatnonzero(np.diff(valid.astype(int)) == -1)
    assert len(edges) >= 5
    good = np.array([s.velocity for s in dvl])[valid]
    t = np.array([s.stamp for s in dvl])[valid]
    R = traj.rotation(t)
    _, v_map, _ = traj.point_kinematics(t, np.asarray(rig.dvl.mount.xyz_m))
    truth = np.einsum("nji,nj->ni", R, v_map)
    err = good - truth
    assert np.std(err) == pytest.approx(rig.dvl.velocity_sigma_mps, rel=0.15)
    alt = np.array([s.altitude for s in dvl])[valid]
    p = traj.pose(t)[:, :3, 3] + R @ np.asarray(rig.dvl.mount.xyz_m)
    # altitude over the (gently sloping) seabed below, along body -z (small tilt)
    assert np.abs(alt - (p[:, 2] - scene.seabed_z(p[:, :2]))).max() < 0.1


def test_dropout_mask_rate():
    t = np.arange(0, 20000, 0.2)
    lost = dropout_mask(t, 0.01, 2.0, np.random.default_rng(0))
    assert lost.mean() == pytest.approx(0.01 * 2.0, rel=0.3)


def test_depth_matches_trajectory_within_noise():
    rig = default_rig()
    traj = make_trajectory("orbit_depths", make_scene("bop"), 120.0)
    dep = simulate_depth(traj, rig, np.random.default_rng(5))
    t = np.array([s.stamp for s in dep])
    d = np.array([s.depth for s in dep])
    p = np.array([s.pressure for s in dep])
    pos, _, _ = traj.point_kinematics(t, np.asarray(rig.pressure.mount.xyz_m))
    err = d - (-pos[:, 2])
    assert abs(err.mean()) < 3 * rig.pressure.depth_sigma_m / np.sqrt(len(t)) + 1e-3
    assert np.std(err) == pytest.approx(rig.pressure.depth_sigma_m, rel=0.2)
    np.testing.assert_allclose(rig.pressure.depth_from_pressure(p), d)


def test_ground_truth_and_determinism():
    rig = default_rig()
    traj = make_trajectory("orbit", make_scene("piling"), 10.0)
    gt = ground_truth(traj, 50.0)
    assert len(gt) == 501
    T = traj.pose(np.array([gt[7].stamp]))[0]
    np.testing.assert_allclose(quat_to_matrix(gt[7].orientation), T[:3, :3], atol=1e-12)
    for fn in (simulate_imu, simulate_dvl, simulate_depth):
        a = fn(traj, rig, np.random.default_rng(9))
        b = fn(traj, rig, np.random.default_rng(9))
        c = fn(traj, rig, np.random.default_rng(10))
        assert all(x.stamp == y.stamp for x, y in zip(a, b, strict=True))
        key = {"simulate_imu": "angular_velocity", "simulate_dvl": "velocity"}.get(
            fn.__name__, "depth"
        )
        va = np.array([getattr(s, key) for s in a], dtype=float)
        vb = np.array([getattr(s, key) for s in b], dtype=float)
        vc = np.array([getattr(s, key) for s in c], dtype=float)
        np.testing.assert_array_equal(va, vb)
        assert not np.array_equal(va, vc)
