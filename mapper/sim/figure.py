"""Figure of one simulated horizontal + vertical image pair, as the pilot sees them.

python -m mapper.sim.figure --scene pier --time 20 --out docs/figures/sim_pair_pier.png
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from mapper.sim.dive import DIVES, SimFrame, SimulatedDive, simulate_dive
from mapper.sonar import polar_to_cartesian_image


def pair_figure(dive: SimulatedDive, frame: SimFrame, path: str | Path, dpi: int = 110) -> Path:
    """Write a PNG with the horizontal (left) and vertical (right) images of ``frame`` on
    Cartesian fans: horizontal x forward / y to port on the left; vertical x forward /
    up on the left (its bearing is elevation)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(13, 5.6), constrained_layout=True)
    titles = (
        f"horizontal ({dive.rig.horizontal.model}): range x bearing",
        f"vertical ({dive.rig.vertical.model}): range x elevation",
    )
    labels = ("y (m, port +)", "z (m, up +)")
    for ax, img, title, lab in zip(
        axes, (frame.pair.horizontal, frame.pair.vertical), titles, labels, strict=True
    ):
        cart, ext = polar_to_cartesian_image(img, pixel_size=img.range_resolution / 2)
        ax.set_facecolor("black")
        ax.imshow(cart, extent=ext, cmap="copper", vmin=0, vmax=255, interpolation="nearest")
        ax.set_title(title, fontsize=10)
        ax.set_xlabel(lab)
        ax.set_ylabel("x, forward (m)")
        ax.set_xlim(ext[0], ext[1])
    pitch = math.degrees(dive.rig.pitch_rad)
    fig.suptitle(
        f"simulated {dive.spec.scene} dive, t = {frame.stamp:.1f} s, sonar pitch {pitch:.0f} deg, "
        f"{img.shape[1]} beams x {img.shape[0]} bins",
        fontsize=11,
    )
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi, facecolor="white")
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="figure of one simulated sonar image pair")
    ap.add_argument("--scene", default="pier", choices=sorted(DIVES))
    ap.add_argument("--time", type=float, default=20.0, help="dive time of the frame (s)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    dive = simulate_dive(args.scene, seed=args.seed)
    k = int(np.argmin(np.abs(dive.frame_stamps - args.time)))
    print(pair_figure(dive, dive.frame(k, truth=False), args.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
