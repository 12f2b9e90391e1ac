"""The site report: ``site.png`` (top view of the merged map with every dive's path, its
fix and the registrations between dives) and ``report.md`` (per-dive and per-registration
tables). Site frame, metres."""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from mapper.eval.trajectory import read_tum  # noqa: E402
from mapper.transforms import yaw_of  # noqa: E402

_MAX_VOXELS = 80_000


def _figure(result, site, out: Path) -> str:
    fig, ax = plt.subplots(figsize=(9, 8))
    occ = site.occupied_points()
    if len(occ) > _MAX_VOXELS:
        occ = occ[np.random.default_rng(0).choice(len(occ), _MAX_VOXELS, replace=False)]
    if len(occ):
        sc = ax.scatter(occ[:, 0], occ[:, 1], c=occ[:, 2], s=0.4, cmap="Greys_r", alpha=0.6)
        fig.colorbar(sc, ax=ax, shrink=0.7, label="occupied voxel z (m)")
    starts = {}
    for k, (name, fix, T) in enumerate(zip(result.dives, result.fixes, result.poses, strict=True)):
        colour = f"C{k % 10}"
        _, traj = read_tum(result.out_dir / "trajectories" / f"{name}.tum")
        p = traj[:, :3, 3]
        ax.plot(p[:, 0], p[:, 1], color=colour, lw=1.2, label=name)
        ax.plot(*p[0, :2], "o", color=colour, ms=6)
        # where the fix alone would have put the dive's start
        f0 = fix @ np.linalg.inv(T) @ traj[0]
        ax.plot(*f0[:2, 3], "x", color=colour, ms=8, mew=2)
        starts[k] = p[0, :2]
    for m in result.pairs:
        a, b = starts[m.i], starts[m.j]
        style = (
            dict(color="g", lw=0.8, alpha=0.7) if m.accepted else dict(color="r", lw=0.8, ls=":")
        )
        ax.plot([a[0], b[0]], [a[1], b[1]], **style)
    ax.set(xlabel="x (m, east)", ylabel="y (m, north)",
           title="site map: dives (o start, x start by its fix alone), registrations "
                 "(green used, red dropped)")  # fmt: skip
    ax.title.set_fontsize(9)
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(loc="upper right", fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(out / "site.png", dpi=110)
    plt.close(fig)
    return "site.png"


def write_site_report(result, site) -> Path:
    """Write ``site.png`` and ``report.md`` into the merge's output folder."""
    out = result.out_dir
    figure = _figure(result, site, out)
    lines = [f"# Site map of {len(result.dives)} dives", ""]
    lines += ["| item | value |", "|---|---|"]
    lines += [f"| frames integrated | {result.frames} |"]
    lines += [f"| {k} | {v} |" for k, v in result.map_stats.items() if isinstance(v, int | float)]
    lines += [f"| {k} | {v:.1f} |" for k, v in result.stage_s.items()]
    lines += [f"| peak memory (MB), merge / workers | {result.peak_rss_mb:.0f} / "
              f"{result.peak_rss_children_mb:.0f} |", ""]  # fmt: skip
    lines += [f"![site]({figure})", "", "## Dives", ""]
    lines += ["| dive | fix x, y (m) | fix heading (deg) | site x, y (m) | heading (deg) | "
              "moved from fix (m) |", "|---|---|---|---|---|---|"]  # fmt: skip
    for name, fx, T in zip(result.dives, result.fixes, result.poses, strict=True):
        yaw, fyaw = math.degrees(yaw_of(T)), math.degrees(yaw_of(fx))
        moved = float(np.linalg.norm(T[:3, 3] - fx[:3, 3]))
        lines.append(f"| {name} | {fx[0, 3]:.2f}, {fx[1, 3]:.2f} | {fyaw:.1f} | "
                     f"{T[0, 3]:.2f}, {T[1, 3]:.2f} | {yaw:.1f} | {moved:.2f} |")  # fmt: skip
    lines += ["", "## Dive pairs", ""]
    lines += [
        "| dives | aligned | fitness | RMSE (m) | ambiguity | segment matches used | why not |",
        "|---|---|---|---|---|---|---|",
    ]
    for p in result.pairs:
        seg = [m for m in result.matches if (m.i, m.j) == (p.i, p.j)]
        n_used = sum(m.accepted for m in seg)
        lines.append(f"| {result.dives[p.i]} - {result.dives[p.j]} | {'yes' if p.accepted else 'no'} | "
                     f"{p.fitness:.2f} | {p.inlier_rmse_m:.3f} | {p.ambiguity:.2f} | "
                     f"{n_used} of {len(seg)} | {p.why} |")  # fmt: skip
    if result.notes:
        lines += ["", "## Left out", ""] + [f"- {n}" for n in result.notes]
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path
