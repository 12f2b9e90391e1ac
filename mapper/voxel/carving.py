"""Sonar free-space carving by projective integration.

Every dark cell of a sonar image says that the whole elevation arc of that (range, bearing)
cell is empty: the space-carving idea of Aykin and Guerneve cited in Section II-B of
McConnell, Martin & Englot, "Fusing Concurrent Orthogonal Wide-aperture Sonar Images for
Dense Underwater 3D Reconstruction" (IROS 2020). Instead of stepping along rays, we take the
voxels of the fan's bounding box, express their centres in the sonar frame as (range,
bearing, elevation) and look the beam up, all vectorised:

    free  <=>  min_range <= r < first_return[beam] - margin   (never behind a surface)
               and |elevation| <= vertical_aperture / 2 and the bearing lies in the fan.

Elevation is tested without trigonometry (z^2 <= sin^2(a/2) r^2) and ``arctan2`` runs only
on the voxels that pass the range and elevation tests. The bounding box is aligned to the
store's 8^3 blocks so the result is produced directly as block masks.
"""

from __future__ import annotations

import numpy as np

from mapper.voxel.config import SonarFan
from mapper.voxel.store import BLOCK, BLOCK_VOXELS, BlockMasks

_CHUNK_VOXELS = 4_000_000


def fan_bounds(
    fan: SonarFan, T_map_sonar: np.ndarray, reach: float
) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned map-frame bounds (m) of the fan out to ``reach`` metres."""
    b = fan.bearings
    half_bw = 0.5 * float(np.median(np.diff(b))) if len(b) > 1 else 0.0
    th = np.linspace(b[0] - half_bw, b[-1] + half_bw, 65)
    ph = np.linspace(-fan.vertical_aperture / 2, fan.vertical_aperture / 2, 9)
    TH, PH = np.meshgrid(th, ph, indexing="ij")
    cp = np.cos(PH)
    pts = reach * np.stack([cp * np.cos(TH), cp * np.sin(TH), np.sin(PH)], axis=-1).reshape(-1, 3)
    pts = np.vstack([pts, np.zeros((1, 3))])
    # Sampling the cap at 65 x 9 can miss its true extreme by reach * (1 - cos(step / 2)).
    step = max(th[1] - th[0], ph[1] - ph[0])
    pad = reach * (1.0 - np.cos(step / 2)) + 1e-6
    m = pts @ T_map_sonar[:3, :3].T + T_map_sonar[:3, 3]
    return m.min(axis=0) - pad, m.max(axis=0) + pad


def carve_fan(
    fan: SonarFan, T_map_body: np.ndarray, resolution: float, margin: float
) -> BlockMasks:
    """Voxels made free by one sonar fan at body pose ``T_map_body`` (map frame)."""
    T = T_map_body @ fan.T_body_sonar
    limit = np.minimum(fan.first_return, fan.max_range) - margin
    limit = np.where(limit > fan.min_range, limit, -1.0)
    reach = float(limit.max())
    if reach <= fan.min_range:
        return BlockMasks.empty()
    lo, hi = fan_bounds(fan, T, reach)
    blo = np.floor(lo / resolution).astype(np.int64) >> 3
    bhi = np.floor(hi / resolution).astype(np.int64) >> 3
    nb = bhi - blo + 1
    # Split along the axis with most blocks so that each chunk stays bounded.
    axis = int(np.argmax(nb))
    per_slab = int(np.prod(nb)) // nb[axis] * BLOCK_VOXELS
    slabs = max(1, _CHUNK_VOXELS // max(per_slab, 1))
    out_keys, out_masks = [], []
    for s in range(0, int(nb[axis]), slabs):
        b0 = blo.copy()
        n = nb.copy()
        b0[axis] = blo[axis] + s
        n[axis] = min(slabs, int(nb[axis]) - s)
        keys, masks = _carve_box(fan, T, limit, reach, resolution, b0, n)
        if len(keys):
            out_keys.append(keys)
            out_masks.append(masks)
    if not out_keys:
        return BlockMasks.empty()
    return BlockMasks(np.concatenate(out_keys), np.concatenate(out_masks))


def _carve_box(
    fan: SonarFan,
    T: np.ndarray,
    limit: np.ndarray,
    reach: float,
    res: float,
    b0: np.ndarray,
    nb: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    R = T[:3, :3]
    t = T[:3, 3]
    nx, ny, nz = (nb * BLOCK).tolist()
    origin = (b0 * BLOCK + 0.5) * res  # centre of the first voxel, map frame
    base = R.T @ (origin - t)  # that centre in the sonar frame
    # p_sonar(ix, iy, iz) = base + res * (R^T e_x ix + R^T e_y iy + R^T e_z iz)
    ix = np.arange(nx, dtype=np.float32) * np.float32(res)
    iy = np.arange(ny, dtype=np.float32) * np.float32(res)
    iz = np.arange(nz, dtype=np.float32) * np.float32(res)
    coords = []
    for i in range(3):
        c = (
            (np.float32(base[i]) + np.float32(R[0, i]) * ix)[:, None, None]
            + (np.float32(R[1, i]) * iy)[None, :, None]
            + (np.float32(R[2, i]) * iz)[None, None, :]
        )
        coords.append(c)
    X, Y, Z = coords
    r2 = X * X
    r2 += Y * Y
    z2 = Z * Z
    r2 += z2
    s = np.sin(fan.vertical_aperture / 2)
    cand = r2 < np.float32(reach * reach)
    if fan.min_range > 0:
        cand &= r2 >= np.float32(fan.min_range**2)
    cand &= z2 <= np.float32(s * s) * r2
    idx = np.flatnonzero(cand)
    if len(idx) == 0:
        return np.zeros((0, 3), np.int32), np.zeros((0, BLOCK_VOXELS), bool)
    theta = np.arctan2(Y.ravel()[idx], X.ravel()[idx])
    b = fan.bearings
    half_bw = 0.5 * float(np.median(np.diff(b))) if len(b) > 1 else 1e-9
    inside = (theta >= b[0] - half_bw) & (theta <= b[-1] + half_bw)
    edges = ((b[1:] + b[:-1]) / 2).astype(np.float32)
    beam = np.searchsorted(edges, theta)
    lim2 = np.where(limit > 0, limit * limit, -1.0).astype(np.float32)
    free = inside & (r2.ravel()[idx] < lim2[beam])
    mask = np.zeros(nx * ny * nz, bool)
    mask[idx[free]] = True
    blocks = (
        mask.reshape(nb[0], BLOCK, nb[1], BLOCK, nb[2], BLOCK)
        .transpose(0, 2, 4, 1, 3, 5)
        .reshape(-1, BLOCK_VOXELS)
    )
    touched = np.flatnonzero(blocks.any(axis=1))
    rel = np.stack(np.unravel_index(touched, tuple(nb)), axis=1)
    return (rel + b0).astype(np.int32), blocks[touched]
