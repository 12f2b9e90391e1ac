"""Plausibility checks of ingest input that must run before any pipeline state moves.

The pipeline keeps one clock per map: a frame earlier than the newest one is refused. So a
single absurd stamp (say 1e16 s, or 3000 s ahead of a stream at 60 s) that got in would make
every later, normal frame look "in the past" until the server restarts. :class:`StampGuard`
refuses such a stamp up front, with the field named, so the stream and the map go on. One
message cannot tell a corrupt stamp from a real jump of the clock (a recording resumed after
a pause), so a jump is refused once and taken when the next message agrees with it: a real
jump costs one message, a corrupt stamp costs nothing else.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable

from mapper.service.limits import RequestError


class StampGuard:
    """Refuses ingest stamps (s) that cannot belong to the stream so far.

    A stamp is refused when it is more than ``max_jump_s`` after the newest stamp that passed
    (any payload: frames and navigation share one clock), unless the message refused just
    before it jumped the same way (it lies within ``max_jump_s`` after that one): then the
    clock really moved and both the stamp and the new clock are taken. A stamp whose
    magnitude exceeds the wall clock by more than ``future_slack_s`` is always refused
    (relative stamps start near 0, absolute ones are Unix times, never far in the future).
    Backward stamps are left to the pipeline's own order checks. Thread-safe: one guard
    serves every ingest stream of a server.
    """

    def __init__(
        self,
        max_jump_s: float = 60.0,
        future_slack_s: float = 86400.0,
        clock: Callable[[], float] = time.time,
    ) -> None:
        if not max_jump_s > 0 or not future_slack_s > 0:
            raise ValueError("max_jump_s, future_slack_s: must be > 0 s")
        self.max_jump_s = float(max_jump_s)
        self.future_slack_s = float(future_slack_s)
        self._clock = clock
        self._newest: float | None = None
        self._jumped: float | None = None  # the last refused jump, if the last message was one
        self._lock = threading.Lock()

    @property
    def newest(self) -> float | None:
        """The newest stamp that passed (s), or None before the first."""
        return self._newest

    def check(self, stamp: float, field: str) -> None:
        """Raise :class:`RequestError` naming ``field`` if ``stamp`` (s) is implausible;
        otherwise remember it."""
        s = float(stamp)
        bound = self._clock() + self.future_slack_s
        with self._lock:
            newest, jumped = self._newest, self._jumped
            self._jumped = None
            if not math.isfinite(s):
                raise RequestError(field, f"must be finite, got {s}")
            if abs(s) > bound:
                raise RequestError(
                    field,
                    f"{s:.6g} s is beyond the wall clock ({bound:.6g} s incl. "
                    f"{self.future_slack_s:g} s slack); send seconds since the dive start or "
                    "since the Unix epoch",
                )
            if newest is not None and s > newest + self.max_jump_s:
                if jumped is None or not jumped <= s <= jumped + self.max_jump_s:
                    self._jumped = s
                    raise RequestError(
                        field,
                        f"{s:.6f} s is {s - newest:.6g} s after the newest accepted stamp "
                        f"({newest:.6f} s), more than the {self.max_jump_s:g} s a stream may "
                        "jump; if the clock really moved, the next message on the new clock "
                        "is taken (stamps must be on one clock; Reset or Load starts a new one)",
                    )
            self._newest = s if newest is None else max(newest, s)

    def reset(self) -> None:
        """Forget the stream's clock (a new map: Reset, Load)."""
        with self._lock:
            self._newest = None
            self._jumped = None


def payload_stamp(kind: str, payload) -> float:
    """The stamp (s) of a decoded ingest payload (see ``MapperServicer._decode_ingest``)."""
    if kind == "cloud":
        return float(payload[0])
    return float(payload.stamp)
