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

import multiprocessing
import pickle
import queue
import time
from collections.abc import Callable, Iterable, Iterator
from typing import TYPE_CHECKING

from mapper.fusion.config import FusionConfig, FusionError
from mapper.fusion.fuse import OrthogonalFusion
from mapper.fusion.fused_pair import FusedPair
from mapper.prefetch import prefetched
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


def _fusion_worker(rig: Rig, config: FusionConfig, open_pairs, part, out, stop) -> None:
    """Child process of :func:`fused_in_process`: read (its ``part`` of the pairs, or all
    of them when ``part`` is None), fuse, send in order."""

    parent = multiprocessing.parent_process()

    def send(msg) -> bool:
        # A parent killed without closing the stream never sets ``stop``: without the
        # liveness check this process would wait on its full queue for ever.
        while not stop.is_set() and (parent is None or parent.is_alive()):
            try:
                out.put(msg, timeout=0.1)
                return True
            except queue.Full:
                continue
        # Nobody reads the rest: exit without waiting for the queue's feeder thread to push
        # it into a pipe that is full (this process holds its read end too).
        out.cancel_join_thread()
        return False

    try:
        fusion = OrthogonalFusion(rig, config)
        pairs = open_pairs() if part is None else open_pairs(part=part)
        for pair in prefetched(pairs, depth=8, stop=stop):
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
    """The iterator :func:`fused_in_process` returns: its child processes run from the
    moment it is made, so a caller may do other work (e.g. read the navigation) while the
    first pairs are fused. Iterate it for the pairs in order; :meth:`close` (or leaving a
    ``with`` block, or the end of the stream) stops every child."""

    def __init__(
        self,
        rig: Rig,
        config: FusionConfig,
        open_pairs: Callable[..., Iterable[SonarPair]],
        depth: int,
        workers: int,
    ) -> None:
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise FusionError(f"workers: expected an int >= 1, got {workers!r}")
        n = self._n = workers
        ctx = multiprocessing.get_context("spawn")  # no fork of a process running threads
        self._stop = ctx.Event()
        # One queue per worker, so that the merge reads each pair from where it must come.
        self._queues = [ctx.Queue(maxsize=max(1, -(-depth // n))) for _ in range(n)]
        self._procs = [
            ctx.Process(
                target=_fusion_worker,
                args=(rig, config, open_pairs, None if n == 1 else (k, n), q, self._stop),
                name="mapper-fusion" if n == 1 else f"mapper-fusion-{k}",
                daemon=True,
            )
            for k, q in enumerate(self._queues)
        ]
        self._next = 0
        self._done = False
        try:
            for proc in self._procs:
                proc.start()
        except BaseException:
            self.close()
            raise

    def __iter__(self) -> FusedStream:
        return self

    def __next__(self) -> FusedPair:
        if self._done:
            raise StopIteration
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
        """Stop the children: join them (5 s in all), then terminate what still runs."""
        self._done = True
        self._stop.set()
        deadline = time.monotonic() + 5.0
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
    return FusedStream(rig, config, open_pairs, depth, workers)
