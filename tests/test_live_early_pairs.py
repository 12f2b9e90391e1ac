"""Pairs fused before their decision: each ordering of proposal, fusion and decision hands
every decided pair on exactly once, with the fusion it was proposed with."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from mapper.live.early_pairs import FORGET_AFTER_S, Decision, EarlyPairs
from mapper.sonar import PolarImage, SonarPair


def _pair(th: float, tv: float) -> SonarPair:
    def image(t: float) -> PolarImage:
        return PolarImage(np.zeros((4, 3), np.uint8), np.arange(1.0, 5.0),
                          np.linspace(-0.5, 0.5, 3), t)  # fmt: skip

    return SonarPair(image(th), image(tv))


def test_a_fusion_done_before_the_decision_is_taken_by_it():
    e, p = EarlyPairs(), _pair(1.0, 1.01)
    e.propose(p)
    assert e.fused(p, "cloud") is False  # waits for its decision
    assert e.decide(p) == (Decision.READY, "cloud")
    assert len(e) == 0


def test_a_decision_during_the_fusion_lets_the_fusion_hand_it_on():
    e, p = EarlyPairs(), _pair(1.0, 1.01)
    e.propose(p)
    assert e.decide(p) == (Decision.WAIT, None)
    assert e.fused(p, "cloud") is True
    assert len(e) == 0


def test_a_pair_never_proposed_is_fused_when_decided():
    e, p = EarlyPairs(), _pair(1.0, 1.01)
    assert e.decide(p) == (Decision.FUSE, None)
    assert e.fused(p, "cloud") is True


def test_a_proposal_decided_with_another_ping_is_forgotten():
    e = EarlyPairs()
    tentative, final = _pair(1.0, 1.01), _pair(1.0, 1.03)
    e.propose(tentative)
    assert e.fused(tentative, "wrong") is False
    assert e.decide(final) == (Decision.FUSE, None)  # not the tentative's fusion
    assert e.fused(final, "right") is True
    assert len(e) == 1  # until a pair decided long after it
    e.decide(_pair(1.0 + FORGET_AFTER_S + 1, 1.0 + FORGET_AFTER_S + 1))
    assert len(e) == 0


@settings(max_examples=80, deadline=None)
@given(st.lists(st.tuples(st.booleans(), st.booleans()), min_size=1, max_size=12), st.randoms())
def test_every_decided_pair_goes_on_once_with_its_fusion(plan, rnd):
    """For each pair: proposed or not, and fused before or after its decision; the events
    of different pairs interleaved at random. Each pair goes on exactly once, and with the
    fusion of that very pair."""
    e = EarlyPairs()
    pairs = [_pair(0.1 * i, 0.1 * i + 0.01) for i in range(len(plan))]  # a ping period apart
    events = []
    for i, (proposed, fused_first) in enumerate(plan):
        steps = ["decide", "fuse"] if not proposed else (
            ["propose", "fuse", "decide"] if fused_first else ["propose", "decide", "fuse"])  # fmt: skip
        events.append([(i, s) for s in steps])
    out: dict[int, list] = {i: [] for i in range(len(plan))}
    while any(events):
        seq = rnd.choice([q for q in events if q])
        i, step = seq.pop(0)
        p = pairs[i]
        if step == "propose":
            e.propose(p)
        elif step == "fuse":
            if e.fused(p, f"cloud {i}"):
                out[i].append(f"cloud {i}")
        else:
            decision, result = e.decide(p)
            if decision is Decision.READY:
                out[i].append(result)
            elif decision is Decision.FUSE:
                assert not plan[i][0]
    assert out == {i: [f"cloud {i}"] for i in range(len(plan))}
    assert len(e) == 0
