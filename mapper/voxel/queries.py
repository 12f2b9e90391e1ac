"""Batched read-side computations: voxel states, nearest-obstacle distance, raycast and
dense box extraction. All inputs are validated by the facade."""

from __future__ import annotations

import numpy as np

from mapper.voxel.config import FREE, OCCUPIED, UNKNOWN, MapConfig
from mapper.voxel.raycast_insert import traverse
from mapper.voxel.store import BLOCK, BLOCK_VOXELS, VoxelStore

_RAY_CHUNK_CROSSINGS = 2_000_000
_SORT_CELL = 1.0  # m, query sort granularity
_SORT_MIN = 256  # queries; below this sorting costs more than it saves
_SORT_STRIDE = 1 << 21  # cells per axis in the sort key: any map within +-1000 km
_LEAF_SIZE = 32  # centres per KD-tree leaf (measured best of 8-64 on 1.25 M voxels)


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
    """Nearest obstacle among voxel centres (M, 3) m, map frame: a tight-box KD-tree
    (:mod:`mapper.voxel.kdtree`) searched on the map's threads.

    The tree holds float32 coordinates relative to the centres' mean (|error| ~ 1e-7 of
    the map's extent) and is searched with the distance cap as its initial bound; each
    answer's distance and gradient are then recomputed in float64 from the chosen centre,
    so a distance can exceed the true minimum only at near-ties, by at most a few
    micrometres on a 100 m map. Batches are searched in the order of a coarse grid:
    neighbouring queries then descend through the same nodes while they are in cache
    (1.5x faster on random batches).
    """

    def __init__(self, centres: np.ndarray) -> None:
        self.tree = None
        if len(centres):
            from mapper.voxel.kdtree import CentreTree  # numba: imported on first use

            self.tree = CentreTree(centres, leafsize=_LEAF_SIZE)

    def query(
        self, points: np.ndarray, max_distance: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n = len(points)
        if self.tree is None or n == 0:
            return np.full(n, max_distance, np.float64), np.zeros((n, 3)), np.full((n, 3), np.nan)
        order = grid_order(points, self.tree.offset) if n > _SORT_MIN else None
        return self.tree.nearest(points, max_distance, order)


def grid_order(points: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """The permutation of (N, 3) points (m) that visits them in row-major order of 1 m
    cells about ``origin``: the order in which a batch searches a KD-tree fastest. The
    stride is fixed: a column-wise minimum over the batch would cost more than the sort."""
    cell = np.floor((points - origin) * (1.0 / _SORT_CELL)).astype(np.int64)
    return np.argsort((cell[:, 0] * _SORT_STRIDE + cell[:, 1]) * _SORT_STRIDE + cell[:, 2])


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
