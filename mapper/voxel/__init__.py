"""Open3D-backed sparse log-odds voxel occupancy map with sonar free-space carving,
nearest-obstacle distance, frame re-placement, persistence and mesh export.

The map is single-writer; concurrent readers query ``OccupancyMap.snapshot()`` copies.
"""

from typing import TYPE_CHECKING

from mapper.voxel.config import (
    FREE,
    OCCUPIED,
    UNKNOWN,
    FrameStats,
    MapConfig,
    MapError,
    SonarFan,
)

if TYPE_CHECKING:
    from mapper.voxel.occupancy_map import OccupancyMap


def __getattr__(name: str):
    # The map loads on first use: a rebuild worker needs only the carving of a frame, and
    # the map's queries (scipy.ndimage, the distance field) were a fifth of its start-up.
    if name == "OccupancyMap":
        from mapper.voxel.occupancy_map import OccupancyMap

        return OccupancyMap
    raise AttributeError(f"module 'mapper.voxel' has no attribute {name!r}")


__all__ = [
    "FREE",
    "OCCUPIED",
    "UNKNOWN",
    "FrameStats",
    "MapConfig",
    "MapError",
    "OccupancyMap",
    "SonarFan",
]
