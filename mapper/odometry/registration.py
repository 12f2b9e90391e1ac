"""Sonar cloud registration with Open3D ICP (point-to-plane with a robust kernel, or
point-to-point), with an information matrix in GTSAM's [rot, trans] tangent order."""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from mapper._open3d import o3d
from mapper.odometry.config import NavError

reg = o3d.pipelines.registration


@dataclass(frozen=True)
class Registration:
    """ICP result: ``T_target_source`` maps source-frame points into the target frame."""

    T_target_source: np.ndarray
    fitness: float  # fraction of source points with a correspondence
    inlier_rmse: float  # m
    n_correspondences: int
    information: np.ndarray  # 6x6 on the right (source-frame) perturbation, [rot, trans]


def prepare_cloud(points: np.ndarray, voxel_m: float, normal_radius_m: float | None = None):
    """Voxel-downsampled Open3D cloud with normals from ``(N, 3) float64`` points (m)."""
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise NavError(f"cloud_body: expected shape (N, 3), got {pts.shape}")
    pts = pts[np.isfinite(pts).all(axis=1)].astype(np.float64)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    if voxel_m > 0 and len(pts):
        pcd = pcd.voxel_down_sample(voxel_m)
    if len(pcd.points) >= 3:
        r = normal_radius_m if normal_radius_m is not None else max(3 * voxel_m, 0.1)
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=r, max_nn=30))
    return pcd


def overlap(source, target, T_target_source: np.ndarray, max_dist_m: float) -> float:
    """Fraction of source points within ``max_dist_m`` of the target after the transform."""
    if len(source.points) == 0 or len(target.points) == 0:
        return 0.0
    return float(reg.evaluate_registration(source, target, max_dist_m, T_target_source).fitness)


def _kernel(kind: str, k: float):
    if kind == "huber":
        return reg.HuberLoss(k)
    if kind == "cauchy":
        return reg.CauchyLoss(k)
    return reg.L2Loss()


def register(
    source,
    target,
    T_init: np.ndarray,
    *,
    method: str = "point_to_plane",
    max_correspondence_m: float = 0.5,
    max_iterations: int = 40,
    kernel: str = "huber",
    kernel_k: float = 0.1,
    coarse_factor: float = 0.0,
    sigma_m: float = 0.1,
    effective_points: float = 1.0,
) -> Registration:
    """ICP of ``source`` onto ``target`` (Open3D clouds) from ``T_init`` (target <- source).

    ``coarse_factor > 0`` runs a first pass with ``coarse_factor * max_correspondence_m``.
    The information is ``(sum J^T J) * n_eff / (N sigma_m^2)`` over the N correspondences (J of
    the point-to-plane residual, or Open3D's point-to-point information matrix): the
    cloud's points are treated as ``effective_points`` independent points of noise
    ``sigma_m`` (neighbouring sonar returns are strongly correlated), so degenerate directions
    (a single piling: yaw about it and sideways slide) stay weak.
    """
    if method == "point_to_plane":
        est = reg.TransformationEstimationPointToPlane(_kernel(kernel, kernel_k))
    elif method == "point_to_point":
        est = reg.TransformationEstimationPointToPoint(False)
    else:
        raise NavError(f"nav.icp_method: unknown {method!r}")
    crit = reg.ICPConvergenceCriteria(max_iteration=int(max_iterations))
    T = np.asarray(T_init, dtype=np.float64)
    if coarse_factor > 0:
        T = reg.registration_icp(
            source, target, coarse_factor * max_correspondence_m, T, est, crit
        ).transformation
    res = reg.registration_icp(source, target, max_correspondence_m, T, est, crit)
    T = np.array(res.transformation)
    corr = np.asarray(res.correspondence_set)
    n = len(corr)
    if method == "point_to_plane" and n:
        # residual n.(T p - q), left perturbation (w, v) in the target frame: J = [p x n, n]
        p = np.asarray(source.points)[corr[:, 0]] @ T[:3, :3].T + T[:3, 3]
        nrm = np.asarray(target.normals)[corr[:, 1]]
        J = np.hstack([np.cross(p, nrm), nrm])
        info_left = J.T @ J
    else:
        info_left = np.array(
            reg.get_information_matrix_from_point_clouds(source, target, max_correspondence_m, T)
        )
    info_left = info_left * effective_points / (max(n, 1) * sigma_m**2) + 1e-6 * np.eye(6)
    Ad = gtsam.Pose3(T).AdjointMap()
    info = Ad.T @ info_left @ Ad
    return Registration(T, float(res.fitness), float(res.inlier_rmse), n, 0.5 * (info + info.T))


def observable_part(
    T_guess: np.ndarray, result: Registration, max_sigma: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Keep an ICP result only along the directions it determines.

    ``delta = Log(T_guess^-1 T_icp)`` is split on the eigenvectors of the information; along
    eigen-directions whose standard deviation exceeds ``max_sigma`` (mixed rad / m units, as
    GTSAM's tangent) ICP slid freely (a single piling: yaw about it plus a sideways slide), so
    there the prior guess is kept and the information dropped (solution remapping in the
    spirit of Zhang, Kaess & Singh, "On degeneracy of optimization-based state estimation
    problems", ICRA 2016). Returns ``(T_measured, information, delta_kept)``.
    """
    w, U = np.linalg.eigh(result.information)
    strong = w > 1.0 / max_sigma**2
    Us = U[:, strong]
    delta = gtsam.Pose3.Logmap(gtsam.Pose3(np.linalg.inv(T_guess) @ result.T_target_source))
    kept = Us @ (Us.T @ delta)
    T = T_guess @ gtsam.Pose3.Expmap(kept).matrix()
    info = (Us * w[strong]) @ Us.T + 1e-6 * np.eye(6)
    return T, 0.5 * (info + info.T), kept
