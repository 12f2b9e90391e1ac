"""Dive-log I/O speed: write and read a 60 s dive (5 Hz pairs, 512 beams x 500 bins, PNG).

Images are sonar-like, not uniform noise: a Rayleigh floor with Gamma speckle and bright
arcs, so that PNG sizes resemble the simulator's. Writes JSON (``--json FILE``) with the
write and read wall times, pairs and file size.

    python benchmarks/log_io.py --json benchmarks/results/log_io.json
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import machine  # noqa: E402

from mapper.logs import DiveLog, DiveLogWriter  # noqa: E402
from mapper.measurements import DepthSample, DvlSample, ImuSample  # noqa: E402
from mapper.rig import default_rig  # noqa: E402
from mapper.sonar import PolarImage, SonarPair  # noqa: E402


def sonar_like(rng: np.random.Generator, n_r: int, n_b: int) -> np.ndarray:
    floor = rng.rayleigh(8.0, (n_r, n_b))
    rows = np.arange(n_r)[:, None]
    arc = np.exp(-0.5 * ((rows - rng.uniform(100, 400)) / 3.0) ** 2) * 180.0
    arc = arc * (np.abs(np.arange(n_b) - rng.uniform(100, 400)) < 60)
    speckle = rng.gamma(7.0, 1 / 7.0, (n_r, n_b))
    return np.clip((floor + arc) * speckle, 0, 255).astype(np.uint8)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--json", default=None)
    ap.add_argument("--no-background", action="store_true", help="write on the caller thread")
    ap.add_argument(
        "--work-ms", type=float, default=0.0, help="caller numpy work per pair (overlap test)"
    )
    args = ap.parse_args()
    rig = default_rig()
    h, v = rig.horizontal, rig.vertical
    n = int(round(args.duration * 5))
    rng = np.random.default_rng(0)
    imgs = [sonar_like(rng, h.n_ranges, h.n_beams) for _ in range(16)]
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "dive.bag"
        t0 = time.perf_counter()
        work = rng.normal(size=(256, 256))
        t_work = 0.0
        with DiveLogWriter(path, rig, background=not args.no_background) as w:
            for k in range(n):
                t = k / 5
                t1 = time.perf_counter()
                while time.perf_counter() - t1 < args.work_ms / 1e3:
                    work = np.tanh(work @ work.T / 256.0)
                t_work += time.perf_counter() - t1
                w.write_pair(
                    SonarPair(
                        PolarImage(imgs[k % 16], h.ranges, h.bearings, t),
                        PolarImage(imgs[(k + 7) % 16], v.ranges, v.bearings, t + 0.01),
                    )
                )
            for k in range(int(args.duration * 200)):
                w.write_imu(ImuSample(k / 200, np.zeros(3), np.array([0, 0, 9.81]), None))
            for k in range(n):
                w.write_dvl(DvlSample(k / 5, np.array([0.2, 0.0, 0.0]), True, 2.0))
            for k in range(int(args.duration * 4)):
                w.write_depth(DepthSample(k / 4, 2.0, rig.pressure.pressure_from_depth(2.0)))
        t_write = time.perf_counter() - t0
        size = path.stat().st_size
        t0 = time.perf_counter()
        with DiveLog.open(path, rig) as log:
            n_pairs = sum(1 for _ in log.pairs())
            t_pairs = time.perf_counter() - t0
            n_nav = sum(1 for _ in log.nav())
        t_read = time.perf_counter() - t0
    out = {
        "dive_duration_s": args.duration,
        "pairs": n_pairs,
        "nav_samples": n_nav,
        "image_shape": [h.n_ranges, h.n_beams],
        "bag_mb": size / 1e6,
        "background": not args.no_background,
        "caller_work_s": t_work,
        "write_wall_s": t_write,
        "write_overhead_s": t_write - t_work,
        "read_pairs_wall_s": t_pairs,
        "read_all_wall_s": t_read,
    }
    out["machine"] = machine()
    out["reference_kernel_ms"] = out["machine"]["reference_kernel_ms"]
    print(json.dumps(out, indent=2))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
