"""How often the view publishes each stream, and how much it may buffer."""

from __future__ import annotations

from dataclasses import dataclass

from mapper.view.errors import ViewError

#: Which voxel states the map grid shows.
CELLS = ("occupied", "known", "all")


@dataclass(frozen=True)
class ViewConfig:
    """Rates in Hz of wall time; each stream is published at most that often (frames in
    between are skipped for that stream, never queued). ``queue`` bounds the messages
    waiting for the publisher thread: beyond it new ones are dropped and counted.
    ``cells``: ``occupied`` voxels only, ``known`` (occupied and free) or ``all`` (unknown
    too, inside the known voxels' box). ``max_cells`` caps one grid message; a larger map
    is sent at a coarser cell (occupied wins over free over unknown)."""

    frame_hz: float = 10.0
    image_hz: float = 2.0
    map_hz: float = 1.0
    trajectory_hz: float = 1.0
    queue: int = 64
    cells: str = "occupied"
    max_cells: int = 4_000_000
    cloud_color: str = "intensity"

    def __post_init__(self) -> None:
        for name in ("frame_hz", "image_hz", "map_hz", "trajectory_hz"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0 < v <= 100):
                raise ViewError(f"view {name}: must be in (0, 100] Hz, got {v!r}")
        if self.cells not in CELLS:
            raise ViewError(f"--view-cells: expected one of {', '.join(CELLS)}, got {self.cells!r}")
        if self.cloud_color not in ("intensity", "cost"):
            raise ViewError(f"--view-color: expected intensity or cost, got {self.cloud_color!r}")
        if self.queue < 1 or self.max_cells < 1:
            raise ViewError("view queue and max_cells: must be >= 1")
