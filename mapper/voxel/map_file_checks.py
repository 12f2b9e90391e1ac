"""Field-by-field validation of a map file's payload, after its checksum has matched.

A checksum only says the bytes are the ones a writer hashed; a buggy or foreign writer (or a
hand edit with a recomputed hash) can still hand over negative counts, duplicated block keys,
NaN poses or frames whose point counts do not add up. Loading such a map would answer
queries wrongly or fail later inside Open3D, so every field is checked here and the first
bad one is raised as :class:`MapError` naming it (the loader prefixes the file).
"""

from __future__ import annotations

import math

import numpy as np

from mapper.voxel.config import MapError, _as_transform
from mapper.voxel.store import BLOCK_VOXELS

BLOCK_KEY_LIMIT = 1 << 20
"""Block keys lie in [-2^20, 2^20) per axis: the store packs each axis into 21 bits."""
META_KEYS = ("config", "version", "reset_version", "dropped", "last_update_stamp")
ARRAY_NAMES = (
    "meta",
    "bkeys",
    "counts",
    "stamps",
    "frame_ids",
    "frame_poses",
    "frame_npts",
    "frame_points",
    "fan_frame",
    "fan_T",
    "fan_scalars",
    "fan_nbeams",
    "fan_bearings",
    "fan_first_return",
    "fan_ndetections",
    "fan_detections",
)
_FAN_SCALARS = ("vertical_aperture", "min_range", "max_range", "beam_width", "range_resolution")


def _array(a: dict[str, np.ndarray], name: str, kind: str, shape: tuple) -> np.ndarray:
    """``a[name]`` with dtype kind ``"int"`` or ``"float"`` and ``shape`` (None: any length)."""
    x = a[name]
    want = np.integer if kind == "int" else np.floating
    if not np.issubdtype(x.dtype, want):
        raise MapError(f"{name}: expected {kind} values, got dtype {x.dtype}")
    if x.ndim != len(shape) or any(
        s is not None and s != d for s, d in zip(shape, x.shape, strict=True)
    ):
        spec = ", ".join("N" if s is None else str(s) for s in shape)
        raise MapError(f"{name}: expected shape ({spec}), got {x.shape}")
    return x


def _same_length(names: tuple[str, ...], arrays: list[np.ndarray]) -> int:
    n = {len(x) for x in arrays}
    if len(n) != 1:
        lengths = ", ".join(f"{k} {len(x)}" for k, x in zip(names, arrays, strict=True))
        raise MapError(f"{names[-1]}: lengths disagree ({lengths}); one entry per item")
    return n.pop()


def _counts_add_up(counts_name: str, counts: np.ndarray, data_name: str, n_data: int) -> None:
    if (counts < 0).any():
        i = int(np.flatnonzero(counts < 0)[0])
        raise MapError(f"{counts_name}[{i}]: negative count {int(counts[i])}")
    total = int(counts.sum(dtype=np.int64))
    if total != n_data:
        raise MapError(
            f"{counts_name}: the counts add up to {total} but {data_name} holds {n_data} rows"
        )


MAX_COUNTER = 1 << 53
"""Versions and counters stay below 2^53: a writer counts them up by one per change, so no
real map gets near it, and beyond it they are neither int64 block stamps to count on nor
exact in a JavaScript client (uint64 read as a double)."""


def _non_negative_int(meta: dict, key: str) -> int:
    v = meta[key]
    if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v < MAX_COUNTER:
        raise MapError(f"meta.{key}: expected an integer in [0, 2^53), got {v!r}")
    return v


def check_meta(meta: object) -> dict:
    """The JSON header of the payload: exactly :data:`META_KEYS`, each of the right type."""
    if not isinstance(meta, dict):
        raise MapError(f"meta: expected a JSON object, got {type(meta).__name__}")
    unknown = sorted(set(meta) - set(META_KEYS))
    if unknown:
        raise MapError(f"meta.{unknown[0]}: unknown key; this build knows {list(META_KEYS)}")
    missing = [k for k in META_KEYS if k not in meta]
    if missing:
        raise MapError(f"meta.{missing[0]}: missing")
    version = _non_negative_int(meta, "version")
    reset = _non_negative_int(meta, "reset_version")
    if reset > version:
        raise MapError(f"meta.reset_version: {reset} is after the map version {version}")
    _non_negative_int(meta, "dropped")
    stamp = meta["last_update_stamp"]
    if stamp is not None and (
        isinstance(stamp, bool)
        or not isinstance(stamp, int | float)
        or not math.isfinite(stamp)
        or stamp < 0
    ):
        raise MapError(
            f"meta.last_update_stamp: expected null or a finite time >= 0 s, got {stamp!r}"
        )
    if not isinstance(meta["config"], dict):
        raise MapError(f"meta.config: expected a JSON object, got {type(meta['config']).__name__}")
    return meta


def check_blocks(a: dict[str, np.ndarray], version: int) -> None:
    """Block keys unique integers in range; counts non-negative; stamps in [0, version]."""
    bkeys = _array(a, "bkeys", "int", (None, 3))
    counts = _array(a, "counts", "int", (None, 2, BLOCK_VOXELS))
    stamps = _array(a, "stamps", "int", (None,))
    _same_length(("bkeys", "counts", "stamps"), [bkeys, counts, stamps])
    bad = (bkeys < -BLOCK_KEY_LIMIT) | (bkeys >= BLOCK_KEY_LIMIT)
    if bad.any():
        i = int(np.flatnonzero(bad.any(axis=1))[0])
        raise MapError(
            f"bkeys[{i}]: block key {bkeys[i].tolist()} outside "
            f"[-{BLOCK_KEY_LIMIT}, {BLOCK_KEY_LIMIT}) per axis"
        )
    if len(bkeys):
        _, first, n = np.unique(bkeys, axis=0, return_index=True, return_counts=True)
        if (n > 1).any():
            i = int(first[np.flatnonzero(n > 1)[0]])
            raise MapError(f"bkeys[{i}]: block key {bkeys[i].tolist()} is stored twice")
    if (counts < 0).any():
        i = int(np.flatnonzero((counts < 0).any(axis=(1, 2)))[0])
        raise MapError(f"counts[{i}]: negative hit/miss count in block {bkeys[i].tolist()}")
    bad = (stamps < 0) | (stamps > version)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise MapError(
            f"stamps[{i}]: block stamp {int(stamps[i])} outside the map's versions [0, {version}]"
        )


def check_frames(a: dict[str, np.ndarray]) -> None:
    """Frame ids unique and increasing, poses rigid, points finite, counts adding up."""
    ids = _array(a, "frame_ids", "int", (None,))
    poses = _array(a, "frame_poses", "float", (None, 4, 4))
    npts = _array(a, "frame_npts", "int", (None,))
    points = _array(a, "frame_points", "float", (None, 3))
    _same_length(("frame_ids", "frame_poses", "frame_npts"), [ids, poses, npts])
    if (ids < 0).any():
        i = int(np.flatnonzero(ids < 0)[0])
        raise MapError(f"frame_ids[{i}]: negative frame id {int(ids[i])}")
    if len(ids) > 1 and not (np.diff(ids) > 0).all():
        i = int(np.flatnonzero(np.diff(ids) <= 0)[0]) + 1
        what = "duplicated" if ids[i] == ids[i - 1] else "out of order"
        raise MapError(
            f"frame_ids[{i}]: frame id {int(ids[i])} is {what}; ids are unique and increasing"
        )
    for i, T in enumerate(poses):
        try:
            _as_transform(T, f"frame_poses[{i}]")
        except MapError as e:
            raise MapError(f"{e} (frame {int(ids[i])})") from None
    _counts_add_up("frame_npts", npts, "frame_points", len(points))
    if not np.isfinite(points).all():
        row = int(np.flatnonzero(~np.isfinite(points).all(axis=1))[0])
        raise MapError(f"frame_points[{row}]: NaN or inf in a stored body point")


def check_fans(a: dict[str, np.ndarray], n_frames: int) -> None:
    """Each fan names a stored frame; transforms rigid; scalars finite; counts adding up."""
    frame = _array(a, "fan_frame", "int", (None,))
    T = _array(a, "fan_T", "float", (None, 4, 4))
    scalars = _array(a, "fan_scalars", "float", (None, len(_FAN_SCALARS)))
    nbeams = _array(a, "fan_nbeams", "int", (None,))
    bearings = _array(a, "fan_bearings", "float", (None,))
    first = _array(a, "fan_first_return", "float", (None,))
    ndet = _array(a, "fan_ndetections", "int", (None,))
    det = _array(a, "fan_detections", "float", (None, 3))
    _same_length(
        ("fan_frame", "fan_T", "fan_scalars", "fan_nbeams", "fan_ndetections"),
        [frame, T, scalars, nbeams, ndet],
    )
    bad = (frame < 0) | (frame >= n_frames)
    if bad.any():
        j = int(np.flatnonzero(bad)[0])
        raise MapError(
            f"fan_frame[{j}]: fan names frame index {int(frame[j])}, but the file holds "
            f"{n_frames} frames"
        )
    if len(frame) > 1 and (np.diff(frame) < 0).any():
        j = int(np.flatnonzero(np.diff(frame) < 0)[0]) + 1
        raise MapError(f"fan_frame[{j}]: fans are stored in frame order; this one goes back")
    for j, Tj in enumerate(T):
        _as_transform(Tj, f"fan_T[{j}]")
    if not np.isfinite(scalars).all():
        j, k = (int(v[0]) for v in np.nonzero(~np.isfinite(scalars)))
        raise MapError(f"fan_scalars[{j}]: {_FAN_SCALARS[k]} is {scalars[j, k]}")
    if (nbeams < 1).any():
        j = int(np.flatnonzero(nbeams < 1)[0])
        raise MapError(f"fan_nbeams[{j}]: a fan needs >= 1 beam, got {int(nbeams[j])}")
    _counts_add_up("fan_nbeams", nbeams, "fan_bearings", len(bearings))
    if len(first) != len(bearings):
        raise MapError(
            f"fan_first_return: {len(first)} values for {len(bearings)} fan_bearings; one per beam"
        )
    _counts_add_up("fan_ndetections", ndet, "fan_detections", len(det))


_FAN_FIELD_ARRAY = {
    "T_body_sonar": "fan_T",
    "bearings": "fan_bearings",
    "first_return": "fan_first_return",
    "detections": "fan_detections",
    **dict.fromkeys(_FAN_SCALARS, "fan_scalars"),
    "min_range/max_range": "fan_scalars",
}


def fan_error(j: int, e: MapError) -> MapError:
    """A :class:`SonarFan` argument error of fan ``j``, renamed to the file's array."""
    text = str(e)
    field = text.split(":", 1)[0]
    return MapError(f"{_FAN_FIELD_ARRAY.get(field, 'fan')}[{j}]: {text}")


def check_payload(a: dict[str, np.ndarray], meta: object) -> dict:
    """Validate every array and the meta header; returns the meta dict."""
    missing = [k for k in ARRAY_NAMES if k not in a]
    if missing:
        raise MapError(f"{missing[0]}: array missing from the payload")
    unknown = sorted(set(a) - set(ARRAY_NAMES))
    if unknown:
        raise MapError(f"{unknown[0]}: unknown array in the payload")
    meta = check_meta(meta)
    check_blocks(a, meta["version"])
    check_frames(a)
    check_fans(a, len(a["frame_ids"]))
    return meta
