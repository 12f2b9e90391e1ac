"""``mapper serve --replay``: the server's map equals the one the offline pipeline builds
from the same log (one pipeline implementation), and ``mapper query`` reads it."""

from __future__ import annotations

import subprocess
import sys
import time

import numpy as np
import pytest
from service_helpers import free_port, serve_subprocess, wait_serving


@pytest.fixture(scope="module")
def dive(tmp_path_factory):
    d = tmp_path_factory.mktemp("replay")
    bag = d / "dive.bag"
    r = subprocess.run(
        [sys.executable, "-m", "mapper.cli", "simulate", "--scene", "piling", "--duration", "3"]
        + ["--out", str(bag), "--quiet", "--workers", "1"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    return bag


def test_replay_matches_offline_pipeline(dive, tmp_path):
    from mapper.logs import DiveLog
    from mapper.pipeline import DivePipeline, merge_streams, run
    from mapper.reconstruct import recorded_rig

    log = DiveLog.open(dive)
    log = DiveLog.open(dive, recorded_rig(log))
    offline = DivePipeline(log.rig)
    n_frames = run(offline, merge_streams(log.pairs(), log.nav()))
    assert n_frames > 5
    ref_occ = offline.map.occupied_points()

    port = free_port()
    proc = serve_subprocess(
        ["--map-dir", str(tmp_path), "--replay", str(dive), "--speed", "0"], port, tmp_path
    )
    try:
        c = wait_serving(port, proc)
        t0 = time.monotonic()
        # a client learns the end of the replay from Stats and from health, not from the log
        while time.monotonic() - t0 < 120:
            health = c.health("mapper.replay")  # first: DONE is set before SERVING
            state = c.stats()["replay_state"]
            assert health == "NOT_SERVING" or state == "done", (health, state)
            if state != "running":
                break
            time.sleep(0.5)
        s = c.stats()
        assert s["replay_state"] == "done" and s["replay_error"] == "", s
        assert s["replay_frames"] == n_frames and c.health("mapper.replay") == "SERVING"
        assert s["frames_integrated"] == n_frames, (s, n_frames)
        assert s["occupied_voxels"] == len(ref_occ), (s, len(ref_occ))
        states, _ = c.occupancy(ref_occ)
        assert (states == 1).all()
        # the same distance field as the offline map
        q = ref_occ[:: max(1, len(ref_occ) // 50)] + np.array([0.3, 0.0, 0.0])
        d_srv, _, _ = c.distance(q, max_distance=2.0)
        d_ref, _, _ = offline.map.distance(q, max_distance=2.0)
        np.testing.assert_allclose(d_srv, d_ref, atol=1e-9)

        # a person at a terminal: mapper query distance / stats
        p0 = q[0]
        out = subprocess.run(
            [sys.executable, "-m", "mapper.cli", "query", "--server", f"127.0.0.1:{port}"]
            + ["distance", *(f"{v:.3f}" for v in p0)],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert out.returncode == 0, out.stderr
        assert "nearest obstacle:" in out.stdout and "azimuth" in out.stdout
        shown = float(out.stdout.split("nearest obstacle:")[1].split("m")[0])
        d_round, _, _ = offline.map.distance(np.round(p0, 3)[None], max_distance=0.0 + 2.0)
        assert shown == pytest.approx(float(d_round[0]), abs=1e-3)
        out = subprocess.run(
            [sys.executable, "-m", "mapper.cli", "query", "--server", f"127.0.0.1:{port}", "stats"],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert out.returncode == 0 and f"frames_integrated  {n_frames}" in out.stdout, out.stdout
        c.close()
    finally:
        proc.terminate()
        proc.communicate(timeout=60)
