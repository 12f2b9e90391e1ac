"""A live ping as the ROS ``sonar_oculus/OculusPing`` message a recording of it holds.

Field for field what the public ROS driver publishes from a ``SimplePingResult``: the fire
settings echoed, ping id, part number, the device's start time, its bearings (int16,
0.01 deg, device sign and order), range resolution, sizes, and the image (width = beams in
device order, height = range bins) compressed. The header is the one the project's bag
writer gives a ping (:meth:`mapper.logs.writer.DiveLogWriter.write_ping`): ``frame_id``
"<which>_sonar", ``seq`` the ping id, stamp the host-clock ping time.

Our choices where the message cannot hold the ping as it is: images deeper than 8 bits keep
their top 8 bits (the message is an 8-bit image); a version-2 start time (f64 s) becomes
whole milliseconds mod 2^32, as the writer stores stamps.
"""

from __future__ import annotations

import math

import numpy as np

from mapper.devices.oculus_driver import OculusPing
from mapper.devices.oculus_protocol import OculusError, SimplePingResult
from mapper.logs import schema
from mapper.logs.codec import encode_image, make_header, stamp_to_ns


def image_8bit(p: SimplePingResult) -> np.ndarray:
    """The ping's image as uint8 (device column order): deeper samples keep their top byte."""
    if p.image.dtype == np.uint8:
        return p.image
    return (p.image >> (8 * (p.bytes_per_sample - 1))).astype(np.uint8)


def start_time_field(p: SimplePingResult) -> int:
    """The message's u32 ``start_time``: versions 0/1 pass the device's counter through,
    version 2 gives its f64 seconds as milliseconds mod 2^32."""
    if p.header.msg_version == 2:
        t = p.ping_start_time
        return int(math.floor(t * 1000.0)) % 2**32 if math.isfinite(t) else 0
    return int(p.ping_start_time) % 2**32


def ping_message(
    item: OculusPing,
    which: str,
    *,
    ros2: bool = False,
    compression: str = "png",
    jpeg_quality: int = 80,
):
    """``item`` as a ``sonar_oculus/msg/OculusPing`` of the project's typestore (ROS 1, or
    ROS 2 with ``ros2``), for the ``which`` ("horizontal"/"vertical") sonar. ``compression``
    "png" (lossless) or "jpeg" (as the public driver, quality 80)."""
    if which not in ("horizontal", "vertical"):
        raise OculusError(f"which: must be 'horizontal' or 'vertical' (got {which!r})")
    ts = schema.typestore(ros2)
    p, f = item.ping, item.ping.fire
    ns = stamp_to_ns(item.stamp, "item.stamp")
    header = make_header(ts, ns, frame_id=f"{which}_sonar", seq=p.ping_id % 2**32)
    Fire = ts.types[schema.OCULUS_FIRE]
    Ping = ts.types[schema.OCULUS_PING]
    Compressed = ts.types["sensor_msgs/msg/CompressedImage"]
    fire = Fire(
        header=header,
        mode=f.master_mode,
        gamma=f.gamma_correction,
        flags=f.flags,
        range=float(f.range_m),
        gain=float(f.gain_percent),
        speed_of_sound=float(f.speed_of_sound),
        salinity=float(f.salinity),
    )
    img = encode_image(image_8bit(p), compression, jpeg_quality)
    return Ping(
        header=header,
        fire_msg=fire,
        ping_id=p.ping_id % 2**32,
        part_number=int(item.part_number),
        start_time=start_time_field(p),
        bearings=np.ascontiguousarray(p.bearings_centideg, dtype=np.int16),
        range_resolution=float(p.range_resolution_m),
        num_ranges=p.n_ranges,
        num_beams=p.n_beams,
        ping=Compressed(header=header, format=compression, data=img),
    )
