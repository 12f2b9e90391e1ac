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
