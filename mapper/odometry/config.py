"""Typed configuration of the navigation stage (dead reckoning, keyframes, pose graph).

Defaults follow the authors' public sonar SLAM on the paper's vehicle (McConnell, Martin &
Englot, "Fusing Concurrent Orthogonal Wide-aperture Sonar Images for Dense Underwater 3D
Reconstruction", IROS 2020): keyframes after >= 1 s and (>= 3 m or >= 30 deg) is their
policy; we default to a denser 1 m / 15 deg so that consecutive forward-looking sonar clouds
still overlap. Registration covariances come from the clouds (GICP Hessian), not constants.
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
    "loop_robust": ("huber", "cauchy", "none"),
    "icp_method": ("gicp", "point_to_plane", "point_to_point"),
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
    # Sonar registration: Open3D generalized ICP between keyframe clouds (body frame) with
    # per-point covariances from the sonar geometry (registration.sonar_covariances), coarse to
    # fine over icp_levels voxel sizes (icp_voxel_m doubled per coarser level, with
    # correspondence distances icp_max_correspondence_m doubled likewise).
    icp: bool = True
    icp_method: str = "gicp"
    icp_voxel_m: float = 0.1
    icp_levels: int = 3
    icp_max_correspondence_m: float = 0.3
    # A keyframe's own cloud: the frames since the previous keyframe (at most icp_submap_s
    # seconds of them) placed by dead reckoning, which is cm-accurate over seconds. Own
    # clouds of different keyframes share no frame, so two registrations never measure the
    # same points twice.
    icp_submap_s: float = 3.0
    # GICP surface model (registration.SurfaceModel): sigma along the surface (m) and the
    # normal-estimation radius (in voxels). Loose along the surface: a nearest neighbour's
    # offset along it is sampling, and the voxel-sized plane model biased loop closures on
    # simulated pier dives by +0.6 deg (noise-free clouds at true poses; 0.03 deg with this).
    icp_in_plane_sigma_m: float = 0.8
    icp_normal_radius_voxels: float = 2.0
    icp_max_iterations: int = 30
    icp_min_points: int = 50
    icp_min_fitness: float = 0.5
    icp_max_rmse_m: float = 0.15
    # Sonar point noise (1 sigma): range (0 = the rig's range resolution), bearing and
    # elevation (about half the Oculus beam widths).
    icp_sigma_range_m: float = 0.0
    icp_sigma_bearing_deg: float = 0.5
    icp_sigma_elevation_deg: float = 0.5
    # The Hessian treats points as independent; neighbouring returns share beams and
    # dead-reckoned placement, so the factor covariance is s^2 H^-1 times this.
    icp_cov_inflation: float = 100.0
    # Tukey kernel on the finest level's whitened residuals (sigmas; 0 = L2).
    icp_kernel_sigmas: float = 0.0
    # Unobservable directions (registration.observable_directions): sigma above this (m, with
    # rotations scaled by the cloud radius), or information below this fraction of the
    # strongest direction. There the factor keeps the graph's prior.
    icp_degenerate_sigma: float = 0.3
    icp_degenerate_ratio: float = 1e-4
    # Sequential registration: each keyframe's own cloud against a local submap of the own
    # clouds of this many previous keyframes (placed by the graph), factor to the previous
    # keyframe (0 = off). Off by default: on the returning biased-gyro dives it does not lower
    # the ATE (2-minute dive 0.028 m on vs 0.028 m off, 5-minute 0.045 vs 0.039 m,
    # benchmarks/odometry.py). Over a few keyframes the DVL + AHRS odometry, its heading bias
    # estimated, is better than the narrow (20 x 20 deg) overlap cone can register.
    icp_sequential: int = 0
    # Sequential results that move the graph's relative pose more than this are rejected.
    icp_max_correction_m: float = 0.3
    icp_max_correction_deg: float = 3.0
    loop_closures: bool = True
    loop_min_separation: int = 8  # keyframes apart
    # Candidate search: old keyframes within loop_max_distance_m + loop_search_sigmas x the
    # current keyframe's horizontal marginal sigma (capped at loop_max_search_m), and within
    # loop_max_yaw_deg + loop_search_sigmas x its yaw sigma.
    loop_max_distance_m: float = 3.0
    loop_search_sigmas: float = 3.0
    loop_max_search_m: float = 15.0
    loop_max_yaw_deg: float = 30.0
    # Registration from a drifted guess: yaw seeds every loop_yaw_step_deg within the
    # search's yaw window (at most loop_max_yaw_seed_deg), a coarsest level with this
    # correspondence distance, then the fine levels.
    loop_yaw_step_deg: float = 8.0
    loop_max_yaw_seed_deg: float = 24.0
    loop_coarse_correspondence_m: float = 2.0
    # Loop submaps: a keyframe's own cloud plus those of this many neighbours on each side.
    loop_submap_keyframes: int = 4
    # Fitness over all source points, and over its steep-surface points: the pilings and
    # walls that fix heading and position (a seabed fits anywhere). On simulated pier dives
    # closures off by > 3 deg had a steep fitness of 0.76-0.81, good ones 0.93-1.0.
    loop_min_fitness: float = 0.5
    loop_min_structure_fitness: float = 0.85
    # A closure must itself be well determined in heading and horizontal position (its GICP
    # Hessian sigmas, map frame, roll, pitch and depth held). Measured in all six directions,
    # closures off by 4-6 deg (mostly in roll) had 1.6-1.8 deg / 0.24-0.25 m on simulated
    # pier dives, and 1.5 deg / 0.2 m was the limit. Held in roll, pitch and depth, the
    # 10-minute pier and mooring dives' registrations up to 3 deg / 0.3 m were 0.5 deg /
    # 0.07 m off (median; chi-square of the truth 0.45-1.3 for 3 DOF, so the sigmas are
    # pessimistic) and the only ones more than 3 deg off were gross (10 deg), far outside
    # the prior gate. Limit 3 deg / 0.3 m: cloud MAE 7.26 -> 5.61 cm on the mooring dive
    # (closures 7 -> 28, none false), 5.67 -> 5.75 cm on the pier dive (21 -> 28, none false).
    loop_max_sigma_deg: float = 3.0
    loop_max_sigma_m: float = 0.3
    # Loop search every this many keyframes (every keyframe while closures wait for PCM
    # support).
    loop_attempt_every: int = 2
    # A loop closure measures heading and horizontal position only (roll, pitch and depth
    # come from gravity and pressure; navigator.Navigator._gate_closure).
    # Prior gate: chi-square (3 DOF, 99.9 %) of its correction under the graph's marginal
    # covariance plus the gyro-bias drift.
    loop_gate_chi2: float = 16.27
    # The registration's covariance in that gate, times this: the Hessian covariance
    # (icp_cov_inflation included) is about 2.5x too wide in heading for loop closures (RMS
    # error / sigma 0.36 over the 10-minute returning dive's good closures; chi-square of the
    # truth 0.45-1.3 for 3 DOF on the 10-minute pier and mooring dives), and at full width a
    # closure 6.4 deg / 0.9 m off (sigma 1.95 deg, prior 0.97 deg) passed at 10.3.
    loop_gate_registration_scale: float = 0.16
    # Of those 3 directions, how many the registration must observe (3 = all).
    loop_min_rank: int = 3
    loop_max_candidates: int = 2
    # Keyframes between accepted loop closures: sparse rungs keep the Bayes tree thin, so the
    # iSAM2 update stays ~1 ms at 1000 keyframes (a rung at every keyframe costs ~20 ms).
    loop_min_interval: int = 5
    # PCM (pcm.PairwiseConsistency): chi-square threshold of the 6-DOF cycle error (99 %) and
    # the number of mutually consistent closures (distinct new keyframes) before the first.
    loop_pcm_chi2: float = 16.81
    loop_pcm_min_support: int = 2
    # Kernel on PCM-accepted closures. PCM is the outlier defence; a Huber kernel on a correct
    # closure that corrects many sigmas of drift weighs it down and under-corrects.
    loop_robust: str = "none"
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
    # Heading-bias state (dead-reckoning between factors only): the gyro's bias about the
    # vertical is a graph variable, one per heading_bias_segment_s of the dive joined by the
    # rig's bias random walk, and each between factor's heading is corrected by it
    # (factors.heading_bias_between_factor). A loop closure then corrects the bias, not only
    # the poses of its loop, so the heading stays right after the closure and on the part of
    # the dive before the loop. The between factors' heading sigma then grows by
    # dr_sigma_yaw_per_s_with_bias (what remains: gyro noise, the AHRS filter) instead of
    # dr_sigma_yaw_per_s (which has to cover the unmodelled bias).
    heading_bias_state: bool = True
    heading_bias_segment_s: float = 60.0
    dr_sigma_yaw_per_s_with_bias: float = 0.0002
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
    # The filter starts from one raw AHRS sample and turns its yaw noise out over a few tau;
    # the graph follows the gyro alone for this long (s; 0 = off), then holds the mean
    # offset to the filtered heading over the last initial_heading_average_s
    # (initial_heading.InitialHeading). On the simulated 10-minute pier and mooring dives
    # (seed 0) the first sample was 0.19 deg off the AHRS average, which turned every later
    # pose against the first one: cloud MAE 7.21 -> 6.49 cm (pier) and 7.88 -> 7.24 cm
    # (mooring) with the correction (on the pier dive other loop closures were accepted).
    initial_heading_window_s: float = 6.0
    initial_heading_average_s: float = 3.0
    # iSAM2 relinearizes a variable whose update exceeds these: rotations and every other
    # variable (rad, m/s, bias units), and pose translations (m). With 5 cm the update at
    # 1000 keyframes takes 1.6 ms median (2.6-3.5 ms with 0.01 m), and the returning dives'
    # ATE and heading move by at most 0.2 mm / 0.05 deg; with sequential registration and no
    # loop closure the 2-minute dive ends 0.095 m off instead of 0.064 m
    # (benchmarks/odometry.py).
    isam2_relinearize_threshold: float = 0.01
    isam2_relinearize_threshold_m: float = 0.05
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
