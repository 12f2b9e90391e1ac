"""Detection against the operator's display: the same scenes rendered darker, brighter and
with a display gamma, fused with ONE configuration.

    python benchmarks/display_gain.py [--frames 20] [--scenes piling,bop,pier,mooring]

Each built-in dive (``mapper.sim.dive.DIVES``) is simulated with
``ImageModel(display_gain_db=g)`` for every gain and ``ImageModel(display_gamma=y)`` for every
gamma; the same frames (same seeds, so the same speckle) are fused per frame at the TRUE poses
(no navigation) and scored as ``benchmarks/fusion.py`` scores them (segmented object,
MAE/RMSE against the exact SDF, completeness within 5 cm of the surface seen by both
sonars). Two configurations: the default (``gate="noise"``: SNR gates over each image's
noise floor, CFAR on the SNR scale) and ``gate="absolute"`` (the old grey-level gates 120 /
50 and CFAR on raw grey levels). ``mae_ratio`` / ``completeness_ratio`` are relative to the
same configuration at 0 dB, gamma 1; the target is MAE <= 1.25x and completeness >= 0.8x.
``first_return_bias_cm`` is the median of (first return - true first surface) over beams
with a true surface, for the horizontal sonar: the free-space gate's behaviour.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from _common import write_results  # noqa: E402
from fusion import ObjectRegion, seen_by_both, voxel_down  # noqa: E402

from mapper.eval.surface import surface_metrics  # noqa: E402
from mapper.fusion import FusionConfig, OrthogonalFusion  # noqa: E402
from mapper.transforms import apply  # noqa: E402

CONFIGS = {"noise": FusionConfig(), "absolute": FusionConfig(gate="absolute")}


def _first_surface(truth, ranges) -> np.ndarray:
    """(n_beams,) range of each beam's nearest true surface cell (m), inf where none."""
    hit = np.isfinite(truth.elevation)
    return np.where(hit.any(0), ranges[hit.argmax(0)], np.inf)


def dive_spec(name: str):
    """The built-in dive, or for a scene without one yet (the mooring field) a level loop at
    the field preset like the pier's."""
    from mapper.sim.dive import DIVES, DiveSpec

    return DIVES[name] if name in DIVES else DiveSpec(name, name, 360.0, "field", 0.0)


def scene_names() -> list[str]:
    from mapper.sim.dive import DIVES
    from mapper.sim.scenes import SCENE_NAMES

    return list(DIVES) + [s for s in SCENE_NAMES if s not in DIVES and s == "mooring"]


def run_scene(name: str, n_frames: int, seed: int, displays: list[tuple[float, float]]):
    from mapper.sim.dive import simulate_dive
    from mapper.sim.sonar_model import ImageModel

    rows = []
    for gain, gamma in displays:
        dive = simulate_dive(
            dive_spec(name),
            seed=seed,
            image_model=ImageModel(display_gain_db=gain, display_gamma=gamma),
        )
        rig = dive.rig
        idx = np.unique(np.linspace(0, dive.n_frames - 1, n_frames).round().astype(int))
        frames = [dive.frame(int(i)) for i in idx]
        obj = ObjectRegion(dive.scene)
        ref = voxel_down(
            np.vstack([seen_by_both(f, rig, dive.scene.structure_ids) for f in frames])
        )
        for cname, cfg in CONFIGS.items():
            algo = OrthogonalFusion(rig, cfg, seed)
            pts, cpu, counts, bias = [], [], [], []
            for f in frames:
                c0 = time.thread_time()
                cloud = algo.process(f.pair)
                cpu.append((time.thread_time() - c0) * 1e3)
                pts.append(apply(f.T_map_body_h, cloud.points))
                counts.append(len(cloud))
                true_fr = _first_surface(f.truth_h, f.pair.horizontal.ranges)
                ok = np.isfinite(true_fr) & np.isfinite(cloud.first_return_h)
                bias.append(cloud.first_return_h[ok] - true_fr[ok])
            P = np.vstack(pts)
            inside = obj.inside(P)
            m = surface_metrics(P[inside], obj.sdf, ref, radius=0.05)
            b = np.concatenate(bias)
            rows.append(
                {
                    "scene": name,
                    "gate": cname,
                    "gain_db": gain,
                    "gamma": gamma,
                    "mae_cm": m["mae_cm"],
                    "rmse_cm": m["rmse_cm"],
                    "completeness": m["completeness"],
                    "points_per_frame": float(np.mean(counts)),
                    "object_points_per_frame": float(inside.sum() / len(frames)),
                    "first_return_bias_cm": float(np.median(b) * 100) if b.size else float("nan"),
                    "cpu_ms_per_frame": float(np.median(cpu)),
                    "frames": len(frames),
                }
            )
            r = rows[-1]
            print(
                f"{name:8s} {cname:8s} gain {gain:+5.1f} gamma {gamma:.2f} MAE {r['mae_cm']:6.2f} "
                f"compl {r['completeness']:.3f} pts {r['points_per_frame']:7.1f} "
                f"fr-bias {r['first_return_bias_cm']:6.2f} cm cpu {r['cpu_ms_per_frame']:5.1f} ms",
                flush=True,
            )
    for r in rows:
        base = next(
            q for q in rows if q["gate"] == r["gate"] and q["gain_db"] == 0 and q["gamma"] == 1
        )
        r["mae_ratio"] = r["mae_cm"] / base["mae_cm"]
        r["completeness_ratio"] = r["completeness"] / base["completeness"]
        r["meets_target"] = bool(r["mae_ratio"] <= 1.25 and r["completeness_ratio"] >= 0.8)
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", default=str(Path(__file__).parent / "results" / "display_gain.json"))
    ap.add_argument("--frames", type=int, default=20, help="frames per scene, spread evenly")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scenes", default=",".join(scene_names()))
    ap.add_argument("--gains", default="-10,-5,0,5")
    ap.add_argument("--gammas", default="0.7,1.4")
    args = ap.parse_args(argv)
    displays = [(float(g), 1.0) for g in args.gains.split(",")]
    displays += [(0.0, float(y)) for y in args.gammas.split(",") if y]
    if (0.0, 1.0) not in displays:
        displays.insert(0, (0.0, 1.0))
    rows = []
    for name in args.scenes.split(","):
        rows += run_scene(name, args.frames, args.seed, displays)
    table = [
        [r["scene"], r["gate"], f"{r['gain_db']:+.0f}", f"{r['gamma']:.1f}", f"{r['mae_cm']:.2f}",
         f"{r['mae_ratio']:.2f}", f"{r['completeness']:.3f}", f"{r['completeness_ratio']:.2f}",
         f"{r['points_per_frame']:.0f}", f"{r['first_return_bias_cm']:.1f}",
         "yes" if r["meets_target"] else "no"]
        for r in rows
    ]  # fmt: skip
    header = ["scene", "gate", "gain dB", "gamma", "MAE cm", "MAE / 0 dB", "completeness",
              "compl. / 0 dB", "points/frame", "first-return bias cm",
              "MAE <= 1.25x and compl. >= 0.8x"]  # fmt: skip
    ok = [r for r in rows if r["gate"] == "noise" and r["gamma"] == 1.0]
    notes = [
        f"Default configuration (gate=noise) meets the target at every gain on "
        f"{sum(r['meets_target'] for r in ok)} of {len(ok)} scene x gain cells. "
        "Frames fused at the true poses; same frames and speckle at every display setting."
    ]
    payload = {"rows": rows, "frames_per_scene": args.frames, "seed": args.seed,
               "displays": displays}  # fmt: skip
    md = write_results(args.json, payload, table, header, "Detection vs display gain and gamma",
                       notes)  # fmt: skip
    print(f"wrote {args.json} and {md}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
