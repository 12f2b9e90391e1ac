"""What a dive job tells an observer (e.g. the live view, :mod:`mapper.view`).

Every call comes on the pipeline's own thread, between frames, so an observer may read
the pipeline there; it must return quickly and never raise (a slow observer slows the
map).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol


class DiveObserver(Protocol):
    def opened(self, log_path: str | Path, log: Any) -> None:
        """The dive log is open and checked (``log`` a :class:`~mapper.logs.DiveLog`, with
        the rig the job maps with)."""

    def frame(self, result: Any, pipeline: Any) -> None:
        """A frame was placed (``result`` a :class:`~mapper.pipeline.FrameResult`)."""

    def finished(self, pipeline: Any) -> None:
        """The final optimisation ran and the map is complete."""
