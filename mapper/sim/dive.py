"""Whole simulated dives: a scene, a trajectory, navigation sensors and sonar frame pairs.

The built-in dives reproduce the three setups of McConnell, Martin & Englot, "Fusing
Concurrent Orthogonal Wide-aperture Sonar Images for Dense Underwater 3D Reconstruction"
(IROS 2020): the tank piling (5 m range, sonars 20 deg down, circular-segment orbit at
fixed depth), the blowout-preventer mock-up (5 m, level, orbits at several depths) and the
pier pilings in the field (10 m, level, fixed depth; here looped so it revisits places).

Everything is deterministic given ``spec.seed``: every sensor, every sensor clock and every
ping draws from its own generator seeded by ``(seed, stream[, frame index])``, so frames can
be generated in any order and a change to one stream leaves the others untouched.

Timing follows ``spec.clocks`` (:mod:`mapper.sim.clocks`). The ``"legacy"`` profile (the
default) is one shared clock: navigation samples at the rig rates from t = 0, horizontal
pings at ``(k + 0.5) / sonar_rate_hz`` and vertical pings ``vertical_delay_s`` later, every
stamp the true time, exactly as before independent clocks existed. ``"realistic"`` gives each
device its own rate, start offset, latency, stamp jitter and lost messages; the two sonars
ping independently, and the frames are the pings that the log reader's approximate time
synchroniser pairs (:func:`mapper.logs.reader.match_pairs`, slop ``rig.pair_slop_s``), so a
recorded dive reads back as the same frames. Each image is rendered at its own sonar's true
ping time and carries its logged (host) stamp; :class:`SimFrame` keeps both.
"""

from __future__ import annotations

import dataclasses
import heapq
import math
import multiprocessing as mp
from collections import deque
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

import numpy as np

from mapper.measurements import DepthSample, DvlSample, ImuSample, PoseSample
from mapper.rig import Rig, default_rig
from mapper.sim.clocks import CLOCK_PROFILES, LEGACY, ClockProfile, clock_profile
from mapper.sim.nav_sensors import ground_truth, simulate_depth, simulate_dvl, simulate_imu
from mapper.sim.scenes import SCENE_NAMES, Scene, make_scene
from mapper.sim.sonar_model import ImageModel, PixelTruth, SimError, quantise, render_power
from mapper.sim.trajectories import Trajectory, make_trajectory
from mapper.sonar import PolarImage, SonarPair

# Generator stream ids (the second seed word).
_STREAM_IMU, _STREAM_DVL, _STREAM_DEPTH = 1, 2, 3
_STREAM_HORIZONTAL, _STREAM_VERTICAL = 10, 11
_STREAM_CLOCK = {"imu": 20, "dvl": 21, "depth": 22, "horizontal": 23, "vertical": 24}


@dataclass(frozen=True)
class DiveSpec:
    """What to simulate. ``pitch_deg`` is the sonar pair's grazing angle (positive down);
    ``preset`` the rig's range preset (``"tank"`` 5 m / 1 cm, ``"field"`` 10 m / 2 cm).
    ``clocks`` is the timing: a profile name (``"legacy"``, ``"realistic"``) or a
    :class:`~mapper.sim.clocks.ClockProfile`. With ``"legacy"`` the vertical sonar pings
    ``vertical_delay_s`` after the horizontal one; other profiles set both sonars' clocks
    (``sonar_rate_hz`` is the horizontal one's nominal rate in the named profiles).
    ``start_deg``, ``direction`` and ``standoff_m`` place a loop dive (pier, mooring) on its
    loop: where it starts (deg about the field centre), which way it goes (+1 / -1) and how
    far out (m); None keeps the trajectory's defaults."""

    scene: str
    trajectory: str
    duration_s: float
    preset: str
    pitch_deg: float
    sonar_rate_hz: float = 5.0
    vertical_delay_s: float = 0.01
    seed: int = 0
    floor: bool = True
    walls: bool = False
    surface: bool = True
    ground_truth_rate_hz: float = 50.0
    clocks: str | ClockProfile = LEGACY
    start_deg: float | None = None
    direction: int = 1
    standoff_m: float | None = None

    def trajectory_options(self) -> dict:
        """The keywords of :func:`~mapper.sim.trajectories.make_trajectory` this spec sets."""
        options = {
            "start_deg": self.start_deg,
            "direction": None if self.direction == 1 else self.direction,
            "standoff": self.standoff_m,
        }
        return {k: v for k, v in options.items() if v is not None}

    def __post_init__(self) -> None:
        if isinstance(self.clocks, dict):  # as recorded by dataclasses.asdict in a dive log
            object.__setattr__(self, "clocks", ClockProfile.from_dict(self.clocks))
        if isinstance(self.clocks, str):
            if self.clocks not in CLOCK_PROFILES:
                raise SimError(
                    f"clocks: unknown clock profile {self.clocks!r}; choose one of "
                    f"{list(CLOCK_PROFILES)} or pass a ClockProfile"
                )
        elif not isinstance(self.clocks, ClockProfile):
            raise SimError(
                f"clocks: expected a profile name or a ClockProfile, got "
                f"{type(self.clocks).__name__}"
            )
        if self.scene not in SCENE_NAMES:
            raise SimError(
                f"scene: unknown scene {self.scene!r}; choose one of {list(SCENE_NAMES)}"
            )
        if not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise SimError(f"duration_s: must be a positive number (got {self.duration_s})")
        if not (math.isfinite(self.sonar_rate_hz) and self.sonar_rate_hz > 0):
            raise SimError(f"sonar_rate_hz: must be positive (got {self.sonar_rate_hz})")
        if not 0 <= self.vertical_delay_s < 1.0 / self.sonar_rate_hz:
            raise SimError(
                f"vertical_delay_s: must be in [0, 1 / sonar_rate_hz) (got {self.vertical_delay_s})"
            )
        if not -90 <= self.pitch_deg <= 90:
            raise SimError(f"pitch_deg: must be within [-90, 90] (got {self.pitch_deg})")
        if int(self.seed) != self.seed or self.seed < 0:
            raise SimError(f"seed: must be a non-negative integer (got {self.seed})")
        if self.trajectory_options() and self.trajectory not in ("pier", "mooring"):
            raise SimError(
                f"start_deg, direction, standoff_m: only loop dives (pier, mooring) have "
                f"them, not the {self.trajectory!r} trajectory"
            )
        if self.direction not in (1, -1):
            raise SimError(f"direction: must be +1 or -1 (got {self.direction})")
        if self.standoff_m is not None and not (
            math.isfinite(self.standoff_m) and self.standoff_m > 0
        ):
            raise SimError(
                f"standoff_m: must be a positive number of metres (got {self.standoff_m})"
            )
        if self.start_deg is not None and not math.isfinite(self.start_deg):
            raise SimError(f"start_deg: must be a finite angle in degrees (got {self.start_deg})")


DIVES: dict[str, DiveSpec] = {
    "piling": DiveSpec("piling", "orbit", 120.0, "tank", 20.0),
    "bop": DiveSpec("bop", "orbit_depths", 180.0, "tank", 0.0),
    "pier": DiveSpec("pier", "pier", 360.0, "field", 0.0),
    # A mooring field (lines of 1.5-5 cm, buoys, anchor blocks and debris on a sloping,
    # uneven seabed): one loop past it, back to the start.
    "mooring": DiveSpec("mooring", "mooring", 150.0, "field", 0.0),
}


@dataclass
class SimFrame:
    """One simulated sonar pair with its truth. ``stamp`` is the horizontal ping's logged
    stamp (s, what the pipeline sees; ``pair.vertical.stamp`` the vertical one's);
    ``true_time_h`` / ``true_time_v`` are each sonar's true ping time (s) and the poses the
    true ``T_map_body`` there. With the legacy clocks stamps and true times are equal. The
    truths are None when the frame was generated with ``truth=False``."""

    index: int
    stamp: float
    pair: SonarPair
    truth_h: PixelTruth | None
    truth_v: PixelTruth | None
    T_map_body_h: np.ndarray
    T_map_body_v: np.ndarray
    true_time_h: float = math.nan
    true_time_v: float = math.nan


@dataclass
class FramePower:
    """One frame before the display: the logged stamps (s) and detected power (float32
    (n_ranges, n_beams)) of the horizontal and the vertical ping, their sonars, and the
    truth of :class:`SimFrame`."""

    index: int
    stamps: tuple[float, float]
    powers: tuple[np.ndarray, np.ndarray]
    sonars: tuple
    truth_h: PixelTruth | None
    truth_v: PixelTruth | None
    T_map_body_h: np.ndarray
    T_map_body_v: np.ndarray
    true_time_h: float
    true_time_v: float

    def displayed(self, model: ImageModel) -> SimFrame:
        """The frame as the sonars' displays under ``model``'s gain and gamma show it."""
        images = [
            PolarImage(
                quantise(p, model),
                s.ranges,
                s.bearings,
                stamp=t,
                vertical_aperture=s.vertical_aperture_rad,
            )
            for p, s, t in zip(self.powers, self.sonars, self.stamps, strict=True)
        ]
        return SimFrame(
            self.index,
            self.stamps[0],
            SonarPair(*images),
            self.truth_h,
            self.truth_v,
            self.T_map_body_h,
            self.T_map_body_v,
            self.true_time_h,
            self.true_time_v,
        )


@dataclass(frozen=True)
class PingSchedule:
    """The frames' ping times (s), each (n_frames,): true and logged (host) times of the
    horizontal and the vertical ping of every frame."""

    true_h: np.ndarray
    stamp_h: np.ndarray
    true_v: np.ndarray
    stamp_v: np.ndarray


class SimulatedDive:
    """A dive: ``spec``, the ``rig`` (preset and pitch applied), ``scene``, ``trajectory``,
    the navigation streams ``imu``, ``dvl``, ``depth``, ``ground_truth`` (lists in time
    order) and the sonar frames, generated one at a time by :meth:`frames`."""

    def __init__(self, spec: DiveSpec, rig: Rig, image_model: ImageModel | None = None):
        self.spec = spec
        self.rig = rig.with_preset(spec.preset).with_pitch(math.radians(spec.pitch_deg))
        self.image_model = image_model or ImageModel()
        self.scene: Scene = make_scene(
            spec.scene, floor=spec.floor, walls=spec.walls, surface=spec.surface
        )
        self.trajectory: Trajectory = make_trajectory(
            spec.trajectory, self.scene, spec.duration_s, **spec.trajectory_options()
        )
        seed = int(spec.seed)
        r = self.rig
        self.clocks: ClockProfile = (
            clock_profile(
                spec.clocks,
                r.imu.rate_hz,
                r.dvl.rate_hz,
                r.pressure.rate_hz,
                spec.sonar_rate_hz,
                spec.vertical_delay_s,
            )
            if isinstance(spec.clocks, str)
            else spec.clocks
        )

        def clock_rng(role: str) -> np.random.Generator:
            return np.random.default_rng([seed, _STREAM_CLOCK[role]])

        c = self.clocks
        self.imu: list[ImuSample] = simulate_imu(
            self.trajectory,
            r,
            np.random.default_rng([seed, _STREAM_IMU]),
            c.imu,
            clock_rng("imu"),
        )
        self.dvl: list[DvlSample] = simulate_dvl(
            self.trajectory,
            r,
            np.random.default_rng([seed, _STREAM_DVL]),
            c.dvl,
            clock_rng("dvl"),
        )
        self.depth: list[DepthSample] = simulate_depth(
            self.trajectory,
            r,
            np.random.default_rng([seed, _STREAM_DEPTH]),
            c.depth,
            clock_rng("depth"),
        )
        self.pings: PingSchedule = self._schedule(clock_rng)
        self.ground_truth: list[PoseSample] = ground_truth(
            self.trajectory, spec.ground_truth_rate_hz
        )

    def _schedule(self, clock_rng) -> PingSchedule:
        spec, c = self.spec, self.clocks
        if c.is_legacy:
            # The legacy expression, kept verbatim so that old dives regenerate bit for bit
            # (offset + k / rate differs from it by float rounding).
            n = int(math.floor(spec.duration_s * spec.sonar_rate_hz + 1e-9))
            t = (np.arange(n) + 0.5) / spec.sonar_rate_hz
            t = t[t + spec.vertical_delay_s <= spec.duration_s]
            tv = t + spec.vertical_delay_s
            return PingSchedule(t, t.copy(), tv, tv.copy())
        from mapper.logs.reader import match_pairs  # lazily: the log reader pulls in rosbags

        h = c.horizontal.sample(spec.duration_s, clock_rng("horizontal"))
        v = c.vertical.sample(spec.duration_s, clock_rng("vertical"))
        ih, iv = np.flatnonzero(h.delivered), np.flatnonzero(v.delivered)
        pairs = match_pairs(h.stamp_s[ih], v.stamp_s[iv], self.rig.pair_slop_s)
        i = ih[np.array([p[0] for p in pairs], dtype=int)]
        j = iv[np.array([p[1] for p in pairs], dtype=int)]
        return PingSchedule(h.true_s[i], h.stamp_s[i], v.true_s[j], v.stamp_s[j])

    @property
    def frame_stamps(self) -> np.ndarray:
        """Logged horizontal ping stamps (s) of the frames, increasing; with the legacy
        clocks ``(k + 0.5) / sonar_rate_hz`` inside the dive (also the true times)."""
        return self.pings.stamp_h

    @property
    def n_frames(self) -> int:
        return len(self.frame_stamps)

    def frame(self, index: int, truth: bool = True) -> SimFrame:
        """Frame ``index`` alone (deterministic, independent of any other frame).
        ``truth=False`` skips the per-pixel truth (faster; the images are the same)."""
        return self.frame_power(index, truth).displayed(self.image_model)

    def frame_power(self, index: int, truth: bool = True) -> FramePower:
        """Frame ``index`` before the display: each sonar's detected power, so that
        :meth:`FramePower.displayed` shows the same pings under any display setting."""
        pings = self.pings
        if not 0 <= index < len(pings.stamp_h):
            raise SimError(f"index: must be in [0, {len(pings.stamp_h)}) (got {index})")
        t_h, t_v = float(pings.true_h[index]), float(pings.true_v[index])
        # each image from its own sonar's pose at its own true ping time
        T_h, T_v = self.trajectory.pose(np.array([t_h, t_v]))
        seed = int(self.spec.seed)
        power_h, truth_h = render_power(
            self.scene,
            T_h @ self.rig.T_body_horizontal,
            self.rig.horizontal,
            np.random.default_rng([seed, _STREAM_HORIZONTAL, index]),
            model=self.image_model,
            truth=truth,
        )
        power_v, truth_v = render_power(
            self.scene,
            T_v @ self.rig.T_body_vertical,
            self.rig.vertical,
            np.random.default_rng([seed, _STREAM_VERTICAL, index]),
            model=self.image_model,
            truth=truth,
        )
        return FramePower(
            index,
            (float(pings.stamp_h[index]), float(pings.stamp_v[index])),
            (power_h, power_v),
            (self.rig.horizontal, self.rig.vertical),
            truth_h,
            truth_v,
            T_h,
            T_v,
            t_h,
            t_v,
        )

    def frames(
        self, progress: bool = False, workers: int = 1, truth: bool = True
    ) -> Iterator[SimFrame]:
        """All frames in time order, generated lazily (never all images in memory).

        ``workers > 1`` renders frames in that many forked processes (Linux/macOS), at most
        ``2 * workers`` frames ahead of the consumer; the frames are identical to the
        sequential ones, since each frame has its own generator."""
        n = self.n_frames
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=n, desc=f"simulating {self.spec.scene}", unit="frame")
        try:
            if workers <= 1 or n < 2 or "fork" not in mp.get_all_start_methods():
                for k in range(n):
                    yield self.frame(k, truth)
                    if bar is not None:
                        bar.update(1)
                return
            ctx = mp.get_context("fork")
            with ProcessPoolExecutor(
                int(workers), mp_context=ctx, initializer=_set_worker_dive, initargs=(self,)
            ) as pool:
                pending: deque = deque()
                next_k = 0
                while next_k < n or pending:
                    while next_k < n and len(pending) < 2 * int(workers):
                        pending.append(pool.submit(_worker_frame, next_k, truth))
                        next_k += 1
                    yield pending.popleft().result()
                    if bar is not None:
                        bar.update(1)
        finally:
            if bar is not None:
                bar.close()

    def nav_samples(self) -> Iterator[ImuSample | DvlSample | DepthSample]:
        """IMU, DVL and depth samples merged in stamp order."""
        return heapq.merge(self.imu, self.dvl, self.depth, key=lambda s: s.stamp)


_WORKER_DIVE: SimulatedDive | None = None


def _set_worker_dive(dive: SimulatedDive) -> None:
    global _WORKER_DIVE
    _WORKER_DIVE = dive


def _worker_frame(index: int, truth: bool) -> SimFrame:
    assert _WORKER_DIVE is not None
    return _WORKER_DIVE.frame(index, truth)


def simulate_dive(
    spec: DiveSpec | str,
    rig: Rig | None = None,
    image_model: ImageModel | None = None,
    **overrides,
) -> SimulatedDive:
    """Simulate a dive: a :class:`DiveSpec` or the name of a built-in one (``DIVES``), with
    field overrides, e.g. ``simulate_dive("pier", duration_s=60, seed=3)``. ``rig`` defaults
    to the built-in BlueROV2 Heavy; the spec's preset and pitch are applied to it."""
    if isinstance(spec, str):
        if spec not in DIVES:
            raise SimError(f"spec: unknown dive {spec!r}; choose one of {sorted(DIVES)}")
        spec = DIVES[spec]
    if not isinstance(spec, DiveSpec):
        raise SimError(f"spec: expected a DiveSpec or a dive name, got {type(spec).__name__}")
    names = {f.name for f in dataclasses.fields(DiveSpec)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise SimError(f"{unknown[0]}: not a DiveSpec field; fields are {sorted(names)}")
    spec = dataclasses.replace(spec, **overrides)
    return SimulatedDive(spec, rig if rig is not None else default_rig(), image_model)
