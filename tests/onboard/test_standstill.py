"""Breaking a standstill: a wait on an unchanged observation, kept for good by a greedy actor."""

from __future__ import annotations

import numpy as np
import pytest

from onboard.contract.actions import WAIT
from onboard.contract.messages import FirmwareStatus, PositionFix
from onboard.contract.site import load_site
from onboard.control.drive_profile import DriveProfile
from onboard.decider.standstill import STANDSTILL_DECISIONS, StandstillBreaker
from onboard.runtime.truck import TruckRuntime

PROBS = np.array([0.9, 0.06, 0.04, 0.0], dtype=np.float32)  # argmax: wait


def probs(obs: np.ndarray) -> np.ndarray:
    return PROBS


def test_the_argmax_stands_until_the_same_observation_has_been_waited_on_long_enough() -> None:
    b = StandstillBreaker(truck=0)
    obs = np.zeros(5, dtype=np.float32)
    taken = [b.choose(obs, WAIT, True, probs) for _ in range(STANDSTILL_DECISIONS - 1)]
    assert taken == [WAIT] * (STANDSTILL_DECISIONS - 1) and b.draws == 0
    drawn = [b.choose(obs, WAIT, True, probs) for _ in range(200)]
    assert b.draws == 200
    counts = np.bincount(drawn, minlength=4)
    assert counts[3] == 0  # never an action the actor gives no probability
    assert 150 <= counts[0] <= 195 and counts[1] + counts[2] >= 5  # roughly the actor's own odds


def test_a_changed_observation_or_a_move_starts_the_count_again() -> None:
    b = StandstillBreaker(truck=0, decisions=3)
    a, other = np.zeros(5, dtype=np.float32), np.ones(5, dtype=np.float32)
    for obs in (a, a, other, other, a, a):  # never three alike in a row
        assert b.choose(obs, WAIT, True, probs) == WAIT
    b.choose(a, WAIT, True, probs)
    assert b.draws == 1  # the third a in a row
    assert b.choose(a, 2, False, probs) == 2  # a move: taken as it is, and the count is reset
    assert [b.choose(a, WAIT, True, probs) for _ in range(2)] == [WAIT, WAIT] and b.draws == 1
    assert StandstillBreaker(0).choose(a, WAIT, True, None) == WAIT  # no probabilities: nothing to draw


def test_each_truck_draws_its_own_and_reproducibly() -> None:
    def draws(truck: int) -> list[int]:
        b = StandstillBreaker(truck, decisions=1)
        return [b.choose(np.zeros(3, dtype=np.float32), WAIT, True, probs) for _ in range(50)]

    assert draws(0) == draws(0) and draws(0) != draws(1)
    with pytest.raises(ValueError, match="decisions"):
        StandstillBreaker(0, decisions=0)


class _WaitingActor:
    """Greedy wait, with a fifth of its probability on exit 1."""

    def act(self, obs: np.ndarray) -> int:
        return WAIT

    def probs(self, obs: np.ndarray) -> np.ndarray:
        return np.array([0.8, 0.2, 0.0, 0.0], dtype=np.float32)


def test_the_runtime_moves_out_of_a_standstill_its_actor_would_keep() -> None:
    site = load_site("default")
    core = TruckRuntime(site, 0, _WaitingActor(), DriveProfile(site), expected_peers=())
    t = 5.0
    moved_at = None
    for k in range(round(40 * core.step_s / 0.02)):  # 40 decision steps
        t += 0.02
        core.on_message(FirmwareStatus(0, True, False, 0.0, 0.0, 7.4), t)
        if k % 5 == 0:
            core.on_message(PositionFix(0, 0.0, 0.0, 0.03), t)
        core.tick(t)
        if core.controller.action != WAIT and moved_at is None:
            moved_at = core.decider.decisions
    assert core.decider.standstill.draws >= 1
    assert moved_at is not None and moved_at >= STANDSTILL_DECISIONS  # not before the standstill was seen
