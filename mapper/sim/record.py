"""Write a simulated dive as a dive log, every message in time order across topics."""

from __future__ import annotations

import dataclasses
import heapq
import itertools
import math
import time
from collections.abc import Iterator
from pathlib import Path

from mapper.sim.dive import SimulatedDive

# Event kinds, in the order ties are written.
_H, _V, _IMU, _DVL, _DEPTH, _GT = range(6)


def _ping_events(
    dive: SimulatedDive, progress: bool, timings: dict | None, workers: int
) -> Iterator[tuple[float, int, object]]:
    frames = dive.frames(progress=progress, workers=workers, truth=False)
    while True:
        t0 = time.perf_counter()
        frame = next(frames, None)
        if timings is not None:
            timings["render_s"] = timings.get("render_s", 0.0) + time.perf_counter() - t0
        if frame is None:
            return
        yield frame.pair.horizontal.stamp, _H, (frame.index, frame.pair.horizontal)
        yield frame.pair.vertical.stamp, _V, (frame.index, frame.pair.vertical)


def dive_events(
    dive: SimulatedDive, progress: bool = False, timings: dict | None = None, workers: int = 1
) -> Iterator[tuple[float, int, object]]:
    """``(stamp, kind, payload)`` for every ping and navigation sample, merged by stamp.
    Pings are rendered lazily as the merge reaches them (``workers`` processes, see
    :meth:`SimulatedDive.frames`); if ``timings`` is a dict, the seconds spent waiting for
    rendered frames accumulate in ``timings["render_s"]``."""
    streams = [
        _ping_events(dive, progress, timings, workers),
        ((s.stamp, _IMU, s) for s in dive.imu),
        ((s.stamp, _DVL, s) for s in dive.dvl),
        ((s.stamp, _DEPTH, s) for s in dive.depth),
        ((s.stamp, _GT, s) for s in dive.ground_truth),
    ]
    return heapq.merge(*streams, key=lambda e: (e[0], e[1]))


def scene_record(dive: SimulatedDive) -> dict:
    """The scene description recorded in the log, with the dive settings, the sonar
    mounts (the pitch is not otherwise in the log) and the display gain (dB) and gamma of
    the simulated images."""
    d = dive.scene.to_dict()
    d["dive"] = dataclasses.asdict(dive.spec)
    d["rig"] = {
        "name": dive.rig.name,
        "preset": dive.rig.preset,
        "pitch_deg": math.degrees(dive.rig.pitch_rad),
        "T_body_horizontal": dive.rig.T_body_horizontal.tolist(),
        "T_body_vertical": dive.rig.T_body_vertical.tolist(),
    }
    # Exact values; each ping's fire message holds them rounded (mapper.logs.writer).
    d["display"] = {
        "gain_db": float(dive.image_model.display_gain_db),
        "gamma": float(dive.image_model.display_gamma),
    }
    return d


def write_dive(
    dive: SimulatedDive,
    path: str | Path,
    overwrite: bool = False,
    progress: bool = False,
    timings: dict | None = None,
    workers: int = 1,
    ping_format: str = "jpeg",
) -> dict[str, int]:
    """Write ``dive`` to a ROS 1 bag at ``path`` through
    :class:`~mapper.logs.writer.DiveLogWriter`; returns the message count per topic. Pings
    are recorded as ``ping_format`` images: by default JPEG at quality 80, as the public
    Oculus driver records them, so that what reads the log meets the codec's artefacts as
    on a real dive (``"png"``: lossless).
    ``timings`` (a dict) receives ``render_s`` (ping simulation) and ``total_s``."""
    from mapper.logs.writer import DiveLogWriter

    t0 = time.perf_counter()
    events = dive_events(dive, progress, timings, workers)
    # Take the first event before the writer exists: with workers > 1 this forks the
    # rendering processes while this process has no writer thread or open bag yet.
    first = next(events, None)
    stream = itertools.chain([] if first is None else [first], events)
    # Every ping records the display gain and gamma its image was made with.
    model = dive.image_model
    display = {"gain_db": model.display_gain_db, "gamma": model.display_gamma}
    with DiveLogWriter(path, dive.rig, ping_format, overwrite=overwrite) as w:
        w.write_scene(scene_record(dive))
        for _, kind, item in stream:
            if kind == _H:
                w.write_ping(item[1], "horizontal", ping_id=item[0], **display)
            elif kind == _V:
                w.write_ping(item[1], "vertical", ping_id=item[0], **display)
            elif kind == _IMU:
                w.write_imu(item)
            elif kind == _DVL:
                w.write_dvl(item)
            elif kind == _DEPTH:
                w.write_depth(item)
            else:
                w.write_ground_truth(item)
        counts = dict(w.counts)
    if timings is not None:
        timings["total_s"] = time.perf_counter() - t0
    return counts
