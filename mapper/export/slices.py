"""Horizontal slices of the map for 2-D planners: the voxel states of one layer and the
distance to the nearest obstacle at the centre of each of its cells.

Frames (DESIGN.md): map z up, depth = -z. The slice at depth ``d`` m is the voxel layer
holding ``z = -d``, i.e. keys ``kz = floor(-d / resolution)``. Every slice of a map covers
the same x-y grid, the x-y extent of all its known voxels, so slices at several depths
stack. Arrays are indexed ``[iy, ix]``: row ``iy`` is y = ``origin_y + (iy + 0.5) *
resolution``, so row 0 is the southern (lowest y) edge; images are flipped to put +y up.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from mapper.export import ExportError, ExportTooLarge


@dataclass(frozen=True)
class SliceGrid:
    """The x-y grid of a map's slices and the chosen layer (map frame, m)."""

    origin_x: float  # lower corner of cell [0, 0]
    origin_y: float
    resolution: float
    nx: int
    ny: int
    z: float  # centre of the layer
    depth: float  # the depth asked for (m, positive down)

    def centres(self) -> np.ndarray:
        """(ny * nx, 3) cell centres, row-major over [iy, ix]."""
        x = self.origin_x + (np.arange(self.nx) + 0.5) * self.resolution
        y = self.origin_y + (np.arange(self.ny) + 0.5) * self.resolution
        gx, gy = np.meshgrid(x, y)
        return np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, self.z)])


@dataclass(frozen=True)
class OccupancySlice:
    """int8 states ``[iy, ix]`` (UNKNOWN -1 / FREE 0 / OCCUPIED 1) of one layer."""

    grid: SliceGrid
    states: np.ndarray


@dataclass(frozen=True)
class DistanceSlice:
    """float32 distance ``[iy, ix]`` (m) from each cell centre to the nearest occupied voxel
    centre, capped at ``max_distance``; 0 in occupied cells (unsigned: inside an obstacle
    is not told apart from its surface). With ``unknown_as_occupied`` unknown space counts
    as obstacle."""

    grid: SliceGrid
    distance: np.ndarray
    max_distance: float
    unknown_as_occupied: bool


def slice_grid(m: Any, depth: float, what: str = "depth") -> SliceGrid:
    """The grid of the layer at ``depth`` m (positive down). Refused, naming ``what``, when
    the depth is not a number, the map is empty, the layer lies outside the map's known
    voxels or the grid exceeds the map's ``max_box_voxels``."""
    try:
        d = float(depth)
    except (TypeError, ValueError):
        raise ExportError(f"{what}: expected a number of metres, got {depth!r}") from None
    if not math.isfinite(d):
        raise ExportError(f"{what}: must be a finite number of metres, got {depth!r}")
    res = float(m.config.resolution)
    keys, _ = m.known_voxels()
    if not len(keys):
        raise ExportError(f"{what}: the map has no known voxel, so it has no slice")
    lo, hi = keys.min(axis=0), keys.max(axis=0)
    kz = math.floor(-d / res)
    if not lo[2] <= kz <= hi[2]:
        # depth = -z: the deepest layer is the lowest key
        shallow, deep = -(hi[2] + 1) * res, -lo[2] * res
        raise ExportError(
            f"{what}: {d:g} m is outside the map, which spans depths {shallow:.2f} to "
            f"{deep:.2f} m (positive down); choose a depth in that range"
        )
    nx, ny = int(hi[0] - lo[0] + 1), int(hi[1] - lo[1] + 1)
    limit = int(m.config.max_box_voxels)
    if nx * ny > limit:
        raise ExportTooLarge(
            f"{what}: the slice would have {nx} x {ny} cells, above the map's "
            f"max_box_voxels={limit}; export a coarser map"
        )
    return SliceGrid(
        origin_x=float(lo[0] * res),
        origin_y=float(lo[1] * res),
        resolution=res,
        nx=nx,
        ny=ny,
        z=(kz + 0.5) * res,
        depth=d,
    )


def occupancy_slice(m: Any, depth: float, what: str = "depth") -> OccupancySlice:
    """The states of the layer at ``depth`` m over the map's x-y grid."""
    g = slice_grid(m, depth, what)
    half = 0.5 * g.resolution
    lo = np.array([g.origin_x + half, g.origin_y + half, g.z])
    hi = lo + np.array([(g.nx - 1) * g.resolution, (g.ny - 1) * g.resolution, 0.0])
    states, _, _ = m.occupancy_grid(lo, hi)
    if states.shape != (g.nx, g.ny, 1):
        raise ExportError(f"{what}: the map answered a {states.shape} box for the slice")
    return OccupancySlice(g, np.ascontiguousarray(states[:, :, 0].T))


def distance_slice(
    m: Any,
    depth: float,
    max_distance: float = 5.0,
    unknown_as_occupied: bool = False,
    what: str = "depth",
) -> DistanceSlice:
    """Distances from the map's own queries (``OccupancyMap.distance``) at the cell
    centres of the layer at ``depth`` m, capped at ``max_distance`` m."""
    if not (isinstance(max_distance, (int, float)) and 0 < max_distance < math.inf):
        raise ExportError(
            f"max_distance: must be a positive number of metres, got {max_distance!r}"
        )
    g = slice_grid(m, depth, what)
    dist, _, _ = m.distance(g.centres(), float(max_distance), bool(unknown_as_occupied))
    return DistanceSlice(
        g,
        dist.reshape(g.ny, g.nx).astype(np.float32),
        float(max_distance),
        bool(unknown_as_occupied),
    )
