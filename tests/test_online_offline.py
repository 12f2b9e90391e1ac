"""Online equals offline: the same short dive fed through the server's gRPC ingest and
through ``mapper reconstruct`` gives the same occupied voxels (one pipeline, not two)."""

from __future__ import annotations

import numpy as np
import pytest
from service_helpers import free_port, serve_subprocess, wait_serving

from mapper.logs import DiveLog
from mapper.pipeline import merge_streams
from mapper.reconstruct import MAP_FILE, reconstruct, recorded_rig
from mapper.sim.dive import simulate_dive
from mapper.sim.record import write_dive
from mapper.sonar import SonarPair
from mapper.voxel import OccupancyMap


@pytest.fixture(scope="module")
def dive_bag(tmp_path_factory):
    bag = tmp_path_factory.mktemp("online") / "pier.bag"
    write_dive(simulate_dive("pier", duration_s=5.0, seed=4), bag)
    return bag


def test_grpc_ingest_equals_reconstruct(dive_bag, tmp_path):
    offline = reconstruct(dive_bag, tmp_path / "offline", progress=False, write_frame_clouds=False)
    ref = OccupancyMap.load(tmp_path / "offline" / MAP_FILE)
    ref_occ = ref.occupied_points()
    assert offline.frames > 10 and len(ref_occ) > 100

    log = DiveLog.open(dive_bag)
    log = DiveLog.open(dive_bag, recorded_rig(log))
    items = list(merge_streams(log.pairs(), log.nav(), log.rig.nav_time_offset_s))
    port = free_port()
    proc = serve_subprocess(["--map-dir", str(tmp_path / "srv")], port, tmp_path)
    try:
        client = wait_serving(port, proc)
        acks = list(client.ingest(items, timeout=600))
        assert len(acks) == len(items)
        frames = [a for a, it in zip(acks, items, strict=True) if isinstance(it, SonarPair)]
        assert all(a.status == "integrated" for a in frames), [
            a for a in frames if a.status != "integrated"
        ][:3]
        assert not [a.error for a in acks if a.status == "rejected"]
        stats = client.stats()
        assert stats["frames_integrated"] == offline.frames
        assert stats["occupied_voxels"] == len(ref_occ)
        states, _ = client.occupancy(ref_occ)
        assert (states == 1).all()
        # and the free space carved from the images agrees too
        free = ref.free_points()[::50]
        states, _ = client.occupancy(free)
        np.testing.assert_array_equal(states, ref.occupancy(free))
        client.close()
    finally:
        proc.terminate()
        proc.communicate(timeout=60)
