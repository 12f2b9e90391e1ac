"""Typed configuration of the navigation stage (dead reckoning, keyframes, pose graph).

Defaults follow the authors' public sonar SLAM on the paper's vehicle (McConnell, Martin &
Englot, "Fusing Concurrent Orthogonal Wide-aperture Sonar Images for Dense Underwater 3D
Reconstruction", IROS 2020): keyframes after >= 1 s and (>= 3 m or >= 30 deg) is their
policy; we default to a denser 1 m / 15 deg so that consecutive forward-looking sonar clouds
still overlap, and ICP sigmas of 0.1 m / 0.01 rad as the authors used.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from mapper.errors import MapperError


class NavError(MapperError, ValueError):
    """Bad navigation input or a bad navigation setting."""


_CHOICES = {
    "between": ("dead_reckoning", "imu_preintegration"),
    "robust": ("huber", "cauchy", "none"),
    "icp_method": ("point_to_plane", "point_to_point"),
}


@dataclass(frozen=True)
class NavConfig:
    """Navigation stage settings. Distances in m, angles in degrees (human-facing), times in s."""

    # Between-keyframe factors: "dead_reckoning" (BetweenFactorPose3 from the EKF front end) or
    # "imu_preintegration" (CombinedImuFactor with bias states plus DVL velocity factors).
    between: str = "dead_reckoning"
    # Keyframe policy: at least keyframe_min_s since the last keyframe AND (moved
    # keyframe_min_m OR turned keyframe_min_deg); keyframe_max_s forces one when hovering.
    keyframe_min_s: float = 1.0
    keyframe_min_m: float = 1.0
    keyframe_min_deg: float = 15.0
    keyframe_max_s: float = 30.0
    # Unary factors per keyframe.
    depth_factor: bool = True
    attitude_factor: bool = True
    # Sonar registration (Open3D ICP between fused keyframe clouds, body frame).
    icp: bool = True
    icp_method: str = "point_to_plane"
    icp_voxel_m: float = 0.1
    # A keyframe's cloud for ICP: the frames of the last icp_submap_s seconds merged by dead
    # reckoning (0 = the keyframe's own frame only).
    icp_submap_s: float = 3.0
    icp_max_correspondence_m: float = 0.5
    icp_max_iterations: int = 40
    icp_min_points: int = 50
    icp_min_fitness: float = 0.6
    icp_max_rmse_m: float = 0.15
    # Register each keyframe against this many previous keyframes. Off by default: on
    # simulated pier dives sequential ICP between sparse fused clouds only added error to
    # the DVL + IMU + depth odometry (ATE 60 s dive 0.31 vs 0.19 m without; 10-minute dive
    # 0.28 vs 0.20 m; 5-minute odometry benchmark 0.050 vs 0.046 m); loop closures do the work.
    icp_sequential: int = 0
    # ICP information: (sum J^T J / N) * icp_effective_points / icp_sigma_trans_m^2, i.e. the
    # cloud counts as this many independent points of this noise (see registration.register).
    icp_sigma_trans_m: float = 0.1
    icp_effective_points: float = 100.0
    # ICP result directions with a standard deviation above this (rad / m) are degenerate:
    # the factor keeps the prior there (registration.observable_part).
    icp_degenerate_sigma: float = 0.3
    # Sequential ICP results that move the prior relative pose more than this are rejected.
    icp_max_correction_m: float = 0.5
    icp_max_correction_deg: float = 5.0
    loop_closures: bool = True
    loop_min_separation: int = 8  # keyframes apart
    loop_max_distance_m: float = 4.0
    loop_max_yaw_deg: float = 45.0
    loop_min_overlap: float = 0.3
    loop_min_fitness: float = 0.6
    loop_max_candidates: int = 2
    # Keyframes between accepted loop closures: sparse rungs keep the Bayes tree thin, so the
    # iSAM2 update stays ~1 ms at 1000 keyframes (a rung at every keyframe costs ~20 ms).
    loop_min_interval: int = 5
    robust: str = "huber"
    robust_k: float = 1.345
    # "Keyframes moved" event thresholds.
    moved_threshold_m: float = 0.02
    moved_threshold_deg: float = 0.5
    # Dead-reckoning between-factor noise: a floor plus growth with distance and time.
    dr_sigma_trans_min_m: float = 0.01
    dr_sigma_trans_per_m: float = 0.02
    dr_sigma_rot_min_rad: float = 0.002
    dr_sigma_yaw_per_s: float = 0.0015
    dr_sigma_tilt_per_s: float = 0.0002
    # Prior on the first keyframe: [rot (rad), trans (m)].
    prior_sigma_rot_rad: float = 0.001
    prior_sigma_trans_m: float = 0.001
    # EKF front end: body-velocity random walk (m/s/sqrt(s)).
    ekf_velocity_random_walk: float = 0.05
    # Gyro-integration tilt correction time constant (s) when the IMU has no orientation.
    tilt_correction_tau_s: float = 20.0
    use_imu_orientation: bool = True
    # Complementary filter of the IMU's orientation output with its gyro (s; 0 = raw output).
    attitude_smoothing_tau_s: float = 1.0
    # iSAM2.
    isam2_relinearize_threshold: float = 0.01
    isam2_relinearize_skip: int = 1
    # Decimation of the stored dead-reckoning trajectory (s between stored poses; 0 = all).
    dr_history_dt_s: float = 0.05

    def __post_init__(self) -> None:
        for key, choices in _CHOICES.items():
            if getattr(self, key) not in choices:
                raise NavError(
                    f"nav.{key}: must be one of {list(choices)} (got {getattr(self, key)!r})"
                )
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or isinstance(v, str):
                continue
            if not math.isfinite(v) or v < 0:
                raise NavError(f"nav.{f.name}: must be a finite number >= 0 (got {v!r})")

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> NavConfig:
        """Build from a dict (e.g. a TOML table); unknown keys raise :class:`NavError`."""
        names = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - set(names))
        if unknown:
            raise NavError(f"nav.{unknown[0]}: unknown key; allowed keys are {sorted(names)}")
        kwargs = {}
        for k, v in d.items():
            default = getattr(cls, k)
            if isinstance(default, bool) != isinstance(v, bool) or (
                isinstance(default, str) != isinstance(v, str)
            ):
                raise NavError(f"nav.{k}: expected {type(default).__name__}, got {v!r}")
            if isinstance(default, float) and isinstance(v, int) and not isinstance(v, bool):
                v = float(v)
            if (
                isinstance(default, int)
                and not isinstance(default, bool)
                and not isinstance(v, int)
            ):
                raise NavError(f"nav.{k}: expected int, got {v!r}")
            kwargs[k] = v
        return cls(**kwargs)
