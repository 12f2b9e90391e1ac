"""Map safety: what a planner reads off the map, per scene and display gain.

    python benchmarks/map_safety.py --json benchmarks/results/map_safety.json
        [--scenes piling bop pier mooring] [--gains -10 -5 0 5] [--frames 120]

Each scene's built-in dive is simulated once per frame (the detected power, before the
display) and shown at every display gain, so the rows of one scene differ by the display
alone: same poses, same speckle, same noise. Every pair goes through the default
``DivePipeline`` (fusion, then the map with free-space carving) placed at its TRUE pose, so
the rows measure detection, fusion and the map, not navigation (the pose graph's own
figures are in ``benchmarks/odometry.py``).

Row keys, over the frames of the run:

* ``mae_cm`` / ``rmse_cm``: every fused point's distance to the nearest true surface (the
  whole scene: structure, seabed, the water surface); ``outliers_05m_fraction``: the share
  of points more than 0.5 m from it.
* ``completeness``: the share of the structure surface seen by both sonars (the
  simulator's per-pixel truth) with a fused point within 5 cm.
* ``obstacle_free_fraction``: over surface samples (2 cm apart) of the structure in view,
  the share whose voxel the map reports FREE; ``thin_obstacle_free_fraction`` the same over
  the thin structure (at most 5 cm across: lines, chains); ``obstacle_occupied_fraction``
  the share reported OCCUPIED. In view: in range and inside the aperture of either sonar,
  facing it and not occluded, in at least one evaluated frame (every ``VIEW_STRIDE``-th).
* ``free_water_occupied_fraction``: over the voxels the map knows (FREE or OCCUPIED) whose
  centre is in the water at least ``WATER_CLEARANCE_M`` from every surface, the share
  reported OCCUPIED.

Targets on every row: obstacle_free_fraction <= 0.01, thin_obstacle_free_fraction <= 0.02,
free_water_occupied_fraction <= 0.02, completeness >= 0.5, outliers_05m_fraction <= 0.003.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from _common import write_results  # noqa: E402
from fusion import seen_by_both, voxel_down  # noqa: E402

from mapper.eval.surface import surface_metrics  # noqa: E402
from mapper.logs.codec import decode_image, encode_image  # noqa: E402
from mapper.pipeline import DivePipeline, PipelineConfig  # noqa: E402
from mapper.sim.dive import simulate_dive  # noqa: E402
from mapper.sonar import SonarPair, cartesian_to_spherical  # noqa: E402
from mapper.transforms import apply, invert  # noqa: E402
from mapper.voxel import FREE, OCCUPIED, UNKNOWN  # noqa: E402

SCENES = ("piling", "bop", "pier", "mooring")
PING_FORMAT = "jpeg"  # what the public Oculus driver records; the figure shows this row
GAINS_DB = (-10.0, -5.0, 0.0, 5.0)
SAMPLE_SPACING_M = 0.02
VIEW_STRIDE = 3
WATER_CLEARANCE_M = 0.3
TARGETS = {
    "obstacle_free_fraction": ("<=", 0.01),
    "thin_obstacle_free_fraction": ("<=", 0.02),
    "free_water_occupied_fraction": ("<=", 0.02),
    "completeness": (">=", 0.5),
    "outliers_05m_fraction": ("<=", 0.003),
}


def rendered_frames(dive, indices, progress: bool) -> list:
    """The frames before the display (:class:`mapper.sim.dive.FramePower`)."""
    it = indices
    if progress:
        from tqdm import tqdm

        it = tqdm(indices, desc=f"rendering {dive.spec.scene}", unit="frame")
    return [dive.frame_power(int(k)) for k in it]


def samples_in_view(scene, samples, frames, rig) -> np.ndarray:
    """(N,) bool: samples inside either sonar's fan, facing it and unoccluded, in at least
    one of ``frames``."""
    pts, nrm = samples.points, samples.normals
    seen = np.zeros(len(pts), bool)
    for f in frames:
        for T_mb, sonar, T_bs in (
            (f.T_map_body_h, rig.horizontal, rig.T_body_horizontal),
            (f.T_map_body_v, rig.vertical, rig.T_body_vertical),
        ):
            idx = np.flatnonzero(~seen)
            if len(idx) == 0:
                return seen
            T = T_mb @ T_bs
            r, th, ph = cartesian_to_spherical(apply(invert(T), pts[idx]))
            ok = (r <= sonar.range_m) & (r >= sonar.ranges[0])
            ok &= np.abs(th) <= sonar.horizontal_aperture_rad / 2
            ok &= np.abs(ph) <= sonar.vertical_aperture_rad / 2
            to_sonar = T[:3, 3] - pts[idx]
            ok &= np.einsum("ij,ij->i", nrm[idx], to_sonar) > 0
            idx, r = idx[ok], r[ok]
            if len(idx) == 0:
                continue
            d = -to_sonar[ok] / r[:, None]
            t, _, _ = scene.intersect(np.broadcast_to(T[:3, 3], d.shape), d)
            seen[idx[t >= r - 0.01]] = True
    return seen


def water_voxels_occupied(m, scene) -> tuple[float, int]:
    """Share of known voxels in clear water reported OCCUPIED, and their number."""
    occ = m.occupied_points()
    free = m.free_points()
    pts = np.vstack([occ, free])
    is_occ = np.r_[np.ones(len(occ), bool), np.zeros(len(free), bool)]
    water = scene.sdf(pts) >= WATER_CLEARANCE_M
    n = int(water.sum())
    return (float(is_occ[water].mean()) if n else float("nan")), n


def as_recorded(pair: SonarPair, ping_format: str) -> SonarPair:
    """``pair`` as a log gives it back: each image through the recording's codec (``jpeg``:
    quality 80, what the public Oculus driver records; ``png`` is lossless; ``none``: the
    images as displayed, never encoded)."""
    if ping_format == "none":
        return pair
    images = [
        dataclasses.replace(im, intensities=decode_image(encode_image(im.intensities, ping_format)))
        for im in (pair.horizontal, pair.vertical)
    ]
    return SonarPair(*images)


def run_scene(
    name: str, gains, n_frames: int, seed: int, progress: bool, ping_format: str = "jpeg"
) -> list[dict]:
    dive = simulate_dive(name, seed=seed)
    rig = dive.rig
    idx = np.unique(np.linspace(0, dive.n_frames - 1, n_frames).round().astype(int))
    t0 = time.perf_counter()
    powers = rendered_frames(dive, idx, progress)
    render_s = time.perf_counter() - t0
    sid = dive.scene.structure_ids
    base = [fp.displayed(dive.image_model) for fp in powers]
    ref = voxel_down(np.vstack([seen_by_both(f, rig, sid) for f in base]))
    samples = dive.scene.surface_samples(SAMPLE_SPACING_M)
    in_view = samples_in_view(dive.scene, samples, base[::VIEW_STRIDE], rig)
    labels = dive.scene.labels
    rows = []
    for g in gains:
        model = dataclasses.replace(dive.image_model, display_gain_db=float(g))
        pipe = DivePipeline(rig, PipelineConfig())
        clouds, map_ms, fuse_ms = [], [], []
        for fp in powers:
            f = fp.displayed(model)
            res = pipe.add_pair(as_recorded(f.pair, ping_format), T_map_body=f.T_map_body_h)
            clouds.append(apply(f.T_map_body_h, res.cloud.points))
            map_ms.append(res.timings_ms["map_ms"])
            fuse_ms.append(res.timings_ms["fusion_ms"])
        pts = np.vstack(clouds)
        err = np.abs(dive.scene.sdf(pts)) if len(pts) else np.zeros(0)
        cm = surface_metrics(pts, dive.scene.sdf, ref, radius=0.05) if len(pts) else {}
        m = pipe.map
        st = m.occupancy(samples.points[in_view])
        thin = samples.thin[in_view]
        water_occ, n_water = water_voxels_occupied(m, dive.scene)
        per_object = {}
        for pid in np.unique(samples.primitive_id[in_view]):
            sel = samples.primitive_id[in_view] == pid
            per_object.setdefault(labels[pid], []).append(st[sel])
        row = {
            "scene": name,
            "gain_db": float(g),
            "poses": "true",
            "ping_format": ping_format,
            "frames": len(powers),
            "points": int(len(pts)),
            "mae_cm": float(err.mean() * 100) if len(err) else float("nan"),
            "rmse_cm": float(np.sqrt((err**2).mean()) * 100) if len(err) else float("nan"),
            "outliers_05m_fraction": float((err > 0.5).mean()) if len(err) else float("nan"),
            "completeness": float(cm.get("completeness", 0.0)),
            "obstacle_free_fraction": float((st == FREE).mean()) if len(st) else float("nan"),
            "thin_obstacle_free_fraction": (
                float((st[thin] == FREE).mean()) if thin.any() else float("nan")
            ),
            "obstacle_occupied_fraction": (
                float((st == OCCUPIED).mean()) if len(st) else float("nan")
            ),
            "obstacle_unknown_fraction": float((st == UNKNOWN).mean()) if len(st) else 0.0,
            "free_water_occupied_fraction": water_occ,
            "water_voxels_known": n_water,
            "surface_samples_in_view": int(in_view.sum()),
            "thin_samples_in_view": int(thin.sum()),
            "per_object_free_fraction": {
                k: float(np.mean(np.concatenate(v) == FREE)) for k, v in per_object.items()
            },
            "map_ms_per_frame_median": float(np.median(map_ms)),
            "fusion_ms_per_frame_median": float(np.median(fuse_ms)),
            "render_s": render_s,
        }
        rows.append(row)
        if progress:
            print(
                f"{name} {g:+.0f} dB: MAE {row['mae_cm']:.1f} cm, outliers "
                f"{100 * row['outliers_05m_fraction']:.2f} %, completeness "
                f"{row['completeness']:.2f}, obstacle FREE {100 * row['obstacle_free_fraction']:.2f} %"
                f" (thin {100 * row['thin_obstacle_free_fraction']:.2f} %), water occupied "
                f"{100 * water_occ:.2f} %",
                flush=True,
            )
        if name == "mooring" and g == 0.0 and ping_format == PING_FORMAT:
            figure(dive.scene, samples, in_view, st, Path(FIGURE))
    return rows


FIGURE = "docs/figures/map_safety_mooring.png"


def figure(scene, samples, in_view, states, path: Path) -> None:
    """Obstacle surface samples coloured by what the map says: plan view and side view."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    p = samples.points[in_view]
    colours = {OCCUPIED: "#2a9d3f", UNKNOWN: "#b0b0b0", FREE: "#e01e1e"}
    names = {OCCUPIED: "OCCUPIED", UNKNOWN: "UNKNOWN", FREE: "FREE (unsafe)"}
    fig, axes = plt.subplots(1, 2, figsize=(13, 5.5))
    for ax, (i, j), title in zip(axes, ((0, 1), (0, 2)), ("plan view", "side view"), strict=True):
        for s in (UNKNOWN, OCCUPIED, FREE):
            sel = states == s
            ax.scatter(
                p[sel, i], p[sel, j], s=1.5 if s != FREE else 6, c=colours[s],
                label=f"{names[s]} ({100 * sel.mean():.1f} %)",
            )  # fmt: skip
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)" if j == 1 else "z (m)")
        ax.set_title(f"{scene.name}: obstacles in view, {title}")
        ax.set_aspect("equal")
    axes[0].legend(loc="upper right", markerscale=4, fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _fmt(v, pct=False):
    if isinstance(v, float) and not np.isfinite(v):
        return "n/a"
    return f"{100 * v:.2f} %" if pct else f"{v:.2f}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--json", default="benchmarks/results/map_safety.json")
    ap.add_argument("--scenes", nargs="+", default=list(SCENES))
    ap.add_argument("--gains", nargs="+", type=float, default=list(GAINS_DB))
    ap.add_argument("--frames", type=int, default=120, help="frames per dive (spread evenly)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--ping-format",
        choices=("jpeg", "png", "none"),
        default=PING_FORMAT,
        help="the codec each image passes through before fusion (default: jpeg, quality 80, "
        "as the public driver records; none: never encoded)",
    )
    ap.add_argument("--quiet", action="store_true")
    a = ap.parse_args(argv)
    rows = []
    for name in a.scenes:
        rows += run_scene(name, a.gains, a.frames, a.seed, not a.quiet, a.ping_format)
    failures = []
    for r in rows:
        for key, (op, limit) in TARGETS.items():
            v = r[key]
            ok = np.isfinite(v) and (v <= limit if op == "<=" else v >= limit)
            if not ok and not (key == "thin_obstacle_free_fraction" and not np.isfinite(v)):
                failures.append(f"{r['scene']} {r['gain_db']:+.0f} dB: {key} = {v:.4f}")
    header = [
        "scene", "gain dB", "MAE cm", "RMSE cm", "> 0.5 m", "completeness",
        "obstacle FREE", "thin FREE", "obstacle OCCUPIED", "water OCCUPIED", "map ms/frame",
    ]  # fmt: skip
    table = [
        [
            r["scene"],
            f"{r['gain_db']:+.0f}",
            _fmt(r["mae_cm"]),
            _fmt(r["rmse_cm"]),
            _fmt(r["outliers_05m_fraction"], True),
            _fmt(r["completeness"]),
            _fmt(r["obstacle_free_fraction"], True),
            _fmt(r["thin_obstacle_free_fraction"], True),
            _fmt(r["obstacle_occupied_fraction"], True),
            _fmt(r["free_water_occupied_fraction"], True),
            f"{r['map_ms_per_frame_median']:.0f}",
        ]  # fmt: skip
        for r in rows
    ]
    notes = [
        "Frames at their true poses (no navigation error), default configuration; "
        + {
            "jpeg": "every image through JPEG at quality 80, as the public driver records it",
            "png": "every image through PNG (lossless)",
            "none": "the images as displayed, never encoded",
        }[a.ping_format]
        + ". Targets on "
        "every row: obstacle FREE <= 1 %, thin FREE <= 2 %, water OCCUPIED <= 2 %, "
        "completeness >= 0.5, points > 0.5 m from the surface <= 0.3 %.",
        "Targets missed: " + ("; ".join(failures) if failures else "none."),
    ]
    write_results(
        a.json,
        {"rows": rows, "targets": TARGETS, "targets_missed": failures},
        table,
        header,
        "Map safety per scene and display gain",
        notes,
    )
    print("\n".join(notes))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
