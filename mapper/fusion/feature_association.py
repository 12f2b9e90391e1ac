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

The windows, the costs of their pairs and the matching rounds are compiled: a frame holds a
few hundred features and a few thousand pairs, where the NumPy form's forty-odd calls cost
more than the arithmetic (about 1.2 ms a frame in fast mode). The arithmetic and every
order are the NumPy form's, and the random candidates are NumPy's draws (its bit generator,
read by :func:`integers_below` with NumPy's bounded-integer rule), so the edges and the
matching are the same.
"""

from __future__ import annotations

import ctypes
from collections.abc import Callable

import numba
import numpy as np
from llvmlite import ir
from numba import types
from numba.extending import intrinsic

from mapper.fusion.features import Features
from mapper.fusion.sorting import search, stable_argsort

_CHUNK = 1 << 22  # cost-matrix entries per block in brute force


@intrinsic
def _next_uint32(typingctx, fn, state):
    """Call a bit generator's ``next_uint32(state)`` C function by its address (addresses
    are arguments, not constants, so that the compiled kernels can be cached)."""
    sig = types.uint32(types.uintp, types.uintp)

    def codegen(context, builder, signature, args):
        vp = ir.IntType(8).as_pointer()
        f = builder.inttoptr(args[0], ir.FunctionType(ir.IntType(32), [vp]).as_pointer())
        return builder.call(f, [builder.inttoptr(args[1], vp)])

    return sig, codegen


@numba.njit(cache=True, nogil=True)
def _lemire_below(fn, state, high):
    """``Generator.integers(0, high)`` for int64 ``high`` in [1, 2**32): NumPy's Lemire
    rejection on 32-bit draws, element by element, from the same bit generator."""
    out = np.empty(high.size, np.int64)
    for i in range(high.size):
        rng = np.uint32(high[i] - 1)
        if rng == 0:  # one value: NumPy draws nothing
            out[i] = 0
            continue
        excl = np.uint64(rng) + np.uint64(1)
        m = np.uint64(_next_uint32(fn, state)) * excl
        if np.uint32(m & np.uint64(0xFFFFFFFF)) < excl:
            threshold = np.uint32((np.uint32(0xFFFFFFFF) - rng) % np.uint32(excl))
            while np.uint32(m & np.uint64(0xFFFFFFFF)) < threshold:
                m = np.uint64(_next_uint32(fn, state)) * excl
        out[i] = np.int64(m >> np.uint64(32))
    return out


def integers_below(gen: np.random.Generator, high: np.ndarray) -> np.ndarray:
    """``gen.integers(0, high)`` (int64 ``high`` >= 1): the same draws and the same
    generator state after, compiled (NumPy's broadcasting path spent 50 ns a draw, a
    fifth of the association in fast mode); NumPy's own call beyond 32-bit bounds."""
    high = np.asarray(high, np.int64)
    if high.size == 0 or high.max() >= 1 << 32 or high.min() < 1:
        return gen.integers(0, high)
    bg = gen.bit_generator
    fn = ctypes.cast(bg.ctypes.next_uint32, ctypes.c_void_p).value
    with bg.lock:
        return _lemire_below(fn, bg.ctypes.state_address, high)


def _minmax(a: np.ndarray, lo: float, hi: float) -> np.ndarray:
    span = hi - lo
    return (a - lo) / span if span > 0 else np.zeros_like(a, dtype=float)


@numba.njit(cache=True, nogil=True, inline="always")
def _scaled32(a, lo, span):
    """``_minmax`` of a float32 value: NumPy computes ``float32_array - lo`` and ``/ span``
    in float32, the Python floats cast to float32 first."""
    if not span > 0:
        return 0.0
    return np.float32(np.float32(a - np.float32(lo)) / np.float32(span))


@numba.njit(cache=True, nogil=True)
def _image_descriptors(r, gamma, mu_x, mu_y, lo, hi, per_image, swap):
    """(n, 4) descriptors of one image's features (float32 intensities), as
    :func:`normalised_descriptors` builds them."""
    n = r.size
    out = np.empty((n, 4), np.float64)
    ilo, ihi = np.inf, -np.inf
    for i in range(n):
        ilo = min(ilo, gamma[i], mu_x[i], mu_y[i])
        ihi = max(ihi, gamma[i], mu_x[i], mu_y[i])
    ispan = ihi - ilo
    if per_image:
        lo, hi = np.inf, -np.inf
        for i in range(n):
            lo, hi = min(lo, r[i]), max(hi, r[i])
    rspan = hi - lo
    c_x, c_y = (3, 2) if swap else (2, 3)
    for i in range(n):
        out[i, 0] = (r[i] - lo) / rspan if rspan > 0 else 0.0
        out[i, 1] = _scaled32(gamma[i], ilo, ispan)
        out[i, c_x] = _scaled32(mu_x[i], ilo, ispan)
        out[i, c_y] = _scaled32(mu_y[i], ilo, ispan)
    return out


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
    if fh.size + r_v.size == 0:
        return np.zeros((0, 4)), np.zeros((0, 4))
    lo = min(fh.r.min(initial=np.inf), r_v.min(initial=np.inf))
    hi = max(fh.r.max(initial=-np.inf), r_v.max(initial=-np.inf))
    lo, hi = float(lo), float(hi)
    if range_scale is not None:
        hi = lo + range_scale
    per_image = range_norm == "per_image" and range_scale is None

    def image(f: Features, r: np.ndarray, swap: bool) -> np.ndarray:
        if f.size == 0:
            return np.zeros((0, 4))
        if f.gamma.dtype == f.mu_x.dtype == f.mu_y.dtype == np.float32:
            r = np.asarray(r, np.float64)
            return _image_descriptors(r, f.gamma, f.mu_x, f.mu_y, lo, hi, per_image, swap)
        inten = np.concatenate([f.gamma, f.mu_x, f.mu_y])
        ilo, ihi = float(inten.min()), float(inten.max())
        mx, my = _minmax(f.mu_x, ilo, ihi), _minmax(f.mu_y, ilo, ihi)
        if per_image:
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
    rng: np.random.Generator | Callable[[], np.random.Generator],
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
    fail the threshold on range alone. ``rng`` may be a function that makes the generator:
    it is called only if a draw is needed (seeding one costs 0.1 ms, and brute mode never
    draws).
    """
    hs, vs, cs = [], [], []
    groups = [(hi, vi) for hi, vi in groups if hi.size and vi.size]
    gen = None

    def generator() -> np.random.Generator:
        nonlocal gen
        if gen is None:
            gen = rng if isinstance(rng, np.random.Generator) else rng()
        return gen

    if mode == "fast" and sampling == "group":
        rest = []
        for hi, vi in groups:
            if vi.size <= k:  # a group no larger than k is tested whole, below
                rest.append((hi, vi))
                continue
            pick = vi[generator().integers(0, vi.size, size=(hi.size, k))]
            c = np.linalg.norm(D_h[hi][:, None, :] - D_v[pick], axis=2)
            a, b = np.nonzero(c < threshold)
            hs.append(hi[a])
            vs.append(pick[a, b])
            cs.append(c[a, b])
        groups, mode = rest, "brute"
    if groups:
        D_h, D_v = np.ascontiguousarray(D_h, float), np.ascontiguousarray(D_v, float)
        h_all = np.concatenate([hi for hi, _ in groups])
        v_all = np.concatenate([vi for _, vi in groups])
        g_h = np.repeat(np.arange(len(groups)), [hi.size for hi, _ in groups])
        g_v = np.repeat(np.arange(len(groups)), [vi.size for _, vi in groups])
        v_sorted, lo, n = _windows(D_h, D_v, h_all, v_all, g_h, g_v, float(threshold))
        take = n if mode == "brute" else np.minimum(n, k)
        total = int(take.sum())
        # Blocks of horizontal features so that no block holds more than _CHUNK pairs.
        bounds = [0, h_all.size]
        if total > _CHUNK:
            ends = np.cumsum(take)
            cuts = np.searchsorted(ends, np.arange(_CHUNK, total, _CHUNK), side="left") + 1
            bounds = [0, *cuts.tolist(), h_all.size]
        # Draws only if some window holds more than k (else every draw would be discarded)
        draw = mode == "fast" and bool((n > k).any())
        draws = np.zeros(0, np.int64)
        for s, e in zip(bounds[:-1], bounds[1:], strict=True):
            tk = take[s:e]
            if total == 0 or (len(bounds) > 2 and tk.sum() == 0):
                continue
            if draw:  # one per candidate slot (a window tested whole discards its own)
                draws = integers_below(generator(), np.maximum(np.repeat(n[s:e], tk), 1))
            hh, vv, c = _window_pairs(
                D_h, D_v, h_all, v_sorted, lo, n, take, s, e, k, draws, threshold * threshold
            )
            hs.append(hh)
            vs.append(vv)
            cs.append(c)
    if not hs:
        e = np.zeros(0, np.intp)
        return e, e, np.zeros(0)
    return np.concatenate(hs), np.concatenate(vs), np.concatenate(cs)


@numba.njit(cache=True, nogil=True)
def _windows(D_h, D_v, h_all, v_all, g_h, g_v, threshold):
    """Every group's range-sorted vertical features in one array, by sort keys ``group *
    big + range`` (no window crosses groups), and each horizontal feature's window in it:
    (vertical features in key order, window starts, window lengths)."""
    lo, hi = np.inf, -np.inf
    for p in range(h_all.size):
        lo, hi = min(lo, D_h[h_all[p], 0]), max(hi, D_h[h_all[p], 0])
    for p in range(v_all.size):
        lo, hi = min(lo, D_v[v_all[p], 0]), max(hi, D_v[v_all[p], 0])
    big = hi - lo + 4 * threshold + 1.0
    key_v = np.empty(v_all.size, np.float64)
    for p in range(v_all.size):
        key_v[p] = g_v[p] * big + (D_v[v_all[p], 0] - lo)
    # Stable: a window's order is NumPy's. Each group's vertical features come in image
    # order, nearly sorted by range, so this is mostly an insertion sort's few moves.
    order = stable_argsort(key_v)
    key_sorted = key_v[order]
    start = np.empty(h_all.size, np.int64)
    length = np.empty(h_all.size, np.int64)
    for p in range(h_all.size):
        kh = g_h[p] * big + (D_h[h_all[p], 0] - lo)
        start[p] = search(key_sorted, kh - threshold, False)
        length[p] = search(key_sorted, kh + threshold, True) - start[p]
    return v_all[order], start, length


@numba.njit(cache=True, nogil=True)
def _window_pairs(D_h, D_v, h_all, v_sorted, lo, n, take, s, e, k, draws, t2):
    """The pairs of horizontal features ``h_all[s:e]`` with their windows' candidates whose
    squared cost is below ``t2``: (h, v, cost), in window order. ``take[p]`` candidates of
    window p: the first ones, or, where the window holds more than ``k`` and ``draws`` is
    not empty, the drawn offsets (one per slot, in order). The squared cost adds the
    components one at a time, range first, as the NumPy form did."""
    total = 0
    for p in range(s, e):
        total += take[p]
    hh = np.empty(total, np.intp)
    vv = np.empty(total, np.intp)
    cc = np.empty(total, np.float64)
    rnd_ok = draws.size > 0
    m = 0
    slot = 0
    for p in range(s, e):
        h = h_all[p]
        rnd = rnd_ok and n[p] > k
        for t in range(take[p]):
            off = draws[slot] if rnd else t
            slot += 1
            v = v_sorted[lo[p] + off]
            d = D_h[h, 0] - D_v[v, 0]
            c2 = d * d
            d = D_h[h, 1] - D_v[v, 1]
            c2 += d * d
            if not c2 < t2:  # most window pairs fail on range and intensity
                continue
            d = D_h[h, 2] - D_v[v, 2]
            c2 += d * d
            d = D_h[h, 3] - D_v[v, 3]
            c2 += d * d
            if c2 < t2:
                hh[m] = h
                vv[m] = v
                cc[m] = np.sqrt(c2)
                m += 1
    return hh[:m].copy(), vv[:m].copy(), cc[:m].copy()


@numba.njit(cache=True, nogil=True)
def _match_rounds(eh, ev, cost, n_h, n_v):
    """:func:`bijective_match` on edges sorted by (cost, h, v): each round takes the edges
    that come first for both their features among those left, in order, and drops every
    edge of a feature taken."""
    e_n = eh.size
    alive = np.arange(e_n)
    n_alive = e_n
    first_h = np.full(n_h, -1, np.int64)
    first_v = np.full(n_v, -1, np.int64)
    used_h = np.zeros(n_h, np.bool_)
    used_v = np.zeros(n_v, np.bool_)
    out = np.empty(e_n, np.int64)
    n_out = 0
    while n_alive:
        for q in range(n_alive):
            p = alive[q]
            if first_h[eh[p]] < 0:
                first_h[eh[p]] = p
            if first_v[ev[p]] < 0:
                first_v[ev[p]] = p
        for q in range(n_alive):
            p = alive[q]
            if first_h[eh[p]] == p and first_v[ev[p]] == p:
                out[n_out] = p
                n_out += 1
                used_h[eh[p]] = True
                used_v[ev[p]] = True
        kept = 0
        for q in range(n_alive):
            p = alive[q]
            first_h[eh[p]] = -1
            first_v[ev[p]] = -1
            if not (used_h[eh[p]] or used_v[ev[p]]):
                alive[kept] = p
                kept += 1
        n_alive = kept
    return out[:n_out].copy()


@numba.njit(cache=True, nogil=True)
def _edge_order(eh, ev, cost, order):
    """``np.lexsort((ev, eh, cost))`` from ``order``, a stable sort by cost: each run of
    equal costs (rare but for repeated draws of one pair) sorted by (h, v), stably."""
    order = order.copy()
    a = 0
    while a < order.size:
        b = a + 1
        while b < order.size and cost[order[b]] == cost[order[a]]:
            b += 1
        for q in range(a + 1, b):  # insertion sort of the run by (h, v), stable
            o = order[q]
            p = q
            while p > a and (
                eh[order[p - 1]] > eh[o] or (eh[order[p - 1]] == eh[o] and ev[order[p - 1]] > ev[o])
            ):
                order[p] = order[p - 1]
                p -= 1
            order[p] = o
        a = b
    return order


def bijective_match(
    eh: np.ndarray, ev: np.ndarray, cost: np.ndarray, n_h: int, n_v: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Locally-dominant bijective matching of candidate edges; returns (h, v, cost)."""
    if eh.size == 0:
        e = np.zeros(0, np.intp)
        return e, e, np.zeros(0)
    eh, ev, cost = np.asarray(eh), np.asarray(ev), np.asarray(cost)
    order = _edge_order(eh, ev, cost, np.argsort(cost, kind="stable"))
    eh, ev, cost = eh[order], ev[order], cost[order]
    taken = _match_rounds(eh, ev, cost, int(n_h), int(n_v))
    return eh[taken], ev[taken], cost[taken]
