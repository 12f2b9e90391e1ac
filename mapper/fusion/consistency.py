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
  agree within ``range_tolerance_m`` (the same surface is at one range from both).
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
) -> np.ndarray:
    """(M,) bool: fused points (M, 3), horizontal sonar frame (m), that pass both checks.

    ``r_h`` / ``r_v_aligned`` (M,) are the two ranges (m) in the horizontal frame,
    ``T_h_v`` (4, 4) maps the vertical sonar frame to the horizontal one, the half
    apertures are in rad (out of each sonar's own fan)."""
    if len(points_h) == 0:
        return np.zeros(0, bool)
    ok = np.abs(r_h - r_v_aligned) <= range_tolerance_m
    _, _, elev_h = cartesian_to_spherical(points_h)
    ok &= np.abs(elev_h) <= half_aperture_h
    _, _, out_of_plane_v = cartesian_to_spherical(apply(invert(T_h_v), points_h))
    ok &= np.abs(out_of_plane_v) <= half_aperture_v
    return ok
