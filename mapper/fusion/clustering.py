"""DBSCAN clustering of one image's features in metric image-plane coordinates (paper IV-B)."""

from __future__ import annotations

import numpy as np
from sklearn.cluster import DBSCAN


def cluster_features(xy: np.ndarray, eps: float, min_samples: int) -> np.ndarray:
    """DBSCAN labels (M,) int32 of (M, 2) points in metres; -1 = noise."""
    if xy.shape[0] == 0:
        return np.zeros(0, np.int32)
    labels = DBSCAN(eps=eps, min_samples=min_samples, algorithm="kd_tree").fit_predict(xy)
    return labels.astype(np.int32)
