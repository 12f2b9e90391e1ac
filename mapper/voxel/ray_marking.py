"""The inner loop of ray-cast insertion, compiled with numba: mark every voxel that rays
cross into a dense scratch box.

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
