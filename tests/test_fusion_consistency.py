"""Fused points the two sonars cannot both have seen are rejected."""

import numpy as np

from mapper.fusion.consistency import consistent_matches
from mapper.rig import default_rig
from mapper.sonar import spherical_to_cartesian
from mapper.transforms import invert

RIG = default_rig()
T_H_V = invert(RIG.T_body_horizontal) @ RIG.T_body_vertical
HALF = np.deg2rad(10.0)


def check(r_h, r_v, p):
    return consistent_matches(np.array(r_h), np.array(r_v), p, T_H_V, HALF, HALF, 0.05)


def test_points_in_the_shared_cone_with_agreeing_ranges_pass():
    rng = np.random.default_rng(0)
    r = rng.uniform(1, 10, 200)
    p = spherical_to_cartesian(r, rng.uniform(-0.12, 0.12, 200), rng.uniform(-0.12, 0.12, 200))
    assert check(r, r + rng.uniform(-0.04, 0.04, 200), p).all()


def test_elevation_outside_the_horizontal_aperture_is_rejected():
    p = spherical_to_cartesian(np.array([6.0, 6.0]), np.zeros(2), np.deg2rad([9.0, 14.0]))
    assert check([6.0, 6.0], [6.0, 6.0], p).tolist() == [True, False]


def test_bearing_outside_the_vertical_sonars_aperture_is_rejected():
    # the vertical sonar's out-of-plane angle is about the horizontal bearing
    p = spherical_to_cartesian(np.array([6.0, 6.0]), np.deg2rad([5.0, 25.0]), np.zeros(2))
    assert check([6.0, 6.0], [6.0, 6.0], p).tolist() == [True, False]


def test_disagreeing_ranges_are_rejected():
    p = spherical_to_cartesian(np.array([6.0, 6.0]), np.zeros(2), np.zeros(2))
    assert check([6.0, 6.0], [6.03, 6.3], p).tolist() == [True, False]


def test_no_points():
    assert check([], [], np.zeros((0, 3))).shape == (0,)
