"""The compiled image scan makes the NumPy path's decisions, pixel for pixel."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from mapper.fusion.cfar import cfar_detect
from mapper.fusion.cfar_scan import scan_image
from mapper.fusion.free_space import beam_detections
from mapper.fusion.gates import estimate_noise_floor


def _numpy_scan(x, detector, train, guard, pfa, exact, noise, blank, g_fr, g_feat, mask):
    y = x if noise is None else noise.to_snr(x)
    det = cfar_detect(y, detector, train, guard, pfa, None, "1d", exact)
    det[:blank] = False
    feat = det & mask
    if g_feat is not None:
        feat &= x > g_feat
    if g_fr is not None:
        det &= x > g_fr
    return np.nonzero(feat), det


def _speckle_image(rng, n_r, n_b, n_targets):
    """A log-display image: exponential speckle in dB plus bright blobs, 0..255 floats."""
    power = rng.exponential(1.0, (n_r, n_b))
    for _ in range(n_targets):
        r, b = rng.integers(0, n_r), rng.integers(0, n_b)
        power[max(0, r - 2) : r + 3, max(0, b - 1) : b + 2] *= rng.uniform(10, 3000)
    grey = 16 + 10 * np.log10(power) * 255 / 62
    return np.clip(np.round(grey), 0, 255).astype(np.float32)


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**31),
    n_r=st.integers(1, 90),
    n_b=st.integers(1, 24),
    detector=st.sampled_from(["ca", "soca", "goca"]),
    train=st.sampled_from([4, 40]),
    guard=st.integers(0, 12),
    pfa=st.sampled_from([0.1, 0.3]),
    exact=st.booleans(),
    noise_gate=st.booleans(),
    blank=st.integers(0, 5),
    gates=st.sampled_from(
        [(None, None), (40.0, 120.0), (52.5, 120.42572700540157), (130.0, 120.0)]
    ),
    gap_m=st.sampled_from([0.0, 0.1]),
    uint8=st.booleans(),
)
def test_scan_equals_the_numpy_detector(
    seed, n_r, n_b, detector, train, guard, pfa, exact, noise_gate, blank, gates, gap_m, uint8
):
    rng = np.random.default_rng(seed)
    x = _speckle_image(rng, n_r, n_b, 4)
    mask = rng.random(x.shape) < 0.6
    noise = estimate_noise_floor(x) if noise_gate else None
    g_fr, g_feat = gates
    snr = None if noise is None else noise.snr_scale()
    ranges = 0.5 + np.arange(n_r) / 32
    gap = int(gap_m * 32)
    image = x.astype(np.uint8) if uint8 else x  # the grey levels are integers
    got = scan_image(
        image, detector, train, guard, pfa, exact, snr, blank, g_fr, g_feat, mask, ranges, gap,
        detection_image=True,
    )  # fmt: skip
    (rows, cols), det = _numpy_scan(
        x, detector, train, guard, pfa, exact, noise, blank, g_fr, g_feat, mask
    )
    np.testing.assert_array_equal(got.detections, det)
    np.testing.assert_array_equal(got.feat_rows, rows)
    np.testing.assert_array_equal(got.feat_cols, cols)
    assert got.feat_rows.dtype == got.feat_cols.dtype == np.intp
    fr, runs = beam_detections(det, ranges, gap_m)
    np.testing.assert_array_equal(got.first_return, fr)
    np.testing.assert_array_equal(got.runs, runs)


def _reference_runs(det, ranges, gap):
    """Each beam's runs of detections, merged across at most ``gap`` empty rows."""
    out, first = [], []
    for j in range(det.shape[1]):
        rows = np.flatnonzero(det[:, j])
        first.append(ranges[rows[0]] if rows.size else np.inf)
        groups: list[list[int]] = []
        for r in rows:
            if groups and r - groups[-1][1] - 1 <= gap:
                groups[-1][1] = r
            else:
                groups.append([r, r])
        out += [(j, ranges[lo], ranges[hi]) for lo, hi in groups]
    return np.array(first), np.array(out, np.float32).reshape(-1, 3)


@settings(max_examples=80, deadline=None)
@given(
    seed=st.integers(0, 2**31),
    n_r=st.integers(0, 40),
    n_b=st.integers(1, 9),
    density=st.floats(0.0, 1.0),
    gap_m=st.sampled_from([0.0, 0.05, 0.1, 0.3]),  # 0, 1, 3 and 9 bins
)
def test_beam_detections_are_each_beams_first_return_and_merged_runs(
    seed, n_r, n_b, density, gap_m
):
    rng = np.random.default_rng(seed)
    det = rng.random((n_r, n_b)) < density
    ranges = 0.5 + np.arange(n_r) / 32  # bins of 1/32 m: the gap in bins is exact
    fr, runs = beam_detections(det, ranges, gap_m)
    gap = int(gap_m * 32) if n_r > 1 else int(gap_m)
    want_fr, want_runs = _reference_runs(det, ranges, gap)
    if n_r == 0:
        want_fr = np.full(n_b, np.inf)
    np.testing.assert_array_equal(fr, want_fr)
    np.testing.assert_array_equal(runs, want_runs)
