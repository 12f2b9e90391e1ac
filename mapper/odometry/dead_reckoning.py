"""Sensor-rate dead reckoning: IMU attitude, DVL body velocity and pressure depth in a filterpy EKF.

The attitude comes from the IMU: its own orientation output when it publishes one (yaw made
relative to the first sample, as the authors' sonar SLAM does with the VN100), smoothed by gyro
propagation in a complementary filter (time constant ``attitude_smoothing_tau_s``) so that the
AHRS output's white noise does not reach every frame; otherwise gyro integration with an
accelerometer tilt correction. The position comes
from an :class:`filterpy.kalman.ExtendedKalmanFilter` on ``x = [p_map (3), v_body (3)]`` that
runs at DVL/depth rate: between its steps the IMU attitude history is summarised in
``M = sum(R_map_body dt)``, so the prediction ``p += M v_body`` is exact for a constant body
velocity through a turn, and the per-IMU-sample work is a few 3x3 products. The attitude
integral telescopes: a DVL/depth sample between two IMU samples splits the IMU interval, the
part before it goes into that EKF step and only the part after it into the next, so every
time slice is integrated exactly once whatever the sensors' rates and phases (see
:meth:`DeadReckoner._predict_to`). DVL readings are
``v_dvl = R_body_dvl^T (v_body + w x r_dvl)``; depth readings ``d = -(p + R r_pressure)_z``.
During DVL dropouts the body velocity is held and its covariance grows.

Time: every navigation stamp gets the rig's ``nav_time_offset_s`` added (one constant for the
nav clock against the sonar clock); each sensor's stamps must increase, but the sensors may
run at any rates and phases. Per-device latency (the delay from a sample to its host stamp)
is not compensated: a DVL velocity stamped 50 ms late is applied 50 ms late. The position is
unknown (z = 0) until the first depth sample and the velocity zero until the first DVL one;
poses recorded before the first depth fix are moved to its depth.
"""

from __future__ import annotations

import math
import warnings
from collections import deque
from collections.abc import Sequence

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter
from scipy.spatial.transform import Rotation

from mapper.measurements import DepthSample, DvlSample, ImuSample
from mapper.odometry.attitude_step import attitude_step, quat_matrix, sample_ok
from mapper.odometry.config import NavConfig, NavError
from mapper.rig import Rig
from mapper.transforms import yaw_of

_NO_QUAT = np.zeros(4)  # placeholder for "no orientation" in the compiled step
_EYE3 = np.eye(3)

#: IMU samples kept to integrate the attitude back from the newest one (0.6 s at 400 Hz).
_IMU_HISTORY = 256


class NavWarning(RuntimeWarning):
    """Navigation input was dropped (emitted once per reason; see ``Navigator.stats``)."""


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _vec3(v: object, name: str) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64)
    if a.shape != (3,):
        raise NavError(f"{name}: expected shape (3,), got {a.shape}")
    return a


class DeadReckoner:
    """The dead-reckoning front end. Feed samples in time order; query :meth:`pose_at`.

    ``stats`` (shared with the caller) counts dropped samples per reason.
    """

    def __init__(self, rig: Rig, config: NavConfig, stats: dict[str, int | float]) -> None:
        self.rig = rig
        self.config = config
        self.stats = stats
        self._warned: set[str] = set()
        #: Why the latest sample was dropped (None: not dropped); reset by the caller.
        self.last_drop: str | None = None
        self._offset = float(rig.nav_time_offset_s)
        self._R_body_imu = rig.imu.mount.T_body_sensor[:3, :3].copy()
        self._R_imu_body = self._R_body_imu.T.copy()
        self._R_body_dvl = rig.dvl.mount.T_body_sensor[:3, :3].copy()
        self._r_dvl = rig.dvl.mount.T_body_sensor[:3, 3].copy()
        self._r_pressure = rig.pressure.mount.T_body_sensor[:3, 3].copy()
        self._last = {"imu": -math.inf, "dvl": -math.inf, "depth": -math.inf}
        # attitude state
        self.R = np.eye(3)
        self.t_imu: float | None = None
        self._R_align: np.ndarray | None = None
        self.latest_imu: tuple[float, np.ndarray, np.ndarray] | None = None
        # EKF on [p_map, v_body]
        ekf = ExtendedKalmanFilter(dim_x=6, dim_z=3)
        ekf.x = np.zeros((6, 1))
        ekf.P = np.diag([1e-6, 1e-6, 100.0, 1.0, 1.0, 1.0])
        self.ekf = ekf
        self.t_ekf: float | None = None
        # integral of R dt from t_ekf to t_imu (s); negative-time when t_ekf > t_imu, i.e. it
        # then removes the slice after t_imu that the last EKF step already took with R held
        self._M = np.zeros((3, 3))
        # (t, R) of the latest IMU samples, to cut the integral at a nav stamp that falls
        # before the newest IMU sample (samples fed late, or equal stamps)
        self._imu_hist: deque[tuple[float, np.ndarray]] = deque(maxlen=_IMU_HISTORY)
        self._depth_init = False
        self.last_depth: tuple[float, float] | None = None  # (stamp, body-origin depth)
        self.last_dvl: tuple[float, np.ndarray] | None = None  # (stamp, body velocity)
        self._dvl_lost = False
        self._last_valid_dvl = -math.inf
        # decimated history
        self._hist_t: list[float] = []
        self._hist_T: list[np.ndarray] = []
        self._depth_hist: list[tuple[float, float]] = []

    # ---------------------------------------------------------------- bookkeeping
    def _drop(self, reason: str, msg: str) -> None:
        self.stats[reason] = self.stats.get(reason, 0) + 1
        self.last_drop = msg
        if reason not in self._warned:
            self._warned.add(reason)
            warnings.warn(
                f"{msg} (dropped; further drops are only counted in stats[{reason!r}])",
                NavWarning,
                stacklevel=4,
            )

    def _stamp(self, kind: str, stamp: float, topic: str) -> float | None:
        t = float(stamp) + self._offset
        if not math.isfinite(t):
            self._drop(f"{kind}_dropped_bad_stamp", f"{topic}: non-finite stamp {stamp!r}")
            return None
        if t <= self._last[kind]:
            self._drop(
                f"{kind}_dropped_out_of_order",
                f"{topic}: stamp {t:.6f} s is not after the previous {self._last[kind]:.6f} s",
            )
            return None
        return t

    @property
    def omega(self) -> np.ndarray:
        """Body-frame angular rate (rad/s) of the newest IMU sample (zero before one)."""
        if self.latest_imu is None:
            return np.zeros(3)
        return self._R_body_imu @ self.latest_imu[1]

    @property
    def has_imu(self) -> bool:
        return self.t_imu is not None

    # ---------------------------------------------------------------- IMU
    def add_imu(self, s: ImuSample) -> bool:
        """Attitude update; returns False when the sample was dropped."""
        topic = self.rig.imu.topic
        t = self._stamp("imu", s.stamp, topic)
        if t is None:
            return False
        w = _vec3(s.angular_velocity, "ImuSample.angular_velocity")
        f = _vec3(s.linear_acceleration, "ImuSample.linear_acceleration")
        q = _NO_QUAT
        if s.orientation is not None and self.config.use_imu_orientation:
            q = np.asarray(s.orientation, dtype=np.float64)
            if q.shape != (4,):
                raise NavError(f"ImuSample.orientation: expected shape (4,) xyzw, got {q.shape}")
        has_q = q is not _NO_QUAT
        if not sample_ok(w, f, q, has_q):
            self._drop(
                "imu_dropped_nan", f"{topic}: non-finite or non-unit IMU sample at {t:.3f} s"
            )
            return False
        self._last["imu"] = t
        if self.t_imu is None:
            self._init_attitude(q if has_q else None, self._R_body_imu @ f)
            self.t_imu = t
            if self.t_ekf is None:
                self.t_ekf = t
            else:  # nav started with DVL/depth: account for the gap with the first attitude
                self._M = self.R * (t - self.t_ekf)
            self.latest_imu = (t, w, f)
            self._imu_hist.append((t, self.R))
            self._record(t)
            return True
        dt = t - self.t_imu
        if dt > 1.0:
            self.stats["imu_gaps"] = self.stats.get("imu_gaps", 0) + 1
        if has_q and self._R_align is None:
            # The orientation output starts after the first samples: align its yaw to the
            # attitude integrated so far, so the heading carries on without a jump.
            R_raw = quat_matrix(q) @ self._R_imu_body
            self._R_align = _rz(yaw_of(self.R) - yaw_of(R_raw))
        # The AHRS attitude (smoothed with the gyro) when the IMU gives one, else the gyro
        # with an accelerometer tilt correction; M gains this step's trapezoid.
        self.R = attitude_step(
            self.R,
            w,
            f,
            q,
            has_q,
            self._R_body_imu,
            self._R_align if has_q else _EYE3,
            self._R_imu_body,
            dt,
            self.config.attitude_smoothing_tau_s,
            self.config.tilt_correction_tau_s,
            self._M,
        )
        self.t_imu = t
        self._imu_hist.append((t, self.R))
        self.latest_imu = (t, w, f)
        if not self._hist_t or t - self._hist_t[-1] >= self.config.dr_history_dt_s:
            self._record(t)
        return True

    def _init_attitude(self, q: np.ndarray | None, f_b: np.ndarray) -> None:
        if q is not None:
            R_raw = quat_matrix(q) @ self._R_imu_body
            self._R_align = _rz(-yaw_of(R_raw))
            self.R = self._R_align @ R_raw
        else:  # level from gravity, yaw 0
            u = f_b / max(np.linalg.norm(f_b), 1e-9)
            roll = math.atan2(u[1], u[2])
            pitch = math.atan2(-u[0], math.hypot(u[1], u[2]))
            cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
            Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
            Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
            self.R = Ry @ Rx

    # ---------------------------------------------------------------- EKF
    def _integral_back_to(self, t: float) -> np.ndarray:
        """Integral of ``R_map_body`` dt (s) from ``t`` to the newest IMU sample ``t_imu``
        (``t <= t_imu``): the same trapezoids :meth:`add_imu` added to ``M`` (R linear between
        samples), cut at ``t``; the oldest kept attitude is held before the kept samples."""
        hist = self._imu_hist
        acc = np.zeros((3, 3))
        t_hi, R_hi = hist[-1]
        for k in range(len(hist) - 2, -1, -1):
            t_lo, R_lo = hist[k]
            if t_lo <= t:
                a = (t - t_lo) / (t_hi - t_lo)
                R_t = R_lo + a * (R_hi - R_lo)
                return acc + 0.5 * (R_t + R_hi) * (t_hi - t)
            acc += 0.5 * (R_lo + R_hi) * (t_hi - t_lo)
            t_hi, R_hi = t_lo, R_lo
        return acc + R_hi * (t_hi - t)

    def _split_at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """``(M, rest)``: the attitude integral from ``t_ekf`` to ``t`` and the one from ``t``
        to ``t_imu`` (negative beyond ``t_imu``), with ``M + rest == self._M``.

        Beyond the newest IMU sample the attitude is held; the next IMU step adds its whole
        trapezoid to ``rest``, so the held slice is taken back there and each slice of time
        counts exactly once (the held-vs-trapezoid difference moves to the next step)."""
        if self.t_imu is None:  # no attitude yet: nothing integrated, identity attitude
            ref = self.t_ekf if self.t_ekf is not None else t
            return self.R * (t - ref), np.zeros((3, 3))
        if t >= self.t_imu:
            rest = self.R * (self.t_imu - t)
        else:
            rest = self._integral_back_to(t)
        return self._M - rest, rest

    def _predict_to(self, t: float) -> None:
        ekf = self.ekf
        if self.t_ekf is None:
            self.t_ekf = t
            return
        dt = t - self.t_ekf
        if dt <= 0:  # sample before the last EKF step (another sensor's later stamp): the
            # update applies at the current state; no motion to predict
            return
        M, rest = self._split_at(t)
        F = np.eye(6)
        F[:3, 3:] = M
        q2 = self.config.ekf_velocity_random_walk**2
        Ravg = M / dt
        Q = np.zeros((6, 6))
        Q[:3, :3] = q2 * dt**3 / 3 * np.eye(3)
        Q[:3, 3:] = q2 * dt**2 / 2 * Ravg
        Q[3:, :3] = Q[:3, 3:].T
        Q[3:, 3:] = q2 * dt * np.eye(3)
        ekf.F = F
        ekf.Q = Q
        ekf.predict()
        self.t_ekf = t
        # The remainder [t, t_imu] is the next step's; before this fix it was dropped when
        # t > t_imu, and the next IMU trapezoid then integrated [t_imu, t] a second time.
        self._M = rest

    def add_dvl(self, s: DvlSample) -> bool:
        topic = self.rig.dvl.topic
        t = self._stamp("dvl", s.stamp, topic)
        if t is None:
            return False
        v = _vec3(s.velocity, "DvlSample.velocity")
        if not s.valid:
            self._last["dvl"] = t
            self.stats["dvl_invalid"] = self.stats.get("dvl_invalid", 0) + 1
            if not self._dvl_lost:
                self._dvl_lost = True
                self.stats["dvl_dropouts"] = self.stats.get("dvl_dropouts", 0) + 1
            return False
        if not np.isfinite(v).all():
            self._drop("dvl_dropped_nan", f"{topic}: non-finite velocity {v} at {t:.3f} s")
            return False
        speed = float(np.linalg.norm(v))
        if speed > self.rig.dvl.max_speed_mps:
            self._drop(
                "dvl_dropped_overspeed",
                f"{topic}: speed {speed:.2f} m/s at {t:.3f} s exceeds dvl.max_speed_mps "
                f"= {self.rig.dvl.max_speed_mps}",
            )
            return False
        self._last["dvl"] = t
        gap = t - self._last_valid_dvl
        if not self._dvl_lost and gap > 3.0 / self.rig.dvl.rate_hz and math.isfinite(gap):
            self.stats["dvl_dropouts"] = self.stats.get("dvl_dropouts", 0) + 1
        self._dvl_lost = False
        self._last_valid_dvl = t
        self._predict_to(t)
        Rbd = self._R_body_dvl
        lever = np.cross(self.omega, self._r_dvl)
        H = np.zeros((3, 6))
        H[:, 3:] = Rbd.T
        sig = max(self.rig.dvl.velocity_sigma_mps, 1e-4)
        self.ekf.update(
            v.reshape(3, 1),
            lambda x: H,
            lambda x: H @ x + (Rbd.T @ lever).reshape(3, 1),
            R=np.eye(3) * sig**2,
        )
        self.last_dvl = (t, Rbd @ v - lever)
        self._record(t)
        return True

    def add_depth(self, s: DepthSample) -> bool:
        topic = self.rig.pressure.topic
        t = self._stamp("depth", s.stamp, topic)
        if t is None:
            return False
        p = float(s.pressure)
        d = float(self.rig.pressure.depth_from_pressure(p)) if math.isfinite(p) else float(s.depth)
        if not math.isfinite(d) or d < -5.0 or d > 11000.0:
            self._drop("depth_dropped_bad", f"{topic}: implausible depth {d!r} m at {t:.3f} s")
            return False
        self._last["depth"] = t
        self._predict_to(t)
        off = float((self.R @ self._r_pressure)[2])
        if not self._depth_init:
            # z was unknown (0) until now: poses recorded before this first fix (IMU samples
            # that came before any depth sample) move with it, keeping their relative motion
            dz = -d - off - float(self.ekf.x[2, 0])
            for T in self._hist_T:
                T[2, 3] += dz
            self.ekf.x[2, 0] = -d - off
            self.ekf.P[2, 2] = self.rig.pressure.depth_sigma_m**2
            self._depth_init = True
        else:
            H = np.zeros((1, 6))
            H[0, 2] = -1.0
            self.ekf.update(
                np.array([[d]]),
                lambda x: H,
                lambda x: H @ x - off,
                R=np.array([[max(self.rig.pressure.depth_sigma_m, 1e-4) ** 2]]),
            )
        self.last_depth = (t, d + off)  # depth of the body origin
        self._depth_hist.append((t, d + off))
        self._record(t)
        return True

    # ---------------------------------------------------------------- queries
    def pose_at(self, t: float) -> np.ndarray:
        """Current dead-reckoning ``T_map_body`` extrapolated to ``t`` (s, sonar time)."""
        x = self.ekf.x[:, 0]
        M, _ = self._split_at(t)
        T = np.eye(4)
        T[:3, :3] = self.R
        T[:3, 3] = x[:3] + M @ x[3:]
        return T

    def pose_ahead(self, t: float, imu_ahead: Sequence[ImuSample]) -> np.ndarray:
        """:meth:`pose_at` ``t`` with the attitude carried past the newest IMU sample by the
        gyro rates of ``imu_ahead``: samples received but not fed yet (live, they wait in
        time order for the DVL's next report). Each rate turns the body over the interval
        that ends at its sample; non-finite ones are skipped. Reads the state only."""
        T = self.pose_at(t)
        if self.t_imu is None or t <= self.t_imu:
            return T
        t_prev, R = self.t_imu, np.eye(3)
        for s in sorted(imu_ahead, key=lambda s: s.stamp):
            ts = float(s.stamp) + self._offset
            w = np.asarray(s.angular_velocity, dtype=np.float64)
            if ts <= t_prev or w.shape != (3,) or not np.isfinite(w).all():
                continue
            t_end = min(ts, t)
            R = R @ Rotation.from_rotvec(self._R_body_imu @ w * (t_end - t_prev)).as_matrix()
            t_prev = t_end
            if ts >= t:
                break
        T[:3, :3] = T[:3, :3] @ R
        return T

    def velocity_body(self) -> np.ndarray:
        return self.ekf.x[3:, 0].copy()

    def _record(self, t: float) -> None:
        if self.t_imu is None:
            return
        if self._hist_t and t <= self._hist_t[-1]:
            if t == self._hist_t[-1]:  # same stamp: keep the newest estimate
                self._hist_T[-1] = self.pose_at(t)
            return
        self._hist_t.append(t)
        self._hist_T.append(self.pose_at(t))

    def record(self, t: float) -> None:
        self._record(t)

    def history(self) -> tuple[np.ndarray, np.ndarray]:
        if not self._hist_t:
            return np.zeros(0), np.zeros((0, 4, 4))
        return np.array(self._hist_t), np.stack(self._hist_T)

    def depth_near(self, t: float, window_s: float = 1.0) -> float | None:
        """Body-origin depth at ``t`` from the raw depth samples within ``window_s`` before it,
        each carried to ``t`` with the dead-reckoned vertical motion, then averaged."""
        if not self._depth_hist:
            return None
        z_now = self.pose_at(t)[2, 3]
        vals = []
        ht = self._hist_t
        for ts, d in reversed(self._depth_hist):
            if ts < t - window_s:
                break
            if ts > t:
                continue
            i = min(np.searchsorted(ht, ts), len(ht) - 1)
            vals.append(d - (z_now - self._hist_T[i][2, 3]))
        if len(self._depth_hist) > 200:
            del self._depth_hist[:100]
        return float(np.mean(vals)) if vals else None
