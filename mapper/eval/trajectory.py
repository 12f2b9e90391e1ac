"""Trajectory accuracy against ground truth: ATE RMSE (SE(3) or no alignment), RPE, depth RMSE,
and TUM trajectory files (``stamp tx ty tz qx qy qz qw``, readable by evo).

Poses are ``(N, 4, 4) T_map_body``; stamps float seconds. Pure numpy, no I/O except TUM files.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from mapper.errors import MapperError


class TrajectoryError(MapperError, ValueError):
    """Bad trajectory input (shapes, stamps, files)."""


def _poses(P: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(P, dtype=np.float64)
    if a.ndim != 3 or a.shape[1:] != (4, 4):
        raise TrajectoryError(f"{name}: expected shape (N, 4, 4), got {a.shape}")
    if not np.isfinite(a).all():
        raise TrajectoryError(f"{name}: contains non-finite values")
    return a


def _stamps(t: np.ndarray, n: int, name: str) -> np.ndarray:
    a = np.asarray(t, dtype=np.float64)
    if a.shape != (n,):
        raise TrajectoryError(f"{name}: expected shape ({n},), got {a.shape}")
    if n > 1 and not (np.diff(a) > 0).all():
        raise TrajectoryError(f"{name}: stamps must be strictly increasing")
    return a


def associate(
    stamps_est: np.ndarray, stamps_gt: np.ndarray, max_dt: float = 0.02
) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i_est, i_gt) of nearest stamps within ``max_dt`` seconds."""
    te, tg = np.asarray(stamps_est, float), np.asarray(stamps_gt, float)
    if len(tg) == 0 or len(te) == 0:
        return np.zeros(0, int), np.zeros(0, int)
    j = np.clip(np.searchsorted(tg, te), 1, len(tg) - 1) if len(tg) > 1 else np.zeros(len(te), int)
    if len(tg) > 1:
        j = np.where(np.abs(tg[j - 1] - te) <= np.abs(tg[j] - te), j - 1, j)
    ok = np.abs(tg[j] - te) <= max_dt
    return np.flatnonzero(ok), j[ok]


def poses_from_samples(samples) -> tuple[np.ndarray, np.ndarray]:
    """Stamps (N,) s and poses (N, 4, 4) of ``PoseSample``s (a log's ground truth)."""
    from mapper.transforms import quat_to_matrix

    stamps = np.array([s.stamp for s in samples], dtype=np.float64)
    poses = np.tile(np.eye(4), (len(samples), 1, 1))
    for i, s in enumerate(samples):
        poses[i, :3, :3] = quat_to_matrix(s.orientation)
        poses[i, :3, 3] = s.position
    return stamps, poses


def poses_at(stamps: np.ndarray, stamps_gt: np.ndarray, poses_gt: np.ndarray) -> np.ndarray:
    """(N, 4, 4) ground-truth poses at ``stamps`` (s): positions linear, rotations slerped
    between the two neighbouring samples; stamps outside the samples take the end ones."""
    poses_gt = _poses(poses_gt, "poses_gt")
    tg = _stamps(stamps_gt, len(poses_gt), "stamps_gt")
    t = np.clip(np.asarray(stamps, float), tg[0], tg[-1])
    if len(tg) == 1:
        return np.repeat(poses_gt, len(t), axis=0)
    j = np.clip(np.searchsorted(tg, t, side="right"), 1, len(tg) - 1)
    w = (t - tg[j - 1]) / np.maximum(tg[j] - tg[j - 1], 1e-12)
    out = np.tile(np.eye(4), (len(t), 1, 1))
    p0, p1 = poses_gt[j - 1, :3, 3], poses_gt[j, :3, 3]
    out[:, :3, 3] = p0 + w[:, None] * (p1 - p0)
    r0 = Rotation.from_matrix(poses_gt[j - 1, :3, :3])
    step = (r0.inv() * Rotation.from_matrix(poses_gt[j, :3, :3])).as_rotvec()
    out[:, :3, :3] = (r0 * Rotation.from_rotvec(w[:, None] * step)).as_matrix()
    return out


def align_se3(est_xyz: np.ndarray, gt_xyz: np.ndarray) -> np.ndarray:
    """4x4 rigid transform ``T`` minimising ``|T est - gt|`` (Umeyama without scale)."""
    mu_e, mu_g = est_xyz.mean(axis=0), gt_xyz.mean(axis=0)
    C = (gt_xyz - mu_g).T @ (est_xyz - mu_e) / len(est_xyz)
    U, _, Vt = np.linalg.svd(C)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = mu_g - R @ mu_e
    return T


@dataclass(frozen=True)
class TrajectoryErrors:
    ate_rmse_m: float
    ate_max_m: float
    rpe_trans_rmse_m: float
    rpe_rot_rmse_deg: float
    depth_rmse_m: float
    n: int
    T_align: np.ndarray


def _rot_angle(R: np.ndarray) -> np.ndarray:
    c = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.arccos(np.clip(c, -1.0, 1.0))


def ate(est: np.ndarray, gt: np.ndarray, align: str = "se3") -> tuple[float, np.ndarray]:
    """ATE RMSE (m) of associated poses and the alignment used (``"se3"`` or ``"none"``)."""
    est, gt = _poses(est, "est"), _poses(gt, "gt")
    if est.shape != gt.shape or len(est) == 0:
        raise TrajectoryError(f"est, gt: need equal non-empty lengths ({len(est)} vs {len(gt)})")
    if align == "se3":
        T = align_se3(est[:, :3, 3], gt[:, :3, 3]) if len(est) >= 3 else np.eye(4)
    elif align == "none":
        T = np.eye(4)
    else:
        raise TrajectoryError(f"align: must be 'se3' or 'none' (got {align!r})")
    p = est[:, :3, 3] @ T[:3, :3].T + T[:3, 3]
    return float(np.sqrt(np.mean(np.sum((p - gt[:, :3, 3]) ** 2, axis=1)))), T


def rpe(est: np.ndarray, gt: np.ndarray, delta: int = 1) -> tuple[float, float]:
    """RPE over ``delta`` poses: translation RMSE (m) and rotation RMSE (deg)."""
    est, gt = _poses(est, "est"), _poses(gt, "gt")
    if len(est) <= delta:
        return float("nan"), float("nan")
    inv = np.linalg.inv
    de = inv(est[:-delta]) @ est[delta:]
    dg = inv(gt[:-delta]) @ gt[delta:]
    E = inv(dg) @ de
    t = np.sqrt(np.mean(np.sum(E[:, :3, 3] ** 2, axis=1)))
    r = np.sqrt(np.mean(_rot_angle(E[:, :3, :3]) ** 2))
    return float(t), float(np.degrees(r))


def depth_rmse(est: np.ndarray, gt: np.ndarray) -> float:
    """RMSE (m) of z, unaligned: depth is absolute (map z up, depth = -z)."""
    est, gt = _poses(est, "est"), _poses(gt, "gt")
    return float(np.sqrt(np.mean((est[:, 2, 3] - gt[:, 2, 3]) ** 2)))


def evaluate(
    stamps_est: np.ndarray,
    poses_est: np.ndarray,
    stamps_gt: np.ndarray,
    poses_gt: np.ndarray,
    *,
    align: str = "se3",
    max_dt: float = 0.02,
    rpe_delta: int = 1,
) -> TrajectoryErrors:
    """Associate by stamp, then ATE (aligned), RPE and depth RMSE."""
    poses_est = _poses(poses_est, "poses_est")
    poses_gt = _poses(poses_gt, "poses_gt")
    te = _stamps(stamps_est, len(poses_est), "stamps_est")
    tg = _stamps(stamps_gt, len(poses_gt), "stamps_gt")
    ie, ig = associate(te, tg, max_dt)
    if len(ie) == 0:
        raise TrajectoryError(f"no estimated stamp within {max_dt} s of a ground-truth stamp")
    e, g = poses_est[ie], poses_gt[ig]
    a, T = ate(e, g, align)
    d = np.linalg.norm(e[:, :3, 3] @ T[:3, :3].T + T[:3, 3] - g[:, :3, 3], axis=1)
    rt, rr = rpe(e, g, rpe_delta)
    return TrajectoryErrors(a, float(d.max()), rt, rr, depth_rmse(e, g), len(ie), T)


#: A loop closure whose measured relative pose is this far from the true one is wrong.
FALSE_CLOSURE_M = 0.3
FALSE_CLOSURE_DEG = 3.0


def loop_closure_errors(
    closures: list[dict],
    true_poses: Callable[[np.ndarray], np.ndarray],
    latency_s: float = 0.0,
) -> np.ndarray:
    """(N, 2) error of each accepted loop closure against the truth: translation (m) and
    rotation (deg) of its measured relative pose ``T_ij`` (keyframe i to j, body frames)
    against the true one between the two keyframes' stamps (``stamp_i``, ``stamp_j``, s).
    ``true_poses(stamps)`` gives the true (N, 4, 4) poses, e.g. ``lambda t: poses_at(t,
    stamps_gt, poses_gt)``, taken ``latency_s`` before the stamps (frames stamped after their
    pings). A closure is false when either exceeds ``FALSE_CLOSURE_M`` / ``FALSE_CLOSURE_DEG``."""
    out = np.zeros((len(closures), 2))
    for k, lc in enumerate(closures):
        t = np.array([lc["stamp_i"], lc["stamp_j"]], float) - latency_s
        Ti, Tj = true_poses(t)
        true_ij = np.linalg.solve(Ti, Tj)
        d = np.linalg.solve(true_ij, np.asarray(lc["T_ij"], float))
        out[k] = np.linalg.norm(d[:3, 3]), np.degrees(_rot_angle(d[None, :3, :3])[0])
    return out


def count_false_closures(errors: np.ndarray) -> int:
    """How many rows of :func:`loop_closure_errors` are false closures."""
    e = np.asarray(errors, float).reshape(-1, 2)
    return int(np.count_nonzero((e[:, 0] > FALSE_CLOSURE_M) | (e[:, 1] > FALSE_CLOSURE_DEG)))


def write_tum(path: str | Path, stamps: np.ndarray, poses: np.ndarray) -> None:
    """Write ``stamp tx ty tz qx qy qz qw`` lines (evo's TUM format)."""
    poses = _poses(poses, "poses")
    t = _stamps(stamps, len(poses), "stamps")
    q = Rotation.from_matrix(poses[:, :3, :3]).as_quat()
    data = np.column_stack([t, poses[:, :3, 3], q])
    np.savetxt(path, data, fmt="%.9f", header="timestamp tx ty tz qx qy qz qw")


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM file: stamps (N,) and poses (N, 4, 4)."""
    try:
        data = np.loadtxt(path, comments="#", ndmin=2)
    except (OSError, ValueError) as e:
        raise TrajectoryError(f"{path}: cannot read a TUM trajectory ({e})") from None
    if data.shape[1] != 8:
        raise TrajectoryError(f"{path}: expected 8 columns, got {data.shape[1]}")
    P = np.tile(np.eye(4), (len(data), 1, 1))
    P[:, :3, 3] = data[:, 1:4]
    P[:, :3, :3] = Rotation.from_quat(data[:, 4:8]).as_matrix()
    return data[:, 0], P
