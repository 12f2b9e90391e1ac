"""The floor of Python gRPC under the planners' load: what no map code can go below.

    python benchmarks/grpc_floor.py

The same planner load as ``benchmarks/service_load.py`` (``--clients`` 16 ``grpc.aio``
planners at ``--query-hz`` 50 Hz, each with one StreamDistance stream, single-point
queries, one planner process) is run for ``--seconds`` (20) against two servers in turn,
each started on a free 127.0.0.1 port in its own process:

* ``floor``: a bare ``grpc.server`` with the same thread pool, message limits and method
  names as ``mapper serve``, whose handlers take the request bytes undecoded and answer
  with response bytes built once (a one-point DistanceResponse; 10 000 points for the batch
  calls). No protobuf parsing, no map, no Python per value: gRPC's own cost per message.
* ``mapper``: ``mapper serve`` on an empty map (the planners-only baseline phase of the
  service benchmark), answering from its map code.

Then, against each, ``--batch-seconds`` (5) of back-to-back QueryDistance calls of
``--batch`` (10 000) points give the batch rate. CPU per query is the server process's
user + system time over the queries answered. The gap between the two rows is what the
map code costs; the ``floor`` row is what Python's gRPC costs on this machine with the
planners on the same two cores.

JSON: ``rows`` = ``[{"server", "query_p50_ms", "query_p99_ms", "server_cpu_ms_per_query",
"queries", "batch_points_per_s"}]``.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import RESULTS, write_results  # noqa: E402
from service_load import (  # noqa: E402
    Counter,
    batch_rate,
    cpu_seconds,
    free_port,
    planner_process,
    stop_process,
    wait_serving,
)

SERVICE = "mapper.v1.MapperService"


def _response_bytes(n: int) -> bytes:
    """A DistanceResponse of ``n`` points with nothing near (as an empty map answers)."""
    from mapper.service import packed
    from mapper.service.proto_gen import mapper_pb2 as pb

    head = pb.DistanceResponse(map_version=1).SerializeToString()
    return (
        packed.doubles_bytes(1, np.full(n, 2.0))
        + packed.doubles_bytes(2, np.zeros(3 * n))
        + packed.doubles_bytes(3, np.full(3 * n, np.nan))
        + head
    )


def serve_floor(port: int, batch: int) -> None:
    """The floor server (runs until killed)."""
    from concurrent import futures

    import grpc

    from mapper.service.limits import ServiceLimits

    one, many = _response_bytes(1), _response_bytes(batch)
    small = 64  # a one-point request is ~30 bytes

    def query(request: bytes, context) -> bytes:
        return one if len(request) < small else many

    def stream(requests, context):
        for _ in requests:
            yield one

    def health(request: bytes, context) -> bytes:
        return b"\x08\x01"  # HealthCheckResponse(status=SERVING)

    limits = ServiceLimits()
    server = grpc.server(
        futures.ThreadPoolExecutor(max_workers=limits.max_workers),
        options=limits.grpc_options(),
    )
    handlers = {
        "QueryDistance": grpc.unary_unary_rpc_method_handler(query),
        "StreamDistance": grpc.stream_stream_rpc_method_handler(stream),
    }
    server.add_generic_rpc_handlers(
        (
            grpc.method_handlers_generic_handler(SERVICE, handlers),
            grpc.method_handlers_generic_handler(
                "grpc.health.v1.Health", {"Check": grpc.unary_unary_rpc_method_handler(health)}
            ),
        )
    )
    server.add_insecure_port(f"127.0.0.1:{port}")
    server.start()
    server.wait_for_termination()


def measure(name: str, cmd: list[str], target: str, args) -> dict:
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
    try:
        wait_serving(target, proc)
        ctx = mp.get_context("spawn")
        parent, child = ctx.Pipe()
        schedule = ("stream", time.monotonic(), 0.0)
        planners = ctx.Process(
            target=planner_process,
            args=(target, args.query_hz, args.clients, 0, False, "aio", child, schedule),
            daemon=True,
        )
        planners.start()
        if not parent.poll(180) or parent.recv() != "ready":
            raise SystemExit("the planner process did not start")
        time.sleep(args.warmup)
        t0, cpu0 = time.monotonic(), cpu_seconds(proc.pid)
        time.sleep(args.seconds)
        t1, cpu1 = time.monotonic(), cpu_seconds(proc.pid)
        parent.send("stop")
        lat, n_err, msgs, _ = parent.recv()
        planners.join(10)
        ms = np.array([m for end, m, _, _ in lat if t0 <= end <= t1])
        errors = Counter()
        rate, _ = batch_rate(target, args.batch, args.batch_seconds, errors)
        if n_err or errors.errors:
            raise SystemExit(f"{name}: errors: {msgs[:3]} {errors.messages[:3]}")
        return {
            "server": name,
            "query_p50_ms": round(float(np.percentile(ms, 50)), 3),
            "query_p99_ms": round(float(np.percentile(ms, 99)), 3),
            "server_cpu_ms_per_query": round(1e3 * (cpu1 - cpu0) / max(len(ms), 1), 3),
            "queries": int(len(ms)),
            "batch_points_per_s": round(float(rate)),
        }
    finally:
        stop_process(proc, 30)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", default=str(RESULTS / "grpc_floor.json"))
    ap.add_argument("--clients", type=int, default=16)
    ap.add_argument("--query-hz", type=float, default=50.0)
    ap.add_argument("--seconds", type=float, default=20.0, help="measured planner time (s)")
    ap.add_argument("--warmup", type=float, default=3.0, help="unmeasured start (s)")
    ap.add_argument("--batch", type=int, default=10_000, help="points per batch call")
    ap.add_argument("--batch-seconds", type=float, default=5.0)
    ap.add_argument("--serve-floor", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.serve_floor is not None:  # the floor server's own process
        serve_floor(args.serve_floor, args.batch)
        return 0

    load_before = os.getloadavg()[0]
    rows = []
    port = free_port()
    floor_cmd = [sys.executable, __file__, "--serve-floor", str(port), "--batch", str(args.batch)]
    rows.append(measure("floor", floor_cmd, f"127.0.0.1:{port}", args))
    print(rows[-1], flush=True)
    port = free_port()
    mapper_cmd = [sys.executable, "-m", "mapper.cli", "serve", "--address", f"127.0.0.1:{port}",
                  "--map-dir", tempfile.mkdtemp(prefix="mapper-floor-"), "--log-level",
                  "WARNING"]  # fmt: skip
    rows.append(measure("mapper", mapper_cmd, f"127.0.0.1:{port}", args))
    print(rows[-1], flush=True)
    payload = {
        "rows": rows,
        "clients": args.clients,
        "query_hz": args.query_hz,
        "load_avg_1min_before": load_before,
        "load_avg_1min_after": os.getloadavg()[0],
    }
    keys = ["server", "query_p50_ms", "query_p99_ms", "server_cpu_ms_per_query", "queries",
            "batch_points_per_s"]  # fmt: skip
    md = write_results(
        args.json,
        payload,
        [[r[k] for k in keys] for r in rows],
        keys,
        f"Python gRPC floor: {args.clients} planners at {args.query_hz:g} Hz on StreamDistance",
        [
            f"1-min load {load_before:.1f} before, {payload['load_avg_1min_after']:.1f} after. "
            "floor: a bare grpc.server answering with response bytes built once (no "
            "protobuf parsing, no map); mapper: `mapper serve` on an empty map. Planners: "
            f"one process of {args.clients} grpc.aio clients, one StreamDistance stream "
            f"each, measured {args.seconds:g} s; batch: back-to-back QueryDistance calls of "
            f"{args.batch} points for {args.batch_seconds:g} s."
        ],
    )
    print(md.read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
