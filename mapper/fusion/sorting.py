"""Small compiled sorting and searching helpers for the fusion kernels.

Why not NumPy's functions inside the kernels: numba compiles its own implementations of
``np.argsort``, ``np.sort``, ``np.searchsorted`` and the reductions from Python source on
first use, 1-4 s each per argument type, which made a cold start of the fusion (an empty
numba cache: a fresh install, a read-only one) take a minute instead of seconds. These
loops compile in a fraction of a second and give the same answers: :func:`stable_argsort`
is NumPy's ``kind="stable"`` order, :func:`search` is ``np.searchsorted``
(``tests/test_fusion_association.py``).
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def stable_argsort(key):
    """``np.argsort(key, kind="stable")`` of a 1-D array without NaNs: an insertion sort
    while the keys come nearly sorted (a few moves per element), else a bottom-up merge
    sort (equal keys keep their order in both)."""
    n = key.size
    order = np.arange(n)
    moves = 0
    for q in range(1, n):
        o = order[q]
        kv = key[o]
        p = q
        while p > 0 and key[order[p - 1]] > kv:
            order[p] = order[p - 1]
            p -= 1
        order[p] = o
        moves += q - p
        if moves > 16 * n:
            break
    if moves <= 16 * n:
        return order
    order = np.arange(n)
    tmp = np.empty(n, order.dtype)
    width = 1
    while width < n:
        for lo in range(0, n, 2 * width):
            mid = min(lo + width, n)
            hi = min(lo + 2 * width, n)
            a, b, o = lo, mid, lo
            while a < mid and b < hi:
                if key[order[b]] < key[order[a]]:  # strictly less: the left run first
                    tmp[o] = order[b]
                    b += 1
                else:
                    tmp[o] = order[a]
                    a += 1
                o += 1
            while a < mid:
                tmp[o] = order[a]
                a += 1
                o += 1
            while b < hi:
                tmp[o] = order[b]
                b += 1
                o += 1
        order, tmp = tmp, order
        width *= 2
    return order


@numba.njit(cache=True, nogil=True)
def search(a, v, right):
    """``np.searchsorted(a, v, "right" if right else "left")`` for a scalar ``v`` in the
    sorted 1-D array ``a``."""
    lo, hi = 0, a.size
    while lo < hi:
        mid = (lo + hi) >> 1
        if a[mid] < v or (right and a[mid] == v):
            lo = mid + 1
        else:
            hi = mid
    return lo
