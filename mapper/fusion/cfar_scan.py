"""One compiled pass over a polar image: the SNR transform, 1-D CFAR along range, the gates
and blanking.

Why: the same decisions in NumPy (:func:`mapper.fusion.cfar.cfar_detect` on
:meth:`mapper.fusion.gates.NoiseFloor.to_snr`, then the gates and ``np.nonzero``) take
about ten passes over the 512 x 500 image, each with its temporaries (16-21 ms per image on
this project's two-core machine under load, against 8 ms for the scan in the same runs).
Compiled, the image is read twice (a running sum along range, then the test) and nothing
image-sized is allocated but the cumulative sum.

The arithmetic is the NumPy path's, operation for operation in float32 (the running sum
accumulates in the same order as ``np.cumsum(axis=0)``; each product and sum is rounded to
float32 as NumPy rounds it), so the detections are the same pixels
(``tests/test_fusion_cfar_scan.py``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from mapper.fusion.cfar import _group_alpha
from mapper.fusion.gates import SnrScale

_MODES = {"ca": 0, "soca": 1, "goca": 2}
#: the detectors the compiled scan runs (OS-CFAR and the 2-D window stay in NumPy)
SCAN_DETECTORS = tuple(_MODES)
_NO_GATE = np.float32(-np.inf)


@dataclass(frozen=True)
class ImageScan:
    """What one image's scan gives.

    ``feat_rows``/``feat_cols`` (intp, row-major order as ``np.nonzero`` gives) are the
    detections inside the feature mask above the feature gate; ``detections`` (bool,
    n_ranges x n_beams) every detection above the first-return gate.
    """

    feat_rows: np.ndarray
    feat_cols: np.ndarray
    detections: np.ndarray


@numba.njit(cache=True, nogil=True, inline="always")
def _level(v, use_snr, s, off, fill):
    """The CFAR's scale at grey level ``v``: :meth:`NoiseFloor.to_snr`'s float32 steps, or
    ``v`` itself."""
    if not use_snr:
        return v
    if v < 1:
        return fill
    y = np.float32(np.float32(v * s) + off)
    return y if y > 0 else np.float32(0.0)


@numba.njit(cache=True, nogil=True)
def _scan(x, use_snr, s, off, fill, t, g, a1, a2, mode, blank, g_fr, g_feat, fmask, det):
    """Fill ``det`` (bool, like ``x``) and return the feature pixels' flat indices."""
    n_r, n_b = x.shape
    S = np.zeros((n_r + 1, n_b), np.float32)
    L = np.empty((n_r, n_b), np.float32)  # each pixel's level, computed once
    for i in range(n_r):
        for j in range(n_b):
            lv = _level(x[i, j], use_snr, s, off, fill)
            L[i, j] = lv
            S[i + 1, j] = np.float32(S[i, j] + lv)
    a = g + t
    b = n_r - g - t
    feats = np.empty(n_r * n_b, np.int64)
    beta_row = np.empty(n_b, np.float32)
    nf = 0
    for i in range(max(blank, 0), n_r):
        interior = a <= i < b
        top = (not interior) and i < a
        if top and i + g + t + 1 > n_r:
            continue
        if not interior and not top and i - g - t < 0:
            continue
        # this row's thresholds first (one branch per row), then the tests
        if interior:
            for j in range(n_b):
                lead = np.float32(S[i - g, j] - S[i - g - t, j])
                lag = np.float32(S[i + g + t + 1, j] - S[i + g + 1, j])
                if mode == 0:
                    comb = np.float32(lead + lag)
                elif mode == 1:
                    comb = min(lead, lag)
                else:
                    comb = max(lead, lag)
                beta_row[j] = np.float32(comb * a2)
        elif top:
            for j in range(n_b):
                beta_row[j] = np.float32(a1 * np.float32(S[i + g + t + 1, j] - S[i + g + 1, j]))
        else:
            for j in range(n_b):
                beta_row[j] = np.float32(a1 * np.float32(S[i - g, j] - S[i - g - t, j]))
        for j in range(n_b):
            if L[i, j] > beta_row[j]:
                v = x[i, j]
                if fmask[i, j] and v > g_feat:
                    feats[nf] = i * n_b + j
                    nf += 1
                if v > g_fr:
                    det[i, j] = True
    return feats[:nf]


def scan_image(
    x: np.ndarray,
    detector: str,
    train: int,
    guard: int,
    pfa: float,
    exact: bool,
    snr: SnrScale | None,
    blank_rows: int,
    first_return_gate: float | None,
    feature_gate: float | None,
    feature_mask: np.ndarray,
) -> ImageScan:
    """Scan the float32 grey-level image ``x`` (n_ranges, n_beams): 1-D ``detector`` CFAR
    ("ca", "soca" or "goca"; ``train``/``guard`` the window's totals) on the SNR scale
    ``snr`` (None: on ``x`` itself), rows before ``blank_rows`` never detect; gates are in
    the units of ``x`` (None: no gate). Same decisions as the NumPy path (module docstring).
    """
    t, g = int(train) // 2, int(guard) // 2
    a1 = np.float32(_group_alpha(detector, 1, t, pfa, exact) / t)
    a2 = np.float32(_group_alpha(detector, 2, t, pfa, exact) / (t if detector != "ca" else 2 * t))
    det = np.zeros(x.shape, bool)
    use = snr is not None
    sc = SnrScale(np.float32(1), np.float32(0), np.float32(0)) if snr is None else snr
    # NumPy compares a float32 image with a Python float gate in float32 (NEP 50)
    g_fr = _NO_GATE if first_return_gate is None else np.float32(first_return_gate)
    g_ft = _NO_GATE if feature_gate is None else np.float32(feature_gate)
    flat = _scan(
        np.ascontiguousarray(x, np.float32),
        use,
        sc.scale,
        sc.offset,
        sc.fill,
        t,
        g,
        a1,
        a2,
        _MODES[detector],
        int(blank_rows),
        g_fr,
        g_ft,
        np.ascontiguousarray(feature_mask, bool),
        det,
    )
    rows, cols = np.divmod(flat, x.shape[1])
    return ImageScan(rows.astype(np.intp), cols.astype(np.intp), det)
