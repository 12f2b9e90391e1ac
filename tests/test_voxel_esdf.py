"""Distance-field (ESDF) path of the occupancy map's distance queries vs brute force."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from mapper.voxel import MapConfig, MapError, OccupancyMap
from mapper.voxel.esdf import DistanceField

RES = 0.1
BOUND = np.sqrt(3.0) * RES  # derived in mapper/voxel/esdf.py: d* <= d_field <= d* + 2 h


def random_map(seed, n=400, span=2.0, reach=1.0, clusters=True):
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-span, span, (n, 3))
    if clusters:  # a few dense blobs too, so that ties and near-ties occur
        c = rng.uniform(-span, span, (4, 3))
        pts = np.vstack([pts, (c[:, None] + rng.normal(0, 0.2, (4, 200, 3))).reshape(-1, 3)])
    m = OccupancyMap(MapConfig(resolution=RES, distance_field_reach=reach))
    m.integrate_frame(0, np.eye(4), pts)
    return m, rng


def brute(occ, q):
    return cKDTree(occ).query(q)[0]


def check_against_brute(m, q, cap, method="field", bound=BOUND):
    occ = m.occupied_points()
    dist, grad, nearest = m.distance(q, max_distance=cap, method=method)
    truth = np.minimum(brute(occ, q), cap)
    err = dist - truth
    assert (err >= -1e-9).all(), "the field answer is an obstacle centre: never below the minimum"
    assert err.max() <= bound + 1e-9
    got = np.isfinite(nearest).all(axis=1)
    assert (dist[~got] == cap).all() and (grad[~got] == 0).all()
    # every returned centre is an occupied voxel centre, at the returned distance
    assert (cKDTree(occ).query(nearest[got])[0] < 1e-9).all()
    np.testing.assert_allclose(np.linalg.norm(q[got] - nearest[got], axis=1), dist[got], atol=1e-12)
    return err


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_field_matches_brute_force_within_the_bound(seed):
    m, rng = random_map(seed)
    q = rng.uniform(-3.5, 3.5, (20000, 3))
    err = check_against_brute(m, q, cap=0.9)  # within the reach: no exact fallback
    # with the 8 dual-cell candidates almost every answer is exact (measured 0.9999+)
    assert np.mean(err < 1e-9) >= 0.995
    assert err.max() <= 0.5 * BOUND  # measured <= 0.03 m at 0.1 m voxels


def test_candidate_neighbourhoods_bound_and_exactness():
    m, rng = random_map(4)
    occ = m.occupied_points()
    q = rng.uniform(-3.0, 3.0, (30000, 3))
    truth = np.minimum(brute(occ, q), 0.9)
    keys = np.floor(occ / RES).astype(np.int64)
    field = DistanceField(keys, RES, 1.0)
    frac = {}
    for nb in (1, 8, 27):
        d = field.query(q, 0.9, None, nb)[0]
        err = d - truth
        assert (err >= -1e-9).all() and err.max() <= BOUND + 1e-9
        frac[nb] = np.mean(err < 1e-9)
    # the own voxel's candidate alone is exact ~97% of the time and off by up to ~1 voxel;
    # more candidates only help
    assert 0.9 <= frac[1] < frac[8] <= frac[27]
    assert frac[8] >= 0.995 and frac[27] >= 0.999


def test_slabbed_build_equals_one_slab():
    m, _ = random_map(5, span=3.0)
    keys = np.floor(m.occupied_points() / RES).astype(np.int64)
    one = DistanceField(keys, RES, 0.8)
    many = DistanceField(keys, RES, 0.8, build_bytes=1)  # one x layer per slab
    assert one.field is not None and many.field is not None
    # offsets may differ only at exact ties: the distances of the stored candidates agree
    o1 = one.field.view(np.int8).reshape(*one.field.shape, 4)
    o2 = many.field.view(np.int8).reshape(*many.field.shape, 4)
    sent_one, sent_many = o1[..., 0] == -128, o2[..., 0] == -128
    assert (sent_one == sent_many).all() and sent_one.any() and (~sent_one).any()
    d_one = (o1[..., :3].astype(np.int32) ** 2).sum(axis=-1)
    d_many = (o2[..., :3].astype(np.int32) ** 2).sum(axis=-1)
    assert (d_one[~sent_one] == d_many[~sent_many]).all()
    assert (d_one[~sent_one] <= one.R**2).all()
    assert one.nbytes == 4 * int(np.prod(one.shape))


def test_gradients_are_unit_and_point_away():
    m, rng = random_map(6)
    q = rng.uniform(-3.0, 3.0, (5000, 3))
    dist, grad, nearest = m.distance(q, max_distance=0.9, method="field")
    inside = np.isfinite(nearest).all(axis=1) & (dist > 0)
    g = grad[inside]
    np.testing.assert_allclose(np.linalg.norm(g, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(g, (q[inside] - nearest[inside]) / dist[inside, None], atol=1e-12)
    # stepping along the gradient moves away from the obstacle (true distance increases,
    # except at equidistant ties, where it is 1-Lipschitz)
    occ = m.occupied_points()
    before = brute(occ, q[inside])
    after = brute(occ, q[inside] + 0.01 * g)
    assert (after >= before - 0.01 - 1e-9).all()
    assert np.mean(after > before) > 0.9


def test_beyond_the_cap_and_the_exact_fallback():
    m, rng = random_map(7, reach=0.5)
    field = m._distance_field(False)
    assert field.reach == pytest.approx(0.5)
    far = np.array([[50.0, 0, 0], [0, -40.0, 3.0], [10.0, 10.0, 10.0]])
    for cap in (0.3, 3.0):  # inside the reach: capped by the field; beyond: exact fallback
        d, g, n = m.distance(far, max_distance=cap, method="field")
        assert (d == cap).all() and (g == 0).all() and np.isnan(n).all()
    # points 0.5 .. 2 m from the obstacles: beyond the reach, answered exactly
    q = rng.uniform(-4.0, 4.0, (4000, 3))
    truth = brute(m.occupied_points(), q)
    sel = (truth > 0.6) & (truth < 2.0)
    assert sel.sum() > 100
    d_f, g_f, n_f = m.distance(q[sel], max_distance=2.5, method="field")
    d_e, g_e, n_e = m.distance(q[sel], max_distance=2.5, method="exact")
    np.testing.assert_array_equal(d_f, d_e)
    np.testing.assert_array_equal(n_f, n_e)
    check_against_brute(m, q, cap=2.5)
    # a cap just inside the reach never calls for the exact index
    m2, _ = random_map(7, reach=0.5)
    m2.distance(q, max_distance=0.5 - np.sqrt(3) / 2 * RES, method="field")
    assert "dist" not in m2._cache


def test_empty_map_and_empty_query():
    m = OccupancyMap(MapConfig(resolution=RES))
    d, g, n = m.distance(np.ones((3, 3)), max_distance=2.0, method="field")
    assert (d == 2.0).all() and (g == 0).all() and np.isnan(n).all()
    m2, _ = random_map(8)
    d, g, n = m2.distance(np.zeros((0, 3)), method="field")
    assert d.shape == (0,) and g.shape == (0, 3) and n.shape == (0, 3)


def test_field_over_the_memory_budget_takes_the_exact_path():
    m, rng = random_map(9)
    m = OccupancyMap(MapConfig(resolution=RES, distance_field_max_bytes=1000))
    m.integrate_frame(0, np.eye(4), rng.uniform(-2, 2, (300, 3)))
    q = rng.uniform(-3, 3, (2000, 3))
    d_f, _, n_f = m.distance(q, max_distance=1.0, method="field")
    d_e, _, n_e = m.distance(q, max_distance=1.0, method="exact")
    assert m._distance_field(False).too_large and m._distance_field(False).nbytes == 0
    np.testing.assert_array_equal(d_f, d_e)


def test_field_follows_the_map_version():
    m, _ = random_map(10, n=50, clusters=False)
    p = np.array([[5.0, 5.0, 5.0]])
    assert m.distance(p, 0.9, method="field")[0][0] == 0.9
    m.insert_pointcloud(np.array([[5.33, 5.02, 5.02]]), np.array([5.0, 5.0, 5.0]))
    d, _, n = m.distance(p, 0.9, method="field")
    np.testing.assert_allclose(n[0], [5.35, 5.05, 5.05])
    assert d[0] == pytest.approx(np.linalg.norm(p[0] - n[0]))


def test_unknown_as_occupied_with_the_field():
    m, rng = random_map(11)
    q = rng.uniform(-2.5, 2.5, (3000, 3))
    d_e = m.distance(q, 0.9, unknown_as_occupied=True, method="exact")[0]
    d_f = m.distance(q, 0.9, unknown_as_occupied=True, method="field")[0]
    assert (d_f >= d_e - 1e-9).all() and (d_f <= d_e + BOUND + 1e-9).all()


def test_method_and_config_validation():
    m, _ = random_map(12, n=20, clusters=False)
    with pytest.raises(MapError, match="method"):
        m.distance(np.zeros((1, 3)), method="fast")
    with pytest.raises(MapError, match="distance_method"):
        MapConfig(distance_method="kdtree")
    with pytest.raises(MapError, match="distance_field_reach"):
        MapConfig(distance_field_reach=0.0)
    with pytest.raises(MapError, match="distance_field_max_bytes"):
        MapConfig(distance_field_max_bytes=-1)
    with pytest.raises(MapError, match="distnce_method"):
        MapConfig.from_dict({"distnce_method": "field"})
    cfg = MapConfig.from_dict({"distance_method": "exact", "distance_field_reach": 2.0})
    assert cfg.distance_method == "exact" and MapConfig.from_dict(cfg.to_dict()) == cfg
    # the default path follows the config
    pts = np.random.default_rng(0).uniform(-1, 1, (50, 3))
    me = OccupancyMap(cfg)
    me.integrate_frame(0, np.eye(4), pts)
    me.distance(np.zeros((1, 3)), 1.0)
    assert "dist" in me._cache and "field" not in me._cache
    mf = OccupancyMap(MapConfig(distance_method="field"))
    mf.integrate_frame(0, np.eye(4), pts)
    mf.distance(np.zeros((1, 3)), 1.0)
    assert "field" in mf._cache and "dist" not in mf._cache


@settings(max_examples=40, deadline=None)
@given(
    st.lists(st.tuples(*[st.integers(-12, 12)] * 3), min_size=1, max_size=40, unique=True),
    st.lists(st.tuples(*[st.floats(-2.0, 2.0)] * 3), min_size=1, max_size=60),
    st.floats(0.05, 1.5),
    st.sampled_from([1, 8, 27]),
)
def test_property_never_below_and_within_bound(keys, queries, cap, nb):
    keys = np.array(keys, np.int64)
    q = np.array(queries, np.float64)
    centres = (keys + 0.5) * RES
    field = DistanceField(keys, RES, 0.8)
    exact = lambda p, c: _brute_answer(centres, p, c)  # noqa: E731
    d, g, n = field.query(q, cap, exact, nb)
    truth = np.minimum(brute(centres, q), cap)
    assert (d >= truth - 1e-9).all()
    assert (d <= truth + BOUND + 1e-9).all()
    got = np.isfinite(n).all(axis=1)
    assert (d[~got] == cap).all() and (g[~got] == 0).all()
    pos = got & (d > 0)
    np.testing.assert_allclose(np.linalg.norm(g[pos], axis=1), 1.0, atol=1e-9)


def _brute_answer(centres, p, cap):
    d, i = cKDTree(centres).query(p)
    near = centres[i]
    ok = d <= cap
    dist = np.where(ok, d, cap)
    nearest = np.where(ok[:, None], near, np.nan)
    grad = np.zeros_like(p)
    pos = ok & (d > 0)
    grad[pos] = (p[pos] - near[pos]) / d[pos, None]
    return dist, grad, nearest


def test_large_batches_split_across_threads_give_the_same_answers():
    m, rng = random_map(13)
    field = m._distance_field(False)
    q = rng.uniform(-3.0, 3.0, (60000, 3))  # above the two-thread split size
    d, g, n = field.query(q, 0.9)
    d1, g1, n1, _ = field._lookup(q, 0.9, 8)
    np.testing.assert_array_equal(d, d1)
    np.testing.assert_array_equal(g, g1)
    np.testing.assert_array_equal(n, n1)
    check_against_brute(m, q, cap=0.9)
