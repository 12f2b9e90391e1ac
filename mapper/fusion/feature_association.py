"""Feature association (paper IV-C, Eq. 11): normalised descriptors, L2 cost, bijective.

Descriptors are z_h = [r, gamma, mu_x, mu_y] and z_v = [r, gamma, mu_y, mu_x]. Normalisation
(paper: per image, every time step, by min and max): the three intensity components of each
image are scaled by that image's own min-max over its overlap features, which cancels the
two sonars' different gains; the range component of both images is scaled by one shared
min-max (the union of the two feature sets), so that equal ranges stay equal.

Candidates: within every associated cluster pair (or, without clustering, the whole
overlap), ``brute`` tests every vertical feature, ``fast`` ``k`` random ones (with
replacement, seeded; a group of <= k features is tested whole). Only pairs below the
threshold are kept.

Bijective matching: the locally-dominant rule. A pair is taken when it is the cheapest
remaining pair of both its features; taken features leave; repeat. For distinct costs this
gives the same matching as taking pairs globally in order of increasing cost, with no
feature used twice, and it is order-independent and vectorised (a few rounds).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.distance import cdist

from mapper.fusion.features import Features

_CHUNK = 1 << 22  # cost-matrix entries per block in brute force


def _minmax(a: np.ndarray, lo: float, hi: float) -> np.ndarray:
    span = hi - lo
    return (a - lo) / span if span > 0 else np.zeros_like(a, dtype=float)


def normalised_descriptors(
    fh: Features, fv: Features, r_v: np.ndarray, range_scale: float | None = None
):
    """(D_h (n_h, 4), D_v (n_v, 4)); ``r_v`` are vertical ranges in the horizontal frame.

    ``range_scale`` (m) replaces the shared min-max span of the range component by a fixed
    scale (a range difference of ``range_scale`` costs 1); ``None`` keeps the min-max span.
    """
    rr = np.concatenate([fh.r, r_v])
    if rr.size == 0:
        return np.zeros((0, 4)), np.zeros((0, 4))
    lo, hi = float(rr.min()), float(rr.max())
    if range_scale is not None:
        hi = lo + range_scale

    def image(f: Features, r: np.ndarray, swap: bool) -> np.ndarray:
        if f.size == 0:
            return np.zeros((0, 4))
        inten = np.concatenate([f.gamma, f.mu_x, f.mu_y])
        ilo, ihi = float(inten.min()), float(inten.max())
        mx, my = _minmax(f.mu_x, ilo, ihi), _minmax(f.mu_y, ilo, ihi)
        cols = [_minmax(r, lo, hi), _minmax(f.gamma, ilo, ihi)]
        cols += [my, mx] if swap else [mx, my]
        return np.column_stack(cols)

    return image(fh, fh.r, False), image(fv, r_v, True)


def candidate_edges(
    D_h: np.ndarray,
    D_v: np.ndarray,
    groups: list[tuple[np.ndarray, np.ndarray]],
    mode: str,
    k: int,
    threshold: float,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Candidate pairs (h index, v index, cost) below ``threshold`` within the groups."""
    hs, vs, cs = [], [], []
    for hi, vi in groups:
        if hi.size == 0 or vi.size == 0:
            continue
        if mode == "brute" or vi.size <= k:
            step = max(1, _CHUNK // vi.size)
            for s in range(0, hi.size, step):
                h_blk = hi[s : s + step]
                c = cdist(D_h[h_blk], D_v[vi])
                a, b = np.nonzero(c < threshold)
                hs.append(h_blk[a])
                vs.append(vi[b])
                cs.append(c[a, b])
        else:
            pick = vi[rng.integers(0, vi.size, size=(hi.size, k))]
            c = np.linalg.norm(D_h[hi][:, None, :] - D_v[pick], axis=2)
            a, b = np.nonzero(c < threshold)
            hs.append(hi[a])
            vs.append(pick[a, b])
            cs.append(c[a, b])
    if not hs:
        e = np.zeros(0, np.intp)
        return e, e, np.zeros(0)
    return np.concatenate(hs), np.concatenate(vs), np.concatenate(cs)


def bijective_match(
    eh: np.ndarray, ev: np.ndarray, cost: np.ndarray, n_h: int, n_v: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Locally-dominant bijective matching of candidate edges; returns (h, v, cost)."""
    order = np.lexsort((ev, eh, cost))
    eh, ev, cost = eh[order], ev[order], cost[order]
    out_h, out_v, out_c = [], [], []
    big = np.iinfo(np.intp).max
    while eh.size:
        pos = np.arange(eh.size)
        first_h = np.full(n_h, big)
        first_v = np.full(n_v, big)
        np.minimum.at(first_h, eh, pos)
        np.minimum.at(first_v, ev, pos)
        mutual = (first_h[eh] == pos) & (first_v[ev] == pos)
        mh, mv = eh[mutual], ev[mutual]
        out_h.append(mh)
        out_v.append(mv)
        out_c.append(cost[mutual])
        used_h = np.zeros(n_h, bool)
        used_v = np.zeros(n_v, bool)
        used_h[mh] = True
        used_v[mv] = True
        keep = ~(used_h[eh] | used_v[ev])
        eh, ev, cost = eh[keep], ev[keep], cost[keep]
    if not out_h:
        e = np.zeros(0, np.intp)
        return e, e, np.zeros(0)
    return np.concatenate(out_h), np.concatenate(out_v), np.concatenate(out_c)
