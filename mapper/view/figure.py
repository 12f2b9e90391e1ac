"""A figure of a recorded view (MCAP): the map's occupied voxels, the tracks, one fan.

``python -m mapper.view.figure VIEW.mcap OUT.png`` draws, from the last map and trajectory
messages of the recording, a top view (voxels coloured by height, the estimated,
dead-reckoned and true tracks, keyframes) beside the last Cartesian fan of the horizontal
sonar with its CFAR detections.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from mapper.view.decode import decode

TOPICS = (
    "/map/voxels",
    "/trajectory/estimated",
    "/trajectory/dead_reckoning",
    "/trajectory/truth",
    "/sonar/h/fan",
    "/sonar/h/fan/detections",
)


def last_messages(path: str | Path, topics=TOPICS) -> dict:
    """topic -> the last decoded message on it (log-time order)."""
    from mcap.reader import make_reader

    out = {}
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(topics=list(topics)):
            out[channel.topic] = (message.log_time, schema.name, schema.data, message.data)
    return {t: decode(n, d, p) for t, (_, n, d, p) in out.items()}


def grid_cells(grid) -> tuple[np.ndarray, np.ndarray]:
    """Centres (M, 3) of the cells of a decoded VoxelGrid that hold a value, and the values."""
    nx, ny = grid.column_count, grid.row_count
    v = np.frombuffer(grid.data, np.float32).reshape(-1, ny, nx)
    z, y, x = np.nonzero(np.isfinite(v))
    c = grid.cell_size
    o = grid.pose.position
    centres = np.stack(
        [o.x + (x + 0.5) * c.x, o.y + (y + 0.5) * c.y, o.z + (z + 0.5) * c.z], axis=1
    )
    return centres, v[z, y, x]


def _xy(poses) -> np.ndarray:
    return np.array([[p.position.x, p.position.y] for p in poses.poses]).reshape(-1, 2)


def draw(mcap_path: str | Path, png: str | Path, title: str | None = None) -> Path:
    """Draw the figure of the recording at ``mcap_path`` into ``png``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    m = last_messages(mcap_path)
    fig, (ax, ax_fan) = plt.subplots(1, 2, figsize=(12, 5.5), width_ratios=[1.3, 1])
    if "/map/voxels" in m:
        centres, values = grid_cells(m["/map/voxels"])
        occ = centres[values == 1.0]
        order = np.argsort(occ[:, 2])
        sc = ax.scatter(occ[order, 0], occ[order, 1], c=occ[order, 2], s=2, cmap="viridis")
        fig.colorbar(sc, ax=ax, label="occupied voxel height z (m, map frame)")
    for topic, style, label in (
        ("/trajectory/truth", "k-", "truth"),
        ("/trajectory/dead_reckoning", "C1--", "dead reckoning"),
        ("/trajectory/estimated", "C3-", "estimated (pose graph)"),
    ):
        if topic in m:
            xy = _xy(m[topic])
            ax.plot(xy[:, 0], xy[:, 1], style, lw=1.5, label=label)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, map)")
    ax.set_ylabel("y (m, map)")
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title or "map voxels and tracks (from the MCAP)")
    if "/sonar/h/fan" in m:
        img = m["/sonar/h/fan"]
        px = np.frombuffer(img.data, np.uint8).reshape(img.height, img.step)[:, : img.width]
        ax_fan.imshow(px, cmap="copper")
        det = m.get("/sonar/h/fan/detections")
        if det is not None and det.points:
            pts = np.array([[p.x, p.y] for p in det.points[0].points]).reshape(-1, 2)
            ax_fan.plot(pts[:, 0], pts[:, 1], "c.", ms=2, label="CFAR detections")
            ax_fan.legend(loc="lower right", fontsize=8)
        ax_fan.set_title("horizontal sonar, Cartesian fan (last frame)")
        ax_fan.set_axis_off()
    fig.tight_layout()
    png = Path(png)
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return png


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit("usage: python -m mapper.view.figure VIEW.mcap OUT.png")
    print(draw(sys.argv[1], sys.argv[2]))
