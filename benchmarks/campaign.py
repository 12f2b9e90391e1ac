"""A survey campaign end to end: 8 simulated dives of the pier site through ``mapper batch``
on 1 and on 2 Dask workers, then ``mapper merge`` into one site map.

Measured:
  * batch wall time on 1 and 2 workers of a ``LocalCluster`` (one core per dive), the median
    of ``--repeats`` runs each (1 and 2 workers in turn), and the speed-up, the ratio of the
    medians (target >= 1.8x), beside each repeat's own ratio;
  * the merged map's MAE against the true surfaces, in the site frame after one common gauge
    (the level transform that best fits all dives' site trajectories onto the truth: the site
    frame is only known to the fixes' metre), against the best single dive's MAE measured
    two ways: from its own report (aligned by its true first pose) and with the same gauge
    fitted to its own trajectory; the target (<= 1.2x) uses the smaller of the two;
  * inter-dive alignment: per dive the RMS position and heading error of its frames in the
    gauged site frame (max over dives; target <= 10 cm, <= 1 deg), beside the same for the
    dives placed by their fixes alone;
  * the merge's peak resident memory (its own process, and its carving worker), and how much
    of it grows with the number of dives.

Projection to 64 workers. Model: a campaign's wall time on n workers is
``T(n) = F + LPT_n(t_i + o)``: a fixed part F (cluster start, hashing the logs, the
client's bookkeeping: the 1-worker wall time minus the sum of the tasks' times, less N o),
plus the longest-processing-time-first schedule of the measured task times t_i, each with a
per-task scheduling overhead o (Dask's round trip per task, measured on the 2-worker run
as its wall time minus F minus its LPT makespan, divided by the tasks, at least 0). A
campaign of 8 dives cannot use 64 workers, so the projection is for a campaign of 512 dives
whose task times are the measured ones repeated (``projected_speedup_64_workers``), with
the 8-dive figure beside it. It assumes the logs are on storage that 64 workers can read
at once and tasks as independent as here.
"""

from __future__ import annotations

import argparse
import heapq
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import RESULTS, write_results  # noqa: E402


def lpt_makespan(times: list[float], workers: int) -> float:
    """Longest-processing-time-first schedule's makespan of ``times`` on ``workers``."""
    loads = [0.0] * workers
    heapq.heapify(loads)
    for t in sorted(times, reverse=True):
        heapq.heappush(loads, heapq.heappop(loads) + t)
    return max(loads)


def _truth(log: Path):
    from mapper.eval.trajectory import poses_from_samples
    from mapper.logs import DiveLog

    with DiveLog.open(log) as lg:
        return poses_from_samples(lg.ground_truth())


def _cloud(path: Path) -> np.ndarray:
    from mapper._open3d import o3d

    return np.asarray(o3d.io.read_point_cloud(str(path)).points)


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--json", default=str(RESULTS / "campaign.json"))
    ap.add_argument("--dives", type=int, default=8)
    ap.add_argument("--duration", type=float, default=120.0, help="longest dive (s); others 0.5-1x")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--work", default=None, help="scratch folder (default: a temporary one)")
    ap.add_argument(
        "--repeats", type=int, default=3, help="batch runs per worker count (median; default 3)"
    )
    args = ap.parse_args()

    from mapper.campaign.batch import run_batch
    from mapper.campaign.dives import find_dives
    from mapper.eval.site import fit_gauge, merged_surface_error, site_alignment
    from mapper.eval.surface import surface_metrics
    from mapper.eval.trajectory import poses_at, read_tum
    from mapper.logs import DiveLog
    from mapper.sim.campaign import plan_campaign, write_campaign
    from mapper.sim.scene_record import scene_record
    from mapper.sim.scenes import Scene

    cache = RESULTS / "cache" / f"campaign_pier_{args.dives}x{int(args.duration)}s_seed{args.seed}"
    if not (cache / "campaign.json").exists():
        print(f"simulating {args.dives} dives into {cache} ...", flush=True)
        plan = plan_campaign(args.dives, "pier", args.duration, args.seed)
        write_campaign(plan, cache, overwrite=True, progress=True, workers=2)
    record = json.loads((cache / "campaign.json").read_text())
    logs = [cache / d["log"] for d in record["dives"]]
    names = [d["name"] for d in record["dives"]]
    work = (
        Path(args.work)
        if args.work
        else Path(os.environ.get("TMPDIR", "/tmp")) / "mapper_campaign_bench"
    )
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)

    load_before = os.getloadavg()[0]
    runs = {}
    walls: dict[int, list[float]] = {1: [], 2: []}
    tasks: dict[int, list[tuple[list[float], list[float]]]] = {1: [], 2: []}
    for rep in range(args.repeats):
        for n in (1, 2):
            out = work / f"batch_{n}"
            shutil.rmtree(out, ignore_errors=True)
            t0 = time.perf_counter()
            summary = run_batch(logs, out, workers=n, progress=True, write_frame_clouds=False)
            wall = time.perf_counter() - t0
            failed = [d.name for d in summary.dives if d.status != "done"]
            if failed:
                raise SystemExit(f"batch on {n} workers: {failed} did not finish")
            walls[n].append(wall)
            tasks[n].append(([d.wall_s for d in summary.dives], [d.cpu_s for d in summary.dives]))
            print(f"batch on {n} worker(s), run {rep + 1}: {wall:.1f} s", flush=True)
    for n in (1, 2):
        mid = int(np.argsort(walls[n])[len(walls[n]) // 2])  # the median run's tasks
        runs[n] = {
            "wall_s": float(np.median(walls[n])),
            "task_s": tasks[n][mid][0],
            "task_cpu_s": tasks[n][mid][1],
            "out": work / f"batch_{n}",
        }
    speedups = [a / b for a, b in zip(walls[1], walls[2], strict=True)]
    speedup = runs[1]["wall_s"] / runs[2]["wall_s"]

    # Merge in its own process, so that its peak memory is its own.
    site = work / "site"
    t0 = time.perf_counter()
    subprocess.run(
        [sys.executable, "-c", "import sys; from mapper.cli import main; sys.exit(main())",
         "merge", str(runs[2]["out"]), "--out", str(site), "--force"],
        check=True,
    )  # fmt: skip
    merge_wall = time.perf_counter() - t0
    summary_site = json.loads((site / "site.json").read_text())

    truths = {n: _truth(log) for n, log in zip(names, logs, strict=True)}
    with DiveLog.open(logs[0]) as lg:
        scene = Scene.from_dict(scene_record(lg))
    trajs = [read_tum(site / "trajectories" / f"{n}.tum") for n in names]
    G, after = site_alignment(names, trajs, [truths[n] for n in names])
    merged = merged_surface_error(
        [_cloud(site / "clouds" / f"{n}.ply") for n in names], G, scene.sdf
    )
    dives, _ = find_dives([runs[2]["out"]])
    fix_only = []
    for dv, d in zip(dives, summary_site["dives"], strict=True):
        stamps, poses = dv.trajectory()
        fix_only.append((stamps, np.array(d["T_site_dive_fix"]) @ poses))
    _, before = site_alignment(names, fix_only, [truths[n] for n in names])
    manifest = json.loads((runs[2]["out"] / "manifest.json").read_text())["dives"]
    singles = {}
    for dv in dives:
        stamps, poses = dv.trajectory()
        Gd = fit_gauge([poses], [poses_at(stamps, *truths[dv.name])])
        pts = _cloud(dv.folder / "cloud.ply")
        singles[dv.name] = {
            "report_mae_cm": manifest[dv.name]["mae_cm"],
            "gauged_mae_cm": surface_metrics(pts @ Gd[:3, :3].T + Gd[:3, 3], scene.sdf)["mae_cm"],
            "ate_m": manifest[dv.name]["ate_m"],
        }
    best_single = min(min(v["report_mae_cm"], v["gauged_mae_cm"]) for v in singles.values())

    # Projection (see the module docstring).
    t1, t2 = runs[1], runs[2]
    n_tasks = len(t1["task_s"])
    busy1 = sum(t1["task_s"])
    overhead1 = max(t1["wall_s"] - busy1, 0.0)
    o = max((t2["wall_s"] - overhead1 - lpt_makespan(t2["task_s"], 2)) / n_tasks, 0.0)
    F = max(overhead1 - n_tasks * o, 0.0)

    def project(times: list[float], n: int) -> float:
        return F + lpt_makespan([t + o for t in times], n)

    big = list(t1["task_s"]) * (512 // n_tasks)
    proj64 = project(big, 1) / project(big, 64)
    proj64_small = project(t1["task_s"], 1) / project(t1["task_s"], 64)
    peak = max(summary_site["peak_rss_mb"], summary_site["peak_rss_children_mb"])
    payload = {
        "dives": n_tasks,
        "dive_s": [d["spec"]["duration_s"] for d in record["dives"]],
        "wall_1_worker_s": t1["wall_s"],
        "wall_2_workers_s": t2["wall_s"],
        "speedup_2_workers": speedup,
        "walls_1_worker_s": walls[1],
        "walls_2_workers_s": walls[2],
        "speedups_per_repeat": speedups,
        "task_s_1_worker": t1["task_s"],
        "task_s_2_workers": t2["task_s"],
        "task_cpu_s_1_worker": t1["task_cpu_s"],
        "task_cpu_s_2_workers": t2["task_cpu_s"],
        "model": {"fixed_s": F, "per_task_overhead_s": o},
        "projected_speedup_64_workers": proj64,
        "projected_speedup_64_workers_8_dives": proj64_small,
        "merge_wall_s": merge_wall,
        "merge_stage_s": summary_site["stage_s"],
        "merged_mae_cm": merged["mae_cm"],
        "best_single_mae_cm": best_single,
        "merged_to_best_single": merged["mae_cm"] / best_single,
        "single_dives": singles,
        "alignment_err_m": max(a.rms_m for a in after),
        "alignment_err_deg": max(a.heading_rms_deg for a in after),
        "alignment_per_dive": [a.__dict__ for a in after],
        "fix_only_alignment_err_m": max(a.rms_m for a in before),
        "fix_only_alignment_err_deg": max(a.heading_rms_deg for a in before),
        "dive_pairs_aligned": sum(p["accepted"] for p in summary_site["dive_pairs"]),
        "dive_pairs": len(summary_site["dive_pairs"]),
        "segment_registrations_used": sum(
            s["accepted"] for s in summary_site["segment_registrations"]
        ),
        "segment_registrations": len(summary_site["segment_registrations"]),
        "peak_rss_mb": peak,
        "merge_process_rss_mb": summary_site["peak_rss_mb"],
        "merge_worker_rss_mb": summary_site["peak_rss_children_mb"],
        "submap_mb": summary_site["submap_mb"],
        "load_avg_before": load_before,
        "load_avg_after": os.getloadavg()[0],
    }
    rows = [
        ["batch wall, 1 / 2 workers (median)", f"{t1['wall_s']:.1f} / {t2['wall_s']:.1f} s", ""],
        ["speed-up on 2 workers (ratio of medians; per run)",
         f"{speedup:.2f}x; " + ", ".join(f"{x:.2f}" for x in speedups), ">= 1.8x"],
        ["projected speed-up, 64 workers (512 dives / 8 dives)", f"{proj64:.1f}x / {proj64_small:.1f}x", ""],
        ["merged map MAE", f"{merged['mae_cm']:.2f} cm", ""],
        ["best single dive MAE", f"{best_single:.2f} cm", ""],
        ["merged / best single", f"{merged['mae_cm'] / best_single:.2f}", "<= 1.2"],
        ["inter-dive alignment (max per-dive RMS)", f"{payload['alignment_err_m'] * 100:.1f} cm, "
         f"{payload['alignment_err_deg']:.2f} deg", "<= 10 cm, <= 1 deg"],
        ["same, dives placed by their fixes alone", f"{payload['fix_only_alignment_err_m'] * 100:.1f} cm, "
         f"{payload['fix_only_alignment_err_deg']:.2f} deg", ""],
        ["merge wall", f"{merge_wall:.1f} s", ""],
        ["merge peak RSS (process / carving worker)", f"{summary_site['peak_rss_mb']:.0f} / "
         f"{summary_site['peak_rss_children_mb']:.0f} MB", ""],
        ["registration submaps (grow with dives)", f"{summary_site['submap_mb']:.1f} MB", ""],
    ]  # fmt: skip
    write_results(
        args.json,
        payload,
        rows,
        ["figure", "value", "target"],
        f"Survey campaign: {n_tasks} pier dives, batch and merge",
        notes=[
            f"Dives of {min(payload['dive_s']):.0f}-{max(payload['dive_s']):.0f} s. Projection "
            f"model: T(n) = F + LPT_n(t_i + o), F = {F:.1f} s, o = {o:.2f} s per task.",
        ],
    )
    for row in rows:
        print(" | ".join(row))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
