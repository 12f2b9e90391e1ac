"""Open3D-backed sparse log-odds voxel occupancy map with sonar free-space carving,
nearest-obstacle distance, frame re-placement, persistence and mesh export.

The map is single-writer; concurrent readers query ``OccupancyMap.snapshot()`` copies.
"""

from mapper.voxel.config import (
    FREE,
    OCCUPIED,
    UNKNOWN,
    FrameStats,
    MapConfig,
    MapError,
    SonarFan,
)
from mapper.voxel.occupancy_map import OccupancyMap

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
