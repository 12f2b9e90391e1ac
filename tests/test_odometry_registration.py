"""Sonar registration (GICP with sonar covariances, Hessian covariance, degeneracy) and PCM."""

import dataclasses
import math

import gtsam
import numpy as np
import pytest

from mapper.odometry import NavError
from mapper.odometry.pcm import LoopCandidate, PairwiseConsistency, max_clique
from mapper.odometry.registration import (
    Registration,
    SonarCloud,
    SonarNoise,
    SurfaceModel,
    body_covariances,
    constrain_observable,
    overlap,
    prepare_cloud,
    register,
    register_gicp,
    restrict_observable,
    sonar_covariances,
)
from mapper.transforms import apply, invert

NOISE = SonarNoise(0.02, math.radians(0.5), math.radians(0.5))
_DUMMY = Registration(np.eye(4), 1.0, 0.0, 100, np.eye(6))


def _corner(n=3000, seed=0):
    """Three perpendicular planar patches 5 m ahead (a well-conditioned scene)."""
    rng = np.random.default_rng(seed)
    a = rng.uniform(-2, 2, (n, 2))
    k = n // 3
    return np.vstack(
        [
            np.c_[a[:k, 0] + 5, a[:k, 1], np.zeros(k)],
            np.c_[np.full(k, 5.0), a[k : 2 * k, 0], a[k : 2 * k, 1]],
            np.c_[a[2 * k :, 0] + 5, np.full(n - 2 * k, 2.0), a[2 * k :, 1]],
        ]
    )


def _pose(rpy, t):
    return gtsam.Pose3(gtsam.Rot3.RzRyRx(*rpy), np.asarray(t, float)).matrix()


@pytest.mark.parametrize("method", ["point_to_plane", "point_to_point"])
def test_icp_recovers_a_known_relative_pose(method):
    P = _corner()
    T = _pose([0.02, -0.01, 0.05], [0.15, -0.1, 0.05])
    src = prepare_cloud(apply(invert(T), P), 0.05)
    tgt = prepare_cloud(P, 0.05)
    r = register(src, tgt, np.eye(4), method=method, max_correspondence_m=0.5)
    np.testing.assert_allclose(r.T_target_source, T, atol=5e-3)
    assert r.fitness > 0.95 and r.inlier_rmse < 0.03
    assert overlap(src, tgt, T, 0.1) > 0.95
    assert overlap(src, tgt, _pose([0, 0, 0], [3.0, 3.0, 0]), 0.1) < 0.2
    assert np.all(np.linalg.eigvalsh(r.information) > 0)


def test_information_is_weak_along_a_degenerate_direction():
    rng = np.random.default_rng(1)
    a = rng.uniform(-2, 2, (2000, 2))
    wall = np.c_[np.full(2000, 5.0), a[:, 0], a[:, 1]]  # a wall seen head-on: y, z, roll slide
    c = prepare_cloud(wall, 0.05)
    r = register(c, c, np.eye(4), effective_points=25)
    sig = np.sqrt(np.diag(np.linalg.inv(r.information)))  # [rot, trans]
    assert sig[3] < 0.05  # along the normal: well determined
    assert sig[4] > 10 * sig[3] and sig[5] > 10 * sig[3]


def test_bad_cloud_is_rejected_with_a_clear_error():
    with pytest.raises(NavError, match="cloud_body"):
        prepare_cloud(np.zeros((10, 2)), 0.1)


def test_observable_part_keeps_the_prior_along_degenerate_directions():
    from mapper.odometry.registration import Registration, observable_part

    guess = _pose([0.0, 0.0, 0.1], [1.0, 0.0, 0.0])
    icp = guess @ _pose([0.0, 0.0, 0.0], [0.05, 2.0, 0.0])  # 5 cm along x, 2 m slide along y
    info = np.diag([1e4, 1e4, 1e4, 1e4, 1e-2, 1e4])  # y is unobservable
    r = Registration(icp, 1.0, 0.01, 100, info)
    T, info_kept, kept = observable_part(guess, r, max_sigma=0.3)
    np.testing.assert_allclose(kept, [0, 0, 0, 0.05, 0, 0], atol=1e-9)
    np.testing.assert_allclose(invert(guess) @ T, _pose([0, 0, 0], [0.05, 0, 0]), atol=1e-9)
    assert info_kept[4, 4] < 1e-3 and info_kept[3, 3] == pytest.approx(1e4)


# ---------------------------------------------------------------- per-point sonar covariance


def test_sonar_covariance_is_one_range_bin_along_the_ray_and_beam_width_across():
    r, th, ph = 6.0, math.radians(30), math.radians(-10)
    p = r * np.array([math.cos(ph) * math.cos(th), math.cos(ph) * math.sin(th), math.sin(ph)])
    C = sonar_covariances(p[None], NOISE)[0]
    u = p / r
    assert u @ C @ u == pytest.approx(0.02**2, rel=1e-9)  # along the ray: range sigma
    e_b = np.array([-math.sin(th), math.cos(th), 0.0])  # bearing swings on a circle r cos(phi)
    assert e_b @ C @ e_b == pytest.approx((r * math.cos(ph) * NOISE.sigma_bearing_rad) ** 2)
    e_e = np.cross(u, e_b)
    assert e_e @ C @ e_e == pytest.approx((r * NOISE.sigma_elevation_rad) ** 2)
    np.testing.assert_allclose(C, C.T)
    assert np.linalg.eigvalsh(C).min() > 0
    # On boresight the disc is diag(sr^2, (r sb)^2, (r se)^2); twice the range, twice the width.
    C1, C2 = sonar_covariances(np.array([[3.0, 0, 0], [6.0, 0, 0]]), NOISE)
    np.testing.assert_allclose(
        np.diag(C1), [0.02**2, (3 * 0.00872665) ** 2, (3 * 0.00872665) ** 2], rtol=1e-5
    )
    assert C2[1, 1] == pytest.approx(4 * C1[1, 1]) and C2[0, 0] == pytest.approx(C1[0, 0])


def test_body_covariances_rotate_the_sonar_ellipsoid_with_the_mount():
    # A sonar pitched 30 deg down, 0.3 m ahead: a point on its boresight keeps its range
    # sigma along the tilted ray in the body frame.
    T_bs = _pose([0.0, math.radians(30), 0.0], [0.3, 0.0, 0.0])
    p_b = apply(T_bs, np.array([[5.0, 0.0, 0.0]]))
    C_b = body_covariances(p_b, T_bs, NOISE)[0]
    ray = T_bs[:3, 0]
    assert ray @ C_b @ ray == pytest.approx(0.02**2)
    np.testing.assert_allclose(
        C_b, T_bs[:3, :3] @ sonar_covariances(np.array([[5.0, 0, 0]]), NOISE)[0] @ T_bs[:3, :3].T
    )


def _sonar_cloud(points):
    return SonarCloud(points, body_covariances(points, np.eye(4), NOISE))


def test_gicp_recovers_a_known_pose_and_its_covariance_shrinks_with_more_points():
    T = _pose([0.02, -0.01, 0.05], [0.15, -0.1, 0.05])
    sig = []
    for n in (600, 6000):
        P = _corner(n, seed=n)
        r = register_gicp(_sonar_cloud(apply(invert(T), P)), _sonar_cloud(P), np.eye(4))
        np.testing.assert_allclose(r.T_target_source, T, atol=5e-3)
        assert r.fitness > 0.95 and r.observable.shape[1] == 6
        sig.append(np.sqrt(np.diag(np.linalg.inv(r.information))))
    # ten times the points: every sigma smaller (about sqrt(10) for independent points)
    assert np.all(sig[1] < 0.8 * sig[0]), (sig[0], sig[1])


def test_a_single_pipe_leaves_its_axis_unobserved_and_unconstrained():
    rng = np.random.default_rng(4)
    th, x = rng.uniform(0, 2 * np.pi, 2500), rng.uniform(-3, 3, 2500)
    pipe = np.c_[x + 6, 0.5 * np.cos(th), 0.5 * np.sin(th)]  # along body x, 6 m ahead
    cloud = _sonar_cloud(pipe)
    r = register_gicp(cloud, cloud, np.eye(4))
    B = r.observable
    assert B.shape[1] == 4  # slide along x and spin about the axis are not observed
    # the observed directions have (almost) no component along the axis
    assert np.abs(B[3]).max() < 0.02
    # A registration that slid 0.4 m along the pipe: the factor keeps the guess along it.
    guess = _pose([0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
    slid = dataclasses.replace(r, T_target_source=_pose([0, 0, 0], [0.4, 0.02, 0.0]))
    T_meas, info, kept = constrain_observable(guess, slid)
    assert abs(T_meas[0, 3]) < 1e-3 and T_meas[1, 3] == pytest.approx(0.02, abs=5e-3)
    assert info[3, 3] < 1e-4 * info[4, 4]  # (almost) no information along the axis


def test_a_loop_closure_measures_heading_and_horizontal_position_only():
    """A registration 3 deg off in roll and 0.2 m in depth (directions a closure leaves to
    gravity and pressure), 1 deg in heading and 0.1 m in x: restricted to heading and
    horizontal position, the factor keeps the guess's roll and depth and measures the rest."""
    from mapper.odometry.navigator import heading_position_basis

    guess = _pose([0.0, 0.0, 0.5], [2.0, 1.0, -3.0])
    T_reg = guess @ _pose([math.radians(3.0), 0.0, math.radians(1.0)], [0.1, 0.0, 0.2])
    info = np.diag([1e4, 1e4, 1e4, 1e3, 1e3, 1e3])
    base = dataclasses.replace(
        _DUMMY, T_target_source=T_reg, information=info, observable=np.eye(6), radius_m=5.0
    )
    B = heading_position_basis(guess[:3, :3])
    r3 = restrict_observable(base, B, max_sigma_m=0.3, min_ratio=1e-4)
    assert r3.observable.shape[1] == 3
    T_meas, info3, kept = constrain_observable(guess, r3)
    d = invert(guess) @ T_meas
    roll, pitch, yaw = gtsam.Rot3(d[:3, :3]).rpy()
    assert abs(roll) < 1e-9 and abs(pitch) < 1e-9 and abs(d[2, 3]) < 1e-9
    assert yaw == pytest.approx(math.radians(1.0), rel=1e-3)
    assert d[0, 3] == pytest.approx(0.1, abs=2e-3)
    # a registration blind in heading (no rotation information) observes only x and y
    blind = dataclasses.replace(base, information=np.diag([1e-9] * 3 + [1e3] * 3))
    assert restrict_observable(blind, B, 0.3, 1e-4).observable.shape[1] == 2


# ---------------------------------------------------------------- PCM


def _loop_world(n=40, yaw_bias=0.003):
    """True poses round a 10 m square, dead reckoning with a yaw bias per step."""
    true = []
    for k in range(n):
        a = 2 * np.pi * k / n
        true.append(_pose([0, 0, a + np.pi / 2], [5 * np.cos(a), 5 * np.sin(a), -2.0]))
    odo = [true[0]]
    for k in range(1, n):
        rel = invert(true[k - 1]) @ true[k] @ _pose([0, 0, yaw_bias], [0, 0, 0])
        odo.append(odo[-1] @ rel)
    return true, odo


def _odometry_bench():
    """The odometry benchmark module: its returning dive and ray-cast cloud model."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
    import odometry

    return odometry


def _pier_submap(scene, traj, rig, t_end, rays, n_kf=4, dt_kf=3.0):
    """Noise-free overlap-cone clouds of the frames (1 s apart) of ``n_kf`` keyframes ending at
    ``t_end`` on ``traj``, in the body frame at ``t_end`` (true poses)."""
    bench, rng = _odometry_bench(), np.random.default_rng(0)
    T_end = traj.pose(np.array([t_end]))[0]
    parts = []
    for t in t_end - np.arange(0.0, n_kf * dt_kf, 1.0):
        T = traj.pose(np.array([t]))[0]
        p = bench.sonar_cloud(scene, T, rig, rng, rays, rays, range_sigma=0.0, ang_sigma=0.0)
        c = SonarCloud(p, body_covariances(p, rig.T_body_horizontal, NOISE)).downsampled(0.1)
        parts.append(c.transformed(invert(T_end) @ T))
    return SonarCloud.merge(parts)


def test_loop_registration_on_the_pier_field_is_unbiased_in_heading():
    """A loop closure one lap apart on the pier field (seabed and two pilings in view), from
    noise-free clouds at the true poses and the true relative pose as the guess: GICP must stay
    there. With the voxel-sized plane model (sigma 0.1 m along the surface) the two clouds'
    different sampling of the seabed pulls it along the yaw-lateral valley (2.2 deg
    here, 0.1 deg with the default model)."""
    from mapper.rig import default_rig
    from mapper.sim.scenes import make_scene

    bench = _odometry_bench()
    rig = default_rig().with_preset("field").with_pitch(math.radians(bench.RETURN_PITCH_DEG))
    scene = make_scene("pier", floor=True)
    traj = bench.returning_trajectory(scene, 300.0, 2, 25.0)
    t_i, t_j = 41.1, 189.5  # the same place, one lap apart
    target = _pier_submap(scene, traj, rig, t_i + 6.0, 30, n_kf=5)
    T_tgt = traj.pose(np.array([t_i + 6.0]))[0]
    source = _pier_submap(scene, traj, rig, t_j, 30)
    T_true = invert(T_tgt) @ traj.pose(np.array([t_j]))[0]
    levels = ((0.4, 1.2), (0.2, 0.6), (0.1, 0.3))

    def yaw_error(surface):
        r = register_gicp(source, target, T_true, levels=levels, surface=surface)
        E = invert(T_true) @ r.T_target_source
        return math.degrees(math.atan2(E[1, 0], E[0, 0]))

    assert abs(yaw_error(SurfaceModel())) < 0.2
    assert abs(yaw_error(SurfaceModel(in_plane_sigma_m=0.0))) > 0.5  # the old plane model


def test_pcm_accepts_consistent_closures_and_rejects_an_injected_wrong_one():
    true, odo = _loop_world()

    def odo_cov(p, q):
        dt = abs(q - p)
        return np.diag([1e-4, 1e-4, (0.004 * dt + 0.002) ** 2] + [(0.02 * dt + 0.01) ** 2] * 3)

    pcm = PairwiseConsistency(odo_cov, chi2=16.81, min_support=2, min_separation=3)
    cov = np.diag([0.005**2] * 3 + [0.03**2] * 3)
    rng = np.random.default_rng(0)

    def closure(i, j, error=None):
        T = invert(true[i]) @ true[j]
        T = T @ gtsam.Pose3.Expmap(rng.normal(0, 1, 6) * np.sqrt(np.diag(cov))).matrix()
        if error is not None:
            T = T @ error
        return LoopCandidate(i, j, T, cov, odo[i], odo[j])

    bad = closure(3, 33, _pose([0, 0, math.radians(8)], [0.0, 1.0, 0.0]))  # an aliased match
    accepted = []
    for c in [closure(0, 30), bad, closure(1, 34), closure(2, 37), closure(4, 39)]:
        accepted += pcm.add(c)
    assert bad not in accepted and bad not in pcm.accepted
    assert {(c.i, c.j) for c in pcm.accepted} == {(0, 30), (1, 34), (2, 37), (4, 39)}
    # alone, a closure is never accepted: it needs support
    lone = PairwiseConsistency(odo_cov, min_support=2)
    assert lone.add(closure(0, 30)) == []


def test_max_clique_finds_the_largest_mutually_consistent_set():
    A = np.zeros((6, 6), bool)
    for p, q in [(0, 1), (0, 2), (1, 2), (2, 3), (3, 4), (1, 3), (0, 3)]:
        A[p, q] = A[q, p] = True
    assert max_clique(A) == [0, 1, 2, 3]
    assert max_clique(np.eye(3, dtype=bool)) in ([0], [1], [2])
