"""Thin lines in simulated sonar images: seen through the ray footprint, never aliased away.

A 2 cm mooring line at 7 m is narrower than the ray spacing (3.1 cm across bearing, 3.9 cm
across the sub-rays). These tests pin that its energy does not depend on where it falls on
the ray grid, is the energy ray tracing gives on average, that the truth puts it where it
is, that it shadows only the part of the footprint it covers, and that scenes without thin
lines render bit for bit as before.
"""

import dataclasses

import numpy as np
import pytest

from mapper.rig import default_rig
from mapper.sim.dive import simulate_dive
from mapper.sim.scenes import Capsule, Cylinder, HalfSpace, Scene, SceneError, make_scene
from mapper.sim.sonar_model import ImageModel, _thin_lines, clean_energy, elevation_angles
from mapper.sonar import spherical_to_cartesian
from mapper.transforms import make_transform, rpy_to_matrix

EXT = (-20, 20, -20, 20, -20, 5)
FLAT = ImageModel(floor_texture=0.0)
RANGE_M = 7.0
LINE_RADIUS_M = 0.01  # a 2 cm line
ROLL_VERTICAL = make_transform([0.0, 0.0, 0.0], rpy_to_matrix(np.pi / 2, 0.0, 0.0))


def _narrow(sonar, n_beams: int):
    """The sonar with its beam spacing kept and only ``n_beams`` beams (a narrower fan
    renders faster; the sampling near the line is the same)."""
    dtheta = sonar.horizontal_aperture_rad / (sonar.n_beams - 1)
    return dataclasses.replace(
        sonar, n_beams=n_beams, horizontal_aperture_rad=dtheta * (n_beams - 1)
    )


def _dtheta(sonar) -> float:
    return float(sonar.bearings[1] - sonar.bearings[0])


def _vertical_line(x: float, y: float, half_height: float, radius: float = LINE_RADIUS_M):
    return Capsule((x, y, -half_height), (x, y, half_height), radius)


def _sweep_horizontal(sonar, radius=LINE_RADIUS_M, steps=17):
    """Summed clean energy of a vertical line at 7 m swept across two beam spacings."""
    dtheta = _dtheta(sonar)
    sums = []
    for beta in 0.31 * dtheta + np.linspace(0.0, 2 * dtheta, steps):
        x, y = RANGE_M * np.cos(beta), RANGE_M * np.sin(beta)
        scene = Scene("line", (_vertical_line(x, y, 2.0, radius),))
        E, _ = clean_energy(scene, np.eye(4), sonar, FLAT, truth=False)
        sums.append(E.sum())
    return np.array(sums)


def test_line_energy_does_not_depend_on_its_position_between_beams():
    sonar = _narrow(default_rig().horizontal, 41)
    for radius in (LINE_RADIUS_M, 0.025):  # a 2 cm line (thin) and a 5 cm chain (1.6 beams)
        s = _sweep_horizontal(sonar, radius)
        assert s.min() > 0
        assert (s.max() - s.min()) / s.mean() < 0.10


def test_line_energy_does_not_depend_on_its_position_between_sub_rays():
    """The vertical sonar (rolled 90 deg): its sub-rays span the body's bearing, so a
    vertical line is thin across them."""
    sonar = _narrow(default_rig().vertical, 81)  # 20 deg of beams: the line's +-8 deg
    dphi = float(np.diff(elevation_angles(sonar, FLAT))[0])
    sums = []
    for off in (0.31 + np.linspace(0.0, 2.0, 17)) * dphi * RANGE_M:
        scene = Scene("line", (_vertical_line(RANGE_M, off, 1.0),))
        E, truth = clean_energy(scene, ROLL_VERTICAL, sonar, FLAT)
        sums.append(E.sum())
        # every beam that covers the line sees it
        el = np.arcsin(np.linspace(-0.9, 0.9, 50) / np.hypot(RANGE_M, 1.0))
        beams = np.unique(np.round((el - sonar.bearings[0]) / _dtheta(sonar)).astype(int))
        assert (truth.surface_id[:, beams] == 0).any(axis=0).all()
    s = np.array(sums)
    assert s.min() > 0
    assert (s.max() - s.min()) / s.mean() < 0.10


def test_line_energy_is_that_of_fine_ray_tracing():
    """Unbiased: the footprint rendering of a 2 cm line carries the energy per beam width
    that ray tracing on a grid fine enough to resolve it gives (there the line is 5 rays
    across and traced as a solid)."""
    coarse = _narrow(default_rig().horizontal, 25)
    dtheta = _dtheta(coarse)
    fine = dataclasses.replace(coarse, n_beams=16 * 24 + 1)
    fine_model = dataclasses.replace(FLAT, n_elevation_rays=256)
    scene = Scene("line", (_vertical_line(RANGE_M, 0.0, 2.0),))
    E_c, _ = clean_energy(scene, np.eye(4), coarse, FLAT, truth=False)
    E_f, _ = clean_energy(scene, np.eye(4), fine, fine_model, truth=False)
    assert E_c.sum() * dtheta == pytest.approx(E_f.sum() * _dtheta(fine), rel=0.05)


def test_truth_places_the_line_where_it_is():
    sonar = _narrow(default_rig().horizontal, 41)
    vertical = _narrow(default_rig().vertical, 81)
    dphi = float(np.diff(elevation_angles(vertical, FLAT))[0])
    res = sonar.range_resolution_m
    for frac in (0.0, 0.25, 0.5):
        # horizontal sonar: the line between two beams; truth in its beams, on the line
        beta = frac * _dtheta(sonar)
        x, y = RANGE_M * np.cos(beta), RANGE_M * np.sin(beta)
        line = _vertical_line(x, y, 2.0)
        E, truth = clean_energy(Scene("line", (line,)), np.eye(4), sonar, FLAT)
        ii, jj = np.nonzero(truth.surface_id == 0)
        assert len(ii) >= 5  # 7 m to 7 m / cos(10 deg): 5 range bins
        # the beam whose footprint holds the line (exactly one per sub-ray: the band)
        assert np.abs(sonar.bearings[jj] - beta).max() <= 0.5 * _dtheta(sonar) + 1e-9
        p = spherical_to_cartesian(sonar.ranges[ii], sonar.bearings[jj], truth.elevation[ii, jj])
        footprint = RANGE_M * _dtheta(sonar)
        assert np.abs(line.sdf(p)).max() < footprint / 2 + res
        # vertical sonar: the elevation is the line's own bearing, within a range bin
        off = frac * dphi * RANGE_M
        line = _vertical_line(RANGE_M, off, 1.0)
        E, truth = clean_energy(Scene("line", (line,)), ROLL_VERTICAL, vertical, FLAT)
        ii, jj = np.nonzero(truth.surface_id == 0)
        assert len(ii) > 20
        p = spherical_to_cartesian(
            vertical.ranges[ii], vertical.bearings[jj], truth.elevation[ii, jj]
        )
        p = p @ ROLL_VERTICAL[:3, :3].T
        assert np.abs(p[:, 1] - off).max() < 0.2 * dphi * RANGE_M
        assert np.abs(line.sdf(p)).max() < RANGE_M * _dtheta(vertical) / 2 + res


def test_line_shadows_only_the_part_of_the_footprint_it_covers():
    """A 2 cm line 2 m in front of a wall hides 2 cm of the wall's 3.1 cm footprint in its
    beam: the wall loses that fraction of one beam's energy, not the whole beam."""
    sonar = _narrow(default_rig().horizontal, 41)
    j = 20  # the line on the boresight, on beam j's centre
    wall = HalfSpace((-1.0, 0.0, 0.0), -(RANGE_M + 2.0), EXT, "wall")
    line = _vertical_line(RANGE_M, 0.0, 3.0)
    E_wall, _ = clean_energy(Scene("w", (wall,)), np.eye(4), sonar, FLAT, truth=False)
    E_line, _ = clean_energy(Scene("l", (line,)), np.eye(4), sonar, FLAT, truth=False)
    E_both, _ = clean_energy(Scene("lw", (line, wall)), np.eye(4), sonar, FLAT, truth=False)
    behind = E_both - E_line  # the wall as seen past the line
    assert behind.min() > -1e-12
    lost = E_wall.sum() - behind.sum()
    covered = 2 * LINE_RADIUS_M / (RANGE_M * _dtheta(sonar))  # 0.64 of a beam
    assert lost / E_wall[:, j].sum() == pytest.approx(covered, rel=0.1)
    # and the shadow is in the line's beam only
    np.testing.assert_array_equal(behind[:, : j - 1], E_wall[:, : j - 1])


def test_chain_on_a_grazing_seabed_stays_visible():
    """A 4 cm chain lying across the view on a floor 1 m below: band rays half a sub-ray
    below it meet the seabed in front of it, which must not hide the chain."""
    sonar = _narrow(default_rig().horizontal, 81)
    floor = HalfSpace((0.0, 0.0, 1.0), -1.0, EXT, "floor")
    T = make_transform([0.0, 0.0, 0.0], rpy_to_matrix(0.0, np.deg2rad(5.0), 0.0))
    for x in RANGE_M + np.linspace(0.0, 0.1, 5):
        chain = Capsule((x, -0.6, -0.99), (x, 0.6, -0.99), 0.02)  # bedded 1 cm
        E, truth = clean_energy(Scene("c", (chain, floor)), T, sonar, FLAT)
        y_of_beam = x * np.tan(sonar.bearings)
        beams = np.abs(y_of_beam) < 0.5
        assert (truth.surface_id[:, beams] == 0).any(axis=0).all()


def test_scenes_without_thin_lines_and_rays_away_from_them_are_unchanged():
    """Bit for bit: a line out of view changes nothing; a line in view changes only the
    beams near it."""
    sonar = _narrow(default_rig().horizontal, 81)
    pile = Cylinder((5.0, 0.5), 0.045, -3.0, 1.0)  # the 9 cm piling: not thin
    floor = HalfSpace((0.0, 0.0, 1.0), -2.0, EXT, "floor")
    T = make_transform([0.0, 0.0, -1.0], rpy_to_matrix(0.0, np.deg2rad(15.0), 0.0))
    model = ImageModel()  # with the floor's texture
    ref, ref_truth = clean_energy(Scene("s", (pile, floor)), T, sonar, model)
    away = _vertical_line(-5.0, 0.0, 1.0)  # behind the sonar
    for line, far in ((away, np.ones(sonar.n_beams, bool)), (_vertical_line(6.0, -1.0, 3.0), None)):
        E, truth = clean_energy(Scene("s", (pile, floor, line)), T, sonar, model)
        if far is None:
            beam = np.argmin(np.abs(sonar.bearings - np.arctan2(-1.0, 6.0)))
            far = np.abs(np.arange(sonar.n_beams) - beam) > 2
            assert not np.array_equal(E[:, ~far], ref[:, ~far])
        np.testing.assert_array_equal(E[:, far], ref[:, far])
        np.testing.assert_array_equal(truth.surface_id[:, far], ref_truth.surface_id[:, far])
        np.testing.assert_array_equal(truth.elevation[:, far], ref_truth.elevation[:, far])


def test_line_seen_end_on_is_ray_traced():
    """Within 6 deg of end-on a line is a disc, not a line: rays meet its true solid."""
    sonar = _narrow(default_rig().horizontal, 41)
    phi = elevation_angles(sonar, FLAT)
    th, ph = sonar.bearings[20], phi[32]
    u = spherical_to_cartesian(1.0, th, ph)
    line = Capsule(tuple(5.0 * u), tuple(8.0 * u), LINE_RADIUS_M)  # along a ray
    E, truth = clean_energy(Scene("l", (line,)), np.eye(4), sonar, FLAT)
    ii, jj = np.nonzero(truth.surface_id == 0)
    assert len(ii) and sonar.ranges[ii].min() == pytest.approx(5.0 - LINE_RADIUS_M, abs=0.03)


def test_mooring_lines_are_in_every_beam_that_covers_them():
    """The mooring dive: the beams whose footprint covers a visible thin line show it in
    the truth (ray tracing missed about a quarter of them)."""
    dive = simulate_dive("mooring")
    scene = dive.scene
    lines = np.flatnonzero(scene.thin_mask())
    covered = shown = 0
    idx = 40
    T_h, T_v = dive.trajectory.pose(np.array([dive.pings.true_h[idx], dive.pings.true_v[idx]]))
    for T, sonar in (
        (T_h @ dive.rig.T_body_horizontal, dive.rig.horizontal),
        (T_v @ dive.rig.T_body_vertical, dive.rig.vertical),
    ):
        _, truth = clean_energy(scene, T, sonar, dive.image_model)
        Ti = np.linalg.inv(T)
        dtheta = _dtheta(sonar)
        for i in lines:
            prim = scene.primitives[i]
            a, b = np.asarray(prim.a), np.asarray(prim.b)
            pts = a + np.linspace(0.05, 0.95, 300)[:, None] * (b - a)
            q = pts @ Ti[:3, :3].T + Ti[:3, 3]
            r = np.linalg.norm(q, axis=1)
            # visible: nothing else in front of the axis point
            o = np.broadcast_to(T[:3, 3], pts.shape)
            t_other, _, _ = scene.intersect(o, (pts - o) / r[:, None], skip=[i])
            bearing, elev = np.arctan2(q[:, 1], q[:, 0]), np.arcsin(q[:, 2] / r)
            ok = (t_other > r) & (np.abs(elev) < sonar.vertical_aperture_rad / 2 - 0.002)
            ok &= (r < sonar.range_m - 0.1) & (np.abs(bearing) < sonar.bearings[-1])
            beams = np.unique(np.round((bearing[ok] - sonar.bearings[0]) / dtheta).astype(int))
            covered += len(beams)
            shown += int((truth.surface_id[:, beams] == i).any(axis=0).sum())
    assert covered > 100
    assert shown / covered > 0.9


def test_intersect_skip_makes_primitives_transparent():
    wall = HalfSpace((-1.0, 0.0, 0.0), -5.0, EXT, "wall")
    line = _vertical_line(3.0, 0.0, 1.0)
    scene = Scene("s", (line, wall))
    o, d = np.array([[0.0, 0.0, 0.0]]), np.array([[1.0, 0.0, 0.0]])
    t, _, ids = scene.intersect(o, d)
    assert ids[0] == 0 and t[0] == pytest.approx(3.0 - LINE_RADIUS_M)
    t, n, ids = scene.intersect(o, d, skip=[0])
    assert ids[0] == 1 and t[0] == pytest.approx(5.0)
    np.testing.assert_allclose(n[0], [-1.0, 0.0, 0.0])
    with pytest.raises(SceneError, match="skip"):
        scene.intersect(o, d, skip=[2])


@pytest.mark.parametrize("name", ["piling", "bop", "pier"])
def test_tank_and_pier_scenes_have_no_thin_lines(name):
    """The 9 cm tank pipe (and the 35 cm pilings) are wider than any ray spacing within
    the 10 m range of either default sonar, so those scenes render exactly as before."""
    model = ImageModel()
    for sonar in (default_rig().horizontal, default_rig().vertical):
        dphi = float(np.diff(elevation_angles(sonar, model))[0])
        limit = max(_dtheta(sonar), dphi) * (sonar.ranges[-1] + sonar.range_resolution_m)
        assert _thin_lines(make_scene(name), limit) == []
    # the mooring field's lines (1.5-5 cm) are thin, its 10 cm pole and 15 cm pipe not
    lines = _thin_lines(make_scene("mooring"), limit)
    assert sorted(make_scene("mooring").labels[ln.index] for ln in lines) == [
        "ground chain",
        "mooring chain",
        "mooring line",
        "mooring line",
        "mooring line",
    ]
