"""``mapper view``: replay a dive log into the live view (Foxglove / Lichtblick) or MCAP."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "view",
        help="replay a dive log into the live view (Foxglove WebSocket) and/or an MCAP file",
        description="Run a dive log through the pipeline with its live map and stream the map, "
        "each frame's fused cloud, the trajectories, keyframes and loop closures and both sonar "
        "images to Foxglove or Lichtblick (open a Foxglove WebSocket connection to the printed "
        "address and load docs/foxglove/mapper_layout.json). Writes no map files: use "
        "`mapper reconstruct` for those (it takes --view too).",
    )
    p.add_argument("log", help="dive log (.bag, or a ROS 2 bag)")
    p.add_argument("--rig", default=None, help="rig TOML (default: the log's recorded rig)")
    p.add_argument("--config", default=None, help="pipeline TOML with [fusion] [navigation] [map]")
    p.add_argument(
        "--speed",
        type=float,
        default=1.0,
        help="replay speed factor; 0 = as fast as possible (default %(default)s)",
    )
    p.add_argument(
        "--linger",
        type=float,
        default=None,
        help="seconds to keep serving after the log ends (default: until Ctrl-C with --view, "
        "none with only --mcap); without --view and --mcap the view listens on 8765",
    )
    from mapper.view.options import add_view_options

    add_view_options(p)
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    import threading

    from mapper.rig import load_rig
    from mapper.view import ViewError
    from mapper.view.options import view_from_args
    from mapper.view.replay import replay_into

    if args.speed < 0:
        raise ViewError(f"--speed: must be >= 0, got {args.speed}")
    config = None
    if args.config:
        from mapper.pipeline import PipelineConfig

        config = PipelineConfig.from_toml(args.config)
    if args.view is None and args.mcap is None:
        args.view = "8765"  # the Foxglove app's default port
    rig = load_rig(args.rig) if args.rig else None
    view = view_from_args(args, rig or load_rig(None), name="mapper view")
    stop = threading.Event()
    try:
        pipeline = replay_into(view, args.log, rig, config, args.speed, stop)
        print(
            f"mapper view: {pipeline.frames_integrated} frames replayed; {_dropped(view)}",
            flush=True,
        )
        linger = args.linger
        if linger is None:
            linger = float("inf") if view.sinks.port is not None else 0.0
        if linger > 0:
            print("mapper view: still serving; Ctrl-C to stop", flush=True)
            stop.wait(None if linger == float("inf") else linger)
    except KeyboardInterrupt:
        stop.set()
    finally:
        view.close()
    if args.mcap:
        print(f"mapper view: recorded {args.mcap}", flush=True)
    return 0


def _dropped(view) -> str:
    d = view.stats()["dropped"]
    if not d:
        return "no view message dropped"
    return "dropped (slow viewer): " + ", ".join(f"{k} {v}" for k, v in sorted(d.items()))
