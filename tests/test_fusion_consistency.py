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


def _numpy_unambiguous(r_h, el_m, clv_m, clh_m, r_v, el_v, cl_v, r_all, cl_h, tol, gap):
    """The NumPy formulation the compiled test replaced: every match's window of sorted
    (cluster, range) keys at once, one lexsort of all the windows' elevations."""

    def windows(key_all, key_query):
        order = np.argsort(key_all, kind="stable")
        ks = key_all[order]
        lo = np.searchsorted(ks, key_query - tol, "left")
        return order, lo, np.searchsorted(ks, key_query + tol, "right") - lo

    m = r_h.size
    lo_r = min(r_v.min(), r_h.min(), r_all.min())
    span = float(max(r_v.max(), r_h.max(), r_all.max()) - lo_r) + 4 * tol + 1
    order, lo, n = windows(cl_v * span + (r_v - lo_r), clv_m * span + (r_h - lo_r))
    _, _, n_h = windows(cl_h * span + (r_all - lo_r), clh_m * span + (r_h - lo_r))
    owner = np.repeat(np.arange(m), n)
    offset = np.arange(owner.size) - np.repeat(np.cumsum(n) - n, n)
    cand = np.r_[el_v[order][lo[owner] + offset], el_m]
    is_self = np.r_[np.zeros(owner.size, bool), np.ones(m, bool)]
    owner = np.r_[owner, np.arange(m)]
    srt = np.lexsort((cand, owner))
    cand, owner, is_self = cand[srt], owner[srt], is_self[srt]
    new_run = np.ones(cand.size, bool)
    new_run[1:] = (owner[1:] != owner[:-1]) | (np.diff(cand) * r_h[owner[1:]] > gap)
    run = np.cumsum(new_run) - 1
    runs_per_owner = np.bincount(owner[new_run], minlength=m)
    run_size = np.bincount(run)
    taken = np.empty(m, np.intp)
    taken[owner[is_self]] = run[is_self]
    return ~((runs_per_owner > 1) & (n_h > run_size[taken]))


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from([0.0, 0.1, 0.25]))
def test_ambiguity_equals_the_numpy_formulation(seed, gap):
    # continuous ranges and elevations (windows cut anywhere), repeated elevations (ties
    # with the match's own), noise labels (-1) and matches whose cluster has no features
    rng = np.random.default_rng(seed)
    n_v, n_h, m = rng.integers(1, 60), rng.integers(1, 60), rng.integers(1, 20)
    r_v = rng.uniform(4.0, 4.3, n_v)
    el_v = rng.choice(np.r_[rng.uniform(-0.15, 0.15, 8), 0.0], n_v)
    cl_v = rng.integers(-1, 3, n_v).astype(np.int32)
    r_all = rng.uniform(4.0, 4.3, n_h)
    cl_h = rng.integers(-1, 3, n_h).astype(np.int32)
    pick = rng.integers(0, n_v, m)
    el_m = np.where(rng.random(m) < 0.7, el_v[pick], rng.uniform(-0.15, 0.15, m))
    clv_m = np.where(rng.random(m) < 0.9, cl_v[pick], 5).astype(np.int32)
    args = (r_v[pick] + rng.uniform(-0.03, 0.03, m), el_m, clv_m)
    args += (rng.integers(-1, 3, m).astype(np.int32), r_v, el_v, cl_v, r_all, cl_h)
    got = unambiguous_elevations(*args, 0.05, gap)
    np.testing.assert_array_equal(got, _numpy_unambiguous(*args, 0.05, gap))


def test_consistency_equals_the_numpy_formulation():
    from mapper.sonar import cartesian_to_spherical
    from mapper.transforms import apply

    rng = np.random.default_rng(4)
    n = 500
    r = rng.uniform(1, 10, n)
    p = spherical_to_cartesian(r, rng.uniform(-0.3, 0.3, n), rng.uniform(-0.3, 0.3, n))
    p[0] = 0.0  # the origin: elevation 0
    r_v = r + rng.uniform(-0.06, 0.06, n)
    margin = np.deg2rad(0.5)
    got = consistent_matches(r, r_v, p, T_H_V, HALF, HALF, 0.05, margin)
    want = np.abs(r - r_v) <= 0.05
    want &= np.abs(cartesian_to_spherical(p)[2]) <= HALF - margin
    want &= np.abs(cartesian_to_spherical(apply(invert(T_H_V), p))[2]) <= HALF - margin
    np.testing.assert_array_equal(got, want)
    assert 0 < got.sum() < n
