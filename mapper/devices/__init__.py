"""Sonar and navigation devices: wire-protocol decoders, live drivers and their emulators,
yielding the same types the log reader does (:class:`~mapper.sonar.PolarImage`,
:class:`~mapper.sonar.SonarPair`)."""

from mapper.devices.oculus_protocol import (
    OculusError,
    SimplePingResult,
    decode_simple_ping,
    decode_stream,
    read_pings,
)

__all__ = ["OculusError", "SimplePingResult", "decode_simple_ping", "decode_stream", "read_pings"]
