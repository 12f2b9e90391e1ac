"""Encode a ``SimplePingResult`` (versions 1 and 2): what the emulator sends, laid out as the
decoder (:mod:`mapper.devices.oculus_protocol`) reads it, offsets from its docstring."""

from __future__ import annotations

import struct

import numpy as np

from mapper.devices.oculus_fire import fire_into
from mapper.devices.oculus_protocol import (  # the decoder's own layouts, at 53 / 89
    _V1,
    _V2,
    MSG_SIMPLE_PING_RESULT,
    OCULUS_ID,
    PING_HEADER_SIZE,
    FireSettings,
    OculusError,
)


def encode_simple_ping(
    image: np.ndarray,
    bearings_centideg: np.ndarray,
    range_resolution_m: float,
    fire: FireSettings,
    *,
    ping_id: int = 0,
    version: int = 1,
    start_time: float = 0.0,
    frequency_hz: float = 1.2e6,
    speed_of_sound: float = 1500.0,
    temperature_c: float = 15.0,
    pressure: float = 0.0,
    heading_deg: float = 0.0,
    pitch_deg: float = 0.0,
    roll_deg: float = 0.0,
    row_gains: np.ndarray | None = None,
    src_device: int = 0,
) -> bytes:
    """One ping message. ``image`` (n_ranges, n_beams) uint8/uint16/uint32 in the device's
    column order, ``bearings_centideg`` int16 (0.01 deg, device sign); ``version`` 0/1 with
    ``start_time`` a u32 (the device's counter), version 2 with ``start_time`` in seconds
    of the device's clock; ``row_gains`` (n_ranges,) float32 written as each row's 4 gain
    bytes, or None for none. ``fire`` is echoed (its ``ext_flags`` must be set in v2)."""
    if version not in PING_HEADER_SIZE:
        raise OculusError(f"version: must be 0, 1 or 2, got {version!r}")
    img = np.asarray(image)
    if img.ndim != 2 or img.dtype not in (np.uint8, np.uint16, np.uint32):
        raise OculusError(f"image: expected a 2-D uint8/16/32 array, got {img.dtype} {img.shape}")
    n_r, n_b = img.shape
    bear = np.asarray(bearings_centideg, dtype="<i2")
    if bear.shape != (n_b,):
        raise OculusError(f"bearings_centideg: expected {n_b} values, got {bear.shape}")
    bps = img.dtype.itemsize
    pix = img.astype(f"<u{bps}")
    if row_gains is not None:
        g = np.asarray(row_gains, dtype="<f4").reshape(n_r, 1).view(np.uint8)
        raw = np.concatenate([g, pix.view(np.uint8).reshape(n_r, n_b * bps)], axis=1)
    else:
        raw = pix.view(np.uint8).reshape(n_r, n_b * bps)
    head = PING_HEADER_SIZE[version]
    img_off = head + 2 * n_b
    img_off += -img_off % 4  # align the image as devices do (any offset after the table decodes)
    total = img_off + raw.size
    m = bytearray(total)
    struct.pack_into("<HHHHHIH", m, 0, OCULUS_ID, src_device, 0, MSG_SIMPLE_PING_RESULT,
                     version, total - 16, 0)  # fmt: skip
    if (version == 2) != (fire.ext_flags is not None):
        raise OculusError(
            "fire.ext_flags: a version-2 ping echoes a version-2 fire (ext_flags set) and a "
            "version-1 ping a version-1 fire (ext_flags None)"
        )
    fire_into(m, fire)
    if version == 2:
        _V2.pack_into(m, 89, ping_id % 2**32, 0, frequency_hz, temperature_c, pressure,
                      heading_deg, pitch_deg, roll_deg, speed_of_sound, float(start_time),
                      bps - 1, range_resolution_m, n_r, n_b, img_off, raw.size, total)  # fmt: skip
    else:
        _V1.pack_into(m, 53, ping_id % 2**32, 0, frequency_hz, temperature_c, pressure,
                      speed_of_sound, int(start_time) % 2**32, bps - 1, range_resolution_m,
                      n_r, n_b, img_off, raw.size, total)  # fmt: skip
    m[head : head + 2 * n_b] = bear.tobytes()
    m[img_off:] = raw.tobytes()
    return bytes(m)
