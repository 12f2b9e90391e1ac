"""Mesh and point export of the occupied surfaces (after a dive).

The occupied set becomes a binary field (-1 inside occupied voxels, +1 elsewhere) in an
Open3D ``VoxelBlockGrid``; Open3D's marching cubes extracts its zero level set, and a few
Taubin iterations (volume preserving) smooth the voxel staircase. Vertices may be coloured
by height (map z) with the viridis colour map.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mapper._open3d import o3d
from mapper.voxel.config import OCCUPIED, MapError
from mapper.voxel.store import BLOCK, _pack, _unpack, keys_to_blocks

MESH_SUFFIXES = (".ply", ".obj", ".stl")
POINT_SUFFIXES = (".ply", ".pcd")
_OFFSETS = (
    np.stack(np.meshgrid([-1, 0, 1], [-1, 0, 1], [-1, 0, 1], indexing="ij"), axis=-1)
    .reshape(-1, 3)
    .astype(np.int32)
)


def extract_mesh(m, color_by_height: bool = True, smooth_iterations: int = 5):
    res = m.config.resolution
    occ = m._voxels_with(OCCUPIED)
    mesh = o3d.geometry.TriangleMesh()
    if len(occ) == 0:
        return mesh
    bk, (mask,) = keys_to_blocks(occ)
    around = _unpack(np.unique(_pack((bk[:, None, :] + _OFFSETS[None]).reshape(-1, 3))))
    dev = o3d.core.Device("CPU:0")
    vbg = o3d.t.geometry.VoxelBlockGrid(
        ["tsdf", "weight"],
        [o3d.core.float32, o3d.core.float32],
        [[1], [1]],
        res,
        BLOCK,
        max(2 * len(around), 64),
        dev,
    )
    hm = vbg.hashmap()
    hm.activate(o3d.core.Tensor.from_numpy(around))
    buf_all = hm.find(o3d.core.Tensor.from_numpy(around))[0].numpy()
    buf_occ = hm.find(o3d.core.Tensor.from_numpy(np.ascontiguousarray(bk)))[0].numpy()
    tsdf = hm.value_tensor(0).numpy()
    weight = hm.value_tensor(1).numpy()
    tsdf[buf_all] = 1.0
    weight[buf_all] = 1.0
    # Our blocks are [x][y][z]; Open3D's are [z][y][x].
    inside = mask.reshape(-1, BLOCK, BLOCK, BLOCK).transpose(0, 3, 2, 1)
    tsdf[buf_occ] = np.where(inside, -1.0, 1.0)[..., None].astype(np.float32)
    tm = vbg.extract_triangle_mesh(weight_threshold=0.5)
    mesh = tm.to_legacy()
    if len(mesh.triangles) == 0:
        return mesh
    mesh.translate(np.full(3, 0.5 * res))  # Open3D voxels sit at k * res, ours at (k + 0.5) * res
    if smooth_iterations > 0:
        mesh = mesh.filter_smooth_taubin(number_of_iterations=smooth_iterations)
    mesh.compute_vertex_normals()
    mesh.compute_triangle_normals()
    if color_by_height:
        from matplotlib import colormaps

        z = np.asarray(mesh.vertices)[:, 2]
        span = max(float(z.max() - z.min()), 1e-9)
        rgb = colormaps["viridis"]((z - z.min()) / span)[:, :3]
        mesh.vertex_colors = o3d.utility.Vector3dVector(rgb)
    return mesh


def export_mesh(m, path: Path) -> None:
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise MapError(f"path: mesh format {suffix!r} not supported; use one of {MESH_SUFFIXES}")
    mesh = extract_mesh(m, color_by_height=suffix != ".stl")
    if len(mesh.triangles) == 0:
        raise MapError(f"path: {path} not written: the map has no occupied surface to mesh")
    if not o3d.io.write_triangle_mesh(str(path), mesh):
        raise MapError(f"path: Open3D could not write {path}")


def export_points(m, path: Path) -> None:
    suffix = path.suffix.lower()
    if suffix not in POINT_SUFFIXES:
        raise MapError(f"path: point format {suffix!r} not supported; use one of {POINT_SUFFIXES}")
    pts = m.occupied_points()
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    if not o3d.io.write_point_cloud(str(path), pc):
        raise MapError(f"path: Open3D could not write {path}")
