"""Westman & Kaess single-sonar baseline: valid where its assumptions hold, says where not."""

import math

import numpy as np
import pytest

from mapper.fusion import BaselineConfig, FusionError, WestmanKaessBaseline
from mapper.rig import default_rig
from mapper.sim.scenes import make_scene
from mapper.sim.sonar_model import clean_energy
from mapper.sonar import PolarImage
from mapper.transforms import apply, make_transform


def _image(scene, rig, T_map_body):
    e, _ = clean_energy(scene, T_map_body @ rig.T_body_horizontal, rig.horizontal)
    img = np.clip(e / e.max() * 255, 0, 255).astype(np.uint8)
    h = rig.horizontal
    return PolarImage(img, h.ranges, h.bearings, 0.0, h.vertical_aperture_rad)


def test_piling_at_a_grazing_angle_is_reconstructed():
    scene = make_scene("piling", floor=False)
    rig = default_rig().with_preset("tank").with_pitch(math.radians(20))
    T = make_transform([-2.0, 0.0, -1.0], np.eye(3))
    cloud = WestmanKaessBaseline(rig, BaselineConfig(min_intensity=5)).process(
        _image(scene, rig, T)
    )
    assert len(cloud.points) > 100
    err = np.abs(scene.sdf(apply(T, cloud.points)))
    assert err.mean() < 0.05, err.mean()
    # Elevations stay inside the aperture; empty beams are reported, not invented.
    f = cloud.failures
    assert f["no_surface"] > 400 and f["ok"] >= 5
    assert set(np.unique(cloud.beam)) <= set(np.flatnonzero(cloud.column_status != 1))


def test_assumption_failures_are_reported():
    rig = default_rig().with_preset("tank")
    h = rig.horizontal
    img = np.zeros((h.n_ranges, h.n_beams), np.uint8)
    img[100:104, 10] = 100  # one surface run (cos(alpha) = 1/2) ...
    img[300:304, 10] = 100  # ... and a second return behind it
    img[100:400, 20] = 200  # a run far longer than the aperture allows at 1 m
    pi = PolarImage(img, h.ranges, h.bearings, 0.0, h.vertical_aperture_rad)
    c = WestmanKaessBaseline(rig, BaselineConfig(min_intensity=50, max_gap=2)).process(pi)
    assert c.column_status[10] == 3  # extra_returns
    assert c.column_status[20] == 2  # left_aperture
    assert c.column_status[0] == 1  # no_surface
    half = pi.vertical_aperture / 2
    el = np.arcsin(c.points_sonar[:, 2] / np.linalg.norm(c.points_sonar, axis=1))
    assert (el <= half + 1e-9).all() and (el >= -half - 1e-9).all()


def test_bad_input():
    rig = default_rig()
    with pytest.raises(FusionError, match="image"):
        WestmanKaessBaseline(rig).process("x")
    with pytest.raises(FusionError, match="k_quantile"):
        BaselineConfig(k_quantile=0)
    with pytest.raises(FusionError, match="colour"):
        BaselineConfig.from_dict({"colour": 1})
    h = rig.horizontal
    e = PolarImage(np.zeros((0, h.n_beams), np.uint8), np.zeros(0), h.bearings)
    c = WestmanKaessBaseline(rig).process(e)
    assert len(c.points) == 0 and (c.column_status == 1).all()
