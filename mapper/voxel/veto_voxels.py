"""The per-voxel detection veto (:func:`mapper.voxel.carving.fan_veto`), compiled with
numba, and the detection runs as intervals of marked range cells per beam.

Why compiled: in NumPy the veto made about twenty-five passes over the tens of thousands
of voxels a frame carves, and its summed-area table of the runs (range cells x beams,
0.27 M cells for a 10 m, 512-beam fan) took three ``cumsum`` passes of its own, per fan
and frame; the two were almost half of a frame's contribution. Here one loop finds the
voxels near the fan and a second one tests their beams. The table gave way to the runs'
marked cells as sorted intervals per beam (a sort of the runs' ends, a few thousand): a
query scans the intervals of the few beams it reaches, with the table's answer.

Bit for bit the NumPy form, for the reasons given in :mod:`mapper.voxel.carve_voxels`
(same float32 operations and roundings; ``arctan2`` and ``arcsin`` stay NumPy's).
"""

from __future__ import annotations

import numba
import numpy as np

from mapper.voxel.beam_index import (
    BeamTable,
    beam_of,
    beam_span,
    span_max,
    span_min,
    span_tables,
)
from mapper.voxel.config import SonarFan
from mapper.voxel.scratch import scratch


def veto_voxels(
    fan: SonarFan,
    T_map_sonar: np.ndarray,
    centres_map: np.ndarray,
    resolution: float,
    margin: float,
    depth: float,
    beams: BeamTable,
    lobe: float,
) -> np.ndarray:
    """(M,) bool: the voxels (centres (M, 3), map frame, m) in which one of the fan's
    detections may lie, as defined by :func:`mapper.voxel.carving.fan_veto`; ``lobe``
    (rad) is the fan's beam lobe half-width."""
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
    rv = np.float32(np.sqrt(3.0) / 2 * resolution)
    tol = rv + np.float32(fan.range_resolution + margin)
    half_ap = fan.vertical_aperture / 2
    m = len(centres_map)
    cand = (
        scratch("veto.idx", m, np.int64),
        *[scratch(f"veto.{v}", m, np.float32) for v in "xyqr"],
    )
    k = _near_fan(
        np.ascontiguousarray(centres_map, np.float64),
        np.ascontiguousarray(T_map_sonar[:3, 3], np.float64),
        np.ascontiguousarray(T_map_sonar[:3, :3], np.float32),
        np.float32(np.cos(half_ap)),
        np.float32(np.sin(half_ap)),
        rv,
        tol,
        np.float32(r_min),
        np.float32(r_max + depth),
        *cand,
    )
    if k == 0:
        return out
    idx, x, y, q, r = (c[:k] for c in cand)
    # outputs apart from the inputs (see mapper.voxel.carve_voxels)
    theta = np.arctan2(y, x, out=scratch("veto.theta", k, np.float32))
    a = np.arcsin(q, out=scratch("veto.a", k, np.float32))
    b = fan.bearings
    # the lobes' outer edges (float64, as NumPy compared them) and the per-candidate tests
    fan_span = (b[0] - lobe, b[-1] + lobe, np.float32(lobe), tol, beams)
    if len(runs):
        cell = fan.range_resolution if fan.range_resolution > 0 else 0.02
        r0 = float(fan.min_range)
        n_c = int(np.ceil((fan.max_range + depth - r0) / cell)) + 2
        r0_32, cell32 = np.float32(r0), np.float32(cell)
        marks = _run_cells(runs, len(b), n_c, r0_32, cell32, np.float32(depth))
        _veto_by_runs(out, idx, theta, a, r, *fan_span, marks, r0_32, cell32, n_c)
    else:
        lo = span_tables(np.where(seen, fr, np.inf))
        hi = span_tables(np.where(seen, fr, -np.inf))
        # NumPy added the float32 depth to the float64 maxima: float64(float32(depth))
        depth64 = float(np.float32(depth))
        _veto_by_first_returns(out, idx, theta, a, r, *fan_span, lo, hi, depth64)
    return out


@numba.njit(cache=True, nogil=True)
def _near_fan(centres, t, R, cos_ap, sin_ap, rv, tol, r_min, r_far, idx, xs, ys, qs, rs):
    """Voxels (map-frame centres (M, 3) float64) whose sphere (radius ``rv``) is within
    ``rv`` of the fan's aperture and whose range interval widened by ``tol`` meets
    ``[r_min, r_far]``. The sonar-frame position ``(c - t) R`` is float32. Writes their
    indices, sonar-frame x, y, ``min(1, rv / r_xy)`` and range (float32) to the front of
    ``idx`` .. ``rs`` (room for M); returns how many."""
    m = centres.shape[0]
    one, tiny = np.float32(1), np.float32(1e-9)
    k = 0
    for i in range(m):
        d0 = np.float32(centres[i, 0] - t[0])
        d1 = np.float32(centres[i, 1] - t[1])
        d2 = np.float32(centres[i, 2] - t[2])
        x = d0 * R[0, 0] + d1 * R[1, 0] + d2 * R[2, 0]
        y = d0 * R[0, 1] + d1 * R[1, 1] + d2 * R[2, 1]
        z = d0 * R[0, 2] + d1 * R[1, 2] + d2 * R[2, 2]
        rxy = np.sqrt(x * x + y * y)
        # within rv of the region |elevation| <= a: cos(a) |z| - sin(a) r_xy <= rv
        if not (cos_ap * abs(z) - sin_ap * rxy <= rv):
            continue
        r = np.sqrt(rxy * rxy + z * z)
        if not (r + tol >= r_min and r - tol <= r_far):
            continue
        idx[k] = i
        xs[k] = x
        ys[k] = y
        qs[k] = min(one, rv / max(rxy, tiny))
        rs[k] = r
        k += 1
    return k


@numba.njit(cache=True, nogil=True)
def _range_cell(r, r0, cell, n_c):
    """Range cell (float32 arithmetic) of range ``r`` (m), clipped to the table."""
    c = np.floor((r - r0) / cell)
    return np.intp(min(max(c, np.float32(0)), np.float32(n_c - 1)))


@numba.njit(cache=True, nogil=True)
def _run_cells(runs, n_b, n_c, r0, cell, depth):
    """The range cells that the detection runs ``[beam, r_lo, r_hi]`` (float32) mark, each
    run extended ``depth`` m behind its far end, as disjoint intervals per beam, sorted:
    beam b's are ``[lo[i], hi[i]]`` (cells, inclusive) for ``i`` in
    ``starts[b]:starts[b + 1]``. A cell is marked where more runs start at or before it than
    end before it, as in a summed difference array (+1 at a run's first cell, -1 after its
    last, clipped to the ``n_c`` cells)."""
    n = runs.shape[0]
    stride = n_c + 2
    # sort key: beam, then cell, then the end (-1) before the start (+1) of the same cell
    keys = np.empty(2 * n, np.int64)
    for k in range(n):
        b = np.int64(runs[k, 0])
        c0 = _range_cell(runs[k, 1], r0, cell, n_c)
        c1 = _range_cell(runs[k, 2] + depth, r0, cell, n_c) + 1
        keys[2 * k] = ((b * stride + c0) << 1) | 1
        keys[2 * k + 1] = (b * stride + c1) << 1
    keys.sort()
    starts = np.zeros(n_b + 1, np.int64)
    lo = np.empty(n + 1, np.int64)  # a run's events open at most one interval
    hi = np.empty(n + 1, np.int64)
    m = 0
    i = 0
    while i < 2 * n:
        b = (keys[i] >> 1) // stride
        count = 0
        is_open = False
        while i < 2 * n and (keys[i] >> 1) // stride == b:
            c = (keys[i] >> 1) - b * stride
            while i < 2 * n and (keys[i] >> 1) == b * stride + c:  # every event of cell c
                count += 1 if keys[i] & 1 else -1
                i += 1
            if c >= n_c:  # ends past the last cell change nothing inside
                continue
            if count > 0 and not is_open:
                lo[m] = c
                is_open = True
            elif count <= 0 and is_open:
                hi[m] = c - 1
                m += 1
                is_open = False
        if is_open:
            hi[m] = n_c - 1
            m += 1
        starts[b + 1] = m
    for b in range(n_b):  # beams without runs
        starts[b + 1] = max(starts[b + 1], starts[b])
    return starts, lo[:m], hi[:m]


@numba.njit(cache=True, nogil=True)
def _runs_meet(starts, lo, hi, j0, j1, ca, cb):
    """Whether a marked cell of beams ``[j0, j1]`` lies in cells ``[ca, cb]``."""
    for j in range(j0, j1 + 1):
        for i in range(starts[j], starts[j + 1]):
            if lo[i] > cb:
                break
            if hi[i] >= ca:
                return True
    return False


@numba.njit(cache=True, nogil=True)
def _in_aperture_span(theta, a, edge_lo, edge_hi, lobe, beams):
    """Whether the sphere (bearing ``theta``, half angle ``a``) overlaps the fan's lobes
    (edges float64), and the beams whose lobes it reaches."""
    near = theta + a >= edge_lo and theta - a <= edge_hi
    j0, j1 = beam_span(theta - a - lobe, theta + a + lobe, beam_of(theta, beams), beams)
    return near, j0, j1


@numba.njit(cache=True, nogil=True)
def _veto_by_runs(out, idx, theta, a, r, edge_lo, edge_hi, lobe, tol, beams, marks, r0, cell, n_c):
    """``out[idx[k]]``: a cell marked by a run (``marks``: :func:`_run_cells`) in the
    candidate's beams and in its range interval ``[r - tol, r + tol]``."""
    starts, lo, hi = marks
    for k in range(len(idx)):  # no early exit before the lookups (beam_index.beam_span)
        near, j0, j1 = _in_aperture_span(theta[k], a[k], edge_lo, edge_hi, lobe, beams)
        ca = _range_cell(r[k] - tol, r0, cell, n_c)
        cb = _range_cell(r[k] + tol, r0, cell, n_c)
        meets = _runs_meet(starts, lo, hi, j0, j1, ca, cb)
        out[idx[k]] = near and meets


@numba.njit(cache=True, nogil=True)
def _veto_by_first_returns(
    out, idx, theta, a, r, edge_lo, edge_hi, lobe, tol, beams, lo, hi, depth
):
    """``out[idx[k]]``: the candidate's range interval meets ``[least, greatest + depth]``
    of the first returns of its beams (span tables ``lo``, ``hi``)."""
    for k in range(len(idx)):  # no early exit before the lookups (beam_index.beam_span)
        near, j0, j1 = _in_aperture_span(theta[k], a[k], edge_lo, edge_hi, lobe, beams)
        first, last = span_min(lo, j0, j1), span_max(hi, j0, j1)
        out[idx[k]] = near and r[k] + tol >= first and r[k] - tol <= last + depth


def veto_candidates(
    free: np.ndarray, own: np.ndarray, bkeys: np.ndarray, local: np.ndarray, resolution: float
) -> tuple[np.ndarray, np.ndarray]:
    """The voxels a fan's veto must test: set in ``free`` and not in ``own`` ((T, 512)
    bool masks of blocks ``bkeys`` (T, 3), ``local`` the (512, 3) voxel offsets). Returns
    their flat mask indices and map-frame centres (M, 3) (m), in mask order, in this
    thread's scratch arrays (valid until its next call)."""
    # as bytes: the counting loop then vectorises
    test = free.reshape(-1).view(np.uint8), own.reshape(-1).view(np.uint8)
    m = _count_candidates(*test)
    flat, centres = scratch("veto.flat", m, np.int64), scratch("veto.centres", 3 * m, np.float64)
    centres = centres.reshape(m, 3)
    _candidate_centres(*test, free.shape[1], bkeys, local, resolution, flat, centres)
    return flat, centres


@numba.njit(cache=True, nogil=True)
def _count_candidates(free, own):
    """How many voxels are set in ``free`` and not in ``own`` (flat uint8 masks)."""
    m = 0
    for i in range(len(free)):
        m += free[i] & (own[i] ^ 1)
    return m


@numba.njit(cache=True, nogil=True)
def _candidate_centres(free, own, n_loc, bkeys, local, resolution, flat, centres):
    """Write the flat index and the centre ``(8 k_block + local + 0.5) * resolution`` of
    each voxel set in ``free`` and not in ``own`` to ``flat`` and ``centres``."""
    k = 0
    for b in range(len(free) // n_loc):
        for j in range(n_loc):
            i = b * n_loc + j
            if free[i] & (own[i] ^ 1):
                flat[k] = i
                for d in range(3):
                    centres[k, d] = ((bkeys[b, d] << 3) + local[j, d] + 0.5) * resolution
                k += 1
