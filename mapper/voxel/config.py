"""Typed configuration, states, inputs and per-frame statistics of the voxel occupancy map.

The log-odds defaults are OctoMap's (hit 0.7, miss 0.4, clamp 0.12 / 0.97, occupied
threshold 0.5). Units are SI: metres and radians.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from mapper.errors import MapperError

UNKNOWN, FREE, OCCUPIED = -1, 0, 1
"""Voxel states returned as int8 by the queries."""

DISTANCE_METHODS = ("field", "exact", "live")
"""Distance query paths: the distance field rebuilt per version (``esdf``), the exact
KD-tree and the incrementally maintained distance field (``esdf_live``)."""


class MapError(MapperError, ValueError):
    """A bad argument to the occupancy map, a refused query or a bad map file."""


def _logit(p: float) -> float:
    return math.log(p / (1.0 - p))


@dataclass(frozen=True)
class MapConfig:
    """Occupancy map settings.

    ``resolution`` is the voxel edge (m): 0.10 for the field, 0.05 for tank scenes.
    ``max_range`` (m) caps generic point-cloud insertion when the caller passes none.
    ``carve_margin`` (m) is how far in front of a beam's first return free space stops
    (beyond the voxel's own extent and a range bin); ``None`` means one voxel.
    ``veto_depth`` (m) is how far behind its first return one sonar's detection keeps the
    other sonar from carving: the detection says where an object begins, not how deep it
    is, so an object seen by one sonar only is not erased behind its leading edge. ``max_box_voxels`` bounds dense box queries.
    ``distance_method`` is the default path of ``OccupancyMap.distance``: "exact" (KD-tree,
    cheap to build per version), "field" (distance field: ~1.8x faster queries, a 70x
    slower build; see ``OccupancyMap.distance``) or "live" (a distance field updated per
    changed block: the field's query speed on a map that changes every frame); the
    distance fields cover ``distance_field_reach`` m around the obstacles (at most 127
    voxels, 112 live) and are not built above ``distance_field_max_bytes`` (4 bytes per
    voxel of the padded obstacle box), where queries take the exact path.
    """

    resolution: float = 0.10
    prob_hit: float = 0.7
    prob_miss: float = 0.4
    clamp_min: float = 0.12
    clamp_max: float = 0.97
    occupied_threshold: float = 0.5
    max_range: float = 10.0
    carve_margin: float | None = None
    veto_depth: float = 0.5
    max_box_voxels: int = 2_000_000
    distance_method: str = "exact"
    distance_field_reach: float = 5.0
    distance_field_max_bytes: int = 1 << 30

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            # JSON and TOML booleans are ints to Python: `resolution = true` would be a map
            # of 1 m voxels, silently
            if f.name != "distance_method" and isinstance(v, bool):
                raise MapError(f"{f.name}: expected a number, got the boolean {v!r}")
        if not (np.isfinite(self.resolution) and self.resolution > 0):
            raise MapError(
                f"resolution: must be a positive number of metres, got {self.resolution}"
            )
        for name in ("prob_hit", "prob_miss", "clamp_min", "clamp_max", "occupied_threshold"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0.0 < v < 1.0):
                raise MapError(f"{name}: must be a probability in (0, 1), got {v!r}")
        if self.prob_hit <= 0.5:
            raise MapError(f"prob_hit: must exceed 0.5 to mark hits occupied, got {self.prob_hit}")
        if self.prob_miss >= 0.5:
            raise MapError(
                f"prob_miss: must be below 0.5 to mark misses free, got {self.prob_miss}"
            )
        if self.clamp_min >= self.clamp_max:
            raise MapError(
                f"clamp_min: must be below clamp_max ({self.clamp_min} >= {self.clamp_max})"
            )
        if not (np.isfinite(self.max_range) and self.max_range > 0):
            raise MapError(f"max_range: must be a positive number of metres, got {self.max_range}")
        if self.carve_margin is not None and not (
            np.isfinite(self.carve_margin) and self.carve_margin >= 0
        ):
            raise MapError(f"carve_margin: must be >= 0 m or None, got {self.carve_margin}")
        if not (isinstance(self.veto_depth, (int, float)) and 0 <= self.veto_depth < 100):
            raise MapError(
                f"veto_depth: must be a number of metres in [0, 100), got {self.veto_depth!r}"
            )
        if not (isinstance(self.max_box_voxels, int) and self.max_box_voxels > 0):
            raise MapError(f"max_box_voxels: must be a positive int, got {self.max_box_voxels!r}")
        if self.distance_method not in DISTANCE_METHODS:
            raise MapError(
                f"distance_method: expected one of {DISTANCE_METHODS}, got {self.distance_method!r}"
            )
        r = self.distance_field_reach
        if not (isinstance(r, (int, float)) and np.isfinite(r) and r > 0):
            raise MapError(f"distance_field_reach: must be a positive number of metres, got {r!r}")
        mb = self.distance_field_max_bytes
        if not (isinstance(mb, int) and mb > 0):
            raise MapError(f"distance_field_max_bytes: must be a positive int, got {mb!r}")

    @classmethod
    def from_dict(cls, d: dict) -> MapConfig:
        """Build from a mapping (e.g. a TOML table). Unknown keys raise :class:`MapError`."""
        if not isinstance(d, dict):
            raise MapError(f"map config: expected a table, got {type(d).__name__}")
        known = {f.name for f in fields(cls)}
        for key in d:
            if key not in known:
                raise MapError(f"map config: unknown key {key!r}; known keys: {sorted(known)}")
        return cls(**d)

    def to_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @property
    def log_hit(self) -> float:
        return _logit(self.prob_hit)

    @property
    def log_miss(self) -> float:
        return _logit(self.prob_miss)

    @property
    def log_min(self) -> float:
        return _logit(self.clamp_min)

    @property
    def log_max(self) -> float:
        return _logit(self.clamp_max)

    @property
    def log_threshold(self) -> float:
        return _logit(self.occupied_threshold)

    @property
    def margin(self) -> float:
        """Carving margin in metres (one voxel unless configured)."""
        return self.resolution if self.carve_margin is None else float(self.carve_margin)


def _as_transform(T: np.ndarray, name: str) -> np.ndarray:
    if not isinstance(T, np.ndarray) or T.shape != (4, 4):
        raise MapError(f"{name}: expected a (4, 4) transform, got {getattr(T, 'shape', type(T))}")
    if not np.issubdtype(T.dtype, np.floating):
        raise MapError(f"{name}: dtype must be floating point, got {T.dtype}")
    T = T.astype(np.float64)
    if not np.isfinite(T).all():
        raise MapError(f"{name}: contains NaN or inf")
    R = T[:3, :3]
    # The tolerances of np.allclose(R R^T, I, atol=1e-6) and np.allclose(T[3], [0, 0, 0, 1]),
    # without its per-call cost: a transform is checked twice per frame.
    if not (np.abs(R @ R.T - _EYE3) <= _ORTHO_TOL).all() or np.linalg.det(R) < 0:
        raise MapError(f"{name}: the rotation block is not a proper rotation")
    if not (np.abs(T[3] - _LAST_ROW) <= _LAST_ROW_TOL).all():
        raise MapError(f"{name}: the last row must be [0, 0, 0, 1]")
    return T


_EYE3 = np.eye(3)
_ORTHO_TOL = 1e-6 + 1e-5 * _EYE3
_LAST_ROW = np.array([0.0, 0.0, 0.0, 1.0])
_LAST_ROW_TOL = 1e-8 + 1e-5 * _LAST_ROW


@dataclass(frozen=True)
class SonarFan:
    """Free-space evidence of one sonar image.

    ``T_body_sonar`` (4, 4) is the mount; ``bearings`` (n_beams,) rad, strictly increasing,
    in the sonar frame (about its z axis); ``first_return`` (n_beams,) m is the range of
    the first detection of each beam, ``+inf`` when the beam saw nothing up to
    ``max_range``. ``vertical_aperture`` (rad) is the full out-of-plane aperture.
    ``min_range`` and ``max_range`` (m) bound the image. ``beam_width`` (rad) is the
    azimuth width of one beam's main lobe (0: the bearing spacing) and
    ``range_resolution`` (m) the range bin width: a detection may lie anywhere in the lobe
    of the beam that reported it and within a bin of its range, so both widen what a
    detection protects from carving (see :mod:`mapper.voxel.carving`). ``detections``
    (K, 3) lists every detection of the image as runs ``[beam index, r_lo, r_hi]`` (m),
    not only each beam's first: an object behind a nearer one in the same beam still
    keeps the other sonar from carving it. Empty: the first returns stand for them.
    """

    T_body_sonar: np.ndarray
    bearings: np.ndarray
    first_return: np.ndarray
    vertical_aperture: float
    min_range: float
    max_range: float
    beam_width: float = 0.0
    range_resolution: float = 0.0
    detections: np.ndarray | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "T_body_sonar", _as_transform(self.T_body_sonar, "T_body_sonar"))
        b = self.bearings
        if not isinstance(b, np.ndarray) or b.ndim != 1 or b.size == 0:
            raise MapError(
                f"bearings: expected a non-empty 1-D array, got {getattr(b, 'shape', b)}"
            )
        if not np.issubdtype(b.dtype, np.floating) or not np.isfinite(b).all():
            raise MapError("bearings: must be finite floating point radians")
        if b.size > 1 and not (np.diff(b) > 0).all():
            raise MapError("bearings: must be strictly increasing")
        fr = self.first_return
        if not isinstance(fr, np.ndarray) or fr.shape != b.shape:
            raise MapError(
                f"first_return: expected shape {b.shape} to match bearings, got "
                f"{getattr(fr, 'shape', type(fr).__name__)}"
            )
        if not np.issubdtype(fr.dtype, np.floating) or np.isnan(fr).any() or (fr == -np.inf).any():
            raise MapError("first_return: must be floating point metres, +inf for no return")
        if not (0 < self.vertical_aperture < np.pi):
            raise MapError(
                f"vertical_aperture: must be in (0, pi) rad, got {self.vertical_aperture}"
            )
        if not (0 <= self.min_range < self.max_range and np.isfinite(self.max_range)):
            raise MapError(
                f"min_range/max_range: need 0 <= min_range < max_range < inf, got "
                f"{self.min_range}, {self.max_range}"
            )
        for name in ("beam_width", "range_resolution"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise MapError(f"{name}: must be a finite number >= 0, got {v!r}")
            object.__setattr__(self, name, float(v))
        det = np.zeros((0, 3)) if self.detections is None else self.detections
        if not isinstance(det, np.ndarray) or det.ndim != 2 or det.shape[1] != 3:
            raise MapError(
                f"detections: expected a (K, 3) array of [beam, r_lo, r_hi], got "
                f"{getattr(det, 'shape', type(det).__name__)}"
            )
        if len(det):
            if not np.isfinite(det).all():
                raise MapError("detections: contains NaN or inf")
            beam = det[:, 0]
            if (beam < 0).any() or (beam >= b.size).any() or (beam != np.round(beam)).any():
                raise MapError(f"detections: beam indices must be integers in [0, {b.size})")
            if (det[:, 2] < det[:, 1]).any():
                raise MapError("detections: every run needs r_lo <= r_hi (m)")
        # float32: a frame keeps its runs for re-placement (beams and metres are exact enough)
        object.__setattr__(self, "detections", det.astype(np.float32))
        object.__setattr__(self, "bearings", b.astype(np.float64))
        object.__setattr__(self, "first_return", fr.astype(np.float64))

    @classmethod
    def from_image(
        cls,
        intensities: np.ndarray,
        ranges: np.ndarray,
        bearings: np.ndarray,
        T_body_sonar: np.ndarray,
        vertical_aperture: float,
        threshold: float,
        beam_width: float = 0.0,
    ) -> SonarFan:
        """Fan of a polar image ``(n_ranges, n_beams)``: first range bin above ``threshold``."""
        img = np.asarray(intensities)
        if img.ndim != 2 or img.shape != (len(ranges), len(bearings)):
            raise MapError(
                f"intensities: expected shape ({len(ranges)}, {len(bearings)}), got {img.shape}"
            )
        bright = img > threshold
        any_bright = bright.any(axis=0)
        first = np.argmax(bright, axis=0)
        fr = np.where(any_bright, np.asarray(ranges, float)[first], np.inf)
        ranges = np.asarray(ranges, float)
        return cls(
            T_body_sonar=np.asarray(T_body_sonar, float),
            bearings=np.asarray(bearings, float),
            first_return=fr,
            vertical_aperture=float(vertical_aperture),
            min_range=float(ranges[0]),
            max_range=float(ranges[-1]),
            beam_width=beam_width,
            range_resolution=float(np.median(np.diff(ranges))) if len(ranges) > 1 else 0.0,
        )


@dataclass(frozen=True)
class FrameStats:
    """What one integration did: points in, non-finite points dropped, points beyond range,
    voxels that received a hit and voxels that received a miss, and the wall time (s)."""

    frame_id: int | None
    points: int
    dropped_nonfinite: int
    beyond_range: int
    occupied_updates: int
    free_updates: int
    seconds: float
