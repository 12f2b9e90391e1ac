"""Generic point-cloud insertion by ray casting from the sensor origin (OctoMap semantics).

Per scan, every voxel a ray passes through before its end point's voxel receives one miss,
and every end point's voxel receives one hit; a voxel that is both hit and passed in the
same scan counts as hit only. Points beyond ``max_range`` clear free space up to
``max_range`` and add no hit. This matches OctoMap's ``insertPointCloud``.

Traversal is exact and vectorised: a segment visits its start voxel plus one voxel per
crossing of a voxel boundary plane. For each axis the crossings of all rays are enumerated
at once (``np.repeat``), the entered voxel is known along that axis and obtained by
flooring the crossing point along the other two. No per-ray loop; rays are chunked only to
bound memory.
"""

from __future__ import annotations

import numpy as np

from mapper.voxel.scratch import scratch
from mapper.voxel.store import BLOCK, BLOCK_VOXELS, keys_to_blocks
from mapper.voxel.threads import THREADS, run_parts

_CHUNK_CROSSINGS = 3_000_000
_SCRATCH_VOXELS = 96_000_000
_RAYS_PER_THREAD = 2_000  # below this a second thread costs more than it saves


def _floor_keys(p: np.ndarray, res: float) -> np.ndarray:
    return np.floor(p / res).astype(np.int32)


def traverse(
    origins: np.ndarray, ends: np.ndarray, res: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Voxels visited by segments ``origins[i] -> ends[i]`` ((N, 3) m, map frame).

    Returns ``(ray, keys, t)``: for every visit the ray index (M,), the voxel key (M, 3)
    int32 and the segment parameter in [0, 1] where the segment enters the voxel (0 for the
    start voxel). Visits are not ordered and the end voxel is included.
    """
    origins = np.broadcast_to(origins, ends.shape)
    k0 = _floor_keys(origins, res)
    k1 = _floor_keys(ends, res)
    d = ends - origins
    n_ax = np.abs(k1.astype(np.int64) - k0)
    rays = [np.arange(len(ends))]
    keys = [k0]
    ts = [np.zeros(len(ends))]
    for a in range(3):
        n = n_ax[:, a]
        total = int(n.sum())
        if total == 0:
            continue
        ray = np.repeat(np.arange(len(ends)), n)
        first = np.cumsum(n) - n
        c = np.arange(total) - np.repeat(first, n) + 1  # 1..n_a
        step = np.sign(d[ray, a]).astype(np.int64)
        entered = k0[ray, a].astype(np.int64) + step * c
        plane = np.where(step > 0, entered, entered + 1) * res
        t = (plane - origins[ray, a]) / d[ray, a]
        k = np.empty((total, 3), np.int32)
        k[:, a] = entered
        for b in range(3):
            if b != a:
                k[:, b] = np.floor((origins[ray, b] + d[ray, b] * t) / res)
        rays.append(ray)
        keys.append(k)
        ts.append(t)
    return np.concatenate(rays), np.concatenate(keys), np.concatenate(ts)


def scan_blocks(
    points: np.ndarray, origin: np.ndarray, res: float, max_range: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """One scan of finite map-frame ``points`` seen from ``origin`` as blocks: unique block
    keys (T, 3), hit masks and free masks (T, 512) (free excludes hits), and the number of
    points beyond ``max_range``.

    The scan's bounding box (block aligned, with at least one voxel of slack so float32
    round-up stays inside) gets a dense scratch array; each axis' crossings of each ray
    are arithmetic progressions in voxel units, marked by the compiled loop of
    :mod:`mapper.voxel.ray_marking`, which then copies the blocks written into 8^3 rows.
    Scans whose box exceeds the scratch limit fall back to :func:`scan_keys`.
    """
    from mapper.voxel.ray_marking import (  # numba: imported on first use
        gather_blocks,
        mark_crossings,
        mark_hits,
        ray_ends,
    )

    if not len(points):
        no_blocks = np.zeros((0, BLOCK_VOXELS), bool)
        return np.zeros((0, 3), np.int32), no_blocks, no_blocks.copy(), 0
    pts = np.ascontiguousarray(points, np.float64)
    o = np.ascontiguousarray(origin, np.float64)
    ve, k1, far, kmin, kmax = ray_ends(pts, o, float(res), float(max_range))
    n_far = int(far.sum())
    vo = o / res
    k0 = np.floor(vo).astype(np.int64)
    lo = (np.minimum(k0, kmin) >> 3) << 3
    hi = np.maximum(k0, kmax)
    nb = ((hi - lo + 1) >> 3) + 1
    n_box = int(np.prod(nb)) * BLOCK_VOXELS
    if n_box > _SCRATCH_VOXELS:
        hits, free, n_far = scan_keys(points, origin, res, max_range)
        bkeys, (hm, fm) = keys_to_blocks(hits, free)
        fm &= ~hm
        return bkeys, hm, fm, n_far
    L = nb * BLOCK
    strides = np.array([L[1] * L[2], L[2], 1], np.int64)
    Orel = vo - lo
    k0r = k0 - lo
    k1r = k1 - lo
    D = (ve - lo) - Orel
    # One byte per voxel of the box (1 free, 2 hit), reused from scan to scan: a fresh box
    # cost a page fault per 4 kB touched.
    box = scratch("scan.box", n_box, np.uint8)
    box[:] = 0
    start_flat = int(k0r @ strides)
    if (k1r != k0r).any():  # OctoMap: a ray ending in the origin voxel clears nothing
        box[start_flat] = 1
    # Rays cut at max_range must not mark their own end voxel (OctoMap's computeRayKeys
    # stops before it); rays ending on a point mark it, and hits override free below.
    # Every store writes the same value, so the rays may be split over the map's threads
    # (the kernel releases the interpreter lock) into one box.
    n_parts = THREADS if len(D) >= _RAYS_PER_THREAD * THREADS else 1
    cuts = np.linspace(0, len(D), n_parts + 1).astype(int)

    def mark(part: tuple[int, int]) -> None:
        a, b = part
        mark_crossings(box, strides, k0r, Orel, D[a:b], k1r[a:b], far[a:b], start_flat)

    run_parts(mark, list(zip(cuts[:-1], cuts[1:], strict=True)))
    mark_hits(box, strides, k1r, far)
    n_blocks = int(np.prod(nb))
    rows = scratch("scan.rows", n_blocks * BLOCK_VOXELS, np.uint8).reshape(n_blocks, BLOCK_VOXELS)
    index = scratch("scan.index", n_blocks, np.int64)
    m = gather_blocks(box, nb.astype(np.int64), rows, index)
    rows, index = rows[:m], index[:m]
    rel = np.stack(np.unravel_index(index, tuple(nb)), axis=1)
    bkeys = (rel + (lo >> 3)).astype(np.int32)
    return bkeys, rows == 2, rows == 1, n_far


def scan_keys(
    points: np.ndarray, origin: np.ndarray, res: float, max_range: float
) -> tuple[np.ndarray, np.ndarray, int]:
    """Hit keys (H, 3) and free keys (F, 3) (duplicates allowed; hits win later) of one scan
    of finite map-frame points from ``origin``, and the number of points beyond range."""
    d = points - origin
    dist = np.sqrt((d * d).sum(axis=1))
    far = dist > max_range
    ends = points.copy()
    if far.any():
        ends[far] = origin + d[far] * (max_range / dist[far])[:, None]
    hits = _floor_keys(points[~far], res)
    k0 = _floor_keys(origin[None], res).astype(np.int64)
    n_cross = np.abs(_floor_keys(ends, res) - k0).sum(axis=1) + 1
    free = []
    cum = np.cumsum(n_cross)
    cuts = np.searchsorted(cum, np.arange(_CHUNK_CROSSINGS, int(cum[-1]), _CHUNK_CROSSINGS))
    edges = np.unique(np.concatenate([[0], cuts + 1, [len(ends)]]).clip(0, len(ends)))
    for start, stop in zip(edges[:-1], edges[1:], strict=True):
        e = ends[start:stop]
        ray, keys, _ = traverse(origin[None], e, res)
        end_keys = _floor_keys(e, res)
        keep = (keys != end_keys[ray]).any(axis=1)
        free.append(keys[keep])
    free_keys = np.concatenate(free) if free else np.zeros((0, 3), np.int32)
    return hits, free_keys, int(far.sum())
