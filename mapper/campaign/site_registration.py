"""Dive-to-dive registration: where one dive's map frame lies in another's.

Two dives' fixes place them a metre or two and a few degrees apart, and a pier field
repeats itself every few metres: started from the fixes alone, ICP locks onto the
neighbouring piling as readily as onto the right one. So each pair is registered in two
steps:

1. **Correlative search** (after Olson, "Real-time correlative scan matching", ICRA 2009):
   the target's points are rasterised into a 3-D grid of ``cell_m`` and blurred; for every
   heading within ``n_sigma`` of the fixes' relative uncertainty the source is rotated about
   its centroid, rasterised the same way, and correlated with the target over every shift in
   the window at once by FFT. Steep points (pilings, walls: what pins x, y and heading) weigh
   ``steep_weight`` times a seabed point. The best shift and heading seed step 2; the best
   score found at least ``distinct_m`` away from it (the neighbouring-piling hypothesis)
   gives the match's ambiguity ratio.
2. **Generalized ICP** (:func:`mapper.odometry.registration.register_gicp`), coarse to fine,
   with the sonar's per-point covariances, which also gives the information of the
   inter-dive factor.

Only the parts of the dives that looked at the same place are registered: the segments of
each dive whose vehicle position passes within ``overlap_radius_m`` of the other dive's path
(as placed by the fixes). A pier piling seen from the north and from the south shows two
different half-cylinders, which ICP would pull together.

A pair so aligned seeds the segment matches (:func:`segment_matches`): every other segment
of one dive in the overlap, with its neighbours, registered by GICP onto the other dive's
segments around it. Those are the factors of the site graph, so that a dive can bend where
its own navigation drifted; they are matched again from the graph's first solution.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy import fft, ndimage

from mapper.campaign.submaps import DiveSubmap
from mapper.odometry.config import NavConfig
from mapper.odometry.registration import SurfaceModel, register_gicp
from mapper.transforms import invert, rpy_to_matrix


@dataclass(frozen=True)
class MatchConfig:
    """Dive-to-dive registration settings (m, deg)."""

    overlap_radius_m: float = 3.0
    min_segments: int = 3  # segments of each dive in the overlap (5 s each by default)
    cell_m: float = 0.2
    n_sigma: float = 3.0
    yaw_step_deg: float = 1.0
    steep_weight: float = 5.0
    distinct_m: float = 1.0
    # runner-up / best correlation above this: no match (right matches of the simulated pier
    # campaign: 0.59-0.73; a row of 13 identical pilings shifted by one spacing: 0.89)
    max_ambiguity: float = 0.85
    min_fitness: float = 0.5
    match_every: int = 2  # segment matches: every 2nd segment of the overlap
    match_halfwidth: int = 1  # segments either side merged into a match's source
    levels: tuple[tuple[float, float], ...] = ((0.4, 1.0), (0.2, 0.5), (0.1, 0.3))
    cov_inflation: float = NavConfig.icp_cov_inflation  # as the dives' own loop closures


@dataclass
class PairAlignment:
    """Dive ``j``'s map frame in dive ``i``'s (``T_i_j``, 4, 4) from the parts of the two
    dives that looked at the same place; quality figures; ``accepted`` and, when not,
    ``why``. Seeds the segment matches of the pair."""

    i: int
    j: int
    T_i_j: np.ndarray
    fitness: float = 0.0
    inlier_rmse_m: float = math.inf
    ambiguity: float = 1.0
    correlation: float = 0.0
    segments: tuple[int, int] = (0, 0)
    accepted: bool = False
    why: str = ""


@dataclass
class DiveMatch:
    """A registration of segment ``b`` of dive ``j`` onto segment ``a`` of dive ``i``:
    ``T_a_b`` maps b's reference frame into a's; the information (6, 6, GTSAM [rot, trans]
    right tangent) of the factor; quality figures; ``accepted`` and, when not, ``why``."""

    i: int
    a: int
    j: int
    b: int
    T_a_b: np.ndarray
    information: np.ndarray
    fitness: float = 0.0
    inlier_rmse_m: float = math.inf
    accepted: bool = False
    why: str = ""
    extra: dict = field(default_factory=dict)


def _steep_weights(points: np.ndarray, weight: float) -> np.ndarray:
    from mapper._open3d import o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.4, max_nn=20))
    nz = np.abs(np.asarray(pcd.normals)[:, 2])
    return np.where(nz < math.sqrt(0.5), weight, 1.0)


def _raster(points: np.ndarray, weights: np.ndarray, origin: np.ndarray, shape, cell: float):
    idx = np.floor((points - origin) / cell).astype(np.int64)
    ok = np.all((idx >= 0) & (idx < np.array(shape)), axis=1)
    grid = np.zeros(shape, np.float32)
    np.add.at(grid, tuple(idx[ok].T), weights[ok])
    return grid


def correlative_search(
    target: np.ndarray,
    source: np.ndarray,
    T_guess: np.ndarray,
    window_m: tuple[float, float, float],
    yaw_window_deg: float,
    config: MatchConfig,
) -> tuple[np.ndarray, float, float]:
    """Best ``T_target_source`` (4, 4) within ``window_m`` (x, y, z half-widths, m) and
    ``yaw_window_deg`` of ``T_guess``, its normalised correlation, and the ratio of the best
    correlation at least ``distinct_m`` away to it (1 = as good elsewhere)."""
    c = config.cell_m
    w_t = _steep_weights(target, config.steep_weight)
    src0 = source @ T_guess[:3, :3].T + T_guess[:3, 3]
    w_s = _steep_weights(src0, config.steep_weight)
    centre = src0.mean(axis=0)
    win = np.ceil(np.asarray(window_m) / c).astype(int)
    lo = np.minimum(target.min(axis=0), src0.min(axis=0)) - c
    hi = np.maximum(target.max(axis=0), src0.max(axis=0)) + c
    shape = tuple(int(v) for v in np.ceil((hi - lo) / c).astype(int) + 1)
    fshape = tuple(
        int(fft.next_fast_len(n + 2 * k, real=True)) for n, k in zip(shape, win, strict=True)
    )
    A = ndimage.gaussian_filter(_raster(target, w_t, lo, shape, c), 1.0)
    FA = fft.rfftn(A, fshape, workers=1)
    total = float(w_s.sum())
    ks = [np.r_[0 : k + 1, -k:0] for k in win]  # shifts read from the circular result
    grids = np.meshgrid(*ks, indexing="ij")
    shifts = np.stack([g.ravel() for g in grids], axis=1)
    n_yaw = int(math.floor(yaw_window_deg / config.yaw_step_deg))
    best = (-1.0, None, None)
    per_yaw = []
    for k_yaw in range(-n_yaw, n_yaw + 1):
        R = rpy_to_matrix(0.0, 0.0, math.radians(k_yaw * config.yaw_step_deg))
        pts = (src0 - centre) @ R.T + centre
        B = _raster(pts, w_s, lo, shape, c)
        corr = fft.irfftn(FA * np.conj(fft.rfftn(B, fshape, workers=1)), fshape, workers=1)
        vals = corr[tuple(shifts.T)] / max(total, 1e-9)
        i = int(np.argmax(vals))
        per_yaw.append((k_yaw, vals))
        if vals[i] > best[0]:
            best = (float(vals[i]), k_yaw, shifts[i])
    score, k_best, s_best = best
    runner = 0.0
    for _k_yaw, vals in per_yaw:
        far = np.linalg.norm((shifts - s_best) * c, axis=1) >= config.distinct_m
        if far.any():
            runner = max(runner, float(vals[far].max()))
    R = rpy_to_matrix(0.0, 0.0, math.radians(k_best * config.yaw_step_deg))
    T_adj = np.eye(4)
    T_adj[:3, :3] = R
    T_adj[:3, 3] = centre - R @ centre + s_best * c
    return T_adj @ T_guess, score, runner / score if score > 0 else 1.0


def _overlap(sub_i: DiveSubmap, sub_j: DiveSubmap, T_i_j: np.ndarray, radius_m: float):
    """Segments of i near j's path and of j near i's path, with j placed by ``T_i_j``."""
    pos_j_in_i = sub_j.segment_positions @ T_i_j[:3, :3].T + T_i_j[:3, 3]
    pos_i_in_j = (sub_i.segment_positions - T_i_j[:3, 3]) @ T_i_j[:3, :3]
    return sub_i.segments_near(pos_j_in_i, radius_m), sub_j.segments_near(pos_i_in_j, radius_m)


def align_dives(
    i: int,
    j: int,
    sub_i: DiveSubmap,
    sub_j: DiveSubmap,
    sigma_rel: tuple[float, float, float],
    config: MatchConfig,
    surface: SurfaceModel | None = None,
) -> PairAlignment | None:
    """Dive ``j``'s frame in dive ``i``'s, from their fixes (None when they never looked at
    the same place); ``sigma_rel`` is the fixes' relative 1-sigma (xy m, z m, yaw deg)."""
    T_guess = invert(sub_i.T_site_dive_fix) @ sub_j.T_site_dive_fix  # j's frame -> i's
    seg_i, seg_j = _overlap(
        sub_i, sub_j, T_guess, config.overlap_radius_m + config.n_sigma * sigma_rel[0]
    )
    if len(seg_i) < config.min_segments or len(seg_j) < config.min_segments:
        return None
    cloud_i, cloud_j = sub_i.cloud(seg_i), sub_j.cloud(seg_j)
    sxy, sz, syaw = sigma_rel
    k = config.n_sigma
    T0, score, ambiguity = correlative_search(
        cloud_i.points, cloud_j.points, T_guess, (k * sxy, k * sxy, k * sz), k * syaw, config
    )
    res = register_gicp(
        cloud_j,
        cloud_i,
        T0,
        levels=config.levels,
        cov_inflation=config.cov_inflation,
        surface=surface,
    )
    pair = PairAlignment(
        i,
        j,
        res.T_target_source,
        res.fitness,
        res.inlier_rmse,
        ambiguity,
        score,
        (len(seg_i), len(seg_j)),
    )
    if ambiguity > config.max_ambiguity:
        pair.why = f"ambiguous (runner-up {ambiguity:.2f} of the best correlation)"
    elif res.fitness < config.min_fitness:
        pair.why = f"poor overlap (fitness {res.fitness:.2f})"
    else:
        pair.accepted = True
    return pair


def site_positions(sub: DiveSubmap, S: np.ndarray) -> np.ndarray:
    """Each segment's mean vehicle position (S, 3) in the site frame, its segment placed at
    ``S`` (S, 4, 4, ``T_site_segment``)."""
    local = (
        np.einsum("sij,sj->si", np.linalg.inv(sub.segment_poses)[:, :3, :3], sub.segment_positions)
        + np.linalg.inv(sub.segment_poses)[:, :3, 3]
    )
    return np.einsum("sij,sj->si", S[:, :3, :3], local) + S[:, :3, 3]


def segment_matches(
    i: int,
    j: int,
    sub_i: DiveSubmap,
    sub_j: DiveSubmap,
    S_i: np.ndarray,
    S_j: np.ndarray,
    config: MatchConfig,
    surface: SurfaceModel | None = None,
) -> list[DiveMatch]:
    """Segment-to-segment registrations of dives i and j with their segments placed at
    ``S_i``, ``S_j`` (``T_site_segment``): every ``match_every``-th segment ``b`` of j
    within ``overlap_radius_m`` of i's path, merged with its neighbours, onto i's segments
    within that radius of it, in the frame of the nearest of them (``a``)."""
    pos_i, pos_j = site_positions(sub_i, S_i), site_positions(sub_j, S_j)
    from scipy.spatial import cKDTree

    tree = cKDTree(pos_i)
    d, _ = tree.query(pos_j, distance_upper_bound=config.overlap_radius_m)
    seg_j = np.flatnonzero(np.isfinite(d))
    out = []
    for b in seg_j[:: max(1, config.match_every)]:
        around = np.arange(
            max(0, b - config.match_halfwidth),
            min(len(sub_j.segment_clouds), b + config.match_halfwidth + 1),
        )
        near = np.array(sorted(tree.query_ball_point(pos_j[b], config.overlap_radius_m)), int)
        if len(near) == 0:
            continue
        a = int(near[np.argmin(np.linalg.norm(pos_i[near] - pos_j[b], axis=1))])
        target = sub_i.cloud(near, frame=a)
        source = sub_j.cloud(around, frame=int(b))
        T_init = invert(S_i[a]) @ S_j[b]
        res = register_gicp(
            source,
            target,
            T_init,
            levels=config.levels[1:],
            cov_inflation=config.cov_inflation,
            surface=surface,
        )
        m = DiveMatch(
            i,
            a,
            j,
            int(b),
            res.T_target_source,
            res.information,
            res.fitness,
            res.inlier_rmse,
        )
        if res.fitness < config.min_fitness:
            m.why = f"poor overlap (fitness {res.fitness:.2f})"
        else:
            m.accepted = True
        out.append(m)
    return out


def relative_sigma(sub_i: DiveSubmap, sub_j: DiveSubmap, priors) -> tuple[float, float, float]:
    """1-sigma (xy m, z m, yaw deg) of the fixes' relative pose of two dives."""
    a, b = priors[sub_i.name], priors[sub_j.name]
    return (
        math.hypot(a.sigma_xy_m, b.sigma_xy_m),
        math.hypot(a.sigma_z_m, b.sigma_z_m),
        math.hypot(a.sigma_yaw_deg, b.sigma_yaw_deg),
    )


def candidate_pairs(subs: list[DiveSubmap], reach_m: float) -> list[tuple[int, int]]:
    """Pairs of dives whose paths, as the fixes place them, come within ``reach_m``."""
    from scipy.spatial import cKDTree

    placed = [
        s.segment_positions @ s.T_site_dive_fix[:3, :3].T + s.T_site_dive_fix[:3, 3] for s in subs
    ]
    trees = [cKDTree(p) if len(p) else None for p in placed]
    pairs = []
    for i in range(len(subs)):
        for j in range(i + 1, len(subs)):
            if trees[i] is None or trees[j] is None:
                continue
            d, _ = trees[i].query(placed[j], distance_upper_bound=reach_m)
            if np.isfinite(d).any():
                pairs.append((i, j))
    return pairs
