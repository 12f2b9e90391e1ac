"""Core geometry and rig configuration."""

import math
import tomllib

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from mapper.rig import DEFAULT_RIG, RigError, default_rig, rig_from_dict
from mapper.sonar import (
    PolarImage,
    SonarError,
    cartesian_to_spherical,
    overlap_mask,
    polar_to_cartesian_image,
    spherical_to_cartesian,
)
from mapper.transforms import apply, invert, make_transform, rpy_to_matrix


@given(
    st.floats(0.01, 100.0),
    st.floats(-math.pi + 1e-6, math.pi - 1e-6),
    st.floats(-math.pi / 2 + 1e-3, math.pi / 2 - 1e-3),
)
def test_eq1_round_trips(r, theta, phi):
    p = spherical_to_cartesian(np.array([r]), np.array([theta]), np.array([phi]))
    r2, t2, p2 = cartesian_to_spherical(p)
    assert r2[0] == pytest.approx(r, rel=1e-9)
    assert t2[0] == pytest.approx(theta, abs=1e-9)
    assert p2[0] == pytest.approx(phi, abs=1e-9)


def test_eq1_axes():
    # Bearing is about z (positive to port, +y); elevation lifts towards +z.
    np.testing.assert_allclose(spherical_to_cartesian(2.0, math.pi / 2, 0.0), [0, 2, 0], atol=1e-12)
    np.testing.assert_allclose(spherical_to_cartesian(2.0, 0.0, math.pi / 2), [0, 0, 2], atol=1e-12)


def test_vertical_sonar_bearing_is_elevation():
    rig = default_rig()
    # A beam of the vertical sonar at +10 deg points 10 deg up in the body frame.
    p_v = spherical_to_cartesian(3.0, math.radians(10), 0.0)
    p_b = apply(rig.T_body_vertical, p_v[None])[0] - rig.T_body_vertical[:3, 3]
    _, th, ph = cartesian_to_spherical(p_b[None])
    assert ph[0] == pytest.approx(math.radians(10), abs=1e-9)
    assert th[0] == pytest.approx(0.0, abs=1e-9)


def test_transform_inverse():
    T = make_transform([1, 2, 3], rpy_to_matrix(0.1, -0.2, 0.3))
    np.testing.assert_allclose(invert(T) @ T, np.eye(4), atol=1e-12)


def _image(n_r=100, n_b=64, r_max=10.0, aperture=2.2689280275926285):
    ranges = np.linspace(r_max / n_r, r_max, n_r)
    bearings = np.linspace(-aperture / 2, aperture / 2, n_b)
    return PolarImage(np.zeros((n_r, n_b), np.uint8), ranges, bearings)


def test_overlap_mask_is_the_companion_aperture_band():
    rig = default_rig()
    img = _image()
    v = rig.vertical
    mask = overlap_mask(
        img,
        rig.T_body_horizontal,
        (v.bearings[0], v.bearings[-1]),
        v.vertical_aperture_rad,
        v.range_m,
        rig.T_body_vertical,
    )
    # Far from the sonars, the kept beams are those within +-10 deg of boresight.
    far = mask[-10]
    kept = np.abs(img.bearings[far])
    assert kept.max() <= math.radians(10.5)
    assert far.sum() >= 1 and not far[0] and not far[-1]


def test_polar_to_cartesian_places_a_return():
    img = _image()
    data = img.intensities.copy()
    j = int(np.argmin(np.abs(img.bearings - math.radians(30))))
    data[49, j] = 255  # 5 m at +30 deg (port)
    out, (y_left, y_right, x_near, x_far) = polar_to_cartesian_image(
        PolarImage(data, img.ranges, img.bearings), pixel_size=0.05
    )
    iy, ix = np.unravel_index(np.argmax(out), out.shape)
    x = x_far - iy * 0.05
    y = y_left - ix * 0.05
    assert math.hypot(x, y) == pytest.approx(5.0, abs=0.15)
    assert math.degrees(math.atan2(y, x)) == pytest.approx(30, abs=3)


def test_polar_image_validation():
    img = _image()
    with pytest.raises(SonarError, match="intensities"):
        PolarImage(np.zeros((3,), np.uint8), img.ranges, img.bearings)
    with pytest.raises(SonarError, match="ranges"):
        PolarImage(img.intensities, img.ranges[:-1], img.bearings)
    with pytest.raises(SonarError, match="dtype"):
        PolarImage(img.intensities.astype(np.float64), img.ranges, img.bearings)
    bad = img.intensities.astype(np.float32)
    bad[0, 0] = np.nan
    with pytest.raises(SonarError, match="NaN"):
        PolarImage(bad, img.ranges, img.bearings)


def _rig_dict():
    return tomllib.loads(DEFAULT_RIG.read_text())


def test_default_rig_matches_the_paper():
    rig = default_rig()
    assert rig.horizontal.part_number == 1032 and rig.vertical.part_number == 1042
    assert math.degrees(rig.horizontal.horizontal_aperture_rad) == pytest.approx(130)
    assert math.degrees(rig.vertical.vertical_aperture_rad) == pytest.approx(20)
    dz = rig.T_body_horizontal[2, 3] - rig.T_body_vertical[2, 3]
    assert dz == pytest.approx(0.10)
    assert rig.with_preset("tank").horizontal.range_m == 5.0
    assert rig.pressure.depth_from_pressure(rig.pressure.pressure_from_depth(3.0)) == pytest.approx(
        3.0
    )


def test_rig_unknown_key_is_named():
    d = _rig_dict()
    d["dvl"]["colour"] = "red"
    with pytest.raises(RigError, match=r"dvl\.colour: unknown key"):
        rig_from_dict(d)


def test_rig_out_of_range_is_named():
    d = _rig_dict()
    d["sonar"]["horizontal"]["n_beams"] = 0
    with pytest.raises(RigError, match=r"sonar\.horizontal\.n_beams: must be >= 2"):
        rig_from_dict(d)
    d = _rig_dict()
    d["pressure"]["water"] = "brackish"
    with pytest.raises(RigError, match=r"pressure\.water"):
        rig_from_dict(d)
