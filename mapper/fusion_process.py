"""Fusion in child processes, for offline work on two cores: the pipeline's runner.

:func:`fused_in_process` reads sonar pairs (through a picklable callable, e.g.
:func:`log_pairs`) and fuses them in one or more spawned child processes, handing back
:class:`~mapper.fusion.fused_pair.FusedPair` items in order: the pair's stamp and fan
geometry with its fused cloud, without the images. The children import only the fusion and
the log reader, so they start quickly, and neither image decoding nor fusion competes with
the caller's map for one interpreter lock. Each cloud is exactly what
:class:`OrthogonalFusion` gives in-process. This is the one place where fusion meets I/O
(the log), so it lives beside the pipeline, which re-exports it; :mod:`mapper.fusion`
stays per-frame code.
"""

from __future__ import annotations

import logging
import multiprocessing
import pickle
import queue
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterable, Iterator
from typing import TYPE_CHECKING

from mapper.fusion.config import FusionConfig, FusionError
from mapper.fusion.fuse import OrthogonalFusion
from mapper.fusion.fused_pair import FusedPair
from mapper.library_threads import one_thread_each_for_good
from mapper.rig import Rig
from mapper.sonar import SonarPair

if TYPE_CHECKING:
    from mapper.logs.reader import LogIndex


def log_pairs(
    log_path: str,
    rig: Rig,
    part: tuple[int, int] | None = None,
    known: LogIndex | None = None,
) -> Iterator[SonarPair]:
    """The sonar pairs of the log at ``log_path`` read with ``rig``, or with ``part=(k, n)``
    only pairs ``k, k + n, ...`` (see :meth:`DiveLog.pairs`); picklable as a
    ``functools.partial``, for :func:`fused_in_process`. ``known``: the caller's
    :meth:`DiveLog.index` of the same log, so that each worker neither verifies the file
    nor indexes its pings again."""
    from mapper.logs import DiveLog

    return DiveLog.open(log_path, rig, known=known).pairs(part=part)


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1e3


def _alive(stop, parent) -> bool:
    return not stop.is_set() and (parent is None or parent.is_alive())


def _fusion_worker(setup, out, stop) -> None:
    """Child process of :class:`FusedStream`: import what fusion and the log reader need,
    wait for the job ``(rig, config, open_pairs, part)`` on ``setup``, then read (its
    ``part`` of the pairs, or all of them when ``part`` is None), fuse, send in order."""
    import sys

    import mapper.logs  # noqa: F401 - the import overlaps the parent's own start-up work

    # The compiled fusion kernels release the interpreter lock; getting it back from the
    # log-reading thread took up to CPython's 5 ms switch interval each time (a pier pair's
    # fusion measured 7.5 ms alone, 24 ms beside a busy thread, 16 ms at 0.5 ms).
    sys.setswitchinterval(0.0005)
    one_thread_each_for_good()  # this process has a core of its own
    parent = multiprocessing.parent_process()

    def send(msg) -> bool:
        # A parent killed without closing the stream never sets ``stop``: without the
        # liveness check this process would wait on its full queue for ever.
        while _alive(stop, parent):
            try:
                out.put(msg, timeout=0.1)
                return True
            except queue.Full:
                continue
        # Nobody reads the rest: exit without waiting for the queue's feeder thread to push
        # it into a pipe that is full (this process holds its read end too).
        out.cancel_join_thread()
        return False

    job = None
    while job is None:
        if not _alive(stop, parent):
            return
        try:
            job = setup.get(timeout=0.1)
        except queue.Empty:
            continue
    rig, config, open_pairs, part = job
    try:
        fusion = OrthogonalFusion(rig, config)
        pairs = open_pairs() if part is None else open_pairs(part=part)
        # Read and decode on this thread, not a prefetching one: with a worker per core
        # there is no core to overlap on, and the two threads' handovers of the interpreter
        # lock doubled each pair's fusion time (JPEG pings of the 10-minute pier dive: 7.1
        # against 3.3-4.0 ms per pair, 43.3-43.7 against 40.7-41.6 s in all).
        for pair in pairs:
            if stop.is_set():
                return
            t0 = time.perf_counter()
            cloud = fusion.process(pair)
            if not send(("item", FusedPair.of(pair, cloud, _ms(t0)))):
                return
        send(("end", None))
    except BaseException as e:  # handed to the parent, which raises it
        try:
            pickle.loads(pickle.dumps(e))
        except Exception:
            e = FusionError(f"fusion worker: {type(e).__name__}: {e}")
        send(("error", e))


class FusedStream:
    """The iterator :func:`fused_in_process` returns. Its ``workers`` child processes are
    spawned when it is made and import the fusion and the log reader (seconds on a small
    machine) while the caller goes on, e.g. opening the log whose pairs they will fuse;
    :meth:`start` then gives them the job, and they fuse while the caller does other work
    (e.g. reads the navigation). Iterate it for the pairs in order; :meth:`close` (or
    leaving a ``with`` block, or the end of the stream) stops every child."""

    def __init__(self, workers: int = 1, depth: int = 32) -> None:
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise FusionError(f"workers: expected an int >= 1, got {workers!r}")
        n = self._n = workers
        ctx = multiprocessing.get_context("spawn")  # no fork of a process running threads
        self._stop = ctx.Event()
        self._setup = [ctx.Queue(maxsize=1) for _ in range(n)]
        # One queue per worker, so that the merge reads each pair from where it must come.
        self._queues = [ctx.Queue(maxsize=max(1, -(-depth // n))) for _ in range(n)]
        self._procs = [
            ctx.Process(
                target=_fusion_worker,
                args=(setup, q, self._stop),
                name="mapper-fusion" if n == 1 else f"mapper-fusion-{k}",
                daemon=True,
            )
            for k, (setup, q) in enumerate(zip(self._setup, self._queues, strict=True))
        ]
        self._started = False
        self._next = 0
        self._done = False
        try:
            for proc in self._procs:
                proc.start()
        except BaseException:
            self.close()
            raise

    def start(
        self, rig: Rig, config: FusionConfig, open_pairs: Callable[..., Iterable[SonarPair]]
    ) -> FusedStream:
        """Hand the children their job (see :func:`fused_in_process` for ``open_pairs``);
        returns this stream. Once only."""
        if self._started:
            raise FusionError("start: this stream was already started")
        if self._done:
            raise FusionError("start: this stream is closed")
        n = self._n
        for k, setup in enumerate(self._setup):
            setup.put((rig, config, open_pairs, None if n == 1 else (k, n)))
        self._started = True
        return self

    def __iter__(self) -> FusedStream:
        return self

    def __next__(self) -> FusedPair:
        if self._done:
            raise StopIteration
        if not self._started:
            raise FusionError("the stream's workers have no job yet: call start() first")
        n, k = self._n, self._next
        try:
            while True:
                try:
                    kind, payload = self._queues[k].get(timeout=1.0)
                except queue.Empty:
                    if not self._procs[k].is_alive():
                        which = "" if n == 1 else f" {k} of {n}"
                        raise FusionError(
                            f"fusion worker{which} exited unexpectedly "
                            f"(exit code {self._procs[k].exitcode})"
                        ) from None
                    continue
                if kind == "item":
                    self._next = (k + 1) % n
                    return payload
                if kind == "end":
                    raise StopIteration
                raise payload
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        """Stop the children: join them (5 s in all), then terminate what still runs. A
        stream never started has nothing to finish: its children are terminated at once
        (e.g. the log they were spawned for did not open)."""
        self._done = True
        self._stop.set()
        for setup in getattr(self, "_setup", ()):
            # a job a dead child never read must not keep this process from exiting
            setup.cancel_join_thread()
        deadline = time.monotonic() + (5.0 if getattr(self, "_started", False) else 0.0)
        for proc in self._procs:
            if proc.pid is not None:
                proc.join(timeout=max(0.0, deadline - time.monotonic()))
        for proc in self._procs:
            if proc.is_alive():
                proc.terminate()
                proc.join()

    def __enter__(self) -> FusedStream:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:
        if not getattr(self, "_done", True):
            self.close()


def fused_in_process(
    rig: Rig,
    config: FusionConfig,
    open_pairs: Callable[..., Iterable[SonarPair]],
    depth: int = 32,
    workers: int = 1,
) -> FusedStream:
    """Read and fuse sonar pairs in ``workers`` child processes, in order, ``depth`` pairs
    ahead; the children start now.

    ``open_pairs`` (picklable, e.g. a ``functools.partial`` of a module-level function)
    returns the pairs when called in a child, so that neither log decoding nor fusion
    competes with the caller for this process's interpreter lock. With one worker it is
    called without arguments. With ``n > 1`` workers, worker ``k`` calls
    ``open_pairs(part=(k, n))`` and must get pairs ``k, k + n, k + 2n, ...`` of the same
    fixed list (as :func:`log_pairs` does), which are merged back round-robin: pair ``i``
    comes from worker ``i % n``, and the first worker to run out ends the stream.

    Each item equals ``FusedPair.of(pair, OrthogonalFusion(rig, config).process(pair), ms)``.
    An exception in any child is re-raised here, at its pair; a child that dies is reported
    with its exit code; closing the stream stops every child, and a child whose parent died
    stops by itself. The children are spawned, so a calling script needs the usual
    ``if __name__ == "__main__":`` guard, and a daemonic process (which may not have
    children) cannot use this.
    """
    return FusedStream(workers, depth).start(rig, config, open_pairs)


def warm_up(fusion: OrthogonalFusion, rig: Rig) -> None:
    """Fuse a synthetic pair (speckle and one echo per image), so that the compiled
    kernels are loaded before the first ping: seconds on a small machine, which would
    otherwise hold back the first frames of a dive."""
    import numpy as np

    from mapper.sonar import PolarImage

    rng = np.random.default_rng(0)
    images = []
    for s in (rig.horizontal, rig.vertical):
        x = rng.integers(0, 60, (500, 256), dtype=np.uint8)
        x[240:246] = 220
        half = s.horizontal_aperture_rad / 2
        r, b = np.linspace(0.1, s.range_m, 500), np.linspace(-half, half, 256)
        images.append(PolarImage(x, r, b, 0.0, s.vertical_aperture_rad))
    try:
        fusion.process(SonarPair(*images))
    except FusionError:  # a rig whose fans miss each other: its real pairs will say so
        pass
    except Exception:  # noqa: BLE001 - the same: the first real pair reports the error
        logging.getLogger("mapper.fusion").warning(
            "the fusion could not be warmed up on this rig", exc_info=True
        )


def _live_fusion_worker(rig, config, inbox, out, stop, ready) -> None:
    """Child process of :class:`LiveFusion`: fuse each ``(seq, pair)`` of ``inbox`` and
    send ``(seq, cloud, ms)`` back, or ``(seq, None, error text)`` for a pair that
    fusion refuses, until ``None`` arrives or the parent is gone."""
    parent = multiprocessing.parent_process()
    fusion = OrthogonalFusion(rig, config)
    warm_up(fusion, rig)
    ready.set()
    while _alive(stop, parent):
        try:
            job = inbox.get(timeout=0.1)
        except queue.Empty:
            continue
        if job is None:
            break
        seq, pair = job
        t0 = time.perf_counter()
        try:
            out.put((seq, fusion.process(pair), _ms(t0)))
        except Exception as e:  # the parent fuses it again and reports it there
            out.put((seq, None, f"{type(e).__name__}: {e}"))
    out.cancel_join_thread()


class LiveFusion:
    """Fusion of pairs handed over one at a time (a live session), in one spawned child
    process, so that neither the fusion nor the map's placement waits for the other and the
    drivers' threads do not share an interpreter lock with the fusion.

    :meth:`submit` hands a pair over; ``on_fused(pair, result)`` is called from this
    object's thread, in submission order, with ``(cloud, ms)`` exactly as
    :meth:`DivePipeline.fuse` gives it, or with None when the child could not fuse the
    pair (the caller then fuses it in its own process, where the error is reported) or is
    gone (every pair still in flight, and every later one, comes back as None).
    :meth:`oldest` is the stamp of the oldest pair not yet handed back."""

    def __init__(
        self,
        rig: Rig,
        config: FusionConfig,
        on_fused: Callable[[SonarPair, tuple | None], None],
    ) -> None:
        ctx = multiprocessing.get_context("spawn")
        self._stop, self._ready = ctx.Event(), ctx.Event()
        self._inbox, self._out = ctx.Queue(), ctx.Queue()
        self._proc = ctx.Process(
            target=_live_fusion_worker,
            args=(rig, config, self._inbox, self._out, self._stop, self._ready),
            name="mapper-live-fusion",
            daemon=True,
        )
        self._proc.start()
        self._on_fused = on_fused
        self._lock = threading.Lock()
        self._flight: OrderedDict[int, SonarPair] = OrderedDict()
        self._seq = 0
        self._closed = False
        self.failed = 0  # pairs handed back unfused
        self._thread = threading.Thread(target=self._collect, name="live-fusion", daemon=True)
        self._thread.start()

    def wait_ready(self, timeout: float) -> bool:
        """Wait up to ``timeout`` s for the child to have imported and warmed up."""
        deadline = time.monotonic() + timeout
        while not self._ready.wait(0.1):
            if not self._proc.is_alive() or time.monotonic() > deadline:
                return False
        return True

    def submit(self, pair: SonarPair) -> None:
        with self._lock:
            seq, self._seq = self._seq, self._seq + 1
            self._flight[seq] = pair
            alive = self._proc.is_alive() and not self._closed
        if alive:
            self._inbox.put((seq, pair))
        # otherwise the collector hands it back unfused

    def oldest(self) -> float:
        """Stamp (s) of the oldest pair in flight; +inf when none is."""
        with self._lock:
            return next((p.stamp for p in self._flight.values()), float("inf"))

    def pending(self) -> int:
        with self._lock:
            return len(self._flight)

    def _hand_back(self, seq: int, result: tuple | None) -> None:
        with self._lock:
            pair = self._flight.get(seq)
        if pair is None:
            return
        if result is None:
            self.failed += 1
        try:
            self._on_fused(pair, result)
        except Exception:  # a bad pair must not stop the hand-back of the others
            logging.getLogger("mapper.live").exception("live fusion: a pair was not taken")
        finally:
            # Out of flight only once taken: :meth:`oldest` never passes a pair that the
            # caller has not yet seen.
            with self._lock:
                self._flight.pop(seq, None)

    def _collect(self) -> None:
        while True:
            try:
                seq, cloud, info = self._out.get(timeout=0.1)
            except Exception as e:  # empty, or a message cut short by the child's death
                if not isinstance(e, queue.Empty) and self._proc.is_alive():
                    self._proc.kill()  # what follows it in the pipe cannot be trusted
                if self._proc.is_alive() and not (self._closed and not self.pending()):
                    continue
                # The child is gone (or closing with nothing left): what is in flight
                # comes back unfused, in order.
                with self._lock:
                    left = list(self._flight)
                for seq in left:
                    self._hand_back(seq, None)
                if self._closed:
                    return
                continue
            self._hand_back(seq, None if cloud is None else (cloud, info))

    def close(self, timeout: float = 10.0) -> None:
        """Hand back what is in flight (fused, if the child finishes it within
        ``timeout`` s), then stop the child."""
        self._closed = True
        deadline = time.monotonic() + timeout
        while self.pending() and self._proc.is_alive() and time.monotonic() < deadline:
            time.sleep(0.01)
        self._stop.set()
        self._inbox.put(None)
        self._proc.join(timeout=5.0)
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join()
        self._thread.join(5.0)
        self._inbox.cancel_join_thread()
