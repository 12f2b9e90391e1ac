"""Sonar free-space carving by projective integration, conservative by construction.

Every dark cell of a sonar image says that the whole elevation arc of that (range, bearing)
cell is empty: the space-carving idea of Aykin and Guerneve cited in Section II-B of
McConnell, Martin & Englot, "Fusing Concurrent Orthogonal Wide-aperture Sonar Images for
Dense Underwater 3D Reconstruction" (IROS 2020). The map exists for collision avoidance, so
a voxel is carved only where the image proves the WHOLE voxel empty, never where a
detection could lie inside it. With the voxel's bounding sphere (centre c, radius
rho = sqrt(3)/2 * resolution) in the sonar frame, a fan makes a voxel free iff

* the sphere lies inside the fan: min_range <= |c| - rho, every elevation of the sphere
  within +-vertical_aperture / 2 and every bearing within the outer beams' edges (objects at
  the aperture edges are never carved by the beams beside them);
* every beam whose main lobe (half-width ``L = max(beam_width, spacing) / 2``) overlaps the
  sphere's bearing interval saw nothing before the sphere's far side:
  ``|c| + rho < first_return[j] - range_resolution - margin`` for all those beams j.
  A structure thinner than a beam shows in one beam only; that beam alone stops carving
  over every voxel it may lie in, whatever its neighbours saw.

Each fan votes separately, and a detection vetoes: a frame adds a miss to a voxel that at
least one of its fans proves empty and in which no detection of ANY fan of the frame may
lie (:func:`fan_veto`: the sphere overlaps that fan's aperture and its range interval,
widened by a bin and the margin, meets [R, R + veto_depth] for a detection R of a beam
whose lobe overlaps it: every detection of the image, not only each beam's first, since
an object behind a nearer one is still there; and the object may extend behind its
leading edge).
So an object seen by only one of the two sonars (outside the other's elevation sensitivity,
too weak in the other's image) is not carved by the other. Voxels holding a fused point get
a hit and no miss in the same frame (OctoMap's "hit wins within a scan").

The tests run over the voxels of the fan's bounding box, block-pruned: the 8^3 blocks are
tested with their own bounding sphere first (which contains every voxel's), and only the
blocks that are neither fully free nor fully out go through the per-voxel test. Elevation
is tested without trigonometry (sin(a) r_xy - cos(a) |z| >= rho). The block pruning, the
per-voxel tests and the beam lookups are compiled with numba
(:mod:`mapper.voxel.carve_blocks`, :mod:`mapper.voxel.carve_voxels`,
:mod:`mapper.voxel.veto_voxels`, :mod:`mapper.voxel.beam_index`) with the arithmetic of the
NumPy form they replaced, so they carve and veto exactly the same voxels
(``tests/test_carving_kernels.py`` holds them to that NumPy form).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from mapper.voxel.beam_index import beam_table, span_tables
from mapper.voxel.carve_blocks import classify_blocks
from mapper.voxel.carve_voxels import carve_voxels
from mapper.voxel.config import MapError, SonarFan
from mapper.voxel.store import BLOCK, BLOCK_VOXELS, BlockMasks
from mapper.voxel.veto_voxels import veto_voxels

_SQRT3_2 = float(np.sqrt(3.0) / 2)
_MAX_BOX_BLOCKS = 8_000_000


def fan_bounds(
    fan: SonarFan, T_map_sonar: np.ndarray, reach: float
) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned map-frame bounds (m) of the fan out to ``reach`` metres."""
    dirs, sag = _cap_samples(
        np.ascontiguousarray(fan.bearings, np.float64).tobytes(), fan.vertical_aperture
    )
    # Sampling the cap at 65 x 9 can miss its true extreme by reach * (1 - cos(step / 2)).
    pad = reach * sag + 1e-6
    m = (reach * dirs) @ T_map_sonar[:3, :3].T + T_map_sonar[:3, 3]
    return m.min(axis=0) - pad, m.max(axis=0) + pad


@lru_cache(maxsize=16)
def _cap_samples(bearings_bytes: bytes, vertical_aperture: float) -> tuple[np.ndarray, float]:
    """Unit directions (sonar frame) sampling a fan's cap at 65 bearings x 9 elevations,
    and the sonar's origin (a zero row); and ``1 - cos(step / 2)`` for the sampling step.
    Cached per fan geometry: only the reach changes from frame to frame."""
    b = np.frombuffer(bearings_bytes, dtype=np.float64)
    half_bw = _half_beam(b) if len(b) > 1 else 0.0
    th = np.linspace(b[0] - half_bw, b[-1] + half_bw, 65)
    ph = np.linspace(-vertical_aperture / 2, vertical_aperture / 2, 9)
    TH, PH = np.meshgrid(th, ph, indexing="ij")
    cp = np.cos(PH)
    dirs = np.stack([cp * np.cos(TH), cp * np.sin(TH), np.sin(PH)], axis=-1).reshape(-1, 3)
    step = max(th[1] - th[0], ph[1] - ph[0])
    dirs = np.vstack([dirs, np.zeros((1, 3))])
    dirs.flags.writeable = False  # shared by every call
    return dirs, float(1.0 - np.cos(step / 2))


def _lobe(fan: SonarFan) -> float:
    """Half-width (rad) of the bearing interval one beam answers for."""
    half_spacing = _half_beam(fan.bearings) if len(fan.bearings) > 1 else 1e-9
    return max(half_spacing, 0.5 * fan.beam_width)


def _carve_limits(fan: SonarFan, margin: float) -> np.ndarray:
    """Per beam, the range (m) before which the beam proves space empty (-1: nowhere)."""
    limit = np.minimum(fan.first_return, fan.max_range) - fan.range_resolution - margin
    return np.where(limit > fan.min_range, limit, -1.0)


def carve_fan(
    fan: SonarFan, T_map_body: np.ndarray, resolution: float, margin: float
) -> BlockMasks:
    """Voxels one sonar fan proves empty at body pose ``T_map_body`` (map frame), by the
    conservative test of the module docstring."""
    T = T_map_body @ fan.T_body_sonar
    limit = _carve_limits(fan, margin)
    rho_v = _SQRT3_2 * resolution
    reach = float(limit.max())
    if reach <= fan.min_range + 2 * rho_v:
        return BlockMasks.empty()
    R = T[:3, :3]
    t = T[:3, 3]
    lo, hi = fan_bounds(fan, T, reach)
    blo = np.floor(lo / resolution).astype(np.int64) >> 3
    bhi = np.floor(hi / resolution).astype(np.int64) >> 3
    n_blocks = int(np.prod(bhi - blo + 1))
    if n_blocks > _MAX_BOX_BLOCKS:
        raise MapError(
            f"fans: a fan reaching {reach:.1f} m spans {n_blocks} blocks at resolution "
            f"{resolution} m (limit {_MAX_BOX_BLOCKS}); lower max_range or coarsen the map"
        )
    axes = [np.arange(a, b + 1) for a, b in zip(blo, bhi, strict=True)]
    bk = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    # block centres in the sonar frame and the blocks' bounding radius
    pc = ((bk * BLOCK + BLOCK / 2) * resolution - t) @ R
    rho = np.sqrt(3.0) * BLOCK / 2 * resolution
    rc = np.sqrt((pc * pc).sum(axis=1))
    rxy = np.hypot(pc[:, 0], pc[:, 1])
    b = fan.bearings
    half_bw = _half_beam(b) if len(b) > 1 else 1e-9
    lobe = _lobe(fan)
    half_ap = fan.vertical_aperture / 2
    with np.errstate(invalid="ignore", divide="ignore"):
        ang = np.arcsin(np.minimum(1.0, rho / rc))
        ang_xy = np.arcsin(np.minimum(1.0, rho / rxy))
        elev = np.arcsin(np.clip(pc[:, 2] / rc, -1, 1))
    theta = np.arctan2(pc[:, 1], pc[:, 0])
    beams, tables = beam_table(b), span_tables(limit)
    full, part, bound = classify_blocks(
        rc, rxy, ang, ang_xy, elev, theta, rho, reach, fan.min_range, half_ap,
        b[0] - half_bw, b[-1] + half_bw, lobe, beams, tables,
    )  # fmt: skip
    keys, masks = carve_voxels(
        fan, R, t, beams, tables, reach, resolution, half_bw, lobe, bk[part], bound[part]
    )
    out_keys = [bk[full].astype(np.int32), *keys]
    out_masks = [np.ones((int(full.sum()), BLOCK_VOXELS), bool), *masks]
    return BlockMasks(np.concatenate(out_keys), np.concatenate(out_masks))


def _half_beam(bearings: np.ndarray) -> float:
    """Half the median beam spacing (rad) of a bearing table (at least two beams)."""
    return _half_beam_of(np.ascontiguousarray(bearings, np.float64).tobytes())


@lru_cache(maxsize=16)
def _half_beam_of(bearings_bytes: bytes) -> float:
    return 0.5 * float(np.median(np.diff(np.frombuffer(bearings_bytes, dtype=np.float64))))


def fan_veto(
    fan: SonarFan,
    T_map_body: np.ndarray,
    centres_map: np.ndarray,
    resolution: float,
    margin: float,
    depth: float = 0.0,
) -> np.ndarray:
    """(M,) bool: the voxels (centres (M, 3), map frame) in which one of this fan's
    detections may lie, so no fan of the same frame may carve them.

    A voxel is vetoed when its bounding sphere overlaps the fan's aperture and its range
    interval, widened by one range bin and the margin, meets ``[R, R + depth]`` for the
    first return R of a beam whose lobe overlaps the sphere's bearings (between the least
    and the greatest such first return, which is conservative where the beams disagree).
    ``depth`` (m) covers the object behind its leading edge, which this fan cannot see."""
    T = T_map_body @ fan.T_body_sonar
    return veto_voxels(
        fan, T, centres_map, resolution, margin, depth, beam_table(fan.bearings), _lobe(fan)
    )
