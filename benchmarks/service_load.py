"""Load benchmark of the gRPC mapping service, loopback only, bounded, stops by itself.

    python benchmarks/service_load.py --json benchmarks/results/service_load.json

Starts ``mapper serve`` on a free 127.0.0.1 port and, for ``--duration`` s (60), runs:

* one Ingest stream of simulated sonar pairs at ``--rate`` frame pairs/s (10) with the
  simulated IMU/DVL/depth samples interleaved in time order, paced in real time;
* ``--clients`` (16) concurrent planner clients, each on its own channel (by default
  ``grpc.aio`` coroutines of one process, which costs the two shared cores less than
  threads of the sync client spread over ``--procs`` processes), each sending single-point
  distance queries at ``--query-hz`` (50 Hz, the upper middle of the 10-100 Hz planners
  ask for), measuring each call's latency. By default (``--query-api stream``) a planner
  keeps one StreamDistance stream open and sends each query on it (request -> response);
  ``--query-api unary`` makes each query a QueryDistance call.

One API per run by default: the results quote a stream run
(``benchmarks/results/service_load.json``) and a unary run
(``--query-api unary --json benchmarks/results/service_load_unary.json``). With
``--compare-window`` s > 0 (default 0) both APIs share one run instead: time is cut into
windows on one clock shared by all planner processes, and all planners use the default API
in even windows and the other API in odd ones; the unary windows' extra CPU then also
loads the stream windows (measured: stream p99 14 ms alternating, 6 ms alone). ``query_p50_ms`` / ``query_p99_ms`` are the default API's; ``stream_query_*`` and
``unary_query_*`` name each API. The serving process's CPU time (and the planner
processes') is sampled at the window boundaries: ``*_server_cpu_ms_per_query`` is its CPU
in one API's windows over the queries answered in them (it includes the ingest stream's
share, the same in both; the difference between the two is the API's cost).

A planners-only phase of ``--baseline-seconds`` (10) comes first and gives
``baseline_query_p50_ms`` / ``baseline_query_p99_ms``: the latency floor of the machine at that
moment (the machine is shared; its 1-minute load average is recorded too). ``query_p50_ms`` /
``query_p99_ms`` cover only the calls made while the ingest stream ran.

Then, with ingest finished, ``--batch-seconds`` (5) of back-to-back batch QueryDistance calls of
``--batch`` (10 000) points gives ``batch_points_per_s``. The JSON holds ``errors``,
``frames_ingested`` (frames the server acknowledged as integrated), ``frames_in_map`` (the
server's count afterwards), ``query_p50_ms``, ``query_p99_ms``, ``batch_points_per_s``.

All of it is repeated ``--repeats`` times (3), each with a fresh server, and the latencies,
CPU per query, batch rate and ack lag are reported as medians over the runs (the machine is
shared and a single run's p99 moved by +-0.5 ms from one run to the next); every run's
figures are kept under ``runs``.

The pairs are rendered by the simulator before the timed part: one render per
``1/--render-hz`` s of the trajectory (2 Hz); the 10 Hz stream reuses the nearest render, so
the images trail the navigation by at most 0.25 s of vehicle motion. Rendering 600 distinct
pairs would take minutes on the two cores this runs on.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _common import write_results  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def simulate(duration: float, rate: float, render_hz: float, seed: int = 0):
    """Time-ordered ingest items (SonarPair and nav samples) of a pier-field dive."""
    from mapper.pipeline import merge_streams
    from mapper.rig import default_rig
    from mapper.sim import nav_sensors, sonar_model
    from mapper.sim.scenes import make_scene
    from mapper.sim.trajectories import make_trajectory
    from mapper.sonar import PolarImage, SonarPair

    rig = default_rig()
    rng = np.random.default_rng(seed)
    scene = make_scene("pier")
    total = duration + 1.0
    traj = make_trajectory("pier", scene, total)
    nav = sorted(
        nav_sensors.simulate_imu(traj, rig, rng)
        + nav_sensors.simulate_dvl(traj, rig, rng)
        + nav_sensors.simulate_depth(traj, rig, rng),
        key=lambda s: s.stamp,
    )
    render_t = np.arange(0.5, total, 1.0 / render_hz)
    renders = []
    t0 = time.perf_counter()
    for t in render_t:
        T = traj.pose(np.array([t]))[0]
        h, _ = sonar_model.render(scene, T @ rig.T_body_horizontal, rig.horizontal, rng, stamp=t)
        v, _ = sonar_model.render(scene, T @ rig.T_body_vertical, rig.vertical, rng, stamp=t)
        renders.append((h, v))
    print(f"rendered {len(renders)} pairs in {time.perf_counter() - t0:.1f} s", flush=True)
    pairs = []
    for t in np.arange(0.5, 0.5 + duration, 1.0 / rate):
        h, v = renders[int(np.argmin(np.abs(render_t - t)))]
        pairs.append(
            SonarPair(
                PolarImage(h.intensities, h.ranges, h.bearings, float(t), h.vertical_aperture),
                PolarImage(v.intensities, v.ranges, v.bearings, float(t), v.vertical_aperture),
            )
        )
    return list(merge_streams(pairs, [s for s in nav if s.stamp <= 0.5 + duration])), len(pairs)


class Counter:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.errors = 0
        self.messages: list[str] = []

    def error(self, msg: str) -> None:
        with self.lock:
            self.errors += 1
            if len(self.messages) < 10:
                self.messages.append(msg)


def stop_process(proc: subprocess.Popen, timeout: float) -> None:
    """SIGTERM, then SIGKILL after ``timeout`` s."""
    proc.terminate()
    try:
        proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()


def wait_serving(target: str, proc: subprocess.Popen, log=lambda: "") -> None:
    """Until the server at ``target`` (run by ``proc``) is SERVING; ``log()`` says why not
    when it ends or takes over 120 s."""
    from mapper.client import MapperClient, MapperRpcError

    t0 = time.monotonic()
    with MapperClient(target, timeout=5) as c:
        while True:
            try:
                if c.health() == "SERVING":
                    return
            except MapperRpcError:
                pass
            if proc.poll() is not None or time.monotonic() - t0 > 120:
                raise SystemExit(f"{target}: the server did not start: {log()}")
            time.sleep(0.2)


def ingest(target: str, items, stop: threading.Event, errors: Counter, out: dict) -> None:
    from mapper.client import MapperClient, MapperRpcError
    from mapper.sonar import SonarPair

    t_wall0 = time.monotonic()
    t_log0 = items[0].stamp

    def paced():
        for it in items:
            delay = t_wall0 + (it.stamp - t_log0) - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            yield it
            if stop.is_set():
                return

    frames = 0
    lags = []
    kinds = [isinstance(it, SonarPair) for it in items]
    with MapperClient(target, timeout=600) as c:
        try:
            for ack in c.ingest(paced()):
                if ack.status == "rejected":
                    errors.error(f"ingest seq {ack.seq} rejected: {ack.error}")
                elif ack.status == "integrated":
                    frames += 1
                    it = items[ack.seq]
                    lags.append(time.monotonic() - (t_wall0 + it.stamp - t_log0))
                elif kinds[ack.seq]:
                    errors.error(f"ingest seq {ack.seq}: pair acked as {ack.status}")
        except MapperRpcError as e:
            errors.error(f"ingest stream: {e}")
    out["frames_ingested"] = frames
    out["ack_lag_ms"] = lags


def api_at(t: float, schedule: tuple) -> str:
    """The API (``"stream"`` or ``"unary"``) planners use at monotonic time ``t`` under
    ``schedule = (default, t_ref, window)``: the default in even windows from ``t_ref``,
    the other in odd ones; ``window`` 0: always the default."""
    default, t_ref, window = schedule
    if window <= 0 or int((t - t_ref) // window) % 2 == 0:
        return default
    return "unary" if default == "stream" else "stream"


def planner(
    target: str,
    hz: float,
    stop: threading.Event,
    errors: Counter,
    lat: list,
    seed: int,
    timings: bool = False,
    schedule: tuple = ("unary", 0.0, 0.0),
):
    """One planner: a single-point distance query every 1/hz s, as a QueryDistance call or on
    its StreamDistance stream (see :func:`api_at`); appends (end, ms, send, api) to ``lat``
    (monotonic s). With ``timings`` a unary call carries its send time as metadata so the
    server's stage log can be joined to it."""
    import grpc

    from mapper.client import MapperClient, MapperRpcError
    from mapper.service.proto_gen import mapper_pb2 as pb
    from mapper.service.timing import CLIENT_SEND_KEY

    rng = np.random.default_rng(seed)
    period = 1.0 / hz
    with MapperClient(target, timeout=5.0) as c, c.distance_stream(max_distance=2.0) as ds:
        next_t = time.monotonic() + rng.uniform(0, period)
        while not stop.is_set():
            now = time.monotonic()
            if next_t > now:
                time.sleep(next_t - now)
            next_t += period
            p = rng.uniform([-8.0, -8.0, -4.0], [13.0, 13.0, 0.0])[None, :]
            t0 = time.monotonic()
            api = api_at(t0, schedule)
            try:
                if api == "stream":
                    ds.distance(p)
                elif timings:
                    req = pb.DistanceRequest(
                        points=pb.Points(xyz=p.ravel().tolist()), max_distance=2.0
                    )
                    try:
                        c.stub.QueryDistance(
                            req, timeout=5.0, metadata=((CLIENT_SEND_KEY, repr(t0)),)
                        )
                    except grpc.RpcError as e:
                        raise MapperRpcError(e.code(), e.details() or "", "QueryDistance") from None
                else:
                    c.distance(p, max_distance=2.0)
                t1 = time.monotonic()
                lat.append((t1, (t1 - t0) * 1e3, t0, api))
            except MapperRpcError as e:
                errors.error(f"planner ({api}): {e}")


async def planner_aio(
    target, hz, stop, errors: Counter, lat: list, seed: int, timings: bool, schedule: tuple
):
    """As :func:`planner` on a ``grpc.aio`` channel of its own (one coroutine per planner),
    with one StreamDistance stream kept open on it (reopened after an error)."""
    import asyncio

    import grpc

    from mapper.service.limits import ServiceLimits
    from mapper.service.proto_gen import mapper_pb2 as pb
    from mapper.service.proto_gen import mapper_pb2_grpc as pb_grpc
    from mapper.service.timing import CLIENT_SEND_KEY

    rng = np.random.default_rng(seed)
    period = 1.0 / hz
    # a connection of its own, as a separate planner program would have
    options = [*ServiceLimits().grpc_options(), ("grpc.use_local_subchannel_pool", 1)]
    async with grpc.aio.insecure_channel(target, options=options) as ch:
        stub = pb_grpc.MapperServiceStub(ch)
        await stub.QueryDistance(
            pb.DistanceRequest(points=pb.Points(xyz=[0.0, 0.0, 0.0]), max_distance=1.0),
            timeout=60,
        )
        stream = None

        async def open_stream():
            s = stub.StreamDistance()  # no deadline: the stream lives for the whole run
            await s.write(
                pb.DistanceRequest(points=pb.Points(xyz=[0.0, 0.0, 0.0]), max_distance=1.0)
            )
            if await s.read() is grpc.aio.EOF:
                raise RuntimeError("StreamDistance ended at once")
            return s

        stream = await open_stream()
        next_t = time.monotonic() + rng.uniform(0, period)
        while not stop.is_set():
            delay = next_t - time.monotonic()
            if delay > 0:
                await asyncio.sleep(delay)
            next_t += period
            p = rng.uniform([-8.0, -8.0, -4.0], [13.0, 13.0, 0.0])
            t0 = time.monotonic()
            api = api_at(t0, schedule)
            req = pb.DistanceRequest(points=pb.Points(xyz=p.tolist()), max_distance=2.0)
            try:
                if api == "stream":
                    if stream is None:
                        stream = await open_stream()
                    await stream.write(req)
                    r = await stream.read()
                    if r is grpc.aio.EOF:
                        stream = None
                        raise RuntimeError("the server ended the stream")
                else:
                    md = ((CLIENT_SEND_KEY, repr(t0)),) if timings else None
                    r = await stub.QueryDistance(req, timeout=5.0, metadata=md)
                # the same decoding as MapperClient.distance
                np.asarray(r.distance, np.float64), np.asarray(r.gradient).reshape(-1, 3)
                np.asarray(r.nearest).reshape(-1, 3)
                t1 = time.monotonic()
                lat.append((t1, (t1 - t0) * 1e3, t0, api))
            except grpc.aio.AioRpcError as e:
                if api == "stream":
                    stream = None
                errors.error(f"planner ({api}): {e.code().name}: {e.details()}")
            except RuntimeError as e:
                errors.error(f"planner ({api}): {e}")
        if stream is not None:
            await stream.done_writing()


def planner_process(target, hz, n_clients, seed, timings, mode, conn, schedule):
    """One planner process with ``n_clients`` clients (threads, or coroutines of one event
    loop with ``mode="aio"``); sends back (latencies, errors) when the parent says stop."""
    errors = Counter()
    lat: list[tuple] = []
    client_probe: list[tuple] = []
    if mode == "aio":
        import asyncio

        async def loop_probe(stop):
            # how late this process's event loop wakes from a 1 ms sleep: a planner's own
            # delay (CPU, the loop busy with other planners), part of every latency
            while not stop.is_set():
                t = time.monotonic()
                await asyncio.sleep(0.001)
                late = time.monotonic() - t - 0.001
                if late > 0.001:
                    client_probe.append((t, late))

        async def main():
            stop = asyncio.Event()
            if timings:
                asyncio.create_task(loop_probe(stop))
            tasks = [
                asyncio.create_task(
                    planner_aio(target, hz, stop, errors, lat, seed + i, timings, schedule)
                )
                for i in range(n_clients)
            ]
            await asyncio.sleep(0.5)
            conn.send("ready")
            await asyncio.get_running_loop().run_in_executor(None, conn.recv)
            stop.set()
            await asyncio.wait_for(asyncio.gather(*tasks, return_exceptions=True), 10)

        asyncio.run(main())
        conn.send((lat, errors.errors, errors.messages, client_probe))
        return
    stop = threading.Event()
    threads = [
        threading.Thread(
            target=planner, args=(target, hz, stop, errors, lat, seed + i, timings, schedule)
        )
        for i in range(n_clients)
    ]
    from mapper.client import MapperClient

    with MapperClient(target, timeout=60) as c:  # imports and channel warm before timing
        c.distance(np.zeros((1, 3)), max_distance=1.0)
    for t in threads:
        t.start()
    conn.send("ready")
    conn.recv()  # the parent says stop
    stop.set()
    for t in threads:
        t.join(10)
    conn.send((lat, errors.errors, errors.messages, client_probe))


def batch_rate(target: str, n: int, seconds: float, errors: Counter) -> tuple[float, int]:
    from mapper.client import MapperClient, MapperRpcError

    rng = np.random.default_rng(1)
    pts = rng.uniform([-8.0, -8.0, -4.0], [13.0, 13.0, 0.0], size=(n, 3))
    done = 0
    calls = 0
    with MapperClient(target, timeout=30.0) as c:
        c.distance(pts[:10], max_distance=2.0)
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            try:
                d, g, _ = c.distance(pts, max_distance=2.0)
                if len(d) != n or g.shape != (n, 3):
                    errors.error("batch: wrong result length")
                done += n
                calls += 1
            except MapperRpcError as e:
                errors.error(f"batch: {e}")
        elapsed = time.perf_counter() - t0
    return done / elapsed, calls


def cpu_seconds(pid: int) -> float:
    """User + system CPU time (s) of process ``pid`` (all its threads, not its children)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def window_sampler(pids: dict, schedule: tuple, stop: threading.Event, out: list) -> None:
    """Sample the CPU time of ``pids`` ({name: pid}) just after every window boundary of
    ``schedule``: appends (t, {name: cpu s}); consecutive samples bracket one window."""
    _, t_ref, window = schedule
    step = window if window > 0 else 5.0
    k = int((time.monotonic() - t_ref) // step) + 1
    while not stop.is_set():
        t = t_ref + k * step + 0.02
        if stop.wait(max(0.0, t - time.monotonic())):
            break
        try:
            out.append((time.monotonic(), {n: cpu_seconds(p) for n, p in pids.items()}))
        except (OSError, ValueError, IndexError):
            break
        k += 1


def cpu_per_query(samples: list, lat: list, schedule: tuple, t_start: float, t_end: float):
    """{api: {name: CPU ms per query}} over the whole windows inside [t_start, t_end]."""
    cpu: dict = {}
    queries: dict = {}
    for (ta, a), (tb, b) in zip(samples, samples[1:], strict=False):
        if ta < t_start or tb > t_end:
            continue
        api = api_at(0.5 * (ta + tb), schedule)
        n = sum(1 for x in lat if ta <= x[0] < tb and x[3] == api)
        queries[api] = queries.get(api, 0) + n
        for name in a:
            cpu.setdefault(api, {}).setdefault(name, 0.0)
            cpu[api][name] += b[name] - a[name]
    return {
        api: {
            "queries": queries[api],
            **{
                f"{n}_cpu_ms_per_query": round(1e3 * v / max(queries[api], 1), 4)
                for n, v in c.items()
            },
        }
        for api, c in cpu.items()
    }


def _pct(a, q) -> float | None:
    a = np.asarray(a, float)
    a = a[np.isfinite(a)]
    return round(float(np.percentile(a, q)), 3) if len(a) else None


def stage_report(path: Path, lat: list, t_start: float, t_end: float) -> dict:
    """Where single-point queries made during ingest spent their time (ms), joined with the
    server's stage log by the client's send time: ``pre`` (client send -> handler start:
    client serialisation, transport, gRPC core, thread pool, GIL), ``decode``, ``pin``,
    ``query`` (the map), ``build`` (response), ``post`` (handler end -> client has the
    answer). Plus the serving process's probe (how often, and how late beyond 1 ms, a 1 ms
    sleep wakes: GIL or CPU unavailable) and the writer's jobs and publishes."""
    log = json.loads(Path(path).read_text())
    by_send = {c[0]: c for c in log["calls"] if c[0] == c[0]}
    rows = []
    for t_recv, ms, t_send, *_ in lat:  # only unary calls carry their send time
        if not (t_start <= t_recv <= t_end):
            continue
        c = by_send.get(t_send)
        if c is None:
            continue
        _, enter, dec, pin, qry, built = c
        rows.append(
            (ms, enter - t_send, dec - enter, pin - dec, qry - pin, built - qry, t_recv - built)
        )
    out: dict = {"joined_calls": len(rows)}
    if rows:  # the probe and the writer's events below hold for stream calls too
        a = np.array(rows)
        a[:, 1:] *= 1e3
        names = ["total", "pre", "decode", "pin", "query", "build", "post"]
        out["p50"] = {n: _pct(a[:, i], 50) for i, n in enumerate(names)}
        out["p99"] = {n: _pct(a[:, i], 99) for i, n in enumerate(names)}
        slow = a[a[:, 0] >= np.percentile(a[:, 0], 99)]
        out["slowest_1pct_mean"] = {
            n: round(float(slow[:, i].mean()), 3) for i, n in enumerate(names)
        }
    probe = np.array([p for p in log["probe"] if t_start <= p[0] <= t_end]).reshape(-1, 2)
    span = max(t_end - t_start, 1e-9)
    out["probe_late_over_2ms_per_s"] = round(float((probe[:, 1] > 0.002).sum()) / span, 2)
    out["probe_late_p99_ms"] = _pct(probe[:, 1] * 1e3, 99) if len(probe) else 0.0
    out["probe_late_max_ms"] = round(float(probe[:, 1].max() * 1e3), 3) if len(probe) else 0.0
    names = sorted({e[0] for e in log["events"]})
    for name in names:
        ev = np.array(
            [e[2] - e[1] for e in log["events"] if e[0] == name and t_start <= e[1] <= t_end]
        )
        out[name] = {
            "n": len(ev),
            "p50_ms": _pct(ev * 1e3, 50),
            "p99_ms": _pct(ev * 1e3, 99),
            "max_ms": round(float(ev.max() * 1e3), 3) if len(ev) else None,
            "busy_fraction": round(float(ev.sum()) / span, 3),
        }
    return out


#: Figures given as the median over the runs (each run's are kept under ``runs``).
MEDIAN_KEYS = (
    "query_p50_ms",
    "query_p99_ms",
    "stream_query_p50_ms",
    "stream_query_p99_ms",
    "unary_query_p50_ms",
    "unary_query_p99_ms",
    "stream_server_cpu_ms_per_query",
    "unary_server_cpu_ms_per_query",
    "stream_planner_cpu_ms_per_query",
    "unary_planner_cpu_ms_per_query",
    "batch_points_per_s",
    "baseline_query_p50_ms",
    "baseline_query_p99_ms",
    "ack_lag_p50_ms",
    "ack_lag_p99_ms",
)


def combine_runs(runs: list[dict]) -> dict:
    """One result from repeated runs: the run whose ``query_p99_ms`` is the median for
    the details, ``MEDIAN_KEYS`` as medians over the runs, the errors summed, the frame
    counts of the worst run, the load of the first and last, and every run's figures
    under ``runs``."""
    order = sorted(range(len(runs)), key=lambda i: runs[i].get("query_p99_ms") or 0.0)
    out = dict(runs[order[len(runs) // 2]])
    for key in MEDIAN_KEYS:
        values = [r[key] for r in runs if r.get(key) is not None]
        out[key] = float(np.median(values)) if values else None
    out["errors"] = sum(r.get("errors", 0) for r in runs)
    worst = min(runs, key=lambda r: r.get("frames_in_map", 0) - r.get("frames_ingested", 0))
    out["frames_ingested"], out["frames_in_map"] = worst["frames_ingested"], worst["frames_in_map"]
    out["load_avg_1min_start"] = runs[0].get("load_avg_1min_start")
    out["load_avg_1min_end"] = runs[-1].get("load_avg_1min_end")
    out["repeats"] = len(runs)
    out["runs"] = [
        {k: r.get(k) for k in ("errors", "frames_in_map", "load_avg_1min_start", *MEDIAN_KEYS)}
        for r in runs
    ]
    return out


def measure(args, items: list, n_pairs: int) -> dict:
    """One run: serve, planners alone, then planners while ingesting, then the batch
    rate; the figures of that run (the ``result`` keys described above)."""
    port = free_port()
    target = f"127.0.0.1:{port}"
    tmp = tempfile.mkdtemp(prefix="mapper-bench-")
    cmd = [sys.executable, "-m", "mapper.cli", "serve", "--address", target, "--map-dir", tmp]
    cmd += ["--log-level", "WARNING", *args.serve_arg]
    timing_path = Path(tmp) / "timing.json"
    if args.timings:
        cmd += ["--timing-log", str(timing_path)]
    log_path = Path(tmp) / "server.log"
    server = subprocess.Popen(
        cmd, stdout=open(log_path, "w"), stderr=subprocess.STDOUT, env=dict(os.environ)
    )
    errors = Counter()
    result: dict = {}
    try:
        from mapper.client import MapperClient

        wait_serving(target, server, log_path.read_text)
        stop = threading.Event()
        lat: list[float] = []
        client_probe: list[tuple] = []
        ing_out: dict = {}
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        # windows on CLOCK_MONOTONIC, which every process of the machine shares
        schedule = (args.query_api, time.monotonic(), float(args.compare_window))
        procs = args.procs or (1 if args.client_mode == "aio" else 4)
        n_proc = max(1, min(procs, args.clients))
        per = [args.clients // n_proc + (i < args.clients % n_proc) for i in range(n_proc)]
        pipes = [ctx.Pipe() for _ in range(n_proc)]
        planners = [
            ctx.Process(
                target=planner_process,
                args=(
                    target,
                    args.query_hz,
                    per[i],
                    100 * i,
                    args.timings,
                    args.client_mode,
                    pipes[i][1],
                    schedule,
                ),
                daemon=True,
            )
            for i in range(n_proc)
        ]
        ing = threading.Thread(
            target=ingest, args=(target, items, threading.Event(), errors, ing_out), daemon=True
        )
        load_start = os.getloadavg()[0]
        for t in planners:
            t.start()
        for parent, _ in pipes:
            if not parent.poll(180) or parent.recv() != "ready":
                raise SystemExit("a planner process did not start")
        cpu_samples: list = []
        pids = {"server": server.pid, **{f"planner{i}": p.pid for i, p in enumerate(planners)}}
        sampler_stop = threading.Event()
        sampler = threading.Thread(
            target=window_sampler, args=(pids, schedule, sampler_stop, cpu_samples), daemon=True
        )
        sampler.start()
        # planners alone first: the latency floor of this machine right now
        time.sleep(args.baseline_seconds)
        t_start = time.monotonic()
        if args.rate > 0:
            ing.start()
            ing.join(args.duration * 3 + 60)  # bounded: pacing makes it ~duration
        else:  # planners only: the latency floor of this machine
            time.sleep(args.duration)
        t_ingest = time.monotonic() - t_start
        t_end = time.monotonic()
        load_end = os.getloadavg()[0]
        sampler_stop.set()
        stop.set()
        for parent, _ in pipes:
            parent.send("stop")
        for (parent, _), proc in zip(pipes, planners, strict=True):
            if parent.poll(30):
                p_lat, p_err, p_msgs, p_probe = parent.recv()
                lat.extend(p_lat)
                client_probe.extend(p_probe)
                for m in p_msgs[: max(0, p_err)]:
                    errors.error(m)
                errors.errors += max(0, p_err - len(p_msgs))
            else:
                errors.error("a planner process did not report")
            proc.join(10)
        if ing.is_alive():
            errors.error("ingest did not finish within 3x the duration")
        with MapperClient(target, timeout=30) as c:
            stats = c.stats()
        rate, calls = batch_rate(target, args.batch, args.batch_seconds, errors)
        stamps_any = np.array([t[0] for t in lat]) if lat else np.zeros(0)
        lat_any = np.array([t[1] for t in lat]) if lat else np.zeros(0)
        apis = np.array([t[3] for t in lat]) if lat else np.zeros(0, str)
        by_api = {}
        for api in ("stream", "unary"):
            sel = (apis == api) & (stamps_any >= t_start) & (stamps_any <= t_end)
            by_api[api] = lat_any[sel]
        # the default API's calls
        mine = apis == args.query_api
        stamps, lat_all = stamps_any[mine], lat_any[mine]
        during = (stamps >= t_start) & (stamps <= t_end)
        lat_a = lat_all[during] if during.any() else np.array([np.nan])
        lat_b = lat_all[stamps < t_start] if (stamps < t_start).any() else np.array([np.nan])
        cpu = cpu_per_query(cpu_samples, lat, schedule, t_start, t_end)
        planner_cpu = {
            api: round(sum(v for k, v in c.items() if k.startswith("planner")), 4)
            for api, c in cpu.items()
        }
        lags = np.array(ing_out.get("ack_lag_ms", [np.nan])) * 1e3
        # p99 per 5 s of the ingest phase: a start-up stall and a steady tail look different.
        # With alternating APIs: per window of the default API (aligned to the schedule).
        step = args.compare_window or 5.0
        first = schedule[1] + step * np.floor((t_start - schedule[1]) / step)
        edges = np.arange(first, t_end, step)
        window_p99 = [
            _pct(lat_all[(stamps >= max(a, t_start)) & (stamps < min(a + step, t_end))], 99)
            for a in edges
            if api_at(a + 0.5 * step, schedule) == args.query_api
        ]
        result = {
            "errors": errors.errors,
            "frames_ingested": int(ing_out.get("frames_ingested", 0)),
            "frames_in_map": int(stats["frames_integrated"]),
            "query_p50_ms": float(np.percentile(lat_a, 50)),
            "query_p99_ms": float(np.percentile(lat_a, 99)),
            "batch_points_per_s": float(rate),
            "query_api": args.query_api,
            **{
                f"{api}_query_{q}_ms": _pct(by_api[api], int(q[1:]))
                for api in ("stream", "unary")
                for q in ("p50", "p99")
            },
            **{f"{api}_queries": int(len(by_api[api])) for api in ("stream", "unary")},
            **{
                f"{api}_server_cpu_ms_per_query": cpu[api].get("server_cpu_ms_per_query")
                for api in cpu
            },
            **{f"{api}_planner_cpu_ms_per_query": planner_cpu[api] for api in cpu},
            "cpu_per_query_windows": cpu,
            "frames_sent": n_pairs,
            "queries": int(during.sum()),
            "baseline_query_p50_ms": float(np.percentile(lat_b, 50)),
            "baseline_query_p99_ms": float(np.percentile(lat_b, 99)),
            "baseline_queries": int((stamps < t_start).sum()),
            "load_avg_1min_start": load_start,
            "load_avg_1min_end": load_end,
            "query_max_ms": float(lat_a.max()),
            "query_p99_ms_per_5s": window_p99,
            "ingest_wall_s": t_ingest,
            "ack_lag_p50_ms": float(np.nanpercentile(lags, 50)),
            "ack_lag_p99_ms": float(np.nanpercentile(lags, 99)),
            "batch_calls": calls,
            "occupied_voxels": int(stats["occupied_voxels"]),
            "map_version": int(stats["map_version"]),
            "error_samples": errors.messages,
            "settings": {
                k: getattr(args, k)
                for k in (
                    "duration",
                    "rate",
                    "clients",
                    "query_hz",
                    "batch",
                    "render_hz",
                    "client_mode",
                    "serve_arg",
                    "query_api",
                    "compare_window",
                )
            },
        }
    finally:
        stop_process(server, 60)
    if args.timings and result and timing_path.exists():
        result["stages"] = stage_report(timing_path, lat, t_start, t_end)
        cp = np.array([p for p in client_probe if t_start <= p[0] <= t_end]).reshape(-1, 2)
        result["stages"]["client_loop_late_over_2ms_per_s"] = round(
            float((cp[:, 1] > 0.002).sum()) / max(t_end - t_start, 1e-9), 2
        )
        result["stages"]["client_loop_late_max_ms"] = (
            round(float(cp[:, 1].max() * 1e3), 3) if len(cp) else 0.0
        )
        print(json.dumps(result["stages"], indent=1))
    return result


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", default="benchmarks/results/service_load.json")
    ap.add_argument("--duration", type=float, default=60.0, help="ingest + query phase (s)")
    ap.add_argument(
        "--rate", type=float, default=10.0, help="frame pairs per second (0: no ingest)"
    )
    ap.add_argument("--clients", type=int, default=16, help="concurrent planner clients")
    ap.add_argument("--query-hz", type=float, default=50.0, help="calls/s per planner client")
    ap.add_argument(
        "--client-mode",
        choices=("aio", "threads"),
        default="aio",
        help="planner clients as grpc.aio coroutines (one channel each) or as threads of "
        "the sync client (default %(default)s)",
    )
    ap.add_argument(
        "--procs",
        type=int,
        default=None,
        help="planner processes the clients are split over (default: 1 with aio, 4 with threads)",
    )
    ap.add_argument(
        "--query-api",
        choices=("stream", "unary"),
        default="stream",
        help="planner queries on a StreamDistance stream or as QueryDistance calls "
        "(default %(default)s)",
    )
    ap.add_argument(
        "--compare-window",
        type=float,
        default=0.0,
        help="planners alternate between the default and the other API in windows of this "
        "many seconds (0: the default API only)",
    )
    ap.add_argument(
        "--repeats",
        type=int,
        default=3,
        help="runs (a fresh server each); the headline figures are their medians (default "
        "%(default)s)",
    )
    ap.add_argument("--batch", type=int, default=10_000, help="points per batch query")
    ap.add_argument("--batch-seconds", type=float, default=5.0)
    ap.add_argument(
        "--baseline-seconds", type=float, default=10.0, help="planners-only phase first (s)"
    )
    ap.add_argument("--render-hz", type=float, default=2.0, help="distinct simulated pings/s")
    ap.add_argument("--serve-arg", action="append", default=[], help="extra mapper serve args")
    ap.add_argument(
        "--timings",
        action="store_true",
        help="log server-side stage timings and report where slow queries spent their time",
    )
    args = ap.parse_args(argv)
    if not (0 < args.duration <= 600):
        ap.error("--duration: must be in (0, 600] s")
    if args.compare_window < 0:
        ap.error("--compare-window: must be >= 0")
    if args.repeats < 1:
        ap.error("--repeats: must be >= 1")

    items, n_pairs = (
        simulate(args.duration, args.rate, args.render_hz) if args.rate > 0 else ([], 0)
    )
    runs = []
    for k in range(args.repeats):
        if args.repeats > 1:
            print(f"run {k + 1} of {args.repeats}", flush=True)
        runs.append(measure(args, items, n_pairs))
    result = combine_runs(runs)
    targets = {
        "errors": ("== 0", result.get("errors") == 0),
        "frames_in_map": (
            "== frames_ingested",
            result.get("frames_in_map") == result.get("frames_ingested"),
        ),
        "query_p99_ms": ("<= 10", result.get("query_p99_ms", 1e9) <= 10.0),
        "batch_points_per_s": (">= 500000", result.get("batch_points_per_s", 0) >= 5e5),
        # the speed issue's targets
        "stream_query_p99_ms": ("<= 2", (result.get("stream_query_p99_ms") or 1e9) <= 2.0),
        "batch_points_per_s_2M": (">= 2000000", result.get("batch_points_per_s", 0) >= 2e6),
    }
    rows = []
    for key in (
        "errors",
        "frames_ingested",
        "frames_in_map",
        "query_p50_ms",
        "query_p99_ms",
        "stream_query_p50_ms",
        "stream_query_p99_ms",
        "unary_query_p50_ms",
        "unary_query_p99_ms",
        "stream_server_cpu_ms_per_query",
        "unary_server_cpu_ms_per_query",
        "stream_planner_cpu_ms_per_query",
        "unary_planner_cpu_ms_per_query",
        "batch_points_per_s",
        "batch_points_per_s_2M",
        "queries",
        "baseline_query_p50_ms",
        "baseline_query_p99_ms",
        "load_avg_1min_start",
        "load_avg_1min_end",
        "ack_lag_p50_ms",
        "ack_lag_p99_ms",
    ):
        v = result.get(key.removesuffix("_2M"))
        tgt, ok = targets.get(key, ("", None))
        rows.append(
            [
                key,
                f"{v:.2f}" if isinstance(v, float) else v,
                tgt,
                "" if ok is None else ("met" if ok else "NOT met"),
            ]
        )
    result["targets_met"] = {k: bool(v[1]) for k, v in targets.items()}
    other = "unary" if args.query_api == "stream" else "stream"
    notes = [
        f"Planner queries: single points, `--query-api {args.query_api}` "
        + (
            "(one StreamDistance stream per planner, request -> response). "
            if args.query_api == "stream"
            else "(one QueryDistance call per query). "
        )
        + (
            f"Both APIs in the same run under the same load: all {args.clients} planners "
            f"use {args.query_api} in even and {other} in odd {args.compare_window:g} s windows "
            "(one clock for all processes), during the planners-only baseline and the "
            "ingest phase alike; `query_*` are the default API's calls made during ingest, "
            "`stream_query_*` / `unary_query_*` each API's."
            if args.compare_window > 0
            else "Only the default API was measured (`--compare-window 0`)."
        ),
        "CPU per query: CPU time of the serving process (its pipeline worker excluded) and "
        "of the planner processes, sampled at the window boundaries, over the queries "
        "answered in one API's windows of the ingest phase; it includes the ingest stream's "
        "share of the serving process, the same in both APIs' windows.",
        f"{len(runs)} runs, each with a fresh server; latencies, CPU per query, the batch rate "
        "and the ack lag are medians over the runs (each run's figures are in the JSON, "
        "`runs`): "
        + "; ".join(
            f"p99 {r['query_p99_ms']:.2f} ms, batch {r['batch_points_per_s'] / 1e6:.2f} M/s"
            for r in result["runs"]
        )
        + ".",
    ]
    md = write_results(
        args.json,
        result,
        rows,
        ["metric", "value", "target", ""],
        f"Service load: {args.clients} planners at {args.query_hz:g} Hz + ingest at "
        f"{args.rate:g} pairs/s for {args.duration:g} s",
        notes,
    )
    print(md.read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
