"""The view's copy of the occupancy map, kept from the map's change feed.

Fed with :meth:`OccupancyMap.export_changes` results (the blocks changed since the version
the mirror holds), so each update costs what changed, not the whole map. While a map is
deferred to the end of a dive (``mapper reconstruct``), :meth:`MapMirror.add_hits` shows
the voxels the placed clouds hit instead (a preview, replaced by the map at the end).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mapper.voxel.config import FREE, OCCUPIED, UNKNOWN
from mapper.voxel.queries import states_of
from mapper.voxel.store import BLOCK_OFFSETS

#: voxel state -> grid value (NaN: not drawn)
VALUE = {OCCUPIED: 1.0, FREE: 0.0, UNKNOWN: 0.5}
_PRIORITY = {UNKNOWN: 0, FREE: 1, OCCUPIED: 2}  # what a coarse cell shows: state + 1
_LUT = np.empty(512, np.int64)
_LUT[BLOCK_OFFSETS[:, 0] * 64 + BLOCK_OFFSETS[:, 1] * 8 + BLOCK_OFFSETS[:, 2]] = np.arange(512)


@dataclass(frozen=True)
class GridData:
    """A dense grid: ``values`` (nz, ny, nx) float32 (x fastest), ``origin`` (3,) the map-
    frame corner of cell [0, 0, 0] (m), ``cell`` the edge (m)."""

    values: np.ndarray
    origin: np.ndarray
    cell: float


class MapMirror:
    """Block states (8^3 voxels per block) of one map; not thread-safe (one owner)."""

    def __init__(self) -> None:
        self._reset(None, None)

    def _reset(self, resolution: float | None, reset_version: int | None) -> None:
        self.resolution = resolution
        self.reset_version = reset_version
        self.version = -1
        self._row: dict[tuple[int, int, int], int] = {}
        self._keys = np.zeros((0, 3), np.int32)
        self._states = np.zeros((0, 512), np.int8)

    @property
    def n_blocks(self) -> int:
        return len(self._row)

    def _rows(self, keys: np.ndarray) -> np.ndarray:
        rows = np.empty(len(keys), np.int64)
        new = []
        for i, k in enumerate(map(tuple, keys.tolist())):
            r = self._row.get(k)
            if r is None:
                r = self._row[k] = len(self._row)
                new.append(keys[i])
            rows[i] = r
        if new:
            self._keys = np.concatenate([self._keys, np.asarray(new, np.int32)])
            pad = np.full((len(new), 512), UNKNOWN, np.int8)
            self._states = np.concatenate([self._states, pad])
        return rows

    def apply(self, changes: dict, full: bool = False) -> None:
        """Apply an ``export_changes`` result; ``full`` (or another reset version or
        resolution) replaces everything the mirror held."""
        cfg = changes["config"]
        res = float(cfg.resolution)
        if full or changes["reset_version"] != self.reset_version or res != self.resolution:
            self._reset(res, int(changes["reset_version"]))
        keys = np.asarray(changes["keys"], np.int32).reshape(-1, 3)
        if len(keys):
            counts = np.asarray(changes["counts"])
            rows = self._rows(keys)  # before indexing: it may grow the arrays
            self._states[rows] = states_of(counts.transpose(0, 2, 1), cfg)
        self.version = int(changes["version"])

    def add_hits(self, points_map: np.ndarray, resolution: float) -> None:
        """Mark the voxels holding these map-frame points (N, 3) occupied (the preview of a
        deferred map)."""
        if self.resolution != resolution:
            self._reset(float(resolution), None)
        k = np.floor(np.asarray(points_map, np.float64) / resolution).astype(np.int64)
        if not len(k):
            return
        k = np.unique(k, axis=0)
        block = (k >> 3).astype(np.int32)
        local = _LUT[(k & 7) @ np.array([64, 8, 1])]
        rows = self._rows(block)
        self._states[rows, local] = OCCUPIED

    def voxels(self, states: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
        """Integer voxel keys (M, 3) and states (M,) of the voxels in ``states``."""
        b, v = np.nonzero(np.isin(self._states, states))
        return (self._keys[b].astype(np.int64) << 3) + BLOCK_OFFSETS[v], self._states[b, v]

    def grid(self, cells: str = "occupied", max_cells: int = 4_000_000) -> GridData | None:
        """The dense grid over the box of the shown voxels (None: nothing to show).
        ``cells``: ``occupied``, ``known`` (and free) or ``all`` (unknown too, within the box
        of the known voxels). Above ``max_cells`` the cell grows by an integer factor."""
        shown = (OCCUPIED,) if cells == "occupied" else (OCCUPIED, FREE)
        keys, st = self.voxels(shown)
        if not len(keys) or self.resolution is None:
            return None
        kmin = keys.min(axis=0)
        dims = keys.max(axis=0) - kmin + 1
        factor = max(1, int(np.ceil((float(np.prod(dims)) / max_cells) ** (1 / 3))))
        while np.prod(-(-dims // factor)) > max_cells:
            factor += 1
        idx = (keys - kmin) // factor
        n = -(-dims // factor)
        flat = (idx[:, 2] * n[1] + idx[:, 1]) * n[0] + idx[:, 0]
        prio = np.full(int(np.prod(n)), -1, np.int8)
        np.maximum.at(prio, flat, (st + 1).astype(np.int8))  # UNKNOWN, FREE, OCCUPIED = -1, 0, 1
        values = np.full(prio.shape, np.nan, np.float32)
        if cells == "all":
            values[:] = VALUE[UNKNOWN]
        values[prio == _PRIORITY[FREE]] = VALUE[FREE]
        values[prio == _PRIORITY[OCCUPIED]] = VALUE[OCCUPIED]
        return GridData(
            values=values.reshape(n[2], n[1], n[0]),
            origin=kmin.astype(np.float64) * self.resolution,
            cell=float(self.resolution * factor),
        )
