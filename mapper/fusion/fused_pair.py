"""A sonar pair after fusion, without its images: what the pipeline needs to place it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mapper.fusion.fuse import FusedCloud
from mapper.sonar import PolarImage, SonarPair


@dataclass(frozen=True)
class FanGeometry:
    """What carving needs of one sonar image: its bearings (rad, increasing), vertical
    aperture (rad), first and last range bin and the bin width (m)."""

    bearings: np.ndarray
    vertical_aperture: float
    min_range: float
    max_range: float
    range_resolution: float

    @classmethod
    def of(cls, image: PolarImage) -> FanGeometry:
        r = image.ranges
        return cls(
            bearings=image.bearings,
            vertical_aperture=float(image.vertical_aperture),
            min_range=float(r[0]),
            max_range=float(r[-1]),
            range_resolution=float(np.median(np.diff(r))) if len(r) > 1 else 0.0,
        )


@dataclass(frozen=True)
class FusedPair:
    """A sonar pair after fusion, without its images: everything
    :meth:`DivePipeline.add_fused` needs to place it (stamp in s, the two images' fan
    geometry, the fused cloud and the fusion time in ms)."""

    stamp: float
    horizontal: FanGeometry
    vertical: FanGeometry
    cloud: FusedCloud
    fusion_ms: float

    @classmethod
    def of(cls, pair: SonarPair, cloud: FusedCloud, fusion_ms: float) -> FusedPair:
        return cls(
            float(pair.stamp),
            FanGeometry.of(pair.horizontal),
            FanGeometry.of(pair.vertical),
            cloud,
            float(fusion_ms),
        )
