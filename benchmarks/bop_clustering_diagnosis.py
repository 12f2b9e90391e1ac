"""Why clustering does (not) lower the BOP error on the simulated replica: a diagnosis.

McConnell, Martin & Englot (IROS 2020), Table II: on their blowout-preventer (BOP) tank
mock-up, cluster-constrained matching lowers the MAE from 62 to 5 cm (brute force) and from
30 to 6 cm (fast). On the simulated replica the drop is small. This script runs the four
fusion configurations (defaults and the paper-literal normalisation, exactly as
``benchmarks/fusion.py`` does, whose helpers it imports) on the BOP dive under controlled,
physically plausible variations of the tank, built only from the simulator's public
options, and traces every fused point back to its two features and their per-pixel truth:

    python benchmarks/bop_clustering_diagnosis.py [--frames 12] [--variants a,b,...]

Per match: the two features' pixels come from the fusion's own ``extract_features`` and
``bijective_match`` calls (recorded by wrapping them for the duration of ``process``; the
algorithm itself is untouched). Each feature's true 3D point is its pixel's range and
bearing with the simulator's true elevation (``PixelTruth``), its surface the truth
``surface_id``. A match is *wrong* when the two true points are more than ``WRONG_M`` apart
(or one feature has no true surface: speckle / sidelobe). Wrong matches are split into
``cross``: the two features lie on different surfaces (structure vs wall / floor / water
surface, or pipe vs box), ``same``: the same surface at the wrong elevation, ``noise``: a
feature without a true surface. ``err>20`` counts fused points more than 20 cm from every
scene surface, ``off_obj>20`` those more than 20 cm from the structure.

Variants (the vehicle orbits the structure at 3 m as in the paper; see ``VARIANTS``):
(a) the default replica; (b) tank walls on, 5 m range; (c) walls on and the 10 m range
preset, so the wall 4 m behind the BOP is in the overlap; (d) the orbit 0.3-0.8 m above the
tank floor, so the floor under and behind the BOP is in the overlap; (e) the sonar pair
pitched 10 deg down (default depths), the floor in view; (f) walls, 10 m and the low orbit
together: the most cluttered tank.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
from collections import Counter
from pathlib import Path

import numpy as np
from scipy import ndimage

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import fusion as fb  # noqa: E402  (benchmarks/fusion.py)
from _common import RESULTS, write_results  # noqa: E402

import mapper.fusion.fuse as fuse_mod  # noqa: E402
from mapper.eval.surface import surface_metrics  # noqa: E402
from mapper.fusion import FusionConfig, OrthogonalFusion  # noqa: E402
from mapper.sonar import spherical_to_cartesian  # noqa: E402
from mapper.transforms import apply  # noqa: E402

WRONG_M = 0.20  # a match whose two true points are further apart than this is wrong
FAR_M = 0.20  # a fused point further than this from a surface is "off"
BLUR_PX = 5.0  # a detection within this many pixels of a true surface cell is its echo

#: name -> (description, simulate_dive overrides, make_trajectory keywords or None)
VARIANTS: dict[str, tuple[str, dict, dict | None]] = {
    "a_default": ("default replica (5 m, no walls, depths 1.0-2.4 m)", {}, None),
    "b_walls_5m": ("tank walls on, 5 m range", {"walls": True}, None),
    "c_walls_10m": (
        "tank walls on, 10 m range preset (far wall 7 m ahead)",
        {"walls": True, "preset": "field"},
        None,
    ),
    "d_low_orbit": (
        "orbit 0.3-0.8 m above the floor (depths 2.2-2.7 m), 5 m",
        {},
        {"depth_range": (2.2, 2.7)},
    ),
    "e_pitch10": ("sonars pitched 10 deg down, default depths, 5 m", {"pitch_deg": 10.0}, None),
    "f_cluttered": (
        "walls, 10 m range, low orbit (depths 2.2-2.7 m)",
        {"walls": True, "preset": "field"},
        {"depth_range": (2.2, 2.7)},
    ),
}


def surface_roles(scene) -> np.ndarray:
    """Role name of each primitive id (pipe, box, floor, wall, surface)."""
    names = []
    for p in scene.primitives:
        names.append({"cylinder": "pipe", "box": "box"}.get(p.kind) or p.role)
    return np.array(names + ["none"], dtype=object)  # index -1 -> "none"


@contextlib.contextmanager
def record_matches(log: dict):
    """Record the features and matches of ``OrthogonalFusion.process`` calls.

    Wraps the two module-level functions ``process`` calls (``extract_features`` twice:
    horizontal then vertical; ``bijective_match`` once) and restores them afterwards."""
    orig_extract, orig_match = fuse_mod.extract_features, fuse_mod.bijective_match

    def extract(*a, **kw):
        f = orig_extract(*a, **kw)
        log.setdefault("features", []).append(f)
        return f

    def match(*a, **kw):
        out = orig_match(*a, **kw)
        log["match"] = out
        return out

    fuse_mod.extract_features, fuse_mod.bijective_match = extract, match
    try:
        yield log
    finally:
        fuse_mod.extract_features, fuse_mod.bijective_match = orig_extract, orig_match


class Attribution:
    """Each pixel's source surface: the nearest pixel with a true surface, within
    ``BLUR_PX`` pixels (the pulse and the beam pattern spread an echo over a few cells
    around the one the truth marks); farther pixels have none (speckle, sidelobes)."""

    def __init__(self, img, truth, T_map_sonar):
        bad = (truth.surface_id < 0) | ~np.isfinite(truth.elevation)
        self.sid = np.full(bad.shape, -1, int)
        if bad.all():
            self.ir = self.ic = np.zeros(bad.shape, np.intp)
        else:
            dist, (self.ir, self.ic) = ndimage.distance_transform_edt(bad, return_indices=True)
            near = dist <= BLUR_PX
            self.sid[near] = truth.surface_id[self.ir[near], self.ic[near]]
        self.img, self.truth, self.T = img, truth, T_map_sonar

    def surface(self, rows, cols) -> np.ndarray:
        return self.sid[rows, cols]

    def points(self, rows, cols) -> np.ndarray:
        """Map-frame true points of the pixels' source cells (NaN without a source)."""
        ir, ic = self.ir[rows, cols], self.ic[rows, cols]
        el = self.truth.elevation[ir, ic].astype(np.float64)
        el[self.sid[rows, cols] < 0] = np.nan
        p = spherical_to_cartesian(self.img.ranges[ir], self.img.bearings[ic], el)
        return apply(self.T, p.reshape(-1, 3))


def make_dive(name: str, seed: int):
    from mapper.sim.dive import simulate_dive
    from mapper.sim.trajectories import make_trajectory

    _, overrides, traj_kw = VARIANTS[name]
    dive = simulate_dive("bop", seed=seed, **overrides)
    if traj_kw is not None:
        # Only the sonar frames are used here (they read ``dive.trajectory``); the
        # navigation streams built for the default orbit are not.
        dive.trajectory = make_trajectory(
            dive.spec.trajectory, dive.scene, dive.spec.duration_s, **traj_kw
        )
    return dive


def run_variant(name: str, n_frames: int, seed: int) -> list[dict]:
    dive = make_dive(name, seed)
    rig, scene = dive.rig, dive.scene
    roles = surface_roles(scene)
    struct = np.zeros(len(roles), bool)
    struct[scene.structure_ids] = True
    idx = np.unique(np.linspace(0, dive.n_frames - 1, n_frames).round().astype(int))
    frames = [dive.frame(int(i)) for i in idx]
    obj = fb.ObjectRegion(scene)
    ref = fb.voxel_down(np.vstack([fb.seen_by_both(f, rig, scene.structure_ids) for f in frames]))
    algos = {}
    for c in fb.CONFIGS:
        algos[(c, "default")] = OrthogonalFusion(rig, FusionConfig.preset(c), seed)
        algos[(c, "paper_literal")] = OrthogonalFusion(
            rig, FusionConfig.preset(c, **fb.LITERAL), seed
        )
    depth = [-float(f.T_map_body_h[2, 3]) for f in frames]
    attr = [
        (
            Attribution(f.pair.horizontal, f.truth_h, f.T_map_body_h @ rig.T_body_horizontal),
            Attribution(f.pair.vertical, f.truth_v, f.T_map_body_v @ rig.T_body_vertical),
        )
        for f in frames
    ]
    rows = []
    for (cname, variant), algo in algos.items():
        P, pairs_roles, corr, counts = [], [], [], []
        feat_h, feat_v = Counter(), Counter()
        spans, dr = [], []
        for f, (a_h, a_v) in zip(frames, attr, strict=True):
            with record_matches({}) as log:
                cloud = algo.process(f.pair)
            counts.append(len(cloud))
            if len(log.get("features", [])) == 2:
                fh, fv = log["features"]
                feat_h.update(roles[a_h.surface(fh.row, fh.col)].tolist())
                feat_v.update(roles[a_v.surface(fv.row, fv.col)].tolist())
                if fh.size and fv.size:
                    spans.append(max(np.ptp(fh.r), np.ptp(fv.r)))
            if len(cloud) == 0:
                continue
            mh, mv = log["match"][0], log["match"][1]
            rh, ch, rv, cv = fh.row[mh], fh.col[mh], fv.row[mv], fv.col[mv]
            sid_h, sid_v = a_h.surface(rh, ch), a_v.surface(rv, cv)
            ph, pv = a_h.points(rh, ch), a_v.points(rv, cv)
            d = np.linalg.norm(ph - pv, axis=1)
            d[(sid_h < 0) | (sid_v < 0)] = np.nan
            P.append(apply(f.T_map_body_h, cloud.points))
            dr.append(np.abs(fh.r[mh] - fv.r[mv]))
            pairs_roles.append(np.column_stack([sid_h, sid_v]))
            corr.append(d)
        P = np.vstack(P) if P else np.zeros((0, 3))
        S = np.vstack(pairs_roles) if pairs_roles else np.zeros((0, 2), int)
        d = np.concatenate(corr) if corr else np.zeros(0)
        dr = np.concatenate(dr) if dr else np.zeros(0)
        inside = obj.inside(P)
        m = surface_metrics(P[inside], obj.sdf, ref, radius=0.05)
        m_all = surface_metrics(P, scene.sdf)
        m_obj_all = surface_metrics(P, obj.sdf)  # every point vs the structure, no crop
        err = np.abs(scene.sdf(P)) if len(P) else np.zeros(0)
        err_obj = np.abs(obj.sdf(P)) if len(P) else np.zeros(0)
        noise = np.isnan(d)
        wrong = noise | (d > WRONG_M)
        cross = wrong & ~noise & (S[:, 0] != S[:, 1])
        same = wrong & ~noise & (S[:, 0] == S[:, 1])
        s_h, s_v = struct[S[:, 0]], struct[S[:, 1]]
        obj_bg = cross & (s_h != s_v)  # structure paired with wall / floor / water surface
        obj_obj = cross & s_h & s_v  # pipe paired with box
        bg_bg = cross & ~s_h & ~s_v
        n = len(P)
        src = Counter(f"{roles[a]}-{roles[b]}" for a, b in S[wrong])
        far = err > FAR_M
        far_src = Counter(f"{roles[a]}-{roles[b]}" for a, b in S[far])

        def mean_cm(sel: np.ndarray, err: np.ndarray = err) -> float:
            return float(err[sel].mean() * 100) if sel.any() else float("nan")

        rows.append(
            {
                "variant_scene": name,
                "config": cname,
                "variant": variant,
                "frames": len(frames),
                "mae_cm": m["mae_cm"],
                "rmse_cm": m["rmse_cm"],
                "completeness": m["completeness"],
                "mae_all_cm": m_all["mae_cm"],
                "rmse_all_cm": m_all["rmse_cm"],
                "mae_struct_nocrop_cm": m_obj_all["mae_cm"],
                "points_per_frame": float(np.mean(counts)),
                "object_points_per_frame": float(inside.sum() / len(frames)),
                "n_matches": n,
                "n_err_gt20": int((err > FAR_M).sum()),
                "n_off_object_gt20": int((err_obj > FAR_M).sum()),
                "n_wrong": int(wrong.sum()),
                "frac_wrong": float(wrong.mean()) if n else float("nan"),
                "n_wrong_cross": int(cross.sum()),
                "n_wrong_cross_object_background": int(obj_bg.sum()),
                "n_wrong_cross_pipe_box": int(obj_obj.sum()),
                "n_wrong_cross_background": int(bg_bg.sum()),
                "n_wrong_same_surface": int(same.sum()),
                "n_wrong_noise": int(noise.sum()),
                "wrong_on_surface_frac": float((err[wrong] <= FAR_M).mean())
                if wrong.any()
                else float("nan"),
                "median_corr_err_wrong_cm": float(np.nanmedian(d[wrong & ~noise]) * 100)
                if (wrong & ~noise).any()
                else float("nan"),
                "mean_point_err_wrong_cm": float(err[wrong].mean() * 100)
                if wrong.any()
                else float("nan"),
                "mean_point_err_right_cm": float(err[~wrong].mean() * 100)
                if (~wrong).any()
                else float("nan"),
                "wrong_sources_h_v": dict(src.most_common()),
                "far_sources_h_v": dict(far_src.most_common()),
                "feature_range_span_m_median": float(np.median(spans)) if spans else float("nan"),
                "match_range_diff_cm_p50": float(np.median(dr) * 100) if n else float("nan"),
                "match_range_diff_cm_p95": float(np.percentile(dr, 95) * 100)
                if n
                else float("nan"),
                "far_range_diff_cm_median": float(np.median(dr[far]) * 100)
                if far.any()
                else float("nan"),
                "n_far_cross": int((far & cross).sum()),
                "n_far_same_surface": int((far & same).sum()),
                "n_far_noise": int((far & noise).sum()),
                "n_far_correct": int((far & ~wrong).sum()),
                "point_err_cm_by_kind": {
                    "correct": mean_cm(~wrong),
                    "cross_object_background": mean_cm(obj_bg),
                    "cross_pipe_box": mean_cm(obj_obj),
                    "cross_background": mean_cm(bg_bg),
                    "same_surface": mean_cm(same),
                    "noise": mean_cm(noise),
                },
                "features_h_by_surface_per_frame": {
                    k: v / len(frames) for k, v in feat_h.most_common()
                },
                "features_v_by_surface_per_frame": {
                    k: v / len(frames) for k, v in feat_v.most_common()
                },
                "vehicle_depth_m": [min(depth), max(depth)],
            }
        )
        r = rows[-1]
        print(
            f"{name:12s} {cname:16s} {variant:13s} MAE {r['mae_cm']:6.2f} "
            f"all {r['mae_all_cm']:6.2f} nocrop {r['mae_struct_nocrop_cm']:6.2f} "
            f"pts/f {r['points_per_frame']:6.1f} wrong {r['n_wrong']:5d}/{n:5d} "
            f"cross {r['n_wrong_cross']} (obj-bg {r['n_wrong_cross_object_background']}) "
            f"same {r['n_wrong_same_surface']} noise {r['n_wrong_noise']} "
            f"err>20 {r['n_err_gt20']} off_obj>20 {r['n_off_object_gt20']}",
            flush=True,
        )
    return rows


def _strict(x):
    """Non-finite floats (also nested) as strings: strict JSON has no NaN or Infinity."""
    if isinstance(x, dict):
        return {k: _strict(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_strict(v) for v in x]
    return fb._json_safe({"v": x})["v"]


def _fmt(x: float, p: int = 2) -> str:
    return f"{x:.{p}f}" if np.isfinite(x) else "-"


def _pct(a: int, b: int) -> str:
    return f"{100 * a / b:.0f}%" if b else "-"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", default=str(RESULTS / "bop_clustering_diagnosis.json"))
    ap.add_argument("--frames", type=int, default=12, help="frames per variant, spread evenly")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--variants", default=",".join(VARIANTS))
    args = ap.parse_args(argv)
    rows = []
    for name in args.variants.split(","):
        rows += run_variant(name, args.frames, args.seed)
    header = ["variant", "config", "norm", "MAE cm", "RMSE cm", "MAE all cm",
              "MAE struct no crop cm", "points/frame", "object pts/frame", "matches",
              "err>20cm", "wrong", "wrong: cross (obj-bg / pipe-box / bg-bg)",
              "wrong: same surface", "wrong: noise", "wrong on a surface",
              "feature range span m", "matched range difference cm p50 / p95"]  # fmt: skip
    table = []
    for r in rows:
        n = r["n_matches"]
        table.append(
            [r["variant_scene"], r["config"], r["variant"], _fmt(r["mae_cm"]),
             _fmt(r["rmse_cm"]), _fmt(r["mae_all_cm"]), _fmt(r["mae_struct_nocrop_cm"]),
             f"{r['points_per_frame']:.0f}", f"{r['object_points_per_frame']:.0f}", n,
             f"{r['n_err_gt20']} ({_pct(r['n_err_gt20'], n)})",
             f"{r['n_wrong']} ({_pct(r['n_wrong'], n)})",
             f"{r['n_wrong_cross']} ({r['n_wrong_cross_object_background']} / "
             f"{r['n_wrong_cross_pipe_box']} / {r['n_wrong_cross_background']})",
             r["n_wrong_same_surface"], r["n_wrong_noise"],
             _fmt(100 * r["wrong_on_surface_frac"], 0) + "%",
             _fmt(r["feature_range_span_m_median"]),
             f"{_fmt(r['match_range_diff_cm_p50'], 1)} / {_fmt(r['match_range_diff_cm_p95'], 1)}"]
        )  # fmt: skip
    payload = {
        "rows": [_strict(r) for r in rows],
        "variants": {k: {"description": v[0], "simulate_dive": v[1], "trajectory": v[2]}
                     for k, v in VARIANTS.items() if k in args.variants.split(",")},
        "frames_per_variant": args.frames,
        "seed": args.seed,
        "wrong_match_m": WRONG_M,
        "far_m": FAR_M,
        "paper_literal": fb.LITERAL,
        "paper_bop": {c: fb.PAPER[("bop", c)] for c in fb.CONFIGS},
    }  # fmt: skip
    md = write_results(
        args.json, payload, table, header, "BOP clustering diagnosis: where wrong matches come from"
    )
    extra = ["", "## Feature sources per frame (default normalisation, brute_nocluster)", ""]
    extra += ["| variant | description | depth m | horizontal features | vertical features |"]
    extra += ["|---|---|---|---|---|"]
    for r in rows:
        if r["config"] == "brute_nocluster" and r["variant"] == "default":
            fh = ", ".join(f"{k} {v:.0f}" for k, v in r["features_h_by_surface_per_frame"].items())
            fv = ", ".join(f"{k} {v:.0f}" for k, v in r["features_v_by_surface_per_frame"].items())
            dd = r["vehicle_depth_m"]
            desc = VARIANTS[r["variant_scene"]][0]
            extra.append(
                f"| {r['variant_scene']} | {desc} | {dd[0]:.1f}-{dd[1]:.1f} | {fh} | {fv} |"
            )
    extra += ["", "## Points > 20 cm from every surface, and the sources of wrong matches", ""]
    extra += [
        "Sources are `horizontal-vertical` surfaces of the two matched features. Mean "
        "point error (cm) per kind of match: correct / cross structure-background / "
        "cross pipe-box / cross background-background / same surface / noise.",
        "",
    ]
    extra += [
        "| variant | config | norm | err>20: cross / same / noise / correct | "
        "err>20 sources | wrong-match sources | mean point error cm by kind |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        s = ", ".join(f"{k} {v}" for k, v in r["wrong_sources_h_v"].items()) or "-"
        fs = ", ".join(f"{k} {v}" for k, v in r["far_sources_h_v"].items()) or "-"
        pe = " / ".join(_fmt(v, 1) for v in r["point_err_cm_by_kind"].values())
        extra.append(
            f"| {r['variant_scene']} | {r['config']} | {r['variant']} | "
            f"{r['n_far_cross']} / {r['n_far_same_surface']} / {r['n_far_noise']} / "
            f"{r['n_far_correct']} | {fs} | {s} | {pe} |"
        )
    with md.open("a") as fh_md:
        fh_md.write("\n".join(extra) + "\n")
    print(f"wrote {args.json} and {md}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
