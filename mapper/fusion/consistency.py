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
    """(M,) bool: fused points (M, 3), horizontal sonar frame (m), inside both apertures
    (less ``margin``) and with agreeing ranges.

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


def _windows(key_all: np.ndarray, key_query: np.ndarray, half: float):
    """Sorted order of ``key_all`` and, per query, the start and length of the window of
    sorted keys within ``half`` of it."""
    order = np.argsort(key_all, kind="stable")
    ks = key_all[order]
    lo = np.searchsorted(ks, key_query - half, "left")
    return order, lo, np.searchsorted(ks, key_query + half, "right") - lo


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
    lo_r = min(r_v.min(), r_h.min(), r_h_all.min())
    span = float(max(r_v.max(), r_h.max(), r_h_all.max()) - lo_r) + 4 * range_tolerance_m + 1
    # One sorted key (cluster, range) per image: each match's candidates are one window.
    order, lo, n = _windows(
        cluster_v * span + (r_v - lo_r), cluster_v_match * span + (r_h - lo_r), range_tolerance_m
    )
    _, _, n_h = _windows(
        cluster_h * span + (r_h_all - lo_r), cluster_h_match * span + (r_h - lo_r),
        range_tolerance_m,
    )  # fmt: skip
    owner = np.repeat(np.arange(m), n)
    offset = np.arange(owner.size) - np.repeat(np.cumsum(n) - n, n)
    cand = np.r_[elev_v[order][lo[owner] + offset], elev_match]
    is_self = np.r_[np.zeros(owner.size, bool), np.ones(m, bool)]
    owner = np.r_[owner, np.arange(m)]
    srt = np.lexsort((cand, owner))
    cand, owner, is_self = cand[srt], owner[srt], is_self[srt]
    # Run ids: a new run at every owner change and at every gap wider than gap_m.
    new_run = np.ones(cand.size, bool)
    new_run[1:] = (owner[1:] != owner[:-1]) | (np.diff(cand) * r_h[owner[1:]] > gap_m)
    run = np.cumsum(new_run) - 1
    runs_per_owner = np.bincount(owner[new_run], minlength=m)
    run_size = np.bincount(run)
    taken = np.empty(m, np.intp)
    taken[owner[is_self]] = run[is_self]
    ambiguous = (runs_per_owner > 1) & (n_h > run_size[taken])
    return ~ambiguous
