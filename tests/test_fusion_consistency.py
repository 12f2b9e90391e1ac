"""Fused points the two sonars cannot both have seen, or whose elevation is ambiguous, are
rejected."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from mapper.fusion.consistency import consistent_matches, unambiguous_elevations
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


def test_the_aperture_margin_drops_points_at_the_edge():
    p = spherical_to_cartesian(np.array([6.0, 6.0]), np.zeros(2), np.deg2rad([9.0, 9.7]))
    r = [6.0, 6.0]
    kept = consistent_matches(np.array(r), np.array(r), p, T_H_V, HALF, HALF, 0.05, np.deg2rad(0.5))
    assert kept.tolist() == [True, False]


def unambiguous(r_h, el_m, cl_m, r_v, el_v, cl_v, gap=0.25):
    a = [np.asarray(x, float) for x in (r_h, el_m)]
    return unambiguous_elevations(
        a[0],
        np.deg2rad(a[1]),
        np.asarray(cl_m),
        np.asarray(r_v, float),
        np.deg2rad(np.asarray(el_v, float)),
        np.asarray(cl_v),
        0.05,
        gap,
    )


def test_two_elevation_modes_at_the_matched_range_are_ambiguous():
    # A seabed feature at -4 deg and a line from 0 to 3 deg, one cluster, both at 9.6 m:
    # the match at 2 deg may be either, so it goes.
    el_v = [-4.0, -3.8, 0.0, 0.6, 1.2, 1.8, 2.4, 3.0]
    assert unambiguous([9.6], [2.4], [7], [9.6] * 8, el_v, [7] * 8).tolist() == [False]


def test_one_continuous_run_of_elevations_is_one_surface():
    # A pole: elevations 0.6 deg apart (10 cm at 9.6 m) are one run, whichever is taken.
    el_v = np.arange(0.0, 6.0, 0.6)
    assert unambiguous([9.6], [3.0], [7], [9.6] * el_v.size, el_v, [7] * el_v.size).all()


def test_only_the_matched_cluster_and_range_window_count():
    # The other mode is in another cluster, or 0.2 m further: neither is a candidate.
    assert unambiguous(
        [9.6, 9.6], [2.0, 2.0], [7, 8], [9.6, 9.6, 9.8], [2.0, -4.0, -4.0], [7, 9, 8]
    ).tolist() == [True, True]


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.floats(-9.5, 9.5), min_size=1, max_size=30),
    st.floats(1.0, 20.0),
    st.integers(0, 29),
)
def test_ambiguity_matches_the_widest_gap_by_brute_force(el, r, pick):
    el = np.asarray(el)
    pick = pick % el.size
    got = unambiguous([r], [el[pick]], [0], [r] * el.size, el, [0] * el.size)[0]
    s = np.sort(np.deg2rad(el))
    widest = np.max(np.diff(s)) if s.size > 1 else 0.0
    assert got == (widest * r <= 0.25)


def test_no_matches_or_no_vertical_features():
    assert unambiguous([], [], [], [9.0], [0.0], [0]).shape == (0,)
    assert unambiguous([9.0], [0.0], [0], [], [], []).tolist() == [True]
