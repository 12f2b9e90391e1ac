"""Custom GTSAM factors: analytic Jacobians against numerical differentiation."""

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import V, X

from mapper.odometry.factors import (
    depth_error,
    depth_factor,
    dvl_velocity_error,
    dvl_velocity_factor,
    heading_bias_between_error,
)


def _poses(n, seed=0):
    rng = np.random.default_rng(seed)
    return [
        gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(0, 1.0, 3)), rng.normal(0, 5, 3)) for _ in range(n)
    ]


def _num_jac_pose(f, pose, eps=1e-6):
    J = []
    for i in range(6):
        d = np.zeros(6)
        d[i] = eps
        J.append((f(pose.retract(d)) - f(pose.retract(-d))) / (2 * eps))
    return np.stack(J, axis=1)


def _num_jac_vec(f, v, eps=1e-6):
    J = []
    for i in range(len(v)):
        d = np.zeros(len(v))
        d[i] = eps
        J.append((f(v + d) - f(v - d)) / (2 * eps))
    return np.stack(J, axis=1)


@pytest.mark.parametrize("seed", range(5))
def test_dvl_factor_jacobians_match_numerical(seed):
    rng = np.random.default_rng(100 + seed)
    pose = _poses(1, seed)[0]
    v = rng.normal(0, 0.5, 3)
    meas = rng.normal(0, 0.5, 3)
    e, Hp, Hv = dvl_velocity_error(pose, v, meas)
    np.testing.assert_allclose(e, pose.rotation().matrix().T @ v - meas, atol=1e-12)
    Np = _num_jac_pose(lambda p: dvl_velocity_error(p, v, meas)[0], pose)
    Nv = _num_jac_vec(lambda x: dvl_velocity_error(pose, x, meas)[0], v)
    np.testing.assert_allclose(Hp, Np, atol=1e-7)
    np.testing.assert_allclose(Hv, Nv, atol=1e-7)


@pytest.mark.parametrize("seed", range(5))
def test_depth_factor_jacobian_matches_numerical(seed):
    rng = np.random.default_rng(200 + seed)
    pose = _poses(1, seed)[0]
    lever = rng.normal(0, 0.3, 3)
    e, H = depth_error(pose, 3.0, lever)
    p = pose.transformFrom(lever)
    np.testing.assert_allclose(e, [-p[2] - 3.0], atol=1e-12)
    N = _num_jac_pose(lambda q: depth_error(q, 3.0, lever)[0], pose)
    np.testing.assert_allclose(H, N, atol=1e-7)


def test_custom_factors_linearize_to_the_analytic_jacobians():
    pose = _poses(1, 7)[0]
    v = np.array([0.3, -0.1, 0.05])
    vals = gtsam.Values()
    vals.insert(X(0), pose)
    vals.insert(V(0), v)
    noise = gtsam.noiseModel.Isotropic.Sigma(3, 1.0)
    f = dvl_velocity_factor(X(0), V(0), np.array([0.2, 0.0, 0.0]), noise)
    A, b = f.linearize(vals).jacobian()
    _, Hp, Hv = dvl_velocity_error(pose, v, np.array([0.2, 0.0, 0.0]))
    np.testing.assert_allclose(A, np.hstack([Hp, Hv]), atol=1e-12)
    d = depth_factor(X(0), 2.0, 1.0, lever=np.array([0.0, 0.0, 0.1]))
    A, b = d.linearize(vals).jacobian()
    e, H = depth_error(pose, 2.0, np.array([0.0, 0.0, 0.1]))
    np.testing.assert_allclose(A, H, atol=1e-12)
    np.testing.assert_allclose(b, -e, atol=1e-12)


def test_depth_factor_pulls_z_to_the_measured_depth():
    g = gtsam.NonlinearFactorGraph()
    g.add(depth_factor(X(0), 4.0, 0.01))
    g.add(
        gtsam.PriorFactorPose3(
            X(0), gtsam.Pose3(), gtsam.noiseModel.Diagonal.Sigmas(np.array([1e-3] * 3 + [10.0] * 3))
        )
    )
    vals = gtsam.Values()
    vals.insert(X(0), gtsam.Pose3())
    res = gtsam.LevenbergMarquardtOptimizer(g, vals).optimize()
    assert res.atPose3(X(0)).translation()[2] == pytest.approx(-4.0, abs=1e-3)


@pytest.mark.parametrize("seed", range(4))
def test_heading_bias_between_jacobians_match_numerical(seed):
    Xi, Xj, T = _poses(3, seed)
    rng = np.random.default_rng(seed)
    b, dt = float(rng.normal(0, 0.01)), float(rng.uniform(0.5, 5.0))
    up = rng.normal(0, 0.1, 3) + [0.0, 0.0, 1.0]
    up /= np.linalg.norm(up)
    e, Hi, Hj, Hb = heading_bias_between_error(Xi, Xj, b, T, dt, up)
    ni = _num_jac_pose(lambda P: heading_bias_between_error(P, Xj, b, T, dt, up)[0], Xi)
    nj = _num_jac_pose(lambda P: heading_bias_between_error(Xi, P, b, T, dt, up)[0], Xj)
    eps = 1e-6
    nb = (
        heading_bias_between_error(Xi, Xj, b + eps, T, dt, up)[0]
        - heading_bias_between_error(Xi, Xj, b - eps, T, dt, up)[0]
    ) / (2 * eps)
    np.testing.assert_allclose(Hi, ni, atol=1e-6)
    np.testing.assert_allclose(Hj, nj, atol=1e-6)
    np.testing.assert_allclose(Hb[:, 0], nb, atol=1e-6)


def _biased_loop_graph(with_bias: bool, n_loop: int = 40, n_after: int = 15):
    """Dead reckoning round a circle with a 0.05 deg/s gyro bias (keyframes 3 s apart), one
    exact closure from keyframe ``n_loop - 1`` to 0, then ``n_after`` keyframes more. Returns
    the graph, the true poses and the bias (rad/s)."""
    from mapper.odometry.config import NavConfig
    from mapper.odometry.graph import PoseGraph

    bias, dt, n = np.radians(0.05), 3.0, n_loop + n_after
    yaw = np.arange(n) * 2 * np.pi / (n_loop - 1)
    true = [gtsam.Pose3(gtsam.Rot3.Yaw(a), [5 * np.cos(a), 5 * np.sin(a), -3.0]) for a in yaw]
    # dead reckoning composes the true increments, each turned by the bias
    drift = gtsam.Pose3(gtsam.Rot3.Yaw(bias * dt), np.zeros(3))
    dr = [true[0]]
    for k in range(1, n):
        dr.append(dr[-1].compose(true[k - 1].between(true[k])).compose(drift))
    g = PoseGraph(NavConfig())
    g.add_keyframe(dr[0].matrix())
    g.add_prior(0, dr[0].matrix(), np.full(6, 1e-4))
    if with_bias:
        g.add_heading_bias(0, 1e-3, 0.0)
    up = np.array([0.0, 0.0, 1.0])
    yaw_noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([1e-3, 1e-3, 2e-3, 0.01, 0.01, 0.01]))
    loop = gtsam.noiseModel.Diagonal.Sigmas(np.array([1e-3, 1e-3, 1e-3, 0.01, 0.01, 0.01]))
    for k in range(1, n):
        T_rel = dr[k - 1].between(dr[k]).matrix()
        if with_bias:
            turn = gtsam.Rot3.Yaw(-g.heading_bias(0) * dt).matrix()
            T_init = T_rel.copy()
            T_init[:3, :3] = T_rel[:3, :3] @ turn
            g.add_keyframe(g.pose(k - 1) @ T_init)
            g.add_between_with_bias(k - 1, k, 0, T_rel, dt, up, yaw_noise)
        else:
            g.add_keyframe(g.pose(k - 1) @ T_rel)
            g.add_between(k - 1, k, T_rel, yaw_noise)
        if k == n_loop - 1:
            g.add_between(0, k, true[0].between(true[k]).matrix(), loop)
        g.update(extra_iterations=3 if k == n_loop - 1 else 0)
    return g, true, bias


def test_a_loop_closure_estimates_the_heading_bias_and_keeps_the_heading_after_it():
    """With the heading-bias state one closure recovers the bias, and the heading is right
    all along the loop and after it; without it the heading drifts again after the closure."""

    def heading_errors(g, true):
        P = g.poses()
        return [
            np.degrees(abs(gtsam.Rot3(P[k][:3, :3]).between(true[k].rotation()).ypr()[0]))
            for k in range(len(true))
        ]

    g, true, bias = _biased_loop_graph(True)
    assert abs(g.heading_bias(0) - bias) < 0.05 * bias
    assert max(heading_errors(g, true)) < 0.05  # dead reckoning ends 8 deg off
    g0, _, _ = _biased_loop_graph(False)
    assert heading_errors(g0, true)[-1] > 1.0  # 15 keyframes of bias since the closure


def test_a_failed_update_with_a_heading_bias_segment_recovers():
    """A heading-bias segment whose first factor leaves a pose unconstrained makes iSAM2
    throw; the graph refuses the factors, keeps going, and names what it refused."""
    from mapper.odometry.config import NavConfig
    from mapper.odometry.graph import PoseGraph

    g = PoseGraph(NavConfig())
    g.add_keyframe(np.eye(4))
    g.add_prior(0, np.eye(4), np.full(6, 1e-3))
    g.add_heading_bias(0, 1e-3, 0.0)
    noise = gtsam.noiseModel.Diagonal.Sigmas(np.full(6, 0.01))
    up, T = np.array([0.0, 0.0, 1.0]), np.eye(4)
    T[0, 3] = 1.0
    for k in range(1, 4):
        g.add_keyframe(g.pose(k - 1) @ T)
        g.add_between_with_bias(k - 1, k, 0, T, 1.0, up, noise)
        g.update()
    g.add_heading_bias(1, 0.0, 1e-4)
    g.add_keyframe(g.pose(3) @ T)  # no factor on it
    g.update()
    g.add_keyframe(g.pose(4) @ T)
    g.add_between_with_bias(4, 5, 1, T, 1.0, up, noise)
    g.update()
    refused = g.pop_refused()
    assert refused and "kept the last good estimate" in refused[0]
    np.testing.assert_allclose(g.poses()[-1][:3, 3], [5.0, 0.0, 0.0], atol=1e-6)
    g.add_keyframe(g.pose(5) @ T)
    g.add_between_with_bias(5, 6, 1, T, 1.0, up, noise)
    g.update()
    assert not g.pop_refused()  # later factors are accepted again
