"""Odometry benchmark: dead reckoning vs the iSAM2 pose graph on a simulated pier dive, and
iSAM2 update time with 1000 keyframes.

    python benchmarks/odometry.py --json benchmarks/results/odometry.json

Writes ``{"ate_dr_m", "ate_graph_m", "depth_rmse_m", "isam2_update_ms_median", "keyframes",
...}`` and a markdown table beside it (``.md``), plus the TUM trajectories and per-keyframe
covariances. Sonar clouds are ground-truth clouds: rays over the overlap cone of the sonar
pair cast into the simulated scene from the true sonar pose, with range noise, expressed in
the body frame (the stand-in for fused clouds until fusion is wired in).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import write_results  # noqa: E402

from mapper.eval.trajectory import (  # noqa: E402
    count_false_closures,
    evaluate,
    loop_closure_errors,
    write_tum,
)
from mapper.odometry import NavConfig, Navigator  # noqa: E402
from mapper.rig import default_rig  # noqa: E402
from mapper.transforms import invert  # noqa: E402


def make_dive(duration_s: float, seed: int, rig):
    """(rig, imu, dvl, depth, trajectory, scene) of a pier-field dive."""
    try:
        from mapper.sim.dive import simulate_dive

        d = simulate_dive("pier", duration_s=duration_s, seed=seed)
        return d.rig, d.imu, d.dvl, d.depth, d.trajectory, d.scene, d.frame_stamps, d
    except ImportError:
        from mapper.sim.nav_sensors import simulate_depth, simulate_dvl, simulate_imu
        from mapper.sim.scenes import make_scene
        from mapper.sim.trajectories import make_trajectory

        scene = make_scene("pier", floor=True)
        traj = make_trajectory("pier", scene, duration_s)
        rng = np.random.default_rng(seed)
        imu = simulate_imu(traj, rig, rng)
        dvl = simulate_dvl(traj, rig, rng)
        depth = simulate_depth(traj, rig, rng)
        hz = 5.0
        return rig, imu, dvl, depth, traj, scene, (np.arange(int(duration_s * hz)) + 0.5) / hz, None


def run_dive(args, config: NavConfig) -> dict:
    rig = default_rig()
    if args.pitch_deg is not None:
        rig = rig.with_pitch(math.radians(args.pitch_deg))
    rig, imu, dvl, depth, traj, scene, frame_t, dive = make_dive(args.duration, args.seed, rig)
    fusion = None
    if args.clouds == "fused":
        if dive is None:
            raise SystemExit("--clouds fused needs mapper.sim.dive")
        from mapper.fusion import OrthogonalFusion

        fusion = OrthogonalFusion(rig)
    if args.pitch_deg is not None:
        rig = rig.with_pitch(math.radians(args.pitch_deg))
    nav = sorted(imu + dvl + depth, key=lambda s: s.stamp)
    off = rig.nav_time_offset_s
    T_true = traj.pose(frame_t)
    rng = np.random.default_rng(args.seed + 1)
    navigator = Navigator(rig, config)
    placements, i = [], 0
    t0 = time.perf_counter()
    t_cloud = 0.0
    for k, t in enumerate(frame_t):
        while i < len(nav) and nav[i].stamp + off <= t:
            navigator.add_nav(nav[i])
            i += 1
        c0 = time.perf_counter()
        cloud = None
        if config.icp and fusion is not None:
            # rendering is slow: fuse keyframes and every fused_stride-th frame (the
            # Navigator merges the frames of the last icp_submap_s into a keyframe's cloud)
            if k % args.fused_stride == 0 or navigator.is_keyframe_due(float(t)):
                cloud = fusion.process(dive.frame(k).pair).points
        elif config.icp:
            cloud = sonar_cloud(scene, T_true[k], rig, rng, 48, 48, ang_sigma=0.0)
        t_cloud += time.perf_counter() - c0
        placements.append(navigator.add_frame(float(t), cloud))
    navigator.finish()
    wall = time.perf_counter() - t0 - t_cloud
    # Frame poses from the final graph, dead reckoning at the same stamps.
    kf = {k: T for k, _, T in navigator.keyframes()}
    T_graph = np.stack([kf[p.keyframe_id] @ p.T_keyframe_frame for p in placements])
    dr_t, dr_T = navigator.dead_reckoning()
    idx = np.searchsorted(dr_t, frame_t)
    idx = np.clip(idx, 0, len(dr_t) - 1)
    T_dr = dr_T[idx]
    e_dr = evaluate(frame_t, T_dr, frame_t, T_true)
    e_g = evaluate(frame_t, T_graph, frame_t, T_true)
    kf_t = np.array([s for _, s, _ in navigator.keyframes()])
    kf_T = np.stack([T for _, _, T in navigator.keyframes()])
    covs = np.stack([navigator.keyframe_covariance(k) for k in range(len(kf_t))])
    if args.outputs:
        out = Path(args.outputs)
        out.mkdir(parents=True, exist_ok=True)
        write_tum(out / "graph.tum", frame_t, T_graph)
        write_tum(out / "dead_reckoning.tum", frame_t, T_dr)
        write_tum(out / "ground_truth.tum", frame_t, T_true)
        write_tum(out / "keyframes.tum", kf_t, kf_T)
        np.savez(out / "keyframes.npz", stamps=kf_t, poses=kf_T, covariances=covs)
    s = navigator.stats
    return {
        "ate_dr_m": e_dr.ate_rmse_m,
        "ate_graph_m": e_g.ate_rmse_m,
        "ate_ratio": e_g.ate_rmse_m / e_dr.ate_rmse_m,
        "depth_rmse_m": e_g.depth_rmse_m,
        "depth_rmse_dr_m": e_dr.depth_rmse_m,
        "rpe_dr_trans_m": e_dr.rpe_trans_rmse_m,
        "rpe_graph_trans_m": e_g.rpe_trans_rmse_m,
        "rpe_dr_rot_deg": e_dr.rpe_rot_rmse_deg,
        "rpe_graph_rot_deg": e_g.rpe_rot_rmse_deg,
        "keyframes": int(s["keyframes"]),
        "icp_factors": int(s["icp_factors"]),
        "icp_rejected": int(s["icp_rejected"]),
        "loop_closures": int(s["loop_closures"]),
        "loop_rejected": int(s["loop_rejected"]),
        "dvl_dropouts": int(s["dvl_dropouts"]),
        "dive_isam2_ms_median": float(s["isam2_ms_median"]),
        "dive_isam2_ms_median_last100": float(np.median(navigator.graph.update_ms[-100:])),
        "navigator_s_per_dive_s": wall / traj.duration,
        "keyframe_sigma_trans_max_m": float(
            np.sqrt(covs[:, 3:, 3:].diagonal(axis1=1, axis2=2)).max()
        ),
        "duration_s": float(traj.duration),
        "frames": len(frame_t),
    }


# ---------------------------------------------------------------------- returning dives
# (name, duration until back at the start (s), loops, constant gyro z bias (deg/s)): biases
# chosen for 5-15 deg of dead-reckoned heading drift by the return.
RETURNING = (
    ("return_2min", 120.0, 1, 0.05),
    ("return_5min", 300.0, 2, 0.033),
    ("return_10min", 600.0, 4, 0.025),
)
RETURN_OVERSHOOT_S = 25.0  # the vehicle passes its start and carries on this long
RETURN_PITCH_DEG = 15.0  # sonar pair tilted down: the seabed is in view with the pilings


def returning_trajectory(scene, duration_s: float, loops: int, overshoot_s: float):
    """Loops round the pier field that come back to the start after ``duration_s`` (the
    built-in pier loop's ellipse, its speed set so ``loops`` laps take ``duration_s``), then
    ``overshoot_s`` more along the first lap. Built from mapper.sim.trajectories' public
    :class:`Trajectory`."""
    from mapper.sim.scenes import structure_center
    from mapper.sim.trajectories import Trajectory

    c = structure_center(scene)
    a, b = 8.5, 6.8
    omega = 2 * np.pi * loops / duration_s

    def position(t):
        s = np.pi + omega * t
        z = -3.7 + 0.05 * np.sin(2 * np.pi * t / 19.0 + 0.4)
        return np.stack([c[0] + a * np.cos(s), c[1] + b * np.sin(s), z], axis=-1)

    def rpy(t):
        p = position(t)
        s = np.pi + omega * t
        look = np.arctan2(c[1] - p[:, 1], c[0] - p[:, 0])
        base = s + np.pi
        yaw = base + np.angle(np.exp(1j * (look - base))) + np.deg2rad(5) * np.sin(t * 0.3)
        roll = np.deg2rad(2.0) * np.sin(2 * np.pi * t / 6.7 + 0.5)
        pitch = np.deg2rad(1.5) * np.sin(2 * np.pi * t / 8.3 + 1.7)
        return np.stack([roll, pitch, yaw], axis=-1)

    return Trajectory("returning", float(duration_s + overshoot_s), position, rpy, scene)


def nav_rig(rig, perfect: bool):
    """The rig without a random turn-on gyro bias (the dive adds a known one); ``perfect``:
    every navigation sensor noise-free (no bias, no dropouts)."""
    import dataclasses

    from mapper.sim.nav_sensors import noise_free_rig

    if perfect:
        return noise_free_rig(rig)
    return dataclasses.replace(rig, imu=dataclasses.replace(rig.imu, gyro_bias_initial_sigma=0.0))


def add_gyro_bias(imu: list, bias_rad_s: float) -> list:
    """A constant gyro bias about body z, in the rates and in the AHRS yaw (which integrates
    it, as the VN100's does on a level vehicle)."""
    from scipy.spatial.transform import Rotation

    from mapper.measurements import ImuSample

    t0 = imu[0].stamp
    out = []
    for s in imu:
        q = s.orientation
        if q is not None:
            drift = Rotation.from_euler("z", bias_rad_s * (s.stamp - t0))
            q = (drift * Rotation.from_quat(q)).as_quat()
        w = s.angular_velocity + np.array([0.0, 0.0, bias_rad_s])
        out.append(ImuSample(s.stamp, w, s.linear_acceleration, q))
    return out


def sonar_cloud(scene, T_map_body, rig, rng, n_az=40, n_el=40, range_sigma=0.02, ang_sigma=0.3):
    """Ray-cast cloud of the sonar pair's overlap cone (body frame, N x 3): the surface seen
    by both sonars, with range noise (m) and angular noise (degrees) across the ray, as fused
    points have; ``ang_sigma=0`` draws range noise only."""
    half_az = rig.vertical.vertical_aperture_rad / 2  # the vertical sonar's fan width
    half_el = rig.horizontal.vertical_aperture_rad / 2
    az, el = np.meshgrid(np.linspace(-half_az, half_az, n_az), np.linspace(-half_el, half_el, n_el))
    az, el = az.ravel(), el.ravel()
    d_s = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)
    T_ms = T_map_body @ rig.T_body_horizontal
    d_m = d_s @ T_ms[:3, :3].T
    o_m = np.broadcast_to(T_ms[:3, 3], d_m.shape)
    t, _, ids = scene.intersect(np.ascontiguousarray(o_m), d_m)
    ok = (ids >= 0) & (t <= rig.horizontal.range_m) & (t >= 0.5)
    n = int(ok.sum())
    d_meas = d_s[ok]
    if ang_sigma > 0:
        a = np.deg2rad(ang_sigma)
        az_m = az[ok] + rng.normal(0, a, n)
        el_m = el[ok] + rng.normal(0, a, n)
        d_meas = np.stack(
            [np.cos(el_m) * np.cos(az_m), np.cos(el_m) * np.sin(az_m), np.sin(el_m)], 1
        )
    p_s = d_meas * (t[ok] + rng.normal(0.0, range_sigma, n))[:, None]
    return p_s @ rig.T_body_horizontal[:3, :3].T + rig.T_body_horizontal[:3, 3]


def _yaw(R: np.ndarray) -> float:
    return math.atan2(R[1, 0], R[0, 0])


def run_returning(
    name: str,
    duration_s: float,
    loops: int,
    bias_deg_s: float,
    config: NavConfig,
    seed: int,
    perfect: bool = False,
    overshoot_s: float = RETURN_OVERSHOOT_S,
    rays: int = 40,
    clocks: str = "legacy",
) -> dict:
    """One returning dive: dead reckoning vs the graph, heading at the end, closures checked
    against the truth (``rays`` x ``rays`` sonar rays per frame). ``clocks`` is the
    simulator's clock profile (:mod:`mapper.sim.clocks`): ``"realistic"`` gives every sensor
    its own free-running clock with latency and jitter, and the sonar frames the host stamps
    of the horizontal sonar's clock (the cloud is cast at the true ping time)."""
    from mapper.sim.clocks import clock_profile
    from mapper.sim.nav_sensors import simulate_depth, simulate_dvl, simulate_imu
    from mapper.sim.scenes import make_scene

    # The sensors are simulated without a random turn-on gyro bias (a known one is added);
    # the navigator gets the rig as specified, whose bias sigma sizes its loop search.
    nav_rig_ = default_rig().with_preset("field").with_pitch(math.radians(RETURN_PITCH_DEG))
    rig = nav_rig(nav_rig_, perfect)
    scene = make_scene("pier", floor=True)
    traj = returning_trajectory(scene, duration_s, loops, overshoot_s)
    cp = clock_profile(clocks, rig.imu.rate_hz, rig.dvl.rate_hz, rig.pressure.rate_hz, 5.0)

    def crng(k):
        return np.random.default_rng([seed, 10 + k])

    imu = simulate_imu(traj, rig, np.random.default_rng([seed, 1]), cp.imu, crng(1))
    imu = add_gyro_bias(imu, 0.0 if perfect else math.radians(bias_deg_s))
    dvl = simulate_dvl(traj, rig, np.random.default_rng([seed, 2]), cp.dvl, crng(2))
    depth = simulate_depth(traj, rig, np.random.default_rng([seed, 3]), cp.depth, crng(3))
    nav = sorted(imu + dvl + depth, key=lambda s: s.stamp)
    if clocks == "legacy":
        true_t = (np.arange(int(traj.duration * 5.0)) + 0.5) / 5.0
        frame_t = true_t
    else:
        ping = cp.horizontal.sample(traj.duration, crng(4))
        keep = ping.delivered & (ping.true_s > 0.0)
        true_t, frame_t = ping.true_s[keep], ping.stamp_s[keep]
        order = np.argsort(frame_t)
        true_t, frame_t = true_t[order], frame_t[order]
        ok = np.concatenate([[True], np.diff(frame_t) > 0])
        true_t, frame_t = true_t[ok], frame_t[ok]
    T_true = traj.pose(true_t)
    rng = np.random.default_rng([seed, 4])
    navigator = Navigator(rig if perfect else nav_rig_, config)
    off = rig.nav_time_offset_s
    placements, i, t_cloud = [], 0, 0.0
    t0 = time.perf_counter()
    for k, t in enumerate(frame_t):
        while i < len(nav) and nav[i].stamp + off <= t:
            navigator.add_nav(nav[i])
            i += 1
        c0 = time.perf_counter()
        cloud = sonar_cloud(scene, T_true[k], rig, rng, rays, rays) if config.icp else None
        t_cloud += time.perf_counter() - c0
        placements.append(navigator.add_frame(float(t), cloud))
    navigator.finish()
    wall = time.perf_counter() - t0 - t_cloud
    kf = {k: T for k, _, T in navigator.keyframes()}
    T_graph = np.stack([kf[p.keyframe_id] @ p.T_keyframe_frame for p in placements])
    dr_t, dr_T = navigator.dead_reckoning()
    T_dr = dr_T[np.clip(np.searchsorted(dr_t, frame_t), 0, len(dr_t) - 1)]
    # Estimates at the frames' stamps against the truth at their pings (latency is error).
    e_dr = evaluate(frame_t, T_dr, frame_t, T_true)
    e_g = evaluate(frame_t, T_graph, frame_t, T_true)

    def heading_err(T):  # heading change since the start, against the truth's (deg)
        d = _yaw(T[0][:3, :3].T @ T[-1][:3, :3]) - _yaw(T_true[0][:3, :3].T @ T_true[-1][:3, :3])
        return abs(math.degrees((d + math.pi) % (2 * math.pi) - math.pi))

    errs = loop_closure_errors(navigator.loop_log, traj.pose, float(np.median(frame_t - true_t)))
    false = count_false_closures(errs)
    s = navigator.stats
    return {
        "name": name,
        "duration_s": float(duration_s),
        "ate_dr_m": e_dr.ate_rmse_m,
        "ate_graph_m": e_g.ate_rmse_m,
        "ate_ratio": e_g.ate_rmse_m / max(e_dr.ate_rmse_m, 1e-12),
        "final_heading_err_deg": heading_err(T_graph),
        "final_heading_err_dr_deg": heading_err(T_dr),
        "gyro_bias_deg_s": 0.0 if perfect else bias_deg_s,
        "clocks": clocks,
        "keyframes": int(s["keyframes"]),
        "icp_factors": int(s["icp_factors"]),
        "icp_rejected": int(s["icp_rejected"]),
        "loop_closures_accepted": int(s["loop_closures"]),
        "loop_rejected": int(s["loop_rejected"]),
        "false_loop_closures": int(false),
        "closure_err_max_m": float(errs[:, 0].max(initial=0.0)),
        "closure_err_max_deg": float(errs[:, 1].max(initial=0.0)),
        "navigator_s_per_dive_s": wall / traj.duration,
        "isam2_ms_median": float(s["isam2_ms_median"]),
        "rejections": {k: v for k, v in s.items() if "rejected_" in k},
    }


def run_scaling(n_keyframes: int, seed: int) -> dict:
    """iSAM2 update time as keyframes 1..n are added to a lawnmower-with-revisits graph with
    odometry, depth, attitude, sequential-ICP-like and loop-closure factors (one loop closure
    per ``NavConfig.loop_min_interval`` keyframes, as the Navigator gates them)."""
    import gtsam

    from mapper.odometry.factors import robust
    from mapper.odometry.graph import PoseGraph

    rng = np.random.default_rng(seed)
    cfg = NavConfig()
    g = PoseGraph(cfg)
    # a lap of 50 keyframes around a 10 m x 10 m square, repeated: loop closures each lap
    lap = 50
    loop_every = max(1, cfg.loop_min_interval)
    poses = []
    for k in range(n_keyframes):
        a = 2 * np.pi * (k % lap) / lap
        T = np.eye(4)
        T[:3, :3] = gtsam.Rot3.Yaw(a + np.pi / 2).matrix()
        T[:3, 3] = [8 * np.cos(a), 8 * np.sin(a), -2.0 - 0.01 * (k // lap)]
        poses.append(T)
    odo = gtsam.noiseModel.Diagonal.Sigmas(np.array([0.003, 0.003, 0.01, 0.03, 0.03, 0.03]))
    icp = robust(
        gtsam.noiseModel.Diagonal.Sigmas(np.array([0.01, 0.01, 0.01, 0.1, 0.1, 0.1])),
        "huber",
        1.345,
    )

    def noisy(T, s):
        return T @ gtsam.Pose3.Expmap(rng.normal(0, s, 6)).matrix()

    T_est = poses[0]
    cov_ms: list[float] = []
    for k in range(n_keyframes):
        if k == 0:
            g.add_keyframe(poses[0])
            g.add_prior(0, poses[0], np.array([1e-3] * 6))
        else:
            rel = noisy(invert(poses[k - 1]) @ poses[k], 0.005)
            T_est = g.pose(k - 1) @ rel
            g.add_keyframe(T_est)
            g.add_between(k - 1, k, rel, odo)
            for j in range(max(0, k - 3), k - 1):
                g.add_between(j, k, noisy(invert(poses[j]) @ poses[k], 0.003), icp)
            if k >= lap and k % loop_every == 0:
                g.add_between(k - lap, k, noisy(invert(poses[k - lap]) @ poses[k], 0.003), icp)
        g.add_depth(k, -poses[k][2, 3] + rng.normal(0, 0.02), 0.02)
        g.add_attitude(k, poses[k][:3, :3].T @ np.array([0, 0, 1.0]), 0.01)
        g.update()
        if k % 10 == 0 or k >= n_keyframes - 100:
            # the loop search reads the newest keyframe's marginal covariance
            c0 = time.perf_counter()
            g.covariance(k)
            cov_ms.append(1e3 * (time.perf_counter() - c0))
    ms = np.asarray(g.update_ms)
    return {
        "isam2_update_ms_median": float(np.median(ms)),
        "isam2_update_ms_median_last100": float(np.median(ms[-100:])),
        "isam2_update_ms_p95": float(np.percentile(ms, 95)),
        "scaling_keyframes": n_keyframes,
        "marginal_covariance_ms_median_last100": float(np.median(cov_ms[-100:])),
    }


def run_returning_set(
    config: NavConfig, seed: int, names: list[str], sequential: bool, clocks: str = "legacy"
) -> dict:
    """The returning dives (``names``), with ``config`` and, if ``sequential``, once more with
    sequential registration on, plus the perfect-sensor check on the shortest."""
    import dataclasses

    out: dict = {"dives": [], "dives_detail": []}
    for name, dur, loops, bias in RETURNING:
        if name not in names:
            continue
        r = run_returning(name, dur, loops, bias, config, seed, clocks=clocks)
        out["dives_detail"].append(r)
        out["dives"].append(
            {k: r[k] for k in ("name", "duration_s", "ate_dr_m", "ate_graph_m")}
            | {"final_heading_err_deg": r["final_heading_err_deg"]}
        )
        if sequential:
            on = dataclasses.replace(config, icp_sequential=max(config.icp_sequential, 3))
            off = dataclasses.replace(config, icp_sequential=0)
            r_on = run_returning(name, dur, loops, bias, on, seed, clocks=clocks)
            r_off = (
                r
                if config.icp_sequential == 0
                else run_returning(name, dur, loops, bias, off, seed, clocks=clocks)
            )
            out.setdefault("sequential", []).append(
                _on_off(name, r_on, r_off) | {"false_loop_closures_on": r_on["false_loop_closures"]}
            )
            # The same dive as one that never comes back: loop closures off, so sequential
            # registration is the only sonar information.
            no_loop_on = dataclasses.replace(on, loop_closures=False)
            no_loop_off = dataclasses.replace(off, loop_closures=False)
            n_on = run_returning(name, dur, loops, bias, no_loop_on, seed, clocks=clocks)
            n_off = run_returning(name, dur, loops, bias, no_loop_off, seed, clocks=clocks)
            out.setdefault("sequential_no_loops", []).append(_on_off(name, n_on, n_off))
    return out


def _on_off(name: str, on: dict, off: dict) -> dict:
    """ATE and heading of one dive with sequential registration on and off."""
    return {
        "name": name,
        "ate_on_m": on["ate_graph_m"],
        "ate_off_m": off["ate_graph_m"],
        "ratio": on["ate_graph_m"] / off["ate_graph_m"],
        "heading_on_deg": on["final_heading_err_deg"],
        "heading_off_deg": off["final_heading_err_deg"],
        "icp_factors_on": on["icp_factors"],
    }


def perfect_sensor_check(config: NavConfig, seed: int) -> dict:
    """The 2-minute returning dive with noise-free navigation sensors: the graph (sonar
    factors on) against dead reckoning."""
    import dataclasses

    name, dur, loops, bias = RETURNING[0]
    # The between-factor noise is configuration (NavConfig.dr_sigma_*), sized for the real
    # rig; with perfect sensors it is set to what they deliver, as a user of such a rig would.
    config = dataclasses.replace(
        config,
        dr_sigma_trans_min_m=1e-4,
        dr_sigma_trans_per_m=1e-4,
        dr_sigma_rot_min_rad=1e-5,
        dr_sigma_yaw_per_s=1e-5,
        dr_sigma_tilt_per_s=1e-5,
    )
    r = run_returning(name + "_perfect", dur, loops, bias, config, seed, perfect=True)
    return {
        "perfect_ate_dr_m": r["ate_dr_m"],
        "perfect_ate_graph_m": r["ate_graph_m"],
        "perfect_heading_dr_deg": r["final_heading_err_dr_deg"],
        "perfect_heading_graph_deg": r["final_heading_err_deg"],
        "perfect_loop_closures": r["loop_closures_accepted"],
        "perfect_false_loop_closures": r["false_loop_closures"],
    }


def summarise_returning(res: dict) -> None:
    """Top-level keys over the returning dives."""
    det = res.get("dives_detail", [])
    res["false_loop_closures"] = int(sum(d["false_loop_closures"] for d in det))
    res["loop_closures_accepted"] = int(sum(d["loop_closures_accepted"] for d in det))
    seq = res.get("sequential", [])
    res["sequential_ratio"] = max((s["ratio"] for s in seq), default=None)
    no_loops = res.get("sequential_no_loops", [])
    res["sequential_ratio_no_loops"] = max((s["ratio"] for s in no_loops), default=None)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", default="benchmarks/results/odometry.json")
    ap.add_argument("--duration", type=float, default=300.0, help="dive length (s)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--pitch-deg", type=float, default=None, help="sonar pair pitch override")
    ap.add_argument("--keyframes", type=int, default=1000, help="keyframes in the timing run")
    ap.add_argument("--between", default="dead_reckoning")
    ap.add_argument("--no-icp", action="store_true")
    ap.add_argument(
        "--nav", action="append", default=[], metavar="KEY=VALUE", help="NavConfig override"
    )
    ap.add_argument("--fused-stride", type=int, default=3, help="--clouds fused: frame stride")
    ap.add_argument(
        "--outputs",
        default=None,
        help="directory for TUM trajectories (graph, dead reckoning, ground truth, keyframes) "
        "and keyframes.npz (stamps, poses, 6x6 [rot, trans] covariances)",
    )
    ap.add_argument(
        "--clouds",
        choices=["truth", "fused"],
        default="truth",
        help="sonar clouds: ray-cast overlap cone (truth) or simulated images fused by "
        "mapper.fusion (fused; keyframes only, slow)",
    )
    ap.add_argument(
        "--returning",
        default=",".join(r[0] for r in RETURNING),
        help="comma-separated returning dives to run (biased gyro, back at the start; "
        "'none' for none)",
    )
    ap.add_argument(
        "--no-sequential-compare",
        action="store_true",
        help="skip the returning dives with sequential registration on",
    )
    ap.add_argument("--no-perfect", action="store_true", help="skip the perfect-sensor check")
    ap.add_argument(
        "--clocks",
        default="realistic",
        choices=["legacy", "realistic"],
        help="returning dives: the simulator's sensor clock profile",
    )
    ap.add_argument("--no-pier", action="store_true", help="skip the pier dive and iSAM2 timing")
    ap.add_argument(
        "--merge",
        nargs="*",
        default=None,
        help="merge these partial JSON results (from runs with --no-... parts) into --json",
    )
    args = ap.parse_args(argv)
    overrides = {"between": args.between, "icp": not args.no_icp, "loop_closures": not args.no_icp}
    for kv in args.nav:
        key, _, value = kv.partition("=")
        overrides[key] = (
            json.loads(value) if value[:1] not in "abcdefghijklmnopqrstuvwxyz" else value
        )
    config = NavConfig.from_dict(overrides)
    if args.merge is not None:
        res: dict = {}
        for p in args.merge:
            part = json.loads(Path(p).read_text())
            part.pop("machine", None)
            for k, v in part.items():
                if isinstance(v, list) and isinstance(res.get(k), list):
                    res[k] = res[k] + v
                else:
                    res[k] = v
    else:
        res = {}
        if not args.no_pier:
            res.update(run_dive(args, config))
            res.update(run_scaling(args.keyframes, args.seed))
        names = [] if args.returning == "none" else args.returning.split(",")
        if names:
            res.update(
                run_returning_set(
                    config, args.seed, names, not args.no_sequential_compare, args.clocks
                )
            )
        if not args.no_perfect:
            res.update(perfect_sensor_check(config, args.seed))
    summarise_returning(res)
    if "ate_dr_m" not in res:  # a partial run: JSON only
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(res, indent=2, default=float))
        print(json.dumps(res, indent=2, default=float))
        return 0
    rows = [
        ("ATE RMSE, dead reckoning (m)", res["ate_dr_m"], ""),
        ("ATE RMSE, pose graph (m)", res["ate_graph_m"], "<= 50 % of DR"),
        ("ATE ratio graph / DR", res["ate_ratio"], "<= 0.5"),
        ("Depth RMSE, graph (m)", res["depth_rmse_m"], "<= 0.05"),
        (
            "RPE trans per frame, DR / graph (m)",
            f"{res['rpe_dr_trans_m']:.4f} / {res['rpe_graph_trans_m']:.4f}",
            "",
        ),
        ("Keyframes (dive)", res["keyframes"], ""),
        ("ICP factors / rejected", f"{res['icp_factors']} / {res['icp_rejected']}", ""),
        ("Loop closures / rejected", f"{res['loop_closures']} / {res['loop_rejected']}", ""),
        (
            f"Median iSAM2 update, {res['scaling_keyframes']} keyframes (ms)",
            res["isam2_update_ms_median"],
            "<= 2",
        ),
        ("Median iSAM2 update, last 100 keyframes (ms)", res["isam2_update_ms_median_last100"], ""),
        ("Navigator CPU s per dive s", res["navigator_s_per_dive_s"], "< 0.2 (5x real time)"),
    ]
    for d in res.get("dives_detail", []):
        rows.append(
            (
                f"{d['name']} ({d['duration_s']:.0f} s, gyro bias {d['gyro_bias_deg_s']} deg/s):"
                " ATE DR / graph (m), heading DR / graph (deg), closures accepted / false",
                f"{d['ate_dr_m']:.3f} / {d['ate_graph_m']:.3f} (ratio {d['ate_ratio']:.2f}), "
                f"{d['final_heading_err_dr_deg']:.2f} / {d['final_heading_err_deg']:.2f}, "
                f"{d['loop_closures_accepted']} / {d['false_loop_closures']}",
                "ratio <= 0.3, heading <= 1, false 0",
            )
        )
    for sq in res.get("sequential", []):
        rows.append(
            (
                f"{sq['name']}: ATE sequential registration on / off (m)",
                f"{sq['ate_on_m']:.3f} / {sq['ate_off_m']:.3f} (ratio {sq['ratio']:.2f})",
                "<= 0.9",
            )
        )
    for sq in res.get("sequential_no_loops", []):
        rows.append(
            (
                f"{sq['name']}, loop closures off: ATE sequential on / off (m), heading (deg)",
                f"{sq['ate_on_m']:.3f} / {sq['ate_off_m']:.3f} (ratio {sq['ratio']:.2f}), "
                f"{sq['heading_on_deg']:.2f} / {sq['heading_off_deg']:.2f}",
                "",
            )
        )
    if "perfect_ate_dr_m" in res:
        rows.append(
            (
                "Perfect nav sensors, 2-min returning dive: ATE DR / graph (m), heading (deg)",
                f"{res['perfect_ate_dr_m']:.4f} / {res['perfect_ate_graph_m']:.4f}, "
                f"{res['perfect_heading_dr_deg']:.3f} / {res['perfect_heading_graph_deg']:.3f}",
                "graph within 1 cm / 0.1 deg of DR",
            )
        )
    if "marginal_covariance_ms_median_last100" in res:
        rows.append(
            (
                "marginalCovariance of the newest keyframe, last 100 of 1000 (ms)",
                res["marginal_covariance_ms_median_last100"],
                "",
            )
        )
    rows = [(name, f"{v:.4f}" if isinstance(v, float) else v, tgt) for name, v, tgt in rows]
    cmd = "python benchmarks/odometry.py " + " ".join(argv if argv is not None else sys.argv[1:])
    notes = [
        f"iSAM2 timing: a {res['scaling_keyframes']}-keyframe graph of 50-keyframe laps "
        "(odometry, depth, attitude, two ICP-like factors per keyframe, a loop closure every "
        "`loop_min_interval` keyframes), time of each `ISAM2.update` as it grows. In the dive: "
        f"median {res['dive_isam2_ms_median']:.2f} ms over {res['keyframes']} keyframes.",
        "Clouds: `truth` = ray-cast overlap cone of the sonar pair with 2 cm range noise; "
        "`fused` = simulated sonar images through `mapper.fusion` (every "
        f"{args.fused_stride}-th frame and keyframes). ATE after SE(3) alignment at the sonar frame stamps; "
        "depth RMSE unaligned.",
        "Returning dives: loops round the pier field built in this script (the pier loop's "
        "ellipse, speed set so the laps end at the start after the stated time, then "
        f"{RETURN_OVERSHOOT_S:.0f} s past it), sonar pair pitched {RETURN_PITCH_DEG:.0f} deg down "
        "(seabed in view), 40 x 40 rays per frame over the overlap cone with 2 cm range and "
        "0.3 deg angular noise, a constant gyro z bias added to the rates and the AHRS yaw "
        "(the rig's random turn-on bias off; the IMU's bias random walk kept). Heading error: "
        "heading change from the first to the last frame against the truth's. A closure is "
        "false when its measured relative pose is > 0.3 m or > 3 deg from the true one. "
        "Sequential ratio: ATE with `icp_sequential = 3` / ATE with it off, worst dive. "
        "Perfect sensors: noise-free IMU, DVL and depth, with the between-factor sigmas "
        "(`dr_sigma_*`) set to 1e-4 m / 1e-5 rad, as for such a rig. Clock profile of each "
        "dive in `dives_detail[].clocks`.",
        f"Pier dive {res['duration_s']:.0f} s, seed {args.seed}, between={args.between}, "
        f"clouds={args.clouds}. `{cmd}`",
    ] + list(res.get("notes_extra", []))
    md = write_results(
        args.json,
        res,
        rows,
        ["metric", "value", "target"],
        "Navigation: dead reckoning vs pose graph",
        notes,
    )
    print(md.read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
