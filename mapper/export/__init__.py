"""File exports of an occupancy map for other tools: OctoMap ``.bt`` / ``.ot``, ROS 2 bags
and MCAP files, horizontal occupancy and distance slices for 2-D planners, and meshes and
point clouds with per-vertex colour or per-point uncertainty.

Exporters read the map (:class:`mapper.voxel.OccupancyMap`) and never write it. Every file
is written to a temporary sibling and renamed over the target, so a reader never sees half
a file. :mod:`mapper.export.formats` is the one table of formats that the ``mapper export``
command and the gRPC ``Export`` method both use.
"""

from mapper.errors import MapperError


class ExportError(MapperError):
    """A bad export request (format, depth, colour source) or an output that cannot be
    written; the message names the option and the fix."""


class ExportTooLarge(ExportError):
    """An export above a size limit (a slice beyond the map's ``max_box_voxels``)."""


__all__ = ["ExportError", "ExportTooLarge"]
