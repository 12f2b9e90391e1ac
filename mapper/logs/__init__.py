"""Dive logs: ROS bags as BlueROV2 + Oculus vehicles record them (``rosbags``).

:class:`DiveLogWriter` writes a ROS 1 bag; :class:`DiveLog` reads ROS 1 bags (``.bag``) and
ROS 2 bags (a directory, ``.db3`` or ``.mcap``), pairs the two sonars' pings by time and
merges the navigation streams. Message schemas and units: :mod:`mapper.logs.schema`.
"""

from mapper.logs.errors import LogArgumentError, LogError
from mapper.logs.reader import DiveLog, LogSummary, TopicSummary, match_pairs
from mapper.logs.schema import Topics
from mapper.logs.writer import DiveLogWriter

__all__ = [
    "DiveLog",
    "DiveLogWriter",
    "LogArgumentError",
    "LogError",
    "LogSummary",
    "TopicSummary",
    "Topics",
    "match_pairs",
]
