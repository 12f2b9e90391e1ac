"""Conversions between the project's types and ROS messages: time stamps, ping images and
sonar geometry.

Time: float seconds <-> ROS ``time`` (uint32 sec, uint32 nsec). A stamp is rounded exactly
to the nearest nanosecond on write and read back as ``ns / 1e9`` correctly rounded, so a
stamp that is a whole number of nanoseconds (``k / 5.0``, ``np.arange(n) / 200.0``, ...)
round-trips bit-exactly; others come back within 0.5 ns.
"""

from __future__ import annotations

import io
import math
import zlib
from fractions import Fraction

import numpy as np
from PIL import Image, UnidentifiedImageError

from mapper.logs.errors import LogArgumentError

NS_PER_S = 1_000_000_000
MAX_ROS1_NS = (2**32 - 1) * NS_PER_S
CENTIDEG_PER_RAD = 18000.0 / math.pi


def stamp_to_ns(stamp: float, name: str = "stamp") -> int:
    """Float seconds -> integer nanoseconds (exact rounding). Raises for negative/NaN."""
    if not isinstance(stamp, int | float | np.floating | np.integer) or not math.isfinite(stamp):
        raise LogArgumentError(f"{name}: must be a finite number of seconds (got {stamp!r})")
    ns = round(Fraction(float(stamp)) * NS_PER_S)
    if ns < 0 or ns > MAX_ROS1_NS:
        raise LogArgumentError(
            f"{name}: {stamp} s is outside ROS 1 time (0 .. 2^32 s); shift the clock origin"
        )
    return int(ns)


def ns_to_stamp(ns: int) -> float:
    return ns / NS_PER_S


def header_stamp_ns(header) -> int:
    """Nanoseconds of a deserialised ``std_msgs/Header`` (ROS 1 or ROS 2 spelling)."""
    t = header.stamp
    return int(t.sec) * NS_PER_S + int(t.nanosec)


def make_time(typestore, ns: int):
    Time = typestore.types["builtin_interfaces/msg/Time"]
    return Time(sec=ns // NS_PER_S, nanosec=ns % NS_PER_S)


def make_header(typestore, ns: int, frame_id: str = "", seq: int = 0):
    """A ``std_msgs/Header``; ``seq`` only where the type has it (ROS 1)."""
    Header = typestore.types["std_msgs/msg/Header"]
    if "seq" in Header.__dataclass_fields__:
        return Header(seq=seq, stamp=make_time(typestore, ns), frame_id=frame_id)
    return Header(stamp=make_time(typestore, ns), frame_id=frame_id)


def encode_image(img: np.ndarray, fmt: str, jpeg_quality: int = 80) -> np.ndarray:
    """uint8 ``(h, w)`` -> compressed bytes as a uint8 array (PNG lossless, JPEG lossy)."""
    buf = io.BytesIO()
    pil = Image.fromarray(np.ascontiguousarray(img), mode="L")
    if fmt == "png":
        # Huffman-only deflate (zlib strategy 2): speckle has no long repeats for LZ77 to
        # find, so this is both faster and smaller than the default strategy on sonar pings.
        pil.save(buf, format="PNG", compress_level=1, compress_type=zlib.Z_HUFFMAN_ONLY)
    elif fmt == "jpeg":
        pil.save(buf, format="JPEG", quality=jpeg_quality)
    else:
        raise LogArgumentError(f"compression: must be 'png' or 'jpeg' (got {fmt!r})")
    return np.frombuffer(buf.getvalue(), dtype=np.uint8)


class ImageDecodeError(Exception):
    """Raised by :func:`decode_image`; the reader adds topic and stamp."""


MAX_PING_PIXELS = 1 << 24
"""Pixels of one ping this reader decodes (16 Mi: an Oculus image of 512 beams has at most
a few thousand range bins). A header declaring more is refused before decoding."""
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# JPEG start-of-frame markers (the ones that carry the image size): C0-CF except DHT (C4),
# JPG (C8) and DAC (CC).
_JPEG_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}


def declared_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a PNG's IHDR or a JPEG's start-of-frame header, read without
    decoding; None if the bytes are neither (the decoder then says what they are)."""
    if data[:8] == _PNG_SIGNATURE:
        if len(data) < 24 or data[12:16] != b"IHDR":
            raise ImageDecodeError("PNG without an IHDR header")
        return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    if data[:2] != b"\xff\xd8":
        return None
    i = 2
    while i + 4 <= len(data):
        if data[i] != 0xFF:
            raise ImageDecodeError(f"JPEG marker expected at byte {i}")
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:  # markers without a length
            i += 2
            continue
        length = int.from_bytes(data[i + 2 : i + 4], "big")
        if marker in _JPEG_SOF:
            if i + 9 > len(data):
                break
            return int.from_bytes(data[i + 7 : i + 9], "big"), int.from_bytes(
                data[i + 5 : i + 7], "big"
            )
        if marker == 0xDA:  # start of scan before any frame header
            break
        i += 2 + length
    raise ImageDecodeError("JPEG without a start-of-frame header")


def _decode_grey_jpeg(raw: bytes) -> np.ndarray | None:
    """A single-channel JPEG decoded by libjpeg-turbo straight into an array (simplejpeg):
    the same pixels as Pillow's decoder (the same library and IDCT), without its image
    object and the copy out of it, which were a fifth of a ping's read time. None for a
    JPEG with colour or a header it cannot read: Pillow decodes those (or says why not)."""
    import simplejpeg

    try:
        h, w, space, _ = simplejpeg.decode_jpeg_header(raw)
    except ValueError:
        return None
    if space != "Gray":
        return None
    try:
        return simplejpeg.decode_jpeg(raw, colorspace="GRAY", strict=True).reshape(h, w)
    except ValueError as e:
        raise ImageDecodeError(f"cannot decode the image (JPEG: {e})") from None


def decode_image(data: np.ndarray | bytes, expected: tuple[int, int] | None = None) -> np.ndarray:
    """Compressed JPEG/PNG bytes -> uint8 ``(h, w)``. Colour images are converted to grey.

    The size in the image's own header is checked first, without decoding: against
    ``expected`` ``(h, w)`` when given, and against :data:`MAX_PING_PIXELS`, so that a
    header declaring 20000 x 20000 pixels allocates nothing."""
    raw = bytes(data)
    size = declared_size(raw)
    if size is not None:
        w, h = size
        if expected is not None and (h, w) != tuple(expected):
            raise ImageDecodeError(
                f"the image header declares {w} x {h} pixels but num_beams x num_ranges say "
                f"{expected[1]} x {expected[0]}"
            )
        if w * h > MAX_PING_PIXELS:
            raise ImageDecodeError(
                f"the image header declares {w} x {h} pixels, more than the {MAX_PING_PIXELS} "
                "a ping may have; not decoded"
            )
    if raw[:2] == b"\xff\xd8":
        grey = _decode_grey_jpeg(raw)
        if grey is not None:
            return grey
    try:
        with Image.open(io.BytesIO(raw)) as pil:
            pil.load()
            if pil.mode == "L":
                arr = np.asarray(pil)
            elif pil.mode in ("RGB", "RGBA", "P", "LA"):
                arr = np.asarray(pil.convert("L"))
            else:
                raise ImageDecodeError(f"pixel mode {pil.mode!r} is not 8-bit (expected mono8)")
    except ImageDecodeError:
        raise
    except (
        UnidentifiedImageError,
        Image.DecompressionBombError,
        OSError,
        SyntaxError,
        ValueError,
        zlib.error,
    ) as e:
        raise ImageDecodeError(f"cannot decode the image ({type(e).__name__}: {e})") from None
    return arr


def reversed_columns(img: np.ndarray) -> np.ndarray:
    """``img`` (h, w) uint8 with its columns in reverse order, C-contiguous: a ping logged
    with its bearings decreasing, in increasing order. Rows of whole 8-byte words are
    reversed word by word and each word's bytes swapped, 3x faster than NumPy's
    byte-by-byte reversed copy."""
    if img.dtype == np.uint8 and img.ndim == 2 and img.shape[1] % 8 == 0 and img.flags.c_contiguous:
        out = img.view(np.uint64)[:, ::-1].copy()  # a copy even where the view is C-ordered
        out.byteswap(inplace=True)
        return out.view(np.uint8)
    return np.ascontiguousarray(img[:, ::-1])


def bearings_to_centideg(bearings_rep103: np.ndarray, bearing_sign: int) -> np.ndarray:
    """REP 103 bearings (rad) -> logged int16 bearings (0.01 deg, device sign)."""
    logged = np.rint(bearing_sign * np.asarray(bearings_rep103) * CENTIDEG_PER_RAD)
    if np.abs(logged).max(initial=0) > 32767:
        raise LogArgumentError("bearings: beyond +-327.67 deg, not representable as int16")
    return logged.astype(np.int16)


def centideg_to_bearings(logged: np.ndarray, bearing_sign: int) -> np.ndarray:
    """Logged int16 bearings (0.01 deg, device sign) -> REP 103 bearings (rad)."""
    return bearing_sign * (np.asarray(logged, dtype=np.float64) * math.pi / 18000.0)


def ranges_from_resolution(range_resolution: float, n: int) -> np.ndarray:
    """Bin centres of an Oculus ping: bin i at ``range_resolution * (1 + i)`` (m)."""
    return range_resolution * (1.0 + np.arange(n))
