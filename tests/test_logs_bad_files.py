"""Damaged ROS 1 bags through ``mapper inspect``: one line on stderr naming the offset.

Each test writes a valid bag with the project's writer, damages bytes of one record, and
runs the CLI as a user would: exit code 2 and one ``mapper: error:`` line that names the
file and the offset, never a traceback and never a silent success.
"""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_logs import oculus_ping_msg, ping, raw_bag, small_rig

from mapper.cli import main
from mapper.logs import DiveLog, DiveLogWriter, LogError, bag1_layout, schema
from mapper.logs.bag1_layout import MAX_CHUNK_BYTES, check_layout
from mapper.logs.codec import ImageDecodeError, decode_image, encode_image, reversed_columns
from mapper.measurements import ImuSample
from mapper.sonar import SonarPair

BAD_LENGTHS = (0x7FFFFFFF, 0x80000000, 0xFFFFFFFF)


def write_log(path, chunk_compression=None) -> None:
    rig = small_rig()
    rng = np.random.default_rng(1)
    with DiveLogWriter(path, rig, chunk_compression=chunk_compression) as w:
        for k in range(3):
            w.write_pair(
                SonarPair(ping(rig.horizontal, k / 5, rng), ping(rig.vertical, k / 5, rng))
            )
        for k in range(10):
            w.write_imu(ImuSample(k / 20, np.full(3, 0.01), np.array([0, 0, 9.8])))


def records(data: bytes, start: int = 13, end: int | None = None) -> list[dict]:
    """Offset, op, header length and data length of each record from ``start``."""
    out, pos, end = [], start, len(data) if end is None else end
    while pos < end:
        (hl,) = struct.unpack_from("<I", data, pos)
        header = data[pos + 4 : pos + 4 + hl]
        (dl,) = struct.unpack_from("<I", data, pos + 4 + hl)
        op = header[header.find(b"op=") + 3]
        out.append({"pos": pos, "op": op, "hl": hl, "dl": dl, "header": header})
        pos += 8 + hl + dl
    return out


def inspect(capsys, path, *extra) -> tuple[int, str, str]:
    code = main(["inspect", str(path), *extra])
    out, err = capsys.readouterr()
    return code, out, err


def assert_one_line_error(code: int, err: str, *needles: str) -> None:
    assert code == 2, err
    assert err.count("\n") == 1 and err.startswith("mapper: error:"), err
    assert "Traceback" not in err
    for n in needles:
        assert n in err, (n, err)


@pytest.fixture(scope="module")
def plain(tmp_path_factory):
    path = tmp_path_factory.mktemp("bags") / "plain.bag"
    write_log(path)
    return path.read_bytes()


@pytest.mark.parametrize("value", BAD_LENGTHS)
@pytest.mark.parametrize(
    "where", ["bag header data_len", "chunk header_len", "chunk info data_len", "inner data_len"]
)
def test_absurd_record_lengths_are_refused_with_the_offset(tmp_path, capsys, plain, where, value):
    data = bytearray(plain)
    recs = records(plain)
    if where == "bag header data_len":
        rec, field = recs[0], "data_len"
    elif where == "chunk header_len":
        rec, field = next(r for r in recs if r["op"] == 5), "header_len"
    elif where == "chunk info data_len":
        rec, field = next(r for r in recs if r["op"] == 6), "data_len"
    else:  # a message record inside the (uncompressed) chunk
        chunk = next(r for r in recs if r["op"] == 5)
        begin = chunk["pos"] + 8 + chunk["hl"]
        rec = next(r for r in records(plain, begin, begin + chunk["dl"]) if r["op"] == 2)
        field = "data_len"
    at = rec["pos"] if field == "header_len" else rec["pos"] + 4 + rec["hl"]
    struct.pack_into("<I", data, at, value)
    path = tmp_path / "bad.bag"
    path.write_bytes(bytes(data))
    code, out, err = inspect(capsys, path)
    assert_one_line_error(code, err, str(path), f"offset {rec['pos']}", field, f"{value:#x}")
    assert out == ""  # refused before anything is printed


def test_two_message_records_swapped_in_a_chunk_are_refused(tmp_path, capsys, plain):
    recs = records(plain)
    chunk = next(r for r in recs if r["op"] == 5)
    begin = chunk["pos"] + 8 + chunk["hl"]
    inner = records(plain, begin, begin + chunk["dl"])
    k = next(i for i in range(len(inner) - 1) if inner[i]["op"] == inner[i + 1]["op"] == 2)
    a, b = inner[k], inner[k + 1]
    end_b = b["pos"] + 8 + b["hl"] + b["dl"]
    data = plain[: a["pos"]] + plain[b["pos"] : end_b] + plain[a["pos"] : b["pos"]] + plain[end_b:]
    path = tmp_path / "swapped.bag"
    path.write_bytes(data)
    code, _, err = inspect(capsys, path, "--check")
    assert_one_line_error(code, err, str(path), "index data at offset", "moved")


def test_chunk_and_its_index_swapped_are_refused(tmp_path, capsys, plain):
    recs = records(plain)
    k = next(i for i, r in enumerate(recs) if r["op"] == 5)
    a, b = recs[k], recs[k + 1]
    end_b = b["pos"] + 8 + b["hl"] + b["dl"]
    data = plain[: a["pos"]] + plain[b["pos"] : end_b] + plain[a["pos"] : b["pos"]] + plain[end_b:]
    path = tmp_path / "swapped.bag"
    path.write_bytes(data)
    code, _, err = inspect(capsys, path)
    assert_one_line_error(code, err, str(path), f"offset {a['pos']}", "out of order")


def _chunk_size_field(data: bytes) -> tuple[int, int]:
    """(chunk offset, byte offset of its ``size`` value)."""
    chunk = next(r for r in records(data) if r["op"] == 5)
    return chunk["pos"], chunk["pos"] + 4 + chunk["header"].find(b"size=") + 5


@pytest.mark.parametrize("compression", ["bz2", "lz4"])
@pytest.mark.parametrize("declared", [0xFFFFFFFF, MAX_CHUNK_BYTES + 1, 0])
def test_compressed_chunk_declaring_an_absurd_size_is_refused(
    tmp_path, capsys, compression, declared
):
    path = tmp_path / f"{compression}.bag"
    write_log(path, chunk_compression=compression)
    data = bytearray(path.read_bytes())
    chunk_pos, at = _chunk_size_field(bytes(data))
    struct.pack_into("<I", data, at, declared)
    path.write_bytes(bytes(data))
    code, _, err = inspect(capsys, path)
    assert_one_line_error(code, err, str(path), f"chunk at offset {chunk_pos}", f"{declared:#x}")


@pytest.mark.parametrize("compression", ["bz2", "lz4"])
def test_compressed_chunk_declaring_a_wrong_size_is_refused_when_read(
    tmp_path, capsys, compression
):
    # A plausible but wrong size passes the walk; decompression stops at it and refuses.
    path = tmp_path / f"{compression}.bag"
    write_log(path, chunk_compression=compression)
    data = bytearray(path.read_bytes())
    chunk_pos, at = _chunk_size_field(bytes(data))
    (true_size,) = struct.unpack_from("<I", data, at)
    struct.pack_into("<I", data, at, true_size // 2)
    path.write_bytes(bytes(data))
    code, _, err = inspect(capsys, path, "--check")
    assert_one_line_error(code, err, str(path), f"chunk at offset {chunk_pos}", "declares")


@pytest.mark.parametrize("compression", [None, "bz2", "lz4"])
def test_valid_bags_still_read(tmp_path, compression):
    path = tmp_path / "ok.bag"
    write_log(path, chunk_compression=compression)
    with DiveLog.open(path, small_rig()) as log:
        assert len(list(log.pairs())) == 3 and len(list(log.nav())) == 10


def test_unindexed_bag_is_refused_with_what_to_do(tmp_path, plain):
    data = bytearray(plain)
    head = records(plain)[0]
    at = head["pos"] + 4 + head["header"].find(b"index_pos=") + 10
    struct.pack_into("<Q", data, at, 0)
    path = tmp_path / "open.bag"
    path.write_bytes(bytes(data))
    with pytest.raises(LogError, match="reindex"):
        DiveLog.open(path, small_rig())


# ----------------------------------------------------------------------------------------
# ping images whose header declares a huge size: refused before decoding


def _patch_png_size(data: bytearray, w: int, h: int) -> int:
    """Set the first PNG's IHDR to ``w`` x ``h`` with a valid CRC; returns its offset."""
    at = data.find(b"IHDR")
    assert at > 0
    struct.pack_into(">II", data, at + 4, w, h)
    struct.pack_into(">I", data, at + 17, zlib.crc32(bytes(data[at : at + 17])))
    return at


def test_png_ping_declaring_20000_squared_pixels_is_refused(tmp_path, capsys, plain):
    data = bytearray(plain)
    _patch_png_size(data, 20000, 20000)
    path = tmp_path / "bomb.bag"
    path.write_bytes(bytes(data))
    code, _, err = inspect(capsys, path, "--check")
    assert_one_line_error(code, err, str(path), "ping 0", "20000 x 20000")


def test_ping_whose_fields_and_png_both_declare_a_huge_image_is_refused(tmp_path, capsys):
    rig = small_rig()
    img = np.zeros((50, 64), np.uint8)
    png = bytearray(encode_image(img, "png").tobytes())
    _patch_png_size(png, 20000, 20000)
    bomb = np.frombuffer(bytes(png), np.uint8)
    path = tmp_path / "bomb.bag"
    raw_bag(
        path,
        [
            (rig.horizontal.topic, schema.OCULUS_PING, 0, oculus_ping_msg(img, 0.0)),
            (
                rig.vertical.topic,
                schema.OCULUS_PING,
                0,
                oculus_ping_msg(img, 0.0, num_ranges=20000, num_beams=20000, data=bomb),
            ),
        ],
    )
    code, _, err = inspect(capsys, path, "--check")
    assert_one_line_error(code, err, str(path), rig.vertical.topic, "20000 x 20000")
    # the image header alone is enough, whatever the message fields say
    with pytest.raises(ImageDecodeError, match="20000 x 20000"):
        decode_image(bomb)


def test_jpeg_ping_declaring_a_huge_frame_is_refused(tmp_path, capsys):
    rig = small_rig()
    path = tmp_path / "jpeg.bag"
    rng = np.random.default_rng(1)
    with DiveLogWriter(path, rig, compression="jpeg") as w:
        w.write_pair(SonarPair(ping(rig.horizontal, 0.0, rng), ping(rig.vertical, 0.0, rng)))
    data = bytearray(path.read_bytes())
    sof = data.find(b"\xff\xc0")
    assert sof > 0
    struct.pack_into(">HH", data, sof + 5, 20000, 20000)  # height, width
    path.write_bytes(bytes(data))
    code, _, err = inspect(capsys, path, "--check")
    assert_one_line_error(code, err, str(path), "ping 0", "20000 x 20000")


def _messages_in_chunks(data: bytes) -> list[dict]:
    """Every record inside the bag's chunks (see :func:`records`)."""
    return [
        r
        for c in records(data)
        if c["op"] == 5
        for r in records(data, c["pos"] + 8 + c["hl"], c["pos"] + 8 + c["hl"] + c["dl"])
    ]


def _fields_reordered(plain: bytes) -> bytes:
    """The bag with every message header's fields in another order (time, op, conn):
    still a valid header, but not the layout writers give it."""
    data = bytearray(plain)
    for r in _messages_in_chunks(plain):
        if r["op"] == 2 and r["hl"] == 38:
            h = r["header"]  # op (8 bytes), conn (13), time (17)
            data[r["pos"] + 4 : r["pos"] + 42] = h[21:] + h[:8] + h[8:21]
    assert data != bytearray(plain)
    return bytes(data)


def _chunk_messages(path) -> dict:
    """Each uncompressed chunk's messages as the layout walk reads them."""
    out = {}
    with open(path, "rb") as f:
        for pos, _ in check_layout(path).items():
            f.seek(pos)
            (hl,) = struct.unpack("<I", f.read(4))
            header = f.read(hl)
            (dl,) = struct.unpack("<I", f.read(4))
            rec = bag1_layout._Record(pos, 5, bag1_layout._fields(header, ""), pos + 8 + hl, dl)
            out[pos] = bag1_layout._check_chunk(f, rec, str(path))[2]
    return out


def test_message_headers_read_by_their_layout_match_the_general_reading(
    tmp_path, plain, monkeypatch
):
    """The walk reads a message header laid out as writers lay it out (op, conn, time) by
    its fixed offsets; the general field parser gives the same messages, and a header with
    its fields in another order still passes the walk through the general parser."""
    path = tmp_path / "plain.bag"
    path.write_bytes(plain)
    fast = _chunk_messages(path)
    inner = _messages_in_chunks(plain)
    assert sum(map(len, fast.values())) == sum(r["op"] == 2 for r in inner) > 10
    with monkeypatch.context() as m:
        m.setattr(bag1_layout, "_MESSAGE_HEAD", b"\xff no writer lays a header out so")
        assert _chunk_messages(path) == fast
    path.write_bytes(_fields_reordered(plain))
    assert _chunk_messages(path) == fast


def test_navigation_read_by_the_index_matches_rosbags_reading(tmp_path, plain, monkeypatch):
    """The navigation is read by the index with the message layout writers use, and
    through rosbags where a record is laid out otherwise: the same samples either way."""
    from mapper.logs import bag1_messages

    def samples(path):
        with DiveLog.open(path, small_rig()) as log:
            return [(s.stamp, s.angular_velocity.tolist()) for s in log.nav()]

    path = tmp_path / "plain.bag"
    path.write_bytes(plain)
    with DiveLog.open(path, small_rig()) as log:
        conn = log._conns[log.topics.imu][0]
        assert len(bag1_messages.connection_messages(conn.owner, [conn.id])[conn.id]) == 10
        ping = log._conns[log.topics.horizontal][0]
        both = bag1_messages.connection_messages(conn.owner, [conn.id, ping.id])
        assert [len(both[conn.id]), len(both[ping.id])] == [10, 3]  # one pass, both read
        assert both[ping.id] == [raw for _, _, raw in log._raw_messages([log.topics.horizontal])]
    by_index = samples(path)
    assert len(by_index) == 10
    with monkeypatch.context() as m:
        m.setattr(bag1_layout, "_MESSAGE_HEAD", b"\xff no writer lays a header out so")
        assert samples(path) == by_index
    path.write_bytes(_fields_reordered(plain))
    with DiveLog.open(path, small_rig()) as log:
        conn = log._conns[log.topics.imu][0]
        assert bag1_messages.connection_messages(conn.owner, [conn.id]) == {conn.id: None}
    assert samples(path) == by_index


def _pillow_decode(raw: bytes) -> np.ndarray:
    import io

    from PIL import Image

    with Image.open(io.BytesIO(raw)) as pil:
        return np.asarray(pil.convert("L"))


@pytest.mark.parametrize("quality", [30, 75, 95])
def test_grey_jpeg_pings_decode_to_pillows_pixels(quality):
    """Grey JPEG pings are decoded straight into an array (simplejpeg); colour ones by
    Pillow: either way the pixels Pillow gives."""
    import io

    from PIL import Image

    rng = np.random.default_rng(quality)
    yy, xx = np.mgrid[0:50, 0:64]
    floor = 60 + 40 * np.sin(yy / 7.0) * np.cos(xx / 9.0) + rng.gamma(2.0, 4.0, (50, 64))
    img = np.clip(floor, 0, 255).astype(np.uint8)
    img[20:24, 10:50] = 230  # an arc
    for mode in ("L", "RGB"):
        buf = io.BytesIO()
        pil = Image.fromarray(img).convert(mode)
        pil.save(buf, format="JPEG", quality=quality)
        raw = buf.getvalue()
        got = decode_image(raw, (50, 64))
        assert got.dtype == np.uint8 and got.shape == (50, 64) and got.flags.c_contiguous
        np.testing.assert_array_equal(got, _pillow_decode(raw))
        assert np.abs(got.astype(int) - img).mean() < 12  # lossy, the same picture


def test_truncated_grey_jpeg_is_refused_not_half_decoded():
    raw = encode_image(np.full((50, 64), 90, np.uint8), "jpeg").tobytes()
    for cut in (len(raw) // 2, len(raw) - 2):
        with pytest.raises(ImageDecodeError, match="cannot decode"):
            decode_image(raw[:cut], (50, 64))


@pytest.mark.parametrize("cut", [3, 10])
def test_chunk_ending_inside_a_message_header_is_refused_with_the_offset(
    tmp_path, capsys, plain, cut
):
    """A chunk whose declared length ends inside its last message's header (its stamp
    or its data_len cut off) is refused naming that record, not read past."""
    data = bytearray(plain)
    chunk = next(r for r in records(plain) if r["op"] == 5)
    begin = chunk["pos"] + 8 + chunk["hl"]
    last = records(plain, begin, begin + chunk["dl"])[-1]
    assert last["op"] == 2 and last["hl"] == 38
    new_len = last["pos"] + 46 - cut - begin  # ends `cut` bytes before the message's data
    struct.pack_into("<I", data, chunk["pos"] + 4 + chunk["hl"], new_len)
    size_at = chunk["pos"] + 4 + chunk["header"].find(b"size=") + 5
    struct.pack_into("<I", data, size_at, new_len)
    path = tmp_path / "cut.bag"
    path.write_bytes(bytes(data))
    code, _, err = inspect(capsys, path)
    assert_one_line_error(code, err, str(path), f"record at offset {last['pos']}", "runs past")


@settings(max_examples=60, deadline=None)
@given(
    h=st.integers(1, 12),
    w=st.integers(1, 40),
    sliced=st.booleans(),
    seed=st.integers(0, 2**16),
)
def test_reversed_columns_is_numpys_reversal(h, w, sliced, seed):
    """Any image, contiguous or a slice, whole 8-byte rows or not: the reversed columns,
    C-contiguous, the input untouched."""
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 256, (h, w + 3 if sliced else w), dtype=np.uint8)
    img = img[:, 1 : w + 1] if sliced else img
    before = img.copy()
    got = reversed_columns(img)
    np.testing.assert_array_equal(got, before[:, ::-1])
    assert got.flags.c_contiguous and got.dtype == np.uint8
    np.testing.assert_array_equal(img, before)
