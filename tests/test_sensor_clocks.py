"""Sensor clocks (mapper.sim.clocks) and dead reckoning on independent clocks (issue 13)."""

import math

import numpy as np
import pytest
from hypothesis import Phase, example, given, settings
from hypothesis import strategies as st

from mapper.logs.reader import match_pairs
from mapper.measurements import ImuSample
from mapper.odometry import NavConfig, Navigator
from mapper.rig import default_rig
from mapper.sim.clocks import ClockProfile, SensorClock, clock_profile
from mapper.sim.dive import DiveSpec, SimError, simulate_dive
from mapper.sim.nav_sensors import noise_free_rig, simulate_depth, simulate_dvl, simulate_imu
from mapper.sim.scenes import make_scene
from mapper.sim.trajectories import make_trajectory

NO_SONAR = NavConfig(icp=False, loop_closures=False)
DURATION_S = 10.0


@pytest.fixture(scope="module")
def pier():
    return make_trajectory("pier", make_scene("pier"), DURATION_S)


def _yaw(R: np.ndarray) -> float:
    return math.atan2(R[1, 0], R[0, 0])


# ------------------------------------------------------------------ dead reckoning


def _dead_reckon(traj, rig, clocks, imu_lead_s=0.0):
    """Navigator fed noise-free samples on ``clocks`` (imu, dvl, depth); IMU samples are
    delivered ``imu_lead_s`` ahead of the others (a host that reads the IMU first)."""
    rng = np.random.default_rng(0)
    nav = (
        simulate_imu(traj, rig, rng, clocks[0])
        + simulate_dvl(traj, rig, rng, clocks[1])
        + simulate_depth(traj, rig, rng, clocks[2])
    )
    nav.sort(key=lambda s: s.stamp - (imu_lead_s if isinstance(s, ImuSample) else 0.0))
    n = Navigator(rig, NO_SONAR)
    for s in nav:
        n.add_nav(s)
    return n


def _distance_and_heading_errors(n: Navigator, traj, t_from: float) -> tuple[float, float]:
    t, T = n.dead_reckoning()
    keep = t >= t_from  # after the first DVL and depth fixes (z and v defined)
    t, T = t[keep], T[keep]
    T_true = traj.pose(t)
    d_dr = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1).sum()
    d_true = np.linalg.norm(np.diff(T_true[:, :3, 3], axis=0), axis=1).sum()
    # heading at the newest IMU sample, relative to the first one (the dead reckoner's yaw
    # starts at 0 there)
    t_imu = n.dr.t_imu
    t0 = n.dr.history()[0][0]
    true_turn = _yaw(traj.rotation(np.array([t_imu]))[0]) - _yaw(traj.rotation(np.array([t0]))[0])
    err = (_yaw(n.dr.R) - true_turn + math.pi) % (2 * math.pi) - math.pi
    return d_dr / d_true - 1.0, math.degrees(err)


# no shrinking: one example takes ~0.5 s, and the failing example itself is the report
@settings(max_examples=6, deadline=None, derandomize=True, phases=[Phase.explicit, Phase.generate])
@given(
    imu_hz=st.floats(100.0, 400.0),
    dvl_hz=st.floats(4.0, 8.0),
    depth_hz=st.floats(5.0, 20.0),
    phases=st.tuples(*[st.floats(0.0, 0.999)] * 3),
    imu_lead_s=st.sampled_from([0.0, 0.03]),
)
# the reported case: DVL and depth stamps half an IMU period off its grid (+1.7 % before)
@example(imu_hz=200.0, dvl_hz=5.0, depth_hz=5.0, phases=(0.0, 0.0125, 0.0055), imu_lead_s=0.0)
def test_noise_free_dead_reckoning_is_exact_for_any_rates_and_offsets(
    pier, imu_hz, dvl_hz, depth_hz, phases, imu_lead_s
):
    rig = noise_free_rig(default_rig())
    clocks = [
        SensorClock(hz, offset_s=ph / hz)
        for hz, ph in zip((imu_hz, dvl_hz, depth_hz), phases, strict=True)
    ]
    n = _dead_reckon(pier, rig, clocks, imu_lead_s)
    # poses recorded before the first DVL and depth fixes were processed (IMU samples are
    # recorded as they arrive, up to imu_lead_s ahead) still have z = 0 or v = 0
    t_from = max(clocks[1].offset_s, clocks[2].offset_s) + imu_lead_s + 0.1
    d_err, h_err = _distance_and_heading_errors(n, pier, t_from)
    assert abs(d_err) < 1e-3, f"distance off by {100 * d_err:.3f} %"
    assert abs(h_err) < 0.05, f"heading off by {h_err:.4f} deg"
    assert n.stats["dvl_dropped_out_of_order"] == 0 and n.stats["imu_dropped_out_of_order"] == 0


# ------------------------------------------------------------------ clocks


def test_clock_produces_the_declared_rate_offset_latency_jitter_and_losses():
    c = SensorClock(137.0, offset_s=0.0123, latency_s=0.02, jitter_s=0.004, dropout_prob=0.1)
    s = c.sample(200.0, np.random.default_rng(1))
    assert s.true_s[0] == 0.0123
    np.testing.assert_allclose(np.diff(s.true_s), 1 / 137.0, rtol=1e-9)
    assert s.true_s[-1] <= 200.0 and s.true_s[-1] > 200.0 - 1 / 137.0
    extra = s.stamp_s - s.true_s - 0.02
    assert extra.min() >= 0.0 and extra.max() < 0.004  # host delays only ever add
    assert extra.mean() == pytest.approx(0.002, rel=0.02)
    assert extra.std() == pytest.approx(0.004 / math.sqrt(12), rel=0.02)
    n = len(s.true_s)
    lost = 1 - s.delivered.mean()
    assert abs(lost - 0.1) < 4 * math.sqrt(0.1 * 0.9 / n)


def test_period_jitter_moves_samples_about_their_nominal_times_in_order():
    c = SensorClock(5.0, offset_s=0.1, period_jitter_s=0.02)
    s = c.sample(2000.0, np.random.default_rng(2))
    dev = s.true_s - c.nominal_times(2000.0)[: len(s.true_s)]
    assert dev.std() == pytest.approx(0.02, rel=0.05) and abs(dev.mean()) < 0.002
    assert (np.diff(s.true_s) > 0).all()
    np.testing.assert_array_equal(s.stamp_s, s.true_s)  # no latency, no stamp jitter


@pytest.mark.parametrize(
    ("kw", "field"),
    [
        ({"rate_hz": 0.0}, "rate_hz"),
        ({"rate_hz": 5.0, "latency_s": -0.01}, "latency_s"),
        ({"rate_hz": 5.0, "jitter_s": math.nan}, "jitter_s"),
        ({"rate_hz": 5.0, "period_jitter_s": 0.1}, "period_jitter_s"),
        ({"rate_hz": 5.0, "dropout_prob": 1.0}, "dropout_prob"),
    ],
)
def test_bad_clock_settings_name_the_field(kw, field):
    with pytest.raises(SimError, match=field):
        SensorClock(**kw)


def test_random_clock_needs_a_generator():
    with pytest.raises(SimError, match="rng"):
        SensorClock(5.0, jitter_s=0.01).sample(10.0)
    assert len(SensorClock(5.0).sample(10.0).true_s) == 51  # an ideal clock draws nothing


def test_nav_samples_are_measured_at_the_true_time_and_stamped_by_the_host(pier):
    rig = noise_free_rig(default_rig())
    clock = SensorClock(6.0, offset_s=0.05, latency_s=0.08, jitter_s=0.01)
    dvl = simulate_dvl(pier, rig, np.random.default_rng(0), clock, np.random.default_rng(5))
    cs = clock.sample(pier.duration, np.random.default_rng(5))
    np.testing.assert_array_equal([s.stamp for s in dvl], cs.stamp_s - rig.nav_time_offset_s)
    R = pier.rotation(cs.true_s)
    _, v_map, _ = pier.point_kinematics(cs.true_s, np.asarray(rig.dvl.mount.xyz_m))
    truth = np.einsum("nji,nj->ni", R, v_map)  # DVL mounted without rotation
    np.testing.assert_allclose([s.velocity for s in dvl], truth, atol=1e-9)


def test_lost_messages_leave_the_other_samples_unchanged(pier):
    rig = default_rig()
    full = simulate_imu(pier, rig, np.random.default_rng(3), SensorClock(100.0))
    lossy = simulate_imu(
        pier,
        rig,
        np.random.default_rng(3),
        SensorClock(100.0, dropout_prob=0.2),
        np.random.default_rng(4),
    )
    by_stamp = {s.stamp: s for s in full}
    assert 0.7 * len(full) < len(lossy) < 0.9 * len(full)
    for s in lossy[::50]:  # the device sampled (and drifted) through the lost ones
        np.testing.assert_array_equal(s.angular_velocity, by_stamp[s.stamp].angular_velocity)


# ------------------------------------------------------------------ profiles and dives


def test_legacy_profile_reproduces_the_shared_clock_sample_times_exactly():
    dive = simulate_dive("piling", duration_s=2.0, seed=7)  # legacy is the default
    assert dive.spec.clocks == "legacy" and dive.clocks.is_legacy
    rig, d = dive.rig, dive.spec.duration_s
    for samples, rate in (
        (dive.imu, rig.imu.rate_hz),
        (dive.dvl, rig.dvl.rate_hz),
        (dive.depth, rig.pressure.rate_hz),
    ):
        expected = np.arange(0.0, d + 1e-9, 1.0 / rate) - rig.nav_time_offset_s
        np.testing.assert_array_equal([s.stamp for s in samples], expected)
    n = int(math.floor(d * dive.spec.sonar_rate_hz + 1e-9))
    t = (np.arange(n) + 0.5) / dive.spec.sonar_rate_hz
    t = t[t + dive.spec.vertical_delay_s <= d]
    np.testing.assert_array_equal(dive.frame_stamps, t)
    np.testing.assert_array_equal(dive.pings.true_h, t)
    np.testing.assert_array_equal(dive.pings.stamp_v, t + dive.spec.vertical_delay_s)
    f = dive.frame(3, truth=False)
    assert f.stamp == f.true_time_h == t[3]
    assert f.pair.vertical.stamp == f.true_time_v == t[3] + dive.spec.vertical_delay_s
    # and the measurements are those of the clock-less sensor functions
    rng = np.random.default_rng([7, 1])
    ref = simulate_imu(dive.trajectory, rig, rng)
    np.testing.assert_array_equal(
        [s.angular_velocity for s in ref], [s.angular_velocity for s in dive.imu]
    )


def test_realistic_profile_has_independent_clocks():
    r = clock_profile("realistic", 200.0, 5.0, 4.0, 5.0)
    clocks = [r.imu, r.dvl, r.depth, r.horizontal, r.vertical]
    assert len({c.offset_s for c in clocks}) == 5  # no two devices start together
    assert all(c.latency_s > 0 and c.jitter_s > 0 for c in clocks)
    assert r.dvl.dropout_prob > 0 and r.dvl.period_jitter_s > 0
    assert r.vertical.rate_hz != r.horizontal.rate_hz  # free-running, not triggered
    assert 5.0 <= r.horizontal.rate_hz <= 10.0 and 5.0 <= r.vertical.rate_hz <= 10.0
    with pytest.raises(SimError, match="clocks"):
        clock_profile("gps", 200.0, 5.0, 4.0, 5.0)


def test_realistic_dive_pairs_pings_rendered_at_their_own_true_times():
    dive = simulate_dive("piling", duration_s=6.0, seed=2, clocks="realistic")
    c, p = dive.clocks, dive.pings
    # the frames are exactly the reader's approximate-time pairs of the delivered pings
    h = c.horizontal.sample(6.0, np.random.default_rng([2, 23]))
    v = c.vertical.sample(6.0, np.random.default_rng([2, 24]))
    pairs = match_pairs(h.stamp_s, v.stamp_s, dive.rig.pair_slop_s)
    np.testing.assert_array_equal(p.stamp_h, h.stamp_s[[i for i, _ in pairs]])
    np.testing.assert_array_equal(p.stamp_v, v.stamp_s[[j for _, j in pairs]])
    assert len(p.stamp_h) >= len(h.stamp_s) - 1  # the faster vertical sonar pairs them all
    assert (np.abs(p.true_v - p.true_h) > 1e-4).all()  # not simultaneous
    assert np.abs(p.true_v - p.true_h).max() <= 0.5 / c.vertical.rate_hz + 0.005
    assert (np.diff(dive.frame_stamps) > 0).all()
    f = dive.frame(4, truth=False)
    assert f.stamp == f.pair.horizontal.stamp == p.stamp_h[4]
    assert f.pair.vertical.stamp == p.stamp_v[4]
    assert f.stamp - f.true_time_h == pytest.approx(c.horizontal.latency_s, abs=0.005)
    T_h, T_v = dive.trajectory.pose(np.array([p.true_h[4], p.true_v[4]]))
    np.testing.assert_array_equal(f.T_map_body_h, T_h)
    np.testing.assert_array_equal(f.T_map_body_v, T_v)
    # navigation: own rates, start offsets, latency and losses
    imu = np.array([s.stamp for s in dive.imu]) + dive.rig.nav_time_offset_s
    assert imu[0] - (c.imu.offset_s + c.imu.latency_s) < c.imu.jitter_s + 1e-12
    assert np.median(np.diff(imu)) == pytest.approx(1 / c.imu.rate_hz, rel=0.05)
    assert len(dive.dvl) < 6.0 * c.dvl.rate_hz + 1


def test_dive_spec_clocks_are_checked_and_a_custom_profile_is_used():
    with pytest.raises(SimError, match="clocks"):
        DiveSpec("piling", "orbit", 5.0, "tank", 20.0, clocks="atomic")
    base = clock_profile("legacy", 100.0, 4.0, 5.0, 5.0)
    custom = ClockProfile(
        "mine",
        base.imu,
        base.dvl,
        base.depth,
        SensorClock(6.0, offset_s=0.02),
        SensorClock(6.0, offset_s=0.05),
    )
    dive = simulate_dive("piling", duration_s=2.0, clocks=custom)
    assert dive.clocks is custom and len(dive.imu) == 201
    np.testing.assert_allclose(dive.pings.true_v - dive.pings.true_h, 0.03, atol=1e-12)


def test_poses_recorded_before_the_first_depth_fix_take_its_depth(pier):
    rig = noise_free_rig(default_rig())
    clocks = [SensorClock(200.0), SensorClock(5.0), SensorClock(5.0, offset_s=0.15)]
    n = _dead_reckon(pier, rig, clocks)
    t, T = n.dead_reckoning()
    assert t[0] < 0.15  # the IMU was recorded before any depth sample
    z_true = pier.pose(t)[:, 2, 3]
    assert np.abs(T[:, 2, 3] - z_true).max() < 2e-3
