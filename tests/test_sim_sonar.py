"""Simulated sonar images: plane and cylinder returns where geometry says, truth, determinism."""

import dataclasses

import numpy as np
import pytest

from mapper.rig import default_rig
from mapper.sim.dive import DIVES, SimError, simulate_dive
from mapper.sim.scenes import Cylinder, HalfSpace, Scene
from mapper.sim.sonar_model import ImageModel, clean_energy, render
from mapper.sonar import spherical_to_cartesian
from mapper.transforms import apply, make_transform, rpy_to_matrix

EXT = (-20, 20, -20, 20, -20, 5)
FLAT = ImageModel(floor_texture=0.0)  # no sediment texture: brightness follows geometry only


def _sonar(preset="tank", n_beams=256):
    rig = default_rig().with_preset(preset)
    return dataclasses.replace(rig.horizontal, n_beams=n_beams)


def test_plane_returns_at_expected_range_and_truth_lies_on_it():
    sonar = _sonar()
    wall = Scene("wall", (HalfSpace((-1.0, 0.0, 0.0), -3.0, EXT, "wall"),))
    T = np.eye(4)
    E, truth = clean_energy(wall, T, sonar, FLAT)
    theta = sonar.bearings
    seen = np.abs(theta) < np.deg2rad(40)  # 3 / cos(40 deg) = 3.9 m < 5 m
    peak = sonar.ranges[np.argmax(E, axis=0)]
    expected = 3.0 / np.cos(theta)
    np.testing.assert_allclose(peak[seen], expected[seen], atol=1.5 * sonar.range_resolution_m)
    assert (E[:, np.abs(theta) > np.deg2rad(55)] == 0).all()  # beyond 5 m: nothing
    # truth: every cell with a surface maps onto the plane x = 3 (within a range bin)
    ii, jj = np.nonzero(truth.surface_id >= 0)
    assert len(ii) > 100 and (truth.surface_id[ii, jj] == 0).all()
    p = spherical_to_cartesian(sonar.ranges[ii], theta[jj], truth.elevation[ii, jj])
    assert np.abs(p[:, 0] - 3.0).max() < sonar.range_resolution_m
    assert np.isnan(truth.elevation[truth.surface_id < 0]).all()
    # the noisy image is brightest on the wall too
    img, _ = render(wall, T, sonar, np.random.default_rng(0))
    assert img.intensities.dtype == np.uint8 and (np.diff(img.bearings) > 0).all()
    col = np.argmax(img.intensities.astype(float), axis=0)
    err = np.abs(sonar.ranges[col] - expected)[seen]
    assert np.median(err) < 3 * sonar.range_resolution_m


def test_cylinder_returns_at_expected_range_and_bearing():
    sonar = _sonar()
    cx, cy, rad = 3.0, 0.6, 0.2
    scene = Scene("pile", (Cylinder((cx, cy), rad, -3.0, 1.0),))
    T = make_transform([0.0, 0.0, -1.0], np.eye(3))
    E, truth = clean_energy(scene, T, sonar)
    d = np.hypot(cx, cy)
    th = sonar.bearings
    dtheta = th[1] - th[0]
    cols = np.flatnonzero(E.sum(axis=0) > 0)
    # the beams that see it lie within the tangent bearings, and cover them
    half = np.arcsin(rad / d)
    assert th[cols].min() == pytest.approx(np.arctan2(cy, cx) - half, abs=1.01 * dtheta)
    assert th[cols].max() == pytest.approx(np.arctan2(cy, cx) + half, abs=1.01 * dtheta)
    # each beam's leading edge is the ray-circle range in the horizontal plane
    ux, uy = np.cos(th[cols]), np.sin(th[cols])
    b = ux * cx + uy * cy
    r_lead = b - np.sqrt(np.maximum(b * b - (cx * cx + cy * cy - rad * rad), 0.0))
    first = np.array([sonar.ranges[np.flatnonzero(E[:, j])[0]] for j in cols])
    inner = np.abs(th[cols] - np.arctan2(cy, cx)) < half - 1.5 * dtheta
    np.testing.assert_allclose(first[inner], r_lead[inner], atol=0.6 * sonar.range_resolution_m)
    # the energy-weighted bearing is the cylinder's bearing
    w = E.sum(axis=0)
    assert (w * th).sum() / w.sum() == pytest.approx(np.arctan2(cy, cx), abs=0.5 * dtheta)
    # truth points lie on the cylinder
    ii, jj = np.nonzero(truth.surface_id == 0)
    p = apply(
        T, spherical_to_cartesian(sonar.ranges[ii], sonar.bearings[jj], truth.elevation[ii, jj])
    )
    assert np.abs(scene.sdf(p)).max() < 1.5 * sonar.range_resolution_m
    # elevations: the 20 deg aperture, and a near-vertical spread as the piling is vertical
    assert np.nanmax(np.abs(truth.elevation)) <= np.deg2rad(10) + 1e-6
    assert np.ptp(truth.elevation[ii, jj]) > np.deg2rad(15)
    img, _ = render(scene, T, sonar, np.random.default_rng(1))
    k, m = np.unravel_index(np.argmax(img.intensities), img.shape)
    assert (
        abs(sonar.ranges[k] - (d - rad)) < 0.1
        and abs(sonar.bearings[m] - np.arctan2(cy, cx)) < half + dtheta
    )


def test_floor_elevation_truth_with_downward_pitch_and_shadow():
    """Sonar 20 deg down over a floor 1.5 m below, a piling in front casting a shadow."""
    sonar = _sonar()
    floor = HalfSpace((0.0, 0.0, 1.0), -1.5, EXT)
    pile = Cylinder((2.0, 0.0), 0.1, -1.5, 1.0)
    scene = Scene("f", (pile, floor))
    T = make_transform([0.0, 0.0, 0.0], rpy_to_matrix(0.0, np.deg2rad(20), 0.0))
    E, truth = clean_energy(scene, T, sonar)
    ii, jj = np.nonzero(truth.surface_id == 1)
    assert len(ii) > 1000
    p = apply(
        T, spherical_to_cartesian(sonar.ranges[ii], sonar.bearings[jj], truth.elevation[ii, jj])
    )
    assert np.abs(p[:, 2] + 1.5).max() < 1.5 * sonar.range_resolution_m
    # floor seen from 1.5 / sin(30 deg) = 3 m at boresight
    j0 = np.argmin(np.abs(sonar.bearings))
    # the floor's nearest return in a beam: the aperture's lower edge (30 deg down)
    off = np.argmin(np.abs(sonar.bearings - np.deg2rad(15)))
    first = sonar.ranges[np.flatnonzero(truth.surface_id[:, off] == 1)[0]]
    th = sonar.bearings[off]
    ph = np.linspace(-np.deg2rad(10), np.deg2rad(10), 20001)
    dirs = apply(T, spherical_to_cartesian(1.0, th, ph)) - T[:3, 3]
    assert first == pytest.approx((1.5 / -dirs[:, 2]).min(), abs=1.5 * sonar.range_resolution_m)
    # behind the piling (bearing 0, beyond 3 m) the floor is in shadow
    far = sonar.ranges > 3.3
    assert (truth.surface_id[far, j0] == -1).all()
    assert (E[far, j0] == 0).all()
    assert (truth.surface_id[far, off] == 1).mean() > 0.9


def test_render_is_deterministic_given_rng():
    sonar = _sonar("field", 512)
    scene = Scene("pile", (Cylinder((5.0, 0.0), 0.2, -6, 1), HalfSpace((0, 0, 1.0), -3.0, EXT)))
    T = make_transform([0, 0, -1.0], rpy_to_matrix(0, 0.3, 0))
    a, ta = render(scene, T, sonar, np.random.default_rng(5))
    b, tb = render(scene, T, sonar, np.random.default_rng(5))
    c, _ = render(scene, T, sonar, np.random.default_rng(6))
    np.testing.assert_array_equal(a.intensities, b.intensities)
    np.testing.assert_array_equal(ta.elevation, tb.elevation)
    assert not np.array_equal(a.intensities, c.intensities)
    assert a.shape == (500, 512)
    with pytest.raises(SimError, match="rng"):
        render(scene, T, sonar, 5)
    with pytest.raises(SimError, match="T_map_sonar"):
        render(scene, np.eye(3), sonar, np.random.default_rng(0))


def test_ghost_is_a_delayed_copy():
    sonar = _sonar()
    scene = Scene("pile", (Cylinder((2.0, 0.0), 0.2, -3.0, 1.0),))
    no = ImageModel(ghost_probability=0.0, speckle_looks=1)
    yes = dataclasses.replace(
        no,
        ghost_probability=1.0,
        ghost_sector=(0.99, 0.99),
        ghost_extra_path_m=(1.0, 1.0),
        ghost_gain=(0.2, 0.2),
    )

    # Average many pings: speckle averages out, the ghost stays.
    def mean_image(model):
        rng = np.random.default_rng(3)
        return np.mean(
            [render(scene, np.eye(4), sonar, rng, model=model)[0].intensities for _ in range(6)],
            axis=0,
        )

    a, b = mean_image(no), mean_image(yes)
    near = sonar.ranges < 2.0
    assert abs(a[near].mean() - b[near].mean()) < 1.0
    # the piling's front is at 1.8 m; its ghost 1 m further, 7 dB down (~34 grey levels)
    ghost = (sonar.ranges > 2.78) & (sonar.ranges < 2.86)
    j = np.argmin(np.abs(sonar.bearings))
    assert b[ghost, j].max() > a[ghost, j].max() + 60
    assert b[ghost, j].max() < a[sonar.ranges < 1.9, j].max()


def test_dive_frames_are_deterministic_and_paired():
    dive = simulate_dive("piling", duration_s=1.0, seed=7)
    assert dive.rig.preset == "tank" and dive.rig.pitch_rad == pytest.approx(np.deg2rad(20))
    frames = list(dive.frames())
    assert len(frames) == 5
    f2 = dive.frame(2)
    np.testing.assert_array_equal(
        f2.pair.horizontal.intensities, frames[2].pair.horizontal.intensities
    )
    again = simulate_dive("piling", duration_s=1.0, seed=7).frame(2)
    np.testing.assert_array_equal(again.pair.vertical.intensities, f2.pair.vertical.intensities)
    other = simulate_dive("piling", duration_s=1.0, seed=8).frame(2)
    assert not np.array_equal(other.pair.vertical.intensities, f2.pair.vertical.intensities)
    for f in frames:
        assert f.pair.vertical.stamp == pytest.approx(f.stamp + dive.spec.vertical_delay_s)
        assert f.pair.horizontal.shape == (500, 512)
        assert (f.truth_h.surface_id == 0).any()  # the piling is in view in every frame
    stamps = [s.stamp for s in dive.nav_samples()]
    assert stamps == sorted(stamps)
    assert set(DIVES) == {"piling", "bop", "pier", "mooring"}
    with pytest.raises(SimError, match="duraton_s"):
        simulate_dive("piling", duraton_s=3)
    with pytest.raises(SimError, match="spec"):
        simulate_dive("reef")


def test_speckle_is_fully_developed_with_resolution_cell_grains():
    from mapper.sim.sonar_model import detected_power, quantise

    sonar = _sonar("field", 512)
    model = ImageModel(sidelobe_level=0.0)
    E = np.full((sonar.n_ranges, sonar.n_beams), 1e-2)
    p = detected_power(E, sonar, model, np.random.default_rng(0)).astype(float)
    core = p[20:-20, 20:-20]
    # exponential intensity: mean = energy + noise, std = mean (speckle contrast 1)
    assert core.mean() == pytest.approx(1e-2 + model.noise_floor, rel=0.03)
    assert core.std() / core.mean() == pytest.approx(1.0, abs=0.05)
    # grains span neighbouring beams (the 1 deg beam is ~4 beam spacings wide)
    c = np.corrcoef(core[:, :-1].ravel(), core[:, 1:].ravel())[0, 1]
    far = np.corrcoef(core[:, :-12].ravel(), core[:, 12:].ravel())[0, 1]
    assert c > 0.5 and abs(far) < 0.05
    # noise alone sits near the bottom of the 8-bit scale, a 0 dB return near the top
    q0 = quantise(detected_power(np.zeros_like(E), sonar, model, np.random.default_rng(1)), model)
    assert np.median(q0) < 20
    assert quantise(np.array([[1.0]], np.float32), model)[0, 0] == 255


@pytest.mark.parametrize("name", ["piling", "bop", "pier", "mooring"])
def test_truth_of_both_sonars_lies_on_the_scene(name):
    """End to end through the rig mounts: each truth pixel, placed with Eq. 1 in its own
    sonar's frame and moved to the map with the frame's pose, lies on a scene surface."""
    dive = simulate_dive(name, duration_s=2.0, seed=0)
    f = dive.frame(3)
    for truth, img, T_body_sonar, T_map_body in (
        (f.truth_h, f.pair.horizontal, dive.rig.T_body_horizontal, f.T_map_body_h),
        (f.truth_v, f.pair.vertical, dive.rig.T_body_vertical, f.T_map_body_v),
    ):
        ii, jj = np.nonzero(truth.surface_id >= 0)
        assert len(ii) > 20
        p = spherical_to_cartesian(img.ranges[ii], img.bearings[jj], truth.elevation[ii, jj])
        pm = apply(T_map_body @ T_body_sonar, p)
        res = img.range_resolution
        assert np.percentile(np.abs(dive.scene.sdf(pm)), 99) < res
        # the id names the primitive the point lies on
        sel = slice(None, None, max(1, len(ii) // 300))
        ids = truth.surface_id[ii, jj][sel]
        pts = pm[sel]
        d_own = np.array(
            [dive.scene.primitives[k].sdf(q[None])[0] for k, q in zip(ids, pts, strict=True)]
        )
        assert np.percentile(np.abs(d_own), 99) < res
        assert np.isnan(truth.elevation[truth.surface_id < 0]).all()
        assert (np.abs(truth.elevation[ii, jj]) <= img.vertical_aperture / 2 + 1e-6).all()
