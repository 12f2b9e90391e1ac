"""``mapper serve``: run the gRPC mapping service (live ingest, planner queries, export)."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "serve",
        help="run the gRPC mapping server",
        description=(
            "Serve the occupancy map over gRPC (mapper.v1.MapperService, grpc.health.v1, "
            "reflection). Frames arrive by the Ingest stream or --replay of a dive log. "
            "SIGTERM/SIGINT finish in-flight calls, then save the map."
        ),
    )
    p.add_argument("--address", default="127.0.0.1:50051", help="host:port (default %(default)s)")
    p.add_argument("--rig", default=None, help="rig TOML (default: built-in BlueROV2 Heavy)")
    p.add_argument("--preset", choices=("tank", "field"), default=None, help="sonar range preset")
    p.add_argument("--config", default=None, help="pipeline TOML (default: the paper's settings)")
    p.add_argument("--map", default=None, help="resume from this saved map file")
    p.add_argument(
        "--map-dir",
        default="maps",
        help="directory for Save/Load and snapshots (%(default)s); without --map the server "
        "resumes from its snapshot.map (or snapshot.map.prev when that does not load)",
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
    p.add_argument("--replay", default=None, help="dive log (ROS bag) to replay into the map")
    p.add_argument(
        "--speed", type=float, default=1.0, help="replay speed factor; 0 = as fast as possible"
    )
    p.add_argument("--token", default=None, help="require this bearer token (or @FILE)")
    p.add_argument("--tls-cert", default=None, help="PEM server certificate chain (enables TLS)")
    p.add_argument("--tls-key", default=None, help="PEM private key of --tls-cert")
    p.add_argument("--grace", type=float, default=10.0, help="shutdown grace for calls (s)")
    p.add_argument("--max-points", type=int, default=None, help="max points per query")
    p.add_argument("--max-box-voxels", type=int, default=None, help="max voxels per grid query")
    p.add_argument("--max-message-mb", type=float, default=None, help="max gRPC message (MiB)")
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
    p.set_defaults(func=run)
    return p


def _replay(servicer, path: str, rig, speed: float, stop) -> None:
    import logging
    import time

    from mapper.logs import DiveLog
    from mapper.pipeline import merge_streams
    from mapper.sonar import SonarPair

    log = logging.getLogger("mapper.service")
    dive = DiveLog.open(path, rig)
    t_wall0 = time.monotonic()
    t_log0 = None
    n = 0
    last = None
    for item in merge_streams(dive.pairs(), dive.nav(), dive.rig.nav_time_offset_s):
        if stop.is_set():
            break
        if speed > 0:
            if t_log0 is None:
                t_log0 = item.stamp
            delay = t_wall0 + (item.stamp - t_log0) / speed - time.monotonic()
            if delay > 0 and stop.wait(delay):
                break
        kind = "pair" if isinstance(item, SonarPair) else "nav"
        last = servicer.submit_item(kind, item)
        n += kind == "pair"
        if n and n % 50 == 0 and kind == "pair":
            log.info("replay: %d frames submitted", n)
    if last is not None:
        try:
            last.result()
        except Exception as e:  # the stream goes on after a bad message
            log.warning("replay: last message rejected: %s", e)
    log.info("replay of %s done: %d frames", path, n)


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


def run(args: argparse.Namespace) -> int:
    pipeline_env = _limit_query_threads(args)
    import dataclasses
    import logging
    import os
    import signal
    import threading
    from pathlib import Path

    from mapper.rig import load_rig
    from mapper.service.auth import read_token
    from mapper.service.limits import ServiceError, ServiceLimits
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
    limits = ServiceLimits()
    changes = {}
    if args.max_points:
        changes["max_points_per_query"] = args.max_points
    if args.max_box_voxels:
        changes["max_box_voxels"] = args.max_box_voxels
    if args.max_message_mb:
        changes["max_message_bytes"] = int(args.max_message_mb * 1024 * 1024)
    limits = dataclasses.replace(limits, **changes)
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
        timing_log=Path(args.timing_log) if args.timing_log else None,
        switch_interval=args.switch_interval,
        query_threads=max(0, args.query_threads),
        pipeline_env=pipeline_env,
    )
    server = MapperServer(rig, config, pipeline_config=pipeline_config, map_file=args.map)
    stop = threading.Event()

    def on_signal(signum, frame):
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    server.start()
    print(f"mapper serve: listening on {server.address}", flush=True)
    if args.replay:
        threading.Thread(
            target=_replay,
            args=(server.servicer, args.replay, rig, args.speed, stop),
            name="replay",
            daemon=True,
        ).start()
    while not stop.wait(0.5):
        pass
    logging.getLogger("mapper.service").info("shutting down: finishing calls, then saving")
    server.stop()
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
