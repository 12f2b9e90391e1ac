"""Sonar geometry core: the polar image type, spherical<->Cartesian (paper Eq. 1), polar to
Cartesian image remap, and the test of which part of an image lies inside the companion
sonar's aperture (paper Section V-B).

Frames: the sonar frame has x along the boresight, y to port, z up (REP 103). A pixel
``[i, j]`` lies at range ``ranges[i]`` (m) and bearing ``bearings[j]`` (rad, about the
sonar's z axis, positive to port). Its elevation (about -y, positive up) is not measured.
For the vertical sonar, rolled 90 degrees about x, the image's bearing is the elevation in
the horizontal sonar's frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mapper.errors import MapperError
from mapper.transforms import apply, invert


class SonarError(MapperError, ValueError):
    """A sonar image or geometry argument is invalid."""


@dataclass(frozen=True)
class PolarImage:
    """One sonar ping: intensities ``(n_ranges, n_beams)`` with explicit ranges and bearings.

    ``intensities`` is uint8 or float32; ``ranges`` (m) and ``bearings`` (rad, REP 103,
    sonar frame) are float64 and strictly increasing. ``stamp`` is the ping time in seconds.
    ``vertical_aperture`` (rad) is the full out-of-plane aperture of the device.
    """

    intensities: np.ndarray
    ranges: np.ndarray
    bearings: np.ndarray
    stamp: float = 0.0
    vertical_aperture: float = np.deg2rad(20.0)

    def __post_init__(self) -> None:
        img = self.intensities
        if not isinstance(img, np.ndarray) or img.ndim != 2:
            raise SonarError(
                f"intensities: expected a 2-D array (n_ranges, n_beams), got "
                f"{getattr(img, 'shape', type(img).__name__)}"
            )
        if img.dtype not in (np.uint8, np.float32):
            raise SonarError(f"intensities: dtype must be uint8 or float32, got {img.dtype}")
        if img.dtype == np.float32 and not np.isfinite(img).all():
            raise SonarError("intensities: contains NaN or inf; clean the image first")
        for name, arr, n in (
            ("ranges", self.ranges, img.shape[0]),
            ("bearings", self.bearings, img.shape[1]),
        ):
            if not isinstance(arr, np.ndarray) or arr.ndim != 1 or arr.shape[0] != n:
                raise SonarError(
                    f"{name}: expected shape ({n},) to match intensities {img.shape}, got "
                    f"{getattr(arr, 'shape', type(arr).__name__)}"
                )
            if not np.isfinite(arr).all():
                raise SonarError(f"{name}: contains NaN or inf")
            if n > 1 and not (np.diff(arr) > 0).all():
                raise SonarError(f"{name}: must be strictly increasing")
        if img.size and self.ranges[0] <= 0:
            raise SonarError(f"ranges: must be positive (first is {self.ranges[0]})")
        if not np.isfinite(self.stamp):
            raise SonarError(f"stamp: must be finite (got {self.stamp})")

    @property
    def shape(self) -> tuple[int, int]:
        return self.intensities.shape

    @property
    def range_resolution(self) -> float:
        return float(self.ranges[1] - self.ranges[0]) if len(self.ranges) > 1 else 0.0

    @property
    def horizontal_aperture(self) -> float:
        return float(self.bearings[-1] - self.bearings[0]) if len(self.bearings) > 1 else 0.0

    def as_float(self) -> np.ndarray:
        """Intensities as float32 (uint8 values kept, not rescaled)."""
        return self.intensities.astype(np.float32, copy=False)


@dataclass(frozen=True)
class SonarPair:
    """Concurrent horizontal and vertical pings. ``stamp`` is the horizontal ping time (s)."""

    horizontal: PolarImage
    vertical: PolarImage

    @property
    def stamp(self) -> float:
        return self.horizontal.stamp


def spherical_to_cartesian(r: np.ndarray, theta: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """Paper Eq. 1: range r (m), bearing theta, elevation phi (rad) -> (N, 3) points (m)."""
    r, theta, phi = np.broadcast_arrays(
        np.asarray(r, float), np.asarray(theta, float), np.asarray(phi, float)
    )
    cp = np.cos(phi)
    return np.stack([r * cp * np.cos(theta), r * cp * np.sin(theta), r * np.sin(phi)], axis=-1)


def cartesian_to_spherical(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inverse of Eq. 1: (N, 3) points -> (r, theta, phi). Angles in (-pi, pi]."""
    p = np.asarray(points, dtype=np.float64)
    if p.ndim < 1 or p.shape[-1] != 3:
        raise SonarError(f"points: expected shape (N, 3), got {p.shape}")
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    r = np.sqrt(x * x + y * y + z * z)
    theta = np.arctan2(y, x)
    phi = np.arcsin(np.divide(z, r, out=np.zeros_like(r), where=r > 0))
    return r, theta, phi


def polar_to_cartesian_image(
    image: PolarImage, pixel_size: float | None = None, fill: float = 0.0
) -> tuple[np.ndarray, tuple[float, float, float, float]]:
    """Remap a polar image onto a Cartesian fan for display.

    Returns ``(img, extent)``: rows run along x (forward, far range at the top), columns
    along y with port on the left, as the pilot sees it; ``extent`` is ``(y_left, y_right,
    x_near, x_far)`` in metres, suitable for matplotlib's ``imshow(..., extent=extent)``.
    """
    if pixel_size is None:
        pixel_size = max(image.range_resolution, 1e-3)
    r_max = float(image.ranges[-1])
    half = max(abs(image.bearings[0]), abs(image.bearings[-1]))
    y_half = r_max * np.sin(min(half, np.pi / 2))
    x_min = min(0.0, r_max * np.cos(half))
    xs = np.arange(r_max, x_min, -pixel_size)
    ys = np.arange(y_half, -y_half, -pixel_size)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    R = np.hypot(X, Y)
    T = np.arctan2(Y, X)
    ri = np.interp(R, image.ranges, np.arange(len(image.ranges)), left=-1, right=-1)
    bi = np.interp(T, image.bearings, np.arange(len(image.bearings)), left=-1, right=-1)
    from scipy import ndimage  # here: the fusion workers never remap, and it is slow to import

    out = ndimage.map_coordinates(image.as_float(), [ri, bi], order=1, cval=fill)
    out[(ri < 0) | (bi < 0)] = fill
    return out, (float(ys[0]), float(ys[-1]), float(xs[-1]), float(xs[0]))


def overlap_mask(
    image: PolarImage,
    T_body_self: np.ndarray,
    companion_bearings: tuple[float, float],
    companion_vertical_aperture: float,
    companion_max_range: float,
    T_body_companion: np.ndarray,
) -> np.ndarray:
    """Pixels of ``image`` that lie inside the companion sonar's aperture (paper V-B).

    Each pixel is placed at zero elevation in its own sonar frame, moved into the companion
    frame through the two mounts (any extrinsic, not only the paper's vertical offset), and
    kept if the companion sees that direction: elevation within half its vertical aperture,
    bearing within ``companion_bearings`` (rad) and range within its maximum range.
    Returns a boolean mask of the image's shape.
    """
    n_r, n_b = image.shape
    if n_r == 0 or n_b == 0:
        return np.zeros((n_r, n_b), dtype=bool)
    rr, bb = np.meshgrid(image.ranges, image.bearings, indexing="ij")
    p_self = spherical_to_cartesian(rr.ravel(), bb.ravel(), 0.0)
    T_comp_self = invert(T_body_companion) @ T_body_self
    r_c, th_c, ph_c = cartesian_to_spherical(apply(T_comp_self, p_self))
    lo, hi = companion_bearings
    inside = (
        (np.abs(ph_c) <= companion_vertical_aperture / 2)
        & (th_c >= lo)
        & (th_c <= hi)
        & (r_c <= companion_max_range)
    )
    return inside.reshape(n_r, n_b)
