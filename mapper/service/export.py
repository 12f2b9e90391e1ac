"""Files for the Export RPC: each ``ExportFormat`` is one of :mod:`mapper.export.formats`.

A map with nothing occupied exports a valid PLY file with no vertices (and no faces) for
the PLY formats, with the same properties as a non-empty one, so that a client's reader
needs no special case (Open3D itself refuses to write empty geometry).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from mapper.export import ExportError, ExportTooLarge
from mapper.export.formats import FORMATS, ExportOptions, export_map
from mapper.export.points import empty_ply
from mapper.service.limits import INVALID_ARGUMENT, RESOURCE_EXHAUSTED, RequestError, ServiceError

_MESH_PROPERTIES = (
    "property double x",
    "property double y",
    "property double z",
    "property double nx",
    "property double ny",
    "property double nz",
    "property uchar red",
    "property uchar green",
    "property uchar blue",
    "element face 0",
    "property list uchar uint vertex_indices",
)
#: ExportError fields that name a request field (the rest are the server's failures)
_REQUEST_FIELDS = ("depth", "max_distance", "colour", "format")


def export_file_name(name: str) -> str:
    """The file the server writes format ``name`` to (the suffix picks the writer)."""
    return "export" + FORMATS[name].suffix


def write_export(m: Any, name: str, path: Path, options: ExportOptions | None = None) -> None:
    """Write the export ``name`` (a :data:`mapper.export.formats.FORMATS` key) of the map
    ``m`` to ``path``. A bad request field raises :class:`RequestError` naming it; a file
    that cannot be written raises ServiceError, with no path in its message."""
    path = Path(path)
    if name == "mesh-ply" and not len(m.occupied_points()):
        path.write_bytes(empty_ply(_MESH_PROPERTIES))
        return
    try:
        export_map(m, name, path, options)
    except ExportTooLarge as e:
        field, _, message = str(e).partition(": ")
        raise RequestError(field, message, RESOURCE_EXHAUSTED) from None
    except ExportError as e:
        field, _, message = str(e).partition(": ")
        if field in _REQUEST_FIELDS:
            raise RequestError(field, message, INVALID_ARGUMENT) from None
        raise
    except OSError as e:
        raise ServiceError(
            f"format: the {name} export of map version {m.version} could not be written "
            f"({type(e).__name__}); the server's temporary folder may be full"
        ) from e
