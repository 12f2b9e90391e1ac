"""The view's command-line options, shared by ``serve``, ``reconstruct`` and ``view``."""

from __future__ import annotations

import argparse
from typing import Any

from mapper.view.config import CELLS


def add_view_options(p: argparse.ArgumentParser, required: bool = False) -> None:
    """``--view [HOST:]PORT``, ``--mcap FILE``, ``--view-cells``, ``--view-color``."""
    p.add_argument(
        "--view",
        default=None,
        metavar="[HOST:]PORT",
        help="stream the dive to Foxglove / Lichtblick over WebSocket on this address (host "
        "default 127.0.0.1; 0 = any free port); needs the viz extra",
    )
    p.add_argument(
        "--mcap",
        default=None,
        metavar="FILE",
        help="record the same streams to this MCAP file (opens in Foxglove offline)",
    )
    p.add_argument(
        "--view-cells",
        choices=CELLS,
        default="occupied",
        help="map voxels streamed: occupied, known (and free) or all (and unknown) "
        "(default %(default)s)",
    )
    p.add_argument(
        "--view-color",
        choices=("intensity", "cost"),
        default="intensity",
        help="per-point field of the fused clouds (default %(default)s)",
    )


def view_from_args(args: argparse.Namespace, rig: Any, name: str = "mapper"):
    """The :class:`~mapper.view.session.DiveView` the options ask for, or None."""
    from mapper.view import ViewConfig, open_view

    config = ViewConfig(cells=args.view_cells, cloud_color=args.view_color)
    view = open_view(rig, args.view, args.mcap, config, name=name)
    if view is not None and view.sinks.port is not None:
        host = view.sinks.server_host
        print(
            f"mapper: live view on ws://{host}:{view.sinks.port} (Foxglove: open connection)",
            flush=True,
        )
    return view
