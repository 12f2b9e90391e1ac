"""Oculus SimplePingResult decoder on real captures (tests/data/oculus, BSD-3 licence beside
them), corrupt and truncated input, version 2 with row gains, and detection on real pings."""

import math
import struct
from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage

from mapper.devices import OculusError, decode_simple_ping, decode_stream, read_pings
from mapper.devices.oculus_protocol import iter_messages
from mapper.fusion import FusionConfig
from mapper.fusion.gates import detect
from mapper.rig import default_rig

DATA = Path(__file__).parent / "data" / "oculus"
ONE = DATA / "one_ping_8bit.raw"
THREE = DATA / "three_pings_8bit.raw"


@pytest.fixture(scope="module")
def one() -> bytes:
    return ONE.read_bytes()


def test_one_ping_decodes_to_the_documented_values(one):
    assert len(one) == 182_016
    (p,) = decode_stream(one)
    h = p.header
    assert (h.oculus_id, h.msg_id, h.msg_version, h.payload_size) == (0x4F53, 0x23, 0, 182_000)
    assert p.ping_id == 415_323
    f = p.fire
    assert (f.master_mode, f.flags, f.range_m, f.gain_percent) == (2, 0x19, 2.0, 50.0)
    assert p.frequency_hz == pytest.approx(2_098_880.6, abs=0.05)
    assert p.speed_of_sound_used == pytest.approx(1490.66, abs=0.005)
    assert (p.data_size, p.bytes_per_sample, p.n_ranges, p.n_beams) == (0, 1, 703, 256)
    assert (p.image_offset, p.image_size, p.message_size) == (2048, 179_968, 182_016)
    assert p.range_resolution_m == 0.0028421889710794315
    assert p.image.shape == (703, 256) and p.image.dtype == np.uint8
    assert p.row_gain_bytes is None  # 703 x 256 = image_size: no per-row gain bytes
    # The image is the last image_size bytes, rows of 256 samples (stride 256).
    np.testing.assert_array_equal(p.image.ravel(), np.frombuffer(one, np.uint8, 179_968, 2048))
    b = p.bearings_centideg
    assert b.dtype == np.int16 and b.size == 256 and (b[0], b[-1]) == (-3000, 3000)
    steps = np.diff(b)
    assert (steps > 0).all() and 22 <= steps.min() and steps.max() <= 26
    assert len(np.unique(steps)) > 1  # not evenly spaced: use the table


def test_three_pings_are_consecutive_and_the_first_matches(one):
    pings = read_pings(THREE)
    assert [p.ping_id for p in pings] == [415_323, 415_324, 415_325]
    assert [h.offset for h in iter_messages(THREE.read_bytes())] == [0, 182_016, 364_032]
    np.testing.assert_array_equal(pings[0].image, decode_simple_ping(one).image)
    assert not np.array_equal(pings[0].image, pings[1].image)  # a new ping, new speckle


def test_polar_image_follows_the_rig_sign_convention(one):
    p = decode_simple_ping(one)
    sign = default_rig().horizontal.bearing_sign
    assert sign == -1  # Oculus bearings positive to starboard; REP 103 positive to port
    im = p.to_polar_image(sign, stamp=12.5)
    assert im.shape == (703, 256) and im.intensities.dtype == np.uint8 and im.stamp == 12.5
    np.testing.assert_allclose(im.ranges, p.range_resolution_m * (1 + np.arange(703)))
    assert np.all(np.diff(im.bearings) > 0)
    # The beam at +30 deg to starboard on the wire is theta = -30 deg (REP 103), first column.
    assert im.bearings[0] == pytest.approx(-math.pi / 6) and im.bearings[-1] == pytest.approx(
        math.pi / 6
    )
    np.testing.assert_allclose(im.bearings, -p.bearings_centideg[::-1] * math.pi / 18000)
    np.testing.assert_array_equal(im.intensities, p.image[:, ::-1])
    assert im.vertical_aperture == pytest.approx(math.radians(12))  # mode 2


def _patched(data: bytes, offset: int, fmt: str, value) -> bytes:
    b = bytearray(data)
    struct.pack_into(fmt, b, offset, value)
    return bytes(b)


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda d: d[:10], "header at byte 0: the message is truncated"),
        (lambda d: d[:100], "payload at byte 16: the message is truncated"),
        (lambda d: d[:-1], "truncated"),
        (lambda d: _patched(d, 0, "<H", 0x1234), "oculus_id at byte 0"),
        (lambda d: _patched(d, 6, "<H", 0x22), "msg_id at byte 6"),
        (lambda d: _patched(d, 8, "<H", 7), "msg_version at byte 8"),
        (lambda d: _patched(d, 114, "<I", 179_967), "image_size at byte 114"),
        (lambda d: _patched(d, 110, "<I", 100), "image_offset at byte 110"),
        (lambda d: _patched(d, 118, "<I", 5), "message_size at byte 118"),
        (lambda d: _patched(d, 97, "<B", 9), "data_size at byte 97"),
        (lambda d: _patched(d, 98, "<d", -1.0), "res at byte 98"),
        (lambda d: _patched(d, 108, "<H", 0), "n_beams at byte 108"),
        (lambda d: _patched(d, 10, "<I", 60), "payload_size at byte 10"),
    ],
)
def test_corrupt_or_truncated_input_names_the_field(one, mutate, match):
    with pytest.raises(OculusError, match=match):
        decode_simple_ping(mutate(one))


def test_a_trailing_partial_message_in_a_stream_is_an_error(one):
    with pytest.raises(OculusError, match="at byte 182016"):
        decode_stream(one + one[:50])
    assert issubclass(OculusError, ValueError)


def _v2_message(n_r=5, n_b=4, gains=True, bps=2, version=2) -> tuple[bytes, np.ndarray]:
    """A synthetic version-2 SimplePingResult, laid out as the protocol notes say."""
    head, img_off = 202, 202 + 2 * n_b + 6  # a little padding after the bearing table
    rng = np.random.default_rng(1)
    img = rng.integers(0, 2 ** (8 * bps), (n_r, n_b)).astype(f"<u{bps}")
    rows = []
    for i in range(n_r):
        g = struct.pack("<f", 1.0 + i) if gains else b""
        rows.append(g + img[i].tobytes())
    pix = b"".join(rows)
    total = img_off + len(pix)
    m = bytearray(total)
    struct.pack_into("<HHHHHIH", m, 0, 0x4F53, 3, 0, 0x23, version, total - 16, 0)
    struct.pack_into("<BBBBBdddd", m, 16, 1, 0, 0, 127, 0x04, 10.0, 20.0, 0.0, 35.0)
    struct.pack_into("<I", m, 53, 0xABC)
    struct.pack_into("<II", m, 89, 77, 0)
    struct.pack_into("<dddddddd", m, 97, 1.2e6, 11.0, 0.5, 90.0, 1.5, -2.0, 1500.0, 3.25)
    struct.pack_into("<BdHH", m, 161, bps - 1, 0.01, n_r, n_b)
    struct.pack_into("<III", m, 190, img_off, len(pix), total)
    bear = np.linspace(-6500, 6500, n_b).astype("<i2")
    m[head : head + 2 * n_b] = bear.tobytes()
    m[img_off:] = pix
    return bytes(m), img


@pytest.mark.parametrize("gains", [True, False])
def test_version_2_with_16_bit_samples_and_row_gains(gains):
    data, img = _v2_message(gains=gains)
    p = decode_simple_ping(data)
    assert p.header.msg_version == 2 and p.ping_id == 77 and p.fire.ext_flags == 0xABC
    assert (p.heading_deg, p.pitch_deg, p.roll_deg) == (90.0, 1.5, -2.0)
    assert p.ping_start_time == 3.25 and p.speed_of_sound_used == 1500.0
    assert p.image.dtype == np.uint16
    np.testing.assert_array_equal(p.image, img)
    if gains:
        g = p.row_gain_bytes.copy().view("<f4").ravel()
        np.testing.assert_array_equal(g, 1.0 + np.arange(5))
    else:
        assert p.row_gain_bytes is None
    im = p.to_polar_image()
    assert im.intensities.dtype == np.float32 and im.vertical_aperture == pytest.approx(
        math.radians(20)
    )


def seabed_band(x: np.ndarray, window: int = 31) -> tuple[np.ndarray, np.ndarray]:
    """Per-beam [start, end) rows of the seabed band, found from the image alone: each beam
    is smoothed along range (``window`` bins, about 9 cm here), its brightest row is the
    band's centre, and the band is the run around it where the smoothed profile stays above
    the midpoint between the water column's level (median of the first quarter of the range)
    and that beam's peak, widened by half the window that smoothed its edges."""
    n_r, n_b = x.shape
    s = ndimage.uniform_filter1d(x.astype(np.float32), window, axis=0, mode="nearest")
    peak = s.argmax(axis=0)
    water = float(np.median(x[: n_r // 4]))
    low = s < (water + 0.5 * (s[peak, np.arange(n_b)] - water))[None, :]
    rows = np.arange(n_r)[:, None]
    before, after = low & (rows < peak), low & (rows > peak)
    start = np.where(before.any(0), n_r - np.argmax(before[::-1], axis=0), 0)
    end = np.where(after.any(0), np.argmax(after, axis=0), n_r)
    return np.maximum(start - window // 2, 0), np.minimum(end + window // 2, n_r)


def test_default_detection_finds_the_seabed_and_little_in_the_water():
    # Measured with the default gates (noise-referenced SNR): features (25.5 dB) find the
    # seabed band on 90-94 % of the beams with 3-6 % of them above it; the free-space
    # detections (8.5 dB, raised to the median quiet-tile noise tail) 90-94 % and 33-36 %
    # (the seabed's faint leading edge, before the band's half-brightness start, and
    # water-column speckle). The free-space gate errs low on purpose: a gate above an echo
    # lets carving erase the object, one below it only ends free space early; pooling the
    # quiet tiles' pixels gave 22-25 % here but lifted the gate over a buoy in simulated
    # images. The old absolute first-return gate put 35-37 % there, some within the first
    # 7 cm (near-field ring-down), which the 10 cm blanking keeps empty.
    for p in read_pings(THREE):
        x = p.image
        start, end = seabed_band(x)
        n_r = x.shape[0]
        assert 0.30 < np.median(start) / n_r < 0.45 and 0.55 < np.median(end) / n_r < 0.70
        rows = np.arange(n_r)[:, None]
        for first_return, in_water_max in ((False, 0.08), (True, 0.38)):
            det = detect(x, FusionConfig(), first_return=first_return, ranges=p.ranges_m)
            found = (det & (rows >= start) & (rows < end)).any(axis=0).mean()
            in_water = (det & (rows < start)).sum() / det.sum()
            assert found >= 0.88, (first_return, found)
            assert in_water <= in_water_max, (first_return, in_water)
        # ring-down: blanked by range, not hidden under a raised gate
        assert not detect(x, FusionConfig(), first_return=True, ranges=p.ranges_m)[:25].any()
