"""Feature association (paper IV-C, Eq. 11): normalised descriptors, L2 cost, bijective.

Descriptors are z_h = [r, gamma, mu_x, mu_y] and z_v = [r, gamma, mu_y, mu_x]. Normalisation
(paper: per image, every time step, by min and max): the three intensity components of each
image are scaled by that image's own min-max over its overlap features, which cancels the
two sonars' different gains; the range component of both images is scaled by one shared
min-max (the union of the two feature sets), so that equal ranges stay equal.

Candidates: within every associated cluster pair (or, without clustering, the whole
overlap), ``brute`` tests every vertical feature that can pass the threshold, ``fast``
``k`` random ones (see :func:`candidate_edges`). Only pairs below the threshold are kept.

Bijective matching: the locally-dominant rule. A pair is taken when it is the cheapest
remaining pair of both its features; taken features leave; repeat. For distinct costs this
gives the same matching as taking pairs globally in order of increasing cost, with no
feature used twice, and it is order-independent and vectorised (a few rounds).
"""

from __future__ import annotations

import numpy as np

from mapper.fusion.features import Features

_CHUNK = 1 << 22  # cost-matrix entries per block in brute force


def _minmax(a: np.ndarray, lo: float, hi: float) -> np.ndarray:
    span = hi - lo
    return (a - lo) / span if span > 0 else np.zeros_like(a, dtype=float)


def normalised_descriptors(
    fh: Features,
    fv: Features,
    r_v: np.ndarray,
    range_scale: float | None = None,
    range_norm: str = "shared",
):
    """(D_h (n_h, 4), D_v (n_v, 4)); ``r_v`` are vertical ranges in the horizontal frame.

    Range component: ``range_norm="shared"`` scales both images by one min-max over the
    union of their features; ``"per_image"`` by each image's own min-max (the most literal
    reading of the paper, which shifts equal ranges apart when the two images' feature
    spans differ); a ``range_scale`` (m) instead fixes the scale (a range difference of
    ``range_scale`` costs 1), offset at the shared minimum.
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
        if range_norm == "per_image" and range_scale is None:
            rn = _minmax(r, float(r.min()), float(r.max()))
        else:
            rn = _minmax(r, lo, hi)
        cols = [rn, _minmax(f.gamma, ilo, ihi)]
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
    sampling: str = "window",
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Candidate pairs (h index, v index, cost) below ``threshold`` within the groups.

    The L2 cost is at least the range difference (component 0), so only vertical features
    within ``threshold`` in normalised range can pass: each horizontal feature's range
    window is found by binary search in the group's range-sorted vertical features.
    ``brute`` tests the whole window (exactly the pairs a full cost matrix would keep).
    ``fast`` draws ``k`` random candidates (with replacement, seeded): with
    ``sampling="window"`` among the window (a window of <= k is tested whole), with
    ``sampling="group"`` among the whole group as the paper words it, most of which then
    fail the threshold on range alone.
    """
    hs, vs, cs = [], [], []
    groups = [(hi, vi) for hi, vi in groups if hi.size and vi.size]
    if mode == "fast" and sampling == "group":
        rest = []
        for hi, vi in groups:
            if vi.size <= k:  # a group no larger than k is tested whole, below
                rest.append((hi, vi))
                continue
            pick = vi[rng.integers(0, vi.size, size=(hi.size, k))]
            c = np.linalg.norm(D_h[hi][:, None, :] - D_v[pick], axis=2)
            a, b = np.nonzero(c < threshold)
            hs.append(hi[a])
            vs.append(pick[a, b])
            cs.append(c[a, b])
        groups, mode = rest, "brute"
    if groups:
        DhT, DvT = np.ascontiguousarray(D_h.T), np.ascontiguousarray(D_v.T)
        t2 = threshold * threshold
        h_all, v_all, key_h, key_v = _group_keys(D_h, D_v, groups, threshold)
        order = np.argsort(key_v, kind="stable")
        v_sorted, key_sorted = v_all[order], key_v[order]
        lo = np.searchsorted(key_sorted, key_h - threshold, side="left")
        n = np.searchsorted(key_sorted, key_h + threshold, side="right") - lo
        take = n if mode == "brute" else np.minimum(n, k)
        total = int(take.sum())
        # Blocks of horizontal features so that no block holds more than _CHUNK pairs.
        ends = np.cumsum(take)
        cuts = np.searchsorted(ends, np.arange(_CHUNK, max(total, 1), _CHUNK), side="left") + 1
        for s, e in zip(np.r_[0, cuts], np.r_[cuts, h_all.size], strict=True):
            tk = take[s:e]
            if total == 0 or tk.sum() == 0:
                continue
            rep = np.repeat(np.arange(s, e), tk)
            start = np.cumsum(tk) - tk
            off = np.arange(rep.size) - np.repeat(start, tk)
            if mode == "fast":
                rnd = n[rep] > k
                off = np.where(rnd, rng.integers(0, np.maximum(n[rep], 1)), off)
            vv = v_sorted[lo[rep] + off]
            hh = h_all[rep]
            # Squared cost one component at a time (1-D gathers from the transposed
            # descriptors); after range and intensity most window pairs already fail.
            d = DhT[0][hh] - DvT[0][vv]
            c2 = d * d
            d = DhT[1][hh] - DvT[1][vv]
            c2 += d * d
            keep = np.flatnonzero(c2 < t2)
            hh, vv, c2 = hh[keep], vv[keep], c2[keep]
            for j in (2, 3):
                d = DhT[j][hh] - DvT[j][vv]
                c2 += d * d
            ok = c2 < t2
            hs.append(hh[ok])
            vs.append(vv[ok])
            cs.append(np.sqrt(c2[ok]))
    if not hs:
        e = np.zeros(0, np.intp)
        return e, e, np.zeros(0)
    return np.concatenate(hs), np.concatenate(vs), np.concatenate(cs)


def _group_keys(D_h, D_v, groups, threshold):
    """Features of all groups with sort keys ``group * big + range``: one sorted array
    holds every group's range-sorted vertical features, and no window crosses groups."""
    h_all = np.concatenate([hi for hi, _ in groups])
    v_all = np.concatenate([vi for _, vi in groups])
    g_h = np.repeat(np.arange(len(groups)), [hi.size for hi, _ in groups])
    g_v = np.repeat(np.arange(len(groups)), [vi.size for _, vi in groups])
    r_h, r_v = D_h[h_all, 0], D_v[v_all, 0]
    lo = min(r_h.min(), r_v.min())
    big = max(r_h.max(), r_v.max()) - lo + 4 * threshold + 1.0
    return h_all, v_all, g_h * big + (r_h - lo), g_v * big + (r_v - lo)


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
