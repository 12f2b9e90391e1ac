"""Open3D ICP registration factors, and the Navigator closing loops on sonar clouds."""

import gtsam
import numpy as np
import pytest

from mapper.eval.trajectory import ate
from mapper.odometry import NavConfig, NavError, Navigator
from mapper.odometry.registration import overlap, prepare_cloud, register
from mapper.sim.dive import simulate_dive
from mapper.transforms import apply, invert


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


def _overlap_cloud(scene, T_map_body, rig, rng, n=40):
    """Scene points in the sonar pair's overlap cone, body frame (stand-in for fused clouds)."""
    h = rig.horizontal.vertical_aperture_rad / 2
    az, el = (g.ravel() for g in np.meshgrid(np.linspace(-h, h, n), np.linspace(-h, h, n)))
    d_s = np.c_[np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)]
    T_ms = T_map_body @ rig.T_body_horizontal
    d_m = d_s @ T_ms[:3, :3].T
    t, _, ids = scene.intersect(np.repeat(T_ms[None, :3, 3], len(d_m), 0), d_m)
    ok = (ids >= 0) & (t <= rig.horizontal.range_m)
    p_s = d_s[ok] * (t[ok] + rng.normal(0, 0.02, ok.sum()))[:, None]
    return apply(rig.T_body_horizontal, p_s)


@pytest.mark.parametrize("sequential", [0, 3])
def test_navigator_closes_loops_on_sonar_clouds_and_beats_dead_reckoning(sequential):
    dive = simulate_dive("pier", duration_s=200.0, seed=3)
    rig, traj = dive.rig, dive.trajectory
    nav = list(dive.nav_samples())
    rng = np.random.default_rng(0)
    n = Navigator(rig, NavConfig(icp_sequential=sequential))
    ts = dive.frame_stamps
    G = traj.pose(ts)
    pl, i = [], 0
    for k, t in enumerate(ts):
        while i < len(nav) and nav[i].stamp + rig.nav_time_offset_s <= t:
            n.add_nav(nav[i])
            i += 1
        pl.append(n.add_frame(float(t), _overlap_cloud(dive.scene, G[k], rig, rng)))
    n.finish()
    # default: loop closures only; with sequential ICP each keyframe also registers
    # against its predecessors
    assert (n.stats["icp_factors"] > 10) if sequential else (n.stats["icp_factors"] == 0)
    assert n.stats["loop_closures"] >= 3
    kf = {k: T for k, _, T in n.keyframes()}
    T_graph = np.stack([kf[p.keyframe_id] @ p.T_keyframe_frame for p in pl])
    dr_t, dr_T = n.dead_reckoning()
    T_dr = dr_T[np.searchsorted(dr_t, ts)]
    e_dr, e_g = ate(T_dr, G)[0], ate(T_graph, G)[0]
    assert e_g < 0.5 * e_dr, (e_g, e_dr)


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
