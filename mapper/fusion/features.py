"""Feature extraction inside the overlap and the paper's feature descriptors (IV-C).

A feature is a CFAR detection inside the companion's aperture. Its descriptor is
[r, gamma, mu_x, mu_y] (horizontal, Eq. 9) or [r, gamma, mu_y, mu_x] (vertical, Eq. 10):
gamma is the raw intensity, mu_x the mean of the ``i`` pixels left and right of it (along the
beam axis of the polar image), mu_y the mean of the ``i`` pixels above and below it (along
range), in image coordinates; pixels past the image edge repeat the edge pixel.

The descriptors of a frame's few hundred features are gathered by a compiled kernel: the
NumPy form (two (M, 2 i) index grids, two gathers and two means) spent 0.4 ms per image in
call overhead and temporaries. The means add the neighbours in NumPy's order (left/above
i ... 1, then right/below 1 ... i, summed pairwise as ``np.mean`` sums along an axis), so
float32 images give the same bits too (``tests/test_fusion_association.py``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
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


_MAX_KERNEL = 64  # 2 i neighbours within one block of NumPy's pairwise sum (128)


@numba.njit(cache=True, nogil=True, inline="always")
def _pairwise_sum(buf, n):
    """``np.add.reduce`` of ``buf[:n]`` (float32, n <= 128) in NumPy's order: a plain loop
    below 8 elements, else eight interleaved partial sums combined as a tree, then the
    tail."""
    if n < 8:
        res = np.float32(0.0)
        for q in range(n):
            res = np.float32(res + buf[q])
        return res
    r0, r1, r2, r3 = buf[0], buf[1], buf[2], buf[3]
    r4, r5, r6, r7 = buf[4], buf[5], buf[6], buf[7]
    m = n - n % 8
    for q in range(8, m, 8):
        r0 = np.float32(r0 + buf[q])
        r1 = np.float32(r1 + buf[q + 1])
        r2 = np.float32(r2 + buf[q + 2])
        r3 = np.float32(r3 + buf[q + 3])
        r4 = np.float32(r4 + buf[q + 4])
        r5 = np.float32(r5 + buf[q + 5])
        r6 = np.float32(r6 + buf[q + 6])
        r7 = np.float32(r7 + buf[q + 7])
    res = np.float32(
        np.float32(np.float32(r0 + r1) + np.float32(r2 + r3))
        + np.float32(np.float32(r4 + r5) + np.float32(r6 + r7))
    )
    for q in range(m, n):
        res = np.float32(res + buf[q])
    return res


@numba.njit(cache=True, nogil=True)
def _descriptors(x, row, col, kernel):
    """(gamma, mu_x, mu_y) float32 of the pixels (row, col) of ``x`` (uint8 or float32)."""
    n_r, n_b = x.shape
    m = row.size
    gamma = np.empty(m, np.float32)
    mu_x = np.empty(m, np.float32)
    mu_y = np.empty(m, np.float32)
    buf = np.empty(2 * kernel, np.float32)
    n = np.float32(2 * kernel)
    for p in range(m):
        i, j = row[p], col[p]
        gamma[p] = np.float32(x[i, j])
        for q in range(kernel):  # [-1 .. -i, +1 .. +i], clipped to the image
            buf[q] = np.float32(x[i, max(j - q - 1, 0)])
            buf[kernel + q] = np.float32(x[i, min(j + q + 1, n_b - 1)])
        mu_x[p] = np.float32(_pairwise_sum(buf, 2 * kernel) / n)
        for q in range(kernel):
            buf[q] = np.float32(x[max(i - q - 1, 0), j])
            buf[kernel + q] = np.float32(x[min(i + q + 1, n_r - 1), j])
        mu_y[p] = np.float32(_pairwise_sum(buf, 2 * kernel) / n)
    return gamma, mu_x, mu_y


def _descriptors_numpy(x, row, col, kernel):
    """The NumPy formulation of :func:`_descriptors` (float32 ``x``), for kernels beyond
    one pairwise block."""
    n_r, n_b = x.shape
    offs = np.arange(1, kernel + 1)
    cl = np.clip(col[:, None] + np.concatenate([-offs, offs])[None, :], 0, n_b - 1)
    rl = np.clip(row[:, None] + np.concatenate([-offs, offs])[None, :], 0, n_r - 1)
    return x[row, col], x[row[:, None], cl].mean(axis=1), x[rl, col[:, None]].mean(axis=1)


def extract_features(
    x: np.ndarray,
    pixels: np.ndarray | tuple[np.ndarray, np.ndarray],
    ranges: np.ndarray,
    angles: np.ndarray,
    kernel: int,
) -> Features:
    """Features at ``pixels`` of the image ``x`` (uint8 or float32 grey levels; the
    intensities come out float32): a bool mask or (rows, cols)."""
    if isinstance(pixels, tuple):
        row, col = (np.asarray(a, np.intp) for a in pixels)
    else:
        row, col = np.nonzero(pixels)
    if x.dtype != np.uint8:
        x = np.asarray(x, np.float32)
    if kernel <= _MAX_KERNEL:
        gamma, mu_x, mu_y = _descriptors(x, row, col, int(kernel))
    else:
        gamma, mu_x, mu_y = _descriptors_numpy(x.astype(np.float32, copy=False), row, col, kernel)
    return Features(
        row=row,
        col=col,
        r=ranges[row],
        angle=angles[col],
        gamma=gamma,
        mu_x=mu_x,
        mu_y=mu_y,
    )


def empty_features() -> Features:
    z = np.zeros(0)
    zi = np.zeros(0, np.intp)
    return Features(zi, zi, z, z, z, z, z)
