"""A small map for the export tests (not a test module): two frames of a wall seen by two
fans, so the map has occupied, free and unknown voxels, and frames to re-emit."""

from __future__ import annotations

import numpy as np

from mapper.transforms import make_transform, rpy_to_matrix
from mapper.voxel import MapConfig, OccupancyMap, SonarFan


def wall_map(resolution: float = 0.2) -> OccupancyMap:
    rng = np.random.default_rng(0)
    m = OccupancyMap(MapConfig(resolution=resolution))
    bearings = np.linspace(-0.5, 0.5, 16)
    for i in range(2):
        # below the surface (z = -2 m) and crossing x = 0 and y = 0, where OctoMap keys and
        # ours differ in sign
        T = make_transform(np.array([-1.5 + 0.3 * i, 0.1, -2.0]), rpy_to_matrix(0, 0.2, 0.1 * i))
        pts = np.c_[rng.uniform(2, 4, 300), rng.uniform(-1, 1, 300), rng.uniform(-1, 0, 300)]
        fr = rng.uniform(2.0, 5.0, bearings.size)
        fans = [
            SonarFan(np.eye(4), bearings, fr, 0.35, 0.1, 6.0, 0.02, 0.05),
            SonarFan(
                make_transform(np.zeros(3), rpy_to_matrix(np.pi / 2, 0, 0)),
                bearings,
                fr[::-1].copy(),
                0.35,
                0.1,
                6.0,
            ),
        ]
        m.integrate_frame(10 + i, T, pts, fans)
    return m
