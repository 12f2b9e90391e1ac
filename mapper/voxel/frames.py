"""Per-frame contributions and re-placement.

A frame is kept as its inputs: body-frame points, sonar fans and the pose. Its contribution
(one hit per voxel holding a point, one miss per voxel that a fan proves empty, that no
fan's detection may lie in and that holds no point) is a pure function of those inputs, so removing a frame recomputes it at the old pose
and subtracts the same integer counts; re-placing it subtracts at the old pose and adds at
the new one. Because the store keeps unclamped integer counts, the result is identical to
integrating the frame at its new pose from scratch.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mapper.voxel.carving import carve_fan, fan_veto
from mapper.voxel.config import SonarFan
from mapper.voxel.store import _LOCAL, BlockMasks, VoxelStore, keys_to_blocks, union_blocks
from mapper.voxel.threads import run_parts
from mapper.voxel.veto_voxels import veto_candidates


@dataclass(frozen=True)
class FrameRecord:
    """One integrated frame: pose ``T_map_body`` (4, 4), finite body points (N, 3), fans."""

    frame_id: int
    T_map_body: np.ndarray
    points_body: np.ndarray
    fans: tuple[SonarFan, ...]

    def nbytes(self) -> int:
        return int(
            self.points_body.nbytes
            + sum(f.bearings.nbytes * 2 + f.detections.nbytes + 128 for f in self.fans)
        )


def frame_contribution(
    T_map_body: np.ndarray,
    points_body: np.ndarray,
    fans: Sequence[SonarFan],
    resolution: float,
    margin: float,
    veto_depth: float = 0.0,
    threads: bool = True,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Block keys (T, 3) and hit / miss masks (T, 512) of one frame at ``T_map_body``.
    ``veto_depth`` (m) is how far behind its first return a fan's detection keeps the other
    fans from carving. With ``threads`` the fans are carved on the process's two voxel
    threads."""
    pts = points_body @ T_map_body[:3, :3].T + T_map_body[:3, 3]
    hit_keys = np.floor(pts / resolution).astype(np.int32)
    hk, (hm,) = keys_to_blocks(hit_keys)

    def carve(f: SonarFan) -> BlockMasks:
        return carve_fan(f, T_map_body, resolution, margin)

    # NumPy releases the GIL in the carving kernels
    carved = run_parts(carve, fans) if threads else [carve(f) for f in fans]
    bkeys, masks = union_blocks(BlockMasks(hk, hm), *carved)
    hit = masks[0]
    free = np.zeros_like(hit)
    for m in masks[1:]:
        free |= m
    free &= ~hit
    if len(fans) > 1:
        # What one sonar proves empty may hold what another detected: each fan's
        # detections veto the voxels they may lie in (mapper.voxel.carving.fan_veto). A fan
        # never vetoes what it carved itself, so only the others' voxels are tested.
        vetoed = np.zeros_like(free)
        for f, own in zip(fans, masks[1:], strict=True):
            flat, centres = veto_candidates(free, own, bkeys, _LOCAL, resolution)
            v = fan_veto(f, T_map_body, centres, resolution, margin, veto_depth)
            vetoed.reshape(-1)[flat[v]] = True
        free &= ~vetoed
    return bkeys, hit, free


def summed_contributions(
    records: Sequence[FrameRecord], resolution: float, margin: float, veto_depth: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Block keys (A, 3) int32 and summed hit/miss counts (A, 2, 512) int32 of the frames
    ``records``, each at its own pose: what adding them one by one to an empty store gives.
    Runs in a worker process of a parallel rebuild (one carving thread per process)."""
    store = VoxelStore(capacity=4096)
    for rec in records:
        bkeys, hit, miss = frame_contribution(
            rec.T_map_body, rec.points_body, rec.fans, resolution, margin, veto_depth, threads=False
        )
        store.add(bkeys, hit, miss, +1, 0)
    keys, counts, _ = store.export()
    return keys, counts
