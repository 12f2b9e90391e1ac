"""Sonar images for display: the polar image, the Cartesian fan, where the CFAR
detections fall on each, and the fan as points in the sonar's own frame."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mapper.sonar import PolarImage, polar_to_cartesian_image

#: Longest side of a displayed image (pixels); bounds the view's cost per image.
MAX_SIDE = 400


@dataclass(frozen=True)
class DisplayImage:
    """A mono8 image (rows, cols) and the (col, row) pixel of every detection (K, 2)."""

    pixels: np.ndarray
    detections: np.ndarray


def _mono8(x: np.ndarray) -> np.ndarray:
    if x.dtype == np.uint8:
        return np.ascontiguousarray(x)
    top = float(x.max()) if x.size else 0.0
    scale = 255.0 / top if top > 0 else 0.0
    return np.clip(x * scale, 0, 255).astype(np.uint8)


def _detection_ranges(image: PolarImage, runs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(beam index, range m) of each run's near end (runs ``[beam, r_lo, r_hi]``)."""
    runs = np.asarray(runs, np.float64).reshape(-1, 3)
    beam = np.clip(runs[:, 0].astype(np.int64), 0, len(image.bearings) - 1)
    return beam, runs[:, 1]


def polar_display(image: PolarImage, runs: np.ndarray) -> DisplayImage:
    """Range bins up the rows (far range at the top), beams across (port on the left)."""
    n_r, n_b = image.shape
    step = max(1, -(-max(n_r, n_b) // MAX_SIDE))
    px = _mono8(image.intensities[::-1][::step, ::-1][:, ::step])
    beam, r = _detection_ranges(image, runs)
    dr = image.range_resolution or 1.0
    row = (n_r - 1 - (r - image.ranges[0]) / dr) / step
    col = (n_b - 1 - beam) / step
    return DisplayImage(px, np.stack([col, row], axis=1))


def fan_display(image: PolarImage, runs: np.ndarray) -> DisplayImage:
    """The Cartesian fan (far range at the top, port on the left)."""
    r_max = float(image.ranges[-1])
    cart, (y_left, _, _, x_far) = polar_to_cartesian_image(image, pixel_size=2 * r_max / MAX_SIDE)
    px = 2 * r_max / MAX_SIDE
    beam, r = _detection_ranges(image, runs)
    theta = image.bearings[beam]
    x, y = r * np.cos(theta), r * np.sin(theta)
    return DisplayImage(_mono8(cart), np.stack([(y_left - y) / px, (x_far - x) / px], axis=1))


def fan_points(image: PolarImage, n_side: int = 128) -> tuple[np.ndarray, np.ndarray]:
    """The fan as points in the sonar frame (x boresight, y the beam angle's direction,
    z = 0: the image plane; m) and their intensities (uint8), about ``n_side`` per side."""
    n_r, n_b = image.shape
    sr, sb = max(1, n_r // n_side), max(1, n_b // n_side)
    r = image.ranges[::sr]
    th = image.bearings[::sb]
    R, T = np.meshgrid(r, th, indexing="ij")
    pts = np.stack([R * np.cos(T), R * np.sin(T), np.zeros_like(R)], axis=-1).reshape(-1, 3)
    return pts, _mono8(image.intensities[::sr, ::sb]).reshape(-1)
