"""The navigation stage: dead reckoning at sensor rate, keyframes in an iSAM2 pose graph with
depth, attitude, odometry (or IMU preintegration + DVL) and sonar ICP / loop-closure factors.

No I/O. Feed navigation samples in time order with :meth:`Navigator.add_nav`, then one call of
:meth:`Navigator.add_frame` per sonar frame (after the samples up to its stamp).
"""

from __future__ import annotations

import math
import warnings
from collections import deque
from dataclasses import dataclass

import gtsam
import numpy as np

from mapper.measurements import DepthSample, DvlSample, ImuSample
from mapper.odometry.config import NavConfig, NavError
from mapper.odometry.dead_reckoning import DeadReckoner, NavWarning
from mapper.odometry.graph import PoseGraph
from mapper.odometry.keyframes import Keyframe, KeyframePolicy, relative_motion
from mapper.odometry.registration import observable_part, overlap, prepare_cloud, register
from mapper.rig import Rig
from mapper.transforms import invert

_UP = np.array([0.0, 0.0, 1.0])
_DEFAULT_CONFIG = NavConfig()


@dataclass(frozen=True)
class FramePlacement:
    """Where a sonar frame sits: anchored to a keyframe by a fixed relative pose."""

    stamp: float
    keyframe_id: int
    T_keyframe_frame: np.ndarray  # (4, 4) body of the frame in the keyframe's body frame
    T_map_body: np.ndarray  # (4, 4) current estimate = T_map_keyframe @ T_keyframe_frame
    is_keyframe: bool


class Navigator:
    """The navigation stage object (see the module docstring)."""

    def __init__(self, rig: Rig, config: NavConfig = _DEFAULT_CONFIG) -> None:
        if not isinstance(config, NavConfig):
            raise NavError(f"config: expected NavConfig, got {type(config).__name__}")
        self.rig = rig
        self.config = config
        self.stats: dict[str, int | float] = {
            "imu_dropped_out_of_order": 0,
            "dvl_dropped_out_of_order": 0,
            "depth_dropped_out_of_order": 0,
            "imu_dropped_nan": 0,
            "dvl_dropped_nan": 0,
            "dvl_dropped_overspeed": 0,
            "depth_dropped_bad": 0,
            "dvl_invalid": 0,
            "dvl_dropouts": 0,
            "imu_gaps": 0,
            "frames": 0,
            "frames_stale_imu": 0,
            "keyframes": 0,
            "icp_factors": 0,
            "icp_rejected": 0,
            "loop_closures": 0,
            "loop_rejected": 0,
            "isam2_ms_median": 0.0,
            "isam2_ms_max": 0.0,
        }
        self.dr = DeadReckoner(rig, config, self.stats)
        self.graph = PoseGraph(config)
        self.policy = KeyframePolicy(config)
        self._kfs: list[Keyframe] = []
        self._reported = np.zeros((0, 4, 4))
        self._last_frame = -math.inf
        self._last_loop_kf = -(10**9)
        self._recent: deque[tuple[float, np.ndarray, np.ndarray]] = deque()
        self._warned: set[str] = set()
        self._imu_mode = config.between == "imu_preintegration"
        self._pim: gtsam.PreintegratedCombinedMeasurements | None = None
        self._pim_t: float | None = None
        if self._imu_mode:
            imu = rig.imu
            p = gtsam.PreintegrationCombinedParams.MakeSharedU(9.80665)
            p.setGyroscopeCovariance(np.eye(3) * max(imu.gyro_noise_density, 1e-6) ** 2)
            p.setAccelerometerCovariance(np.eye(3) * max(imu.accel_noise_density, 1e-5) ** 2)
            p.setIntegrationCovariance(np.eye(3) * 1e-8)
            p.setBiasOmegaCovariance(np.eye(3) * max(imu.gyro_bias_random_walk, 1e-7) ** 2)
            p.setBiasAccCovariance(np.eye(3) * max(imu.accel_bias_random_walk, 1e-6) ** 2)
            p.setBodyPSensor(gtsam.Pose3(imu.mount.T_body_sensor))
            self._pim_params = p

    # ------------------------------------------------------------------ input
    def add_nav(self, sample: ImuSample | DvlSample | DepthSample) -> None:
        """One navigation sample (sensor stamp; the rig's ``nav_time_offset_s`` is added).
        Duplicate/out-of-order, NaN and implausible samples are dropped and counted."""
        if isinstance(sample, ImuSample):
            t_prev = self.dr.t_imu
            if self.dr.add_imu(sample) and self._pim is not None and t_prev is not None:
                t0 = max(t_prev, self._pim_t)
                dt = self.dr.t_imu - t0
                if dt > 0:
                    _, w, f = self.dr.latest_imu
                    self._pim.integrateMeasurement(f, w, dt)
        elif isinstance(sample, DvlSample):
            self.dr.add_dvl(sample)
        elif isinstance(sample, DepthSample):
            self.dr.add_depth(sample)
        else:
            raise NavError(
                f"sample: expected ImuSample, DvlSample or DepthSample, got {type(sample).__name__}"
            )

    def _warn_once(self, key: str, msg: str) -> None:
        self.stats[key] = self.stats.get(key, 0) + 1
        if key not in self._warned:
            self._warned.add(key)
            warnings.warn(msg, NavWarning, stacklevel=3)

    def add_frame(self, stamp: float, cloud_body: np.ndarray | None) -> FramePlacement:
        """Place one sonar frame (stamp in s); ``cloud_body`` is its fused cloud ``(N, 3)`` in
        the body frame, or None. May create a keyframe and update the graph."""
        stamp = float(stamp)
        if not math.isfinite(stamp):
            raise NavError(f"stamp: must be finite (got {stamp})")
        if stamp <= self._last_frame:
            raise NavError(
                f"stamp: frame at {stamp:.6f} s is not after the previous frame at "
                f"{self._last_frame:.6f} s; feed frames in time order"
            )
        if cloud_body is not None:
            c = np.asarray(cloud_body)
            if c.ndim != 2 or c.shape[1] != 3 or c.dtype.kind != "f":
                raise NavError(f"cloud_body: expected (N, 3) float, got {c.shape} {c.dtype}")
        if not self.dr.has_imu:
            raise NavError(
                f"no IMU sample before the sonar frame at {stamp:.3f} s: the IMU topic "
                f"{self.rig.imu.topic!r} is missing (or starts after the sonar); navigation "
                "needs the IMU attitude"
            )
        if stamp - self.dr.t_imu > 1.0:
            self._warn_once(
                "frames_stale_imu",
                f"IMU topic {self.rig.imu.topic!r} silent for {stamp - self.dr.t_imu:.1f} s "
                f"at the frame at {stamp:.3f} s; attitude is held",
            )
        self._last_frame = stamp
        self.stats["frames"] += 1
        T_dr = self.dr.pose_at(stamp)
        self.dr.record(stamp)
        if cloud_body is not None and len(cloud_body) and self.config.icp:
            self._recent.append((stamp, T_dr, np.asarray(cloud_body, dtype=np.float64)))
        while self._recent and self._recent[0][0] < stamp - self.config.icp_submap_s:
            self._recent.popleft()
        last = self._kfs[-1] if self._kfs else None
        is_kf = self.policy.is_keyframe(last, stamp, T_dr)
        if is_kf:
            self._new_keyframe(stamp, T_dr, self._submap(T_dr, cloud_body))
        kf = self._kfs[-1]
        T_kf_frame = invert(kf.T_dr) @ T_dr
        return FramePlacement(
            stamp=stamp,
            keyframe_id=kf.id,
            T_keyframe_frame=T_kf_frame,
            T_map_body=self.graph.pose(kf.id) @ T_kf_frame,
            is_keyframe=is_kf,
        )

    @property
    def ready(self) -> bool:
        """True once an IMU sample has arrived: frames can be placed from then on."""
        return self.dr.has_imu

    def is_keyframe_due(self, stamp: float) -> bool:
        """Whether a frame at ``stamp`` (after the nav samples up to it) would become a
        keyframe, so a caller can skip computing clouds that only keyframes use."""
        if not self.dr.has_imu:
            return False
        last = self._kfs[-1] if self._kfs else None
        return self.policy.is_keyframe(last, float(stamp), self.dr.pose_at(float(stamp)))

    def _submap(self, T_dr: np.ndarray, cloud: np.ndarray | None) -> np.ndarray | None:
        """The clouds of the last ``icp_submap_s`` seconds in this frame's body frame, placed
        by dead reckoning (cm-accurate over seconds): sparse fused clouds become a submap
        that ICP can register."""
        if self.config.icp_submap_s <= 0 or not self._recent:
            return cloud
        T_inv = invert(T_dr)
        parts = []
        for _, T_j, pts in self._recent:
            T = T_inv @ T_j
            parts.append(pts @ T[:3, :3].T + T[:3, 3])
        return np.concatenate(parts)

    # ------------------------------------------------------------------ keyframes
    def _dr_noise(self, dt: float, dist: float) -> gtsam.noiseModel.Base:
        c = self.config
        tilt = c.dr_sigma_rot_min_rad + c.dr_sigma_tilt_per_s * dt
        yaw = c.dr_sigma_rot_min_rad + c.dr_sigma_yaw_per_s * dt
        tr = c.dr_sigma_trans_min_m + c.dr_sigma_trans_per_m * dist
        return gtsam.noiseModel.Diagonal.Sigmas(np.array([tilt, tilt, yaw, tr, tr, tr]))

    def _new_keyframe(self, stamp: float, T_dr: np.ndarray, cloud: np.ndarray | None) -> None:
        c, g = self.config, self.graph
        v_map = T_dr[:3, :3] @ self.dr.velocity_body()
        if not self._kfs:
            if self._imu_mode:
                k = g.add_keyframe(T_dr, v_init=v_map, bias_init=gtsam.imuBias.ConstantBias())
                imu = self.rig.imu
                g.add_nav_priors(
                    k,
                    v_map,
                    0.1,
                    np.array([imu.accel_bias_initial_sigma] * 3 + [imu.gyro_bias_initial_sigma] * 3)
                    + 1e-6,
                )
            else:
                k = g.add_keyframe(T_dr)
            sig = [c.prior_sigma_rot_rad] * 3 + [c.prior_sigma_trans_m] * 3
            g.add_prior(k, T_dr, np.array(sig))
        else:
            prev = self._kfs[-1]
            T_rel = invert(prev.T_dr) @ T_dr
            T_init = g.pose(prev.id) @ T_rel
            if self._imu_mode:
                bias = g.bias(prev.id)
                nav = self._pim.predict(
                    gtsam.NavState(gtsam.Pose3(g.pose(prev.id)), g.velocity(prev.id)), bias
                )
                k = g.add_keyframe(T_init, v_init=nav.velocity(), bias_init=bias)
                g.add_imu(prev.id, k, self._pim)
            else:
                k = g.add_keyframe(T_init)
                dist, _ = relative_motion(prev.T_dr, T_dr)
                g.add_between(prev.id, k, T_rel, self._dr_noise(stamp - prev.stamp, dist))
        if self._imu_mode:
            bias = g.bias(k - 1) if k > 0 else gtsam.imuBias.ConstantBias()
            self._pim = gtsam.PreintegratedCombinedMeasurements(self._pim_params, bias)
            self._pim_t = stamp
            if self.dr.last_dvl is not None and stamp - self.dr.last_dvl[0] < 0.5:
                g.add_dvl(k, self.dr.last_dvl[1], max(self.rig.dvl.velocity_sigma_mps, 1e-3))
        if c.depth_factor:
            d = self.dr.depth_near(stamp)
            if d is not None:
                g.add_depth(k, d, max(self.rig.pressure.depth_sigma_m, 1e-3))
        if c.attitude_factor:
            sig = self.rig.imu.orientation_sigma_rad if self.rig.imu.publishes_orientation else 0.01
            g.add_attitude(k, T_dr[:3, :3].T @ _UP, max(sig, 1e-4))
        kf = Keyframe(id=k, stamp=stamp, T_dr=T_dr.copy())
        if cloud is not None and len(cloud) >= c.icp_min_points and c.icp:
            kf.cloud = prepare_cloud(cloud, c.icp_voxel_m)
            kf.n_points = len(kf.cloud.points)
        self._kfs.append(kf)
        n_loops = (
            self._registration_factors(kf, g.pose(k)) if kf.n_points >= c.icp_min_points else 0
        )
        g.update(extra_iterations=2 if n_loops else 0)
        ms = np.asarray(g.update_ms)
        self.stats["keyframes"] = len(self._kfs)
        self.stats["isam2_ms_median"] = float(np.median(ms))
        self.stats["isam2_ms_max"] = float(ms.max())
        self._reported = np.concatenate([self._reported, g.poses()[k : k + 1]])

    def _registration_factors(self, kf: Keyframe, T_init: np.ndarray) -> int:
        c, g = self.config, self.graph
        P = g.poses()
        lo = max(0, kf.id - c.icp_sequential)
        for i in range(lo, kf.id):
            ki = self._kfs[i]
            if ki.n_points < c.icp_min_points:
                continue
            guess = invert(P[i]) @ T_init
            r = self._register(kf, ki, guess)
            T_meas, info, kept = observable_part(guess, r, c.icp_degenerate_sigma)
            d, a = float(np.linalg.norm(kept[3:])), float(np.linalg.norm(kept[:3]))
            why = (
                "fitness"
                if r.fitness < c.icp_min_fitness
                else "rmse"
                if r.inlier_rmse > c.icp_max_rmse_m
                else "correction"
                if d > c.icp_max_correction_m or math.degrees(a) > c.icp_max_correction_deg
                else None
            )
            if why is not None:
                self.stats["icp_rejected"] += 1
                key = f"icp_rejected_{why}"
                self.stats[key] = self.stats.get(key, 0) + 1
                continue
            noise = gtsam.noiseModel.Gaussian.Information(info)
            g.add_between(i, kf.id, T_meas, _robust(noise, c))
            self.stats["icp_factors"] += 1
        if not c.loop_closures or kf.id <= c.loop_min_separation:
            return 0
        if kf.id - self._last_loop_kf < c.loop_min_interval:
            return 0
        n_old = kf.id - max(c.loop_min_separation, c.icp_sequential + 1) + 1
        if n_old <= 0:
            return 0
        old = P[:n_old]
        dist = np.linalg.norm(old[:, :3, 3] - T_init[:3, 3], axis=1)
        yaw_old = np.arctan2(old[:, 1, 0], old[:, 0, 0])
        yaw_new = math.atan2(T_init[1, 0], T_init[0, 0])
        dyaw = np.abs((yaw_old - yaw_new + np.pi) % (2 * np.pi) - np.pi)
        has_cloud = np.array([self._kfs[i].n_points >= c.icp_min_points for i in range(n_old)])
        ok = (
            (dist <= c.loop_max_distance_m) & (dyaw <= math.radians(c.loop_max_yaw_deg)) & has_cloud
        )
        cand = np.flatnonzero(ok)
        cand = cand[np.argsort(dist[cand])][: c.loop_max_candidates]
        added = 0
        for i in cand:
            ki = self._kfs[int(i)]
            guess = invert(P[i]) @ T_init
            if (
                overlap(kf.cloud, ki.cloud, guess, 3 * c.icp_max_correspondence_m)
                < c.loop_min_overlap
            ):
                self.stats["loop_rejected"] += 1
                continue
            r = self._register(kf, ki, guess, coarse_factor=4.0)
            if r.fitness < c.loop_min_fitness or r.inlier_rmse > c.icp_max_rmse_m:
                self.stats["loop_rejected"] += 1
                continue
            T_meas, info, _ = observable_part(guess, r, c.icp_degenerate_sigma)
            noise = gtsam.noiseModel.Gaussian.Information(info)
            g.add_between(int(i), kf.id, T_meas, _robust(noise, c))
            self.stats["loop_closures"] += 1
            self._last_loop_kf = kf.id
            added += 1
        return added

    # ------------------------------------------------------------------ output
    def _register(self, kf: Keyframe, ki: Keyframe, guess: np.ndarray, **extra):
        """ICP of keyframe ``kf``'s cloud onto ``ki``'s with the configured settings."""
        c = self.config
        return register(
            kf.cloud,
            ki.cloud,
            guess,
            method=c.icp_method,
            max_correspondence_m=c.icp_max_correspondence_m,
            max_iterations=c.icp_max_iterations,
            kernel=c.robust,
            kernel_k=c.icp_max_correspondence_m / 3,
            sigma_m=c.icp_sigma_trans_m,
            effective_points=c.icp_effective_points,
            **extra,
        )

    def pop_moved_keyframes(self) -> dict[int, np.ndarray]:
        """Keyframes whose pose moved more than the thresholds since last reported (or
        created), with their new ``T_map_body``; marks them reported."""
        P = self.graph.poses()
        Q = self._reported
        if len(P) == 0:
            return {}
        dt = np.linalg.norm(P[:, :3, 3] - Q[:, :3, 3], axis=1)
        cos = (np.einsum("kji,kji->k", Q[:, :3, :3], P[:, :3, :3]) - 1.0) / 2.0
        ang = np.arccos(np.clip(cos, -1.0, 1.0))
        moved = np.flatnonzero(
            (dt > self.config.moved_threshold_m)
            | (ang > math.radians(self.config.moved_threshold_deg))
        )
        Q[moved] = P[moved]
        return {int(i): P[i].copy() for i in moved}

    def keyframe_pose(self, keyframe_id: int) -> np.ndarray:
        """Current ``T_map_body`` (4x4) of a keyframe."""
        return self.graph.pose(int(keyframe_id)).copy()

    def keyframe_covariance(self, keyframe_id: int) -> np.ndarray:
        """6x6 marginal covariance, GTSAM's [rot (rad), trans (m)] body-frame tangent order."""
        return self.graph.covariance(int(keyframe_id))

    def keyframes(self) -> list[tuple[int, float, np.ndarray]]:
        """(id, stamp, T_map_body) of every keyframe."""
        P = self.graph.poses()
        return [(kf.id, kf.stamp, P[kf.id].copy()) for kf in self._kfs]

    def dead_reckoning(self) -> tuple[np.ndarray, np.ndarray]:
        """Dead-reckoning stamps (M,) and ``T_map_body`` (M, 4, 4), decimated sensor rate."""
        return self.dr.history()

    def finish(self) -> None:
        """A final optimisation pass (extra iSAM2 relinearisation steps)."""
        if self._kfs:
            self.graph.update(extra_iterations=3)


def _robust(noise: gtsam.noiseModel.Base, c: NavConfig) -> gtsam.noiseModel.Base:
    from mapper.odometry.factors import robust

    return robust(noise, c.robust, c.robust_k)
