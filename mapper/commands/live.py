"""``mapper live``: map from the vehicle's devices, served over gRPC as ``mapper serve``
does, with every received measurement recorded."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "live",
        help="map live from the vehicle's sonars, DVL, IMU and autopilot",
        description=(
            "Read the devices named in the rig file's [<sensor>.device] tables (two Oculus "
            "heads, a DVL, an IMU, the autopilot's depth over MAVLink), build the map and "
            "serve it over gRPC exactly as 'mapper serve' does. One status line per second: "
            "each device's state, message rate and last message age, then frames, map voxels "
            "and graph keyframes. A device that goes away is retried with back-off and shown "
            "degraded (gRPC health 'mapper.device.<name>'); the map keeps what it has. "
            "SIGTERM/SIGINT stop the devices, finish the map and save it."
        ),
    )
    p.add_argument("--rig", required=True, help="rig TOML with [<sensor>.device] tables")
    p.add_argument("--address", default="127.0.0.1:50051", help="host:port (default %(default)s)")
    p.add_argument(
        "--record",
        default=None,
        metavar="DIR",
        help="record every measurement the pipeline took into DIR/live_<UTC time>.bag "
        "(ROS 1, the rig's topics and types: 'mapper reconstruct' reads it)",
    )
    p.add_argument(
        "--map-dir", default="maps", help="snapshot and Save/Load folder (default %(default)s)"
    )
    p.add_argument(
        "--hold",
        type=float,
        default=0.3,
        help="seconds items wait for a silent device before they are put in time order "
        "(default %(default)s)",
    )
    p.add_argument(
        "--fusion-process",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="fuse each pair in a child process as soon as it is paired, while it waits for "
        "the navigation (default: yes)",
    )
    p.add_argument(
        "--preview",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="carve each fused pair into the map at once, at the pose navigation predicts "
        "for it, and move it if need be when its navigation has come (with "
        "--fusion-process; default: yes)",
    )
    p.add_argument(
        "--publish-interval",
        type=float,
        default=0.05,
        help="shortest time between published map versions, s: how soon a fused frame can "
        "be queried (default %(default)s)",
    )
    p.add_argument(
        "--duration",
        type=float,
        default=0.0,
        help="stop after this many seconds (default: run until SIGINT/SIGTERM)",
    )
    from mapper.view.options import add_view_options

    add_view_options(p)
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    import datetime
    import signal
    import threading
    import time
    from pathlib import Path

    from mapper.live.session import LiveSession, preview_summary
    from mapper.rig import load_rig
    from mapper.service.limits import ServiceError
    from mapper.service.server import MapperServer, ServerConfig

    if not args.duration >= 0:
        raise ServiceError(f"--duration: must be >= 0 s, got {args.duration}")
    rig = load_rig(args.rig)
    record = None
    if args.record:
        folder = Path(args.record)
        folder.mkdir(parents=True, exist_ok=True)
        now = datetime.datetime.now(datetime.UTC).strftime("%Y%m%dT%H%M%SZ")
        record = folder / f"live_{now}.bag"
    from mapper.view.options import view_from_args

    view = view_from_args(args, rig, name="mapper live")  # bad view options before any device
    if not 0 <= args.publish_interval <= 10:
        raise ServiceError(
            f"--publish-interval: must be within [0, 10] s, got {args.publish_interval}"
        )
    config = ServerConfig(
        address=args.address,
        map_dir=Path(args.map_dir),
        frame_clouds=view is not None,
        publish_interval=args.publish_interval,
    )
    try:
        server = MapperServer(rig, config)
    except BaseException:
        if view is not None:
            view.close()
        raise
    try:
        fusion = None
        if args.fusion_process:
            from mapper.pipeline import PipelineConfig

            fusion = PipelineConfig().fusion  # the server's pipeline runs the defaults
        session = LiveSession(
            rig, server, record=record, hold_s=args.hold, fusion=fusion, preview=args.preview
        )
    except BaseException:
        server.stop()
        if view is not None:
            view.close()
        raise
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    server.start()
    if view is not None:
        from mapper.view.serve_feed import attach_to_server

        attach_to_server(view, server, stop)
    session.start()
    print(f"mapper live: serving on {server.address}" + (f", recording {record}" if record else ""),
          flush=True)  # fmt: skip
    t0, counts = time.monotonic(), {}
    while not stop.wait(1.0):
        print(session.status_line(counts), flush=True)
        if args.duration and time.monotonic() - t0 >= args.duration:
            break
    session.stop()
    if session.previews:
        print(f"mapper live: {preview_summary(session.previews)}", flush=True)
    server.stop()
    if view is not None:
        view.close()
    print(f"mapper live: stopped after {session.frames} frames; map saved to "
          f"{server.store.snapshot_path}" + (f"; dive recorded in {record}" if record else ""),
          flush=True)  # fmt: skip
    return 0
