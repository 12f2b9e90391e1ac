"""An incrementally maintained Euclidean distance field over a changing set of obstacle voxels.

The static field (:mod:`mapper.voxel.esdf`) is rebuilt per map version; this one is kept
current by applying only what changed, in the manner of Voxblox and FIESTA: every voxel
within reach of an obstacle stores the integer vector (3 x int8, voxel units) to the centre
of an obstacle voxel (its nearest, up to the bound below), and a change of the obstacle set
moves two wavefronts:

* RAISE (obstacles removed): every voxel whose stored obstacle is gone is reset to "none".
  They all lie within the internal reach ``Ri`` of a removed obstacle, so the blocks within
  ``Ri`` of the changed blocks are scanned, and no chain of parent pointers is trusted
  (an entry whose neighbours have since found nearer obstacles is still found). The valid
  voxels bordering the reset ones seed the lower wave.
* LOWER (obstacles inserted, and the seeds above): a FIFO wave over the 26-neighbourhood
  offers each voxel its neighbour's obstacle and keeps it when it is nearer (integer squared
  distances, so no ties are broken by rounding) and within ``Ri``.

The cost follows the change: the raise scans the blocks within ``Ri`` of the blocks that lost
obstacles (skipping those whose stored distances, bounded per block as the waves write them,
cannot reach that far), the lower wave visits the voxels whose obstacle changes and their
neighbours. Measured (benchmarks/voxel_map.py, 1.25 M-voxel seabed, 5 m reach at 0.10 m, a
sonar frame pair per update: ~190 blocks, ~320 obstacle voxels in and ~100 out): 49 ms median,
76 ms p95.

A rebuild (the first version, a reset, most blocks rewritten) runs the exact transform
instead of a wave: three 1-D passes in place (nearest obstacle along x, then the lower
envelopes of Felzenszwalb & Huttenlocher along y and z), 4 s against 38 s for the wave on a
1.25 M-voxel seabed; its state is a converged wave's (every voxel holds its nearest).

Storage: one dense grid of int32 (three int8 offsets and a flag byte: obstacle, queued) over
the obstacle voxels' key box padded by ``Ri + 1`` voxels and one block, block-aligned (0.92
GB for that seabed); it grows (with slack) when obstacles appear near its edge and is not
kept above ``max_bytes`` (queries then take the exact path). The grid holds the obstacle set itself (the
flag), so a block's previous obstacles are read from it when the block changes.

Error bound (proved for the converged wave, which every update reaches). Write ``d(c)`` for
the stored distance of a voxel centre c, ``d*(c)`` for the true one (voxel units) and
``C26 = sqrt(9 - 2 sqrt 2 - 2 sqrt 6) = 1.1281``, the largest ratio of the 26-neighbour
chamfer length (steps 1, sqrt 2, sqrt 3) to the Euclidean length. After a wave every pair
of neighbours (w, u) satisfies ``d(w) <= |w - n(u)|`` whenever ``|w - n(u)| <= Ri``
(a voxel whose obstacle changed was queued and offered to its neighbours). Along a shortest
26-path from c's nearest obstacle to c each step then adds at most its own length, so
``d(c) <= C26 d*(c)`` and c holds an obstacle whenever ``d*(c) <= Ri / C26``, which is at
least ``R``, the reach that is reported (``Ri = ceil(C26 R)``). Every stored obstacle is a current one (removals are found by the scan).
A query at p answers the exact distance to the best obstacle stored at the 8 voxel centres
around p (its dual cell, as :mod:`mapper.voxel.esdf`): never below the true distance, and
with c p's own voxel centre (|p - c| <= h = sqrt(3)/2 voxel)
``d(p) <= h + d(c) <= d*(p) + (C26 - 1) d*(c) + 2 h``. Where the wave found c's true nearest
obstacle, this is the static field's ``d*(p) + sqrt(3) voxel``. A propagated field can miss
it, rarely, as any vector propagation does (Danielsson 1980); a rebuild never does. That
tighter bound is what the tests check against brute force after random insertions and
removals (and they find >= 99.9 % of the stored entries exact); the benchmark measured the
answers 99.5 % exact, at most 0.02 m off at 0.10 m voxels.

Points whose own voxel holds no obstacle (or lie outside the grid) are at least
``R - h`` from every obstacle: capped when ``max_distance`` does not exceed that, otherwise
answered by the caller's exact fallback.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numba
import numpy as np

# kdtree sets the OpenMP environment (read when the first parallel kernel runs) and owns
# the lock that keeps parallel searches one at a time; the live queries share both.
from mapper.voxel import kdtree as _kd
from mapper.voxel.store import BLOCK, BLOCK_OFFSETS

C26 = math.sqrt(9.0 - 2.0 * math.sqrt(2.0) - 2.0 * math.sqrt(6.0))
"""Largest ratio of the 26-neighbour chamfer length to the Euclidean length (3D)."""
_SENTINEL = -128
_OBSTACLE = 1  # flag byte bits
_QUEUED = 2
_MAX_INTERNAL = 127  # int8 offsets
_AHEAD = 4  # rows a query reads ahead
MAX_REACH_VOXELS = int(_MAX_INTERNAL / C26)
"""Largest reach (voxels) whose internal reach ``ceil(C26 R)`` fits the int8 offsets."""
_NB = np.array(
    [
        (a, b, c)
        for a in (-1, 0, 1)
        for b in (-1, 0, 1)
        for c in (-1, 0, 1)
        if (a, b, c) != (0, 0, 0)
    ],
    np.int64,
)

ExactFallback = Callable[[np.ndarray, float], tuple[np.ndarray, np.ndarray, np.ndarray]]


@numba.njit(cache=True, nogil=True)
def _lower(F, shape, bmax, seeds, r2max, nbd, nbs):
    """FIFO wave from ``seeds`` (flat voxel indices, already flagged queued) over the
    26-neighbourhood of the (N, 4) int8 grid ``F`` of ``shape``; ``nbd`` (26, 3) neighbour
    steps, ``nbs`` (26,) the same as flat offsets; ``bmax`` (blocks) is raised to bound the
    squared distances stored in each block. Returns (voxels popped, entries lowered).
    (Feeding the seeds in spatial chunks, each wave run out before the next, was measured
    slower: later waves redo what earlier ones lowered.)
    No bounds checks: an entry within ``Ri`` of an obstacle is at least one voxel inside
    the grid (the grid pads every obstacle by ``Ri + 1``)."""
    cap = 1 << 16
    while cap < 2 * len(seeds):
        cap *= 2
    q = np.empty(cap, np.int64)
    q[: len(seeds)] = seeds
    head, tail = 0, len(seeds)
    pops = 0
    lowered = 0
    ny, nz = shape[1], shape[2]
    while head < tail:
        u = q[head & (cap - 1)]
        head += 1
        pops += 1
        F[u, 3] = F[u, 3] & ~_QUEUED
        ox = np.int64(F[u, 0])
        if ox == _SENTINEL:
            continue
        oy = np.int64(F[u, 1])
        oz = np.int64(F[u, 2])
        ux = u // (ny * nz)
        uy = (u // nz) % ny
        uz = u % nz
        for k in range(26):
            cx = ox - nbd[k, 0]
            cy = oy - nbd[k, 1]
            cz = oz - nbd[k, 2]
            d2 = cx * cx + cy * cy + cz * cz
            if d2 > r2max:
                continue
            w = u + nbs[k]
            wx = np.int64(F[w, 0])
            if wx != _SENTINEL:
                wy = np.int64(F[w, 1])
                wz = np.int64(F[w, 2])
                if d2 >= wx * wx + wy * wy + wz * wz:
                    continue
            F[w, 0] = cx
            F[w, 1] = cy
            F[w, 2] = cz
            lowered += 1
            bx = (ux + nbd[k, 0]) >> 3
            by = (uy + nbd[k, 1]) >> 3
            bz = (uz + nbd[k, 2]) >> 3
            if bmax[bx, by, bz] < d2:
                bmax[bx, by, bz] = d2
            f = F[w, 3]
            if (f & _QUEUED) == 0:
                F[w, 3] = f | _QUEUED
                if tail - head == cap:  # full: double the ring, oldest first
                    q2 = np.empty(2 * cap, np.int64)
                    for i in range(tail - head):
                        q2[i] = q[(head + i) & (cap - 1)]
                    tail -= head
                    head = 0
                    cap *= 2
                    q = q2
                q[tail & (cap - 1)] = w
                tail += 1
    return pops, lowered


@numba.njit(cache=True, nogil=True, inline="always")
def _append(buf, n, v):
    """``buf`` with ``v`` at index ``n``, doubled first when full (a growable int64 list)."""
    if n == len(buf):
        grown = np.empty(2 * len(buf), np.int64)
        grown[:n] = buf
        buf = grown
    buf[n] = v
    return buf


@numba.njit(cache=True, nogil=True)
def _raise(F, shape, rblocks, boffs, bgap2, bmax, mark, nbs):
    """Reset every entry of the blocks within reach of the grid blocks ``rblocks`` (R, 3)
    (block offsets ``boffs`` (K, 3), ``bgap2`` (K,) a lower bound on the squared distance
    between voxels of blocks that far apart) whose obstacle no longer carries the obstacle
    flag. A block is scanned only if ``bmax`` (its stored squared distances' bound) reaches
    that gap. ``mark`` is a zeroed uint8 grid of blocks (left zeroed). Returns (blocks
    scanned, entries reset, seeds: valid unqueued neighbours of reset entries, now flagged
    queued)."""
    nx, ny, nz = shape[0], shape[1], shape[2]
    gx, gy, gz = nx // 8, ny // 8, nz // 8
    for r in range(len(rblocks)):
        mark[rblocks[r, 0], rblocks[r, 1], rblocks[r, 2]] |= 2  # lost obstacles
    todo = np.empty((len(rblocks) * len(boffs), 3), np.int64)
    n_todo = 0
    for r in range(len(rblocks)):
        for k in range(len(boffs)):
            bx = rblocks[r, 0] + boffs[k, 0]
            by = rblocks[r, 1] + boffs[k, 1]
            bz = rblocks[r, 2] + boffs[k, 2]
            if bx < 0 or by < 0 or bz < 0 or bx >= gx or by >= gy or bz >= gz:
                continue
            if bmax[bx, by, bz] < bgap2[k]:
                continue
            if (mark[bx, by, bz] & 1) == 0:
                mark[bx, by, bz] |= 1
                todo[n_todo, 0], todo[n_todo, 1], todo[n_todo, 2] = bx, by, bz
                n_todo += 1
    reset = np.empty(1024, np.int64)
    n_reset = 0
    syz = ny * nz
    # in memory order: the blocks of one (x, y) column are scanned row by row, so that
    # each row's runs are contiguous (the scan is bound by memory, not arithmetic)
    todo = todo[:n_todo]
    todo = todo[np.argsort((todo[:, 0] * gy + todo[:, 1]) * gz + todo[:, 2])]
    t0 = 0
    while t0 < n_todo:
        t1 = t0
        while t1 < n_todo and todo[t1, 0] == todo[t0, 0] and todo[t1, 1] == todo[t0, 1]:
            t1 += 1
        bx, by = todo[t0, 0], todo[t0, 1]
        for x in range(8 * bx, 8 * bx + 8):
            for y in range(8 * by, 8 * by + 8):
                row = x * syz + y * nz
                for t in range(t0, t1):
                    zb = 8 * todo[t, 2]
                    for z in range(zb, zb + 8):
                        v = row + z
                        ox = np.int64(F[v, 0])
                        if ox == _SENTINEL:
                            continue
                        oy = np.int64(F[v, 1])
                        oz = np.int64(F[v, 2])
                        # the block table is small and cached: only entries pointing into a
                        # block that lost obstacles read their obstacle's flag
                        if (mark[(x + ox) >> 3, (y + oy) >> 3, (z + oz) >> 3] & 2) == 0:
                            continue
                        if F[v + ox * syz + oy * nz + oz, 3] & _OBSTACLE:
                            continue
                        F[v, 0] = _SENTINEL
                        F[v, 1] = 0
                        F[v, 2] = 0
                        reset = _append(reset, n_reset, v)
                        n_reset += 1
        t0 = t1
    for t in range(n_todo):
        mark[todo[t, 0], todo[t, 1], todo[t, 2]] = 0
    for r in range(len(rblocks)):
        mark[rblocks[r, 0], rblocks[r, 1], rblocks[r, 2]] = 0
    seeds = np.empty(1024, np.int64)
    n_seeds = 0
    for i in range(n_reset):
        v = reset[i]
        for k in range(26):
            w = v + nbs[k]
            if F[w, 0] == _SENTINEL or (F[w, 3] & _QUEUED):
                continue
            F[w, 3] = F[w, 3] | _QUEUED
            seeds = _append(seeds, n_seeds, w)
            n_seeds += 1
    return n_todo, n_reset, seeds[:n_seeds]


@numba.njit(cache=True, nogil=True, inline="always")
def _envelope(f, n, v, zb, best):
    """Felzenszwalb & Huttenlocher's lower envelope: ``best[q]`` = the sample ``p`` that
    minimises ``(q - p)^2 + f[p]`` over the finite ``f[:n]`` (-1 if none is finite)."""
    k = -1
    for q in range(n):
        if f[q] < 0:
            continue
        if k < 0:
            k = 0
            v[0] = q
            zb[0] = -np.inf
            zb[1] = np.inf
            continue
        while True:  # zb[0] = -inf ends this at k = 0 at the latest
            p = v[k]
            sx = ((f[q] + q * q) - (f[p] + p * p)) / (2.0 * (q - p))
            if sx > zb[k]:
                break
            k -= 1
        k += 1
        v[k] = q
        zb[k] = sx
        zb[k + 1] = np.inf
    if k < 0:
        for q in range(n):
            best[q] = -1
        return
    k = 0
    for q in range(n):
        while zb[k + 1] < q:
            k += 1
        best[q] = v[k]


@numba.njit(parallel=True, cache=True, nogil=True)
def _exact_field(F, shape, bmax, r2max):
    """The exact field from the obstacle flags alone, by three 1-D passes (x: nearest
    obstacle of each row, y and z: lower envelopes of the previous pass's squared
    distances), in place; entries beyond ``r2max`` get the sentinel. Also sets ``bmax``."""
    nx, ny, nz = shape[0], shape[1], shape[2]
    syz = ny * nz
    big = 1 << 20
    for y in numba.prange(ny):  # x: forward then backward sweep, nearest obstacle
        last = np.empty(nz, np.int64)
        last[:] = -big
        for x in range(nx):
            row = x * syz + y * nz
            for z in range(nz):
                if F[row + z, 3] & _OBSTACLE:
                    last[z] = x
                d = x - last[z]
                F[row + z, 0] = _SENTINEL if d * d > r2max else -d
        last[:] = 2 * big
        for x in range(nx - 1, -1, -1):
            row = x * syz + y * nz
            for z in range(nz):
                if F[row + z, 3] & _OBSTACLE:
                    last[z] = x
                d = last[z] - x
                if d * d <= r2max:
                    cur = np.int64(F[row + z, 0])
                    if cur == _SENTINEL or d < -cur:
                        F[row + z, 0] = d
    for x in numba.prange(nx):  # y: envelope of dx^2 along each (x, z) column
        f = np.empty(ny, np.float64)
        v = np.empty(ny, np.int64)
        zb = np.empty(ny + 1, np.float64)
        best = np.empty(ny, np.int64)
        col = np.empty(ny, np.int8)
        for z in range(nz):
            for y in range(ny):
                c = F[x * syz + y * nz + z, 0]
                col[y] = c
                f[y] = -1.0 if c == _SENTINEL else np.float64(c) * c
            _envelope(f, ny, v, zb, best)
            for y in range(ny):
                w = x * syz + y * nz + z
                b = best[y]
                if b < 0:
                    F[w, 0] = _SENTINEL
                    continue
                dx = np.int64(col[b])
                dy = b - y
                if dx * dx + dy * dy > r2max:
                    F[w, 0] = _SENTINEL
                else:
                    F[w, 0] = dx
                    F[w, 1] = dy
    for bx in numba.prange(nx // 8):  # z: envelope of dx^2 + dy^2 along each row
        f = np.empty(nz, np.float64)
        v = np.empty(nz, np.int64)
        zb = np.empty(nz + 1, np.float64)
        best = np.empty(nz, np.int64)
        cx = np.empty(nz, np.int8)
        cy = np.empty(nz, np.int8)
        for x in range(8 * bx, 8 * bx + 8):
            for y in range(ny):
                row = x * syz + y * nz
                for z in range(nz):
                    cx[z] = F[row + z, 0]
                    cy[z] = F[row + z, 1]
                    f[z] = (
                        -1.0
                        if cx[z] == _SENTINEL
                        else np.float64(cx[z]) * cx[z] + np.float64(cy[z]) * cy[z]
                    )
                _envelope(f, nz, v, zb, best)
                for z in range(nz):
                    w = row + z
                    b = best[z]
                    if b < 0:
                        F[w, 0] = _SENTINEL
                        F[w, 1] = F[w, 2] = 0
                        continue
                    dx = np.int64(cx[b])
                    dy = np.int64(cy[b])
                    dz = b - z
                    d2 = dx * dx + dy * dy + dz * dz
                    if d2 > r2max:
                        F[w, 0] = _SENTINEL
                        F[w, 1] = F[w, 2] = 0
                    else:
                        F[w, 0] = dx
                        F[w, 1] = dy
                        F[w, 2] = dz
                        if bmax[bx, y >> 3, z >> 3] < d2:
                            bmax[bx, y >> 3, z >> 3] = d2


def _query_impl(points, lo, shape, res, F, cap, dist, grad, nearest, far):
    """Answers for map-frame points (n, 3): dual-cell candidates, exact float64 distance
    to the best one; ``far`` marks rows whose own voxel holds no obstacle."""
    n = points.shape[0]
    nx, ny, nz = shape[0], shape[1], shape[2]
    syz = ny * nz
    n_chunks = (n + _kd._CHUNK - 1) // _kd._CHUNK
    inv = 1.0 / res
    touched = np.zeros(n_chunks, np.int64)
    for ch in numba.prange(n_chunks):
        touch = 0
        end = min(n, (ch + 1) * _kd._CHUNK)
        for i in range(ch * _kd._CHUNK, end):
            # Read ahead: the dual cell of the query _AHEAD rows on, whose cache lines are
            # then in flight while this one is answered (the loads are independent).
            j = min(i + _AHEAD, end - 1)
            tx = min(max(np.int64(points[j, 0] * inv - lo[0] - 0.5), 0), nx - 2)
            ty = min(max(np.int64(points[j, 1] * inv - lo[1] - 0.5), 0), ny - 2)
            tz = min(max(np.int64(points[j, 2] * inv - lo[2]), 0), nz - 1)
            t0 = tx * syz + ty * nz + tz
            touch += F[t0, 0] + F[t0 + nz, 0] + F[t0 + syz, 0] + F[t0 + syz + nz, 0]
            qx = points[i, 0] / res - lo[0]
            qy = points[i, 1] / res - lo[1]
            qz = points[i, 2] / res - lo[2]
            dist[i] = cap
            grad[i, 0] = grad[i, 1] = grad[i, 2] = 0.0
            nearest[i, 0] = nearest[i, 1] = nearest[i, 2] = np.nan
            far[i] = True
            fx, fy, fz = np.floor(qx), np.floor(qy), np.floor(qz)
            if not (0 <= fx < nx and 0 <= fy < ny and 0 <= fz < nz):
                continue
            own = (np.int64(fx) * ny + np.int64(fy)) * nz + np.int64(fz)
            if F[own, 0] == _SENTINEL:
                continue
            far[i] = False
            # a non-empty own voxel lies at least one voxel inside the grid: so do the
            # corners of its dual cell
            bx = np.int64(np.floor(qx - 0.5))
            by = np.int64(np.floor(qy - 0.5))
            bz = np.int64(np.floor(qz - 0.5))
            best = np.inf
            kx = ky = kz = 0
            for a in range(2):
                for b in range(2):
                    base = (bx + a) * syz + (by + b) * nz + bz
                    for c in range(2):
                        v = base + c
                        ox = F[v, 0]
                        if ox == _SENTINEL:
                            continue
                        cx = bx + a + ox
                        cy = by + b + F[v, 1]
                        cz = bz + c + F[v, 2]
                        ex = cx + 0.5 - qx
                        ey = cy + 0.5 - qy
                        ez = cz + 0.5 - qz
                        d2 = ex * ex + ey * ey + ez * ez
                        if d2 < best:
                            best = d2
                            kx, ky, kz = cx, cy, cz
            n0 = (kx + lo[0] + 0.5) * res
            n1 = (ky + lo[1] + 0.5) * res
            n2 = (kz + lo[2] + 0.5) * res
            e0 = points[i, 0] - n0
            e1 = points[i, 1] - n1
            e2 = points[i, 2] - n2
            r = np.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
            if r <= cap:
                dist[i] = r
                nearest[i, 0], nearest[i, 1], nearest[i, 2] = n0, n1, n2
                if r > 0:
                    grad[i, 0], grad[i, 1], grad[i, 2] = e0 / r, e1 / r, e2 / r
        touched[ch] = touch
    return touched.sum()


_query_parallel = numba.njit(parallel=True, cache=True, nogil=True)(
    _kd._renamed(_query_impl, "_live_query_parallel")
)
_query_serial = numba.njit(cache=True, nogil=True)(_kd._renamed(_query_impl, "_live_query_serial"))


class LiveDistanceField:
    """Nearest obstacle voxel centre for every voxel within ``reach`` m of an obstacle,
    kept current under insertions and removals of obstacle voxels.

    ``resolution`` (m); ``reach`` (m, rounded down to whole voxels, at most
    ``MAX_REACH_VOXELS``); ``max_bytes`` bounds the grid (4 bytes per voxel). Obstacles are
    integer voxel keys ``floor(p / resolution)`` of the map frame. ``version`` and
    ``reset_version`` are the owner's bookkeeping of which map state the field holds;
    the owner rebuilds instead of updating when more than ``rebuild_fraction`` of its
    blocks changed.
    """

    rebuild_fraction = 0.5

    def __init__(self, resolution: float, reach: float, max_bytes: int = 1 << 30) -> None:
        self.resolution = float(resolution)
        self.R = int(min(max(np.floor(reach / resolution + 1e-9), 1), MAX_REACH_VOXELS))
        self.Ri = min(_MAX_INTERNAL, math.ceil(C26 * self.R))  # propagated reach, voxels
        self.reach = self.R * self.resolution
        self.half_diag = 0.5 * math.sqrt(3.0) * self.resolution
        self.max_bytes = int(max_bytes)
        self.version = -1
        self.reset_version = -1
        self.n_obstacles = 0
        self.too_large = False
        self.lo = np.zeros(3, np.int64)
        self.shape = np.zeros(3, np.int64)
        self.F: np.ndarray | None = None  # (N, 4) int8: offset x, y, z, flags
        self.last_update: dict = {}
        self._mark: np.ndarray | None = None
        self._pad = self.Ri + 1
        # grid blocks whose box lies within Ri of a block's box: the raise scans these
        g = -(-self.Ri // BLOCK)
        b = np.stack(np.meshgrid(*[np.arange(-g, g + 1)] * 3, indexing="ij"), -1).reshape(-1, 3)
        gap = BLOCK * np.maximum(np.abs(b) - 1, 0)
        keep = (gap**2).sum(axis=1) <= self.Ri**2
        self._boffs = np.ascontiguousarray(b[keep], np.int64)
        self._bgap2 = np.ascontiguousarray((gap[keep] ** 2).sum(axis=1), np.int64)
        self._bmax: np.ndarray | None = None  # per grid block: bound on stored d^2

    # ------------------------------------------------------------------ state
    @property
    def available(self) -> bool:
        """Whether the field answers queries (False: the grid would exceed ``max_bytes``)."""
        return not self.too_large

    @property
    def nbytes(self) -> int:
        return 0 if self.F is None else int(self.F.nbytes)

    def _steps(self) -> np.ndarray:
        ny, nz = int(self.shape[1]), int(self.shape[2])
        return (_NB[:, 0] * ny + _NB[:, 1]) * nz + _NB[:, 2]

    def _flat(self, keys: np.ndarray) -> np.ndarray:
        rel = keys.astype(np.int64) - self.lo
        return (rel[:, 0] * self.shape[1] + rel[:, 1]) * self.shape[2] + rel[:, 2]

    def _covers(self, kmin: np.ndarray, kmax: np.ndarray) -> bool:
        return bool(
            self.F is not None
            and (kmin >= self.lo + self._pad).all()
            and (kmax <= self.lo + self.shape - 1 - self._pad).all()
        )

    def _cover(self, keys: np.ndarray) -> bool:
        """Grow the grid so that ``keys`` (M, 3) lie ``Ri + 1`` voxels inside it; False
        (and the field unavailable) when that exceeds ``max_bytes``."""
        kmin, kmax = keys.min(axis=0).astype(np.int64), keys.max(axis=0).astype(np.int64)
        if self._covers(kmin, kmax):
            return True
        slack = np.full(3, BLOCK, np.int64)
        if self.F is not None:  # growing: leave room for more of the same
            inner_lo, inner_hi = self.lo + self._pad, self.lo + self.shape - 1 - self._pad
            slack = np.maximum(slack, (inner_hi - inner_lo) // 4)
            kmin = np.minimum(kmin, inner_lo)
            kmax = np.maximum(kmax, inner_hi)
        lo = (kmin - self._pad - slack) // BLOCK * BLOCK
        hi = -((-(kmax + self._pad + slack + 1)) // BLOCK) * BLOCK
        shape = hi - lo
        if 4 * int(np.prod(shape)) > self.max_bytes:
            self.too_large = True
            self.F = None
            self._mark = self._bmax = None
            return False
        F = np.zeros((int(np.prod(shape)), 4), np.int8)
        F[:, 0] = _SENTINEL
        blocks = tuple(int(s) // BLOCK for s in shape)
        bmax = np.zeros(blocks, np.int64)
        if self.F is not None:
            a = self.lo - lo
            old = self.F.reshape(*(int(s) for s in self.shape), 4)
            new = F.reshape(*(int(s) for s in shape), 4)
            sx, sy, sz = (int(s) for s in self.shape)
            new[a[0] : a[0] + sx, a[1] : a[1] + sy, a[2] : a[2] + sz] = old
            ab = a // BLOCK
            gx, gy, gz = self._bmax.shape
            bmax[ab[0] : ab[0] + gx, ab[1] : ab[1] + gy, ab[2] : ab[2] + gz] = self._bmax
        self.F, self.lo, self.shape, self._bmax = F, lo, shape, bmax
        self._mark = np.zeros(blocks, np.uint8)
        return True

    # ------------------------------------------------------------------ updates
    def rebuild(self, keys: np.ndarray) -> None:
        """Start over with the obstacle voxels ``keys`` (M, 3) int (unique)."""
        t0 = time.perf_counter()
        self.F, self._mark, self._bmax, self.too_large = None, None, None, False
        self.n_obstacles = int(len(keys))
        if len(keys) == 0 or not self._cover(np.asarray(keys, np.int64)):
            self.last_update = {"rebuild": True, "ms": 1e3 * (time.perf_counter() - t0)}
            return
        idx = self._flat(np.asarray(keys, np.int64))
        self.F[idx, 3] = _OBSTACLE
        # From scratch the exact transform is faster than a wave (3 passes in place, on the
        # map's threads) and is a converged wave's state: every voxel holds its nearest.
        _kd.run_parallel(_exact_field, self.F, self.shape, self._bmax, self.Ri**2)
        self.last_update = {
            "rebuild": True,
            "inserted": int(len(idx)),
            "removed": 0,
            "ms": 1e3 * (time.perf_counter() - t0),
        }

    def obstacle_masks(self, bkeys: np.ndarray) -> np.ndarray:
        """(T, 512) bool: which voxels of blocks ``bkeys`` (T, 3) the field holds as obstacles."""
        out = np.zeros((len(bkeys), BLOCK**3), bool)
        if self.F is None or len(bkeys) == 0:
            return out
        origin = bkeys.astype(np.int64) * BLOCK
        inside = ((origin >= self.lo) & (origin + BLOCK <= self.lo + self.shape)).all(axis=1)
        if inside.any():
            local = (BLOCK_OFFSETS[:, 0] * self.shape[1] + BLOCK_OFFSETS[:, 1]) * self.shape[
                2
            ] + BLOCK_OFFSETS[:, 2]
            idx = self._flat(origin[inside])[:, None] + local[None]
            out[inside] = (self.F[idx, 3] & _OBSTACLE) != 0
        return out

    def update_blocks(self, bkeys: np.ndarray, masks: np.ndarray) -> dict:
        """Make the obstacles of blocks ``bkeys`` (T, 3) int (unique) those of ``masks``
        (T, 512) bool (voxel ``i`` of a block at offset ``BLOCK_OFFSETS[i]``); other blocks
        keep theirs. Returns (and keeps in ``last_update``) what the update did."""
        t0 = time.perf_counter()
        bkeys = np.asarray(bkeys, np.int64).reshape(-1, 3)
        old = self.obstacle_masks(bkeys)
        ins, rem = masks & ~old, old & ~masks
        tb, tv = np.nonzero(ins)
        ins_keys = bkeys[tb] * BLOCK + BLOCK_OFFSETS[tv]
        rb, rv = np.nonzero(rem)
        rem_keys = bkeys[rb] * BLOCK + BLOCK_OFFSETS[rv]
        self.n_obstacles += len(ins_keys) - len(rem_keys)
        info = {"blocks": int(len(bkeys)), "inserted": int(len(ins_keys))}
        info.update(removed=int(len(rem_keys)), scanned_blocks=0, reset=0, popped=0)
        if self.too_large or (len(ins_keys) and not self._cover(ins_keys)):
            info["ms"] = 1e3 * (time.perf_counter() - t0)
            self.last_update = info
            return info
        F = self.F
        seeds = [np.zeros(0, np.int64)]
        if len(rem_keys):
            idx = self._flat(rem_keys)
            F[idx, 3] &= ~_OBSTACLE
            rblocks = (bkeys[np.flatnonzero(rem.any(axis=1))] * BLOCK - self.lo) // BLOCK
            n_scan, n_reset, s = _raise(
                F,
                self.shape,
                np.ascontiguousarray(rblocks),
                self._boffs,
                self._bgap2,
                self._bmax,
                self._mark,
                self._steps(),
            )
            info.update(scanned_blocks=int(n_scan), reset=int(n_reset))
            info["raise_ms"] = 1e3 * (time.perf_counter() - t0)
            seeds.append(s)
        if len(ins_keys):
            idx = self._flat(ins_keys)
            F[idx, :3] = 0
            F[idx, 3] |= _OBSTACLE
            fresh = idx[(F[idx, 3] & _QUEUED) == 0]
            F[fresh, 3] |= _QUEUED
            seeds.append(fresh)
        seeds = np.concatenate(seeds)
        if len(seeds):
            pops, _ = _lower(F, self.shape, self._bmax, seeds, self.Ri**2, _NB, self._steps())
            info["popped"] = int(pops)
        info["ms"] = 1e3 * (time.perf_counter() - t0)
        self.last_update = info
        return info

    # ------------------------------------------------------------------ queries
    def query(
        self, points: np.ndarray, max_distance: float, exact: ExactFallback | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Distance (N,) m, unit gradient (N, 3) away from the obstacle and the obstacle
        voxel centre (N, 3) for map-frame points (N, 3) float64. Beyond ``max_distance``:
        the distance is ``max_distance``, the gradient 0 and the centre NaN. Rows the field
        cannot decide (outside its reach while ``max_distance`` exceeds it, or every row
        while the field is unavailable) go to ``exact(points, max_distance)``."""
        n = len(points)
        if self.too_large:
            return _call_exact(exact, points, max_distance)
        if n == 0 or self.F is None or self.n_obstacles == 0:
            return np.full(n, max_distance, np.float64), np.zeros((n, 3)), np.full((n, 3), np.nan)
        points = np.ascontiguousarray(points, np.float64)
        dist = np.empty(n)
        grad = np.empty((n, 3))
        nearest = np.empty((n, 3))
        far = np.empty(n, np.bool_)
        args = (
            points,
            self.lo.astype(np.float64),
            self.shape,
            self.resolution,
            self.F,
            float(max_distance),
            dist,
            grad,
            nearest,
            far,
        )
        # (on one thread the parallel build is no faster here, unlike the KD-tree's:
        # 10 000 queries 0.94 against 0.96 ms)
        if n >= _kd._PARALLEL_MIN and _kd._THREADS > 1:
            _kd.run_parallel(_query_parallel, *args)
        else:
            _query_serial(*args)
        if max_distance > self.reach - self.half_diag:
            far_rows = np.flatnonzero(far)
            if len(far_rows):
                d_f, g_f, n_f = _call_exact(exact, points[far_rows], max_distance)
                dist[far_rows], grad[far_rows], nearest[far_rows] = d_f, g_f, n_f
        return dist, grad, nearest


def _call_exact(exact: ExactFallback | None, points: np.ndarray, max_distance: float):
    if exact is None:
        raise ValueError("exact: the live distance field needs an exact fallback for these points")
    return exact(points, max_distance)


def warm_up() -> None:
    """Load (or compile, on a fresh install) the kernels now."""
    f = LiveDistanceField(1.0, 3.0)
    f.rebuild(np.array([[0, 0, 0], [2, 0, 0]]))
    f.update_blocks(np.array([[0, 0, 0]]), np.zeros((1, BLOCK**3), bool))
    rng = np.random.default_rng(0)
    f.rebuild(np.array([[0, 0, 0]]))
    f.query(rng.uniform(-2, 2, (4, 3)), 1.0)
    f.query(rng.uniform(-2, 2, (_kd._PARALLEL_MIN, 3)), 1.0)
