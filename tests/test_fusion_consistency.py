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


def unambiguous(r_h, el_m, cl_m, r_v, el_v, cl_v, n_h=10, gap=0.25):
    """One horizontal cluster (0) holding ``n_h`` features per match at its range."""
    r_h = np.asarray(r_h, float)
    r_all = np.repeat(r_h, n_h) if r_h.size else np.zeros(0)
    return unambiguous_elevations(
        r_h, np.deg2rad(np.asarray(el_m, float)), np.asarray(cl_m), np.zeros(r_h.size, int),
        np.asarray(r_v, float), np.deg2rad(np.asarray(el_v, float)), np.asarray(cl_v),
        r_all, np.zeros(r_all.size, int), 0.05, gap,
    )  # fmt: skip


def test_leftovers_of_a_seabed_patch_taking_a_line_are_ambiguous():
    # The seabed at -4 deg and a line from 0 to 3 deg, one vertical cluster, both at 9.6 m; a
    # horizontal patch of 10 features at that range took the line's run of 6: it goes.
    el_v = [-4.0, -3.8, 0.0, 0.6, 1.2, 1.8, 2.4, 3.0]
    assert unambiguous([9.6], [2.4], [7], [9.6] * 8, el_v, [7] * 8).tolist() == [False]


def test_a_run_as_large_as_the_horizontal_supply_stands():
    # A pole's branches above and below the sonar: 4 horizontal features at that range (2
    # per match), each match's run 4 features and itself.
    el_v = [-3.0, -2.6, -2.2, -1.8, 1.8, 2.2, 2.6, 3.0]
    kept = unambiguous([9.6, 9.6], [2.2, -2.2], [7, 7], [9.6] * 8, el_v, [7] * 8, n_h=2)
    assert kept.tolist() == [True, True]


def test_one_continuous_run_of_elevations_is_one_surface():
    # A wall: elevations 0.6 deg apart (10 cm at 9.6 m) are one run, whichever is taken.
    el_v = np.arange(0.0, 6.0, 0.6)
    assert unambiguous([9.6], [3.0], [7], [9.6] * el_v.size, el_v, [7] * el_v.size).all()


def test_only_the_matched_cluster_and_range_window_count():
    # The other run is in another cluster, or 0.2 m further: neither is a candidate.
    kept = unambiguous(
        [9.6, 9.6], [2.0, 2.0], [7, 8], [9.6, 9.6, 9.8], [2.0, -4.0, -4.0], [7, 9, 8]
    )
    assert kept.tolist() == [True, True]


def brute_force(r_h, el_m, clv_m, clh_m, r_v, el_v, cl_v, r_all, cl_h, tol, gap):
    ok = np.ones(len(r_h), bool)
    for i in range(len(r_h)):
        s = (cl_v == clv_m[i]) & (np.abs(r_v - r_h[i]) <= tol)
        e = np.sort(np.r_[el_v[s], el_m[i]])
        runs = np.split(e, np.flatnonzero(np.diff(e) * r_h[i] > gap) + 1)
        mine = next(x for x in runs if np.any(x == el_m[i]))
        n_h = np.count_nonzero((cl_h == clh_m[i]) & (np.abs(r_all - r_h[i]) <= tol))
        ok[i] = not (len(runs) > 1 and n_h > mine.size)
    return ok


@settings(max_examples=80, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_ambiguity_matches_a_brute_force_loop(seed):
    rng = np.random.default_rng(seed)
    n_v, n_h, m = rng.integers(1, 40), rng.integers(1, 40), rng.integers(1, 15)
    r_v = rng.choice([5.0, 5.03, 5.08, 9.6], n_v)
    el_v = np.deg2rad(rng.choice(np.arange(-9.5, 9.6, 0.5), n_v))
    cl_v = rng.integers(0, 3, n_v)
    r_all = rng.choice([5.0, 5.03, 5.08, 9.6], n_h)
    cl_h = rng.integers(0, 3, n_h)
    pick = rng.integers(0, n_v, m)  # each match's partner is a vertical feature
    r_h = r_v[pick] + rng.choice([0.0, 0.02], m)
    args = (r_h, el_v[pick], cl_v[pick], rng.integers(0, 3, m), r_v, el_v, cl_v, r_all, cl_h)
    got = unambiguous_elevations(*args, 0.05, 0.25)
    assert got.tolist() == brute_force(*args, 0.05, 0.25).tolist()


def test_no_matches_or_no_vertical_features():
    assert unambiguous([], [], [], [9.0], [0.0], [0]).shape == (0,)
    assert unambiguous([9.0], [0.0], [0], [], [], []).tolist() == [True]
