"""Occupancy map: distances vs brute force, re-placement, persistence, mesh export."""

import numpy as np
import pytest

from mapper._open3d import o3d
from mapper.transforms import make_transform, rpy_to_matrix
from mapper.voxel import UNKNOWN, MapConfig, MapError, OccupancyMap, SonarFan
from mapper.voxel.persistence import _HEADER

RES = 0.1


def scene_map(seed=0, n_frames=3):
    """A map from a few sonar frames of a sloped seabed plus a post, at random poses."""
    rng = np.random.default_rng(seed)
    m = OccupancyMap(MapConfig(resolution=RES))
    frames = []
    bearings = np.linspace(-0.6, 0.6, 64)
    for i in range(n_frames):
        T = make_transform(rng.uniform(-0.5, 0.5, 3), rpy_to_matrix(0, 0.3, rng.uniform(-0.3, 0.3)))
        pts = np.c_[
            rng.uniform(2, 6, 4000), rng.uniform(-2, 2, 4000), rng.uniform(-1.5, -1.2, 4000)
        ]
        post = np.c_[np.full(500, 4.0), rng.uniform(-0.2, 0.2, 500), rng.uniform(-1.2, 0.5, 500)]
        pts = np.vstack([pts, post])
        fr = rng.uniform(2.0, 7.0, len(bearings))
        fr[::7] = np.inf
        fans = [
            SonarFan(np.eye(4), bearings, fr, np.deg2rad(20), 0.1, 8.0),
            SonarFan(
                make_transform(np.zeros(3), rpy_to_matrix(np.pi / 2, 0, 0)),
                bearings,
                fr[::-1].copy(),
                np.deg2rad(20),
                0.1,
                8.0,
            ),
        ]
        m.integrate_frame(i, T, pts, fans)
        frames.append((i, T, pts, fans))
    return m, frames


def canonical(m: OccupancyMap) -> dict:
    """Known voxels -> (hits, misses), independent of block allocation."""
    keys, counts, _ = m._store.export()
    known = counts.sum(axis=1) > 0  # (A, 512)
    b, v = np.nonzero(known)
    from mapper.voxel.store import _LOCAL

    vk = (keys[b] << 3) + _LOCAL[v]
    c = counts[b, :, v]
    return {tuple(k): tuple(x) for k, x in zip(vk.tolist(), c.tolist(), strict=True)}


def test_distance_matches_brute_force():
    m, _ = scene_map()
    occ = m.occupied_points()
    assert len(occ) > 100
    rng = np.random.default_rng(5)
    q = rng.uniform(occ.min(0) - 1, occ.max(0) + 1, (300, 3))
    q = np.vstack([q, [[50.0, 50, 50]]])
    dist, grad, nearest = m.distance(q, max_distance=2.0)
    d_all = np.linalg.norm(q[:, None, :] - occ[None], axis=2)
    bf = d_all.min(axis=1)
    capped = bf > 2.0
    np.testing.assert_allclose(dist[~capped], bf[~capped], atol=1e-5)
    assert (dist[capped] == 2.0).all() and (grad[capped] == 0).all()
    assert np.isnan(nearest[capped]).all()
    np.testing.assert_allclose(
        np.linalg.norm(q[~capped] - nearest[~capped], axis=1), bf[~capped], atol=1e-5
    )
    g = grad[~capped]
    np.testing.assert_allclose(np.linalg.norm(g, axis=1), 1.0, atol=1e-9)
    np.testing.assert_allclose(g, (q[~capped] - nearest[~capped]) / dist[~capped, None])
    # the gradient points away from the obstacle: stepping along it increases the distance
    # (except near equidistant ties, where the distance is 1-Lipschitz)
    step = m.distance(q[~capped] + 0.01 * g, max_distance=2.0)[0]
    assert (step >= dist[~capped] - 0.01 - 1e-9).all()
    assert np.mean(step > dist[~capped]) > 0.9


def test_distance_unknown_as_occupied_bound():
    m, _ = scene_map(n_frames=1)
    rng = np.random.default_rng(2)
    free = m.free_points()
    q = free[rng.choice(len(free), 200, replace=False)] + rng.uniform(-0.04, 0.04, (200, 3))
    d_occ = m.distance(q, 1.0)[0]
    d_unk, _, _ = m.distance(q, 1.0, unknown_as_occupied=True)
    assert (d_unk <= d_occ + 1e-9).all()
    # brute force nearest unknown voxel centre on a dense grid around the queries
    lo, hi = q.min(0) - 1.2, q.max(0) + 1.2
    grid, origin, res = m.occupancy_grid(lo, hi)
    idx = np.argwhere(grid == UNKNOWN)
    cent = origin + (idx + 0.5) * res
    occ = m.occupied_points()
    obst = np.vstack([cent, occ])
    from scipy.spatial import cKDTree

    bf = np.minimum(cKDTree(obst).query(q)[0], 1.0)
    assert (d_unk >= bf - 1e-5).all()
    assert (d_unk <= bf + np.sqrt(3) / 2 * RES + 1e-9).all()
    inside_unknown = m.distance(np.array([[100.0, 0, 0]]), 1.0, unknown_as_occupied=True)[0]
    assert inside_unknown[0] == 0.0


def test_replacing_a_moved_frame_equals_integrating_from_scratch():
    m, frames = scene_map(seed=1, n_frames=4)
    T_new = make_transform(np.array([0.7, -0.4, 0.2]), rpy_to_matrix(0.05, 0.25, 0.4))
    assert m.move_frames({2: T_new}) == 1
    fresh = OccupancyMap(MapConfig(resolution=RES))
    for i, T, pts, fans in frames:
        fresh.integrate_frame(i, T_new if i == 2 else T, pts, fans)
    assert canonical(m) == canonical(fresh)
    np.testing.assert_array_equal(
        np.sort(m.occupied_points(), axis=0), np.sort(fresh.occupied_points(), axis=0)
    )
    # removing a frame equals never integrating it
    m.remove_frame(1)
    fresh2 = OccupancyMap(MapConfig(resolution=RES))
    for i, T, pts, fans in frames:
        if i != 1:
            fresh2.integrate_frame(i, T_new if i == 2 else T, pts, fans)
    assert canonical(m) == canonical(fresh2)
    assert m.frame_ids() == [0, 2, 3]
    with pytest.raises(MapError, match="frame_id"):
        m.remove_frame(1)


def test_many_moves_leave_no_clamping_artefacts():
    m, frames = scene_map(seed=2, n_frames=3)
    ref = canonical(m)
    rng = np.random.default_rng(0)
    for _ in range(3):
        m.move_frames({i: make_transform(rng.normal(0, 0.3, 3), np.eye(3)) for i, *_ in frames})
    m.move_frames({i: T for i, T, *_ in frames})
    assert canonical(m) == ref


def test_save_load_identical(tmp_path):
    m, frames = scene_map()
    m.insert_pointcloud(np.array([[1.0, 2.0, 3.0]]), np.zeros(3))
    path = tmp_path / "map.vox"
    m.save(path)
    m2 = OccupancyMap.load(path)
    assert canonical(m2) == canonical(m)
    assert m2.version == m.version and m2.config == m.config
    assert m2.stats()["occupied"] == m.stats()["occupied"]
    assert m2.frame_ids() == m.frame_ids()
    # the loaded map can still re-place its frames exactly
    T = make_transform(np.array([0.3, 0.1, 0.0]), np.eye(3))
    m.move_frames({1: T})
    m2.move_frames({1: T})
    assert canonical(m2) == canonical(m)
    assert not list(tmp_path.glob(".*.tmp"))


def test_corrupt_truncated_and_foreign_files_detected(tmp_path):
    m, _ = scene_map(n_frames=1)
    path = tmp_path / "map.vox"
    m.save(path)
    data = bytearray(path.read_bytes())
    bad = tmp_path / "bad.vox"
    for offset in (_HEADER.size + 10, len(data) // 2, len(data) - 1):
        d = bytearray(data)
        d[offset] ^= 0x01
        bad.write_bytes(bytes(d))
        with pytest.raises(MapError, match="checksum"):
            OccupancyMap.load(bad)
    bad.write_bytes(bytes(data[: len(data) - 100]))
    with pytest.raises(MapError, match="truncated"):
        OccupancyMap.load(bad)
    bad.write_bytes(bytes(data[:20]))
    with pytest.raises(MapError, match="truncated"):
        OccupancyMap.load(bad)
    d = bytearray(data)
    d[8] = 99  # format version field
    bad.write_bytes(bytes(d))
    with pytest.raises(MapError, match="version 99"):
        OccupancyMap.load(bad)
    bad.write_bytes(b"PLY\n" + bytes(data[4:]))
    with pytest.raises(MapError, match="magic"):
        OccupancyMap.load(bad)
    with pytest.raises(MapError, match="cannot read"):
        OccupancyMap.load(tmp_path / "missing.vox")


@pytest.mark.parametrize("suffix", [".ply", ".obj", ".stl"])
def test_mesh_export_reads_back(tmp_path, suffix):
    m, _ = scene_map(n_frames=1)
    path = tmp_path / f"mesh{suffix}"
    m.export_mesh(path)
    mesh = o3d.io.read_triangle_mesh(str(path))
    assert len(mesh.triangles) > 100
    v = np.asarray(mesh.vertices)
    occ = m.occupied_points()
    assert (v.min(0) > occ.min(0) - RES).all() and (v.max(0) < occ.max(0) + RES).all()


def test_mesh_colour_and_points_export(tmp_path):
    m, _ = scene_map(n_frames=1)
    mesh = m.extract_mesh(color_by_height=True)
    assert mesh.has_vertex_colors() and len(mesh.triangles) > 0
    for suffix in (".ply", ".pcd"):
        m.export_points(tmp_path / f"pts{suffix}")
        pc = o3d.io.read_point_cloud(str(tmp_path / f"pts{suffix}"))
        assert len(pc.points) == m.stats()["occupied"]
    with pytest.raises(MapError, match="format"):
        m.export_mesh(tmp_path / "mesh.xyz")
    with pytest.raises(MapError, match="no occupied"):
        OccupancyMap().export_mesh(tmp_path / "empty.ply")


def test_export_apply_changes_keeps_a_replica_identical():
    m, frames = scene_map(n_frames=2)
    replica = OccupancyMap(MapConfig(resolution=RES))
    replica.apply_changes(m.export_changes(0))
    assert canonical(replica) == canonical(m) and replica.version == m.version
    v = m.version
    m.move_frames({0: make_transform(np.array([0.4, 0.0, 0.0]), np.eye(3))})
    m.clear_sphere(np.array([4.0, 0.0, -1.0]), 0.5)
    ch = m.export_changes(v)
    assert 0 < len(ch["keys"]) < m.stats()["blocks"] + 1
    replica.apply_changes(ch)
    assert canonical(replica) == canonical(m)
    np.testing.assert_array_equal(replica.occupied_points(), m.occupied_points())
    m.reset()
    m.integrate_frame(9, *frames[0][1:])
    replica.apply_changes(m.export_changes(0))
    assert canonical(replica) == canonical(m)
    with pytest.raises(MapError, match="changes"):
        replica.apply_changes({"keys": np.zeros((1, 3))})


def test_moving_most_frames_takes_the_bulk_path_with_the_same_counts():
    m, frames = scene_map(seed=5, n_frames=4)
    version = m.version
    rng = np.random.default_rng(3)
    new = {i: make_transform(rng.normal(0, 0.4, 3), rpy_to_matrix(0, 0.3, 0.1)) for i in (0, 1, 3)}
    assert m.move_frames(new) == 3
    fresh = OccupancyMap(MapConfig(resolution=RES))
    for i, T, pts, fans in frames:
        fresh.integrate_frame(i, new.get(i, T), pts, fans)
    assert canonical(m) == canonical(fresh)
    # every block the old poses touched is reported as changed (replicas see it vanish)
    centres, states = m.changed_since(version)
    assert len(centres) >= len(canonical(fresh))
    # with evidence from outside the frames, the per-frame path keeps that evidence
    m.insert_pointcloud(np.array([[9.0, 9.0, 0.0]]), np.array([8.0, 9.0, 0.0]))
    before = m.occupancy(np.array([[9.0, 9.0, 0.0]]))
    m.move_frames({i: T for i, T, *_ in frames})
    assert (m.occupancy(np.array([[9.0, 9.0, 0.0]])) == before).all()


def test_parallel_rebuild_equals_integrating_every_frame_at_its_new_pose():
    """Moving most frames rebuilds from all of them; summed in worker processes the counts
    are the same integers as adding every frame at its new pose in one process."""
    m, frames = scene_map(seed=5, n_frames=132)  # enough for two processes to be used
    rng = np.random.default_rng(1)
    new = {
        i: make_transform(T[:3, 3] + rng.normal(0, 0.2, 3), T[:3, :3])
        for i, T, *_ in frames[::3] + frames[1::3]  # two thirds move
    }
    serial = m.snapshot()
    assert m.move_frames(new, processes=2) == len(new)
    assert serial.move_frames(new, processes=1) == len(new)
    fresh = OccupancyMap(MapConfig(resolution=RES))
    for i, T, pts, fans in frames:
        fresh.integrate_frame(i, new.get(i, T), pts, fans)
    ref = canonical(fresh)
    assert len(ref) > 1000
    assert canonical(m) == ref
    assert canonical(serial) == ref
    for i, T, *_ in frames:
        np.testing.assert_array_equal(m.frame_pose(i), new.get(i, T))


def test_summed_contributions_of_a_worker_equal_adding_the_frames():
    """What a rebuild worker sends back, added to an empty map, is that map's evidence."""
    from mapper.voxel.frames import FrameRecord, summed_contributions

    m, frames = scene_map(seed=6, n_frames=5)
    records = [FrameRecord(i, T, pts, tuple(fans)) for i, T, pts, fans in frames]
    keys, counts = summed_contributions(
        records, m.config.resolution, m.config.margin, m.config.veto_depth
    )
    assert keys.shape == (len(counts), 3) and counts.shape[1:] == (2, 512)
    empty = OccupancyMap(MapConfig(resolution=RES))
    empty._store.add_counts(keys, counts, 1)
    assert canonical(empty) == canonical(m)


@pytest.mark.parametrize("processes, early_pool", [(1, False), (2, False), (2, True)])
def test_integrate_frames_equals_integrating_one_by_one(processes, early_pool, monkeypatch):
    """The bulk call gives the same integer counts as integrate_frame on each frame, in this
    process or summed in a worker process (the rebuild's path), also on the workers of a
    pool started beforehand (``rebuild_pool``), which stays usable."""
    import mapper.voxel.occupancy_map as om
    from mapper.voxel.rebuild_pool import rebuild_pool

    one_by_one, frames = scene_map(seed=7, n_frames=6)
    # a frame with non-finite rows: dropped and counted in both
    i, T, pts, fans = frames[2]
    bad = np.vstack([pts, [[np.nan, 0.0, 0.0], [np.inf, 1.0, 1.0]]])
    frames[2] = (i, T, bad, fans)
    one_by_one.integrate_frame(i, T, bad, fans)
    # a few frames are enough to start a worker (the threshold guards a rebuild's cost)
    monkeypatch.setattr(om, "_MIN_FRAMES_PER_PROCESS", 2)
    calls = []
    real = OccupancyMap._add_in_processes
    monkeypatch.setattr(
        OccupancyMap,
        "_add_in_processes",
        lambda self, recs, n, pool=None: (calls.append(len(recs)), real(self, recs, n, pool))[1],
    )
    bulk = OccupancyMap(MapConfig(resolution=RES))
    version = bulk.version
    pool = rebuild_pool(processes) if early_pool else None
    try:
        n = bulk.integrate_frames(
            {i: (T, p, f) for i, T, p, f in frames}, processes=processes, pool=pool
        )
        if pool is not None:  # not shut down by the map: the caller's to close
            assert pool.submit(int, "7").result(timeout=60) == 7
    finally:
        if pool is not None:
            pool.shutdown()
    assert n == len(frames)
    assert calls == ([len(frames)] if processes > 1 else [])
    ref = canonical(one_by_one)
    assert len(ref) > 1000
    assert canonical(bulk) == ref
    assert bulk.version > version
    assert bulk.frame_ids() == one_by_one.frame_ids()
    for i, T, *_ in frames:
        np.testing.assert_array_equal(bulk.frame_pose(i), T)
    assert bulk.stats()["dropped_points"] == one_by_one.stats()["dropped_points"] == 2
    for which in ("occupied_points", "free_points"):  # in block order, which may differ
        got, want = getattr(bulk, which)(), getattr(one_by_one, which)()
        assert len(want) > 100
        np.testing.assert_array_equal(np.unique(got, axis=0), np.unique(want, axis=0))
    # frames re-placed later behave as if integrated one by one
    T_new = make_transform(np.array([0.3, 0.1, 0.0]), rpy_to_matrix(0, 0.3, 0.2))
    bulk.move_frames({0: T_new})
    one_by_one.move_frames({0: T_new})
    assert canonical(bulk) == canonical(one_by_one)


def test_integrate_frames_replaces_existing_ids_and_checks_every_frame_first():
    m, frames = scene_map(seed=8, n_frames=3)
    rng = np.random.default_rng(2)
    T_new = make_transform(rng.normal(0, 0.3, 3), rpy_to_matrix(0, 0.3, 0.1))
    _, _, pts, fans = frames[1]
    assert m.integrate_frames({1: (T_new, pts, fans)}) == 1
    fresh = OccupancyMap(MapConfig(resolution=RES))
    for i, T, p, f in frames:
        fresh.integrate_frame(i, T_new if i == 1 else T, p, f)
    assert canonical(m) == canonical(fresh)
    assert m.integrate_frames({}) == 0

    ok = (np.eye(4), pts, fans)
    before, version = canonical(m), m.version
    for bad, name in [
        ({5: ok, 6: (np.eye(3), pts, fans)}, "T_map_body"),
        ({5: ok, 6: (np.eye(4), pts.tolist(), fans)}, "points_body"),
        ({5: ok, 6: (np.eye(4), pts, [object()])}, "fans[0]"),
        ({5: ok, "a": ok}, "frame_id"),
        ({5: ok, 6: (np.eye(4), pts + 1e9, fans)}, "points_body"),
        ({5: ok, 6: (np.eye(4), pts)}, "frames[6]"),
        ([ok], "frames"),
    ]:
        with pytest.raises(MapError) as e:
            m.integrate_frames(bad)
        assert name in str(e.value)
        # the message is integrate_frame's, where it has one
        if name not in ("frames", "frames[6]"):
            fid, (T, p, f) = list(bad.items())[-1]
            with pytest.raises(MapError) as single:
                OccupancyMap(MapConfig(resolution=RES)).integrate_frame(fid, T, p, f)
            assert str(e.value) == str(single.value)
        # nothing was added, not even the good frame before the bad one
        assert canonical(m) == before and m.version == version and 5 not in m.frame_ids()


def test_rebuild_pool_workers_start_at_once_and_load_the_carving_kernels():
    from mapper.voxel.rebuild_pool import rebuild_pool, warm_up

    assert rebuild_pool(1) is None  # the caller alone carves: no worker to start
    assert warm_up() > 0
    pool = rebuild_pool(2)
    try:
        # started by rebuild_pool itself, before any rebuild asks for it
        assert len(pool._processes) == 1
        assert pool.submit(warm_up).result(timeout=120) > 0
    finally:
        pool.shutdown()
