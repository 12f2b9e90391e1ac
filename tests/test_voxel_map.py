"""Occupancy map: occupied/free/unknown sets, bad input, boxes, raycast, streaming."""

import numpy as np
import pytest

from mapper.transforms import make_transform, rpy_to_matrix
from mapper.voxel import FREE, OCCUPIED, UNKNOWN, MapConfig, MapError, OccupancyMap, SonarFan
from mapper.voxel.raycast_insert import scan_blocks, scan_keys, traverse
from mapper.voxel.store import BlockMasks, keys_to_blocks, union_blocks

RES = 0.1


def wall_frame(x_wall=5.0, n_beams=128):
    """A horizontal sonar at the body origin facing a wall x = x_wall: points and fan."""
    bearings = np.linspace(np.deg2rad(-30), np.deg2rad(30), n_beams)
    first = x_wall / np.cos(bearings)  # nearest point of each beam's arc is at elevation 0
    fan = SonarFan(np.eye(4), bearings, first, np.deg2rad(20), 0.2, 10.0)
    y, z = np.meshgrid(np.arange(-2.5, 2.5, 0.02), np.arange(-0.8, 0.8, 0.02), indexing="ij")
    pts = np.c_[np.full(y.size, x_wall + 0.01), y.ravel(), z.ravel()]
    inside = np.abs(np.arctan2(pts[:, 1], pts[:, 0])) <= np.deg2rad(30)
    inside &= np.abs(np.arcsin(pts[:, 2] / np.linalg.norm(pts, axis=1))) <= np.deg2rad(10)
    return pts[inside], fan


def test_plane_from_sonar_frame_sets():
    pts, fan = wall_frame()
    m = OccupancyMap(MapConfig(resolution=RES))
    st = m.integrate_frame(0, np.eye(4), pts, [fan])
    assert st.occupied_updates > 0 and st.free_updates > 0
    # the wall's voxels are occupied
    assert (m.occupancy(np.array([[5.05, 0.05, 0.05], [5.05, 1.05, -0.45]])) == OCCUPIED).all()
    # in front of the wall, inside the fan: free
    front = np.array([[1.05, 0.05, 0.05], [3.05, 1.05, 0.25], [4.55, -1.55, -0.15]])
    assert (m.occupancy(front) == FREE).all()
    # behind the wall (shadow), above the aperture, outside the bearings: unknown
    unk = np.array([[6.05, 0.05, 0.05], [3.05, 0.05, 1.55], [2.05, 3.05, 0.05], [-1.0, 0, 0]])
    assert (m.occupancy(unk) == UNKNOWN).all()
    # every free voxel is in front of the wall minus the margin, within the aperture
    free = m.free_points()
    r = np.linalg.norm(free, axis=1)
    assert free[:, 0].max() < 5.0 - RES + RES
    assert (np.abs(free[:, 2]) <= r * np.sin(np.deg2rad(10)) + 1e-9).all()
    # probability: 0.5 unknown, hit / miss probabilities on a single observation
    p = m.probability(np.array([[5.05, 0.05, 0.05], [1.05, 0.05, 0.05], [6.05, 0.05, 0.05]]))
    np.testing.assert_allclose(p, [0.7, 0.4, 0.5], atol=1e-6)


def test_fan_in_rotated_rig_and_vertical_sonar():
    # A vertical sonar (rolled +90 deg about x) images the same wall; its arc spans y.
    pts, fan = wall_frame()
    roll = make_transform(np.zeros(3), rpy_to_matrix(np.pi / 2, 0, 0))
    vfan = SonarFan(roll, fan.bearings, fan.first_return, fan.vertical_aperture, 0.2, 10.0)
    m = OccupancyMap(MapConfig(resolution=RES))
    m.integrate_frame(0, np.eye(4), np.zeros((0, 3)), [vfan])
    # bearing of the vertical sonar is elevation: z up to x * tan(30 deg), |y| <= x tan(10 deg)
    assert m.occupancy(np.array([[3.05, 0.05, 1.45]]))[0] == FREE
    assert m.occupancy(np.array([[3.05, 1.45, 0.05]]))[0] == UNKNOWN
    # a body pose moves the fan with the vehicle
    T = make_transform(np.array([10.0, 0, 0]), rpy_to_matrix(0, 0, np.pi / 2))
    m2 = OccupancyMap(MapConfig(resolution=RES))
    m2.integrate_frame(0, T, pts, [fan])
    assert m2.occupancy(np.array([[10.05, 3.05, 0.05]]))[0] == FREE  # body x -> map y
    assert m2.occupancy(np.array([[10.05, 5.05, 0.05]]))[0] == OCCUPIED


def cylinder_points(center=(4.0, 0.0), radius=1.0, origin=(0.0, 0.0, 0.0)):
    a = np.linspace(0, 2 * np.pi, 720, endpoint=False)
    z = np.arange(-1.0, 1.0, 0.02)
    A, Z = np.meshgrid(a, z, indexing="ij")
    p = np.c_[
        center[0] + radius * np.cos(A.ravel()), center[1] + radius * np.sin(A.ravel()), Z.ravel()
    ]
    normal = p[:, :2] - np.asarray(center)
    origin = np.asarray(origin)
    visible = ((origin[:2] - p[:, :2]) * normal).sum(axis=1) > 0
    return p[visible]


def test_cylinder_by_raycast_insertion():
    origin = np.array([0.01, 0.02, 0.03])
    pts = cylinder_points(origin=origin)
    m = OccupancyMap(MapConfig(resolution=RES))
    st = m.insert_pointcloud(pts, origin, max_range=10.0)
    assert st.beyond_range == 0
    occ = m.occupied_points()
    d_axis = np.linalg.norm(occ[:, :2] - [4.0, 0.0], axis=1)
    assert (np.abs(d_axis - 1.0) < RES).all()  # occupied voxels lie on the cylinder wall
    q = np.array([[1.55, 0.05, 0.05], [2.55, 0.05, -0.45]])
    assert (m.occupancy(q) == FREE).all()  # between sensor and cylinder
    q = np.array([[4.05, 0.05, 0.05], [6.05, 0.05, 0.05], [4.05, 0.05, 3.05]])
    assert (m.occupancy(q) == UNKNOWN).all()  # inside, behind, above
    # the front of the cylinder is occupied
    assert m.occupancy(np.array([[3.0 + 0.05, 0.0 + 0.05, 0.05]]))[0] == OCCUPIED


def _segment_hits_box(o, e, lo, hi):
    d = e - o
    t0, t1 = 0.0, 1.0
    for a in range(3):
        if abs(d[a]) < 1e-15:
            if o[a] < lo[a] or o[a] > hi[a]:
                return False
        else:
            ta, tb = (lo[a] - o[a]) / d[a], (hi[a] - o[a]) / d[a]
            t0, t1 = max(t0, min(ta, tb)), min(t1, max(ta, tb))
    return t0 <= t1 + 1e-12


def test_traversal_is_exact():
    rng = np.random.default_rng(3)
    o = np.array([0.031, 0.072, 0.113])
    e = rng.uniform(-2, 2, (40, 3))
    ray, keys, _ = traverse(o[None], e, RES)
    for i in range(len(e)):
        mine = {tuple(k) for k in keys[ray == i]}
        k0, k1 = np.floor(np.minimum(o, e[i]) / RES), np.floor(np.maximum(o, e[i]) / RES)
        grid = np.stack(
            np.meshgrid(*[np.arange(a, b + 1) for a, b in zip(k0, k1, strict=True)], indexing="ij"),
            -1,
        )
        truth = {
            tuple(int(x) for x in k)
            for k in grid.reshape(-1, 3)
            if _segment_hits_box(o, e[i], k * RES, (k + 1) * RES)
        }
        # corner grazes (measure-zero touches) may differ; everything else must match
        assert mine <= truth and len(truth - mine) <= 2


@pytest.mark.parametrize("n_rays", [3000, 9000])  # 9000: split over the map's threads
def test_fast_scan_equals_generic_traversal(n_rays):
    rng = np.random.default_rng(1)
    o = rng.uniform(-1, 1, 3)
    p = rng.uniform(-6, 6, (n_rays, 3))
    bk, hm, fm, nf = scan_blocks(p, o, RES, 5.0)
    h, f, nf2 = scan_keys(p, o, RES, 5.0)
    bk2, (hm2, fm2) = keys_to_blocks(h, f)
    fm2 &= ~hm2
    assert nf == nf2 > 0
    _, (a, b, c, d) = union_blocks(
        BlockMasks(bk, hm), BlockMasks(bk, fm), BlockMasks(bk2, hm2), BlockMasks(bk2, fm2)
    )
    assert (a == c).all()
    assert (b != d).sum() <= 2  # floating-point ties on voxel edges


def test_max_range_truncation_like_octomap():
    m = OccupancyMap(MapConfig(resolution=RES))
    st = m.insert_pointcloud(np.array([[20.05, 0.05, 0.05]]), np.array([0.05, 0.05, 0.05]), 5.0)
    assert st.beyond_range == 1 and st.occupied_updates == 0
    assert m.occupancy(np.array([[4.85, 0.05, 0.05]]))[0] == FREE
    assert m.occupancy(np.array([[5.15, 0.05, 0.05]]))[0] == UNKNOWN


def test_nonfinite_points_dropped_and_counted():
    m = OccupancyMap(MapConfig(resolution=RES))
    pts = np.array([[1.0, 0, 0], [np.nan, 0, 0], [np.inf, 1, 1], [2.0, 0, 0]])
    st = m.insert_pointcloud(pts, np.zeros(3))
    assert st.dropped_nonfinite == 2 and st.points == 4
    pts2, fan = wall_frame()
    pts2 = np.vstack([pts2, [[np.nan, np.nan, np.nan]]])
    st2 = m.integrate_frame(7, np.eye(4), pts2, [fan])
    assert st2.dropped_nonfinite == 1
    assert m.stats()["dropped_points"] == 3


@pytest.mark.parametrize(
    "call, name",
    [
        (lambda m: m.insert_pointcloud(np.zeros((5, 2)), np.zeros(3)), "points_map"),
        (lambda m: m.insert_pointcloud(np.zeros((5, 3), np.int32), np.zeros(3)), "points_map"),
        (lambda m: m.insert_pointcloud(np.zeros((5, 3)), np.zeros(2)), "origin_map"),
        (lambda m: m.integrate_frame(0, np.eye(3), np.zeros((1, 3))), "T_map_body"),
        (lambda m: m.integrate_frame(0, np.eye(4), [[0, 0, 0]]), "points_body"),
        (lambda m: m.integrate_frame("a", np.eye(4), np.zeros((1, 3))), "frame_id"),
        (lambda m: m.integrate_frame(0, np.eye(4), np.zeros((1, 3)), [object()]), "fans[0]"),
        (lambda m: m.occupancy(np.zeros(3)), "points"),
        (lambda m: m.distance(np.zeros((2, 3), np.float16).astype(np.int8)), "points"),
        (lambda m: m.distance(np.zeros((2, 3)), max_distance=-1), "max_distance"),
        (lambda m: m.raycast(np.zeros((2, 3)), np.ones((3, 3)), 5.0), "directions"),
        (lambda m: m.occupancy_grid(np.zeros(3), -np.ones(3)), "box_max"),
        (lambda m: m.move_frames({42: np.eye(4)}), "new_poses"),
    ],
)
def test_bad_arguments_are_named(call, name):
    m = OccupancyMap()
    with pytest.raises(MapError) as e:
        call(m)
    assert name in str(e.value)
    assert isinstance(e.value, ValueError)


def test_sonarfan_validation():
    with pytest.raises(MapError, match="first_return"):
        SonarFan(np.eye(4), np.linspace(-1, 1, 4), np.ones(3), 0.3, 0.1, 10.0)
    with pytest.raises(MapError, match="bearings"):
        SonarFan(np.eye(4), np.array([0.0, -1.0]), np.ones(2), 0.3, 0.1, 10.0)
    with pytest.raises(MapError, match="vertical_aperture"):
        SonarFan(np.eye(4), np.linspace(-1, 1, 4), np.ones(4), 4.0, 0.1, 10.0)


def test_config_from_dict_strict():
    assert MapConfig.from_dict({"resolution": 0.05}).resolution == 0.05
    with pytest.raises(MapError, match="resolutoin"):
        MapConfig.from_dict({"resolutoin": 0.05})
    with pytest.raises(MapError, match="prob_hit"):
        MapConfig(prob_hit=0.3)


def test_oversized_box_refused_with_limit():
    m = OccupancyMap(MapConfig(resolution=RES, max_box_voxels=1000))
    with pytest.raises(MapError, match="max_box_voxels=1000") as e:
        m.occupancy_grid(np.zeros(3), np.full(3, 5.0))
    assert "125000" in str(e.value)


def test_occupancy_grid_matches_point_queries():
    pts, fan = wall_frame()
    m = OccupancyMap(MapConfig(resolution=RES))
    m.integrate_frame(0, np.eye(4), pts, [fan])
    grid, origin, res = m.occupancy_grid(
        np.array([3.93, -1.27, -0.61]), np.array([5.61, 0.88, 0.52])
    )
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in grid.shape], indexing="ij"), -1).reshape(
        -1, 3
    )
    centres = origin + (idx + 0.5) * res
    np.testing.assert_array_equal(grid.reshape(-1), m.occupancy(centres))
    assert (grid == OCCUPIED).any() and (grid == FREE).any() and (grid == UNKNOWN).any()


def test_raycast_first_occupied_voxel():
    pts, fan = wall_frame()
    m = OccupancyMap(MapConfig(resolution=RES))
    m.integrate_frame(0, np.eye(4), pts, [fan])
    o = np.array([[0.05, 0.05, 0.05], [0.05, 0.05, 0.05], [0.05, 0.05, 0.05]])
    d = np.array([[1.0, 0, 0], [1.0, 0.2, 0.05], [-1.0, 0, 0]])
    hit, p, dist = m.raycast(o, d, 20.0)
    assert hit.tolist() == [True, True, False]
    np.testing.assert_allclose(p[0], [5.0, 0.05, 0.05], atol=1e-9)
    assert abs(p[1, 0] - 5.0) < 1e-9
    assert np.isinf(dist[2]) and np.isnan(p[2]).all()
    assert m.occupancy(p[:2] + 1e-6 * d[:2] / np.linalg.norm(d[:2], axis=1)[:, None]).tolist() == [
        1,
        1,
    ]


def test_clear_reset_version_and_changed_since():
    pts, fan = wall_frame()
    m = OccupancyMap(MapConfig(resolution=RES))
    v0 = m.version
    m.integrate_frame(0, np.eye(4), pts, [fan])
    assert m.version > v0
    v1 = m.version
    c, s = m.changed_since(v0)
    assert len(c) == len(s) and (s == OCCUPIED).sum() == m.stats()["occupied"]
    assert (s != UNKNOWN).all() and len(s) == m.stats()["voxels"]  # full fetch: known only
    np.testing.assert_array_equal(m.occupancy(c), s)
    assert len(m.changed_since(v1)[0]) == 0
    n = m.clear_box(np.array([4.5, -3, -2]), np.array([6, 3, 2]))
    assert n > 0 and m.stats()["occupied"] == 0
    c, s = m.changed_since(v1)
    assert len(c) and (s != OCCUPIED).all() and (s == UNKNOWN).any()
    np.testing.assert_array_equal(m.occupancy(c), s)
    n2 = m.clear_sphere(np.array([2.0, 0, 0]), 0.5)
    assert n2 > 0 and m.occupancy(np.array([[2.05, 0.05, 0.05]]))[0] == UNKNOWN
    m.reset()
    assert m.stats()["voxels"] == 0 and m.stats()["frames"] == 0
    with pytest.raises(MapError, match="reset"):
        m.changed_since(v1)


def test_snapshot_is_independent():
    pts, fan = wall_frame()
    m = OccupancyMap(MapConfig(resolution=RES))
    m.integrate_frame(0, np.eye(4), pts, [fan])
    snap = m.snapshot()
    before = snap.occupied_points().copy()
    m.clear_box(np.array([-10.0, -10, -10]), np.array([10.0, 10, 10]))
    assert m.stats()["occupied"] == 0
    np.testing.assert_array_equal(snap.occupied_points(), before)
    assert snap.version < m.version


def _conservative_reference(fan, T, margin, keys):
    """Per-voxel definition of conservative carving, float64, beams by an overlap matrix."""
    Tms = T @ fan.T_body_sonar
    p = ((keys + 0.5) * RES - Tms[:3, 3]) @ Tms[:3, :3]
    rho = np.sqrt(3) / 2 * RES
    r = np.linalg.norm(p, axis=1)
    rxy = np.hypot(p[:, 0], p[:, 1])
    th = np.arctan2(p[:, 1], p[:, 0])
    el = np.arcsin(p[:, 2] / r)
    b = fan.bearings
    hb = 0.5 * np.median(np.diff(b))
    lobe = max(hb, fan.beam_width / 2)
    a_th = np.arcsin(np.minimum(1, rho / rxy))
    a_el = np.arcsin(np.minimum(1, rho / r))
    lim = np.minimum(fan.first_return, fan.max_range) - fan.range_resolution - margin
    overlap = np.abs(b[None, :] - th[:, None]) <= (a_th + lobe)[:, None]
    lim_min = np.where(overlap, lim[None, :], np.inf).min(axis=1)
    free = (r - rho >= fan.min_range) & (r + rho < lim_min) & (rxy > rho)
    free &= np.abs(el) + a_el <= fan.vertical_aperture / 2
    free &= (th - a_th >= b[0] - hb) & (th + a_th <= b[-1] + hb)
    return free


def test_carving_matches_brute_force_definition():
    """Block-pruned vectorised carving equals the conservative per-voxel definition (the
    voxel's bounding sphere inside the fan and before the first return of every beam
    whose lobe overlaps it) on the whole box."""
    from mapper.voxel.carving import carve_fan, fan_bounds
    from mapper.voxel.store import _LOCAL

    rng = np.random.default_rng(4)
    bearings = np.linspace(np.deg2rad(-65), np.deg2rad(65), 96)
    first = rng.uniform(1.0, 6.0, len(bearings))
    first[::5] = np.inf
    mount = make_transform(np.array([0.3, 0.0, 0.05]), rpy_to_matrix(np.pi / 2, 0.2, 0.0))
    for beam_width in (0.0, np.deg2rad(4.0)):
        fan = SonarFan(
            mount, bearings, first, np.deg2rad(20), 0.3, 6.0, beam_width, range_resolution=0.02
        )
        T = make_transform(np.array([1.0, -2.0, -0.5]), rpy_to_matrix(0.1, 0.3, 0.7))
        margin = RES
        got = carve_fan(fan, T, RES, margin)
        vk = (got.bkeys[:, None, :] << 3) + _LOCAL[None]
        mine = {tuple(k) for k in vk[got.mask].tolist()}
        # reference: every voxel of the bounding box, no pruning
        lo, hi = fan_bounds(fan, T @ fan.T_body_sonar, 6.0)
        k0, k1 = np.floor(lo / RES).astype(int), np.floor(hi / RES).astype(int)
        g = np.stack(
            np.meshgrid(*[np.arange(a, b + 1) for a, b in zip(k0, k1, strict=True)], indexing="ij"),
            -1,
        ).reshape(-1, 3)
        ref = {tuple(k) for k in g[_conservative_reference(fan, T, margin, g)].tolist()}
        assert len(ref) > 1000
        assert len(mine ^ ref) <= 1e-3 * len(ref)  # float32 ties on the region's boundary


def _voxel_spheres(p):
    """Range, bearing, elevation of sonar-frame voxel centres, and the half angles their
    bounding spheres subtend in bearing and in elevation."""
    rho = np.sqrt(3) / 2 * RES
    r = np.linalg.norm(p, axis=1)
    rxy = np.hypot(p[:, 0], p[:, 1])
    th = np.arctan2(p[:, 1], p[:, 0])
    el = np.arcsin(p[:, 2] / r)
    return r, th, el, np.arcsin(np.minimum(1, rho / rxy)), np.arcsin(np.minimum(1, rho / r))


def test_veto_matches_brute_force_definition():
    """fan_veto flags exactly the voxels whose sphere overlaps the fan and whose widened
    range interval meets a first return of a beam whose lobe overlaps it."""
    from mapper.voxel.carving import fan_veto

    rng = np.random.default_rng(5)
    bearings = np.linspace(np.deg2rad(-65), np.deg2rad(65), 64)
    first = rng.uniform(1.0, 6.0, len(bearings))
    first[::3] = np.inf
    fan = SonarFan(np.eye(4), bearings, first, np.deg2rad(20), 0.3, 6.0, np.deg2rad(2), 0.02)
    keys = rng.integers(-70, 70, (20000, 3))
    keys[:, 0] = np.abs(keys[:, 0])
    keys[:, 2] //= 4
    got = fan_veto(fan, np.eye(4), (keys + 0.5) * RES, RES, RES)
    rho = np.sqrt(3) / 2 * RES
    tol = rho + 0.02 + RES
    r, th, el, a_th, a_el = _voxel_spheres((keys + 0.5) * RES)
    lobe = max(np.deg2rad(1), 0.5 * np.median(np.diff(bearings)))
    overlap = np.abs(bearings[None, :] - th[:, None]) <= (a_th + lobe)[:, None]
    seen = np.isfinite(first)
    fr_lo = np.where(overlap & seen, first, np.inf).min(axis=1)
    fr_hi = np.where(overlap & seen, first, -np.inf).max(axis=1)
    ref = (np.abs(el) - a_el <= np.deg2rad(10)) & (r + tol >= fr_lo) & (r - tol <= fr_hi)
    assert ref.sum() > 500
    assert (got != ref).sum() <= 1e-3 * ref.sum()


def test_empty_inputs_change_nothing_but_version():
    m = OccupancyMap(MapConfig(resolution=RES))
    st = m.insert_pointcloud(np.zeros((0, 3)), np.zeros(3))
    assert st.free_updates == 0 and st.occupied_updates == 0 and m.stats()["voxels"] == 0
    assert m.occupancy(np.zeros((0, 3))).shape == (0,)
    d, g, n = m.distance(np.ones((2, 3)))
    assert (d == 5.0).all() and (g == 0).all()
    assert len(m.extract_mesh().triangles) == 0


def test_far_coordinates_refused_with_the_argument_named():
    m = OccupancyMap(MapConfig(resolution=RES))
    with pytest.raises(MapError, match="points_map"):
        m.insert_pointcloud(np.array([[1e9, 0.0, 0.0]]), np.zeros(3))
    with pytest.raises(MapError, match="origin_map"):
        m.insert_pointcloud(np.zeros((1, 3)), np.array([1e9, 0.0, 0.0]))
    with pytest.raises(MapError, match="points_body"):
        m.integrate_frame(0, np.eye(4), np.array([[1e9, 0.0, 0.0]]))
    assert m.version == 0
    assert m.occupancy(np.array([[1e9, 0.0, 0.0], [0.0, 0.0, 0.0]])).tolist() == [UNKNOWN] * 2
    assert m.distance(np.array([[1e9, 0.0, 0.0]]), unknown_as_occupied=True)[0][0] == 0.0


def test_veto_by_every_detection_run():
    """With detection runs, a voxel is vetoed when a run of a beam whose lobe overlaps it,
    extended by the veto depth, meets its widened range interval, also behind a beam's
    first return. Never fewer vetoes than that definition; extra ones only within one range
    cell of it (the rasterisation)."""
    from mapper.voxel.carving import fan_veto

    rng = np.random.default_rng(6)
    bearings = np.linspace(np.deg2rad(-65), np.deg2rad(65), 64)
    beam = rng.integers(0, 64, 150)
    r_lo = rng.uniform(0.5, 5.5, 150)
    runs = np.c_[beam, r_lo, r_lo + rng.uniform(0, 0.3, 150)]
    first = np.full(64, np.inf)
    np.minimum.at(first, beam, r_lo)
    cell, depth = 0.02, 0.4
    fan = SonarFan(np.eye(4), bearings, first, np.deg2rad(20), 0.3, 6.0, np.deg2rad(2), cell, runs)
    keys = rng.integers(-70, 70, (20000, 3))
    keys[:, 0] = np.abs(keys[:, 0])
    keys[:, 2] //= 4
    p = (keys + 0.5) * RES
    got = fan_veto(fan, np.eye(4), p, RES, RES, depth)
    tol = np.sqrt(3) / 2 * RES + cell + RES
    r, th, el, a_th, a_el = _voxel_spheres(p)
    lobe = max(np.deg2rad(1), 0.5 * np.median(np.diff(bearings)))
    in_ap = np.abs(el) - a_el <= np.deg2rad(10)

    def reference(slack):
        overlap = np.abs(bearings[runs[:, 0].astype(int)][None, :] - th[:, None])
        overlap = overlap <= (a_th + lobe)[:, None]
        meets = (r[:, None] + tol + slack >= runs[None, :, 1]) & (
            r[:, None] - tol - slack <= runs[None, :, 2] + depth
        )
        return in_ap & (overlap & meets).any(axis=1)

    strict, loose = reference(0.0), reference(cell)
    assert strict.sum() > 500
    # a detection behind the first return of its beam vetoes too
    assert (strict & (r - tol > first[np.argmin(np.abs(bearings[None] - th[:, None]), 1)])).any()
    assert (strict & ~got).sum() <= 1e-3 * strict.sum()
    assert not (got & ~loose).any()


def test_a_scan_without_points_changes_nothing():
    bk, hm, fm, nf = scan_blocks(np.zeros((0, 3)), np.array([0.3, 0.1, 0.2]), RES, 5.0)
    assert bk.shape == (0, 3) and hm.shape == fm.shape == (0, 512) and nf == 0
    m = OccupancyMap(MapConfig(resolution=RES))
    st = m.insert_pointcloud(np.zeros((0, 3)), np.array([0.3, 0.1, 0.2]), 5.0)
    assert st.occupied_updates == st.free_updates == 0 and m.stats()["voxels"] == 0
