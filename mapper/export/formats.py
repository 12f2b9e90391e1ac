"""The table of export formats and the one function that writes any of them.

Used by ``mapper export`` and by the gRPC ``Export`` method, so both accept the same
formats with the same checks.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mapper.export import ExportError


@dataclass(frozen=True)
class ExportOptions:
    """Settings of one export. ``depth`` (m, positive down) picks the slice layer and adds a
    slice to bags; ``max_distance`` (m) caps distance slices; ``colour`` colours meshes;
    ``cloud`` is the intensity source of ``colour="intensity"``; ``trajectory`` (TUM)
    stamps the frames of bags."""

    depth: float | None = None
    max_distance: float = 5.0
    unknown_as_occupied: bool = False
    colour: str = "height"
    cloud: Path | None = None
    trajectory: Path | None = None


@dataclass(frozen=True)
class Format:
    name: str
    suffix: str  # of the output ("" for a folder)
    help: str
    needs_depth: bool = False


FORMATS: dict[str, Format] = {
    f.name: f
    for f in (
        Format("points", ".ply", "occupied voxel centres with probability and observations (PLY)"),
        Format("mesh-ply", ".ply", "occupied-surface mesh with vertex colours (PLY)"),
        Format("mesh-obj", ".obj", "occupied-surface mesh with vertex colours (OBJ)"),
        Format("mesh-stl", ".stl", "occupied-surface mesh without colours (STL)"),
        Format("bt", ".bt", "OctoMap binary tree: free / occupied (.bt)"),
        Format("ot", ".ot", "OctoMap full tree: log-odds (.ot)"),
        Format("ros2bag", "", "ROS 2 bag folder (sqlite3): clouds, path, octomap[, slice]"),
        Format("mcap", ".mcap", "MCAP file with the ROS 2 bag's topics"),
        Format("occupancy-grid", ".yaml", "slice for ROS map_server (.yaml + .pgm)", True),
        Format("occupancy-png", ".png", "slice: black occupied, white free, grey unknown", True),
        Format("esdf-png", ".png", "slice: distance to the nearest obstacle, viridis", True),
        Format(
            "esdf-npz",
            ".npz",
            "slice: distance array (m) with origin and resolution (NumPy .npz)",
            True,
        ),
        Format(
            "esdf-npy",
            ".npy",
            "slice: distance array (m) as plain .npy, origin and resolution in .json beside",
            True,
        ),
    )
}


def check_format(name: str, what: str = "format") -> Format:
    fmt = FORMATS.get(name)
    if fmt is None:
        raise ExportError(f"{what}: unknown format {name!r}; choose one of {', '.join(FORMATS)}")
    return fmt


def export_map(m: Any, name: str, out: str | Path, options: ExportOptions | None = None) -> None:
    """Write the map ``m`` in format ``name`` to ``out`` (atomically). Raises
    :class:`ExportError` naming the option at fault."""
    from mapper.export import mesh_colour, octomap_export, points, ros2_export, slice_files
    from mapper.export import slices as sl

    o = ExportOptions() if options is None else options
    fmt = check_format(name)
    if fmt.needs_depth and o.depth is None:
        raise ExportError(f"depth: format {name!r} is a horizontal slice; give its depth in m")
    out = Path(out)
    if fmt.suffix and out.suffix.lower() != fmt.suffix:
        raise ExportError(
            f"out: format {name!r} writes a {fmt.suffix} file, got {out.name!r}; "
            f"name the output *{fmt.suffix}"
        )
    if name == "points":
        points.write_points(m, out)
    elif name.startswith("mesh-"):
        mesh_colour.write_mesh(m, out, o.colour, o.cloud)
    elif name in ("bt", "ot"):
        octomap_export.write_octomap(m, out)
    elif name == "ros2bag":
        ros2_export.write_ros2_bag(m, out, o.trajectory, o.depth)
    elif name == "mcap":
        ros2_export.write_mcap(m, out, o.trajectory, o.depth)
    elif name == "occupancy-grid":
        slice_files.write_map_server(sl.occupancy_slice(m, o.depth), out)
    elif name == "occupancy-png":
        slice_files.write_occupancy_png(sl.occupancy_slice(m, o.depth), out)
    elif name == "esdf-png":
        s = sl.distance_slice(m, o.depth, o.max_distance, o.unknown_as_occupied)
        slice_files.write_distance_png(s, out)
    elif name in ("esdf-npz", "esdf-npy"):
        s = sl.distance_slice(m, o.depth, o.max_distance, o.unknown_as_occupied)
        write = (
            slice_files.write_distance_npz if name == "esdf-npz" else slice_files.write_distance_npy
        )
        write(s, out)
