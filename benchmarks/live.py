"""Live latency: from a sonar ping's arrival to its voxels being queryable through gRPC.

A real ``mapper live`` process (the command a pilot runs) reads emulated devices on loopback:
two Oculus heads (TCP, version-2 pings of a simulated pier dive, both at ``rate`` Hz), an A50
DVL (TCP), a VN-100 IMU (binary output on a pseudo-terminal) and the autopilot's depth over
MAVLink UDP, every device clock running in real time. This process runs the emulators and a
gRPC client that reads ``GetStats`` every 20 ms: when ``last_update_stamp`` shows a new
frame, its latency is the read's time minus the time the later of the frame's two pings was
sent (the emulators record each ping's send time; loopback adds microseconds). The reads
bound the resolution to 20 ms, and a frame published within the same 20 ms as the next one
is seen only through it (counted as ``frames_unobserved``). ``mapper live`` publishes a map
version at most every ``--publish-interval`` s (default 0.05).

CPU per frame: the ``mapper live`` process's user + system time (``/proc/<pid>/stat``, all
its threads, and its child processes': the fusion child) over the measured window, divided
by the frames integrated in it. The first ``--warmup`` seconds of each rate are not
measured (the pipeline's first frames compile and warm caches).

A frame is queryable when it is carved ahead of its navigation (``mapper live --preview``,
the default): at the pose the navigation predicts, as soon as its pings are each other's
nearest so far. ``mapper live`` reports at its end how many frames it carved so, how many
the map moved when their navigation came, and how far (``previewed``, ``preview_moved``,
``preview_shift_*_cm`` in each row).

JSON: ``rows`` = ``[{"rate_hz", "latency_p50_ms", "latency_p99_ms", "cpu_ms_per_frame",
"frames", "preview", ...}]`` (``preview`` false: the ``--ordered-rates`` rows, measured
with ``mapper live --no-preview``, where a frame is carved once its navigation has come);
the target is p99 <= 200 ms at 10 Hz.
"""

from __future__ import annotations

import argparse
import os
import re
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import RESULTS, write_results  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
POLL_S = 0.02  # GetStats every 20 ms: the latency's resolution


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rig_text(devices: dict[str, str]) -> str:
    """The built-in rig file with its ``[<sensor>.device]`` tables replaced by ``devices``
    (section -> TOML body)."""
    text = (REPO / "hardware" / "bluerov2_heavy.toml").read_text()
    for section, body in devices.items():
        pattern = rf"\[{re.escape(section)}\.device\]\n(?:[^\[\n][^\n]*\n|\n)*"
        text, n = re.subn(pattern, f"[{section}.device]\n{body}\n", text)
        assert n == 1, section
    return text


class SendLog:
    """Wraps an Oculus emulator's ping encoder to record each ping's send time (host s)."""

    def __init__(self, emulator) -> None:
        self.times: list[float] = []
        encode = emulator._next_ping

        def timed(fire):
            data = encode(fire)
            self.times.append(time.time())
            return data

        emulator._next_ping = timed


def _cpu_s(pid: int) -> float:
    """User + system CPU (s) of ``pid`` and its running descendants (the fusion child)."""
    total = 0.0
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        total = (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
        for task in Path(f"/proc/{pid}/task").iterdir():
            for child in (task / "children").read_text().split():
                total += _cpu_s(int(child))
    except (FileNotFoundError, ProcessLookupError):
        pass  # a child that ended between the listing and the read
    return total


_PREVIEWS = re.compile(
    r"(\d+) frames carved ahead of their navigation, (\d+) moved when it came, (\d+) withdrawn"
    r"(?: \(content shift cm: median ([\d.]+), p99 ([\d.]+), max ([\d.]+)\))?"
)


def _previews(output: str) -> dict:
    """What ``mapper live`` says at the end of the frames it carved at a predicted pose:
    how many, how many the map moved when their navigation came, and how far the
    navigation moved their content (cm), over the whole session."""
    m = _PREVIEWS.search(output)
    if m is None:
        return {}
    keys = ("previewed", "preview_moved", "preview_withdrawn")
    out = {k: int(v) for k, v in zip(keys, m.groups()[:3], strict=True)}
    if m.group(4) is not None:
        out.update(preview_shift_median_cm=float(m.group(4)),
                   preview_shift_p99_cm=float(m.group(5)),
                   preview_shift_max_cm=float(m.group(6)))  # fmt: skip
    return out


def _rate(samples) -> float:
    return (len(samples) - 1) / (samples[-1].stamp - samples[0].stamp)


def measure(
    rate_hz: float, seconds: float, warmup: float, dive, pairs, nav, preview: bool = True
) -> dict:
    from mapper.client import MapperClient
    from mapper.devices.emulators.a50 import A50Emulator
    from mapper.devices.emulators.autopilot import AutopilotEmulator
    from mapper.devices.emulators.vn100 import Vn100Emulator
    from mapper.devices.oculus_emulator import OculusEmulator
    from mapper.measurements import DepthSample, DvlSample, ImuSample

    work = Path(tempfile.mkdtemp(prefix="mapper_live_bench_"))
    status = _free_udp_port()
    heads = [
        OculusEmulator(1032, 1, images=[p.horizontal for p in pairs], rate_hz=rate_hz,
                       status_port=status, bearing_sign=dive.rig.horizontal.bearing_sign),
        OculusEmulator(1042, 2, images=[p.vertical for p in pairs], rate_hz=rate_hz,
                       status_port=status, bearing_sign=dive.rig.vertical.bearing_sign),
    ]  # fmt: skip
    sends = [SendLog(h) for h in heads]
    for h in heads:
        h.start()
    imu = [s for s in nav if isinstance(s, ImuSample)]
    dvl = [s for s in nav if isinstance(s, DvlSample)]
    depth = [s for s in nav if isinstance(s, DepthSample)]
    a50 = A50Emulator(dvl, rate_hz=_rate(dvl), clock="real").start()
    vn100 = Vn100Emulator(imu, work / "vn100", output="binary", rate_hz=_rate(imu),
                          clock="real").start()  # fmt: skip
    mav = _free_udp_port()
    rig = work / "rig.toml"
    rig.write_text(rig_text({
        "sonar.horizontal": f'kind = "oculus"\naddress = "127.0.0.1:{heads[0].port}"',
        "sonar.vertical": f'kind = "oculus"\naddress = "127.0.0.1:{heads[1].port}"',
        "dvl": f'kind = "a50"\naddress = "{a50.address}"',
        "imu": f'kind = "vn100"\nport = "{work / "vn100"}"\nbaud = 115200',
        "pressure": f'kind = "mavlink"\nurl = "udpin:127.0.0.1:{mav}"',
    }))  # fmt: skip
    port = _free_tcp_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "mapper.cli", "live", "--rig", str(rig), "--address",
         f"127.0.0.1:{port}", "--map-dir", str(work / "maps"),
         "--preview" if preview else "--no-preview"],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True)
    reader.start()
    autopilot = AutopilotEmulator(depth, mav, rate_hz=_rate(depth), clock="real")
    client = MapperClient(f"127.0.0.1:{port}", timeout=5)
    latencies: list[float] = []
    observed = frames0 = frames1 = 0
    try:
        t0 = time.monotonic()
        while True:
            assert proc.poll() is None, "".join(lines)
            try:
                if client.health() == "SERVING":
                    break
            except Exception:  # noqa: BLE001 - not up yet
                pass
            assert time.monotonic() - t0 < 120, "mapper live did not start"
            time.sleep(0.2)
        autopilot.start()
        seen: list[tuple[float, float]] = []  # (host time, last_update_stamp)
        done = threading.Event()

        def follow() -> None:  # WatchUpdates costs the server more: it sends every voxel
            while not done.wait(POLL_S):
                try:
                    seen.append((time.time(), client.stats()["last_update_stamp"]))
                except Exception:  # noqa: BLE001 - the server is going away
                    return

        threading.Thread(target=follow, daemon=True).start()
        time.sleep(warmup)
        cpu0, frames0 = _cpu_s(proc.pid), client.stats()["frames_integrated"]
        t_measure = time.time()
        time.sleep(seconds)
        th, tv = np.array(sends[0].times), np.array(sends[1].times)
        last_stamp = 0.0
        for now, stamp in list(seen):
            if stamp > last_stamp and now >= t_measure:
                k = int(np.argmin(np.abs(th - stamp)))
                j = int(np.argmin(np.abs(tv - th[k])))
                latencies.append(now - max(th[k], tv[j]))
                observed += 1
            last_stamp = max(last_stamp, stamp)
        cpu1, frames1 = _cpu_s(proc.pid), client.stats()["frames_integrated"]
        done.set()
    finally:
        client.close()
        proc.terminate()
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            proc.kill()
        for emu in (a50, vn100, autopilot):
            emu.close()
        for h in heads:
            h.stop()
        reader.join(10)
    frames = frames1 - frames0
    lat = np.array(latencies) * 1e3
    return {
        "rate_hz": rate_hz,
        "preview": preview,
        "latency_p50_ms": round(float(np.percentile(lat, 50)), 1),
        "latency_p99_ms": round(float(np.percentile(lat, 99)), 1),
        "latency_max_ms": round(float(lat.max()), 1),
        "cpu_ms_per_frame": round(1e3 * (cpu1 - cpu0) / max(frames, 1), 1),
        "frames": frames,
        "frames_observed": observed,
        "frames_unobserved": max(frames - observed, 0),
        "measured_s": seconds,
        **_previews("".join(lines)),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", default=str(RESULTS / "live.json"))
    ap.add_argument("--rates", type=float, nargs="+", default=[5.0, 10.0])
    ap.add_argument("--seconds", type=float, default=40.0, help="measured time per rate (s)")
    ap.add_argument("--warmup", type=float, default=10.0, help="unmeasured start (s)")
    ap.add_argument(
        "--ordered-rates",
        type=float,
        nargs="*",
        default=[10.0],
        help="rates also measured with --no-preview (frames carved once placed in time order)",
    )
    args = ap.parse_args()

    from mapper.sim.dive import simulate_dive

    dive = simulate_dive("pier", duration_s=args.warmup + args.seconds + 30, seed=3)
    pairs = [dive.frame(i, truth=False).pair for i in range(40)]  # each head cycles them
    nav = list(dive.nav_samples())
    load_before = os.getloadavg()[0]
    rows = []
    runs = [(rate, True) for rate in args.rates] + [(rate, False) for rate in args.ordered_rates]
    for rate, preview in runs:
        print(f"== {rate:g} Hz per sonar, preview {'on' if preview else 'off'}: "
              f"{args.warmup:g} s warm-up, {args.seconds:g} s measured", flush=True)  # fmt: skip
        rows.append(measure(rate, args.seconds, args.warmup, dive, pairs, nav, preview))
        print(rows[-1], flush=True)
    payload = {"rows": rows, "load_avg_1min_before": load_before,
               "load_avg_1min_after": os.getloadavg()[0], "target_p99_ms_at_10_hz": 200.0}  # fmt: skip
    md = write_results(
        args.json,
        payload,
        [
            [
                r["rate_hz"],
                "on" if r["preview"] else "off",
                r["latency_p50_ms"],
                r["latency_p99_ms"],
                r["latency_max_ms"],
                r["cpu_ms_per_frame"],
                r["frames"],
                r["frames_unobserved"],
                f"{r.get('preview_moved', '-')} / {r.get('previewed', '-')}",
                r.get("preview_shift_p99_cm", "-"),
            ]
            for r in rows
        ],  # fmt: skip
        [
            "rate per sonar (Hz)",
            "preview",
            "latency p50 (ms)",
            "p99 (ms)",
            "max (ms)",
            "CPU per frame (ms)",
            "frames",
            "unobserved",
            "previews moved / carved",
            "preview shift p99 (cm)",
        ],  # fmt: skip
        "Live latency: ping arrival to voxels queryable over gRPC (mapper live, emulated devices)",
        [
            f"1-min load {load_before:.1f} before, {payload['load_avg_1min_after']:.1f} after. "
            "Latency: GetStats read every 20 ms; the later ping of each pair's send time to the "
            "read that shows the frame. CPU: the mapper live process, all threads (its drivers, "
            "the pipeline, the gRPC server answering those reads), and its fusion child. "
            "Previews (whole session, warm-up included): frames carved at the pose navigation "
            "predicted, before their navigation had come; moved: those the map re-placed when "
            "it came (content shift >= half a voxel); shift: how far navigation moved their "
            "content (translation plus rotation at the sonar's reach)."
        ],  # fmt: skip
    )
    print(md.read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
