"""Free space never erases an obstacle: thin and small objects seen from many poses.

An ideal sonar (independent of the simulator's image model) reports, per beam, the nearest
surface anywhere in the beam's lobe and elevation aperture; fused points (hits) exist in a
few frames only, as when fusion fails to match a thin line most of the time. Every frame
carves with both fans. The share of each object's surface voxels the map calls FREE must
stay at or below 1 %.
"""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from mapper.rig import default_rig
from mapper.sim.scenes import Box, Cylinder, HalfSpace, Scene
from mapper.sonar import spherical_to_cartesian
from mapper.transforms import make_transform, rpy_to_matrix
from mapper.voxel import FREE, MapConfig, OccupancyMap, SonarFan

FLOOR_Z = -4.0
EXT = (-20.0, 20.0, -20.0, 20.0, FLOOR_Z, 0.0)
OBJECTS = {
    "2 cm line": Cylinder((0.0, 0.0), 0.01, FLOOR_Z, -0.5),
    "5 cm pole": Cylinder((1.5, 1.0), 0.025, FLOOR_Z, -1.5),
    "20 cm block on the floor": Box((-1.0, 1.5, FLOOR_Z + 0.1), (0.2, 0.2, 0.2)),
}
RIG = default_rig().with_preset("field")


def _scene(objects: dict) -> Scene:
    prims = (*objects.values(), HalfSpace((0.0, 0.0, 1.0), FLOOR_Z, EXT, "floor"))
    return Scene("carving-safety", prims)


def ideal_first_returns(scene, T_map_sonar, sonar, blind=frozenset(), n_el=41, n_lobe=9):
    """Nearest hit per beam over its lobe x elevation aperture (m, +inf if none);
    primitives whose index is in ``blind`` are invisible to this sonar. The sub-rays are
    about 1 cm apart at 5 m across the lobe, so a 2 cm line is never missed between them."""
    b = sonar.bearings
    lobe = np.linspace(-sonar.beamwidth_rad / 2, sonar.beamwidth_rad / 2, n_lobe)
    half = sonar.vertical_aperture_rad / 2
    el = np.linspace(-half, half, n_el)
    TH = b[:, None, None] + lobe[None, :, None]
    PH = np.broadcast_to(el[None, None, :], TH.shape[:2] + (n_el,))
    TH = np.broadcast_to(TH, PH.shape)
    d = spherical_to_cartesian(1.0, TH.ravel(), PH.ravel()).reshape(-1, 3)
    d_m = d @ T_map_sonar[:3, :3].T
    o = np.broadcast_to(T_map_sonar[:3, 3], d_m.shape)
    ts = np.stack([p.intersect(o, d_m) for p in scene.primitives])
    for i in blind:
        ts[i] = np.inf
    t = ts.min(axis=0).reshape(len(b), -1)
    t = np.where(t <= sonar.range_m, t, np.inf)
    return t.min(axis=1)


def fused_hits(scene, T_map_body, rig, rng):
    """Body-frame points of surfaces both sonars see (the overlap cone), 2 cm noise."""
    T = T_map_body @ rig.T_body_horizontal
    half_b = rig.vertical.vertical_aperture_rad / 2
    half_e = rig.horizontal.vertical_aperture_rad / 2
    th, ph = np.meshgrid(np.linspace(-half_b, half_b, 80), np.linspace(-half_e, half_e, 80))
    d = spherical_to_cartesian(1.0, th.ravel(), ph.ravel()) @ T[:3, :3].T
    o = np.broadcast_to(T[:3, 3], d.shape)
    t, _, ids = scene.intersect(o, d)
    ok = np.isfinite(t) & (t < rig.horizontal.range_m)
    p_map = o[ok] + t[ok, None] * d[ok] + rng.normal(0, 0.02, (int(ok.sum()), 3))
    Tinv = np.linalg.inv(T_map_body)
    return p_map @ Tinv[:3, :3].T + Tinv[:3, 3]


def fan_of(which: str, first: np.ndarray) -> SonarFan:
    sonar = getattr(RIG, which)
    return SonarFan(
        RIG.sonar_mount(which),
        sonar.bearings,
        first,
        sonar.vertical_aperture_rad,
        float(sonar.ranges[0]),
        float(sonar.ranges[-1]),
        sonar.beamwidth_rad,
        sonar.range_resolution_m,
    )


def surface_samples(prim, spacing=0.01) -> np.ndarray:
    """Points on the part of a primitive's surface facing the water (above the floor)."""
    if isinstance(prim, Cylinder):
        a = np.arange(0, 2 * np.pi, spacing / prim.radius)
        z = np.arange(max(prim.z_min, FLOOR_Z + 0.02), prim.z_max, spacing)
        A, Z = np.meshgrid(a, z)
        return np.c_[
            prim.center_xy[0] + prim.radius * np.cos(A.ravel()),
            prim.center_xy[1] + prim.radius * np.sin(A.ravel()),
            Z.ravel(),
        ]
    lo, hi = prim.bounds()
    g = [np.arange(lo[i], hi[i] + 1e-9, spacing) for i in range(3)]
    X, Y, Z = np.meshgrid(*g, indexing="ij")
    p = np.c_[X.ravel(), Y.ravel(), Z.ravel()]
    on = np.isclose(p, lo, atol=1e-9) | np.isclose(p, hi, atol=1e-9)
    return p[on.any(axis=1) & (p[:, 2] > FLOOR_Z + 0.02)]


def orbit_poses(n, radius, depth, phase, center=(0.25, 1.0)):
    """Body poses on an orbit around ``center``, facing it, with a few degrees of pitch."""
    out = []
    for k in range(n):
        a = phase + 2 * np.pi * k / n
        pos = np.array([center[0] + radius * np.cos(a), center[1] + radius * np.sin(a), depth])
        yaw = a + np.pi + 0.15 * np.sin(3 * a)  # face the field, the objects off-centre too
        out.append(make_transform(pos, rpy_to_matrix(0.0, 0.05 * np.cos(2 * a), yaw)))
    return out


def free_fractions(scene, objects, poses, resolution, hit_every, blind_h=frozenset(), seed=0):
    rng = np.random.default_rng(seed)
    m = OccupancyMap(MapConfig(resolution=resolution))
    for k, T in enumerate(poses):
        fr_h = ideal_first_returns(scene, T @ RIG.T_body_horizontal, RIG.horizontal, blind_h)
        # the vertical sonar's aperture spans body bearings: sample it finely
        fr_v = ideal_first_returns(scene, T @ RIG.T_body_vertical, RIG.vertical, n_el=161, n_lobe=3)
        pts = fused_hits(scene, T, RIG, rng) if k % hit_every == 0 else np.zeros((0, 3))
        m.integrate_frame(k, T, pts, [fan_of("horizontal", fr_h), fan_of("vertical", fr_v)])
    out = {}
    for name, prim in objects.items():
        s = m.occupancy(surface_samples(prim))
        out[name] = float(np.mean(s == FREE))
    return out, m


# Each example integrates a dive of ideal-sonar frames (seconds each): few examples, and no
# shrinking, which would re-run whole dives; a failure reports its drawn example as it is.
@settings(
    max_examples=3,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
    derandomize=True,
    phases=(Phase.explicit, Phase.generate),
)
@given(
    radius=st.floats(3.0, 7.0),
    depth=st.floats(-3.2, -2.0),
    phase=st.floats(0.0, 2 * np.pi),
    hit_every=st.integers(3, 12),
)
def test_thin_and_small_objects_are_never_carved(radius, depth, phase, hit_every):
    scene = _scene(OBJECTS)
    poses = orbit_poses(8, radius, depth, phase)
    fractions, m = free_fractions(scene, OBJECTS, poses, 0.10, hit_every)
    assert m.stats()["free"] > 1000  # the water around them is carved
    for name, f in fractions.items():
        assert f <= 0.01, f"{name}: {100 * f:.1f} % of its surface voxels FREE"


def test_object_at_the_aperture_edge_seen_by_one_sonar_survives():
    """A box at the edge of the horizontal sonar's elevation aperture, which the horizontal
    sonar never detects (too weak there); only the vertical sonar sees it. The horizontal
    fan would carve it; the vertical sonar's detection vetoes that."""
    edge = Box((0.0, 0.0, -2.0 - 5.0 * np.tan(np.deg2rad(9.0))), (0.3, 0.3, 0.3))
    objects = {"edge box": edge}
    scene = _scene(objects)
    poses = []
    for k in range(7):  # all of the box stays inside the vertical sonar's 20 deg of bearing
        y = -0.45 + 0.1 * k
        poses.append(make_transform(np.array([-5.0, y, -2.0]), rpy_to_matrix(0, 0, 0.01 * (k - 3))))
    fractions, m = free_fractions(scene, objects, poses, 0.10, hit_every=10**6, blind_h={0})
    assert m.stats()["free"] > 1000
    assert fractions["edge box"] <= 0.01
    # without the veto the horizontal fan's carving would have erased it: check that the
    # test is able to fail, by carving with the horizontal fan alone
    alone = OccupancyMap(MapConfig(resolution=0.10))
    for k, T in enumerate(poses):
        fr_h = ideal_first_returns(scene, T @ RIG.T_body_horizontal, RIG.horizontal, {0})
        alone.integrate_frame(k, T, np.zeros((0, 3)), [fan_of("horizontal", fr_h)])
    assert np.mean(alone.occupancy(surface_samples(edge)) == FREE) > 0.2


def test_five_centimetre_resolution_keeps_the_line():
    objects = {"2 cm line": OBJECTS["2 cm line"]}
    scene = _scene(objects)
    poses = orbit_poses(8, 4.0, -2.5, 0.3, center=(0.0, 0.0))
    fractions, _ = free_fractions(scene, objects, poses, 0.05, hit_every=8)
    assert fractions["2 cm line"] <= 0.01
