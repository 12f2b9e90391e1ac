"""``mapper serve``: run the gRPC mapping service (live ingest, planner queries, export)."""

from __future__ import annotations

import argparse

_MIB = 1024 * 1024


def _limits_epilog() -> str:
    """The limits without a flag of their own, from ServiceLimits (one source of truth)."""
    from mapper.service.limits import ServiceLimits

    lim = ServiceLimits()
    return (
        "Fixed limits (RESOURCE_EXHAUSTED above them, naming the field): "
        f"{lim.max_cloud_points:,} points per fused cloud, {lim.max_image_pixels:,} pixels "
        f"per sonar image, export chunks of {lim.max_chunk_bytes // _MIB} MiB, "
        f"{lim.max_ingest_streams} open Ingest streams, {lim.max_watchers} open WatchUpdates "
        f"streams, {lim.max_concurrent_rpcs} concurrent calls; the server keeps "
        f"{lim.reserved_workers} threads that no stream can take (health checks and unary "
        "calls always answer); the default distance-query radius is "
        f"{lim.default_max_distance_m:g} m. "
        "With --token every MapperService and reflection call needs the metadata "
        "'authorization: Bearer <token>'; health checks do not. With --replay, "
        "GetStats.replay_state and the health service 'mapper.replay' say when the log "
        "is done."
    )


def register(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    from mapper.service.limits import ServiceLimits

    lim = ServiceLimits()
    p = sub.add_parser(
        "serve",
        help="run the gRPC mapping server",
        description=(
            "Serve the occupancy map over gRPC (mapper.v1.MapperService, grpc.health.v1, "
            "reflection v1 and v1alpha). Frames arrive by the Ingest stream or --replay of a "
            "dive log. SIGTERM/SIGINT finish in-flight calls, then save the map."
        ),
        epilog=_limits_epilog(),
    )
    p.add_argument("--address", default="127.0.0.1:50051", help="host:port (default %(default)s)")
    p.add_argument("--rig", default=None, help="rig TOML (default: built-in BlueROV2 Heavy)")
    p.add_argument("--preset", choices=("tank", "field"), default=None, help="sonar range preset")
    p.add_argument("--config", default=None, help="pipeline TOML (default: the paper's settings)")
    p.add_argument("--map", default=None, help="resume from this saved map file")
    p.add_argument(
        "--map-dir",
        default="maps",
        help="directory of the Save/Load file names and of the crash-safety snapshot "
        "(snapshot.map), relative to the working directory (default %(default)s); without "
        "--map the server resumes from its snapshot.map (or snapshot.map.prev when that does "
        "not load)",
    )
    p.add_argument(
        "--fresh",
        action="store_true",
        help="start an empty map even if --map-dir holds a snapshot (it is replaced at the "
        "next snapshot; the one before stays as snapshot.map.prev)",
    )
    p.add_argument(
        "--snapshot-interval",
        type=float,
        default=10.0,
        help="seconds between crash-safety snapshots (default %(default)s)",
    )
    p.add_argument(
        "--durable",
        action="store_true",
        help="save the snapshot (fsynced) before acknowledging each batch of frames, so an "
        "acknowledged frame survives a crash (default: a crash loses up to one snapshot "
        "interval of acknowledged frames)",
    )
    p.add_argument(
        "--replay",
        default=None,
        help="dive log (ROS bag) to replay into the map; GetStats.replay_state turns DONE "
        "and health 'mapper.replay' SERVING when it is done",
    )
    p.add_argument(
        "--speed",
        type=float,
        default=1.0,
        help="replay speed factor; 0 = as fast as possible (default %(default)s)",
    )
    p.add_argument("--token", default=None, help="require this bearer token (or @FILE)")
    p.add_argument("--tls-cert", default=None, help="PEM server certificate chain (enables TLS)")
    p.add_argument("--tls-key", default=None, help="PEM private key of --tls-cert")
    p.add_argument(
        "--grace",
        type=float,
        default=10.0,
        help="shutdown grace for calls, s (default %(default)s)",
    )
    p.add_argument(
        "--max-points",
        type=int,
        default=lim.max_points_per_query,
        help="max points per occupancy/distance query and rays per raycast (default %(default)s)",
    )
    p.add_argument(
        "--max-box-voxels",
        type=int,
        default=lim.max_box_voxels,
        help="max voxels per grid query; the map's own limit applies too (default %(default)s)",
    )
    p.add_argument(
        "--max-message-mb",
        type=float,
        default=lim.max_message_bytes // _MIB,
        help="max gRPC request/response message, MiB (default %(default)s)",
    )
    p.add_argument(
        "--max-distance",
        type=float,
        default=lim.max_distance_m,
        help=f"max distance-query radius, m (default {lim.max_distance_m:g})",
    )
    p.add_argument(
        "--max-ray-range",
        type=float,
        default=lim.max_ray_range_m,
        help=f"max raycast length, m (default {lim.max_ray_range_m:g})",
    )
    p.add_argument(
        "--max-planner-streams",
        type=int,
        default=lim.max_planner_streams,
        help="max open StreamDistance + StreamOccupancy streams; each holds a server "
        "thread, and the thread pool grows with this limit so that the threads no stream "
        "can take stay free (default %(default)s)",
    )
    p.add_argument(
        "--ingest-process",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="run the pipeline in a worker process (default: yes)",
    )
    p.add_argument(
        "--pipeline-nice",
        type=int,
        default=19,
        help="niceness of the pipeline worker process, 0-19 (default %(default)s)",
    )
    p.add_argument(
        "--pipeline-idle",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="run the pipeline worker under SCHED_IDLE on Linux, so that any query preempts "
        "it at once (default: yes)",
    )
    p.add_argument(
        "--publish-interval",
        type=float,
        default=0.2,
        help="shortest time between published map versions, s (default %(default)s)",
    )
    p.add_argument(
        "--switch-interval",
        type=float,
        default=0.005,
        help="Python thread switch interval of the server, s (default %(default)s)",
    )
    p.add_argument(
        "--query-threads",
        type=int,
        default=1,
        help="CPU threads (KD-tree, Open3D) of the serving process's map queries with "
        "--ingest-process; the pipeline worker keeps the machine default; 0 = no limit "
        "(default %(default)s)",
    )
    p.add_argument(
        "--timing-log",
        default=None,
        help="write per-call stage timings of QueryDistance (JSON) here at shutdown (diagnosis)",
    )
    p.add_argument("--log-level", default="INFO", help="logging level (default %(default)s)")
    from mapper.view.options import add_view_options

    add_view_options(p)
    p.set_defaults(func=run)
    return p


def _limit_query_threads(args: argparse.Namespace) -> dict:
    """Give the serving process ``--query-threads`` threads through ``OMP_NUM_THREADS``
    (read once, when the KD-tree module loads, so this runs before any map import); a
    single-point query then never waits at a barrier for a second thread. Returns the
    environment changes that give the pipeline worker the default back. A value set by
    the user wins."""
    import os

    if args.query_threads <= 0 or not args.ingest_process or "OMP_NUM_THREADS" in os.environ:
        return {}
    os.environ["OMP_NUM_THREADS"] = str(args.query_threads)
    return {"OMP_NUM_THREADS": None}


def limits_from_args(args: argparse.Namespace):
    """The server's :class:`~mapper.service.limits.ServiceLimits` from the ``--max-*``
    flags."""
    import dataclasses

    from mapper.service.limits import ServiceLimits

    base = ServiceLimits()
    # Each open stream holds a thread of the gRPC pool: a higher stream limit gets the
    # threads it needs on top of the reserve, instead of eating into the reserve (or being
    # refused by ServiceLimits).
    streams = base.max_watchers + args.max_planner_streams + base.max_ingest_streams
    return dataclasses.replace(
        base,
        max_points_per_query=args.max_points,
        max_box_voxels=args.max_box_voxels,
        max_message_bytes=int(args.max_message_mb * _MIB),
        max_distance_m=args.max_distance,
        max_ray_range_m=args.max_ray_range,
        max_planner_streams=args.max_planner_streams,
        max_workers=max(base.max_workers, streams + base.reserved_workers),
    )


def _attach_view(view, server, replay, rig, stop) -> None:
    """The view sees each ingested pair and frame, and follows the published map; with a
    replayed simulated log, its true track too."""
    from mapper.view.serve_feed import attach_to_server

    if replay:
        from mapper.logs import DiveLog

        with DiveLog.open(replay, rig) as dive:
            view.truth_from(dive)
    attach_to_server(view, server, stop)


def run(args: argparse.Namespace) -> int:
    pipeline_env = _limit_query_threads(args)
    import logging
    import os
    import signal
    import threading
    from pathlib import Path

    from mapper.rig import load_rig
    from mapper.service.auth import read_token
    from mapper.service.limits import ServiceError
    from mapper.service.server import MapperServer, ServerConfig

    logging.basicConfig(
        level=getattr(logging, str(args.log_level).upper(), logging.INFO),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    rig = load_rig(args.rig)
    if args.preset:
        rig = rig.with_preset(args.preset)
    pipeline_config = None
    if args.config:
        from mapper.pipeline import PipelineConfig

        pipeline_config = PipelineConfig.from_toml(args.config)
    if args.speed < 0:
        raise ServiceError(f"--speed: must be >= 0, got {args.speed}")
    if args.replay:
        if not Path(args.replay).exists():
            raise ServiceError(f"--replay: no such file {args.replay}")
        if not args.rig and not args.preset:
            # a simulated log records its range preset and pitch: map with that rig, as
            # `mapper reconstruct` does
            from mapper.logs import DiveLog
            from mapper.reconstruct import recorded_rig

            rig = recorded_rig(DiveLog.open(args.replay, rig))
    limits = limits_from_args(args)
    config = ServerConfig(
        address=args.address,
        map_dir=Path(args.map_dir),
        snapshot_interval=args.snapshot_interval,
        resume=not args.fresh,
        durable=args.durable,
        limits=limits,
        token=read_token(args.token),
        tls_cert=Path(args.tls_cert) if args.tls_cert else None,
        tls_key=Path(args.tls_key) if args.tls_key else None,
        grace=args.grace,
        ingest_process=args.ingest_process,
        publish_interval=args.publish_interval,
        pipeline_nice=args.pipeline_nice,
        pipeline_idle=args.pipeline_idle,
        timing_log=Path(args.timing_log) if args.timing_log else None,
        switch_interval=args.switch_interval,
        query_threads=max(0, args.query_threads),
        pipeline_env=pipeline_env,
        frame_clouds=bool(args.view or args.mcap),
    )
    from mapper.view.options import view_from_args

    view = view_from_args(args, rig, name="mapper serve")  # before the server: bad options first
    try:
        server = MapperServer(rig, config, pipeline_config=pipeline_config, map_file=args.map)
    except BaseException:
        if view is not None:
            view.close()
        raise
    stop = threading.Event()

    def on_signal(signum, frame):
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    server.start()
    if view is not None:
        _attach_view(view, server, args.replay, rig, stop)
    print(f"mapper serve: listening on {server.address}", flush=True)
    if args.replay:
        from mapper.service.replay import Replay

        Replay(server, args.replay, rig, args.speed, stop).start()
    while not stop.wait(0.5):
        pass
    logging.getLogger("mapper.service").info("shutting down: finishing calls, then saving")
    server.stop()
    if view is not None:
        view.close()
    print(f"mapper serve: stopped; map saved to {server.store.snapshot_path}", flush=True)
    stuck = [t.name for t in threading.enumerate() if t.is_alive() and not t.daemon]
    stuck = [n for n in stuck if n != threading.current_thread().name]
    if stuck:
        # the map is saved; a call thread that ignored cancellation would block the
        # interpreter's exit (it joins its pool threads) for ever
        logging.getLogger("mapper.service").warning(
            "exiting with %d call thread(s) still running: %s", len(stuck), ", ".join(stuck[:5])
        )
        logging.shutdown()
        os._exit(0)
    return 0
