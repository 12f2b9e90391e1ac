"""A live session: the rig's devices, read by their drivers, into the map service.

The navigation drivers (:func:`mapper.devices.nav.nav_drivers`) and the two sonar heads
(:class:`mapper.devices.ping_pairing.PairedHeads`) hand their items, stamped on the host
clock, to one :class:`~mapper.live.time_order.TimeOrder`; a feeder thread releases them in
stamp order into the server's one pipeline (the same ``submit_item`` as ``mapper serve
--replay`` and the ``Ingest`` stream) and, with ``record``, into a ROS 1 bag with the rig's
topics and types, in the order the pipeline saw them, so that ``mapper reconstruct`` of it
rebuilds the dive; pings that got no partner are recorded too (the log reader leaves them
unpaired as well). Each device's health goes to the gRPC health service as
``mapper.device.<name>`` (NOT_SERVING while degraded) and to ``Stats.devices``.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from grpc_health.v1 import health_pb2

from mapper.devices.driver import DEGRADED, DeviceError, DeviceHealth, Driver
from mapper.devices.oculus_fire import FireConfig
from mapper.devices.oculus_status import STATUS_PORT
from mapper.devices.ping_pairing import UnpairedPing
from mapper.fusion.config import FusionConfig
from mapper.live.early_pairs import Decision, EarlyPairs
from mapper.live.time_order import TimeOrder
from mapper.logs.codec import ns_to_stamp, stamp_to_ns
from mapper.measurements import DepthSample, DvlSample, ImuSample
from mapper.rig import Rig, SonarConfig
from mapper.service.acks import Skipped
from mapper.sonar import SonarPair

log = logging.getLogger("mapper.live")


class _Prefused(NamedTuple):
    """A pair fused ahead (``fused``: its :meth:`DivePipeline.fuse` result, or None to fuse
    it in the pipeline), waiting for its time order."""

    stamp: float
    pair: SonarPair
    fused: tuple | None


_NAV = (ImuSample, DvlSample, DepthSample)
HEALTH_PREFIX = "mapper.device."


def _on_recording_clock(item: Any) -> Any:
    """``item`` with its stamps as a ROS bag keeps them (whole nanoseconds, read back as
    ``ns / 1e9``): the pipeline then sees bit for bit what a reconstruction of the
    recording sees (a stamp off by one float ulp, 0.2 us at today's epoch, moves the
    integrated navigation by micrometres, and the graph's answer by millimetres)."""

    def q(stamp: float) -> float:
        return ns_to_stamp(stamp_to_ns(stamp))

    if isinstance(item, SonarPair):
        return SonarPair(
            horizontal=dataclasses.replace(item.horizontal, stamp=q(item.horizontal.stamp)),
            vertical=dataclasses.replace(item.vertical, stamp=q(item.vertical.stamp)),
        )
    if isinstance(item, UnpairedPing):
        return UnpairedPing(item.which, dataclasses.replace(item.image, stamp=q(item.stamp)))
    return dataclasses.replace(item, stamp=q(item.stamp))


def sonar_driver_options(sonar: SonarConfig, status_port: int = STATUS_PORT) -> dict[str, Any]:
    """An :class:`~mapper.devices.oculus_driver.OculusDriver`'s keyword arguments from the
    rig's sonar section: its device address (``"auto"``: found by its part number), the
    fire message from its mode, range and gain, and its bearing sign and aperture. An
    address ``host:port`` names a head on another port than 52100 (e.g. an emulator)."""
    dev = sonar.device
    if dev is None:
        raise DeviceError(
            f'sonar {sonar.model}: no [sonar.<which>.device] table; add kind = "oculus" and '
            'address = "auto" (or the head\'s IP) to the rig file'
        )
    kw: dict[str, Any] = {
        "fire": FireConfig(mode=sonar.mode, range_m=sonar.range_m, gain_percent=sonar.gain_percent),
        "bearing_sign": sonar.bearing_sign,
        "vertical_aperture_rad": sonar.vertical_aperture_rad,
        "latency_s": dev.latency_s,
        "status_port": status_port,
    }
    if dev.address == "auto":
        kw["part_number"] = sonar.part_number
    else:
        host, _, port = dev.address.partition(":")
        kw["address"] = host
        if port:
            kw["port"] = int(port)
    return kw


def _preview_record(pipeline: Any) -> dict[str, Any]:
    stats = getattr(pipeline, "preview_stats", None)  # a worker process keeps its own
    if stats is None:
        return {}
    return {**stats, "shifts_m": list(pipeline.preview_shifts_m)}


def preview_summary(previews: dict[str, Any]) -> str:
    """One line on what the previews of a session did (:attr:`LiveSession.previews`)."""
    shifts = np.asarray(previews.get("shifts_m", ()), dtype=np.float64) * 100
    line = (
        f"{previews['previewed']} frames carved ahead of their navigation, "
        f"{previews['moved']} moved when it came, {previews['withdrawn']} withdrawn"
    )
    if len(shifts):
        p50, p99 = np.percentile(shifts, [50, 99])
        line += f" (content shift cm: median {p50:.2f}, p99 {p99:.2f}, max {shifts.max():.2f})"
    return line


class LiveSession:
    """The devices of ``rig`` into ``server`` (a started
    :class:`~mapper.service.server.MapperServer`); ``record`` a ``*.bag`` path or None.
    ``hold_s`` (s) is how long items wait for a silent device before they are released
    in time order (see :class:`TimeOrder`); with ``fusion`` (the pipeline's
    :class:`FusionConfig`) each pair is fused in a child process as soon as it is paired,
    while it waits for its time order, and with ``preview`` it is carved into the map at
    once, at the pose navigation predicts for it, and moved if need be when its time
    order comes (:meth:`DivePipeline.preview_pair`): a planner sees a ping's voxels
    without waiting for the DVL's next report. :meth:`start`, then :meth:`stop` (which
    submits what is held, waits for the pipeline and closes the recording)."""

    def __init__(
        self,
        rig: Rig,
        server: Any,
        record: str | Path | None = None,
        hold_s: float = 0.3,
        status_port: int = STATUS_PORT,
        clock: Callable[[], float] = time.time,
        fusion: FusionConfig | None = None,
        preview: bool = True,
    ) -> None:
        from mapper.devices.nav import nav_drivers
        from mapper.devices.ping_pairing import PairedHeads

        self.rig, self._server, self._clock = rig, server, clock
        self._fusion = None
        self._preview = preview and fusion is not None
        # The newest IMU samples (about 1 s at 400 Hz), for the previews' attitude.
        self._imu_recent: deque[ImuSample] = deque(maxlen=400)
        self._imu_lock = threading.Lock()
        #: What the previews did (:meth:`stop` fills it): ``DivePipeline.preview_stats``
        #: and the content shifts (m) of the previewed frames when they were placed.
        self.previews: dict[str, Any] = {}
        if fusion is not None:
            from mapper.fusion_process import LiveFusion

            self._fusion = LiveFusion(rig, fusion, self._fused)
        present = (
            (rig.dvl.device, DvlSample),
            (rig.imu.device, ImuSample),
            (rig.pressure.device, DepthSample),
        )
        self._order = TimeOrder(hold_s, tuple(k.__name__ for d, k in present if d is not None))
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._last = None
        #: pairs handed to the pipeline, and those of them it did not place (see the log)
        self.frames = 0
        self.unplaced = 0
        self.other_items = 0
        self.nav = nav_drivers(rig, self._take)
        self._early = EarlyPairs()  # pairs fused before they were decided
        self.heads = PairedHeads(
            self._paired,
            horizontal=sonar_driver_options(rig.horizontal, status_port),
            vertical=sonar_driver_options(rig.vertical, status_port),
            slop_s=rig.pair_slop_s,
            unpaired=record is not None,
            arrival_s=hold_s,
            clock=clock,
            tentative=self._tentative if self._preview else None,
        )
        self.unpaired = 0
        self._writer = None
        self._record_nav: dict[type, Callable[[Any], None]] = {}
        if record is not None:
            from mapper.logs.writer import DiveLogWriter

            self._writer = DiveLogWriter(record, rig)
            self._record_nav = {
                ImuSample: self._writer.write_imu,
                DvlSample: self._writer.write_dvl,
                DepthSample: self._writer.write_depth,
            }

    @property
    def drivers(self) -> list[Driver]:
        return [*self.heads.drivers.values(), *self.nav]

    def _tentative(self, pair: SonarPair) -> None:
        """A pair not decided yet (see :meth:`PairedHeads`): fused and previewed now, about
        a ping period before its decision, which then takes its fusion."""
        pair = _on_recording_clock(pair)
        self._early.propose(pair)
        self._fusion.submit(pair)

    def _paired(self, item: SonarPair | UnpairedPing) -> None:
        item = _on_recording_clock(item)
        if self._fusion is None or not isinstance(item, SonarPair):
            self._order.push(item)
            return
        decision, result = self._early.decide(item)
        if decision is Decision.FUSE:
            self._fusion.submit(item)  # fused while it waits for its time order
        elif decision is Decision.READY:
            self._order.push(_Prefused(item.stamp, item, result))
        # Decision.WAIT: its fusion, running, hands it to the time order

    def _fused(self, pair: SonarPair, result: tuple | None) -> None:
        goes_on = self._early.fused(pair, result)  # else its decision takes the result
        if self._preview and result is not None:
            # Queued before the pair joins the time order, so it always runs first.
            with self._imu_lock:
                ahead = [s for s in self._imu_recent if s.stamp > pair.stamp - 1.0]
            self._server.servicer.submit_preview(pair, result, ahead)
        if goes_on:
            self._order.push(_Prefused(pair.stamp, pair, result))

    def _take(self, item: object) -> None:
        if isinstance(item, _NAV):
            item = _on_recording_clock(item)
            if isinstance(item, ImuSample):
                with self._imu_lock:
                    self._imu_recent.append(item)
            self._order.push(item, type(item).__name__)
        else:  # e.g. a DVL's own dead reckoning: received, not used by the pipeline
            self.other_items += 1

    def start(self, warm_up_s: float = 60.0) -> LiveSession:
        """Start the devices, once the fusion child (if any) is warm (up to ``warm_up_s``
        s; pings that come earlier wait in its queue)."""
        if self._fusion is not None and not self._fusion.wait_ready(warm_up_s):
            log.warning("live: the fusion process is not ready after %.0f s", warm_up_s)
        self._server.servicer.devices = self.health
        for d in self.drivers:
            d.start()
        self._thread = threading.Thread(target=self._feed, name="live-feed", daemon=True)
        self._thread.start()
        return self

    def _submit(self, items: list) -> None:
        servicer = self._server.servicer
        for item in items:
            if isinstance(item, SonarPair | _Prefused):
                pair, fused = (item, None) if isinstance(item, SonarPair) else item[1:]
                self._last = servicer.submit_item("pair", pair, fused)
                self._last.add_done_callback(self._count_unplaced)
                self.frames += 1
                if self._writer is not None:
                    self._writer.write_pair(pair)
            elif isinstance(item, UnpairedPing):
                self.unpaired += 1
                if self._writer is not None:
                    self._writer.write_ping(item.image, item.which)
            else:
                self._last = servicer.submit_item("nav", item)
                if self._writer is not None:
                    self._record_nav[type(item)](item)

    def _count_unplaced(self, fut: Any) -> None:
        try:
            result = fut.result()
        except Exception as e:  # noqa: BLE001 - the pipeline refused the pair: say why
            self.unplaced += 1
            log.warning("live: a sonar pair was not placed: %s", e)
            return
        if isinstance(result, Skipped):  # e.g. before the IMU's first sample
            self.unplaced += 1
            log.info("live: %s", result.reason)

    def _feed(self) -> None:
        states: dict[str, str] = {}
        while not self._stop.wait(0.05):
            try:
                now = self._clock()
                # nothing after the pairer's watermark (a pair stamped before it may come)
                # nor after a pair still being fused
                limit = self.heads.settle(now)
                if self._fusion is not None:
                    limit = min(limit, self._fusion.oldest())
                self._submit(self._order.ready(now, limit))
            except Exception:  # a bad item must not end the session
                log.exception("live: an item was not taken")
            for h in self.health():
                if states.get(h.name) != h.state:
                    states[h.name] = h.state
                    ok = h.state != DEGRADED
                    if not ok:
                        log.warning("live: %s degraded: %s", h.name, h.reason)
                    self._server.health.set(
                        HEALTH_PREFIX + h.name,
                        health_pb2.HealthCheckResponse.SERVING
                        if ok
                        else health_pb2.HealthCheckResponse.NOT_SERVING,
                    )

    def health(self) -> list[DeviceHealth]:
        return [d.health() for d in self.drivers]

    def status_line(self, previous: dict[str, int] | None = None, dt: float = 1.0) -> str:
        """One line for the pilot: per device its state, message rate over ``dt`` s (from
        the counts in ``previous``, updated in place) and last message age; then frames
        fused, map voxels and graph keyframes."""
        previous = {} if previous is None else previous
        parts = []
        for h in self.health():
            rate = (h.messages - previous.get(h.name, h.messages)) / dt if dt > 0 else 0.0
            previous[h.name] = h.messages
            age = "-" if h.last_message_age_s is None else f"{h.last_message_age_s:.1f}s"
            why = f" ({h.reason})" if h.state != "ok" and h.reason else ""
            parts.append(f"{h.name} {h.state}{why} {rate:.0f}/s {age}")
        view = self._server.store.view
        stats = view.stats
        late = sum(self._order.late.values())
        return (
            " | ".join(parts)
            + f" || frames {view.frames_integrated} voxels {int(stats.get('voxels', 0))}"
            + f" keyframes {view.keyframes}"
            + (f" late {late}" if late else "")
            + (f" unpaired pings {self.unpaired}" if self.unpaired else "")
        )

    def stop(self) -> None:
        """Stop the devices, submit what is held, wait for the pipeline, run its final
        pass, close the bag."""
        for d in self.drivers:
            d.stop()
        self._stop.set()
        if self._thread is not None:
            self._thread.join(10.0)
        self.heads.flush()
        if self._fusion is not None:
            self._fusion.close()
        self._submit(self._order.drain())
        if self._last is not None:
            try:
                self._last.result(timeout=60)
            except Exception as e:  # noqa: BLE001 - the session ends either way
                log.warning("live: last item rejected: %s", e)
            # The end of the dive: the final pass of the offline reconstruction, every
            # frame at its final pose, so the saved map is the recording's voxel for voxel.
            try:
                self._server.store.submit(lambda p: p.finish(exact=True), mutates=True).result()
            except Exception as e:  # noqa: BLE001
                log.warning("live: final optimisation failed: %s", e)
            if self._preview:
                self.previews = self._server.store.submit(_preview_record, mutates=False).result()
        if self._writer is not None:
            self._writer.close()
