"""One compiled pass over a polar image: the SNR transform, 1-D CFAR along range, the gates
and blanking.

Why: the same decisions in NumPy (:func:`mapper.fusion.cfar.cfar_detect` on
:meth:`mapper.fusion.gates.NoiseFloor.to_snr`, then the gates and ``np.nonzero``) take
about ten passes over the 512 x 500 image, each with its temporaries (16-21 ms per image on
this project's two-core machine under load, against 8 ms for the scan in the same runs).
Compiled, the image is read twice (a running sum along range, then the test) and nothing
image-sized is allocated: the running sum lives in a ring of the rows one test reads. The
scan also builds each beam's first return and detection runs as it decides them
(:func:`mapper.fusion.free_space.beam_detections` of its detections, without the bool image
and the second walk over it), and thresholds only the pixels above the lower gate, a tenth
of the image or less: about 1.6 ms -> 0.5 ms per 512 x 500 image, and the 0.8 ms of the
runs' own scan gone.

The arithmetic is the NumPy path's, operation for operation in float32 (the running sum
accumulates in the same order as ``np.cumsum(axis=0)``; each product and sum is rounded to
float32 as NumPy rounds it), so the detections are the same pixels
(``tests/test_fusion_cfar_scan.py``).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numba
import numpy as np
from numba.cpython.unsafe.numbers import trailing_zeros

from mapper.fusion.cfar import _group_alpha
from mapper.fusion.free_space import finish_runs, grown, run_buffers
from mapper.fusion.gates import SnrScale

_MODES = {"ca": 0, "soca": 1, "goca": 2}
#: the detectors the compiled scan runs (OS-CFAR and the 2-D window stay in NumPy)
SCAN_DETECTORS = tuple(_MODES)
_NO_GATE = np.float32(-np.inf)


@dataclass(frozen=True)
class ImageScan:
    """What one image's scan gives.

    ``feat_rows``/``feat_cols`` (intp, row-major order as ``np.nonzero`` gives) are the
    detections inside the feature mask above the feature gate; ``first_return`` (n_beams,)
    each beam's nearest detection above the first-return gate (m, +inf where none) and
    ``runs`` (K, 3) float32 ``[beam, r_lo, r_hi]`` (m) all of them, as
    :func:`~mapper.fusion.free_space.beam_detections` gives them; ``detections`` (bool,
    n_ranges x n_beams) those detections as an image, when asked for (else None).
    """

    feat_rows: np.ndarray
    feat_cols: np.ndarray
    first_return: np.ndarray
    runs: np.ndarray
    detections: np.ndarray | None = None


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
def _scan(
    x, use_snr, s, off, fill, t, g, a1, a2, mode, blank, g_fr, g_feat, fmask, gap, ranges, det
):
    """Feature pixels (rows, cols), first returns and runs (see :class:`ImageScan`); fills
    ``det`` too unless it is empty."""
    n_r, n_b = x.shape
    want_det = det.size > 0
    # S[k], the running sum of the levels of rows < k, lives in a ring of the 2 (g + t) + 2
    # rows one row's test reads: it stays in cache, where the whole (n_r + 1, n_b) sum did
    # not. The sums are NumPy's cumsum's, row after row.
    w = 2 * (g + t) + 2
    ring = np.zeros((w, n_b), np.float32)
    have = 0  # S[0..have] are in the ring
    # Only a pixel above the lower gate can be a feature or a detection: a row's tests are
    # branch-free flags (vectorised), then the flagged pixels are visited eight flags
    # (one 64-bit word) at a time.
    g_min = min(g_fr, g_feat)
    nw = (n_b + 7) // 8
    flags = np.zeros(nw * 8, np.uint8)
    words = flags.view(np.uint64)
    feat = np.empty((4 * n_b + 16, 2), np.intp)  # (row, col), grown when full
    nf = 0
    first, lo, hi, closed = run_buffers(n_b)
    k = 0
    a = g + t
    b = n_r - g - t
    for i in range(max(blank, 0), n_r):
        interior = a <= i < b
        top = (not interior) and i < a
        if top and i + g + t + 1 > n_r:
            continue
        if not interior and not top and i - g - t < 0:
            continue
        need = min(i + g + t + 1, n_r)
        while have < need:
            src = ring[have % w]
            dst = ring[(have + 1) % w]
            xr = x[have]
            for j in range(n_b):
                dst[j] = np.float32(src[j] + _level(np.float32(xr[j]), use_snr, s, off, fill))
            have += 1
        xi = x[i]
        r_lead0 = ring[(i - g - t) % w]
        r_lead1 = ring[(i - g) % w]
        r_lag0 = ring[(i + g + 1) % w]
        r_lag1 = ring[(i + g + t + 1) % w]
        # one loop per case, so that each vectorises
        if interior and mode == 0:
            for j in range(n_b):
                v = np.float32(xi[j])
                lead = np.float32(r_lead1[j] - r_lead0[j])
                lag = np.float32(r_lag1[j] - r_lag0[j])
                beta = np.float32(np.float32(lead + lag) * a2)
                flags[j] = (v > g_min) & (_level(v, use_snr, s, off, fill) > beta)
        elif interior and mode == 1:
            for j in range(n_b):
                v = np.float32(xi[j])
                lead = np.float32(r_lead1[j] - r_lead0[j])
                lag = np.float32(r_lag1[j] - r_lag0[j])
                beta = np.float32(min(lead, lag) * a2)
                flags[j] = (v > g_min) & (_level(v, use_snr, s, off, fill) > beta)
        elif interior:
            for j in range(n_b):
                v = np.float32(xi[j])
                lead = np.float32(r_lead1[j] - r_lead0[j])
                lag = np.float32(r_lag1[j] - r_lag0[j])
                beta = np.float32(max(lead, lag) * a2)
                flags[j] = (v > g_min) & (_level(v, use_snr, s, off, fill) > beta)
        elif top:
            for j in range(n_b):
                v = np.float32(xi[j])
                beta = np.float32(a1 * np.float32(r_lag1[j] - r_lag0[j]))
                flags[j] = (v > g_min) & (_level(v, use_snr, s, off, fill) > beta)
        else:
            for j in range(n_b):
                v = np.float32(xi[j])
                beta = np.float32(a1 * np.float32(r_lead1[j] - r_lead0[j]))
                flags[j] = (v > g_min) & (_level(v, use_snr, s, off, fill) > beta)
        fm = fmask[i]
        # room for a row's worth of features and runs (growing inside the pixel loop would
        # make numba count references at every pixel)
        if nf + n_b > feat.shape[0]:
            feat = grown(feat)
        if k + n_b > closed.shape[0]:
            closed = grown(closed)
        for q in range(nw):
            wd = words[q]
            while wd:
                # the lowest flag left in the word (little-endian: byte j at bits 8 j)
                j = q * 8 + (trailing_zeros(wd) >> 3)
                wd &= wd - np.uint64(1)
                v = np.float32(xi[j])
                if fm[j] and v > g_feat:
                    feat[nf, 0] = i
                    feat[nf, 1] = j
                    nf += 1
                if v > g_fr:
                    if want_det:
                        det[i, j] = True
                    # the run rule of free_space._beam_runs, inline (see there)
                    h = hi[j]
                    if h < 0:
                        first[j] = i
                        lo[j] = i
                    elif i - h - 1 > gap:
                        closed[k, 0] = j
                        closed[k, 1] = lo[j]
                        closed[k, 2] = h
                        k += 1
                        lo[j] = i
                    hi[j] = i
    fr, runs = finish_runs(first, lo, hi, closed, k, ranges)
    return feat[:nf, 0].copy(), feat[:nf, 1].copy(), fr, runs


@functools.lru_cache(maxsize=64)
def _factors(detector: str, t: int, pfa: float, exact: bool) -> tuple[np.float32, np.float32]:
    """float32 threshold factors on a sum of ``t`` cells: one group, both groups."""
    a1 = np.float32(_group_alpha(detector, 1, t, pfa, exact) / t)
    a2 = np.float32(_group_alpha(detector, 2, t, pfa, exact) / (t if detector != "ca" else 2 * t))
    return a1, a2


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
    ranges: np.ndarray,
    merge_gap_rows: int,
    detection_image: bool = False,
) -> ImageScan:
    """Scan the grey-level image ``x`` (n_ranges, n_beams; uint8 or float32) with bin-centre
    ``ranges`` (m): 1-D ``detector`` CFAR ("ca", "soca" or "goca"; ``train``/``guard`` the
    window's totals) on the SNR scale ``snr`` (None: on ``x`` itself), rows before
    ``blank_rows`` never detect; gates are in the units of ``x`` (None: no gate); runs of a
    beam at most ``merge_gap_rows`` empty rows apart merge. Same decisions as the NumPy
    path (module docstring).
    """
    t, g = int(train) // 2, int(guard) // 2
    a1, a2 = _factors(detector, t, float(pfa), bool(exact))
    det = np.zeros(x.shape if detection_image else (0, 0), bool)
    use = snr is not None
    sc = SnrScale(np.float32(1), np.float32(0), np.float32(0)) if snr is None else snr
    # NumPy compares a float32 image with a Python float gate in float32 (NEP 50)
    g_fr = _NO_GATE if first_return_gate is None else np.float32(first_return_gate)
    g_ft = _NO_GATE if feature_gate is None else np.float32(feature_gate)
    if x.dtype != np.uint8:
        x = np.ascontiguousarray(x, np.float32)
    rows, cols, fr, runs = _scan(
        np.ascontiguousarray(x),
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
        int(merge_gap_rows),
        np.ascontiguousarray(ranges, np.float64),
        det,
    )
    return ImageScan(rows, cols, fr, runs, det if detection_image else None)
