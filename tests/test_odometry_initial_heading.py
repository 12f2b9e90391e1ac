"""The initial heading transient of dead reckoning and its correction in the navigator."""

import dataclasses
import math

import numpy as np
import pytest

from mapper.measurements import DepthSample, DvlSample, ImuSample
from mapper.odometry import NavConfig, Navigator
from mapper.odometry.initial_heading import InitialHeading, yaw_of, yaw_rotation
from mapper.rig import default_rig
from mapper.transforms import matrix_to_quat

NO_SONAR = NavConfig(icp=False, loop_closures=False)


def _rz(yaw: float) -> np.ndarray:
    return yaw_rotation(yaw)[:3, :3]


def test_offset_follows_the_gyro_through_the_filter_transient_then_freezes():
    """Dead reckoning starts eps off and decays to the truth (tau 1 s) while the vehicle turns
    at a constant rate: the offset is the gyro chain minus that, and freezes at eps."""
    eps, rate, tau = math.radians(0.4), math.radians(2.0), 1.0
    h = InitialHeading(window_s=6.0, average_s=3.0)
    for t in np.arange(0.0, 8.0, 0.005):
        h.add(float(t), _rz(rate * t + eps * math.exp(-t / tau)), np.array([0.0, 0.0, rate]))
    assert h.frozen is not None
    assert h.offset == pytest.approx(eps, abs=0.05 * eps)
    T = np.eye(4)
    T[:3, :3] = _rz(0.3)
    assert yaw_of(h.correct(T)[:3, :3]) == pytest.approx(0.3 + h.offset)
    # history: no offset at the start, the frozen one after the window
    out = h.correct_history(np.array([0.0, 10.0]), np.stack([T, T]))
    assert yaw_of(out[0][:3, :3]) == pytest.approx(0.3)
    assert yaw_of(out[1][:3, :3]) == pytest.approx(0.3 + h.offset)


def test_disabled_window_changes_nothing():
    h = InitialHeading(window_s=0.0, average_s=3.0)
    h.add(0.0, _rz(0.1), np.zeros(3))
    h.add(1.0, _rz(0.2), np.zeros(3))
    T = np.eye(4)
    assert h.offset == 0.0 and h.correct(T) is T


def _still_vehicle_nav(first_yaw_error: float, duration: float = 12.0):
    """A vehicle at rest, heading 0, whose AHRS first sample is ``first_yaw_error`` rad off
    and exact afterwards; IMU 200 Hz, DVL and depth 5 Hz."""
    out = []
    for k, t in enumerate(np.arange(0.0, duration, 0.005)):
        q = matrix_to_quat(_rz(first_yaw_error if k == 0 else 0.0))
        out.append(ImuSample(float(t), np.zeros(3), np.array([0.0, 0.0, 9.80665]), q))
    for t in np.arange(0.0, duration, 0.2):
        out.append(DvlSample(float(t), np.zeros(3)))
        out.append(DepthSample(float(t), 5.0, 101325.0 + 5.0 * 1025.0 * 9.80665))
    return sorted(out, key=lambda s: s.stamp)


@pytest.mark.parametrize("window", [6.0, 0.0])
def test_navigator_keeps_the_heading_of_the_first_pose_through_the_transient(window):
    """Without the correction the frames after the transient turn by -eps against the first
    one although the vehicle never turned; with it their relative heading stays 0."""
    eps = math.radians(0.5)
    rig = default_rig()
    rig = dataclasses.replace(rig, nav_time_offset_s=0.0)
    cfg = dataclasses.replace(NO_SONAR, initial_heading_window_s=window)
    nav = Navigator(rig, cfg)
    samples = _still_vehicle_nav(eps)
    i, placed = 0, []
    for t in np.arange(0.1, 12.0, 0.2):
        while i < len(samples) and samples[i].stamp <= t:
            nav.add_nav(samples[i])
            i += 1
        placed.append(nav.add_frame(float(t), None))
    nav.finish()
    first = nav.keyframe_pose(placed[0].keyframe_id) @ placed[0].T_keyframe_frame
    last = nav.keyframe_pose(placed[-1].keyframe_id) @ placed[-1].T_keyframe_frame
    turn = yaw_of(last[:3, :3]) - yaw_of(first[:3, :3])
    if window > 0:
        assert abs(turn) < 0.05 * eps
        t, T = nav.dead_reckoning()  # the front end the graph was built from
        assert abs(yaw_of(T[-1][:3, :3]) - yaw_of(first[:3, :3])) < 0.05 * eps
    else:
        assert turn == pytest.approx(-eps, rel=0.2)
