"""The occupied voxel centres as a PLY point cloud with per-point uncertainty.

Properties: ``x y z`` (double, map frame, m: the voxel centre), ``probability`` (float:
the voxel's clamped occupancy probability, 0.5-0.97 with the default settings; higher is
surer) and ``observations`` (int: hits plus misses, how many frame updates the voxel has
seen; a voxel seen once is one stray return away from being wrong).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mapper.export import ExportError
from mapper.export.atomic import atomic_file

PROPERTIES = (
    "property double x",
    "property double y",
    "property double z",
    "property float probability",
    "property int observations",
)


def occupied_evidence(m: Any) -> tuple[np.ndarray, np.ndarray]:
    """Keys (M, 3) int32 and hit/miss counts (M, 2) of the occupied voxels."""
    from mapper.voxel import OCCUPIED
    from mapper.voxel.queries import states_of

    keys, counts = m.known_voxels()
    occ = states_of(counts, m.config) == OCCUPIED
    return keys[occ], counts[occ]


def occupied_with_uncertainty(m: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centres (M, 3) m of the occupied voxels, their probability (M,) float32 and their
    number of observations (M,) int32."""
    from mapper.voxel.queries import probabilities_of

    keys, counts = occupied_evidence(m)
    centres = (keys.astype(np.float64) + 0.5) * m.config.resolution
    prob = probabilities_of(counts, m.config)
    return centres, prob, counts.sum(axis=1).astype(np.int32)


def empty_ply(properties: Sequence[str] = PROPERTIES) -> bytes:
    """A valid binary PLY with no vertex and the header lines ``properties`` (the vertex
    properties, then any further elements), as a non-empty export has: Open3D writes no
    empty geometry, and a client's reader needs no special case."""
    lines = (
        "ply",
        "format binary_little_endian 1.0",
        "comment Created by mapper: the map has no occupied voxel",
        "element vertex 0",
        *properties,
        "end_header",
    )
    return ("\n".join(lines) + "\n").encode("ascii")


# Open3D writes no empty geometry; an empty cloud is still a valid file.
_EMPTY_CLOUD = (
    "ply\nformat ascii 1.0\nelement vertex 0\n" + "\n".join(PROPERTIES[:3]) + "\nend_header\n"
)


def write_cloud(path: str | Path, points: np.ndarray, intensity: np.ndarray | None = None) -> None:
    """Write points (N, 3) m as a PLY through Open3D, grey by ``intensity`` (N,) 0-255 when
    given; an empty cloud is an ASCII PLY with no vertex. Not atomic: a reconstruction
    writes one per frame."""
    from mapper._open3d import o3d

    path = Path(path)
    if not len(points):
        path.write_text(_EMPTY_CLOUD)
        return
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    if intensity is not None and len(intensity):
        g = np.clip(np.asarray(intensity, np.float64) / 255.0, 0, 1)
        pcd.colors = o3d.utility.Vector3dVector(np.repeat(g[:, None], 3, axis=1))
    if not o3d.io.write_point_cloud(str(path), pcd):
        raise ExportError(f"{path}: Open3D could not write the cloud; is the folder writable?")


def write_points(m: Any, path: str | Path, what: str = "out") -> None:
    """Write the occupied voxel centres with ``probability`` and ``observations`` as a
    binary PLY (Open3D's tensor point cloud writes the extra properties); atomically."""
    from mapper._open3d import o3d

    path = Path(path)
    if path.suffix.lower() != ".ply":
        raise ExportError(f"{what}: a point cloud with uncertainty ends in .ply, got {path.name!r}")
    pts, prob, obs = occupied_with_uncertainty(m)
    with atomic_file(path, what) as tmp:
        if not len(pts):
            tmp.write_bytes(empty_ply())
            return
        pc = o3d.t.geometry.PointCloud(o3d.core.Tensor(pts))
        pc.point["probability"] = o3d.core.Tensor(prob[:, None])
        pc.point["observations"] = o3d.core.Tensor(obs[:, None])
        if not o3d.t.io.write_point_cloud(str(tmp), pc):
            raise ExportError(f"{what}: Open3D could not write {path}")
