"""Pairs fused before the pairer decided them, and what each decision then takes.

A live session fuses a pair as soon as its two pings are each other's nearest so far
(:meth:`mapper.devices.ping_pairing.OnlinePairer.tentative`), about a ping period before the
pairer decides it, so that the map can show it at once. The decision then takes that fusion
instead of fusing the pair again, whether the fusion is still running or done; a tentative
pair decided otherwise (another vertical ping was nearer) is forgotten. Keyed by the two
pings' stamps. Thread-safe: proposals and decisions come from the drivers' threads, fusions
from the fusion's.
"""

from __future__ import annotations

import threading
from enum import Enum
from typing import Any, NamedTuple

from mapper.sonar import SonarPair

#: Tentative pairs older than this (s, by horizontal stamp) behind a decided one are dropped.
FORGET_AFTER_S = 10.0


class Decision(Enum):
    """What to do with a decided pair (:meth:`EarlyPairs.decide`)."""

    FUSE = "fuse"  # never proposed: fuse it now
    WAIT = "wait"  # its fusion is running: :meth:`EarlyPairs.fused` will release it
    READY = "ready"  # fused already: take the result given with it


class _Fused(NamedTuple):
    result: Any


_FUSING, _DECIDED = object(), object()


def pings_of(pair: SonarPair) -> tuple[float, float]:
    """The key of a pair: its horizontal and vertical pings' stamps (s)."""
    return (pair.horizontal.stamp, pair.vertical.stamp)


class EarlyPairs:
    """See the module docstring."""

    def __init__(self) -> None:
        self._state: dict[tuple[float, float], Any] = {}
        self._lock = threading.Lock()

    def __len__(self) -> int:
        with self._lock:
            return len(self._state)

    def propose(self, pair: SonarPair) -> None:
        """``pair`` is being fused ahead of its decision."""
        with self._lock:
            self._state[pings_of(pair)] = _FUSING

    def decide(self, pair: SonarPair) -> tuple[Decision, Any]:
        """The pairer decided ``pair``: what to do, and with :attr:`Decision.READY` the
        fusion result it was proposed with."""
        key = pings_of(pair)
        with self._lock:
            state = self._state.pop(key, None)
            if state is _FUSING:
                self._state[key] = _DECIDED
            for k in [k for k in self._state if k[0] < key[0] - FORGET_AFTER_S]:
                del self._state[k]  # proposed, then decided otherwise
        if state is None:
            return Decision.FUSE, None
        if isinstance(state, _Fused):
            return Decision.READY, state.result
        return Decision.WAIT, None

    def fused(self, pair: SonarPair, result: Any) -> bool:
        """The fusion of ``pair`` is done: True when the pair is decided (or was never
        proposed) and goes on now, False when it waits for its decision."""
        key = pings_of(pair)
        with self._lock:
            state = self._state.get(key)
            if state is _FUSING:
                self._state[key] = _Fused(result)
                return False
            if state is _DECIDED:
                del self._state[key]
        return True
