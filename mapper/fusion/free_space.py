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

import numpy as np


def first_returns(detections: np.ndarray, ranges: np.ndarray) -> np.ndarray:
    """(n_beams,) range (m) of each beam's first detection; +inf where there is none."""
    n_r, n_b = detections.shape
    if n_r == 0:
        return np.full(n_b, np.inf)
    hit = detections.any(axis=0)
    first = detections.argmax(axis=0)
    return np.where(hit, ranges[first], np.inf).astype(np.float64)


def detection_runs(detections: np.ndarray, ranges: np.ndarray, merge_gap_m: float) -> np.ndarray:
    """Every detection of an image as runs along range, ``(K, 3)`` float32 rows
    ``[beam, r_lo, r_hi]`` (m, bin centres), for the map's veto on carving: what one sonar
    detected, anywhere in a beam, must not be carved by the other. Runs of one beam closer
    than ``merge_gap_m`` are merged (speckle inside one echo), which keeps a frame's record
    small; merging only widens what is protected."""
    n_r, n_b = detections.shape
    if n_r == 0 or not detections.any():
        return np.zeros((0, 3), np.float32)
    d = np.zeros((n_b, n_r + 2), np.int8)
    d[:, 1:-1] = detections.T
    step = np.diff(d, axis=1)
    beam, start = np.nonzero(step == 1)  # row-major: sorted by beam, then range
    _, end = np.nonzero(step == -1)  # end is one past the run's last bin
    res = float(np.median(np.diff(ranges))) if n_r > 1 else 1.0
    gap = max(0, int(np.floor(merge_gap_m / res)))
    # a run opens a new group unless it continues the previous run of the same beam
    new = np.ones(len(beam), bool)
    new[1:] = (beam[1:] != beam[:-1]) | (start[1:] - end[:-1] > gap)
    first = np.flatnonzero(new)
    last = np.r_[first[1:], len(beam)] - 1
    r = np.asarray(ranges, np.float64)
    return np.c_[beam[first], r[start[first]], r[end[last] - 1]].astype(np.float32)
