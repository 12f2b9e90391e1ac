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
def _beam_runs(det, gap):
    """First row per beam (-1: none) and the beam-major runs ``[beam, lo, hi]`` (rows) of
    ``det``; a run of a beam joins the previous one where at most ``gap`` rows lie between
    them. Compiled: a column scan of the bool image, where the array form took a transpose,
    a difference and two ``nonzero`` passes (about 4 ms per image)."""
    n_r, n_b = det.shape
    first = np.full(n_b, -1, np.int64)
    out = np.empty(((n_r + 1) // 2 * n_b, 3), np.int64)
    k = 0
    for j in range(n_b):
        i = 0
        opened = False
        while i < n_r:
            if not det[i, j]:
                i += 1
                continue
            start = i
            while i < n_r and det[i, j]:
                i += 1
            if first[j] < 0:
                first[j] = start
            if opened and start - out[k - 1, 2] - 1 <= gap:
                out[k - 1, 2] = i - 1
            else:
                out[k, 0] = j
                out[k, 1] = start
                out[k, 2] = i - 1
                k += 1
                opened = True
    return first, out[:k]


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
    res = float(np.median(np.diff(ranges))) if n_r > 1 else 1.0
    gap = max(0, int(np.floor(merge_gap_m / res)))
    first, runs = _beam_runs(np.ascontiguousarray(detections, bool), gap)
    r = np.asarray(ranges, np.float64)
    fr = np.where(first >= 0, r[np.maximum(first, 0)], np.inf).astype(np.float64)
    if not len(runs):
        return fr, np.zeros((0, 3), np.float32)
    return fr, np.c_[runs[:, 0], r[runs[:, 1]], r[runs[:, 2]]].astype(np.float32)
