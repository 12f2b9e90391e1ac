"""Navigator: dead reckoning, the pose graph, the moved-keyframes event and bad input."""

import dataclasses
import math
import warnings

import gtsam
import numpy as np
import pytest

from mapper.eval.trajectory import ate
from mapper.measurements import DepthSample, DvlSample, ImuSample
from mapper.odometry import NavConfig, NavError, Navigator, NavWarning
from mapper.odometry.graph import PoseGraph
from mapper.rig import default_rig
from mapper.sim.nav_sensors import simulate_depth, simulate_dvl, simulate_imu
from mapper.sim.scenes import make_scene
from mapper.sim.trajectories import make_trajectory
from mapper.transforms import invert

NO_SONAR = NavConfig(icp=False, loop_closures=False)


def _dive(duration=60.0, seed=0, rig=None):
    rig = rig or default_rig()
    scene = make_scene("pier")
    traj = make_trajectory("pier", scene, duration)
    rng = np.random.default_rng(seed)
    nav = (
        simulate_imu(traj, rig, rng) + simulate_dvl(traj, rig, rng) + simulate_depth(traj, rig, rng)
    )
    return rig, traj, sorted(nav, key=lambda s: s.stamp)


@pytest.fixture(scope="module")
def dive():
    return _dive()


def _run(rig, traj, nav, config, hz=5.0):
    n = Navigator(rig, config)
    off = rig.nav_time_offset_s
    ts = np.arange(0.0, traj.duration, 1.0 / hz)
    out, i = [], 0
    for t in ts:
        while i < len(nav) and nav[i].stamp + off <= t:
            n.add_nav(nav[i])
            i += 1
        out.append(n.add_frame(float(t), None))
    return n, ts, out


def test_dead_reckoning_tracks_the_truth(dive):
    rig, traj, nav = dive
    n, ts, pl = _run(rig, traj, nav, NO_SONAR)
    t, T = n.dead_reckoning()
    assert len(t) > 5 * traj.duration and (np.diff(t) > 0).all()
    err, _ = ate(T, traj.pose(t), "se3")
    assert err < 0.15
    # depth is absolute: the pressure sensor, lever arm and density come from the rig
    assert np.sqrt(np.mean((T[:, 2, 3] - traj.pose(t)[:, 2, 3]) ** 2)) < 0.03
    assert n.stats["dvl_dropped_nan"] == 0 and n.stats["imu_dropped_out_of_order"] == 0


def test_constant_time_offset_from_the_rig_is_applied():
    rig = dataclasses.replace(default_rig(), nav_time_offset_s=0.7)
    rig, traj, nav = _dive(30.0, rig=rig)
    assert nav[0].stamp == pytest.approx(-0.7)
    n, ts, pl = _run(rig, traj, nav, NO_SONAR)
    T = np.stack([p.T_map_body for p in pl])
    assert ate(T, traj.pose(ts), "se3")[0] < 0.1


def test_graph_with_only_dead_reckoning_factors_reproduces_dead_reckoning(dive):
    rig, traj, nav = dive
    cfg = dataclasses.replace(NO_SONAR, depth_factor=False, attitude_factor=False)
    n, ts, pl = _run(rig, traj, nav, cfg)
    n.finish()
    t, T = n.dead_reckoning()
    kfs = n.keyframes()
    assert len(kfs) > 10
    for _, stamp, T_kf in kfs:
        i = int(np.searchsorted(t, stamp))
        assert t[i] == stamp
        np.testing.assert_allclose(T_kf, T[i], atol=1e-6)
    for p in pl:  # every frame sits where dead reckoning put it
        i = int(np.searchsorted(t, p.stamp))
        np.testing.assert_allclose(p.T_map_body, T[i], atol=1e-6)
    np.testing.assert_allclose(
        n.keyframe_pose(pl[-1].keyframe_id) @ pl[-1].T_keyframe_frame, pl[-1].T_map_body, atol=1e-9
    )
    cov = n.keyframe_covariance(len(kfs) - 1)
    assert cov.shape == (6, 6) and np.all(np.linalg.eigvalsh(cov) > 0)
    # uncertainty grows along an open chain of odometry
    assert np.trace(cov) > np.trace(n.keyframe_covariance(1))


def test_depth_and_attitude_factors_keep_the_graph_on_the_truth(dive):
    rig, traj, nav = dive
    n, ts, pl = _run(rig, traj, nav, NO_SONAR)
    n.finish()
    kf = {k: T for k, _, T in n.keyframes()}
    T = np.stack([kf[p.keyframe_id] @ p.T_keyframe_frame for p in pl])
    G = traj.pose(ts)
    assert np.sqrt(np.mean((T[:, 2, 3] - G[:, 2, 3]) ** 2)) < 0.03
    assert ate(T, G, "se3")[0] < 0.15


def _square_loop(n_side=10, yaw_bias=0.004):
    """True poses around a 10 m square and drifting odometry (a yaw bias per step)."""
    true = []
    for k in range(4 * n_side):
        side, f = divmod(k, n_side)
        yaw = side * math.pi / 2
        c = [(0, 0), (10, 0), (10, 10), (0, 10)][side]
        d = [(1, 0), (0, 1), (-1, 0), (0, -1)][side]
        T = np.eye(4)
        T[:3, :3] = gtsam.Rot3.Yaw(yaw).matrix()
        T[:3, 3] = [c[0] + d[0] * 10 * f / n_side, c[1] + d[1] * 10 * f / n_side, -2.0]
        true.append(T)
    odo = [
        invert(true[k - 1]) @ true[k] @ gtsam.Pose3(gtsam.Rot3.Yaw(yaw_bias), np.zeros(3)).matrix()
        for k in range(1, len(true))
    ]
    return true, odo


def _chain(true, odo, loop: bool) -> PoseGraph:
    g = PoseGraph(NavConfig())
    noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([0.002, 0.002, 0.01, 0.05, 0.05, 0.05]))
    g.add_keyframe(true[0])
    g.add_prior(0, true[0], np.full(6, 1e-3))
    g.update()
    for k, rel in enumerate(odo, start=1):
        g.add_keyframe(g.pose(k - 1) @ rel)
        g.add_between(k - 1, k, rel, noise)
        g.update()
    if loop:  # the vehicle sees its start again: a known, exact loop closure
        last = len(true) - 1
        g.add_between(
            0,
            last,
            invert(true[0]) @ true[last],
            gtsam.noiseModel.Diagonal.Sigmas(np.full(6, 0.01)),
        )
        g.update(extra_iterations=2)
    return g


def test_known_loop_closure_pulls_accumulated_drift_back():
    true, odo = _square_loop()
    drift = _chain(true, odo, loop=False).poses()
    fixed = _chain(true, odo, loop=True).poses()
    err = lambda P: np.linalg.norm(P[:, :3, 3] - np.stack(true)[:, :3, 3], axis=1)  # noqa: E731
    assert err(drift)[-1] > 1.0  # ~1.6 m of drift at the end of the loop
    assert err(fixed)[-1] < 0.1 * err(drift)[-1]
    assert err(fixed).max() < 0.5 * err(drift).max()


def test_moved_keyframes_event_reports_exactly_the_moved_ones(dive):
    rig, traj, nav = dive
    n, ts, pl = _run(rig, traj, nav, NO_SONAR)
    n.pop_moved_keyframes()
    assert n.pop_moved_keyframes() == {}  # nothing moved since the last report
    before = {k: T for k, _, T in n.keyframes()}
    last = len(before) - 1
    # a loop closure that says the last keyframe is 0.5 m further in x than the graph thinks
    T_rel = invert(before[0]) @ before[last]
    T_rel[:3, 3] += invert(before[0])[:3, :3] @ np.array([0.5, 0.0, 0.0])
    n.graph.add_between(0, last, T_rel, gtsam.noiseModel.Diagonal.Sigmas(np.full(6, 0.01)))
    n.graph.update(extra_iterations=2)
    after = {k: T for k, _, T in n.keyframes()}
    thr_m, thr_rad = n.config.moved_threshold_m, math.radians(n.config.moved_threshold_deg)
    expected = set()
    for k in before:
        d = np.linalg.norm(after[k][:3, 3] - before[k][:3, 3])
        a = math.acos(np.clip((np.trace(before[k][:3, :3].T @ after[k][:3, :3]) - 1) / 2, -1, 1))
        if d > thr_m or a > thr_rad:
            expected.add(k)
    moved = n.pop_moved_keyframes()
    assert set(moved) == expected
    assert 0 < len(expected) < len(before)  # the start stays (prior), the end moves
    for k, T in moved.items():
        np.testing.assert_allclose(T, after[k])
    assert n.pop_moved_keyframes() == {}


# ------------------------------------------------------------------ bad input


def _imu(t, q=None):
    return ImuSample(t, np.zeros(3), np.array([0.0, 0.0, 9.80665]), q)


def test_nan_and_overspeed_dvl_are_dropped_and_counted_with_one_warning():
    rig = default_rig()
    n = Navigator(rig, NO_SONAR)
    n.add_nav(_imu(0.0))
    with pytest.warns(NavWarning, match="non-finite"):
        n.add_nav(DvlSample(0.1, np.array([np.nan, 0.0, 0.0])))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the second drop of the same kind is only counted
        n.add_nav(DvlSample(0.2, np.array([0.0, np.nan, 0.0])))
    with pytest.warns(NavWarning, match="max_speed"):
        n.add_nav(DvlSample(0.3, np.array([rig.dvl.max_speed_mps + 0.5, 0.0, 0.0])))
    n.add_nav(DvlSample(0.4, np.array([0.2, 0.0, 0.0])))
    assert n.stats["dvl_dropped_nan"] == 2 and n.stats["dvl_dropped_overspeed"] == 1
    assert np.isfinite(n.add_frame(0.5, None).T_map_body).all()
    # the overspeed reading never reached the filter
    assert np.linalg.norm(n.dr.velocity_body()) < 0.5
    with pytest.raises(NavError, match="shape"):
        n.add_nav(DvlSample(0.6, np.zeros(2)))


def test_non_monotonic_and_duplicate_stamps_are_dropped_and_counted():
    n = Navigator(default_rig(), NO_SONAR)
    with pytest.warns(NavWarning, match="not after"):
        for t in [0.0, 0.005, 0.01, 0.01, 0.003, 0.015]:
            n.add_nav(_imu(t))
    assert n.stats["imu_dropped_out_of_order"] == 2
    n.add_nav(DepthSample(0.02, 2.0, float("nan")))
    with pytest.warns(NavWarning):
        n.add_nav(DepthSample(0.01, 2.0, float("nan")))
    assert n.stats["depth_dropped_out_of_order"] == 1
    n.add_frame(0.1, None)
    with pytest.raises(NavError, match="time order"):
        n.add_frame(0.05, None)


def test_missing_imu_stream_is_a_clear_error():
    rig = default_rig()
    n = Navigator(rig, NO_SONAR)
    for k in range(20):
        n.add_nav(DvlSample(0.2 * k, np.array([0.2, 0.0, 0.0])))
        n.add_nav(DepthSample(0.2 * k + 0.1, 2.0, rig.pressure.pressure_from_depth(2.0)))
    with pytest.raises(NavError, match=rig.imu.topic):
        n.add_frame(4.0, None)


def test_dvl_dropouts_are_counted_and_bridged():
    rig = default_rig()
    n = Navigator(rig, NO_SONAR)
    t = 0.0
    for k in range(400):
        t = 0.005 * k
        n.add_nav(_imu(t, np.array([0.0, 0.0, 0.0, 1.0])))
        if k % 40 == 0:
            valid = not (100 <= k < 300)
            v = np.array([0.3, 0.0, 0.0]) if valid else np.full(3, np.nan)
            n.add_nav(DvlSample(t, v, valid=valid))
    p = n.add_frame(t, None)
    assert n.stats["dvl_dropouts"] == 1 and n.stats["dvl_invalid"] == 5
    assert p.T_map_body[0, 3] == pytest.approx(0.3 * t, rel=0.05)  # velocity held through it


def test_config_is_strict():
    assert NavConfig.from_dict({"keyframe_min_m": 2}).keyframe_min_m == 2.0
    with pytest.raises(NavError, match="keyframe_min_mm"):
        NavConfig.from_dict({"keyframe_min_mm": 2.0})
    with pytest.raises(NavError, match="between"):
        NavConfig(between="magic")
    with pytest.raises(NavError, match="robust"):
        NavConfig.from_dict({"robust": "tukeyy"})
    with pytest.raises(NavError, match="icp"):
        NavConfig.from_dict({"icp": "yes"})


def test_imu_preintegration_mode_runs_and_stays_near_the_truth(dive):
    rig, traj, nav = dive
    cfg = dataclasses.replace(NO_SONAR, between="imu_preintegration")
    n, ts, pl = _run(rig, traj, nav, cfg)
    n.finish()
    kf = {k: T for k, _, T in n.keyframes()}
    T = np.stack([kf[p.keyframe_id] @ p.T_keyframe_frame for p in pl])
    assert ate(T, traj.pose(ts), "se3")[0] < 0.3
    assert n.graph.with_nav_state


# ------------------------------------------------------------------ a returning dive


def test_a_short_returning_dive_with_a_biased_gyro_gets_its_loop_closed():
    """One lap round the pier field (40 s, then 16 s past the start) with a 0.1 deg/s gyro
    bias: the vehicle finds its start through the drift and PCM-accepted closures pull the
    trajectory back; every accepted closure is right against the truth."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
    import odometry as bench  # the benchmark's returning dive, cloud model and truth check

    cfg = NavConfig(loop_submap_keyframes=3)
    r = bench.run_returning("test", 40.0, 1, 0.1, cfg, seed=1, overshoot_s=16.0, rays=24)
    assert r["final_heading_err_dr_deg"] > 4.0  # the gyro bias really drifted the heading
    assert r["loop_closures_accepted"] >= 2
    assert r["false_loop_closures"] == 0
    assert r["ate_graph_m"] < 0.5 * r["ate_dr_m"], r


def _closure_gate_case(correction_deg: float):
    """A navigator with two keyframes and the gate inputs of a loop closure whose
    registration turned the guess by ``correction_deg`` about the vertical (sigma 1.95 deg,
    as the 10-minute returning dive's aliased closure), under a graph prior of 0.97 deg."""
    from mapper.odometry.keyframes import Keyframe
    from mapper.odometry.navigator import heading_position_basis
    from mapper.odometry.registration import Registration

    nav = Navigator(default_rig())
    nav._kfs = [Keyframe(0, 0.0, np.eye(4)), Keyframe(1, 100.0, np.eye(4))]
    guess = np.eye(4)
    T_reg = gtsam.Pose3(gtsam.Rot3.Yaw(math.radians(correction_deg)), np.zeros(3)).matrix()
    info = np.diag([1e6, 1e6, 1.0 / math.radians(1.95) ** 2, 1e4, 1e4, 1e4])
    r = Registration(T_reg, 1.0, 0.05, 500, info, 1.0, np.eye(6), 1.0, 200, 5.0)
    B = heading_position_basis(np.eye(3))
    S_prior = np.diag([math.radians(0.97) ** 2, 0.13**2, 0.13**2])
    return nav._gate_closure(0, 1, r, guess, B, S_prior)


def test_the_loop_gate_refuses_an_aliased_turn_and_keeps_a_plausible_one():
    """The gate weighs the registration's calibrated covariance: a 7 deg turn under a 0.97 deg
    prior is refused (at the Hessian's full width it passed), a 1 deg one is kept."""
    cand, why = _closure_gate_case(7.0)
    assert cand is None and why == "gate"
    cand, why = _closure_gate_case(1.0)
    assert why is None and cand is not None
    d = invert(cand.T_ij)[:3, :3]  # heading only: the measured relative pose is a pure yaw
    assert abs(math.degrees(math.atan2(-d[1, 0], d[0, 0])) - 1.0) < 1e-6
