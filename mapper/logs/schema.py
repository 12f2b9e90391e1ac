"""Message schemas of BlueROV2 + Oculus dive logs, the typestore that (de)serialises them,
and the topic names a log uses.

The custom messages are declared from their ``.msg`` text, field for field as the public
drivers define them (``sonar_oculus``, ``rti_dvl``, ``bar30_depth``), so their ROS 1 md5sums
(computed by rosbags from the text exactly as ``genmsg`` does) equal those of real
recordings. ``std_msgs``, ``sensor_msgs``, ``geometry_msgs`` and ``nav_msgs`` come from the
ROS 1 Noetic store shipped with rosbags.

Units as the drivers publish them:

- ``sonar_oculus/OculusPing``: ``bearings`` int16 in 0.01 deg, positive to starboard (the
  rig's ``bearing_sign`` maps them to REP 103); bin ``i`` lies at
  ``range_resolution * (1 + i)`` m; ``ping`` is an 8-bit single-channel JPEG or PNG image,
  width = beams, height = range bins.
- ``rti_dvl/DVL``: ``velocity`` m/s in the DVL frame, ``altitude`` m, ``temperature`` deg C,
  ``time`` the device clock (s). The public RTI driver divides the PRTI01/PRTI03 sentence's
  mm/s by 1000 and passes the values through, with no validity flag. Our choice for a lost
  bottom lock: the writer records every component as ``-99.999`` m/s (a -99999 mm/s "bad
  value"; that Rowe uses exactly this number is *not verified* against its manual). The
  reader treats any component with magnitude >= 30 m/s (so also the int16 sentinel
  -32.768 m/s other DVLs emit) or an altitude <= 0 as lost lock; NaN/inf is an error.
- ``bar30_depth/Depth``: ``pressure_abs`` and ``pressure_diff`` in mbar (hPa), as the
  BlueROV2 driver copies them from MAVLink ``SCALED_PRESSURE2.press_abs/press_diff``;
  ``depth`` m; ``temperature`` deg C; ``time`` s since autopilot boot.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

from mapper.rig import Rig

OCULUS_FIRE = "sonar_oculus/msg/OculusFire"
OCULUS_PING = "sonar_oculus/msg/OculusPing"
RTI_DVL = "rti_dvl/msg/DVL"
BAR30_DEPTH = "bar30_depth/msg/Depth"
IMU = "sensor_msgs/msg/Imu"
ODOMETRY = "nav_msgs/msg/Odometry"
STRING = "std_msgs/msg/String"

MSG_DEFINITIONS: dict[str, str] = {
    OCULUS_FIRE: """\
Header header
uint8 mode
uint8 gamma
uint8 flags
float64 range
float64 gain
float64 speed_of_sound
float64 salinity
""",
    OCULUS_PING: """\
Header header
OculusFire fire_msg
uint32 ping_id
uint16 part_number
uint32 start_time
int16[] bearings
float64 range_resolution
uint32 num_ranges
uint32 num_beams
sensor_msgs/CompressedImage ping
""",
    RTI_DVL: """\
Header header
geometry_msgs/Vector3 velocity
float64 temperature
float64 altitude
float64 time
""",
    BAR30_DEPTH: """\
Header header
float32 time
float32 pressure_abs
float32 pressure_diff
float32 temperature
float32 depth
""",
}

DVL_INVALID_VELOCITY = -99.999
"""m/s; the RTI driver's value for a velocity component without bottom lock."""
DVL_INVALID_THRESHOLD = 30.0
"""m/s; a component at or beyond this magnitude is a sentinel (-99.999, -32.768), not a
measurement: no ROV moves at 30 m/s."""
MBAR_TO_PA = 100.0


@lru_cache(maxsize=2)
def typestore(ros2: bool = False) -> Typestore:
    """ROS 1 Noetic (or, with ``ros2``, ROS 2 Humble) types plus the Oculus, RTI DVL and
    Bar30 messages (cached, read-only). The same ``.msg`` text serves both: in ROS 2,
    ``Header`` resolves to the ``std_msgs/msg/Header`` without ``seq``."""
    store = get_typestore(Stores.ROS2_HUMBLE if ros2 else Stores.ROS1_NOETIC)
    types: dict = {}
    for name, text in MSG_DEFINITIONS.items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


def md5sum(msgtype: str) -> str:
    """The ROS 1 md5sum of a message type, as written in a bag's connection header."""
    return typestore().generate_msgdef(msgtype)[1]


def ros1_name(msgtype: str) -> str:
    """``pkg/msg/Name`` -> ``pkg/Name`` (the spelling of ROS 1 and of error messages)."""
    return msgtype.replace("/msg/", "/")


@dataclass(frozen=True)
class Topics:
    """Topic names of one dive log. Defaults come from the rig (:meth:`from_rig`)."""

    horizontal: str
    vertical: str
    imu: str
    dvl: str
    depth: str
    ground_truth: str
    scene: str

    @classmethod
    def from_rig(cls, rig: Rig) -> Topics:
        return cls(
            horizontal=rig.horizontal.topic,
            vertical=rig.vertical.topic,
            imu=rig.imu.topic,
            dvl=rig.dvl.topic,
            depth=rig.pressure.topic,
            ground_truth=rig.ground_truth.topic,
            scene=rig.ground_truth.scene_topic,
        )

    def expected_types(self) -> dict[str, str]:
        """Topic -> the message type the reader and writer use on it."""
        return {
            self.horizontal: OCULUS_PING,
            self.vertical: OCULUS_PING,
            self.imu: IMU,
            self.dvl: RTI_DVL,
            self.depth: BAR30_DEPTH,
            self.ground_truth: ODOMETRY,
            self.scene: STRING,
        }

    def roles(self) -> dict[str, str]:
        """Topic -> role name (``horizontal``, ``imu``, ...), for messages and tables."""
        return {
            self.horizontal: "horizontal sonar",
            self.vertical: "vertical sonar",
            self.imu: "imu",
            self.dvl: "dvl",
            self.depth: "depth",
            self.ground_truth: "ground truth",
            self.scene: "scene",
        }
