"""The live distance field (``esdf_live``): incremental updates vs brute force and rebuilds."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from mapper.voxel import MapConfig, MapError, OccupancyMap
from mapper.voxel.esdf_live import C26, LiveDistanceField
from mapper.voxel.store import BLOCK_OFFSETS

RES = 0.1
H = 0.5 * np.sqrt(3.0) * RES
BOUND = np.sqrt(3.0) * RES  # where the wave holds a voxel's true nearest (module docstring)


def centres(keys):
    return (np.asarray(keys, np.float64) + 0.5) * RES


def answers_vs_brute(field, keys, q, cap):
    """Errors of the field's answers against brute force; checks they are real centres."""
    d, g, n = field.query(q, cap, lambda p, c: _brute_answer(centres(keys), p, c))
    if len(keys) == 0:
        assert (d == cap).all()
        return np.zeros(len(q))
    truth = np.minimum(cKDTree(centres(keys)).query(q)[0], cap)
    got = np.isfinite(n).all(axis=1)
    assert (d[~got] == cap).all() and (g[~got] == 0).all()
    assert (cKDTree(centres(keys)).query(n[got])[0] < 1e-9).all(), "answers are obstacle centres"
    np.testing.assert_allclose(np.linalg.norm(q[got] - n[got], axis=1), d[got], atol=1e-12)
    return d - truth


def _brute_answer(c, p, cap):
    d, i = cKDTree(c).query(p)
    ok = d <= cap
    near = c[i]
    grad = np.zeros_like(p)
    pos = ok & (d > 0)
    grad[pos] = (p[pos] - near[pos]) / d[pos, None]
    return np.where(ok, d, cap), grad, np.where(ok[:, None], near, np.nan)


def stored_vs_exact(field, keys):
    """Stored distance of every voxel centre of the grid vs its true one (voxel units)."""
    F = field.F.reshape(*(int(s) for s in field.shape), 4)
    held = F[..., 0] != -128
    rel = np.asarray(keys, np.int64) - field.lo
    tree = cKDTree(rel)
    at = np.argwhere(held)
    stored = np.sqrt((F[held][:, :3].astype(np.float64) ** 2).sum(axis=1))
    true_held = tree.query(at)[0]
    true_empty = tree.query(np.argwhere(~held))[0]
    return stored, true_held, true_empty


def apply(cur: set, bkeys, masks):
    for b, m in zip(bkeys, masks, strict=True):
        vk = np.asarray(b) * 8 + BLOCK_OFFSETS
        cur.difference_update(map(tuple, vk.tolist()))
        cur.update(map(tuple, vk[m].tolist()))


def as_keys(cur: set):
    return np.array(sorted(cur), np.int64).reshape(-1, 3)


def test_incremental_updates_match_brute_force_and_a_rebuild():
    rng = np.random.default_rng(0)
    keys = np.unique(rng.integers(-20, 20, (400, 3)), axis=0)
    field = LiveDistanceField(RES, 1.0)
    field.rebuild(keys)
    cur = set(map(tuple, keys.tolist()))
    for _ in range(12):
        bk = np.unique(rng.integers(-3, 3, (4, 3)), axis=0)
        masks = rng.random((len(bk), 512)) < rng.choice([0.0, 0.005, 0.03])
        info = field.update_blocks(bk, masks)
        apply(cur, bk, masks)
        assert info["blocks"] == len(bk) and "rebuild" not in info
    keys = as_keys(cur)
    assert field.n_obstacles == len(keys)
    q = rng.uniform(-3.0, 3.0, (20000, 3))
    err = answers_vs_brute(field, keys, q, 0.9)
    assert (err >= -1e-9).all() and err.max() <= BOUND + 1e-9
    assert np.mean(err < 1e-9) >= 0.995
    fresh = LiveDistanceField(RES, 1.0)
    fresh.rebuild(keys)
    d_live, d_fresh = field.query(q, 0.9)[0], fresh.query(q, 0.9)[0]
    assert np.abs(d_live - d_fresh).max() <= BOUND + 1e-9
    # the proved part: stored <= C26 x true, and no obstacle within R of an empty voxel
    stored, true_held, true_empty = stored_vs_exact(field, keys)
    assert (stored >= true_held - 1e-9).all() and (stored <= C26 * true_held + 1e-9).all()
    assert true_empty.min() > field.R
    assert np.mean(stored - true_held < 1e-9) >= 0.999  # measured: the wave is exact here


@pytest.mark.parametrize("seed", [0, 1])
def test_a_rebuild_is_the_exact_transform(seed):
    rng = np.random.default_rng(seed)
    keys = np.unique(np.r_[rng.integers(-30, 30, (300, 3)), terrain_keys(40)], axis=0)
    field = LiveDistanceField(RES, 1.2)
    field.rebuild(keys)
    stored, true_held, true_empty = stored_vs_exact(field, keys)
    np.testing.assert_allclose(stored, true_held, atol=1e-9)
    assert (true_held <= field.Ri + 1e-9).all() and true_empty.min() > field.Ri
    # the per-block bound the raise relies on
    F = field.F.reshape(*(int(s) for s in field.shape), 4)
    d2 = (F[..., :3].astype(np.int64) ** 2).sum(axis=-1) * (F[..., 0] != -128)
    g = [int(s) // 8 for s in field.shape]
    per_block = d2.reshape(g[0], 8, g[1], 8, g[2], 8).max(axis=(1, 3, 5))
    assert (per_block <= field._bmax).all()
    assert not (F[..., 3] & 2).any()  # nothing left queued


@settings(max_examples=30, deadline=None)
@given(
    st.lists(st.tuples(*[st.integers(-12, 12)] * 3), min_size=0, max_size=40, unique=True),
    st.lists(
        st.tuples(
            st.tuples(*[st.integers(-2, 1)] * 3),
            st.lists(st.integers(0, 511), max_size=12),
        ),
        min_size=1,
        max_size=6,
    ),
    st.floats(0.05, 1.2),
)
def test_property_any_update_sequence_stays_within_the_bound(start, updates, cap):
    """After any sequence of block rewrites the field answers as brute force within the
    bound and never below it, and as a from-scratch rebuild within the bound."""
    keys = np.array(start, np.int64).reshape(-1, 3)
    field = LiveDistanceField(RES, 0.8)
    field.rebuild(keys)
    cur = set(map(tuple, keys.tolist()))
    for bkey, voxels in updates:
        mask = np.zeros((1, 512), bool)
        mask[0, voxels] = True
        field.update_blocks(np.array([bkey]), mask)
        apply(cur, [bkey], mask)
    keys = as_keys(cur)
    q = np.random.default_rng(len(keys)).uniform(-2.0, 2.0, (300, 3))
    err = answers_vs_brute(field, keys, q, cap)
    assert (err >= -1e-9).all() and err.max() <= BOUND + 1e-9
    if len(keys):
        fresh = LiveDistanceField(RES, 0.8)
        fresh.rebuild(keys)
        exact = lambda p, c: _brute_answer(centres(keys), p, c)  # noqa: E731
        d_f = fresh.query(q, cap, exact)[0]
        d_l = field.query(q, cap, exact)[0]
        assert np.abs(d_f - d_l).max() <= BOUND + 1e-9


def terrain_keys(n=96):
    """A rolling seabed of n x n columns (one voxel each), 0.1 m voxels."""
    x, y = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    z = np.round(3 * np.sin(x / 9.0) * np.cos(y / 7.0)).astype(np.int64)
    return np.c_[x.ravel() - n // 2, y.ravel() - n // 2, z.ravel()]


def test_an_update_touches_only_what_is_near_the_changed_blocks():
    keys = terrain_keys()
    field = LiveDistanceField(RES, 1.0)
    field.rebuild(keys)
    total = int((field.F[:, 0] != -128).sum())
    cur = set(map(tuple, keys.tolist()))
    # a boulder on the seabed in one block, then gone again
    bk = np.array([[1, 1, 0]])
    mask = np.zeros((1, 512), bool)
    mask[0, (BLOCK_OFFSETS[:, 2] < 3) & (BLOCK_OFFSETS[:, 0] > 2)] = True
    old = field.obstacle_masks(bk)
    ins = field.update_blocks(bk, old | mask)
    apply(cur, bk, old | mask)
    assert ins["blocks"] == 1 and ins["removed"] == 0 and ins["scanned_blocks"] == 0
    assert 0 < ins["inserted"] <= 512 and ins["popped"] < 0.05 * total
    rem = field.update_blocks(bk, old)
    apply(cur, bk, old)
    assert rem["removed"] == ins["inserted"] and rem["inserted"] == 0
    # the raise scans the blocks within the reach of that one block only
    assert 0 < rem["scanned_blocks"] <= len(field._boffs) < field.F.shape[0] // 512 / 4
    assert rem["popped"] < 0.05 * total
    err = answers_vs_brute(
        field, as_keys(cur), np.random.default_rng(1).uniform(-4, 4, (5000, 3)), 0.9
    )
    assert (err >= -1e-9).all() and err.max() <= BOUND + 1e-9
    # an unchanged block costs nothing
    again = field.update_blocks(bk, old)
    assert again["inserted"] == again["removed"] == again["popped"] == 0


def test_the_grid_grows_for_obstacles_beyond_it_and_respects_the_budget():
    field = LiveDistanceField(RES, 0.5)
    field.rebuild(np.array([[0, 0, 0]]))
    shape0 = field.shape.copy()
    far = np.array([[40, -3, 2]])
    bk = far // 8
    mask = np.zeros((1, 512), bool)
    mask[0, np.flatnonzero((BLOCK_OFFSETS == far[0] - bk[0] * 8).all(axis=1))] = True
    field.update_blocks(bk, mask)
    assert (field.shape > shape0).any()
    keys = np.array([[0, 0, 0], far[0]])
    q = np.r_[centres(keys) + 0.13, centres(keys) - 0.2, [[2.0, 0.0, 0.0]]]
    err = answers_vs_brute(field, keys, q, 0.4)
    assert (err >= -1e-9).all() and err.max() <= BOUND + 1e-9
    small = LiveDistanceField(RES, 0.5, max_bytes=10_000)
    small.rebuild(np.array([[0, 0, 0], [500, 0, 0]]))
    assert not small.available and small.nbytes == 0
    with pytest.raises(ValueError, match="exact fallback"):
        small.query(np.zeros((1, 3)), 0.3)


def live_map(**cfg):
    m = OccupancyMap(MapConfig(resolution=RES, distance_field_reach=1.0, **cfg))
    return m


def compare_with_exact(m, rng, uao, cap=0.9):
    q = rng.uniform(-2.6, 2.6, (6000, 3))
    d_e = m.distance(q, cap, unknown_as_occupied=uao, method="exact")[0]
    d_l, g_l, n_l = m.distance(q, cap, unknown_as_occupied=uao, method="live")
    assert (d_l >= d_e - 1e-6).all() and (d_l <= d_e + BOUND + 1e-6).all()
    return d_l


@pytest.mark.parametrize("uao", [False, True])
def test_map_live_path_follows_every_kind_of_change(uao):
    rng = np.random.default_rng(2)
    m = live_map()
    m.integrate_frame(0, np.eye(4), rng.uniform(-2, 2, (400, 3)))
    compare_with_exact(m, rng, uao)
    field = m._live[uao]
    field.rebuild_fraction = 10.0  # keep to the incremental path on this small map
    for i in range(1, 5):
        m.integrate_frame(i, np.eye(4), rng.uniform(-2, 2, (150, 3)))
        if i >= 2:
            m.remove_frame(i - 2)
        compare_with_exact(m, rng, uao)
        assert "rebuild" not in field.last_update and field.last_update["blocks"] > 0
    T = np.eye(4)
    T[:3, 3] = [0.23, -0.11, 0.05]
    m.move_frames({3: T})
    compare_with_exact(m, rng, uao)
    m.insert_pointcloud(rng.uniform(-2, 2, (200, 3)), np.zeros(3))
    compare_with_exact(m, rng, uao)
    m.clear_box(np.array([-1.0, -1.0, -1.0]), np.array([1.0, 0.5, 1.0]))
    compare_with_exact(m, rng, uao)
    assert field.last_update["removed"] > 0 and "rebuild" not in field.last_update
    m.reset()
    d = m.distance(np.zeros((3, 3)), 0.5, unknown_as_occupied=uao, method="live")[0]
    assert (d == (0.0 if uao else 0.5)).all()  # empty map: all unknown or nothing near
    assert field.last_update.get("rebuild")
    m.integrate_frame(0, np.eye(4), rng.uniform(-2, 2, (300, 3)))
    compare_with_exact(m, rng, uao)


@pytest.mark.parametrize("fraction", [0.5, 10.0])
def test_re_placing_every_frame_rewrites_every_block(fraction):
    """A pose-graph update moving all frames zeroes and re-adds every block: the field
    starts over (the default) or, forced to, takes it as one incremental update."""
    rng = np.random.default_rng(8)
    m = live_map()
    for i in range(4):
        m.integrate_frame(i, np.eye(4), rng.uniform(-2, 2, (150, 3)))
    compare_with_exact(m, rng, False)
    field = m._live[False]
    field.rebuild_fraction = fraction
    moved = {}
    for i in range(4):
        T = np.eye(4)
        T[:3, 3] = rng.normal(0, 0.15, 3)
        moved[i] = T
    assert m.move_frames(moved) == 4
    compare_with_exact(m, rng, False)
    info = field.last_update
    if fraction < 1:
        assert info.get("rebuild")
    else:
        assert "rebuild" not in info and info["removed"] > 100 and info["inserted"] > 100


def test_a_replica_fed_by_changes_keeps_its_live_field_current():
    rng = np.random.default_rng(7)
    writer = live_map()
    writer.integrate_frame(0, np.eye(4), rng.uniform(-2, 2, (400, 3)))
    replica = live_map()
    replica.apply_changes(writer.export_changes(0))
    compare_with_exact(replica, rng, False)
    replica._live[False].rebuild_fraction = 10.0
    for i in range(1, 4):
        since = writer.version
        writer.integrate_frame(i, np.eye(4), rng.uniform(-2, 2, (100, 3)))
        writer.remove_frame(i - 1)
        replica.apply_changes(writer.export_changes(since))
        compare_with_exact(replica, rng, False)
        info = replica._live[False].last_update
        assert "rebuild" not in info and info["removed"] > 0 and info["inserted"] > 0


def test_the_live_field_updates_once_per_version_and_eagerly_on_request():
    rng = np.random.default_rng(3)
    m = live_map(distance_method="live")
    m.integrate_frame(0, np.eye(4), rng.uniform(-2, 2, (300, 3)))
    info = m.update_distance_field()
    assert info["rebuild"] and m._live[False].version == m.version
    m._live[False].rebuild_fraction = 10.0
    m.integrate_frame(1, np.eye(4), rng.uniform(-2, 2, (50, 3)))
    info = m.update_distance_field()
    assert "rebuild" not in info and info["inserted"] > 0
    seen = m._live[False].last_update
    m.distance(rng.uniform(-2, 2, (100, 3)), 0.9)  # the default path, already current
    m.distance(rng.uniform(-2, 2, (100, 3)), 0.9)
    assert m._live[False].last_update is seen
    assert "dist" not in m._cache and "field" not in m._cache  # no per-version index built
    assert m.update_distance_field() == seen


def test_beyond_the_reach_the_live_path_answers_exactly():
    rng = np.random.default_rng(4)
    m = live_map()
    m.integrate_frame(0, np.eye(4), rng.uniform(-1, 1, (300, 3)))
    far = np.array([[30.0, 0, 0], [0, -20.0, 3.0]])
    for cap in (0.5, 8.0):
        d_l, g_l, n_l = m.distance(far, cap, method="live")
        d_e, g_e, n_e = m.distance(far, cap, method="exact")
        np.testing.assert_array_equal(d_l, d_e)
        np.testing.assert_array_equal(n_l, n_e)
    m2 = live_map()
    m2.integrate_frame(0, np.eye(4), rng.uniform(-1, 1, (300, 3)))
    m2.distance(far, 1.0 - H, method="live")  # within the reach: capped, no exact index
    assert "dist" not in m2._cache


def test_bad_input_and_snapshots():
    m = live_map()
    m.integrate_frame(0, np.eye(4), np.random.default_rng(5).uniform(-1, 1, (50, 3)))
    with pytest.raises(MapError, match="NaN"):
        m.distance(np.array([[0.0, np.nan, 0.0]]), method="live")
    with pytest.raises(MapError, match="shape"):
        m.distance(np.zeros((4, 2)), method="live")
    with pytest.raises(MapError, match="max_distance"):
        m.distance(np.zeros((1, 3)), max_distance=-1.0, method="live")
    assert MapConfig(distance_method="live").distance_method == "live"
    m.distance(np.zeros((1, 3)), method="live")
    snap = m.snapshot()
    assert snap._live == {} and False in m._live
    np.testing.assert_array_equal(
        snap.distance(np.zeros((2, 3)), method="live")[0],
        m.distance(np.zeros((2, 3)), method="live")[0],
    )
    assert snap._live[False] is not m._live[False]


def test_over_the_memory_budget_the_live_path_is_exact():
    rng = np.random.default_rng(6)
    m = live_map(distance_field_max_bytes=1000)
    m.integrate_frame(0, np.eye(4), rng.uniform(-2, 2, (300, 3)))
    q = rng.uniform(-3, 3, (1000, 3))
    d_l = m.distance(q, 1.0, method="live")[0]
    d_e = m.distance(q, 1.0, method="exact")[0]
    assert not m._live[False].available
    np.testing.assert_array_equal(d_l, d_e)
