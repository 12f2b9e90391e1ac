"""Benchmark of the voxel occupancy map against OctoMap (pyoctomap), side by side.

Synthetic scene (Open3D RaycastingScene): a gently sloped seabed with cylindrical pilings.
A sensor moves along a lawnmower leg 1.5 m above the seabed and casts a fan of rays each
frame; the hits (and misses beyond ``max_range``) are the frames, inserted into our map and
into an OctoMap ``OcTree`` with the same resolution and max range.

Measured (medians over frames/batches; the machine is shared, so wall-clock rates move
with its load, which is recorded; CPU-time variants are given beside them):
  insert_points_per_s, octomap_points_per_s, ratio_vs_octomap,
  jaccard_vs_octomap (occupied voxel sets), bytes_per_voxel, octomap_bytes_per_voxel,
  carve_ms_median_10cm / _5cm (one horizontal + vertical sonar fan pair, 512 beams,
  130 x 20 deg, 10 m, into a map already holding earlier frames),
  distance_queries_per_s (map of >= 1 M occupied voxels, batches of 100 k: the default
  path), with _exact (KD-tree) and _field (distance field) measured on the same map and
  batches, the field's build time and bytes, and its error vs the exact path; and the
  search alone of pykdtree (a library KD-tree) on the same centres and batches, as a peer;
  distance_queries_per_s_live (the live field, ``esdf_live``, answering batches of 100 k
  between the frames of a 10 Hz ingest on the same kind of map) and esdf_update_ms_per_frame
  (its update per frame: median, p95), with its error vs the exact path.

Usage: python benchmarks/voxel_map.py --json benchmarks/results/voxel_map.json [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import write_results  # noqa: E402

from mapper._open3d import o3d  # noqa: E402
from mapper.rig import default_rig  # noqa: E402
from mapper.transforms import make_transform, rpy_to_matrix  # noqa: E402
from mapper.voxel import MapConfig, OccupancyMap, SonarFan  # noqa: E402
from mapper.voxel.queries import grid_order  # noqa: E402


def build_scene() -> o3d.t.geometry.RaycastingScene:
    """Seabed (sloped box top at z ~ -2 m) and five pilings (radius 0.3-0.6 m)."""
    scene = o3d.t.geometry.RaycastingScene()
    floor = o3d.geometry.TriangleMesh.create_box(120.0, 120.0, 1.0)
    floor.translate((-60.0, -60.0, -3.0))
    floor.rotate(rpy_to_matrix(0.02, -0.03, 0.0), center=(0, 0, -2.0))
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(floor))
    for x, y, r in [(4, 2, 0.4), (9, -3, 0.6), (15, 1, 0.3), (21, -2, 0.5), (27, 3, 0.45)]:
        cyl = o3d.geometry.TriangleMesh.create_cylinder(radius=r, height=6.0, resolution=48)
        cyl.translate((x, y, 0.0))
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(cyl))
    return scene


def cast(scene, origins: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    rays = np.hstack([origins, dirs]).astype(np.float32)
    ans = scene.cast_rays(o3d.core.Tensor(rays))
    return ans["t_hit"].numpy().astype(np.float64)


def lidar_frames(scene, n_frames: int, n_az: int, n_el: int, far: float = 25.0):
    """Frames of (points (N, 3), origin (3,)) along x; rays spanning 160 x 60 deg ahead."""
    az = np.deg2rad(np.linspace(-80, 80, n_az))
    el = np.deg2rad(np.linspace(-45, 15, n_el))
    A, E = np.meshgrid(az, el, indexing="ij")
    frames = []
    for i in range(n_frames):
        yaw = 0.15 * np.sin(i * 0.7)
        R = rpy_to_matrix(0.0, 0.0, yaw)
        d_body = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(
            -1, 3
        )
        dirs = d_body @ R.T
        origin = np.array([0.4 * i, 0.3 * np.sin(i * 0.4), -0.5])
        t = cast(scene, np.broadcast_to(origin, dirs.shape), dirs)
        t = np.where(np.isfinite(t), t, far)  # open water: a far point, truncated by max_range
        frames.append((origin + dirs * t[:, None], origin))
    return frames


def octomap_occupied_keys(tree, res: float) -> np.ndarray:
    keys = []
    for it in tree.begin_leafs():
        if not tree.isNodeOccupied(it):
            continue
        size = it.getSize()
        c = np.asarray(it.getCoordinate(), float)
        n = max(1, int(round(size / res)))
        if n == 1:
            keys.append(np.floor(c / res).astype(np.int64)[None])
        else:  # a pruned node covers n^3 voxels
            lo = np.floor((c - size / 2) / res + 0.5).astype(np.int64)
            g = np.stack(np.meshgrid(*[np.arange(n)] * 3, indexing="ij"), -1).reshape(-1, 3)
            keys.append(lo + g)
    return np.concatenate(keys) if keys else np.zeros((0, 3), np.int64)


def bench_insert(scene, res: float, max_range: float, n_frames: int, quick: bool) -> dict:
    import pyoctomap

    frames = lidar_frames(scene, n_frames, 160 if quick else 320, 40 if quick else 80)
    ours = OccupancyMap(MapConfig(resolution=res, max_range=max_range))
    tree = pyoctomap.OcTree(res)
    t_ours, t_oct, c_ours, c_oct = [], [], [], []
    for pts, origin in frames:
        a, b = time.perf_counter(), time.process_time()
        ours.insert_pointcloud(pts, origin, max_range)
        t_ours.append(time.perf_counter() - a)
        c_ours.append(time.process_time() - b)
        a, b = time.perf_counter(), time.process_time()
        tree.insertPointCloud(pts, origin, max_range)
        t_oct.append(time.perf_counter() - a)
        c_oct.append(time.process_time() - b)
    n_pts = len(frames[0][0])
    occ_ours = np.floor(ours.occupied_points() / res).astype(np.int64)
    occ_oct = octomap_occupied_keys(tree, res)
    a = {tuple(k) for k in occ_ours.tolist()}
    b = {tuple(k) for k in occ_oct.tolist()}
    st = ours.stats()
    n_nodes = tree.calcNumNodes()
    blocks_bytes = st["blocks"] * (12 + 8 + 2 * 512 * 4)
    return {
        "insert_frames": n_frames,
        "insert_points_per_frame": n_pts,
        "insert_ms_median": 1e3 * float(np.median(t_ours)),
        "octomap_ms_median": 1e3 * float(np.median(t_oct)),
        "insert_points_per_s": n_pts / float(np.median(t_ours)),
        "octomap_points_per_s": n_pts / float(np.median(t_oct)),
        # paired per frame (the two inserts of a frame run back to back, so they see the
        # same machine load), then the median over frames
        "ratio_vs_octomap": float(np.median(np.array(t_oct) / np.array(t_ours))),
        "ratio_of_median_times": float(np.median(t_oct)) / float(np.median(t_ours)),
        "ratio_vs_octomap_cpu_time": float(np.median(np.array(c_oct) / np.array(c_ours))),
        "jaccard_vs_octomap": len(a & b) / max(len(a | b), 1),
        "occupied_voxels": len(a),
        "octomap_occupied_voxels": len(b),
        "known_voxels": st["voxels"],
        "octomap_leaf_nodes": tree.getNumLeafNodes(),
        "bytes_per_voxel": st["store_bytes"] / max(st["voxels"], 1),
        "bytes_per_voxel_active_blocks": blocks_bytes / max(st["voxels"], 1),
        "octomap_bytes_per_voxel": tree.memoryUsage() / max(n_nodes, 1),
        "octomap_bytes_per_leaf": tree.memoryUsage() / max(tree.getNumLeafNodes(), 1),
    }


def sonar_fans(scene, T_map_body: np.ndarray, rig, n_elev: int = 16) -> list[SonarFan]:
    """Horizontal + vertical fans with each beam's first return from the scene."""
    fans = []
    for cfg, T_bs in ((rig.horizontal, rig.T_body_horizontal), (rig.vertical, rig.T_body_vertical)):
        T = T_map_body @ T_bs
        b = cfg.bearings
        ap = cfg.vertical_aperture_rad
        el = np.linspace(-ap / 2, ap / 2, n_elev)
        B, E = np.meshgrid(b, el, indexing="ij")
        d = np.stack([np.cos(E) * np.cos(B), np.cos(E) * np.sin(B), np.sin(E)], -1).reshape(-1, 3)
        dm = d @ T[:3, :3].T
        t = cast(scene, np.broadcast_to(T[:3, 3], dm.shape), dm).reshape(len(b), n_elev).min(axis=1)
        r0, r1 = float(cfg.ranges[0]), float(cfg.ranges[-1])
        fr = np.where(t <= r1, t, np.inf)
        seen = np.flatnonzero(np.isfinite(fr))
        runs = np.c_[seen, fr[seen], fr[seen]]  # each beam's first return as its detection
        fans.append(
            SonarFan(T_bs, b, fr, ap, r0, r1, cfg.beamwidth_rad, cfg.range_resolution_m, runs)
        )
    return fans


def bench_carve(scene, res: float, n_frames: int) -> dict:
    rig = default_rig()
    m = OccupancyMap(MapConfig(resolution=res))
    times, voxels = [], []
    from mapper.voxel.carving import carve_fan

    geo = []
    for i in range(n_frames):
        T = make_transform(
            np.array([0.5 * i, 0.2 * np.sin(i), -0.5]),
            rpy_to_matrix(0, 0.25, 0.1 * np.sin(0.5 * i)),
        )
        fans = sonar_fans(scene, T, rig)
        a = time.perf_counter()
        st = m.integrate_frame(i, T, np.zeros((0, 3)), fans)
        times.append(time.perf_counter() - a)
        voxels.append(st.free_updates)
        a = time.perf_counter()
        for f in fans:
            carve_fan(f, T, res, m.config.margin)
        geo.append(time.perf_counter() - a)
    return {
        "ms_median": 1e3 * float(np.median(times)),
        "geometry_ms_median": 1e3 * float(np.median(geo)),
        "free_voxels_median": int(np.median(voxels)),
    }


def _terrain_queries(rng, side: float, batch: int, within_1m: bool) -> np.ndarray:
    xy = rng.uniform(-side / 2, side / 2, (batch, 2))
    if not within_1m:
        return np.c_[xy, rng.uniform(-2.5, 1.5, batch)]
    zt = -2.0 + 0.5 * np.sin(xy[:, 0] / 7.0) * np.cos(xy[:, 1] / 5.0)
    return np.c_[xy, zt + rng.uniform(0.0, 1.0, batch)]


class _PykdtreeSearch:
    """The peer: pykdtree's KD-tree (OpenMP, float32, leaves of 32) over the same centres,
    searched with the same cap on the same coarse-grid query order as ours. Only the
    search is timed, not the float64 answers around it, so the ratio is conservative."""

    def __init__(self, centres: np.ndarray) -> None:
        from pykdtree.kdtree import KDTree

        a = time.perf_counter()
        self.offset = centres.mean(axis=0)
        self.tree = KDTree(np.ascontiguousarray(centres - self.offset, np.float32), leafsize=32)
        self.build_s = time.perf_counter() - a

    def search(self, q: np.ndarray, cap: float) -> None:
        rel = (q[grid_order(q, self.offset)] - self.offset).astype(np.float32)
        self.tree.query(rel, k=1, distance_upper_bound=cap)


def _terrain_z(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return -2.0 + 0.5 * np.sin(x / 7.0) * np.cos(y / 5.0)


def _terrain_map(res: float, target_occupied: int) -> tuple[OccupancyMap, float]:
    """A rolling seabed with about ``target_occupied`` occupied voxels (one per column),
    integrated as frame 0; and the side (m) of its square."""
    side = np.sqrt(target_occupied * 1.1) * res
    g = np.arange(-side / 2, side / 2, res / 2)
    X, Y = np.meshgrid(g, g, indexing="ij")
    pts = np.c_[X.ravel(), Y.ravel(), _terrain_z(X, Y).ravel()]
    m = OccupancyMap(MapConfig(resolution=res))
    m.integrate_frame(0, np.eye(4), pts)
    return m, side


def bench_distance(res: float, target_occupied: int, n_batches: int, batch: int) -> dict:
    """Both distance paths and the pykdtree peer on the same map and the same batches,
    paired per batch (they answer a batch back to back, alternating which goes first)."""
    rng = np.random.default_rng(0)
    m, side = _terrain_map(res, target_occupied)
    n_occ = m.stats()["occupied"]
    default = MapConfig().distance_method
    q0 = _terrain_queries(rng, side, batch, False)
    a, b = time.perf_counter(), time.process_time()
    m.distance(q0, method="exact")
    build_exact, build_exact_cpu = time.perf_counter() - a, time.process_time() - b
    a, b = time.perf_counter(), time.process_time()
    m.distance(q0, method="field")
    build_field, build_field_cpu = time.perf_counter() - a, time.process_time() - b
    field = m._distance_field(False)
    out: dict = {
        "distance_map_occupied_voxels": n_occ,
        "distance_batch": batch,
        "distance_batches": n_batches,
        "distance_default_method": default,
        "distance_index_build_s": build_exact,
        "distance_index_build_cpu_s": build_exact_cpu,
        "distance_field_build_s": build_field,
        "distance_field_build_cpu_s": build_field_cpu,
        "distance_field_bytes": field.nbytes,
        "distance_field_grid": [int(v) for v in field.shape],
        "distance_field_reach_m": field.reach,
        "distance_error_bound_m": float(np.sqrt(3.0) * res),
    }
    peer = _PykdtreeSearch(m.occupied_points())
    out["distance_pykdtree_build_s"] = peer.build_s
    errs = []
    for tag, within in (("", False), ("_within_1m", True)):
        wall = {"exact": [], "field": [], "pykdtree": []}
        cpu = {"exact": [], "field": [], "pykdtree": []}
        for i in range(n_batches):
            q = _terrain_queries(rng, side, batch, within)
            res_by = {}
            runs = ("exact", "field", "pykdtree")
            for meth in runs if i % 2 == 0 else runs[::-1]:
                a, b = time.perf_counter(), time.process_time()
                if meth == "pykdtree":
                    peer.search(q, 5.0)
                else:
                    res_by[meth] = m.distance(q, max_distance=5.0, method=meth)
                wall[meth].append(batch / (time.perf_counter() - a))
                cpu[meth].append(batch / max(time.process_time() - b, 1e-9))
            errs.append(res_by["field"][0] - res_by["exact"][0])
        out[f"distance_queries_per_s{tag}_pykdtree_search"] = float(np.median(wall["pykdtree"]))
        out[f"distance_speedup{tag}_vs_pykdtree"] = float(
            np.median(np.array(wall["exact"]) / np.array(wall["pykdtree"]))
        )
        for meth in ("exact", "field"):
            out[f"distance_queries_per_s{tag}_{meth}"] = float(np.median(wall[meth]))
            out[f"distance_queries_per_cpu_s{tag}_{meth}"] = float(np.median(cpu[meth]))
        out[f"distance_queries_per_s{tag}"] = out[f"distance_queries_per_s{tag}_{default}"]
        out[f"distance_queries_per_cpu_s{tag}"] = out[f"distance_queries_per_cpu_s{tag}_{default}"]
        out[f"distance_field_speedup{tag}"] = float(
            np.median(np.array(wall["field"]) / np.array(wall["exact"]))
        )
    # queries per map version after which the field's slower build has paid for itself
    saved = (
        1 / out["distance_queries_per_cpu_s_exact"] - 1 / out["distance_queries_per_cpu_s_field"]
    )
    out["distance_field_break_even_queries"] = (
        float((build_field_cpu - build_exact_cpu) / saved) if saved > 0 else float("inf")
    )
    e = np.concatenate(errs)
    out["distance_field_error_max_m"] = float(e.max())
    out["distance_field_error_mean_m"] = float(e.mean())
    out["distance_field_error_min_m"] = float(e.min())  # exact path's float32 near-ties
    out["distance_field_exact_fraction"] = float(np.mean(np.abs(e) < 1e-9))
    out["distance_field_error_samples"] = int(len(e))
    out["distance_load_avg_1min"] = os.getloadavg()[0]
    return out


def _sonar_returns(rng, x: float, heading: float, n_beams: int = 512) -> np.ndarray:
    """Map-frame returns (N, 3) of one horizontal + vertical fan pair from a vehicle at
    (x, 0) m heading ``heading``: each beam's first return lies on the seabed (5 cm range
    noise), one in ten on something standing up to 0.4 m off it."""
    b = heading + np.deg2rad(np.linspace(-65, 65, n_beams))
    r = rng.uniform(3.0, 9.0, n_beams)
    h = np.c_[x + r * np.cos(b), r * np.sin(b)]
    along = np.linspace(2.0, 10.0, n_beams)  # vertical fan: a line on the seabed ahead
    v = np.c_[x + along * np.cos(heading), along * np.sin(heading) + rng.normal(0, 0.05, n_beams)]
    xy = np.r_[h, v]
    z = _terrain_z(xy[:, 0], xy[:, 1]) + rng.normal(0, 0.05, len(xy))
    up = rng.random(len(xy)) < 0.1
    z[up] += rng.uniform(0.1, 0.4, up.sum())
    return np.c_[xy, z]


def bench_distance_live(res: float, target_occupied: int, n_frames: int, batch: int = 100_000):
    """The live distance field while the map ingests at 10 Hz, in one process: each 100 ms
    a sonar frame pair's returns are integrated and an earlier frame is re-placed (a pose
    correction: its evidence is removed and added again 3 cm away), the field is brought
    up to date (timed; by the writer, or in one frame of ten by the first query), and
    batches of ``batch`` queries (bench_distance's distribution, 5 m cap) are answered from
    it until the next frame is due."""
    rng = np.random.default_rng(1)
    m, side = _terrain_map(res, target_occupied)
    a, b = time.perf_counter(), time.process_time()
    m.update_distance_field()
    build_s, build_cpu_s = time.perf_counter() - a, time.process_time() - b
    field = m._live[False]
    out: dict = {
        "distance_live_map_occupied_voxels": int(field.n_obstacles),
        "distance_live_build_s": build_s,
        "distance_live_build_cpu_s": build_cpu_s,
        "distance_live_bytes": field.nbytes,
        "distance_live_grid": [int(v) for v in field.shape],
        "distance_live_reach_m": field.reach,
    }
    m.distance(_terrain_queries(rng, side, batch, False), 5.0, method="live")  # warm
    x0 = -side / 4
    update_ms, ingest_ms, blocks, inserted, removed, rates = [], [], [], [], [], []
    cpu_rates, rebuilds = [], 0
    poses = {}
    next_frame = time.perf_counter()
    frame_t = []
    lazy_ms, eager_ms = [], []
    lazy = False
    for i in range(1, n_frames + 1):
        first = True
        while True:  # queries until the frame is due (at least one batch per frame)
            q = _terrain_queries(rng, side, batch, False)
            t, c = time.perf_counter(), time.process_time()
            m.distance(q, max_distance=5.0, method="live")
            dt = time.perf_counter() - t
            if first:  # the first batch's latency after a frame, with or without the update
                (lazy_ms if lazy else eager_ms).append(1e3 * dt)
            if not (first and lazy):  # a lazy first batch times the update too
                rates.append(batch / dt)
                cpu_rates.append(batch / max(time.process_time() - c, 1e-9))
            else:
                info = dict(m._live[False].last_update)
                rebuilds += bool(info.get("rebuild"))
                update_ms.append(info["ms"])
                blocks.append(info.get("blocks", 0))
                inserted.append(info.get("inserted", 0))
                removed.append(info.get("removed", 0))
            first = False
            if time.perf_counter() >= next_frame:
                break
        next_frame += 0.1
        t = time.perf_counter()
        frame_t.append(t)
        x = x0 + 0.1 * i  # 1 m/s
        T = make_transform(np.array([x, 0.0, -0.5]), np.eye(3))
        pts_body = _sonar_returns(rng, x, 0.05 * np.sin(0.3 * i)) - T[:3, 3]
        m.integrate_frame(i, T, pts_body)
        poses[i] = T
        if i > 5:  # a pose-graph correction of the frame from half a second ago
            T2 = poses[i - 5].copy()
            T2[:3, 3] += rng.normal(0, 0.03, 3)
            m.move_frames({i - 5: T2})
        ingest_ms.append(1e3 * (time.perf_counter() - t))
        # one frame in ten is left to the first query (the lazy update), to compare
        lazy = i % 10 == 5
        if not lazy:
            info = m.update_distance_field()
            rebuilds += bool(info.get("rebuild"))
            update_ms.append(info["ms"])
            blocks.append(info.get("blocks", 0))
            inserted.append(info.get("inserted", 0))
            removed.append(info.get("removed", 0))
    q = _terrain_queries(rng, side, batch, False)
    d_live = m.distance(q, max_distance=5.0, method="live")[0]
    exact_index_built = "dist" in m._cache  # a far row would have built the KD-tree
    d_exact = m.distance(q, max_distance=5.0, method="exact")[0]
    e = d_live - d_exact
    out.update(
        {
            "distance_live_frames": n_frames,
            "distance_live_frames_per_s": (n_frames - 1) / (frame_t[-1] - frame_t[0]),
            "esdf_update_ms_per_frame": float(np.median(update_ms)),
            "esdf_update_ms_p95": float(np.percentile(update_ms, 95)),
            "esdf_update_ms_max": float(np.max(update_ms)),
            "distance_live_ingest_ms_median": float(np.median(ingest_ms)),
            "distance_live_rebuilds": rebuilds,  # frames whose update started over
            # the first 100 k batch after a frame: the writer updated the field (eager), or
            # the batch did (lazy, one frame in ten)
            "distance_live_first_batch_ms_eager": float(np.median(eager_ms)),
            "distance_live_first_batch_ms_lazy": float(np.median(lazy_ms)) if lazy_ms else None,
            "distance_live_blocks_per_frame": float(np.median(blocks)),
            "distance_live_inserted_per_frame": float(np.median(inserted)),
            "distance_live_removed_per_frame": float(np.median(removed)),
            "distance_queries_per_s_live": float(np.median(rates)),
            "distance_queries_per_s_live_p10": float(np.percentile(rates, 10)),
            # CPU time of both threads: the figure that moves least with another job's load
            "distance_queries_per_cpu_s_live": float(np.median(cpu_rates)),
            "distance_live_batches": len(rates),
            "distance_live_exact_fallback": bool(exact_index_built),
            "distance_live_error_max_m": float(e.max()),
            "distance_live_error_min_m": float(e.min()),
            "distance_live_exact_fraction": float(np.mean(np.abs(e) < 1e-9)),
            "distance_live_error_bound_m": float(np.sqrt(3.0) * res),
            "distance_live_load_avg_1min": os.getloadavg()[0],
        }
    )
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, default=Path("benchmarks/results/voxel_map.json"))
    ap.add_argument("--quick", action="store_true", help="small sizes for a smoke run")
    ap.add_argument("--live-only", action="store_true", help="only the live distance field")
    args = ap.parse_args(argv)
    quick = args.quick
    if args.live_only:
        out = bench_distance_live(0.10, 200_000 if quick else 1_100_000, 10 if quick else 100)
        print(json.dumps(out, indent=1, default=float))
        return 0
    scene = build_scene()
    out: dict = {"resolution_insert_m": 0.10, "max_range_m": 10.0}
    out.update(bench_insert(scene, 0.10, 10.0, 4 if quick else 12, quick))
    c10 = bench_carve(scene, 0.10, 4 if quick else 12)
    c5 = bench_carve(scene, 0.05, 3 if quick else 8)
    out["carve_ms_median_10cm"] = c10["ms_median"]
    out["carve_geometry_ms_median_10cm"] = c10["geometry_ms_median"]
    out["carve_free_voxels_10cm"] = c10["free_voxels_median"]
    out["carve_ms_median_5cm"] = c5["ms_median"]
    out["carve_geometry_ms_median_5cm"] = c5["geometry_ms_median"]
    out["carve_free_voxels_5cm"] = c5["free_voxels_median"]
    out.update(bench_distance(0.10, 200_000 if quick else 1_100_000, 3 if quick else 10, 100_000))
    out.update(bench_distance_live(0.10, 200_000 if quick else 1_100_000, 10 if quick else 100))
    targets = {
        "ratio_vs_octomap": (">=", 5.0),
        "jaccard_vs_octomap": (">=", 0.9),
        "carve_ms_median_10cm": ("<=", 50.0),
        "distance_queries_per_s": (">=", 1_000_000.0),
        "distance_queries_per_s_field": (">=", 1_000_000.0),
        "distance_queries_per_s_exact": (">=", 1_000_000.0),
        "distance_queries_per_s_live": (">=", 5_000_000.0),
    }
    rows = []
    for k, v in out.items():
        t = targets.get(k)
        verdict = ""
        if t:
            ok = v >= t[1] if t[0] == ">=" else v <= t[1]
            verdict = f"{t[0]} {t[1]:g}: {'met' if ok else 'NOT met'}"
        rows.append((k, f"{v:.4g}" if isinstance(v, float) else v, verdict))
    cmd = f"python benchmarks/voxel_map.py --json {args.json}{' --quick' if quick else ''}"
    md = write_results(
        args.json,
        out,
        rows,
        ["metric", "value", "target"],
        "Voxel occupancy map vs OctoMap",
        [f"Command: `{cmd}`."],
    )
    print(md.read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
