"""Slice files: a ROS ``map_server`` map (``.yaml`` + ``.pgm``), an occupancy PNG, a
distance PNG and a distance ``.npz`` (array, origin and resolution in one file) or ``.npy``
(the array; the grid in a JSON file beside it).

Images put +y up (row 0 is the northern edge) and one pixel per cell, as ``map_server``
reads them: its ``origin`` is the lower-left pixel's corner in the map frame.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mapper.export import ExportError
from mapper.export.atomic import atomic_file
from mapper.export.slices import DistanceSlice, OccupancySlice

# map_server's trinary convention (negate 0): dark is occupied, light is free.
PGM_OCCUPIED, PGM_FREE, PGM_UNKNOWN = 0, 254, 205
OCCUPIED_THRESH, FREE_THRESH = 0.65, 0.196


def trinary_image(s: OccupancySlice) -> np.ndarray:
    """uint8 image (ny, nx), +y up: 0 occupied, 254 free, 205 unknown."""
    img = np.full(s.states.shape, PGM_UNKNOWN, np.uint8)
    img[s.states == 0] = PGM_FREE
    img[s.states == 1] = PGM_OCCUPIED
    return np.ascontiguousarray(img[::-1])


def _save_image(img: np.ndarray, path: Path, fmt: str, what: str) -> None:
    from PIL import Image

    with atomic_file(path, what) as tmp:
        Image.fromarray(img).save(tmp, format=fmt)


def write_occupancy_png(s: OccupancySlice, path: str | Path, what: str = "out") -> None:
    """The trinary image of the slice as a greyscale PNG."""
    _save_image(trinary_image(s), Path(path), "PNG", what)


def write_map_server(s: OccupancySlice, path: str | Path, what: str = "out") -> Path:
    """A ROS ``map_server`` map: ``path`` (.yaml) and the image beside it (.pgm, same stem).
    Returns the image path. The image is written first, so a ``.yaml`` never names a
    missing image."""
    path = Path(path)
    if path.suffix.lower() not in (".yaml", ".yml"):
        raise ExportError(f"{what}: a map_server map ends in .yaml, got {path.name!r}")
    image = path.with_suffix(".pgm")
    _save_image(trinary_image(s), image, "PPM", what)  # Pillow writes mode L as P5 PGM
    g = s.grid
    text = (
        f"# slice of a mapper occupancy map at depth {g.depth:g} m (map z = {g.z:g} m)\n"
        f"image: {image.name}\n"
        "mode: trinary\n"
        f"resolution: {g.resolution:.9g}\n"
        f"origin: [{g.origin_x:.9g}, {g.origin_y:.9g}, 0.0]\n"
        "negate: 0\n"
        f"occupied_thresh: {OCCUPIED_THRESH}\n"
        f"free_thresh: {FREE_THRESH}\n"
    )
    with atomic_file(path, what) as tmp:
        tmp.write_text(text)
    return image


def distance_image(s: DistanceSlice) -> np.ndarray:
    """uint8 RGB image (ny, nx, 3), +y up: viridis from 0 (dark) to ``max_distance``."""
    from matplotlib import colormaps

    rgb = colormaps["viridis"](np.clip(s.distance / s.max_distance, 0.0, 1.0))[..., :3]
    return np.ascontiguousarray((rgb * 255.0 + 0.5).astype(np.uint8)[::-1])


def write_distance_png(s: DistanceSlice, path: str | Path, what: str = "out") -> None:
    _save_image(distance_image(s), Path(path), "PNG", what)


def write_distance_npz(s: DistanceSlice, path: str | Path, what: str = "out") -> None:
    """``distance`` (ny, nx) float32 m indexed [iy, ix] (row 0 = lowest y), ``origin``
    (x, y) m of cell [0, 0]'s lower corner, ``resolution`` m, ``z`` m and ``depth`` m of
    the layer, ``max_distance`` m and ``unknown_as_occupied``: everything a planner needs
    to turn a cell into map coordinates."""
    path = Path(path)
    if path.suffix.lower() != ".npz":
        raise ExportError(f"{what}: a distance array file ends in .npz, got {path.name!r}")
    g = s.grid
    with atomic_file(path, what) as tmp:
        with open(tmp, "wb") as f:
            np.savez(
                f,
                distance=s.distance,
                origin=np.array([g.origin_x, g.origin_y]),
                resolution=np.float64(g.resolution),
                z=np.float64(g.z),
                depth=np.float64(g.depth),
                max_distance=np.float64(s.max_distance),
                unknown_as_occupied=np.bool_(s.unknown_as_occupied),
            )


def write_distance_npy(s: DistanceSlice, path: str | Path, what: str = "out") -> None:
    """``distance`` (ny, nx) float32 m as a plain ``.npy`` (row 0 = lowest y), for tools
    that read NumPy arrays only, with ``<name>.json`` beside it giving what
    :func:`write_distance_npz` keeps in the archive (origin, resolution, z, depth,
    max_distance, unknown_as_occupied)."""
    import json

    path = Path(path)
    if path.suffix.lower() != ".npy":
        raise ExportError(f"{what}: a distance array file ends in .npy, got {path.name!r}")
    g = s.grid
    meta = {
        "origin": [g.origin_x, g.origin_y],
        "resolution": g.resolution,
        "z": g.z,
        "depth": g.depth,
        "max_distance": s.max_distance,
        "unknown_as_occupied": bool(s.unknown_as_occupied),
        "shape": list(s.distance.shape),
        "index": "distance[iy, ix]; cell [0, 0]'s lower corner at origin (x, y), m",
    }
    sidecar = path.with_suffix(".json")
    with atomic_file(sidecar, what) as tmp:
        Path(tmp).write_text(json.dumps(meta, indent=1) + "\n")
    with atomic_file(path, what) as tmp:
        with open(tmp, "wb") as f:
            np.save(f, s.distance)
