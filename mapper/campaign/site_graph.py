"""The site pose graph: one pose per dive segment, the fixes as priors, the registrations
between dives as factors.

Node ``T_site_segment`` (GTSAM ``Pose3``) is a segment's reference frame in the site frame.
Within a dive, consecutive segments are tied by their relative pose in the dive's own
trajectory, with a sigma that grows with the distance between them (``drift_*``: the dive's
navigation drifts as it goes, so the merge may bend it where other dives disagree). The
fix is a prior on the segment that holds it: the fix's sigmas in x, y, heading and depth
datum, tight roll and pitch (every dive is levelled by its own IMU). Each accepted
segment-to-segment registration is a ``BetweenFactorPose3`` with the GICP information
(floored), wrapped in a Cauchy kernel, so one wrong match pulls little. After
Levenberg-Marquardt, a registration whose residual is still beyond the chi-square gate is
dropped and the graph solved again without it (worst first), with the reason on the match.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import gtsam
import numpy as np
from scipy.stats import chi2

from mapper.campaign.site_prior import SitePrior
from mapper.campaign.site_registration import DiveMatch
from mapper.campaign.submaps import DiveSubmap
from mapper.odometry.factors import robust
from mapper.odometry.registration import covariance_from_information
from mapper.transforms import invert


@dataclass(frozen=True)
class GraphConfig:
    """Site graph settings: roll/pitch prior sigma (deg); the within-dive drift per metre
    travelled (m/m, deg/m) on top of a floor (m, deg); the factors' floor sigmas (rad, m:
    GICP's information is rarely that good across dives); the Cauchy kernel width and the
    chi-square gate (probability) of a registration's residual."""

    level_sigma_deg: float = 0.2
    # Loose on purpose: a dive without loop closures drifts by up to ~0.15 deg and 3 cm per
    # metre on the simulated campaigns (dead reckoning), and the merge must be able to
    # follow that. Tighter (0.05 deg/m, 1 cm/m) left 9-21 cm and up to 2.3 deg between the
    # dives of the 8-dive campaign; these give 4-8 cm and <= 0.5 deg.
    drift_m_per_m: float = 0.03
    drift_deg_per_m: float = 0.5
    drift_floor_m: float = 0.005
    drift_floor_deg: float = 0.02
    min_sigma_rad: float = math.radians(0.05)
    min_sigma_m: float = 0.02
    cauchy_k: float = 2.0
    gate_probability: float = 0.999


def _prior_noise(prior: SitePrior, level_sigma_deg: float):
    lv = math.radians(level_sigma_deg)
    sigmas = [lv, lv, math.radians(prior.sigma_yaw_deg), prior.sigma_xy_m, prior.sigma_xy_m,
              prior.sigma_z_m]  # fmt: skip
    return gtsam.noiseModel.Diagonal.Sigmas(np.array(sigmas))


def _drift_noise(T_rel: np.ndarray, config: GraphConfig):
    d = float(np.linalg.norm(T_rel[:3, 3]))
    rot = math.radians(config.drift_floor_deg + config.drift_deg_per_m * d)
    trans = config.drift_floor_m + config.drift_m_per_m * d
    return gtsam.noiseModel.Diagonal.Sigmas(np.array([rot] * 3 + [trans] * 3))


def _factor_covariance(match: DiveMatch, config: GraphConfig) -> np.ndarray:
    cov = covariance_from_information(match.information)
    floor = np.array([config.min_sigma_rad] * 3 + [config.min_sigma_m] * 3) ** 2
    return cov + np.diag(floor)


def node_offsets(subs: list[DiveSubmap]) -> np.ndarray:
    """The graph key of each dive's first segment (a dive's segment s is offset + s)."""
    return np.concatenate([[0], np.cumsum([len(s.segment_poses) for s in subs])])[:-1]


def solve_site(
    subs: list[DiveSubmap], priors: list[SitePrior], matches: list[DiveMatch], config: GraphConfig
) -> list[np.ndarray]:
    """Optimised ``T_site_segment`` (S_k, 4, 4) of every dive's segments, from the fixes and
    the accepted ``matches`` (whose ``accepted`` / ``why`` the gate may change)."""
    gate = float(chi2.ppf(config.gate_probability, 6))
    off = node_offsets(subs)
    base = gtsam.NonlinearFactorGraph()
    initial = gtsam.Values()
    for k, (sub, prior) in enumerate(zip(subs, priors, strict=True)):
        P = sub.segment_poses
        guess = [sub.T_site_dive_fix @ T for T in P]
        for s, T in enumerate(guess):
            initial.insert(int(off[k] + s), gtsam.Pose3(T))
        f = sub.fix_segment
        noise = _prior_noise(prior, config.level_sigma_deg)
        base.add(gtsam.PriorFactorPose3(int(off[k] + f), gtsam.Pose3(guess[f]), noise))
        for s in range(len(P) - 1):
            T_rel = invert(P[s]) @ P[s + 1]
            base.add(
                gtsam.BetweenFactorPose3(
                    int(off[k] + s),
                    int(off[k] + s + 1),
                    gtsam.Pose3(T_rel),
                    _drift_noise(T_rel, config),
                )
            )
    used = [m for m in matches if m.accepted]
    covs = {id(m): _factor_covariance(m, config) for m in used}
    values = initial
    while True:
        graph = gtsam.NonlinearFactorGraph(base)
        for m in used:
            noise = robust(
                gtsam.noiseModel.Gaussian.Covariance(covs[id(m)]), "cauchy", config.cauchy_k
            )
            graph.add(
                gtsam.BetweenFactorPose3(
                    int(off[m.i] + m.a), int(off[m.j] + m.b), gtsam.Pose3(m.T_a_b), noise
                )
            )
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(100)
        values = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
        worst, worst_m = gate, None
        for m in used:
            Ta = values.atPose3(int(off[m.i] + m.a))
            Tb = values.atPose3(int(off[m.j] + m.b))
            e = gtsam.Pose3.Logmap(gtsam.Pose3(m.T_a_b).between(Ta.between(Tb)))
            d2 = float(e @ np.linalg.solve(covs[id(m)], e))
            m.extra["chi2"] = d2
            if d2 > worst:
                worst, worst_m = d2, m
        if worst_m is None:
            break
        worst_m.accepted = False
        worst_m.why = f"inconsistent with the other dives (chi2 {worst:.0f} > {gate:.1f})"
        used = [m for m in used if m is not worst_m]
    return [
        np.array([values.atPose3(int(off[k] + s)).matrix() for s in range(len(sub.segment_poses))])
        for k, sub in enumerate(subs)
    ]
