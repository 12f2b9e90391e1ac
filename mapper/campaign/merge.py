"""Dives of one site merged into one site map: the ``mapper merge`` job.

1. Each dive's map is read and reduced to a registration submap
   (:mod:`mapper.campaign.submaps`); its frames are dropped at once (step 4 reads the map
   again: two reads of every file buy never holding two dives' frames).
2. Dives whose paths, as their fixes place them, come close are registered pairwise
   (:mod:`mapper.campaign.site_registration`).
3. One pose per dive segment is solved in a robust pose graph with the fixes as priors and
   segment-to-segment registrations between dives (:mod:`mapper.campaign.site_graph`).
4. The site's occupancy is integrated again from every frame's own contribution at its
   site pose (its segment's correction applied to ``T_dive_body``), dive after dive: integer
   hit and miss counts
   add, so the site map is exactly what integrating all frames into one map would give,
   never a blend of the dives' clamped maps. One dive's frames are in memory at a time,
   beside the site's blocks; the site map keeps the evidence, not the frames (re-merge from
   the dives to move them again).

Outputs in ``SITE/``: ``site.vmap`` (the map), ``mesh.ply``, ``trajectories/<dive>.tum``
and ``clouds/<dive>.ply`` (site frame), ``site.json`` (every dive's fix and optimised pose,
every registration with its figures and verdict) and ``report.md`` with ``site.png``.
"""

from __future__ import annotations

import json
import math
import resource
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from mapper.campaign import CampaignError
from mapper.campaign.dives import DiveFolder, find_dives
from mapper.campaign.site_graph import GraphConfig, solve_site
from mapper.campaign.site_registration import (
    DiveMatch,
    MatchConfig,
    PairAlignment,
    align_dives,
    candidate_pairs,
    relative_sigma,
    segment_matches,
)
from mapper.campaign.submaps import DiveSubmap, dive_submap
from mapper.transforms import yaw_of

SITE_MAP_FILE = "site.vmap"


@dataclass(frozen=True)
class MergeConfig:
    """Merge settings: registration, graph, the submaps' segment length (s) and voxel (m)."""

    match: MatchConfig = field(default_factory=MatchConfig)
    graph: GraphConfig = field(default_factory=GraphConfig)
    segment_s: float = 5.0
    submap_voxel_m: float = 0.1
    rounds: int = 2


@dataclass
class MergeResult:
    """What a merge did: the dives (names in order), their fixes' and optimised
    ``T_site_dive`` (4, 4; the correction at the fix's segment), the dive-to-dive alignments
    and segment registrations, the site map's stats, the stage wall times (s) and the peak
    resident memory (MB) of this process and of its workers."""

    out_dir: Path
    dives: list[str]
    fixes: list[np.ndarray]
    poses: list[np.ndarray]
    pairs: list[PairAlignment]
    matches: list[DiveMatch]
    map_stats: dict
    stage_s: dict[str, float]
    peak_rss_mb: float
    peak_rss_children_mb: float
    notes: list[str]
    frames: int = 0
    #: per dive (F, 4, 4): frame k of the dive's map sits at ``corrections[d][k] @ T_dive_body``
    corrections: list[np.ndarray] = field(default_factory=list)
    #: what the registration submaps of all dives held (bytes), the one part that grows with
    #: the number of dives
    submap_bytes: int = 0


def _peak_rss_mb(who: int) -> float:
    return resource.getrusage(who).ru_maxrss / 1024.0  # Linux reports kB


def _registration_models():
    """The dives' own registration settings: per-point sonar noise, the horizontal sonar's
    mount (for frames without fans) and the GICP surface model."""
    from mapper.odometry.config import NavConfig
    from mapper.odometry.registration import sonar_noise, surface_model
    from mapper.rig import default_rig

    c, rig = NavConfig(), default_rig()
    return sonar_noise(c, rig), rig.T_body_horizontal, surface_model(c)


def _first_placement(subs: list[DiveSubmap], alignments: list[PairAlignment]) -> list[np.ndarray]:
    """``T_site_segment`` (S, 4, 4) per dive before any segment match: each dive rigid,
    placed from the first dive's fix through the accepted dive alignments (breadth first);
    a dive that no alignment reaches stays at its own fix."""
    from collections import deque

    from mapper.transforms import invert

    T: list[np.ndarray | None] = [None] * len(subs)
    edges: dict[int, list[tuple[int, np.ndarray]]] = {}
    for p in alignments:
        if p.accepted:
            edges.setdefault(p.i, []).append((p.j, p.T_i_j))
            edges.setdefault(p.j, []).append((p.i, invert(p.T_i_j)))
    for start in range(len(subs)):
        if T[start] is not None:
            continue
        T[start] = subs[start].T_site_dive_fix
        queue = deque([start])
        while queue:
            a = queue.popleft()
            for b, T_ab in edges.get(a, []):
                if T[b] is None:
                    T[b] = T[a] @ T_ab
                    queue.append(b)
    return [T_dive @ sub.segment_poses for T_dive, sub in zip(T, subs, strict=True)]


def _integrate(
    dives: list[DiveFolder],
    corrections: list[np.ndarray],
    out: Path,
    processes: int,
    progress: bool,
):
    """The site map from every frame at its site pose ``corrections[k][f] @ T_dive_body``
    (one (F, 4, 4) array per dive, frames in the map's order), one dive in memory at a time;
    each dive's trajectory and cloud are written in the site frame on the way."""
    from mapper.eval.trajectory import write_tum
    from mapper.export.points import write_cloud
    from mapper.voxel import OccupancyMap
    from mapper.voxel.rebuild_pool import close_pool, rebuild_pool

    site = None
    next_id = 0
    (out / "trajectories").mkdir(exist_ok=True)
    (out / "clouds").mkdir(exist_ok=True)
    pool = rebuild_pool(processes)
    try:
        for dive, C in tqdm(list(zip(dives, corrections, strict=True)), desc="integrate",
                            unit="dive", disable=not progress):  # fmt: skip
            m = OccupancyMap.load(dive.map_path)
            if site is None:
                site = OccupancyMap(m.config)
            elif m.config.resolution != site.config.resolution:
                raise CampaignError(
                    f"{dive.map_path}: voxels of {m.config.resolution} m, the site's of "
                    f"{site.config.resolution} m; reconstruct every dive with the same map config"
                )
            frames, clouds = {}, []
            for k, fid in enumerate(m.frame_ids()):
                rec = m.frame(fid)
                T_site_body = C[k] @ rec.T_map_body
                frames[next_id] = (T_site_body, rec.points_body, rec.fans)
                clouds.append(rec.points_body @ T_site_body[:3, :3].T + T_site_body[:3, 3])
                next_id += 1
            site.integrate_frames(frames, processes=processes, pool=pool, keep=False)
            stamps, traj = dive.trajectory()
            write_tum(out / "trajectories" / f"{dive.name}.tum", stamps, C[: len(traj)] @ traj)
            write_cloud(
                out / "clouds" / f"{dive.name}.ply",
                np.concatenate(clouds) if clouds else np.zeros((0, 3)),
            )
            del m, frames, clouds
    finally:
        if pool is not None:
            close_pool(pool)
    return site, next_id


def merge_dives(
    dirs: list[str | Path],
    out_dir: str | Path,
    *,
    config: MergeConfig | None = None,
    processes: int | None = None,
    progress: bool = True,
    force: bool = False,
) -> MergeResult:
    """Merge the dives in ``dirs`` (see :func:`~mapper.campaign.dives.find_dives`) into
    ``out_dir``; see the module docstring. ``processes`` (default: up to two) carve the
    frames. CampaignError on bad input, before any output."""
    import os

    cfg = config or MergeConfig()
    out = Path(out_dir).expanduser().resolve()
    if out.exists() and not out.is_dir():
        raise CampaignError(f"--out: {out} is a file; give a folder (it is created if missing)")
    if (out / SITE_MAP_FILE).exists() and not force:
        raise CampaignError(f"--out: {out} holds a site map already; pass --force to replace it")
    n_proc = min(2, os.cpu_count() or 1) if processes is None else max(1, int(processes))
    stage: dict[str, float] = {}
    t0 = time.perf_counter()
    dives, notes = find_dives(dirs)
    priors = {d.name: d.prior for d in dives}
    out.mkdir(parents=True, exist_ok=True)
    if (out / SITE_MAP_FILE).exists():  # a replaced site keeps no dive it no longer has
        for old in ("trajectories", "clouds"):
            shutil.rmtree(out / old, ignore_errors=True)

    noise, T_bs, surface = _registration_models()
    subs: list[DiveSubmap] = []
    for d in tqdm(dives, desc="read dives", unit="dive", disable=not progress):
        subs.append(dive_submap(d, noise, cfg.segment_s, cfg.submap_voxel_m, T_bs))
    stage["read_s"] = time.perf_counter() - t0

    t1 = time.perf_counter()
    m = cfg.match
    widest = max(math.hypot(p.sigma_xy_m, p.sigma_xy_m) for p in priors.values())
    pairs = candidate_pairs(subs, m.overlap_radius_m + m.n_sigma * widest)
    alignments: list[PairAlignment] = []
    for i, j in tqdm(pairs, desc="align dives", unit="pair", disable=not progress):
        pair = align_dives(i, j, subs[i], subs[j], relative_sigma(subs[i], subs[j], priors),
                           m, surface)  # fmt: skip
        if pair is not None:
            alignments.append(pair)
    stage["align_s"] = time.perf_counter() - t1

    t2 = time.perf_counter()
    submap_bytes = sum(sub.nbytes() for sub in subs)
    segment_site = _first_placement(subs, alignments)
    dive_priors = [priors[d.name] for d in dives]
    matches: list[DiveMatch] = []
    for _ in tqdm(range(cfg.rounds), desc="site graph", unit="round", disable=not progress):
        # Matched again from the last solution: where a dive drifted, the first guess (one
        # rigid pose per dive) is furthest off, and the segments' overlap changes.
        matches = []
        for p in alignments:
            if p.accepted:
                matches += segment_matches(p.i, p.j, subs[p.i], subs[p.j], segment_site[p.i],
                                           segment_site[p.j], m, surface)  # fmt: skip
        segment_site = solve_site(subs, dive_priors, matches, cfg.graph)
    # A frame moves with its segment: site pose = T_site_segment inv(T_dive_segment) T_dive_body.
    corrections = [
        np.einsum(
            "fij,fjk->fik",
            S[sub.frame_segment],
            np.linalg.inv(sub.segment_poses[sub.frame_segment]),
        )
        for sub, S in zip(subs, segment_site, strict=True)
    ]
    fixes = [sub.T_site_dive_fix for sub in subs]
    poses = [
        C[np.flatnonzero(sub.frame_segment == sub.fix_segment)[0]]
        for sub, C in zip(subs, corrections, strict=True)
    ]
    stage["graph_s"] = time.perf_counter() - t2
    del subs

    t3 = time.perf_counter()
    site, n_frames = _integrate(dives, corrections, out, n_proc, progress)
    site.save(out / SITE_MAP_FILE)
    stage["integrate_s"] = time.perf_counter() - t3
    t4 = time.perf_counter()
    map_stats = site.stats()
    if map_stats["occupied"]:
        site.export_mesh(out / "mesh.ply")
    else:
        notes.append("no occupied voxel in the site: no mesh.ply written")
    stage["mesh_s"] = time.perf_counter() - t4
    stage["total_s"] = time.perf_counter() - t0
    result = MergeResult(
        out,
        [d.name for d in dives],
        fixes,
        poses,
        alignments,
        matches,
        map_stats,
        stage,
        _peak_rss_mb(resource.RUSAGE_SELF),
        _peak_rss_mb(resource.RUSAGE_CHILDREN),
        notes,
        n_frames,
        corrections,
        submap_bytes,
    )
    _write_summary(result, dives, site)
    return result


def _pose_dict(T: np.ndarray) -> dict:
    return {
        "x_m": float(T[0, 3]),
        "y_m": float(T[1, 3]),
        "z_m": float(T[2, 3]),
        "yaw_deg": math.degrees(yaw_of(T)),
    }


def _write_summary(result: MergeResult, dives: list[DiveFolder], site) -> None:
    from mapper.campaign.site_report import write_site_report

    record = {
        "dives": [
            {
                "name": d.name,
                "folder": str(d.folder),
                "fix": d.prior.to_dict(),
                "T_site_dive_fix": fx.tolist(),
                "T_site_dive": T.tolist(),
                "site_pose": _pose_dict(T),
                "moved_from_fix_m": float(np.linalg.norm(T[:3, 3] - fx[:3, 3])),
            }
            for d, fx, T in zip(dives, result.fixes, result.poses, strict=True)
        ],
        "dive_pairs": [
            {
                "dives": [result.dives[pa.i], result.dives[pa.j]],
                "accepted": pa.accepted,
                "why": pa.why,
                "fitness": pa.fitness,
                "inlier_rmse_m": pa.inlier_rmse_m,
                "ambiguity": pa.ambiguity,
                "correlation": pa.correlation,
                "segments": list(pa.segments),
                "T_i_j": pa.T_i_j.tolist(),
            }
            for pa in result.pairs
        ],
        "segment_registrations": [
            {
                "dives": [result.dives[mt.i], result.dives[mt.j]],
                "segments": [mt.a, mt.b],
                "accepted": mt.accepted,
                "why": mt.why,
                "fitness": mt.fitness,
                "inlier_rmse_m": mt.inlier_rmse_m,
                **{k: float(v) for k, v in mt.extra.items()},
            }
            for mt in result.matches
        ],
        "frames": result.frames,
        "map": {k: v for k, v in result.map_stats.items() if isinstance(v, int | float | str)},
        "stage_s": result.stage_s,
        "peak_rss_mb": result.peak_rss_mb,
        "peak_rss_children_mb": result.peak_rss_children_mb,
        "submap_mb": result.submap_bytes / 1e6,
        "notes": result.notes,
    }
    from mapper.export.atomic import atomic_file

    with atomic_file(result.out_dir / "site.json", "SITE") as tmp:
        tmp.write_text(json.dumps(record, indent=2) + "\n")
    write_site_report(result, site)
