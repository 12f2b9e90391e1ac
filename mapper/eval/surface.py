"""Reconstruction accuracy against the true surface: MAE, RMSE, completeness.

The truth is a signed distance function of the scene (map frame, metres), e.g. the
simulator's exact ``Scene.sdf``, or a mesh through :func:`mesh_sdf` (Open3D
``RaycastingScene``). Fewer points lower the MAE, so report completeness and the number of
points with it: completeness is the fraction of reference surface points (the surface seen
by both sonars) with a reconstructed point within ``radius`` (scipy ``cKDTree``).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.spatial import cKDTree

from mapper.errors import MapperError


class EvalError(MapperError, ValueError):
    """An evaluation argument is invalid."""


def _points(p: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(p, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise EvalError(f"{name}: expected shape (N, 3), got {a.shape}")
    if not np.isfinite(a).all():
        raise EvalError(f"{name}: contains NaN or inf")
    return a


def surface_errors(points_map: np.ndarray, sdf: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
    """|sdf| (m) of each point (N, 3, map frame): its distance to the true surface."""
    p = _points(points_map, "points_map")
    if p.shape[0] == 0:
        return np.zeros(0)
    d = np.asarray(sdf(p), dtype=np.float64).reshape(-1)
    if d.shape[0] != p.shape[0]:
        raise EvalError(f"sdf: returned {d.shape[0]} values for {p.shape[0]} points")
    return np.abs(d)


def surface_metrics(
    points_map: np.ndarray,
    sdf: Callable[[np.ndarray], np.ndarray],
    reference_points_map: np.ndarray | None = None,
    radius: float = 0.05,
) -> dict:
    """{"mae_cm", "rmse_cm", "completeness", "n_points"} of a reconstructed cloud.

    ``completeness`` is NaN without reference points; MAE/RMSE are NaN without points.
    """
    if not radius > 0:
        raise EvalError(f"radius: must be positive (got {radius})")
    err = surface_errors(points_map, sdf)
    n = int(err.size)
    out = {
        "mae_cm": float(err.mean() * 100) if n else float("nan"),
        "rmse_cm": float(np.sqrt((err**2).mean()) * 100) if n else float("nan"),
        "completeness": float("nan"),
        "n_points": n,
    }
    if reference_points_map is not None:
        ref = _points(reference_points_map, "reference_points_map")
        if ref.shape[0]:
            if n:
                dist, _ = cKDTree(_points(points_map, "points_map")).query(
                    ref, k=1, distance_upper_bound=radius
                )
                out["completeness"] = float(np.mean(dist <= radius))
            else:
                out["completeness"] = 0.0
    return out


def mesh_sdf(vertices: np.ndarray, triangles: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    """An unsigned distance function to a triangle mesh (Open3D ``RaycastingScene``)."""
    from mapper._open3d import o3d

    v = np.asarray(vertices, dtype=np.float32)
    t = np.asarray(triangles, dtype=np.uint32)
    rs = o3d.t.geometry.RaycastingScene()
    rs.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(t))

    def f(p: np.ndarray) -> np.ndarray:
        q = o3d.core.Tensor(np.asarray(p, dtype=np.float32))
        return rs.compute_distance(q).numpy().astype(np.float64)

    return f
