"""End-to-end throughput: a simulated 10-minute pier dive (5 Hz, both sonars) through
``mapper reconstruct``. Writes ``{"dive_s", "wall_s", "realtime_factor", "stage_ms"}``.

The simulated log is cached under ``benchmarks/results/cache/`` (simulation is not part of the
measured time; it has its own benchmark, ``benchmarks/simulate.py``).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import RESULTS, write_results  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--json", default=str(RESULTS / "reconstruct.json"))
    ap.add_argument("--duration", type=float, default=600.0, help="dive length (s)")
    ap.add_argument("--scene", default="pier")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    from mapper.reconstruct import reconstruct
    from mapper.sim.dive import simulate_dive
    from mapper.sim.record import write_dive

    cache = RESULTS / "cache"
    cache.mkdir(parents=True, exist_ok=True)
    bag = cache / f"{args.scene}_{int(args.duration)}s_seed{args.seed}.bag"
    if not bag.exists():
        print(f"simulating {args.duration:.0f} s {args.scene} dive into {bag} ...", flush=True)
        dive = simulate_dive(args.scene, duration_s=args.duration, seed=args.seed)
        write_dive(dive, bag, overwrite=True, progress=True, workers=2)
    with tempfile.TemporaryDirectory() as tmp:
        result = reconstruct(bag, tmp, progress=True, write_frame_clouds=True)
    payload = {
        "scene": args.scene,
        "frames": result.frames,
        "points": result.points,
        "dive_s": result.dive_s,
        "wall_s": result.wall_s,
        "realtime_factor": result.realtime_factor,
        "stage_ms": result.stage_ms,
        "metrics": result.metrics,
    }
    rows = [
        ["dive (s)", f"{result.dive_s:.1f}"],
        ["wall (s)", f"{result.wall_s:.1f}"],
        ["real-time factor", f"{result.realtime_factor:.2f}"],
        ["frames", result.frames],
    ] + [[f"stage {k} (median ms)", f"{v:.2f}"] for k, v in result.stage_ms.items()]
    md = write_results(
        args.json,
        payload,
        rows,
        ["quantity", "value"],
        f"Reconstruction throughput: {args.scene} dive",
    )
    print(md.read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
