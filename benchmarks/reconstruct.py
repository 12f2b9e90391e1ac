"""End-to-end throughput: a simulated 10-minute pier dive (5 Hz, both sonars) through
``mapper reconstruct``. Writes ``{"dive_s", "wall_s", "realtime_factor", "stage_ms",
"metrics"}`` (``metrics`` holds the map's MAE at the optimised poses, ``mae_cm``, and of the
same clouds at their true poses, ``true_pose_mae_cm``, and their ratio), medians of
``--repeats`` reconstructions of the same log (each run in ``runs``), plus the CPU time of this process and of its children (the fusion processes and the rebuild worker)
and the load average before and after, since a shared machine slows the wall time.

With ``--view [HOST:]PORT`` and/or ``--mcap FILE`` the dive is reconstructed a second time
with the live view attached (``mapper reconstruct --view/--mcap``) and a third time without
it (so that both compared runs follow a first, cold one), and the JSON gets a ``view``
table: both wall times, ``view_overhead_fraction`` (with / without - 1), the time the
pipeline's thread spent in the view per frame, the view's publishing thread's CPU time per
frame, the sum as a fraction of the 200 ms frame time at 5 Hz, and the view's published
and dropped messages per stream.

The simulated log is cached under ``benchmarks/results/cache/`` (simulation is not part of the
measured time; it has its own benchmark, ``benchmarks/simulate.py``).
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import RESULTS, write_results  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--json", default=str(RESULTS / "reconstruct.json"))
    ap.add_argument("--duration", type=float, default=600.0, help="dive length (s)")
    ap.add_argument("--scene", default="pier")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--processes", type=int, default=None, help="cores to use (default: up to 2)")
    ap.add_argument(
        "--repeats", type=int, default=3, help="reconstructions to take the medians of (default 3)"
    )
    ap.add_argument(
        "--ping-format",
        choices=("jpeg", "png"),
        default="jpeg",
        help="how the simulated log records pings (default jpeg, as the public driver)",
    )
    ap.add_argument("--view", default=None, help="also measure with the live view on [HOST:]PORT")
    ap.add_argument("--mcap", default=None, help="also measure with the view recorded to FILE")
    args = ap.parse_args()

    from mapper.reconstruct import reconstruct
    from mapper.sim.dive import simulate_dive
    from mapper.sim.record import write_dive

    cache = RESULTS / "cache"
    cache.mkdir(parents=True, exist_ok=True)
    bag = cache / f"{args.scene}_{int(args.duration)}s_seed{args.seed}_{args.ping_format}.bag"
    if not bag.exists():
        print(f"simulating {args.duration:.0f} s {args.scene} dive into {bag} ...", flush=True)
        dive = simulate_dive(args.scene, duration_s=args.duration, seed=args.seed)
        write_dive(
            dive, bag, overwrite=True, progress=True, workers=2, ping_format=args.ping_format
        )

    def cpu_s(who: int) -> float:
        r = resource.getrusage(who)
        return r.ru_utime + r.ru_stime

    load_before = os.getloadavg()[0]
    runs = []
    for _ in range(max(1, args.repeats)):
        cpu0 = cpu_s(resource.RUSAGE_SELF), cpu_s(resource.RUSAGE_CHILDREN)
        with tempfile.TemporaryDirectory() as tmp:
            result = reconstruct(
                bag, tmp, progress=True, write_frame_clouds=True, processes=args.processes
            )
        runs.append(
            {
                "wall_s": result.wall_s,
                "main_s": cpu_s(resource.RUSAGE_SELF) - cpu0[0],
                "children_s": cpu_s(resource.RUSAGE_CHILDREN) - cpu0[1],
                "stage_ms": result.stage_ms,
            }
        )
    med = statistics.median
    wall = med(r["wall_s"] for r in runs)
    cpu = {k: med(r[k] for r in runs) for k in ("main_s", "children_s")}
    stage_ms = {k: med(r["stage_ms"][k] for r in runs) for k in result.stage_ms}
    view_table = measure_view(args, bag, result) if (args.view or args.mcap) else None
    load_after = os.getloadavg()[0]
    payload = {
        "scene": args.scene,
        "ping_format": args.ping_format,
        "frames": result.frames,
        "points": result.points,
        "dive_s": result.dive_s,
        "wall_s": wall,
        "realtime_factor": result.dive_s / wall,
        "stage_ms": stage_ms,
        "metrics": result.metrics,
        "cpu": cpu,
        "runs": runs,
        "load_avg_1min": {"before": load_before, "after": load_after},
    }
    if view_table is not None:
        payload["view"] = view_table
    rows = [
        ["dive (s)", f"{result.dive_s:.1f}"],
        ["wall (s), median", f"{wall:.1f}"],
        ["wall (s), each run", ", ".join(f"{r['wall_s']:.1f}" for r in runs)],
        ["real-time factor (target >= 20)", f"{result.dive_s / wall:.2f}"],
        ["frames", result.frames],
        ["CPU, main process (s)", f"{cpu['main_s']:.1f}"],
        ["CPU, fusion and rebuild processes (s)", f"{cpu['children_s']:.1f}"],
        ["1-min load before / after", f"{load_before:.1f} / {load_after:.1f}"],
    ]
    m = result.metrics
    if "true_pose_mae_cm" in m:
        rows += [
            ["map MAE, optimised poses (cm)", f"{m['mae_cm']:.2f}"],
            ["map MAE, same clouds at true poses (cm)", f"{m['true_pose_mae_cm']:.2f}"],
            ["map MAE ratio (target <= 1.5)", f"{m['map_mae_ratio']:.2f}"],
            [
                "ATE graph / dead reckoning (m)",
                f"{m['ate_rmse_m']:.3f} / {m.get('ate_dead_reckoning_m', float('nan')):.3f}",
            ],
        ]
    rows += [[f"stage {k} (median ms)", f"{v:.2f}"] for k, v in stage_ms.items()]
    if view_table is not None:
        rows += [
            ["wall with the view (s)", f"{view_table['wall_with_s']:.1f}"],
            ["view overhead (wall, fraction)", f"{view_table['view_overhead_fraction']:+.3f}"],
            ["wall without the view, after it (s)", f"{view_table['wall_without_s']:.1f}"],
            [
                "view time on the pipeline thread (ms/frame, of 200)",
                f"{view_table['view_pipeline_ms_per_frame']:.2f}",
            ],
            [
                "view publishing thread CPU (ms/frame)",
                f"{view_table['view_publisher_cpu_ms_per_frame']:.2f}",
            ],
            ["view messages dropped", str(sum(view_table["dropped"].values()))],
        ]
    md = write_results(
        args.json,
        payload,
        rows,
        ["quantity", "value"],
        f"Reconstruction throughput: {args.scene} dive",
        notes=[
            (
                f"Medians of {len(runs)} reconstructions of the same log (the stages: of each "
                "run's medians). Wall time from opening the log to the last artefact written "
                "(the accuracy figures and the report come after it). Work split (same frames, same order "
                "as one process): the sonar images are decoded and fused in one child process "
                "per core, taking turns (fusion_ms is measured there, per pair and worker; "
                "they start while the main process reads and checks the navigation), while "
                "the main process runs navigation and the pose graph; the map waits for the end of the dive (map_ms and "
                "replace_ms are only the bookkeeping) and finish_ms, the final optimisation "
                "plus the map built once from every frame at its final pose, is shared with "
                "one worker process."
            )
            if args.processes != 1
            else (
                "One process (--processes 1): fusion one frame ahead on a thread; the map is "
                "built in finish_ms, from every frame at its final pose."
            )
        ],
    )
    print(md.read_text())
    return 0


def measure_view(args, bag: Path, first) -> dict:
    """The same dive with the live view attached, then without; the view's overhead."""
    from mapper.reconstruct import reconstruct
    from mapper.rig import load_rig
    from mapper.view import open_view

    def once(observer):
        with tempfile.TemporaryDirectory() as tmp:
            return reconstruct(
                bag,
                tmp,
                progress=True,
                write_frame_clouds=True,
                processes=args.processes,
                observer=observer,
            )

    view = open_view(load_rig(None), args.view, args.mcap, name="benchmark")
    try:
        with_view = once(view)
    finally:
        view.close()
    without = once(None)
    stats = view.stats()
    frames = max(1, stats["frames"])
    pipeline_ms = 1e3 * stats["pipeline_s"] / frames
    publisher_ms = 1e3 * stats["publisher_cpu_s"] / frames
    return {
        "wall_first_s": first.wall_s,
        "wall_without_s": without.wall_s,
        "wall_with_s": with_view.wall_s,
        "view_overhead_fraction": with_view.wall_s / without.wall_s - 1.0,
        "view_pipeline_ms_per_frame": pipeline_ms,
        "view_publisher_cpu_ms_per_frame": publisher_ms,
        "view_fraction_of_frame_time_5hz": (pipeline_ms + publisher_ms) / 200.0,
        "published": stats["published"],
        "dropped": stats["dropped"],
        "failed": stats["failed"],
        "mcap_bytes": Path(args.mcap).stat().st_size if args.mcap else None,
    }


if __name__ == "__main__":
    sys.exit(main())
