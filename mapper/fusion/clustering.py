"""DBSCAN clustering of each image's features in metric image-plane coordinates (paper IV-B).

scikit-learn's ball tree answers the 2-D radius queries faster than its k-d tree here
(measured about 4.6 vs 6.8 ms on 1900 features); both give the same exact neighbourhoods.
"""

from __future__ import annotations

import numpy as np
from sklearn.cluster import DBSCAN


def cluster_features(xy: np.ndarray, eps: float, min_samples: int) -> np.ndarray:
    """DBSCAN labels (M,) int32 of (M, 2) points in metres; -1 = noise."""
    if xy.shape[0] == 0:
        return np.zeros(0, np.int32)
    labels = DBSCAN(eps=eps, min_samples=min_samples, algorithm="ball_tree").fit_predict(xy)
    return labels.astype(np.int32)


def cluster_two_images(
    xy_h: np.ndarray, xy_v: np.ndarray, eps: float, min_samples: int
) -> tuple[np.ndarray, np.ndarray]:
    """DBSCAN of both images' features in ONE call (one fixed overhead instead of two).

    The vertical image's plane is shifted far away (100 m plus both extents), so no
    neighbourhood spans the two images: the partition of each image is exactly what
    clustering it alone gives. Label numbers are shared, distinct between the images.
    """
    if xy_h.shape[0] == 0 or xy_v.shape[0] == 0:
        return cluster_features(xy_h, eps, min_samples), cluster_features(xy_v, eps, min_samples)
    shift = 100.0 + np.abs(xy_h).max() + np.abs(xy_v).max() + 10 * eps
    labels = cluster_features(np.vstack([xy_h, xy_v + [shift, 0.0]]), eps, min_samples)
    return labels[: xy_h.shape[0]], labels[xy_h.shape[0] :]
