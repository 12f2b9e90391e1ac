"""The NumPy carving that the compiled kernels replaced (``mapper.voxel.carving`` and
``frames.frame_contribution`` at cee75fd), kept as the reference that
``tests/test_carving_kernels.py`` holds them to, bit for bit. Only renamed and stripped of
threads; the definitions live in ``mapper/voxel/carving.py``'s docstring.
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import lru_cache

import numpy as np

from mapper.voxel.config import MapError, SonarFan
from mapper.voxel.store import _LOCAL, BLOCK, BLOCK_VOXELS, BlockMasks, keys_to_blocks, union_blocks

_SQRT3_2 = float(np.sqrt(3.0) / 2)
_CHUNK_VOXELS = 65_536  # per pass: the float32 temporaries stay in the core's L2 cache
_MAX_BOX_BLOCKS = 8_000_000


def _fan_bounds(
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


def _lobe(fan: SonarFan) -> float:
    """Half-width (rad) of the bearing interval one beam answers for."""
    half_spacing = _half_beam(fan.bearings) if len(fan.bearings) > 1 else 1e-9
    return max(half_spacing, 0.5 * fan.beam_width)


def _beam_span(
    lo: np.ndarray, hi: np.ndarray, theta: np.ndarray, bearings: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """First and last beam whose centre lies in ``[lo, hi]`` (rad), by table lookup; an
    empty span (a gap wider than the lobe in an uneven bearing table) becomes the beam
    nearest ``theta``."""
    b = bearings.astype(np.float32)
    j0 = _beam_of(lo, bearings)
    j0 += b[j0] < lo
    j1 = _beam_of(hi, bearings)
    j1 -= b[j1] > hi
    n = len(bearings)
    np.clip(j0, 0, n - 1, out=j0)
    np.clip(j1, 0, n - 1, out=j1)
    empty = np.flatnonzero(j0 > j1)
    if len(empty):
        near = _beam_of(np.asarray(theta)[empty], bearings)
        j0[empty] = near
        j1[empty] = near
    return j0, j1


def _carve_limits(fan: SonarFan, margin: float) -> np.ndarray:
    """Per beam, the range (m) before which the beam proves space empty (-1: nowhere)."""
    limit = np.minimum(fan.first_return, fan.max_range) - fan.range_resolution - margin
    return np.where(limit > fan.min_range, limit, -1.0)


def reference_carve_fan(
    fan: SonarFan, T_map_body: np.ndarray, resolution: float, margin: float
) -> BlockMasks:
    """Voxels one sonar fan proves empty at body pose ``T_map_body`` (map frame), by the
    conservative test of the module docstring."""
    T = T_map_body @ fan.T_body_sonar
    limit = _carve_limits(fan, margin)
    rho_v = _SQRT3_2 * resolution
    reach = float(limit.max())
    if reach <= fan.min_range + 2 * rho_v:
        return BlockMasks.empty()
    R = T[:3, :3]
    t = T[:3, 3]
    lo, hi = _fan_bounds(fan, T, reach)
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
    lobe = _lobe(fan)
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
    # Beams whose lobes a block can reach (the whole fan if it straddles the sonar's z
    # axis); range-min/max over them by sparse tables.
    wide = rxy <= rho
    j0, j1 = _beam_span(theta - ang_xy - lobe, theta + ang_xy + lobe, theta, b)
    j0 = np.where(wide, 0, j0)
    j1 = np.where(wide, len(b) - 1, j1)
    tables = _SpanTables(limit)
    lim_min, lim_max = tables.min(j0, j1), tables.max(j0, j1)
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
        keys, masks = _carve_blocks(fan, R, t, tables, reach, resolution, bk[s0 : s0 + per])
        out_keys.append(keys)
        out_masks.append(masks)
    return BlockMasks(np.concatenate(out_keys), np.concatenate(out_masks))


class _SpanTables:
    """Range-minimum and -maximum of one per-beam array over beam spans ``[j0, j1]``:
    sparse tables (levels x beams), so each query is two gathers, O(1)."""

    def __init__(self, values: np.ndarray) -> None:
        v = np.asarray(values, np.float64)
        mins, maxs = [v], [v]
        k = 1
        while 2 * k <= len(v):
            mins.append(np.minimum(mins[-1][:-k], mins[-1][k:]))
            maxs.append(np.maximum(maxs[-1][:-k], maxs[-1][k:]))
            k *= 2
        n = len(v)
        self._n = n
        self._min = np.full((len(mins), n), np.inf)
        self._max = np.full((len(maxs), n), -np.inf)
        for lv, (a, c) in enumerate(zip(mins, maxs, strict=True)):
            self._min[lv, : len(a)] = a
            self._max[lv, : len(c)] = c
        self._min = self._min.ravel()
        self._max = self._max.ravel()

    def _index(self, j0: np.ndarray, j1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        span = np.maximum(j1 - j0 + 1, 1)
        level = np.log2(span).astype(np.intp)  # floor for positive integers
        row = level * self._n
        return row + j0, row + (j1 - (1 << level) + 1)

    def min(self, j0: np.ndarray, j1: np.ndarray) -> np.ndarray:
        a, c = self._index(j0, j1)
        return np.minimum(self._min[a], self._min[c])

    def max(self, j0: np.ndarray, j1: np.ndarray) -> np.ndarray:
        a, c = self._index(j0, j1)
        return np.maximum(self._max[a], self._max[c])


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
    theta = np.asarray(theta, np.float32)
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
    tables: _SpanTables,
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
    rxy2 = X * X
    rxy2 += Y * Y
    r2 = Z * Z
    r2 += rxy2
    rv = _SQRT3_2 * res
    half_ap = fan.vertical_aperture / 2
    s, c = np.sin(half_ap), np.cos(half_ap)
    # The sphere inside the fan, by squared distances: r + rho < reach, r - rho >= min
    # range, and sin(a) r_xy - cos(a) |z| >= rho (its distance to the aperture's edge).
    cand = r2 < np.float32((reach - rv) ** 2)
    cand &= r2 >= np.float32((fan.min_range + rv) ** 2)
    cand &= rxy2 > np.float32(rv * rv)
    zc = np.abs(Z)
    zc *= np.float32(c)
    zc += np.float32(rv)
    zc *= zc
    cand &= rxy2 * np.float32(s * s) >= zc
    idx = np.flatnonzero(cand)
    mask = np.zeros(cand.shape, bool)
    if len(idx):
        x, y = X.ravel()[idx], Y.ravel()[idx]
        theta = np.arctan2(y, x)
        a = np.arcsin(np.minimum(np.float32(1), np.float32(rv) / np.sqrt(rxy2.ravel()[idx])))
        b = fan.bearings
        half_bw = _half_beam(b) if len(b) > 1 else 1e-9
        inside = (theta - a >= b[0] - half_bw) & (theta + a <= b[-1] + half_bw)
        lobe = _lobe(fan)
        j0, j1 = _beam_span(theta - a - lobe, theta + a + lobe, theta, b)
        r = np.sqrt(r2.ravel()[idx])
        free = inside & (r + np.float32(rv) < tables.min(j0, j1))
        mask.ravel()[idx[free]] = True
    touched = mask.any(axis=1)
    return bk[touched].astype(np.int32), mask[touched]


def reference_fan_veto(
    fan: SonarFan,
    T_map_body: np.ndarray,
    centres_map: np.ndarray,
    resolution: float,
    margin: float,
    depth: float = 0.0,
) -> np.ndarray:
    """(M,) bool: the voxels (centres (M, 3), map frame) in which one of this fan's
    detections may lie, so no fan of the same frame may carve them.

    A voxel is vetoed when its bounding sphere overlaps the fan's aperture and its range
    interval, widened by one range bin and the margin, meets ``[R, R + depth]`` for the
    first return R of a beam whose lobe overlaps the sphere's bearings (between the least
    and the greatest such first return, which is conservative where the beams disagree).
    ``depth`` (m) covers the object behind its leading edge, which this fan cannot see."""
    out = np.zeros(len(centres_map), bool)
    fr = fan.first_return
    seen = np.isfinite(fr) & (fr <= fan.max_range)
    runs = fan.detections
    if not (seen.any() or len(runs)) or len(centres_map) == 0:
        return out
    if len(runs):
        r_min, r_max = float(runs[:, 1].min()), float(runs[:, 2].max())
    else:
        r_min, r_max = float(fr[seen].min()), float(fr[seen].max())
    T = T_map_body @ fan.T_body_sonar
    rv = np.float32(_SQRT3_2 * resolution)
    tol = rv + np.float32(fan.range_resolution + margin)
    # sonar-frame centres, p = (c - t) R, without BLAS (its threads stall on a busy machine)
    d = (centres_map - T[:3, 3]).astype(np.float32)
    R = T[:3, :3].astype(np.float32)
    x = d[:, 0] * R[0, 0] + d[:, 1] * R[1, 0] + d[:, 2] * R[2, 0]
    y = d[:, 0] * R[0, 1] + d[:, 1] * R[1, 1] + d[:, 2] * R[2, 1]
    z = d[:, 0] * R[0, 2] + d[:, 1] * R[1, 2] + d[:, 2] * R[2, 2]
    rxy = np.sqrt(x * x + y * y)
    half_ap = fan.vertical_aperture / 2
    # sphere meets the aperture: its centre within rho of the region |elevation| <= a
    cand = np.float32(np.cos(half_ap)) * np.abs(z) - np.float32(np.sin(half_ap)) * rxy <= rv
    idx = np.flatnonzero(cand)
    r = np.sqrt(rxy[idx] ** 2 + z[idx] ** 2)
    near_range = (r + tol >= r_min) & (r - tol <= r_max + depth)
    idx, r = idx[near_range], r[near_range]
    if len(idx) == 0:
        return out
    theta = np.arctan2(y[idx], x[idx])
    a = np.arcsin(np.minimum(np.float32(1), rv / np.maximum(rxy[idx], np.float32(1e-9))))
    b = fan.bearings
    lobe = _lobe(fan)
    near = (theta + a >= b[0] - lobe) & (theta - a <= b[-1] + lobe)
    j0, j1 = _beam_span(theta - a - lobe, theta + a + lobe, theta, b)
    if len(runs):
        out[idx] = near & _DetectionTable(fan, depth).any(j0, j1, r - tol, r + tol)
        return out
    lo = _SpanTables(np.where(seen, fr, np.inf)).min(j0, j1)
    hi = _SpanTables(np.where(seen, fr, -np.inf)).max(j0, j1)
    out[idx] = near & (r + tol >= lo) & (r - tol <= hi + np.float32(depth))
    return out


class _DetectionTable:
    """A fan's detection runs, each extended ``depth`` m behind its far end, rasterised on
    a (range cell x beam) grid and summed (a summed-area table), so that "is there a
    detection in beams [j0, j1] between ranges [ra, rb]" takes four lookups per query."""

    def __init__(self, fan: SonarFan, depth: float) -> None:
        runs = fan.detections
        self.cell = fan.range_resolution if fan.range_resolution > 0 else 0.02
        self.r0 = float(fan.min_range)
        n_c = int(np.ceil((fan.max_range + depth - self.r0) / self.cell)) + 2
        n_b = len(fan.bearings)
        beam = runs[:, 0].astype(np.intp)
        c0 = self._cell(runs[:, 1], n_c)
        c1 = self._cell(runs[:, 2] + depth, n_c)
        # every cell of every run: +1 at its start, -1 after its end, summed along range
        edge = np.zeros((n_c + 1, n_b), np.int32)
        np.add.at(edge, (c0, beam), 1)
        np.add.at(edge, (c1 + 1, beam), -1)
        # explicit int32 sums: numpy's default (bool -> int64) accumulation is ~8x slower here
        marked = (np.cumsum(edge[:-1], axis=0, dtype=np.int32) > 0).astype(np.int32)
        self.sat = np.zeros((n_c + 1, n_b + 1), np.int32)
        self.sat[1:, 1:] = marked.cumsum(axis=0, dtype=np.int32).cumsum(axis=1, dtype=np.int32)
        self.n_c = n_c

    def _cell(self, r: np.ndarray, n_c: int) -> np.ndarray:
        return np.clip(np.floor((r - self.r0) / self.cell), 0, n_c - 1).astype(np.intp)

    def any(self, j0: np.ndarray, j1: np.ndarray, ra: np.ndarray, rb: np.ndarray) -> np.ndarray:
        """(M,) bool: a marked cell in beams [j0, j1] and ranges [ra, rb] (m)."""
        ca, cb = self._cell(ra, self.n_c), self._cell(rb, self.n_c) + 1
        S = self.sat
        return (S[cb, j1 + 1] - S[ca, j1 + 1] - S[cb, j0] + S[ca, j0]) > 0


def reference_frame_contribution(
    T_map_body: np.ndarray,
    points_body: np.ndarray,
    fans: Sequence[SonarFan],
    resolution: float,
    margin: float,
    veto_depth: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Block keys (T, 3) and hit / miss masks (T, 512) of one frame at ``T_map_body``.
    ``veto_depth`` (m) is how far behind its first return a fan's detection keeps the other
    fans from carving."""
    pts = points_body @ T_map_body[:3, :3].T + T_map_body[:3, 3]
    hit_keys = np.floor(pts / resolution).astype(np.int32)
    hk, (hm,) = keys_to_blocks(hit_keys)

    carved = [reference_carve_fan(f, T_map_body, resolution, margin) for f in fans]
    bkeys, masks = union_blocks(BlockMasks(hk, hm), *carved)
    hit = masks[0]
    free = np.zeros_like(hit)
    for m in masks[1:]:
        free |= m
    free &= ~hit
    if len(fans) > 1:
        # What one sonar proves empty may hold what another detected: each fan's
        # detections veto the voxels they may lie in (mapper.voxel.carving.fan_veto). A fan
        # never vetoes what it carved itself, so only the others' voxels are tested.
        vetoed = np.zeros_like(free)
        for f, own in zip(fans, masks[1:], strict=True):
            rows, cols = np.nonzero(free & ~own)
            centres = ((bkeys[rows] << 3) + _LOCAL[cols] + 0.5) * resolution
            v = reference_fan_veto(f, T_map_body, centres, resolution, margin, veto_depth)
            vetoed[rows[v], cols[v]] = True
        free &= ~vetoed
    return bkeys, hit, free
