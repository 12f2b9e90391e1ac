"""Feature extraction inside the overlap and the paper's feature descriptors (IV-C).

A feature is a CFAR detection inside the companion's aperture. Its descriptor is
[r, gamma, mu_x, mu_y] (horizontal, Eq. 9) or [r, gamma, mu_y, mu_x] (vertical, Eq. 10):
gamma is the raw intensity, mu_x the mean of the ``i`` pixels left and right of it (along the
beam axis of the polar image), mu_y the mean of the ``i`` pixels above and below it (along
range), in image coordinates; pixels past the image edge repeat the edge pixel.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Features:
    """Features of one image. ``angle`` is the image's beam angle (rad)."""

    row: np.ndarray  # (M,) intp range bin
    col: np.ndarray  # (M,) intp beam
    r: np.ndarray  # (M,) range (m) in the image's own sonar frame
    angle: np.ndarray  # (M,) beam angle (rad): bearing (horizontal) / elevation (vertical)
    gamma: np.ndarray  # (M,) raw intensity
    mu_x: np.ndarray  # (M,) mean of i pixels left/right
    mu_y: np.ndarray  # (M,) mean of i pixels above/below

    @property
    def size(self) -> int:
        return int(self.row.size)

    def xy(self) -> np.ndarray:
        """(M, 2) metric coordinates in the image plane (m), for clustering."""
        return np.column_stack([self.r * np.cos(self.angle), self.r * np.sin(self.angle)])


def extract_features(
    x: np.ndarray,
    pixels: np.ndarray | tuple[np.ndarray, np.ndarray],
    ranges: np.ndarray,
    angles: np.ndarray,
    kernel: int,
) -> Features:
    """Features at ``pixels`` of the float image ``x``: a bool mask or (rows, cols)."""
    if isinstance(pixels, tuple):
        row, col = (np.asarray(a, np.intp) for a in pixels)
    else:
        row, col = np.nonzero(pixels)
    n_r, n_b = x.shape
    offs = np.arange(1, kernel + 1)
    cl = np.clip(col[:, None] + np.concatenate([-offs, offs])[None, :], 0, n_b - 1)
    rl = np.clip(row[:, None] + np.concatenate([-offs, offs])[None, :], 0, n_r - 1)
    mu_x = x[row[:, None], cl].mean(axis=1)
    mu_y = x[rl, col[:, None]].mean(axis=1)
    return Features(
        row=row,
        col=col,
        r=ranges[row],
        angle=angles[col],
        gamma=x[row, col],
        mu_x=mu_x,
        mu_y=mu_y,
    )


def empty_features() -> Features:
    z = np.zeros(0)
    zi = np.zeros(0, np.intp)
    return Features(zi, zi, z, z, z, z, z)
