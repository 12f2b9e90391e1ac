"""Offline reconstruction of a dive log: the ``mapper reconstruct`` job.

Reads a ROS bag, runs it through the one :class:`~mapper.pipeline.DivePipeline`, and writes
per-frame clouds, the merged cloud, the mesh, the voxel map, the trajectory (TUM) and a report
with figures into an output folder. Accuracy against ground truth is reported when the log
carries it (simulated dives record their scene and true poses).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from mapper.eval.trajectory import (
    count_false_closures,
    evaluate,
    loop_closure_errors,
    poses_at,
    poses_from_samples,
    write_tum,
)
from mapper.export.points import write_cloud
from mapper.library_threads import one_thread_each
from mapper.logs import DiveLog, LogError
from mapper.logs.preflight import navigation_problems
from mapper.observer import DiveObserver
from mapper.pipeline import (
    DivePipeline,
    FrameResult,
    FusedStream,
    PipelineConfig,
    PipelineError,
    log_pairs,
    merge_streams,
    prefetched,
    run,
)
from mapper.report import ReportData, write_report
from mapper.rig import Rig
from mapper.sim.scene_record import scene_record
from mapper.transforms import apply, planar_alignment
from mapper.voxel.rebuild_pool import close_pool, rebuild_pool

MAP_FILE = "map.vmap"


@dataclass
class ReconstructionResult:
    """Summary of one reconstruction; paths point into the output folder."""

    out_dir: Path
    frames: int
    points: int
    voxels: dict
    dive_s: float
    wall_s: float
    stage_ms: dict[str, float]
    metrics: dict[str, float] = field(default_factory=dict)
    report: Path | None = None

    @property
    def realtime_factor(self) -> float:
        return self.dive_s / self.wall_s if self.wall_s > 0 else float("inf")


@dataclass
class _PlacedClouds:
    """Every frame at its final pose: stamps (s), poses (F, 4, 4) ``T_map_body``, the merged
    map-frame cloud (m) and each frame's (stamp, body-frame points)."""

    stamps: np.ndarray
    poses: np.ndarray
    points: np.ndarray
    body_clouds: list[tuple[float, np.ndarray]]


def _write_clouds(pipeline: DivePipeline, out: Path, per_frame: bool) -> _PlacedClouds:
    """Place every frame's cloud at its final pose; write ``cloud.ply`` and (``per_frame``)
    ``clouds/frame_NNNNNN.ply``."""
    ids = sorted(pipeline.stamps)
    stamps = np.array([pipeline.stamps[i] for i in ids])
    poses = np.array([pipeline.frame_pose(i) for i in ids]).reshape(-1, 4, 4)
    clouds_dir = out / "clouds"
    clouds_dir.mkdir(exist_ok=True)
    merged, merged_intensity, body_clouds = [], [], []
    for k, fid in enumerate(ids):
        cloud = pipeline.clouds.get(fid)
        if cloud is None or not len(cloud.points):
            continue
        pts = apply(poses[k], cloud.points)
        merged.append(pts)
        body_clouds.append((stamps[k], cloud.points))
        merged_intensity.append(cloud.intensity)
        if per_frame:
            write_cloud(clouds_dir / f"frame_{fid:06d}.ply", pts, cloud.intensity)
    points = np.vstack(merged) if merged else np.zeros((0, 3))
    intensity = np.concatenate(merged_intensity) if merged_intensity else np.zeros(0)
    write_cloud(out / "cloud.ply", points, intensity)
    return _PlacedClouds(stamps, poses, points, body_clouds)


def _then(items, action):
    """Yield ``items``, then call ``action`` (on the thread that iterates)."""
    yield from items
    action()


def recorded_rig(log: DiveLog) -> Rig:
    """The log's rig with the range preset and sonar pitch that a simulated log records
    beside its scene; the log's own rig when it records none (real recordings: pass --rig)."""
    record = (scene_record(log) or {}).get("rig")
    if not record:
        return log.rig
    rig = log.rig
    if record.get("preset") in rig.presets:
        rig = rig.with_preset(record["preset"])
    if "pitch_deg" in record:
        rig = rig.with_pitch(math.radians(float(record["pitch_deg"])))
    return rig


def reconstruct(
    log_path: str | Path,
    out_dir: str | Path,
    rig: Rig | None = None,
    config: PipelineConfig | None = None,
    progress: bool = True,
    write_frame_clouds: bool = True,
    fusion_process: bool = True,
    processes: int | None = None,
    observer: DiveObserver | None = None,
) -> ReconstructionResult:
    """Reconstruct a dive log into ``out_dir``; see the module docstring for the artefacts.

    Offline, nobody reads the map while the dive is read, so the work is arranged for
    throughput on ``processes`` cores (default: up to two):
      * with ``fusion_process`` the sonar images are decoded and fused in ``processes``
        child processes (:class:`~mapper.pipeline.FusedStream`, each taking every
        ``processes``-th pair) while this one runs navigation and the pose graph, frame by
        frame in the same order;
      * the map waits for the end of the dive (``defer_map``, ``replace_budget_ms=0``):
        every frame is carved once, at its final pose, with the frames shared among
        ``rebuild_processes`` processes, instead of being carved live and then again when
        the graph moves it. Nothing here reads the map before ``pipeline.finish()``.

    ``observer`` (e.g. the live view) is told of the log, each frame and the end.

    The job's parallelism is its processes: each of them, this one for the call's length,
    runs its BLAS and OpenMP libraries on one thread (:mod:`mapper.library_threads`)."""
    with one_thread_each():
        return _reconstruct(
            log_path,
            out_dir,
            rig,
            config,
            progress,
            write_frame_clouds,
            fusion_process,
            processes,
            observer,
        )


def _reconstruct(
    log_path: str | Path,
    out_dir: str | Path,
    rig: Rig | None,
    config: PipelineConfig | None,
    progress: bool,
    write_frame_clouds: bool,
    fusion_process: bool,
    processes: int | None,
    observer: DiveObserver | None,
) -> ReconstructionResult:
    t_start = time.perf_counter()  # the user's wait: opening and checking the log count
    out = Path(out_dir)
    n_proc = min(2, os.cpu_count() or 1) if processes is None else max(1, int(processes))
    # Child processes take seconds to import what they run: spawned first, they do it while
    # this process opens and verifies the log. The backlog (2048 pairs, 45 kB each) holds
    # what the workers fuse while this process reads and checks the navigation, so that they
    # never wait for it.
    fused = pool = None
    done = False

    def start_rebuild() -> None:
        nonlocal pool
        pool = rebuild_pool(n_proc)

    try:
        fused = FusedStream(workers=n_proc, depth=2048) if fusion_process and n_proc > 1 else None
        if fused is None:
            start_rebuild()
        log = DiveLog.open(log_path, rig)
        if rig is None:
            recorded = recorded_rig(log)
            if recorded is not log.rig:
                log = log.with_rig(recorded)
        rig = log.rig
        if observer is not None:
            observer.opened(log_path, log)
        config = dataclasses.replace(
            config or PipelineConfig(),
            replace_budget_ms=0.0,
            rebuild_processes=n_proc,
            defer_map=True,
        )
        if fused is not None:
            # With the map deferred this process runs only navigation and the pose graph
            # while the dive is read, so fusion may have every core. The workers fuse
            # while the navigation is read and checked below; they reuse this opening's
            # verification and ping index.
            fused.start(
                rig,
                config.fusion,
                functools.partial(log_pairs, str(log_path), rig, known=log.index()),
            )
        # Before any output: a log the navigation cannot start on would give no frame.
        problems = navigation_problems(log)
        if problems:
            log.close()
            raise LogError(problems[0])
        out.mkdir(parents=True, exist_ok=True)
        pipeline = DivePipeline(rig, config)
        bar = tqdm(
            total=log.n_pairs_estimate, unit="frame", desc="reconstruct", disable=not progress
        )
        n_points = 0

        def on_frame(result: FrameResult) -> None:
            nonlocal n_points
            n_points += result.n_points
            bar.update(1)
            bar.set_postfix(points=n_points, refresh=False)
            if observer is not None:
                observer.frame(result, pipeline)

        # The rebuild's workers start when the fusion workers have sent their last pair:
        # their imports (seconds) then take the core that fusion left, while this process
        # still places the frames fused ahead; spawned at the start, they slowed its start.
        pairs = log.pairs() if fused is None else _then(fused, start_rebuild)
        nav = log.nav()
        nav_dropped = sum(log.dropped.values())
        # Navigation samples are ~40 per frame: handed over in batches, not one by one.
        stream = prefetched(merge_streams(pairs, nav, rig.nav_time_offset_s), depth=8, batch=256)
        frames = run(pipeline, stream, on_frame)
        if fused is not None:
            fused.close()
        bar.close()
        if frames == 0:
            raise PipelineError(
                f"{log_path}: no frame was placed ({pipeline.frames_skipped} sonar pairs came "
                "before the first IMU sample, the rest found no partner); nothing to write to "
                f"{out}. `mapper inspect --check {log_path}` shows the topics and their times"
            )
        # The clouds need only the final poses: written while the frames are carved.
        placed = pipeline.finish(
            pool, alongside=lambda: _write_clouds(pipeline, out, write_frame_clouds)
        )
        if observer is not None:
            observer.finished(pipeline)
        done = True
    finally:
        if fused is not None:
            fused.close()
        if pool is not None:
            close_pool(pool, abandon=not done)
    stamps, poses, points, body_clouds = (
        placed.stamps,
        placed.poses,
        placed.points,
        placed.body_clouds,
    )
    artefacts = ["clouds/", "cloud.ply", "mesh.ply", MAP_FILE, "trajectory.tum"]
    notes: dict[str, str] = {}
    if pipeline.map.stats().get("occupied", 0) > 0:
        pipeline.map.export_mesh(out / "mesh.ply")
    else:
        artefacts.remove("mesh.ply")
        notes["mesh"] = "not written: no voxel is occupied (no sonar return was placed)"
    pipeline.map.save(out / MAP_FILE)
    write_tum(out / "trajectory.tum", stamps, poses)
    dr_stamps, dr_poses = pipeline.navigator.dead_reckoning()
    write_tum(out / "trajectory_dead_reckoning.tum", dr_stamps, dr_poses)
    wall = time.perf_counter() - t_start

    metrics: dict[str, float] = {}
    structure = None
    gt_samples = log.ground_truth()
    gt = poses_from_samples(gt_samples) if gt_samples else None
    aligned = (stamps, poses)
    aligned_dr = (dr_stamps, dr_poses)
    eval_points = points
    if gt is not None and len(stamps):
        # The map frame is level with depth from pressure, but its x, y and yaw start at the
        # vehicle's first pose: express it in the scene frame through the true first pose's
        # position and heading only, so that neither drift nor attitude error is aligned away.
        i_gt = int(np.argmin(np.abs(gt[0] - stamps[0])))
        T_align = planar_alignment(gt[1][i_gt], poses[0])
        aligned = (stamps, T_align @ poses)
        aligned_dr = (dr_stamps, T_align @ dr_poses)
        eval_points = apply(T_align, points)
        errors = evaluate(*aligned, *gt, align="none", max_dt=0.05)
        metrics["ate_rmse_m"] = errors.ate_rmse_m
        metrics["depth_rmse_m"] = errors.depth_rmse_m
        if len(dr_stamps):
            metrics["ate_dead_reckoning_m"] = evaluate(
                *aligned_dr, *gt, align="none", max_dt=0.05
            ).ate_rmse_m
        closures = pipeline.navigator.loop_log
        errs = loop_closure_errors(closures, lambda t: poses_at(t, *gt))
        metrics["loop_closures_accepted"] = float(len(closures))
        metrics["loop_closures_false"] = float(count_false_closures(errs))
        metrics["loop_closure_err_max_m"] = float(errs[:, 0].max(initial=0.0))
        metrics["loop_closure_err_max_deg"] = float(errs[:, 1].max(initial=0.0))
    scene_dict = scene_record(log)
    if scene_dict is not None:
        from mapper.eval.coverage import surface_seen_by_both
        from mapper.eval.surface import surface_metrics
        from mapper.sim.scenes import Scene

        scene = Scene.from_dict(scene_dict)
        structure = scene.structure_mesh()
        reference = None
        if gt is not None and len(stamps):
            ig = np.searchsorted(gt[0], stamps).clip(0, len(gt[0]) - 1)
            T_sonar = gt[1][ig[:: max(1, len(ig) // 200)]] @ rig.T_body_horizontal
            reference = surface_seen_by_both(
                scene.intersect,
                T_sonar,
                half_bearing=rig.vertical.vertical_aperture_rad / 2,
                half_elevation=rig.horizontal.vertical_aperture_rad / 2,
                max_range=rig.horizontal.range_m,
            )
        metrics.update(surface_metrics(eval_points, scene.sdf, reference, radius=0.05))
        if gt is not None and body_clouds:
            # The same clouds at their TRUE poses: what navigation costs the map.
            T_true = poses_at(np.array([t for t, _ in body_clouds]), *gt)
            at_truth = np.vstack(
                [apply(T, p) for T, (_, p) in zip(T_true, body_clouds, strict=True)]
            )
            m_true = surface_metrics(at_truth, scene.sdf, reference, radius=0.05)
            metrics["true_pose_mae_cm"] = m_true["mae_cm"]
            metrics["true_pose_completeness"] = m_true["completeness"]
            metrics["map_mae_ratio"] = metrics["mae_cm"] / m_true["mae_cm"]

    dive_s = float(log.duration)
    stage_ms = pipeline.stage_ms()
    result = ReconstructionResult(
        out_dir=out,
        frames=frames,
        points=len(points),
        voxels=pipeline.map.stats(),
        dive_s=dive_s,
        wall_s=wall,
        stage_ms=stage_ms,
        metrics=metrics,
    )
    result.report = write_report(
        ReportData(
            title=f"Dive {Path(log_path).name}",
            points=eval_points,
            trajectory=aligned,
            dead_reckoning=aligned_dr,
            ground_truth=gt,
            structure=structure,
            metrics=metrics,
            stage_ms=stage_ms,
            summary={
                "frames": str(frames),
                "points": str(len(points)),
                "dive duration": f"{dive_s:.1f} s",
                "wall time": f"{wall:.1f} s ({result.realtime_factor:.1f}x real time)",
                "nav samples dropped": f"{nav_dropped} (implausible values)",
                **navigation_summary(pipeline.navigator),
                **notes,
            },
            artefacts=artefacts,
        ),
        out,
    )
    return result


def navigation_summary(navigator) -> dict[str, str]:
    """Report lines a pilot reads to judge the navigation: keyframes, loop closures accepted
    and rejected (by reason), and the gyro heading bias the graph estimated."""
    s = navigator.stats
    why = {
        k.removeprefix("loop_rejected_"): v for k, v in s.items() if k.startswith("loop_rejected_")
    }
    reasons = ", ".join(f"{k} {v}" for k, v in sorted(why.items()))
    out = {
        "keyframes": str(int(s["keyframes"])),
        "loop closures": f"{int(s['loop_closures'])} accepted, {int(s['loop_rejected'])} rejected"
        + (f" ({reasons})" if reasons else ""),
    }
    b = navigator.heading_bias()
    if b is not None:
        out["gyro heading bias (estimated)"] = f"{math.degrees(b):+.4f} deg/s"
    return out
