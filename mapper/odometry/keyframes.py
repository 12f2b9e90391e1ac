"""Keyframe policy and the per-keyframe record."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from mapper.odometry.config import NavConfig


@dataclass
class Keyframe:
    """One pose-graph node: ``T_dr`` is the dead-reckoning ``T_map_body`` at creation."""

    id: int
    stamp: float
    T_dr: np.ndarray
    cloud: object | None = None  # own SonarCloud: frames since the previous keyframe (body)
    n_points: int = 0
    extra: dict = field(default_factory=dict)


def relative_motion(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """Translation (m) and rotation angle (rad) between two 4x4 poses."""
    d = float(np.linalg.norm(T_b[:3, 3] - T_a[:3, 3]))
    c = (np.trace(T_a[:3, :3].T @ T_b[:3, :3]) - 1.0) / 2.0
    return d, math.acos(max(-1.0, min(1.0, c)))


class KeyframePolicy:
    """Time AND (distance OR rotation), plus a forced keyframe after ``keyframe_max_s``."""

    def __init__(self, config: NavConfig) -> None:
        self.c = config

    def is_keyframe(self, last: Keyframe | None, stamp: float, T_dr: np.ndarray) -> bool:
        if last is None:
            return True
        dt = stamp - last.stamp
        if dt >= self.c.keyframe_max_s:
            return True
        if dt < self.c.keyframe_min_s:
            return False
        d, a = relative_motion(last.T_dr, T_dr)
        return d >= self.c.keyframe_min_m or math.degrees(a) >= self.c.keyframe_min_deg
