"""The view's options and guarantees without a dive: bad addresses, ports and paths give
errors that name the option and the fix; a stuck viewer never blocks the caller; the map
mirror shows exactly the map's voxels."""

from __future__ import annotations

import socket
import sys
import threading
import time

import numpy as np
import pytest

from mapper.cli import main
from mapper.rig import load_rig
from mapper.view import ViewError, open_view, parse_view_address
from mapper.view.mirror import MapMirror
from mapper.view.publisher import Publisher
from mapper.voxel import MapConfig, OccupancyMap
from tests.view_helpers import free_port


def test_view_addresses():
    assert parse_view_address("8765") == ("127.0.0.1", 8765)
    assert parse_view_address(":9000") == ("127.0.0.1", 9000)
    assert parse_view_address("0.0.0.0:8765") == ("0.0.0.0", 8765)
    assert parse_view_address("[::1]:8765") == ("::1", 8765)
    for bad, says in (
        ("web", r"not \[HOST:\]PORT"),
        ("70000", "outside 0-65535"),
        ("::1:80", "brackets"),
    ):
        with pytest.raises(ViewError, match=says) as e:
            parse_view_address(bad)
        assert "--view" in str(e.value)


def test_bad_view_address_on_the_command_line_exits_2(capsys, tmp_path):
    code = main(["view", str(tmp_path / "none.bag"), "--view", "web"])
    assert code == 2
    assert "--view: 'web' is not [HOST:]PORT" in capsys.readouterr().err


def test_a_port_in_use_is_refused_with_the_fix():
    pytest.importorskip("foxglove")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        with pytest.raises(ViewError, match=f"port {port} on 127.0.0.1 is in use.*--view 0"):
            open_view(load_rig(None), f"127.0.0.1:{port}")


def test_an_unwritable_mcap_path_is_refused(tmp_path):
    pytest.importorskip("foxglove")
    with pytest.raises(ViewError, match="--mcap: folder .* does not exist"):
        open_view(load_rig(None), None, tmp_path / "no" / "view.mcap")
    with pytest.raises(ViewError, match="--mcap: .* is a folder"):
        open_view(load_rig(None), None, tmp_path)
    # the server of a view that failed is not left running
    port = free_port()
    with pytest.raises(ViewError):
        open_view(load_rig(None), f"127.0.0.1:{port}", tmp_path)
    with socket.socket() as s:
        s.bind(("127.0.0.1", port))


def test_without_the_viz_extra_the_error_gives_the_pip_command(monkeypatch):
    monkeypatch.setitem(sys.modules, "foxglove", None)  # import foxglove now fails
    with pytest.raises(
        ViewError, match=r"--view: needs the viz extra.*pip install 'mapper\[viz\]'"
    ):
        open_view(load_rig(None), "8765")


def test_a_stuck_viewer_never_blocks_the_pipeline():
    release = threading.Event()
    pub = Publisher(maxsize=4)
    pub.offer("map", release.wait)  # the publishing thread is now stuck
    t0 = time.perf_counter()
    accepted = sum(pub.offer("frame", lambda: None) for _ in range(1000))
    elapsed = time.perf_counter() - t0
    assert elapsed < 0.5
    assert accepted <= 5 and pub.dropped["frame"] == 1000 - accepted >= 995
    release.set()
    pub.close()
    assert pub.published["map"] == 1 and pub.published["frame"] == accepted


def _small_map() -> OccupancyMap:
    m = OccupancyMap(MapConfig(resolution=0.1))
    rng = np.random.default_rng(0)
    m.insert_pointcloud(rng.uniform(-1, 1, (400, 3)) + [3.0, 0.0, -2.0], np.zeros(3))
    return m


def test_the_mirror_follows_the_map_by_its_changes():
    m = _small_map()
    mirror = MapMirror()
    mirror.apply(m.export_changes(0))
    since = m.version
    m.clear_box(np.array([2.0, -1.0, -3.0]), np.array([3.0, 1.0, -1.0]))
    mirror.apply(m.export_changes(since))
    grid = mirror.grid("known")
    nz, ny, nx = grid.values.shape
    z, y, x = np.nonzero(grid.values == 1.0)
    centres = grid.origin + (np.stack([x, y, z], axis=1) + 0.5) * grid.cell
    assert len(centres) == m.stats()["occupied"] > 0
    assert np.allclose(np.sort(centres, axis=0), np.sort(m.occupied_points(), axis=0))
    assert int((grid.values == 0.0).sum()) == m.stats()["free"] > 0


def test_a_large_map_is_sent_at_a_coarser_cell():
    m = _small_map()
    mirror = MapMirror()
    mirror.apply(m.export_changes(0))
    fine = mirror.grid("occupied")
    coarse = mirror.grid("occupied", max_cells=fine.values.size // 20)
    assert coarse.values.size <= fine.values.size // 20
    assert coarse.cell == pytest.approx(0.1 * round(coarse.cell / 0.1)) and coarse.cell > 0.1
    # every occupied voxel lies in an occupied coarse cell
    occ = m.occupied_points()
    idx = np.floor((occ - coarse.origin) / coarse.cell).astype(int)
    assert (coarse.values[idx[:, 2], idx[:, 1], idx[:, 0]] == 1.0).all()
