"""Files for the Export RPC: the occupied voxel centres or the occupied-surface mesh as PLY.

A map with nothing occupied exports a valid PLY file with no vertices (and no faces), with
the same properties as Open3D writes for a non-empty one, so that a client's reader needs no
special case (Open3D itself refuses to write empty geometry).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from mapper.service.limits import ServiceError

_POINT_PROPERTIES = ("property double x", "property double y", "property double z")
_MESH_PROPERTIES = (
    *_POINT_PROPERTIES,
    "property double nx",
    "property double ny",
    "property double nz",
    "property uchar red",
    "property uchar green",
    "property uchar blue",
    "element face 0",
    "property list uchar uint vertex_indices",
)


def empty_ply(kind: str) -> bytes:
    """A valid binary PLY file with no elements, for ``kind`` ``"points"`` or ``"mesh"``."""
    props = {"points": _POINT_PROPERTIES, "mesh": _MESH_PROPERTIES}.get(kind)
    if props is None:
        raise ValueError(f"kind: expected 'points' or 'mesh', got {kind!r}")
    lines = (
        "ply",
        "format binary_little_endian 1.0",
        "comment Created by mapper: the map has no occupied voxel",
        "element vertex 0",
        *props,
        "end_header",
    )
    return ("\n".join(lines) + "\n").encode("ascii")


def write_export(m: Any, kind: str, path: Path) -> None:
    """Write the export ``kind`` (``"points"`` or ``"mesh"``) of the map ``m`` to ``path``
    (.ply). Raises ServiceError, with no path in its message, when the file cannot be
    written."""
    path = Path(path)
    if not len(m.occupied_points()):
        path.write_bytes(empty_ply(kind))
        return
    from mapper.errors import MapperError

    try:
        if kind == "points":
            m.export_points(path)
        elif kind == "mesh":
            m.export_mesh(path)
        else:
            raise ValueError(f"kind: expected 'points' or 'mesh', got {kind!r}")
    except (MapperError, OSError) as e:
        what = "mesh" if kind == "mesh" else "occupied cloud"
        raise ServiceError(
            f"format: the {what} of map version {m.version} could not be written "
            f"({type(e).__name__}); the server's temporary folder may be full"
        ) from e
