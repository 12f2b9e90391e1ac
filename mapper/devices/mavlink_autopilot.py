"""The autopilot (ArduSub on a Pixhawk / Navigator) over MAVLink, read with pymavlink.

- ``SCALED_PRESSURE2`` is the external pressure sensor (the Bar30): ``press_abs`` (hPa),
  ``temperature`` (cdegC). It becomes a :class:`DepthSample` through the rig's pressure
  model (``depth = (p - p_atm) / (rho g)``), as the log reader does.
- ``ATTITUDE``: ``roll, pitch, yaw`` (rad, FRD body in NED) and ``rollspeed, pitchspeed,
  yawspeed`` (rad/s, FRD), a fallback IMU: an :class:`ImuSample` with the orientation and
  rates converted to REP 103 (``q_enu_flu``, FLU rates). What it lacks: ATTITUDE carries no
  specific force, so ``linear_acceleration`` is the force an *unaccelerated* body would feel
  in that attitude (g up, rotated into the body); the vehicle's own accelerations, and the
  IMU's raw noise and bias behaviour, are missing, and the rates are the autopilot's
  filtered ones.

Both are stamped from ``time_boot_ms`` (the autopilot's clock) through one
:class:`DeviceClock`, learnt afresh when the autopilot reboots (its clock runs back).
A MAVLink frame that does not check (pymavlink's ``BAD_DATA``) is a garbled packet. UDP
has no connection: a silent autopilot shows as degraded through the driver's silence check.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from mapper.devices.clock_sync import DeviceClock
from mapper.devices.driver import DeviceError, Driver, GarbledPacket
from mapper.devices.frames import frd_to_flu, ned_euler_to_enu_quat
from mapper.measurements import DepthSample, ImuSample
from mapper.rig import GRAVITY_M_S2, PressureConfig

HPA_TO_PA = 100.0
_TYPES = ["SCALED_PRESSURE2", "ATTITUDE", "BAD_DATA"]


class MavlinkDecoder:
    """pymavlink messages -> samples; ``pressure`` None leaves depth out, ``attitude``
    False leaves the fallback IMU out."""

    def __init__(self, pressure: PressureConfig | None, attitude: bool) -> None:
        self.pressure = pressure
        self.attitude = attitude
        # Messages of different types may come slightly out of time order; a reboot
        # runs the clock back by much more than that.
        self.clock = DeviceClock(jump_s=1.0)

    def _stamp(self, time_boot_ms: int, received_s: float) -> float:
        return self.clock.to_host(time_boot_ms / 1000.0, received_s)

    def decode(self, msg, received_s: float) -> list[object]:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            raise GarbledPacket(f"MAVLink frame does not check: {getattr(msg, 'reason', '')}")
        if kind == "SCALED_PRESSURE2" and self.pressure is not None:
            p = float(msg.press_abs) * HPA_TO_PA
            if not math.isfinite(p) or p <= 0:
                raise GarbledPacket(f"SCALED_PRESSURE2 press_abs {msg.press_abs!r} hPa")
            depth = float(self.pressure.depth_from_pressure(p))
            return [DepthSample(self._stamp(msg.time_boot_ms, received_s), depth, p)]
        if kind == "ATTITUDE" and self.attitude:
            rpy = (float(msg.roll), float(msg.pitch), float(msg.yaw))
            rates = (float(msg.rollspeed), float(msg.pitchspeed), float(msg.yawspeed))
            if not all(map(math.isfinite, rpy + rates)):
                raise GarbledPacket("ATTITUDE with a non-finite angle or rate")
            q = ned_euler_to_enu_quat(*rpy)
            # At rest a body feels g upward; in its own axes that is R^T (0, 0, g).
            force = Rotation.from_quat(q).inv().apply([0.0, 0.0, GRAVITY_M_S2])
            stamp = self._stamp(msg.time_boot_ms, received_s)
            return [ImuSample(stamp, frd_to_flu(rates), np.asarray(force), q)]
        return []


class MavlinkDriver(Driver):
    """The autopilot at pymavlink ``url`` (e.g. ``udpin:0.0.0.0:14550``, where the
    companion computer forwards MAVLink). The sink receives :class:`DepthSample` (with a
    ``pressure`` config) and :class:`ImuSample` (with ``attitude=True``)."""

    def __init__(
        self,
        url: str,
        sink: Callable[[object], None],
        pressure: PressureConfig | None = None,
        attitude: bool = False,
        name: str = "autopilot",
        **driver_kw,
    ) -> None:
        super().__init__(name, sink, **driver_kw)
        if pressure is None and not attitude:
            raise DeviceError(f"{name}: nothing to read; give a pressure config or attitude")
        self.url = url
        self.decoder = MavlinkDecoder(pressure, attitude)
        self._conn = None

    def _connect(self) -> None:
        from pymavlink import mavutil  # a live-session dependency

        try:
            self._conn = mavutil.mavlink_connection(self.url, robust_parsing=True)
        except (ValueError, KeyError) as e:
            # Reported as a link that cannot open (the driver retries and shows why), so a
            # bad URL cannot end the driver's thread; the rig check names it before that.
            raise OSError(f"url {self.url!r} not understood ({e})") from None

    def _read(self) -> Sequence[object]:
        assert self._conn is not None
        msg = self._conn.recv_match(type=_TYPES, blocking=True, timeout=0.5)
        if msg is None:
            return []
        return self.decoder.decode(msg, self._clock())

    def _close(self) -> None:
        if self._conn is not None:
            try:
                self._conn.close()
            except OSError:
                pass
            self._conn = None
