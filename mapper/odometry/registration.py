"""Sonar cloud registration: generalized ICP with per-point sonar covariances, multi-resolution,
a Hessian-based information matrix and a degeneracy check (GTSAM [rot, trans] tangent order).

Why GICP and not point-to-plane: a fused sonar point is precise along its ray (one range bin)
and loose across it (the beam width times the range), and per-frame clouds are sparse and
partial. Generalized ICP (Segal, Haehnel & Thrun, RSS 2009) weighs each residual by
``(C_target + R C_source R^T)^-1``; we give it covariances that add the sonar's measurement
ellipsoid to the local surface spread, so a residual counts along the surface normal only as
far as the sonar could measure it.

The factor's covariance is ``s^2 H^-1``: ``H = sum J^T C^-1 J`` is the Gauss-Newton Hessian of
the GICP cost at the solution and ``s^2`` the residual variance (chi-square per degree of
freedom), so the factor is as tight as the clouds' fit, not a constant. Directions that the
cloud cannot observe (a single pipe: slide along it, spin about it) have near-zero Hessian
eigenvalues; :func:`constrain_observable` keeps the prior there and drops their information
(solution remapping after Zhang, Kaess & Singh, "On degeneracy of optimization-based state
estimation problems", ICRA 2016).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import gtsam
import numpy as np

from mapper._open3d import o3d
from mapper.odometry.config import NavError

reg = o3d.pipelines.registration


# ---------------------------------------------------------------------- per-point covariances
@dataclass(frozen=True)
class SonarNoise:
    """1-sigma measurement noise of a fused sonar point: range (m), bearing and elevation (rad)."""

    sigma_range_m: float
    sigma_bearing_rad: float
    sigma_elevation_rad: float


def sonar_noise(config, rig) -> SonarNoise:
    """The registration's per-point noise from a ``NavConfig``'s ``icp_sigma_*`` (a range
    sigma of 0 means the rig's horizontal sonar's range bin)."""
    return SonarNoise(
        config.icp_sigma_range_m or rig.horizontal.range_resolution_m,
        math.radians(config.icp_sigma_bearing_deg),
        math.radians(config.icp_sigma_elevation_deg),
    )


def sonar_covariances(points_sonar: np.ndarray, noise: SonarNoise) -> np.ndarray:
    """(N, 3, 3) covariances (m^2) of points ``(N, 3)`` given in the sonar frame (x boresight).

    A point at range r, bearing theta (about z) and elevation phi has
    ``p = r [cos phi cos theta, cos phi sin theta, sin phi]``; its covariance is
    ``J diag(sr^2, sb^2, se^2) J^T`` with ``J = dp/d(r, theta, phi)``: a thin disc across the
    ray whose radius grows with range (beam width times range), and one range bin along it.
    """
    p = np.asarray(points_sonar, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise NavError(f"points_sonar: expected shape (N, 3), got {p.shape}")
    r = np.linalg.norm(p, axis=1)
    r_safe = np.maximum(r, 1e-6)
    u = p / r_safe[:, None]  # along the ray
    rho = np.linalg.norm(p[:, :2], axis=1)
    # Unit tangents of bearing and elevation; at the pole (rho = 0) any perpendicular pair works.
    e_b = np.stack([-p[:, 1], p[:, 0], np.zeros(len(p))], axis=1)
    pole = rho < 1e-9
    e_b[pole] = [0.0, 1.0, 0.0]
    e_b /= np.linalg.norm(e_b, axis=1, keepdims=True)
    e_e = np.cross(u, e_b)
    s_r = noise.sigma_range_m
    s_b = noise.sigma_bearing_rad * rho  # the bearing swings the point on a circle of radius rho
    s_b[pole] = noise.sigma_bearing_rad * r[pole]
    s_e = noise.sigma_elevation_rad * r
    C = (s_r**2) * u[:, :, None] * u[:, None, :]
    C += (s_b**2)[:, None, None] * e_b[:, :, None] * e_b[:, None, :]
    C += (s_e**2)[:, None, None] * e_e[:, :, None] * e_e[:, None, :]
    return C


def rotate_covariances(C: np.ndarray, R: np.ndarray) -> np.ndarray:
    """``R C_i R^T`` for each of the (N, 3, 3) covariances: a change of frame."""
    # Two (3N, 3) x (3, 3) BLAS products instead of N small ones (numpy's stacked 3x3
    # matmul costs about a microsecond per matrix).
    n = len(C)
    Y = (C.reshape(3 * n, 3) @ R.T).reshape(n, 3, 3)  # C_i R^T
    Z = (Y.transpose(0, 2, 1).reshape(3 * n, 3) @ R.T).reshape(n, 3, 3)  # (R C_i R^T)^T
    return Z.transpose(0, 2, 1)


def body_covariances(points_body: np.ndarray, T_body_sonar: np.ndarray, noise: SonarNoise):
    """Covariances (N, 3, 3) in the body frame of body-frame points seen by the sonar at
    ``T_body_sonar`` (the horizontal sonar of the pair: its ranges and bearings)."""
    T_sb = np.linalg.inv(T_body_sonar)
    p_s = np.asarray(points_body, dtype=np.float64) @ T_sb[:3, :3].T + T_sb[:3, 3]
    return rotate_covariances(sonar_covariances(p_s, noise), T_body_sonar[:3, :3])


# ---------------------------------------------------------------------- clouds
@dataclass
class SonarCloud:
    """A registration cloud: points (N, 3) m and their sensor covariances (N, 3, 3) m^2, in one
    frame (a keyframe's body). Open3D clouds per voxel size are built on demand and cached."""

    points: np.ndarray
    covariances: np.ndarray
    _levels: dict = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        p = np.asarray(self.points, dtype=np.float64)
        C = np.asarray(self.covariances, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3:
            raise NavError(f"points: expected shape (N, 3), got {p.shape}")
        if C.shape != (len(p), 3, 3):
            raise NavError(f"covariances: expected shape ({len(p)}, 3, 3), got {C.shape}")
        ok = np.isfinite(p).all(axis=1) & np.isfinite(C).all(axis=(1, 2))
        self.points, self.covariances = p[ok], C[ok]

    def __len__(self) -> int:
        return len(self.points)

    def transformed(self, T: np.ndarray) -> SonarCloud:
        """The same cloud in another frame: points ``T p``, covariances ``R C R^T``."""
        return SonarCloud(
            self.points @ T[:3, :3].T + T[:3, 3], rotate_covariances(self.covariances, T[:3, :3])
        )

    @staticmethod
    def merge(clouds: Sequence[SonarCloud]) -> SonarCloud:
        """One cloud of several already in the same frame."""
        if not clouds:
            return SonarCloud(np.zeros((0, 3)), np.zeros((0, 3, 3)))
        return SonarCloud(
            np.concatenate([c.points for c in clouds]),
            np.concatenate([c.covariances for c in clouds]),
        )

    def downsampled(self, voxel_m: float) -> SonarCloud:
        """Voxel means of the points and of their sensor covariances (a compact copy to keep).

        The covariance of a voxel is the mean of its points' (not divided by their count:
        neighbouring returns share their errors)."""
        if voxel_m <= 0 or len(self.points) == 0:
            return SonarCloud(self.points.copy(), self.covariances.copy())
        keys = np.floor(self.points / voxel_m).astype(np.int64)
        keys -= keys.min(axis=0)
        ext = keys.max(axis=0) + 1
        flat_key = (keys[:, 0] * ext[1] + keys[:, 1]) * ext[2] + keys[:, 2]  # one int per voxel
        _, inv, counts = np.unique(flat_key, return_inverse=True, return_counts=True)
        m = len(counts)
        flat = np.hstack([self.points, self.covariances.reshape(-1, 9)])
        sums = np.stack([np.bincount(inv, flat[:, c], minlength=m) for c in range(12)], axis=1)
        mean = sums / counts[:, None]
        return SonarCloud(mean[:, :3], mean[:, 3:].reshape(m, 3, 3))

    def level(self, voxel_m: float, surface: SurfaceModel | None = None):
        """Open3D cloud at ``voxel_m`` with GICP covariances (cached); see :meth:`level_arrays`."""
        return self.level_arrays(voxel_m, surface)[0]

    def level_arrays(self, voxel_m: float, surface: SurfaceModel | None = None):
        """``(open3d cloud, points (M, 3), covariances (M, 3, 3), normals (M, 3),
        information covariances (M, 3, 3))`` at ``voxel_m``: voxel means of the points; per
        point the voxel's mean sensor covariance plus the surface model's
        (:class:`SurfaceModel`: thin along the local normal, loose along the surface), which
        the alignment uses; and the sensor covariance plus a voxel-sized plane, which the
        Hessian uses (:func:`gicp_hessian` weighs residuals along the normal only, so the
        looseness in the plane must not leak into it through a neighbour's tilted normal).
        Cached per voxel size and model."""
        sm = surface or SurfaceModel()
        key = (round(float(voxel_m), 6), sm)
        if key in self._levels:
            return self._levels[key]
        ds = self.downsampled(voxel_m)
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(ds.points))
        n = len(ds)
        C_sensor = ds.covariances
        h = max(voxel_m, 0.02)
        if n >= 5:
            pcd.estimate_normals(
                o3d.geometry.KDTreeSearchParamHybrid(
                    radius=sm.normal_radius_voxels * max(voxel_m, 0.05), max_nn=15
                )
            )
            normals = np.asarray(pcd.normals).copy()
            s_in = max(h, sm.in_plane_sigma_m)
            nn = normals[:, :, None] * normals[:, None, :]
            thin = (sm.normal_eps * h) ** 2 * nn
            C = C_sensor + s_in**2 * (np.eye(3) - nn) + thin
            C_info = C_sensor + h**2 * (np.eye(3) - nn) + thin
        else:
            C = C_info = C_sensor + np.eye(3) * h**2
            normals = np.tile([1.0, 0.0, 0.0], (n, 1))
        pcd.covariances = o3d.utility.Matrix3dVector(C)
        self._levels[key] = (pcd, ds.points, C, normals, C_info)
        return self._levels[key]


@dataclass(frozen=True)
class SurfaceModel:
    """GICP's local surface model around each voxel mean: sigma ``normal_eps * voxel`` along
    the normal (estimated over ``normal_radius_voxels`` voxels) and ``in_plane_sigma_m`` (at
    least the voxel) along the surface.

    Why loose along the surface: two sonar clouds sample a surface at different points (the ray
    pattern moves with the vehicle), so the offset of a nearest neighbour along the surface is
    sampling, not misalignment. GICP's plane model with the voxel size in the plane (Segal et
    al.) penalises that offset; on pier dives (seabed plus a few pilings) the sampling pattern
    then pulled every loop closure the same way along the yaw-lateral valley, by +0.6 deg on
    noise-free clouds at the true poses. Loose in the plane, only the distance along the
    normal counts, as in :func:`gicp_hessian`.
    """

    in_plane_sigma_m: float = 0.8
    normal_eps: float = 0.05
    normal_radius_voxels: float = 2.0


def surface_model(config) -> SurfaceModel:
    """The GICP surface model of a ``NavConfig`` (``icp_in_plane_sigma_m``,
    ``icp_normal_radius_voxels``)."""
    return SurfaceModel(
        in_plane_sigma_m=config.icp_in_plane_sigma_m,
        normal_radius_voxels=config.icp_normal_radius_voxels,
    )


# ---------------------------------------------------------------------- registration
@dataclass(frozen=True)
class Registration:
    """Result: ``T_target_source`` maps source-frame points into the target frame."""

    T_target_source: np.ndarray
    fitness: float  # fraction of source points with a correspondence (finest level)
    inlier_rmse: float  # m
    n_correspondences: int
    information: np.ndarray  # 6x6 on the right (source-frame) perturbation, [rot, trans]
    residual_variance: float = 1.0  # s^2: GICP chi-square per degree of freedom
    observable: np.ndarray | None = None  # (6, m) basis of observed directions (right tangent)
    # The same fitness over the source points on steep surfaces (normal within 45 deg of
    # horizontal in the source frame): pilings and walls, which fix the horizontal position
    # and heading. A seabed matches at any heading, so plain fitness cannot vouch for those.
    structure_fitness: float = 0.0
    n_structure: int = 0
    # RMS radius (m, at least 1) of the matched source points: the length that scales
    # rotations against translations in the observability test.
    radius_m: float = 1.0


def gicp_hessian(
    src_pts: np.ndarray,
    src_cov: np.ndarray,
    tgt_pts: np.ndarray,
    tgt_cov: np.ndarray,
    tgt_normals: np.ndarray,
    T: np.ndarray,
) -> tuple[np.ndarray, float]:
    """Gauss-Newton Hessian (6x6, left perturbation in the target frame, [rot, trans]) of the
    matched pairs ``(src_pts[i], tgt_pts[i])`` at ``T``, and their residual variance.

    Only the residual along the target's surface normal ``n`` carries information: along the
    surface the two clouds sample different points, so a pair pins nothing there (a full 3-D
    GICP weight would make a lone pipe look fixed along its axis). The residual
    ``e = n.(q - T p)`` has variance ``n^T (C_q + R C_p R^T) n`` (sonar ellipsoids and surface
    thickness) and, for a left perturbation ``Exp(w, v) T``, Jacobian ``-[Tp x n, n]``.
    ``s^2 = sum e^2 / var / (n - 6)`` is the chi-square per degree of freedom.
    """
    R, t = T[:3, :3], T[:3, 3]
    p = src_pts @ R.T + t
    nrm = tgt_normals
    e = np.einsum("ni,ni->n", nrm, tgt_pts - p)
    C = tgt_cov + rotate_covariances(src_cov, R)
    var = np.maximum(np.sum(C * (nrm[:, :, None] * nrm[:, None, :]), axis=(1, 2)), 1e-12)
    J = np.hstack([np.cross(p, nrm), nrm])
    H = (J / var[:, None]).T @ J
    s2 = float(np.sum(e**2 / var)) / max(len(p) - 6, 1)
    return 0.5 * (H + H.T), s2


def observable_directions(
    information: np.ndarray, length_m: float, max_sigma_m: float, min_ratio: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split the tangent into observed and unobserved directions.

    Rotations are scaled by ``length_m`` (the cloud's radius: a rotation of w rad moves its
    points by about ``w * length_m``) so that the eigenvalues of the information compare in
    1/m^2. A direction is unobservable when its sigma exceeds ``max_sigma_m`` or its
    eigenvalue is below ``min_ratio`` times the largest (the cloud slides freely along it).
    Returns ``(basis (6, m) in the unscaled tangent, eigenvalues (6,), observed mask (6,))``;
    the basis is orthonormal in the scaled metric.
    """
    S = np.diag([length_m] * 3 + [1.0] * 3)
    Si = np.linalg.inv(S)
    Ls = Si @ information @ Si  # information of the scaled tangent x_s = S x
    w, U = np.linalg.eigh(0.5 * (Ls + Ls.T))
    w = np.maximum(w, 0.0)
    strong = (w > 1.0 / max_sigma_m**2) & (w > min_ratio * w.max())
    return Si @ U[:, strong], w, strong


def register_gicp(
    source: SonarCloud,
    target: SonarCloud,
    T_init: np.ndarray,
    *,
    levels: Sequence[tuple[float, float]] = ((0.4, 1.5), (0.2, 0.6), (0.1, 0.3)),
    max_iterations: int = 30,
    kernel_k: float = 0.0,
    cov_inflation: float = 1.0,
    degenerate_sigma_m: float = 0.3,
    degenerate_ratio: float = 1e-3,
    surface: SurfaceModel | None = None,
) -> Registration:
    """Multi-resolution GICP of ``source`` onto ``target`` from ``T_init`` (target <- source).

    ``levels`` are ``(voxel_m, max_correspondence_m)`` pairs, coarse to fine: the coarse level
    pulls in a guess that is a metre off, the fine one gives the accuracy. The information is
    ``H / (s^2 cov_inflation)`` at the finest level, mapped to the right (source-frame)
    perturbation that GTSAM's ``BetweenFactorPose3`` uses; ``cov_inflation`` accounts for
    errors shared by neighbouring points (the same beam, the same dead-reckoned frame
    placement), which the independent-point Hessian cannot see. ``kernel_k > 0`` puts a Tukey
    kernel of that many sigmas on the finest level; ``surface`` is the surface model of both
    clouds' covariances (:class:`SurfaceModel`).
    """
    T = np.asarray(T_init, dtype=np.float64).copy()
    crit = reg.ICPConvergenceCriteria(max_iteration=int(max_iterations))
    res = None
    src = tgt = None
    for voxel, max_corr in levels:
        src, tgt = source.level_arrays(voxel, surface), target.level_arrays(voxel, surface)
        if len(src[1]) < 6 or len(tgt[1]) < 6:
            break
        # Open3D whitens GICP residuals, so the kernel width is in sigmas; coarse levels stay
        # L2 (their guess may be many sigmas off), trimmed by the correspondence distance.
        last = (voxel, max_corr) == tuple(levels[-1])
        kern = reg.TukeyLoss(kernel_k) if (kernel_k and last) else reg.L2Loss()
        est = reg.TransformationEstimationForGeneralizedICP(1e-3, kern)
        res = reg.registration_generalized_icp(src[0], tgt[0], max_corr, T, est, crit)
        T = np.array(res.transformation)
    corr = np.asarray(res.correspondence_set) if res is not None else np.zeros((0, 2), int)
    n = len(corr)
    if n < 6:
        return Registration(T, 0.0, np.inf, n, 1e-6 * np.eye(6), np.inf, np.zeros((6, 0)))
    steep = np.abs(src[3][:, 2]) < math.sqrt(0.5)
    n_steep = int(steep.sum())
    s_fit = float(steep[corr[:, 0]].sum()) / max(n_steep, 1)
    sp, sc = src[1][corr[:, 0]], src[4][corr[:, 0]]
    tp, tc, tn = tgt[1][corr[:, 1]], tgt[4][corr[:, 1]], tgt[3][corr[:, 1]]
    H_left, s2 = gicp_hessian(sp, sc, tp, tc, tn, T)
    # Residual variance below 1 would mean the covariances were too pessimistic: keep them.
    info_left = H_left / (max(s2, 1.0) * max(cov_inflation, 1e-9))
    Ad = gtsam.Pose3(T).AdjointMap()  # xi_left = Ad xi_right
    info = Ad.T @ info_left @ Ad
    info = 0.5 * (info + info.T)
    length = max(float(np.sqrt(np.mean(np.sum((sp - sp.mean(0)) ** 2, axis=1)))), 1.0)
    basis, _, _ = observable_directions(info, length, degenerate_sigma_m, degenerate_ratio)
    return Registration(
        T,
        float(res.fitness),
        float(res.inlier_rmse),
        n,
        info + 1e-9 * np.eye(6),
        s2,
        basis,
        s_fit,
        n_steep,
        length,
    )


def restrict_observable(
    result: Registration, allowed: np.ndarray, max_sigma_m: float, min_ratio: float
) -> Registration:
    """The registration with its observed directions limited to the span of ``allowed``
    (6, k; orthonormal columns, each a pure rotation or a pure translation of the right
    tangent): the strong eigen-directions of its information restricted there, by the same
    test as :func:`observable_directions` (rotations scaled by the cloud's radius).

    :func:`constrain_observable` then measures only those directions and keeps the guess on
    the rest. Loop closures use it to measure heading and horizontal position only: the
    roll, pitch and depth of two keyframes are known absolutely (gravity, pressure) far
    better than a registration of two partial sonar clouds determines them."""
    A = np.asarray(allowed, dtype=np.float64)
    rot = np.linalg.norm(A[:3], axis=0) > 0.5
    scale = np.where(rot, max(result.radius_m, 1.0), 1.0)
    M = A.T @ result.information @ A / np.outer(scale, scale)
    w, U = np.linalg.eigh(0.5 * (M + M.T))
    w = np.maximum(w, 0.0)
    strong = (w > 1.0 / max_sigma_m**2) & (w > min_ratio * max(w.max(), 1e-300))
    basis = A @ (U[:, strong] / scale[:, None])
    return dataclasses.replace(result, observable=basis)


def constrain_observable(
    T_guess: np.ndarray, result: Registration
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The registration as a factor on its observed directions only.

    ``delta = Log(T_guess^-1 T_reg)`` is projected onto the observed basis; along the rest the
    guess (the graph's prior) is kept and the information is dropped, so a pipe seen alone
    never drags the pose along itself. Returns ``(T_measured, information, delta_kept)``.
    """
    B = result.observable if result.observable is not None else np.eye(6)
    delta = gtsam.Pose3.Logmap(gtsam.Pose3(np.linalg.inv(T_guess) @ result.T_target_source))
    if B.shape[1] == 0:
        return T_guess.copy(), 1e-9 * np.eye(6), np.zeros(6)
    # Oblique projection along the unobserved directions, orthogonal in the information metric.
    L = result.information
    M = B.T @ L @ B
    P = B @ np.linalg.solve(M, B.T @ L)
    kept = P @ delta
    T = T_guess @ gtsam.Pose3.Expmap(kept).matrix()
    info = P.T @ L @ P
    return T, 0.5 * (info + info.T) + 1e-9 * np.eye(6), kept


def covariance_from_information(info: np.ndarray) -> np.ndarray:
    """Covariance of a (possibly rank-deficient) information; unobserved directions get 1e6."""
    w, U = np.linalg.eigh(0.5 * (info + info.T))
    w = np.maximum(w, 1e-12)
    return (U / w) @ U.T


# ---------------------------------------------------------------------- legacy ICP helpers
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
    """Plain Open3D ICP (point-to-plane or point-to-point) of Open3D clouds, kept as a
    baseline for :func:`register_gicp`; information ``(sum J^T J) n_eff / (N sigma_m^2)``."""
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
    """:func:`constrain_observable` with the basis from an absolute sigma test in GTSAM's mixed
    rad / m tangent (eigen-directions of the information with sigma above ``max_sigma``)."""
    w, U = np.linalg.eigh(result.information)
    basis = U[:, w > 1.0 / max_sigma**2]
    return constrain_observable(T_guess, dataclasses.replace(result, observable=basis))
