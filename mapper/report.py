"""The dive report: PNG figures a person can look at, and ``report.md`` tying them together.

Views follow the paper's Figs. 6-8: isometric, top and side, points coloured by height, with the
true structure in grey when the log carries a scene. Units on every axis are metres, map frame.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from mpl_toolkits.mplot3d.art3d import Poly3DCollection  # noqa: E402

_MAX_SCATTER = 60_000


@dataclass
class ReportData:
    """Everything the report shows. Poses are (M, 4, 4) ``T_map_body``; points (N, 3) map frame."""

    title: str
    points: np.ndarray
    trajectory: tuple[np.ndarray, np.ndarray]
    dead_reckoning: tuple[np.ndarray, np.ndarray] | None = None
    ground_truth: tuple[np.ndarray, np.ndarray] | None = None
    structure: tuple[np.ndarray, np.ndarray] | None = None  # (vertices, triangles)
    metrics: Mapping[str, float] = field(default_factory=dict)
    stage_ms: Mapping[str, float] = field(default_factory=dict)
    summary: Mapping[str, str] = field(default_factory=dict)
    artefacts: Sequence[str] = ()


def _subsample(points: np.ndarray, n: int = _MAX_SCATTER) -> np.ndarray:
    if len(points) <= n:
        return points
    idx = np.random.default_rng(0).choice(len(points), n, replace=False)
    return points[idx]


def _bounds(points: np.ndarray, structure) -> tuple[np.ndarray, np.ndarray]:
    clouds = [points] if len(points) else []
    if structure is not None:
        clouds.append(structure[0])
    allp = np.vstack(clouds) if clouds else np.zeros((1, 3))
    lo, hi = np.percentile(allp, 0.5, axis=0), np.percentile(allp, 99.5, axis=0)
    pad = 0.05 * float(np.max(hi - lo) + 1e-6)
    return lo - pad, hi + pad


def _structure_polys(structure, axes: tuple[int, ...] | None = None):
    v, t = structure
    return v[t] if axes is None else v[t][:, :, list(axes)]


def _views(data: ReportData, out: Path) -> list[str]:
    pts = _subsample(data.points)
    lo, hi = _bounds(pts, data.structure)
    z = pts[:, 2] if len(pts) else np.zeros(0)
    norm = plt.Normalize(*(np.percentile(z, [1, 99]) if len(z) else (0, 1)))
    names = []

    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d")
    if data.structure is not None:
        coll = Poly3DCollection(
            _structure_polys(data.structure), facecolor=(0.6, 0.6, 0.6, 0.25), edgecolor="none"
        )
        ax.add_collection3d(coll)
    sc = ax.scatter(
        pts[:, 0], pts[:, 1], pts[:, 2], c=z, cmap="viridis", norm=norm, s=1.5, depthshade=False
    )
    ax.set(
        xlim=(lo[0], hi[0]),
        ylim=(lo[1], hi[1]),
        zlim=(lo[2], hi[2]),
        xlabel="x (m)",
        ylabel="y (m)",
        zlabel="z (m)",
    )
    ax.set_box_aspect(np.maximum(hi - lo, 1e-3))
    ax.view_init(elev=25, azim=-60)
    fig.colorbar(sc, ax=ax, shrink=0.6, label="height z (m)")
    ax.set_title(f"{data.title}: isometric view")
    fig.tight_layout()
    fig.savefig(out / "view_isometric.png", dpi=110)
    plt.close(fig)
    names.append("view_isometric.png")

    for name, (a, b), label in (
        ("view_top.png", (0, 1), "top view (x-y)"),
        ("view_side.png", (0, 2), "side view (x-z)"),
    ):
        fig, ax = plt.subplots(figsize=(7, 6))
        if data.structure is not None:
            from matplotlib.collections import PolyCollection

            polys = _structure_polys(data.structure, (a, b))
            ax.add_collection(
                PolyCollection(polys, facecolor=(0.6, 0.6, 0.6, 0.15), edgecolor="none")
            )
        sc = ax.scatter(pts[:, a], pts[:, b], c=z, cmap="viridis", norm=norm, s=1.0)
        ax.set(
            xlim=(lo[a], hi[a]),
            ylim=(lo[b], hi[b]),
            xlabel="xyz"[a] + " (m)",
            ylabel="xyz"[b] + " (m)",
        )
        ax.set_aspect("equal")
        fig.colorbar(sc, ax=ax, shrink=0.8, label="height z (m)")
        ax.set_title(f"{data.title}: {label}")
        fig.tight_layout()
        fig.savefig(out / name, dpi=110)
        plt.close(fig)
        names.append(name)
    return names


def _trajectory_figure(data: ReportData, out: Path) -> str:
    fig, (ax, axz) = plt.subplots(1, 2, figsize=(12, 5), gridspec_kw={"width_ratios": [3, 2]})
    series = [("optimised", data.trajectory, "C0")]
    if data.dead_reckoning is not None:
        series.insert(0, ("dead reckoning", data.dead_reckoning, "C3"))
    if data.ground_truth is not None:
        series.insert(0, ("ground truth", data.ground_truth, "k"))
    for label, (stamps, poses), colour in series:
        if len(poses) == 0:
            continue
        p = poses[:, :3, 3]
        ax.plot(p[:, 0], p[:, 1], color=colour, lw=1.2, label=label)
        axz.plot(stamps - stamps[0], -p[:, 2], color=colour, lw=1.2, label=label)
    if data.structure is not None:
        v = data.structure[0]
        ax.scatter(v[:, 0], v[:, 1], s=0.3, color="0.6", label="structure")
    ax.set(xlabel="x (m)", ylabel="y (m)", title="trajectory, top view")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(loc="best", fontsize=8)
    axz.set(xlabel="time (s)", ylabel="depth (m)", title="depth")
    axz.invert_yaxis()
    fig.tight_layout()
    fig.savefig(out / "trajectory.png", dpi=110)
    plt.close(fig)
    return "trajectory.png"


def write_report(data: ReportData, out_dir: str | Path) -> Path:
    """Write the PNG figures and ``report.md`` into ``out_dir``; returns the report path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    figures = _views(data, out)
    figures.append(_trajectory_figure(data, out))
    lines = [f"# {data.title}", ""]
    if data.summary:
        lines += ["| item | value |", "|---|---|"]
        lines += [f"| {k} | {v} |" for k, v in data.summary.items()]
        lines.append("")
    if data.metrics:
        lines += ["## Accuracy against ground truth", "", "| metric | value |", "|---|---|"]
        lines += [f"| {k} | {v:.4g} |" for k, v in data.metrics.items()]
        lines.append("")
    lines += ["## Reconstruction", ""]
    lines += [f"![{f[:-4]}]({f})" for f in figures[:3]]
    lines += ["", "## Trajectory", "", f"![trajectory]({figures[3]})", ""]
    if data.stage_ms:
        lines += ["## Per-stage timing (median per call)", "", "| stage | ms |", "|---|---|"]
        lines += [f"| {k} | {v:.3f} |" for k, v in data.stage_ms.items()]
        lines.append("")
    if data.artefacts:
        lines += ["## Files", ""] + [f"- `{a}`" for a in data.artefacts] + [""]
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path
