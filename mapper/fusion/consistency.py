"""Physical consistency of fused points: reject matches the two sonars cannot both have seen.

A correct match of a horizontal feature (range R_h, bearing theta) with a vertical feature
(range R_v, elevation phi) describes one point, so the point must lie where BOTH sonars
look, and both sonars must have measured its range. A wrong association (two features of
different surfaces at similar ranges, a multipath ghost in one image, a sidelobe) breaks
one of these and is the source of gross errors: at 10 m, 5 degrees of wrong elevation put a
point 0.9 m off the surface. The checks, on the fused point after the vertical feature has
been re-aligned through the extrinsic:

* aperture: the point lies inside the horizontal sonar's vertical aperture and inside the
  vertical sonar's out-of-plane aperture (paper Section V-B extracts features only inside
  the companion's aperture; this checks the fused point itself, after alignment);
* range: the horizontal range and the vertical range re-aligned to the horizontal frame
  agree within ``range_tolerance_m`` (the same surface is at one range from both);
* aperture margin: the apertures above are shrunk by ``margin`` (rad) on each side. The
  features of each image come from the whole overlap, so near its edge the true partner of
  a feature may lie just outside the companion's feature set (the overlap masks are drawn
  at zero elevation and the apertures meet in cones), and whatever else the companion saw
  at that range is taken instead: on the mooring field a buoy at the very edge of the
  vertical sonar's aperture was matched to the floor at the bottom of the horizontal one.
  Accepting points only where the companion's features reach beyond them removes that.

:func:`unambiguous_elevations` is the test of the association itself. A horizontal feature
says nothing about elevation; its partner's elevation is the point's. When the vertical
cluster it was matched into holds features at that same range in two elevation runs (say
the seabed below and a mooring line above it), either could be the partner, and the
descriptors cannot tell: a seabed patch has many horizontal features (one per bearing) and
few vertical ones (one elevation per range), so once bijective matching has used the
seabed's vertical features, the rest of the patch takes the line's. Such a match is dropped
when its horizontal cluster holds more features at that range than the vertical run it
took, the sign of those leftovers. One continuous run of elevations (a wall) is one surface,
and a pole's two branches above and below the sonar each meet as many horizontal features
as they hold, so both keep their points.
"""

from __future__ import annotations

import numba
import numpy as np

from mapper.fusion.overlap import range_and_sine
from mapper.transforms import apply, invert


def consistent_matches(
    r_h: np.ndarray,
    r_v_aligned: np.ndarray,
    points_h: np.ndarray,
    T_h_v: np.ndarray,
    half_aperture_h: float,
    half_aperture_v: float,
    range_tolerance_m: float,
    margin: float = 0.0,
) -> np.ndarray:
    """(M,) bool: fused points (M, 3), horizontal sonar frame (m), inside both apertures
    (less ``margin``) and with agreeing ranges.

    ``r_h`` / ``r_v_aligned`` (M,) are the two ranges (m) in the horizontal frame,
    ``T_h_v`` (4, 4) maps the vertical sonar frame to the horizontal one, the half
    apertures and ``margin`` are in rad (out of each sonar's own fan)."""
    if len(points_h) == 0:
        return np.zeros(0, bool)
    # cartesian_to_spherical's elevations, without its bearings (see mapper.fusion.overlap)
    points_h = np.asarray(points_h, np.float64)
    elev_h = np.arcsin(range_and_sine(points_h)[1])
    out_of_plane_v = np.arcsin(range_and_sine(apply(invert(T_h_v), points_h))[1])
    return _consistent(
        np.asarray(r_h, np.float64),
        np.asarray(r_v_aligned, np.float64),
        elev_h,
        out_of_plane_v,
        float(range_tolerance_m),
        half_aperture_h - margin,
        half_aperture_v - margin,
    )


@numba.njit(cache=True, nogil=True)
def _consistent(r_h, r_v, elev_h, out_of_plane_v, tol, lim_h, lim_v):
    ok = np.empty(r_h.size, np.bool_)
    for i in range(r_h.size):
        ok[i] = (
            abs(r_h[i] - r_v[i]) <= tol
            and abs(elev_h[i]) <= lim_h
            and abs(out_of_plane_v[i]) <= lim_v
        )
    return ok


@numba.njit(cache=True, nogil=True)
def _bucket_starts(labels, lo, n):
    """Where each label's bucket starts, (n + 1,), in a counting sort of ``labels - lo``."""
    start = np.zeros(n + 1, np.int64)
    for q in range(labels.size):
        start[labels[q] - lo + 1] += 1
    for c in range(n):
        start[c + 1] += start[c]
    return start


@numba.njit(cache=True, nogil=True)
def _label_range(a, b):
    """The smallest and largest label of two int64 arrays (one not empty)."""
    lo, hi = np.iinfo(np.int64).max, np.iinfo(np.int64).min
    for q in range(a.size):
        lo, hi = min(lo, a[q]), max(hi, a[q])
    for q in range(b.size):
        lo, hi = min(lo, b[q]), max(hi, b[q])
    return lo, hi


@numba.njit(cache=True, nogil=True)
def _ambiguous(
    r_h, elev_match, cl_v_match, cl_h_match, r_v, elev_v, cl_v, r_h_all, cl_h, by_elev, tol,
    gap_m,
):  # fmt: skip
    """(M,) bool: match i is ambiguous (see :func:`unambiguous_elevations`; ``by_elev``:
    the vertical features in order of elevation).

    A match's candidates are the vertical features whose key ``cluster * span + (r -
    lo_r)`` lies within ``tol`` of the match's (the NumPy form took them as a window of the
    sorted keys; the keys are its arithmetic). Here each cluster's vertical features are
    walked in order of elevation and those in the window kept, so that the candidates come
    out sorted without a sort per match (the NumPy form's lexsort of every window at once
    cost 1.5 ms a frame, and its thirty calls on a few hundred elements most of the rest);
    the match's own elevation is merged in where it falls."""
    m = r_h.size
    out = np.zeros(m, np.bool_)
    lo_r, hi_r = np.inf, -np.inf
    for q in range(r_v.size):
        lo_r, hi_r = min(lo_r, r_v[q]), max(hi_r, r_v[q])
    for q in range(m):
        lo_r, hi_r = min(lo_r, r_h[q]), max(hi_r, r_h[q])
    for q in range(r_h_all.size):
        lo_r, hi_r = min(lo_r, r_h_all[q]), max(hi_r, r_h_all[q])
    span = (hi_r - lo_r) + 4 * tol + 1
    # horizontal keys by cluster (a counting sort), to count each match's window
    h_lo, h_hi = _label_range(cl_h, cl_h_match)
    n_hc = h_hi - h_lo + 1
    h_start = _bucket_starts(cl_h, h_lo, n_hc)
    h_fill = h_start[:-1].copy()
    key_h = np.empty(cl_h.size, np.float64)
    for q in range(cl_h.size):
        c = cl_h[q] - h_lo
        key_h[h_fill[c]] = cl_h[q] * span + (r_h_all[q] - lo_r)
        h_fill[c] += 1
    # vertical features by cluster (a counting sort, stable: by elevation within each)
    c_lo, c_hi = _label_range(cl_v, cl_v_match)
    n_c = c_hi - c_lo + 1
    start = _bucket_starts(cl_v, c_lo, n_c)
    fill = start[:-1].copy()
    key_seq = np.empty(cl_v.size, np.float64)
    elev_seq = np.empty(cl_v.size, np.float64)
    for q in by_elev:
        c = cl_v[q] - c_lo
        key_seq[fill[c]] = cl_v[q] * span + (r_v[q] - lo_r)
        elev_seq[fill[c]] = elev_v[q]
        fill[c] += 1
    win = np.empty(cl_v.size + 1, np.float64)
    for i in range(m):
        kq = cl_h_match[i] * span + (r_h[i] - lo_r)
        k_lo, k_hi = kq - tol, kq + tol
        c = cl_h_match[i] - h_lo
        n_h = 0
        for p in range(h_start[c], h_start[c + 1]):
            n_h += (k_lo <= key_h[p]) & (key_h[p] <= k_hi)
        kq = cl_v_match[i] * span + (r_h[i] - lo_r)
        k_lo, k_hi = kq - tol, kq + tol
        e_self, r = elev_match[i], r_h[i]
        c = cl_v_match[i] - c_lo
        # the window's elevations in order: the cluster's, kept where the key is in range
        nw = 0
        for p in range(start[c], start[c + 1]):
            win[nw] = elev_seq[p]
            nw += (k_lo <= key_seq[p]) & (key_seq[p] <= k_hi)
        # the match's own elevation merged in (ties: the same run either way, so where it
        # goes among equals does not matter), then the runs
        pos = 0
        while pos < nw and win[pos] < e_self:
            pos += 1
        runs = 1
        size = 0
        self_size = 0
        in_self = False  # the current run holds the match's own
        prev = 0.0
        for q in range(nw + 1):
            e = win[q] if q < pos else (e_self if q == pos else win[q - 1])
            if q > 0 and (e - prev) * r > gap_m:
                if in_self:
                    self_size = size
                    in_self = False
                runs += 1
                size = 0
            size += 1
            in_self |= q == pos
            prev = e
        if in_self:
            self_size = size
        out[i] = runs > 1 and n_h > self_size
    return out


def unambiguous_elevations(
    r_h: np.ndarray,
    elev_match: np.ndarray,
    cluster_v_match: np.ndarray,
    cluster_h_match: np.ndarray,
    r_v: np.ndarray,
    elev_v: np.ndarray,
    cluster_v: np.ndarray,
    r_h_all: np.ndarray,
    cluster_h: np.ndarray,
    range_tolerance_m: float,
    gap_m: float,
) -> np.ndarray:
    """(M,) bool: matches whose elevation the vertical cluster does not leave ambiguous.

    Match i has horizontal range ``r_h[i]`` (m), its partner's elevation ``elev_match[i]``
    (rad) and the two features' clusters; ``r_v`` / ``elev_v`` / ``cluster_v`` are every
    vertical feature's range in the horizontal frame (m), elevation (rad) and cluster,
    ``r_h_all`` / ``cluster_h`` every horizontal feature's range and cluster. The
    candidates of match i are the features of its vertical cluster within
    ``range_tolerance_m`` of ``r_h[i]``, and its own partner; their sorted elevations split
    into runs wherever consecutive ones are more than ``gap_m`` apart at range ``r_h[i]``.
    The match is ambiguous when there is more than one run AND its horizontal cluster holds
    more features within the range tolerance than the run it took: those are the leftovers
    of bijective matching described in the module docstring. Where the vertical run is as
    large as the horizontal supply (a pole's two branches above and below the sonar, say)
    the match stands.
    """
    m = r_h.size
    if m == 0 or r_v.size == 0:
        return np.ones(m, bool)
    f8, i8 = np.float64, np.int64  # one compiled signature
    return ~_ambiguous(
        np.asarray(r_h, f8), np.asarray(elev_match, f8), np.asarray(cluster_v_match, i8),
        np.asarray(cluster_h_match, i8), np.asarray(r_v, f8), np.asarray(elev_v, f8),
        np.asarray(cluster_v, i8), np.asarray(r_h_all, f8), np.asarray(cluster_h, i8),
        np.argsort(elev_v).astype(i8), float(range_tolerance_m), float(gap_m),
    )  # fmt: skip
