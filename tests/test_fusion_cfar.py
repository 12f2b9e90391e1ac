"""CFAR detectors: threshold factors, false-alarm rates on exponential noise, point targets."""

import numpy as np
import pytest

from mapper.fusion import FusionError, cfar_detect, cfar_threshold
from mapper.fusion.cfar import alpha_ca, alpha_exact


@pytest.mark.parametrize(
    "n, pfa, ca, soca, goca",
    [(20, 0.2, 1.676, 2.080, 1.438), (40, 0.1, 2.370, 2.749, 2.122), (20, 1e-3, 8.25, 11.28, 7.24)],
)
def test_threshold_factors_match_the_worked_values(n, pfa, ca, soca, goca):
    assert alpha_ca(n, pfa) == pytest.approx(ca, abs=2e-3)
    assert alpha_exact("soca", 2, n // 2, pfa) == pytest.approx(soca, abs=1e-2)
    assert alpha_exact("goca", 2, n // 2, pfa) == pytest.approx(goca, abs=1e-2)


@pytest.fixture(scope="module")
def noise():
    return np.random.default_rng(0).exponential(1.0, size=(500, 512)).astype(np.float32)


@pytest.mark.parametrize("detector", ["ca", "soca", "goca"])
@pytest.mark.parametrize("window", ["1d", "2d"])
@pytest.mark.parametrize("pfa", [0.1, 0.01])
def test_false_alarm_rate_on_exponential_noise(noise, detector, window, pfa):
    det = cfar_detect(noise, detector, train=20, guard=4, pfa=pfa, window=window, exact=True)
    rate = det.mean()
    assert rate == pytest.approx(pfa, rel=0.2), rate


def test_os_false_alarm_rate(noise):
    rate = cfar_detect(noise, "os", train=24, guard=4, pfa=0.05)[20:-20].mean()
    assert rate == pytest.approx(0.05, rel=0.2)


def test_paper_factor_is_what_eq5_says(noise):
    # Eq. 5 with the cells of one side applied to the smaller side's mean alarms more often
    # than designed (SOCA) and GOCA less: the exact option fixes both.
    soca = cfar_detect(noise, "soca", 20, 4, 0.1, exact=False).mean()
    goca = cfar_detect(noise, "goca", 20, 4, 0.1, exact=False).mean()
    assert soca > 0.12 and goca < 0.08


@pytest.mark.parametrize("detector", ["ca", "soca", "goca", "os"])
@pytest.mark.parametrize("window", ["1d", "2d"])
def test_point_target_is_detected(noise, detector, window):
    if detector == "os" and window == "2d":
        pytest.skip("OS is 1-D only")
    img = noise.copy()
    img[250, 100] = 60.0
    img[3, 7] = 60.0  # near the edge: tested against the group that remains
    det = cfar_detect(img, detector, 20, 4, 1e-4, window=window, exact=True)
    assert det[250, 100]
    assert det[3, 7] or detector == "os"  # OS tests interior cells only
    assert det.mean() < 1e-3


def test_two_targets_soca_keeps_both():
    img = np.ones((200, 4), np.float32)
    img[100, :] = 50.0
    img[108, :] = 50.0  # in the training cells of the first: SOCA uses the clean side
    det = cfar_detect(img, "soca", 20, 4, 1e-3)
    assert det[100].all() and det[108].all()
    det_ca = cfar_detect(img, "goca", 20, 4, 1e-3)
    assert not det_ca[100].any()


def test_min_intensity_gate_and_uint8(noise):
    u8 = np.clip(noise * 20, 0, 255).astype(np.uint8)
    a = cfar_detect(u8, "soca", 20, 10, 0.2)
    b = cfar_detect(u8.astype(np.float32), "soca", 20, 10, 0.2)
    np.testing.assert_array_equal(a, b)
    g = cfar_detect(u8, "soca", 20, 10, 0.2, min_intensity=60)
    assert g.sum() < a.sum() and (u8[g] > 60).all()


def test_bad_input():
    with pytest.raises(FusionError, match="image"):
        cfar_detect(np.zeros(10, np.float32))
    bad = np.zeros((30, 4), np.float32)
    bad[3, 1] = np.nan
    with pytest.raises(FusionError, match="NaN"):
        cfar_detect(bad)
    with pytest.raises(FusionError, match="detector"):
        cfar_detect(np.zeros((30, 4), np.float32), detector="xx")
    with pytest.raises(FusionError, match="train"):
        cfar_detect(np.zeros((30, 4), np.float32), train=3)
    assert cfar_detect(np.zeros((0, 5), np.uint8)).shape == (0, 5)
    # An image shorter than the window is untestable, not an error.
    assert np.isinf(cfar_threshold(np.ones((5, 3), np.float32), train=20, guard=10)).all()


@pytest.mark.parametrize("detector", ["ca", "soca", "goca"])
def test_candidate_tests_match_the_dense_detector(detector):
    from mapper.fusion.cfar import cfar_test_pixels, first_detections

    rng = np.random.default_rng(4)
    x = np.clip(rng.exponential(25.0, (300, 64)), 0, 255).astype(np.uint8).astype(np.float32)
    x[150:160, 10:30] += 120
    dense = cfar_detect(x, detector, 40, 10, 0.1, min_intensity=90)
    r, c = np.nonzero(x > 90)
    ok = cfar_test_pixels(x, r, c, detector, 40, 10, 0.1)
    sparse = np.zeros_like(dense)
    sparse[r[ok], c[ok]] = True
    np.testing.assert_array_equal(sparse, dense)
    first = first_detections(x, 90, detector, 40, 10, 0.1)
    np.testing.assert_array_equal(first, np.where(dense.any(0), dense.argmax(0), -1))
