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
cluster it was matched into holds features at that same range in two elevation modes (say
the seabed below and a mooring line above it), either could be the partner, and the
descriptors cannot tell: a seabed patch has many horizontal features (one per bearing) and
few vertical ones (one elevation per range), so once bijective matching has used the
seabed's vertical features, the rest of the patch takes the line's. One continuous run of
elevations (a pole, a wall) is one surface and keeps its points; two runs separated by more
than ``gap_m`` are not.
"""

from __future__ import annotations

import numpy as np

from mapper.sonar import cartesian_to_spherical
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
    """(M,) bool: fused points (M, 3), horizontal sonar frame (m), that pass both checks.

    ``r_h`` / ``r_v_aligned`` (M,) are the two ranges (m) in the horizontal frame,
    ``T_h_v`` (4, 4) maps the vertical sonar frame to the horizontal one, the half
    apertures and ``margin`` are in rad (out of each sonar's own fan)."""
    if len(points_h) == 0:
        return np.zeros(0, bool)
    ok = np.abs(r_h - r_v_aligned) <= range_tolerance_m
    _, _, elev_h = cartesian_to_spherical(points_h)
    ok &= np.abs(elev_h) <= half_aperture_h - margin
    _, _, out_of_plane_v = cartesian_to_spherical(apply(invert(T_h_v), points_h))
    ok &= np.abs(out_of_plane_v) <= half_aperture_v - margin
    return ok


def unambiguous_elevations(
    r_h: np.ndarray,
    elev_match: np.ndarray,
    cluster_match: np.ndarray,
    r_v: np.ndarray,
    elev_v: np.ndarray,
    cluster_v: np.ndarray,
    range_tolerance_m: float,
    gap_m: float,
) -> np.ndarray:
    """(M,) bool: matches whose elevation is the only candidate one (module docstring).

    Match i has horizontal range ``r_h[i]`` (m), its partner's elevation ``elev_match[i]``
    (rad) and vertical cluster ``cluster_match[i]``; ``r_v`` / ``elev_v`` / ``cluster_v``
    (N,) are every vertical feature's range in the horizontal frame (m), elevation (rad)
    and cluster. The candidates of match i are the features of its cluster within
    ``range_tolerance_m`` of ``r_h[i]``, and its own partner; it is ambiguous when their
    sorted elevations leave a gap wider than ``gap_m`` at range ``r_h[i]``.
    """
    m = r_h.size
    if m == 0 or r_v.size == 0:
        return np.ones(m, bool)
    # One sorted key (cluster, range): each match's candidates are one contiguous window.
    span = float(max(r_v.max(), r_h.max()) - min(r_v.min(), r_h.min())) + 4 * range_tolerance_m + 1
    key_v = cluster_v * span + r_v
    order = np.argsort(key_v, kind="stable")
    key_sorted, elev_sorted = key_v[order], elev_v[order]
    key_m = cluster_match * span + r_h
    lo = np.searchsorted(key_sorted, key_m - range_tolerance_m, "left")
    n = np.searchsorted(key_sorted, key_m + range_tolerance_m, "right") - lo
    owner = np.repeat(np.arange(m), n)
    offset = np.arange(owner.size) - np.repeat(np.cumsum(n) - n, n)
    cand = np.r_[elev_sorted[lo[owner] + offset], elev_match]
    owner = np.r_[owner, np.arange(m)]
    srt = np.lexsort((cand, owner))
    cand, owner = cand[srt], owner[srt]
    gap = np.diff(cand)
    same = owner[1:] == owner[:-1]
    widest = np.zeros(m)
    np.maximum.at(widest, owner[1:][same], gap[same])
    return widest * r_h <= gap_m
