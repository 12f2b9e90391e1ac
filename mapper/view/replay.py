"""``mapper view``: a dive log replayed through the one pipeline into the live view.

The pipeline runs in this process with its live map (no deferred map, no output files), so
the view reads the map's changes as they happen and gets each sonar pair as it is read:
the map is built once, by the pipeline, and the view only mirrors its changes.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from mapper.sonar import SonarPair


def _paced(items, speed: float, stop: Any = None) -> Iterator:
    """``items`` (with ``.stamp``, s) at ``speed`` times real time (0: as they come)."""
    t_wall0 = t_log0 = None
    for item in items:
        if stop is not None and stop.is_set():
            return
        if speed > 0:
            if t_log0 is None:
                t_wall0, t_log0 = time.monotonic(), item.stamp
            delay = t_wall0 + (item.stamp - t_log0) / speed - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        yield item


def replay_into(
    view: Any,
    log_path: str | Path,
    rig: Any = None,
    config: Any = None,
    speed: float = 1.0,
    stop: Any = None,
) -> Any:
    """Replay the log at ``log_path`` into ``view`` (a DiveView) at ``speed`` (0: as fast
    as the pipeline goes); ``stop`` (an Event) ends it early. Returns the finished
    :class:`~mapper.pipeline.DivePipeline` (its map is the one the view showed last)."""
    from mapper.logs import DiveLog, LogError
    from mapper.logs.preflight import navigation_problems
    from mapper.pipeline import DivePipeline, merge_streams, run
    from mapper.reconstruct import recorded_rig

    with DiveLog.open(log_path, rig) as dive:
        if rig is None:
            recorded = recorded_rig(dive)
            if recorded is not dive.rig:
                dive = dive.with_rig(recorded)
        problems = navigation_problems(dive)
        if problems:
            raise LogError(problems[0])
        view.set_rig(dive.rig)
        view.truth_from(dive)
        pipeline = DivePipeline(dive.rig, config)

        def tapped():
            for item in _paced(
                merge_streams(dive.pairs(), dive.nav(), dive.rig.nav_time_offset_s), speed, stop
            ):
                if isinstance(item, SonarPair):
                    view.pair(item)
                yield item

        run(pipeline, tapped(), lambda r: view.frame(r, pipeline))
        pipeline.finish()
        view.finished(pipeline)
    return pipeline
