"""Trajectory metrics: ATE with/without SE(3) alignment, RPE, depth RMSE, TUM files."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mapper.eval.trajectory import (
    TrajectoryError,
    associate,
    ate,
    depth_rmse,
    evaluate,
    read_tum,
    rpe,
    write_tum,
)


def _traj(n=200, seed=0):
    rng = np.random.default_rng(seed)
    P = np.tile(np.eye(4), (n, 1, 1))
    t = np.linspace(0, 20, n)
    P[:, :3, 3] = np.c_[3 * np.cos(t / 3), 2 * np.sin(t / 3), -2 + 0.1 * np.sin(t)]
    P[:, :3, :3] = Rotation.from_rotvec(
        np.c_[0.05 * np.sin(t), 0.02 * np.cos(t), t / 3]
    ).as_matrix()
    return t, P, rng


def test_rigidly_moved_trajectory_has_zero_aligned_ate_and_known_unaligned_ate():
    t, P, _ = _traj()
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", 0.4).as_matrix()
    T[:3, 3] = [1.0, -2.0, 0.5]
    Q = T @ P
    e, T_al = ate(Q, P, "se3")
    assert e < 1e-9
    np.testing.assert_allclose(T_al @ T, np.eye(4), atol=1e-9)
    # a pure translation of 0.3 m: unaligned ATE is exactly 0.3
    S = P.copy()
    S[:, :3, 3] += [0.3, 0.0, 0.0]
    assert ate(S, P, "none")[0] == pytest.approx(0.3)
    assert depth_rmse(S, P) == pytest.approx(0.0)
    S[:, 2, 3] += 0.04
    assert depth_rmse(S, P) == pytest.approx(0.04)
    # RPE is invariant to a global rigid motion
    assert rpe(Q, P)[0] < 1e-9 and rpe(Q, P)[1] < 1e-6


def test_ate_of_noisy_trajectory_matches_noise_level():
    t, P, rng = _traj(2000)
    Q = P.copy()
    Q[:, :3, 3] += rng.normal(0, 0.05, (len(P), 3))
    e = evaluate(t, Q, t, P)
    assert e.ate_rmse_m == pytest.approx(0.05 * np.sqrt(3), rel=0.05)
    assert e.n == 2000


def test_association_by_nearest_stamp_within_tolerance():
    ie, ig = associate(np.array([0.0, 1.005, 2.5]), np.array([0.0, 1.0, 2.0, 3.0]), max_dt=0.01)
    assert list(ie) == [0, 1] and list(ig) == [0, 1]


def test_tum_round_trip(tmp_path):
    t, P, _ = _traj(50)
    f = tmp_path / "x.tum"
    write_tum(f, t, P)
    rows = f.read_text().splitlines()
    assert rows[0].startswith("#") and len(rows[1].split()) == 8
    t2, P2 = read_tum(f)
    np.testing.assert_allclose(t2, t, atol=1e-9)
    np.testing.assert_allclose(P2, P, atol=1e-8)


def test_bad_input_raises():
    t, P, _ = _traj(10)
    with pytest.raises(TrajectoryError, match="poses_est"):
        evaluate(t, P[:, :3], t, P)
    with pytest.raises(TrajectoryError, match="increasing"):
        evaluate(t[::-1], P, t, P)
    with pytest.raises(TrajectoryError, match="align"):
        ate(P, P, "sim3x")


def test_poses_at_interpolates_position_and_rotation():
    from mapper.eval.trajectory import poses_at
    from mapper.transforms import rpy_to_matrix

    T0, T1 = np.eye(4), np.eye(4)
    T1[:3, :3] = rpy_to_matrix(0.0, 0.0, 0.4)
    T1[:3, 3] = [2.0, -1.0, 0.5]
    P = poses_at(np.array([-1.0, 0.25, 5.0]), np.array([0.0, 1.0]), np.stack([T0, T1]))
    assert np.allclose(P[0], T0) and np.allclose(P[2], T1)
    assert np.allclose(P[1][:3, 3], [0.5, -0.25, 0.125])
    assert np.allclose(P[1][:3, :3], rpy_to_matrix(0.0, 0.0, 0.1))


def test_loop_closure_errors_measure_each_closure_against_the_truth():
    from mapper.eval.trajectory import count_false_closures, loop_closure_errors, poses_at
    from mapper.transforms import rpy_to_matrix

    t, P, _ = _traj()

    def truth(stamps):
        return poses_at(stamps, t, P)

    Ti, Tj = truth(np.array([2.0, 17.0]))
    exact = np.linalg.solve(Ti, Tj)
    off = np.eye(4)  # 0.2 m and 4 deg of error in keyframe j's frame
    off[:3, :3] = rpy_to_matrix(0.0, 0.0, np.radians(4.0))
    off[:3, 3] = [0.2, 0.0, 0.0]
    shifted = np.eye(4)
    shifted[:3, 3] = [0.0, 0.5, 0.0]
    closures = [
        {"stamp_i": 2.0, "stamp_j": 17.0, "T_ij": exact},
        {"stamp_i": 2.0, "stamp_j": 17.0, "T_ij": exact @ off},
        {"stamp_i": 2.0, "stamp_j": 17.0, "T_ij": exact @ shifted},
    ]
    e = loop_closure_errors(closures, truth)
    assert e.shape == (3, 2)
    assert np.allclose(e[0], 0.0, atol=1e-9)
    assert np.allclose(e[1], [0.2, 4.0]) and np.allclose(e[2], [0.5, 0.0], atol=1e-9)
    assert count_false_closures(e) == 2
    assert count_false_closures(e[:1]) == 0
    # a latency shifts the truth: the exact closure of the stamps is then off
    assert loop_closure_errors(closures[:1], truth, latency_s=0.5)[0].max() > 0.01
    assert loop_closure_errors([], truth).shape == (0, 2)
