"""Pairwise consistency maximisation (PCM) of loop closures.

After Mangelson, Dominic, Eustice & Vasudevan, "Pairwise Consistent Measurement Set
Maximization for Robust Multi-robot Map Merging" (ICRA 2018), as the paper's authors filter
their sonar loop closures: two closures ``z_a = T_i^-1 T_j`` and ``z_b = T_k^-1 T_l`` are
consistent when the cycle ``z_a^-1 O_ik z_b O_lj`` through the odometry ``O`` between their
ends is the identity within its covariance (a chi-square test on the 6-DOF error). A closure
enters the graph only as part of the largest set of mutually consistent closures, so one bad
registration (an aliased piling, a mismatched patch of seabed) cannot bend the graph.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import gtsam
import numpy as np


@dataclass
class LoopCandidate:
    """A registered loop closure between an old keyframe ``i`` and a new one ``j``:
    ``T_ij`` (4x4, ``T_map_i^-1 T_map_j`` measured) with its 6x6 covariance on the right
    perturbation ([rot, trans]); ``T_odo_i``/``T_odo_j`` are the keyframes' dead-reckoning
    poses, for the odometry between closures."""

    i: int
    j: int
    T_ij: np.ndarray
    cov: np.ndarray
    T_odo_i: np.ndarray
    T_odo_j: np.ndarray
    info: dict = field(default_factory=dict)


def _inv(T: np.ndarray) -> np.ndarray:
    Ti = np.eye(4)
    Ti[:3, :3] = T[:3, :3].T
    Ti[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return Ti


def _ad(T: np.ndarray) -> np.ndarray:
    return gtsam.Pose3(T).AdjointMap()


def consistency(
    a: LoopCandidate, b: LoopCandidate, odo_cov: Callable[[int, int], np.ndarray]
) -> float:
    """Squared Mahalanobis distance of the cycle ``z_a^-1 O_ik z_b O_lj`` (6 DOF).

    ``odo_cov(p, q)`` is the 6x6 covariance of the odometry ``T_p^-1 T_q`` (right
    perturbation). Right perturbations of the factors ``A B C D`` move the product by
    ``Ad((BCD)^-1) dA + Ad((CD)^-1) dB + Ad(D^-1) dC + dD``; that propagates the covariances.
    """
    A = _inv(a.T_ij)
    B = _inv(a.T_odo_i) @ b.T_odo_i
    C = b.T_ij
    D = _inv(b.T_odo_j) @ a.T_odo_j
    E = A @ B @ C @ D
    e = gtsam.Pose3.Logmap(gtsam.Pose3(E))
    Ad_a = _ad(a.T_ij)
    S_A = Ad_a @ a.cov @ Ad_a.T  # covariance of z_a^-1
    terms = [
        (_ad(_inv(B @ C @ D)), S_A),
        (_ad(_inv(C @ D)), odo_cov(a.i, b.i)),
        (_ad(_inv(D)), b.cov),
        (np.eye(6), odo_cov(b.j, a.j)),
    ]
    S = sum(M @ Sig @ M.T for M, Sig in terms)
    S = 0.5 * (S + S.T)
    return float(e @ np.linalg.solve(S, e))


def max_clique(adjacency: np.ndarray) -> list[int]:
    """Largest clique of an undirected graph (boolean (n, n) adjacency), Bron-Kerbosch with
    pivoting; exact, fine for the tens of loop candidates one dive holds at a time."""
    n = len(adjacency)
    nbr = [set(np.flatnonzero(adjacency[v]).tolist()) - {v} for v in range(n)]
    best: list[int] = []

    def expand(R: list[int], P: set[int], X: set[int]) -> None:
        nonlocal best
        if not P and not X:
            if len(R) > len(best):
                best = list(R)
            return
        if len(R) + len(P) <= len(best):
            return
        u = max(P | X, key=lambda v: len(nbr[v] & P))
        for v in list(P - nbr[u]):
            expand(R + [v], P & nbr[v], X & nbr[v])
            P = P - {v}
            X = X | {v}

    expand([], set(range(n)), set())
    return sorted(best)


class PairwiseConsistency:
    """Keeps loop candidates until they join a consistent set; returns the ones to add.

    ``chi2`` is the consistency threshold on the 6-DOF cycle error (16.81 = 99 %). Nothing is
    accepted until ``min_support`` mutually consistent candidates with distinct new keyframes
    exist, their new keyframes ``min_separation`` apart (one registration cannot vouch for
    itself, nor can a second one from the same clouds); afterwards a candidate is accepted when
    it is consistent with every accepted closure and belongs to the largest consistent set of
    the waiting ones. Accepted closures stay (the graph already holds them).
    """

    def __init__(
        self,
        odo_cov: Callable[[int, int], np.ndarray],
        chi2: float = 16.81,
        min_support: int = 2,
        max_pending: int = 40,
        min_separation: int = 1,
    ) -> None:
        self.odo_cov = odo_cov
        self.chi2 = float(chi2)
        self.min_support = int(min_support)
        self.max_pending = int(max_pending)
        self.min_separation = int(min_separation)
        self.accepted: list[LoopCandidate] = []
        self.pending: list[LoopCandidate] = []
        self.rejected = 0
        self._pair: dict[tuple[int, int], bool] = {}

    def _consistent(self, a: LoopCandidate, b: LoopCandidate) -> bool:
        key = (id(a), id(b))
        if key not in self._pair:
            self._pair[key] = consistency(a, b, self.odo_cov) <= self.chi2
        return self._pair[key]

    def add(self, cand: LoopCandidate) -> list[LoopCandidate]:
        """Offer one candidate; returns the candidates accepted now (possibly older ones)."""
        if not all(self._consistent(a, cand) for a in self.accepted):
            self.rejected += 1
            return []
        self.pending.append(cand)
        if len(self.pending) > self.max_pending:
            self.pending.pop(0)
            self.rejected += 1
        n = len(self.pending)
        A = np.eye(n, dtype=bool)
        for p in range(n):
            for q in range(p + 1, n):
                A[p, q] = A[q, p] = self._consistent(self.pending[p], self.pending[q])
        clique = max_clique(A)
        if not self.accepted:
            # Support counts new keyframes at least min_separation apart: closures from
            # overlapping submaps would repeat the same (possibly wrong) match.
            js = sorted({self.pending[c].j for c in clique})
            spaced = [js[0]] if js else []
            for j in js[1:]:
                if j - spaced[-1] >= self.min_separation:
                    spaced.append(j)
            if len(spaced) < self.min_support:
                return []
        elif cand not in [self.pending[c] for c in clique]:
            return []
        new = [self.pending[c] for c in clique]
        self.accepted.extend(new)
        self.pending = [p for p in self.pending if all(p is not c for c in new)]
        # Waiting candidates that contradict the accepted set can never join it.
        keep = [p for p in self.pending if all(self._consistent(a, p) for a in new)]
        self.rejected += len(self.pending) - len(keep)
        self.pending = keep
        return new
