"""The navigation stage: dead reckoning at sensor rate, keyframes in an iSAM2 pose graph with
depth, attitude, odometry (or IMU preintegration + DVL) and sonar registration factors.

The odometry factors carry the gyro's heading bias as a graph variable (one per
``heading_bias_segment_s``), so a loop closure corrects the drift rate, not only the poses of
its loop: the heading stays right after the closure and on the dive before the loop.

Sonar registration (``registration.register_gicp``): each frame's fused cloud gets per-point
covariances from the sonar geometry (range bin along the ray, beam width times range across
it, in the horizontal sonar's frame rotated to the body). A keyframe keeps its *own* cloud:
the frames since the previous keyframe placed by dead reckoning, so no two keyframes share a
frame. Sequential registration (off by default, ``icp_sequential``) registers that cloud
against a local submap of the previous keyframes' own clouds placed by the graph. Loop
closures search old keyframes within a window that grows with iSAM2's marginal covariance of
the current keyframe and with the drift a gyro bias of the rig's turn-on sigma can cause;
register a submap around each from yaw seeds across that window, coarse to fine; keep only
fits of the steep surfaces (pilings, walls) that are well determined and plausible under the
prior; and pass them through PCM (``pcm.PairwiseConsistency``), which adds a closure only as
part of a set of mutually consistent ones. Every factor is restricted to the directions its
cloud observes, with the GICP Hessian's covariance.

No I/O. Feed navigation samples in time order with :meth:`Navigator.add_nav`, then one call of
:meth:`Navigator.add_frame` per sonar frame (after the samples up to its stamp).
"""

from __future__ import annotations

import math
import warnings
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import gtsam
import numpy as np

from mapper.measurements import DepthSample, DvlSample, ImuSample
from mapper.odometry.config import NavConfig, NavError
from mapper.odometry.dead_reckoning import DeadReckoner, NavWarning
from mapper.odometry.factors import heading_corrected, robust
from mapper.odometry.graph import PoseGraph
from mapper.odometry.initial_heading import InitialHeading
from mapper.odometry.keyframes import Keyframe, KeyframePolicy, relative_motion
from mapper.odometry.pcm import LoopCandidate, PairwiseConsistency
from mapper.odometry.registration import (
    Registration,
    SonarCloud,
    body_covariances,
    constrain_observable,
    covariance_from_information,
    register_gicp,
    restrict_observable,
    sonar_noise,
    surface_model,
)
from mapper.rig import Rig
from mapper.transforms import invert

_UP = np.array([0.0, 0.0, 1.0])
_DEFAULT_CONFIG = NavConfig()


def heading_position_basis(R_map_body: np.ndarray) -> np.ndarray:
    """(6, 3) directions of GTSAM's right tangent ([rot, trans], body frame) of a pose with
    rotation ``R_map_body``: a turn about the map's vertical, a step along map x, along map y.
    """
    B = np.zeros((6, 3))
    B[:3, 0] = R_map_body.T @ _UP
    B[3:, 1] = R_map_body[0]  # R^T e_x
    B[3:, 2] = R_map_body[1]  # R^T e_y
    return B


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
            "loop_attempts": 0,
            "isam2_ms_median": 0.0,
            "isam2_ms_max": 0.0,
        }
        self.dr = DeadReckoner(rig, config, self.stats)
        # Dead reckoning starts from one raw AHRS sample and filters its noise out over the
        # next seconds; the graph takes the gyro's relative heading over that transient.
        filtered = (
            config.use_imu_orientation
            and rig.imu.publishes_orientation
            and config.attitude_smoothing_tau_s > 0
        )
        self._heading0 = InitialHeading(
            config.initial_heading_window_s if filtered else 0.0,
            config.initial_heading_average_s,
        )
        self.graph = PoseGraph(config)
        self.policy = KeyframePolicy(config)
        self._kfs: list[Keyframe] = []
        self._reported = np.zeros((0, 4, 4))
        self._last_frame = -math.inf
        self._last_loop_kf = -(10**9)
        self._last_loop_try = -(10**9)
        # Frames since the last keyframe: (stamp, T_dr, cloud in that frame's body).
        self._recent: deque[tuple[float, np.ndarray, SonarCloud]] = deque()
        self._noise = sonar_noise(config, rig)
        self._surface = surface_model(config)
        self.pcm = PairwiseConsistency(
            self._odometry_covariance,
            chi2=config.loop_pcm_chi2,
            min_support=config.loop_pcm_min_support,
            min_separation=config.loop_submap_keyframes + 1,  # disjoint source submaps
        )
        # Accepted loop closures: dicts with the keyframe ids and stamps, the measured
        # T_i_j, its observed basis and the registration figures (for evaluation).
        self.loop_log: list[dict] = []
        self.seq_log: list[dict] = []  # the same for sequential registration factors
        self._warned: set[str] = set()
        self._imu_mode = config.between == "imu_preintegration"
        self._bias_mode = config.heading_bias_state and not self._imu_mode
        self._bias_segment = -1  # current heading-bias segment G(m) and its start (s)
        self._bias_segment_t0 = -math.inf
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
    def add_nav(self, sample: ImuSample | DvlSample | DepthSample) -> str | None:
        """One navigation sample (sensor stamp; the rig's ``nav_time_offset_s`` is added).
        Duplicate/out-of-order, NaN and implausible samples are dropped and counted.
        Returns None when the sample was used, else why it was dropped."""
        self.dr.last_drop = None
        if isinstance(sample, ImuSample):
            t_prev = self.dr.t_imu
            used = self.dr.add_imu(sample)
            if used and self._heading0.frozen is None:  # only the first seconds need it
                self._heading0.add(self.dr.t_imu, self.dr.R, self.dr.omega)
            if used and self._pim is not None and t_prev is not None:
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
        return self.dr.last_drop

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
        T_dr = self._heading0.correct(self.dr.pose_at(stamp))
        self.dr.record(stamp)
        if cloud_body is not None and len(cloud_body) and self.config.icp:
            pts = np.asarray(cloud_body, dtype=np.float64)
            cov = body_covariances(pts, self.rig.T_body_horizontal, self._noise)
            cloud = SonarCloud(pts, cov).downsampled(self.config.icp_voxel_m)
            self._recent.append((stamp, T_dr, cloud))
        while self._recent and self._recent[0][0] < stamp - self.config.icp_submap_s:
            self._recent.popleft()
        last = self._kfs[-1] if self._kfs else None
        is_kf = self.policy.is_keyframe(last, stamp, T_dr)
        if is_kf:
            self._new_keyframe(stamp, T_dr, self._own_cloud(T_dr))
        kf = self._kfs[-1]
        T_kf_frame = invert(kf.T_dr) @ T_dr
        return FramePlacement(
            stamp=stamp,
            keyframe_id=kf.id,
            T_keyframe_frame=T_kf_frame,
            T_map_body=self.graph.pose(kf.id) @ T_kf_frame,
            is_keyframe=is_kf,
        )

    def preview_pose(self, stamp: float, imu_ahead: Sequence[ImuSample] = ()) -> np.ndarray | None:
        """The ``T_map_body`` that :meth:`add_frame` would give a frame at ``stamp`` (s) if
        the navigation stopped here, its attitude carried forward by the gyro of
        ``imu_ahead`` (IMU samples received, not fed): a live map's first placement of a
        frame whose navigation has not all come. None before the first IMU and depth
        samples (until then the depth is a guess that the first fix moves by metres) and
        for a stamp not after the previous frame's. Changes nothing."""
        stamp = float(stamp)
        if not (self.dr.has_imu and self.dr.last_depth is not None and math.isfinite(stamp)):
            return None
        if stamp <= self._last_frame:
            return None
        T_dr = self._heading0.correct(self.dr.pose_ahead(stamp, imu_ahead))
        if not self._kfs:
            return T_dr
        kf = self._kfs[-1]
        return self.graph.pose(kf.id) @ invert(kf.T_dr) @ T_dr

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
        T_dr = self._heading0.correct(self.dr.pose_at(float(stamp)))
        return self.policy.is_keyframe(last, float(stamp), T_dr)

    def _own_cloud(self, T_dr: np.ndarray) -> SonarCloud | None:
        """The frames since the previous keyframe (at most ``icp_submap_s`` s of them) in this
        keyframe's body frame, placed by dead reckoning (cm-accurate over seconds): sparse
        fused clouds become a cloud that registration can use. Consumes the frames."""
        if not self._recent:
            return None
        T_inv = invert(T_dr)
        parts = [cl.transformed(T_inv @ T_j) for _, T_j, cl in self._recent]
        self._recent.clear()
        return SonarCloud.merge(parts).downsampled(self.config.icp_voxel_m)

    # ------------------------------------------------------------------ keyframes
    def _dr_noise(self, dt: float, dist: float) -> gtsam.noiseModel.Base:
        c = self.config
        tilt = c.dr_sigma_rot_min_rad + c.dr_sigma_tilt_per_s * dt
        per_s = c.dr_sigma_yaw_per_s_with_bias if self._bias_mode else c.dr_sigma_yaw_per_s
        yaw = c.dr_sigma_rot_min_rad + per_s * dt
        tr = c.dr_sigma_trans_min_m + c.dr_sigma_trans_per_m * dist
        return gtsam.noiseModel.Diagonal.Sigmas(np.array([tilt, tilt, yaw, tr, tr, tr]))

    def _new_keyframe(self, stamp: float, T_dr: np.ndarray, cloud: SonarCloud | None) -> None:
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
            if self._bias_mode:
                self._heading_bias_segment(stamp)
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
            elif self._bias_mode:
                m = self._heading_bias_segment(stamp)
                dt = stamp - prev.stamp
                up = T_dr[:3, :3].T @ _UP
                # the initial guess takes the bias estimated so far out of the heading
                T_corr = heading_corrected(gtsam.Pose3(T_rel), g.heading_bias(m), dt, up)
                k = g.add_keyframe(g.pose(prev.id) @ T_corr.matrix())
                dist, _ = relative_motion(prev.T_dr, T_dr)
                g.add_between_with_bias(prev.id, k, m, T_rel, dt, up, self._dr_noise(dt, dist))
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
            kf.cloud = cloud
            kf.n_points = len(cloud)
        self._kfs.append(kf)
        if kf.n_points >= c.icp_min_points:
            self._sequential_factor(kf, g.pose(k))
        g.update()
        if kf.n_points >= c.icp_min_points and self._loop_closures(kf):
            g.update(extra_iterations=2)
        ms = np.asarray(g.update_ms)
        self.stats["keyframes"] = len(self._kfs)
        self.stats["isam2_ms_median"] = float(np.median(ms))
        self.stats["isam2_ms_max"] = float(ms.max())
        self._reported = np.concatenate([self._reported, g.poses()[k : k + 1]])

    def _heading_bias_segment(self, stamp: float) -> int:
        """The heading-bias segment for a keyframe at ``stamp`` (s); opens the first one (the
        rig's turn-on bias sigma as its prior) or a new one after ``heading_bias_segment_s``
        (the rig's bias random walk over the segment between them)."""
        imu = self.rig.imu
        if self._bias_segment < 0:
            self.graph.add_heading_bias(0, max(imu.gyro_bias_initial_sigma, 1e-7), 0.0)
            self._bias_segment, self._bias_segment_t0 = 0, stamp
        elif stamp - self._bias_segment_t0 >= self.config.heading_bias_segment_s:
            walk = imu.gyro_bias_random_walk * math.sqrt(stamp - self._bias_segment_t0)
            self._bias_segment += 1
            self.graph.add_heading_bias(self._bias_segment, 0.0, max(walk, 1e-7))
            self._bias_segment_t0 = stamp
        return self._bias_segment

    # ------------------------------------------------------------------ registration
    def _levels(self, coarsest_m: float | None = None) -> list[tuple[float, float]]:
        """(voxel, max correspondence) pairs, coarse to fine; ``coarsest_m`` prepends a
        coarser level with that correspondence distance (loop closures from a drifted guess)."""
        c = self.config
        n = max(1, int(c.icp_levels))
        lv = [
            (c.icp_voxel_m * 2**i, c.icp_max_correspondence_m * 2**i) for i in range(n - 1, -1, -1)
        ]
        if coarsest_m is not None and coarsest_m > lv[0][1]:
            lv.insert(0, (2 * lv[0][0], coarsest_m))
        return lv

    def _register(
        self, source: SonarCloud, target: SonarCloud, guess: np.ndarray, levels
    ) -> Registration:
        c = self.config
        return register_gicp(
            source,
            target,
            guess,
            levels=levels,
            max_iterations=c.icp_max_iterations,
            kernel_k=c.icp_kernel_sigmas,
            cov_inflation=c.icp_cov_inflation,
            degenerate_sigma_m=c.icp_degenerate_sigma,
            degenerate_ratio=c.icp_degenerate_ratio,
            surface=self._surface,
        )

    def _submap(self, ids, anchor: int, P: np.ndarray) -> SonarCloud:
        """Own clouds of keyframes ``ids`` merged in keyframe ``anchor``'s body frame, placed
        by the graph's current poses ``P``."""
        T_inv = invert(P[anchor])
        parts = [
            self._kfs[i].cloud.transformed(T_inv @ P[i])
            for i in ids
            if self._kfs[i].n_points >= self.config.icp_min_points
        ]
        return SonarCloud.merge(parts)

    def _reject(self, kind: str, why: str) -> None:
        self.stats[f"{kind}_rejected"] += 1
        key = f"{kind}_rejected_{why}"
        self.stats[key] = self.stats.get(key, 0) + 1

    def _sequential_factor(self, kf: Keyframe, T_init: np.ndarray) -> None:
        """Register the keyframe's own cloud against the local submap of the previous
        ``icp_sequential`` keyframes; a factor to the previous keyframe on the observed
        directions, with the GICP Hessian's covariance."""
        c, g = self.config, self.graph
        if c.icp_sequential <= 0 or kf.id == 0:
            return
        P = g.poses()
        a = kf.id - 1
        ids = range(max(0, kf.id - c.icp_sequential), kf.id)
        target = self._submap(ids, a, P)
        if len(target) < c.icp_min_points:
            return
        guess = invert(P[a]) @ T_init
        r = self._register(kf.cloud, target, guess, self._levels())
        T_meas, info, kept = constrain_observable(guess, r)
        d, ang = float(np.linalg.norm(kept[3:])), math.degrees(float(np.linalg.norm(kept[:3])))
        why = (
            "fitness"
            if r.fitness < c.icp_min_fitness
            else "rmse"
            if r.inlier_rmse > c.icp_max_rmse_m
            else "degenerate"
            if r.observable.shape[1] == 0
            else "correction"
            if d > c.icp_max_correction_m or ang > c.icp_max_correction_deg
            else None
        )
        if why is not None:
            self._reject("icp", why)
            return
        g.add_between(a, kf.id, T_meas, _robust(gtsam.noiseModel.Gaussian.Information(info), c))
        self.stats["icp_factors"] += 1
        self.seq_log.append(
            {
                "stamp_i": self._kfs[a].stamp,
                "stamp_j": kf.stamp,
                "T_ij": T_meas,
                "T_guess": guess,
                "sigma": np.sqrt(np.diag(covariance_from_information(info))),
                "rank": int(r.observable.shape[1]),
                "fitness": r.fitness,
                "s2": r.residual_variance,
            }
        )

    def _odometry_covariance(self, p: int, q: int) -> np.ndarray:
        """6x6 covariance of the dead-reckoned ``T_p^-1 T_q`` (right perturbation), from the
        between-factor noise model; yaw grows linearly with time (a gyro bias, not a random
        walk, is what drifts the heading)."""
        c = self.config
        a, b = self._kfs[min(p, q)], self._kfs[max(p, q)]
        dt = abs(b.stamp - a.stamp)
        dist = float(np.linalg.norm(b.T_dr[:3, 3] - a.T_dr[:3, 3]))
        tilt = c.dr_sigma_rot_min_rad + c.dr_sigma_tilt_per_s * dt
        yaw = c.dr_sigma_rot_min_rad + c.dr_sigma_yaw_per_s * dt
        tr = c.dr_sigma_trans_min_m + c.dr_sigma_trans_per_m * dist + yaw * dist
        return np.diag(np.array([tilt, tilt, yaw, tr, tr, tr]) ** 2)

    def _loop_closures(self, kf: Keyframe) -> int:
        """Search old keyframes within the graph's uncertainty, register, and pass the results
        through PCM; adds the accepted closures and returns how many."""
        c, g = self.config, self.graph
        if not c.loop_closures or kf.id <= c.loop_min_separation:
            return 0
        if kf.id - self._last_loop_kf < c.loop_min_interval and not self.pcm.pending:
            return 0
        # While closures wait for PCM support the vehicle is back in known water: search at
        # every keyframe, so that a short revisit still yields spaced, independent support.
        if not self.pcm.pending and kf.id - self._last_loop_try < max(1, c.loop_attempt_every):
            return 0
        n_old = kf.id - max(c.loop_min_separation, c.icp_sequential + 1) + 1
        if n_old <= 0:
            return 0
        P = g.poses()
        T_k = P[kf.id]
        # The search window grows with the current keyframe's marginal uncertainty: a drifted
        # vehicle still finds its start. iSAM2's marginal is in the body frame; rotate it.
        # Between-keyframe factors model heading error as a random walk, but a gyro bias
        # drifts it linearly: add the rig's turn-on bias sigma times the time since the
        # candidate, swinging the loop's extent (``_bias_sigmas``).
        cov = g.covariance(kf.id)
        R = T_k[:3, :3]
        S_t = R @ cov[3:, 3:] @ R.T
        S_r = R @ cov[:3, :3] @ R.T
        old = P[:n_old]
        stamps = np.array([self._kfs[i].stamp for i in range(n_old)])
        b_yaw, b_xy = self._bias_sigmas(kf, stamps, P)
        sig_xy = np.sqrt(max(np.linalg.eigvalsh(S_t[:2, :2]).max(), 0.0) + b_xy**2)
        sig_yaw = np.sqrt(max(S_r[2, 2], 0.0) + b_yaw**2)
        radius = np.minimum(
            c.loop_max_distance_m + c.loop_search_sigmas * sig_xy, c.loop_max_search_m
        )
        yaw_win = math.radians(c.loop_max_yaw_deg) + c.loop_search_sigmas * sig_yaw
        dist = np.linalg.norm(old[:, :2, 3] - T_k[:2, 3], axis=1)
        yaw_old = np.arctan2(old[:, 1, 0], old[:, 0, 0])
        yaw_new = math.atan2(T_k[1, 0], T_k[0, 0])
        dyaw = np.abs((yaw_old - yaw_new + np.pi) % (2 * np.pi) - np.pi)
        has_cloud = np.array([self._kfs[i].n_points >= c.icp_min_points for i in range(n_old)])
        cand = np.flatnonzero((dist <= radius) & (dyaw <= yaw_win) & has_cloud)
        if len(cand) == 0:
            return 0
        cand = cand[np.argsort(dist[cand])][: c.loop_max_candidates]
        self.stats["loop_attempts"] += 1
        self._last_loop_try = kf.id
        m = c.loop_submap_keyframes
        source = self._submap(range(max(0, kf.id - m), kf.id + 1), kf.id, P)
        step = math.radians(max(c.loop_yaw_step_deg, 1.0))
        levels = self._levels(c.loop_coarse_correspondence_m)
        added = 0
        for i in (int(x) for x in cand):
            target = self._submap(range(max(0, i - m), min(n_old, i + m + 1)), i, P)
            guess = invert(P[i]) @ T_k
            seed_max = min(c.loop_search_sigmas * sig_yaw[i], math.radians(c.loop_max_yaw_seed_deg))
            n_seed = int(seed_max // step)
            seeds = [step * s for s in range(-n_seed, n_seed + 1)]
            r = self._seeded_register(source, target, guess, seeds, levels)
            B = heading_position_basis(T_k[:3, :3])
            S_prior = B.T @ cov @ B
            if not self._bias_mode:
                # The graph's heading is a random walk here; a gyro bias drifts it linearly.
                # With the heading-bias state the marginal already holds that drift (its
                # bias prior), and adding it again let a closure 6.4 deg / 0.9 m off through
                # on the 10-minute returning dive (prior 8.7 deg / 2.5 m after 40 closures).
                S_prior += np.diag([b_yaw[i] ** 2, b_xy[i] ** 2, b_xy[i] ** 2])
            cand_, why = self._gate_closure(i, kf.id, r, guess, B, S_prior)
            if why is not None:
                self._reject("loop", why)
                continue
            added += self._offer(cand_, kf.id)
            if added:
                break  # one rung per keyframe keeps the Bayes tree thin
        return added

    def _gate_closure(
        self,
        i: int,
        j: int,
        r: Registration,
        guess: np.ndarray,
        B: np.ndarray,
        S_prior: np.ndarray,
    ) -> tuple[LoopCandidate | None, str | None]:
        """The loop closure keyframe ``i`` <- ``j`` from registration ``r`` (from ``guess``,
        the graph's ``T_i^-1 T_j``), or None and why it was refused.

        It measures heading and horizontal position only (``B``, :func:`heading_position_
        basis` of keyframe j), on the guess along roll, pitch and depth: gravity and pressure
        know those better than two partial sonar clouds, and a registration free in them
        put two closures of the simulated 10-minute pier dive 3.2 deg off in roll (0.4 and
        0.7 deg off with them held). ``S_prior`` (3x3: heading rad, x, y m) is the graph's
        uncertainty of that part of the guess, which the correction must be plausible under."""
        c = self.config
        why = (
            "structure"
            if r.n_structure < c.icp_min_points
            else "fitness"
            if r.fitness < c.loop_min_fitness
            else "structure_fitness"
            if r.structure_fitness < c.loop_min_structure_fitness
            else "rmse"
            if r.inlier_rmse > c.icp_max_rmse_m
            else None
        )
        if why is not None:
            return None, why
        r3 = restrict_observable(r, B, c.icp_degenerate_sigma, c.icp_degenerate_ratio)
        if r3.observable.shape[1] < c.loop_min_rank:
            return None, "degenerate"
        T_meas, info, kept = constrain_observable(guess, r3)
        # The registration's own covariance of [heading, x, y], the rest held.
        C3 = np.linalg.inv(B.T @ r.information @ B)
        s_yaw = math.sqrt(max(C3[0, 0], 0.0))
        s_xy = math.sqrt(max(np.linalg.eigvalsh(C3[1:, 1:]).max(), 0.0))
        if s_yaw > math.radians(c.loop_max_sigma_deg) or s_xy > c.loop_max_sigma_m:
            return None, "weak"
        # Gate on the prior: an aliased match is many sigmas out. The registration's own
        # part is its covariance calibrated against the truth (loop_gate_registration_scale).
        a = B.T @ kept
        S_gate = S_prior + c.loop_gate_registration_scale * C3
        if float(a @ np.linalg.solve(S_gate, a)) > c.loop_gate_chi2:
            return None, "gate"
        cov = covariance_from_information(info)
        return (
            LoopCandidate(
                i,
                j,
                T_meas,
                cov,
                self._kfs[i].T_dr,
                self._kfs[j].T_dr,
                {
                    "info": info,
                    "fitness": r.fitness,
                    "structure_fitness": r.structure_fitness,
                    "rmse": r.inlier_rmse,
                    "basis": r3.observable,
                    "sigma": np.sqrt(np.diag(cov)),
                    "sigma_heading_xy": np.array([s_yaw, s_xy]),
                },
            ),
            None,
        )

    def _offer(self, cand: LoopCandidate, now: int) -> int:
        """Pass a gated closure through PCM; adds what PCM accepts (possibly older waiting
        closures too) to the graph and the loop log, and returns how many. ``now`` is the
        keyframe that counts as the latest closure (``loop_min_interval``)."""
        c, g = self.config, self.graph
        added = 0
        n_before = self.pcm.rejected
        for acc in self.pcm.add(cand):
            noise = gtsam.noiseModel.Gaussian.Information(acc.info["info"])
            g.add_between(acc.i, acc.j, acc.T_ij, robust(noise, c.loop_robust, c.robust_k))
            self.stats["loop_closures"] += 1
            self._last_loop_kf = now
            self.loop_log.append(
                {
                    "i": acc.i,
                    "j": acc.j,
                    "stamp_i": self._kfs[acc.i].stamp,
                    "stamp_j": self._kfs[acc.j].stamp,
                    "T_ij": acc.T_ij.copy(),
                    **{
                        k: acc.info[k]
                        for k in ("basis", "fitness", "rmse", "sigma", "structure_fitness")
                    },
                }
            )
            added += 1
        if self.pcm.rejected > n_before:
            self._reject("loop", "pcm")
        return added

    def _bias_sigmas(
        self, kf: Keyframe, stamps: np.ndarray, P: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Heading (rad) and horizontal position (m) sigmas that a constant gyro bias of the
        rig's turn-on sigma adds between each old keyframe (``stamps``) and ``kf``: the
        heading drifts by ``b dt`` and swings the path, up to the loop's extent, with it."""
        b = self.rig.imu.gyro_bias_initial_sigma
        dt = np.abs(kf.stamp - stamps)
        yaw = b * dt
        n = len(stamps)
        xy = P[: kf.id + 1, :2, 3]
        # Extent of the path since each old keyframe: the farthest point from the current one.
        d = np.linalg.norm(xy - xy[-1], axis=1)
        extent = np.maximum.accumulate(d[::-1])[::-1][:n]
        return yaw, yaw * extent

    def _seeded_register(
        self, source: SonarCloud, target: SonarCloud, guess: np.ndarray, seeds, levels
    ) -> Registration:
        """Coarsest level from each yaw seed (rotations of the guess about the source's
        vertical); the two best fits are refined through the finer levels and the better
        final fit is kept. Fits rank by the steep surfaces: the seabed fits at every heading,
        and a guess that is a few degrees off must not win by default."""
        coarse = []
        for s in seeds:
            Rz = np.eye(4)
            Rz[:2, :2] = [[math.cos(s), -math.sin(s)], [math.sin(s), math.cos(s)]]
            coarse.append(self._register(source, target, guess @ Rz, levels[:1]))

        def key(r: Registration) -> tuple:
            return (round(r.structure_fitness, 2), round(r.fitness, 2), -r.inlier_rmse)

        coarse.sort(key=key, reverse=True)
        fine = [self._register(source, target, r.T_target_source, levels[1:]) for r in coarse[:2]]
        return max(fine, key=key)

    # ------------------------------------------------------------------ output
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

    def heading_bias(self) -> float | None:
        """The graph's current estimate of the gyro's heading bias (rad/s, newest segment),
        or None when the heading-bias state is off or no keyframe exists yet."""
        if not self._bias_mode or self._bias_segment < 0:
            return None
        return self.graph.heading_bias(self._bias_segment)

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
        """Dead-reckoning stamps (M,) and ``T_map_body`` (M, 4, 4), decimated sensor rate: the
        front end the graph starts from, its initial heading transient taken out
        (:mod:`~mapper.odometry.initial_heading`)."""
        t, T = self.dr.history()
        return t, self._heading0.correct_history(t, T)

    def finish(self) -> None:
        """A final optimisation pass (extra iSAM2 relinearisation steps)."""
        if self._kfs:
            self.graph.update(extra_iterations=3)


def _robust(noise: gtsam.noiseModel.Base, c: NavConfig) -> gtsam.noiseModel.Base:
    return robust(noise, c.robust, c.robust_k)
