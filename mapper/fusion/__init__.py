"""Orthogonal sonar fusion (McConnell, Martin & Englot, IROS 2020) and the single-sonar
baseline (Westman & Kaess, IROS 2019). Pure per-frame code: no I/O, never imports the
simulator, the odometry or the voxel map. :mod:`mapper.fusion_process`, beside the
pipeline, runs the same fusion in child processes for offline work.
"""

from typing import TYPE_CHECKING

from mapper.fusion.cfar import cfar_detect, cfar_threshold
from mapper.fusion.config import PRESETS, FusionConfig, FusionError
from mapper.fusion.fuse import FusedCloud, OrthogonalFusion

if TYPE_CHECKING:
    from mapper.fusion.baseline import BaselineCloud, BaselineConfig, WestmanKaessBaseline

_BASELINE = ("BaselineCloud", "BaselineConfig", "WestmanKaessBaseline")


def __getattr__(name: str):
    # The baseline loads on first use: the fusion workers never run it, and its imports
    # (scipy.ndimage) were a fifth of their start-up.
    if name in _BASELINE:
        from mapper.fusion import baseline

        return getattr(baseline, name)
    raise AttributeError(f"module 'mapper.fusion' has no attribute {name!r}")


__all__ = [
    "PRESETS",
    "BaselineCloud",
    "BaselineConfig",
    "FusedCloud",
    "FusionConfig",
    "FusionError",
    "OrthogonalFusion",
    "WestmanKaessBaseline",
    "cfar_detect",
    "cfar_threshold",
]
