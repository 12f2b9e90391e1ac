"""First returns per beam, for the voxel map's free-space carving.

Everything in front of a beam's first return is free. To stay conservative the first return
is the nearest CFAR detection of the beam over the WHOLE image (not only the overlap), with
the features' detector but the lower first-return gate, so that a surface too faint to be a
feature still ends the free space; a beam with no detection reports +inf.

The default gate (``FusionConfig.gate = "noise"``) is an SNR over the image's own noise
floor, 8.5 dB (``first_return_min_snr_db``), raised where the image's quiet-noise tail is
heavier than speckle (see :meth:`mapper.fusion.gates.NoiseFloor.first_return_gate`). It lets
about 1 in 1200 speckle pixels through to CFAR, so at every display gain from -10 to +5 dB
the median first return on the simulated scenes lies within a few centimetres of the true
first surface (``benchmarks/display_gain.py``), where the old absolute gate (50 grey levels,
``gate="absolute"``) put it metres short in the water at +5 dB. On the simulated tank
replicas at 0 dB (absolute gate 50) fewer than 0.6 % of the beams with a true surface
reported a first return more than 5 cm beyond it (those surfaces are below the noise).
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def grown(a):
    """``a`` (K, m) in an array of twice the rows, for a buffer that filled up (buffers
    start small: a scan's worst-case buffers, megabytes, cost more to map than to use)."""
    b = np.empty((2 * a.shape[0], a.shape[1]), a.dtype)
    for i in range(a.shape[0]):
        for j in range(a.shape[1]):
            b[i, j] = a[i, j]
    return b


@numba.njit(cache=True, nogil=True)
def run_buffers(n_b):
    """Per-beam state (first row, open run's lo and hi: -1) and a buffer of closed runs
    ``[beam, lo, hi]`` (grown with :func:`grown`)."""
    first = np.full(n_b, -1, np.int64)
    lo = np.full(n_b, -1, np.int64)
    hi = np.full(n_b, -1, np.int64)
    return first, lo, hi, np.empty((4 * n_b + 16, 3), np.int64)


@numba.njit(cache=True, nogil=True)
def finish_runs(first, lo, hi, closed, k, ranges):
    """Close every open run and lay the runs out beam-major (a counting sort: each beam's
    runs were closed in row order), in metres: (first returns (n_b,) float64, +inf where
    none; runs (K, 3) float32 ``[beam, r_lo, r_hi]``). ``first`` is each beam's first row
    (-1: none), ``closed[:k]`` the runs closed so far."""
    n_b = lo.size
    if k + n_b > closed.shape[0]:
        closed = grown(closed)
    for j in range(n_b):
        if hi[j] >= 0:
            closed[k, 0] = j
            closed[k, 1] = lo[j]
            closed[k, 2] = hi[j]
            k += 1
    start = np.zeros(n_b + 1, np.int64)
    for q in range(k):
        start[closed[q, 0] + 1] += 1
    for j in range(n_b):
        start[j + 1] += start[j]
    out = np.empty((k, 3), np.float32)
    for q in range(k):
        j = closed[q, 0]
        p = start[j]
        start[j] = p + 1
        out[p, 0] = np.float32(j)
        out[p, 1] = np.float32(ranges[closed[q, 1]])
        out[p, 2] = np.float32(ranges[closed[q, 2]])
    fr = np.empty(n_b, np.float64)
    for j in range(n_b):
        fr[j] = ranges[first[j]] if first[j] >= 0 else np.inf
    return fr, out


@numba.njit(cache=True, nogil=True)
def _beam_runs(det, gap, ranges):
    """:func:`beam_detections` of a C-ordered bool image: row by row, in memory order,
    with per-beam state (the column walk it replaces read one byte per 512-byte row).
    :func:`mapper.fusion.cfar_scan._scan` applies the same rule to its detections as it
    makes them; the state is updated inline in both (a helper taking the state arrays
    doubled the cost of a detection: numba counts references at every call)."""
    n_r, n_b = det.shape
    first, lo, hi, closed = run_buffers(n_b)
    k = 0
    for i in range(n_r):
        if k + n_b > closed.shape[0]:  # room for a row's runs (not per pixel: see _scan)
            closed = grown(closed)
        for j in range(n_b):
            if det[i, j]:
                h = hi[j]
                if h < 0:  # the beam's first detection
                    first[j] = i
                    lo[j] = i
                elif i - h - 1 > gap:  # too far from the open run: close it
                    closed[k, 0] = j
                    closed[k, 1] = lo[j]
                    closed[k, 2] = h
                    k += 1
                    lo[j] = i
                hi[j] = i
    return finish_runs(first, lo, hi, closed, k, ranges)


def merge_gap_rows(ranges: np.ndarray, merge_gap_m: float) -> int:
    """The most empty rows (bins) between two detections of one beam that still leaves
    them one run: ``merge_gap_m`` over the median bin width of ``ranges`` (m)."""
    res = float(np.median(np.diff(ranges))) if len(ranges) > 1 else 1.0
    return max(0, int(np.floor(merge_gap_m / res)))


def beam_detections(
    detections: np.ndarray, ranges: np.ndarray, merge_gap_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """Each beam's first return and every detection as runs, in one scan of the bool image
    ``detections`` (n_ranges, n_beams) with bin-centre ``ranges`` (m).

    * first returns: (n_beams,) float64 range (m) of each beam's first detection; +inf
      where there is none;
    * runs: ``(K, 3)`` float32 rows ``[beam, r_lo, r_hi]`` (m, bin centres), for the map's
      veto on carving: what one sonar detected, anywhere in a beam, must not be carved by
      the other. Runs of one beam closer than ``merge_gap_m`` are merged (speckle inside
      one echo), which keeps a frame's record small; merging only widens what is
      protected.
    """
    n_r, n_b = detections.shape
    if n_r == 0:
        return np.full(n_b, np.inf), np.zeros((0, 3), np.float32)
    return _beam_runs(
        np.ascontiguousarray(detections, bool),
        merge_gap_rows(ranges, merge_gap_m),
        np.ascontiguousarray(ranges, np.float64),
    )
