"""The compiled carving equals the NumPy carving it replaced, bit for bit.

``tests/carving_reference.py`` is that NumPy code as it was. Equal block keys (same
order, same dtype) and equal hit and miss masks, for recorded frames of a simulated dive
and for random fans (uneven bearing tables with gaps, one or two beams, no detections,
every return before the minimum range, rotated mounts). The beam lookups the kernels
share are checked against their definitions as well, including what the carving's
first-pass rejection relies on (beam_of is monotone and gives each beam its own centre).
"""

from __future__ import annotations

from pathlib import Path

import numba
import numpy as np
import pytest
from carving_reference import (
    _beam_span,
    _DetectionTable,
    _SpanTables,
    reference_carve_fan,
    reference_fan_veto,
    reference_frame_contribution,
)
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mapper.transforms import make_transform, rpy_to_matrix
from mapper.voxel import SonarFan
from mapper.voxel.beam_index import beam_of, beam_span, beam_table, span_max, span_min, span_tables
from mapper.voxel.carve_voxels import (
    ESTIMATE_MARGIN_RAD,
    _drop_unfree,
    _mark_free,
    bearing_estimate,
)
from mapper.voxel.carving import carve_fan, fan_veto
from mapper.voxel.frames import frame_contribution
from mapper.voxel.store import union_blocks
from mapper.voxel.veto_voxels import _run_cells

DATA = Path(__file__).parent / "data" / "pier_frames.npz"
SETTINGS = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def assert_same(got: tuple[np.ndarray, ...], want: tuple[np.ndarray, ...]) -> None:
    assert len(got) == len(want)
    for g, w in zip(got, want, strict=True):
        assert g.dtype == w.dtype and g.shape == w.shape
        np.testing.assert_array_equal(g, w)


def recorded_frames() -> tuple[list, float, float, float]:
    """Frames (T_map_body, points_body, fans) that the final map build of a 60 s simulated
    pier dive (``mapper reconstruct``, default rig and map settings) integrated, as
    ``OccupancyMap.integrate_frames`` received them."""
    z = np.load(DATA)
    frames = []
    for k in range(4):
        fans = []
        for j in range(2):
            p = f"f{k}_fan{j}_"
            aperture, r_min, r_max, width, bin_m = z[p + "scalars"]
            fans.append(
                SonarFan(
                    z[p + "T_body_sonar"],
                    z[p + "bearings"],
                    z[p + "first_return"],
                    float(aperture),
                    float(r_min),
                    float(r_max),
                    float(width),
                    float(bin_m),
                    z[p + "detections"],
                )
            )
        frames.append((z[f"f{k}_T_map_body"], z[f"f{k}_points_body"], fans))
    return frames, float(z["resolution"]), float(z["margin"]), float(z["veto_depth"])


@pytest.mark.parametrize("threads", [False, True])
def test_recorded_frames_match_the_numpy_carving(threads):
    frames, res, margin, depth = recorded_frames()
    for T, pts, fans in frames:
        want = reference_frame_contribution(T, pts, fans, res, margin, depth)
        assert want[2].sum() > 5000  # the frames carve (and veto) for real
        assert_same(frame_contribution(T, pts, fans, res, margin, depth, threads), want)


# ------------------------------------------------------------------ random fans

BEARING_TABLES = ("even 256", "even 64", "uneven 96", "17", "2", "1", "wide 64")
RETURNS = ("surface", "surface", "scattered", "none", "before min range")


def bearing_table(kind: str, rng: np.random.Generator) -> np.ndarray:
    """Strictly increasing bearings (rad): even, or uneven with gaps wider than a lobe, or
    wide: spanning nearly or more than half a turn (where the carving's wedge test of
    candidate voxels stops being one)."""
    half = rng.uniform(0.3, 1.2) if not kind.startswith("wide") else rng.uniform(1.5, 1.7)
    if kind == "1":
        return np.array([rng.uniform(-0.3, 0.3)])
    if kind == "uneven 96":
        steps = rng.uniform(0.2, 1.0, 95) + 4.0 * (rng.uniform(0, 1, 95) < 0.05)
        return -half + 2 * half * np.concatenate([[0.0], np.cumsum(steps)]) / steps.sum()
    return np.linspace(-half, half, int(kind.split()[-1]))


def random_fan(seed: int, mount: np.ndarray | None = None) -> SonarFan:
    """A fan (on a random mount unless given): bearings and returns by ``seed`` (a surface
    with dropouts and nearer objects, scattered returns, none, or all before the minimum
    range), and detection runs at the first returns and behind them, or none."""
    rng = np.random.default_rng(seed)
    b = bearing_table(BEARING_TABLES[seed % len(BEARING_TABLES)], rng)
    returns = RETURNS[(seed // len(BEARING_TABLES)) % len(RETURNS)]
    r_min = rng.choice([0.0, 0.1, 0.5])
    r_max = rng.uniform(3.0, 9.0)
    if returns == "surface":
        first = r_max * (0.55 + 0.3 * np.cos(3 * b + rng.uniform(0, 6)))
        near = rng.uniform(0, 1, len(b)) < 0.02
        first[near] = rng.uniform(r_min, r_max, near.sum())
        first[rng.uniform(0, 1, len(b)) < 0.05] = np.inf
    elif returns == "scattered":
        first = rng.uniform(r_min - 0.3, r_max + 1.0, len(b))
    elif returns == "none":
        first = np.full(len(b), np.inf)
    else:
        first = np.full(len(b), r_min * 0.5)
    seen = np.flatnonzero(np.isfinite(first) & (first <= r_max))
    runs = np.zeros((0, 3))
    if rng.uniform() < 0.7 and len(seen):
        behind = rng.choice(seen, len(seen) // 2)
        beams = np.concatenate([seen, behind]).astype(float)
        r_lo = np.concatenate([first[seen], first[behind] + rng.uniform(0.2, 2.0, len(behind))])
        r_lo = np.minimum(r_lo, r_max)
        runs = np.c_[beams, r_lo, np.minimum(r_lo + rng.uniform(0, 0.3, len(r_lo)), r_max)]
    if mount is None:
        mount = make_transform(rng.uniform(-0.3, 0.3, 3), rpy_to_matrix(*rng.uniform(-3, 3, 3)))
    return SonarFan(
        mount,
        b,
        first,
        rng.uniform(0.05, 0.6),
        float(r_min),
        r_max,
        float(rng.choice([0.0, 0.004, 0.02, 0.05])),
        float(rng.choice([0.0, 0.01, 0.05])),
        runs,
    )


def random_pose(rng: np.random.Generator) -> np.ndarray:
    return make_transform(rng.uniform(-50, 50, 3), rpy_to_matrix(*rng.uniform(-np.pi, np.pi, 3)))


def rig_fans(seed: int) -> list[SonarFan]:
    """Two or three fans looking forward from one body, each rolled a further quarter turn
    (a horizontal and a vertical sonar, as on the rig), so they overlap and veto."""
    rng = np.random.default_rng(seed)
    mounts = [
        make_transform(
            rng.uniform(-0.3, 0.3, 3), rpy_to_matrix(k * np.pi / 2, *rng.uniform(-0.2, 0.2, 2))
        )
        for k in range(2 + seed % 2)
    ]
    return [random_fan(10 * seed + k, m) for k, m in enumerate(mounts)]


@pytest.mark.parametrize("seed", range(30))
def test_carve_fan_matches_the_numpy_carving(seed):
    fan = random_fan(seed)
    rng = np.random.default_rng(1000 + seed)
    T, res, margin = random_pose(rng), rng.choice([0.05, 0.1, 0.2]), rng.choice([0.0, 0.1])
    got = carve_fan(fan, T, res, margin)
    want = reference_carve_fan(fan, T, res, margin)
    assert_same((got.bkeys, got.mask), (want.bkeys, want.mask))


@pytest.mark.parametrize("seed", range(30))
def test_fan_veto_matches_the_numpy_veto(seed):
    """Voxel centres around the fan, from the sonar out to past its range."""
    fan = random_fan(seed)
    rng = np.random.default_rng(2000 + seed)
    T, res, depth = random_pose(rng), rng.choice([0.05, 0.1, 0.2]), rng.choice([0.0, 0.3, 0.5])
    T_sonar = T @ fan.T_body_sonar
    r = rng.uniform(0.0, fan.max_range + 1.0, 20000)
    th = rng.uniform(fan.bearings[0] - 0.2, fan.bearings[-1] + 0.2, len(r))
    el = rng.uniform(-fan.vertical_aperture, fan.vertical_aperture, len(r))
    p = np.c_[r * np.cos(el) * np.cos(th), r * np.cos(el) * np.sin(th), r * np.sin(el)]
    centres = (np.floor((p @ T_sonar[:3, :3].T + T_sonar[:3, 3]) / res) + 0.5) * res
    got = fan_veto(fan, T, centres, res, 0.1, depth)
    assert_same((got,), (reference_fan_veto(fan, T, centres, res, 0.1, depth),))


@pytest.mark.parametrize("seed", range(12))
def test_frame_contribution_matches_the_numpy_carving(seed):
    """Two or three fans on one body, with points; some frames carve nothing."""
    rng = np.random.default_rng(3000 + seed)
    fans = rig_fans(seed)
    T, res, depth = random_pose(rng), rng.choice([0.1, 0.2]), rng.choice([0.0, 0.5])
    pts = rng.uniform(-6, 6, (60, 3))
    want = reference_frame_contribution(T, pts, fans, res, 0.1, depth)
    assert_same(frame_contribution(T, pts, fans, res, 0.1, depth, threads=False), want)


def test_random_fans_carve_and_veto():
    """The random cases above are not vacuous: most fans carve, and in several frames
    one fan's detections veto voxels another carved."""
    carved = 0
    for seed in range(30):
        rng = np.random.default_rng(1000 + seed)
        carved += reference_carve_fan(random_fan(seed), random_pose(rng), 0.1, 0.1).count() > 1000
    vetoed = 0
    for seed in range(12):
        rng = np.random.default_rng(3000 + seed)
        fans = rig_fans(seed)
        T = random_pose(rng)
        _, masks = union_blocks(*[reference_carve_fan(f, T, 0.1, 0.1) for f in fans])
        carved_by_any = np.logical_or.reduce(masks).sum()
        _, _, free = reference_frame_contribution(T, np.zeros((0, 3)), fans, 0.1, 0.1, 0.5)
        vetoed += free.sum() < carved_by_any
    assert carved >= 15 and vetoed >= 3


# ------------------------------------------------------------------ beam lookups


@SETTINGS
@given(kind=st.sampled_from(BEARING_TABLES), seed=st.integers(0, 2**16))
def test_beam_lookups_match_their_definitions(kind, seed):
    """beam_of is searchsorted over the float32 mid-bearings (clipped to a beam) and
    monotone; beam spans equal the NumPy lookups; span minima and maxima equal those of
    the slices."""
    rng = np.random.default_rng(seed)
    b = bearing_table(kind, rng)
    tab = beam_table(b)
    theta = np.sort(rng.uniform(b[0] - 0.5, b[-1] + 0.5, 1500)).astype(np.float32)
    theta[::7] = b[rng.integers(0, len(b), len(theta[::7]))]  # exactly on beams and edges
    if len(b) > 1:
        theta[3::7] = ((b[1:] + b[:-1]) / 2).astype(np.float32)[
            rng.integers(0, len(b) - 1, len(theta[3::7]))
        ]
    theta.sort()
    e = _beam_ofs(theta, tab)
    edges = ((b[1:] + b[:-1]) / 2).astype(np.float32)
    assert (e == np.clip(np.searchsorted(edges, theta), 0, len(b) - 1)).all()
    assert (np.diff(e) >= 0).all()
    assert tab.own_beams == (_beam_ofs(b.astype(np.float32), tab) == np.arange(len(b))).all()
    half = rng.uniform(0, 0.3, len(theta)).astype(np.float32)
    wide = half.astype(np.float64)  # the block level's spans are float64
    for lo, hi in ((theta - half, theta + half), (theta - wide, theta + wide)):
        got = _spans(lo, hi, theta, tab)
        assert (got == _beam_span(lo, hi, theta, b)).all()
    v = rng.uniform(-1, 10, len(b))
    least, most = _span_extremes(span_tables(v), *got)
    assert (least == [v[j0 : j1 + 1].min() for j0, j1 in got.T]).all()
    assert (most == [v[j0 : j1 + 1].max() for j0, j1 in got.T]).all()


@numba.njit(cache=True)
def _beam_ofs(theta, tab):
    return np.array([beam_of(t, tab) for t in theta])


@numba.njit(cache=True)
def _spans(lo, hi, theta, tab):
    out = np.empty((2, len(lo)), np.int64)
    for i in range(len(lo)):
        out[0, i], out[1, i] = beam_span(lo[i], hi[i], beam_of(theta[i], tab), tab)
    return out


@numba.njit(cache=True)
def _span_extremes(tab, j0, j1):
    least, most = np.empty(len(j0)), np.empty(len(j0))
    for i in range(len(j0)):
        least[i], most[i] = span_min(tab, j0[i], j1[i]), span_max(tab, j0[i], j1[i])
    return least, most


@SETTINGS
@given(
    n_b=st.integers(1, 40),
    n_runs=st.integers(1, 300),
    depth=st.sampled_from([0.0, 0.02, 0.5, -0.05]),
    seed=st.integers(0, 2**16),
)
def test_run_intervals_mark_the_summed_table_cells(n_b, n_runs, depth, seed):
    """The runs' intervals of marked cells are the cells the summed-area table marked
    (a positive running sum of +1 at each run's first cell, -1 after its last), also for
    overlapping runs, runs past the last cell and a negative depth."""
    rng = np.random.default_rng(seed)
    r_lo = rng.uniform(-0.5, 6.5, n_runs)
    runs = np.c_[rng.integers(0, n_b, n_runs), r_lo, r_lo + rng.exponential(0.2, n_runs)]
    bearings = np.linspace(-0.5, 0.5, n_b) if n_b > 1 else np.zeros(1)
    fan = SonarFan(np.eye(4), bearings, np.full(n_b, 2.0), 0.3, 0.1, 6.0, 0.0, 0.02, runs)
    table = _DetectionTable(fan, depth)
    marked = np.diff(np.diff(table.sat, axis=0), axis=1) > 0  # (n_c, n_b)
    starts, lo, hi = _run_cells(
        fan.detections, n_b, table.n_c, np.float32(0.1), np.float32(0.02), np.float32(depth)
    )
    mine = np.zeros_like(marked)
    for b in range(n_b):
        for i in range(starts[b], starts[b + 1]):
            assert lo[i] <= hi[i] and (i == starts[b] or lo[i] > hi[i - 1] + 1)
            mine[lo[i] : hi[i] + 1, b] = True
    assert (mine == marked).all()


@SETTINGS
@given(kind=st.sampled_from(BEARING_TABLES[:3]), seed=st.integers(0, 2**16))
def test_first_pass_rejection_is_exact(kind, seed):
    """The carving's first pass rejects a candidate by the limit of a beam near its
    bearing alone. Where that beam's centre sits exactly on the lobe interval's ends and
    the sphere's far side exactly on a limit, and in the gaps of uneven tables, the marks
    still equal the span test's."""
    rng = np.random.default_rng(seed)
    b = bearing_table(kind, rng)
    b32 = b.astype(np.float32)
    lobe = np.float32(rng.uniform(0.3, 1.5) * np.diff(b).min())
    n = 6000
    j = rng.integers(0, len(b), n)
    a = rng.choice([np.float32(0), np.float32(0.001), lobe], n).astype(np.float32)
    # bearings whose lobe interval ends on a beam centre, or near it
    theta = (b32[j] + rng.choice([-1, 1], n) * (a + lobe)).astype(np.float32)
    theta[::3] += rng.normal(0, 1e-6, len(theta[::3])).astype(np.float32)
    limit = np.where(rng.uniform(0, 1, len(b)) < 0.3, -1.0, rng.uniform(1, 5, len(b)))
    rv = np.float32(0.05)
    r = (limit[j].astype(np.float32) - rv).astype(np.float32)  # r + rv on the limit
    r[::2] = rng.uniform(0.5, 5.5, len(r[::2])).astype(np.float32)
    edge_lo, edge_hi = b[0] - 0.5 * np.diff(b).min(), b[-1] + 0.5 * np.diff(b).min()
    j0, j1 = _beam_span(theta - a - lobe, theta + a + lobe, theta, b)
    inside = (theta - a >= edge_lo) & (theta + a <= edge_hi)
    want = inside & (r + rv < _SpanTables(limit).min(j0, j1))
    assert want.any()
    tab = beam_table(b)
    assert tab.own_beams
    # and without the first pass (tables whose beams float32 could not tell apart)
    for beams in (tab, tab._replace(own_beams=False)):
        mask = np.zeros(n, bool)
        work = [np.empty(n, np.float32) for _ in range(3)] + [np.empty(n, np.int64)]
        args = (edge_lo, edge_hi, lobe, rv, beams, span_tables(limit), *work)
        _mark_free(mask, np.arange(n), theta, a, r, *args)
        assert (mask == want).all()


_estimate = numba.njit(lambda y, x: bearing_estimate(y, x))


def test_bearing_estimate_is_within_a_third_of_its_margin():
    """Every octant and both axes, at the ranges of a voxel grid, and the signed zeros."""
    rng = np.random.default_rng(7)
    angles = np.r_[np.linspace(-np.pi, np.pi, 20_001), rng.uniform(-np.pi, np.pi, 20_000)]
    radii = np.geomspace(0.01, 200.0, len(angles))
    rng.shuffle(radii)
    y = (radii * np.sin(angles)).astype(np.float32)
    x = (radii * np.cos(angles)).astype(np.float32)
    y = np.r_[y, np.float32(0), np.float32(-0.0), np.float32(0), np.float32(-0.0)]
    x = np.r_[x, np.float32(-1), np.float32(-1), np.float32(1), np.float32(1)]
    got = np.array([_estimate(a, b) for a, b in zip(y, x, strict=True)], np.float64)
    want = np.arctan2(y, x).astype(np.float64)
    assert np.abs(got - want).max() <= ESTIMATE_MARGIN_RAD / 3


@SETTINGS
@given(kind=st.sampled_from(BEARING_TABLES[:3]), seed=st.integers(0, 2**16))
def test_dropping_by_the_estimate_changes_no_mark(kind, seed):
    """Candidates whose lobe interval ends on a beam centre, whose far side is on a carve
    limit, or whose bearing is on the fan's edges: the marks of the exact test are the
    same with or without the candidates that the estimated bearing dropped first."""
    rng = np.random.default_rng(seed)
    b = bearing_table(kind, rng)
    b32 = b.astype(np.float32)
    step = np.diff(b).min()
    lobe, rv = np.float32(rng.uniform(0.3, 2.5) * step), np.float32(0.05)
    n = 6000
    j = rng.integers(0, len(b), n)
    r_xy = rng.uniform(0.1, 6.0, n)
    q = np.minimum(1, rv / r_xy).astype(np.float32)
    a = np.arcsin(q)
    ends = rng.choice([-1, 1], n) * (a + lobe + rng.integers(0, 6, n) * step)
    theta = b32[j] + ends + rng.normal(0, 1e-6, n) * (rng.uniform(0, 1, n) < 0.5)
    edge_lo, edge_hi = b[0] - 0.5 * step, b[-1] + 0.5 * step
    on_edge = rng.uniform(0, 1, n) < 0.1
    theta[on_edge] = (
        rng.choice([edge_lo, edge_hi], on_edge.sum())
        + rng.choice([-1, 1], on_edge.sum()) * a[on_edge]
    )
    x = (r_xy * np.cos(theta)).astype(np.float32)
    y = (r_xy * np.sin(theta)).astype(np.float32)
    limit = np.where(rng.uniform(0, 1, len(b)) < 0.3, -1.0, rng.uniform(1, 5, len(b)))
    r = np.where(rng.uniform(0, 1, n) < 0.5, limit[j] - rv, rng.uniform(0.2, 6.0, n)).astype(
        np.float32
    )
    tab, limits = beam_table(b), span_tables(limit)

    def marks(idx, x, y, q, r):
        k = len(idx)
        mask = np.zeros(n, bool)
        work = [np.empty(k, np.float32) for _ in range(3)] + [np.empty(k, np.int64)]
        th, half = np.arctan2(y, x), np.arcsin(q)
        _mark_free(mask, idx, th, half, r, edge_lo, edge_hi, lobe, rv, tab, limits, *work)
        return mask

    want = marks(np.arange(n), x, y, q, r)
    cand = [np.arange(n, dtype=np.int64), x.copy(), y.copy(), q.copy(), r.copy()]
    m = _drop_unfree(n, *cand, edge_lo, edge_hi, lobe, rv, tab, limits)
    assert 0 < m < n and want.any()
    assert (marks(*(c[:m] for c in cand)) == want).all()
