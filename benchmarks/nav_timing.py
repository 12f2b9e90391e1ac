"""Dead reckoning with sensors on independent clocks: travelled distance and final heading
against the truth on a noise-free pier dive whose DVL and depth stamps are off the IMU's
sample grid (issue 13).

    python benchmarks/nav_timing.py [--duration 60] [--dvl-offset 0.0025] [--reckoner FILE]

Prints ``{"distance_ratio", "heading_error_deg", ...}`` as JSON (``--json`` also writes it).
``--reckoner FILE`` loads ``DeadReckoner`` from another source file (e.g. an older version,
``git show REV:mapper/odometry/dead_reckoning.py > old.py``) to compare before and after.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import machine  # noqa: E402

from mapper.odometry import NavConfig  # noqa: E402
from mapper.odometry.dead_reckoning import DeadReckoner  # noqa: E402
from mapper.rig import default_rig  # noqa: E402
from mapper.sim.clocks import SensorClock  # noqa: E402
from mapper.sim.nav_sensors import (  # noqa: E402
    noise_free_rig,
    simulate_depth,
    simulate_dvl,
    simulate_imu,
)
from mapper.sim.scenes import make_scene  # noqa: E402
from mapper.sim.trajectories import make_trajectory  # noqa: E402


def _reckoner_class(path: str | None):
    if path is None:
        return DeadReckoner
    spec = importlib.util.spec_from_file_location("_other_dead_reckoning", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.DeadReckoner


def nav_first(nav: list, kind: str) -> float:
    """Stamp (s) of the first sample of type ``kind`` in ``nav``."""
    return next(s.stamp for s in nav if type(s).__name__ == kind)


def run(
    duration_s: float,
    imu_hz: float,
    dvl_hz: float,
    dvl_offset_s: float,
    depth_hz: float,
    depth_offset_s: float,
    reckoner: str | None = None,
) -> dict:
    rig = noise_free_rig(default_rig())
    traj = make_trajectory("pier", make_scene("pier"), duration_s)
    rng = np.random.default_rng(0)
    nav = (
        simulate_imu(traj, rig, rng, SensorClock(imu_hz))
        + simulate_dvl(traj, rig, rng, SensorClock(dvl_hz, offset_s=dvl_offset_s))
        + simulate_depth(traj, rig, rng, SensorClock(depth_hz, offset_s=depth_offset_s))
    )
    nav.sort(key=lambda s: s.stamp)
    dr = _reckoner_class(reckoner)(rig, NavConfig(icp=False, loop_closures=False), {})
    add = {"ImuSample": dr.add_imu, "DvlSample": dr.add_dvl, "DepthSample": dr.add_depth}
    for s in nav:
        add[type(s).__name__](s)
    t, T = dr.history()
    # from the first DVL and depth fixes on: before them the position is not yet defined
    # (the first depth sample sets z, the first DVL sample the velocity)
    t0 = max(nav_first(nav, "DvlSample"), nav_first(nav, "DepthSample")) + rig.nav_time_offset_s
    keep = t >= t0
    t, T = t[keep], T[keep]
    T_true = traj.pose(t)
    d_dr = float(np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1).sum())
    d_true = float(np.linalg.norm(np.diff(T_true[:, :3, 3], axis=0), axis=1).sum())
    yaw = lambda R: math.atan2(R[1, 0], R[0, 0])  # noqa: E731
    dyaw_true = yaw(T_true[-1, :3, :3]) - yaw(T_true[0, :3, :3])
    dyaw_dr = yaw(T[-1, :3, :3]) - yaw(T[0, :3, :3])
    err = (dyaw_dr - dyaw_true + math.pi) % (2 * math.pi) - math.pi
    return {
        "duration_s": duration_s,
        "imu_hz": imu_hz,
        "dvl_hz": dvl_hz,
        "dvl_offset_s": dvl_offset_s,
        "depth_hz": depth_hz,
        "depth_offset_s": depth_offset_s,
        "true_distance_m": d_true,
        "dr_distance_m": d_dr,
        "distance_ratio": d_dr / d_true,
        "heading_error_deg": math.degrees(err),
        "reckoner": reckoner or "mapper.odometry.dead_reckoning",
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0, help="dive length (s)")
    ap.add_argument("--imu-hz", type=float, default=200.0)
    ap.add_argument("--dvl-hz", type=float, default=5.0)
    ap.add_argument("--dvl-offset", type=float, default=0.0025, help="first DVL sample (s)")
    ap.add_argument("--depth-hz", type=float, default=4.0)
    ap.add_argument("--depth-offset", type=float, default=0.0011, help="first depth sample (s)")
    ap.add_argument("--reckoner", help="load DeadReckoner from this file instead")
    ap.add_argument("--json", help="also write the result here")
    a = ap.parse_args(argv)
    r = run(a.duration, a.imu_hz, a.dvl_hz, a.dvl_offset, a.depth_hz, a.depth_offset, a.reckoner)
    r["machine"] = machine()
    r["reference_kernel_ms"] = r["machine"]["reference_kernel_ms"]
    text = json.dumps(r, indent=2)
    print(text)
    if a.json:
        Path(a.json).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
