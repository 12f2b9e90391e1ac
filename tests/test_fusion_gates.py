"""Noise-referenced detection gates: the noise floor follows the display gain, decisions do
not move with it, the absolute gates do; the free-space gate under a display gamma."""

import math

import numpy as np
import pytest

from mapper.fusion import FusionConfig, FusionError
from mapper.fusion.gates import _fill_db, detect, estimate_noise_floor

NOISE_DB = -58.0  # mean noise power, dB, on a -62..0 dB display (the simulator's)


def display(power: np.ndarray, gain_db: float = 0.0, gamma: float = 1.0) -> np.ndarray:
    """8-bit log display of ``power``: dB + gain over a 62 dB window, gamma, quantised."""
    q = np.clip((10 * np.log10(power) + gain_db + 62.0) / 62.0, 0.0, 1.0) ** gamma
    return (q * 255).astype(np.uint8)


@pytest.fixture(scope="module")
def scene_power() -> np.ndarray:
    """Speckle (exponential power) on receiver noise, with returns at 15 and 35 dB SNR."""
    rng = np.random.default_rng(5)
    mean = np.full((500, 256), 10 ** (NOISE_DB / 10))
    mean[200:203, ::2] *= 10**1.5  # a weak surface: 15 dB over the noise
    mean[320:324, :] *= 10**3.5  # a strong one: 35 dB
    return mean * rng.standard_exponential(mean.shape)


@pytest.mark.parametrize("gain", [-10.0, -5.0, 0.0, 5.0])
def test_noise_floor_follows_the_display_gain(scene_power, gain):
    nf = estimate_noise_floor(display(scene_power, gain))
    true_level = (NOISE_DB + 62.0) * 255 / 62 + gain * 255 / 62  # grey level of the mean
    assert nf.level == pytest.approx(true_level, abs=2.5)


def test_feature_and_first_return_decisions_do_not_move_with_gain(scene_power):
    cfg = FusionConfig()
    ref = detect(display(scene_power), cfg)
    ref_fr = detect(display(scene_power), cfg, first_return=True)
    assert ref[320:324].any(axis=0).all()  # the strong surface is a feature on every beam
    assert not ref[200:203].any()  # the weak one is not ...
    assert ref_fr[200:203, ::2].any(axis=0).mean() > 0.9  # ... but it ends the free space
    for gain in (-10.0, -5.0, 5.0):
        x = display(scene_power, gain)
        det, fr = detect(x, cfg), detect(x, cfg, first_return=True)
        jac = (det & ref).sum() / (det | ref).sum()
        assert jac > 0.9, (gain, jac)
        first = np.where(fr.any(0), fr.argmax(0), -1)
        first_ref = np.where(ref_fr.any(0), ref_fr.argmax(0), -1)
        # Not all: a noise pixel near the gate flips with the grey-level rounding (93 % of the
        # beams agree at -10 dB, where the display floor hides most of the noise).
        assert (first == first_ref).mean() > 0.9, gain


def test_the_absolute_gates_move_with_gain(scene_power):
    # What the noise reference fixes: the old grey-level gates lose the weak surface's first
    # returns 10 dB darker and let noise end the free space 5 dB brighter.
    cfg = FusionConfig(gate="absolute")
    dark = detect(display(scene_power, -10.0), cfg, first_return=True)
    assert dark[200:203, ::2].any(axis=0).mean() < 0.5
    bright = detect(display(scene_power, 5.0), cfg, first_return=True)
    assert bright[:190].any(axis=0).mean() > 0.5  # noise first returns in the water


def test_a_display_gamma_below_one_does_not_end_the_free_space_in_the_water(scene_power):
    fr = detect(display(scene_power, gamma=0.7), FusionConfig(), first_return=True)
    assert fr[:190].any(axis=0).mean() < 0.2
    assert fr[320:324].any(axis=0).all()


def test_floor_fill_matches_monte_carlo():
    e = np.random.default_rng(0).standard_exponential(2_000_000)
    n = 10 * np.log10(e)
    for clip_db, floor_db in ((6.0, 3.6), (-4.0, 3.6), (1.0, 0.0)):
        v = np.maximum(n[n < clip_db] + floor_db, 0).mean()
        assert _fill_db(clip_db, floor_db) == pytest.approx(v, abs=0.02)


def test_gate_settings_are_checked():
    with pytest.raises(FusionError, match="FusionConfig.gate"):
        FusionConfig(gate="relative")
    with pytest.raises(FusionError, match="db_per_count"):
        FusionConfig(db_per_count=0.0)
    with pytest.raises(FusionError, match="noise_quantile"):
        FusionConfig(noise_quantile=1.5)
    with pytest.raises(FusionError, match="min_snr_db"):
        FusionConfig(min_snr_db=math.inf)
    with pytest.raises(FusionError, match="8-bit"):
        estimate_noise_floor(np.full((64, 64), 4000.0, np.float32))
    c = FusionConfig.from_dict({"gate": "absolute", "min_snr_db": 20})
    assert c.gate == "absolute" and c.min_snr_db == 20.0


@pytest.mark.parametrize(
    "shape, tile, step", [((500, 512), 64, 2), ((37, 91), 8, 3), ((5, 7), 3, 1)]
)
def test_tile_histograms_count_every_sampled_pixel_in_its_tile(shape, tile, step):
    from mapper.fusion.gates import _tile_histograms

    rng = np.random.default_rng(sum(shape))
    x = (rng.gamma(2.0, 40.0, shape) - 5.0).astype(np.float32)  # negatives and > 255 too
    n_tc = (shape[1] - 1) // step * step // tile + 1
    n_t = ((shape[0] - 1) // step * step // tile + 1) * n_tc
    hist, vmax = _tile_histograms(x, tile, step, n_tc, n_t)
    rows, cols = np.meshgrid(
        np.arange(0, shape[0], step), np.arange(0, shape[1], step), indexing="ij"
    )
    v = x[rows, cols]
    level = np.where(v > 0, v.astype(np.int64), 0)
    keep = level <= 255
    tile_of = (rows // tile) * n_tc + cols // tile
    want = np.zeros((n_t, 256), np.int64)
    np.add.at(want, (tile_of[keep], level[keep]), 1)
    np.testing.assert_array_equal(hist, want)
    assert vmax == v.max()


@pytest.mark.parametrize("seed", range(6))
def test_tile_statistics_are_the_numpy_formulation(seed):
    from mapper.fusion.gates import _quiet_tail, _tile_medians

    rng = np.random.default_rng(seed)
    n_t = int(rng.integers(1, 70))
    hist = np.zeros((n_t, 256), np.int64)
    for q in range(n_t):  # speckle-like tiles, some tiny, some empty or all at the floor
        size = int(rng.choice([0, 3, 40, 1024]))
        levels = np.clip(rng.normal(rng.uniform(0, 200), rng.uniform(0.1, 30), size), 0, 255)
        np.add.at(hist[q], levels.astype(np.int64), 1)
    cum = np.cumsum(hist, axis=1)
    want_n = cum[:, -1].astype(np.float64)
    full = want_n > 0
    if not full.any():
        return
    ok = want_n >= 16
    if not ok.any():
        ok = full
    want_j = np.argmax(cum >= 0.5 * want_n[:, None], axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        want_F = np.minimum(cum[np.arange(n_t), want_j] / want_n, (want_n - 0.5) / want_n)
    tiles, n, L, neg_F = _tile_medians(hist, 16)
    np.testing.assert_array_equal(tiles, np.flatnonzero(ok))
    np.testing.assert_array_equal(n, want_n[ok])
    np.testing.assert_array_equal(L, want_j[ok] + 1.0)
    np.testing.assert_array_equal(neg_F, -want_F[ok])
    tiles = rng.permutation(np.flatnonzero(full))[: int(rng.integers(1, full.sum() + 1))]
    exceed = np.cumsum(hist[tiles][:, ::-1], axis=1)[:, ::-1] / want_n[tiles][:, None]
    want_tail = np.append(np.median(exceed, axis=0), 0.0)
    np.testing.assert_array_equal(_quiet_tail(hist, tiles, want_n[tiles]), want_tail)
