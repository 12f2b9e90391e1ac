"""The per-voxel carving test of the blocks that block pruning left undecided, compiled
with numba (the test itself is defined in :mod:`mapper.voxel.carving`).

Why compiled: in NumPy the test made about thirty passes over every voxel of those blocks
(hundreds of thousands per frame), each with its float32 temporaries; it was the largest
part of a frame's contribution. Here a vectorised loop rejects most voxels by range and
aperture; of the candidates left, three quarters (on the pier dive) are shown not free
from an estimate of their bearing, before NumPy computes it (:func:`_drop_unfree`); of the
rest, one beam near the bearing (found by arithmetic) settles most of those behind a
first return, and only the others look up their span of beams.

Bit for bit the NumPy form: the same float32 operations in the same order (numba does
not contract them into fused multiply-adds without ``fastmath``), constants rounded to
float32 where NumPy rounded Python floats, and float64 comparisons where NumPy compared
with float64 scalars. The bearing and the half angle stay NumPy's ``arctan2`` and
``arcsin``, between the two loops: its float32 kernels (SIMD, SVML where available) round
differently from the C library that numba calls, and one ulp decides a voxel on the
region's boundary. The estimate only ever drops a candidate that the exact test would
leave unmarked, so it changes no voxel.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from mapper.voxel.beam_index import (
    BeamTable,
    SpanTables,
    beam_of,
    guess_beam,
    lobe_beams,
    span_min,
)
from mapper.voxel.config import SonarFan
from mapper.voxel.scratch import scratch
from mapper.voxel.store import _LOCAL, BLOCK, BLOCK_VOXELS

_SQRT3_2 = float(np.sqrt(3.0) / 2)
# m added to a block's bound before the range test: far above float32 rounding at the
# fan's reach (~1e-6 m), so the bound never drops a voxel the exact test would carve.
_BOUND_SLACK_M = 1e-3
# Blocks per pass: the pass's float32 arrays stay in the core's L2 cache. The chunks are
# also what the float64 products below see, as in the NumPy form (same rounding).
_CHUNK_BLOCKS = 65_536 // BLOCK_VOXELS
# m a voxel centre may lie outside the plane of the fan's outer beam edge and still be a
# candidate: far above float32 rounding of the products (~1e-6 m at the fan's reach) and of
# arctan2 (1 ulp), so the wedge test never drops a voxel whose bearing is inside the edges.
_WEDGE_SLACK_M = 1e-4
# rad by which :func:`_drop_unfree` widens or narrows the intervals of an estimated
# bearing: the estimate's error (at most 1.2e-5 rad in float32, tested) plus the float32
# rounding of the exact form's interval ends (~1e-6 rad), with room to spare.
ESTIMATE_MARGIN_RAD = 4e-5


def carve_voxels(
    fan: SonarFan,
    R: np.ndarray,
    t: np.ndarray,
    beams: BeamTable,
    limits: SpanTables,
    reach: float,
    res: float,
    half_beam: float,
    lobe: float,
    bk: np.ndarray,
    bound: np.ndarray,
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Block keys (K, 3) int32 and masks (K, 512) of the voxels of blocks ``bk`` (P, 3) that
    the fan proves empty, keeping the blocks with at least one, as lists of chunks. ``R``,
    ``t``: the sonar's map-frame rotation and position; ``limits``: span tables of the
    beams' carve limits (m); ``reach`` (m) the largest limit; ``bound`` (P,) each block's
    greatest limit over the beams it reaches (m; :func:`classify_blocks`), which no voxel
    of it beyond is tested against; ``half_beam``, ``lobe`` (rad) as in
    :mod:`mapper.voxel.carving`."""
    lr = ((_LOCAL * res) @ R).astype(np.float32)  # voxel offsets in the sonar frame
    rv = _SQRT3_2 * res
    half_ap = fan.vertical_aperture / 2
    s, c = np.sin(half_ap), np.cos(half_ap)
    reach2 = np.float32((reach - rv) ** 2)
    # Most voxels of a block that is carved in part lie behind what its beams saw: the
    # block's own bound leaves them out before their bearings are computed.
    reach2_b = np.minimum(
        reach2, (np.maximum(bound - rv + _BOUND_SLACK_M, 0.0) ** 2).astype(np.float32)
    )
    b = fan.bearings
    edge_lo, edge_hi = b[0] - half_beam, b[-1] + half_beam
    sphere = (
        np.float32((fan.min_range + rv) ** 2),
        np.float32(rv * rv),
        np.float32(c),
        np.float32(rv),
        np.float32(s * s),
        *_wedge(edge_lo, edge_hi),
    )
    lobes = (edge_lo, edge_hi, np.float32(lobe), np.float32(rv), beams, limits)
    cap = min(len(bk), _CHUNK_BLOCKS) * BLOCK_VOXELS
    cand = (
        scratch("carve.idx", cap, np.int64),
        *[scratch(f"carve.{v}", cap, np.float32) for v in "xyqr"],
    )
    keys, masks = [], []
    for s0 in range(0, len(bk), _CHUNK_BLOCKS):
        chunk = bk[s0 : s0 + _CHUNK_BLOCKS]
        # voxel centre in the sonar frame: R^T((8 bk + 0.5) res - t) + R^T(local res)
        base = (((chunk * BLOCK + 0.5) * res - t) @ R).astype(np.float32)
        k = _sphere_candidates(base, lr, reach2_b[s0 : s0 + _CHUNK_BLOCKS], *sphere, *cand)
        k = _drop_unfree(k, *cand, *lobes)
        idx, x, y, q, r = (c[:k] for c in cand)
        mask = np.zeros((len(chunk), BLOCK_VOXELS), bool)
        if k:
            # outputs apart from the inputs: NumPy may pick another loop for overlapping ones
            theta = np.arctan2(y, x, out=scratch("carve.theta", k, np.float32))
            a = np.arcsin(q, out=scratch("carve.a", k, np.float32))
            work = [scratch(f"carve.{v}", k, np.float32) for v in ("lo", "hi", "end")]
            work.append(scratch("carve.order", k, np.int64))
            _mark_free(mask.reshape(-1), idx, theta, a, r, *lobes, *work)
        touched = mask.any(axis=1)
        keys.append(chunk[touched].astype(np.int32))
        masks.append(mask[touched])
    return keys, masks


def _wedge(edge_lo: float, edge_hi: float) -> tuple[np.float32, ...]:
    """The outer beams' edges (rad) as the cosines and sines of :func:`_sphere_candidates`'
    wedge test, and its tolerance (m); infinite (no test) for a fan of half a turn or
    more, which is no convex wedge."""
    if edge_hi - edge_lo >= np.pi:
        return (np.float32(0),) * 4 + (np.float32(np.inf),)
    return (
        np.float32(np.cos(edge_lo)),
        np.float32(np.sin(edge_lo)),
        np.float32(np.cos(edge_hi)),
        np.float32(np.sin(edge_hi)),
        np.float32(_WEDGE_SLACK_M),
    )


@numba.njit(cache=True, nogil=True)
def _sphere_candidates(
    base, lr, reach2, min2, rv2, cos_ap, rv, sin2_ap, cos_lo, sin_lo, cos_hi, sin_hi, slack,
    idx, xs, ys, qs, rs,
):  # fmt: skip
    """Voxels (base (P, 3) + lr (512, 3), float32 sonar frame) whose bounding sphere (radius
    ``rv``) lies within range and aperture, tested on squared distances: range below
    ``sqrt(reach2[p])`` for block ``p``, at least ``sqrt(min2)``, off the z axis,
    ``sin(a) r_xy - cos(a) |z| >= rv``, and the centre at most ``slack`` outside either
    plane of the outer beams' edges (:func:`_wedge`): the carving test needs the bearing
    between them, and an eighth of the voxels left had it outside, behind the fan's sides.
    Writes their flat indices (p * 512 + l), x, y, ``min(1, rv / r_xy)`` (the sine of the
    sphere's half angle in bearing) and range to the front of ``idx``, ``xs``, ``ys``,
    ``qs``, ``rs`` (room for P * 512); returns how many."""
    n_loc = lr.shape[0]
    lx, ly, lz = lr[:, 0].copy(), lr[:, 1].copy(), lr[:, 2].copy()
    ok = np.empty(n_loc, np.bool_)
    one = np.float32(1)
    k = 0
    for p in range(base.shape[0]):
        bx, by, bz = base[p, 0], base[p, 1], base[p, 2]
        reach2_p = reach2[p]
        for j in range(n_loc):  # the test alone, without branches: it vectorises
            x = bx + lx[j]
            y = by + ly[j]
            z = bz + lz[j]
            rxy2 = x * x + y * y
            r2 = z * z + rxy2
            zc = abs(z) * cos_ap + rv
            above_lo = y * cos_lo - x * sin_lo  # the distance (m) beyond each edge's
            below_hi = x * sin_hi - y * cos_hi  # plane, positive inside the wedge
            ok[j] = (
                (r2 < reach2_p)
                & (r2 >= min2)
                & (rxy2 > rv2)
                & (rxy2 * sin2_ap >= zc * zc)
                & (above_lo >= -slack)
                & (below_hi >= -slack)
            )
        for j in range(n_loc):
            if ok[j]:
                x = bx + lx[j]
                y = by + ly[j]
                z = bz + lz[j]
                rxy2 = x * x + y * y
                idx[k] = p * n_loc + j
                xs[k] = x
                ys[k] = y
                qs[k] = min(one, rv / np.sqrt(rxy2))
                rs[k] = np.sqrt(z * z + rxy2)
                k += 1
    return k


@numba.njit(cache=True, nogil=True, inline="always")
def bearing_estimate(y, x):
    """``arctan2(y, x)`` (rad, float32 in and out) within 1.2e-5 rad, without a library
    call: the odd polynomial of Abramowitz & Stegun 4.4.49 (error 1e-5 rad) on the octant."""
    ax, ay = abs(x), abs(y)
    t = min(ax, ay) / max(ax, ay)
    s = t * t
    p = np.float32(0.0208351)
    p = p * s + np.float32(-0.0851330)
    p = p * s + np.float32(0.1801410)
    p = p * s + np.float32(-0.3302995)
    p = (p * s + np.float32(0.9998660)) * t
    p = np.float32(np.pi / 2) - p if ay > ax else p
    p = np.float32(np.pi) - p if x < 0 else p
    return np.float32(math.copysign(p, y))  # as arctan2: -pi for y = -0.0, x < 0


@numba.njit(cache=True, nogil=True)
def _drop_unfree(n, idx, xs, ys, qs, rs, edge_lo, edge_hi, lobe, rv, beams, limits):
    """Compact the ``n`` candidates of :func:`_sphere_candidates` in place to those that
    :func:`_mark_free` might mark; returns how many. Dropped, from an estimate ``th`` of the
    bearing: those whose bearing lies outside the outer beams' edges, and those whose range
    reaches the least carve limit of beams ``e - w .. e + w`` around the nearest beam ``e``,
    where all of those beams are checked to lie inside the lobe interval by the margin (the
    half angle ``arcsin(q)`` is at least ``q``): the exact test's span holds them, so its
    least limit is no greater, and it leaves the candidate unmarked. A table that
    :func:`~mapper.voxel.beam_index.beam_of` does not map onto its own beams keeps all."""
    bear = beams.bearings32
    last = len(bear) - 1
    if last < 1 or not beams.own_beams:
        return n
    eps = np.float32(ESTIMATE_MARGIN_RAD)
    per_rad, half = beams.beams_per_rad, np.float32(0.5)
    lo_edge, hi_edge = np.float32(edge_lo), np.float32(edge_hi)
    m = 0
    for k in range(n):  # no branch: a table lookup in a branch costs reference counting
        x, y, q, r = xs[k], ys[k], qs[k], rs[k]
        th = bearing_estimate(y, x)
        e = guess_beam(th, beams)
        reach = q + lobe - eps  # the lobe interval is th +- at least this
        w = max(np.intp(reach * per_rad - half), 0)
        j0, j1 = max(e - w, 0), min(e + w, last)
        inside = (bear[j0] >= th - reach) & (bear[j1] <= th + reach)
        unfree = inside & (r + rv >= span_min(limits, j0, j1))
        out = (th + eps - q < lo_edge) | (th - eps + q > hi_edge)
        idx[m] = idx[k]
        xs[m] = x
        ys[m] = y
        qs[m] = q
        rs[m] = r
        m += not (unfree | out)
    return m


@numba.njit(cache=True, nogil=True)
def _mark_free(
    mask, idx, theta, a, r, edge_lo, edge_hi, lobe, rv, beams, limits, lows, highs, ends, order
):
    """Set ``mask[idx[k]]`` for each candidate whose sphere (bearing ``theta``, half angle
    ``a``, float32) lies within the outer beams' edges (``edge_lo``, ``edge_hi``, float64)
    and ends (range ``r + rv``) before the carve limit of every beam its lobe reaches
    (:func:`mapper.voxel.beam_index.beam_span`). ``lows`` .. ``order`` (room for every
    candidate) keep, between the passes, the lobe interval, the sphere's far side and the
    candidate's index."""
    n, m = len(idx), 0
    # First pass, no table lookup: most candidates lie behind the carve limit of the beam
    # nearest their bearing, and a beam whose centre is in the lobe interval is in the span
    # (beams.own_beams), so the span's least limit is at most its own and the candidate is
    # not free. Only the others need the span's two lookups.
    for k in range(n):
        lo = theta[k] - a[k]
        hi = theta[k] + a[k]
        lo_lobe, hi_lobe, end = lo - lobe, hi + lobe, r[k] + rv
        e = guess_beam(theta[k], beams)
        b = beams.bearings32[e]
        behind = beams.own_beams & (lo_lobe <= b) & (b <= hi_lobe) & (end >= limits.mins[e])
        lows[m], highs[m], ends[m], order[m] = lo_lobe, hi_lobe, end, k
        m += (lo >= edge_lo) & (hi <= edge_hi) & (not behind)
    gaps = 0
    for i in range(m):
        j0, j1 = lobe_beams(lows[i], highs[i], beams)
        least = span_min(limits, j0, j1)
        if j0 <= j1 and ends[i] < least:
            mask[idx[order[i]]] = True
        order[gaps] = order[i]  # spans in a gap of the table: the beam of the bearing
        ends[gaps] = ends[i]
        gaps += j0 > j1
    for i in range(gaps):
        near = beam_of(theta[order[i]], beams)
        if ends[i] < limits.mins[near]:
            mask[idx[order[i]]] = True
