"""Nearest voxel centre for batches of points: a KD-tree with tight node boxes, compiled
with numba and searched on all of the map's threads.

Why not a library KD-tree. Occupied voxel centres lie on a lattice, mostly on thin
surfaces: a leaf of 32 terrain centres straddles one or two lattice steps in height. A
query 2 m above the terrain must rule out every leaf whose bound comes closer than its
nearest centre. Bounds made of split planes (pykdtree, nanoflann) are looser than the
centres' own box, and their cost grew with the query's height (on a flat lattice sheet
it did not). Here every node keeps the tight box of its centres and is skipped when that
box is farther than the best centre so far. Measured by benchmarks/voxel_map.py (1.25 M
terrain centres at 0.10 m, 100 k queries up to 3.5 m above it, two cores, same run and
batches): 2.6 M answers/s against 1.2 M for pykdtree's search alone (2.2x; 1.5x for
queries within 1 m of the terrain). Beforehand, nanoflann (napf) matched pykdtree to
10 %, and Open3D's ``NearestNeighborSearch`` and scipy's ``cKDTree`` were slower.

Build: each node splits at the middle of its box's widest side (one partition pass;
0.2 s for 1.25 M centres), down to ``leafsize`` centres per leaf, children side by side.
Each split at least halves one side of a tight box, so on voxel centres (integer keys
within +-2^21) no branch is deeper than 3 x 22 levels. The search keeps float32
coordinates relative to the centres' mean; each answer is then recomputed in float64
from the chosen centre.
"""

from __future__ import annotations

import os
import threading
import types

from mapper.voxel.threads import THREADS


def _thread_count() -> int:
    """The map's thread count, lowered by ``OMP_NUM_THREADS`` (``mapper serve`` sets it
    for the serving process so one query never waits for a second thread)."""
    try:
        want = int(os.environ.get("OMP_NUM_THREADS", THREADS))
    except ValueError:
        want = THREADS
    return max(1, min(THREADS, want))


# libgomp (numba's OpenMP layer) reads this once, when it loads: its default wait policy
# spins idle workers after each parallel region (measured 2.2 ms of CPU burnt per
# single-point query with an earlier OpenMP KD-tree). A value set by the user wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
# (numba's threading layer priority is set in mapper/__init__.py, before numba loads)
_THREADS = _thread_count()  # read once, at import, as OpenMP does

import numba  # noqa: E402
import numpy as np  # noqa: E402

_PARALLEL_MIN = 2048  # queries; below this one thread answers (no fan-out)
# One parallel search at a time: numba's fallback thread pool ("workqueue", used where no
# OpenMP runtime is installed) aborts the process on concurrent launches, and two batches
# would only share the same cores anyway. Serial searches run concurrently.
_PARALLEL_LOCK = threading.Lock()
_CHUNK = 256  # queries per parallel work item


def run_parallel(kernel, *args):
    """``kernel(*args)`` (a ``parallel=True`` numba kernel) on the map's threads, one
    parallel kernel at a time (see ``_PARALLEL_LOCK``)."""
    with _PARALLEL_LOCK:
        numba.set_num_threads(min(_THREADS, numba.config.NUMBA_NUM_THREADS))
        return kernel(*args)


@numba.njit(cache=True, nogil=True, inline="always")
def _swap(pts, idx, i, j):
    idx[i], idx[j] = idx[j], idx[i]
    for d in range(3):
        pts[i, d], pts[j, d] = pts[j, d], pts[i, d]


@numba.njit(cache=True, nogil=True)
def _partition(pts, idx, ax, lo, hi, split):
    """Move rows ``lo:hi`` with coordinate ``ax`` below ``split`` before the others (one
    pass; rows move with their ``idx``); returns the first row of the upper part."""
    i, j = lo, hi - 1
    while True:
        while i <= j and pts[i, ax] < split:
            i += 1
        while i <= j and pts[j, ax] >= split:
            j -= 1
        if i >= j:
            return i
        _swap(pts, idx, i, j)


@numba.njit(cache=True, nogil=True)
def _nodes(size):
    """Room for ``size`` nodes: box lo, box hi, start, stop, first child, level."""
    return (
        np.empty((size, 3), np.float32),
        np.empty((size, 3), np.float32),
        np.empty(size, np.int64),
        np.empty(size, np.int64),
        np.full(size, -1, np.int64),
        np.zeros(size, np.int64),
    )


@numba.njit(cache=True, nogil=True)
def _grow(lo, hi, start, stop, child, level):
    """The node arrays with twice the room (numba arrays do not resize)."""
    n = len(start)
    lo2, hi2, start2, stop2, child2, level2 = _nodes(2 * n)
    lo2[:n], hi2[:n], start2[:n], stop2[:n] = lo, hi, start, stop
    child2[:n], level2[:n] = child, level
    return lo2, hi2, start2, stop2, child2, level2


@numba.njit(cache=True, nogil=True)
def _build(pts, leafsize):
    """Tree over ``pts`` (n, 3) float32, which it reorders into tree order: the original
    row of each, per node the tight box (lo, hi), the range [start, stop) of its rows and
    its first child (-1 for a leaf; the second child is ``first + 1``), and the depth.
    A node splits at the middle of its box's widest side, so both halves are non-empty;
    a node of identical points stays a leaf whatever its size."""
    n = pts.shape[0]
    idx = np.arange(n)
    lo, hi, start, stop, child, level = _nodes(4 * (n // leafsize) + 16)
    todo = np.empty(256, np.int64)
    start[0], stop[0] = 0, n
    n_nodes, n_todo, depth = 1, 1, 0
    todo[0] = 0
    while n_todo > 0:
        n_todo -= 1
        node = todo[n_todo]
        s, e = start[node], stop[node]
        for d in range(3):
            lo[node, d] = hi[node, d] = pts[s, d]
        for k in range(s + 1, e):
            for d in range(3):
                v = pts[k, d]
                lo[node, d] = min(lo[node, d], v)
                hi[node, d] = max(hi[node, d], v)
        depth = max(depth, level[node])
        ax = 0
        for d in range(1, 3):
            if hi[node, d] - lo[node, d] > hi[node, ax] - lo[node, ax]:
                ax = d
        split = np.float32(0.5) * (lo[node, ax] + hi[node, ax])
        if e - s <= leafsize or not lo[node, ax] < split:
            continue
        m = _partition(pts, idx, ax, s, e, split)
        if n_nodes + 2 > len(start):
            lo, hi, start, stop, child, level = _grow(lo, hi, start, stop, child, level)
        c = n_nodes
        n_nodes += 2
        child[node] = c
        start[c], stop[c] = s, m
        start[c + 1], stop[c + 1] = m, e
        level[c] = level[c + 1] = level[node] + 1
        if n_todo + 2 > len(todo):
            todo2 = np.empty(2 * len(todo), np.int64)
            todo2[: len(todo)] = todo
            todo = todo2
        todo[n_todo] = c
        todo[n_todo + 1] = c + 1
        n_todo += 2
    return idx, lo[:n_nodes], hi[:n_nodes], start[:n_nodes], stop[:n_nodes], child[:n_nodes], depth


def _search_impl(points, offset, order, tpts, centres, lo, hi, start, stop, child, depth, cap,
                 dist, grad, nearest):  # fmt: skip
    """Answer query rows ``order[j]`` (j in order, so neighbouring queries share nodes):
    float64 distance to the nearest centre, unit gradient away from it, and the centre;
    ``cap``, 0 and NaN where none lies within ``cap`` m."""
    m = order.shape[0]
    n_chunks = (m + _CHUNK - 1) // _CHUNK
    pad = cap * (1.0 + 1e-5) + 1e-6  # float32 rounding must not drop a centre within cap
    best0 = np.float32(pad * pad)
    for ch in numba.prange(n_chunks):
        todo = np.empty(2 * depth + 8, np.int64)
        bound = np.empty(2 * depth + 8, np.float32)
        for j in range(ch * _CHUNK, min(m, (ch + 1) * _CHUNK)):
            i = order[j]
            q0 = np.float32(points[i, 0] - offset[0])
            q1 = np.float32(points[i, 1] - offset[1])
            q2 = np.float32(points[i, 2] - offset[2])
            best = best0
            bi = -1
            todo[0] = 0
            bound[0] = 0.0
            n_todo = 1
            while n_todo > 0:
                n_todo -= 1
                if bound[n_todo] >= best:
                    continue
                node = todo[n_todo]
                c = child[node]
                if c < 0:
                    for k in range(start[node], stop[node]):
                        a = tpts[k, 0] - q0
                        b = tpts[k, 1] - q1
                        z = tpts[k, 2] - q2
                        d2 = a * a + b * b + z * z
                        if d2 < best:
                            best = d2
                            bi = k
                    continue
                dl = _box_d2(lo, hi, c, q0, q1, q2)
                dr = _box_d2(lo, hi, c + 1, q0, q1, q2)
                near, far, dn, df = c, c + 1, dl, dr
                if dr < dl:
                    near, far, dn, df = c + 1, c, dr, dl
                if df < best:  # pushed first, so searched after the nearer child
                    todo[n_todo] = far
                    bound[n_todo] = df
                    n_todo += 1
                if dn < best:
                    todo[n_todo] = near
                    bound[n_todo] = dn
                    n_todo += 1
            d = cap
            g0 = g1 = g2 = 0.0
            n0 = n1 = n2 = np.nan
            if bi >= 0:
                e0 = points[i, 0] - centres[bi, 0]
                e1 = points[i, 1] - centres[bi, 1]
                e2 = points[i, 2] - centres[bi, 2]
                r = np.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
                if r <= cap:
                    d = r
                    n0, n1, n2 = centres[bi, 0], centres[bi, 1], centres[bi, 2]
                    if r > 0:
                        g0, g1, g2 = e0 / r, e1 / r, e2 / r
            dist[i] = d
            grad[i, 0], grad[i, 1], grad[i, 2] = g0, g1, g2
            nearest[i, 0], nearest[i, 1], nearest[i, 2] = n0, n1, n2


@numba.njit(cache=True, nogil=True, inline="always")
def _box_d2(lo, hi, node, q0, q1, q2):
    """Squared distance from the query to the node's box (0 inside)."""
    d2 = np.float32(0.0)
    v = lo[node, 0] - q0
    if v < 0:
        v = q0 - hi[node, 0]
    if v > 0:
        d2 += v * v
    v = lo[node, 1] - q1
    if v < 0:
        v = q1 - hi[node, 1]
    if v > 0:
        d2 += v * v
    v = lo[node, 2] - q2
    if v < 0:
        v = q2 - hi[node, 2]
    if v > 0:
        d2 += v * v
    return d2


def _renamed(fn, name: str):
    """A copy of ``fn`` under another name: numba's on-disk cache keys compiled code by
    function name and signature but not by ``parallel``, so the serial and the parallel
    build of one function would load each other's code."""
    copy = types.FunctionType(fn.__code__, fn.__globals__, name, fn.__defaults__, fn.__closure__)
    copy.__qualname__ = name
    return copy


_search_parallel = numba.njit(parallel=True, cache=True, nogil=True)(
    _renamed(_search_impl, "_search_parallel")
)
_search_serial = numba.njit(cache=True, nogil=True)(_renamed(_search_impl, "_search_serial"))


class CentreTree:
    """KD-tree over voxel centres (M, 3) m, map frame; ``leafsize`` centres per leaf."""

    def __init__(self, centres: np.ndarray, leafsize: int = 32) -> None:
        centres = np.asarray(centres, np.float64)
        if centres.ndim != 2 or centres.shape[1] != 3 or len(centres) == 0:
            raise ValueError(f"centres: expected a non-empty (M, 3) array, got {centres.shape}")
        self.offset = centres.mean(axis=0)
        self._tpts = np.ascontiguousarray(centres - self.offset, np.float32)
        idx, self._lo, self._hi, self._start, self._stop, self._child, self._depth = _build(
            self._tpts, int(leafsize)
        )
        # In tree order, like ``_tpts``: a leaf's centres are contiguous in both.
        self.centres = np.ascontiguousarray(centres[idx])

    def nearest(
        self, points: np.ndarray, max_distance: float, order: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """For (N, 3) float64 map-frame points: distance (N,) m to the nearest centre, the
        unit gradient (N, 3) pointing away from it and the centre (N, 3); beyond
        ``max_distance`` the distance is ``max_distance``, the gradient 0 and the centre
        NaN. ``order`` (a permutation of the rows) is the order in which to search them."""
        n = len(points)
        points = np.ascontiguousarray(points, np.float64)
        order = np.arange(n) if order is None else np.ascontiguousarray(order, np.int64)
        dist = np.empty(n)
        grad = np.empty((n, 3))
        nearest = np.empty((n, 3))
        args = (
            points, self.offset, order, self._tpts, self.centres, self._lo, self._hi,
            self._start, self._stop, self._child, self._depth, float(max_distance),
            dist, grad, nearest,
        )  # fmt: skip
        # A large batch takes the parallel build even with one thread: it runs faster than
        # the serial one (10 000 queries on 1 200 centres: 2.7 against 4.1 ms on one
        # thread, 1.4 ms on two; measured on this project's 2-core machine).
        if n >= _PARALLEL_MIN:
            run_parallel(_search_parallel, *args)
        else:
            _search_serial(*args)
        return dist, grad, nearest


def warm_up() -> None:
    """Load (or, on a fresh install, compile: several seconds, holding the interpreter
    lock) the build and both searches now, e.g. before a server starts answering. (On a
    one-core machine only the serial search is used, and loaded.)"""
    rng = np.random.default_rng(0)
    tree = CentreTree(rng.uniform(0, 1, (64, 3)))
    tree.nearest(rng.uniform(0, 1, (4, 3)), 1.0)
    tree.nearest(rng.uniform(0, 1, (_PARALLEL_MIN, 3)), 1.0)
