"""``mapper export``: write a saved map in another tool's format."""

from __future__ import annotations

import argparse
from pathlib import Path

from mapper.export.formats import FORMATS
from mapper.export.mesh_colour import COLOURS

_EPILOG = (
    "formats:\n"
    + "\n".join(f"  {f.name:15s} {f.help}" for f in FORMATS.values())
    + (
        "\n\nframes: map z up, depth = -z (m, positive down); slices are the voxel layer at "
        "--depth over the x-y extent of the map's known voxels.\n"
        "examples:\n"
        "  mapper export out/map.vmap --format bt --out map.bt\n"
        "  mapper export out/map.vmap --format mcap --out map.mcap "
        "--trajectory out/trajectory.tum --depth 4\n"
        "  mapper export out/map.vmap --format esdf-npz --depth 4 --out slice.npz\n"
        "  mapper export out/map.vmap --format mesh-ply --colour intensity "
        "--cloud out/cloud.ply --out mesh.ply"
    )
)


def _metres(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of metres, got {text!r}") from None


def register(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "export",
        help="write a map as OctoMap, ROS 2 bag / MCAP, 2-D slices, mesh or points",
        description=(
            "Write a map file (map.vmap from `mapper reconstruct`, or a server's "
            "snapshot.map) in another tool's format. Outputs are written atomically."
        ),
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("map", type=Path, help="the map file")
    p.add_argument(
        "--format", required=True, choices=list(FORMATS), metavar="FMT", help="see below"
    )
    p.add_argument("--out", required=True, type=Path, help="output file (a folder for ros2bag)")
    p.add_argument(
        "--depth",
        type=_metres,
        default=None,
        help="slice depth in m, positive down (needed by the slice formats; adds "
        "/mapper/map/slice to ros2bag and mcap)",
    )
    p.add_argument(
        "--max-distance",
        type=_metres,
        default=5.0,
        help="distance slices: cap (m) of the distance to the nearest obstacle (default 5)",
    )
    p.add_argument(
        "--unknown-as-occupied",
        action="store_true",
        help="distance slices: count unknown space as obstacle (a cautious planner's view)",
    )
    p.add_argument(
        "--colour",
        choices=COLOURS,
        default="height",
        help="mesh vertex colour: map height, frames that saw the voxel, or sonar "
        "intensity (needs --cloud); default height",
    )
    p.add_argument(
        "--cloud",
        type=Path,
        default=None,
        help="--colour intensity: the dive's cloud.ply from `mapper reconstruct` (grey = intensity)",
    )
    p.add_argument(
        "--trajectory",
        type=Path,
        default=None,
        help="ros2bag/mcap: the map's trajectory.tum, for the frames' times "
        "(without it frames are 1 s apart from t = 0)",
    )
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    from mapper.export import ExportError
    from mapper.export.formats import ExportOptions, export_map
    from mapper.voxel import OccupancyMap

    if not args.map.is_file():
        raise ExportError(f"map: {args.map} is not a file; pass a map written by mapper")
    if args.trajectory is not None and args.format not in ("ros2bag", "mcap"):
        raise ExportError(f"trajectory: only ros2bag and mcap use it, not {args.format}")
    if args.cloud is not None and args.colour != "intensity":
        raise ExportError("cloud: only --colour intensity reads it")
    m = OccupancyMap.load(args.map)
    options = ExportOptions(
        depth=args.depth,
        max_distance=args.max_distance,
        unknown_as_occupied=args.unknown_as_occupied,
        colour=args.colour,
        cloud=args.cloud,
        trajectory=args.trajectory,
    )
    export_map(m, args.format, args.out, options)
    print(f"wrote {args.out} ({args.format}, map version {m.version})")
    return 0
