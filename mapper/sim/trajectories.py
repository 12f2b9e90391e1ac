"""Smooth vehicle trajectories ``T_map_body(t)`` for simulated inspection dives.

A trajectory is analytic: a position function and a roll/pitch/yaw function of time, both
smooth (sums of sinusoids), so every derivative exists. Velocities, accelerations and body
rates are computed from them by central differences with steps small enough that their
error (~1e-8 m/s) is far below any sensor noise.

Kinds (after the flights in McConnell, Martin & Englot, IROS 2020):

* ``orbit``: a circular-segment orbit at fixed depth around the structure. The vehicle
  swings to port and starboard along an arc while pointing at the structure, so the
  structure stays at a similar range and bearing.
* ``orbit_depths``: the same orbit while the depth moves slowly between levels.
* ``pier``: loops around the pier field at a stand-off that keeps the pilings at 3-10 m
  range, holding altitude above the sloping seabed; each loop revisits the same places, so
  loop closures exist on multi-minute dives.
* ``mooring``: the same kind of loop around the mooring field, 3-4 m outside its objects,
  panning (yaw sweep) across the field.

Speeds are 0.1-0.5 m/s with gentle yaw; small roll/pitch/heave wobbles make it realistic.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from mapper.errors import MapperError

_H_VEL = 1e-4  # s, central-difference step for first derivatives
_H_ACC = 2e-3  # s, step for second derivatives


class TrajectoryError(MapperError, ValueError):
    """A trajectory argument is invalid."""


def _times(t: np.ndarray | float) -> np.ndarray:
    t = np.atleast_1d(np.asarray(t, dtype=np.float64))
    if t.ndim != 1:
        raise TrajectoryError(f"t: expected a 1-D array of times (s), got shape {t.shape}")
    if not np.isfinite(t).all():
        raise TrajectoryError("t: contains NaN or inf")
    return t


@dataclass(frozen=True)
class Trajectory:
    """A smooth ``T_map_body(t)`` for ``0 <= t <= duration`` (defined, and smooth, beyond).

    ``position(t)`` returns (N, 3) metres in the map frame; ``rpy(t)`` returns (N, 3)
    roll, pitch, yaw (rad) with ``R_map_body = Rz(yaw) Ry(pitch) Rx(roll)``.
    """

    kind: str
    duration: float
    position: Callable[[np.ndarray], np.ndarray]
    rpy: Callable[[np.ndarray], np.ndarray]
    scene: object | None = None  # the Scene it was planned for (DVL altitude uses it)

    def rotation(self, t: np.ndarray | float) -> np.ndarray:
        """(N, 3, 3) ``R_map_body``."""
        t = _times(t)
        e = self.rpy(t)
        return Rotation.from_euler("ZYX", e[:, ::-1]).as_matrix()

    def pose(self, t: np.ndarray | float) -> np.ndarray:
        """(N, 4, 4) ``T_map_body`` at times ``t`` (s)."""
        t = _times(t)
        T = np.zeros((len(t), 4, 4))
        T[:, :3, :3] = self.rotation(t)
        T[:, :3, 3] = self.position(t)
        T[:, 3, 3] = 1.0
        return T

    def velocity_map(self, t: np.ndarray | float) -> np.ndarray:
        """(N, 3) velocity of the body origin in the map frame (m/s)."""
        t = _times(t)
        return (self.position(t + _H_VEL) - self.position(t - _H_VEL)) / (2 * _H_VEL)

    def velocity_body(self, t: np.ndarray | float) -> np.ndarray:
        """(N, 3) velocity of the body origin expressed in the body frame (m/s)."""
        t = _times(t)
        return np.einsum("nji,nj->ni", self.rotation(t), self.velocity_map(t))

    def acceleration_map(self, t: np.ndarray | float) -> np.ndarray:
        """(N, 3) acceleration of the body origin in the map frame (m/s^2)."""
        t = _times(t)
        p0, pp, pm = self.position(t), self.position(t + _H_ACC), self.position(t - _H_ACC)
        return (pp - 2 * p0 + pm) / _H_ACC**2

    def angular_velocity_body(self, t: np.ndarray | float) -> np.ndarray:
        """(N, 3) angular velocity of the body in the body frame (rad/s)."""
        t = _times(t)
        Rm, Rp = self.rotation(t - _H_VEL), self.rotation(t + _H_VEL)
        dR = np.einsum("nji,njk->nik", Rm, Rp)  # R(t-h)^T R(t+h)
        return Rotation.from_matrix(dR).as_rotvec() / (2 * _H_VEL)

    def angular_acceleration_body(self, t: np.ndarray | float) -> np.ndarray:
        """(N, 3) angular acceleration in the body frame (rad/s^2)."""
        t = _times(t)
        return (self.angular_velocity_body(t + _H_ACC) - self.angular_velocity_body(t - _H_ACC)) / (
            2 * _H_ACC
        )

    def point_kinematics(
        self, t: np.ndarray | float, offset_body: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position, velocity and acceleration (map frame, (N, 3) each) of a point fixed on
        the body at ``offset_body`` (3,) m: for sensors mounted off the body origin."""
        t = _times(t)
        r = np.asarray(offset_body, dtype=np.float64).reshape(3)

        def pos(tt: np.ndarray) -> np.ndarray:
            return self.position(tt) + self.rotation(tt) @ r

        p0 = pos(t)
        v = (pos(t + _H_VEL) - pos(t - _H_VEL)) / (2 * _H_VEL)
        a = (pos(t + _H_ACC) - 2 * p0 + pos(t - _H_ACC)) / _H_ACC**2
        return p0, v, a


def _wobble(t: np.ndarray, amp: float, period: float, phase: float) -> np.ndarray:
    return amp * np.sin(2 * np.pi * t / period + phase)


def _orbit(
    center: np.ndarray,
    radius: float,
    depth: Callable[[np.ndarray], np.ndarray],
    arc_half_rad: float,
    period_s: float,
    approach_angle: float,
    duration: float,
    kind: str,
    attitude_wobble: bool,
) -> Trajectory:
    """Arc of a circle about ``center`` swung back and forth, heading at the centre."""

    def azimuth(t: np.ndarray) -> np.ndarray:
        return approach_angle + arc_half_rad * np.sin(2 * np.pi * t / period_s)

    def position(t: np.ndarray) -> np.ndarray:
        a = azimuth(t)
        r = radius + _wobble(t, 0.08, 23.0, 0.3)
        return np.stack([center[0] + r * np.cos(a), center[1] + r * np.sin(a), depth(t)], axis=-1)

    def rpy(t: np.ndarray) -> np.ndarray:
        yaw = azimuth(t) + np.pi + _wobble(t, np.deg2rad(4.0), 17.0, 1.1)
        w = 1.0 if attitude_wobble else 0.0
        roll = w * _wobble(t, np.deg2rad(1.5), 7.3, 0.2)
        pitch = w * _wobble(t, np.deg2rad(1.0), 9.1, 2.0)
        return np.stack([roll, pitch, yaw], axis=-1)

    return Trajectory(kind, float(duration), position, rpy)


def make_trajectory(kind: str, scene, duration: float, **kw) -> Trajectory:
    """A built-in trajectory for ``scene`` (a :class:`~mapper.sim.scenes.Scene`).

    ``kind`` is ``"orbit"``, ``"orbit_depths"``, ``"pier"`` or ``"mooring"``. Keywords (all optional):

    * orbit / orbit_depths: ``radius`` (m, default 3.0: the structure at ~3 m in the 5 m
      tank image), ``depth`` (m, positive down; default 1.0), ``arc_deg`` (full arc swept, default 70), ``period_s`` (one swing to port
      and back, default 60), ``approach_deg`` (azimuth of the arc centre seen from the
      structure, default 180 i.e. the vehicle sits at -x looking +x);
      orbit_depths also ``depth_range`` ((shallow, deep) m, default (1.0, 2.4)) and
      ``depth_period_s`` (default 90).
    * pier: ``standoff`` (m from the field centre, default 8.5; the loop is an ellipse
      of semi-axes standoff and 0.8 standoff), ``altitude`` (m above the floor plane,
      default 1.0: the vehicle holds altitude over the sloping river bed, so the level
      horizontal sonar, whose lower beams look 10 deg down, has the seabed in view from
      about 5-8 m out all the way round), or instead ``depth`` (m, a fixed depth; the
      default without a floor is 3.7), ``speed`` (m/s along the loop, default 0.3) and
      ``sweep_deg`` / ``sweep_period_s`` (a yaw sweep about the look-at heading, default
      0 deg / 30 s), ``start_deg`` (where on the loop the dive starts: the angle about the
      field centre, default 180 i.e. at -x) and ``direction`` (+1 anticlockwise seen from
      above, the default, or -1): the dives of one survey campaign start at different
      places and headings.
    * mooring: the same loop around the mooring field (semi-axes standoff, default 7.0,
      and 6/7 standoff: 3-4 m outside the outermost objects), at ``altitude`` 1.0 m by
      default, with a +-20 deg yaw sweep so the vertical sonar's 20 deg fan passes over
      the objects on the floor ahead, which lie below the horizontal sonar's fan.
    * all: ``attitude_wobble`` (default True): small roll/pitch oscillations.
    """
    from mapper.sim.scenes import structure_center

    if not (np.isfinite(duration) and duration > 0):
        raise TrajectoryError(f"duration: must be a positive number of seconds (got {duration})")
    c = structure_center(scene)
    wobble = bool(kw.pop("attitude_wobble", True))
    if kind in ("orbit", "orbit_depths"):
        radius = float(kw.pop("radius", 3.0))
        arc = np.deg2rad(float(kw.pop("arc_deg", 70.0)))
        period = float(kw.pop("period_s", 60.0))
        approach = np.deg2rad(float(kw.pop("approach_deg", 180.0)))
        d0 = float(kw.pop("depth", 1.0))
        if kind == "orbit":

            def depth_fn(t: np.ndarray) -> np.ndarray:
                return -d0 + _wobble(t, 0.03, 13.0, 0.7)

        else:
            shallow, deep = kw.pop("depth_range", (1.0, 2.4))
            shallow, deep = float(shallow), float(deep)
            dperiod = float(kw.pop("depth_period_s", 90.0))

            def depth_fn(t: np.ndarray) -> np.ndarray:
                mid, amp = 0.5 * (shallow + deep), 0.5 * (deep - shallow)
                return -(mid - amp * np.cos(2 * np.pi * t / dperiod))

        if kw:
            raise TrajectoryError(f"{sorted(kw)[0]}: unknown keyword for trajectory {kind!r}")
        if radius <= 0 or period <= 0:
            raise TrajectoryError("radius, period_s: must be positive")
        traj = _orbit(c, radius, depth_fn, arc / 2, period, approach, duration, kind, wobble)
        return Trajectory(traj.kind, traj.duration, traj.position, traj.rpy, scene)
    if kind in ("pier", "mooring"):
        pier = kind == "pier"
        standoff = float(kw.pop("standoff", 8.5 if pier else 7.0))
        depth = kw.pop("depth", None)
        altitude = float(kw.pop("altitude", 1.0))
        speed = float(kw.pop("speed", 0.3))
        sweep = np.deg2rad(float(kw.pop("sweep_deg", 0.0 if pier else 20.0)))
        sweep_period = float(kw.pop("sweep_period_s", 30.0))
        start = np.deg2rad(float(kw.pop("start_deg", 180.0)))
        direction = kw.pop("direction", 1)
        if direction not in (1, -1):
            raise TrajectoryError(f"direction: must be +1 or -1 (got {direction!r})")
        if kw:
            raise TrajectoryError(f"{sorted(kw)[0]}: unknown keyword for trajectory {kind!r}")
        if standoff <= 0 or speed <= 0 or altitude <= 0 or sweep_period <= 0:
            raise TrajectoryError("standoff, speed, altitude, sweep_period_s: must be positive")
        floor_z = _floor_plane(scene)
        if depth is not None or floor_z is None:
            d0 = 3.7 if depth is None else float(depth)

            def height(xy: np.ndarray) -> np.ndarray:
                return np.full(len(xy), -d0)

        else:

            def height(xy: np.ndarray) -> np.ndarray:
                return floor_z(xy) + altitude

        traj = _loop(c, standoff, 0.8 * standoff if pier else 6.0 / 7.0 * standoff, speed,
                     height, sweep, sweep_period, wobble, kind, duration,
                     start, direction)  # fmt: skip
        return Trajectory(kind, float(duration), traj.position, traj.rpy, scene)
    raise TrajectoryError(
        f"trajectory: unknown kind {kind!r}; choose one of "
        "['orbit', 'orbit_depths', 'pier', 'mooring']"
    )


def _floor_plane(scene) -> Callable[[np.ndarray], np.ndarray] | None:
    """Height z(xy) (m) of the scene's floor plane (its ``role == "floor"`` half space,
    relief ignored), or None without a floor."""
    for p in getattr(scene, "primitives", ()):
        if getattr(p, "role", None) == "floor" and getattr(p, "kind", "") == "halfspace":
            n = np.asarray(p.normal, dtype=float)
            if n[2] > 0.5:

                def z(xy: np.ndarray, n=n, off=float(p.offset)) -> np.ndarray:
                    return (off - xy[:, 0] * n[0] - xy[:, 1] * n[1]) / n[2]

                return z
    return None


def _loop(
    c: np.ndarray,
    a: float,
    b: float,
    speed: float,
    height: Callable[[np.ndarray], np.ndarray],
    sweep: float,
    sweep_period: float,
    wobble: bool,
    kind: str,
    duration: float,
    start: float = np.pi,
    direction: int = 1,
) -> Trajectory:
    """An ellipse (semi-axes ``a`` along x, ``b`` along y, m) around ``c`` at mean speed
    ``speed`` (m/s), heading at ``c`` with a yaw sweep of +-``sweep`` (rad): every loop
    passes the same places. It starts at the ellipse angle ``start`` (rad) and runs
    anticlockwise (``direction`` +1) or clockwise (-1). ``height(xy)`` gives z (m): a fixed
    depth, or the floor plane
    plus an altitude (the pilot holds altitude on the DVL; a plane keeps it smooth)."""
    perimeter = np.pi * (3 * (a + b) - np.sqrt((3 * a + b) * (a + 3 * b)))
    omega = direction * 2 * np.pi * speed / perimeter

    def position(t: np.ndarray) -> np.ndarray:
        s = start + omega * t
        xy = np.stack([c[0] + a * np.cos(s), c[1] + b * np.sin(s)], axis=-1)
        z = height(xy) + _wobble(t, 0.05, 19.0, 0.4)
        return np.concatenate([xy, z[:, None]], axis=-1)

    def rpy(t: np.ndarray) -> np.ndarray:
        p = position(t)
        # Look at the centre; the angle is unwrapped analytically by following s.
        s = start + omega * t
        look = np.arctan2(c[1] - p[:, 1], c[0] - p[:, 0])
        base = s + np.pi
        yaw = base + np.angle(np.exp(1j * (look - base))) + _wobble(t, np.deg2rad(5), 21, 0)
        yaw = yaw + sweep * np.sin(2 * np.pi * t / sweep_period)
        w = 1.0 if wobble else 0.0
        roll = w * _wobble(t, np.deg2rad(2.0), 6.7, 0.5)
        pitch = w * _wobble(t, np.deg2rad(1.5), 8.3, 1.7)
        return np.stack([roll, pitch, yaw], axis=-1)

    return Trajectory(kind, float(duration), position, rpy)
