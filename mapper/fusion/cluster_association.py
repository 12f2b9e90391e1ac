"""Cluster association across the two images (paper IV-B, Eqs. 7-8).

A cluster's descriptor is c = [mu, sigma^2, r_min, r_max] of its features' ranges (m, in the
horizontal sonar frame; vertical ranges aligned by the zero-elevation guess). The cost of a
pair is the L2 distance of descriptors. "greedy" is the paper's rule: each horizontal
cluster goes to its cheapest vertical cluster (a vertical cluster may take several).
"hungarian" is one-to-one (``scipy.optimize.linear_sum_assignment``). Pairs costing more
than ``gate`` are dropped in both.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial.distance import cdist


def cluster_descriptors(r: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(ids (C,), descriptors (C, 4)) of the clusters (labels >= 0) of ranges ``r``."""
    keep = labels >= 0
    ids, inv = np.unique(labels[keep], return_inverse=True)
    if ids.size == 0:
        return ids.astype(np.int32), np.zeros((0, 4))
    rk = r[keep]
    n = np.bincount(inv, minlength=ids.size).astype(float)
    mu = np.bincount(inv, rk, ids.size) / n
    var = np.bincount(inv, (rk - mu[inv]) ** 2, ids.size) / n
    rmin = np.full(ids.size, np.inf)
    rmax = np.full(ids.size, -np.inf)
    np.minimum.at(rmin, inv, rk)
    np.maximum.at(rmax, inv, rk)
    return ids.astype(np.int32), np.column_stack([mu, var, rmin, rmax])


def associate_clusters(
    desc_h: np.ndarray, desc_v: np.ndarray, method: str = "greedy", gate: float = np.inf
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Index pairs (i_h, i_v) into the descriptor rows, and their costs (m)."""
    if desc_h.shape[0] == 0 or desc_v.shape[0] == 0:
        e = np.zeros(0, np.intp)
        return e, e, np.zeros(0)
    cost = cdist(desc_h, desc_v)
    if method == "hungarian":
        ih, iv = linear_sum_assignment(cost)
    else:
        ih = np.arange(desc_h.shape[0])
        iv = np.argmin(cost, axis=1)
    c = cost[ih, iv]
    ok = c <= gate
    return ih[ok], iv[ok], c[ok]
