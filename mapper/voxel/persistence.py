"""One-file map persistence with a format version and a checksum, written atomically.

Layout: ``MAGIC`` (8 bytes) | format version (uint32 LE) | payload length (uint64 LE) |
SHA-256 of the payload (32 bytes) | payload. The payload is an uncompressed ``.npz`` (no
pickles) holding the config as JSON, the blocks (keys, hit/miss counts, stamps) and every
frame's inputs (pose, body points, fans), so a loaded map can still re-place frames.
The file is written to a temporary sibling, fsynced and renamed over the target.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import struct
import tempfile
from pathlib import Path

import numpy as np

from mapper.voxel.config import MapConfig, MapError, SonarFan
from mapper.voxel.frames import FrameRecord
from mapper.voxel.map_file_checks import check_payload, fan_error
from mapper.voxel.store import VoxelStore

MAGIC = b"MAPVOXL\x00"
# 2: fans carry beam width and range bin, and carving is conservative (a version-1 map's
# counts came from the old carving, so its frames could not be re-placed exactly).
FORMAT_VERSION = 2
_HEADER = struct.Struct("<8sIQ32s")


def _payload(m) -> bytes:
    bkeys, counts, stamps = m._store.export()
    frames = [m._frames[k] for k in sorted(m._frames)]
    fans = [(i, f) for i, r in enumerate(frames) for f in r.fans]
    meta = {
        "config": m.config.to_dict(),
        "version": m._version,
        "reset_version": m._reset_version,
        "dropped": m._dropped,
        "last_update_stamp": m._last_update_stamp,
    }
    arrays = {
        "meta": np.frombuffer(json.dumps(meta).encode(), np.uint8),
        "bkeys": bkeys,
        "counts": counts,
        "stamps": stamps,
        "frame_ids": np.array([r.frame_id for r in frames], np.int64),
        "frame_poses": np.array([r.T_map_body for r in frames], np.float64).reshape(-1, 4, 4),
        "frame_npts": np.array([len(r.points_body) for r in frames], np.int64),
        "frame_points": (
            np.concatenate([r.points_body for r in frames]) if frames else np.zeros((0, 3))
        ),
        "fan_frame": np.array([i for i, _ in fans], np.int64),
        "fan_T": np.array([f.T_body_sonar for _, f in fans], np.float64).reshape(-1, 4, 4),
        "fan_scalars": np.array(
            [
                [f.vertical_aperture, f.min_range, f.max_range, f.beam_width, f.range_resolution]
                for _, f in fans
            ],
            np.float64,
        ).reshape(-1, 5),
        "fan_nbeams": np.array([len(f.bearings) for _, f in fans], np.int64),
        "fan_bearings": np.concatenate([f.bearings for _, f in fans]) if fans else np.zeros(0),
        "fan_first_return": (
            np.concatenate([f.first_return for _, f in fans]) if fans else np.zeros(0)
        ),
        "fan_ndetections": np.array([len(f.detections) for _, f in fans], np.int64),
        "fan_detections": (
            np.concatenate([f.detections for _, f in fans]) if fans else np.zeros((0, 3))
        ),
    }
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def save_map(m, path: Path) -> None:
    payload = _payload(m)
    header = _HEADER.pack(MAGIC, FORMAT_VERSION, len(payload), hashlib.sha256(payload).digest())
    path = Path(path)
    if not path.parent.is_dir():
        raise MapError(f"path: directory {path.parent} does not exist")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(header)
            f.write(payload)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def load_map(path: Path):
    """Read, verify (header, checksum, then every field) and build a map."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise MapError(f"{path}: cannot read map file ({e})") from e
    if len(data) < _HEADER.size:
        raise MapError(
            f"{path}: truncated map file ({len(data)} bytes, header needs {_HEADER.size})"
        )
    magic, version, length, digest = _HEADER.unpack_from(data)
    if magic != MAGIC:
        raise MapError(f"{path}: not a mapper voxel map (bad magic {magic!r})")
    if version != FORMAT_VERSION:
        raise MapError(
            f"{path}: map format version {version}, this build reads version {FORMAT_VERSION}; "
            "rebuild the map from its dive log with `mapper reconstruct`"
        )
    payload = data[_HEADER.size :]
    if len(payload) < length:
        raise MapError(f"{path}: truncated map file: payload has {len(payload)} of {length} bytes")
    if len(payload) > length:
        raise MapError(f"{path}: corrupt map file: {len(payload) - length} trailing bytes")
    if hashlib.sha256(payload).digest() != digest:
        raise MapError(f"{path}: corrupt map file: checksum mismatch")
    try:
        z = np.load(io.BytesIO(payload), allow_pickle=False)
        a = {k: z[k] for k in z.files}
        meta = json.loads(a["meta"].tobytes().decode()) if "meta" in a else None
    except Exception as e:  # a valid checksum over a malformed payload
        raise MapError(f"{path}: malformed map payload ({e})") from e
    try:
        meta = check_payload(a, meta)
        try:
            config = MapConfig.from_dict(meta["config"])
        except (MapError, TypeError, ValueError) as e:
            raise MapError(f"meta.config.{e}") from None
        return _build(a, meta, config)
    except MapError as e:
        # The checksum matched: the bytes are what the writer hashed, so no copy of this
        # file is better; only the dive log can give the map back.
        raise MapError(
            f"{path}: invalid map file: {e}; rebuild the map from its dive log with "
            "`mapper reconstruct`"
        ) from None


def _build(a: dict[str, np.ndarray], meta: dict, config: MapConfig):
    """The map of a validated payload (SonarFan raises MapError on a bad fan)."""
    from mapper.voxel.occupancy_map import OccupancyMap

    m = OccupancyMap(config)
    m._store = VoxelStore.from_arrays(a["bkeys"], a["counts"], a["stamps"])
    m._version = int(meta["version"])
    m._reset_version = int(meta["reset_version"])
    m._dropped = int(meta["dropped"])
    m._last_update_stamp = meta["last_update_stamp"]
    pt_off = np.concatenate([[0], np.cumsum(a["frame_npts"])])
    fan_off = np.concatenate([[0], np.cumsum(a["fan_nbeams"])])
    det_off = np.concatenate([[0], np.cumsum(a["fan_ndetections"])])
    fans_of: dict[int, list[SonarFan]] = {}
    for j, fi in enumerate(a["fan_frame"]):
        s, e = fan_off[j], fan_off[j + 1]
        ap, lo, hi, bw, dr = (float(v) for v in a["fan_scalars"][j])
        try:
            fan = SonarFan(
                a["fan_T"][j],
                a["fan_bearings"][s:e],
                a["fan_first_return"][s:e],
                ap,
                lo,
                hi,
                bw,
                dr,
                np.ascontiguousarray(a["fan_detections"][det_off[j] : det_off[j + 1]]),
            )
        except MapError as err:
            raise fan_error(j, err) from None
        fans_of.setdefault(int(fi), []).append(fan)
    for i, fid in enumerate(a["frame_ids"]):
        pts = np.ascontiguousarray(a["frame_points"][pt_off[i] : pt_off[i + 1]], dtype=np.float64)
        m._frames[int(fid)] = FrameRecord(
            int(fid), a["frame_poses"][i].astype(np.float64), pts, tuple(fans_of.get(i, ()))
        )
    return m
