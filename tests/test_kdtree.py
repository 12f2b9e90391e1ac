"""The compiled nearest-centre KD-tree against brute force."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mapper.voxel import kdtree
from mapper.voxel.kdtree import CentreTree


def brute(points: np.ndarray, centres: np.ndarray, cap: float):
    d = np.sqrt(((points[:, None, :] - centres[None]) ** 2).sum(-1))
    return np.minimum(d.min(axis=1), cap)


def check(tree: CentreTree, points: np.ndarray, centres: np.ndarray, cap: float) -> None:
    dist, grad, nearest = tree.nearest(points, cap)
    want = brute(points, centres, cap)
    np.testing.assert_allclose(dist, want, rtol=0, atol=1e-5)
    found = np.isfinite(nearest).all(axis=1)
    # a centre is returned exactly when one lies within the cap, and it is a real centre
    assert (found == (brute(points, centres, np.inf) <= cap - 1e-5))[want < cap - 1e-5].all()
    np.testing.assert_allclose(np.linalg.norm(points[found] - nearest[found], axis=1), dist[found])
    assert np.isin(nearest[found].view("V24"), np.ascontiguousarray(centres).view("V24")).all()
    pos = found & (dist > 0)
    np.testing.assert_allclose(
        grad[pos], (points[pos] - nearest[pos]) / dist[pos, None], rtol=0, atol=1e-9
    )
    assert (grad[~found] == 0).all() and np.isnan(nearest[~found]).all()
    assert (dist[~found] == cap).all()


@settings(max_examples=40, deadline=None)
@given(
    n=st.integers(1, 300),
    m=st.integers(1, 60),
    res=st.sampled_from([0.05, 0.1, 0.5]),
    cap=st.floats(0.05, 3.0),
    leaf=st.sampled_from([1, 2, 8, 32]),
    seed=st.integers(0, 2**31 - 1),
)
def test_matches_brute_force_on_lattice_centres(n, m, res, cap, leaf, seed):
    """Lattice centres (with the ties a lattice brings), queries anywhere around them."""
    rng = np.random.default_rng(seed)
    keys = rng.integers(-8, 8, (n, 3))
    keys[:, 2] = rng.integers(-1, 2, n)  # a thin sheet, like terrain
    centres = (np.unique(keys, axis=0) + 0.5) * res
    points = rng.uniform(-10 * res, 10 * res, (m, 3))
    points[: m // 4] = centres[rng.integers(0, len(centres), m // 4)]  # exactly on a centre
    check(CentreTree(centres, leafsize=leaf), points, centres, cap)


def test_parallel_and_serial_paths_agree_and_order_does_not_matter():
    rng = np.random.default_rng(1)
    centres = (rng.integers(0, 60, (5000, 3)) + 0.5) * 0.1
    points = rng.uniform(-1, 7, (kdtree._PARALLEL_MIN + 500, 3))
    tree = CentreTree(centres)
    big = tree.nearest(points, 2.0)  # parallel
    small = [tree.nearest(points[i : i + 100], 2.0) for i in range(0, len(points), 100)]
    for a, b in zip(big, (np.concatenate(p) for p in zip(*small, strict=True)), strict=True):
        np.testing.assert_array_equal(a, b)
    order = rng.permutation(len(points))
    for a, b in zip(big, tree.nearest(points, 2.0, order), strict=True):
        np.testing.assert_array_equal(a, b)
    check(tree, points[:400], centres, 2.0)


@pytest.mark.parametrize(
    "centres",
    [
        np.array([[1.0, 2.0, 3.0]]),
        np.tile([[0.5, 0.5, 0.5]], (100, 1)),  # identical points: a leaf larger than leafsize
        np.c_[np.arange(500) * 0.1, np.zeros(500), np.zeros(500)],  # collinear
        np.c_[2.0 ** -np.arange(40), np.zeros(40), np.zeros(40)],  # ever closer: a deep tree
    ],
    ids=["one", "identical", "collinear", "geometric"],
)
def test_degenerate_sets(centres):
    rng = np.random.default_rng(2)
    points = np.r_[rng.uniform(-1, 2, (200, 3)), centres[:5]]
    check(CentreTree(centres, leafsize=4), points, centres, 1.5)


def test_bad_centres_are_refused():
    with pytest.raises(ValueError, match="centres"):
        CentreTree(np.zeros((0, 3)))
    with pytest.raises(ValueError, match="centres"):
        CentreTree(np.zeros((5, 2)))


def test_kernels_release_the_interpreter_lock():
    """The service builds trees and answers queries beside its gRPC threads."""
    for fn in (kdtree._build, kdtree._search_parallel, kdtree._search_serial):
        assert fn.targetoptions.get("nogil") is True


def test_node_arrays_grow_on_skewed_sets():
    """Midpoint splits of a geometric sequence peel off one centre at a time, so the tree
    needs more nodes than a balanced one (the build's first guess)."""
    centres = np.c_[2.0 ** -np.arange(100), np.zeros(100), np.zeros(100)]
    tree = CentreTree(centres, leafsize=32)
    assert len(tree._start) > 4 * (100 // 32) + 16
    points = np.random.default_rng(3).uniform(-0.5, 1.5, (300, 3))
    check(tree, points, centres, 2.0)


def test_concurrent_batches_from_many_threads():
    """gRPC handler threads may search one tree at once, large batches and single points."""
    from concurrent.futures import ThreadPoolExecutor

    rng = np.random.default_rng(4)
    centres = (rng.integers(0, 80, (20_000, 3)) + 0.5) * 0.1
    tree = CentreTree(centres)
    batches = [rng.uniform(-1, 9, (n, 3)) for n in (3000, 1, 5000, 7, 2500, 1, 4000, 3)]
    want = [tree.nearest(b, 1.0)[0] for b in batches]
    with ThreadPoolExecutor(8) as pool:
        got = list(pool.map(lambda b: tree.nearest(b, 1.0)[0], batches * 3))
    for a, b in zip(got, want * 3, strict=True):
        np.testing.assert_array_equal(a, b)
