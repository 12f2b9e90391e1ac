"""Navigation sensors along a trajectory: IMU, DVL, pressure depth and ground truth.

Each sensor is sampled on its :class:`~mapper.sim.clocks.SensorClock` (by default the rig
rate from t = 0, every sample delivered, stamps = true times), at its mount (lever arms
included), with the rig's noise model. Measurements are taken at the true sample times; the
stamp is the clock's host stamp (true time + latency + jitter) minus
``rig.nav_time_offset_s``, so that a reader that adds the offset recovers the host time.
Messages the clock loses are left out after the device has sampled them, so its noise
processes (bias walks, dropouts) do not depend on transport losses. Results are
deterministic given the numpy ``Generator`` (and ``clock_rng``, when the clock draws).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from mapper.measurements import DepthSample, DvlSample, ImuSample, PoseSample
from mapper.rig import GRAVITY_M_S2, Rig
from mapper.sim.clocks import ClockSamples, SensorClock
from mapper.sim.trajectories import Trajectory
from mapper.transforms import matrix_to_quat

GRAVITY_MAP = np.array([0.0, 0.0, -GRAVITY_M_S2])


def _sample_times(duration: float, rate_hz: float) -> np.ndarray:
    return np.arange(0.0, duration + 1e-9, 1.0 / rate_hz)


def _check_rng(rng: np.random.Generator) -> np.random.Generator:
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng: expected a numpy Generator, got {type(rng).__name__}")
    return rng


def _clock_samples(
    clock: SensorClock | None,
    rate_hz: float,
    duration: float,
    rng: np.random.Generator,
    clock_rng: np.random.Generator | None,
) -> tuple[SensorClock, ClockSamples]:
    """The sensor's clock (the rig rate from t = 0 when None) and its samples; its draws
    come from ``clock_rng``, or from ``rng`` before any measurement noise when None."""
    if clock is None:
        clock = SensorClock(rate_hz)
    if not isinstance(clock, SensorClock):
        raise TypeError(f"clock: expected a SensorClock or None, got {type(clock).__name__}")
    return clock, clock.sample(duration, clock_rng if clock_rng is not None else rng)


def simulate_imu(
    traj: Trajectory,
    rig: Rig,
    rng: np.random.Generator,
    clock: SensorClock | None = None,
    clock_rng: np.random.Generator | None = None,
) -> list[ImuSample]:
    """IMU samples on ``clock`` (default ``rig.imu.rate_hz`` from t = 0), in the IMU frame
    as mounted. Noise densities are scaled by the clock's rate.

    Gyro: true rate + bias + white noise; the bias starts at a turn-on value
    (``gyro_bias_initial_sigma``) and random-walks. Accelerometer: specific force
    ``R^T (a - g)`` (so +9.80665 m/s^2 along +z at rest) at the IMU's lever arm, + bias + white
    noise. When ``publishes_orientation``: an AHRS attitude whose roll and pitch are true
    plus white noise, and whose yaw drifts as the integrated gyro z bias (plus noise).
    """
    cfg = rig.imu
    rng = _check_rng(rng)
    clock, cs = _clock_samples(clock, cfg.rate_hz, traj.duration, rng, clock_rng)
    t = cs.true_s
    rate = clock.rate_hz
    n, dt = len(t), 1.0 / rate
    R_mount = cfg.mount.T_body_sensor[:3, :3]
    R_mb = traj.rotation(t)
    _, _, a_map = traj.point_kinematics(t, np.asarray(cfg.mount.xyz_m))
    w_body = traj.angular_velocity_body(t)
    f_body = np.einsum("nji,nj->ni", R_mb, a_map - GRAVITY_MAP)
    f_imu = f_body @ R_mount
    w_imu = w_body @ R_mount

    def bias(initial_sigma: float, walk: float) -> np.ndarray:
        b0 = rng.normal(0.0, initial_sigma, 3)
        steps = rng.normal(0.0, walk * np.sqrt(dt), (n, 3))
        steps[0] = 0.0
        return b0 + np.cumsum(steps, axis=0)

    bg = bias(cfg.gyro_bias_initial_sigma, cfg.gyro_bias_random_walk)
    ba = bias(cfg.accel_bias_initial_sigma, cfg.accel_bias_random_walk)
    gyro = w_imu + bg + rng.normal(0.0, cfg.gyro_noise_density * np.sqrt(rate), (n, 3))
    acc = f_imu + ba + rng.normal(0.0, cfg.accel_noise_density * np.sqrt(rate), (n, 3))
    quats: np.ndarray | None = None
    if cfg.publishes_orientation:
        R_mi = R_mb @ R_mount
        ypr = Rotation.from_matrix(R_mi).as_euler("ZYX")
        # Yaw error: the integral of the gyro's vertical bias (in the map frame).
        bz = np.einsum("nij,nj->ni", R_mi, bg)[:, 2]
        steps_s = dt if clock.period_jitter_s == 0 else np.diff(t)
        yaw_drift = np.concatenate([[0.0], np.cumsum(0.5 * (bz[1:] + bz[:-1]) * steps_s)])
        noise = rng.normal(0.0, cfg.orientation_sigma_rad, (n, 3))
        ypr_meas = ypr + noise
        ypr_meas[:, 0] += yaw_drift
        quats = Rotation.from_euler("ZYX", ypr_meas).as_quat()
        quats *= np.where(quats[:, 3:4] < 0, -1.0, 1.0)
    stamps = cs.stamp_s - rig.nav_time_offset_s
    return [
        ImuSample(
            stamp=float(stamps[i]),
            angular_velocity=gyro[i].copy(),
            linear_acceleration=acc[i].copy(),
            orientation=None if quats is None else quats[i].copy(),
        )
        for i in np.flatnonzero(cs.delivered)
    ]


def dropout_mask(
    t: np.ndarray, rate_per_s: float, mean_s: float, rng: np.random.Generator
) -> np.ndarray:
    """Boolean mask, True where the DVL has lost bottom lock: dropouts start as a Poisson
    process of rate ``rate_per_s`` and last an exponential time of mean ``mean_s``."""
    lost = np.zeros(len(t), dtype=bool)
    if len(t) == 0 or rate_per_s <= 0 or mean_s <= 0:
        return lost
    span = float(t[-1] - t[0])
    k = rng.poisson(rate_per_s * span)
    starts = t[0] + rng.uniform(0.0, span, k)
    lengths = rng.exponential(mean_s, k)
    if k:
        inside = (t[None, :] >= starts[:, None]) & (t[None, :] < (starts + lengths)[:, None])
        lost = inside.any(axis=0)
    return lost


def simulate_dvl(
    traj: Trajectory,
    rig: Rig,
    rng: np.random.Generator,
    clock: SensorClock | None = None,
    clock_rng: np.random.Generator | None = None,
) -> list[DvlSample]:
    """DVL samples on ``clock`` (default ``rig.dvl.rate_hz`` from t = 0): the velocity of the
    DVL's mount point in the DVL frame at the true ping time + white noise, and the altitude
    above the bottom along the body -z axis.

    During a dropout (bottom lock lost) ``valid`` is False and ``velocity`` and ``altitude``
    are NaN. Without a bottom below (no floor in the scene) the altitude is NaN but the
    velocity stays valid only if it is not in a dropout.
    """
    cfg = rig.dvl
    rng = _check_rng(rng)
    _, cs = _clock_samples(clock, cfg.rate_hz, traj.duration, rng, clock_rng)
    t = cs.true_s
    n = len(t)
    R_mount = cfg.mount.T_body_sensor[:3, :3]
    R_mb = traj.rotation(t)
    p, v_map, _ = traj.point_kinematics(t, np.asarray(cfg.mount.xyz_m))
    v_dvl = np.einsum("nji,nj->ni", R_mb, v_map) @ R_mount
    v_meas = v_dvl + rng.normal(0.0, cfg.velocity_sigma_mps, (n, 3))
    lost = dropout_mask(t, cfg.dropout_rate_per_s, cfg.dropout_mean_s, rng)
    altitude = np.full(n, np.nan)
    scene = getattr(traj, "scene", None)
    if scene is not None:
        down = -R_mb[:, :, 2]
        tt, _, ids = scene.intersect(p, down)
        altitude = np.where(ids >= 0, tt, np.nan)
        altitude = altitude + rng.normal(0.0, 0.01, n) * np.isfinite(altitude)
    v_meas[lost] = np.nan
    altitude[lost] = np.nan
    stamps = cs.stamp_s - rig.nav_time_offset_s
    return [
        DvlSample(
            stamp=float(stamps[i]),
            velocity=v_meas[i].copy(),
            valid=not bool(lost[i]),
            altitude=float(altitude[i]),
        )
        for i in np.flatnonzero(cs.delivered)
    ]


def simulate_depth(
    traj: Trajectory,
    rig: Rig,
    rng: np.random.Generator,
    clock: SensorClock | None = None,
    clock_rng: np.random.Generator | None = None,
) -> list[DepthSample]:
    """Pressure-sensor samples on ``clock`` (default ``rig.pressure.rate_hz`` from t = 0):
    absolute pressure from the true depth of the sensor mount, with Gaussian noise of
    ``depth_sigma_m`` (in depth units); ``depth`` is computed back from the noisy pressure as
    the vehicle's driver does."""
    cfg = rig.pressure
    rng = _check_rng(rng)
    _, cs = _clock_samples(clock, cfg.rate_hz, traj.duration, rng, clock_rng)
    t = cs.true_s
    p, _, _ = traj.point_kinematics(t, np.asarray(cfg.mount.xyz_m))
    true_depth = -p[:, 2]
    pressure = cfg.pressure_from_depth(true_depth + rng.normal(0.0, cfg.depth_sigma_m, len(t)))
    depth = cfg.depth_from_pressure(pressure)
    stamps = cs.stamp_s - rig.nav_time_offset_s
    return [
        DepthSample(stamp=float(stamps[i]), depth=float(depth[i]), pressure=float(pressure[i]))
        for i in np.flatnonzero(cs.delivered)
    ]


def ground_truth(traj: Trajectory, rate_hz: float = 50.0) -> list[PoseSample]:
    """True ``T_map_body`` at ``rate_hz`` (stamps in true time), with map-frame velocity."""
    if not rate_hz > 0:
        raise ValueError(f"rate_hz: must be positive (got {rate_hz})")
    t = _sample_times(traj.duration, rate_hz)
    T = traj.pose(t)
    v = traj.velocity_map(t)
    return [
        PoseSample(
            stamp=float(t[i]),
            position=T[i, :3, 3].copy(),
            orientation=matrix_to_quat(T[i, :3, :3]),
            velocity=v[i].copy(),
        )
        for i in range(len(t))
    ]


def noise_free_rig(rig: Rig) -> Rig:
    """``rig`` with every navigation noise, bias and DVL dropout set to zero (a test rig:
    only the sampling and the algorithms remain)."""
    import dataclasses

    imu = dataclasses.replace(
        rig.imu,
        gyro_noise_density=0.0,
        accel_noise_density=0.0,
        gyro_bias_random_walk=0.0,
        accel_bias_random_walk=0.0,
        gyro_bias_initial_sigma=0.0,
        accel_bias_initial_sigma=0.0,
        orientation_sigma_rad=0.0,
    )
    dvl = dataclasses.replace(
        rig.dvl, velocity_sigma_mps=0.0, dropout_rate_per_s=0.0, dropout_mean_s=0.0
    )
    pressure = dataclasses.replace(rig.pressure, depth_sigma_m=0.0)
    return dataclasses.replace(rig, imu=imu, dvl=dvl, pressure=pressure)
