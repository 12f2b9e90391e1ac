"""OctoMap ``.bt`` (binary: free / occupied only) and ``.ot`` (full log-odds) files of the
map, through the ``octomap-python`` wheel.

Key convention. Our voxel keys are ``k = floor(p / resolution)`` with centres at
``(k + 0.5) * resolution``. OctoMap (tree depth 16) keys are ``floor(p / resolution) +
32768`` with centres at ``(key - 32768 + 0.5) * resolution``: the same cells, shifted by
2^15 in key space. Each known voxel is therefore written at its own centre, which OctoMap
files into the same cell; the tree's resolution is the map's. OctoMap covers keys
-32768..32767 of ours per axis (+-3.3 km at 0.10 m); a voxel beyond is refused.

Values. Every known voxel is written with its clamped log-odds and the tree gets the
map's hit / miss probabilities, clamping bounds and occupancy threshold, so OctoMap's
``isNodeOccupied`` (log-odds >= threshold) answers as our ``occupancy`` does; unknown voxels
are not in the tree. A ``.bt`` file keeps only the maximum-likelihood state (OctoMap prunes
it, so eight equal siblings become one larger leaf); a ``.ot`` keeps the log-odds.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from mapper.export import ExportError
from mapper.export.atomic import atomic_file

KEY_OFFSET = 1 << 15
"""OctoMap's key of the cell whose lower corner is the origin (tree depth 16)."""
TREE_DEPTH = 16


def _octomap():
    try:
        import octomap
    except ImportError:
        raise ExportError(
            "format: OctoMap export needs the octomap-python wheel; "
            "install it with `pip install -e '.[export]'`"
        ) from None
    return octomap


def build_octree(m: Any) -> Any:
    """An ``octomap.OcTree`` holding every known voxel of the map ``m`` with its clamped
    log-odds (see the module docstring for the key convention)."""
    from mapper.voxel.queries import log_odds

    octomap = _octomap()
    cfg = m.config
    keys, counts = m.known_voxels()
    if len(keys) and (keys.min() < -KEY_OFFSET or keys.max() >= KEY_OFFSET):
        lim = KEY_OFFSET * cfg.resolution
        raise ExportError(
            f"format: the map reaches beyond OctoMap's +-{lim:.0f} m at resolution "
            f"{cfg.resolution} m; export a map with coarser voxels or re-centre its frame"
        )
    tree = octomap.OcTree(float(cfg.resolution))
    tree.setProbHit(float(cfg.prob_hit))
    tree.setProbMiss(float(cfg.prob_miss))
    tree.setClampingThresMin(float(cfg.clamp_min))
    tree.setClampingThresMax(float(cfg.clamp_max))
    tree.setOccupancyThres(float(cfg.occupied_threshold))
    if not len(keys):
        return tree
    L = log_odds(counts, cfg)
    centres = (keys.astype(np.float64) + 0.5) * cfg.resolution
    # updateNodes applies one log-odds update to many points: one call per distinct value
    # (integer hit/miss counts give few distinct values), lazily, inner nodes at the end.
    values, group = np.unique(L, return_inverse=True)
    order = np.argsort(group, kind="stable")
    bounds = np.searchsorted(group[order], np.arange(len(values) + 1))
    for i, value in enumerate(values):
        pts = np.ascontiguousarray(centres[order[bounds[i] : bounds[i + 1]]])
        tree.updateNodes(pts, float(value), lazy_eval=True)
    tree.updateInnerOccupancy()
    return tree


def write_octomap(m: Any, path: str | Path, what: str = "out") -> None:
    """Write the map as ``.bt`` (binary) or ``.ot`` (full), chosen by the suffix of
    ``path``; atomically."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".bt", ".ot"):
        raise ExportError(f"{what}: an OctoMap file ends in .bt or .ot, got {path.name!r}")
    tree = build_octree(m)
    with atomic_file(path, what) as tmp:
        name = str(tmp).encode()
        ok = tree.writeBinary(name) if suffix == ".bt" else tree.write(name)
        if ok is False:
            raise ExportError(f"{what}: OctoMap could not write {path}")


def binary_stream(tree: Any) -> bytes:
    """The ``.bt`` file of ``tree`` as octomap-python writes it (header and data)."""
    return bytes(tree.writeBinary())


def split_header(stream: bytes) -> tuple[bytes, bytes]:
    """A ``.bt`` / ``.ot`` stream split into its text header (through the ``data`` line) and
    the tree data: ``octomap_msgs/Octomap.data`` carries the data alone, the message's
    ``id`` and ``resolution`` fields standing for the header."""
    at = stream.find(b"\ndata\n")
    if not stream.startswith(b"# Octomap OcTree") or at < 0:
        raise ExportError("format: octomap-python wrote no OcTree header; reinstall the wheel")
    cut = at + len(b"\ndata\n")
    return stream[:cut], stream[cut:]


def leaf_keys(tree: Any) -> tuple[np.ndarray, np.ndarray]:
    """Keys of our convention (M, 3) int32 of the occupied and of the free cells at full
    depth of an OctoMap tree, pruned leaves expanded into their cells."""
    res = tree.getResolution()
    occupied, free = [], []
    for it in tree.begin_leafs():
        n = round(it.getSize() / res)  # cells per edge: a power of two
        lo = np.floor(np.asarray(it.getCoordinate()) / res - 0.5 * n + 0.5).astype(np.int64)
        g = np.arange(n)
        cells = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3) + lo
        (occupied if tree.isNodeOccupied(it) else free).append(cells)

    def stack(parts: list[np.ndarray]) -> np.ndarray:
        return np.concatenate(parts).astype(np.int32) if parts else np.zeros((0, 3), np.int32)

    return stack(occupied), stack(free)
