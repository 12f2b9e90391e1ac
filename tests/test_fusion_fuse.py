"""End-to-end fusion: exact synthetic feature pairs through a non-trivial extrinsic; bad input."""

import dataclasses
import math

import numpy as np
import pytest

from mapper.fusion import FusedCloud, FusionConfig, FusionError, OrthogonalFusion
from mapper.rig import Mount, default_rig
from mapper.sonar import PolarImage, SonarError, SonarPair, cartesian_to_spherical
from mapper.transforms import apply, invert


def _rig_skewed():
    """The tank rig, pitched, with both sonars mounted off-nominal (rotation + translation)."""
    rig = default_rig().with_preset("tank").with_pitch(math.radians(12))
    d = math.radians
    h = dataclasses.replace(
        rig.horizontal, mount=Mount((0.30, 0.02, 0.05), (d(1.5), d(2.0), d(-1.0)))
    )
    v = dataclasses.replace(
        rig.vertical, mount=Mount((0.34, -0.03, -0.09), (d(88.0), d(-2.5), d(3.0)))
    )
    return dataclasses.replace(rig, horizontal=h, vertical=v)


def _grid_with(values: np.ndarray, grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``grid`` with its nearest samples replaced by ``values`` exactly; their indices."""
    g = grid.copy()
    idx = np.array([int(np.argmin(np.abs(g - v))) for v in values])
    assert len(set(idx.tolist())) == len(idx)
    g[idx] = values
    assert (np.diff(g) > 0).all()
    return g, idx


def _exact_pair(rig, points_h: np.ndarray, value: int = 200):
    """Images whose ranges/bearings contain each point's exact (range, angle) in each sonar."""
    T_h_v = invert(rig.T_body_horizontal) @ rig.T_body_vertical
    r_h, th_h, _ = cartesian_to_spherical(points_h)
    r_v, be_v, psi_v = cartesian_to_spherical(apply(invert(T_h_v), points_h))
    assert (np.abs(psi_v) < math.radians(9)).all()  # inside the vertical aperture
    images = []
    for cfg, r, a in ((rig.horizontal, r_h, th_h), (rig.vertical, r_v, be_v)):
        ranges, ri = _grid_with(r, cfg.ranges)
        bearings, bi = _grid_with(a, cfg.bearings)
        img = np.zeros((ranges.size, bearings.size), np.uint8)
        img[ri, bi] = value
        images.append(PolarImage(img, ranges, bearings, 1.0, cfg.vertical_aperture_rad))
    return SonarPair(*images)


def _points(n=6, seed=3):
    rng = np.random.default_rng(seed)
    r = 1.0 + 0.35 * np.arange(n) + rng.uniform(0, 0.05, n)  # distinct ranges
    th = np.deg2rad(np.linspace(-6, 6, n))[rng.permutation(n)]
    ph = np.deg2rad(np.linspace(-6, 6, n))[rng.permutation(n)]
    from mapper.sonar import spherical_to_cartesian

    return spherical_to_cartesian(r, th, ph)


@pytest.mark.parametrize("preset", ["brute_nocluster", "fast_nocluster", "brute_cluster"])
def test_exact_pairs_recovered_through_a_skewed_extrinsic(preset):
    rig = _rig_skewed()
    p = _points()
    pair = _exact_pair(rig, p)
    cfg = FusionConfig.preset(preset, min_samples=1, eps=0.05)
    cloud = OrthogonalFusion(rig, cfg).process(pair)
    assert isinstance(cloud, FusedCloud) and len(cloud) == len(p)
    order = np.argsort(np.linalg.norm(cloud.points_sonar, axis=1))
    err = np.linalg.norm(cloud.points_sonar[order] - p, axis=1)
    assert err.max() < 1e-3, err
    body = apply(rig.T_body_horizontal, p)
    np.testing.assert_allclose(cloud.points[order], body, atol=1e-3)
    assert cloud.points.dtype == np.float64 and cloud.intensity.dtype == np.float32
    assert (cloud.cost < 0.1).all()
    # Each horizontal beam holding a point reports it as its first return; others see nothing.
    fr = cloud.first_return_h
    assert np.isfinite(fr).sum() == len(p)


def test_paper_alignment_alone_is_not_exact_but_refinement_is():
    rig = _rig_skewed()
    p = _points()
    pair = _exact_pair(rig, p)
    errs = {}
    for it in (0, 3):
        cfg = FusionConfig.preset("brute_nocluster", refine_iterations=it)
        c = OrthogonalFusion(rig, cfg).process(pair)
        order = np.argsort(np.linalg.norm(c.points_sonar, axis=1))
        errs[it] = np.linalg.norm(c.points_sonar[order] - p, axis=1).max()
    assert errs[3] < 1e-3 < errs[0]


def test_fast_mode_is_seeded():
    rig = _rig_skewed()
    pair = _exact_pair(rig, _points(6, seed=5))
    cfg = FusionConfig.preset("fast_nocluster", k=2)
    a = OrthogonalFusion(rig, cfg, seed=7).process(pair)
    b = OrthogonalFusion(rig, cfg, seed=7).process(pair)
    np.testing.assert_array_equal(a.points, b.points)


def test_no_features_gives_an_empty_cloud():
    rig = default_rig().with_preset("tank")
    h, v = rig.horizontal, rig.vertical
    z = np.zeros((h.n_ranges, h.n_beams), np.uint8)
    pair = SonarPair(
        PolarImage(z, h.ranges, h.bearings), PolarImage(z.copy(), v.ranges, v.bearings)
    )
    c = OrthogonalFusion(rig).process(pair)
    assert len(c) == 0 and c.points.shape == (0, 3)
    assert c.first_return_h.shape == (h.n_beams,) and np.isinf(c.first_return_h).all()


def test_a_weak_surface_still_ends_the_free_space():
    # The absolute grey-level gates (gate="absolute", kept for reproducing old results).
    rig = default_rig().with_preset("tank")
    h, v = rig.horizontal, rig.vertical
    z = np.zeros((h.n_ranges, h.n_beams), np.uint8)
    img = z.copy()
    img[200:203, 5] = 80  # below the feature gate (120), above the first-return gate (50)
    img[300, 5] = 200
    pair = SonarPair(PolarImage(img, h.ranges, h.bearings), PolarImage(z, v.ranges, v.bearings))
    c = OrthogonalFusion(rig, FusionConfig(gate="absolute")).process(pair)
    assert c.first_return_h[5] == pytest.approx(h.ranges[200])
    assert np.isinf(np.delete(c.first_return_h, 5)).all()
    # The dense path (no first-return gate) agrees on where the surface is.
    cfg = FusionConfig(gate="absolute", first_return_min_intensity=None, min_intensity=None)
    assert OrthogonalFusion(rig, cfg).process(pair).first_return_h[5] <= h.ranges[200]


@pytest.mark.parametrize("gain_db", [-10.0, 0.0, 5.0])
def test_a_weak_surface_still_ends_the_free_space_at_any_display_gain(gain_db):
    # The default noise-referenced gates: a surface 15 dB over the noise (below the 25.5 dB
    # feature gate, above the 8.5 dB first-return gate) on a speckle background, on a
    # 62 dB display at three gains.
    rig = default_rig().with_preset("tank")
    h, v = rig.horizontal, rig.vertical
    rng = np.random.default_rng(2)
    mean = np.full((h.n_ranges, h.n_beams), 10 ** (-5.8))
    mean[200:203, 5:9] *= 10**1.5
    power = mean * rng.standard_exponential(mean.shape)
    q = np.clip((10 * np.log10(power) + gain_db + 62) / 62, 0, 1)
    img = (q * 255).astype(np.uint8)
    z = np.zeros_like(img)
    pair = SonarPair(PolarImage(img, h.ranges, h.bearings), PolarImage(z, v.ranges, v.bearings))
    c = OrthogonalFusion(rig).process(pair)
    assert np.all(np.abs(c.first_return_h[5:9] - h.ranges[201]) <= 1.5 * h.range_resolution_m)
    # Noise-only beams: the 8.5 dB gate passes about 1 in 1200 speckle pixels to CFAR,
    # about 0.4 per 500-bin beam (as the absolute gate 50 did at 0 dB): most see nothing.
    assert np.isinf(np.delete(c.first_return_h, range(5, 9))).mean() > 0.5
    # The dense path (SNR gates, CFAR on the SNR scale over the whole image) agrees.
    cfg = FusionConfig(window="2d")
    dense = OrthogonalFusion(rig, cfg).process(pair).first_return_h[5:9]
    assert np.all(dense <= h.ranges[203])


def test_empty_images_give_an_empty_cloud():
    rig = default_rig()
    h = rig.horizontal
    e = PolarImage(np.zeros((0, h.n_beams), np.uint8), np.zeros(0), h.bearings)
    c = OrthogonalFusion(rig).process(SonarPair(e, e))
    assert len(c) == 0 and c.first_return_h.shape == (h.n_beams,)


def test_one_empty_image_keeps_the_other_first_returns():
    rig = default_rig().with_preset("tank")
    h, v = rig.horizontal, rig.vertical
    img = np.zeros((h.n_ranges, h.n_beams), np.uint8)
    img[150:153, 40] = 200
    e = PolarImage(np.zeros((0, v.n_beams), np.uint8), np.zeros(0), v.bearings)
    c = OrthogonalFusion(rig).process(SonarPair(PolarImage(img, h.ranges, h.bearings), e))
    assert len(c) == 0 and c.first_return_h[40] == pytest.approx(h.ranges[150])
    assert c.first_return_v.shape == (v.n_beams,)


def test_images_of_different_sizes_are_fused():
    rig = _rig_skewed()
    p = _points()
    pair = _exact_pair(rig, p)
    v = pair.vertical
    v2 = PolarImage(v.intensities[:, ::2].copy(), v.ranges, v.bearings[::2], 1.0)
    c = OrthogonalFusion(rig, FusionConfig.preset("brute_nocluster")).process(
        SonarPair(pair.horizontal, v2)
    )
    assert c.first_return_v.shape == (v2.shape[1],)


def test_bad_input():
    rig = default_rig().with_preset("tank")
    f = OrthogonalFusion(rig)
    with pytest.raises(FusionError, match="pair"):
        f.process("not a pair")
    h = rig.horizontal
    with pytest.raises(SonarError, match="ranges"):  # mismatched shapes
        PolarImage(np.zeros((10, h.n_beams), np.uint8), h.ranges, h.bearings)
    with pytest.raises(SonarError, match="NaN"):
        PolarImage(np.full((h.n_ranges, h.n_beams), np.nan, np.float32), h.ranges, h.bearings)
    img = PolarImage(np.zeros((h.n_ranges, h.n_beams), np.float32), h.ranges, h.bearings)
    img.intensities[5, 5] = np.nan  # corrupted after construction
    with pytest.raises(FusionError, match="NaN"):
        f.process(SonarPair(img, img))
    with pytest.raises(FusionError, match="rig"):
        OrthogonalFusion("rig")
    with pytest.raises(FusionError, match="seed"):
        OrthogonalFusion(rig, seed=-1)


def test_no_overlap_is_a_clear_error():
    rig = default_rig().with_preset("tank")
    # The vertical sonar turned to look sideways: the two fans no longer intersect.
    v = dataclasses.replace(
        rig.vertical, mount=Mount((0.3, 0.0, -0.05), (math.radians(90), 0.0, math.radians(90)))
    )
    rig = dataclasses.replace(rig, vertical=v)
    h = rig.horizontal
    z = np.zeros((h.n_ranges, h.n_beams), np.uint8)
    pair = SonarPair(PolarImage(z, h.ranges, h.bearings), PolarImage(z, h.ranges, h.bearings))
    with pytest.raises(FusionError, match="do not overlap"):
        OrthogonalFusion(rig).process(pair)


def test_config_is_strict():
    with pytest.raises(FusionError, match="colour: unknown key"):
        FusionConfig.from_dict({"colour": 1})
    with pytest.raises(FusionError, match="mode"):
        FusionConfig.from_dict({"mode": "quick"})
    with pytest.raises(FusionError, match="threshold"):
        FusionConfig(threshold=0.0)
    with pytest.raises(FusionError, match="preset"):
        FusionConfig.preset("slow")
    c = FusionConfig.from_dict({"pfa": 0.1, "train": 40, "min_intensity": 65})
    assert c.pfa == 0.1 and c.min_intensity == 65.0
    d = FusionConfig()
    assert (d.detector, d.mode, d.clustering, d.threshold, d.k) == ("soca", "fast", True, 0.1, 10)


@pytest.mark.parametrize("iterations", [0, 3])
def test_refine_vertical_and_fused_points_are_the_numpy_formulation(iterations):
    from mapper.fusion.overlap import polar_points, refine_vertical
    from mapper.sonar import spherical_to_cartesian

    rig = _rig_skewed()
    T_h_v = invert(rig.T_body_horizontal) @ rig.T_body_vertical
    T_v_h = invert(T_h_v)
    rng = np.random.default_rng(iterations)
    n = 300
    r_v, r_h = rng.uniform(0.5, 30, n), rng.uniform(0.5, 30, n)
    beta, theta = rng.uniform(-0.8, 0.8, n), rng.uniform(-0.8, 0.8, n)
    psi = np.zeros(n)
    for it in range(iterations + 1):  # the NumPy formulation, call for call
        r_al, _, el_al = cartesian_to_spherical(
            apply(T_h_v, spherical_to_cartesian(r_v, beta, psi))
        )
        if it == iterations:
            break
        p_h = spherical_to_cartesian(0.5 * (r_h + r_al), theta, el_al)
        _, _, psi = cartesian_to_spherical(apply(T_v_h, p_h))
    got_r, got_el = refine_vertical(r_v, beta, theta, r_h, T_h_v, iterations)
    np.testing.assert_array_equal(got_r, r_al)
    np.testing.assert_array_equal(got_el, el_al)
    fused = polar_points(r_h, r_al, np.cos(el_al), np.sin(el_al), np.cos(theta), np.sin(theta))
    np.testing.assert_array_equal(fused, spherical_to_cartesian(0.5 * (r_h + r_al), theta, el_al))
