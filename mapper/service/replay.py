"""``mapper serve --replay``: feed a dive log through the server's one pipeline, and let
clients see where it stands.

A client learns that the replay finished from ``Stats.replay_state`` (RUNNING, then DONE or
FAILED, with ``replay_frames`` and ``replay_error``) or from the health service
``mapper.replay`` (NOT_SERVING while replaying, SERVING once every message of the log was
processed), so nobody has to read the server's log.
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path
from typing import Any

from grpc_health.v1 import health_pb2

from mapper.service.proto_gen import mapper_pb2 as pb
from mapper.service.redact import redact

log = logging.getLogger("mapper.service")

#: Health service name that reports the replay (grpc.health.v1).
HEALTH_NAME = "mapper.replay"


class Replay:
    """One replay of ``path`` into ``server`` at ``speed`` times real time (0: as fast as
    the pipeline goes); ``stop`` ends it early (shutdown)."""

    def __init__(
        self, server: Any, path: str | Path, rig: Any, speed: float, stop: threading.Event
    ) -> None:
        self._server = server
        self.path = Path(path)
        self.rig = rig
        self.speed = float(speed)
        self._stop = stop
        self._lock = threading.Lock()
        self.state = pb.REPLAY_STATE_RUNNING
        self.frames = 0
        self.error = ""
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        """Report RUNNING (Stats and health) and replay on a background thread."""
        self._server.servicer.replay = self
        self._server.health.set(HEALTH_NAME, health_pb2.HealthCheckResponse.NOT_SERVING)
        self._thread = threading.Thread(target=self._run, name="replay", daemon=True)
        self._thread.start()

    def join(self, timeout: float | None = None) -> None:
        if self._thread is not None:
            self._thread.join(timeout)

    def fill(self, msg: pb.Stats) -> None:
        """Set the replay fields of a Stats message."""
        with self._lock:
            msg.replay_state = self.state
            msg.replay_frames = self.frames
            msg.replay_error = self.error

    def _run(self) -> None:
        try:
            finished = self._feed()
        except Exception as e:  # an unreadable log must not take the server down
            log.exception("replay of %s failed", self.path)
            with self._lock:
                self.state = pb.REPLAY_STATE_FAILED
                self.error = redact(f"{type(e).__name__}: {e}")
            return
        if finished:
            with self._lock:
                self.state = pb.REPLAY_STATE_DONE
            self._server.health.set(HEALTH_NAME, health_pb2.HealthCheckResponse.SERVING)
            log.info("replay of %s done: %d frames", self.path, self.frames)

    def _feed(self) -> bool:
        """Submit every message of the log in time order; True when all were processed,
        False when stopped first."""
        from mapper.logs import DiveLog
        from mapper.pipeline import merge_streams
        from mapper.sonar import SonarPair

        servicer = self._server.servicer
        dive = DiveLog.open(self.path, self.rig)
        t_wall0 = time.monotonic()
        t_log0 = None
        last = None
        for item in merge_streams(dive.pairs(), dive.nav(), dive.rig.nav_time_offset_s):
            if self._stop.is_set():
                return False
            if self.speed > 0:
                if t_log0 is None:
                    t_log0 = item.stamp
                delay = t_wall0 + (item.stamp - t_log0) / self.speed - time.monotonic()
                if delay > 0 and self._stop.wait(delay):
                    return False
            kind = "pair" if isinstance(item, SonarPair) else "nav"
            last = servicer.submit_item(kind, item)
            if kind == "pair":
                with self._lock:
                    self.frames += 1
                if self.frames % 50 == 0:
                    log.info("replay: %d frames submitted", self.frames)
        if last is not None:
            try:
                last.result()  # the writer runs jobs in order: the last one is the end
            except Exception as e:  # the stream goes on after a bad message
                log.warning("replay: last message rejected: %s", e)
        return True
