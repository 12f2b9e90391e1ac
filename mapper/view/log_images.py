"""Sonar images for the view of an offline job, read from the log by the view itself.

``mapper reconstruct`` fuses in child processes that send back clouds, not images. Sending
every image back would cost the pipeline a copy per frame; instead this thread decodes
only every n-th pair of the log (``DiveLog.pairs(part=(0, n))`` deserialises no other
ping), n chosen for the image rate at the job's usual pace (:data:`PACE`), and hands each pair to the view
once the pipeline has placed that frame (its detections come with the frame's cloud). It
also reads the log's ground truth, if any.
"""

from __future__ import annotations

import logging
import threading
from typing import Any

log = logging.getLogger("mapper.view")

#: The pace (x real time) assumed for the offline job when choosing n: at it, the images
#: come at the view's image rate; slower, fewer (none is decoded that would be skipped).
PACE = 4.0


class LogImages(threading.Thread):
    """Feeds ``view.pair`` from the log at ``path`` (opened as ``dive_log`` was)."""

    def __init__(self, view: Any, path: str, dive_log: Any) -> None:
        super().__init__(name="view-log-images", daemon=True)
        self.view = view
        self.path = path
        self.rig = dive_log.rig
        self.known = dive_log.index()
        rate = dive_log.n_pairs_estimate / max(dive_log.duration, 1e-6)
        self.every = max(1, int(round(PACE * rate / view.config.image_hz)))

    def run(self) -> None:
        from mapper.logs import DiveLog

        try:
            with DiveLog.open(self.path, self.rig, known=self.known) as dive:
                self.view.truth_from(dive)
                for pair in dive.pairs(part=(0, self.every)):
                    # only a placed frame has its detections; wait for the pipeline
                    while self.view.latest_stamp < pair.stamp and not self.view.done.wait(0.05):
                        pass
                    if self.view.done.is_set() and self.view.latest_stamp < pair.stamp:
                        return
                    self.view.pair(pair)
        except Exception:  # the map goes on without its images
            log.exception("view: reading images from %s failed", self.path)
