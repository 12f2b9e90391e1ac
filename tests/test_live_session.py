"""A live session end to end on loopback: two emulated Oculus heads, an emulated A50 and an
autopilot over MAVLink, read by their drivers into a real map server; the recording reads
back as a dive log, and the devices' health reaches the gRPC health service."""

from __future__ import annotations

import dataclasses
import socket
import threading
import time

import numpy as np
from grpc_health.v1 import health_pb2

from mapper.devices.emulators.a50 import A50Emulator
from mapper.devices.emulators.autopilot import AutopilotEmulator
from mapper.devices.oculus_emulator import OculusEmulator
from mapper.live.session import HEALTH_PREFIX, LiveSession, sonar_driver_options
from mapper.logs import DiveLog
from mapper.measurements import DepthSample, DvlSample, ImuSample
from mapper.reconstruct import MAP_FILE, reconstruct
from mapper.rig import DeviceConfig
from mapper.service.server import MapperServer, ServerConfig
from mapper.sim.dive import simulate_dive
from mapper.view import ViewConfig, open_view
from mapper.view.figure import last_messages
from mapper.view.serve_feed import attach_to_server
from mapper.voxel import OccupancyMap


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait(cond, timeout: float = 30.0) -> None:
    t0 = time.monotonic()
    while not cond():
        assert time.monotonic() - t0 < timeout, "timed out"
        time.sleep(0.05)


def test_devices_into_the_map_service_with_a_recording(tmp_path):
    dive = simulate_dive("pier", duration_s=2.0, seed=5)
    pairs = [f.pair for f in dive.frames(truth=False)]
    nav = list(dive.nav_samples())
    status = _free_udp_port()
    heads = [
        OculusEmulator(1032, 1, images=[p.horizontal for p in pairs], rate_hz=5,
                       status_port=status, bearing_sign=dive.rig.horizontal.bearing_sign),
        OculusEmulator(1042, 2, images=[p.vertical for p in pairs], rate_hz=5,
                       status_port=status, bearing_sign=dive.rig.vertical.bearing_sign),
    ]  # fmt: skip
    mav = _free_udp_port()
    url = f"udpin:127.0.0.1:{mav}"
    a50 = A50Emulator([s for s in nav if isinstance(s, DvlSample)], rate_hz=5).start()
    # live, every stamp is on the host clock: no offset between navigation and sonar time
    rig = dataclasses.replace(dive.rig, nav_time_offset_s=0.0)
    rig = dataclasses.replace(
        rig,
        dvl=dataclasses.replace(rig.dvl, device=DeviceConfig("a50", address=a50.address)),
        imu=dataclasses.replace(rig.imu, device=DeviceConfig("mavlink", url=url)),
        pressure=dataclasses.replace(rig.pressure, device=DeviceConfig("mavlink", url=url)),
    )
    for h in heads:
        h.__enter__()
    rig = dataclasses.replace(
        rig,
        horizontal=dataclasses.replace(
            rig.horizontal, device=DeviceConfig("oculus", address=f"127.0.0.1:{heads[0].port}")
        ),
        vertical=dataclasses.replace(
            rig.vertical, device=DeviceConfig("oculus", address=f"127.0.0.1:{heads[1].port}")
        ),
    )
    assert sonar_driver_options(rig.horizontal)["port"] == heads[0].port
    server = MapperServer(rig, ServerConfig(address="127.0.0.1:0", map_dir=tmp_path / "maps"))
    server.start()
    bag = tmp_path / "live.bag"
    session = LiveSession(rig, server, record=bag, hold_s=0.3, status_port=status)
    # mapper live --mcap: the view sees what the server ingests and follows its map
    mcap = tmp_path / "live.mcap"
    view = open_view(rig, None, mcap, ViewConfig(map_hz=20, frame_hz=100, image_hz=100))
    stop_view = threading.Event()
    attach_to_server(view, server, stop_view)
    autopilot = None
    try:
        session.start()
        time.sleep(0.3)  # the MAVLink driver binds its port before the autopilot sends
        attitude = [s for s in nav if isinstance(s, ImuSample) and s.orientation is not None]
        depth = [s for s in nav if isinstance(s, DepthSample)]
        items = sorted(attitude + depth, key=lambda s: s.stamp)
        autopilot = AutopilotEmulator(items, mav, rate_hz=100).start()
        _wait(lambda: session.frames >= 4)
        # the served map is published a moment after the pipeline took the frames
        _wait(lambda: server.store.view.frames_integrated >= 2)
        names = {h.name for h in session.health()}
        assert {"horizontal", "vertical"} <= names and len(names) >= 4
        line = session.status_line()
        assert "horizontal ok" in line and "frames" in line and "keyframes" in line
        check = server.health.Check(
            health_pb2.HealthCheckRequest(service=HEALTH_PREFIX + "horizontal"), None
        )
        assert check.status == health_pb2.HealthCheckResponse.SERVING
        # a head unplugged mid-dive: degraded in the health service, the map keeps its frames
        heads[0].kill()
        _wait(lambda: server.health.Check(
            health_pb2.HealthCheckRequest(service=HEALTH_PREFIX + "horizontal"), None
        ).status == health_pb2.HealthCheckResponse.NOT_SERVING)  # fmt: skip
        kept = server.store.view.frames_integrated
        assert kept >= 2
        heads[0].restart()
        _wait(lambda: session.health()[0].state == "ok")
    finally:
        session.stop()
        for emu in (a50, autopilot):
            if emu is not None:
                emu.close()
        for h in heads:
            h.__exit__(None, None, None)
        stop_view.set()
        server.stop()
        view.close()
    assert server.store.view.frames_integrated >= kept
    log = DiveLog.open(bag, rig)
    recorded = list(log.pairs())
    assert len(recorded) == session.frames
    kinds = {type(s) for s in log.nav()}
    assert {ImuSample, DepthSample, DvlSample} <= kinds
    assert view.frames == session.frames
    shown = last_messages(mcap, ["/map/voxels", "/cloud", "/sonar/h/polar"])
    assert set(shown) == {"/map/voxels", "/cloud", "/sonar/h/polar"}
    # the recording rebuilds the live map
    live = OccupancyMap.load(server.store.snapshot_path)
    offline = reconstruct(bag, tmp_path / "offline", rig=rig, progress=False)
    rebuilt = OccupancyMap.load(tmp_path / "offline" / MAP_FILE)
    # (pairs before the first IMU sample are skipped by both, as in any log)
    assert offline.frames == live.stats()["frames"] >= kept
    occupied = live.occupied_points()
    assert len(occupied) > 50
    np.testing.assert_array_equal(
        np.unique(rebuilt.occupied_points(), axis=0), np.unique(occupied, axis=0)
    )
    free = live.free_points()[::20]
    np.testing.assert_array_equal(rebuilt.occupancy(free), live.occupancy(free))


def test_mapper_live_without_device_tables_says_which_to_add(tmp_path, capsys):
    import re

    from mapper.cli import main

    text = open("hardware/bluerov2_heavy.toml").read()
    rig = tmp_path / "no_devices.toml"
    rig.write_text(re.sub(r"\n\[[a-z_.]*device\]\n(?:[^\[\n][^\n]*\n|\n)*", "\n", text))
    code = main(["live", "--rig", str(rig), "--duration", "1", "--map-dir", str(tmp_path)])
    assert code == 2
    err = capsys.readouterr().err
    assert "no navigation devices" in err and "[dvl.device]" in err
