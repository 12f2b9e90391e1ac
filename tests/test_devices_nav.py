"""Navigation drivers against their loopback emulators: values and units arrive, device
frames are converted to REP 103, garbled packets are counted and skipped, a device taken
away makes its driver degraded and its return recovers it."""

from __future__ import annotations

import argparse
import math
import socket
import threading
import time
import tomllib

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mapper.commands.rig import run
from mapper.devices.a50 import A50Decoder, A50Driver, A50Position
from mapper.devices.driver import DEGRADED, OK, Backoff, DeviceError, GarbledPacket
from mapper.devices.emulators.a50 import A50Emulator
from mapper.devices.emulators.autopilot import AutopilotEmulator
from mapper.devices.emulators.rti import RtiEmulator, sentence
from mapper.devices.emulators.vn100 import Vn100Emulator
from mapper.devices.frames import ned_euler_to_enu_quat, ned_quat_to_enu
from mapper.devices.mavlink_autopilot import MavlinkDriver
from mapper.devices.nav import nav_drivers
from mapper.devices.rti import RtiDecoder, RtiDriver, RtiEarthVelocity
from mapper.devices.vn100 import Vn100Decoder, Vn100Driver, Vn100Framer
from mapper.measurements import DepthSample, DvlSample, ImuSample
from mapper.rig import DEFAULT_RIG, RigError, default_rig, rig_from_dict

FAST = {"backoff": Backoff(0.05, 0.1), "silence_s": 0.3}


class Sink:
    def __init__(self) -> None:
        self.items: list[object] = []
        self.lock = threading.Lock()

    def __call__(self, item: object) -> None:
        with self.lock:
            self.items.append(item)

    def of(self, kind: type) -> list:
        with self.lock:
            return [i for i in self.items if isinstance(i, kind)]


def wait(cond, timeout: float = 4.0) -> None:
    t0 = time.monotonic()
    while not cond():
        assert time.monotonic() - t0 < timeout, "timed out"
        time.sleep(0.01)


def dvl_samples(n: int, dt: float = 0.01) -> list[DvlSample]:
    """Samples ``dt`` apart: the emulators replay them at 1/dt, as fast as the device."""
    out = []
    for i in range(n):
        if i % 7 == 3:  # bottom lock lost now and then
            out.append(DvlSample(dt * i, np.full(3, np.nan), False, math.nan))
        else:
            v = np.array([0.3 + 0.01 * i, -0.2, 0.05])
            out.append(DvlSample(dt * i, v, True, 2.0 + 0.01 * i))
    return out


def imu_samples(n: int) -> list[ImuSample]:
    out = []
    for i in range(n):
        q = Rotation.from_euler("xyz", [0.1, -0.2, 0.5 + 0.01 * i]).as_quat()
        gyro = np.array([0.01, -0.02, 0.03 + 0.001 * i])
        acc = np.array([0.1, 0.2, 9.8])
        out.append(ImuSample(0.01 * i, gyro, acc, q))
    return out


def match(received: list[DvlSample], sent: list[DvlSample], atol: float) -> int:
    """Every received sample equals a sent one (by velocity and altitude); how many did."""
    found = 0
    for r in received:
        if not r.valid:
            assert np.all(np.isnan(r.velocity))
            continue
        hits = [
            s for s in sent if s.valid and np.allclose(s.velocity, r.velocity, atol=atol, rtol=0)
        ]
        assert hits, f"received velocity {r.velocity} was never sent"
        assert r.altitude == pytest.approx(hits[0].altitude, abs=atol)
        found += 1
    return found


def check_outage(driver, emu, sink_count) -> None:
    """Stopping the emulator mid-stream degrades the driver; restarting recovers it."""
    wait(lambda: driver.health().state == OK)
    emu.stop()
    wait(lambda: driver.health().state == DEGRADED)
    before = sink_count()
    emu.restart()
    wait(lambda: sink_count() > before + 3)
    wait(lambda: driver.health().state == OK)


# -- A50 -----------------------------------------------------------------------------------


def test_a50_velocity_frames_lost_lock_garbles_and_outage():
    sent = dvl_samples(200)
    sent.insert(5, A50Position(0.25, np.array([1.0, 2.0, -3.0]), np.radians([1, 2, 30]), 0.3, 0))
    emu = A50Emulator(sent, rate_hz=100).start()
    sink = Sink()
    drv = A50Driver(emu.address, sink, **FAST).start()
    try:
        wait(lambda: len(sink.of(DvlSample)) >= 10)
        emu.garble(3)
        wait(lambda: drv.health().garbled >= 3)
        check_outage(drv, emu, lambda: len(sink.of(DvlSample)))
    finally:
        drv.stop()
        emu.close()
    dvl = sink.of(DvlSample)
    assert match(dvl, [s for s in sent if isinstance(s, DvlSample)], 1e-9) > 10
    # The server holds its stream until a client is there, so the early report arrives.
    (pos,) = sink.of(A50Position)
    assert np.allclose(pos.position, [1.0, 2.0, -3.0]) and drv.positions == 1
    assert any(not d.valid for d in dvl)
    assert drv.health().garbled == 3 and drv.health().reconnects >= 1
    # Host stamps keep the device's spacing (its clock, not the arrival jitter): the offset
    # only drops while it settles on the least-delayed message, so no step exceeds 10 ms.
    steps = np.diff([d.stamp for d in dvl[:10]])
    assert np.all(steps <= 0.01 + 1e-6) and np.median(steps) == pytest.approx(0.01, abs=1e-4)
    assert abs(dvl[-1].stamp - time.time()) < 30


def test_a50_converts_frd_to_flu_and_decodes_dead_reckoning():
    dec = A50Decoder(with_extras=True)
    line = (
        b'{"type":"velocity","vx":0.5,"vy":0.2,"vz":-0.1,"velocity_valid":true,"altitude":3.0,'
        b'"fom":0.01,"covariance":[[1,2,0],[2,4,0],[0,0,9]],"transducers":[{"beam_valid":true}],'
        b'"time_of_validity":1000000,"time_of_transmission":1200000}'
    )
    sample, extras = dec.decode(line, received_s=100.0)
    assert np.allclose(sample.velocity, [0.5, -0.2, 0.1])  # y right -> left, z down -> up
    assert sample.altitude == 3.0 and sample.valid
    # Offset learnt from the transmission (1.2 s on the DVL, 100 s on the host); validity
    # 0.2 s before it.
    assert sample.stamp == pytest.approx(99.8)
    assert np.allclose(extras.covariance, [[1, -2, 0], [-2, 4, 0], [0, 0, 9]])
    (pos,) = dec.decode(
        b'{"type":"position_local","ts":5.0,"x":1,"y":2,"z":3,"std":0.1,"roll":10,'
        b'"pitch":20,"yaw":30,"status":0}',
        100.0,
    )
    assert np.allclose(pos.position, [1, -2, -3])
    assert np.allclose(pos.rpy, np.radians([10, -20, -30]))
    assert dec.positions == 1
    for bad in (b"{not json", b"[1,2]", b'{"type":"velocity","vx":"fast"}', b"\xff\xfe"):
        with pytest.raises(GarbledPacket):
            dec.decode(bad, 100.0)
    assert dec.decode(b'{"type":"response","response_to":"get_config"}', 100.0) == []


def test_a50_invalid_velocity_is_the_lost_lock_sample():
    dec = A50Decoder()
    line = (
        b'{"type":"velocity","vx":0,"vy":0,"vz":0,"velocity_valid":false,"altitude":-1,'
        b'"time_of_validity":1000000,"time_of_transmission":1100000}'
    )
    (s,) = dec.decode(line, 50.0)
    assert not s.valid and np.all(np.isnan(s.velocity)) and math.isnan(s.altitude)


# -- RTI -----------------------------------------------------------------------------------


def test_rti_decodes_mm_per_s_sentinel_and_checksum():
    dec = RtiDecoder()
    (s,) = dec.decode(sentence("PRTI01,380250,8,1464,-1205,-24,-347,7938,,,,,0004").strip(), 10.0)
    assert np.allclose(s.velocity, [-1.205, -0.024, -0.347]) and s.altitude == 7.938
    assert s.stamp == pytest.approx(10.0)  # the first message sets the offset
    (lost,) = dec.decode(sentence("PRTI01,380270,9,1464,-99999,-99999,-99999,,,,,,0004"), 10.2)
    assert not lost.valid and np.all(np.isnan(lost.velocity))
    (earth,) = dec.decode(sentence("PRTI02,380290,10,1464,100,200,-5,4000,,,,,0004"), 10.4)
    assert isinstance(earth, RtiEarthVelocity)
    assert np.allclose(earth.velocity_enu, [0.1, 0.2, -0.005])
    for bad in (
        b"$PRTI01,380250,8,1464,-1205,-24,-347,7938,,,,,0004*00",  # checksum
        sentence("PRTI01,380250,8").strip(),  # too few fields
        sentence("PRTI01,38x250,8,1464,1,2,3,4,,,,,0004").strip(),  # not a number
        b"PRTI01,1,2",  # no '$'
    ):
        with pytest.raises(GarbledPacket):
            dec.decode(bad, 11.0)
    assert dec.decode(sentence("PRTI30,1,2"), 11.0) == []
    # The DVL restarts (its time runs back): the offset is learnt afresh, not kept.
    (s,) = dec.decode(sentence("PRTI01,500,11,1464,1,2,3,4000,,,,,0004"), 20.0)
    assert dec.clock.restarts == 1 and s.stamp == pytest.approx(20.0)


def test_rti_over_tcp_garbles_and_outage():
    sent = dvl_samples(200)
    emu = RtiEmulator(sent, rate_hz=100).start()
    sink = Sink()
    drv = RtiDriver(sink, address=emu.address, **FAST).start()
    try:
        wait(lambda: len(sink.of(DvlSample)) >= 10)
        emu.garble(2)
        wait(lambda: drv.health().garbled >= 2)
        check_outage(drv, emu, lambda: len(sink.of(DvlSample)))
    finally:
        drv.stop()
        emu.close()
    assert match(sink.of(DvlSample), sent, 6e-4) > 10  # the sentence's mm/s resolution
    assert drv.health().garbled == 2


def test_rti_over_a_pty(tmp_path):
    sent = dvl_samples(300)
    emu = RtiEmulator(sent, rate_hz=100, pty_link=tmp_path / "rti").start()
    sink = Sink()
    drv = RtiDriver(sink, port=str(tmp_path / "rti"), baud=115200, **FAST).start()
    try:
        wait(lambda: len(sink.of(DvlSample)) >= 10)
        check_outage(drv, emu, lambda: len(sink.of(DvlSample)))
    finally:
        drv.stop()
        emu.close()
    assert match(sink.of(DvlSample), sent, 6e-4) > 10


# -- VN-100 --------------------------------------------------------------------------------


def test_ned_frd_conversions():
    # Facing north in NED is facing +y (yaw +90 deg) in ENU; facing east is yaw 0.
    q = ned_euler_to_enu_quat(0.0, 0.0, 0.0)
    assert np.allclose(Rotation.from_quat(q).as_euler("xyz"), [0, 0, math.pi / 2])
    q = ned_euler_to_enu_quat(0.0, 0.0, math.pi / 2)
    assert np.allclose(Rotation.from_quat(q).apply([1, 0, 0]), [1, 0, 0], atol=1e-12)
    # Nose up (positive aerospace pitch) is nose up in ENU too: body x gets +z.
    q = ned_euler_to_enu_quat(0.0, 0.3, math.pi / 2)
    assert Rotation.from_quat(q).apply([1, 0, 0])[2] == pytest.approx(math.sin(0.3))
    # Right wing down (positive aerospace roll): the body's left (+y FLU) points up.
    q = ned_euler_to_enu_quat(0.2, 0.0, 0.0)
    assert Rotation.from_quat(q).apply([0, 1, 0])[2] == pytest.approx(math.sin(0.2))
    assert np.allclose(
        np.abs(ned_quat_to_enu([0, 0, 0, 1.0])), np.abs(ned_euler_to_enu_quat(0, 0, 0))
    )


def test_vn100_ascii_at_rest_gives_g_up_in_flu():
    dec = Vn100Decoder(latency_s=0.01)
    line = sentence(
        "VNYMR,+090.000,+000.000,+000.000,+0.2,+0.0,+0.4,+00.000,+00.000,-09.807,"
        "+0.010000,+0.020000,+0.030000"
    ).strip()
    (s,) = dec.decode(line, 5.0)
    assert np.allclose(s.linear_acceleration, [0, 0, 9.807])  # FRD -9.8 on z: g up in FLU
    assert np.allclose(s.angular_velocity, [0.01, -0.02, -0.03])
    assert np.allclose(Rotation.from_quat(s.orientation).apply([1, 0, 0]), [1, 0, 0], atol=1e-9)
    assert s.stamp == pytest.approx(4.99)
    with pytest.raises(GarbledPacket):
        dec.decode(line[:-2] + b"00", 5.0)
    frames = Vn100Framer().feed(b"junk" + line + b"\r\n" + b"\xfa\x02\x00")
    assert frames[0] == b"\xff" and frames[1] == line  # junk is one garble, the line kept


@pytest.mark.parametrize("output", ["ymr", "qmr", "binary"])
def test_vn100_over_a_pty(tmp_path, output):
    sent = imu_samples(400)
    emu = Vn100Emulator(sent, tmp_path / "vn100", output=output, rate_hz=100).start()
    sink = Sink()
    drv = Vn100Driver(str(tmp_path / "vn100"), sink, **FAST).start()
    try:
        wait(lambda: len(sink.items) >= 20)
        emu.garble(2)
        wait(lambda: drv.health().garbled >= 2)
        if output == "binary":
            check_outage(drv, emu, lambda: len(sink.items))
    finally:
        drv.stop()
        emu.close()
    got = sink.of(ImuSample)
    # The emulator's resolution: 3 decimals for forces, 6 for rates, 3 for ASCII angles.
    by_rate = {round(s.angular_velocity[2], 3): s for s in sent}
    for r in got:
        s = by_rate[round(float(r.angular_velocity[2]), 3)]
        assert np.allclose(r.angular_velocity, s.angular_velocity, atol=1e-5)
        assert np.allclose(r.linear_acceleration, s.linear_acceleration, atol=1e-3)
        angle = (
            Rotation.from_quat(r.orientation).inv() * Rotation.from_quat(s.orientation)
        ).magnitude()
        assert angle < 1e-4
    assert len(got) >= 20
    if output == "binary":
        # TimeStartup keeps the 10 ms spacing on the host clock (see the A50 test).
        steps = np.diff([g.stamp for g in got[:10]])
        assert np.all(steps <= 0.01 + 1e-6) and np.median(steps) == pytest.approx(0.01, abs=1e-4)


# -- MAVLink -------------------------------------------------------------------------------


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_mavlink_depth_and_attitude_garbles_and_silence():
    rig = default_rig()
    port = free_udp_port()
    items: list[object] = []
    for i in range(300):
        depth = 1.0 + 0.01 * i
        items.append(DepthSample(0.02 * i, depth, float(rig.pressure.pressure_from_depth(depth))))
        q = Rotation.from_euler("xyz", [0.05, 0.1, 1.0]).as_quat()
        items.append(ImuSample(0.02 * i + 0.01, np.array([0.01, 0.02, -0.03]), np.zeros(3), q))
    sink = Sink()
    drv = MavlinkDriver(f"udpin:127.0.0.1:{port}", sink, rig.pressure, True, **FAST).start()
    time.sleep(0.3)  # the driver binds the port before the autopilot sends
    emu = AutopilotEmulator(items, port, rate_hz=200).start()
    try:
        wait(lambda: len(sink.of(DepthSample)) >= 10)
        emu.garble(3)
        wait(lambda: drv.health().garbled >= 3)
        check_outage(drv, emu, lambda: len(sink.items))
    finally:
        drv.stop()
        emu.close()
    depths = sink.of(DepthSample)
    for d in depths:
        assert d.depth == pytest.approx(float(rig.pressure.depth_from_pressure(d.pressure)))
        assert round(d.depth, 2) == pytest.approx(d.depth, abs=1e-4)  # float32 hPa on the wire
    imu = sink.of(ImuSample)
    assert imu
    want = Rotation.from_euler("xyz", [0.05, 0.1, 1.0])
    for s in imu:
        assert (Rotation.from_quat(s.orientation).inv() * want).magnitude() < 1e-5
        assert np.allclose(s.angular_velocity, [0.01, 0.02, -0.03], atol=1e-6)
        # No specific force in ATTITUDE: g up, rotated into the body.
        assert np.allclose(want.apply(s.linear_acceleration), [0, 0, 9.80665], atol=1e-4)
    assert drv.health().garbled == 3


# -- rig device keys -----------------------------------------------------------------------


def _rig_with(section: tuple[str, ...], device: dict | None):
    data = tomllib.loads(DEFAULT_RIG.read_text())
    table = data
    for key in section:
        table = table[key]
    if device is None:
        table.pop("device", None)
    else:
        table["device"] = device
    return rig_from_dict(data, "test.toml")


def test_default_rig_builds_its_navigation_drivers():
    drivers = nav_drivers(default_rig(), lambda item: None)
    assert [type(d) for d in drivers] == [RtiDriver, Vn100Driver, MavlinkDriver]
    assert drivers[1].decoder.latency_s == pytest.approx(0.005)
    assert default_rig().horizontal.device.address == "auto"
    # One autopilot link for depth and the fallback IMU when they share the url.
    rig = _rig_with(("imu",), {"kind": "mavlink", "url": "udpin:0.0.0.0:14550"})
    (dvl, mav) = nav_drivers(rig, lambda item: None)
    assert isinstance(dvl, RtiDriver) and isinstance(mav, MavlinkDriver)
    assert mav.decoder.attitude and mav.decoder.pressure is rig.pressure


@pytest.mark.parametrize(
    ("section", "device", "message"),
    [
        (("dvl",), {"kind": "dvl9000"}, r"dvl\.device\.kind: 'dvl9000' is not a dvl driver; use one of \['a50', 'rti'\]"),
        (("dvl",), {"kind": "a50"}, r"dvl\.device\.address: missing"),
        (("dvl",), {"kind": "a50", "address": "10.0.0.2:99999"}, r"dvl\.device\.address: port 99999"),
        (("dvl",), {"kind": "a50", "address": "x", "baud": 9600}, r"dvl\.device\.baud: not used by kind 'a50'; remove it"),
        (("dvl",), {"kind": "rti"}, r"dvl\.device\.port: give exactly one of port"),
        (("dvl",), {"kind": "rti", "address": "bridge"}, r"dvl\.device\.address: 'bridge' has no port"),
        (("imu",), {"kind": "vn100"}, r"imu\.device\.port: missing"),
        (("imu",), {"kind": "vn100", "port": "/dev/x", "baud": 1234}, r"imu\.device\.baud: 1234 is not a serial rate"),
        (("imu",), {"kind": "vn100", "port": "/dev/x", "latency_s": 5.0}, r"imu\.device\.latency_s: must be <= 1"),
        (("imu",), {"kind": "vn100", "port": "/dev/x", "colour": 1}, r"imu\.device\.colour: unknown key"),
        (("pressure",), {"kind": "vn100"}, r"pressure\.device\.kind: 'vn100' is not a pressure driver"),
        (("pressure",), {"kind": "mavlink", "url": "14550"}, r"pressure\.device\.url: '14550' is not a pymavlink connection"),
        (("sonar", "horizontal"), {"kind": "oculus", "address": "sonar"}, r"sonar\.horizontal\.device\.address: 'sonar' is not an IP"),
        (("sonar", "horizontal"), {"kind": "oculus", "address": "10.0.0.3:0"}, r"sonar\.horizontal\.device\.address: '10\.0\.0\.3:0' is not an IP"),
        (("dvl",), "a50", r"dvl\.device: expected a table"),
    ],
)  # fmt: skip
def test_rig_device_keys_are_validated_by_name(section, device, message):
    with pytest.raises(RigError, match=r"rig file test\.toml: " + message):
        _rig_with(section, device)


def test_a_sonar_on_another_port_is_ip_colon_port():
    rig = _rig_with(("sonar", "horizontal"), {"kind": "oculus", "address": "127.0.0.1:40000"})
    assert rig.horizontal.device.address == "127.0.0.1:40000"


def test_rig_without_devices_and_the_rig_command(capsys):
    rig = _rig_with(("dvl",), None)
    assert rig.dvl.device is None and len(nav_drivers(rig, lambda item: None)) == 2
    rig = _rig_with(("dvl",), {"kind": "a50", "address": "192.168.194.95"})
    (a50, *_) = nav_drivers(rig, lambda item: None)
    assert isinstance(a50, A50Driver) and (a50.host, a50.port) == ("192.168.194.95", 16171)
    assert run(argparse.Namespace(rig=None)) == 0
    out = capsys.readouterr().out
    assert "device: rti on /dev/ttyUSB1 at 115200 baud" in out
    assert "device: mavlink over udpin:0.0.0.0:14550" in out
    assert "device: oculus found by its part number" in out
    data = tomllib.loads(DEFAULT_RIG.read_text())
    for key in ("dvl", "imu", "pressure"):
        data[key].pop("device")
    with pytest.raises(DeviceError, match=r"add \[dvl\.device\]"):
        nav_drivers(rig_from_dict(data), lambda item: None)


def test_decoders_take_any_bytes_without_other_errors():
    """Random and mutated frames either decode or are GarbledPacket: nothing else escapes
    (which the driver base would have to treat as a decoder failure and reconnect)."""
    rng = np.random.default_rng(7)
    good = [
        b'{"type":"velocity","vx":1e999,"vy":0,"vz":0,"velocity_valid":true,"altitude":1,'
        b'"time_of_validity":1,"time_of_transmission":2}',
        b'{"type":"position_local","ts":NaN,"x":1,"y":2,"z":3,"std":1,"roll":0,"pitch":0,'
        b'"yaw":0,"status":1' + b"9" * 400 + b"}",
        sentence("PRTI01,380250,8,1464,-1205,-24,-347,7938,,,,,0004").strip(),
        sentence("PRTI01,1,8,1464," + "9" * 400 + ",1,1,1,,,,,0").strip(),
        Vn100Emulator(imu_samples(1), "/dev/null").encode(imu_samples(1)[0]).strip(),
    ]
    a50, rti, vn = A50Decoder(with_extras=True), RtiDecoder(), Vn100Decoder()
    for _ in range(400):
        base = bytearray(good[rng.integers(len(good))])
        for _ in range(rng.integers(0, 4)):
            base[rng.integers(len(base))] = rng.integers(256)
        noise = bytes(rng.integers(0, 256, rng.integers(1, 60), dtype=np.uint8))
        frames = [bytes(base), noise, b"\xfa\x01" + noise, b"$VNQMR," + noise, b""]
        for frame in frames:
            for decode in (a50.decode, rti.decode, vn.decode):
                try:
                    decode(frame, 100.0)
                except GarbledPacket:
                    pass
            Vn100Framer().feed(frame)


def test_a_missing_device_is_reported_not_raised(tmp_path):
    sink = Sink()
    # The A50 speaks TCP: a port held bound without listening refuses every connection,
    # and no other test's server can take it meanwhile (a port only found free could be,
    # by another xdist worker: then this driver connected and never said "cannot connect").
    held = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    held.bind(("127.0.0.1", 0))
    drivers = [
        Vn100Driver(str(tmp_path / "no_such_port"), sink, **FAST),
        A50Driver(f"127.0.0.1:{held.getsockname()[1]}", sink, **FAST),
    ]
    for d in drivers:
        d.start()
    try:
        for d in drivers:
            wait(lambda d=d: "cannot connect" in d.health().reason)
            assert d._thread.is_alive() and d.health().messages == 0
    finally:
        for d in drivers:
            d.stop()
        held.close()
