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

from functools import lru_cache

import numpy as np

from mapper.voxel.config import MapError, SonarFan
from mapper.voxel.store import _LOCAL, BLOCK, BLOCK_VOXELS, BlockMasks

_CHUNK_VOXELS = 65_536  # per pass: the float32 temporaries stay in the core's L2 cache
_MAX_BOX_BLOCKS = 8_000_000


def fan_bounds(
    fan: SonarFan, T_map_sonar: np.ndarray, reach: float
) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned map-frame bounds (m) of the fan out to ``reach`` metres."""
    b = fan.bearings
    half_bw = _half_beam(b) if len(b) > 1 else 0.0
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
    """Voxels made free by one sonar fan at body pose ``T_map_body`` (map frame).

    Two levels: the 8^3 blocks of the fan's bounding box are first tested with their
    bounding sphere against the range, elevation and bearing limits (conservatively),
    then every voxel of the surviving blocks is tested exactly."""
    T = T_map_body @ fan.T_body_sonar
    limit = np.minimum(fan.first_return, fan.max_range) - margin
    limit = np.where(limit > fan.min_range, limit, -1.0)
    reach = float(limit.max())
    if reach <= fan.min_range:
        return BlockMasks.empty()
    R = T[:3, :3]
    t = T[:3, 3]
    lo, hi = fan_bounds(fan, T, reach)
    blo = np.floor(lo / resolution).astype(np.int64) >> 3
    bhi = np.floor(hi / resolution).astype(np.int64) >> 3
    n_blocks = int(np.prod(bhi - blo + 1))
    if n_blocks > _MAX_BOX_BLOCKS:
        raise MapError(
            f"fans: a fan reaching {reach:.1f} m spans {n_blocks} blocks at resolution "
            f"{resolution} m (limit {_MAX_BOX_BLOCKS}); lower max_range or coarsen the map"
        )
    axes = [np.arange(a, b + 1) for a, b in zip(blo, bhi, strict=True)]
    bk = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    # block centres in the sonar frame and the blocks' bounding radius
    pc = ((bk * BLOCK + BLOCK / 2) * resolution - t) @ R
    rho = np.sqrt(3.0) * BLOCK / 2 * resolution
    rc = np.sqrt((pc * pc).sum(axis=1))
    rxy = np.hypot(pc[:, 0], pc[:, 1])
    b = fan.bearings
    half_bw = _half_beam(b) if len(b) > 1 else 1e-9
    half_ap = fan.vertical_aperture / 2
    with np.errstate(invalid="ignore", divide="ignore"):
        ang = np.arcsin(np.minimum(1.0, rho / rc))
        ang_xy = np.arcsin(np.minimum(1.0, rho / rxy))
        elev = np.arcsin(np.clip(pc[:, 2] / rc, -1, 1))
    theta = np.arctan2(pc[:, 1], pc[:, 0])
    keep = (rc - rho < reach) & (rc + rho >= fan.min_range)
    keep &= (rc <= rho) | (np.abs(elev) - ang <= half_ap)
    keep &= (rxy <= rho) | (
        (theta + ang_xy >= b[0] - half_bw) & (theta - ang_xy <= b[-1] + half_bw)
    )
    # Beams a block can reach: nearest beams of its azimuth interval (whole fan if the
    # block straddles the sonar's z axis); range-min/max over them by sparse tables.
    edges = (b[1:] + b[:-1]) / 2
    wide = rxy <= rho
    j0 = np.where(wide, 0, np.searchsorted(edges, theta - ang_xy))
    j1 = np.where(wide, len(b) - 1, np.searchsorted(edges, theta + ang_xy))
    lim_min, lim_max = _range_min_max(limit, j0, j1)
    keep &= rc - rho < lim_max
    full = keep & ~wide & (rc > rho)
    full &= rc - rho >= fan.min_range
    full &= np.abs(elev) + ang <= half_ap
    full &= (theta - ang_xy >= b[0] - half_bw) & (theta + ang_xy <= b[-1] + half_bw)
    full &= rc + rho < lim_min
    part = keep & ~full
    out_keys = [bk[full].astype(np.int32)]
    out_masks = [np.ones((int(full.sum()), BLOCK_VOXELS), bool)]
    bk = bk[part]
    per = max(1, _CHUNK_VOXELS // BLOCK_VOXELS)
    for s0 in range(0, len(bk), per):
        keys, masks = _carve_blocks(fan, R, t, limit, reach, resolution, bk[s0 : s0 + per])
        out_keys.append(keys)
        out_masks.append(masks)
    return BlockMasks(np.concatenate(out_keys), np.concatenate(out_masks))


def _range_min_max(
    values: np.ndarray, j0: np.ndarray, j1: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """min and max of ``values[j0 : j1 + 1]`` for every pair (sparse tables, O(1) each)."""
    mins, maxs = [values], [values]
    k = 1
    while 2 * k <= len(values):
        mins.append(np.minimum(mins[-1][:-k], mins[-1][k:]))
        maxs.append(np.maximum(maxs[-1][:-k], maxs[-1][k:]))
        k *= 2
    span = np.maximum(j1 - j0 + 1, 1)
    level = np.floor(np.log2(span)).astype(int)
    lo = np.empty(len(j0))
    hi = np.empty(len(j0))
    for lv in np.unique(level):
        sel = level == lv
        w = 1 << lv
        a, c = j0[sel], j1[sel] - w + 1
        lo[sel] = np.minimum(mins[lv][a], mins[lv][c])
        hi[sel] = np.maximum(maxs[lv][a], maxs[lv][c])
    return lo, hi


def _half_beam(bearings: np.ndarray) -> float:
    """Half the median beam spacing (rad) of a bearing table (at least two beams)."""
    return _half_beam_of(np.ascontiguousarray(bearings, np.float64).tobytes())


@lru_cache(maxsize=16)
def _half_beam_of(bearings_bytes: bytes) -> float:
    return 0.5 * float(np.median(np.diff(np.frombuffer(bearings_bytes, dtype=np.float64))))


@lru_cache(maxsize=16)
def _beam_table(bearings_bytes: bytes) -> tuple[np.ndarray, float, float, np.ndarray]:
    """Beam lookup of one bearing table: padded edges ``E`` (float32, -inf/+inf at both
    ends), the table's start and cells per radian, and ``lut[c]`` = the beam of the lower
    bound of cell ``c``. The cells are a quarter of the narrowest beam, so a bearing is at
    most one beam from its cell's entry and one comparison each way makes it exact: the
    same index as ``np.searchsorted(edges, theta)``, without a binary search per voxel."""
    b = np.frombuffer(bearings_bytes, dtype=np.float64)
    edges = ((b[1:] + b[:-1]) / 2).astype(np.float32)
    step = float(np.diff(b).min()) / 4
    lo = float(b[0]) - 2 * float(np.diff(b[:2])[0]) - step
    n = int(np.ceil((float(b[-1]) - lo) / step)) + 8
    cells = (lo + step * np.arange(n)).astype(np.float32)
    lut = np.searchsorted(edges, cells).astype(np.intp)
    E = np.concatenate([[-np.inf], edges, [np.inf]]).astype(np.float32)
    return E, lo, 1.0 / step, lut


def _beam_of(theta: np.ndarray, bearings: np.ndarray) -> np.ndarray:
    """``np.searchsorted(edges, theta)`` (edges: float32 mid-bearings) by table lookup.
    Exact for bearings inside the fan; outside it the index is clipped to a valid beam."""
    if len(bearings) < 2:
        return np.zeros(len(theta), np.intp)
    E, lo, inv, lut = _beam_table(np.ascontiguousarray(bearings, np.float64).tobytes())
    c = ((theta - np.float32(lo)) * np.float32(inv)).astype(np.intp)
    np.clip(c, 0, len(lut) - 1, out=c)
    e = lut[c]  # candidate beam; E is shifted by one: E[e + 1] = edges[e]
    e += theta > E[e + 1]
    e -= theta <= E[e]
    np.clip(e, 0, len(bearings) - 1, out=e)
    return e


def _carve_blocks(
    fan: SonarFan,
    R: np.ndarray,
    t: np.ndarray,
    limit: np.ndarray,
    reach: float,
    res: float,
    bk: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    # voxel centre in the sonar frame: R^T((8 bk + 0.5) res - t) + R^T(local res)
    base = (((bk * BLOCK + 0.5) * res - t) @ R).astype(np.float32)
    lr = ((_LOCAL * res) @ R).astype(np.float32)
    X = base[:, 0, None] + lr[None, :, 0]
    Y = base[:, 1, None] + lr[None, :, 1]
    Z = base[:, 2, None] + lr[None, :, 2]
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
    mask = np.zeros(cand.shape, bool)
    if len(idx):
        theta = np.arctan2(Y.ravel()[idx], X.ravel()[idx])
        b = fan.bearings
        half_bw = _half_beam(b) if len(b) > 1 else 1e-9
        inside = (theta >= b[0] - half_bw) & (theta <= b[-1] + half_bw)
        beam = _beam_of(theta, b)
        lim2 = np.where(limit > 0, limit * limit, -1.0).astype(np.float32)
        free = inside & (r2.ravel()[idx] < lim2[beam])
        mask.ravel()[idx[free]] = True
    touched = mask.any(axis=1)
    return bk[touched].astype(np.int32), mask[touched]
