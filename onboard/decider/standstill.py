"""Breaking a standstill that the policy would otherwise keep for good.

The actor acts greedily (the argmax of its probabilities) and a decision depends on the observation
alone, so where every truck's choice is to wait, the observation does not change and neither does
the choice: a fixed point. The environment's test task never visits one, but a physical fleet can
reach states the environment's lockstep never produced (trucks arrive out of step), e.g. an empty
truck at one end of the single lane and a loaded one at the other, each waiting for the other.

The same fixed point arises when the argmax is a move the runtime must hold (:mod:`onboard.decider.capacity_hold`):
two trucks face to face in the single lane, each wanting the other's cell, each held.
After :data:`STANDSTILL_DECISIONS` decisions in a row that leave
the truck where it is (a wait, a missing exit or a held move) on the same observation, the truck
draws its action from the actor's own probabilities instead of taking their argmax,
until the observation changes: the policy's second choice, not a rule of ours. Each truck draws
from its own seeded generator, so two waiting trucks do not draw alike and the symmetry breaks,
and a run stays reproducible. A drawn move goes through the capacity hold and the safety layer
like any other.
"""

from __future__ import annotations

import random
from collections.abc import Callable

import numpy as np

STANDSTILL_DECISIONS = 5  # decision steps of the same observation, each leaving the truck where it is


class StandstillBreaker:
    """One truck's detector of a standstill fixed point, and its draw out of it."""

    def __init__(self, truck: int, decisions: int = STANDSTILL_DECISIONS) -> None:
        if decisions < 1:
            raise ValueError(f"decisions: must be at least 1, got {decisions}")
        self.decisions = decisions
        self._rng = random.Random(truck)
        self._key: bytes | None = None
        self._count = 0
        self.draws = 0  # decisions taken by a draw

    def choose(self, obs: np.ndarray, action: int, waits: bool,
               probs: Callable[[np.ndarray], np.ndarray] | None) -> int:
        """The action to take: ``action`` (the argmax; ``waits`` says it leaves the truck where it is: a
        wait, a missing exit or a move that must be held), or,
        in a standstill, a draw from ``probs(obs)``. Without ``probs`` (an actor with no probabilities)
        always ``action``."""
        if not waits or probs is None:
            self._key, self._count = None, 0
            return action
        key = obs.tobytes()
        self._count = self._count + 1 if key == self._key else 1
        self._key = key
        if self._count < self.decisions:
            return action
        p = [max(float(v), 0.0) for v in np.asarray(probs(obs)).ravel()]
        if sum(p) <= 0.0:
            return action
        self.draws += 1
        return self._rng.choices(range(len(p)), weights=p)[0]
