"""The live view: the dive streamed over Foxglove's WebSocket protocol and/or recorded to
MCAP (foxglove-sdk's server, writer and schemas; the ``viz`` extra).

A reader of the pipeline and the map, never a writer: :class:`~mapper.view.session.DiveView`
observes a dive (see :mod:`mapper.observer`) and publishes from a bounded queue on its own
thread, dropping (and counting) when a viewer or the disk is slow, so the map never waits
for its view. Heavy imports stay in the submodules; :func:`open_view` is the one entry.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from mapper.view.address import parse_view_address
from mapper.view.config import ViewConfig
from mapper.view.errors import ViewError

__all__ = ["ViewConfig", "ViewError", "open_view", "parse_view_address"]


def open_view(
    rig: Any,
    view: str | None = None,
    mcap: str | Path | None = None,
    config: ViewConfig | None = None,
    name: str = "mapper",
):
    """A :class:`~mapper.view.session.DiveView` serving on ``view`` (``[HOST:]PORT``)
    and/or recording to ``mcap``; None when neither is given."""
    if view is None and mcap is None:
        return None
    from mapper.view.requires import require_foxglove

    require_foxglove("--view" if view is not None else "--mcap")
    address = parse_view_address(view) if view is not None else None
    from mapper.view.channels import ViewSinks
    from mapper.view.session import DiveView

    return DiveView(ViewSinks(address, mcap, name=name), rig, config)
