"""Sphere and capsule primitives, surface samples, sloped seabeds and the mooring field."""

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import minimize_scalar

from mapper.rig import default_rig
from mapper.sim.scenes import (
    THIN_EXTENT_M,
    Box,
    Capsule,
    Cylinder,
    HalfSpace,
    Scene,
    SceneError,
    Sphere,
    make_scene,
)
from mapper.sim.sonar_model import ImageModel, render
from mapper.sim.trajectories import make_trajectory
from mapper.transforms import make_transform, rpy_to_matrix

coord = st.floats(-2.0, 2.0)
point = st.tuples(coord, coord, coord)
radius = st.floats(0.005, 1.0)


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    n = np.linalg.norm(v)
    return v / n if n > 1e-3 else np.array([1.0, 0.0, 0.0])


def _check_ray(prim, o: np.ndarray, d: np.ndarray) -> None:
    """The entry distance agrees with the exact SDF along the ray: zero at t, positive
    before it, and never below zero on a ray reported as a miss."""
    t = prim.intersect(o[None], d[None])[0]
    scale = 1.0 + np.abs(o).max()
    s0 = prim.sdf(o[None])[0]
    if s0 < 0:
        assert np.isinf(t)  # rays from inside do not hit
    if s0 <= 1e-9:  # inside, or starting on the surface: no entry to check
        return
    if np.isfinite(t):
        assert t > 0
        hit = o + t * d
        assert abs(prim.sdf(hit[None])[0]) < 1e-9 * scale
        s = np.linspace(0.0, t, 200)[:-1] * (1 - 1e-9)
        assert (prim.sdf(o + s[:, None] * d) > -1e-12).all()
        n = prim.normal_at(hit[None])[0]
        assert abs(np.linalg.norm(n) - 1) < 1e-9
        assert n @ d <= 1e-9  # entering: the outward normal faces the ray
    else:
        # The SDF of a convex solid is convex along a line: its minimum is found reliably.
        res = minimize_scalar(
            lambda s: prim.sdf((o + s * d)[None])[0],
            bounds=(0.0, 20.0),
            method="bounded",
            options={"xatol": 1e-10},
        )
        assert res.fun > -1e-7


@settings(max_examples=300, deadline=None)
@given(center=point, r=radius, o=point, d=point)
def test_sphere_intersection_matches_sdf(center, r, o, d):
    _check_ray(Sphere(center, r), np.array(o) * 2, _unit(d))


@settings(max_examples=300, deadline=None)
@given(a=point, b=point, r=radius, o=point, d=point)
def test_capsule_intersection_matches_sdf(a, b, r, o, d):
    _check_ray(Capsule(a, b, r), np.array(o) * 2, _unit(d))


@settings(max_examples=100, deadline=None)
@given(a=point, b=point, r=radius, o=point)
def test_capsule_ray_aimed_at_its_axis_hits(a, b, r, o):
    cap = Capsule(a, b, r)
    o = np.array(o) * 3
    target = np.asarray(a) + 0.3 * (np.asarray(b) - np.asarray(a))
    if cap.sdf(o[None])[0] <= 1e-6 or np.linalg.norm(target - o) < 1e-6:
        return
    d = _unit(target - o)
    t = cap.intersect(o[None], d[None])[0]
    assert np.isfinite(t) and t <= np.linalg.norm(target - o) - r + 1e-9


def test_capsule_and_sphere_analytic_values():
    cap = Capsule((0.0, 0.0, 0.0), (0.0, 0.0, 2.0), 0.02)
    p = np.array([[1.0, 0.0, 1.0], [0.0, 0.0, 3.0], [0.0, 0.0, -1.0], [0.0, 0.01, 1.0]])
    np.testing.assert_allclose(cap.sdf(p), [0.98, 0.98, 0.98, -0.01], atol=1e-12)
    t = cap.intersect(np.array([[-5.0, 0.0, 1.0]]), np.array([[1.0, 0.0, 0.0]]))
    np.testing.assert_allclose(t, [5.0 - 0.02])
    # a slanted line: perpendicular distance from its axis
    slant = Capsule((0.0, 0.0, 0.0), (1.0, 0.0, 1.0), 0.01)
    np.testing.assert_allclose(slant.sdf(np.array([[0.0, 0.0, 1.0]])), [np.sqrt(0.5) - 0.01])
    ball = Sphere((1.0, 2.0, -3.0), 0.5)
    np.testing.assert_allclose(ball.sdf(np.array([[1.0, 2.0, -1.0]])), [1.5])
    t = ball.intersect(np.array([[1.0, 2.0, 0.0]]), np.array([[0.0, 0.0, -1.0]]))
    np.testing.assert_allclose(t, [2.5])
    np.testing.assert_allclose(ball.normal_at(np.array([[1.0, 2.0, -2.5]])), [[0, 0, 1.0]])


@pytest.mark.parametrize(
    "prim",
    [
        Sphere((0.3, -0.2, -1.0), 0.5),
        Sphere((0.0, 0.0, -4.0), 3.0, structure=False, role="relief"),
        Capsule((0.0, 0.0, -2.0), (0.5, 0.3, -0.5), 0.02),
        Capsule((1.0, 1.0, -1.0), (1.0, 1.0, -1.0), 0.1),  # zero length: a sphere
        Capsule((-1.0, 0.0, -1.0), (1.0, 0.0, -1.0), 0.075),  # horizontal
    ],
)
def test_mesh_is_closed_outward_and_within_bounds(prim):
    v, t = prim.mesh()
    lo, hi = prim.bounds()
    assert ((v >= lo - 1e-12) & (v <= hi + 1e-12)).all()
    np.testing.assert_allclose(prim.sdf(v), 0.0, atol=1e-12)  # vertices on the surface
    # bounds are tight: the mesh reaches them up to the tessellation
    np.testing.assert_allclose(v.min(axis=0), lo, atol=0.02 * prim.radius)
    np.testing.assert_allclose(v.max(axis=0), hi, atol=0.02 * prim.radius)
    # closed (every edge shared by two triangles) and outward (positive volume)
    edges = np.sort(np.vstack([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert (counts == 2).all()
    a, b, c = v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]
    vol = np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6
    r = prim.radius
    L = prim.length if isinstance(prim, Capsule) else 0.0
    exact = 4 / 3 * np.pi * r**3 + np.pi * r * r * L
    assert 0.97 * exact < vol <= exact


@pytest.mark.parametrize(
    "prim",
    [
        Sphere((0.3, -0.2, -1.0), 0.5),
        Capsule((0.0, 0.0, -2.0), (0.5, 0.3, -0.5), 0.02),
        Capsule((0.0, 0.0, -2.0), (0.0, 0.0, -0.5), 0.05),
        Cylinder((0.3, -0.2), 0.045, -3.0, 0.0),
        Box((0.1, 0.2, -1.0), (0.82, 0.6, 0.45)),
    ],
)
def test_surface_samples_lie_on_the_surface_at_the_spacing(prim):
    spacing = 0.05
    p, n = prim.surface_samples(spacing)
    np.testing.assert_allclose(prim.sdf(p), 0.0, atol=1e-12)
    np.testing.assert_allclose(n, prim.normal_at(p), atol=1e-9)
    # about one sample per spacing^2 of area, and no sample far from the next
    from scipy.spatial import cKDTree

    d, _ = cKDTree(p).query(p, k=2)
    assert np.median(d[:, 1]) <= spacing * 1.01 and d[:, 1].max() < 2 * spacing
    if isinstance(prim, Sphere):
        area = 4 * np.pi * prim.radius**2
    elif isinstance(prim, Capsule):
        area = 2 * np.pi * prim.radius * prim.length + 4 * np.pi * prim.radius**2
    elif isinstance(prim, Cylinder):
        r, h = prim.radius, prim.z_max - prim.z_min
        area = 2 * np.pi * r * h + 2 * np.pi * r * r
    else:
        a, b, c = prim.size
        area = 2 * (a * b + b * c + c * a)
    assert len(p) >= 0.9 * area / spacing**2


@pytest.mark.parametrize(
    "kw,field",
    [
        ({"center": (0.0, 0.0, 0.0), "radius": -1.0}, "radius"),
        ({"center": (0.0, 0.0), "radius": 1.0}, "center"),
    ],
)
def test_sphere_arguments_are_checked(kw, field):
    with pytest.raises(SceneError, match=field):
        Sphere(**kw)


def test_capsule_arguments_are_checked():
    with pytest.raises(SceneError, match="radius"):
        Capsule((0, 0, 0), (0, 0, 1), 0.0)
    with pytest.raises(SceneError, match="b"):
        Capsule((0, 0, 0), (0, np.nan, 1), 0.01)


def test_dict_round_trip_with_new_primitives_and_labels():
    ext = (-5, 5, -5, 5, -6, 1)
    scene = Scene(
        "t",
        (
            Sphere((0.0, 0.0, -2.0), 0.5, role="buoy"),
            Capsule((0.0, 0.0, -5.0), (0.2, 0.0, -2.0), 0.015),
            Sphere((2.0, 0.0, -8.0), 3.2, structure=False, role="relief"),
            HalfSpace((0.0, 0.0, 1.0), -5.0, ext, "floor"),
        ),
        (1.0, 0.5, 0.35, 0.35),
        ("buoy", "mooring line", "mound", "floor"),
    )
    back = Scene.from_dict(scene.to_dict())
    assert back == scene
    assert back.primitives[2].structure is False and back.primitives[0].structure is True
    assert list(back.structure_ids) == [0, 1]
    # default labels: kind for structure, role otherwise; older dicts have no labels
    d = scene.to_dict()
    del d["labels"]
    assert Scene.from_dict(d).labels == ("sphere", "capsule", "relief", "floor")
    with pytest.raises(SceneError, match="labels"):
        Scene("t", scene.primitives, labels=("a",))


def test_mooring_scene_thin_flags_labels_and_samples():
    scene = make_scene("mooring")
    labels = np.array(scene.primitive_names)
    thin = scene.thin_mask()
    assert set(labels[thin]) == {"mooring line", "mooring chain", "ground chain"}
    assert (labels == "mooring line").sum() == 3 and (labels == "buoy").sum() == 4
    for name in ("anchor block", "buoy", "crate", "pole", "pipe", "block"):
        assert name in labels and not thin[labels == name].any()
    for i in np.flatnonzero(thin):
        assert 0.01 <= scene.primitives[i].min_extent <= THIN_EXTENT_M
    pole = scene.primitives[int(np.flatnonzero(labels == "pole")[0])]
    assert pole.min_extent == pytest.approx(0.10)  # a 10 cm pole is not thin
    big_buoy = max(
        p.radius for p, lab in zip(scene.primitives, labels, strict=True) if lab == "buoy"
    )
    assert big_buoy == pytest.approx(0.5)
    floor_ids = [i for i, lab in enumerate(labels) if lab in ("floor", "mound", "surface")]
    assert not thin[floor_ids].any() and not np.isin(floor_ids, scene.structure_ids).any()

    s = scene.surface_samples(0.05)
    assert s.points.shape == s.normals.shape == (len(s.primitive_id), 3)
    assert set(np.unique(s.primitive_id)) == set(scene.structure_ids.tolist())
    np.testing.assert_array_equal(s.thin, thin[s.primitive_id])
    for i in np.unique(s.primitive_id):
        own = scene.primitives[i].sdf(s.points[s.primitive_id == i])
        assert np.abs(own).max() < 1e-6
    # exposed: in the water, not buried in the seabed or inside a buoy or anchor
    assert (scene.sdf(s.points) > -1e-6).all()
    all_pts = scene.surface_samples(0.05, exposed=False)
    assert len(all_pts.points) > len(s.points)
    assert (scene.sdf(all_pts.points) < -1e-3).any()
    with pytest.raises(SceneError, match="spacing_m"):
        scene.surface_samples(0.0)


@pytest.mark.parametrize("name", ["pier", "mooring"])
def test_field_seabeds_slope_and_have_relief(name):
    scene = make_scene(name)
    floor = [p for p in scene.primitives if getattr(p, "role", "") == "floor"]
    assert len(floor) == 1 and 0.99 < floor[0].normal[2] < 0.9995  # tilted 1.5-8 deg
    mounds = [p for p in scene.primitives if getattr(p, "role", "") == "relief"]
    assert len(mounds) >= 3 and not any(p.structure for p in mounds)
    n, off = np.asarray(floor[0].normal), floor[0].offset
    for m in mounds:
        top = m.center[2] + m.radius
        plane_z = (off - n[0] * m.center[0] - n[1] * m.center[1]) / n[2]
        assert 0.1 < top - plane_z < 0.5  # a low mound
        assert scene.seabed_z(np.array([m.center[:2]]))[0] == pytest.approx(top)
    # what stands or lies on the seabed touches it (lines hang from anchors, buoys float)
    for i in scene.structure_ids:
        if scene.labels[i] in ("mooring line", "mooring chain", "buoy"):
            continue
        p, _ = scene.primitives[i].surface_samples(0.02)
        assert (p[:, 2] - scene.seabed_z(p[:, :2])).min() <= 1e-9, scene.labels[i]


def test_tank_floors_stay_flat():
    for name in ("piling", "bop"):
        floor = [p for p in make_scene(name).primitives if getattr(p, "role", "") == "floor"]
        assert floor[0].normal == (0.0, 0.0, 1.0)


def test_mooring_trajectory_loops_at_altitude_with_the_field_ahead():
    scene = make_scene("mooring")
    traj = make_trajectory("mooring", scene, 300.0)
    t = np.linspace(0.0, 300.0, 3001)
    T = traj.pose(t)
    p = T[:, :3, 3]
    speed = np.linalg.norm(traj.velocity_map(t), axis=1)
    assert speed.max() <= 0.5 and speed.mean() >= 0.1
    assert np.abs(traj.angular_velocity_body(t)).max() < np.deg2rad(10)
    sdf = scene.sdf(p)
    assert sdf.min() > 0.5
    alt = p[:, 2] - scene.seabed_z(p[:, :2])
    assert 0.5 < alt.min() and alt.max() < 1.2  # about 1 m above the seabed
    # a few metres from the nearest object, never on top of the field
    struct = Scene("s", tuple(scene.primitives[i] for i in scene.structure_ids))
    d_obj = struct.sdf(p)
    assert 2.0 < d_obj.min() and np.percentile(d_obj, 50) < 6.0
    # returns to its start and revisits it
    assert np.linalg.norm(p[t > 60] - p[0], axis=1).min() < 0.5


def _field_pose(scene, xy, target_xy, altitude=1.0):
    """T_map_body level, at ``altitude`` above the seabed at ``xy``, facing ``target_xy``."""
    z = scene.seabed_z(np.array([xy]))[0] + altitude
    yaw = np.arctan2(target_xy[1] - xy[1], target_xy[0] - xy[0])
    return make_transform([xy[0], xy[1], z], rpy_to_matrix(0.0, 0.0, yaw))


def test_mooring_line_and_floor_object_appear_in_the_sonar_truth():
    rig = default_rig().with_preset("field")
    scene = make_scene("mooring")
    labels = np.array(scene.labels)
    # 1 m above the seabed, 4 m from the 1 m buoy's 3 cm line, the crate 2.5 m ahead.
    T = _field_pose(scene, (-4.0, -1.4), (0.0, -0.6))
    model = ImageModel(n_elevation_rays=48)
    hor = dataclasses.replace(rig.horizontal, n_beams=256)
    ver = dataclasses.replace(rig.vertical, n_beams=256)
    _, th = render(scene, T @ rig.T_body_horizontal, hor, np.random.default_rng(0), model=model)
    _, tv = render(scene, T @ rig.T_body_vertical, ver, np.random.default_rng(1), model=model)
    seen_h = set(labels[np.unique(th.surface_id[th.surface_id >= 0])])
    seen_v = set(labels[np.unique(tv.surface_id[tv.surface_id >= 0])])
    assert "mooring line" in seen_h & seen_v
    line = next(i for i, p in enumerate(scene.primitives) if p.kind == "capsule")
    assert scene.primitives[line].radius == pytest.approx(0.015)
    assert (th.surface_id == line).any() and (tv.surface_id == line).any()
    # the crate lies on the floor below the horizontal fan: only the vertical sonar sees it
    assert "crate" in seen_v and "crate" not in seen_h
    assert "floor" in seen_h and "floor" in seen_v
    assert {"ground chain", "pipe"} <= seen_v  # more debris on the floor ahead


@pytest.mark.parametrize("name", ["pier", "mooring"])
def test_level_horizontal_sonar_sees_the_field_seabed_all_along_the_loop(name):
    rig = default_rig().with_preset("field")
    scene = make_scene(name)
    traj = make_trajectory(name, scene, 150.0)
    p = traj.pose(np.linspace(0.0, 150.0, 300))[:, :3, 3]
    alt = p[:, 2] - scene.seabed_z(p[:, :2])
    assert 0.6 < alt.min() and alt.max() < 1.2  # holds about 1 m over the sloping seabed
    hor = dataclasses.replace(rig.horizontal, n_beams=64)
    model = ImageModel(n_elevation_rays=16)
    ground = [i for i, lab in enumerate(scene.labels) if lab in ("floor", "mound")]
    for t in np.linspace(0.0, 150.0, 8):
        T = traj.pose(t)[0] @ rig.T_body_horizontal
        _, truth = render(scene, T, hor, np.random.default_rng(0), model=model)
        rows = np.flatnonzero(np.isin(truth.surface_id, ground).any(axis=1))
        assert rows.size and hor.ranges[rows.min()] < 8.5  # the seabed from 8.5 m out at most
