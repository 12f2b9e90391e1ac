"""Simulator scenes and trajectories: exact SDF, exact ray hits, determinism of geometry."""

import numpy as np
import pytest

from mapper._open3d import o3d
from mapper.sim.scenes import (
    SCENE_NAMES,
    Box,
    Cylinder,
    HalfSpace,
    Scene,
    SceneError,
    make_scene,
)
from mapper.sim.trajectories import TrajectoryError, make_trajectory


def _mesh_distance(vertices, triangles, points):
    rs = o3d.t.geometry.RaycastingScene()
    mesh = o3d.t.geometry.TriangleMesh(
        o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(triangles)
    )
    rs.add_triangles(mesh)
    return rs.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


@pytest.mark.parametrize(
    "prim",
    [
        Cylinder((0.3, -0.2), 0.2, -2.0, -0.5),
        Box((0.1, 0.2, -1.0), (0.82, 0.6, 0.45)),
    ],
)
def test_primitive_sdf_matches_mesh_distance_outside(prim):
    rng = np.random.default_rng(1)
    pts = rng.uniform([-1.5, -1.5, -3.0], [1.5, 1.5, 0.5], (4000, 3))
    sdf = Scene("t", (prim,)).sdf(pts)
    out = pts[sdf > 0.02]
    v, t = prim.mesh(resolution=256) if isinstance(prim, Cylinder) else prim.mesh()
    ref = _mesh_distance(v, t, out)
    # The 256-gon mesh is inside the true cylinder by at most r (1 - cos(pi/256)) ~ 15 um.
    np.testing.assert_allclose(Scene("t", (prim,)).sdf(out), ref, atol=1e-4)
    assert (sdf < 0).any()  # some samples fall inside, and there the sign is negative


def test_sdf_analytic_values():
    cyl = Cylinder((0.0, 0.0), 0.045, -3.0, 0.5)
    p = np.array([[1.0, 0.0, -1.0], [0.0, 0.0, -1.0], [0.0, 0.0, 1.5], [0.045 + 0.3, 0.0, 0.9]])
    np.testing.assert_allclose(
        Scene("c", (cyl,)).sdf(p), [0.955, -0.045, 1.0, np.hypot(0.3, 0.4)], atol=1e-12
    )
    box = Box((0.0, 0.0, 0.0), (2.0, 2.0, 2.0))
    q = np.array([[2.0, 0.0, 0.0], [2.0, 2.0, 2.0], [0.0, 0.0, 0.5]])
    np.testing.assert_allclose(Scene("b", (box,)).sdf(q), [1.0, np.sqrt(3), -0.5], atol=1e-12)
    floor = HalfSpace((0.0, 0.0, 1.0), -3.0, (-1, 1, -1, 1, -3, 0))
    np.testing.assert_allclose(Scene("f", (floor,)).sdf(np.array([[5.0, 2.0, -1.0]])), [2.0])


SAG_M = 1e-3  # curved primitives are meshed finely enough to lie this close to the truth


def _fine_mesh(scene):
    """The scene's mesh with spheres and capsules tessellated so finely that the mesh lies
    within about ``SAG_M`` of the analytic surfaces (a chord of angle a on radius R sags
    R (1 - cos(a / 2)); a UV sphere's quads sag up to about twice that)."""
    verts, tris, off = [], [], 0
    for p in scene.primitives:
        if p.kind in ("sphere", "capsule"):
            n = int(np.ceil(np.pi / np.arccos(1 - SAG_M / (2 * p.radius))))
            v, t = p.mesh(resolution=max(16, n + n % 4))
        else:
            v, t = p.mesh()
        verts.append(v)
        tris.append(t + off)
        off += len(v)
    return np.vstack(verts), np.vstack(tris).astype(np.int32)


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_scene_sdf_is_exact_in_water(name):
    scene = make_scene(name, floor=True, walls=True)
    v, t = scene.mesh()
    lo, hi = v.min(axis=0), v.max(axis=0)
    rng = np.random.default_rng(2)
    pts = rng.uniform(lo + 0.3, hi - 0.3, (3000, 3))
    pts = pts[pts[:, 2] < -0.05]
    sdf = scene.sdf(pts)
    out = pts[sdf > 0.05]
    assert len(out) > 500
    ref = _mesh_distance(*_fine_mesh(scene), out)
    # Cylinders are meshed with 64 sides: the mesh lies within r (1 - cos(pi/64)) of the truth.
    tol = max(0.175 * (1 - np.cos(np.pi / 64)), SAG_M) + 1e-4
    np.testing.assert_allclose(scene.sdf(out), ref, atol=tol)


def test_intersect_hits_surface_with_outward_normal():
    scene = make_scene("bop", floor=True, walls=True)
    rng = np.random.default_rng(3)
    o = np.tile([-3.0, 0.0, -1.5], (5000, 1))
    d = rng.normal(size=(5000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    t, n, ids = scene.intersect(o, d)
    hit = np.isfinite(t)
    assert hit.all()  # closed tank: every ray hits something
    p = o + t[:, None] * d
    np.testing.assert_allclose(scene.sdf(p), 0.0, atol=1e-9)
    assert (np.einsum("ij,ij->i", n, d) < 0).all()
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0)
    # the box and the pipe are both seen
    assert {0, 1} <= set(ids.tolist())
    # a ray straight at the box front face along +x
    t1, n1, i1 = scene.intersect(np.array([[-3.0, 0.1, -1.8]]), np.array([[1.0, 0.0, 0.0]]))
    np.testing.assert_allclose(t1, [3.0 - 0.41])
    np.testing.assert_allclose(n1, [[-1.0, 0.0, 0.0]])
    assert i1[0] == 1


def test_intersect_miss_and_shapes():
    scene = make_scene("piling", floor=False)
    t, n, ids = scene.intersect(np.array([[-3.0, 0.0, -1.0]]), np.array([[-1.0, 0.0, 0.0]]))
    assert np.isinf(t[0]) and ids[0] == -1
    t, n, ids = scene.intersect(np.array([[-3.0, 0.0, -1.0]]), np.array([[1.0, 0.0, 0.0]]))
    np.testing.assert_allclose(t, [3.0 - 0.045])
    with pytest.raises(SceneError, match="origins"):
        scene.intersect(np.zeros((3, 2)), np.zeros((3, 3)))
    with pytest.raises(SceneError, match="scene"):
        make_scene("reef")


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_scene_dict_round_trip_and_structure_mesh(name):
    scene = make_scene(name, floor=True, walls=True)
    assert Scene.from_dict(scene.to_dict()) == scene
    vs, _ = scene.structure_mesh()
    va, _ = scene.mesh()
    assert 0 < len(vs) < len(va)
    with pytest.raises(SceneError):
        Scene.from_dict({"name": "x", "primitives": [{"kind": "torus"}]})


def test_scene_dimensions_follow_the_paper():
    bop = make_scene("bop", floor=False, surface=False)
    pipe, box = bop.primitives
    assert pipe.radius * 2 == pytest.approx(0.09)
    assert box.size == (0.82, 0.82, 0.45)
    assert box.center[2] - pipe.z_min == pytest.approx(1.2)
    pier = make_scene("pier", floor=True)
    assert len(pier.structure_ids) == 6


@pytest.mark.parametrize(
    "scene_name,kind", [("piling", "orbit"), ("bop", "orbit_depths"), ("pier", "pier")]
)
def test_trajectories_are_smooth_realistic_and_keep_structure_in_view(scene_name, kind):
    scene = make_scene(scene_name)
    traj = make_trajectory(kind, scene, 240.0)
    t = np.linspace(0.0, 240.0, 2401)
    T = traj.pose(t)
    speed = np.linalg.norm(traj.velocity_map(t), axis=1)
    assert speed.max() <= 0.5 and speed.mean() >= 0.1
    assert np.abs(traj.angular_velocity_body(t)).max() < np.deg2rad(10)
    assert (scene.sdf(T[:, :3, 3]) > 0.5).all()  # never near a surface
    # consistency of the derivatives with the poses
    v_fd = np.gradient(T[:, :3, 3], t, axis=0)
    np.testing.assert_allclose(traj.velocity_map(t)[1:-1], v_fd[1:-1], atol=2e-4)
    vb = traj.velocity_body(t)
    np.testing.assert_allclose(
        np.einsum("nij,nj->ni", T[:, :3, :3], vb), traj.velocity_map(t), atol=1e-12
    )
    # the structure stays ahead (within +-30 deg of the bow)
    c = np.array(
        [
            np.mean(
                [
                    p.center_xy if hasattr(p, "center_xy") else p.center[:2]
                    for p in scene.primitives
                    if p.structure
                ],
                axis=0,
            )
        ]
    )[0]
    d = np.c_[c[0] - T[:, 0, 3], c[1] - T[:, 1, 3], np.zeros(len(t))]
    db = np.einsum("nji,nj->ni", T[:, :3, :3], d)
    assert (np.abs(np.arctan2(db[:, 1], db[:, 0])) < np.deg2rad(30)).all()
    if kind == "orbit_depths":
        assert np.ptp(T[:, 2, 3]) > 1.0
    if kind == "pier":
        # loops revisit: the vehicle comes back within 0.5 m of its start
        long = make_trajectory(kind, scene, 600.0)
        tl = np.linspace(0, 600, 6001)
        p = long.pose(tl)[:, :3, 3]
        far = tl > 60
        assert np.linalg.norm(p[far] - p[0], axis=1).min() < 0.5


def test_trajectory_errors():
    scene = make_scene("piling")
    with pytest.raises(TrajectoryError, match="kind"):
        make_trajectory("zigzag", scene, 10.0)
    with pytest.raises(TrajectoryError, match="duration"):
        make_trajectory("orbit", scene, -1.0)
    with pytest.raises(TrajectoryError, match="radius_m"):
        make_trajectory("orbit", scene, 10.0, radius_m=2.0)


def test_water_surface_bounds_the_water():
    scene = make_scene("piling", surface=True)
    roles = [getattr(p, "role", None) for p in scene.primitives]
    assert "surface" in roles
    assert scene.sdf(np.array([[1.0, 1.0, 0.5]]))[0] < 0  # air counts as solid for sound
    assert scene.sdf(np.array([[1.0, 1.0, -0.5]]))[0] == pytest.approx(0.5)
    t, _, ids = scene.intersect(np.array([[1.0, 1.0, -0.5]]), np.array([[0.0, 0.0, 1.0]]))
    assert t[0] == pytest.approx(0.5) and roles[ids[0]] == "surface"
    assert len(make_scene("piling", surface=False).primitives) == len(scene.primitives) - 1
