"""A dive reduced to what registering it against other dives needs.

A dive's map file holds every frame's body points and pose; registration needs much less.
:func:`dive_submap` cuts the dive into segments of ``segment_s`` seconds and keeps, per
segment, its reference pose (its first frame's, dive frame), where the vehicle was on
average, and the segment's points as a voxel-mean
:class:`~mapper.odometry.registration.SonarCloud` with the sonar's per-point covariances
(the same clouds as the dive's own loop closures register). The segments are the nodes of
the site graph: each moves rigidly with its frames, so the merge can bend a dive where its
own navigation drifted. The map itself is dropped before the next dive is read, so a merge
never holds two dives' frames at once.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mapper.campaign import CampaignError
from mapper.campaign.dives import DiveFolder, dive_in_site
from mapper.odometry.registration import SonarCloud, SonarNoise, body_covariances


@dataclass
class DiveSubmap:
    """One dive for registration: its name, the fix's ``T_site_dive`` guess (4, 4), the
    segment holding the fix's stamp, per segment its reference pose ``T_dive_segment``
    (S, 4, 4), mean vehicle position (S, 3, dive frame, m) and cloud (dive frame), and each
    frame's segment (F,) in the map's frame order."""

    name: str
    T_site_dive_fix: np.ndarray
    fix_segment: int
    segment_poses: np.ndarray
    segment_positions: np.ndarray
    segment_clouds: list[SonarCloud]
    frame_segment: np.ndarray

    @property
    def frames(self) -> int:
        return len(self.frame_segment)

    def nbytes(self) -> int:
        return int(sum(c.points.nbytes + c.covariances.nbytes for c in self.segment_clouds))

    def segments_near(self, centres_dive: np.ndarray, radius_m: float) -> np.ndarray:
        """Indices of the segments whose vehicle position lies within ``radius_m`` of any of
        ``centres_dive`` (this dive's frame, m)."""
        if len(centres_dive) == 0 or len(self.segment_positions) == 0:
            return np.zeros(0, int)
        from scipy.spatial import cKDTree

        d, _ = cKDTree(centres_dive).query(self.segment_positions, distance_upper_bound=radius_m)
        return np.flatnonzero(np.isfinite(d))

    def cloud(self, segments: np.ndarray, frame: int | None = None) -> SonarCloud:
        """The clouds of ``segments`` merged, in the dive frame or (``frame``) in that
        segment's reference frame."""
        merged = SonarCloud.merge([self.segment_clouds[i] for i in segments])
        if frame is None:
            return merged
        from mapper.transforms import invert

        return merged.transformed(invert(self.segment_poses[frame]))


def dive_submap(
    dive: DiveFolder,
    noise: SonarNoise,
    segment_s: float = 5.0,
    voxel_m: float = 0.1,
    T_body_sonar_default: np.ndarray | None = None,
) -> DiveSubmap:
    """Read ``dive``'s map and trajectory and reduce them (see the module docstring). Each
    frame's covariances are those of its horizontal sonar (its first fan's mount; the
    rig's default without fans), as in the dive's own registration."""
    from mapper.voxel import OccupancyMap

    stamps, poses = dive.trajectory()
    m = OccupancyMap.load(dive.map_path)
    ids = m.frame_ids()
    T_fix = dive_in_site(dive.prior, stamps, poses)
    # Frames and trajectory rows are both in frame order; the trajectory gives their times.
    if len(stamps) != len(ids):
        raise CampaignError(
            f"{dive.folder}: trajectory.tum has {len(stamps)} poses but map.vmap {len(ids)} "
            "frames; the folder is not one reconstruction, reconstruct the dive again"
        )
    frame_t = stamps
    seg = np.floor((frame_t - frame_t[0]) / segment_s).astype(int) if len(ids) else np.zeros(0)
    positions, clouds, refs = [], [], []
    frame_segment = np.zeros(len(ids), int)
    for s in np.unique(seg):
        parts, where = [], []
        members = np.flatnonzero(seg == s)
        for k in members:
            rec = m.frame(ids[k])
            if len(rec.points_body) == 0:
                continue
            T_bs = rec.fans[0].T_body_sonar if rec.fans else T_body_sonar_default
            cov = body_covariances(rec.points_body, T_bs, noise)
            parts.append(SonarCloud(rec.points_body, cov).transformed(rec.T_map_body))
            where.append(rec.T_map_body[:3, 3])
        if not parts:  # no points: the frames ride with the previous segment (or the first)
            frame_segment[members] = max(len(refs) - 1, 0)
            continue
        frame_segment[members] = len(refs)
        refs.append(m.frame(ids[members[0]]).T_map_body.copy())
        clouds.append(SonarCloud.merge(parts).downsampled(voxel_m))
        positions.append(np.mean(where, axis=0))
    if not refs:
        raise CampaignError(f"{dive.folder}: the dive has no points; nothing to register or merge")
    t_fix = frame_t[0] if dive.prior.stamp is None else dive.prior.stamp
    fix_frame = int(np.argmin(np.abs(frame_t - t_fix)))
    return DiveSubmap(
        dive.name,
        T_fix,
        int(frame_segment[fix_frame]),
        np.array(refs),
        np.array(positions).reshape(-1, 3),
        clouds,
        frame_segment,
    )
