"""Aperture overlap (paper V-B) and vertical->horizontal alignment (paper V-C).

Everything here depends only on the image geometry and the rig mounts, so
:class:`OverlapGeometry` is computed once per geometry and reused frame after frame.

Alignment: a vertical-sonar pixel (range r, beam angle beta) is placed at zero out-of-plane
angle in its own frame, moved through the extrinsic ``T_h_v`` into the horizontal sonar frame
(any rotation and translation, not only the paper's 10 cm vertical offset) and converted back
to (range, bearing, elevation) there. The zero out-of-plane guess is used for association only;
:func:`refine_vertical` redoes the alignment with the horizontal bearing of the matched feature.

:func:`refine_vertical` runs on a frame's hundred-odd matches, where the NumPy calls of
``spherical_to_cartesian`` / ``cartesian_to_spherical`` (thirty a round) cost more than
their arithmetic: the bearings' cosines and sines are computed once, the products and the
square roots are compiled (:func:`polar_points`, :func:`range_and_sine`), and only the
trigonometric functions and the transforms' matrix products stay NumPy's (its SIMD
functions and BLAS are what the results were computed with, and a compiled copy would not
round the same way), on arrays of the same layout: the same bits, a third of the calls.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from mapper.fusion.config import FusionError
from mapper.sonar import PolarImage, cartesian_to_spherical, overlap_mask, spherical_to_cartesian
from mapper.transforms import apply, invert


@dataclass(frozen=True)
class ImageOverlap:
    """The part of one image inside its companion's aperture."""

    mask: np.ndarray  # (n_ranges, n_beams) bool
    c0: int  # first overlap column
    c1: int  # one past the last overlap column
    flat: np.ndarray  # (M,) flat indices of the mask's pixels, row-major

    @property
    def empty(self) -> bool:
        return self.c1 <= self.c0


@dataclass(frozen=True)
class OverlapGeometry:
    """Overlap masks of both images and the vertical pixels' aligned coordinates."""

    h: ImageOverlap
    v: ImageOverlap
    T_h_v: np.ndarray  # 4x4, vertical sonar frame -> horizontal sonar frame
    v_range_h: np.ndarray  # (n_ranges_v, n_beams_v) range in the horizontal frame, 0 elevation
    v_elev_h: np.ndarray  # (n_ranges_v, n_beams_v) elevation in the horizontal frame


def _image_overlap(mask: np.ndarray) -> ImageOverlap:
    cols = np.flatnonzero(mask.any(axis=0))
    flat = np.flatnonzero(mask)
    if cols.size == 0:
        return ImageOverlap(mask, 0, 0, flat)
    return ImageOverlap(mask, int(cols[0]), int(cols[-1]) + 1, flat)


def compute_overlap(
    h: PolarImage, v: PolarImage, T_body_h: np.ndarray, T_body_v: np.ndarray
) -> OverlapGeometry:
    """Overlap masks (paper V-B, through the rig mounts) and the aligned vertical pixels."""
    mask_h = overlap_mask(
        h,
        T_body_h,
        (float(v.bearings[0]), float(v.bearings[-1])) if v.bearings.size else (0.0, -1.0),
        v.vertical_aperture,
        float(v.ranges[-1]) if v.ranges.size else 0.0,
        T_body_v,
    )
    mask_v = overlap_mask(
        v,
        T_body_v,
        (float(h.bearings[0]), float(h.bearings[-1])) if h.bearings.size else (0.0, -1.0),
        h.vertical_aperture,
        float(h.ranges[-1]) if h.ranges.size else 0.0,
        T_body_h,
    )
    T_h_v = invert(T_body_h) @ T_body_v
    n_r, n_b = v.shape
    if v.intensities.size:
        rr, bb = np.meshgrid(v.ranges, v.bearings, indexing="ij")
        p = apply(T_h_v, spherical_to_cartesian(rr.ravel(), bb.ravel(), 0.0))
        r_h, _, el_h = cartesian_to_spherical(p)
        r_h, el_h = r_h.reshape(n_r, n_b), el_h.reshape(n_r, n_b)
    else:
        r_h = el_h = np.zeros((n_r, n_b))
    return OverlapGeometry(_image_overlap(mask_h), _image_overlap(mask_v), T_h_v, r_h, el_h)


@numba.njit(cache=True, nogil=True)
def polar_points(r_a, r_b, cos_phi, sin_phi, cos_theta, sin_theta):
    """:func:`~mapper.sonar.spherical_to_cartesian`'s arithmetic, (N, 3) float64, on the
    angles' cosines and sines, at range ``r_a`` or, with ``r_b`` not empty, the mean
    ``0.5 * (r_a + r_b)``."""
    n = r_a.size
    p = np.empty((n, 3), np.float64)
    mean = r_b.size > 0
    for i in range(n):
        r = 0.5 * (r_a[i] + r_b[i]) if mean else r_a[i]
        rc = r * cos_phi[i]
        p[i, 0] = rc * cos_theta[i]
        p[i, 1] = rc * sin_theta[i]
        p[i, 2] = r * sin_phi[i]
    return p


@numba.njit(cache=True, nogil=True)
def range_and_sine(q):
    """:func:`~mapper.sonar.cartesian_to_spherical`'s range of (N, 3) points and the sine
    of their elevation (``z / r``, 0 at the origin), whose arcsine is the elevation."""
    n = q.shape[0]
    r = np.empty(n, np.float64)
    s = np.empty(n, np.float64)
    for i in range(n):
        x, y, z = q[i, 0], q[i, 1], q[i, 2]
        ri = np.sqrt(x * x + y * y + z * z)
        r[i] = ri
        s[i] = z / ri if ri > 0 else 0.0
    return r, s


def refine_vertical(
    r_v: np.ndarray,
    beta_v: np.ndarray,
    theta_h: np.ndarray,
    r_h: np.ndarray,
    T_h_v: np.ndarray,
    iterations: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Vertical features' (range, elevation) in the horizontal frame, re-aligned.

    Starts from the zero out-of-plane guess; each iteration fuses the point with the
    matched horizontal bearing ``theta_h`` and range ``r_h``, reads its out-of-plane angle
    in the vertical frame and re-aligns the vertical feature with it. The true point is a
    fixed point, so exact feature pairs are recovered exactly through any extrinsic.
    """
    r_v, beta_v, theta_h, r_h = (
        np.ascontiguousarray(a, np.float64) for a in (r_v, beta_v, theta_h, r_h)
    )
    T_v_h = invert(T_h_v)
    none = np.zeros(0)
    cos_b, sin_b = np.cos(beta_v), np.sin(beta_v)
    cos_t, sin_t = np.cos(theta_h), np.sin(theta_h)
    psi = np.zeros_like(r_v)
    r_al = el_al = None
    for it in range(iterations + 1):
        # Vertical sonar frame: beam angle about its z, out-of-plane psi (its "elevation").
        p_v = polar_points(r_v, none, np.cos(psi), np.sin(psi), cos_b, sin_b)
        r_al, sine = range_and_sine(apply(T_h_v, p_v))
        el_al = np.arcsin(sine)
        if it == iterations:
            break
        p_h = polar_points(r_h, r_al, np.cos(el_al), np.sin(el_al), cos_t, sin_t)
        psi = np.arcsin(range_and_sine(apply(T_v_h, p_h))[1])
    return r_al, el_al


def check_overlap(geom: OverlapGeometry) -> None:
    if geom.h.empty or geom.v.empty:
        raise FusionError(
            "pair: the two sonars' apertures do not overlap for this rig and image geometry "
            "(no pixel of one image lies inside the other's aperture); check the mounts"
        )
