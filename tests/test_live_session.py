"""A 60 s live session end to end on loopback: two emulated Oculus heads, an emulated A50
over TCP, a VN-100 on a pseudo-terminal and an autopilot sending MAVLink over UDP, read by
their drivers into a real map server. Every device is taken away and brought back in
turn: the health service and ``Stats`` say which one is degraded and since when, the map
keeps what it has, and no frame is fused while a head is away. The recording rebuilds the
live map exactly, and the session's view is recorded as MCAP."""

from __future__ import annotations

import dataclasses
import os
import socket
import threading
import time

import numpy as np
from grpc_health.v1 import health_pb2

from mapper.client import MapperClient
from mapper.devices.emulators.a50 import A50Emulator
from mapper.devices.emulators.autopilot import AutopilotEmulator
from mapper.devices.emulators.vn100 import Vn100Emulator
from mapper.devices.oculus_emulator import OculusEmulator
from mapper.live.session import HEALTH_PREFIX, LiveSession, sonar_driver_options
from mapper.logs import DiveLog
from mapper.measurements import DepthSample, DvlSample, ImuSample
from mapper.pipeline import PipelineConfig
from mapper.reconstruct import MAP_FILE, reconstruct
from mapper.rig import DeviceConfig
from mapper.service.server import MapperServer, ServerConfig
from mapper.sim.dive import simulate_dive
from mapper.view import ViewConfig, open_view
from mapper.view.figure import last_messages
from mapper.view.serve_feed import attach_to_server
from mapper.voxel import OccupancyMap

SESSION_S = float(os.environ.get("MAPPER_LIVE_TEST_S", "60"))  # shorter by hand


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait(cond, timeout: float = 30.0, what: str = "") -> None:
    t0 = time.monotonic()
    while not cond():
        assert time.monotonic() - t0 < timeout, f"timed out waiting for {what}"
        time.sleep(0.05)


def _rate(samples) -> float:
    """The rate (Hz) at which the simulator sampled ``samples``: the emulator sends them
    as fast, so that they last the whole dive."""
    return (len(samples) - 1) / (samples[-1].stamp - samples[0].stamp)


def _with_device(rig, section: str, device: DeviceConfig):
    return dataclasses.replace(
        rig, **{section: dataclasses.replace(getattr(rig, section), device=device)}
    )


def test_sixty_seconds_live_with_every_device_taken_away_and_back(tmp_path):
    dive = simulate_dive("pier", duration_s=SESSION_S + 10, seed=5)
    pairs = [dive.frame(i, truth=False).pair for i in range(8)]  # each head cycles them
    nav = list(dive.nav_samples())
    imu = [s for s in nav if isinstance(s, ImuSample)]
    dvl = [s for s in nav if isinstance(s, DvlSample)]
    status = _free_udp_port()
    heads = {
        "horizontal": OculusEmulator(1032, 1, images=[p.horizontal for p in pairs], rate_hz=5,
                                     status_port=status,
                                     bearing_sign=dive.rig.horizontal.bearing_sign),
        "vertical": OculusEmulator(1042, 2, images=[p.vertical for p in pairs], rate_hz=5,
                                   status_port=status, bearing_sign=dive.rig.vertical.bearing_sign),
    }  # fmt: skip
    for h in heads.values():
        h.start()
    a50 = A50Emulator(dvl, rate_hz=_rate(dvl), clock="real").start()
    vn100 = Vn100Emulator(imu, tmp_path / "vn100", output="binary", rate_hz=_rate(imu),
                          clock="real").start()  # fmt: skip
    mav = _free_udp_port()
    # live, every stamp is on the host clock: no offset between navigation and sonar time
    rig = dataclasses.replace(dive.rig, nav_time_offset_s=0.0)
    rig = _with_device(rig, "dvl", DeviceConfig("a50", address=a50.address))
    rig = _with_device(rig, "imu", DeviceConfig("vn100", port=str(tmp_path / "vn100"), baud=115200))
    rig = _with_device(rig, "pressure", DeviceConfig("mavlink", url=f"udpin:127.0.0.1:{mav}"))
    for which, h in heads.items():
        rig = _with_device(rig, which, DeviceConfig("oculus", address=f"127.0.0.1:{h.port}"))
    assert sonar_driver_options(rig.horizontal)["port"] == heads["horizontal"].port
    server = MapperServer(rig, ServerConfig(address="127.0.0.1:0", map_dir=tmp_path / "maps"))
    server.start()
    client = MapperClient(server.address)
    bag = tmp_path / "live.bag"
    # as mapper live runs it: each pair fused in a child process while it waits
    session = LiveSession(
        rig, server, record=bag, hold_s=0.3, status_port=status, fusion=PipelineConfig().fusion
    )
    # mapper live --mcap: the view sees what the server ingests and follows its map
    mcap = tmp_path / "live.mcap"
    view = open_view(rig, None, mcap, ViewConfig(map_hz=2, frame_hz=100, image_hz=1))
    stop_view = threading.Event()
    attach_to_server(view, server, stop_view)
    depth = [s for s in nav if isinstance(s, DepthSample)]
    autopilot = AutopilotEmulator(depth, mav, rate_hz=_rate(depth), clock="real")
    outages: dict[str, tuple[float, float]] = {}

    def grpc_health(name: str) -> int:
        req = health_pb2.HealthCheckRequest(service=HEALTH_PREFIX + name)
        return server.health.Check(req, None).status

    def device(name: str) -> dict:
        (d,) = [d for d in client.stats()["devices"] if d["name"] == name]
        return d

    takes = {  # device name -> (take away, bring back)
        "horizontal": (heads["horizontal"].kill, heads["horizontal"].restart),
        "dvl": (a50.stop, a50.restart),
        "imu": (vn100.stop, vn100.restart),
        "autopilot": (autopilot.stop, autopilot.restart),
        "vertical": (heads["vertical"].kill, heads["vertical"].restart),
    }
    t_start = time.monotonic()
    try:
        session.start()
        time.sleep(0.3)  # the MAVLink driver binds its port before the autopilot sends
        autopilot.start()
        _wait(lambda: server.store.view.frames_integrated >= 3, 60, "the first frames")
        assert {d["name"] for d in client.stats()["devices"]} == set(takes)
        assert all(d["state"] == "ok" for d in client.stats()["devices"])
        line = session.status_line()
        assert "horizontal ok" in line and "frames" in line and "keyframes" in line
        heads["horizontal"].inject_garbage(b"\x53\x4f" + b"\x00" * 40)
        a50.garble(2)
        for name, (away, back) in takes.items():
            t_away = time.time()
            kept = server.store.view.frames_integrated
            away()
            _wait(lambda n=name: device(n)["state"] == "degraded", 15, f"{name} degraded")
            _wait(lambda n=name: grpc_health(n) == health_pb2.HealthCheckResponse.NOT_SERVING,
                  10, f"{name} NOT_SERVING")  # fmt: skip
            d = device(name)
            # since when: the link's loss, or the last message of a device gone silent
            assert t_away - 2.5 <= d["since"] <= time.time() and d["reason"], d
            assert server.store.view.frames_integrated >= kept  # the map keeps its frames
            time.sleep(2.0)
            t_back = time.time()
            back()
            outages[name] = (t_away, t_back)
            _wait(lambda n=name: device(n)["state"] == "ok", 20, f"{name} back")
            _wait(lambda n=name: grpc_health(n) == health_pb2.HealthCheckResponse.SERVING,
                  10, f"{name} SERVING")  # fmt: skip
            assert device(name)["since"] >= t_back
        assert device("dvl")["garbled"] >= 2 and device("horizontal")["garbled"] >= 1
        time.sleep(max(0.0, SESSION_S - (time.monotonic() - t_start)))
    finally:
        session.stop()
        for emu in (a50, vn100, autopilot):
            emu.close()
        for h in heads.values():
            h.stop()
        stop_view.set()
        client.close()
        server.stop()
        view.close()
    assert time.monotonic() - t_start >= SESSION_S
    log = DiveLog.open(bag, rig)
    recorded = list(log.pairs())
    assert len(recorded) == session.frames > 100
    stamps = np.array([p.stamp for p in recorded])
    for which in ("horizontal", "vertical"):  # no frame fused from a head that was away
        t_away, t_back = outages[which]
        assert not np.any((stamps > t_away + 0.5) & (stamps < t_back)), which
    kinds = {type(s) for s in log.nav()}
    assert {ImuSample, DepthSample, DvlSample} <= kinds
    assert view.frames == session.frames - session.unplaced  # e.g. a pair before the IMU
    shown = last_messages(mcap, ["/map/voxels", "/cloud", "/sonar/h/polar"])
    assert set(shown) == {"/map/voxels", "/cloud", "/sonar/h/polar"}
    # the recording (unpaired pings included) rebuilds the live map
    live = OccupancyMap.load(server.store.snapshot_path)
    offline = reconstruct(bag, tmp_path / "offline", rig=rig, progress=False,
                          write_frame_clouds=False, processes=1)  # fmt: skip
    rebuilt = OccupancyMap.load(tmp_path / "offline" / MAP_FILE)
    # (pairs before the first IMU sample are skipped by both, as in any log)
    assert offline.frames == live.stats()["frames"] >= session.frames - 5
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
