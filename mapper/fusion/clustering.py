"""DBSCAN clustering of each image's features in metric image-plane coordinates (paper IV-B).

The clustering is scikit-learn's DBSCAN, label for label (``tests/test_fusion_clustering.py``
checks it against :class:`sklearn.cluster.DBSCAN` on random and real frames), computed by a
compiled kernel specialised to what the features are: a thousand or so points in a plane,
with a radius of a few centimetres. Why not call scikit-learn: on 1300 features of a pier
frame its input validation, estimator set-up and generic ball tree took 7.7 ms, a third of
a whole frame's fusion, for what a grid of ``eps``-sized cells answers in a fraction of a
millisecond (each point's neighbours lie in its own and the eight adjacent cells).

scikit-learn's rules, kept exactly: a point is core when at least ``min_samples`` points
(itself included) lie within ``eps`` (Euclidean distance ``<= eps``); clusters are the
connected groups of core points, numbered in the order of their lowest-index core point; a
non-core point within ``eps`` of core points joins the lowest-numbered of their clusters
(scikit-learn's expansion visits the clusters in that order and labels a border point
once); the rest is noise, -1.
"""

from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def _pairs(sk, sx, sy, width, eps, out_a, out_b):
    """Pairs (a < b) of sorted-order points within ``eps`` into ``out_a``/``out_b`` while
    they fit; their number (which may exceed the buffers' length). The points are sorted
    by cell key, so each point's cells of the same and of the next row of cells are
    contiguous key ranges whose bounds only move forward: two pointers per row instead of
    a binary search per point and row (a mispredicted branch per step, most of the time
    at a thousand points)."""
    n = sk.shape[0]
    cap = out_a.shape[0]
    m = 0
    hi0 = 0
    lo1 = 0
    hi1 = 0
    for a in range(n):
        key = sk[a]
        # Same row of cells: keys key-1..key+1; those after a in sorted order have keys
        # >= key, so the range is a+1 .. (last key <= key+1).
        if hi0 < a + 1:
            hi0 = a + 1
        while hi0 < n and sk[hi0] <= key + 1:
            hi0 += 1
        # Next row: keys key+width-1 .. key+width+1, all after a.
        while lo1 < n and sk[lo1] < key + width - 1:
            lo1 += 1
        if hi1 < lo1:
            hi1 = lo1
        while hi1 < n and sk[hi1] <= key + width + 1:
            hi1 += 1
        m = _near(sx, sy, a, a + 1, hi0, eps, out_a, out_b, m, cap)
        m = _near(sx, sy, a, lo1, hi1, eps, out_a, out_b, m, cap)
    return m


@numba.njit(cache=True, nogil=True, inline="always")
def _near(sx, sy, a, lo, hi, eps, out_a, out_b, m, cap):
    xa, ya = sx[a], sy[a]
    for b in range(lo, hi):
        dx = sx[b] - xa
        dy = sy[b] - ya
        if math.sqrt(dx * dx + dy * dy) <= eps:
            if m < cap:
                out_a[m] = a
                out_b[m] = b
            m += 1
    return m


@numba.njit(cache=True, nogil=True)
def _find(parent, i):
    while parent[i] != i:
        parent[i] = parent[parent[i]]  # path halving keeps the trees flat
        i = parent[i]
    return i


@numba.njit(cache=True, nogil=True)
def _dbscan(sk, order, sx, sy, width, eps, min_samples):
    """Labels and cluster count of the points sorted by cell key ``sk`` (``order``: their
    original indices; ``sx``/``sy`` their coordinates in sorted order)."""
    n = sk.shape[0]
    # One pass into a buffer of a typical frame's size; a second only when it overflows.
    # (The buffer is not cleared, so room is free: at 16 pairs per point, 93 % of the BOP
    # mock-up's images overflowed it, at a median of 21, and paid for the search twice.)
    cap = 48 * n + 16
    pa = np.empty(cap, np.int64)
    pb = np.empty(cap, np.int64)
    m = _pairs(sk, sx, sy, width, eps, pa, pb)
    if m > cap:
        pa = np.empty(m, np.int64)
        pb = np.empty(m, np.int64)
        _pairs(sk, sx, sy, width, eps, pa, pb)
    # Back to the caller's indices: numbering and ties go by them.
    counts = np.ones(n, np.int64)  # each point is its own neighbour
    for t in range(m):
        pa[t] = order[pa[t]]
        pb[t] = order[pb[t]]
        counts[pa[t]] += 1
        counts[pb[t]] += 1
    core = counts >= min_samples
    parent = np.arange(n)
    for t in range(m):
        if core[pa[t]] and core[pb[t]]:
            r, q = _find(parent, pa[t]), _find(parent, pb[t])
            if r != q:
                parent[max(r, q)] = min(r, q)
    labels = np.full(n, -1, np.int64)
    root_label = np.full(n, -1, np.int64)
    k = 0
    for i in range(n):  # ascending index: clusters numbered by their lowest core point
        if core[i]:
            r = _find(parent, i)
            if root_label[r] < 0:
                root_label[r] = k
                k += 1
            labels[i] = root_label[r]
    border = np.full(n, -1, np.int64)
    for t in range(m):
        i, j = pa[t], pb[t]
        if core[i] != core[j]:  # a core point and a border point
            if core[i]:
                i, j = j, i
            if border[i] < 0 or labels[j] < border[i]:
                border[i] = labels[j]
    for i in range(n):
        if not core[i]:
            labels[i] = border[i]
    return labels, k


def cluster_features(xy: np.ndarray, eps: float, min_samples: int) -> np.ndarray:
    """DBSCAN labels (M,) int32 of (M, 2) points in metres; -1 = noise."""
    return _cluster(xy, eps, min_samples)[0]


def _cluster(xy: np.ndarray, eps: float, min_samples: int) -> tuple[np.ndarray, int]:
    xy = np.ascontiguousarray(xy, np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise ValueError(f"xy: expected (M, 2) metres, got shape {xy.shape}")
    if not (eps > 0 and math.isfinite(eps)):
        raise ValueError(f"eps: must be a positive finite radius in metres (got {eps!r})")
    if xy.shape[0] == 0:
        return np.zeros(0, np.int32), 0
    if not np.isfinite(xy).all():
        raise ValueError("xy: NaN or infinite coordinates; features must be finite")
    # Cells a little wider than eps: a pair whose rounded distance is eps must never sit
    # two cells apart (0.05 and -1e-27 do with cells of exactly eps). The sort is NumPy's:
    # numba's argsort takes seconds to compile.
    c = np.floor(xy * (1.0 / (eps * (1.0 + 1e-6)))).astype(np.int64)
    c -= c.min(axis=0) - 1
    width = int(c[:, 1].max()) + 2  # a spare column each side: neighbour keys never wrap
    key = c[:, 0] * width + c[:, 1]
    order = np.argsort(key, kind="stable")
    labels, k = _dbscan(
        key[order], order, xy[order, 0], xy[order, 1], width, float(eps), int(min_samples)
    )
    return labels.astype(np.int32), int(k)


def cluster_two_images(
    xy_h: np.ndarray, xy_v: np.ndarray, eps: float, min_samples: int
) -> tuple[np.ndarray, np.ndarray]:
    """DBSCAN of each image's features; label numbers distinct between the images (the
    vertical image's follow the horizontal's), as one DBSCAN of both images laid far
    apart in one plane numbers them."""
    lab_h, k_h = _cluster(xy_h, eps, min_samples)
    lab_v, _ = _cluster(xy_v, eps, min_samples)
    lab_v[lab_v >= 0] += k_h
    return lab_h, lab_v
