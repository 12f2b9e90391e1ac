"""Suite-wide set-up: the fusion kernels are compiled once, before the test workers start.

numba compiles the fusion's kernels the first time a process fuses (about 30 s on two
cores with an empty cache) and caches them beside the sources. Without this, on a fresh
checkout both pytest-xdist workers compiled them at once, and a server subprocess started
in that minute compiled them a third time inside a client's 20 s deadline.
"""

from __future__ import annotations


def pytest_configure(config) -> None:
    if hasattr(config, "workerinput"):  # an xdist worker: the controller did it
        return
    from mapper.fusion import FusionConfig, OrthogonalFusion
    from mapper.fusion_process import warm_up
    from mapper.rig import default_rig

    rig = default_rig()
    warm_up(OrthogonalFusion(rig, FusionConfig()), rig)
