"""Sensor clocks: when each simulated device samples, and what stamp its message carries.

Real devices do not share a clock. Each samples at its own rate from its own start time; its
message reaches the host some time later (a constant ``latency_s`` for transfer and
processing, plus a random scheduling delay up to ``jitter_s``) and the host stamps it on
arrival; some messages never arrive. :class:`SensorClock` models one device this way and
:meth:`SensorClock.sample` returns the true sample times (the simulator evaluates the
trajectory there) and the host stamps (what the log carries)::

    stamp = true sample time + latency_s + U(0, jitter_s)

A :class:`ClockProfile` gives the five devices of the rig (IMU, DVL, depth, horizontal and
vertical sonar) their clocks:

* ``"legacy"``: one shared clock, the simulator's behaviour before independent clocks.
  Navigation sensors sample at their rig rate from t = 0, the horizontal sonar at
  ``(k + 0.5) / sonar_rate_hz``, the vertical one ``vertical_delay_s`` later; stamps are true
  times. Dives made with it are bit-for-bit those of earlier versions.
* ``"realistic"``: independent free-running clocks with start offsets, per-device latency
  and jitter, DVL ping-time jitter and lost messages, and a vertical sonar that runs at its
  own rate, so the two pings of a pair are up to half a ping period apart and the pipeline's
  approximate time synchroniser (``rig.pair_slop_s``) has to pair them.

Latency is not compensated anywhere per device. The rig's ``nav_time_offset_s`` is one
constant added to every navigation stamp (sonar time = nav stamp + offset), applied by the
navigation stage; the simulator writes nav stamps as ``stamp - nav_time_offset_s`` so that
this offset cancels. What is left after it is each device's own latency and jitter: a rig
whose navigation latency differs from the sonars' by a known constant can absorb the
difference in ``nav_time_offset_s``; per-device differences remain as timing error.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from mapper.sim.sonar_model import SimError

#: Largest period jitter, as a fraction of the period: keeps true sample times in order.
MAX_PERIOD_JITTER = 0.25


@dataclass(frozen=True)
class ClockSamples:
    """The samples of one device over a dive: ``true_s`` (N,) true sample times (s, dive
    time), ``stamp_s`` (N,) host stamps (s), and ``delivered`` (N,) bool, False where the
    message was lost on the way (the device still sampled: its noise processes advance)."""

    true_s: np.ndarray
    stamp_s: np.ndarray
    delivered: np.ndarray


@dataclass(frozen=True)
class SensorClock:
    """One device's timing.

    ``rate_hz``: nominal sample rate. ``offset_s``: true time of the first sample (s >= 0;
    sample k is nominally at ``offset_s + k / rate_hz``, computed as numpy's ``arange``
    does). ``period_jitter_s``: std (s) of each true sample time about its nominal time,
    not accumulating (a DVL ping cycle follows the bottom range), clipped to
    ``MAX_PERIOD_JITTER`` periods. ``latency_s``: constant delay (s) from the sample to the
    host's stamp. ``jitter_s``: the host's extra stamping delay, uniform in ``[0, jitter_s)``
    (scheduling only ever delays). ``dropout_prob``: chance that a message is lost.
    """

    rate_hz: float
    offset_s: float = 0.0
    latency_s: float = 0.0
    jitter_s: float = 0.0
    period_jitter_s: float = 0.0
    dropout_prob: float = 0.0

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise SimError(f"SensorClock.{f.name}: must be a finite number (got {v!r})")
        if self.rate_hz <= 0:
            raise SimError(f"SensorClock.rate_hz: must be > 0 Hz (got {self.rate_hz})")
        for name in ("offset_s", "latency_s", "jitter_s", "period_jitter_s"):
            if getattr(self, name) < 0:
                raise SimError(
                    f"SensorClock.{name}: must be >= 0 s (got {getattr(self, name)}); a host "
                    "stamps a message after the sample, and the first sample is at t >= 0"
                )
        if self.period_jitter_s > MAX_PERIOD_JITTER / self.rate_hz:
            raise SimError(
                f"SensorClock.period_jitter_s: must be at most {MAX_PERIOD_JITTER} periods "
                f"({MAX_PERIOD_JITTER / self.rate_hz:.4g} s at {self.rate_hz} Hz; got "
                f"{self.period_jitter_s}), so that samples stay in order"
            )
        if not 0 <= self.dropout_prob < 1:
            raise SimError(f"SensorClock.dropout_prob: must be in [0, 1) (got {self.dropout_prob})")

    @property
    def is_ideal(self) -> bool:
        """True when the clock draws nothing at random (regular samples, all delivered,
        stamps = true times + latency)."""
        return self.jitter_s == 0 and self.period_jitter_s == 0 and self.dropout_prob == 0

    def nominal_times(self, duration_s: float) -> np.ndarray:
        """Nominal sample times (s) in ``[offset_s, duration_s]``."""
        return np.arange(self.offset_s, duration_s + 1e-9, 1.0 / self.rate_hz)

    def sample(self, duration_s: float, rng: np.random.Generator | None = None) -> ClockSamples:
        """The device's samples over a dive of ``duration_s`` (s). ``rng`` is needed only
        when the clock has jitter or dropouts (:attr:`is_ideal` False); draws are made in a
        fixed order (period jitter, stamp jitter, dropouts), each for every nominal sample."""
        if not (math.isfinite(duration_s) and duration_s > 0):
            raise SimError(f"duration_s: must be a positive number of seconds (got {duration_s})")
        t = self.nominal_times(duration_s)
        n = len(t)
        if not self.is_ideal and not isinstance(rng, np.random.Generator):
            raise SimError(
                "rng: a clock with jitter or dropouts needs a numpy Generator "
                f"(got {type(rng).__name__})"
            )
        if self.period_jitter_s > 0:
            lim = MAX_PERIOD_JITTER / self.rate_hz
            t = t + np.clip(rng.normal(0.0, self.period_jitter_s, n), -lim, lim)
        delay = np.full(n, self.latency_s)
        if self.jitter_s > 0:
            delay = delay + rng.uniform(0.0, self.jitter_s, n)
        delivered = np.ones(n, dtype=bool)
        if self.dropout_prob > 0:
            delivered = rng.uniform(0.0, 1.0, n) >= self.dropout_prob
        # the trajectory is defined on [0, duration]: samples jittered outside it do not exist
        inside = (t >= 0.0) & (t <= duration_s + 1e-9)
        stamps = t + delay  # t + 0.0 is t exactly: an ideal clock stamps true times
        return ClockSamples(t[inside], stamps[inside], delivered[inside])


@dataclass(frozen=True)
class ClockProfile:
    """The clocks of the rig's five devices, with the profile ``name`` (``"legacy"``,
    ``"realistic"`` or a user's own). Build the named ones with :func:`clock_profile`."""

    name: str
    imu: SensorClock
    dvl: SensorClock
    depth: SensorClock
    horizontal: SensorClock
    vertical: SensorClock

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise SimError(f"ClockProfile.name: must be a non-empty string (got {self.name!r})")
        for role in ("imu", "dvl", "depth", "horizontal", "vertical"):
            c = getattr(self, role)
            if not isinstance(c, SensorClock):
                raise SimError(
                    f"ClockProfile.{role}: expected a SensorClock, got {type(c).__name__}"
                )

    @property
    def is_legacy(self) -> bool:
        return self.name == LEGACY

    @classmethod
    def from_dict(cls, data: dict) -> ClockProfile:
        """Inverse of ``dataclasses.asdict`` (as recorded in a dive log's scene record)."""
        kw = {k: SensorClock(**v) if isinstance(v, dict) else v for k, v in data.items()}
        return cls(**kw)


LEGACY = "legacy"
REALISTIC = "realistic"
CLOCK_PROFILES = (LEGACY, REALISTIC)


def clock_profile(
    name: str,
    imu_rate_hz: float,
    dvl_rate_hz: float,
    depth_rate_hz: float,
    sonar_rate_hz: float,
    vertical_delay_s: float = 0.0,
) -> ClockProfile:
    """The named profile (``CLOCK_PROFILES``) for a rig's nominal rates (Hz) and the dive's
    sonar rate (see the module docstring). ``vertical_delay_s`` is the legacy profile's
    vertical-after-horizontal ping delay (s); the realistic profile does not use it."""
    if name == LEGACY:
        return ClockProfile(
            LEGACY,
            imu=SensorClock(imu_rate_hz),
            dvl=SensorClock(dvl_rate_hz),
            depth=SensorClock(depth_rate_hz),
            # The legacy ping times are (k + 0.5) / rate, which these clocks give up to
            # float rounding; the simulator keeps that exact formula for this profile.
            horizontal=SensorClock(sonar_rate_hz, offset_s=0.5 / sonar_rate_hz),
            vertical=SensorClock(sonar_rate_hz, offset_s=0.5 / sonar_rate_hz + vertical_delay_s),
        )
    if name == REALISTIC:
        # A BlueROV2-like vehicle as logged on its host. Start offsets are arbitrary but
        # off every other device's sample grid; latencies and jitters are typical of the
        # links: IMU over serial (~2 ms), DVL ensembles sent after processing over
        # Ethernet (tens of ms, ping times follow the bottom range), depth relayed by the
        # autopilot over MAVLink, sonar images of ~100 kB over Ethernet.
        return ClockProfile(
            REALISTIC,
            imu=SensorClock(
                imu_rate_hz, offset_s=0.0013, latency_s=0.002, jitter_s=0.001, dropout_prob=0.001
            ),
            dvl=SensorClock(
                dvl_rate_hz,
                offset_s=0.137,
                latency_s=0.05,
                jitter_s=0.005,
                period_jitter_s=min(0.02, MAX_PERIOD_JITTER / dvl_rate_hz),
                dropout_prob=0.02,
            ),
            depth=SensorClock(
                depth_rate_hz, offset_s=0.061, latency_s=0.02, jitter_s=0.01, dropout_prob=0.01
            ),
            horizontal=SensorClock(sonar_rate_hz, offset_s=0.083, latency_s=0.04, jitter_s=0.005),
            # not triggered by the horizontal one: free-running 7 % faster (a shorter range
            # setting), so its pings slide through the horizontal ones' period
            vertical=SensorClock(
                1.07 * sonar_rate_hz, offset_s=0.131, latency_s=0.04, jitter_s=0.005
            ),
        )
    raise SimError(f"clocks: unknown clock profile {name!r}; choose one of {list(CLOCK_PROFILES)}")
