"""The occupied-surface mesh (PLY, OBJ, STL) with per-vertex colour.

Colour sources (viridis, low to high):

- ``height``: map z of the vertex (what ``mapper reconstruct`` writes);
- ``frames``: how many frames put at least one point in the nearest occupied voxel: well
  seen surfaces are bright, surfaces one pass grazed are dark. Needs the map's frames;
- ``intensity``: the mean sonar intensity (0-255) of the fused points in the nearest
  occupied voxel. The map file keeps points, not intensities, so these come from a cloud
  of map-frame points whose grey colour is intensity / 255: the ``cloud.ply`` that
  ``mapper reconstruct`` writes beside the map.

Each vertex takes the value of the nearest occupied voxel centre that has one (the mesh
is smoothed, so vertices sit between voxel centres). STL has no vertex colours.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from mapper.export import ExportError
from mapper.export.atomic import atomic_file
from mapper.export.points import occupied_evidence

COLOURS = ("height", "frames", "intensity")
MESH_SUFFIXES = (".ply", ".obj", ".stl")


def _lookup(keys: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Row of each query key (Q, 3) in ``keys`` (M, 3), -1 when absent."""
    if not len(keys) or not len(query):
        return np.full(len(query), -1, np.int64)
    k = np.ascontiguousarray(keys, np.int64)
    q = np.ascontiguousarray(query, np.int64)
    both = np.concatenate([k, q])
    _, inv = np.unique(both, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    row_of = np.full(inv.max() + 1, -1, np.int64)
    row_of[inv[: len(k)]] = np.arange(len(k))
    return row_of[inv[len(k) :]]


def frames_per_voxel(m: Any) -> tuple[np.ndarray, np.ndarray]:
    """Occupied voxel keys (M, 3) and how many frames had a point in each (M,) int."""
    keys, _ = occupied_evidence(m)
    ids = m.frame_ids()
    if not ids:
        raise ExportError(
            "colour: the map keeps no frames (it was built from ray-cast clouds or cleared), "
            "so it cannot count frames per voxel; use --colour height"
        )
    res = m.config.resolution
    seen = np.zeros(len(keys), np.int64)
    for fid in ids:
        T = m.frame_pose(fid)
        pts = m.frame_points(fid) @ T[:3, :3].T + T[:3, 3]
        rows = _lookup(keys, np.unique(np.floor(pts / res).astype(np.int64), axis=0))
        seen[rows[rows >= 0]] += 1
    return keys, seen


def intensity_per_voxel(m: Any, cloud: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Occupied voxel keys (M, 3) and the mean intensity (M,) of the cloud's points in
    each (NaN where none)."""
    from mapper._open3d import o3d

    cloud = Path(cloud)
    if not cloud.is_file():
        raise ExportError(f"cloud: {cloud} does not exist; pass the cloud.ply of the dive")
    pc = o3d.io.read_point_cloud(str(cloud))
    pts, rgb = np.asarray(pc.points), np.asarray(pc.colors)
    if not len(pts) or len(rgb) != len(pts):
        raise ExportError(
            f"cloud: {cloud} has no points with colours; pass the cloud.ply that "
            "`mapper reconstruct` wrote (grey level = intensity)"
        )
    keys, _ = occupied_evidence(m)
    rows = _lookup(keys, np.floor(pts / m.config.resolution).astype(np.int64))
    inside = rows >= 0
    if not inside.any():
        raise ExportError(
            f"cloud: no point of {cloud} lies in an occupied voxel of the map; pass the "
            "cloud.ply written with this map"
        )
    total = np.bincount(rows[inside], weights=rgb[inside, 0] * 255.0, minlength=len(keys))
    n = np.bincount(rows[inside], minlength=len(keys))
    with np.errstate(invalid="ignore", divide="ignore"):
        return keys, np.where(n > 0, total / n, np.nan)


def vertex_values(
    vertices: np.ndarray, keys: np.ndarray, values: np.ndarray, resolution: float
) -> np.ndarray:
    """Each vertex's value: that of the nearest voxel centre whose value is finite."""
    from scipy.spatial import cKDTree

    ok = np.isfinite(values)
    centres = (keys[ok].astype(np.float64) + 0.5) * resolution
    _, idx = cKDTree(centres).query(vertices)
    return values[ok][idx]


def colour_of(values: np.ndarray) -> np.ndarray:
    """RGB (N, 3) in [0, 1]: viridis over the values' range."""
    from matplotlib import colormaps

    lo, hi = float(values.min()), float(values.max())
    return colormaps["viridis"]((values - lo) / max(hi - lo, 1e-9))[:, :3]


def write_mesh(
    m: Any,
    path: str | Path,
    colour: str = "height",
    cloud: str | Path | None = None,
    what: str = "out",
) -> None:
    """Write the occupied-surface mesh as .ply, .obj or .stl (by suffix) with per-vertex
    colour from ``colour`` (see the module docstring); atomically."""
    from mapper._open3d import o3d

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise ExportError(f"{what}: a mesh ends in one of {MESH_SUFFIXES}, got {path.name!r}")
    if colour not in COLOURS:
        raise ExportError(f"colour: expected one of {COLOURS}, got {colour!r}")
    if suffix == ".stl" and colour != "height":
        raise ExportError("colour: STL keeps no vertex colours; export .ply or .obj")
    if colour == "intensity" and cloud is None:
        raise ExportError(
            "colour: the map file keeps no intensities; pass --cloud DIR/cloud.ply "
            "(written by `mapper reconstruct` beside the map)"
        )
    if colour == "frames":
        keys, values = frames_per_voxel(m)
    elif colour == "intensity":
        keys, values = intensity_per_voxel(m, cloud)
    mesh = m.extract_mesh(color_by_height=suffix != ".stl" and colour == "height")
    if len(mesh.triangles) == 0:
        raise ExportError(f"{what}: {path.name} not written: the map has no occupied surface")
    if colour != "height":
        v = vertex_values(
            np.asarray(mesh.vertices), keys, values.astype(float), m.config.resolution
        )
        mesh.vertex_colors = o3d.utility.Vector3dVector(colour_of(v))
    with atomic_file(path, what) as tmp:
        if not o3d.io.write_triangle_mesh(str(tmp), mesh):
            raise ExportError(f"{what}: Open3D could not write {path}")
