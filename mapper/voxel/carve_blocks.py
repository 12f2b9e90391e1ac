"""Block pruning of the carving, compiled with numba: which 8^3 blocks of a fan's bounding
box the fan proves wholly empty, and which need the per-voxel test (the tests are those
of :mod:`mapper.voxel.carving`, on each block's bounding sphere).

Why compiled: in NumPy the classification was about forty passes over the box's
thousands of blocks (comparisons, the beam lookups, the span minima and maxima), each a
small temporary and a call of a few microseconds: about a millisecond per fan and frame.
The sphere's position, range and angles stay NumPy's (float64 ``arcsin``, ``arctan2`` and
``hypot`` round differently in numba), and are passed in; the comparisons are the same
float64 ones.
"""

from __future__ import annotations

import numba
import numpy as np

from mapper.voxel.beam_index import beam_of, lobe_beams, span_max, span_min


@numba.njit(cache=True, nogil=True)
def classify_blocks(
    rc, rxy, ang, ang_xy, elev, theta, rho, reach, min_range, half_ap, edge_lo, edge_hi, lobe,
    beams, limits,
):  # fmt: skip
    """``(full, part, bound)``: (B,) bool, the blocks whose bounding sphere (radius ``rho``;
    centre at range ``rc``, ``rxy`` off the sonar's z axis, elevation ``elev`` and bearing
    ``theta``, subtending ``ang`` and ``ang_xy``) the fan proves empty, and those it may
    carve in part; (B,) float64, the greatest carve limit (m) of the beams the block's
    lobe interval reaches (``reach`` where that interval holds no beam's centre). No voxel
    of a block ends before a beam of its own lobe interval unless it ends before
    ``bound``: its interval lies inside the block's. ``edge_lo``, ``edge_hi``: the outer
    beams' edges (rad); ``lobe`` (rad); ``limits``: span tables of the beams' carve limits
    (m), whose maximum is ``reach``."""
    n = len(beams.bearings32)
    full = np.zeros(len(rc), np.bool_)
    part = np.zeros(len(rc), np.bool_)
    bound = np.full(len(rc), reach)
    for i in range(len(rc)):
        r, th, a = rc[i], theta[i], ang_xy[i]
        wide = rxy[i] <= rho  # straddles the z axis: every beam's lobe may reach it
        keep = r - rho < reach and r + rho >= min_range
        keep = keep and (r <= rho or abs(elev[i]) - ang[i] <= half_ap)
        keep = keep and (wide or (th + a >= edge_lo and th - a <= edge_hi))
        # beam_span, with its gap case kept apart for ``bound``
        near = beam_of(th, beams)
        j0, j1 = lobe_beams(th - a - lobe, th + a + lobe, beams)
        gap = j0 > j1
        if gap:
            j0, j1 = near, near
        if wide:
            j0, j1 = 0, n - 1
        least, most = span_min(limits, j0, j1), span_max(limits, j0, j1)
        if not gap:
            bound[i] = most
        keep = keep and r - rho < most
        inside = not wide and r > rho and r - rho >= min_range
        inside = inside and abs(elev[i]) + ang[i] <= half_ap
        inside = inside and th - a >= edge_lo and th + a <= edge_hi
        full[i] = keep and inside and r + rho < least
        part[i] = keep and not full[i]
    return full, part, bound
