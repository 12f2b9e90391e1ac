"""Batched read-side computations: voxel states, nearest-obstacle distance, raycast and
dense box extraction. All inputs are validated by the facade."""

from __future__ import annotations

import os

import numpy as np

# pykdtree answers every batch in an OpenMP region. libgomp's default wait policy spins the
# worker threads after each region: measured 2.2 ms of CPU burnt per single-point query
# (0.15 ms passive), which a server answering 800 queries/s on 2 cores cannot afford.
# Read once, when pykdtree's OpenMP runtime loads; a value set by the user wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
from pykdtree.kdtree import KDTree  # noqa: E402

from mapper.voxel.config import FREE, OCCUPIED, UNKNOWN, MapConfig
from mapper.voxel.raycast_insert import traverse
from mapper.voxel.store import BLOCK, BLOCK_VOXELS, VoxelStore
from mapper.voxel.threads import THREADS, run_parts

_RAY_CHUNK_CROSSINGS = 2_000_000
_SORT_CELL = 1.0  # m, query sort granularity
_SORT_MIN = 256  # queries; below this sorting costs more than it saves
_SORT_STRIDE = 1 << 21  # cells per axis in the sort key: any map within +-1000 km
_MIN_SPLIT = 40_000  # queries; below this one thread finishes the answers
_LEAF_SIZE = 32  # centres per KD-tree leaf (measured best of 8-128 on 1.2 M voxels)


def log_odds(counts: np.ndarray, cfg: MapConfig) -> np.ndarray:
    """Clamped log-odds (float32) of hit/miss counts (..., 2)."""
    L = counts[..., 0] * np.float32(cfg.log_hit) + counts[..., 1] * np.float32(cfg.log_miss)
    return np.clip(L, cfg.log_min, cfg.log_max).astype(np.float32)


def states_of(counts: np.ndarray, cfg: MapConfig) -> np.ndarray:
    """int8 UNKNOWN / FREE / OCCUPIED of hit/miss counts (..., 2). A voxel is occupied when
    its clamped log-odds reach the threshold (OctoMap's ``>=``)."""
    known = (counts[..., 0] + counts[..., 1]) > 0
    occ = log_odds(counts, cfg) >= np.float32(cfg.log_threshold)
    out = np.full(known.shape, UNKNOWN, np.int8)
    out[known] = FREE
    out[known & occ] = OCCUPIED
    return out


def probabilities_of(counts: np.ndarray, cfg: MapConfig) -> np.ndarray:
    """float32 occupancy probability; 0.5 where unknown."""
    known = (counts[..., 0] + counts[..., 1]) > 0
    p = 1.0 / (1.0 + np.exp(-log_odds(counts, cfg)))
    return np.where(known, p, 0.5).astype(np.float32)


class DistanceIndex:
    """Nearest obstacle among voxel centres (M, 3) via ``pykdtree`` (a KD-tree queried on
    all cores with OpenMP).

    The tree holds float32 coordinates relative to the centres' mean (|error| ~ 1e-7 of
    the map's extent) and is searched with the distance cap as its pruning bound; each
    answer's distance and gradient are then recomputed in float64 from the returned
    centre, so a distance can exceed the true minimum only at near-ties, by at most a few
    micrometres on a 100 m map. Queries are sorted along a coarse grid first: KD-tree
    descents of neighbouring queries then share cache lines, which is 2-3x faster on
    random batches. (Measured on a 1.2 M-voxel map: pykdtree answers about 1.4x as many
    queries per second as Open3D's ``NearestNeighborSearch`` and 2.5x scipy's ``cKDTree``.)
    """

    def __init__(self, centres: np.ndarray) -> None:
        self.centres = centres
        self.offset = centres.mean(axis=0) if len(centres) else np.zeros(3)
        self.tree = None
        if len(centres):
            rel = np.ascontiguousarray(centres - self.offset, dtype=np.float32)
            self.tree = KDTree(rel, leafsize=_LEAF_SIZE)

    def query(
        self, points: np.ndarray, max_distance: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n = len(points)
        if self.tree is None or n == 0:
            return np.full(n, max_distance, np.float64), np.zeros((n, 3)), np.full((n, 3), np.nan)
        rel = (points - self.offset).astype(np.float32)
        order = None
        if n > _SORT_MIN:
            # Row-major order of coarse cells. A fixed stride instead of the batch's key box:
            # a column-wise min over an (n, 3) array costs more than the whole sort.
            cell = np.floor(rel * np.float32(1.0 / _SORT_CELL)).astype(np.int64)
            order = np.argsort((cell[:, 0] * _SORT_STRIDE + cell[:, 1]) * _SORT_STRIDE + cell[:, 2])
            rel = rel[order]
        # the float32 cap is padded so float32 rounding never drops a centre that the
        # float64 check below accepts
        _, idx = self.tree.query(rel, k=1, distance_upper_bound=max_distance * (1 + 1e-5) + 1e-6)
        dist = np.empty(n, np.float64)
        grad = np.empty((n, 3))
        nearest = np.empty((n, 3))
        # Answers are computed in query order, so the gathers below read the centres nearly
        # sequentially, and scattered straight to the caller's order.
        parts = np.array_split(np.arange(n), THREADS) if n >= _MIN_SPLIT else [np.arange(n)]
        run_parts(
            lambda rows: self._answer(points, idx, order, rows, max_distance, dist, grad, nearest),
            parts,
        )
        return dist, grad, nearest

    def _answer(self, points, idx, order, rows, max_distance, dist, grad, nearest) -> None:
        """Exact float64 distance, gradient and centre for ``rows`` (a contiguous range of
        the search order), written at the callers' positions ``order[rows]``."""
        sl = slice(rows[0], rows[-1] + 1)
        at = sl if order is None else order[sl]
        near = idx[sl].astype(np.int64)
        found = near < len(self.centres)
        cand = np.take(self.centres, np.where(found, near, 0), axis=0)
        diff = points[at] - cand
        d = np.sqrt(np.einsum("ij,ij->i", diff, diff))
        ok = found & (d <= max_distance)
        dist[at] = np.where(ok, d, max_distance)
        nearest[at] = np.where(ok[:, None], cand, np.nan)
        pos = ok & (d > 0)
        grad[at] = np.where(pos[:, None], diff / np.where(pos, d, 1.0)[:, None], 0.0)


def raycast(
    store: VoxelStore,
    cfg: MapConfig,
    origins: np.ndarray,
    directions: np.ndarray,
    max_range: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """First occupied voxel along each ray: hit (N,), entry point (N, 3), distance (N,) m."""
    n = len(origins)
    unit = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    ends = origins + unit * max_range
    tmin = np.full(n, np.inf)
    per_ray = int(np.ceil(3 * max_range / cfg.resolution)) + 4
    chunk = max(1, _RAY_CHUNK_CROSSINGS // per_ray)
    for s in range(0, n, chunk):
        o, e = origins[s : s + chunk], ends[s : s + chunk]
        ray, keys, t = traverse(o, e, cfg.resolution)
        occ = states_of(store.lookup(keys), cfg) == OCCUPIED
        local = np.full(len(o), np.inf)
        np.minimum.at(local, ray[occ], t[occ])
        tmin[s : s + chunk] = local
    hit = np.isfinite(tmin)
    dist = np.where(hit, tmin * max_range, max_range)
    pts = origins + unit * dist[:, None]
    pts[~hit] = np.nan
    dist[~hit] = np.inf
    return hit, pts, dist


def box_keys(box_min: np.ndarray, box_max: np.ndarray, res: float) -> tuple[np.ndarray, np.ndarray]:
    """Inclusive voxel key range (kmin, kmax) covering the box [box_min, box_max] (m)."""
    kmin = np.floor(box_min / res).astype(np.int64)
    kmax = np.ceil(box_max / res).astype(np.int64) - 1
    kmax = np.maximum(kmax, kmin)
    return kmin, kmax


def dense_box(
    store: VoxelStore, kmin: np.ndarray, kmax: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Counts of every voxel of the key box: (nx, ny, nz, 2) int32, plus the buffer indices
    (T,) and local (T, 512) masks of stored blocks intersecting the box (for clearing)."""
    shape = (kmax - kmin + 1).astype(np.int64)
    blo, bhi = kmin >> 3, kmax >> 3
    nb = bhi - blo + 1
    grid_b = np.stack(
        np.meshgrid(*[np.arange(a, b + 1) for a, b in zip(blo, bhi, strict=True)], indexing="ij"),
        axis=-1,
    ).reshape(-1, 3)
    buf, found = store.find(grid_b.astype(np.int32))
    padded = np.zeros((*(nb * BLOCK), 2), np.int32)
    fb = np.flatnonzero(found)
    rel = (grid_b[fb] - blo) * BLOCK
    masks = np.zeros((len(fb), BLOCK_VOXELS), bool)
    if len(fb):
        counts = store.counts_view()[buf[fb]]  # (F, 2, 512)
        cb = counts.reshape(len(fb), 2, BLOCK, BLOCK, BLOCK).transpose(0, 2, 3, 4, 1)
        # Place blocks: padded[rel + local] = cb, vectorised through a block-major view.
        pv = padded.reshape(nb[0], BLOCK, nb[1], BLOCK, nb[2], BLOCK, 2).transpose(
            0, 2, 4, 1, 3, 5, 6
        )
        bi = rel // BLOCK
        pv[bi[:, 0], bi[:, 1], bi[:, 2]] = cb
        # Which voxels of each found block lie inside the box.
        vk = (grid_b[fb] * BLOCK)[:, None, :] + _local()[None]
        masks = ((vk >= kmin) & (vk <= kmax)).all(axis=2)
    off = kmin - blo * BLOCK
    grid = padded[
        off[0] : off[0] + shape[0], off[1] : off[1] + shape[1], off[2] : off[2] + shape[2]
    ]
    return np.ascontiguousarray(grid), buf[fb], masks


def _local() -> np.ndarray:
    from mapper.voxel.store import _LOCAL

    return _LOCAL
