"""``mapper serve --view``: the service's published map versions into the view.

The view follows the store's change feed (``MapStore.wait_for_change``) at the map rate and
reads, from the pinned replica of the newest version, only the blocks changed since the
version it has (``export_changes``): the writer and the pipeline do no work for it.
"""

from __future__ import annotations

import logging
import threading
from typing import Any

log = logging.getLogger("mapper.view")


def follow_store(view: Any, store: Any, stop: threading.Event) -> threading.Thread:
    """Start a daemon thread feeding ``view`` (a DiveView) from ``store`` (a MapStore)
    until ``stop`` is set or the store stops."""
    view.map_from_feed = True

    def loop() -> None:
        version, epoch = -1, None
        while not stop.is_set() and not store.stopping:
            latest = store.wait_for_change(version, epoch, timeout=1.0)
            if (latest.version, latest.epoch) == (version, epoch):
                continue
            try:
                with store.reading() as pinned:
                    if pinned.epoch != epoch:  # a loaded map: start the mirror again
                        view.restart_map()
                    view.map_changes(pinned.map.export_changes, pinned.last_update_stamp)
                    version, epoch = pinned.version, pinned.epoch
            except Exception:  # the service goes on without its view
                log.exception("view: reading map version %d failed", latest.version)
            stop.wait(1.0 / view.config.map_hz)

    t = threading.Thread(target=loop, name="view-map-feed", daemon=True)
    t.start()
    return t


def attach_to_server(view: Any, server: Any, stop: threading.Event) -> threading.Thread:
    """``view`` sees each pair and frame ``server`` (a started MapperServer) ingests, from
    ``mapper serve``'s Ingest or replay and ``mapper live``'s devices alike, and follows its
    published map until ``stop`` is set."""
    server.servicer.pair_observer = view.pair
    server.store.frame_observer = view.frame
    return follow_store(view, server.store, stop)
