"""Cost of one fusion frame pair (512 beams x 500 bins) by gate: noise-referenced vs absolute.

    python benchmarks/fusion_frame_time.py [--scene piling] [--frame 100] [--runs 150]

One simulated frame is fused ``runs`` times per configuration, the configurations
interleaved run by run so that a busy machine slows them alike. Reported: the thread CPU
time of ``OrthogonalFusion.process`` (min and median, ms) and the ``cfar`` stage of its
timings (detection and feature extraction of both images, wall ms). With ``--src DIR`` the
``mapper`` package is imported from DIR instead (e.g. an export of an older commit:
``git archive <commit> mapper hardware | tar -x -C DIR``), for before/after comparisons.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="piling")
    ap.add_argument("--frame", type=int, default=100)
    ap.add_argument("--runs", type=int, default=150)
    ap.add_argument("--src", default=str(Path(__file__).resolve().parent.parent))
    ap.add_argument("--gates", default="noise,absolute", help="gate values; 'old' = defaults")
    args = ap.parse_args(argv)
    sys.path.insert(0, args.src)
    import numpy as np

    from mapper.fusion import FusionConfig, OrthogonalFusion
    from mapper.sim.dive import simulate_dive

    dive = simulate_dive(args.scene)
    pair = dive.frame(args.frame).pair
    algos = {}
    for g in args.gates.split(","):
        cfg = FusionConfig() if g == "old" else FusionConfig(gate=g)
        algos[g] = OrthogonalFusion(dive.rig, cfg)
        for _ in range(5):
            algos[g].process(pair)
    cpu = {g: [] for g in algos}
    det = {g: [] for g in algos}
    n = {}
    for _ in range(args.runs):
        for g, a in algos.items():
            c0 = time.thread_time()
            cloud = a.process(pair)
            cpu[g].append((time.thread_time() - c0) * 1e3)
            det[g].append(cloud.timings_ms["cfar"])
            n[g] = len(cloud)
    for g in algos:
        print(
            f"{args.scene} frame {args.frame} gate={g}: {n[g]} points; process CPU min "
            f"{min(cpu[g]):.2f} median {np.median(cpu[g]):.2f} ms; detect+features wall min "
            f"{min(det[g]):.2f} median {np.median(det[g]):.2f} ms"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
