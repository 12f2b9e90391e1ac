"""Display gain and gamma recorded in each logged ping, and read back."""

import numpy as np
import pytest
from rosbags.highlevel import AnyReader

from mapper.logs import schema
from mapper.logs.errors import LogArgumentError
from mapper.logs.reader import DiveLog
from mapper.logs.writer import DiveLogWriter, decode_display, encode_display
from mapper.rig import default_rig
from mapper.sonar import PolarImage, SonarPair


def _ping(sonar, stamp, rng, n_r=40, n_b=32):
    ranges = sonar.range_resolution_m * (1.0 + np.arange(n_r))
    half = sonar.horizontal_aperture_rad / 2
    img = rng.integers(0, 256, (n_r, n_b), dtype=np.uint8)
    return PolarImage(img, ranges, np.linspace(-half, half, n_b), stamp)


def _fire_fields(path, rig):
    """(gain, gamma) of every ping's fire message, per sonar topic, in bag order."""
    out = {rig.horizontal.topic: [], rig.vertical.topic: []}
    with AnyReader([path], default_typestore=schema.typestore()) as r:
        conns = [c for c in r.connections if c.topic in out]
        for conn, _, raw in r.messages(connections=conns):
            fire = r.deserialize(raw, conn.msgtype).fire_msg
            out[conn.topic].append((float(fire.gain), int(fire.gamma)))
    return out


def test_encoding_is_documented_and_inverts():
    assert encode_display(0.0, 0.5, 20.0) == (20.0, 127)  # the device default gamma byte
    assert encode_display(0.0, 1.0, 20.0) == (20.0, 254)  # the simulator's linear display
    assert encode_display(6.0, None, 20.0) == (26.0, 127)  # unknown gamma: device default
    for gain_db, gamma in ((-12.5, 0.3), (0.0, 1.0), (30.0, 0.75), (80.0, 1.004)):
        g, b = encode_display(gain_db, gamma, 20.0)
        back_db, back_gamma = decode_display(g, b, 20.0)
        assert back_db == pytest.approx(gain_db, abs=1e-12)
        assert abs(back_gamma - gamma) <= 0.5 / 254 + 1e-12
    with pytest.raises(LogArgumentError, match="gamma"):
        encode_display(0.0, 2.0, 20.0)
    with pytest.raises(LogArgumentError, match="gamma"):
        encode_display(0.0, float("nan"), 20.0)
    with pytest.raises(LogArgumentError, match="gain_db"):
        encode_display(-30.0, 1.0, 20.0)  # 20 % - 30 dB < 0 %


def test_gain_and_gamma_round_trip_through_a_log(tmp_path):
    rig = default_rig()
    rng = np.random.default_rng(0)
    path = tmp_path / "display.bag"
    settings = [(0.0, None), (6.0, 0.5), (-10.0, 1.0)]
    with DiveLogWriter(path, rig) as w:
        for k, (gain_db, gamma) in enumerate(settings):
            pair = SonarPair(
                _ping(rig.horizontal, k * 0.2, rng), _ping(rig.vertical, k * 0.2 + 0.01, rng)
            )
            w.write_pair(pair, gain_db=gain_db, gamma=gamma)
        with pytest.raises(LogArgumentError, match="gamma"):
            w.write_ping(pair.horizontal, "horizontal", gamma=3.0)
    fields = _fire_fields(path, rig)
    for topic, sonar in (
        (rig.horizontal.topic, rig.horizontal),
        (rig.vertical.topic, rig.vertical),
    ):
        got = [decode_display(g, b, sonar.gain_percent) for g, b in fields[topic]]
        assert [round(db, 9) for db, _ in got] == [0.0, 6.0, -10.0]
        assert [gm for _, gm in got] == [0.5, 0.5, 1.0]  # None logged the default byte 127
    # the reader still reads the pings
    with DiveLog.open(path, rig) as log:
        assert len(list(log.pairs())) == len(settings)


def test_simulated_dive_records_its_image_models_display(tmp_path):
    from mapper.sim.dive import simulate_dive
    from mapper.sim.record import write_dive
    from mapper.sim.sonar_model import ImageModel

    model = ImageModel(n_elevation_rays=8, display_gain_db=4.5, display_gamma=0.8)
    dive = simulate_dive("piling", image_model=model, duration_s=0.5)
    path = tmp_path / "sim.bag"
    write_dive(dive, path)
    rig = dive.rig
    fields = _fire_fields(path, rig)
    assert fields[rig.horizontal.topic] and fields[rig.vertical.topic]
    for topic, sonar in (
        (rig.horizontal.topic, rig.horizontal),
        (rig.vertical.topic, rig.vertical),
    ):
        for g, b in fields[topic]:
            gain_db, gamma = decode_display(g, b, sonar.gain_percent)
            assert gain_db == pytest.approx(4.5) and gamma == pytest.approx(0.8, abs=0.5 / 254)
    with DiveLog.open(path, rig) as log:
        scene = log.scene()
    assert scene["display"] == {"gain_db": 4.5, "gamma": 0.8}
