"""The reference surface for completeness: what both sonars of the pair could see.

Rays are cast from the horizontal sonar at its true poses over the cone both apertures share
(bearing within the vertical sonar's out-of-plane half-aperture, elevation within the
horizontal sonar's), and the first hits are kept. Evaluation may read the scene geometry; the
algorithms never do.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from mapper.sonar import spherical_to_cartesian

Intersect = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, ...]]


def surface_seen_by_both(
    intersect: Intersect,
    T_map_sonar: np.ndarray,
    half_bearing: float,
    half_elevation: float,
    max_range: float,
    n_angles: int = 41,
    dedupe: float = 0.02,
) -> np.ndarray:
    """First hits (K, 3, map frame) of an ``n_angles`` x ``n_angles`` ray grid per pose.

    ``T_map_sonar`` is (M, 4, 4); angles in rad, ranges in m. Points are thinned to one per
    ``dedupe`` metre cell so that revisited surface is not counted twice.
    """
    T = np.asarray(T_map_sonar, dtype=np.float64).reshape(-1, 4, 4)
    th, ph = np.meshgrid(
        np.linspace(-half_bearing, half_bearing, n_angles),
        np.linspace(-half_elevation, half_elevation, n_angles),
    )
    d_sonar = spherical_to_cartesian(1.0, th.ravel(), ph.ravel())
    dirs = np.einsum("mij,nj->mni", T[:, :3, :3], d_sonar).reshape(-1, 3)
    origins = np.repeat(T[:, :3, 3], len(d_sonar), axis=0)
    t = intersect(origins, dirs)[0]
    hit = np.isfinite(t) & (t <= max_range)
    pts = origins[hit] + t[hit, None] * dirs[hit]
    if len(pts) and dedupe > 0:
        _, keep = np.unique(np.floor(pts / dedupe).astype(np.int64), axis=0, return_index=True)
        pts = pts[np.sort(keep)]
    return pts
