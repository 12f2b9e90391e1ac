"""The rig's navigation drivers: one :class:`Driver` per device named in the rig's
``[dvl.device]``, ``[imu.device]`` and ``[pressure.device]`` tables."""

from __future__ import annotations

from collections.abc import Callable

from mapper.devices.a50 import A50Driver
from mapper.devices.driver import DeviceError, Driver
from mapper.devices.mavlink_autopilot import MavlinkDriver
from mapper.devices.rti import RtiDriver
from mapper.devices.vn100 import Vn100Driver
from mapper.rig import Rig


def nav_drivers(rig: Rig, sink: Callable[[object], None], **driver_kw) -> list[Driver]:
    """The (not yet started) drivers of the rig's DVL, IMU and pressure sensor, all handing
    their samples to ``sink``. An IMU and a pressure sensor on the same MAVLink url share
    one driver (one UDP port can be bound once). A sensor without a device table is left
    out; none at all is a :class:`DeviceError` naming the tables to add."""
    drivers: list[Driver] = []
    dvl = rig.dvl.device
    if dvl is not None:
        if dvl.kind == "a50":
            drivers.append(A50Driver(dvl.address, sink, **driver_kw))
        else:
            drivers.append(
                RtiDriver(sink, port=dvl.port, baud=dvl.baud, address=dvl.address, **driver_kw)
            )
    imu, pressure = rig.imu.device, rig.pressure.device
    mavlink_imu = imu is not None and imu.kind == "mavlink"
    if imu is not None and imu.kind == "vn100":
        drivers.append(Vn100Driver(imu.port, sink, imu.baud, imu.latency_s, **driver_kw))
    if pressure is not None:
        shared = mavlink_imu and imu.url == pressure.url
        drivers.append(
            MavlinkDriver(pressure.url, sink, rig.pressure, attitude=shared, **driver_kw)
        )
        mavlink_imu = mavlink_imu and not shared
    if mavlink_imu:
        drivers.append(MavlinkDriver(imu.url, sink, attitude=True, name="imu", **driver_kw))
    if not drivers:
        raise DeviceError(
            f"rig {rig.source}: no navigation devices; add [dvl.device], [imu.device] and "
            "[pressure.device] tables (see hardware/bluerov2_heavy.toml)"
        )
    return drivers
