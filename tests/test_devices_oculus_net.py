"""Oculus heads over the network: fire and status messages, ping encoding, the TCP stream
parser, discovery, the driver against the loopback emulator (pings in order, garbage,
reconnects), ROS messages and two heads paired by time. Only 127.0.0.1, free ports."""

from __future__ import annotations

import math
import socket
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mapper.devices.driver import DEGRADED, OK, Backoff
from mapper.devices.oculus_driver import OculusDriver
from mapper.devices.oculus_emulator import OculusEmulator, capture_messages
from mapper.devices.oculus_encode import encode_simple_ping
from mapper.devices.oculus_fire import FireConfig, decode_fire, encode_fire
from mapper.devices.oculus_protocol import OculusError, decode_simple_ping, read_pings
from mapper.devices.oculus_status import OculusStatus, decode_status, discover, encode_status
from mapper.devices.oculus_stream import StreamParser
from mapper.sonar import PolarImage

DATA = Path(__file__).parent / "data" / "oculus"
THREE = DATA / "three_pings_8bit.raw"


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(cond, timeout: float = 5.0) -> None:
    t0 = time.monotonic()
    while not cond():
        assert time.monotonic() - t0 < timeout, "timed out"
        time.sleep(0.01)


def uneven_bearings(n: int) -> np.ndarray:
    """Device bearings (0.01 deg) from -6500 to 6500, steps that are not all equal."""
    x = np.linspace(-1.0, 1.0, n)
    return np.rint(6500 * np.sin(x * math.pi / 2) * (0.8 + 0.2 * x * x)).astype(np.int16)


def sim_images(n: int, n_r: int = 40, n_b: int = 32, res: float = 0.05) -> list[PolarImage]:
    rng = np.random.default_rng(5)
    theta = -uneven_bearings(n_b)[::-1] * math.pi / 18000  # REP 103, increasing
    return [
        PolarImage(
            rng.integers(0, 256, (n_r, n_b), dtype=np.uint8),
            res * (1 + np.arange(n_r)),
            theta.copy(),
            0.0,
            math.radians(20),
        )  # fmt: skip
        for _ in range(n)
    ]


# -- messages ------------------------------------------------------------------------------
def test_the_captures_split_in_any_chunks_decode_to_the_documented_values():
    data = THREE.read_bytes()
    assert len(data) == 546_048
    rng = np.random.default_rng(0)
    parser, pings, pos = StreamParser(), [], 0
    while pos < len(data):  # TCP reads of any size, as small as one byte
        n = int(rng.integers(1, 40_000))
        pings += [m.ping for m in parser.feed(data[pos : pos + n])]
        pos += n
    assert [p.ping_id for p in pings] == [415_323, 415_324, 415_325]
    assert parser.garbage_bytes == 0 and parser.resyncs == 0 and parser.pending == 0
    for p in pings:
        assert (p.header.msg_id, p.header.msg_version, p.header.payload_size) == (0x23, 0, 182_000)
        assert (p.fire.master_mode, p.fire.flags, p.fire.range_m, p.fire.gain_percent) == (
            2, 0x19, 2.0, 50.0)  # fmt: skip
        assert p.frequency_hz == pytest.approx(2_098_880.6, abs=0.05)
        assert p.speed_of_sound_used == pytest.approx(1490.66, abs=0.005)
        assert (p.n_ranges, p.n_beams, p.image_offset, p.image_size) == (703, 256, 2048, 179_968)
        assert p.row_gain_bytes is None and p.range_resolution_m == 0.0028421889710794315
        b = p.bearings_centideg
        assert (b[0], b[-1]) == (-3000, 3000) and len(np.unique(np.diff(b))) > 1


@pytest.mark.parametrize("version", [1, 2])
def test_fire_messages_round_trip_and_match_the_ping_echo(version):
    cfg = FireConfig(mode=2, ping_rate_hz=15, range_m=7.5, gain_percent=35.0, gamma_byte=150,
                     speed_of_sound_mps=1480.0, salinity_ppt=35.0, sixteen_bit=True,
                     send_gains=True, gain_assist=True, version=version, ext_flags=9)  # fmt: skip
    msg = encode_fire(cfg, src_device=0, dst_device=7)
    assert len(msg) == {1: 53, 2: 89}[version]
    f = decode_fire(msg)
    assert f == cfg.echo()
    assert (
        f.ping_rate == 1 and f.flags == 0b1011111 and f.ext_flags == (9 if version == 2 else None)
    )
    # A ping answering it echoes the same settings where the decoder reads them.
    ping = encode_simple_ping(np.zeros((3, 4), np.uint8), uneven_bearings(4), 0.01, f,
                              version=version)  # fmt: skip
    assert decode_simple_ping(ping).fire == f


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"mode": 3}, "fire.mode: must be 1"),
        ({"ping_rate_hz": 12}, "fire.ping_rate_hz: 12 Hz is not a rate"),
        ({"range_m": 0.0}, r"fire.range_m: 0.0 is outside \[0.1, 120.0\]"),
        ({"gain_percent": math.nan}, "fire.gain_percent: must be a finite number"),
        ({"speed_of_sound_mps": 340.0}, "fire.speed_of_sound_mps: 340.0 m/s is not water"),
        ({"gamma_byte": 256}, "fire.gamma_byte: must be an int in 0..255"),
        ({"version": 3}, "fire.version: must be 1 or 2"),
    ],
)
def test_fire_settings_errors_name_the_field(kw, match):
    with pytest.raises(OculusError, match=match):
        FireConfig(**kw)


def test_fire_range_is_checked_against_the_head():
    FireConfig(range_m=100.0).check_for(1032)
    with pytest.raises(OculusError, match="fire.range_m: 50.0 m is beyond part 1042's 40.0 m"):
        FireConfig(range_m=50.0).check_for(1042)
    FireConfig(range_m=100.0).check_for(9999)  # unknown heads are not checked


@pytest.mark.parametrize("version", [1, 2])
@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.uint32])
@pytest.mark.parametrize("gains", [False, True])
def test_encoded_pings_decode_to_the_same_image(version, dtype, gains):
    rng = np.random.default_rng(3)
    img = rng.integers(0, np.iinfo(dtype).max, (7, 9), dtype=dtype)
    bear = uneven_bearings(9)
    g = np.arange(7, dtype=np.float32) + 0.5 if gains else None
    fire = FireConfig(version=version).echo()
    msg = encode_simple_ping(img, bear, 0.02, fire, ping_id=42, version=version,
                             start_time=12.25 if version == 2 else 9, row_gains=g)  # fmt: skip
    p = decode_simple_ping(msg)
    assert p.image.dtype == dtype and p.ping_id == 42
    np.testing.assert_array_equal(p.image, img)
    np.testing.assert_array_equal(p.bearings_centideg, bear)
    assert p.ping_start_time == (12.25 if version == 2 else 9.0)
    if gains:
        np.testing.assert_array_equal(p.row_gain_bytes.copy().view("<f4").ravel(), g)
    else:
        assert p.row_gain_bytes is None


def test_the_stream_parser_resynchronises_and_counts_garbage():
    one, two = capture_messages(THREE)[:2]
    fake = b"\x53\x4f" + b"\x00" * 4 + b"\x23\x00\x00\x00" + (5000).to_bytes(4, "little") + b"zz"
    stream = b"\xaa" * 7 + one + b"junk" + fake + b"\x01" * 300 + two + b"\x53"
    p = StreamParser()
    msgs = []
    for k in range(0, len(stream), 1000):
        msgs += p.feed(stream[k : k + 1000])
    assert [m.ping.ping_id for m in msgs] == [415_323, 415_324]
    assert p.resyncs == 2  # before the first ping, and the run between the two
    assert p.garbage_bytes == 7 + 4 + len(fake) + 300
    assert p.bad_messages == 1  # the false header
    assert p.pending == 1  # a trailing 0x53 might begin an id


def test_nothing_a_device_sends_crashes_the_parser():
    rng = np.random.default_rng(11)
    one = capture_messages(THREE)[0]
    p = StreamParser()
    for _ in range(200):
        chunk = bytearray(rng.integers(0, 256, int(rng.integers(1, 3000)), dtype=np.uint8))
        if rng.random() < 0.3:  # ids and cut or bit-flipped pings among the noise
            cut = bytearray(one[: int(rng.integers(1, len(one)))])
            cut[int(rng.integers(0, len(cut)))] ^= 0xFF
            chunk += cut
        p.feed(bytes(chunk))
    got = p.feed(b"\x00" * 3 + one)  # and it still finds a good ping after it all
    assert got and got[-1].ping.ping_id == 415_323 and p.garbage_bytes > 0


def test_status_round_trips_and_names_the_model():
    s = OculusStatus(0x1234, 0, 1042, 1, "192.168.2.4", "255.255.255.0", "02:00:aa:bb:cc:dd")
    msg = encode_status(s)
    assert len(msg) == 142 and int.from_bytes(msg[22:24], "little") == 1042
    assert decode_status(msg) == s and s.model == "M1200d"
    assert OculusStatus(1, 0, 1040, 0, "0.0.0.0", "0.0.0.0", "00:00:00:00:00:00").model == (
        "unknown part 1040"
    )
    with pytest.raises(OculusError, match="payload_size at byte 10"):
        decode_status(msg[:100])


# -- live, on loopback ---------------------------------------------------------------------
def test_discovery_finds_two_emulated_heads_with_their_part_numbers():
    sp = free_udp_port()
    cap = capture_messages(THREE)
    with (
        OculusEmulator(1032, 11, capture=cap, status_port=sp),
        OculusEmulator(1042, 12, capture=cap, status_port=sp),
    ):
        heads = discover(3.0, sp, "127.0.0.1", count=2)
        assert sorted((h.status.device_id, h.status.model) for h in heads) == [
            (11, "M750d"), (12, "M1200d")]  # fmt: skip
        assert all(h.sender == "127.0.0.1" for h in heads)
        only = discover(3.0, sp, "127.0.0.1", part_number=1042)
        assert [h.status.device_id for h in only] == [12]
    assert discover(0.2, sp, "127.0.0.1") == []  # bounded: nobody broadcasts any more


def _driver(emu: OculusEmulator, got: list, **kw) -> OculusDriver:
    return OculusDriver("head", got.append, address="127.0.0.1", port=emu.port,
                        part_number=emu.part_number, backoff=Backoff(0.05, 0.2),
                        silence_s=0.5, **kw).start()  # fmt: skip


def test_a_driver_gets_the_captured_pings_in_order_with_their_images():
    cap = capture_messages(THREE)
    ref = read_pings(THREE)
    got: list = []
    with OculusEmulator(1042, 3, capture=cap, status_port=free_udp_port(), rate_hz=20) as emu:
        d = _driver(emu, got, fire=FireConfig(mode=2, range_m=2.0, version=1), latency_s=0.01)
        try:
            wait_for(lambda: len(got) >= 6)
        finally:
            d.stop()
    assert [g.ping.ping_id for g in got[:6]] == [415_323, 415_324, 415_325] * 2
    assert emu.fires and emu.fires[0] == FireConfig(mode=2, range_m=2.0, version=1).echo()
    for g, r in zip(got, ref * 2, strict=False):
        np.testing.assert_array_equal(g.image.intensities, r.image[:, ::-1])
        assert g.stamp == pytest.approx(g.host_receive_s - 0.01)  # v0: no clock of its own
        assert g.part_number == 1042
    assert d.health().garbled == 0


@pytest.mark.parametrize("sixteen_bit, gains", [(False, False), (True, True)])
def test_a_driver_gets_simulated_version_2_pings_stamped_on_the_host_clock(sixteen_bit, gains):
    images = sim_images(4)
    got: list = []
    fire = FireConfig(sixteen_bit=sixteen_bit, send_gains=gains, range_m=2.0)
    with OculusEmulator(1032, 4, images=images, status_port=free_udp_port(), rate_hz=25) as emu:
        d = _driver(emu, got, fire=fire, vertical_aperture_rad=math.radians(20))
        try:
            wait_for(lambda: len(got) >= 8)
        finally:
            d.stop()
    assert [g.ping.ping_id for g in got[:8]] == list(range(8))
    for k, g in enumerate(got[:8]):
        im = images[k % 4]
        assert g.ping.header.msg_version == 2
        assert (g.ping.row_gain_bytes is not None) == gains
        want = im.intensities.astype(np.float32) * 257 if sixteen_bit else im.intensities
        np.testing.assert_array_equal(g.image.intensities, want)
        np.testing.assert_allclose(g.image.bearings, im.bearings, atol=1e-12)
        np.testing.assert_allclose(g.image.ranges, im.ranges)
        # The head's clock is 1000 s behind; ClockOffset puts the stamp back on ours.
        assert abs(g.ping.ping_start_time + 1000.0 - g.host_receive_s) < 0.5
        assert -0.5 < g.host_receive_s - g.stamp < 0.5


def test_garbage_between_pings_is_counted_and_skipped():
    got: list = []
    with OculusEmulator(1032, 5, images=sim_images(2), status_port=free_udp_port(),
                        rate_hz=25) as emu:  # fmt: skip
        d = _driver(emu, got)
        try:
            wait_for(lambda: len(got) >= 2)
            emu.inject_garbage(b"\xaa" * 333)
            wait_for(lambda: len(got) >= 5)
            emu.inject_garbage(b"\x53\x4f" + bytes(40))  # a false id, then zeros
            wait_for(lambda: len(got) >= 8)
        finally:
            d.stop()
    ids = [g.ping.ping_id for g in got]
    assert ids == list(range(len(ids)))  # no ping lost to the garbage
    h = d.health()
    assert h.garbled == 2 and h.messages == len(got)


def test_a_killed_head_degrades_the_driver_which_reconnects_when_it_returns():
    got: list = []
    with OculusEmulator(1042, 6, images=sim_images(2), status_port=free_udp_port(),
                        rate_hz=25) as emu:  # fmt: skip
        d = _driver(emu, got)
        try:
            wait_for(lambda: len(got) >= 3)
            emu.kill()
            wait_for(lambda: d.health().state == DEGRADED)
            assert "link lost" in d.health().reason or "connect" in d.health().reason
            n = len(got)
            emu.restart()
            wait_for(lambda: len(got) >= n + 3 and d.health().state == OK)
            assert d.health().reconnects >= 1
        finally:
            d.stop()
    ids = [g.ping.ping_id for g in got]
    assert ids == sorted(ids) and len(set(ids)) == len(ids)  # the head resumes, in order


def test_a_driver_finds_its_head_by_part_number():
    sp = free_udp_port()
    got: list = []
    with OculusEmulator(1032, 21, images=sim_images(1), status_port=sp, rate_hz=25), \
            OculusEmulator(1042, 22, images=sim_images(1), status_port=sp, rate_hz=25) as want:  # fmt: skip
        d = OculusDriver("v", got.append, part_number=1042, port=want.port, status_port=sp,
                         discovery_timeout_s=3.0).start()  # fmt: skip
        try:
            wait_for(lambda: len(got) >= 2)
        finally:
            d.stop()
    assert d.address == "127.0.0.1" and want.sent >= 2 and got[0].part_number == 1042


def _fields(msg) -> dict:
    """A message as nested plain values, arrays as lists, for equality."""
    out = {}
    for k in msg.__dataclass_fields__:
        v = getattr(msg, k)
        if hasattr(v, "__dataclass_fields__"):
            out[k] = _fields(v)
        elif isinstance(v, np.ndarray):
            out[k] = (str(v.dtype), v.tolist())
        else:
            out[k] = v
    return out


def test_a_replayed_capture_becomes_the_ros_message_a_recording_of_it_holds(tmp_path):
    from rosbags.rosbag1 import Reader

    from mapper.devices.oculus_ros import ping_message
    from mapper.logs import DiveLog, schema
    from mapper.logs.writer import DiveLogWriter
    from mapper.rig import default_rig

    rig = default_rig()
    hs = rig.horizontal
    got: list = []
    with OculusEmulator(1042, 9, capture=capture_messages(THREE), status_port=free_udp_port(),
                        rate_hz=20) as emu:  # fmt: skip
        d = _driver(emu, got, fire=FireConfig(mode=2, range_m=2.0),
                    bearing_sign=hs.bearing_sign, vertical_aperture_rad=hs.vertical_aperture_rad)  # fmt: skip
        try:
            wait_for(lambda: len(got) >= 3)
        finally:
            d.stop()
    got = got[:3]
    sent = [ping_message(g, "horizontal") for g in got]
    path = tmp_path / "live.bag"
    with DiveLogWriter(path, rig) as w:
        for g, m in zip(got, sent, strict=True):
            w.write_ping_message(m, "horizontal")
            w.write_ping_message(ping_message(g, "vertical"), "vertical")  # a log has both
    ts = schema.typestore()
    with Reader(path) as r:
        back = [ts.deserialize_ros1(raw, c.msgtype) for c, _, raw in r.messages()
                if c.topic == hs.topic]  # fmt: skip
    assert [_fields(b) for b in back] == [_fields(m) for m in sent]
    b = back[0]  # and it holds what the head sent
    assert (b.ping_id, b.part_number, b.num_ranges, b.num_beams) == (415_323, 1042, 703, 256)
    assert (b.fire_msg.mode, b.fire_msg.flags, b.fire_msg.range, b.fire_msg.gain) == (
        2, 0x19, 2.0, 50.0)  # fmt: skip
    assert b.range_resolution == 0.0028421889710794315 and b.header.frame_id == "horizontal_sonar"
    assert b.start_time == got[0].ping.ping_start_time
    with DiveLog.open(path, rig) as log:
        pairs = list(log.pairs())
    assert len(pairs) == 3
    for pair, g in zip(pairs, got, strict=True):
        h = pair.horizontal
        np.testing.assert_array_equal(h.intensities, g.image.intensities)
        np.testing.assert_array_equal(h.bearings, g.image.bearings)
        np.testing.assert_array_equal(h.ranges, g.image.ranges)
        assert h.stamp == pytest.approx(g.stamp, abs=1e-6)
        assert h.vertical_aperture == g.image.vertical_aperture


def _blank(stamp: float, shape=(4, 3)) -> PolarImage:
    return PolarImage(np.zeros(shape, np.uint8), 0.1 * (1 + np.arange(shape[0])),
                      np.linspace(-0.5, 0.5, shape[1]), stamp)  # fmt: skip


def test_online_pairing_gives_the_offline_pairs():
    from mapper.devices.ping_pairing import OnlinePairer
    from mapper.logs.reader import match_pairs

    rng = np.random.default_rng(2)
    th = np.arange(60) * 0.2 + rng.normal(0, 0.01, 60)
    tv = np.arange(60) * 0.2 + 0.04 + rng.normal(0, 0.03, 60)
    tv = np.delete(tv, [5, 6, 30])  # the vertical head missed three pings
    # Arrival: the vertical head's pings come 0.2 s later; TCP keeps each head's order.
    events = [(t + rng.uniform(0, 0.05), "horizontal", t) for t in th]
    events += [(t + 0.2 + rng.uniform(0, 0.05), "vertical", t) for t in tv]
    events.sort()
    p = OnlinePairer(0.1)
    pairs = [q for _, which, t in events for q in p.push(which, _blank(t))] + p.flush()
    want = [(th[i], tv[j]) for i, j in match_pairs(th, tv, 0.1)]
    assert [(q.horizontal.stamp, q.vertical.stamp) for q in pairs] == want
    assert p.paired == len(want) and sum(p.dropped.values()) == len(th) + len(tv) - 2 * len(want)
    with pytest.raises(Exception, match="slop_s: must be a finite number"):
        OnlinePairer(-1.0)


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.floats(0.0, 20.0), min_size=0, max_size=40),
    st.lists(st.floats(0.0, 20.0), min_size=0, max_size=40),
    st.floats(0.01, 1.0),
    st.randoms(use_true_random=False),
)
def test_online_pairing_decides_as_the_log_reader_on_any_streams(th, tv, slop, rnd):
    """Pings arrive within arrival_s of their stamps, each head's in order, with the host
    clock ticking in between: the pairs and the unpaired pings are the offline ones."""
    from mapper.devices.ping_pairing import OnlinePairer
    from mapper.logs.reader import match_pairs

    th, tv = sorted(set(th)), sorted(set(tv))
    arrival = 0.3
    events = []
    for which, ts in (("horizontal", th), ("vertical", tv)):
        last = -1.0
        for t in ts:  # TCP keeps each head's order
            last = max(last, t + rnd.uniform(0.0, arrival * 0.9))
            events.append((last, which, t))
    events.sort()
    p = OnlinePairer(slop, arrival_s=arrival)
    pairs = []
    arrived: dict[tuple[str, float], int] = {}  # ping -> event index
    decided, proposed = {}, {}  # (h stamp, v stamp) -> event index
    for k, (now, which, t) in enumerate(events):
        arrived[which, t] = k
        new = p.settle(now - 0.01) + p.push(which, _blank(t), now=now)
        pairs += new
        decided.update(((q.horizontal.stamp, q.vertical.stamp), k) for q in new)
        for q in p.tentative():
            key = (q.horizontal.stamp, q.vertical.stamp)
            assert key not in proposed and abs(key[0] - key[1]) <= slop
            proposed[key] = k
    pairs += p.flush()
    want = [(th[i], tv[j]) for i, j in match_pairs(np.array(th), np.array(tv), slop)]
    assert [(q.horizontal.stamp, q.vertical.stamp) for q in pairs] == want
    # a pair not decided on its later ping's arrival was proposed on it, before its decision
    for key in want:
        both = max(arrived["horizontal", key[0]], arrived["vertical", key[1]])
        if decided.get(key, len(events)) > both:
            assert proposed.get(key) == both, key
    assert p.late == {"horizontal": 0, "vertical": 0}
    lost = {(u.which, u.stamp) for u in p.take_unpaired()}
    paired = {("horizontal", a) for a, _ in want} | {("vertical", b) for _, b in want}
    everything = {("horizontal", t) for t in th} | {("vertical", t) for t in tv}
    assert lost == everything - paired


def test_a_silent_head_lets_the_other_heads_pings_go_and_the_watermark_move():
    from mapper.devices.ping_pairing import OnlinePairer

    p = OnlinePairer(0.5, arrival_s=0.3)
    # paired as soon as each stream is past the pair's own gap, not twice the slop
    assert p.push("horizontal", _blank(10.0), now=10.05) == []
    assert p.push("vertical", _blank(10.02), now=10.07) == []
    assert p.watermark() == 10.0
    (first,) = p.push("horizontal", _blank(10.2), now=10.25)
    assert (first.horizontal.stamp, first.vertical.stamp) == (10.0, 10.02)
    assert p.watermark() == 10.02  # no vertical ping older than the newest can come
    assert p.push("vertical", _blank(10.18), now=10.3) == [] and p.watermark() == 10.18
    (second,) = p.settle(10.55)  # the vertical stream is at 10.55 - 0.3 >= 10.2 + 0.02
    assert (second.horizontal.stamp, second.vertical.stamp) == (10.2, 10.18)
    # the vertical head goes silent: its position follows the host clock
    assert p.push("horizontal", _blank(10.4), now=10.45) == [] and p.take_unpaired() == []
    assert p.settle(11.3) == []  # 11.3 - 0.3 > 10.4 + 0.5: nothing can pair 10.4 any more
    (lost,) = p.take_unpaired()
    assert (lost.which, lost.stamp) == ("horizontal", 10.4)
    assert p.watermark() == pytest.approx(11.0)
    # a ping older than its stream's position may have lost its partner: never used
    assert p.push("vertical", _blank(10.41), now=11.4) == [] and p.late["vertical"] == 1


def test_two_heads_are_paired_by_time():
    from mapper.devices.ping_pairing import PairedHeads

    sp = free_udp_port()
    pairs: list = []
    with OculusEmulator(1032, 31, images=sim_images(2), status_port=sp, rate_hz=20,
                        device_clock_offset_s=-1000.0) as eh, \
            OculusEmulator(1042, 32, images=sim_images(2, n_r=30, n_b=20), status_port=sp,
                           rate_hz=20, device_clock_offset_s=500.0) as ev:  # fmt: skip
        heads = PairedHeads(pairs.append, slop_s=0.03,
                            horizontal={"address": "127.0.0.1", "port": eh.port, "part_number": 1032},
                            vertical={"address": "127.0.0.1", "port": ev.port, "part_number": 1042},
                            ).start()  # fmt: skip
        try:
            wait_for(lambda: len(pairs) >= 5)
        finally:
            heads.stop()
    assert all(h.state == OK for h in heads.health())
    for q in pairs:
        # Each head's own clock (1500 s apart) is put on the host's before pairing.
        assert abs(q.horizontal.stamp - q.vertical.stamp) <= 0.03
        assert q.vertical.shape == q.horizontal.shape == (40, 32)  # resized as the reader does
    stamps = [q.stamp for q in pairs]
    assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)
