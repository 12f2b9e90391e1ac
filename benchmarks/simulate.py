"""Simulator speed: a 60 s dive at 5 Hz with both sonars (512 beams x 500 range bins, the
field preset), navigation sensors, ground truth, written to a ROS 1 bag.

``wall_s`` is end to end: building the dive (scene, trajectory, IMU/DVL/depth/ground
truth), rendering every ping of both sonars (in ``--workers`` processes, default 2), and
writing the bag (PNG pings) to a temporary file. The breakdown separates the simulation
from the bag writing, ``--no-bag`` measures the simulation alone, and
``render_cpu_ms_per_pair_1proc`` is the CPU time of one pair in one process, which does
not depend on the machine's load.

    python benchmarks/simulate.py --json benchmarks/results/simulate.json
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import RESULTS, write_results  # noqa: E402

from mapper.sim.dive import DIVES, simulate_dive  # noqa: E402
from mapper.sim.record import dive_events, write_dive  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", default=str(RESULTS / "simulate.json"), help="output JSON")
    ap.add_argument("--scene", default="pier", choices=sorted(DIVES))
    ap.add_argument("--duration", type=float, default=60.0, help="dive length (s)")
    ap.add_argument("--preset", default="field", choices=["tank", "field"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-bag", action="store_true", help="simulate only, write no bag")
    ap.add_argument(
        "--workers", type=int, default=min(2, os.cpu_count() or 1), help="rendering processes"
    )
    args = ap.parse_args(argv)

    load_before = os.getloadavg()
    cpu0, t0 = time.process_time(), time.perf_counter()
    dive = simulate_dive(args.scene, duration_s=args.duration, preset=args.preset, seed=args.seed)
    nav_s = time.perf_counter() - t0
    timings: dict = {}
    bag_mb = None
    with tempfile.TemporaryDirectory() as tmp:
        if args.no_bag:
            t1 = time.perf_counter()
            n_events = sum(1 for _ in dive_events(dive, timings=timings, workers=args.workers))
            timings["total_s"] = time.perf_counter() - t1
        else:
            path = Path(tmp) / "dive.bag"
            counts = write_dive(dive, path, timings=timings, workers=args.workers)
            n_events = sum(counts.values())
            bag_mb = path.stat().st_size / 1e6
    wall = time.perf_counter() - t0
    cpu = time.process_time() - cpu0
    # CPU cost of one pair in this process (load-independent): render a few frames here.
    c1 = time.process_time()
    probe = range(0, dive.n_frames, max(1, dive.n_frames // 10))
    for k in probe:
        dive.frame(k, truth=False)
    render_cpu = (time.process_time() - c1) / len(probe)
    frames = dive.n_frames
    render_s = timings["render_s"]
    write_s = timings["total_s"] - render_s
    h = dive.rig.horizontal
    payload = {
        "dive_duration_s": dive.spec.duration_s,
        "wall_s": round(wall, 2),
        "frames": frames,
        "bag_written": not args.no_bag,
        "workers": args.workers,
        "scene": args.scene,
        "preset": args.preset,
        "beams": h.n_beams,
        "range_bins": h.n_ranges,
        "sonar_rate_hz": dive.spec.sonar_rate_hz,
        "nav_and_setup_s": round(nav_s, 2),
        "render_wait_s": round(render_s, 2),
        "render_wait_ms_per_frame": round(1e3 * render_s / frames, 1),
        "render_cpu_ms_per_pair_1proc": round(1e3 * render_cpu, 1),
        "bag_write_s": round(write_s, 2),
        "bag_write_ms_per_frame": round(1e3 * write_s / frames, 1),
        "total_ms_per_frame": round(1e3 * wall / frames, 1),
        "cpu_s_main_process": round(cpu, 2),
        "messages": n_events,
        "bag_mb": None if bag_mb is None else round(bag_mb, 1),
        "realtime_factor": round(dive.spec.duration_s / wall, 2),
        "load_avg_1min_before": round(load_before[0], 2),
        "load_avg_1min_after": round(os.getloadavg()[0], 2),
        "target_wall_s": 60.0,
        "target_met": wall <= 60.0,
    }
    rows = [
        ["dive", f"{args.scene}, {dive.spec.duration_s:g} s, {frames} pairs"],
        ["image", f"{h.n_beams} beams x {h.n_ranges} bins, both sonars"],
        ["wall_s (incl. bag)" if not args.no_bag else "wall_s (no bag)", payload["wall_s"]],
        ["setup + navigation s", payload["nav_and_setup_s"]],
        ["rendering processes", args.workers],
        ["waiting for renders, ms / pair", payload["render_wait_ms_per_frame"]],
        ["render CPU ms / pair (1 process)", payload["render_cpu_ms_per_pair_1proc"]],
        ["bag write ms / pair", payload["bag_write_ms_per_frame"]],
        ["CPU s of the main process", payload["cpu_s_main_process"]],
        ["bag MB", payload["bag_mb"]],
        ["load avg before / after", f"{load_before[0]:.2f} / {os.getloadavg()[0]:.2f}"],
        ["target wall_s <= 60", "met" if payload["target_met"] else "NOT met"],
    ]
    md = write_results(args.json, payload, rows, ["quantity", "value"], "Simulator speed")
    print(f"wrote {args.json} and {md}")
    for k, v in payload.items():
        print(f"  {k}: {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
