"""Fusion accuracy and speed on simulated replicas of the paper's tank experiments.

McConnell, Martin & Englot (IROS 2020), Table I (piling, 20 deg grazing, fixed-depth orbit:
the Westman & Kaess baseline and the four fusion configurations) and Table II (BOP mock-up,
level sonars, orbit at varied depths: the four configurations).

    python benchmarks/fusion.py --json benchmarks/results/fusion.json [--frames 30]

Protocol (the paper compares each cloud with a CAD model of the hand-segmented object):
points are placed in the map with the true poses (only the fusion is measured); the object
is segmented by a fixed region around it (within ``CROP_M`` of the structure horizontally,
more than ``FLOOR_MARGIN_M`` above the floor), never by the error itself. ``mae_cm`` /
``rmse_cm`` are the distances of those points to the structure's exact SDF (the CAD model);
``mae_all_cm`` is every point's distance to the whole scene (floor included).
``completeness`` is the fraction of the structure surface seen by both sonars (from the
simulator's per-pixel truth) with a segmented point within 5 cm. ``points_per_frame``
counts all points, ``object_points_per_frame`` the segmented ones. ``ms_per_frame`` is the
median wall-clock time of one ``process`` call (both CFARs, clustering, association,
fusion) on 512 beams x 500 bins; ``cpu_ms_per_frame`` the median CPU time of the calling
thread, which is what the code costs when other jobs share the machine's cores. Both are
medians over ``--repeats`` timed passes over the frames (each pass's median in
``*_runs``); the accuracy is the first pass's.

Each fusion configuration runs twice: ``variant="default"`` (FusionConfig defaults: range
component on a fixed 0.5 m scale, fast candidates drawn among those that can pass) and
``variant="paper_literal"`` (``LITERAL``: every component min-max normalised per image,
fast candidates drawn from the whole cluster, none of our consistency tests). The second is the reading under which the
paper's key finding, clustering lowering the BOP error several times, appears.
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

from mapper.eval.surface import surface_metrics  # noqa: E402
from mapper.fusion import (  # noqa: E402
    BaselineConfig,
    FusionConfig,
    OrthogonalFusion,
    WestmanKaessBaseline,
)
from mapper.sonar import cartesian_to_spherical, spherical_to_cartesian  # noqa: E402
from mapper.transforms import apply, invert  # noqa: E402

PAPER = {  # (MAE, RMSE) cm, Tables I and II
    ("piling", "westman"): (2.20, 2.64),
    ("piling", "brute_nocluster"): (2.16, 2.53),
    ("piling", "fast_nocluster"): (2.34, 2.76),
    ("piling", "brute_cluster"): (2.27, 2.70),
    ("piling", "fast_cluster"): (2.35, 2.83),
    ("bop", "brute_nocluster"): (62.29, 69.39),
    ("bop", "fast_nocluster"): (30.24, 45.91),
    ("bop", "brute_cluster"): (5.31, 10.06),
    ("bop", "fast_cluster"): (5.74, 12.75),
}
CONFIGS = ("brute_nocluster", "fast_nocluster", "brute_cluster", "fast_cluster")
#: The most literal reading of the paper's normalisation (Section IV-C): every component,
#: range included, min-max normalised per image; fast candidates drawn from the whole
#: cluster. Run beside the defaults because it is what makes clustering matter.
LITERAL = {
    "range_scale": None,
    "range_norm": "per_image",
    "fast_sampling": "group",
    "consistency": False,  # the paper has no consistency tests
}
CROP_M = 0.5
FLOOR_MARGIN_M = 0.1


class ObjectRegion:
    """The structure of a scene: its exact SDF and the fixed segmentation region."""

    def __init__(self, scene):
        self.prims = [p for p in scene.primitives if p.structure]
        floors = [p for p in scene.primitives if not p.structure and p.role == "floor"]
        self.floor_z = max((p.offset for p in floors), default=-np.inf)
        v = np.vstack([p.mesh()[0] for p in self.prims])
        self.lo, self.hi = v.min(axis=0) - CROP_M, v.max(axis=0) + CROP_M

    def sdf(self, p: np.ndarray) -> np.ndarray:
        return np.min([q.sdf(p) for q in self.prims], axis=0)

    def inside(self, p: np.ndarray) -> np.ndarray:
        ok = np.all((p[:, :2] >= self.lo[:2]) & (p[:, :2] <= self.hi[:2]), axis=1)
        return ok & (p[:, 2] > self.floor_z + FLOOR_MARGIN_M) & (p[:, 2] <= self.hi[2])


def seen_by_both(frame, rig, structure_ids) -> np.ndarray:
    """Map-frame truth structure points of one frame that lie inside both sonars' fans."""
    out = []
    for img, truth, T_mb, T_bs, other, T_bo in (
        (frame.pair.horizontal, frame.truth_h, frame.T_map_body_h, rig.T_body_horizontal,
         rig.vertical, rig.T_body_vertical),
        (frame.pair.vertical, frame.truth_v, frame.T_map_body_v, rig.T_body_vertical,
         rig.horizontal, rig.T_body_horizontal),
    ):  # fmt: skip
        ri, bi = np.nonzero(np.isfinite(truth.elevation) & np.isin(truth.surface_id, structure_ids))
        p_s = spherical_to_cartesian(img.ranges[ri], img.bearings[bi], truth.elevation[ri, bi])
        p_s = p_s.reshape(-1, 3)
        r, th, ph = cartesian_to_spherical(apply(invert(T_bo) @ T_bs, p_s))
        half = other.vertical_aperture_rad / 2
        inside = (np.abs(ph) <= half) & (np.abs(th) <= other.horizontal_aperture_rad / 2)
        inside &= r <= other.range_m
        out.append(apply(T_mb @ T_bs, p_s[inside]))
    return np.vstack(out)


def voxel_down(p: np.ndarray, size: float = 0.01) -> np.ndarray:
    if p.shape[0] == 0:
        return p
    _, idx = np.unique(np.floor(p / size).astype(np.int64), axis=0, return_index=True)
    return p[np.sort(idx)]


def run_scene(
    name: str,
    n_frames: int,
    seed: int,
    overrides: dict,
    with_baseline: bool,
    base: dict,
    literal: bool = True,
    repeats: int = 3,
):
    from mapper.sim.dive import simulate_dive

    dive = simulate_dive(name, seed=seed)
    rig = dive.rig
    idx = np.unique(np.linspace(0, dive.n_frames - 1, n_frames).round().astype(int))
    frames = [dive.frame(int(i)) for i in idx]
    obj = ObjectRegion(dive.scene)
    sid = dive.scene.structure_ids
    ref = voxel_down(np.vstack([seen_by_both(f, rig, sid) for f in frames]))
    algos = {c: OrthogonalFusion(rig, FusionConfig.preset(c, **overrides), seed) for c in CONFIGS}
    if literal:
        lit = {**overrides, **LITERAL}
        for c in CONFIGS:
            algos[c + "+literal"] = OrthogonalFusion(rig, FusionConfig.preset(c, **lit), seed)
    if with_baseline:
        # The Lambertian model is linear in echo power: undo the display's log compression
        # with the sonar's dB-per-grey-level setting (a sensor setting, like its gain).
        m = dive.image_model
        base = {"db_per_count": (m.db_max - m.db_min) / 255.0, **base}
        algos = {"westman": WestmanKaessBaseline(rig, BaselineConfig.from_dict(base)), **algos}
    rows = []
    for cname, algo in algos.items():
        pts, counts = [], []
        ms_runs, cpu_runs = [], []
        for rep in range(repeats):  # each pass over the frames times them again
            ms, cpu = [], []
            for f in frames:
                arg = f.pair.horizontal if cname == "westman" else f.pair
                t0, c0 = time.perf_counter(), time.thread_time()
                cloud = algo.process(arg)
                ms.append((time.perf_counter() - t0) * 1e3)
                cpu.append((time.thread_time() - c0) * 1e3)
                if rep == 0:
                    pts.append(apply(f.T_map_body_h, cloud.points))
                    counts.append(cloud.points.shape[0])
            ms_runs.append(float(np.median(ms)))
            cpu_runs.append(float(np.median(cpu)))
        P = np.vstack(pts)
        inside = obj.inside(P)
        m = surface_metrics(P[inside], obj.sdf, ref, radius=0.05)
        m_all = surface_metrics(P, dive.scene.sdf)
        rows.append(
            {
                "scene": name,
                "config": cname.split("+")[0],
                "variant": "paper_literal" if cname.endswith("+literal") else "default",
                "mae_cm": m["mae_cm"],
                "rmse_cm": m["rmse_cm"],
                "completeness": m["completeness"],
                "mae_all_cm": m_all["mae_cm"],
                "points_per_frame": float(np.mean(counts)),
                "object_points_per_frame": float(inside.sum() / len(frames)),
                "ms_per_frame": float(np.median(ms_runs)),
                "cpu_ms_per_frame": float(np.median(cpu_runs)),
                "ms_per_frame_runs": ms_runs,
                "cpu_ms_per_frame_runs": cpu_runs,
                "frames": len(frames),
            }
        )
        r = rows[-1]
        print(
            f"{name:7s} {cname:24s} MAE {r['mae_cm']:6.2f} RMSE {r['rmse_cm']:6.2f} "
            f"compl {r['completeness']:.3f} all {r['mae_all_cm']:6.2f} "
            f"pts/frame {r['points_per_frame']:6.1f} obj {r['object_points_per_frame']:6.1f} "
            f"ms {r['ms_per_frame']:6.1f} cpu {r['cpu_ms_per_frame']:6.1f}",
            flush=True,
        )
    return rows


def _json_safe(d: dict) -> dict:
    """Non-finite floats as strings: strict JSON has no Infinity or NaN."""
    return {k: (str(v) if isinstance(v, float) and not np.isfinite(v) else v) for k, v in d.items()}


def _parse_set(items: list[str]) -> dict:
    out = {}
    for it in items:
        k, _, v = it.partition("=")
        for cast in (int, float):
            try:
                v = cast(v)
                break
            except ValueError:
                pass
        if v in ("true", "false"):
            v = v == "true"
        if v == "none":
            v = None
        out[k] = v
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", default=str(Path(__file__).parent / "results" / "fusion.json"))
    ap.add_argument("--frames", type=int, default=30, help="frames per scene, spread evenly")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scenes", default="piling,bop")
    ap.add_argument("--no-literal", action="store_true", help="skip the paper-literal rows")
    ap.add_argument(
        "--repeats", type=int, default=3, help="timed passes over the frames (default 3)"
    )
    ap.add_argument("--set", nargs="*", default=[], help="FusionConfig overrides key=value")
    ap.add_argument("--base", nargs="*", default=[], help="BaselineConfig overrides key=value")
    args = ap.parse_args(argv)
    overrides = _parse_set(args.set)
    rows = []
    for name in args.scenes.split(","):
        rows += run_scene(
            name,
            args.frames,
            args.seed,
            overrides,
            name == "piling",
            _parse_set(args.base),
            not args.no_literal,
            max(1, args.repeats),
        )
    table = []
    for r in rows:
        p = PAPER.get((r["scene"], r["config"]), (float("nan"),) * 2)
        table.append(
            [r["scene"], r["config"], r["variant"], f"{r['mae_cm']:.2f}", f"{r['rmse_cm']:.2f}",
             f"{p[0]:.2f}", f"{p[1]:.2f}", f"{r['completeness']:.3f}",
             f"{r['mae_all_cm']:.2f}", f"{r['points_per_frame']:.0f}",
             f"{r['object_points_per_frame']:.0f}", f"{r['ms_per_frame']:.1f}",
             f"{r['cpu_ms_per_frame']:.1f}"]
        )  # fmt: skip
    header = ["scene", "config", "variant", "MAE cm", "RMSE cm", "paper MAE", "paper RMSE",
              "completeness", "MAE all cm", "points/frame", "object points/frame",
              "ms/frame (median wall)", "ms/frame (median CPU)"]  # fmt: skip
    payload = {"rows": rows, "frames_per_scene": args.frames, "seed": args.seed,
               "repeats": max(1, args.repeats), "overrides": overrides, "paper_literal": LITERAL,
               "fusion_defaults": _json_safe(vars(FusionConfig()))}  # fmt: skip
    md = write_results(args.json, payload, table, header, "Fusion: paper Tables I and II replica")
    print(f"wrote {args.json} and {md}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
