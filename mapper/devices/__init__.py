"""Sonar and navigation devices: wire-protocol decoders (and, later, live drivers) that yield
the same types the log reader does (:class:`~mapper.sonar.PolarImage`)."""

from mapper.devices.oculus_protocol import (
    OculusError,
    SimplePingResult,
    decode_simple_ping,
    decode_stream,
    read_pings,
)

__all__ = ["OculusError", "SimplePingResult", "decode_simple_ping", "decode_stream", "read_pings"]
