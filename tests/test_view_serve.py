"""``mapper serve --view``: the view follows the store's published versions (the change
feed) and sees each integrated frame from the writer thread."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

pytest.importorskip("foxglove")
pytest.importorskip("mcap")

from mapper.pipeline import DivePipeline  # noqa: E402
from mapper.rig import load_rig  # noqa: E402
from mapper.service.acks import ingest_job  # noqa: E402
from mapper.service.snapshots import MapStore  # noqa: E402
from mapper.view import ViewConfig, open_view  # noqa: E402
from mapper.view.figure import grid_cells, last_messages  # noqa: E402
from mapper.view.serve_feed import follow_store  # noqa: E402


def test_the_view_follows_the_services_change_feed(tmp_path):
    rig = load_rig(None)
    store = MapStore(lambda path: DivePipeline(rig), publish_interval=0.05)
    store.warm_distance = False
    mcap = tmp_path / "serve.mcap"
    view = open_view(rig, None, mcap, ViewConfig(map_hz=20, trajectory_hz=100, frame_hz=100))
    store.frame_observer = view.frame
    stop = threading.Event()
    store.start()
    follow_store(view, store, stop)
    rng = np.random.default_rng(1)
    try:
        for k in range(6):
            T = np.eye(4)
            T[0, 3] = 0.5 * k
            pts = rng.uniform([2, -1, -1], [3, 1, 1], (300, 3))
            job = ingest_job("cloud", (float(k), pts, T), store.note_frame)
            store.submit(job).result(30)
        want = store.view.map.stats()["occupied"]
        deadline = time.monotonic() + 20
        while view.map_version < store.view.version and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        stop.set()
        store.stop(save=False)
        view.close()
    assert view.frames == 6
    m = last_messages(mcap, ["/map/voxels", "/trajectory/estimated", "/tf"])
    centres, values = grid_cells(m["/map/voxels"])
    assert (values == 1.0).sum() == want > 0
    assert len(m["/trajectory/estimated"].poses) == 6  # the placed poses, as ingested
    assert m["/tf"].transforms[0].translation.x == pytest.approx(2.5)


def test_a_served_dive_shows_the_graphs_track_and_dead_reckoning(tmp_path):
    # the pipeline runs in the serving process: the view gets it with each frame
    from mapper.pipeline import merge_streams
    from mapper.sim.dive import simulate_dive
    from mapper.sonar import SonarPair

    dive = simulate_dive("pier", duration_s=2.0, seed=4)
    store = MapStore(lambda path: DivePipeline(dive.rig), publish_interval=0.05)
    store.warm_distance = False
    mcap = tmp_path / "served.mcap"
    view = open_view(dive.rig, None, mcap, ViewConfig(trajectory_hz=100, frame_hz=100))
    store.frame_observer = view.frame
    stop = threading.Event()
    store.start()
    follow_store(view, store, stop)
    try:
        last = None
        for item in merge_streams([f.pair for f in dive.frames(truth=False)], dive.nav_samples()):
            kind = "pair" if isinstance(item, SonarPair) else "nav"
            last = store.submit(ingest_job(kind, item, store.note_frame), mutates=kind == "pair")
        last.result(60)
    finally:
        stop.set()
        store.stop(save=False)
        view.close()
    assert view.frames > 3
    m = last_messages(mcap, ["/trajectory/estimated", "/trajectory/dead_reckoning", "/graph"])
    assert len(m["/trajectory/dead_reckoning"].poses) > 3
    assert len(m["/trajectory/estimated"].poses) >= 2  # keyframes so far and the newest frame
