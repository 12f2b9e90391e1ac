"""Two heads at once: pings of the horizontal and the vertical sonar paired by time, live.

:func:`mapper.logs.reader.match_pairs` pairs a log: a horizontal and a vertical ping that
are each other's nearest in time, within a slop. Whether two pings are each other's
nearest depends only on the pings within their own time difference ``d``, so
:class:`OnlinePairer` knows the answer for a pair as soon as the vertical stream has
passed ``t_h + d`` and the horizontal one ``t_v + d``: it decides exactly as the log
reader will on the recording, about ``d`` + one ping period after the pings. A stream's
position is its newest stamp, or, with ``arrival_s``, at least ``now - arrival_s`` (a head
that is silent or unplugged sends nothing older), so the pings of the head still running
are decided while the other one is away. Pings left without a partner are counted and
handed out as :class:`UnpairedPing` (a recording keeps them: the log reader leaves them
unpaired too).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from mapper.devices.driver import DeviceError, DeviceHealth
from mapper.devices.oculus_driver import OculusDriver, OculusPing
from mapper.logs.reader import DiveLog, nearest
from mapper.sonar import PolarImage, SonarPair


def _pair(h: PolarImage, v: PolarImage) -> SonarPair:
    if v.shape != h.shape:
        v = DiveLog._resize_like(v, h)  # the reader's own resampling
    return SonarPair(horizontal=h, vertical=v)


@dataclass(frozen=True)
class UnpairedPing:
    """A ping of the ``which`` sonar that got no partner; ``stamp`` (s) is its own."""

    which: str
    image: PolarImage

    @property
    def stamp(self) -> float:
        return self.image.stamp


class OnlinePairer:
    """Push pings as they arrive; get :class:`SonarPair`\\ s in horizontal ping order.
    ``slop_s`` (s) the largest stamp difference of a pair (the rig's ``pair_slop_s``);
    ``max_pending`` undecided pings held per sonar at most (older ones are given up);
    ``arrival_s`` (s) how long after its stamp a ping may still arrive. A ping older than
    its stream's position (decisions were made without it) is counted in :attr:`late` and
    not used. A vertical image of another shape is resized to the horizontal's, as the log
    reader does. Not thread-safe: :class:`PairedHeads` serialises the calls."""

    def __init__(self, slop_s: float, max_pending: int = 256, arrival_s: float = math.inf):
        if not (math.isfinite(slop_s) and slop_s >= 0):
            raise DeviceError(f"slop_s: must be a finite number of seconds >= 0, got {slop_s!r}")
        if max_pending < 1:
            raise DeviceError(f"max_pending: must be >= 1, got {max_pending!r}")
        if not arrival_s > 0:
            raise DeviceError(f"arrival_s: must be > 0 s, got {arrival_s!r}")
        self.slop_s = float(slop_s)
        self.arrival_s = float(arrival_s)
        self._max = int(max_pending)
        # Each stream in stamp order, with the pings already decided kept while a pending
        # one could still have them as its nearest (within two slops).
        self._pings: dict[str, list[PolarImage]] = {"horizontal": [], "vertical": []}
        self._open: dict[str, list[bool]] = {"horizontal": [], "vertical": []}
        self._newest = {"horizontal": -math.inf, "vertical": -math.inf}
        self._now = -math.inf
        self.dropped = {"horizontal": 0, "vertical": 0}
        self.late = {"horizontal": 0, "vertical": 0}
        self.paired = 0
        self._unpaired: list[UnpairedPing] = []
        self._proposed: set[tuple[float, float]] = set()  # tentative pairs given out

    def _position(self, which: str) -> float:
        if self._now == math.inf:  # flushed (inf - inf would be NaN)
            return math.inf
        return max(self._newest[which], self._now - self.arrival_s)

    def push(self, which: str, image: PolarImage, now: float | None = None) -> list[SonarPair]:
        """Add one ping of the ``which`` ("horizontal"/"vertical") sonar, received at host
        time ``now`` (s; None: no time bound); the pairs it settles."""
        pings = self._pings.get(which)
        if pings is None:
            raise DeviceError(f"which: must be 'horizontal' or 'vertical', got {which!r}")
        if now is not None:
            self._now = max(self._now, float(now))
        if image.stamp < self._position(which):
            self.late[which] += 1
            return self._settle()
        pings.append(image)
        self._open[which].append(True)
        self._newest[which] = image.stamp
        if sum(self._open[which]) > self._max:
            k = self._open[which].index(True)
            self._open[which][k] = False
            self._give_up(which, k)
        return self._settle()

    def settle(self, now: float) -> list[SonarPair]:
        """The pairs decided by host time ``now`` (s) alone: call it now and then, so that
        one head's pings are decided while the other head is silent."""
        self._now = max(self._now, float(now))
        return self._settle()

    def flush(self) -> list[SonarPair]:
        """The end of the streams: decide everything held."""
        self._now = math.inf
        return self._settle()

    def watermark(self) -> float:
        """Nothing given out from now on (a pair, stamped by its horizontal ping, or an
        unpaired ping) is stamped before this (s): the oldest undecided ping, or the
        streams' positions for those still to come."""
        out = min(self._position("horizontal"), self._position("vertical"))
        for which in ("horizontal", "vertical"):
            if True in self._open[which]:
                k = self._open[which].index(True)
                out = min(out, self._pings[which][k].stamp)
        return out

    def _give_up(self, which: str, k: int) -> None:
        self.dropped[which] += 1
        self._unpaired.append(UnpairedPing(which, self._pings[which][k]))

    def _settle(self) -> list[SonarPair]:
        h, v = self._pings["horizontal"], self._pings["vertical"]
        open_h, open_v = self._open["horizontal"], self._open["vertical"]
        pos_h, pos_v = self._position("horizontal"), self._position("vertical")
        th = np.array([im.stamp for im in h])
        tv = np.array([im.stamp for im in v])
        slop = self.slop_s
        if th.size and tv.size:
            nn_v, d_h = nearest(th, tv)
            nn_h, d_v = nearest(tv, th)
            known_h = pos_v >= th + d_h  # no vertical ping to come is nearer to h[i]
            known_v = pos_h >= tv + d_v
        # Unpaired pings: no partner within the slop can come, or the nearest one is
        # known and prefers another ping.
        for which, t, pos_other, ok in (("horizontal", th, pos_v, open_h),
                                        ("vertical", tv, pos_h, open_v)):  # fmt: skip
            for k in range(t.size):
                if not ok[k]:
                    continue
                if not (th.size and tv.size):
                    lost = pos_other > t[k] + slop
                elif which == "horizontal":
                    j = nn_v[k]
                    lost = (d_h[k] > slop and pos_other > t[k] + slop) or (
                        d_h[k] <= slop and known_h[k] and known_v[j] and nn_h[j] != k
                    )
                else:
                    i = nn_h[k]
                    lost = (d_v[k] > slop and pos_other > t[k] + slop) or (
                        d_v[k] <= slop and known_v[k] and known_h[i] and nn_v[i] != k
                    )
                if lost:
                    ok[k] = False
                    self._give_up(which, k)
        # Pairs, in horizontal order: one waits behind an older horizontal ping that is
        # still undecided.
        out = []
        for i in range(th.size):
            if not open_h[i]:
                continue
            if not tv.size:
                break
            j = nn_v[i]
            if not (d_h[i] <= slop and known_h[i] and known_v[j] and nn_h[j] == i):
                break
            open_h[i] = open_v[j] = False
            out.append(_pair(h[i], v[j]))
        self.paired += len(out)
        self._prune()
        return out

    def tentative(self) -> list[SonarPair]:
        """The undecided pairs whose pings are each other's nearest among the pings held,
        within the slop: what :meth:`push` settles once both heads are past them, unless a
        ping still to come is nearer (it then settles another pair, or none). Each pair
        of pings is given once; a live map can carve it before the decision."""
        h, v = self._pings["horizontal"], self._pings["vertical"]
        if not (h and v):
            return []
        th, tv = np.array([im.stamp for im in h]), np.array([im.stamp for im in v])
        nn_v, d_h = nearest(th, tv)
        nn_h, _ = nearest(tv, th)
        out = []
        for i, j in enumerate(nn_v):
            key = (h[i].stamp, v[j].stamp)
            if not (self._open["horizontal"][i] and self._open["vertical"][j]):
                continue
            if d_h[i] <= self.slop_s and nn_h[j] == i and key not in self._proposed:
                self._proposed.add(key)
                out.append(_pair(h[i], v[j]))
        cut = self.watermark() - 2.0 * self.slop_s
        self._proposed = {k for k in self._proposed if k[0] >= cut}
        return out

    def _prune(self) -> None:
        """Forget decided pings that no undecided or future ping can have as nearest."""
        cut = self.watermark() - 2.0 * self.slop_s
        for which in ("horizontal", "vertical"):
            pings, ok = self._pings[which], self._open[which]
            k = 0
            while k < len(pings) and not ok[k] and pings[k].stamp < cut:
                k += 1
            if k:
                del pings[:k], ok[:k]

    def take_unpaired(self) -> list[UnpairedPing]:
        """The pings given up on since the last call."""
        out, self._unpaired = self._unpaired, []
        return out


class PairedHeads:
    """The two sonars of a rig, each an :class:`OculusDriver` on its own address, paired
    online into ``sink(SonarPair)``, and the pings that got no partner into
    ``sink(UnpairedPing)`` when ``unpaired`` is set; with ``tentative``, each pair is
    also handed to ``tentative(SonarPair)`` as soon as its pings are each other's nearest
    so far (:meth:`OnlinePairer.tentative`), about a ping period before it is decided. The
    sinks are called on a driver's thread under this object's lock, so items reach them in
    the order they were settled: keep them quick. ``horizontal`` and ``vertical`` are the
    drivers' keyword arguments (address or part_number, port, fire, bearing_sign, ...);
    ``slop_s`` and ``arrival_s`` as :class:`OnlinePairer`; ``clock`` the host clock (s)."""

    def __init__(
        self,
        sink: Callable[[SonarPair | UnpairedPing], None],
        horizontal: dict[str, Any],
        vertical: dict[str, Any],
        slop_s: float,
        unpaired: bool = False,
        arrival_s: float = math.inf,
        clock: Callable[[], float] = time.time,
        tentative: Callable[[SonarPair], None] | None = None,
    ) -> None:
        self._pairer = OnlinePairer(slop_s, arrival_s=arrival_s)
        self._tentative = tentative
        self._lock = threading.Lock()
        self._sink = sink
        self._give_unpaired = unpaired
        self._clock = clock
        self.drivers = {
            which: OculusDriver(which, self._on_ping, **kw)
            for which, kw in (("horizontal", horizontal), ("vertical", vertical))
        }

    def _emit(self, pairs: list[SonarPair]) -> None:
        lost = self._pairer.take_unpaired()
        for p in pairs:
            self._sink(p)
        if self._give_unpaired:
            for u in lost:
                self._sink(u)

    def _on_ping(self, item: object) -> None:
        assert isinstance(item, OculusPing)
        with self._lock:
            self._emit(self._pairer.push(item.name, item.image, self._clock()))
            if self._tentative is not None:
                for pair in self._pairer.tentative():
                    self._tentative(pair)

    def settle(self, now: float | None = None) -> float:
        """Settle what host time ``now`` (default: the clock) decides; returns the
        :meth:`OnlinePairer.watermark` after it."""
        with self._lock:
            self._emit(self._pairer.settle(self._clock() if now is None else now))
            return self._pairer.watermark()

    def flush(self) -> None:
        """The end of the session: pair (or give up) every ping held."""
        with self._lock:
            self._emit(self._pairer.flush())

    @property
    def pairer(self) -> OnlinePairer:
        return self._pairer

    def start(self) -> PairedHeads:
        for d in self.drivers.values():
            d.start()
        return self

    def stop(self) -> None:
        for d in self.drivers.values():
            d.stop()

    def health(self) -> list[DeviceHealth]:
        return [d.health() for d in self.drivers.values()]
