"""Run every benchmark in turn (``make bench``), each writing JSON + markdown under
``benchmarks/results/``. Run on an otherwise idle machine: they measure wall-clock time."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
SCRIPTS = [
    ["simulate.py"],
    ["fusion.py"],
    ["odometry.py"],
    ["odometry.py", "--clouds", "fused", "--json", "benchmarks/results/odometry_fused.json"],
    ["voxel_map.py"],
    ["service_load.py"],
    [
        "service_load.py",
        "--query-api",
        "unary",
        "--json",
        "benchmarks/results/service_load_unary.json",
    ],
    ["reconstruct.py"],
    ["live.py"],
    ["campaign.py"],
]


def main() -> int:
    failed = []
    for script, *args in SCRIPTS:
        name = " ".join([script, *args])
        t0 = time.perf_counter()
        print(f"== {name}", flush=True)
        code = subprocess.call([sys.executable, str(HERE / script), *args], cwd=HERE.parent)
        print(f"== {name}: exit {code} in {time.perf_counter() - t0:.0f} s", flush=True)
        if code:
            failed.append(name)
    if failed:
        print(f"failed: {', '.join(failed)}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
