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
