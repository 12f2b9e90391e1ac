"""What a dive log must hold before a reconstruction starts, checked in one pass over the
navigation messages (no image is decoded).

The pipeline places a frame at the navigation's estimate, and the navigation starts at the
first IMU sample: a log without a usable IMU stream gives no frame at all, however good its
sonar images are. :func:`navigation_problems` says so up front, one line per problem,
naming the file, the topic and what to pass; ``mapper inspect`` prints them and
``mapper reconstruct`` refuses to start on the first.
"""

from __future__ import annotations

import numpy as np

from mapper.logs.reader import DiveLog
from mapper.logs.schema import ros1_name
from mapper.measurements import ImuSample

MIN_IMU_IN_ORDER = 0.5
"""Fraction of IMU samples that must come after every earlier one (the navigation drops
the others): below it the IMU clock or the recording is broken, not glitching."""
_RIG_HINT = (
    "if the vehicle's IMU was recorded under another name, pass --rig with a rig file whose "
    "[imu] topic is that name (`mapper rig` prints the built-in one)"
)


def navigation_problems(log: DiveLog) -> list[str]:
    """One-line descriptions of why ``log`` cannot be reconstructed; [] when it can."""
    topic = log.topics.imu
    present = log._reader.topics
    info = present.get(topic)
    if info is None or info.msgcount == 0:
        listing = ", ".join(
            f"{t} ({ros1_name(i.msgtype or '?')}, {i.msgcount})" for t, i in sorted(present.items())
        )
        return [
            f"{log.path}: no messages on the imu topic {topic}; the log has {listing}. "
            f"The pipeline needs an IMU to place frames: {_RIG_HINT}"
        ]
    stamps = np.array([s.stamp for s in log.nav() if isinstance(s, ImuSample)], dtype=np.float64)
    dropped = {k: v for k, v in log.dropped.items() if k.startswith(f"{topic}:")}
    if stamps.size == 0:
        reasons = "; ".join(f"{v} with {k.split(': ', 1)[1]}" for k, v in dropped.items())
        return [
            f"{log.path}: imu topic {topic}: all {info.msgcount} samples are implausible "
            f"({reasons}); this is not a usable IMU stream: {_RIG_HINT}"
        ]
    problems = []
    in_order = int(np.count_nonzero(stamps > np.maximum.accumulate(np.r_[-np.inf, stamps[:-1]])))
    # One sample in order is an attitude to place frames with (the live service needs no
    # more either); a lone sample is not a clock that "runs backwards".
    if in_order < MIN_IMU_IN_ORDER * stamps.size:
        problems.append(
            f"{log.path}: imu topic {topic}: stamps run backwards ({stamps.size - in_order} of "
            f"{stamps.size} samples are not later than an earlier one, and the navigation drops "
            f"those); the IMU clock or the recording is broken: {_RIG_HINT}"
        )
    sonar = log._sonar_index()
    last_ping = max(float(v.max()) for v in sonar.values() if v.size)
    first_imu = float(stamps.min()) + log.rig.nav_time_offset_s
    if first_imu > last_ping:
        problems.append(
            f"{log.path}: imu topic {topic}: the first IMU sample ({first_imu:.3f} s, sonar "
            f"time) comes after the last sonar ping ({last_ping:.3f} s), so no frame can be "
            "placed; check the clocks (the rig's nav_time_offset_s)"
        )
    return problems
