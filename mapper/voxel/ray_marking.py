"""The loops of ray-cast insertion, compiled with numba: the rays' end voxels, every voxel
the rays cross marked into a dense scratch box, the hits, and the box's written blocks.

A ray from ``O`` along ``D`` (voxel units, relative to the box) crosses the boundary
planes of axis ``a`` ``n_a = |k1_a - k0_a|`` times; crossing ``c`` enters the voxel
``k0_a + s (c + 1)`` along ``a`` at ``t = t0 + c dt``, and the voxel along each other axis
``b`` is ``floor(A_b + c B_b)`` with ``A_b = O_b + D_b t0`` and ``B_b = D_b dt`` in
float32 (coordinates are >= 0 in the box, so truncation is the floor). The vectorised
NumPy form of the same arithmetic spent most of a frame on temporaries (about 13 array
passes per crossing); compiled, a crossing costs a few instructions and one store.
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def mark_crossings(free, strides, k0r, Orel, D, k1r, cut, start_flat):
    """Set ``free[flat]`` for every voxel entered by each ray (rows of ``D`` and ``k1r``,
    the end voxel). A ray with ``cut`` set (ended at max range) does not mark its own end
    voxel: that store goes to ``start_flat`` instead, which every leaving ray marks."""
    for r in range(D.shape[0]):
        end_flat = k1r[r, 0] * strides[0] + k1r[r, 1] * strides[1] + k1r[r, 2] * strides[2]
        for a in range(3):
            n = abs(k1r[r, a] - k0r[a])
            if n == 0:
                continue
            da = D[r, a]
            s = 1 if da > 0 else -1
            plane = k0r[a] + 1 if s > 0 else k0r[a]
            t0 = (plane - Orel[a]) / da
            dt = 1.0 / abs(da)
            b1 = 1 if a == 0 else 0
            b2 = 1 if a == 2 else 2
            a1 = np.float32(Orel[b1] + D[r, b1] * t0)
            s1 = np.float32(D[r, b1] * dt)
            a2 = np.float32(Orel[b2] + D[r, b2] * t0)
            s2 = np.float32(D[r, b2] * dt)
            base = (k0r[a] + s) * strides[a]
            step = s * strides[a]
            for c in range(n):
                cf = np.float32(c)
                q1 = np.int64(np.int32(cf * s1 + a1))
                q2 = np.int64(np.int32(cf * s2 + a2))
                flat = base + c * step + q1 * strides[b1] + q2 * strides[b2]
                if cut[r] and flat == end_flat:
                    flat = start_flat
                free[flat] = True


@numba.njit(cache=True, nogil=True)
def gather_blocks(box, nb, rows, index):
    """Copy the 8^3 blocks of the C-order box ``box`` (shape ``nb * 8``, flattened) that
    hold any non-zero voxel into ``rows`` (room for every block, 512 each, voxels in C
    order as the store keeps them), their C-order block numbers into ``index``; returns how
    many. One pass over the box, where a transposed copy and a reduction took three."""
    n0, n1, n2 = nb[0], nb[1], nb[2]
    L1, L2 = n1 * 8, n2 * 8
    m = 0
    for b0 in range(n0):
        for b1 in range(n1):
            for b2 in range(n2):
                row = rows[m]
                any_set = False
                for i in range(8):
                    for j in range(8):
                        base = ((b0 * 8 + i) * L1 + b1 * 8 + j) * L2 + b2 * 8
                        for k in range(8):
                            v = box[base + k]
                            row[(i << 6) | (j << 3) | k] = v
                            any_set |= v != 0
                if any_set:
                    index[m] = (b0 * n1 + b1) * n2 + b2
                    m += 1
    return m


@numba.njit(cache=True, nogil=True)
def ray_ends(points, origin, res, max_range):
    """Each ray's end in voxel units (N, 3) float64 (the point, or its cut at ``max_range``
    m from ``origin``), its voxel (N, 3) int64, whether it was cut (N,) bool, and the
    voxels' least and greatest key per axis. One pass, in NumPy's float64 operation order
    (``sqrt((d * d).sum(axis=1))``, ``origin + d * (max_range / dist)``, ``ends / res``),
    where the array form took a dozen passes over the cloud."""
    n = points.shape[0]
    ve = np.empty((n, 3))
    k1 = np.empty((n, 3), np.int64)
    cut = np.zeros(n, np.bool_)
    kmin = np.full(3, np.iinfo(np.int64).max, np.int64)
    kmax = np.full(3, np.iinfo(np.int64).min, np.int64)
    for r in range(n):
        d0 = points[r, 0] - origin[0]
        d1 = points[r, 1] - origin[1]
        d2 = points[r, 2] - origin[2]
        dist = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        e0, e1, e2 = points[r, 0], points[r, 1], points[r, 2]
        if dist > max_range:
            cut[r] = True
            f = max_range / dist
            e0, e1, e2 = origin[0] + d0 * f, origin[1] + d1 * f, origin[2] + d2 * f
        ve[r, 0], ve[r, 1], ve[r, 2] = e0 / res, e1 / res, e2 / res
        for i in range(3):
            k = np.int64(np.floor(ve[r, i]))
            k1[r, i] = k
            kmin[i] = min(kmin[i], k)
            kmax[i] = max(kmax[i], k)
    return ve, k1, cut, kmin, kmax


@numba.njit(cache=True, nogil=True)
def mark_hits(box, strides, k1r, cut):
    """Set 2 (hit, over any crossing) on the end voxel of every ray not ``cut``."""
    for r in range(k1r.shape[0]):
        if not cut[r]:
            box[k1r[r, 0] * strides[0] + k1r[r, 1] * strides[1] + k1r[r, 2] * strides[2]] = 2
