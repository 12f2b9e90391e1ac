"""Water Linked DVL A50 over its JSON protocol (TCP, port 16171 by default).

The DVL sends one JSON object per line. Two reports matter here:

- ``"type": "velocity"``: ``vx, vy, vz`` (m/s) in the DVL's own frame (x forward, y right,
  z down: FRD), ``velocity_valid``, ``altitude`` (m), ``time_of_validity`` and
  ``time_of_transmission`` (µs on the DVL's clock), ``covariance`` (3x3, (m/s)^2), ``fom``
  (figure of merit, m/s) and per-beam ``transducers``. It becomes a :class:`DvlSample` in
  REP 103 (x forward, y left, z up): y and z are negated. An invalid velocity gives the
  project's lost-lock sample (``valid=False``, NaN velocity), as the log reader does.
- ``"type": "position_local"``: the DVL's dead reckoning, an :class:`A50Position`.

Other report types (command responses) are skipped; a line that is not a JSON object, or
a report with a missing or non-numeric field, is a garbled packet.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from mapper.devices.clock_sync import ClockOffset
from mapper.devices.driver import GarbledPacket
from mapper.devices.frames import FRD_TO_FLU
from mapper.devices.links import LineDriver, TcpLink, parse_address
from mapper.measurements import DvlSample
from mapper.rig import A50_PORT


@dataclass(frozen=True)
class A50Position:
    """The A50's dead-reckoned pose since its last reset, in REP 103 axes: position (m) in
    the reset frame with y left and z up (the device's x/y/z with y and z negated), and
    roll/pitch/yaw (rad) with pitch and yaw negated accordingly; ``std`` (m) is the
    device's position uncertainty. ``stamp`` is host time (s)."""

    stamp: float
    position: np.ndarray
    rpy: np.ndarray
    std: float
    status: int


@dataclass(frozen=True)
class A50Velocity:
    """The extra fields of one velocity report, beside its :class:`DvlSample`:
    ``covariance`` (3x3, (m/s)^2, REP 103 axes), ``fom`` (m/s) and per-beam validity."""

    stamp: float
    covariance: np.ndarray
    fom: float
    beams_valid: tuple[bool, ...]


def _num(report: dict, key: str) -> float:
    v = report.get(key)
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise GarbledPacket(f"report field {key!r} is {v!r}, not a number")
    try:
        f = float(v)
    except OverflowError:  # JSON integers have no bound
        f = math.inf
    # Python's JSON reader accepts NaN and Infinity: no device field may be either.
    if not math.isfinite(f):
        raise GarbledPacket(f"report field {key!r} is {str(v)[:20]}, not a finite number")
    return f


class A50Decoder:
    """Decodes report lines; device times go through a :class:`ClockOffset`."""

    def __init__(self, with_extras: bool = False) -> None:
        self.clock = ClockOffset()
        self.with_extras = with_extras
        # ``ts`` of the dead reckoning is another field than the velocity's clock: its own
        # offset estimate.
        self.position_clock = ClockOffset()
        self.positions = 0
        self.skipped = 0

    def decode(self, line: bytes, received_s: float) -> list[object]:
        try:
            report = json.loads(line)
        except (ValueError, RecursionError):
            raise GarbledPacket(f"not JSON: {line[:40]!r}") from None
        if not isinstance(report, dict):
            raise GarbledPacket(f"not a JSON object: {line[:40]!r}")
        kind = report.get("type")
        if kind == "velocity":
            return self._velocity(report, received_s)
        if kind == "position_local":
            self.positions += 1
            return [self._position(report, received_s)]
        self.skipped += 1
        return []

    def _stamp(self, report: dict, received_s: float) -> float:
        tov = _num(report, "time_of_validity") * 1e-6
        # The offset is learnt from the transmission time (least delay to the host); the
        # sample is then placed at its time of validity, ~0.1-0.3 s earlier on the DVL.
        tot = (
            _num(report, "time_of_transmission") * 1e-6 if "time_of_transmission" in report else tov
        )
        if tot < tov:
            raise GarbledPacket("time_of_transmission is before time_of_validity")
        return self.clock.to_host(tot, received_s) - (tot - tov)

    def _velocity(self, report: dict, received_s: float) -> list[object]:
        v_frd = np.array([_num(report, k) for k in ("vx", "vy", "vz")])
        valid = report.get("velocity_valid")
        if not isinstance(valid, bool):
            raise GarbledPacket(f"velocity_valid is {valid!r}, not true/false")
        alt = _num(report, "altitude")
        stamp = self._stamp(report, received_s)
        if not valid or not np.all(np.isfinite(v_frd)):
            sample = DvlSample(stamp, np.full(3, np.nan), False, alt if alt > 0 else math.nan)
        else:
            sample = DvlSample(stamp, FRD_TO_FLU @ v_frd, True, alt if alt > 0 else math.nan)
        if not self.with_extras:
            return [sample]
        try:
            cov = np.array(report.get("covariance"), dtype=np.float64).reshape(3, 3)
        except (TypeError, ValueError, OverflowError):
            raise GarbledPacket("covariance is not a 3x3 matrix of numbers") from None
        beams = report.get("transducers", [])
        if not isinstance(beams, list) or not all(isinstance(b, dict) for b in beams):
            raise GarbledPacket("transducers is not a list of objects")
        extras = A50Velocity(
            stamp,
            FRD_TO_FLU @ cov @ FRD_TO_FLU.T,
            _num(report, "fom"),
            tuple(bool(b.get("beam_valid", False)) for b in beams),
        )
        return [sample, extras]

    def _position(self, report: dict, received_s: float) -> A50Position:
        xyz = np.array([_num(report, k) for k in ("x", "y", "z")])
        rpy = np.radians([_num(report, k) for k in ("roll", "pitch", "yaw")])
        # ``ts`` (DVL seconds) is the only time this report has: the offset is learnt from it.
        stamp = self.position_clock.to_host(_num(report, "ts"), received_s)
        return A50Position(
            stamp,
            FRD_TO_FLU @ xyz,
            rpy * np.array([1.0, -1.0, -1.0]),
            _num(report, "std"),
            int(_num(report, "status")),
        )


class A50Driver(LineDriver):
    """A Water Linked A50 at ``address`` (``host`` or ``host:port``). The sink receives
    :class:`DvlSample` and :class:`A50Position` items (and :class:`A50Velocity` with
    ``extras=True``)."""

    def __init__(
        self,
        address: str,
        sink: Callable[[object], None],
        name: str = "dvl",
        extras: bool = False,
        **driver_kw,
    ) -> None:
        super().__init__(name, sink, **driver_kw)
        self.host, self.port = parse_address(address, A50_PORT, "dvl.device.address")
        self.decoder = A50Decoder(with_extras=extras)

    def _open_link(self) -> TcpLink:
        return TcpLink(self.host, self.port)

    def _decode(self, frame: bytes, received_s: float) -> list[object]:
        return self.decoder.decode(frame, received_s)

    @property
    def positions(self) -> int:
        """Dead-reckoning reports decoded so far."""
        return self.decoder.positions
