"""The 6-DOF iSAM2 pose graph over keyframes (GTSAM 4.3).

Keys: ``X(k)`` Pose3 ``T_map_body`` of keyframe k; in IMU-preintegration mode also ``V(k)``
(map-frame velocity, m/s) and ``B(k)`` (``imuBias.ConstantBias``); with dead-reckoning between
factors and a heading-bias state, ``G(m)`` (the gyro's heading bias, rad/s, a 1-vector, one per
segment of the dive). Factors are queued with the ``add_*`` methods and handed to iSAM2 by
:meth:`update`.
"""

from __future__ import annotations

import time

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, G, V, X

from mapper.odometry import factors
from mapper.odometry.config import NavConfig, NavError

# Loose-prior sigmas of the vector-valued variables after a refused update: velocity (m/s)
# and heading bias (rad/s).
_VECTOR_SIGMA = {"v": 0.1, "g": 0.01}


def diag_noise(sigmas: np.ndarray) -> gtsam.noiseModel.Base:
    return gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigmas, dtype=np.float64))


def _relinearize_thresholds(config: NavConfig) -> gtsam.ISAM2ThresholdMap:
    """Per variable type (X pose, V velocity, B IMU bias, G heading bias): iSAM2 needs an
    entry for every type in the graph."""
    r, m = config.isam2_relinearize_threshold, config.isam2_relinearize_threshold_m
    thresholds = gtsam.ISAM2ThresholdMap()
    thresholds.insert(("x", np.array([r, r, r, m, m, m])))  # Pose3 tangent: rotation first
    thresholds.insert(("v", np.full(3, r)))
    thresholds.insert(("b", np.full(6, r)))
    thresholds.insert(("g", np.full(1, r)))
    return thresholds


class PoseGraph:
    """iSAM2 over keyframe poses; all poses are 4x4 ``T_map_body`` numpy arrays."""

    def __init__(self, config: NavConfig) -> None:
        self.config = config
        p = gtsam.ISAM2Params()
        p.setRelinearizeThreshold(_relinearize_thresholds(config))
        p.relinearizeSkip = int(max(1, config.isam2_relinearize_skip))
        self._params = p
        self.isam = gtsam.ISAM2(p)
        # Every factor iSAM2 accepted: what the graph is rebuilt from when an update fails.
        self._committed = gtsam.NonlinearFactorGraph()
        #: Messages naming the factors refused since the last :meth:`pop_refused`.
        self.refused: list[str] = []
        self._graph = gtsam.NonlinearFactorGraph()
        self._values = gtsam.Values()
        self.n = 0
        self._poses = np.zeros((0, 4, 4))
        self.update_ms: list[float] = []
        self.estimate = gtsam.Values()
        self.with_nav_state = False

    # ------------------------------------------------------------------ building
    def add_keyframe(
        self,
        T_init: np.ndarray,
        *,
        v_init: np.ndarray | None = None,
        bias_init: gtsam.imuBias.ConstantBias | None = None,
    ) -> int:
        """A new pose variable (initial guess ``T_init``); returns its keyframe id."""
        k = self.n
        self._values.insert(X(k), gtsam.Pose3(np.asarray(T_init, dtype=np.float64)))
        if v_init is not None:
            self.with_nav_state = True
            self._values.insert(V(k), np.asarray(v_init, dtype=np.float64))
            self._values.insert(B(k), bias_init or gtsam.imuBias.ConstantBias())
        self.n += 1
        return k

    def _check(self, *ks: int) -> None:
        for k in ks:
            if not 0 <= k < self.n:
                raise NavError(f"keyframe_id: {k} is not a keyframe (0..{self.n - 1})")

    def add_prior(self, k: int, T: np.ndarray, sigmas: np.ndarray) -> None:
        self._check(k)
        self._graph.add(gtsam.PriorFactorPose3(X(k), gtsam.Pose3(T), diag_noise(sigmas)))

    def add_nav_priors(
        self, k: int, v: np.ndarray, v_sigma: float, bias_sigmas: np.ndarray
    ) -> None:
        self._graph.add(
            gtsam.PriorFactorVector(
                V(k), np.asarray(v, float), gtsam.noiseModel.Isotropic.Sigma(3, v_sigma)
            )
        )
        self._graph.add(
            gtsam.PriorFactorConstantBias(
                B(k), gtsam.imuBias.ConstantBias(), diag_noise(bias_sigmas)
            )
        )

    def add_between(self, i: int, j: int, T_ij: np.ndarray, noise: gtsam.noiseModel.Base) -> None:
        """Relative pose ``T_i_j = T_map_i^-1 T_map_j`` (odometry, ICP or a loop closure)."""
        self._check(i, j)
        self._graph.add(gtsam.BetweenFactorPose3(X(i), X(j), gtsam.Pose3(T_ij), noise))

    def add_heading_bias(self, m: int, sigma_rad_s: float, prev_sigma_rad_s: float) -> None:
        """A new heading-bias segment ``G(m)`` (rad/s): for m = 0 a zero-mean prior of sigma
        ``sigma_rad_s`` (the gyro's turn-on bias); after that a random walk of sigma
        ``prev_sigma_rad_s`` from ``G(m - 1)``, initialised at its current estimate."""
        if m == 0:
            self._values.insert(G(0), np.zeros(1))
            self._graph.add(
                gtsam.PriorFactorVector(
                    G(0), np.zeros(1), gtsam.noiseModel.Isotropic.Sigma(1, sigma_rad_s)
                )
            )
            return
        self._values.insert(G(m), self.heading_bias(m - 1) * np.ones(1))
        self._graph.add(
            gtsam.BetweenFactorVector(
                G(m - 1), G(m), np.zeros(1), gtsam.noiseModel.Isotropic.Sigma(1, prev_sigma_rad_s)
            )
        )

    def heading_bias(self, m: int) -> float:
        """Current estimate of the heading-bias segment ``G(m)`` (rad/s)."""
        if self.estimate.exists(G(m)):
            return float(self.estimate.atVector(G(m))[0])
        return float(self._values.atVector(G(m))[0])

    def add_between_with_bias(
        self,
        i: int,
        j: int,
        m: int,
        T_ij: np.ndarray,
        dt: float,
        up_body: np.ndarray,
        noise: gtsam.noiseModel.Base,
    ) -> None:
        """Dead-reckoned ``T_i_j`` over ``dt`` s whose heading drifted with ``G(m)``
        (:func:`factors.heading_bias_between_factor`)."""
        self._check(i, j)
        self._graph.add(
            factors.heading_bias_between_factor(X(i), X(j), G(m), T_ij, dt, up_body, noise)
        )

    def add_depth(self, k: int, depth_m: float, sigma_m: float) -> None:
        """Depth (m, positive down) of keyframe k's body origin."""
        self._check(k)
        self._graph.add(factors.depth_factor(X(k), depth_m, sigma_m))

    def add_attitude(self, k: int, up_body: np.ndarray, sigma_rad: float) -> None:
        self._check(k)
        self._graph.add(factors.attitude_factor(X(k), up_body, sigma_rad))

    def add_imu(self, i: int, j: int, pim: gtsam.PreintegratedCombinedMeasurements) -> None:
        self._check(i, j)
        self._graph.add(gtsam.CombinedImuFactor(X(i), V(i), X(j), V(j), B(i), B(j), pim))

    def add_dvl(self, k: int, v_body: np.ndarray, sigma_mps: float) -> None:
        self._check(k)
        self._graph.add(
            factors.dvl_velocity_factor(
                X(k), V(k), v_body, gtsam.noiseModel.Isotropic.Sigma(3, sigma_mps)
            )
        )

    # ------------------------------------------------------------------ solving
    def update(self, extra_iterations: int = 0) -> float:
        """Hand the queued factors to iSAM2; returns the update time (ms, iSAM2 only).

        Degenerate input (e.g. an IMU preintegration from absurd samples) can make the
        linear system indeterminate; GTSAM then throws and leaves iSAM2 half-updated. The
        queued factors are then refused (see :attr:`refused`), the graph is rebuilt from the
        accepted ones at the last good estimate, and the new variables are held at their
        initial guesses by loose priors, so navigation goes on."""
        t0 = time.perf_counter()
        try:
            self.isam.update(self._graph, self._values)
            for _ in range(extra_iterations):
                self.isam.update()
            estimate = self.isam.calculateEstimate()
            self._committed.push_back(self._graph)
        except RuntimeError as e:
            estimate = self._refuse(e)
        ms = 1e3 * (time.perf_counter() - t0)
        self.update_ms.append(ms)
        self._graph = gtsam.NonlinearFactorGraph()
        self._values = gtsam.Values()
        self.estimate = estimate
        m = gtsam.utilities.extractPose3(self.estimate)
        P = np.zeros((len(m), 4, 4))
        P[:, :3, :3] = m[:, :9].reshape(-1, 3, 3)
        P[:, :3, 3] = m[:, 9:]
        P[:, 3, 3] = 1.0
        self._poses = P
        return ms

    def pop_refused(self) -> list[str]:
        """The refusal messages since the last call (and forget them)."""
        out, self.refused = self.refused, []
        return out

    def _refuse(self, error: RuntimeError) -> gtsam.Values:
        """Drop the queued factors after a failed update; returns the new estimate."""
        reason = " ".join(str(error).split())[:160]
        keys = [gtsam.Symbol(k).string() for k in self._values.keys()]
        self.refused.append(
            f"pose graph refused {self._graph.size()} factor(s) of {', '.join(keys) or 'no new key'}"
            f" ({type(error).__name__}: {reason}); kept the last good estimate"
        )
        for fallback in (self._held_values(True), self._held_values(False)):
            isam = gtsam.ISAM2(self._params)
            try:
                isam.update(self._committed, self.estimate)
                priors = self._loose_priors(fallback)
                isam.update(priors, fallback)
                estimate = isam.calculateEstimate()
            except RuntimeError:
                continue
            self.isam = isam
            self._committed.push_back(priors)
            return estimate
        raise NavError(f"pose graph: cannot recover from {type(error).__name__}: {reason}")

    def _held_values(self, keep_poses: bool) -> gtsam.Values:
        """The new variables for a refused update: velocity and bias (whose guesses come
        from the refused input) at the newest good estimate, poses at their dead-reckoning
        guess (``keep_poses``) or at the newest good pose."""
        last = {}
        for key in self.estimate.keys():
            sym = gtsam.Symbol(key)
            c, i = chr(sym.chr()), sym.index()
            if i >= last.get(c, (-1, 0))[0]:
                last[c] = (i, key)
        out = gtsam.Values()
        for key in self._values.keys():
            c = chr(gtsam.Symbol(key).chr())
            if c == "x":
                T = self._values.atPose3(key)
                if not (keep_poses and np.isfinite(T.matrix()).all()):
                    T = self.estimate.atPose3(last["x"][1]) if "x" in last else gtsam.Pose3()
                out.insert(key, T)
            elif c in _VECTOR_SIGMA:  # velocity, heading bias
                v = (
                    self.estimate.atVector(last[c][1])
                    if c in last
                    else np.zeros(len(self._values.atVector(key)))
                )
                out.insert(key, np.asarray(v, dtype=np.float64))
            else:
                b = self.estimate.atConstantBias(last["b"][1]) if "b" in last else None
                out.insert(key, b or gtsam.imuBias.ConstantBias())
        return out

    @staticmethod
    def _loose_priors(values: gtsam.Values) -> gtsam.NonlinearFactorGraph:
        """Priors that hold new variables near ``values`` (0.5 rad, 10 m, 1 m/s, unit IMU
        bias, 0.01 rad/s heading bias) until later factors say better."""
        g = gtsam.NonlinearFactorGraph()
        for key in values.keys():
            c = chr(gtsam.Symbol(key).chr())
            if c == "x":
                sig = np.array([0.5] * 3 + [10.0] * 3)
                g.add(gtsam.PriorFactorPose3(key, values.atPose3(key), diag_noise(sig)))
            elif c in _VECTOR_SIGMA:
                v = values.atVector(key)
                noise = gtsam.noiseModel.Isotropic.Sigma(len(v), _VECTOR_SIGMA[c])
                g.add(gtsam.PriorFactorVector(key, v, noise))
            else:
                noise = gtsam.noiseModel.Isotropic.Sigma(6, 0.1)
                g.add(gtsam.PriorFactorConstantBias(key, values.atConstantBias(key), noise))
        return g

    def poses(self) -> np.ndarray:
        """(K, 4, 4) current estimates of every keyframe in the solved graph."""
        return self._poses

    def pose(self, k: int) -> np.ndarray:
        self._check(k)
        if k >= len(self._poses):
            return self._values.atPose3(X(k)).matrix()
        return self._poses[k]

    def covariance(self, k: int) -> np.ndarray:
        """6x6 marginal covariance of keyframe k in GTSAM's [rot, trans] body-frame order."""
        self._check(k)
        return np.array(self.isam.marginalCovariance(X(k)))

    def velocity(self, k: int) -> np.ndarray:
        return np.array(self.estimate.atVector(V(k)))

    def bias(self, k: int) -> gtsam.imuBias.ConstantBias:
        return self.estimate.atConstantBias(B(k))
