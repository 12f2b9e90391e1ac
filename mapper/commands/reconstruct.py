"""``mapper reconstruct``: a dive log in; clouds, mesh, map, trajectory and report out."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "reconstruct",
        help="reconstruct a dive log (ROS bag) into a map, mesh, trajectory and report",
        description="Run a recorded or simulated dive through fusion, the pose graph and the "
        "voxel map, and write clouds/, cloud.ply, mesh.ply, the map file, trajectory.tum and "
        "report.md (with PNG figures) into --out.",
    )
    p.add_argument("log", help="dive log (.bag)")
    p.add_argument("--out", required=True, help="output folder (created if missing)")
    p.add_argument("--rig", default=None, help="rig TOML (default: built-in BlueROV2 Heavy)")
    p.add_argument("--config", default=None, help="pipeline TOML with [fusion] [navigation] [map]")
    p.add_argument("--no-frame-clouds", action="store_true", help="skip the per-frame PLY files")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    from mapper.view.options import add_view_options

    add_view_options(p)
    p.set_defaults(func=run)
    return p


def print_summary(result) -> None:
    m = result.metrics
    print(f"frames        {result.frames}  ({result.dive_s:.1f} s of dive)")
    print(f"points        {result.points}")
    print(
        f"voxels        {result.voxels.get('occupied', '?')} occupied / {result.voxels.get('voxels', '?')} known"
    )
    if "mae_cm" in m:
        print(
            f"MAE / RMSE    {m['mae_cm']:.2f} cm / {m['rmse_cm']:.2f} cm against the true surface"
        )
    if "ate_rmse_m" in m:
        dr = m.get("ate_dead_reckoning_m", float("nan"))
        print(f"ATE RMSE      {m['ate_rmse_m']:.3f} m (dead reckoning {dr:.3f} m)")
    print(
        f"throughput    {result.frames / result.wall_s:.1f} frames/s, {result.realtime_factor:.1f}x real time"
    )
    print(f"report        {result.report}")


def run(args: argparse.Namespace) -> int:
    from mapper.pipeline import PipelineConfig
    from mapper.reconstruct import reconstruct
    from mapper.rig import load_rig
    from mapper.view.options import view_from_args

    rig = load_rig(args.rig) if args.rig else None
    config = PipelineConfig.from_toml(args.config) if args.config else None
    view = view_from_args(args, rig or load_rig(None), name="mapper reconstruct")
    try:
        result = reconstruct(
            args.log,
            args.out,
            rig=rig,
            config=config,
            progress=not args.quiet,
            write_frame_clouds=not args.no_frame_clouds,
            observer=view,
        )
    finally:
        if view is not None:
            view.close()
    print_summary(result)
    return 0
