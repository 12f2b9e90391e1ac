"""Cluster and feature association: bijectivity (property test) and cluster constraints."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mapper.fusion.cluster_association import associate_clusters, cluster_descriptors
from mapper.fusion.feature_association import bijective_match, candidate_edges


def _greedy_reference(eh, ev, c):
    """Take pairs in order of increasing cost, skipping used features (a plain loop)."""
    used_h, used_v, out = set(), set(), set()
    for i in np.lexsort((ev, eh, c)):
        if eh[i] not in used_h and ev[i] not in used_v:
            used_h.add(int(eh[i]))
            used_v.add(int(ev[i]))
            out.add((int(eh[i]), int(ev[i])))
    return out


@settings(max_examples=200, deadline=None)
@given(
    st.integers(1, 30),
    st.integers(1, 30),
    st.integers(0, 300),
    st.integers(0, 2**31 - 1),
)
def test_matching_is_bijective_and_greedy(n_h, n_v, n_e, seed):
    rng = np.random.default_rng(seed)
    eh = rng.integers(0, n_h, n_e)
    ev = rng.integers(0, n_v, n_e)
    c = rng.random(n_e)
    mh, mv, mc = bijective_match(eh, ev, c, n_h, n_v)
    assert len(set(mh.tolist())) == mh.size  # no horizontal feature used twice
    assert len(set(mv.tolist())) == mv.size  # no vertical feature used twice
    edges = set(zip(eh.tolist(), ev.tolist(), strict=True))
    assert set(zip(mh.tolist(), mv.tolist(), strict=True)) <= edges
    # Maximal: no candidate pair has both features left unmatched ...
    free = ~np.isin(eh, mh) & ~np.isin(ev, mv)
    assert not free.any()
    # ... and, for distinct costs, the same as taking pairs globally by increasing cost.
    assert set(zip(mh.tolist(), mv.tolist(), strict=True)) == _greedy_reference(eh, ev, c)


@settings(max_examples=100, deadline=None)
@given(
    st.integers(0, 2**31 - 1),
    st.sampled_from([("brute", "window"), ("fast", "window"), ("fast", "group")]),
)
def test_candidates_never_cross_unmatched_clusters(seed, how):
    mode, sampling = how
    rng = np.random.default_rng(seed)
    n_h, n_v = 60, 50
    lab_h = rng.integers(-1, 4, n_h)
    lab_v = rng.integers(-1, 4, n_v)
    D_h = rng.random((n_h, 4)) * 0.1
    D_v = rng.random((n_v, 4)) * 0.1
    pairs = {(0, 1), (2, 2), (3, 1)}  # associated clusters (h label, v label)
    groups = [(np.flatnonzero(lab_h == a), np.flatnonzero(lab_v == b)) for a, b in pairs]
    eh, ev, c = candidate_edges(D_h, D_v, groups, mode, 3, 0.5, rng, sampling)
    mh, mv, _ = bijective_match(eh, ev, c, n_h, n_v)
    for a, b in zip(lab_h[eh], lab_v[ev], strict=True):
        assert (int(a), int(b)) in pairs
    for a, b in zip(lab_h[mh], lab_v[mv], strict=True):
        assert (int(a), int(b)) in pairs
    assert (c < 0.5).all()


def test_brute_finds_every_pair_below_threshold():
    rng = np.random.default_rng(1)
    D_h, D_v = rng.random((40, 4)), rng.random((30, 4))
    g = [(np.arange(40), np.arange(30))]
    eh, ev, c = candidate_edges(D_h, D_v, g, "brute", 10, 0.3, rng)
    full = np.linalg.norm(D_h[:, None] - D_v[None], axis=2)
    assert len(eh) == int((full < 0.3).sum())
    np.testing.assert_allclose(c, full[eh, ev])


def test_cluster_descriptors_and_association():
    r = np.array([1.0, 1.1, 1.2, 3.0, 3.2, 9.0])
    lab = np.array([0, 0, 0, 5, 5, -1])
    ids, d = cluster_descriptors(r, lab)
    assert ids.tolist() == [0, 5]
    np.testing.assert_allclose(d[0], [1.1, np.var([1.0, 1.1, 1.2]), 1.0, 1.2])
    np.testing.assert_allclose(d[1], [3.1, 0.01, 3.0, 3.2])
    dv = np.array([[3.05, 0.01, 2.95, 3.2], [1.12, 0.006, 1.0, 1.25], [1.1, 0.0067, 1.0, 1.2]])
    ih, iv, _ = associate_clusters(d, dv, "greedy")
    assert dict(zip(ih.tolist(), iv.tolist(), strict=True)) == {0: 2, 1: 0}
    ih, iv, _ = associate_clusters(np.vstack([d, d[:1]]), dv, "hungarian")
    assert len(set(iv.tolist())) == len(iv)  # one-to-one
    ih, iv, c = associate_clusters(d, dv[:1], "greedy", gate=0.5)
    assert ih.tolist() == [1] and (c <= 0.5).all()  # the far pair is gated out


def test_fast_window_sampling_draws_only_candidates_that_can_pass():
    rng = np.random.default_rng(2)
    D_h = np.zeros((200, 4))
    D_h[:, 0] = rng.random(200)
    D_v = np.zeros((400, 4))
    D_v[:, 0] = rng.random(400)
    g = [(np.arange(200), np.arange(400))]
    brute = candidate_edges(D_h, D_v, g, "brute", 10, 0.01, rng)
    win = candidate_edges(D_h, D_v, g, "fast", 10, 0.01, rng, "window")
    grp = candidate_edges(D_h, D_v, g, "fast", 10, 0.01, rng, "group")
    pairs = set(zip(brute[0].tolist(), brute[1].tolist(), strict=True))
    assert set(zip(win[0].tolist(), win[1].tolist(), strict=True)) <= pairs
    assert set(zip(grp[0].tolist(), grp[1].tolist(), strict=True)) <= pairs
    # 10 random draws among 400 rarely land within 0.01 in range; within the window they do.
    assert len(win[0]) > 5 * max(1, len(grp[0]))


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 2**31),
    n_r=st.integers(1, 12),
    n_b=st.integers(1, 12),
    kernel=st.sampled_from([1, 2, 3, 4, 5, 9]),  # 2 .. 18 neighbours: both sum paths
    uint8=st.booleans(),
)
def test_feature_descriptors_are_the_numpy_means_bit_for_bit(seed, n_r, n_b, kernel, uint8):
    from mapper.fusion.features import _descriptors_numpy, extract_features

    rng = np.random.default_rng(seed)
    x = rng.uniform(0, 255, (n_r, n_b)).astype(np.float32)  # not integers: order matters
    if uint8:
        x = x.astype(np.uint8)
    pix = rng.random((n_r, n_b)) < 0.5
    row, col = np.nonzero(pix)
    f = extract_features(x, (row, col), np.arange(n_r) + 1.0, np.arange(n_b) * 0.1, kernel)
    want = _descriptors_numpy(x.astype(np.float32), row, col, kernel)
    for got, exp in zip((f.gamma, f.mu_x, f.mu_y), want, strict=True):
        assert got.dtype == np.float32
        np.testing.assert_array_equal(got, exp)
    np.testing.assert_array_equal(f.r, row + 1.0)


def _numpy_window_edges(D_h, D_v, groups, mode, k, threshold, rng):
    """The NumPy formulation of the compiled window path of ``candidate_edges`` (one
    block): sorted keys, searchsorted windows, repeat/cumsum slots, drawn offsets, costs."""
    groups = [(hi, vi) for hi, vi in groups if hi.size and vi.size]
    h_all = np.concatenate([hi for hi, _ in groups])
    v_all = np.concatenate([vi for _, vi in groups])
    g_h = np.repeat(np.arange(len(groups)), [hi.size for hi, _ in groups])
    g_v = np.repeat(np.arange(len(groups)), [vi.size for _, vi in groups])
    r_h, r_v = D_h[h_all, 0], D_v[v_all, 0]
    lo_r = min(r_h.min(), r_v.min())
    big = max(r_h.max(), r_v.max()) - lo_r + 4 * threshold + 1.0
    key_h, key_v = g_h * big + (r_h - lo_r), g_v * big + (r_v - lo_r)
    order = np.argsort(key_v, kind="stable")
    v_sorted, key_sorted = v_all[order], key_v[order]
    lo = np.searchsorted(key_sorted, key_h - threshold, side="left")
    n = np.searchsorted(key_sorted, key_h + threshold, side="right") - lo
    take = n if mode == "brute" else np.minimum(n, k)
    rep = np.repeat(np.arange(h_all.size), take)
    off = np.arange(rep.size) - np.repeat(np.cumsum(take) - take, take)
    if mode == "fast":
        off = np.where(n[rep] > k, rng.integers(0, np.maximum(n[rep], 1)), off)
    vv, hh = v_sorted[lo[rep] + off], h_all[rep]
    c2 = (D_h[hh, 0] - D_v[vv, 0]) ** 2 + (D_h[hh, 1] - D_v[vv, 1]) ** 2
    c2 = c2 + (D_h[hh, 2] - D_v[vv, 2]) ** 2
    c2 = c2 + (D_h[hh, 3] - D_v[vv, 3]) ** 2
    ok = c2 < threshold * threshold
    return hh[ok], vv[ok], np.sqrt(c2[ok])


def _numpy_bijective(eh, ev, cost, n_h, n_v):
    """The NumPy formulation of ``bijective_match``: lexsort, then rounds of np.minimum.at."""
    order = np.lexsort((ev, eh, cost))
    eh, ev, cost = eh[order], ev[order], cost[order]
    out = [(eh[:0], ev[:0], cost[:0])]
    while eh.size:
        pos = np.arange(eh.size)
        first_h, first_v = np.full(n_h, eh.size), np.full(n_v, eh.size)
        np.minimum.at(first_h, eh, pos)
        np.minimum.at(first_v, ev, pos)
        mutual = (first_h[eh] == pos) & (first_v[ev] == pos)
        out.append((eh[mutual], ev[mutual], cost[mutual]))
        keep = ~(np.isin(eh, eh[mutual]) | np.isin(ev, ev[mutual]))
        eh, ev, cost = eh[keep], ev[keep], cost[keep]
    return tuple(np.concatenate([o[i] for o in out]) for i in range(3))


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    mode=st.sampled_from(["brute", "fast"]),
    k=st.sampled_from([1, 3, 10]),
    levels=st.sampled_from([0, 4]),  # 0: continuous descriptors; 4: four values, many ties
)
def test_compiled_windows_and_matching_equal_the_numpy_formulation(seed, mode, k, levels):
    rng = np.random.default_rng(seed)
    n_h, n_v = int(rng.integers(1, 50)), int(rng.integers(1, 50))

    def desc(n):
        d = rng.random((n, 4)) * 0.3
        return np.round(d * levels) / levels if levels else d

    D_h, D_v = desc(n_h), desc(n_v)
    lab_h, lab_v = rng.integers(0, 3, n_h), rng.integers(0, 3, n_v)
    groups = [(np.flatnonzero(lab_h == a), np.flatnonzero(lab_v == b)) for a, b in [(0, 0), (1, 2)]]
    if not any(hi.size and vi.size for hi, vi in groups):
        return
    got = candidate_edges(D_h, D_v, groups, mode, k, 0.2, np.random.default_rng(seed))
    want = _numpy_window_edges(D_h, D_v, groups, mode, k, 0.2, np.random.default_rng(seed))
    for g, w in zip(got, want, strict=True):
        np.testing.assert_array_equal(g, w)
    for g, w in zip(
        bijective_match(*got, n_h, n_v), _numpy_bijective(*want, n_h, n_v), strict=True
    ):
        np.testing.assert_array_equal(g, w)


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    norm=st.sampled_from([(0.5, "shared"), (None, "shared"), (None, "per_image")]),
    flat=st.booleans(),  # one intensity everywhere: a zero span
)
def test_compiled_descriptors_equal_the_numpy_formulation(seed, norm, flat):
    from mapper.fusion.feature_association import _minmax, normalised_descriptors
    from mapper.fusion.features import Features

    rng = np.random.default_rng(seed)

    def feats(n):
        i = np.full((3, n), 77.0) if flat else rng.uniform(0, 255, (3, n))
        z = np.zeros(n, np.intp)
        return Features(z, z, rng.uniform(1, 9, n), z * 0.0, *i.astype(np.float32))

    fh, fv = feats(int(rng.integers(1, 30))), feats(int(rng.integers(1, 30)))
    r_v = rng.uniform(1, 9, fv.size)
    scale, how = norm
    got = normalised_descriptors(fh, fv, r_v, scale, how)
    rr = np.concatenate([fh.r, r_v])
    lo, hi = float(rr.min()), float(rr.max()) if scale is None else float(rr.min()) + scale
    for f, r, swap, g in ((fh, fh.r, False, got[0]), (fv, r_v, True, got[1])):
        inten = np.concatenate([f.gamma, f.mu_x, f.mu_y])
        ilo, ihi = float(inten.min()), float(inten.max())
        rn = _minmax(r, r.min(), r.max()) if how == "per_image" else _minmax(r, lo, hi)
        mx, my = _minmax(f.mu_x, ilo, ihi), _minmax(f.mu_y, ilo, ihi)
        want = np.column_stack([rn, _minmax(f.gamma, ilo, ihi), *((my, mx) if swap else (mx, my))])
        np.testing.assert_array_equal(g, want)


@pytest.mark.parametrize("kind", ["small", "windows", "wide"])
def test_compiled_draws_are_numpys_draws_and_leave_the_same_state(kind):
    from mapper.fusion.feature_association import integers_below

    rs = np.random.default_rng(len(kind))
    for trial in range(20):
        n = int(rs.integers(0, 2000))
        high = {
            "small": rs.integers(1, 12, n),  # many single-value bounds (no draw)
            "windows": rs.integers(1, 3000, n),
            "wide": rs.integers(1, 2**32 - 1, n),  # frequent rejections
        }[kind]
        seed = [trial, int(rs.integers(0, 2**62))]
        want_gen, got_gen = np.random.default_rng(seed), np.random.default_rng(seed)
        if trial % 2:  # start with a buffered half of a 64-bit output
            want_gen.integers(0, 7, 3)
            got_gen.integers(0, 7, 3)
        want = want_gen.integers(0, high)
        got = integers_below(got_gen, high)
        assert got.dtype == want.dtype
        np.testing.assert_array_equal(got, want)
        assert got_gen.bit_generator.state == want_gen.bit_generator.state


@pytest.mark.parametrize("layout", ["nearly_sorted", "random", "ties"])
def test_sorting_helpers_are_numpys(layout):
    from mapper.fusion.sorting import search, stable_argsort

    rng = np.random.default_rng(7)
    key = {
        "nearly_sorted": np.arange(3000) + rng.uniform(-5, 5, 3000),  # the insertion sort
        "random": rng.random(3000),  # past the move budget: the merge sort
        "ties": rng.integers(0, 20, 3000).astype(float),
    }[layout]
    np.testing.assert_array_equal(stable_argsort(key), np.argsort(key, kind="stable"))
    a = np.sort(key)
    for v in np.r_[key[:50], a[0] - 1, a[-1] + 1, a[100]]:
        assert search(a, v, False) == np.searchsorted(a, v, "left")
        assert search(a, v, True) == np.searchsorted(a, v, "right")
