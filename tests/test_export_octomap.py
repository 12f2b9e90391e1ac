"""OctoMap exports read back by octomap-python hold our occupied and free voxels, in the
same cells, and answer occupancy queries as the map does."""

from __future__ import annotations

import numpy as np
import pytest
from export_helpers import wall_map

from mapper.export import ExportError
from mapper.export.octomap_export import KEY_OFFSET, leaf_keys, write_octomap
from mapper.voxel import FREE, OCCUPIED, UNKNOWN, MapConfig, OccupancyMap
from mapper.voxel.queries import log_odds, states_of

octomap = pytest.importorskip("octomap")


@pytest.fixture(scope="module")
def m() -> OccupancyMap:
    return wall_map()


def _key_set(keys: np.ndarray) -> set[tuple[int, int, int]]:
    return {tuple(int(v) for v in k) for k in keys}


def _ours(m: OccupancyMap) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    keys, counts = m.known_voxels()
    st = states_of(counts, m.config)
    return keys, counts, st


def octomap_state(tree, point: np.ndarray) -> int:
    node = tree.search(np.asarray(point, dtype=np.float64))
    try:
        node.getOccupancy()
    except octomap.NullPointerException:
        return UNKNOWN
    return OCCUPIED if tree.isNodeOccupied(node) else FREE


@pytest.mark.parametrize("suffix", [".bt", ".ot"])
def test_leaves_read_back_are_our_voxels(m, tmp_path, suffix):
    path = tmp_path / f"map{suffix}"
    write_octomap(m, path)
    tree = (
        octomap.OcTree(str(path).encode())
        if suffix == ".bt"
        else octomap.OcTree.read(str(path).encode())
    )
    assert tree.getResolution() == pytest.approx(m.config.resolution)
    assert tree.getTreeDepth() == 16
    occ, free = leaf_keys(tree)
    keys, _, st = _ours(m)
    assert (st == OCCUPIED).sum() > 50 and (st == FREE).sum() > 50
    assert _key_set(occ) == _key_set(keys[st == OCCUPIED])
    assert _key_set(free) == _key_set(keys[st == FREE])
    assert len(occ) == (st == OCCUPIED).sum()  # no cell twice


def test_bt_answers_queries_like_the_map(m, tmp_path):
    path = tmp_path / "map.bt"
    write_octomap(m, path)
    tree = octomap.OcTree(str(path).encode())
    occ, free = m.occupied_points(), m.free_points()
    # unknown: cells of the map's bounding box that hold no evidence
    keys, _, _ = _ours(m)
    rng = np.random.default_rng(1)
    box = rng.uniform(keys.min(0) - 2, keys.max(0) + 3, (3000, 3)) * m.config.resolution
    unknown = box[m.occupancy(box) == UNKNOWN][:300]
    assert len(unknown) == 300
    for pts, expected in ((occ, OCCUPIED), (free, FREE), (unknown, UNKNOWN)):
        got = np.array([octomap_state(tree, p) for p in pts])
        assert (got == expected).all(), (expected, np.unique(got, return_counts=True))
        assert (m.occupancy(pts) == expected).all()


def test_ot_keeps_the_clamped_log_odds(m, tmp_path):
    path = tmp_path / "map.ot"
    write_octomap(m, path)
    tree = octomap.OcTree.read(str(path).encode())
    keys, counts, _ = _ours(m)
    expected = log_odds(counts, m.config)
    centres = (keys + 0.5) * m.config.resolution
    got = np.array([tree.search(c).getLogOdds() for c in centres])
    np.testing.assert_allclose(got, expected, atol=1e-6)
    assert len(np.unique(expected)) > 2  # more than the two clamping bounds


def test_key_convention_is_floor_plus_offset(m):
    from mapper.export.octomap_export import build_octree

    tree = build_octree(m)
    keys, _, _ = _ours(m)
    assert (keys < 0).any() and (keys >= 0).any()
    for k in keys[:: max(1, len(keys) // 50)]:
        ok = tree.coordToKey((k + 0.5) * m.config.resolution)
        assert [ok[0], ok[1], ok[2]] == list(k + KEY_OFFSET)


def test_a_map_beyond_octomaps_range_is_refused(tmp_path):
    far = OccupancyMap(MapConfig(resolution=0.1))
    far.insert_pointcloud(np.array([[3400.0, 0.0, 0.0]]), np.array([3399.0, 0.0, 0.0]))
    with pytest.raises(ExportError, match="format: .*beyond OctoMap"):
        write_octomap(far, tmp_path / "far.bt")
    assert not (tmp_path / "far.bt").exists()
    with pytest.raises(ExportError, match=r"out: .*\.bt or \.ot"):
        write_octomap(far, tmp_path / "far.octomap")
