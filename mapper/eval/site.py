"""Accuracy of a merged site against the truth of simulated dives.

A site frame is only known to the fixes' accuracy (a metre), so the evaluation first removes
one common gauge: the level transform (x, y, heading, and z) that best takes every dive's
site trajectory onto its true one, fitted over all frames of all dives at once (2-D Kabsch
plus a mean depth offset). What remains is how well the dives agree with each other and with
the truth: per dive the RMS position and heading error of its frames, and the merged cloud's
distance to the true surfaces (the same MAE as a single dive's report).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from mapper.eval.trajectory import poses_at
from mapper.transforms import yaw_of


@dataclass(frozen=True)
class DiveAlignment:
    """One dive in the gauged site frame: RMS and max position error (m) and RMS heading
    error (deg) of its frames against the truth."""

    name: str
    rms_m: float
    max_m: float
    heading_rms_deg: float


def fit_gauge(est: Sequence[np.ndarray], true: Sequence[np.ndarray]) -> np.ndarray:
    """The level transform G (4, 4) minimising ``sum |G p_est - p_true|^2`` over the frames'
    positions (x, y by 2-D Kabsch; z by the mean offset). ``est``/``true``: (F_k, 4, 4) per
    dive."""
    pe = np.concatenate([e[:, :3, 3] for e in est])
    pt = np.concatenate([t[:, :3, 3] for t in true])
    ce, ct = pe[:, :2].mean(axis=0), pt[:, :2].mean(axis=0)
    H = (pe[:, :2] - ce).T @ (pt[:, :2] - ct)
    U, _, Vt = np.linalg.svd(H)
    R = Vt.T @ U.T
    if np.linalg.det(R) < 0:  # a reflection is never a gauge
        Vt[1] *= -1
        R = Vt.T @ U.T
    G = np.eye(4)
    G[:2, :2] = R
    G[:2, 3] = ct - R @ ce
    G[2, 3] = float(np.mean(pt[:, 2] - pe[:, 2]))
    return G


def site_alignment(
    names: Sequence[str],
    trajectories: Sequence[tuple[np.ndarray, np.ndarray]],
    truths: Sequence[tuple[np.ndarray, np.ndarray]],
) -> tuple[np.ndarray, list[DiveAlignment]]:
    """The gauge G and each dive's errors; ``trajectories`` are (stamps, site poses) per
    dive, ``truths`` (stamps, true poses) in the scene frame."""
    est = [P for _, P in trajectories]
    true = [poses_at(t, *gt) for (t, _), gt in zip(trajectories, truths, strict=True)]
    G = fit_gauge(est, true)
    out = []
    for name, P, T in zip(names, est, true, strict=True):
        GP = G @ P
        d = np.linalg.norm(GP[:, :3, 3] - T[:, :3, 3], axis=1)
        dyaw = np.angle(np.exp(1j * (yaw_of(GP) - yaw_of(T))))
        out.append(
            DiveAlignment(
                name,
                float(np.sqrt(np.mean(d**2))),
                float(d.max()),
                math.degrees(float(np.sqrt(np.mean(dyaw**2)))),
            )
        )
    return G, out


def merged_surface_error(
    clouds: Sequence[np.ndarray], G: np.ndarray, sdf: Callable[[np.ndarray], np.ndarray]
) -> dict:
    """:func:`~mapper.eval.surface.surface_metrics` of the dives' site clouds together, in
    the gauged frame."""
    from mapper.eval.surface import surface_metrics

    pts = np.concatenate([c for c in clouds if len(c)]) if clouds else np.zeros((0, 3))
    return surface_metrics(pts @ G[:3, :3].T + G[:3, 3], sdf)
